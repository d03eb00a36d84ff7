//! The `Backend` trait: what a worker needs from one compute adapter, and the types that cross it.
//!
//! A worker runs one task loop per adapter; each loop owns one `Box<dyn Backend>`. The CPU backend
//! ([`cpu::CpuBackend`]) is the reference and is always available; the wgpu backend (in
//! `backend/wgpu*`) runs the same algorithms on a GPU. Both receive a scene that the worker has
//! already prepared once per scene digest ([`WorkerScene`]) and render whole tiles, so a backend may
//! cache device-side uploads keyed by [`WorkerScene::digest_hex`].
//!
//! Lattice-Boltzmann solve tasks (one species' lighting) go through [`Backend::solve_lb`], so a
//! GPU worker can run them on its device and a CPU worker on the core solver.

pub mod cpu;
pub mod wgpu;

use std::sync::Arc;

use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbSpeciesLight, Progress, SceneLights};
use sylva_core::render::PreparedScene;
use sylva_core::species::SpeciesModel;
use sylva_core::tile::{Tile, TileImage, TileSums};

/// Which implementation a backend is; reported to the coordinator in the worker's hello.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendKind {
    /// The multi-threaded CPU reference (rayon over all cores).
    Cpu,
    /// WGSL kernels through wgpu.
    Wgpu,
}

impl BackendKind {
    /// The protocol spelling: `cpu` or `wgpu`.
    pub fn as_str(self) -> &'static str {
        match self {
            BackendKind::Cpu => "cpu",
            BackendKind::Wgpu => "wgpu",
        }
    }
}

/// The kind of device behind a backend.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterType {
    /// The host CPU (the CPU backend, or a software GPU driver such as lavapipe).
    Cpu,
    /// A GPU with its own memory.
    DiscreteGpu,
    /// A GPU sharing host memory.
    IntegratedGpu,
    /// A virtualised GPU.
    VirtualGpu,
    /// Anything else.
    Other,
}

impl AdapterType {
    /// The protocol spelling, e.g. `discrete_gpu`.
    pub fn as_str(self) -> &'static str {
        match self {
            AdapterType::Cpu => "cpu",
            AdapterType::DiscreteGpu => "discrete_gpu",
            AdapterType::IntegratedGpu => "integrated_gpu",
            AdapterType::VirtualGpu => "virtual_gpu",
            AdapterType::Other => "other",
        }
    }
}

/// What an adapter is and can do; becomes the worker's `Capabilities`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AdapterInfo {
    /// Which backend drives the adapter.
    pub backend: BackendKind,
    /// Human-readable adapter name (CPU model or GPU name).
    pub adapter_name: String,
    /// The kind of device.
    pub adapter_type: AdapterType,
    /// Memory available for scenes, bytes; 0 when unknown.
    pub memory_bytes: u64,
    /// Threads the backend uses (CPU) or compute units (GPU) when known; 0 when unknown.
    pub cores: u32,
}

/// A scene prepared once on this worker (species generated or loaded, BVHs built) and shared by
/// every task of that scene digest.
#[derive(Clone)]
pub struct WorkerScene {
    /// Names the preparation: the lowercase hexadecimal sha256 of the scene blob, combined with
    /// the digests of the species lighting blobs for LB-lit scenes. Stable across jobs, so a
    /// backend can key device uploads by it.
    pub digest_hex: String,
    /// The prepared scene.
    pub prepared: Arc<PreparedScene>,
}

/// Why a backend could not do a task. The worker reports it to the coordinator, which retries the
/// task elsewhere.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    /// The device failed (lost, out of memory, a kernel error).
    #[error("device error: {0}")]
    Device(String),
    /// The task asks for something this backend does not implement.
    #[error("not supported by this backend: {0}")]
    Unsupported(String),
    /// A lattice-Boltzmann solve failed (bad settings, a mesh that cannot be voxelised, no
    /// convergence).
    #[error("lattice-Boltzmann solve: {0}")]
    Solve(String),
}

impl From<sylva_core::lb::species::LbError> for BackendError {
    /// A failed channel solve of a non-CPU solver is the device's failure; anything else (bad
    /// settings, a mesh that cannot be voxelised, no convergence) the solve's.
    fn from(e: sylva_core::lb::species::LbError) -> Self {
        match e {
            sylva_core::lb::species::LbError::Channel { .. } => BackendError::Device(e.to_string()),
            other => BackendError::Solve(other.to_string()),
        }
    }
}

/// One compute adapter. Implementations are used from one worker task loop at a time but must be
/// `Send + Sync` so the loop can run them on a blocking thread.
pub trait Backend: Send + Sync + 'static {
    /// What the adapter is, for the worker's hello.
    fn describe(&self) -> AdapterInfo;

    /// Renders `tiles` of `scene`, returning one image per tile in the same order. The CPU backend's
    /// result for a tile is bit-identical whatever the other tiles in the call (Decision 4).
    fn render_tiles(
        &self,
        scene: &WorkerScene,
        tiles: &[Tile],
    ) -> Result<Vec<TileImage>, BackendError>;

    /// The per-pixel sums of samples `samples` of `tile` (whole canonical sample groups of the
    /// scene's `samples_per_pixel`, checked by the caller): one pass of a progressive render,
    /// summed in the canonical order of [`sylva_core::tile::sample_passes`] so that the
    /// coordinator's fold of the passes is bit-identical to [`Backend::render_tiles`]' tile on
    /// the same backend and device (the CPU backend and the wgpu backend both do this). The
    /// default declines: a backend that does not implement sample ranges must say so
    /// ([`BackendError::Unsupported`]) rather than render something else.
    fn render_tile_samples(
        &self,
        scene: &WorkerScene,
        tile: Tile,
        samples: std::ops::Range<u32>,
    ) -> Result<TileSums, BackendError> {
        let _ = (scene, tile);
        Err(BackendError::Unsupported(format!(
            "this backend cannot render a sample range ({samples:?}) of a progressive job"
        )))
    }

    /// How many tile tasks this backend wants in one [`Backend::render_tiles`] call to keep its
    /// device busy. The worker hands it up to this many queued tiles of one scene at a time and
    /// by default keeps twice as many tasks in flight. Default 1 (the CPU backend already spreads
    /// one tile over all its threads).
    fn tile_batch(&self) -> usize {
        1
    }

    /// Voxelises `species` and solves its lattice-Boltzmann lighting (sky and sun basis, three
    /// channels, optics from its textures) for `settings` and `lights`, calling `progress` as
    /// channel solves finish. The result's key is `species_key(species, settings, lights)`.
    fn solve_lb(
        &self,
        species: &SpeciesModel,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut (dyn FnMut(Progress) + Send),
    ) -> Result<LbSpeciesLight, BackendError>;
}
