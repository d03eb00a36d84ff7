//! The `shade` integrator (`render.integrator = "shade"`, the default): the lighting model of the
//! seed, one primary ray per sample and local shading at its hit.
//!
//! - **Sun (local illumination):** Lambert with a shadow ray ([`super::surface::sun_direct`]).
//!   Leaves are two-sided: the normal is flipped towards the viewer; when the sun is on the far
//!   side of a leaf, the leaf transmits (the texture colour times T/R of the scene's leaf optics,
//!   `lighting.leaf_transmittance` over `lighting.leaf_reflectance`), so back-lit leaves glow.
//! - **Indirect, lattice-Boltzmann** (`lighting.model = "lb"`, lb-model §6): at a tree hit the
//!   point goes to the instance's species frame, the species' solved fluence φ (sky, ground and
//!   scattered sun; the direct beam is excluded, so the sun is not counted twice) is interpolated
//!   trilinearly for the instance's rotation, and modulated by the texture. An isotropic field of
//!   fluence φ gives each side of a surface the irradiance φ/4, so a leaf sends
//!   `tex ⊙ (1 + T/R) ⊙ φ / 4π` to the viewer (reflection from its near side plus transmission
//!   from its far side) and bark `tex ⊙ φ / 4π`.
//! - **Indirect, ambient** (`lighting.model = "ambient"`, the seed's "local plus ambient"): the
//!   uniform sky seen by an unoccluded surface, `albedo · L_sky`.
//! - **Ground:** the plane z = 0 with its albedo, shadowed by the trees; its indirect term is
//!   the ambient sky in both models (the ground lies outside the species lattices).
//! - **Sky:** rays that miss everything see the uniform sky radiance (counted as `indirect`).
//!
//! AOVs: `direct` is the sun term; `indirect` everything else, and of it `ambient` the part that
//! is the uniform sky (the ambient term wherever it lights a surface, and the sky background),
//! so that the EXR's `lb` layer, `indirect − ambient`, holds the lattice-Boltzmann light only.

use glam::Vec3;

use super::surface::{intersect, sun_direct, Material};
use super::{IndirectLight, PreparedScene, Sample};
use crate::accel::cols_to_affine;
use crate::lb::scene::SceneLight;
use crate::lb::species::InstanceLight;
use crate::tile::{Tile, TileSums};
use crate::trace::Ray;

/// The lattice-Boltzmann lookups of one tile: per scene instance, its species' fine field for its
/// rotation and, with the scene solve, its species' coarse alone field for the ratio.
struct LbLookups<'a> {
    fine: Vec<InstanceLight<'a>>,
    scene: Option<(&'a SceneLight, Vec<Option<InstanceLight<'a>>>)>,
}

/// The sums of samples `samples` of `tile` with the `shade` integrator.
pub(super) fn render_tile(
    ps: &PreparedScene,
    tile: Tile,
    samples: std::ops::Range<u32>,
) -> TileSums {
    // Per scene instance, the LB basis weights for its rotation (cheap; once per tile).
    let lookups: Option<LbLookups<'_>> = match &ps.indirect {
        IndirectLight::Lb(lights) => {
            let species_of = |inst: &crate::scene::InstanceDef| {
                ps.scene
                    .species_index(&inst.species)
                    .expect("validated: instances name species")
            };
            let fine = ps
                .scene
                .instances
                .iter()
                .map(|inst| lights[species_of(inst)].instance(inst.rotation_deg.to_radians()))
                .collect();
            let scene = ps.scene_light.as_ref().map(|sl| {
                let alone = ps
                    .scene
                    .instances
                    .iter()
                    .map(|inst| {
                        sl.alone()[species_of(inst)]
                            .as_ref()
                            .map(|a| a.instance(inst.rotation_deg.to_radians()))
                    })
                    .collect();
                (sl, alone)
            });
            Some(LbLookups { fine, scene })
        }
        IndirectLight::Ambient => None,
    };
    let lb = lookups.as_ref();
    super::render_samples(ps, tile, samples, |ray, _pixel, _sample| {
        trace_primary(ps, lb, ray)
    })
}

/// Shades one primary ray.
fn trace_primary(ps: &PreparedScene, lb: Option<&LbLookups<'_>>, ray: Ray) -> Sample {
    let sky_l = Vec3::from(ps.scene.sky_radiance());
    let mut out = Sample {
        rays: 1,
        ..Sample::default()
    };
    let Some(hit) = intersect(ps, ray) else {
        out.ambient = sky_l;
        out.indirect = sky_l;
        return out;
    };
    let (direct, shadow_rays) = sun_direct(ps, &hit);
    out.direct = direct;
    out.rays += shadow_rays;
    out.indirect = match (hit.material, lb) {
        (Material::Leaf | Material::Bark, Some(lb)) => {
            let inst = &ps.accel.instances[hit.instance as usize];
            let object_from_world = cols_to_affine(&inst.object_from_world);
            let local = object_from_world.transform_point3(hit.p);
            let mut phi = Vec3::from(lb.fine[inst.scene_index as usize].sample(local));
            if let Some((scene, alone)) = &lb.scene {
                if let Some(alone) = &alone[inst.scene_index as usize] {
                    phi *= scene.ratio(hit.p, Vec3::from(alone.sample(local)));
                }
            }
            let sides = if hit.material == Material::Leaf {
                Vec3::ONE + hit.leaf_t_over_r
            } else {
                Vec3::ONE
            };
            hit.albedo * sides * phi * (0.25 / std::f32::consts::PI)
        }
        // The ground under the scene solve: the irradiance on its upward face.
        (
            Material::Ground,
            Some(LbLookups {
                scene: Some((scene, _)),
                ..
            }),
        ) if scene.covers_xy(hit.p) => {
            hit.albedo * scene.irradiance(hit.p, Vec3::Z) * std::f32::consts::FRAC_1_PI
        }
        // The ground otherwise, and trees under the ambient model, see the uniform sky.
        _ => {
            out.ambient = hit.albedo * sky_l;
            out.ambient
        }
    };
    out.depth = Some(hit.t);
    out.normal = hit.n;
    out
}
