//! The coordinator's own language: what clients submit ([`JobSpec`]), what goes down a worker's
//! downlink ([`Assignment`], [`WorkerCommand`]), what comes up from it ([`WorkerEvent`],
//! [`TaskResult`]), and what watchers and listings see ([`JobStatus`], [`JobEvent`],
//! [`WorkerStatus`]).
//!
//! The job store, the worker registry and the result handling speak only these types; the gRPC
//! services convert them to and from the wire in [`crate::convert`].

use std::collections::BTreeMap;
use std::sync::Arc;

use sha2::Digest as _;
use sylva_core::scene::ToneMapper;
use sylva_core::tile::{Tile, TileImage, TileSums};
use sylva_proto::digest::BlobDigest;

use crate::error::CoordinatorError;
pub use crate::scheduler::{AttemptId, JobId, WorkerId};

/// A job's id as users (and the wire) spell it: `job-7-` and 32 hex digits, a 128-bit tag keyed
/// by a secret this process drew at random, so that an id cannot be guessed from another.
pub fn job_id_string(id: JobId) -> String {
    format!("job-{id}-{}", hex::encode(job_id_tag(id)))
}

/// The job a wire id names, if the id is one this process handed out (its tag checks, compared
/// in constant time); `None` for anything else.
pub fn job_id_from_string(s: &str) -> Option<JobId> {
    let (number, tag) = s.strip_prefix("job-")?.split_once('-')?;
    let id: JobId = number.parse().ok()?;
    let mut presented = [0u8; 16];
    hex::decode_to_slice(tag, &mut presented).ok()?;
    crate::auth::constant_time_eq(&presented, &job_id_tag(id)).then_some(id)
}

/// The secret keying job-id tags in this process: drawn at random when first needed, or adopted
/// from a state database ([`adopt_job_id_key`]) so that ids survive a restart.
static JOB_ID_KEY: std::sync::OnceLock<[u8; 32]> = std::sync::OnceLock::new();

fn random_job_id_key() -> [u8; 32] {
    let mut key = [0u8; 32];
    // Without the OS random source no id would be unguessable: nothing sensible to go on with.
    getrandom::fill(&mut key).expect("the operating system's random source is unavailable");
    key
}

/// This process's job-id key, drawn at random on first use. A state database without a key of
/// its own records this one, so that coordinators started at the same time in one process (the
/// tests) agree on it instead of racing to adopt keys of their own.
pub(crate) fn process_job_id_key() -> [u8; 32] {
    *JOB_ID_KEY.get_or_init(random_job_id_key)
}

/// Makes `key` (a state database's) this process's job-id key. One process serves one key: it
/// fails if ids were already handed out under another (a second data folder, made by another
/// process, opened in the same process).
pub(crate) fn adopt_job_id_key(key: [u8; 32]) -> Result<(), String> {
    if *JOB_ID_KEY.get_or_init(|| key) == key {
        Ok(())
    } else {
        Err(
            "this process already hands out job ids under another data folder's key; run one \
             coordinator per process"
                .into(),
        )
    }
}

/// The first 128 bits of SHA-256(key ‖ id) under this process's job-id key.
fn job_id_tag(id: JobId) -> [u8; 16] {
    let key = JOB_ID_KEY.get_or_init(random_job_id_key);
    let digest = sha2::Sha256::new()
        .chain_update(key)
        .chain_update(id.to_le_bytes())
        .finalize();
    let mut tag = [0u8; 16];
    tag.copy_from_slice(&digest[..16]);
    tag
}

/// A worker's id as users (and the wire) spell it: `worker-3`.
pub fn worker_id_string(id: WorkerId) -> String {
    format!("worker-{id}")
}

/// A file the scene refers to (a mesh OBJ), uploaded as a blob.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Asset {
    /// The path exactly as the scene file spells it.
    pub path: String,
    /// The file's blob.
    pub digest: BlobDigest,
}

/// A job to render, as a client submits it; its blobs are already in the blob store.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct JobSpec {
    /// A label for listings; may be empty.
    pub name: String,
    /// The name of the token that submitted it (empty in open mode): only it and admins may
    /// see, fetch or cancel the job.
    pub owner: String,
    /// The scene TOML (UTF-8).
    pub scene: BlobDigest,
    /// The files the scene refers to.
    pub assets: Vec<Asset>,
    /// Render progressively: every tile in passes of the canonical sample groups
    /// ([`sylva_core::tile::sample_passes`]), pass 0 of the whole frame first, each pass a tile
    /// task; the final image is bit-identical to the job without it.
    pub progressive: bool,
}

/// An accepted job.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SubmittedJob {
    /// Its id.
    pub job: JobId,
    /// Tile tasks the frames were split into, all frames together.
    pub tiles_total: u32,
    /// Species lighting solves scheduled before the tiles (stored solves are not counted).
    pub lighting_tasks: u32,
    /// Frames in the job (1 unless its scene has a `[sequence]`).
    pub frames_total: u32,
    /// Passes per tile: 1, or for a progressive job its sample groups.
    pub passes_per_tile: u32,
}

/// What one scheduler task of a job is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TaskKind {
    /// Solve the lighting of the job's `i`-th lighting task (an index into its lighting tasks).
    Lighting(usize),
    /// Render this tile.
    Tile(Tile),
    /// Render samples `samples` of this tile and return their sums: one pass of a progressive
    /// job.
    TilePass {
        /// The pixels.
        tile: Tile,
        /// The pass's samples (one canonical sample group).
        samples: std::ops::Range<u32>,
    },
}

/// The work of one assignment.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TaskSpec {
    /// Render the pixels of one tile.
    Tile(Tile),
    /// Render samples `samples` of one tile and return their sums (a progressive pass).
    TilePass {
        /// The pixels.
        tile: Tile,
        /// The pass's samples (one canonical sample group).
        samples: std::ops::Range<u32>,
    },
    /// Solve one species' lattice-Boltzmann lighting.
    Lighting {
        /// Index of the species in the scene's `[[species]]` list.
        species_index: usize,
        /// The species' name, for logs and errors.
        species_name: String,
    },
}

/// One task leased to one worker: everything the worker needs to run it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Assignment {
    /// The lease; echoed in the worker's result or failure. A retry is a new attempt.
    pub attempt: AttemptId,
    /// The task's job.
    pub job: JobId,
    /// The scene blob.
    pub scene: BlobDigest,
    /// The scene's files.
    pub assets: Vec<Asset>,
    /// What to do.
    pub task: TaskSpec,
    /// For a tile of a scene lit by lattice-Boltzmann: every species' solved lighting, in scene
    /// order. Empty for lighting tasks and for scenes that need
    /// no LB lighting (ambient model, path integrator).
    pub lighting: Vec<BlobDigest>,
    /// How long the lease lasts before the attempt is abandoned and the task retried elsewhere.
    pub deadline: std::time::Duration,
}

/// What the coordinator sends down a worker's downlink.
#[derive(Debug)]
pub enum WorkerCommand {
    /// Run this task (consumes one of the worker's credits).
    Assign(Assignment),
    /// Drop these attempts; their results would be discarded.
    Cancel(Vec<AttemptId>),
    /// The results of these attempts are dealt with durably (see `ResultAck` in worker.proto).
    Ack(Vec<AttemptId>),
    /// End the worker's stream with this error.
    Close(CoordinatorError),
}

/// A finished task's result, decoded from the wire.
#[derive(Clone, Debug, PartialEq)]
pub enum TaskResult {
    /// A tile's pixels.
    Tile(TileImage),
    /// A progressive pass's per-pixel sums.
    Sums(TileSums),
    /// A species lighting blob in the sylva-lb format (checked by the coordinator before use).
    Lighting(Vec<u8>),
}

/// What a connected worker tells the coordinator.
#[derive(Clone, Debug, PartialEq)]
pub enum WorkerEvent {
    /// Proof of life.
    Heartbeat,
    /// The worker accepts this many more assignments.
    Credit(u32),
    /// The worker takes no new tasks.
    Drain,
    /// An attempt finished with this result.
    Finished {
        /// The attempt, as in its assignment.
        attempt: AttemptId,
        /// Its result.
        result: TaskResult,
    },
    /// An attempt failed.
    Failed {
        /// The attempt, as in its assignment.
        attempt: AttemptId,
        /// What kind of failure, which decides the retry.
        kind: FailureKind,
        /// What went wrong, with context.
        error: String,
    },
}

/// What kind of failure a worker reported (proto `FailureKind`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FailureKind {
    /// Might work on another try (also what a result that fails the coordinator's checks is).
    Transient,
    /// The worker's backend cannot run the task.
    Unsupported,
    /// No worker can: the scene or its assets are bad.
    Fatal,
    /// The lighting of species `species` (its index in the scene) could not be attached.
    LightingUnusable {
        /// The species' index in the scene's `[[species]]` list.
        species: usize,
    },
}

/// What a worker's adapter can do, as reported in its hello.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Capabilities {
    /// The backend kind: "cpu" or "wgpu".
    pub backend: String,
    /// Human-readable adapter name.
    pub adapter_name: String,
    /// Adapter type: "cpu", "discrete_gpu", "integrated_gpu", "virtual_gpu" or "other".
    pub adapter_type: String,
    /// Memory usable for scenes, bytes; 0 when unknown.
    pub memory_bytes: u64,
    /// CPU threads or compute units; 0 when unknown.
    pub cores: u32,
    /// The worker's software version.
    pub version: String,
}

/// Who a connecting worker is.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct WorkerHello {
    /// A name for listings; need not be unique.
    pub name: String,
    /// What its adapter can do.
    pub capabilities: Capabilities,
    /// The worker loop's key across its reconnects (empty: none given); its failure counts and
    /// blocklists are kept under it.
    pub key: String,
}

/// The longest worker key a hello may carry, in bytes.
pub const MAX_WORKER_KEY_BYTES: usize = 64;

/// Where a job is, including the step after its last tile.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum JobState {
    /// Tasks remain.
    Running,
    /// Every tile is in; the outputs are being encoded.
    Finalizing,
    /// Outputs ready.
    Succeeded,
    /// Failed with this error.
    Failed(String),
    /// Cancelled by a client.
    Cancelled,
}

impl JobState {
    /// Whether the job has ended (succeeded, failed or cancelled).
    pub fn ended(&self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed(_) | JobState::Cancelled
        )
    }
}

/// A job's progress counters and rates.
#[derive(Clone, Debug, PartialEq)]
pub struct Progress {
    /// Tiles in the framebuffer.
    pub tiles_done: u32,
    /// Tiles in the job.
    pub tiles_total: u32,
    /// Tiles per second since submission.
    pub tiles_per_s: f64,
    /// Estimated seconds until the last tile; negative when unknown.
    pub eta_s: f64,
    /// Seconds since submission (until the end, once ended).
    pub elapsed_s: f64,
    /// Tasks completed for this job by each worker.
    pub tasks_per_worker: BTreeMap<WorkerId, u32>,
    /// Sum of the finished tiles' rays.
    pub rays_cast: u64,
    /// Failed attempts so far.
    pub failed_attempts: u32,
    /// Species lighting solves finished.
    pub lighting_done: u32,
    /// Species lighting solves the job needs.
    pub lighting_total: u32,
    /// Frames in the job (1 unless its scene has a `[sequence]`).
    pub frames_total: u32,
    /// Frames whose every tile is in.
    pub frames_done: u32,
    /// Tiles in the framebuffer per frame (frame order; `tiles_total / frames_total` each at
    /// most).
    pub frame_tiles_done: Vec<u32>,
    /// Passes per tile: 1, or for a progressive job its sample groups.
    pub passes_per_tile: u32,
    /// Pass tasks folded into their tiles (equal to `tiles_done` at one pass per tile).
    pub passes_done: u32,
    /// Pass tasks in the job: `tiles_total × passes_per_tile`.
    pub passes_total: u32,
}

/// A job's state and progress.
#[derive(Clone, Debug, PartialEq)]
pub struct JobStatus {
    /// Its id.
    pub job: JobId,
    /// The label given at submission.
    pub name: String,
    /// The name of the token that submitted it (empty in open mode).
    pub owner: String,
    /// Where it is.
    pub state: JobState,
    /// Its counters.
    pub progress: Progress,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

/// A finished tile for watchers, or a progressive job's tile after a pass (its estimate from
/// the samples so far): its linear pixels (shared, not copied per watcher) and the job's display
/// transform, so that each watcher tone-maps only the layer it shows, outside the hub's lock
/// ([`TilePreview::rgb8`] for the gRPC preview, the dashboard for its layers).
#[derive(Clone, Debug, PartialEq)]
pub struct TilePreview {
    /// Where it belongs.
    pub tile: Tile,
    /// The frame it belongs to (0-based; 0 for a single-frame job).
    pub frame: u32,
    /// Its pixels and AOVs, in the tile's own coordinates.
    pub image: Arc<TileImage>,
    /// The job's exposure, stops.
    pub exposure_ev: f32,
    /// The job's tone mapper.
    pub tone_mapper: ToneMapper,
    /// Dispatch-to-result time of the attempts that rendered it (every pass so far), seconds
    /// (0 when unknown).
    pub seconds: f32,
    /// Samples per pixel in this estimate (the scene's count once the tile is finished).
    pub samples: u32,
    /// Passes folded into it, 1-based (the job's passes per tile once finished).
    pub passes_done: u32,
}

impl TilePreview {
    /// The tone-mapped 8-bit sRGB preview: RGB triples of `combined`, row-major within the
    /// tile, as the job's PNG encodes them.
    pub fn rgb8(&self) -> Vec<u8> {
        self.image
            .combined
            .iter()
            .flat_map(|&c| {
                sylva_core::tonemap::to_display_srgb8(c, self.exposure_ev, self.tone_mapper)
            })
            .collect()
    }
}

/// A failed attempt of a job, as listings show it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FailureNote {
    /// Which task (its label: the tile and frame, or the species solve).
    pub task: String,
    /// The worker's name.
    pub worker: String,
    /// The failure's kind (`transient`, `fatal`, `unsupported`, …).
    pub kind: &'static str,
    /// What the worker (or the coordinator) said.
    pub message: String,
}

/// A finished tile's place and cost, for the per-tile timing map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TileTiming {
    /// The frame (0-based).
    pub frame: u32,
    /// Where it is in its frame.
    pub tile: Tile,
    /// Dispatch-to-result time of the attempt that rendered it, seconds.
    pub seconds: f32,
}

/// A job with what a dashboard shows beyond its status.
#[derive(Clone, Debug, PartialEq)]
pub struct JobDetail {
    /// State and counters.
    pub status: JobStatus,
    /// The latest failed attempts, oldest first (at most [`MAX_FAILURE_NOTES`]).
    pub failures: Vec<FailureNote>,
    /// Every finished tile with its time, in the order they finished.
    pub tiles: Vec<TileTiming>,
}

/// The most failed attempts a job keeps for listings (every failure is also in the state
/// store and the log).
pub const MAX_FAILURE_NOTES: usize = 20;

/// The most characters of a failure's message a listing keeps.
pub const MAX_FAILURE_NOTE_CHARS: usize = 2000;

/// A layer of a job's frame a live view can show.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ViewLayer {
    /// The beauty image.
    Combined,
    /// Local illumination (sun with shadows).
    Direct,
    /// The indirect light without its ambient part (lattice-Boltzmann light; for the path
    /// integrator every bounce).
    Indirect,
    /// Primary hit distance.
    Depth,
    /// World-space normal of the primary hit.
    Normal,
}

/// Pixels of one layer of a frame as they stand, for a live view: linear values (depth in
/// the first channel) and which pixels are rendered yet.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerPixels {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// One value per pixel, row-major.
    pub values: Vec<[f32; 3]>,
    /// Whether each pixel is rendered.
    pub covered: Vec<bool>,
    /// The job's exposure, stops.
    pub exposure_ev: f32,
    /// The job's tone mapper.
    pub tone_mapper: ToneMapper,
}

/// One event for a job's watchers.
#[derive(Clone, Debug, PartialEq)]
pub enum JobEvent {
    /// Counters after a change (throttled to 10 per second).
    Progress(JobStatus),
    /// A tile entered the framebuffer, or a pass of a progressive job's tile was folded in.
    Tile(TilePreview),
    /// The job ended; nothing follows.
    Finished(JobStatus),
}

/// A connected worker, for listings.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WorkerStatus {
    /// Its id.
    pub worker: WorkerId,
    /// The name from its hello.
    pub name: String,
    /// What it can do.
    pub capabilities: Capabilities,
    /// Tasks leased to it now.
    pub tasks_in_flight: u32,
    /// Tasks it completed.
    pub tasks_done: u64,
    /// Attempts it failed.
    pub tasks_failed: u64,
    /// True after its drain message.
    pub draining: bool,
    /// What it runs now: its leased tasks.
    pub current_tasks: Vec<CurrentTask>,
    /// Milliseconds since it was last heard from (heartbeat or any message).
    pub last_seen_ms: u64,
}

/// A task a worker runs now.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CurrentTask {
    /// Its job.
    pub job: JobId,
    /// The job's owner (who may see which job it is).
    pub owner: String,
    /// The task (its tile and frame, or species solve).
    pub label: String,
}

impl CurrentTask {
    /// How a listing for `caller` names it: its job and task for the job's owner and admins,
    /// nothing that identifies another user's job (job ids are secrets) for anyone else.
    pub fn describe_for(&self, caller: &crate::auth::Caller) -> String {
        if caller.may_access(&self.owner) {
            format!("job {}: {}", job_id_string(self.job), self.label)
        } else {
            "another user's task".to_string()
        }
    }
}

/// The encoded outputs of a finished job: files in the coordinator's data folder, kept until the
/// job is forgotten and streamed to clients in chunks.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Outputs {
    /// Linear OpenEXR with AOV layers.
    pub exr: OutputFile,
    /// Tone-mapped 8-bit sRGB PNG.
    pub png: OutputFile,
    /// The outputs of the second and later frames of a sequence job (empty for one frame).
    pub later_frames: Vec<FrameFiles>,
}

/// The two output files of one frame of a sequence job.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameFiles {
    /// Linear OpenEXR with AOV layers.
    pub exr: OutputFile,
    /// Tone-mapped 8-bit sRGB PNG.
    pub png: OutputFile,
}

impl Outputs {
    /// Bytes of every file together.
    pub fn size_bytes(&self) -> u64 {
        self.exr.digest.size_bytes
            + self.png.digest.size_bytes
            + self
                .later_frames
                .iter()
                .map(|f| f.exr.digest.size_bytes + f.png.digest.size_bytes)
                .sum::<u64>()
    }

    /// How many frames have outputs.
    pub fn frames(&self) -> usize {
        1 + self.later_frames.len()
    }

    /// The EXR and PNG of frame `frame` (0-based), if the job has it.
    pub fn frame(&self, frame: usize) -> Option<(&OutputFile, &OutputFile)> {
        match frame {
            0 => Some((&self.exr, &self.png)),
            n => self.later_frames.get(n - 1).map(|f| (&f.exr, &f.png)),
        }
    }
}

/// One encoded output on disk.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OutputFile {
    /// Where it is.
    pub path: std::path::PathBuf,
    /// Its sha256 and size, sent ahead of its bytes and checked as they are read.
    pub digest: BlobDigest,
}
