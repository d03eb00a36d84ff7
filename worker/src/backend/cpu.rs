//! The CPU backend: `sylva_core::render::render_tile` on a rayon pool that uses every core. This is
//! the exact reference that every other backend is compared with.

use rayon::prelude::*;
use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbSpeciesLight, Progress, SceneLights};
use sylva_core::species::SpeciesModel;
use sylva_core::tile::{Tile, TileImage, TileSums};

use super::{AdapterInfo, AdapterType, Backend, BackendError, BackendKind, WorkerScene};

/// Renders on the host CPU with a private rayon pool.
pub struct CpuBackend {
    /// The pool tiles are rendered on; private so that several CPU workers in one process (the
    /// embedded mode, the tests) can be sized independently.
    pool: rayon::ThreadPool,
    /// Threads in `pool`.
    threads: usize,
}

impl CpuBackend {
    /// A backend with `threads` threads, or one per core when `None`.
    pub fn new(threads: Option<usize>) -> Result<Self, BackendError> {
        let threads = threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
            .max(1);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("sylva-cpu-{i}"))
            .build()
            .map_err(|e| {
                BackendError::Device(format!("cannot start {threads} render threads: {e}"))
            })?;
        Ok(Self { pool, threads })
    }
}

impl Backend for CpuBackend {
    fn describe(&self) -> AdapterInfo {
        AdapterInfo {
            backend: BackendKind::Cpu,
            adapter_name: cpu_model_name(),
            adapter_type: AdapterType::Cpu,
            memory_bytes: host_memory_bytes(),
            cores: u32::try_from(self.threads).unwrap_or(u32::MAX),
        }
    }

    fn render_tiles(
        &self,
        scene: &WorkerScene,
        tiles: &[Tile],
    ) -> Result<Vec<TileImage>, BackendError> {
        let prepared = &scene.prepared;
        Ok(self.pool.install(|| {
            tiles
                .par_iter()
                .map(|&t| sylva_core::render::render_tile(prepared, t))
                .collect()
        }))
    }

    fn render_tile_samples(
        &self,
        scene: &WorkerScene,
        tile: Tile,
        samples: std::ops::Range<u32>,
    ) -> Result<TileSums, BackendError> {
        let prepared = &scene.prepared;
        Ok(self
            .pool
            .install(|| sylva_core::render::render_tile_samples(prepared, tile, samples)))
    }

    fn solve_lb(
        &self,
        species: &SpeciesModel,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut (dyn FnMut(Progress) + Send),
    ) -> Result<LbSpeciesLight, BackendError> {
        self.pool
            .install(|| LbSpeciesLight::solve(species, settings, lights, progress))
            .map(|(light, _stats)| light)
            .map_err(BackendError::from)
    }
}

/// The CPU model from `/proc/cpuinfo`, or a generic name elsewhere.
fn cpu_model_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| {
            text.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| format!("{} CPU", std::env::consts::ARCH))
}

/// Total host memory from `/proc/meminfo`, bytes; 0 when unknown.
fn host_memory_bytes() -> u64 {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|text| {
            let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
            let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
            Some(kib * 1024)
        })
        .unwrap_or(0)
}
