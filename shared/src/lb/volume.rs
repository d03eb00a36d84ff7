//! The standalone solve on a density volume (`sylva lb --density`), so the lattice can be checked
//! against a volumetric path tracer on the same medium, and the mapping of physical extinction
//! to the per-step probabilities of lb-model §1.4.
//!
//! Conventions. The medium fills the unit cube; the density d[ix, iy, iz] ∈ [0, 1] is sampled at
//! cell centres of an n³ grid (cubic cells: nx = ny = nz = n), z is up. The extinction
//! coefficient is κ = σ_t,max · d per unit of cube edge; the single-scattering albedo ω^X is per
//! channel, the HG asymmetry g shared. The lattice sites are the cell centres, λ = 1/n.
//!
//! Mapping to the terms of docs/lb-model.md. Every site gets σ_a^X = 1 − ω^X, σ_s^X = ω^X (σ_t = 1) and the site
//! density
//!
//! ```text
//! d_LB(r) = 1 − exp(−κ(r) λ)
//! ```
//!
//! so that a population crossing one cell along an axis interacts with exactly the Beer–Lambert
//! probability of a path of length λ. With the per-direction extinction option (the default
//! here) a diagonal step interacts with 1 − (1 − d_LB)^√2 = 1 − exp(−κ√2λ), so every one of the
//! 18 directions attenuates exactly per unit length (lb-model §2.6, §10 T8). Of an interaction,
//! the fraction ω is scattered with the lattice HG kernel of §2.4, the rest absorbed (`sink`) or
//! parked and re-emitted (`reemit`). In the diffusion limit this lattice diffuses 1.5× faster
//! than physical light at the same κ (lb-model §3, "physical calibration": σ_t ≈ 1.5 κ′λ would
//! match D instead); this mapping chooses the exact uncollided transport, which is what dominates
//! a sparse canopy, over the diffusion constant of optically thick media.
//!
//! Sources. A uniform sky radiance L enters every open face with f_m = 4π w_m L/|e_m| (full
//! sphere, or the upper hemisphere with half weight on horizontal directions); the sun
//! (irradiance E on a plane normal to the beam, travelling along `sun_dir`) enters as
//! (a) the nearest lattice direction, (b) the split over 2–3 directions, or (c, the default) the
//! first-collision source: the uncollided beam E·exp(−τ) is traced exactly along `sun_dir`
//! through the voxels (Amanatides–Woo), each cell removes I_u(centre)·2 sinh(κλ/2) (exact for an
//! axis-aligned beam crossing the cell), and ω of that is injected into the lattice with the HG
//! lobe around the true direction (lb-model §4.3); the rest is absorbed (`sink`) or, in
//! `reemit`, injected isotropically with the weights w_m, as the rest slot would re-emit it. The
//! output φ = ∫ L dω at the cell centres is the lattice fluence Σ |e_m| f_m plus, for (c), the
//! uncollided sun fluence at the centre.

use std::time::Instant;

use rayon::prelude::*;

use super::boundary::{self, SkyMode};
use super::lattice::{self, Q};
use super::optics::{self, AbsorptionMode, ScatterParams};
use super::solver::{
    ChannelOptics, Dims, EnergyBalance, Extinction, Medium, SolveReport, Solver, SolverConfig,
    Sources, VolumeSource,
};
use super::sun::SunForm;

/// A density-volume problem.
#[derive(Clone, Debug, PartialEq)]
pub struct VolumeProblem {
    /// Cells per axis.
    pub n: usize,
    /// Density per cell in lattice order (index ix + n(iy + n iz)), each in [0, 1].
    pub density: Vec<f64>,
    /// Extinction at d = 1 per unit of cube edge, ≥ 0.
    pub sigma_t_max: f64,
    /// Single-scattering albedo per channel, each in [0, 1].
    pub albedo: [f64; 3],
    /// HG asymmetry, in [−1, 1].
    pub g: f64,
    /// Direction in which sunlight travels (normalised here; must be non-zero).
    pub sun_dir: [f64; 3],
    /// Sun irradiance on a plane normal to the beam, ≥ 0.
    pub sun_irradiance: f64,
    /// Uniform sky radiance, ≥ 0.
    pub sky_radiance: f64,
    /// Sphere or upper hemisphere.
    pub sky_mode: SkyMode,
    /// Sink (default) or reemit.
    pub mode: AbsorptionMode,
    /// Sun form; default first-collision.
    pub sun_form: SunForm,
    /// Extinction form; default per-direction.
    pub extinction: Extinction,
    /// Step cap.
    pub max_steps: u32,
    /// Steady-state tolerance (relative change of φ per step).
    pub tolerance: f64,
}

impl VolumeProblem {
    /// A problem with the documented defaults for everything but the medium.
    pub fn new(n: usize, density: Vec<f64>) -> Self {
        Self {
            n,
            density,
            sigma_t_max: 1.0,
            albedo: [0.5; 3],
            g: 0.0,
            sun_dir: [0.0, 0.0, -1.0],
            sun_irradiance: 1.0,
            sky_radiance: 0.0,
            sky_mode: SkyMode::Sphere,
            mode: AbsorptionMode::Sink,
            sun_form: SunForm::FirstCollision,
            extinction: Extinction::PerDirection,
            max_steps: 20_000,
            tolerance: 1e-6,
        }
    }
}

/// What is wrong with a problem.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct VolumeError(pub String);

/// One channel's result.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ChannelResult {
    /// Steps, convergence, residual.
    pub report: SolveReport,
    /// Energy per unit time in the units of irradiance × (cube face area): lattice inflow
    /// (sky, plus the sun's first-collision removal), outflow and absorption (including the
    /// first-collision absorption in sink mode; reemit mode absorbs nothing).
    pub energy: EnergyBalance,
    /// Wall time, seconds.
    pub wall_s: f64,
}

/// The solution: φ per channel at the cell centres.
#[derive(Clone, Debug)]
pub struct VolumeSolution {
    /// Cells per axis.
    pub n: usize,
    /// φ per channel, lattice order.
    pub phi: [Vec<f64>; 3],
    /// Per channel.
    pub channels: Vec<ChannelResult>,
    /// Sun power entering the cube: E × (|d_x| + |d_y| + |d_z|).
    pub sun_power_in: f64,
    /// Sun power removed from the beam by first collisions (first-collision form only).
    pub sun_first_collision_power: f64,
    /// Total wall time, seconds.
    pub wall_s: f64,
}

impl VolumeProblem {
    /// Checks every input; the message names the option.
    pub fn validate(&self) -> Result<[f64; 3], VolumeError> {
        let err = |m: String| Err(VolumeError(m));
        if self.n == 0 || self.density.len() != self.n * self.n * self.n {
            return err(format!(
                "density: {} values for a {0}³ grid",
                self.density.len()
            ));
        }
        if let Some((i, v)) = self
            .density
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            return err(format!(
                "density: value {v} at flat index {i} is not a finite number"
            ));
        }
        if let Some((i, v)) = self
            .density
            .iter()
            .enumerate()
            .find(|(_, v)| !(0.0..=1.0).contains(*v))
        {
            return err(format!(
                "density: value {v} at flat index {i} is outside [0, 1]"
            ));
        }
        if !(self.sigma_t_max.is_finite() && self.sigma_t_max >= 0.0) {
            return err(format!(
                "--sigma-t-max: {} must be a finite number ≥ 0",
                self.sigma_t_max
            ));
        }
        for (c, a) in self.albedo.iter().enumerate() {
            if !(a.is_finite() && (0.0..=1.0).contains(a)) {
                return err(format!(
                    "--albedo: channel {c} is {a}; each must be in [0, 1]"
                ));
            }
        }
        if !(self.g.is_finite() && (-1.0..=1.0).contains(&self.g)) {
            return err(format!("--g: {} must be in [-1, 1]", self.g));
        }
        let len = self.sun_dir.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(len.is_finite() && len > 1e-12) {
            return err(format!(
                "--sun-dir: {:?} must be a finite non-zero vector",
                self.sun_dir
            ));
        }
        if !(self.sun_irradiance.is_finite() && self.sun_irradiance >= 0.0) {
            return err(format!(
                "--sun-irradiance: {} must be a finite number ≥ 0",
                self.sun_irradiance
            ));
        }
        if !(self.sky_radiance.is_finite() && self.sky_radiance >= 0.0) {
            return err(format!(
                "--sky: {} must be a finite number ≥ 0",
                self.sky_radiance
            ));
        }
        if self.max_steps == 0 || !(self.tolerance > 0.0 && self.tolerance < 1.0) {
            return err("--max-steps must be ≥ 1 and --tolerance in (0, 1)".into());
        }
        Ok(self.sun_dir.map(|v| v / len))
    }
}

/// Solves a density-volume problem (all three channels).
pub fn solve_volume(p: &VolumeProblem) -> Result<VolumeSolution, VolumeError> {
    let travel = p.validate()?;
    let start = Instant::now();
    let n = p.n;
    let dims = Dims::cube(n);
    let lambda = 1.0 / n as f64;
    let kappa_lat: Vec<f64> = p
        .density
        .iter()
        .map(|d| p.sigma_t_max * d * lambda)
        .collect();
    let medium = Medium {
        dims,
        green: kappa_lat
            .iter()
            .map(|k| (1.0 - (-k).exp()) as f32)
            .collect(),
        brown: Vec::new(),
    };
    let sky = boundary::sky_inflow(p.sky_radiance, p.sky_mode);
    let sun_power_in = p.sun_irradiance * travel.iter().map(|v| v.abs()).sum::<f64>();
    let (inflow, uncollided, removed) = match p.sun_form {
        SunForm::FirstCollision => {
            let tau = optical_depth_to_sun(n, &kappa_lat, travel);
            let unc: Vec<f64> = tau.iter().map(|t| p.sun_irradiance * (-t).exp()).collect();
            let removed: Vec<f64> = unc
                .iter()
                .zip(&kappa_lat)
                .map(|(i, k)| i * 2.0 * (0.5 * k).sinh())
                .collect();
            (sky, Some(unc), Some(removed))
        }
        form => (
            boundary::add(sky, boundary::sun_inflow(form, travel, p.sun_irradiance)),
            None,
            None,
        ),
    };
    let config = SolverConfig {
        mode: p.mode,
        extinction: p.extinction,
        periodic: [false; 3],
        max_steps: p.max_steps,
        tolerance: p.tolerance,
        energy_tolerance: 1e-4,
        check_interval: 10,
        warm_start: true,
        ..SolverConfig::default()
    };
    let q = optics::phase_for_direction(p.g, travel);
    let mut phi: [Vec<f64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    let mut channels = Vec::new();
    let area = lambda * lambda;
    for c in 0..3 {
        let t0 = Instant::now();
        let albedo = p.albedo[c];
        let params = ScatterParams {
            sigma_a: 1.0 - albedo,
            sigma_s: albedo,
            g: p.g,
        };
        let mut sources = Sources {
            inflow,
            ground_albedo: 0.0,
            volume: Vec::new(),
        };
        let first = removed
            .as_ref()
            .map(|r| first_collision_sources(r, albedo, q, p.mode));
        let first_absorbed = first.as_ref().map_or(0.0, |f| f.absorbed);
        if let Some(f) = first {
            sources.volume.extend(f.sources);
        }
        let mut solver =
            Solver::<f32>::new(&medium, &ChannelOptics::single(params), &sources, &config)
                .map_err(|e| VolumeError(e.to_string()))?;
        let report = solver.run();
        let mut field = solver.phi().to_vec();
        if let Some(unc) = &uncollided {
            for (f, u) in field.iter_mut().zip(unc) {
                *f += u;
            }
        }
        phi[c] = field;
        let e = report.energy;
        let energy = EnergyBalance {
            inflow: (e.inflow + first_absorbed) * area,
            outflow_faces: e.outflow_faces.map(|v| v * area),
            absorbed: (e.absorbed + first_absorbed) * area,
        };
        channels.push(ChannelResult {
            report,
            energy,
            wall_s: t0.elapsed().as_secs_f64(),
        });
    }
    let sun_first_collision_power = removed.map(|r| r.iter().sum::<f64>() * area).unwrap_or(0.0);
    Ok(VolumeSolution {
        n,
        phi,
        channels,
        sun_power_in,
        sun_first_collision_power,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// The lattice side of a first collision: what enters the lattice, and what is absorbed outside it.
struct FirstCollision {
    /// Volume sources: the scattered share with the HG lobe, and in reemit mode the absorbed
    /// share with the isotropic weights w_m.
    sources: Vec<VolumeSource>,
    /// Absorbed per step outside the lattice (sink mode: (1 − ω) of the removal; reemit: 0).
    absorbed: f64,
}

/// Splits each cell's first-collision removal `removed` (per step, population units) into the
/// scattered share ω·removed, injected with the lobe `lobe` around the sun direction, and the
/// absorbed share (1 − ω)·removed. In sink mode the absorbed share leaves the system; in reemit
/// mode the lattice would park it in f_0 and re-emit it isotropically (Ω_i0 = w_i, lb-model §2.6),
/// so it is injected with the weights w_m: in steady state the same light as parking it, without
/// the wait for f_0 to fill at thin sites.
fn first_collision_sources(
    removed: &[f64],
    albedo: f64,
    lobe: [f64; Q],
    mode: AbsorptionMode,
) -> FirstCollision {
    let share = |fraction: f64| -> Vec<(usize, f64)> {
        removed
            .iter()
            .enumerate()
            .filter(|(_, r)| **r > 0.0)
            .map(|(i, r)| (i, fraction * r))
            .collect()
    };
    let total: f64 = removed.iter().sum();
    let mut sources = Vec::new();
    if albedo > 0.0 {
        sources.push(VolumeSource {
            sites: share(albedo),
            weights: lobe,
        });
    }
    let absorbed_share = 1.0 - albedo;
    let absorbed = match mode {
        AbsorptionMode::Sink => absorbed_share * total,
        AbsorptionMode::Reemit => {
            if absorbed_share > 0.0 {
                sources.push(VolumeSource {
                    sites: share(absorbed_share),
                    weights: lattice::W,
                });
            }
            0.0
        }
    };
    FirstCollision { sources, absorbed }
}

/// Optical depth from every cell centre to the cube boundary along −travel, exact for voxels of
/// constant extinction (`kappa_lat` per lattice length), by Amanatides–Woo traversal.
pub fn optical_depth_to_sun(n: usize, kappa_lat: &[f64], travel: [f64; 3]) -> Vec<f64> {
    let dims = Dims::cube(n);
    let s = travel.map(|v| -v);
    let mut tau = vec![0.0; dims.sites()];
    tau.par_chunks_mut(n * n)
        .enumerate()
        .for_each(|(z, plane)| {
            for y in 0..n {
                for x in 0..n {
                    let mut cell = [x as i64, y as i64, z as i64];
                    let pos = [x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5];
                    let mut step = [0i64; 3];
                    let mut t_max = [f64::INFINITY; 3];
                    let mut t_delta = [f64::INFINITY; 3];
                    for a in 0..3 {
                        if s[a] > 0.0 {
                            step[a] = 1;
                            t_max[a] = (cell[a] as f64 + 1.0 - pos[a]) / s[a];
                            t_delta[a] = 1.0 / s[a];
                        } else if s[a] < 0.0 {
                            step[a] = -1;
                            t_max[a] = (cell[a] as f64 - pos[a]) / s[a];
                            t_delta[a] = -1.0 / s[a];
                        }
                    }
                    let mut t = 0.0;
                    let mut sum = 0.0;
                    loop {
                        let a = if t_max[0] <= t_max[1] && t_max[0] <= t_max[2] {
                            0
                        } else if t_max[1] <= t_max[2] {
                            1
                        } else {
                            2
                        };
                        let k = kappa_lat
                            [dims.index(cell[0] as usize, cell[1] as usize, cell[2] as usize)];
                        sum += k * (t_max[a] - t);
                        t = t_max[a];
                        cell[a] += step[a];
                        if cell[a] < 0 || cell[a] >= n as i64 {
                            break;
                        }
                        t_max[a] += t_delta[a];
                    }
                    plane[x + n * y] = sum;
                }
            }
        });
    tau
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_volume_gives_free_space_fluence_for_every_source() {
        let n = 10;
        for form in [SunForm::Nearest, SunForm::Split, SunForm::FirstCollision] {
            let mut p = VolumeProblem::new(n, vec![0.0; n * n * n]);
            p.sun_form = form;
            p.sun_dir = [0.3, -0.5, -0.8];
            p.sun_irradiance = 2.0;
            p.sky_radiance = 0.25;
            let s = solve_volume(&p).expect("valid");
            // The split beam is normalised to carry exactly the flux vector E·d, so its fluence
            // is Σ F_i ≥ E (the quadrature's price); the other forms give exactly E.
            let travel = p.validate().expect("valid");
            let sun_fluence: f64 = match form {
                SunForm::Split => super::super::sun::beam_fluxes(form, travel, 2.0)
                    .iter()
                    .map(|f| f.1)
                    .sum(),
                _ => 2.0,
            };
            let want = sun_fluence + 4.0 * std::f64::consts::PI * 0.25;
            for c in 0..3 {
                for &v in &s.phi[c] {
                    assert!(
                        (v - want).abs() < 1e-5 * want,
                        "{form:?}: φ = {v}, want {want}"
                    );
                }
            }
            assert!((s.sun_power_in - 2.0 * 1.6 / 0.98f64.sqrt()).abs() < 1e-12);
        }
    }

    #[test]
    fn uncollided_sun_follows_beer_lambert_along_an_oblique_ray() {
        let n = 16;
        let travel = [0.0, -0.6, -0.8];
        let tau = optical_depth_to_sun(n, &vec![3.0 / n as f64; n * n * n], travel);
        // Towards the sun from cell centre (x, 12, 3): the top face is (16 − 3.5)/0.8 = 15.625
        // lattice units away, the y = 16 face only (16 − 12.5)/0.6 = 5.833, so that one is hit.
        let d = Dims::cube(n);
        let want = 3.0 / n as f64 * (16.0 - 12.5) / 0.6;
        assert!((tau[d.index(4, 12, 3)] - want).abs() < 1e-9);
        // And through a medium with holes: only the filled cells count.
        let mut kappa = vec![0.0; n * n * n];
        for z in 0..n {
            kappa[d.index(7, 7, z)] = 0.5;
        }
        let tau = optical_depth_to_sun(n, &kappa, [0.0, 0.0, -1.0]);
        assert!((tau[d.index(7, 7, 2)] - 0.5 * 13.5).abs() < 1e-12);
        assert_eq!(tau[d.index(6, 7, 2)], 0.0);
    }

    #[test]
    fn first_collision_energy_balances() {
        let n = 12;
        let density: Vec<f64> = (0..n * n * n)
            .map(|i| ((i * 37) % 11) as f64 / 10.0)
            .collect();
        let mut p = VolumeProblem::new(n, density);
        p.sigma_t_max = 8.0;
        p.albedo = [0.9, 0.5, 0.1];
        p.g = 0.4;
        p.sun_dir = [0.2, 0.3, -0.9];
        p.sky_radiance = 0.1;
        let s = solve_volume(&p).expect("valid");
        for ch in &s.channels {
            assert!(ch.report.converged, "{:?}", ch.report);
            assert!(ch.energy.residual() < 1e-4, "{:?}", ch.energy);
        }
        assert!(s.sun_first_collision_power > 0.0 && s.sun_first_collision_power < s.sun_power_in);
        // Higher albedo, more light.
        let mean = |c: usize| s.phi[c].iter().sum::<f64>();
        assert!(mean(0) > mean(1) && mean(1) > mean(2));
    }

    #[test]
    fn bad_inputs_are_rejected_with_the_option_named() {
        let n = 4;
        let ok = VolumeProblem::new(n, vec![0.5; 64]);
        assert!(ok.validate().is_ok());
        let cases: Vec<(VolumeProblem, &str)> = vec![
            (
                VolumeProblem {
                    density: vec![0.5; 63],
                    ..ok.clone()
                },
                "density",
            ),
            (
                VolumeProblem {
                    density: {
                        let mut d = vec![0.5; 64];
                        d[7] = f64::NAN;
                        d
                    },
                    ..ok.clone()
                },
                "not a finite",
            ),
            (
                VolumeProblem {
                    density: {
                        let mut d = vec![0.5; 64];
                        d[9] = 1.5;
                        d
                    },
                    ..ok.clone()
                },
                "outside [0, 1]",
            ),
            (
                VolumeProblem {
                    sun_dir: [0.0; 3],
                    ..ok.clone()
                },
                "--sun-dir",
            ),
            (
                VolumeProblem {
                    albedo: [0.5, 1.2, 0.5],
                    ..ok.clone()
                },
                "--albedo",
            ),
            (
                VolumeProblem {
                    g: 1.5,
                    ..ok.clone()
                },
                "--g",
            ),
            (
                VolumeProblem {
                    sigma_t_max: -1.0,
                    ..ok.clone()
                },
                "--sigma-t-max",
            ),
        ];
        for (p, needle) in cases {
            let e = p.validate().expect_err("invalid").to_string();
            assert!(e.contains(needle), "{e:?} should mention {needle:?}");
        }
    }

    /// A 12³ patchy medium under a vertical first-collision sun, no sky: vertical so that the
    /// first-collision removal of a column telescopes to exactly E(1 − e^{−τ}) and
    /// `sun_first_collision_power` is exactly what the beam loses.
    fn patchy_first_collision_problem(mode: AbsorptionMode, g: f64) -> VolumeProblem {
        let n = 12;
        let density: Vec<f64> = (0..n * n * n)
            .map(|i| ((i * 37) % 11) as f64 / 10.0)
            .collect();
        let mut p = VolumeProblem::new(n, density);
        p.sigma_t_max = 6.0;
        p.albedo = [0.9, 0.5, 0.1];
        p.g = g;
        p.sun_dir = [0.0, 0.0, -1.0];
        p.sky_radiance = 0.0;
        p.mode = mode;
        p
    }

    #[test]
    fn reemit_first_collision_sun_absorbs_nothing_and_all_sun_power_leaves() {
        let p = patchy_first_collision_problem(AbsorptionMode::Reemit, 0.4);
        let s = solve_volume(&p).expect("valid");
        let removed = s.sun_first_collision_power;
        assert!(removed > 0.1 * s.sun_power_in, "removed {removed}");
        for (c, ch) in s.channels.iter().enumerate() {
            assert!(ch.report.converged, "channel {c}: {:?}", ch.report);
            // Reemit conserves mass: the whole first-collision removal enters the lattice, none of
            // it is absorbed, and it all leaves through the faces (energy tolerance 1e-4 at
            // convergence; 1e-3 allows for the f32 populations).
            assert_eq!(ch.energy.absorbed, 0.0, "channel {c}: {:?}", ch.energy);
            assert!(
                (ch.energy.inflow - removed).abs() < 1e-6 * removed,
                "channel {c}: inflow {} vs removal {removed}",
                ch.energy.inflow
            );
            assert!(
                (ch.energy.outflow() - ch.energy.inflow).abs() < 1e-3 * ch.energy.inflow,
                "channel {c}: outflow {} vs inflow {}",
                ch.energy.outflow(),
                ch.energy.inflow
            );
            // With the uncollided beam that leaves the bottom, the cube returns the sun's power.
            let leaving = ch.energy.outflow() + (s.sun_power_in - removed);
            assert!(
                (leaving - s.sun_power_in).abs() < 1e-3 * s.sun_power_in,
                "channel {c}: {leaving} leaves, {} enters",
                s.sun_power_in
            );
        }
    }

    #[test]
    fn reemit_first_collision_field_does_not_depend_on_albedo_for_isotropic_scattering() {
        // lb-model §2.6, §10 T14: in reemit mode with g = 0 at σ_t = 1 the steady state does not
        // depend on σ_a; the first-collision source must not break that (the re-emitted share of
        // the first collision enters with w_m, the scattered share with the g = 0 lobe = w_m).
        let p = patchy_first_collision_problem(AbsorptionMode::Reemit, 0.0);
        let s = solve_volume(&p).expect("valid");
        let total = |c: usize| s.phi[c].iter().sum::<f64>();
        for c in 1..3 {
            let worst = s.phi[0]
                .iter()
                .zip(&s.phi[c])
                .map(|(a, b)| (a - b).abs() / a.max(1e-12))
                .fold(0.0, f64::max);
            assert!(
                worst < 2e-3,
                "channel {c} (albedo {}) differs from channel 0 (albedo {}) by {worst} at worst; \
                 totals {} vs {}",
                p.albedo[c],
                p.albedo[0],
                total(c),
                total(0)
            );
        }
    }

    #[test]
    fn sink_first_collision_injects_the_scattered_share_and_books_the_rest_absorbed() {
        let p = patchy_first_collision_problem(AbsorptionMode::Sink, 0.4);
        let s = solve_volume(&p).expect("valid");
        // The same lattice solve set up by hand: ω·removed per cell with the HG lobe around the
        // sun, nothing else; (1 − ω)·removed is absorbed outside the lattice.
        let n = p.n;
        let lambda = 1.0 / n as f64;
        let kappa: Vec<f64> = p
            .density
            .iter()
            .map(|d| p.sigma_t_max * d * lambda)
            .collect();
        let travel = [0.0, 0.0, -1.0];
        let tau = optical_depth_to_sun(n, &kappa, travel);
        let removed: Vec<f64> = tau
            .iter()
            .zip(&kappa)
            .map(|(t, k)| p.sun_irradiance * (-t).exp() * 2.0 * (0.5 * k).sinh())
            .collect();
        let medium = Medium {
            dims: Dims::cube(n),
            green: kappa.iter().map(|k| (1.0 - (-k).exp()) as f32).collect(),
            brown: Vec::new(),
        };
        let config = SolverConfig {
            mode: AbsorptionMode::Sink,
            extinction: Extinction::PerDirection,
            energy_tolerance: 1e-4,
            ..SolverConfig::default()
        };
        let area = lambda * lambda;
        let removed_total: f64 = removed.iter().sum();
        for c in 0..3 {
            let albedo = p.albedo[c];
            let sources = Sources {
                inflow: [0.0; Q],
                ground_albedo: 0.0,
                volume: vec![VolumeSource {
                    sites: removed
                        .iter()
                        .enumerate()
                        .map(|(i, r)| (i, albedo * r))
                        .collect(),
                    weights: optics::phase_for_direction(p.g, travel),
                }],
            };
            let params = ScatterParams {
                sigma_a: 1.0 - albedo,
                sigma_s: albedo,
                g: p.g,
            };
            let mut solver =
                Solver::<f32>::new(&medium, &ChannelOptics::single(params), &sources, &config)
                    .expect("valid");
            let report = solver.run();
            assert!(report.converged);
            let unc: Vec<f64> = tau.iter().map(|t| p.sun_irradiance * (-t).exp()).collect();
            for (i, (&got, (&lat, &u))) in s.phi[c]
                .iter()
                .zip(solver.phi().iter().zip(&unc))
                .enumerate()
            {
                let want = lat + u;
                assert!(
                    (got - want).abs() < 1e-4 * want.max(1e-3),
                    "channel {c} cell {i}: φ = {got}, want {want}"
                );
            }
            let e = s.channels[c].energy;
            let first_absorbed = (1.0 - albedo) * removed_total * area;
            assert!((e.inflow - removed_total * area).abs() < 1e-6 * e.inflow);
            assert!(
                (e.absorbed - (report.energy.absorbed * area + first_absorbed)).abs()
                    < 1e-4 * e.absorbed,
                "channel {c}: absorbed {} vs {}",
                e.absorbed,
                report.energy.absorbed * area + first_absorbed
            );
            assert!(e.residual() < 1e-3, "channel {c}: {e:?}");
        }
    }
}
