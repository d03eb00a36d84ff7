//! `sylva render`: renders a scene (the built-in beech forest by default) to PNG and/or EXR on
//! this machine, with a progress bar and a closing summary.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use sylva_core::render::{render_frame, PreparedScene};
use sylva_core::scene::Scene;

/// Arguments of `sylva render`.
#[derive(Args)]
pub struct RenderArgs {
    /// Scene file (TOML). Default: the built-in `beech` demo scene.
    pub scene: Option<PathBuf>,
    /// Output image(s); the format follows the extension (.png tone-mapped sRGB, .exr linear
    /// float with AOV layers). Repeat to write several.
    #[arg(short, long = "output", default_value = "forest.png")]
    pub outputs: Vec<PathBuf>,
    /// Override the scene's samples per pixel.
    #[arg(long)]
    pub spp: Option<u32>,
    /// Override the image width (pixels); the height follows the scene's aspect unless given.
    #[arg(long)]
    pub width: Option<u32>,
    /// Override the image height (pixels).
    #[arg(long)]
    pub height: Option<u32>,
    /// Use the constant ambient term instead of lattice-Boltzmann lighting (the seed's "local
    /// plus ambient" image), whatever the scene says.
    #[arg(long)]
    pub ambient: bool,
    /// Override the LB lattice size N (the lattice is N³; default from the scene, 128).
    #[arg(long)]
    pub lattice_size: Option<u32>,
    /// Folder of cached species lighting, named by solve key. Default: `$XDG_CACHE_HOME/sylva/lb`
    /// or `~/.cache/sylva/lb`.
    #[arg(long)]
    pub lb_cache: Option<PathBuf>,
    /// Solve every species even if a cached solution exists (and do not write the cache).
    #[arg(long)]
    pub no_lb_cache: bool,
}

/// The default folder of cached species lighting.
pub fn default_lb_cache_dir() -> Option<PathBuf> {
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))?;
    Some(base.join("sylva").join("lb"))
}

/// Loads or generates the species, builds the BVHs and (when the scene asks for it) attaches
/// every species' lattice-Boltzmann lighting from the cache or a fresh solve, with progress.
pub fn prepare_scene(
    scene: &Scene,
    lb_cache: Option<&std::path::Path>,
) -> anyhow::Result<PreparedScene> {
    use rayon::prelude::*;
    let species = scene
        .species
        .par_iter()
        .map(|def| {
            sylva_core::species::load(def).with_context(|| format!("species {:?}", def.name))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut ps = PreparedScene::from_models(scene, species).map_err(anyhow::Error::msg)?;
    if !ps.wants_lb() {
        return Ok(ps);
    }
    let lights = sylva_core::lb::species::SceneLights::from_scene(scene);
    let progress = crate::progress::Progress::new(ps.species.len() as u64, "species lit (LB)");
    let done = std::sync::atomic::AtomicU64::new(0);
    let start = Instant::now();
    let solved = ps
        .species
        .par_iter()
        .zip(&scene.species)
        .map(|(m, def)| {
            let (light, outcome) = sylva_core::lb::cache::load_or_solve(
                lb_cache,
                &m.mesh,
                &scene.lighting,
                &lights,
                &mut |_| {},
            )
            .with_context(|| format!("lattice-Boltzmann lighting of species {:?}", def.name))?;
            tracing::info!(
                "species {:?}: LB lighting {:?} (key {})",
                def.name,
                outcome,
                light.key()
            );
            progress.set(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            Ok(light)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    progress.finish();
    tracing::info!(
        "LB lighting ready in {:.2} s",
        start.elapsed().as_secs_f64()
    );
    ps.attach_lb(solved).map_err(anyhow::Error::msg)?;
    Ok(ps)
}

/// Loads the scene named by `path`, or the built-in beech demo.
pub fn load_scene(path: Option<&PathBuf>) -> anyhow::Result<Scene> {
    match path {
        Some(p) => Scene::load(p).map_err(anyhow::Error::msg),
        None => Ok(sylva_core::demo::beech()),
    }
}

/// Applies command-line overrides of resolution and sampling, then re-validates.
pub fn apply_overrides(
    scene: &mut Scene,
    spp: Option<u32>,
    width: Option<u32>,
    height: Option<u32>,
) -> anyhow::Result<()> {
    if let Some(spp) = spp {
        scene.render.samples_per_pixel = spp;
    }
    match (width, height) {
        (Some(w), Some(h)) => (scene.camera.width, scene.camera.height) = (w, h),
        (Some(w), None) => {
            let aspect = scene.camera.height as f64 / scene.camera.width as f64;
            scene.camera.width = w;
            scene.camera.height = ((w as f64 * aspect).round() as u32).max(1);
        }
        (None, Some(h)) => {
            let aspect = scene.camera.width as f64 / scene.camera.height as f64;
            scene.camera.height = h;
            scene.camera.width = ((h as f64 * aspect).round() as u32).max(1);
        }
        (None, None) => {}
    }
    scene
        .validate()
        .map_err(|e| anyhow::anyhow!("invalid override: {e}"))
}

/// Runs `sylva render`.
pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    for out in &args.outputs {
        sylva_core::output::ImageFormat::from_path(out).map_err(anyhow::Error::msg)?;
    }
    let mut scene = load_scene(args.scene.as_ref())?;
    apply_overrides(&mut scene, args.spp, args.width, args.height)?;
    if args.ambient {
        scene.lighting.model = sylva_core::lb::settings::LightingModel::Ambient;
    }
    if let Some(n) = args.lattice_size {
        scene.lighting.lattice_size = n;
        scene
            .validate()
            .map_err(|e| anyhow::anyhow!("invalid override: {e}"))?;
    }
    let cache = if args.no_lb_cache {
        None
    } else {
        args.lb_cache.clone().or_else(default_lb_cache_dir)
    };
    let start = Instant::now();
    let ps = prepare_scene(&scene, cache.as_deref()).context("preparing the scene")?;
    let prep_s = start.elapsed().as_secs_f64();
    tracing::info!(
        "prepared {} species, {} instances, {} instanced triangles in {prep_s:.2} s",
        scene.species.len(),
        scene.instances.len(),
        ps.instanced_triangles()
    );
    let tiles = sylva_core::tile::split_frame(
        scene.camera.width,
        scene.camera.height,
        scene.render.tile_size,
    )
    .len();
    let progress = crate::progress::Progress::new(tiles as u64, "tiles");
    let trace_start = Instant::now();
    let fb = render_frame(&ps, scene.render.tile_size, |done| {
        progress.set(done as u64)
    });
    progress.finish();
    let trace_s = trace_start.elapsed().as_secs_f64();
    for out in &args.outputs {
        fb.write(
            out,
            scene.render.exposure_ev,
            scene.render.tone_mapper,
            ps.indirect.layer_name(),
        )
        .map_err(anyhow::Error::msg)?;
        println!("wrote {}", out.display());
    }
    println!(
        "rendered {}x{} at {} spp in {:.2} s (prepare {prep_s:.2} s, trace {trace_s:.2} s): {} rays, {:.2} Mrays/s, {} instanced triangles",
        scene.camera.width,
        scene.camera.height,
        scene.render.samples_per_pixel,
        start.elapsed().as_secs_f64(),
        fb.rays_cast,
        fb.rays_cast as f64 / trace_s / 1e6,
        ps.instanced_triangles()
    );
    Ok(())
}
