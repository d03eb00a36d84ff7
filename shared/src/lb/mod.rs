//! Lattice-Boltzmann lighting (docs/lb-model.md): the CPU reference solver of the radiative transfer
//! model of Geist & Steele, per species and per colour channel, and everything around it.
//!
//! - [`lattice`]: the D3Q19 directions, weights and symmetries (§1).
//! - [`optics`]: scattering parameters from leaf optics, the HG kernel and Ω (§2).
//! - [`sun`]: the sun on the lattice, nearest-direction and split forms (§4.3).
//! - [`material`]: what the medium takes from a species' textures: leaf and bark optics, alpha
//!   coverage (§5.1, the one material model).
//! - [`voxel`]: species mesh → lattice frame and green/brown densities (§1.4, §5).
//! - [`field`]: a solved φ field per channel and its trilinear lookup (§6).
//! - [`settings`]: the `[lighting]` scene table.
//! - [`species`]: per-species solve, sun basis for instance rotation, key digest, blob.
//! - [`scene`]: the scene-level solve: light between trees and on the forest floor (§12).
//! - [`volume`]: the standalone solve on a density volume and the physical mapping.
//! - [`visualize`]: PNG pictures of a field (maximum projection and slice).
//! - [`boundary`]: sky and sun inflow populations and their units (§4.2–4.3).
//! - [`solver`]: the stepping solver, boundaries, sources, steady state and energy balance (§2, §4).

// Lattice kernels index several parallel arrays by direction number m (e_m, w_m, f_m, Ω_im);
// an index loop states that better than zipped iterators.
#![allow(clippy::needless_range_loop)]

pub mod boundary;
pub mod cache;
pub mod field;
pub mod lattice;
pub mod material;
pub mod optics;
pub mod scene;
pub mod settings;
pub mod solver;
pub mod species;
pub mod sun;
pub mod visualize;
pub mod volume;
pub mod voxel;

#[cfg(test)]
mod tests;

pub use material::{LeafOptics, SpeciesMaterial, SpeciesOptics};
pub use optics::{AbsorptionMode, ScatterParams};
pub use solver::{
    validate_inputs, ChannelOptics, Dims, EnergyBalance, Extinction, Medium, SolveReport, Solver,
    SolverConfig, Sources,
};
pub use sun::SunForm;
