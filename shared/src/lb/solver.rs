//! The CPU reference solver of lb-model §2 and §4: populations on an nx × ny × nz D3Q19 lattice,
//! one colour channel per solve, the fused pull-stream-collide step, vacuum/periodic faces,
//! uniform boundary inflow (sky, sun beams), a Lambertian ground under the z = 0 face, volume
//! sources, absorption in `reemit` or `sink` mode, the per-direction extinction option, the warm
//! start (§4.5: transport sweeps in `sink` mode with open faces, submodule `sweep`, else the
//! uncollided field), steady-state detection (§4.6) and the energy balance (in, out per face,
//! absorbed).
//!
//! Layout and step. The stored state is the *post-collision* population of every site, laid out
//! `[z][m][y][x]` (x fastest), double-buffered. One step computes, for every site r, the arrivals
//! f_m(r) = post_m(r − e_m) (or the boundary inflow where r − e_m is outside an open face, lb-model
//! §4 "inflow written into B_i after streaming"), then collides them locally:
//!
//! ```text
//! post_i = f_i + Σ_c Σ_j Ω^c_ij s^c_j f_j        c ∈ {green, brown},  s^c_j the site's scale
//! ```
//!
//! where s^c_j = d_c(r) in the faithful per-step form (lb-model §5, A = I + dΩ) and, with
//! [`Extinction::PerDirection`], s^c_j = (1 − (1 − d_c σ_t^c)^{|e_j|})/σ_t^c, so that a diagonal
//! crossing, √2 longer, attenuates like exp(−κ√2λ) (lb-model §2.6). Scaling whole columns keeps every
//! column sum at zero, so mass is conserved exactly in `reemit` mode. The collision is applied from
//! direction classes ([`ScatterKernel`]) rather than a dense 19×19 product, all x of a row at once,
//! and rows without density only stream. Planes run in parallel (rayon) on large lattices; the
//! result does not depend on the thread count.
//!
//! Fluence. The reported scalar is φ = Σ_{m≥1} |e_m| f_m: a population is energy per site, moving
//! |e_m| sites per step, so this is ∫ L dω in the units of the inflow flux. It makes a collimated
//! beam of irradiance E give φ = E whichever lattice direction carries it (lb-model §6 suggests Σ f_m,
//! which would make the renderer's light jump by √2 as the sun moves between diagonal and axis
//! bins). In `sink` mode f_0 only records the last step's absorption and is not light.

//!
//! Where things are: [`problem`] holds what a solve is given and reports (dims, medium, optics,
//! sources, config, [`validate`]); this file holds the solver state, its setup and the run loop;
//! `step` is one pull-stream-collide step, `kernel` the collision kernels, `sweep` the
//! transport-sweep start.

use super::lattice::{self, Q};
use super::optics::ScatterParams;

mod kernel;
mod problem;
mod step;
mod sweep;

use kernel::{Kernel, Material};
pub use problem::{
    validate_inputs, ChannelOptics, Dims, EnergyBalance, Extinction, Medium, Real, SolveReport,
    SolverConfig, SolverError, Sources, VolumeSource,
};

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
    /// `lattice::ground_weights()`, the ground's re-emission per direction.
    ground_weight: [f64; Q],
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

impl<T: Real> Solver<T> {
    /// Sets up a solve; the state starts at zero (or warm, see [`SolverConfig::warm_start`], once
    /// [`Solver::run`] is called).
    pub fn new(
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
    ) -> Result<Self, SolverError> {
        validate_inputs(medium, optics, sources, config)?;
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
        for s in &sources.volume {
            let mut amp = vec![T::default(); n];
            for &(site, a) in &s.sites {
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
            ground_weight: lattice::ground_weights(),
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

    /// ρ = Σ_{m=0..18} of the post-collision populations at a site (lb-model §3).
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
    /// (lb-model §4.5). Does nothing with periodic axes.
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
    /// lb-model §6 improvement 1). Open faces only; with periodic axes the lines are not marched.
    pub fn uncollided_fluence(&self) -> Vec<f64> {
        let mut phi = vec![0.0; self.dims.sites()];
        for m in 1..Q {
            if self.inflow[m] == T::default() {
                continue;
            }
            let l = lattice::length(m);
            for (p, a) in phi.iter_mut().zip(self.uncollided_arrivals(m)) {
                *p += l * a;
            }
        }
        phi
    }

    /// The uncollided arrivals of direction m at every site (index [`Dims::index`]): the boundary
    /// inflow of m attenuated along its lattice line without any scattering into it. Open faces
    /// only (with periodic axes the lines are not marched); the ground's re-emission is not part
    /// of it.
    pub fn uncollided_arrivals(&self, m: usize) -> Vec<f64> {
        let d = self.dims;
        let marched = self.march(m);
        let mut out = vec![0.0; d.sites()];
        for z in 0..d.nz {
            for y in 0..d.ny {
                for x in 0..d.nx {
                    out[d.index(x, y, z)] = match self.source_site(x, y, z, m, false) {
                        Some(src) => marched[src].to_f64(),
                        None => self.inflow[m].to_f64(),
                    };
                }
            }
        }
        out
    }

    /// The arrivals f_m(r) of direction m at every site (index [`Dims::index`]) in the current
    /// state: what the next collision at r sees, the post-collision population of r − e_m or,
    /// where r − e_m lies outside an open face, the boundary inflow (sky, sun and the ground's
    /// re-emission). φ is Σ_m |e_m| f_m of these (lb-model §6); direction-resolved quantities
    /// such as the irradiance on a surface facing an axis are sums over a subset of them.
    pub fn arrivals(&self, m: usize) -> Vec<f64> {
        let d = self.dims;
        let mut out = vec![0.0; d.sites()];
        for z in 0..d.nz {
            for y in 0..d.ny {
                for x in 0..d.nx {
                    out[d.index(x, y, z)] = match self.source_site(x, y, z, m, true) {
                        Some(src) => {
                            let (sx, sy, sz) =
                                (src % d.nx, (src / d.nx) % d.ny, src / (d.nx * d.ny));
                            self.population(sx, sy, sz, m)
                        }
                        None => {
                            let below = z as i64 - i64::from(lattice::E[m][2]) < 0;
                            self.inflow_at(m, x, y, z, below).to_f64()
                        }
                    };
                }
            }
        }
        out
    }

    /// The site r − e_m that direction m's arrival at r streams from (wrapped on periodic axes
    /// when `wrap`), or `None` where it lies outside the lattice.
    fn source_site(&self, x: usize, y: usize, z: usize, m: usize, wrap: bool) -> Option<usize> {
        let d = self.dims;
        let e = lattice::E[m];
        let mut src = [0usize; 3];
        for (a, (c, step)) in [x, y, z].into_iter().zip(e).enumerate() {
            let n = d.axis_len(a) as i64;
            let mut s = c as i64 - i64::from(step);
            if wrap && self.config.periodic[a] {
                s = s.rem_euclid(n);
            }
            if s < 0 || s >= n {
                return None;
            }
            src[a] = s as usize;
        }
        Some(d.index(src[0], src[1], src[2]))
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
            let check = (self.steps + 1).is_multiple_of(k);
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
}
