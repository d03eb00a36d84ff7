//! `sylva render`: renders a scene (the built-in beech forest by default) to PNG and/or EXR on
//! this machine, with a progress bar and a closing summary.
//!
//! This is the embedded mode of docs/architecture.md, decision 7: it starts a coordinator on a loopback port
//! and local workers in this process (CPU by default; `--backend wgpu|auto` for GPUs), then
//! submits the scene through the same gRPC client as `sylva submit`. There is one code path for
//! local and distributed rendering.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use sylva_coordinator::{client, CoordinatorConfig};
use sylva_core::scene::Scene;
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::Backend;

use super::worker::BackendChoice;
use sylva_proto::auth::Credentials;
use sylva_worker::blob_cache::BlobCache;
use sylva_worker::local_farm::LocalFarm;
use sylva_worker::runner::WorkerConfig;
use sylva_worker::scenes::SceneCache;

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
    /// Local CPU workers to start (their threads split the cores evenly).
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// The local workers' backend: `cpu` (default; `--workers` of them), `wgpu` (one worker per
    /// GPU adapter, software adapters included; fails without one), or `auto` (one per hardware
    /// GPU, else the CPU workers).
    #[arg(long, value_enum, default_value_t = BackendChoice::Cpu)]
    pub backend: BackendChoice,
    /// With `--backend wgpu`: only this adapter (its index in the list `sylva worker` logs).
    #[arg(long)]
    pub adapter: Option<usize>,
    /// Use the constant ambient term instead of lattice-Boltzmann lighting (the seed's "local
    /// plus ambient" image), whatever the scene says.
    #[arg(long)]
    pub ambient: bool,
    /// Override the scene's `render.integrator`: `shade` (sun plus LB or ambient light) or
    /// `path` (the path-traced reference; no LB solve; CPU workers only).
    #[arg(long, value_name = "shade|path")]
    pub integrator: Option<sylva_core::scene::Integrator>,
    /// Override the LB lattice size N (the lattice is N³; default from the scene, 128).
    #[arg(long)]
    pub lattice_size: Option<u32>,
    /// Folder of cached species lighting, named by solve key. Default: `$XDG_CACHE_HOME/sylva/lb`
    /// or `~/.cache/sylva/lb`.
    #[arg(long)]
    pub lb_cache: Option<PathBuf>,
    /// Solve every species' lighting even if a cached solution exists (and write no cache).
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
    if scene.sun.place.is_some() || scene.sun.clear_sky {
        eprintln!("sun: {}", scene.sun.describe());
    }
    if args.ambient {
        scene.lighting.model = sylva_core::lb::settings::LightingModel::Ambient;
    }
    if let Some(integrator) = args.integrator {
        scene.render.integrator = integrator;
    }
    if let Some(n) = args.lattice_size {
        scene.lighting.lattice_size = n;
        scene
            .validate()
            .map_err(|e| anyhow::anyhow!("invalid --lattice-size: {e}"))?;
    }
    let blobs = client::scene_blobs_from_scene(&scene)?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(embedded(&scene, &blobs, &args))
}

/// The local workers' backends for `--backend` ([`super::worker::backends`]): `args.workers`
/// CPU backends sharing the cores, or one wgpu backend per adapter.
fn local_backends(args: &RenderArgs) -> anyhow::Result<Vec<Arc<dyn Backend>>> {
    super::worker::backends(args.backend, args.adapter, || {
        let n = args.workers.max(1);
        let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
        (0..n)
            .map(|_| Ok(Arc::new(CpuBackend::new(Some((cores / n).max(1)))?) as Arc<dyn Backend>))
            .collect()
    })
}

/// A coordinator and the local workers of `args` in this process, one job through gRPC.
async fn embedded(
    scene: &Scene,
    blobs: &client::SceneBlobs,
    args: &RenderArgs,
) -> anyhow::Result<()> {
    let start = Instant::now();
    // No data folder: the coordinator's blobs, scratch frames, outputs and state go to a
    // temporary one, removed when it stops (nothing here outlives this render).
    let mut farm = LocalFarm::start(CoordinatorConfig {
        data_dir: None,
        ..CoordinatorConfig::default()
    })
    .await?;
    let cache_dir = tempfile::tempdir().context("creating the blob cache folder")?;
    let blob_cache = Arc::new(BlobCache::open(cache_dir.path(), u64::MAX)?);
    let backends = local_backends(args)?;
    let n = backends.len();
    let mut caches = Vec::new();
    for (i, backend) in backends.into_iter().enumerate() {
        let kind = backend.describe().backend.as_str();
        let lb_cache = if args.no_lb_cache {
            None
        } else {
            args.lb_cache.clone().or_else(default_lb_cache_dir)
        };
        let scenes = Arc::new(SceneCache::new(1, Arc::clone(&blob_cache)).with_lb_cache(lb_cache));
        caches.push(Arc::clone(&scenes));
        let config = WorkerConfig {
            name: format!("local/{kind}{i}"),
            ..WorkerConfig::default()
        };
        farm.add_worker(config, backend, scenes);
    }
    let result = crate::cmd::submit::submit_and_fetch(
        &farm.url(),
        blobs,
        "sylva render",
        None,
        &args.outputs,
        &Credentials::none(),
    )
    .await;
    farm.shutdown().await?;
    let status = result?;
    let p = status.progress.unwrap_or_default();
    let instanced = caches
        .iter()
        .find_map(|c| c.most_recent())
        .map_or(0, |s| s.prepared.instanced_triangles());
    let prep_s = caches
        .iter()
        .filter_map(|c| c.last_prepare_s())
        .fold(0.0, f64::max);
    // Workers solve species in parallel: the longest total is the lighting phase's length.
    let lighting_s = caches.iter().map(|c| c.lighting_s()).fold(0.0, f64::max);
    let trace_s = (p.elapsed_s - prep_s - lighting_s).max(1e-9);
    println!(
        "rendered {}x{} at {} spp in {:.2} s (lighting {lighting_s:.2} s, prepare {prep_s:.2} s, trace {trace_s:.2} s) on {n} local worker(s): {} rays, {:.2} Mrays/s, {} instanced triangles",
        scene.camera.width,
        scene.camera.height,
        scene.render.samples_per_pixel,
        start.elapsed().as_secs_f64(),
        p.rays_cast,
        p.rays_cast as f64 / trace_s / 1e6,
        instanced
    );
    Ok(())
}
