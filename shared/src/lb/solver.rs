//! The CPU reference solver of LB-SPEC §2 and §4: populations on an nx × ny × nz D3Q19 lattice,
//! one colour channel per solve, the fused pull-stream-collide step, vacuum/periodic faces,
//! uniform boundary inflow (sky, sun beams), a Lambertian ground under the z = 0 face, volume
//! sources, absorption in `reemit` or `sink` mode, the per-direction extinction option, the warm
//! start (§4.5: transport sweeps in `sink` mode with open faces, submodule `sweep`, else the
//! uncollided field), steady-state detection (§4.6) and the energy balance (in, out per face,
//! absorbed).
//!
//! Layout and step. The stored state is the *post-collision* population of every site, laid out
//! `[z][m][y][x]` (x fastest), double-buffered. One step computes, for every site r, the arrivals
//! f_m(r) = post_m(r − e_m) (or the boundary inflow where r − e_m is outside an open face, LB-SPEC
//! §4 "inflow written into B_i after streaming"), then collides them locally:
//!
//! ```text
//! post_i = f_i + Σ_c Σ_j Ω^c_ij s^c_j f_j        c ∈ {green, brown},  s^c_j the site's scale
//! ```
//!
//! where s^c_j = d_c(r) in the faithful per-step form (LB-SPEC §5, A = I + dΩ) and, with
//! [`Extinction::PerDirection`], s^c_j = (1 − (1 − d_c σ_t^c)^{|e_j|})/σ_t^c, so that a diagonal
//! crossing, √2 longer, attenuates like exp(−κ√2λ) (LB-SPEC §2.6). Scaling whole columns keeps every
//! column sum at zero, so mass is conserved exactly in `reemit` mode. The collision is applied from
//! direction classes ([`ScatterKernel`]) rather than a dense 19×19 product, all x of a row at once,
//! and rows without density only stream. Planes run in parallel (rayon) on large lattices; the
//! result does not depend on the thread count.
//!
//! Fluence. The reported scalar is φ = Σ_{m≥1} |e_m| f_m: a population is energy per site, moving
//! |e_m| sites per step, so this is ∫ L dω in the units of the inflow flux. It makes a collimated
//! beam of irradiance E give φ = E whichever lattice direction carries it (LB-SPEC §6 suggests Σ f_m,
//! which would make the renderer's light jump by √2 as the sun moves between diagonal and axis
//! bins). In `sink` mode f_0 only records the last step's absorption and is not light.

use rayon::prelude::*;

use super::lattice::{self, Q, W};
use super::optics::{AbsorptionMode, ScatterKernel, ScatterParams};

mod sweep;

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
    fn axis_len(&self, a: usize) -> usize {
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
    Params(#[from] super::optics::ParamsError),
    /// Sources or settings out of range.
    #[error("{0}")]
    Config(String),
}

/// The medium: per-site green (leaf) and brown (bark) densities, LB-SPEC §5. The site operator is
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

    fn brown_at(&self, i: usize) -> f32 {
        self.brown.get(i).copied().unwrap_or(0.0)
    }
}

/// The scattering of one colour channel: green and brown materials.
#[derive(Clone, Copy, Debug, PartialEq)]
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

/// How per-step probabilities depend on the direction (LB-SPEC §2.6, §9 #10).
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
    /// below this (LB-SPEC §4.6). Default 1e-6.
    pub tolerance: f64,
    /// ... and the energy residual |In − Out − Absorbed|/In falls below this. Default 1e-4.
    pub energy_tolerance: f64,
    /// Steps between convergence checks, k. Default 10.
    pub check_interval: u32,
    /// Start from a warm state (LB-SPEC §4.5) instead of zero. Default true. In `sink` mode with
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
    fn add(&mut self, o: &EnergyBalance) {
        self.inflow += o.inflow;
        self.absorbed += o.absorbed;
        for k in 0..6 {
            self.outflow_faces[k] += o.outflow_faces[k];
        }
    }
}

/// What a solve reports (LB-SPEC §4.6).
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

#[derive(Clone, Copy)]
struct Material<T> {
    sigma_a: T,
    sigma_s: T,
    sigma_t: T,
}

struct DenseKernel<T> {
    k: Vec<T>, // 18 × 18 row-major
}

enum Kernel<T> {
    None,
    Isotropic,
    BounceBack,
    Forward,
    Dense(DenseKernel<T>),
}

impl<T: Real> Kernel<T> {
    fn new(params: &ScatterParams) -> Self {
        match ScatterKernel::new(params) {
            ScatterKernel::None => Self::None,
            ScatterKernel::Isotropic => Self::Isotropic,
            ScatterKernel::BounceBack => Self::BounceBack,
            ScatterKernel::Forward => Self::Forward,
            ScatterKernel::Dense(k) => Self::Dense(DenseKernel {
                k: k.iter()
                    .flat_map(|row| row.iter().map(|&v| T::from_f64(v)))
                    .collect(),
            }),
        }
    }
}

/// One channel's lattice, ready to step.
pub struct Solver<T: Real> {
    dims: Dims,
    config: SolverConfig,
    post: Vec<T>,
    next: Vec<T>,
    /// Per class (green, brown): scale for axis-incoming and diagonal-incoming columns.
    green_axis: Vec<T>,
    green_diag: Vec<T>,
    brown_axis: Vec<T>,
    brown_diag: Vec<T>,
    has_brown: bool,
    /// Per (y, z) row: whether any site has density, and the span x0..x1 that holds it.
    row_active: Vec<bool>,
    row_span: Vec<(u32, u32)>,
    materials: [Material<T>; 2],
    kernels: [Kernel<T>; 2],
    inflow: [T; Q],
    ground_albedo: f64,
    /// Reflected flux per bottom column from the previous step, and its mean.
    ground_flux: Vec<f64>,
    ground_mean: f64,
    /// Dense volume sources: per source, amplitude per site and weights.
    source_amp: Vec<Vec<T>>,
    source_weights: Vec<[T; Q]>,
    source_rows: Vec<bool>,
    phi: Vec<f64>,
    phi_prev: Vec<f64>,
    steps: u32,
    last: EnergyBalance,
}

/// Per-thread row buffers.
struct Scratch<T> {
    a: Vec<T>,
    b: Vec<T>,
    absorbed: Vec<T>,
    sum_b: Vec<T>,
    s0: Vec<T>,
    phi_row: Vec<f64>,
}

impl<T: Real> Scratch<T> {
    fn new(nx: usize) -> Self {
        Self {
            a: vec![T::default(); Q * nx],
            b: vec![T::default(); Q * nx],
            absorbed: vec![T::default(); nx],
            sum_b: vec![T::default(); nx],
            s0: vec![T::default(); nx],
            phi_row: vec![0.0; nx],
        }
    }
}

#[derive(Default)]
struct PlaneStats {
    energy: EnergyBalance,
    phi_l1: f64,
    dphi_l1: f64,
}

/// c_up = Σ_{m: e_z > 0} w_m e_z/|e_m|: normalises the Lambertian ground re-emission so that the
/// upward flux equals albedo × downward flux exactly.
fn ground_norm() -> f64 {
    (1..Q)
        .filter(|&m| lattice::E[m][2] > 0)
        .map(|m| W[m] * f64::from(lattice::E[m][2]) / lattice::length(m))
        .sum()
}

impl<T: Real> Solver<T> {
    /// Sets up a solve; the state starts at zero (or warm, see [`SolverConfig::warm_start`], once
    /// [`Solver::run`] is called).
    pub fn new(
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
    ) -> Result<Self, SolverError> {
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
        let dims = medium.dims;
        let n = dims.sites();
        let per_dir = config.extinction == Extinction::PerDirection;
        let diag_scale = |d: f32, p: &ScatterParams| -> T {
            let st = p.sigma_t();
            if !per_dir || st == 0.0 || d == 0.0 {
                T::from_f64(f64::from(d))
            } else {
                let surv = (1.0 - f64::from(d) * st).max(0.0);
                T::from_f64((1.0 - surv.powf(std::f64::consts::SQRT_2)) / st)
            }
        };
        let green_axis: Vec<T> = medium
            .green
            .iter()
            .map(|&d| T::from_f64(f64::from(d)))
            .collect();
        let green_diag: Vec<T> = medium
            .green
            .iter()
            .map(|&d| diag_scale(d, &optics.green))
            .collect();
        let has_brown = medium.brown.iter().any(|&b| b > 0.0);
        let (brown_axis, brown_diag) = if has_brown {
            (
                medium
                    .brown
                    .iter()
                    .map(|&d| T::from_f64(f64::from(d)))
                    .collect(),
                medium
                    .brown
                    .iter()
                    .map(|&d| diag_scale(d, &optics.brown))
                    .collect(),
            )
        } else {
            (Vec::new(), Vec::new())
        };
        let mut row_active = vec![false; dims.ny * dims.nz];
        let mut row_span = vec![(0u32, 0u32); dims.ny * dims.nz];
        for z in 0..dims.nz {
            for y in 0..dims.ny {
                let base = dims.index(0, y, z);
                let filled =
                    |x: &usize| medium.green[base + x] > 0.0 || medium.brown_at(base + x) > 0.0;
                let first = (0..dims.nx).find(filled);
                let last = (0..dims.nx).rev().find(filled);
                if let (Some(x0), Some(x1)) = (first, last) {
                    row_active[y + dims.ny * z] = true;
                    row_span[y + dims.ny * z] = (x0 as u32, x1 as u32 + 1);
                }
            }
        }
        let material = |p: &ScatterParams| Material {
            sigma_a: T::from_f64(p.sigma_a),
            sigma_s: T::from_f64(p.sigma_s),
            sigma_t: T::from_f64(p.sigma_t()),
        };
        let mut source_amp = Vec::new();
        let mut source_weights = Vec::new();
        let mut source_rows = vec![false; dims.ny * dims.nz];
        for (k, s) in sources.volume.iter().enumerate() {
            if s.weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
                return Err(SolverError::Config(format!(
                    "volume source {k}: weights must be finite and ≥ 0"
                )));
            }
            let mut amp = vec![T::default(); n];
            for &(site, a) in &s.sites {
                if site >= n || !a.is_finite() || a < 0.0 {
                    return Err(SolverError::Config(format!(
                        "volume source {k}: site {site} amount {a} out of range"
                    )));
                }
                amp[site] += T::from_f64(a);
                source_rows[site / dims.nx] = true;
            }
            source_amp.push(amp);
            source_weights.push(s.weights.map(T::from_f64));
        }
        let total = n * Q;
        Ok(Self {
            dims,
            config: config.clone(),
            post: vec![T::default(); total],
            next: vec![T::default(); total],
            green_axis,
            green_diag,
            brown_axis,
            brown_diag,
            has_brown,
            row_active,
            row_span,
            materials: [material(&optics.green), material(&optics.brown)],
            kernels: [Kernel::new(&optics.green), Kernel::new(&optics.brown)],
            inflow: sources.inflow.map(T::from_f64),
            ground_albedo: sources.ground_albedo,
            ground_flux: vec![0.0; dims.nx * dims.ny],
            ground_mean: 0.0,
            source_amp,
            source_weights,
            source_rows,
            phi: vec![0.0; n],
            phi_prev: vec![0.0; n],
            steps: 0,
            last: EnergyBalance::default(),
        })
    }

    /// Lattice extent.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    fn slot(&self, x: usize, y: usize, z: usize, m: usize) -> usize {
        ((z * Q + m) * self.dims.ny + y) * self.dims.nx + x
    }

    /// The post-collision population m at a site (what streams on the next step).
    pub fn population(&self, x: usize, y: usize, z: usize, m: usize) -> f64 {
        self.post[self.slot(x, y, z, m)].to_f64()
    }

    /// Sets the post-collision population m at a site (initial conditions for pulse tests).
    pub fn set_population(&mut self, x: usize, y: usize, z: usize, m: usize, value: f64) {
        let s = self.slot(x, y, z, m);
        self.post[s] = T::from_f64(value);
    }

    /// ρ = Σ_{m=0..18} of the post-collision populations at a site (LB-SPEC §3).
    pub fn site_mass(&self, x: usize, y: usize, z: usize) -> f64 {
        (0..Q).map(|m| self.population(x, y, z, m)).sum()
    }

    /// Total mass over the lattice, rest slot included.
    pub fn total_mass(&self) -> f64 {
        self.post.iter().map(|v| v.to_f64()).sum()
    }

    /// φ at every site from the last checked step (index [`Dims::index`]).
    pub fn phi(&self) -> &[f64] {
        &self.phi
    }

    /// The energy balance of the last step.
    pub fn energy(&self) -> EnergyBalance {
        self.last
    }

    /// Fills the state with the uncollided boundary field: each inflow direction is marched
    /// through the medium along its lattice line with per-site survival 1 − Σ_c s^c σ_t^c
    /// (LB-SPEC §4.5). Does nothing with periodic axes.
    pub fn warm_start_uncollided(&mut self) {
        if self.config.periodic.iter().any(|&p| p) {
            return;
        }
        let d = self.dims;
        for m in 1..Q {
            if self.inflow[m] == T::default() {
                continue;
            }
            let marched = self.march(m);
            for z in 0..d.nz {
                for y in 0..d.ny {
                    let dst = self.slot(0, y, z, m);
                    let src = d.index(0, y, z);
                    self.post[dst..dst + d.nx].copy_from_slice(&marched[src..src + d.nx]);
                }
            }
        }
    }

    /// The uncollided fluence of the boundary inflow: φ_u(r) = Σ_m |e_m| f_m^u(r), where f^u is the
    /// inflow attenuated along its lattice line without any scattering into it (a σ_s = 0 solve,
    /// LB-SPEC §6 improvement 1). Open faces only; with periodic axes the lines are not marched.
    pub fn uncollided_fluence(&self) -> Vec<f64> {
        let d = self.dims;
        let mut phi = vec![0.0; d.sites()];
        for m in 1..Q {
            if self.inflow[m] == T::default() {
                continue;
            }
            let marched = self.march(m);
            let e = lattice::E[m];
            let l = lattice::length(m);
            for z in 0..d.nz {
                for y in 0..d.ny {
                    for x in 0..d.nx {
                        let src = [
                            x as i64 - i64::from(e[0]),
                            y as i64 - i64::from(e[1]),
                            z as i64 - i64::from(e[2]),
                        ];
                        let inside =
                            (0..3).all(|a| src[a] >= 0 && (src[a] as usize) < d.axis_len(a));
                        let arrival = if inside {
                            marched[d.index(src[0] as usize, src[1] as usize, src[2] as usize)]
                        } else {
                            self.inflow[m]
                        };
                        phi[d.index(x, y, z)] += l * arrival.to_f64();
                    }
                }
            }
        }
        phi
    }

    /// Post-collision populations of direction m after marching its inflow without scattering.
    fn march(&self, m: usize) -> Vec<T> {
        let d = self.dims;
        let inflow = self.inflow[m];
        let mut out = vec![T::default(); d.sites()];
        let e = lattice::E[m];
        let axis = lattice::class(m) == lattice::DirectionClass::Axis;
        let order = |n: usize, step: i32| -> Vec<usize> {
            if step < 0 {
                (0..n).rev().collect()
            } else {
                (0..n).collect()
            }
        };
        let (xs, ys, zs) = (order(d.nx, e[0]), order(d.ny, e[1]), order(d.nz, e[2]));
        for &z in &zs {
            for &y in &ys {
                for &x in &xs {
                    let src = [
                        x as i64 - i64::from(e[0]),
                        y as i64 - i64::from(e[1]),
                        z as i64 - i64::from(e[2]),
                    ];
                    let inside = (0..3).all(|a| src[a] >= 0 && (src[a] as usize) < d.axis_len(a));
                    let arrival = if inside {
                        out[d.index(src[0] as usize, src[1] as usize, src[2] as usize)]
                    } else {
                        inflow
                    };
                    let i = d.index(x, y, z);
                    let mut loss = T::default();
                    let gs = if axis {
                        self.green_axis[i]
                    } else {
                        self.green_diag[i]
                    };
                    loss += gs * self.materials[0].sigma_t;
                    if self.has_brown {
                        let bs = if axis {
                            self.brown_axis[i]
                        } else {
                            self.brown_diag[i]
                        };
                        loss += bs * self.materials[1].sigma_t;
                    }
                    out[i] = arrival - arrival * loss;
                }
            }
        }
        out
    }

    /// Steps until steady state or the cap; reports iterations, the relative change and the
    /// energy balance.
    pub fn run(&mut self) -> SolveReport {
        let mut sweeps = 0;
        if self.config.warm_start && self.steps == 0 {
            if self.sweeps_apply() {
                sweeps = self.sweep_start();
            } else {
                self.warm_start_uncollided();
            }
        }
        let k = self.config.check_interval;
        let mut relative_change = f64::INFINITY;
        let mut converged = false;
        while self.steps < self.config.max_steps {
            let check = (self.steps + 1) % k == 0;
            let (phi_l1, dphi_l1) = self.step_inner(check);
            if check {
                relative_change = if phi_l1 > 0.0 {
                    dphi_l1 / (f64::from(k) * phi_l1)
                } else {
                    0.0
                };
                if relative_change < self.config.tolerance
                    && self.last.residual() < self.config.energy_tolerance
                {
                    converged = true;
                    break;
                }
            }
        }
        if !converged {
            // Make sure φ reflects the final state.
            let (phi_l1, dphi_l1) = self.step_inner(true);
            relative_change = if phi_l1 > 0.0 { dphi_l1 / phi_l1 } else { 0.0 };
        }
        SolveReport {
            steps: self.steps,
            sweeps,
            converged,
            relative_change,
            energy: self.last,
        }
    }

    /// `steps` steps without refreshing φ (what [`Self::run`] does between convergence checks).
    pub fn advance(&mut self, steps: u32) -> EnergyBalance {
        for _ in 0..steps {
            self.step_inner(false);
        }
        self.last
    }

    /// One step; φ is refreshed.
    pub fn step(&mut self) -> EnergyBalance {
        self.step_inner(true);
        self.last
    }

    fn step_inner(&mut self, update_phi: bool) -> (f64, f64) {
        let d = self.dims;
        let plane = Q * d.nx * d.ny;
        let area = d.nx * d.ny;
        let parallel = d.sites() >= 16_384;
        let mut next = std::mem::take(&mut self.next);
        let mut phi = std::mem::take(&mut self.phi);
        if update_phi {
            std::mem::swap(&mut self.phi_prev, &mut phi);
        }
        let ctx = &*self;
        let stats: Vec<PlaneStats> = if parallel {
            next.par_chunks_mut(plane)
                .zip(phi.par_chunks_mut(area))
                .enumerate()
                .map_init(
                    || Scratch::new(d.nx),
                    |scratch, (z, (out, phi_plane))| {
                        ctx.plane(z, out, phi_plane, update_phi, scratch)
                    },
                )
                .collect()
        } else {
            let mut scratch = Scratch::new(d.nx);
            next.chunks_mut(plane)
                .zip(phi.chunks_mut(area))
                .enumerate()
                .map(|(z, (out, phi_plane))| ctx.plane(z, out, phi_plane, update_phi, &mut scratch))
                .collect()
        };
        let mut energy = EnergyBalance::default();
        let (mut phi_l1, mut dphi_l1) = (0.0, 0.0);
        for s in &stats {
            energy.add(&s.energy);
            phi_l1 += s.phi_l1;
            dphi_l1 += s.dphi_l1;
        }
        self.next = std::mem::replace(&mut self.post, next);
        self.phi = phi;
        self.last = energy;
        self.steps += 1;
        if self.ground_albedo > 0.0 && !self.config.periodic[2] {
            self.update_ground();
        }
        (phi_l1, dphi_l1)
    }

    /// Reflected flux per bottom column for the next step's upward inflow.
    fn update_ground(&mut self) {
        let d = self.dims;
        let mut down = vec![0.0; d.nx * d.ny];
        for y in 0..d.ny {
            for x in 0..d.nx {
                for m in 1..Q {
                    if lattice::E[m][2] < 0 {
                        down[x + d.nx * y] += self.post[self.slot(x, y, 0, m)].to_f64();
                    }
                }
            }
        }
        self.set_ground(&down);
    }

    /// The ground's upward flux per bottom column from the downward flux leaving the z = 0 face
    /// there (index x + nx·y), and its mean.
    fn set_ground(&mut self, down: &[f64]) {
        let mut total = 0.0;
        for (g, &v) in self.ground_flux.iter_mut().zip(down) {
            *g = self.ground_albedo * v;
            total += *g;
        }
        self.ground_mean = total / down.len() as f64;
    }

    /// Boundary inflow at site (x, y, z) for direction m whose source r − e_m is outside.
    fn inflow_at(&self, m: usize, x: usize, y: usize, z: usize, below: bool) -> T {
        let base = self.inflow[m];
        if self.ground_albedo == 0.0 || lattice::E[m][2] <= 0 {
            return base;
        }
        let e = lattice::E[m];
        let flux = if below {
            let d = self.dims;
            let sx = (x as i64 - i64::from(e[0])).clamp(0, d.nx as i64 - 1) as usize;
            let sy = (y as i64 - i64::from(e[1])).clamp(0, d.ny as i64 - 1) as usize;
            let _ = z;
            self.ground_flux[sx + d.nx * sy]
        } else {
            self.ground_mean
        };
        base + T::from_f64(flux * W[m] / lattice::length(m) / ground_norm())
    }

    /// Computes output plane z: arrivals, collision, outflow and φ.
    fn plane(
        &self,
        z: usize,
        out: &mut [T],
        phi_plane: &mut [f64],
        update_phi: bool,
        scratch: &mut Scratch<T>,
    ) -> PlaneStats {
        let d = self.dims;
        let nx = d.nx;
        let mut stats = PlaneStats::default();
        let Scratch {
            a,
            b,
            absorbed,
            sum_b,
            s0,
            phi_row,
        } = scratch;
        let periodic = self.config.periodic;
        let wrap = |v: i64, n: usize, p: bool| -> Option<usize> {
            if v >= 0 && (v as usize) < n {
                Some(v as usize)
            } else if p {
                Some(v.rem_euclid(n as i64) as usize)
            } else {
                None
            }
        };
        for y in 0..d.ny {
            let row_index = y + d.ny * z;
            let active = self.row_active[row_index];
            // Gather arrivals: into the scratch row for a collision, or straight into the output
            // where the row has no density and only streams.
            let mut inflow_sum = 0.0;
            for m in 0..Q {
                let e = lattice::E[m];
                let row: &mut [T] = if active {
                    &mut a[m * nx..(m + 1) * nx]
                } else {
                    let dst = (m * d.ny + y) * nx;
                    &mut out[dst..dst + nx]
                };
                let sz = wrap(z as i64 - i64::from(e[2]), d.nz, periodic[2]);
                let sy = wrap(y as i64 - i64::from(e[1]), d.ny, periodic[1]);
                match (sz, sy) {
                    (Some(sz), Some(sy)) => {
                        let src_start = self.slot(0, sy, sz, m);
                        let src = &self.post[src_start..src_start + nx];
                        match e[0] {
                            0 => row.copy_from_slice(src),
                            1 => {
                                row[1..].copy_from_slice(&src[..nx - 1]);
                                row[0] = if periodic[0] {
                                    src[nx - 1]
                                } else {
                                    self.inflow_at(m, 0, y, z, false)
                                };
                                if !periodic[0] {
                                    inflow_sum += row[0].to_f64();
                                }
                            }
                            _ => {
                                row[..nx - 1].copy_from_slice(&src[1..]);
                                row[nx - 1] = if periodic[0] {
                                    src[0]
                                } else {
                                    self.inflow_at(m, nx - 1, y, z, false)
                                };
                                if !periodic[0] {
                                    inflow_sum += row[nx - 1].to_f64();
                                }
                            }
                        }
                    }
                    _ => {
                        let below = sz.is_none() && e[2] > 0;
                        for (x, v) in row.iter_mut().enumerate() {
                            *v = self.inflow_at(m, x, y, z, below);
                            inflow_sum += v.to_f64();
                        }
                    }
                }
            }
            stats.energy.inflow += inflow_sum;
            let site0 = d.index(0, y, z);
            // φ from the arrivals, before the collision.
            if update_phi {
                phi_row.fill(0.0);
                for m in 1..Q {
                    let l = lattice::length(m);
                    let src = if active {
                        &a[m * nx..(m + 1) * nx]
                    } else {
                        let dst = (m * d.ny + y) * nx;
                        &out[dst..dst + nx]
                    };
                    for (p, v) in phi_row.iter_mut().zip(src) {
                        *p += l * v.to_f64();
                    }
                }
                let dst = &mut phi_plane[y * nx..(y + 1) * nx];
                for (o, &p) in dst.iter_mut().zip(phi_row.iter()) {
                    stats.dphi_l1 += (p - *o).abs();
                    stats.phi_l1 += p.abs();
                    *o = p;
                }
            }
            // Collide.
            let mut abs_row = 0.0;
            if active {
                let span = self.row_span[row_index];
                abs_row = self.collide_row(
                    site0,
                    (span.0 as usize, span.1 as usize),
                    a,
                    b,
                    absorbed,
                    sum_b,
                    s0,
                    out,
                    y,
                );
            } else if self.config.mode == AbsorptionMode::Sink {
                out[y * nx..y * nx + nx].fill(T::default());
            }
            stats.energy.absorbed += abs_row;
            // Volume sources.
            if self.source_rows[row_index] {
                for (amp, w) in self.source_amp.iter().zip(&self.source_weights) {
                    let amp = &amp[site0..site0 + nx];
                    for m in 0..Q {
                        if w[m] == T::default() {
                            continue;
                        }
                        let dst = (m * d.ny + y) * nx;
                        for (o, &s) in out[dst..dst + nx].iter_mut().zip(amp) {
                            *o += s * w[m];
                        }
                    }
                    stats.energy.inflow += amp.iter().map(|v| v.to_f64()).sum::<f64>()
                        * w.iter().map(|v| v.to_f64()).sum::<f64>();
                }
            }
            // Outflow: post-collision populations whose next hop leaves an open face.
            for m in 1..Q {
                let e = lattice::E[m];
                let dst = (m * d.ny + y) * nx;
                let row = &out[dst..dst + nx];
                let tz = z as i64 + i64::from(e[2]);
                let ty = y as i64 + i64::from(e[1]);
                let z_out = !periodic[2] && (tz < 0 || tz >= d.nz as i64);
                let y_out = !periodic[1] && (ty < 0 || ty >= d.ny as i64);
                if z_out || y_out {
                    let face = if z_out {
                        if e[2] < 0 {
                            4
                        } else {
                            5
                        }
                    } else if e[1] < 0 {
                        2
                    } else {
                        3
                    };
                    stats.energy.outflow_faces[face] += row.iter().map(|v| v.to_f64()).sum::<f64>();
                } else if e[0] != 0 && !periodic[0] {
                    let (x, face) = if e[0] > 0 { (nx - 1, 1) } else { (0, 0) };
                    stats.energy.outflow_faces[face] += row[x].to_f64();
                }
            }
        }
        stats
    }

    /// Collision of one row of arrivals `a` into the output plane.
    /// Collision of one row of arrivals `a` into the output plane; only the span `x0..x1` holds
    /// density, the rest of the row streams unchanged. Returns the density absorbed (sink mode).
    #[allow(clippy::too_many_arguments)]
    fn collide_row(
        &self,
        site0: usize,
        (x0, x1): (usize, usize),
        a: &[T],
        b: &mut [T],
        absorbed: &mut [T],
        sum_b: &mut [T],
        s0: &mut [T],
        out: &mut [T],
        y: usize,
    ) -> f64 {
        let d = self.dims;
        let nx = d.nx;
        let w = x1 - x0;
        let zero = T::default();
        // post = arrivals, then add the collision terms over the span.
        for m in 0..Q {
            let dst = (m * d.ny + y) * nx;
            out[dst..dst + nx].copy_from_slice(&a[m * nx..(m + 1) * nx]);
        }
        let absorbed = &mut absorbed[..w];
        let sum_b = &mut sum_b[..w];
        let s0 = &mut s0[..w];
        absorbed.fill(zero);
        let span = site0 + x0..site0 + x1;
        let classes: [(&[T], &[T]); 2] = [
            (
                &self.green_axis[span.clone()],
                &self.green_diag[span.clone()],
            ),
            if self.has_brown {
                (
                    &self.brown_axis[span.clone()],
                    &self.brown_diag[span.clone()],
                )
            } else {
                (&[], &[])
            },
        ];
        let arow = |m: usize| &a[m * nx + x0..m * nx + x1];
        let orow = |m: usize| (m * d.ny + y) * nx + x0;
        for (c, (s_axis, s_diag)) in classes.iter().enumerate() {
            if s_axis.is_empty() || s_axis.iter().all(|&v| v == zero) {
                continue;
            }
            let mat = self.materials[c];
            if mat.sigma_t == zero {
                continue;
            }
            // b_j = s_j a_j
            for m in 1..Q {
                let s = if m <= 6 { s_axis } else { s_diag };
                for ((dst, &sv), &av) in b[m * nx..m * nx + w].iter_mut().zip(s.iter()).zip(arow(m))
                {
                    *dst = sv * av;
                }
            }
            // Out-scatter and absorption: post_i -= σ_t b_i; absorbed += σ_a Σ b.
            sum_b.fill(zero);
            for m in 1..Q {
                let o0 = orow(m);
                let bm = &b[m * nx..m * nx + w];
                for ((o, &bv), sb) in out[o0..o0 + w].iter_mut().zip(bm).zip(sum_b.iter_mut()) {
                    *o -= mat.sigma_t * bv;
                    *sb += bv;
                }
            }
            for (ab, &sb) in absorbed.iter_mut().zip(sum_b.iter()) {
                *ab += mat.sigma_a * sb;
            }
            // In-scatter.
            match &self.kernels[c] {
                Kernel::None => {}
                Kernel::Isotropic => {
                    for m in 1..Q {
                        let f = mat.sigma_s * T::from_f64(W[m]);
                        let o0 = orow(m);
                        for (o, &sb) in out[o0..o0 + w].iter_mut().zip(sum_b.iter()) {
                            *o += f * sb;
                        }
                    }
                }
                Kernel::BounceBack | Kernel::Forward => {
                    let bounce = matches!(self.kernels[c], Kernel::BounceBack);
                    for m in 1..Q {
                        let src = if bounce { lattice::OPPOSITE[m] } else { m };
                        let o0 = orow(m);
                        for (o, &bv) in out[o0..o0 + w].iter_mut().zip(&b[src * nx..src * nx + w]) {
                            *o += mat.sigma_s * bv;
                        }
                    }
                }
                Kernel::Dense(k) => {
                    for i in 1..Q {
                        let o0 = orow(i);
                        let o = &mut out[o0..o0 + w];
                        let krow = &k.k[(i - 1) * (Q - 1)..i * (Q - 1)];
                        for j in 1..Q {
                            let kij = krow[j - 1];
                            for (ov, &bv) in o.iter_mut().zip(&b[j * nx..j * nx + w]) {
                                *ov += kij * bv;
                            }
                        }
                    }
                }
            }
        }
        // Rest slot.
        let dst0 = y * nx;
        match self.config.mode {
            AbsorptionMode::Sink => {
                out[dst0..dst0 + nx].fill(zero);
                out[dst0 + x0..dst0 + x1].copy_from_slice(absorbed);
                absorbed.iter().map(|v| v.to_f64()).sum()
            }
            AbsorptionMode::Reemit => {
                // s0 = d_green + d_brown drains f_0 and re-emits it with weights w_i.
                let g = &self.green_axis[span.clone()];
                for (k, sv) in s0.iter_mut().enumerate() {
                    *sv = if self.has_brown {
                        g[k] + self.brown_axis[site0 + x0 + k]
                    } else {
                        g[k]
                    };
                }
                let a0 = arow(0);
                for m in 1..Q {
                    let wm = T::from_f64(W[m]);
                    let o0 = orow(m);
                    for ((o, &sv), &av) in out[o0..o0 + w].iter_mut().zip(s0.iter()).zip(a0) {
                        *o += wm * sv * av;
                    }
                }
                for k in 0..w {
                    out[dst0 + x0 + k] = a0[k] - s0[k] * a0[k] + absorbed[k];
                }
                0.0
            }
        }
    }
}
