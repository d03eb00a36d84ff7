//! The wgpu backend: the [`Backend`] implementation over the GPU passes of `sylva-shaders` on one
//! adapter. A worker opens one [`WgpuBackend`] per adapter ([`open_backends`], with
//! `--adapter N` picking one; [`open_hardware_backends`] for `--backend auto`) and runs one task
//! loop on each.
//!
//! A scene is uploaded once per scene digest and kept while tiles of that digest arrive (the
//! last [`SCENE_CACHE_ENTRIES`] digests stay resident); each `render_tiles` call renders its tiles
//! in one submission, so the coordinator's batch keeps the device busy. A progressive pass
//! ([`Backend::render_tile_samples`]) shades only its samples and returns their per-pixel sums,
//! summed in the CPU's canonical order, so the coordinator's fold of a tile's passes equals the
//! backend's single-pass tile bit for bit (and the CPU's within the GPU tolerance). Scenes with
//! lattice-Boltzmann lighting shade with the LB term on the device; path-traced scenes
//! (`render.integrator = "path"`) are refused as unsupported. Species LB solves
//! ([`Backend::solve_lb`]) run the LB kernels through `sylva_shaders::lb::GpuChannelSolver`, with
//! the passes compiled on first use for the largest lattice seen so far.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbError, LbSpeciesLight, Progress, SceneLights};
use sylva_core::species::SpeciesModel;
use sylva_core::tile::{Tile, TileImage, TileSums};
use sylva_shaders::lb::{GpuChannelSolver, GpuLbSolver};
use sylva_shaders::trace::{GpuScene, GpuTracer};
use sylva_shaders::{enumerate_adapters, GpuContext, GpuError};

use super::{AdapterInfo, AdapterType, Backend, BackendError, BackendKind, WorkerScene};

/// Scenes kept on the device at once.
pub const SCENE_CACHE_ENTRIES: usize = 2;

/// One adapter's device, pipelines and resident scenes.
pub struct WgpuBackend {
    ctx: GpuContext,
    tracer: GpuTracer,
    /// (digest, scene), most recent last.
    scenes: Mutex<VecDeque<(String, Arc<GpuScene>)>>,
    /// The LB passes and the site count they were prepared for; built on the first solve and
    /// rebuilt for a larger lattice.
    lb: Mutex<Option<(u64, Arc<GpuLbSolver>)>>,
}

fn device_error(e: GpuError) -> BackendError {
    match e {
        GpuError::Input(m) | GpuError::Limits(m) => BackendError::Unsupported(m),
        other => BackendError::Device(other.to_string()),
    }
}

impl WgpuBackend {
    /// Opens adapter `index` of [`enumerate_adapters`] (the first when `None`) and builds the
    /// pipelines.
    pub fn open(index: Option<usize>) -> Result<Self, BackendError> {
        let ctx = GpuContext::new(index).map_err(device_error)?;
        let tracer = GpuTracer::new(&ctx).map_err(device_error)?;
        Ok(Self {
            ctx,
            tracer,
            scenes: Mutex::new(VecDeque::new()),
            lb: Mutex::new(None),
        })
    }

    /// One backend per adapter that opens; adapters that fail are logged and skipped.
    pub fn open_all() -> Vec<Self> {
        enumerate_adapters()
            .into_iter()
            .filter_map(|a| match Self::open(Some(a.index)) {
                Ok(b) => Some(b),
                Err(e) => {
                    tracing::warn!(adapter = %a, error = %e, "skipping GPU adapter");
                    None
                }
            })
            .collect()
    }

    /// The device and adapter this backend runs on.
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    fn lb_solver(&self, site_count: u64) -> Result<Arc<GpuLbSolver>, BackendError> {
        let mut slot = self
            .lb
            .lock()
            .map_err(|_| BackendError::Device("LB solver cache poisoned by a panic".into()))?;
        if let Some((sites, solver)) = slot.as_ref() {
            if *sites >= site_count {
                return Ok(solver.clone());
            }
        }
        let solver = Arc::new(GpuLbSolver::new(&self.ctx, site_count, None).map_err(device_error)?);
        *slot = Some((site_count, solver.clone()));
        Ok(solver)
    }

    /// Refuses scenes whose integrator the kernels do not implement (only `shade` is).
    fn check_integrator(scene: &WorkerScene) -> Result<(), BackendError> {
        let integrator = scene.prepared.scene.render.integrator;
        if integrator != sylva_core::scene::Integrator::Shade {
            return Err(BackendError::Unsupported(format!(
                "render.integrator = \"{integrator}\": the wgpu backend implements only the \
                 \"shade\" integrator; render path-traced scenes on CPU workers"
            )));
        }
        Ok(())
    }

    fn scene(&self, scene: &WorkerScene) -> Result<Arc<GpuScene>, BackendError> {
        let mut cache = self
            .scenes
            .lock()
            .map_err(|_| BackendError::Device("scene cache poisoned by a panic".into()))?;
        if let Some(pos) = cache.iter().position(|(d, _)| *d == scene.digest_hex) {
            let entry = cache.remove(pos).expect("position is in range");
            let gpu = entry.1.clone();
            cache.push_back(entry);
            return Ok(gpu);
        }
        let gpu = Arc::new(GpuScene::upload(&self.ctx, &scene.prepared).map_err(device_error)?);
        tracing::info!(
            digest = %scene.digest_hex,
            size_mib = gpu.size_bytes >> 20,
            adapter = %self.ctx.adapter.name,
            "scene uploaded"
        );
        cache.push_back((scene.digest_hex.clone(), gpu.clone()));
        while cache.len() > SCENE_CACHE_ENTRIES {
            cache.pop_front();
        }
        Ok(gpu)
    }
}

/// The backends of `sylva worker --backend wgpu [--adapter N]`: adapter N only, or one per adapter
/// that opens. An error when none opens, so a misconfigured GPU worker fails loudly.
pub fn open_backends(adapter: Option<usize>) -> Result<Vec<Arc<dyn Backend>>, BackendError> {
    let opened = match adapter {
        Some(i) => vec![WgpuBackend::open(Some(i))?],
        None => WgpuBackend::open_all(),
    };
    if opened.is_empty() {
        let listed: Vec<String> = enumerate_adapters().iter().map(|a| a.to_string()).collect();
        return Err(BackendError::Device(format!(
            "no GPU adapter could be opened (adapters: {listed:?}; WGPU_BACKEND selects the API)"
        )));
    }
    Ok(opened
        .into_iter()
        .map(|b| Arc::new(b) as Arc<dyn Backend>)
        .collect())
}

/// The backends of `--backend auto`: every hardware GPU adapter (software ones such as lavapipe
/// are slower than the CPU backend and are skipped); empty when there is none.
pub fn open_hardware_backends() -> Vec<Arc<dyn Backend>> {
    WgpuBackend::open_all()
        .into_iter()
        .filter(|b| !b.context().adapter.is_software())
        .map(|b| Arc::new(b) as Arc<dyn Backend>)
        .collect()
}

impl Backend for WgpuBackend {
    fn describe(&self) -> AdapterInfo {
        let a = &self.ctx.adapter;
        AdapterInfo {
            backend: BackendKind::Wgpu,
            adapter_name: a.name.clone(),
            adapter_type: match a.device_type {
                wgpu::DeviceType::Cpu => AdapterType::Cpu,
                wgpu::DeviceType::DiscreteGpu => AdapterType::DiscreteGpu,
                wgpu::DeviceType::IntegratedGpu => AdapterType::IntegratedGpu,
                wgpu::DeviceType::VirtualGpu => AdapterType::VirtualGpu,
                wgpu::DeviceType::Other => AdapterType::Other,
            },
            // wgpu reports no memory size; the largest buffer is the closest portable hint.
            memory_bytes: a.max_buffer_size_bytes,
            cores: 0,
        }
    }

    /// Sixteen 64-pixel tiles (65,536 pixels) per submission: enough threads to fill a large
    /// GPU, few enough that results stream back steadily.
    fn tile_batch(&self) -> usize {
        16
    }

    fn render_tiles(
        &self,
        scene: &WorkerScene,
        tiles: &[Tile],
    ) -> Result<Vec<TileImage>, BackendError> {
        Self::check_integrator(scene)?;
        let gpu = self.scene(scene)?;
        self.tracer
            .render_tiles(&self.ctx, &gpu, tiles)
            .map_err(device_error)
    }

    fn render_tile_samples(
        &self,
        scene: &WorkerScene,
        tile: Tile,
        samples: std::ops::Range<u32>,
    ) -> Result<TileSums, BackendError> {
        Self::check_integrator(scene)?;
        let gpu = self.scene(scene)?;
        let mut sums = self
            .tracer
            .render_tile_sums(&self.ctx, &gpu, &[tile], samples)
            .map_err(device_error)?;
        sums.pop()
            .ok_or_else(|| BackendError::Device("the device returned no sums for the tile".into()))
    }

    fn solve_lb(
        &self,
        species: &SpeciesModel,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut (dyn FnMut(Progress) + Send),
    ) -> Result<LbSpeciesLight, BackendError> {
        // The active box of a species never exceeds its cube.
        let site_count = u64::from(settings.lattice_size).pow(3);
        let solver = self.lb_solver(site_count)?;
        let channel = GpuChannelSolver {
            ctx: &self.ctx,
            solver: &solver,
        };
        LbSpeciesLight::solve_with_solver(species, settings, lights, progress, &channel)
            .map(|(light, _)| light)
            .map_err(|e| match e {
                // The device failed: the coordinator retries the task on another worker.
                LbError::Channel { .. } => BackendError::Device(format!(
                    "lattice-Boltzmann solve on {}: {e}",
                    self.ctx.adapter.name
                )),
                other => BackendError::from(other),
            })
    }
}
