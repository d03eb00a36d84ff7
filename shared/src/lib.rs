//! sylva-core: the domain of the sylva render farm.
//!
//! Owns the scene model and its validation ([`scene`]), the sun of a date and a place
//! ([`solar`]) and the clear-sky model ([`clear_sky`]), stands built from tree inventories and
//! planted in polygons ([`stand`]), meshes and textures ([`mesh`],
//! [`texture`]), procedural species ([`species`]), the demo scenes ([`demo`]), glTF export
//! ([`gltf`]), the acceleration structures ([`accel`]), the CPU ray tracer ([`trace`]), tile
//! rendering and shading ([`render`]), comparison with a reference render ([`fidelity`]), tiles
//! ([`tile`]), tone mapping ([`tonemap`]), image output ([`output`]) and frames assembled in
//! scratch files ([`disk_frame`]), the lattice-Boltzmann lighting solver ([`lb`]) and NumPy
//! files ([`npy`]), and the hostile-input checks of its readers that the fuzz targets and
//! property tests share ([`hostile`]). Everything here is pure computation with no network or
//! process concerns.

pub mod accel;
pub mod clear_sky;
pub mod demo;
pub mod disk_frame;
pub mod fidelity;
pub mod gltf;
pub mod hostile;
pub mod lb;
pub mod mesh;
pub mod npy;
pub mod output;
pub mod render;
pub mod scene;
pub mod sequence;
pub mod solar;
pub mod species;
pub mod stand;
pub mod texture;
pub mod tile;
pub mod tonemap;
pub mod trace;
