//! sylva-core: the domain of the sylva render farm.
//!
//! Owns the scene model and its validation ([`scene`]), meshes and textures ([`mesh`],
//! [`texture`]), procedural species ([`species`]), tiles ([`tile`]) and, in later modules, the
//! acceleration structures, the CPU ray tracer, shading, the lattice-Boltzmann solver and image
//! output. Everything here is pure computation with no network or process concerns.

pub mod accel;
pub mod lb;
pub mod mesh;
pub mod output;
pub mod render;
pub mod scene;
pub mod species;
pub mod texture;
pub mod tile;
pub mod tonemap;
pub mod trace;
