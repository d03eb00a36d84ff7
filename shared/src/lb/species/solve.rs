//! The species solve: derive the medium's optics from the species' textures (lb-model §5.1),
//! voxelise (leaf area cut out by alpha), crop to the active box, solve the sky and every sun
//! basis direction per colour channel, assemble the fields.

use std::time::Instant;

use sha2::{Digest, Sha256};

use super::{
    basis_directions, species_key, ActiveBox, ChannelSolve, ChannelSolver, CpuChannelSolver,
    LbError, LbKey, LbSpeciesLight, SceneLights, SunBasisField,
};
use crate::lb::boundary::{self, SkyMode};
use crate::lb::field::LbField;
use crate::lb::lattice::{self, Q};
use crate::lb::material::SpeciesMaterial;
use crate::lb::settings::LightingSettings;
use crate::lb::solver::Sources;
use crate::lb::voxel;
use crate::species::SpeciesModel;

/// Statistics of a species solve.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SpeciesSolveStats {
    /// Voxelisation time, seconds.
    pub voxelize_s: f64,
    /// Every channel solve.
    pub solves: Vec<ChannelSolve>,
    /// Total wall time, seconds.
    pub total_s: f64,
}

/// Progress of a species solve: `done` of `total` channel solves.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    /// Channel solves finished.
    pub done: usize,
    /// Channel solves in all.
    pub total: usize,
}

impl LbSpeciesLight {
    /// Voxelises and solves a species: 3 channels × (1 sky + one per sun basis direction), with
    /// the optics its textures give under `settings` ([`SpeciesMaterial::optics`]).
    pub fn solve(
        species: &SpeciesModel,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(Self, SpeciesSolveStats), LbError> {
        Self::solve_with(species, settings, lights, progress, true, &CpuChannelSolver)
    }

    /// [`Self::solve`] with every channel solve done by `solver` (e.g. on a GPU). The
    /// voxelisation, active box, basis, key and field assembly are the same.
    pub fn solve_with_solver(
        species: &SpeciesModel,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut dyn FnMut(Progress),
        solver: &dyn ChannelSolver,
    ) -> Result<(Self, SpeciesSolveStats), LbError> {
        Self::solve_with(species, settings, lights, progress, true, solver)
    }

    /// Like [`Self::solve`] but without the sun basis (one RGB lattice): for benchmarks and for
    /// sky-only lighting.
    pub fn solve_sky_only(
        species: &SpeciesModel,
        settings: &LightingSettings,
        lights: &SceneLights,
    ) -> Result<(Self, SpeciesSolveStats), LbError> {
        Self::solve_with(
            species,
            settings,
            lights,
            &mut |_| {},
            false,
            &CpuChannelSolver,
        )
    }

    fn solve_with(
        species: &SpeciesModel,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut dyn FnMut(Progress),
        with_sun: bool,
        channel_solver: &dyn ChannelSolver,
    ) -> Result<(Self, SpeciesSolveStats), LbError> {
        settings.validate()?;
        let optics = SpeciesMaterial::of(species)
            .optics(settings)
            .map_err(|mut e| {
                e.message = format!("species {:?}: {}", species.name, e.message);
                e
            })?
            .channels;
        let start = Instant::now();
        let key = if with_sun {
            species_key(species, settings, lights)
        } else {
            let full = species_key(species, settings, lights);
            LbKey(Sha256::digest([&full.0[..], b"sky-only"].concat()).into())
        };
        let vox = voxel::voxelize(
            &species.mesh,
            &species.leaf_texture,
            &settings.voxel_settings(),
        )?;
        let mut stats = SpeciesSolveStats {
            voxelize_s: start.elapsed().as_secs_f64(),
            ..Default::default()
        };
        let basis = if with_sun {
            basis_directions(settings.sun_form, lights.travel()[2])
        } else {
            Vec::new()
        };
        let config = settings.solver_config();
        let total = 3 * (1 + basis.len());
        let mut done = 0;
        progress(Progress { done, total });
        let n = vox.medium.dims.sites();
        let active = ActiveBox::of(&vox.medium);
        let sub_medium = active.crop(&vox.medium);
        let mut solve_set = |inflow: [f64; Q],
                             label: String,
                             subtract_uncollided: bool|
         -> Result<LbField, LbError> {
            // Outside the active box nothing scatters: sky light there is the free-space field,
            // scattered sun light is not needed (no surfaces) and left at zero.
            let outside = if subtract_uncollided {
                0.0
            } else {
                (1..Q).map(|m| lattice::length(m) * inflow[m]).sum::<f64>()
            };
            let mut channels: [Vec<f64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
            for (c, ch) in channels.iter_mut().enumerate() {
                let t0 = Instant::now();
                let sources = Sources {
                    inflow,
                    ground_albedo: f64::from(lights.ground_albedo[c]),
                    volume: Vec::new(),
                };
                let (phi, report) = channel_solver.solve_channel(
                    &sub_medium,
                    &optics[c],
                    &sources,
                    &config,
                    subtract_uncollided,
                )?;
                if !report.converged {
                    return Err(LbError::not_converged(&label, c, &report, settings));
                }
                let phi = active.embed(&phi, vox.medium.dims, outside);
                debug_assert_eq!(phi.len(), n);
                *ch = phi;
                stats.solves.push(ChannelSolve {
                    source: label.clone(),
                    channel: c,
                    report,
                    wall_s: t0.elapsed().as_secs_f64(),
                });
                done += 1;
                progress(Progress { done, total });
            }
            Ok(LbField::from_channels(
                vox.frame,
                [&channels[0], &channels[1], &channels[2]],
                settings.precision,
            ))
        };
        let sky = solve_set(
            boundary::sky_inflow(1.0, SkyMode::Hemisphere),
            "sky".into(),
            false,
        )?;
        let mut sun_basis = Vec::with_capacity(basis.len());
        for &m in &basis {
            let mut inflow = [0.0; Q];
            inflow[m] = 1.0 / lattice::length(m);
            let field = solve_set(inflow, format!("sun e{m}"), true)?;
            sun_basis.push(SunBasisField {
                direction: m,
                field,
            });
        }
        stats.total_s = start.elapsed().as_secs_f64();
        Ok((
            Self {
                key,
                frame: vox.frame,
                sun_form: settings.sun_form,
                sky,
                sun_basis,
                lights: *lights,
            },
            stats,
        ))
    }
}
