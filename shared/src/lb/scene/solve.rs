//! The scene solve (lb-model §12.2): the coarse scene lattice per colour channel under the
//! scene's own sky, sun and ground, the per-node fluence and face irradiances without the direct
//! sun, and each species alone on the coarse spacing.

use std::time::Instant;

use rayon::prelude::*;

use super::splat::{lattice_size_for_spacing, SceneMedium};
use super::{face_offset, SceneLight, SceneLightError, NODE_VALUES, RATIO_EPSILON};
use crate::lb::boundary::{self, SkyMode};
use crate::lb::lattice::{self, Q};
use crate::lb::settings::LightingSettings;
use crate::lb::solver::{Solver, Sources};
use crate::lb::species::{ChannelSolve, LbError, LbSpeciesLight, SceneLights};
use crate::lb::sun;
use crate::scene::Scene;
use crate::species::SpeciesModel;

/// Version of the scene solve and of its output.
pub const SCENE_SOLVER_VERSION: &str = "sylva-lb-scene/1";

/// Statistics of a scene solve.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SceneSolveStats {
    /// Scene lattice nodes (x, y, z).
    pub dims: [usize; 3],
    /// Scene lattice spacing, metres.
    pub spacing_m: f32,
    /// Building the lattice and splatting the instances, seconds.
    pub splat_s: f64,
    /// The scene lattice's channel solves.
    pub solves: Vec<ChannelSolve>,
    /// The species' alone solves on the coarse spacing, seconds (wall, all species).
    pub alone_s: f64,
    /// Total wall time, seconds.
    pub total_s: f64,
}

/// The lattice's quadrature of a uniform field on an axis face: a uniform radiance L puts
/// 4πL · Σ_{e_z<0} w_m/|e_m| on a face that should receive πL (lb-model §4.2).
fn face_quadrature() -> f64 {
    4.0 * (1..Q)
        .filter(|&m| lattice::E[m][2] > 0)
        .map(|m| lattice::W[m] / lattice::length(m))
        .sum::<f64>()
}

impl SceneLight {
    /// Solves the scene lattice of `scene` (species models `species` in scene order) under
    /// `lights`, and each species alone on its coarse spacing.
    pub fn solve(
        scene: &Scene,
        species: &[SpeciesModel],
        settings: &LightingSettings,
        lights: &SceneLights,
    ) -> Result<(SceneLight, SceneSolveStats), SceneLightError> {
        settings.validate().map_err(LbError::from)?;
        let start = Instant::now();
        let sm = SceneMedium::build(scene, species, settings)?;
        let dims = sm.frame.dims;
        let mut stats = SceneSolveStats {
            dims: [dims.nx, dims.ny, dims.nz],
            spacing_m: sm.frame.spacing_m,
            splat_s: start.elapsed().as_secs_f64(),
            ..SceneSolveStats::default()
        };
        let config = settings.solver_config();
        let sites = dims.sites();
        let mut nodes = vec![0.0f32; sites * NODE_VALUES];
        let quadrature = face_quadrature();
        let travel = lights.travel();
        for c in 0..3 {
            let t0 = Instant::now();
            let mut sun_inflow = [0.0; Q];
            for (m, flux) in sun::beam_fluxes(
                settings.sun_form,
                travel,
                f64::from(lights.sun_irradiance[c]),
            ) {
                sun_inflow[m] += flux / lattice::length(m);
            }
            let sky = boundary::sky_inflow(f64::from(lights.sky_radiance[c]), SkyMode::Hemisphere);
            let inflow = boundary::add(sky, sun_inflow);
            let sources = Sources {
                inflow,
                ground_albedo: f64::from(lights.ground_albedo[c]),
                volume: Vec::new(),
            };
            let mut solver = Solver::<f32>::new(&sm.medium, &sm.optics[c], &sources, &config)
                .map_err(LbError::from)?;
            let report = solver.run();
            if !report.converged {
                return Err(LbError::not_converged("scene", c, &report, settings).into());
            }
            // φ and the six face irradiances from the arrivals, the uncollided sun removed.
            let mut acc = vec![[0.0f64; 7]; sites];
            for m in 1..Q {
                let mut a = solver.arrivals(m);
                if sun_inflow[m] > 0.0 && inflow[m] > 0.0 {
                    let share = sun_inflow[m] / inflow[m];
                    for (v, u) in a.iter_mut().zip(solver.uncollided_arrivals(m)) {
                        *v = (*v - share * u).max(0.0);
                    }
                }
                let len = lattice::length(m);
                let e = lattice::E[m];
                acc.par_iter_mut().zip(&a).for_each(|(node, &v)| {
                    node[0] += len * v;
                    for axis in 0..3 {
                        // Light travelling along −axis lands on a surface facing +axis.
                        if e[axis] < 0 {
                            node[1 + 2 * axis] += v;
                        } else if e[axis] > 0 {
                            node[2 + 2 * axis] += v;
                        }
                    }
                });
            }
            for (i, node) in acc.iter().enumerate() {
                let out = &mut nodes[i * NODE_VALUES..(i + 1) * NODE_VALUES];
                out[c] = node[0] as f32;
                for axis in 0..3 {
                    out[face_offset(axis, true) + c] = (node[1 + 2 * axis] / quadrature) as f32;
                    out[face_offset(axis, false) + c] = (node[2 + 2 * axis] / quadrature) as f32;
                }
            }
            stats.solves.push(ChannelSolve {
                source: "scene".into(),
                channel: c,
                report,
                wall_s: t0.elapsed().as_secs_f64(),
            });
        }
        let t_alone = Instant::now();
        let alone = species
            .par_iter()
            .enumerate()
            .map(
                |(s, model)| -> Result<Option<LbSpeciesLight>, SceneLightError> {
                    let scale = sm.mean_scale[s];
                    if scale <= 0.0 {
                        return Ok(None);
                    }
                    let (lo, hi) = model.mesh.bounds().ok_or_else(|| {
                        SceneLightError::Scene(format!(
                            "species {:?} has an empty mesh",
                            model.name
                        ))
                    })?;
                    let coarse = LightingSettings {
                        lattice_size: lattice_size_for_spacing(
                            (hi - lo).max_element(),
                            sm.frame.spacing_m / scale,
                            settings.voxel_settings().padding,
                        ),
                        ..settings.clone()
                    };
                    let (mut light, _) =
                        LbSpeciesLight::solve(model, &coarse, lights, &mut |_| {})?;
                    light.set_lights(*lights);
                    Ok(Some(light))
                },
            )
            .collect::<Result<Vec<_>, _>>()?;
        stats.alone_s = t_alone.elapsed().as_secs_f64();
        let epsilon = std::array::from_fn(|c| {
            RATIO_EPSILON
                * (std::f32::consts::TAU * lights.sky_radiance[c] + lights.sun_irradiance[c])
                + 1e-12
        });
        stats.total_s = start.elapsed().as_secs_f64();
        Ok((SceneLight::new(sm.frame, nodes, alone, epsilon), stats))
    }
}
