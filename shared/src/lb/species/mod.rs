//! Lighting of one species: voxelise its mesh (leaf area cut out by its leaf texture's alpha),
//! derive its medium's optics from its textures (lb-model §5.1), solve the lattice for the sky
//! and for a linear basis of sun directions, and answer the renderer's lookups for any instance
//! rotation; plus the key digest that names a solution and its versioned binary blob.
//!
//! Instance rotation (lb-model §4.7, §9 #17): the model is linear in the inflow, so the species is
//! solved once for the uniform sky (with the ground) at unit radiance, and once per lattice
//! direction k that the sun can occupy at the scene's sun elevation, for a unit beam flux along
//! k. An instance rotated by θ about z sees the sun travelling along d_local = R_z(−θ) d_world;
//! its field is
//!
//! ```text
//! φ(p) = L_sky ⊙ φ_sky(p) + E_sun ⊙ Σ_k a_k(d_local) φ_k(p)
//! ```
//!
//! with a_k the beam fluxes of the configured sun form (one-hot for `nearest`, the facet split
//! for `split`). The basis covers every azimuth, so any rotation (and any sun azimuth, sun
//! irradiance or sky radiance) is served without a new solve; only the sun elevation and the
//! ground albedo change the key. Direct sun is not counted twice: each basis field has its
//! uncollided beam (a σ_s = 0 march along k) subtracted, so φ holds sky, ground and scattered sun
//! light, and the renderer adds the direct sun with shadow rays (lb-model §6).
//!
//! Each solve runs on the [`ActiveBox`], the sites holding density plus one empty layer: the
//! rest of the cube only streams light and has no surfaces to light.
//!
//! The per-channel solves are pluggable ([`ChannelSolver`]): [`LbSpeciesLight::solve`] uses the
//! CPU reference ([`CpuChannelSolver`], `Solver::<f32>`); [`LbSpeciesLight::solve_with_solver`]
//! takes any other, e.g. the worker's GPU solver.
//!
//! Where things are: [`key`] names a solution (the [`LbKey`] digest and the sun basis it needs);
//! [`channel`] is the [`ChannelSolver`] seam where the CPU reference and the GPU solver plug in;
//! [`solve`] voxelises a species and runs its channel solves; [`instance`] answers the renderer's
//! lookups for one instance rotation; [`blob`] is the versioned binary codec; [`active_box`] is the
//! part of the lattice a solve runs on.

mod active_box;
mod blob;
mod channel;
mod instance;
mod key;
mod solve;
#[cfg(test)]
mod tests;

pub use active_box::ActiveBox;
pub use blob::BlobError;
pub use channel::{subtract_clamped, ChannelSolve, ChannelSolver, CpuChannelSolver};
pub use instance::InstanceLight;
pub use key::{basis_directions, species_key, LbKey, SceneLights};
pub use solve::{Progress, SpeciesSolveStats};

use super::field::LbField;
use super::settings::{LightingSettings, SettingsError};
use super::solver::{SolveReport, SolverError};
use super::sun::SunForm;
use super::voxel::{LatticeFrame, VoxelError};

/// Version of the solver and of its output; part of every key. `/2`: sink-mode solves start from
/// transport sweeps and so stop closer to the steady state than the stepped warm start of `/1`.
/// `/3`: the one material model (lb-model §5.1): leaf optics and bark albedo from the species'
/// textures, leaf area counted by alpha coverage.
pub const SOLVER_VERSION: &str = "sylva-lb-cpu/3";

/// Errors of a species solve.
#[derive(Debug, thiserror::Error)]
pub enum LbError {
    /// The mesh could not be voxelised.
    #[error(transparent)]
    Voxel(#[from] VoxelError),
    /// The solver rejected its inputs.
    #[error(transparent)]
    Solver(#[from] SolverError),
    /// A [`ChannelSolver`] other than the CPU reference failed.
    #[error("{solver} channel solve: {message}")]
    Channel {
        /// Which solver, e.g. the GPU adapter's name.
        solver: String,
        /// What failed.
        message: String,
    },
    /// Invalid lighting settings.
    #[error("lighting.{field}: {message}")]
    Settings {
        /// The field.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A solve reached its step cap without converging: its light would be wrong.
    #[error(
        "the {solve} solve of channel {channel} did not converge in {steps} steps (relative \
         change {relative_change:.1e} per step, tolerance {tolerance:.0e}; energy residual \
         {residual:.1e}, tolerance {energy_tolerance:.0e}); raise lighting.max_steps or loosen \
         lighting.tolerance"
    )]
    NotConverged {
        /// Which solve: `sky` or `sun e<m>`.
        solve: String,
        /// The colour channel, 0..3.
        channel: usize,
        /// Steps taken (the cap).
        steps: u32,
        /// The last relative change of φ per step.
        relative_change: f64,
        /// The last energy-balance residual.
        residual: f64,
        /// `lighting.tolerance`.
        tolerance: f64,
        /// `lighting.energy_tolerance`.
        energy_tolerance: f64,
    },
    /// A solve returned the lighting of another species or other settings.
    #[error("the solve returned lighting with key {actual}, expected {expected}")]
    KeyMismatch {
        /// The key of the requested species and settings.
        expected: String,
        /// The key of what came back.
        actual: String,
    },
}

impl From<SettingsError> for LbError {
    fn from(e: SettingsError) -> Self {
        LbError::Settings {
            field: e.field,
            message: e.message,
        }
    }
}

impl LbError {
    /// The error of solve `solve` of channel `channel` that ended, per `report`, at its step cap
    /// without meeting the convergence criteria of `settings`.
    pub fn not_converged(
        solve: &str,
        channel: usize,
        report: &SolveReport,
        settings: &LightingSettings,
    ) -> Self {
        LbError::NotConverged {
            solve: solve.to_string(),
            channel,
            steps: report.steps,
            relative_change: report.relative_change,
            residual: report.energy.residual(),
            tolerance: settings.tolerance,
            energy_tolerance: settings.energy_tolerance,
        }
    }
}

/// One basis field: the scattered light of a unit beam flux along lattice direction `direction`.
#[derive(Clone, Debug, PartialEq)]
pub struct SunBasisField {
    /// Lattice direction index m.
    pub direction: usize,
    /// φ per channel.
    pub field: LbField,
}

/// The solved lighting of one species.
#[derive(Clone, Debug, PartialEq)]
pub struct LbSpeciesLight {
    key: LbKey,
    frame: LatticeFrame,
    sun_form: SunForm,
    sky: LbField,
    sun_basis: Vec<SunBasisField>,
    lights: SceneLights,
}

impl LbSpeciesLight {
    /// Lighting assembled from fields the caller made (every field of `frame`, the basis
    /// directions distinct and in 1..19), for seeds and fakes that need a well-formed blob
    /// without a solve ([`crate::hostile::lb_blob`]).
    pub(crate) fn from_parts(
        key: LbKey,
        frame: LatticeFrame,
        sun_form: SunForm,
        sky: LbField,
        sun_basis: Vec<SunBasisField>,
        lights: SceneLights,
    ) -> Self {
        debug_assert!(
            std::iter::once(&sky)
                .chain(sun_basis.iter().map(|b| &b.field))
                .all(|f| *f.frame() == frame),
            "every field is on the lighting's lattice"
        );
        Self {
            key,
            frame,
            sun_form,
            sky,
            sun_basis,
            lights,
        }
    }

    /// The key digest of this solution.
    pub fn key(&self) -> LbKey {
        self.key
    }

    /// The lattice frame in the species frame.
    pub fn frame(&self) -> &LatticeFrame {
        &self.frame
    }

    /// The sky field (unit radiance) and the sun basis fields.
    pub fn fields(&self) -> (&LbField, &[SunBasisField]) {
        (&self.sky, &self.sun_basis)
    }

    /// The lights used by [`Self::sample`].
    pub fn lights(&self) -> &SceneLights {
        &self.lights
    }

    /// Changes sun direction, irradiance and sky radiance without a new solve (relighting). The
    /// ground albedo and the sun elevation are part of the key: a change there needs a new solve
    /// for exact results (the basis is reused where it still covers the new sun).
    pub fn set_lights(&mut self, lights: SceneLights) {
        self.lights = lights;
    }
}
