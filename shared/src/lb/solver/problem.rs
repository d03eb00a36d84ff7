//! What a solve is given and what it reports: lattice extent, medium, optics, sources, settings,
//! energy balance; and [`validate`], the input checks shared by every solver of this model (the
//! CPU reference and the GPU solver).

use crate::lb::lattice::Q;
use crate::lb::optics::{AbsorptionMode, ScatterParams};

/// Floating-point storage of the populations: `f32` for production and the GPU parity, `f64` for
/// the exact validation tests.
pub trait Real:
    Copy
    + Send
    + Sync
    + Default
    + PartialEq
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::AddAssign
    + std::ops::SubAssign
    + 'static
{
    /// Converts from f64 (rounding for f32).
    fn from_f64(v: f64) -> Self;
    /// Converts to f64.
    fn to_f64(self) -> f64;
}

impl Real for f32 {
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
}

impl Real for f64 {
    fn from_f64(v: f64) -> Self {
        v
    }
    fn to_f64(self) -> f64 {
        self
    }
}

/// Lattice extent in sites.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Dims {
    /// Sites along x.
    pub nx: usize,
    /// Sites along y.
    pub ny: usize,
    /// Sites along z (up).
    pub nz: usize,
}

impl Dims {
    /// A cube of n³ sites.
    pub fn cube(n: usize) -> Self {
        Self {
            nx: n,
            ny: n,
            nz: n,
        }
    }
    /// Number of sites.
    pub fn sites(&self) -> usize {
        self.nx * self.ny * self.nz
    }
    /// Linear index of site (x, y, z), x fastest.
    pub fn index(&self, x: usize, y: usize, z: usize) -> usize {
        x + self.nx * (y + self.ny * z)
    }
    pub(super) fn axis_len(&self, a: usize) -> usize {
        [self.nx, self.ny, self.nz][a]
    }
}

/// Errors from setting up a solve.
#[derive(Debug, thiserror::Error)]
pub enum SolverError {
    /// The density volume does not fit the lattice or has values outside [0, 1].
    #[error("density: {0}")]
    Density(String),
    /// Scattering parameters out of range.
    #[error(transparent)]
    Params(#[from] crate::lb::optics::ParamsError),
    /// Sources or settings out of range.
    #[error("{0}")]
    Config(String),
}

/// The medium: per-site green (leaf) and brown (bark) densities, lb-model §5. The site operator is
/// A = I + d_green Ω_green + d_brown Ω_brown with d_green + d_brown ≤ 1.
#[derive(Clone, Debug, PartialEq)]
pub struct Medium {
    /// Lattice extent.
    pub dims: Dims,
    /// Green density per site, index [`Dims::index`], in [0, 1].
    pub green: Vec<f32>,
    /// Brown density per site, same indexing; empty means no brown sites.
    pub brown: Vec<f32>,
}

impl Medium {
    /// An empty (all-vacuum) medium.
    pub fn empty(dims: Dims) -> Self {
        Self {
            dims,
            green: vec![0.0; dims.sites()],
            brown: Vec::new(),
        }
    }

    /// A medium of uniform green density.
    pub fn uniform(dims: Dims, density: f32) -> Self {
        Self {
            dims,
            green: vec![density; dims.sites()],
            brown: Vec::new(),
        }
    }

    /// Checks sizes and ranges.
    pub fn validate(&self) -> Result<(), SolverError> {
        let n = self.dims.sites();
        if n == 0 {
            return Err(SolverError::Density("the lattice has no sites".into()));
        }
        if self.green.len() != n {
            return Err(SolverError::Density(format!(
                "{} green values for {n} sites",
                self.green.len()
            )));
        }
        if !self.brown.is_empty() && self.brown.len() != n {
            return Err(SolverError::Density(format!(
                "{} brown values for {n} sites",
                self.brown.len()
            )));
        }
        for (i, &g) in self.green.iter().enumerate() {
            let b = self.brown.get(i).copied().unwrap_or(0.0);
            if !(g.is_finite() && b.is_finite() && g >= 0.0 && b >= 0.0 && g + b <= 1.0 + 1e-6) {
                return Err(SolverError::Density(format!(
                    "site {i}: green {g}, brown {b}: each must be in [0, 1] and their sum at most 1"
                )));
            }
        }
        Ok(())
    }

    pub(super) fn brown_at(&self, i: usize) -> f32 {
        self.brown.get(i).copied().unwrap_or(0.0)
    }
}

/// The scattering of one colour channel: green and brown materials.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ChannelOptics {
    /// Leaf material.
    pub green: ScatterParams,
    /// Bark material (normally g = −1).
    pub brown: ScatterParams,
}

impl ChannelOptics {
    /// One material everywhere (brown sites, if any, use the same parameters).
    pub fn single(params: ScatterParams) -> Self {
        Self {
            green: params,
            brown: params,
        }
    }
}

/// How per-step probabilities depend on the direction (lb-model §2.6, §9 #10).
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Extinction {
    /// Faithful: the same probability per step along axes and diagonals.
    #[default]
    PerStep,
    /// Per unit length: diagonal steps interact with probability 1 − (1 − dσ_t)^√2.
    PerDirection,
}

/// Solver settings.
#[derive(Clone, Debug, PartialEq)]
pub struct SolverConfig {
    /// Absorption mode. Default sink.
    pub mode: AbsorptionMode,
    /// Extinction form. Default per-step (faithful).
    pub extinction: Extinction,
    /// Periodic axes (x, y, z); the others are open (vacuum outflow). Default all open.
    pub periodic: [bool; 3],
    /// Step cap. Default 20 000.
    pub max_steps: u32,
    /// Steady state when the relative change of φ per step, ‖φ_t − φ_{t−k}‖₁/(k‖φ_t‖₁), falls
    /// below this (lb-model §4.6). Default 1e-6.
    pub tolerance: f64,
    /// ... and the energy residual |In − Out − Absorbed|/In falls below this. Default 1e-4.
    pub energy_tolerance: f64,
    /// Steps between convergence checks, k. Default 10.
    pub check_interval: u32,
    /// Start from a warm state (lb-model §4.5) instead of zero. Default true. In `sink` mode with
    /// open faces and [`Self::max_sweeps`] > 0 the start is transport sweeps (source iteration
    /// with exact streaming along lattice lines, to the lattice's own steady state within the step
    /// tolerance); otherwise the uncollided boundary field. Ignored with periodic axes.
    pub warm_start: bool,
    /// Most transport sweeps of the warm start; 0 starts from the uncollided field instead.
    /// Default 100 (leaf crowns need about 5–15).
    pub max_sweeps: u32,
}

impl SolverConfig {
    /// Whether a solve with a warm start starts with transport sweeps (`solver/sweep.rs`): sink
    /// mode (reemit parks light in f_0 for a step, which the sweeps' splitting does not model),
    /// no periodic axis (a periodic line has no start), and a non-zero [`Self::max_sweeps`].
    /// Shared by the CPU solver and the GPU one so that both start alike.
    pub fn sweeps_apply(&self) -> bool {
        self.mode == AbsorptionMode::Sink
            && !self.periodic.iter().any(|&p| p)
            && self.max_sweeps > 0
    }
}

impl Default for SolverConfig {
    fn default() -> Self {
        Self {
            mode: AbsorptionMode::Sink,
            extinction: Extinction::PerStep,
            periodic: [false; 3],
            max_steps: 20_000,
            tolerance: 1e-6,
            energy_tolerance: 1e-4,
            check_interval: 10,
            warm_start: true,
            max_sweeps: 100,
        }
    }
}

/// A volume source: each step, `amplitude[site] · weights[m]` is added to the post-collision
/// population m of the site (counted as inflow).
#[derive(Clone, Debug, PartialEq)]
pub struct VolumeSource {
    /// (site index, amount per step).
    pub sites: Vec<(usize, f64)>,
    /// Direction distribution, m = 0..18 (normally Σ = 1).
    pub weights: [f64; Q],
}

/// The light entering the lattice.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sources {
    /// Uniform boundary population entering along direction m at every inflow site B_m of an
    /// open face (flux/|e_m|; see [`super::boundary`]).
    pub inflow: [f64; Q],
    /// Lambertian albedo of a ground below the z = 0 face: downward outflow there is re-emitted
    /// upward (same column, next step) with a Lambertian lattice distribution. 0 = vacuum.
    pub ground_albedo: f64,
    /// Volume sources (point sources, first-collision sources).
    pub volume: Vec<VolumeSource>,
}

/// Energy per step at the end of a solve, in population units (multiply by λ² for power).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct EnergyBalance {
    /// Entering per step: boundary inflow (sky, sun, ground) plus volume sources.
    pub inflow: f64,
    /// Leaving per step through the faces x−, x+, y−, y+, z−, z+ (a population leaving through an
    /// edge is counted on its z face, else its y face).
    pub outflow_faces: [f64; 6],
    /// Absorbed per step (sink mode; 0 in reemit mode, which parks and returns it).
    pub absorbed: f64,
}

impl EnergyBalance {
    /// Total outflow per step.
    pub fn outflow(&self) -> f64 {
        self.outflow_faces.iter().sum()
    }
    /// |In − Out − Absorbed| / In (0 when nothing enters).
    pub fn residual(&self) -> f64 {
        if self.inflow == 0.0 {
            0.0
        } else {
            (self.inflow - self.outflow() - self.absorbed).abs() / self.inflow
        }
    }
    pub(super) fn add(&mut self, o: &EnergyBalance) {
        self.inflow += o.inflow;
        self.absorbed += o.absorbed;
        for k in 0..6 {
            self.outflow_faces[k] += o.outflow_faces[k];
        }
    }
}

/// What a solve reports (lb-model §4.6).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct SolveReport {
    /// Steps taken.
    pub steps: u32,
    /// Transport sweeps of the warm start before the steps (0: none).
    pub sweeps: u32,
    /// Whether both criteria were met before the cap.
    pub converged: bool,
    /// Last relative change of φ per step.
    pub relative_change: f64,
    /// Energy balance of the last step.
    pub energy: EnergyBalance,
}

/// Checks a solve's inputs: the medium, both materials' optics, the boundary inflow, the ground
/// albedo, the check interval and every volume source. Every solver of this model (the CPU
/// [`super::Solver`] and the GPU solver) calls it before it allocates anything.
pub fn validate_inputs(
    medium: &Medium,
    optics: &ChannelOptics,
    sources: &Sources,
    config: &SolverConfig,
) -> Result<(), SolverError> {
    medium.validate()?;
    optics.green.validate()?;
    optics.brown.validate()?;
    if sources.inflow.iter().any(|v| !v.is_finite() || *v < 0.0) {
        return Err(SolverError::Config(
            "boundary inflow must be finite and ≥ 0".into(),
        ));
    }
    if !(sources.ground_albedo.is_finite() && (0.0..=1.0).contains(&sources.ground_albedo)) {
        return Err(SolverError::Config(format!(
            "ground albedo {} must be in [0, 1]",
            sources.ground_albedo
        )));
    }
    if config.check_interval == 0 {
        return Err(SolverError::Config("check interval must be ≥ 1".into()));
    }
    let sites = medium.dims.sites();
    for (k, s) in sources.volume.iter().enumerate() {
        if s.weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Err(SolverError::Config(format!(
                "volume source {k}: weights must be finite and ≥ 0"
            )));
        }
        for &(site, a) in &s.sites {
            if site >= sites || !a.is_finite() || a < 0.0 {
                return Err(SolverError::Config(format!(
                    "volume source {k}: site {site} amount {a} out of range"
                )));
            }
        }
    }
    Ok(())
}
