//! Rendering a tile on the CPU: the prepared scene (species, BVHs, camera, lights, solved
//! species lighting) and [`render_tile`], the unit of work that workers run, which renders a
//! tile with the scene's integrator (`render.integrator`):
//!
//! - `shade` (`shade.rs`): the seed's lighting model, the sun's local illumination plus the
//!   lattice-Boltzmann (or ambient) indirect term; the default.
//! - [`path`]: the reference, an unbiased path tracer on the same geometry and materials
//!   (docs/path-tracer.md); it needs no lattice-Boltzmann solve ([`PreparedScene::wants_lb`]).
//!
//! Both share `surface.rs` (what a ray hits, its material, the sun's shadow-ray term) and this
//! module's per-pixel loop: every sample's camera ray goes through the sub-pixel position of
//! [`crate::trace::stratified_offset`], a pure function of (seed, pixel, sample), so both
//! integrators trace the same primary rays, and samples are box-filtered, so a pixel's value
//! does not depend on which tile or worker computed it. The path integrator's further random
//! numbers come from `sampler.rs`, pure functions of (seed, pixel, sample, bounce, dimension).

use std::fmt;
use std::ops::Range;
use std::sync::Arc;

use glam::{Affine3A, Quat, Vec3};
use rayon::prelude::*;

use crate::accel::{Placement, SceneAccel};
use crate::lb::scene::SceneLight;
use crate::lb::settings::LightingModel;
use crate::lb::species::{LbKey, LbSpeciesLight};
use crate::scene::{Integrator, Scene};
use crate::species::SpeciesModel;
use crate::tile::{Tile, TileImage, TileSums};
use crate::trace::{self, CameraFrame, Ray};

pub mod path;
mod sampler;
mod shade;
mod surface;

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
/// scene and shared by every tile. A frame of the same scene through another camera
/// ([`PreparedScene::reaimed`]), or under another sun and sky ([`PreparedScene::relit`]), shares
/// the species models and BVHs of this one (reference counted), not a new preparation.
#[derive(Clone)]
pub struct PreparedScene {
    /// The validated scene.
    pub scene: Scene,
    /// Species models, in the order of `scene.species`; shared by the frames of a sequence.
    pub species: Arc<Vec<SpeciesModel>>,
    /// Acceleration structures and GPU-ready arrays; shared by the frames of a sequence.
    pub accel: Arc<SceneAccel>,
    /// The camera.
    pub camera: CameraFrame,
    /// Unit vector towards the sun.
    pub sun_dir: Vec3,
    /// Where the indirect term comes from.
    pub indirect: IndirectLight,
    /// Leaf transmittance over reflectance per channel, one per species in `scene.species`
    /// order: the species' own or the scene's
    /// ([`crate::lb::material::species_transmittance_over_reflectance`]). Indexed by
    /// `SceneAccel::instances[i].species`.
    pub leaf_t_over_r: Vec<Vec3>,
    /// The scene-level lighting (light between trees and on the ground, lb-model §12), when the
    /// indirect term is lattice-Boltzmann and `lighting.scene_solve` is on.
    pub scene_light: Option<SceneLight>,
}

/// The source of the `shade` integrator's indirect term (the path integrator computes its own
/// and ignores this).
#[derive(Clone)]
pub enum IndirectLight {
    /// `albedo · L_sky` everywhere (also used before the LB results are attached).
    Ambient,
    /// Solved lattice-Boltzmann lighting, one per species in `scene.species` order.
    Lb(Vec<LbSpeciesLight>),
}

/// The name of a scene's indirect model for [`crate::output::Framebuffer::encode_exr`]: `lb`
/// (EXR layers `lb`, the lattice-Boltzmann light only, and `ambient`, the ambient term and sky
/// background), `ambient` (all indirect light in the layer `ambient`) or, for the path
/// integrator, `path` (layers `indirect`, the path-traced light but the sky background, and
/// `ambient`, the sky background).
pub fn indirect_layer_name(scene: &Scene) -> &'static str {
    match (scene.render.integrator, scene.lighting.model) {
        (Integrator::Path, _) => "path",
        (Integrator::Shade, LightingModel::Lb) => "lb",
        (Integrator::Shade, LightingModel::Ambient) => "ambient",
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
        // f32 operands divided in f64 and rounded once equal the f32 quotient, so species
        // without their own ratio shade exactly as before.
        let leaf_t_over_r: Vec<Vec3> = species
            .iter()
            .map(|m| {
                let ratio =
                    crate::lb::material::species_transmittance_over_reflectance(m, &scene.lighting);
                Vec3::from_array(ratio.map(|v| v as f32))
            })
            .collect();
        let accel = SceneAccel::build(&species, &placements);
        check_traversal_depth(&accel, scene)?;
        Ok(PreparedScene {
            scene: scene.clone(),
            species: Arc::new(species),
            accel: Arc::new(accel),
            camera: CameraFrame::new(&scene.camera),
            sun_dir: scene.sun.direction_to_sun(),
            indirect: IndirectLight::Ambient,
            leaf_t_over_r,
            scene_light: None,
        })
    }

    /// Whether the scene asks for lattice-Boltzmann lighting (then [`Self::attach_lb`] must be
    /// given one solved light per species before rendering): the `shade` integrator under
    /// `lighting.model = "lb"` ([`Scene::wants_lb`]). False for path-traced scenes, which
    /// need no solve.
    pub fn wants_lb(&self) -> bool {
        self.scene.wants_lb()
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
        self.install_lb(lights)
    }

    /// Sets the scene's current lights on each species' lighting and makes it the indirect
    /// term; with `lighting.scene_solve`, solves the scene-level lighting too
    /// ([`Self::solve_scene_light`]). Callers have checked the keys (or obtained the lights
    /// from [`crate::lb::cache::load_or_solve`], which guarantees them).
    fn install_lb(&mut self, mut lights: Vec<LbSpeciesLight>) -> Result<(), PrepareError> {
        debug_assert_eq!(lights.len(), self.species.len());
        let scene_lights = crate::lb::species::SceneLights::from_scene(&self.scene);
        for light in &mut lights {
            light.set_lights(scene_lights);
        }
        self.indirect = IndirectLight::Lb(lights);
        self.scene_light = None;
        if self.scene.lighting.scene_solve {
            self.solve_scene_light()?;
        }
        Ok(())
    }

    /// Whether `scene` is this prepared scene's scene but for its camera: everything else (species,
    /// instances, sun, sky, ground, render and lighting settings) equal, so the BVHs, the species'
    /// lighting and the scene-level lighting hold for it as they are (none depends on the
    /// camera).
    pub fn differs_only_in_camera(&self, scene: &Scene) -> bool {
        let mut same_camera = scene.clone();
        same_camera.camera = self.scene.camera.clone();
        same_camera == self.scene
    }

    /// This prepared scene seen through `scene`'s camera, for a `scene` that
    /// [`Self::differs_only_in_camera`]: a copy with the new camera frame, nothing built or solved
    /// again (a camera path's frames prepare once).
    pub fn reaimed(&self, scene: &Scene) -> PreparedScene {
        debug_assert!(self.differs_only_in_camera(scene));
        let mut p = self.clone();
        p.scene.camera = scene.camera.clone();
        p.camera = CameraFrame::new(&scene.camera);
        p
    }

    /// Whether `scene` is this prepared scene's scene but for its camera, sun and sky: species,
    /// instances, ground, render and lighting settings equal, so the species models and BVHs
    /// hold for it (none depends on the view or the lights), while the species' lighting may
    /// need other solves (another sun elevation can need another sun basis) and the scene-level
    /// lighting a new solve. What frames of a shadow study share.
    pub fn differs_only_in_view(&self, scene: &Scene) -> bool {
        let mut same_view = scene.clone();
        same_view.camera = self.scene.camera.clone();
        same_view.sun = self.scene.sun.clone();
        same_view.sky = self.scene.sky.clone();
        same_view == self.scene
    }

    /// This prepared scene's geometry — species models and BVHs, shared, neither copied nor
    /// rebuilt — under `scene`'s camera, sun and sky, for a `scene` that
    /// [`Self::differs_only_in_view`]. The indirect term is ambient and there is no scene-level
    /// lighting until [`Self::attach_lb`] is given the species lighting for the new sun (it
    /// solves the scene-level lighting too, as after [`Self::prepare_geometry`]).
    pub fn relit(&self, scene: &Scene) -> PreparedScene {
        debug_assert!(self.differs_only_in_view(scene));
        PreparedScene {
            scene: scene.clone(),
            species: Arc::clone(&self.species),
            accel: Arc::clone(&self.accel),
            camera: CameraFrame::new(&scene.camera),
            sun_dir: scene.sun.direction_to_sun(),
            indirect: IndirectLight::Ambient,
            leaf_t_over_r: self.leaf_t_over_r.clone(),
            scene_light: None,
        }
    }

    /// Solves the scene-level lighting (lb-model §12) for this scene's instances and lights and
    /// keeps it for shading.
    pub fn solve_scene_light(&mut self) -> Result<(), PrepareError> {
        let lights = crate::lb::species::SceneLights::from_scene(&self.scene);
        let (light, stats) =
            SceneLight::solve(&self.scene, &self.species, &self.scene.lighting, &lights)
                .map_err(|e| PrepareError(e.to_string()))?;
        tracing::info!(
            "scene lighting ({}): {}×{}×{} lattice at {:.2} m, {:.2} s ({:.2} s splat, {:.2} s \
             species alone)",
            crate::lb::scene::SCENE_SOLVER_VERSION,
            stats.dims[0],
            stats.dims[1],
            stats.dims[2],
            stats.spacing_m,
            stats.total_s,
            stats.splat_s,
            stats.alone_s
        );
        self.scene_light = Some(light);
        Ok(())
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
        ps.light_species(lb_cache, on_species_lit)?;
        Ok(ps)
    }

    /// When the scene asks for lattice-Boltzmann lighting, solves every species' lighting (in
    /// parallel; read from and written to the on-disk cache `lb_cache` when given) and makes it
    /// the indirect term, calling `on_species_lit(done, total)` as each species is lit. Does
    /// nothing for other scenes.
    pub fn light_species(
        &mut self,
        lb_cache: Option<&std::path::Path>,
        on_species_lit: &(dyn Fn(usize, usize) + Sync),
    ) -> Result<(), PrepareError> {
        if !self.wants_lb() {
            return Ok(());
        }
        let scene = &self.scene;
        let lights = crate::lb::species::SceneLights::from_scene(scene);
        let total = self.species.len();
        let done = std::sync::atomic::AtomicUsize::new(0);
        let solved = self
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
        // load_or_solve returns lighting keyed by exactly this mesh and these settings, so the
        // key check of attach_lb (another hash of every mesh) is not repeated.
        self.install_lb(solved)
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

/// The radiance one sample brings back, split as the AOVs want it.
#[derive(Clone, Copy, Debug, Default)]
struct Sample {
    direct: Vec3,
    /// All indirect light, `ambient` included.
    indirect: Vec3,
    /// The uniform-sky part of `indirect` (`shade`: ambient term and sky background; `path`:
    /// the sky background only).
    ambient: Vec3,
    depth: Option<f32>,
    normal: Vec3,
    /// Rays traced for this sample (camera, shadow and bounce rays).
    rays: u64,
}

/// Renders every pixel of `tile` with all its samples, with the scene's integrator
/// (`render.integrator`). Deterministic: the result depends only on the prepared scene and the
/// pixel coordinates, never on the tile's size or neighbours. `rays_cast` counts every ray
/// traced: camera rays, shadow rays and (path integrator) bounce rays. The same as folding the
/// [`render_tile_samples`] of every group of [`crate::tile::sample_passes`] and finishing the
/// sums, bit for bit.
pub fn render_tile(ps: &PreparedScene, tile: Tile) -> TileImage {
    let n = ps.scene.render.samples_per_pixel;
    render_tile_samples(ps, tile, 0..n).finish(n)
}

/// The per-pixel sums of samples `samples` of `tile` (of the scene's `samples_per_pixel`): one
/// pass of a progressive render, or, for `0..samples_per_pixel`, the whole tile before
/// averaging. `samples` must start and end on group boundaries of
/// [`crate::tile::sample_passes`] (checked in debug builds); samples are summed group by group in
/// the canonical order, so folding the passes' sums in order gives the single-pass sums exactly.
/// A sample's camera ray does not depend on the range: its sub-pixel position is stratified over
/// all `samples_per_pixel` samples.
pub fn render_tile_samples(ps: &PreparedScene, tile: Tile, samples: Range<u32>) -> TileSums {
    match ps.scene.render.integrator {
        Integrator::Shade => shade::render_tile(ps, tile, samples),
        Integrator::Path => path::render_tile(ps, tile, samples),
    }
}

/// Whether `samples` is a contiguous run of whole groups of [`crate::tile::sample_passes`] of
/// `n` samples (what a progressive pass or a whole tile is).
pub fn is_whole_groups(samples: &Range<u32>, n: u32) -> bool {
    let passes = crate::tile::sample_passes(n);
    samples.start < samples.end
        && passes.iter().any(|p| p.start == samples.start)
        && passes.iter().any(|p| p.end == samples.end)
}

/// One pixel's running sums (see [`TileSums`]).
#[derive(Clone, Copy, Default)]
struct PixelSums {
    direct: Vec3,
    indirect: Vec3,
    ambient: Vec3,
    normal: Vec3,
    depth: f32,
    depth_hits: u32,
}

impl PixelSums {
    fn add(&mut self, o: &PixelSums) {
        self.direct += o.direct;
        self.indirect += o.indirect;
        self.ambient += o.ambient;
        self.normal += o.normal;
        self.depth += o.depth;
        self.depth_hits += o.depth_hits;
    }
}

/// The per-pixel loop of both integrators: for each pixel of `tile` and each of its samples in
/// `samples`, `trace(camera ray, pixel index, sample index)`, summed into the AOVs group by group
/// ([`crate::tile::sample_passes`]: within a group in sample order from zero, then the group sums
/// in group order from zero). A sum that starts at +0 is never −0, so adding it to zero is exact
/// and [`TileSums::fold`] may take a first pass as it is; for up to 3 samples the order is the
/// plain sequential one. Rows render in parallel.
fn render_samples(
    ps: &PreparedScene,
    tile: Tile,
    samples: Range<u32>,
    trace: impl Fn(Ray, u32, u32) -> Sample + Sync,
) -> TileSums {
    let spp = ps.scene.render.samples_per_pixel;
    debug_assert!(
        is_whole_groups(&samples, spp),
        "{samples:?} is not whole sample groups of {spp}"
    );
    let groups: Vec<Range<u32>> = crate::tile::sample_passes(spp)
        .into_iter()
        .filter(|g| g.start >= samples.start && g.end <= samples.end)
        .collect();
    let seed = ps.scene.render.seed;
    let width = ps.camera.width;
    // Rows render in parallel, each into its own sums, then are copied in order.
    let rows: Vec<(Vec<PixelSums>, u64)> = (0..tile.height)
        .into_par_iter()
        .map(|row| {
            let y = tile.y0 + row;
            let mut rays = 0u64;
            let sums = (0..tile.width)
                .map(|col| {
                    let x = tile.x0 + col;
                    let pixel = y * width + x;
                    let mut total = PixelSums::default();
                    for group in &groups {
                        let mut g = PixelSums::default();
                        for s in group.clone() {
                            let off = trace::stratified_offset(seed, pixel, s, spp);
                            let sample =
                                trace(ps.camera.ray(x as f32 + off.x, y as f32 + off.y), pixel, s);
                            let one = PixelSums {
                                direct: sample.direct,
                                indirect: sample.indirect,
                                ambient: sample.ambient,
                                normal: sample.normal,
                                depth: sample.depth.unwrap_or(0.0),
                                depth_hits: u32::from(sample.depth.is_some()),
                            };
                            g.add(&one);
                            rays += sample.rays;
                        }
                        total.add(&g);
                    }
                    total
                })
                .collect();
            (sums, rays)
        })
        .collect();
    let mut out = TileSums::empty(tile, samples.start);
    out.samples = samples;
    let w = tile.width as usize;
    for (row, (sums, rays)) in rows.into_iter().enumerate() {
        for (col, p) in sums.iter().enumerate() {
            let i = row * w + col;
            out.direct[i] = p.direct.into();
            out.indirect[i] = p.indirect.into();
            out.ambient[i] = p.ambient.into();
            out.normal[i] = p.normal.into();
            out.depth[i] = p.depth;
            out.depth_hits[i] = p.depth_hits;
        }
        out.rays_cast += rays;
    }
    out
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
