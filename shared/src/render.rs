//! Rendering a tile on the CPU: the prepared scene (species, BVHs, camera, lights) and
//! [`render_tile`], the unit of work that workers run. Shading lives here too:
//!
//! - **Sun (local illumination):** Lambert with a shadow ray. Leaves are two-sided: the normal is
//!   flipped towards the viewer; when the sun is on the far side of a leaf, the leaf transmits
//!   (the texture colour times T/R of the scene's leaf optics, `lighting.leaf_transmittance` over
//!   `lighting.leaf_reflectance`), so back-lit leaves glow.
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
//!
//! Every sample's sub-pixel position comes from [`crate::trace::stratified_offset`], a pure
//! function of (seed, pixel, sample), and samples are box-filtered, so a pixel's value does not
//! depend on which tile or worker computed it.

use std::fmt;

use glam::{Affine3A, Quat, Vec3};
use rayon::prelude::*;

use crate::accel::{cols_to_affine, Placement, SceneAccel};
use crate::lb::settings::LightingModel;
use crate::lb::species::{InstanceLight, LbKey, LbSpeciesLight};
use crate::scene::Scene;
use crate::species::SpeciesModel;
use crate::tile::{Tile, TileImage};
use crate::trace::{self, CameraFrame, Ray, RAY_EPSILON_M};

/// Refuses BVHs deeper than the tracers' traversal stacks (CPU and GPU alike), which would
/// otherwise drop subtrees without a word.
fn check_traversal_depth(accel: &SceneAccel, scene: &Scene) -> Result<(), PrepareError> {
    let limit = crate::trace::STACK_DEPTH + 1;
    for (def, depth) in scene.species.iter().zip(accel.blas_depths()) {
        if depth > limit {
            return Err(PrepareError(format!(
                "species {:?}: its BVH is {depth} levels deep, more than the {limit} the \
                 traversal stack holds; simplify or split the mesh",
                def.name
            )));
        }
    }
    let depth = accel.tlas_depth();
    if depth > limit {
        return Err(PrepareError(format!(
            "the instance BVH is {depth} levels deep, more than the {limit} the traversal stack \
             holds"
        )));
    }
    Ok(())
}

/// Why a scene could not be prepared.
#[derive(Debug)]
pub struct PrepareError(pub String);

impl fmt::Display for PrepareError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for PrepareError {}

/// A scene ready to trace: species geometry, both BVH levels and the camera frame. Built once per
/// scene and shared by every tile.
pub struct PreparedScene {
    /// The validated scene.
    pub scene: Scene,
    /// Species models, in the order of `scene.species`.
    pub species: Vec<SpeciesModel>,
    /// Acceleration structures and GPU-ready arrays.
    pub accel: SceneAccel,
    /// The camera.
    pub camera: CameraFrame,
    /// Unit vector towards the sun.
    pub sun_dir: Vec3,
    /// Where the indirect term comes from.
    pub indirect: IndirectLight,
    /// Leaf transmittance over reflectance per channel, from the scene's leaf optics.
    pub leaf_t_over_r: Vec3,
}

/// The source of the indirect term.
pub enum IndirectLight {
    /// `albedo · L_sky` everywhere (also used before the LB results are attached).
    Ambient,
    /// Solved lattice-Boltzmann lighting, one per species in `scene.species` order.
    Lb(Vec<LbSpeciesLight>),
}

/// The name of a scene's indirect model for [`crate::output::Framebuffer::encode_exr`]: `lb`
/// (EXR layers `lb`, the lattice-Boltzmann light only, and `ambient`, the ambient term and sky
/// background) or `ambient` (all indirect light in the layer `ambient`).
pub fn indirect_layer_name(scene: &Scene) -> &'static str {
    match scene.lighting.model {
        LightingModel::Lb => "lb",
        LightingModel::Ambient => "ambient",
    }
}

impl IndirectLight {
    /// The name of the indirect model for [`crate::output::Framebuffer::encode_exr`]: `lb` or
    /// `ambient` (see [`indirect_layer_name`]).
    pub fn layer_name(&self) -> &'static str {
        match self {
            IndirectLight::Ambient => "ambient",
            IndirectLight::Lb(_) => "lb",
        }
    }
}

impl PreparedScene {
    /// Prepares `scene` with already generated species models (one per `scene.species`, same
    /// order).
    pub fn from_models(
        scene: &Scene,
        species: Vec<SpeciesModel>,
    ) -> Result<PreparedScene, PrepareError> {
        scene
            .validate()
            .map_err(|e| PrepareError(format!("invalid scene: {e}")))?;
        if species.len() != scene.species.len() {
            return Err(PrepareError(format!(
                "{} species models for {} species in the scene",
                species.len(),
                scene.species.len()
            )));
        }
        for (m, def) in species.iter().zip(&scene.species) {
            m.mesh
                .check()
                .map_err(|e| PrepareError(format!("species {:?}: {e}", def.name)))?;
        }
        let placements: Vec<Placement> = scene
            .instances
            .iter()
            .enumerate()
            .map(|(i, inst)| {
                let species = scene
                    .species_index(&inst.species)
                    .expect("validated: every instance names a species");
                let rotation_rad = inst.rotation_deg.to_radians();
                Placement {
                    species: species as u32,
                    world_from_object: Affine3A::from_scale_rotation_translation(
                        Vec3::splat(inst.scale),
                        Quat::from_rotation_z(rotation_rad),
                        Vec3::from(inst.position),
                    ),
                    rotation_rad,
                    scene_index: i as u32,
                }
            })
            .collect();
        let accel = SceneAccel::build(&species, &placements);
        check_traversal_depth(&accel, scene)?;
        Ok(PreparedScene {
            scene: scene.clone(),
            species,
            accel,
            camera: CameraFrame::new(&scene.camera),
            sun_dir: scene.sun.direction_to_sun(),
            indirect: IndirectLight::Ambient,
            leaf_t_over_r: {
                let (r, t) = (
                    scene.lighting.leaf_reflectance,
                    scene.lighting.leaf_transmittance,
                );
                Vec3::from_array(std::array::from_fn(|c| {
                    if r[c] > 0.0 {
                        t[c] / r[c]
                    } else {
                        0.0
                    }
                }))
            },
        })
    }

    /// Whether the scene asks for lattice-Boltzmann lighting (then [`Self::attach_lb`] must be
    /// given one solved light per species before rendering).
    pub fn wants_lb(&self) -> bool {
        self.scene.lighting.model == LightingModel::Lb
    }

    /// The key digest of every species' LB solve, in species order (what a render farm caches).
    pub fn lb_keys(&self) -> Vec<LbKey> {
        let lights = crate::lb::species::SceneLights::from_scene(&self.scene);
        self.species
            .iter()
            .map(|m| crate::lb::species::species_key(m, &self.scene.lighting, &lights))
            .collect()
    }

    /// Attaches solved LB lighting, one per species in order; checks that each was solved for
    /// this species and these settings (its key), and sets the scene's current lights on it.
    pub fn attach_lb(&mut self, lights: Vec<LbSpeciesLight>) -> Result<(), PrepareError> {
        let keys = self.lb_keys();
        if lights.len() != keys.len() {
            return Err(PrepareError(format!(
                "{} LB results for {} species",
                lights.len(),
                keys.len()
            )));
        }
        for ((light, key), def) in lights.iter().zip(&keys).zip(&self.scene.species) {
            if light.key() != *key {
                return Err(PrepareError(format!(
                    "species {:?}: LB result {} was solved for another species or settings (expected {key})",
                    def.name,
                    light.key()
                )));
            }
        }
        self.install_lb(lights);
        Ok(())
    }

    /// Sets the scene's current lights on each species' lighting and makes it the indirect
    /// term. Callers have checked the keys (or obtained the lights from
    /// [`crate::lb::cache::load_or_solve`], which guarantees them).
    fn install_lb(&mut self, mut lights: Vec<LbSpeciesLight>) {
        debug_assert_eq!(lights.len(), self.species.len());
        let scene_lights = crate::lb::species::SceneLights::from_scene(&self.scene);
        for light in &mut lights {
            light.set_lights(scene_lights);
        }
        self.indirect = IndirectLight::Lb(lights);
    }

    /// Loads or generates every species (in parallel) and builds the BVHs, leaving the indirect
    /// term ambient: what a farm worker prepares before attaching the species lighting that its
    /// coordinator hands it ([`Self::attach_lb`]).
    pub fn prepare_geometry(scene: &Scene) -> Result<PreparedScene, PrepareError> {
        scene
            .validate()
            .map_err(|e| PrepareError(format!("invalid scene: {e}")))?;
        let species = scene
            .species
            .par_iter()
            .map(|def| {
                crate::species::load(def)
                    .map_err(|e| PrepareError(format!("species {:?}: {e}", def.name)))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Self::from_models(scene, species)
    }

    /// Loads or generates every species (in parallel), builds the BVHs and, when the scene asks
    /// for it, solves every species' lattice-Boltzmann lighting (no cache). The expensive step
    /// that a worker does once per scene digest.
    pub fn prepare(scene: &Scene) -> Result<PreparedScene, PrepareError> {
        Self::prepare_with_lb_cache(scene, None, &|_, _| {})
    }

    /// [`Self::prepare`], reading and writing species lighting in the on-disk cache `lb_cache`
    /// ([`crate::lb::cache`]) when given, and calling `on_species_lit(done, total)` as each
    /// species' lighting becomes ready.
    pub fn prepare_with_lb_cache(
        scene: &Scene,
        lb_cache: Option<&std::path::Path>,
        on_species_lit: &(dyn Fn(usize, usize) + Sync),
    ) -> Result<PreparedScene, PrepareError> {
        let mut ps = Self::prepare_geometry(scene)?;
        if ps.wants_lb() {
            let lights = crate::lb::species::SceneLights::from_scene(scene);
            let total = ps.species.len();
            let done = std::sync::atomic::AtomicUsize::new(0);
            let solved = ps
                .species
                .par_iter()
                .zip(&scene.species)
                .map(|(m, def)| {
                    let (light, outcome) = crate::lb::cache::load_or_solve(
                        lb_cache,
                        m,
                        &scene.lighting,
                        &lights,
                        &mut |_| {},
                    )
                    .map_err(|e| {
                        PrepareError(format!(
                            "species {:?}: lattice-Boltzmann lighting: {e}",
                            def.name
                        ))
                    })?;
                    tracing::info!(
                        "species {:?}: LB lighting {outcome:?} (key {})",
                        def.name,
                        light.key()
                    );
                    on_species_lit(
                        done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1,
                        total,
                    );
                    Ok(light)
                })
                .collect::<Result<Vec<_>, PrepareError>>()?;
            // load_or_solve returns lighting keyed by exactly this mesh and these settings, so
            // the key check of attach_lb (another hash of every mesh) is not repeated.
            ps.install_lb(solved);
        }
        Ok(ps)
    }

    /// Triangles summed over instances (what a non-instanced renderer would hold).
    pub fn instanced_triangles(&self) -> u64 {
        self.scene
            .instances
            .iter()
            .map(|i| {
                let s = self.scene.species_index(&i.species).expect("validated");
                self.species[s].mesh.triangle_count() as u64
            })
            .sum()
    }
}

/// The radiance a primary ray brings back, split as the AOVs want it.
#[derive(Clone, Copy, Debug, Default)]
struct Sample {
    direct: Vec3,
    /// All indirect light, `ambient` included.
    indirect: Vec3,
    /// The uniform-sky part of `indirect` (ambient term, sky background).
    ambient: Vec3,
    depth: Option<f32>,
    normal: Vec3,
    rays: u64,
}

/// Shades one primary ray.
fn trace_primary(ps: &PreparedScene, lb: Option<&[InstanceLight<'_>]>, ray: Ray) -> Sample {
    let accel = &ps.accel;
    let scene = &ps.scene;
    let sun_e = Vec3::from(scene.sun.irradiance);
    let sky_l = Vec3::from(scene.sky.radiance);
    let mut out = Sample {
        rays: 1,
        ..Sample::default()
    };
    let ground_t = trace::ground_hit(ray).unwrap_or(f32::INFINITY);
    let hit = trace::closest_hit(accel, ray, RAY_EPSILON_M, ground_t);
    let sun = ps.sun_dir;
    match hit {
        Some(h) => {
            let g = &accel.triangles[h.triangle as usize];
            let inst = &accel.instances[h.instance as usize];
            let world_from_object = cols_to_affine(&inst.world_from_object);
            let s = &accel.shading[h.triangle as usize];
            let (u, v) = (h.u, h.v);
            let n_obj = Vec3::from(s.normals[0]) * (1.0 - u - v)
                + Vec3::from(s.normals[1]) * u
                + Vec3::from(s.normals[2]) * v;
            // Uniform scale and rotation only: the normal transforms like a vector.
            let mut n = world_from_object
                .transform_vector3(n_obj)
                .normalize_or_zero();
            let geo_n = world_from_object
                .transform_vector3(Vec3::from(g.e1).cross(Vec3::from(g.e2)))
                .normalize_or_zero();
            if n == Vec3::ZERO {
                n = geo_n;
            }
            if n.dot(ray.dir) > 0.0 {
                n = -n;
            }
            let p = ray.origin + ray.dir * h.t;
            let uv = trace::interpolate_uv(accel, h.triangle, u, v);
            let albedo = texel_linear(accel.texel(g.texture, uv.into()));
            let cos_sun = n.dot(sun);
            let (side_factor, cos) = if cos_sun >= 0.0 {
                (Vec3::ONE, cos_sun)
            } else if g.is_leaf != 0 {
                (ps.leaf_t_over_r, -cos_sun)
            } else {
                (Vec3::ZERO, 0.0)
            };
            if cos > 0.0 {
                // Offset towards the side the sun is on.
                let offset_n = if cos_sun >= 0.0 { n } else { -n };
                let shadow = Ray {
                    origin: p + offset_n * (RAY_EPSILON_M * (1.0 + h.t)),
                    dir: sun,
                };
                out.rays += 1;
                if !trace::occluded(accel, shadow, 0.0, f32::INFINITY) {
                    out.direct = albedo * side_factor * sun_e * (cos / std::f32::consts::PI);
                }
            }
            out.indirect = match lb {
                Some(lights) => {
                    let object_from_world = cols_to_affine(&inst.object_from_world);
                    let phi = Vec3::from(
                        lights[inst.scene_index as usize]
                            .sample(object_from_world.transform_point3(p)),
                    );
                    let sides = if g.is_leaf != 0 {
                        Vec3::ONE + ps.leaf_t_over_r
                    } else {
                        Vec3::ONE
                    };
                    albedo * sides * phi * (0.25 / std::f32::consts::PI)
                }
                None => {
                    out.ambient = albedo * sky_l;
                    out.ambient
                }
            };
            out.depth = Some(h.t);
            out.normal = n;
        }
        None if ground_t.is_finite() => {
            let albedo = Vec3::from(scene.ground.albedo);
            let p = ray.origin + ray.dir * ground_t;
            let cos = sun.z;
            if cos > 0.0 {
                let shadow = Ray {
                    origin: p + Vec3::Z * RAY_EPSILON_M * (1.0 + ground_t),
                    dir: sun,
                };
                out.rays += 1;
                if !trace::occluded(accel, shadow, 0.0, f32::INFINITY) {
                    out.direct = albedo * sun_e * (cos / std::f32::consts::PI);
                }
            }
            out.ambient = albedo * sky_l;
            out.indirect = out.ambient;
            out.depth = Some(ground_t);
            out.normal = Vec3::Z;
        }
        None => {
            out.ambient = sky_l;
            out.indirect = sky_l;
        }
    }
    out
}

#[inline]
fn texel_linear(t: [u8; 4]) -> Vec3 {
    Vec3::new(
        crate::texture::srgb_to_linear(t[0]),
        crate::texture::srgb_to_linear(t[1]),
        crate::texture::srgb_to_linear(t[2]),
    )
}

/// Renders every pixel of `tile` with all its samples. Deterministic: the result depends only
/// on the prepared scene and the pixel coordinates, never on the tile's size or neighbours.
pub fn render_tile(ps: &PreparedScene, tile: Tile) -> TileImage {
    let mut img = TileImage::zeroed(tile);
    // Per scene instance, the LB basis weights for its rotation (cheap; once per tile).
    let instance_lights: Option<Vec<InstanceLight<'_>>> = match &ps.indirect {
        IndirectLight::Lb(lights) => Some(
            ps.scene
                .instances
                .iter()
                .map(|inst| {
                    let s = ps
                        .scene
                        .species_index(&inst.species)
                        .expect("validated: instances name species");
                    lights[s].instance(inst.rotation_deg.to_radians())
                })
                .collect(),
        ),
        IndirectLight::Ambient => None,
    };
    let lb = instance_lights.as_deref();
    let spp = ps.scene.render.samples_per_pixel;
    let seed = ps.scene.render.seed;
    let width = ps.camera.width;
    // Rows render in parallel, each into its own one-row image, then are copied in order.
    let rows: Vec<TileImage> = (0..tile.height)
        .into_par_iter()
        .map(|row| {
            let y = tile.y0 + row;
            let mut out = TileImage::zeroed(Tile {
                x0: tile.x0,
                y0: y,
                width: tile.width,
                height: 1,
            });
            for col in 0..tile.width {
                let x = tile.x0 + col;
                let pixel = y * width + x;
                let (mut d_sum, mut i_sum, mut n_sum) = (Vec3::ZERO, Vec3::ZERO, Vec3::ZERO);
                let mut a_sum = Vec3::ZERO;
                let (mut depth_sum, mut depth_hits) = (0.0f32, 0u32);
                for s in 0..spp {
                    let off = trace::stratified_offset(seed, pixel, s, spp);
                    let sample =
                        trace_primary(ps, lb, ps.camera.ray(x as f32 + off.x, y as f32 + off.y));
                    d_sum += sample.direct;
                    i_sum += sample.indirect;
                    a_sum += sample.ambient;
                    n_sum += sample.normal;
                    if let Some(t) = sample.depth {
                        depth_sum += t;
                        depth_hits += 1;
                    }
                    out.rays_cast += sample.rays;
                }
                let inv = 1.0 / spp as f32;
                let c = col as usize;
                out.direct[c] = (d_sum * inv).into();
                out.indirect[c] = (i_sum * inv).into();
                out.ambient[c] = (a_sum * inv).into();
                out.combined[c] = ((d_sum + i_sum) * inv).into();
                out.normal[c] = n_sum.normalize_or_zero().into();
                if depth_hits > 0 {
                    out.depth[c] = depth_sum / depth_hits as f32;
                }
            }
            out
        })
        .collect();
    let w = tile.width as usize;
    for (row, r) in rows.into_iter().enumerate() {
        let range = row * w..(row + 1) * w;
        img.combined[range.clone()].copy_from_slice(&r.combined);
        img.direct[range.clone()].copy_from_slice(&r.direct);
        img.indirect[range.clone()].copy_from_slice(&r.indirect);
        img.ambient[range.clone()].copy_from_slice(&r.ambient);
        img.depth[range.clone()].copy_from_slice(&r.depth);
        img.normal[range].copy_from_slice(&r.normal);
        img.rays_cast += r.rays_cast;
    }
    img
}

/// Renders the whole frame on this machine, tiles in parallel, calling `on_tile` after each tile
/// (from worker threads) with the number of tiles finished so far. The distributed farm assembles
/// the same tiles from workers; this is the single-process path used by benchmarks and tests.
pub fn render_frame(
    ps: &PreparedScene,
    tile_size: u32,
    on_tile: impl Fn(usize) + Sync,
) -> crate::output::Framebuffer {
    let (w, h) = (ps.camera.width, ps.camera.height);
    let tiles = crate::tile::split_frame(w, h, tile_size);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let images: Vec<TileImage> = tiles
        .par_iter()
        .map(|&t| {
            let img = render_tile(ps, t);
            on_tile(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            img
        })
        .collect();
    let mut fb = crate::output::Framebuffer::new(w, h);
    for img in &images {
        fb.insert(img)
            .expect("tiles from split_frame lie inside the frame");
    }
    fb
}
