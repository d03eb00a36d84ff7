//! The job store: every job the coordinator knows (its scene, tasks, frame, progress counters,
//! watchers, outputs, and the blobs and files it holds) and the species lighting solves kept for
//! reuse across jobs. Admission decides where a job's frame is assembled (memory or disk, see
//! [`crate::frame_store`]) within the budgets.
//!
//! A progressive job ([`JobSpec::progressive`]) renders each tile in passes, one per canonical
//! sample group ([`sample_passes`]), each pass a scheduler task; the record folds a tile's pass
//! sums in pass order (holding a pass that arrives before its turn), shows watchers the tile's
//! estimate after each pass, and puts the tile in the frame once its last pass is folded. The
//! partial sums live only in memory, 56 bytes per pixel of every tile with some passes in (and
//! as much again per held pass): after a restart such a tile is rendered again from its first
//! pass, while finished tiles are recovered as for any job.
//!
//! It speaks only domain types: a [`JobSpec`] comes in, [`Assignment`]s, [`JobStatus`]es and
//! [`JobEvent`]s go out. It knows nothing of the scheduler's leases or of workers' streams; the
//! hub ties the three together.

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use sylva_core::output::Framebuffer;
use sylva_core::scene::Scene;
use sylva_core::tile::{sample_passes, split_frame, Tile, TileImage, TileSums};
use sylva_proto::digest::BlobDigest;
use tokio::sync::broadcast;

use crate::blob_store::{BlobPins, BlobStore};
use crate::config::AdmissionLimits;
use crate::domain::{
    job_id_string, Asset, Assignment, FailureNote, JobDetail, JobEvent, JobId, JobSpec, JobState,
    JobStatus, LayerPixels, Outputs, Progress, TaskKind, TaskSpec, TilePreview, TileTiming,
    ViewLayer, WorkerId, MAX_FAILURE_NOTES, MAX_FAILURE_NOTE_CHARS,
};
use crate::error::CoordinatorError;
use crate::frame_store::{disk_bytes_for, FrameTarget, JobFiles, Placement};
use crate::lighting::{solve_keys, LightingTask, SolveKey};
use crate::scheduler::{CostClass, TaskCost};
use sylva_core::disk_frame::TileChecksum;

/// How many events a watcher may fall behind before it misses some (previews and progress only:
/// the final event is always the last one sent).
const WATCH_BUFFER_EVENTS: usize = 1024;

/// The shortest gap between two progress broadcasts of one job.
const PROGRESS_INTERVAL: Duration = Duration::from_millis(100);

/// The most bytes the single-frame scenes of one sequence job may take together (each frame's
/// scene is a blob of its own, which workers fetch).
pub(crate) const MAX_SEQUENCE_SCENE_BYTES: u64 = 256 << 20;

/// How many times one species' lighting may be solved again within one job because workers could
/// not attach it.
pub(crate) const MAX_LIGHTING_REDOS: u32 = 2;

/// What a report that a species' lighting could not be attached leads to.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum LightingRedo {
    /// Solve it again: forget the stored solution, add a lighting task.
    Plan,
    /// It is being solved again already: the tile just waits for that.
    Pending,
    /// Not solved again, for this reason (the species has no lighting here, or was solved again
    /// [`MAX_LIGHTING_REDOS`] times in this job, when the reports are more likely the reporting
    /// worker's fault than the lighting's): the report is an ordinary failure.
    Refused(String),
}

/// A submission whose scene parsed and whose blobs are all in the store; not yet a job.
pub(crate) struct ValidJob {
    name: String,
    owner: String,
    /// The scene file's text (recorded in the state database).
    scene_toml: String,
    scene: Scene,
    scene_digest: BlobDigest,
    assets: Vec<Asset>,
    /// The tiles of one frame (every frame has the same).
    tiles: Vec<Tile>,
    /// Its frames: their scenes and lighting.
    frames: FramePlan,
    /// Rendered progressively ([`JobSpec::progressive`]).
    progressive: bool,
}

/// The frames of a job: the scene blob each frame's tiles name and the solve keys of its
/// species. One frame (no `[sequence]`) names the submitted scene itself; a sequence's frames
/// name their single-frame scenes ([`Scene::frame`]), derived deterministically and stored as
/// blobs at admission (and again at recovery).
pub(crate) struct FramePlan {
    /// The scene blob of each frame.
    scenes: Vec<BlobDigest>,
    /// The distinct solve-key lists (one key per species) among the frames; empty lists when
    /// the scene needs no LB lighting.
    key_sets: Vec<Vec<SolveKey>>,
    /// Per frame, its index in `key_sets`.
    frame_set: Vec<usize>,
    /// The frame scene blobs, pinned (none for one frame, or for an ended recovered job).
    pins: Option<BlobPins>,
}

impl FramePlan {
    /// Derives the frames of valid `scene` (blob `digest`, files `assets`); with `blobs`, stores
    /// each sequence frame's scene text as a pinned blob.
    fn derive(
        scene: &Scene,
        digest: BlobDigest,
        assets: &[Asset],
        blobs: Option<&Arc<BlobStore>>,
    ) -> Result<Self, CoordinatorError> {
        let count = scene.frame_count();
        // The solve keys depend on the sun only through its elevation: one list per elevation,
        // computed on the scene without its instances (they do not enter the keys).
        let mut light = scene.clone();
        light.instances = Vec::new();
        let mut by_elevation: HashMap<u32, usize> = HashMap::new();
        let (mut key_sets, mut frame_set) = (Vec::new(), Vec::new());
        let mut scenes = Vec::new();
        let mut pins: Option<BlobPins> = None;
        let invalid =
            |e: sylva_core::scene::SceneError| CoordinatorError::InvalidScene(e.to_string());
        for f in 0..count {
            let frame_light = light.frame(f).map_err(invalid)?;
            let bits = frame_light.sun.elevation_deg.to_bits();
            let set = *by_elevation.entry(bits).or_insert_with(|| {
                key_sets.push(if scene.wants_lb() {
                    solve_keys(&frame_light, assets)
                } else {
                    Vec::new()
                });
                key_sets.len() - 1
            });
            frame_set.push(set);
            if scene.sequence.is_none() {
                scenes.push(digest);
                continue;
            }
            let text = scene.frame(f).map_err(invalid)?.to_toml_string();
            scenes.push(BlobDigest::of(text.as_bytes()));
            if let Some(store) = blobs {
                let pin = store.insert_pinned(text.as_bytes())?;
                match pins.as_mut() {
                    Some(p) => p.absorb(pin),
                    None => pins = Some(pin),
                }
            }
        }
        Ok(Self {
            scenes,
            key_sets,
            frame_set,
            pins,
        })
    }
}

impl ValidJob {
    /// Checks a submission against the blob store: the scene blob is present, UTF-8 and a valid
    /// scene, every asset is present and every mesh species has its asset.
    pub(crate) fn check(
        spec: JobSpec,
        blobs: &Arc<BlobStore>,
        limits: &AdmissionLimits,
    ) -> Result<Self, CoordinatorError> {
        let scene_bytes = blobs.get(&spec.scene).map_err(|e| match e {
            CoordinatorError::MissingBlob { digest, .. } => CoordinatorError::MissingBlob {
                what: "scene".into(),
                digest,
            },
            other => other,
        })?;
        let text = std::str::from_utf8(&scene_bytes)
            .map_err(|e| CoordinatorError::InvalidScene(format!("scene is not UTF-8 text: {e}")))?;
        let scene = Scene::from_toml_str(text)
            .map_err(|e| CoordinatorError::InvalidScene(e.to_string()))?;
        for a in &spec.assets {
            if !blobs.contains(&a.digest) {
                return Err(CoordinatorError::MissingBlob {
                    what: format!("asset {:?}", a.path),
                    digest: a.digest,
                });
            }
        }
        for s in &scene.species {
            if let Some(file) = s.file() {
                let path = file.to_string_lossy();
                if !spec.assets.iter().any(|a| a.path == path) {
                    let kind = if s.gltf.is_some() {
                        "glTF file"
                    } else {
                        "mesh"
                    };
                    return Err(CoordinatorError::InvalidArgument(format!(
                        "species {:?} uses {kind} {path:?}, which is not among the submitted assets",
                        s.name
                    )));
                }
            }
        }
        let passes = passes_of(&scene, spec.progressive).len();
        price(&scene, text.len(), passes, limits)?;
        let tiles = split_frame(
            scene.camera.width,
            scene.camera.height,
            scene.render.tile_size,
        );
        let frames = FramePlan::derive(&scene, spec.scene, &spec.assets, Some(blobs))?;
        Ok(Self {
            name: spec.name,
            owner: spec.owner,
            scene_toml: text.to_string(),
            scene,
            scene_digest: spec.scene,
            assets: spec.assets,
            tiles,
            frames,
            progressive: spec.progressive,
        })
    }

    /// A job recovered from the state database: its scene text parses (it was checked at
    /// submission; the limits of that time admitted it). With `blobs` (a job to resume), a
    /// sequence's frame scenes are stored again.
    pub(crate) fn restored(
        name: String,
        owner: String,
        scene_toml: String,
        scene_digest: BlobDigest,
        assets: Vec<Asset>,
        progressive: bool,
        blobs: Option<&Arc<BlobStore>>,
    ) -> Result<Self, CoordinatorError> {
        let scene = Scene::from_toml_str(&scene_toml)
            .map_err(|e| CoordinatorError::InvalidScene(e.to_string()))?;
        let tiles = split_frame(
            scene.camera.width,
            scene.camera.height,
            scene.render.tile_size,
        );
        let frames = FramePlan::derive(&scene, scene_digest, &assets, blobs)?;
        Ok(Self {
            name,
            owner,
            scene_toml,
            scene,
            scene_digest,
            assets,
            tiles,
            frames,
            progressive,
        })
    }

    /// The scene file's text, its digest and the job's assets (what the state database records).
    pub(crate) fn recorded_parts(&self) -> (&str, BlobDigest, &[Asset]) {
        (&self.scene_toml, self.scene_digest, &self.assets)
    }

    /// Whether the job renders progressively (recorded in the state database too).
    pub(crate) fn progressive(&self) -> bool {
        self.progressive
    }
}

impl ValidJob {
    /// The width and height of what the job's tiles are assembled into, pixels: one frame, or
    /// a sequence's frames stacked from top to bottom (frame `f` at rows `f·height..`).
    pub(crate) fn frame_size(&self) -> (u32, u32) {
        stack_size(&self.scene)
    }

    /// The disk the job may take with its frames placed as `placement` says: every frame's
    /// outputs and, on disk, the scratch file of the stack ([`disk_bytes_for`]).
    pub(crate) fn disk_bytes(&self, placement: Placement) -> u64 {
        let frames = self.scene.frame_count();
        disk_bytes_for(
            placement,
            self.scene.camera.width,
            self.scene.camera.height,
            frames,
        )
    }
}

/// The sample ranges of each tile's passes: the canonical groups of a progressive job, one range
/// of every sample otherwise.
fn passes_of(scene: &Scene, progressive: bool) -> Vec<Range<u32>> {
    let n = scene.render.samples_per_pixel;
    let groups = sample_passes(n);
    if progressive && !groups.is_empty() {
        groups
    } else {
        std::iter::once(0..n).collect()
    }
}

/// The size of a scene's stack of frames: its frames one below the other.
fn stack_size(scene: &Scene) -> (u32, u32) {
    let frames = scene.frame_count();
    // Priced at admission: frames × pixels is within max_frame_pixels, far below u32::MAX rows.
    (
        scene.camera.width,
        scene.camera.height.saturating_mul(frames),
    )
}

/// Checks what a valid scene (of `text_bytes` bytes of TOML) would cost against the per-job
/// limits, before anything is allocated for it: every pass (`passes` per tile) of every frame's
/// tiles counts as a task and every frame's pixels towards the frame size.
fn price(
    scene: &Scene,
    text_bytes: usize,
    passes: usize,
    limits: &AdmissionLimits,
) -> Result<(), CoordinatorError> {
    let (w, h, tile) = (
        scene.camera.width,
        scene.camera.height,
        scene.render.tile_size,
    );
    let frames = u64::from(scene.frame_count());
    // Priced on a frame scene as it is stored (written back with every default spelled out, it
    // can be larger than the submitted text), not on the submitted text.
    let text_bytes = if frames > 1 {
        scene
            .frame(0)
            .map_or(text_bytes, |f| f.to_toml_string().len().max(text_bytes))
    } else {
        text_bytes
    };
    let frame_scene_bytes = frames.saturating_mul(text_bytes as u64);
    if frames > 1 && frame_scene_bytes > MAX_SEQUENCE_SCENE_BYTES {
        return Err(CoordinatorError::TooLarge(format!(
            "{frames} frames of a {text_bytes}-byte frame scene would need about {} MiB of frame \
             scenes, above this coordinator's limit of {} MiB per job; render fewer frames or \
             split the sequence",
            frame_scene_bytes >> 20,
            MAX_SEQUENCE_SCENE_BYTES >> 20
        )));
    }
    let frame_tiles = u64::from(w.div_ceil(tile)) * u64::from(h.div_ceil(tile));
    let tiles = frame_tiles * frames;
    if tiles > 1 && tile < limits.min_tile_size_px {
        return Err(CoordinatorError::TooLarge(format!(
            "render.tile_size = {tile} is below this coordinator's minimum tile size of {} pixels",
            limits.min_tile_size_px
        )));
    }
    // At most one lighting solve per species and frame (frames of equal sun elevation share).
    let tasks = tiles * passes as u64 + scene.species.len() as u64 * frames;
    if tasks > limits.max_tasks_per_job {
        let of_frames = if frames > 1 {
            format!(" over {frames} frames")
        } else {
            String::new()
        };
        let of_passes = if passes > 1 {
            format!(" in {passes} progressive passes")
        } else {
            String::new()
        };
        return Err(CoordinatorError::TooLarge(format!(
            "the job would have up to {tasks} tasks ({tiles} tiles of {tile} px{of_frames}{of_passes}), \
             above this coordinator's limit of {} tasks per job; use larger tiles{}",
            limits.max_tasks_per_job,
            if frames > 1 { " or fewer frames" } else { "" }
        )));
    }
    let pixels = u64::from(w) * u64::from(h) * frames;
    if pixels > limits.max_frame_pixels {
        let what = if frames > 1 {
            format!("{frames} frames of {w}×{h} have")
        } else {
            format!("a {w}×{h} frame has")
        };
        return Err(CoordinatorError::TooLarge(format!(
            "{what} {pixels} pixels, above this coordinator's limit of {} pixels per job \
             (max_frame_pixels)",
            limits.max_frame_pixels
        )));
    }
    Ok(())
}

/// Where an admitted job's frame goes and what it may take on disk.
pub(crate) struct Admitted {
    /// Memory or disk.
    pub(crate) placement: Placement,
    /// Its share of the disk budget ([`disk_bytes_for`]).
    pub(crate) disk_bytes: u64,
    /// Ended jobs forgotten to make room on disk (to be dropped from the scheduler too).
    pub(crate) forgotten: Vec<JobId>,
}

/// What a new job holds besides its scene: its blobs (pinned), its folder and its frame.
pub(crate) struct JobStorage {
    /// The scene and asset blobs, pinned while the job is live.
    pub(crate) pins: BlobPins,
    /// Its folder.
    pub(crate) files: JobFiles,
    /// Its frame, of its placement (none for a recovered job that had ended).
    pub(crate) frame: Option<FrameTarget>,
    /// Its share of the disk budget.
    pub(crate) disk_bytes: u64,
}

/// What the coordinator knows about one job.
pub(crate) struct JobRecord {
    /// The label given at submission.
    pub(crate) name: String,
    /// Who submitted it (a token name; empty in open mode).
    pub(crate) owner: String,
    /// The parsed scene (for its camera and render settings).
    pub(crate) scene: Scene,
    /// The scene blob of each frame, sent with its assignments (for one frame, the submitted
    /// scene).
    frame_scenes: Vec<BlobDigest>,
    /// Per frame, its index in `key_sets`.
    frame_set: Vec<usize>,
    /// The distinct species solves of the job: (species, solve key); `lighting` and
    /// `lighting_redone` are indexed by slot.
    slots: Vec<(usize, SolveKey)>,
    /// Per key set, per species, its slot.
    set_slots: Vec<Vec<usize>>,
    /// The scene's files, sent with every assignment.
    assets: Vec<Asset>,
    /// Species lighting solves. The first `first_lighting_tasks` are scheduler tasks `0..` (before
    /// the tiles); the rest were added while the job ran, to solve again a species whose lighting
    /// no worker could attach ([`JobRecord::redo_lighting`]), and are scheduler tasks after the
    /// tiles.
    lighting_tasks: Vec<LightingTask>,
    /// Lighting tasks planned at submission.
    first_lighting_tasks: usize,
    /// Per slot, how many times its lighting was solved again in this job.
    lighting_redone: Vec<u32>,
    /// The solved lighting blob of every slot once known; filled from the stored solutions at
    /// submission and by the lighting tasks. Empty for scenes that need no LB lighting (ambient
    /// model, path integrator).
    lighting: Vec<Option<BlobDigest>>,
    /// Lighting tasks finished.
    lighting_done: u32,
    /// The tiles of one frame. Tile `i` of the job (frame `f = i / tiles.len()`, its tile
    /// `k = i % tiles.len()`) has one scheduler task per pass `p`, task
    /// `first_lighting_tasks + (f · passes + p) · tiles.len() + k` (frame by frame, and within a
    /// frame pass 0 of every tile before pass 1 of any, so that the scheduler's queue order hands
    /// out the coarse pass of the whole frame first); each depends on the lighting tasks of its
    /// frame's slots.
    tiles: Vec<Tile>,
    /// The sample range of each pass of a tile: one of every sample, or a progressive job's
    /// canonical groups.
    passes: Vec<Range<u32>>,
    /// Rendered progressively: tile tasks are [`TaskKind::TilePass`]es returning sums.
    progressive: bool,
    /// Progressive jobs: the partial sums of every tile with some but not all passes in, by job
    /// tile index. Dropped when the tile is finished or the job ends.
    accumulators: HashMap<u32, TileAccumulator>,
    /// Pass tasks done (folded or held), all tiles together.
    passes_done: u32,
    /// Samples folded per tile, summed over tiles (for a progressive job's ETA).
    samples_folded: u64,
    /// Frames in the job.
    frames: u32,
    /// Tiles in the frame per frame.
    frame_tiles_done: Vec<u32>,
    /// Where tile pixels are assembled (memory or a scratch file; a sequence's frames stacked
    /// from top to bottom, see [`ValidJob::frame_size`]); taken out when the outputs
    /// are encoded, dropped when the job fails or is cancelled.
    frame: Option<FrameTarget>,
    /// Where the frame was assembled.
    placement: Placement,
    /// The folder of its scratch frame and outputs, removed with the job.
    files: JobFiles,
    /// The blobs it uses (scene, assets, species lighting), pinned in the store until it ends.
    blobs: Option<BlobPins>,
    /// Its share of the disk budget: the bound on its scratch frame and outputs while it is live,
    /// its outputs' size once it succeeded, nothing once it failed or was cancelled.
    disk_bytes: u64,
    /// Where the job is.
    pub(crate) state: JobState,
    /// When it was submitted.
    submitted_at: Instant,
    /// When its last tile arrived or it ended otherwise (the end of its elapsed time).
    ended_at: Option<Instant>,
    /// Tiles in the framebuffer.
    tiles_done: u32,
    /// Sum of the finished tiles' rays.
    rays_cast: u64,
    /// Failed attempts so far.
    failed_attempts: u32,
    /// Tasks completed per worker.
    tasks_per_worker: BTreeMap<WorkerId, u32>,
    /// The latest failed attempts (at most [`MAX_FAILURE_NOTES`]), oldest first.
    failures: std::collections::VecDeque<FailureNote>,
    /// Every tile finished in this run of the coordinator, with its time, in order (4 + 16
    /// bytes a tile; tiles recovered after a restart have no time and are not listed).
    tile_timings: Vec<TileTiming>,
    /// Set when the job succeeded.
    pub(crate) outputs: Option<Outputs>,
    /// Progress, previews and the final event go to every watcher.
    events: broadcast::Sender<JobEvent>,
    /// When progress was last broadcast (progress is throttled to [`PROGRESS_INTERVAL`]).
    last_progress_at: Option<Instant>,
}

/// Every job by id, and the lighting solves later jobs reuse.
#[derive(Default)]
pub(crate) struct JobStore {
    jobs: BTreeMap<JobId, JobRecord>,
    /// Finished species lighting solves by solve key: the blob every later job reuses.
    solutions: HashMap<SolveKey, BlobDigest>,
}

impl JobStore {
    /// The job `id`.
    pub(crate) fn get(&self, id: JobId) -> Option<&JobRecord> {
        self.jobs.get(&id)
    }

    /// The job `id`, to update.
    pub(crate) fn get_mut(&mut self, id: JobId) -> Option<&mut JobRecord> {
        self.jobs.get_mut(&id)
    }

    /// The job `id`, or the error a client gets for an unknown id.
    pub(crate) fn find(&self, id: JobId) -> Result<&JobRecord, CoordinatorError> {
        self.get(id)
            .ok_or_else(|| CoordinatorError::UnknownJob(job_id_string(id)))
    }

    /// Checks that `job` fits beside the running jobs and decides where its frame goes: in memory
    /// if it fits the memory budget (per job and for all running jobs), else on disk if it fits
    /// the disk budget, forgetting the outputs of ended jobs, oldest first, where they are in the
    /// way. Also checks the running jobs of its owner.
    /// A durable coordinator assembles every frame on disk (`disk_only`): the scratch file is
    /// what it resumes from after a restart.
    pub(crate) fn admit(
        &mut self,
        job: &ValidJob,
        limits: &AdmissionLimits,
        disk_only: bool,
    ) -> Result<Admitted, CoordinatorError> {
        let own = self
            .jobs
            .values()
            .filter(|j| !j.state.ended() && j.owner == job.owner)
            .count();
        if own >= limits.max_running_jobs_per_owner {
            return Err(CoordinatorError::TooLarge(format!(
                "{own} jobs of {:?} are running, the most one token may have at a time on this \
                 coordinator",
                job.owner
            )));
        }
        let (w, h) = job.frame_size();
        let memory_in_use: u64 = self
            .jobs
            .values()
            .filter(|j| !j.state.ended() && j.placement == Placement::Memory)
            .map(|j| {
                let (w, h) = stack_size(&j.scene);
                Framebuffer::bytes_for(w, h)
            })
            .sum();
        let memory_wanted = Framebuffer::bytes_for(w, h);
        let placement = if !disk_only
            && memory_wanted <= limits.max_job_framebuffer_bytes
            && memory_in_use + memory_wanted <= limits.max_framebuffer_bytes
        {
            Placement::Memory
        } else {
            Placement::Disk
        };
        let disk_wanted = job.disk_bytes(placement);
        let disk_live: u64 = self
            .jobs
            .values()
            .filter(|j| !j.state.ended())
            .map(|j| j.disk_bytes)
            .sum();
        let budget = limits.max_frame_disk_bytes;
        if disk_live.saturating_add(disk_wanted) > budget {
            let left = budget.saturating_sub(disk_live) >> 20;
            return Err(CoordinatorError::TooLarge(match placement {
                Placement::Memory => format!(
                    "the outputs of a {w}×{h} frame need up to {} MiB of disk, and running jobs \
                     leave {left} MiB of this coordinator's frame disk budget of {} MiB \
                     (max_frame_disk_bytes); submit again when a job has finished",
                    disk_wanted >> 20,
                    budget >> 20
                ),
                Placement::Disk => format!(
                    "a {w}×{h} frame needs {} MiB of framebuffer, more than this coordinator's \
                     memory budget allows ({} MiB per job, {} of {} MiB held by running jobs), \
                     and up to {} MiB on disk (scratch frame and outputs), more than the {left} \
                     MiB that running jobs leave of its frame disk budget of {} MiB \
                     (max_frame_disk_bytes); submit again when a job has finished",
                    memory_wanted >> 20,
                    limits.max_job_framebuffer_bytes >> 20,
                    memory_in_use >> 20,
                    limits.max_framebuffer_bytes >> 20,
                    disk_wanted >> 20,
                    budget >> 20
                ),
            }));
        }
        // Ended jobs' outputs make way, oldest first.
        let mut disk_in_use: u64 = self.jobs.values().map(|j| j.disk_bytes).sum();
        let mut forgotten = Vec::new();
        let oldest_ended: Vec<JobId> = self
            .jobs
            .iter()
            .filter(|(_, j)| j.state.ended() && j.disk_bytes > 0)
            .map(|(&id, _)| id)
            .collect();
        for id in oldest_ended {
            if disk_in_use + disk_wanted <= budget {
                break;
            }
            if let Some(j) = self.jobs.remove(&id) {
                disk_in_use -= j.disk_bytes;
                j.files.remove();
                forgotten.push(id);
            }
        }
        if !forgotten.is_empty() {
            tracing::info!(
                jobs = forgotten.len(),
                "outputs of ended jobs forgotten to make room on disk"
            );
        }
        Ok(Admitted {
            placement,
            disk_bytes: disk_wanted,
            forgotten,
        })
    }

    /// Every job, newest first.
    pub(crate) fn newest_first(&self) -> impl Iterator<Item = (JobId, &JobRecord)> {
        self.jobs.iter().rev().map(|(&id, j)| (id, j))
    }

    /// A record for `job` holding `storage`, whose species lighting comes from the stored
    /// solutions where their blob is still in the store (it is pinned with the job's blobs); the
    /// other species get lighting tasks.
    pub(crate) fn new_record(&self, job: ValidJob, storage: JobStorage) -> JobRecord {
        let JobStorage {
            mut pins,
            files,
            frame,
            disk_bytes,
        } = storage;
        let FramePlan {
            scenes: frame_scenes,
            key_sets,
            frame_set,
            pins: frame_pins,
        } = job.frames;
        if let Some(frame_pins) = frame_pins {
            pins.absorb(frame_pins);
        }
        let mut lighting = Vec::new();
        let mut lighting_tasks = Vec::new();
        let mut slots: Vec<(usize, SolveKey)> = Vec::new();
        let mut slot_of: HashMap<(usize, SolveKey), usize> = HashMap::new();
        let mut set_slots = Vec::with_capacity(key_sets.len());
        for (set, keys) in key_sets.iter().enumerate() {
            // The first frame of this set: its scene is what the solve is assigned with.
            let frame = frame_set.iter().position(|&s| s == set).unwrap_or(0);
            let mut species_slots = Vec::with_capacity(keys.len());
            for (i, &key) in keys.iter().enumerate() {
                if let Some(&slot) = slot_of.get(&(i, key)) {
                    species_slots.push(slot);
                    continue;
                }
                let slot = slots.len();
                slots.push((i, key));
                slot_of.insert((i, key), slot);
                species_slots.push(slot);
                let stored = self
                    .solutions
                    .get(&key)
                    .copied()
                    .filter(|d| pins.try_add(d));
                if stored.is_none() {
                    lighting_tasks.push(LightingTask {
                        species: i,
                        species_name: job.scene.species[i].name.clone(),
                        key,
                        frame: u32::try_from(frame).unwrap_or(0),
                    });
                }
                lighting.push(stored);
            }
            set_slots.push(species_slots);
        }
        let frames = u32::try_from(frame_scenes.len()).expect("at most MAX_FRAMES frames");
        let placement = match frame {
            Some(FrameTarget::Memory(_)) => Placement::Memory,
            Some(FrameTarget::Disk(_)) | None => Placement::Disk,
        };
        let passes = passes_of(&job.scene, job.progressive);
        JobRecord {
            first_lighting_tasks: lighting_tasks.len(),
            lighting_redone: vec![0; slots.len()],
            name: job.name,
            owner: job.owner,
            scene: job.scene,
            frame_scenes,
            frame_set,
            slots,
            set_slots,
            frames,
            frame_tiles_done: vec![0; frames as usize],
            assets: job.assets,
            lighting_tasks,
            lighting,
            lighting_done: 0,
            passes,
            progressive: job.progressive,
            accumulators: HashMap::new(),
            passes_done: 0,
            samples_folded: 0,
            tiles: job.tiles,
            frame,
            placement,
            files,
            blobs: Some(pins),
            disk_bytes,
            state: JobState::Running,
            submitted_at: Instant::now(),
            ended_at: None,
            tiles_done: 0,
            rays_cast: 0,
            failed_attempts: 0,
            tasks_per_worker: BTreeMap::new(),
            failures: std::collections::VecDeque::new(),
            tile_timings: Vec::new(),
            outputs: None,
            events: broadcast::channel(WATCH_BUFFER_EVENTS).0,
            last_progress_at: None,
        }
    }

    /// Stores `record` as job `id`.
    pub(crate) fn insert(&mut self, id: JobId, record: JobRecord) {
        self.jobs.insert(id, record);
    }

    /// Records the finished solve of job `id`'s lighting task `index` by `worker` (its blob
    /// `digest`) and keeps it for later jobs; returns its solve key.
    pub(crate) fn record_lighting(
        &mut self,
        id: JobId,
        index: usize,
        worker: WorkerId,
        digest: BlobDigest,
    ) -> Option<SolveKey> {
        let job = self.jobs.get_mut(&id)?;
        let task = &job.lighting_tasks[index];
        let slot = job.slot(task.species, &task.key)?;
        job.lighting[slot] = Some(digest);
        self.solutions.insert(task.key, digest);
        job.lighting_done += 1;
        *job.tasks_per_worker.entry(worker).or_insert(0) += 1;
        Some(task.key)
    }

    /// Forgets the stored solution `digest` of solve key `key` (its lighting could not be
    /// attached), so no later job reuses it.
    pub(crate) fn forget_solution(&mut self, key: &SolveKey, digest: BlobDigest) {
        if self.solutions.get(key) == Some(&digest) {
            self.solutions.remove(key);
        }
    }

    /// Forgets the oldest ended jobs beyond `keep`, and every job that ended longer than
    /// `max_age` before `now`, with their files; returns their ids.
    pub(crate) fn forget_old(
        &mut self,
        keep: usize,
        max_age: Duration,
        now: Instant,
    ) -> Vec<JobId> {
        let ended: Vec<(JobId, Option<Instant>)> = self
            .jobs
            .iter()
            .filter(|(_, j)| j.state.ended())
            .map(|(&id, j)| (id, j.ended_at))
            .collect();
        let over = ended.len().saturating_sub(keep);
        let forgotten: Vec<JobId> = ended
            .iter()
            .enumerate()
            .filter(|(i, (_, at))| {
                *i < over || at.is_some_and(|at| now.saturating_duration_since(at) > max_age)
            })
            .map(|(_, &(id, _))| id)
            .collect();
        for id in &forgotten {
            if let Some(j) = self.jobs.remove(id) {
                j.files.remove();
            }
        }
        forgotten
    }

    /// Takes back stored solution `digest` of solve key `key` (recovered after a restart).
    pub(crate) fn restore_solution(&mut self, key: SolveKey, digest: BlobDigest) {
        self.solutions.insert(key, digest);
    }
}

impl JobRecord {
    /// The scheduler's dependency lists of this job's tasks at submission: lighting tasks first,
    /// with none, then every tile of every frame, waiting for the lighting tasks of its frame's
    /// species solves only (so a frame whose lighting is in renders while others still solve).
    pub(crate) fn task_dependencies(&self) -> Vec<Vec<usize>> {
        let n_lighting = self.first_lighting_tasks;
        let mut deps = vec![Vec::new(); n_lighting];
        let per_set: Vec<Vec<usize>> = self
            .set_slots
            .iter()
            .map(|slots| {
                (0..n_lighting)
                    .filter(|&i| {
                        let t = &self.lighting_tasks[i];
                        self.slot(t.species, &t.key)
                            .is_some_and(|slot| slots.contains(&slot))
                    })
                    .collect()
            })
            .collect();
        for f in 0..self.frames as usize {
            let frame_deps = self
                .frame_set
                .get(f)
                .and_then(|&set| per_set.get(set))
                .cloned()
                .unwrap_or_default();
            deps.extend(std::iter::repeat_n(
                frame_deps,
                self.tiles.len() * self.passes.len(),
            ));
        }
        deps
    }

    /// The slot of species `species` solved under `key`.
    fn slot(&self, species: usize, key: &SolveKey) -> Option<usize> {
        self.slots
            .iter()
            .position(|(s, k)| *s == species && k == key)
    }

    /// The job tile index and the pass of tile task `rel` (a scheduler task less the first
    /// lighting tasks), by the layout of [`JobRecord::tiles`].
    fn tile_and_pass(&self, rel: usize) -> (usize, usize) {
        let per_frame = self.tiles.len().max(1);
        let per_pass_frame = per_frame * self.passes.len().max(1);
        let (frame, within) = (rel / per_pass_frame, rel % per_pass_frame);
        (frame * per_frame + within % per_frame, within / per_frame)
    }

    /// The scheduler task of pass `pass` of job tile `tile`.
    fn pass_task(&self, tile: usize, pass: usize) -> usize {
        let per_frame = self.tiles.len().max(1);
        let (frame, k) = (tile / per_frame, tile % per_frame);
        self.first_lighting_tasks + (frame * self.passes.len() + pass) * per_frame + k
    }

    /// Tile tasks of all frames and passes together.
    fn tile_tasks(&self) -> usize {
        self.all_tiles() * self.passes.len()
    }

    /// Passes per tile: 1, or a progressive job's sample groups.
    pub(crate) fn passes_per_tile(&self) -> u32 {
        u32::try_from(self.passes.len()).unwrap_or(u32::MAX)
    }

    /// The frame (0-based) of the job's tile `tile` (a global tile index).
    fn frame_of_tile(&self, tile: usize) -> usize {
        tile / self.tiles.len().max(1)
    }

    /// The slot of species `species` in frame `frame`.
    fn frame_slot(&self, frame: usize, species: usize) -> Option<usize> {
        let set = *self.frame_set.get(frame)?;
        self.set_slots.get(set)?.get(species).copied()
    }

    /// Frames in the job.
    pub(crate) fn frames_total(&self) -> u32 {
        self.frames
    }

    /// The estimated cost of each task of [`Self::task_dependencies`], from which the scheduler
    /// derives deadlines: a tile costs its pixel samples, a lighting solve its lattice sites.
    pub(crate) fn task_costs(&self) -> Vec<TaskCost> {
        let mut costs = vec![self.lighting_cost(); self.first_lighting_tasks];
        for _ in 0..self.frames {
            for pass in &self.passes {
                let spp = f64::from(pass.end - pass.start);
                costs.extend(self.tiles.iter().map(|t| TaskCost {
                    class: CostClass::Tile,
                    units: f64::from(t.width) * f64::from(t.height) * spp,
                }));
            }
        }
        costs
    }

    /// The estimated cost of one lighting solve of this job.
    pub(crate) fn lighting_cost(&self) -> TaskCost {
        TaskCost {
            class: CostClass::Lighting,
            units: f64::from(self.scene.lighting.lattice_size).powi(3),
        }
    }

    /// The scheduler tasks of the tiles that use the lighting of species `species` in frame
    /// `frame`: every tile of each frame that shares that solve (its slot), and no other, so a
    /// solve done again holds back only the frames that need it.
    pub(crate) fn tile_tasks_sharing_lighting(&self, frame: usize, species: usize) -> Vec<usize> {
        let Some(slot) = self.frame_slot(frame, species) else {
            return Vec::new();
        };
        let per_frame = self.tiles.len() * self.passes.len();
        (0..self.frames as usize)
            .filter(|&f| self.frame_slot(f, species) == Some(slot))
            .flat_map(|f| {
                let first = self.first_lighting_tasks + f * per_frame;
                first..first + per_frame
            })
            .collect()
    }

    /// Tiles of all frames together.
    fn all_tiles(&self) -> usize {
        self.tiles.len() * self.frames as usize
    }

    /// The frame (0-based) of scheduler task `task` if it is a tile.
    pub(crate) fn task_frame(&self, task: usize) -> Option<usize> {
        self.tile_index(task)
            .map(|tile| self.frame_of_tile(tile as usize))
    }

    /// Whether species `species` of frame `frame` may be solved again because a worker could
    /// not attach its lighting: see [`LightingRedo`].
    pub(crate) fn check_redo_lighting(&self, frame: usize, species: usize) -> LightingRedo {
        let (Some(def), Some(slot)) = (
            self.scene.species.get(species),
            self.frame_slot(frame, species),
        ) else {
            return LightingRedo::Refused(format!(
                "the worker named species {species}, which the scene lacks or which has no \
                 lighting"
            ));
        };
        let pending = self.lighting_tasks[self.first_lighting_tasks..]
            .iter()
            .any(|t| self.slot(t.species, &t.key) == Some(slot));
        match self.lighting.get(slot).copied().flatten() {
            None if pending => LightingRedo::Pending,
            None => {
                LightingRedo::Refused(format!("species {:?} has no lighting to replace", def.name))
            }
            Some(_) if self.lighting_redone[slot] >= MAX_LIGHTING_REDOS => {
                LightingRedo::Refused(format!(
                    "the lighting of species {:?} was already solved again {MAX_LIGHTING_REDOS} \
                     times in this job",
                    def.name
                ))
            }
            Some(_) => LightingRedo::Plan,
        }
    }

    /// Plans solving species `species` of frame `frame` again (checked by
    /// [`Self::check_redo_lighting`]): its slot loses its lighting and gets a new lighting task,
    /// which is scheduler task `scheduler_index` (what
    /// [`crate::scheduler::Scheduler::add_prerequisite`] returned). Returns the solve key and
    /// the dropped lighting, whose stored solution must be forgotten.
    pub(crate) fn redo_lighting(
        &mut self,
        frame: usize,
        species: usize,
        scheduler_index: usize,
    ) -> (SolveKey, Option<BlobDigest>) {
        debug_assert_eq!(
            scheduler_index,
            self.tile_tasks() + self.lighting_tasks.len(),
            "redo tasks follow the tiles in order"
        );
        let slot = self
            .frame_slot(frame, species)
            .expect("check_redo_lighting found the slot");
        let key = self.slots[slot].1;
        self.lighting_redone[slot] += 1;
        self.lighting_tasks.push(LightingTask {
            species,
            species_name: self.scene.species[species].name.clone(),
            key,
            frame: u32::try_from(frame).unwrap_or(0),
        });
        (key, self.lighting[slot].take())
    }

    /// Tiles in the job.
    pub(crate) fn tiles_total(&self) -> u32 {
        u32::try_from(self.all_tiles()).expect("submission checked the tile count fits in u32")
    }

    /// Lighting tasks in the job.
    pub(crate) fn lighting_total(&self) -> u32 {
        u32::try_from(self.lighting_tasks.len()).expect("one lighting task per species")
    }

    /// What scheduler task `task` of this job is.
    pub(crate) fn task_kind(&self, task: usize) -> TaskKind {
        let first = self.first_lighting_tasks;
        match task.checked_sub(first) {
            None => TaskKind::Lighting(task),
            Some(t) if t < self.tile_tasks() => {
                let (tile, pass) = self.tile_and_pass(t);
                let rect = self.tiles[tile % self.tiles.len()];
                if self.progressive {
                    TaskKind::TilePass {
                        tile: rect,
                        samples: self.passes[pass].clone(),
                    }
                } else {
                    TaskKind::Tile(rect)
                }
            }
            Some(_) => TaskKind::Lighting(task - self.tile_tasks()),
        }
    }

    /// A task's name for errors: `tile 12 (at 0, 64, 64×64)` or `the lighting solve of species
    /// "beech"`.
    pub(crate) fn task_label(&self, task: usize) -> String {
        match self.task_kind(task) {
            TaskKind::Lighting(i) => format!(
                "the lighting solve of species {:?}",
                self.lighting_tasks[i].species_name
            ),
            TaskKind::Tile(t) | TaskKind::TilePass { tile: t, .. } => {
                let (index, pass) = self.tile_and_pass(task - self.first_lighting_tasks);
                let frame = if self.frames > 1 {
                    format!("frame {} ", self.frame_of_tile(index) + 1)
                } else {
                    String::new()
                };
                let pass = if self.progressive {
                    let s = &self.passes[pass];
                    format!(
                        " pass {} of {} (samples {}..{})",
                        pass + 1,
                        self.passes.len(),
                        s.start,
                        s.end
                    )
                } else {
                    String::new()
                };
                format!(
                    "{frame}tile {} (at {}, {}, {}×{}){pass}",
                    index % self.tiles.len(),
                    t.x0,
                    t.y0,
                    t.width,
                    t.height
                )
            }
        }
    }

    /// A tracing span naming job `id`'s task `task` in its attempt `attempt`: its tile or species.
    pub(crate) fn task_span(&self, id: JobId, task: usize, attempt: u64) -> tracing::Span {
        match self.task_kind(task) {
            TaskKind::Lighting(i) => tracing::info_span!(
                "task",
                job = id,
                task = attempt,
                species = %self.lighting_tasks[i].species_name
            ),
            TaskKind::Tile(t) => tracing::info_span!(
                "task",
                job = id,
                task = attempt,
                tile = %format!("{},{} {}x{}", t.x0, t.y0, t.width, t.height)
            ),
            TaskKind::TilePass { tile: t, samples } => tracing::info_span!(
                "task",
                job = id,
                task = attempt,
                tile = %format!("{},{} {}x{}", t.x0, t.y0, t.width, t.height),
                samples = %format!("{}..{}", samples.start, samples.end)
            ),
        }
    }

    /// The species lighting of tile task `task`'s frame, and the frame. A tile is ready only
    /// after every lighting task of its frame, so every species has its lighting here.
    fn tile_lighting(&self, task: usize) -> (Vec<BlobDigest>, usize) {
        let frame = self.task_frame(task).unwrap_or(0);
        let lighting = self
            .frame_set
            .get(frame)
            .and_then(|&set| self.set_slots.get(set))
            .map(|slots| {
                slots
                    .iter()
                    .map(|&slot| {
                        self.lighting[slot].expect("tiles wait for their frame's lighting")
                    })
                    .collect()
            })
            .unwrap_or_default();
        (lighting, frame)
    }

    /// The assignment of scheduler task `task` as attempt `attempt`, leased for `deadline`.
    pub(crate) fn assignment(
        &self,
        id: JobId,
        task: usize,
        attempt: u64,
        deadline: Duration,
    ) -> Assignment {
        let scheduler_task = task;
        let (task, lighting, frame) = match self.task_kind(task) {
            TaskKind::Lighting(i) => {
                let t = &self.lighting_tasks[i];
                let spec = TaskSpec::Lighting {
                    species_index: t.species,
                    species_name: t.species_name.clone(),
                };
                (spec, Vec::new(), t.frame as usize)
            }
            TaskKind::Tile(tile) => {
                let (lighting, frame) = self.tile_lighting(scheduler_task);
                (TaskSpec::Tile(tile), lighting, frame)
            }
            TaskKind::TilePass { tile, samples } => {
                let (lighting, frame) = self.tile_lighting(scheduler_task);
                (TaskSpec::TilePass { tile, samples }, lighting, frame)
            }
        };
        Assignment {
            attempt,
            job: id,
            scene: self.frame_scenes[frame],
            assets: self.assets.clone(),
            task,
            lighting,
            deadline,
        }
    }

    /// Puts a finished tile into the frame, counts it for `worker` and shows watchers its
    /// preview. An error (a scratch frame that cannot be written) means the frame cannot be
    /// assembled.
    /// Returns the checksum of the tile as written, for a frame on disk.
    /// `image` is the tile of scheduler task `task` in its frame's coordinates; it goes to the
    /// watchers' preview (moved, not copied) or is dropped.
    pub(crate) fn record_tile(
        &mut self,
        id: JobId,
        task: usize,
        worker: WorkerId,
        mut image: TileImage,
        seconds: f32,
    ) -> Result<Option<TileChecksum>, String> {
        let mut checksum = None;
        let frame_index = self.task_frame(task).unwrap_or(0);
        // Frame f's rows in the stack start at f·height.
        let offset = u32::try_from(frame_index)
            .unwrap_or(0)
            .saturating_mul(self.scene.camera.height);
        if let Some(frame) = self.frame.as_mut() {
            image.tile.y0 += offset;
            let inserted = frame.insert(&image);
            image.tile.y0 -= offset;
            match inserted {
                Ok(sum) => checksum = sum,
                Err(e) => {
                    tracing::error!(job = id, "tile not assembled: {e}");
                    return Err(format!("cannot assemble the frame: {e}"));
                }
            }
        }
        if let Some(n) = self.frame_tiles_done.get_mut(frame_index) {
            *n += 1;
        }
        self.tiles_done += 1;
        self.rays_cast += image.rays_cast;
        // A progressive job counts each pass task as it arrives (fold_pass).
        if !self.progressive {
            *self.tasks_per_worker.entry(worker).or_insert(0) += 1;
            self.passes_done += 1;
        }
        let frame = u32::try_from(frame_index).unwrap_or(0);
        self.tile_timings.push(TileTiming {
            frame,
            tile: image.tile,
            seconds,
        });
        // Previews are made only for watchers connected now.
        if self.events.receiver_count() > 0 {
            let samples = self.scene.render.samples_per_pixel;
            let preview = self.preview(image, frame, seconds, samples, self.passes_per_tile());
            let _ = self.events.send(JobEvent::Tile(preview));
        }
        Ok(checksum)
    }

    /// Takes the sums of progressive pass task `task` (done by `worker`, already checked to be
    /// its tile and samples) into its tile's accumulator: folded at once when every earlier pass
    /// of the tile is in (with any later passes held until then), else held. Watchers see the
    /// tile's new estimate when it advanced but is not finished. `seconds` is the pass's
    /// dispatch-to-result time. Returns the finished tile image and the summed time of its passes
    /// once its last pass is folded (for [`Self::record_tile`]); `None` until then.
    pub(crate) fn fold_pass(
        &mut self,
        task: usize,
        worker: WorkerId,
        sums: TileSums,
        seconds: f32,
    ) -> Option<(TileImage, f32)> {
        debug_assert!(self.progressive, "only progressive jobs have passes");
        let (tile, pass) = self.tile_and_pass(task - self.first_lighting_tasks);
        *self.tasks_per_worker.entry(worker).or_insert(0) += 1;
        self.passes_done += 1;
        let tile_key = u32::try_from(tile).unwrap_or(u32::MAX);
        let acc = self
            .accumulators
            .entry(tile_key)
            .or_insert_with(|| TileAccumulator::new(sums.tile));
        let before = acc.next;
        acc.seconds += seconds;
        acc.held.insert(pass, sums);
        while let Some(next) = acc.held.remove(&acc.next) {
            acc.sums.fold(&next);
            acc.next += 1;
        }
        let folded = acc.next - before;
        let samples_so_far = acc.sums.samples.end;
        let passes_so_far = acc.next;
        let folded_samples: u64 = self.passes[before..passes_so_far]
            .iter()
            .map(|p| u64::from(p.end - p.start))
            .sum();
        self.samples_folded += folded_samples;
        if passes_so_far == self.passes.len() {
            let acc = self
                .accumulators
                .remove(&tile_key)
                .expect("the accumulator just folded");
            let image = acc.sums.finish(self.scene.render.samples_per_pixel);
            return Some((image, acc.seconds));
        }
        if folded > 0 && self.events.receiver_count() > 0 {
            let acc = &self.accumulators[&tile_key];
            let estimate = acc.sums.finish(samples_so_far);
            let frame = u32::try_from(self.frame_of_tile(tile)).unwrap_or(0);
            let passes = u32::try_from(passes_so_far).unwrap_or(u32::MAX);
            let preview = self.preview(estimate, frame, acc.seconds, samples_so_far, passes);
            let _ = self.events.send(JobEvent::Tile(preview));
        }
        None
    }

    /// The index in the job's tile list of scheduler task `task`, if it is a tile (or a pass of
    /// one).
    pub(crate) fn tile_index(&self, task: usize) -> Option<u32> {
        match self.task_kind(task) {
            TaskKind::Tile(_) | TaskKind::TilePass { .. } => {
                let (tile, _) = self.tile_and_pass(task - self.first_lighting_tasks);
                u32::try_from(tile).ok()
            }
            TaskKind::Lighting(_) => None,
        }
    }

    /// The scheduler tasks of tile `tile`, one per pass in pass order.
    pub(crate) fn tile_tasks_of(&self, tile: u32) -> Vec<usize> {
        (0..self.passes.len())
            .map(|pass| self.pass_task(tile as usize, pass))
            .collect()
    }

    /// Takes back tile `tile` from a recovered scratch frame if its bytes still match what was
    /// recorded; false when they do not (or the frame is not on disk), and it is rendered again.
    pub(crate) fn restore_tile(&mut self, tile: u32, rays: u64, checksum: &TileChecksum) -> bool {
        let frame_index = self.frame_of_tile(tile as usize);
        let per_frame = self.tiles.len().max(1);
        let height = self.scene.camera.height;
        let (Some(FrameTarget::Disk(fb)), Some(&t), true) = (
            self.frame.as_mut(),
            self.tiles.get(tile as usize % per_frame),
            (tile as usize) < self.tiles.len() * self.frames as usize,
        ) else {
            return false;
        };
        let mut t = t;
        t.y0 += u32::try_from(frame_index)
            .unwrap_or(0)
            .saturating_mul(height);
        match fb.restore_tile(t, rays, checksum) {
            Ok(true) => {
                if let Some(n) = self.frame_tiles_done.get_mut(frame_index) {
                    *n += 1;
                }
                self.tiles_done += 1;
                self.rays_cast += rays;
                self.passes_done += self.passes_per_tile();
                self.samples_folded += u64::from(self.scene.render.samples_per_pixel);
                true
            }
            Ok(false) => false,
            Err(e) => {
                tracing::warn!("a recovered tile is rendered again: {}", e.0);
                false
            }
        }
    }

    /// Sets what a recovered job had done before the restart: when it was submitted and how
    /// many attempts had failed.
    pub(crate) fn restore_history(&mut self, submitted_at: Instant, failed_attempts: u32) {
        self.submitted_at = submitted_at;
        self.failed_attempts = failed_attempts;
    }

    /// Ends a recovered record as it ended before the restart: at `ended_at`, with `state` and,
    /// when it succeeded, `outputs` (already on disk); it is not in the scheduler.
    pub(crate) fn restore_end(
        &mut self,
        state: JobState,
        outputs: Option<Outputs>,
        ended_at: Instant,
    ) {
        self.frame = None;
        self.blobs = None;
        self.ended_at = Some(ended_at);
        self.tiles_done = if outputs.is_some() {
            self.tiles_total()
        } else {
            0
        };
        self.passes_done = self.tiles_done.saturating_mul(self.passes_per_tile());
        self.accumulators.clear();
        let per_frame = u32::try_from(self.tiles.len()).unwrap_or(u32::MAX);
        for n in &mut self.frame_tiles_done {
            *n = if outputs.is_some() { per_frame } else { 0 };
        }
        self.disk_bytes = outputs.as_ref().map_or(0, Outputs::size_bytes);
        self.outputs = outputs;
        self.state = state;
    }

    /// Holds `pins` (a species lighting blob) with the job's other blobs while it is live.
    pub(crate) fn keep_blobs(&mut self, pins: BlobPins) {
        if let Some(held) = self.blobs.as_mut() {
            held.absorb(pins);
        }
    }

    /// Removes the job's folder (a job that was not accepted after all).
    pub(crate) fn remove_files(&self) {
        self.files.remove();
    }

    /// The folder of the job's scratch frame and outputs.
    pub(crate) fn files_dir(&self) -> &Path {
        self.files.dir()
    }

    /// Whether the job's frame is assembled on disk.
    #[cfg(test)]
    pub(crate) fn frame_on_disk(&self) -> bool {
        self.placement == Placement::Disk
    }

    /// Counts one failed attempt.
    pub(crate) fn record_failed_attempt(&mut self) {
        self.failed_attempts += 1;
    }

    /// Marks the job finalizing (its last tile arrived at `now`) and hands out its frame for
    /// encoding.
    pub(crate) fn start_finalizing(&mut self, now: Instant) -> Option<FrameTarget> {
        self.state = JobState::Finalizing;
        self.ended_at = Some(now);
        self.frame.take()
    }

    /// Stores the outcome of encoding: the outputs, or why they could not be made; tells
    /// watchers.
    pub(crate) fn finish(&mut self, id: JobId, outcome: Result<Outputs, String>) {
        match outcome {
            Ok(outputs) => {
                self.disk_bytes = outputs.size_bytes();
                self.outputs = Some(outputs);
                self.state = JobState::Succeeded;
            }
            Err(e) => {
                self.files.remove();
                self.disk_bytes = 0;
                self.state = JobState::Failed(e);
            }
        }
        // No longer live: its blobs may be evicted.
        self.blobs = None;
        let _ = self.events.send(JobEvent::Finished(self.status(id)));
    }

    /// Ends the job with `state` at `now` (failed or cancelled) and tells watchers.
    pub(crate) fn end(&mut self, id: JobId, state: JobState, now: Instant) {
        self.state = state;
        self.ended_at = Some(now);
        self.frame = None;
        self.accumulators = HashMap::new();
        self.files.remove();
        self.disk_bytes = 0;
        self.blobs = None;
        let _ = self.events.send(JobEvent::Finished(self.status(id)));
    }

    /// The job's state and progress.
    pub(crate) fn status(&self, id: JobId) -> JobStatus {
        let end = self.ended_at.unwrap_or_else(Instant::now);
        let elapsed_s = end.duration_since(self.submitted_at).as_secs_f64();
        let tiles_total = self.tiles_total();
        let tiles_per_s = if elapsed_s > 0.0 {
            f64::from(self.tiles_done) / elapsed_s
        } else {
            0.0
        };
        let remaining = f64::from(tiles_total - self.tiles_done.min(tiles_total));
        // A progressive job's tiles finish only with their last pass: its ETA follows the
        // samples folded instead.
        let work_total = f64::from(tiles_total) * f64::from(self.scene.render.samples_per_pixel);
        let work_done = self.samples_folded as f64;
        let eta_s = if remaining == 0.0 {
            0.0
        } else if self.progressive && work_done > 0.0 {
            elapsed_s * (work_total - work_done).max(0.0) / work_done
        } else if !self.progressive && tiles_per_s > 0.0 {
            remaining / tiles_per_s
        } else {
            -1.0
        };
        JobStatus {
            job: id,
            name: self.name.clone(),
            owner: self.owner.clone(),
            state: self.state.clone(),
            progress: Progress {
                tiles_done: self.tiles_done,
                tiles_total,
                tiles_per_s,
                eta_s,
                elapsed_s,
                tasks_per_worker: self.tasks_per_worker.clone(),
                rays_cast: self.rays_cast,
                failed_attempts: self.failed_attempts,
                lighting_done: self.lighting_done,
                lighting_total: self.lighting_total(),
                frames_total: self.frames,
                frames_done: u32::try_from(
                    self.frame_tiles_done
                        .iter()
                        .filter(|&&n| n as usize >= self.tiles.len())
                        .count(),
                )
                .unwrap_or(u32::MAX),
                frame_tiles_done: self.frame_tiles_done.clone(),
                passes_per_tile: self.passes_per_tile(),
                passes_done: self.passes_done,
                passes_total: tiles_total.saturating_mul(self.passes_per_tile()),
            },
            width: self.scene.camera.width,
            height: self.scene.camera.height,
        }
    }

    /// The first event for a new watcher and, unless the job has ended, the subscription for the
    /// rest (taken together under the store's lock, so no event between them is lost).
    pub(crate) fn watch(&self, id: JobId) -> (JobEvent, Option<broadcast::Receiver<JobEvent>>) {
        let status = self.status(id);
        if self.state.ended() {
            (JobEvent::Finished(status), None)
        } else {
            (JobEvent::Progress(status), Some(self.events.subscribe()))
        }
    }

    /// Broadcasts progress if watchers exist and [`PROGRESS_INTERVAL`] passed since the last
    /// broadcast (or `force`).
    pub(crate) fn maybe_send_progress(&mut self, id: JobId, now: Instant, force: bool) {
        if self.events.receiver_count() == 0 {
            return;
        }
        let due = self
            .last_progress_at
            .is_none_or(|t| now.duration_since(t) >= PROGRESS_INTERVAL);
        if due || force {
            self.last_progress_at = Some(now);
            let _ = self.events.send(JobEvent::Progress(self.status(id)));
        }
    }

    /// A tile for watchers (finished, or a progressive estimate of `samples` samples after
    /// `passes_done` passes), with the job's exposure and tone mapper (the watchers tone-map it).
    fn preview(
        &self,
        image: TileImage,
        frame: u32,
        seconds: f32,
        samples: u32,
        passes_done: u32,
    ) -> TilePreview {
        let r = &self.scene.render;
        TilePreview {
            tile: image.tile,
            frame,
            image: Arc::new(image),
            exposure_ev: r.exposure_ev,
            tone_mapper: r.tone_mapper,
            seconds,
            samples,
            passes_done,
        }
    }

    /// Keeps a failed attempt for listings (the latest [`MAX_FAILURE_NOTES`], each message cut
    /// to [`MAX_FAILURE_NOTE_CHARS`]).
    pub(crate) fn note_failure(&mut self, mut note: FailureNote) {
        if let Some((cut, _)) = note.message.char_indices().nth(MAX_FAILURE_NOTE_CHARS) {
            note.message.truncate(cut);
            note.message.push('…');
        }
        if self.failures.len() == MAX_FAILURE_NOTES {
            self.failures.pop_front();
        }
        self.failures.push_back(note);
    }

    /// The job's status with its latest failures and, `with_tiles`, its tiles' timings.
    pub(crate) fn detail(&self, id: JobId, with_tiles: bool) -> JobDetail {
        JobDetail {
            status: self.status(id),
            failures: self.failures.iter().cloned().collect(),
            tiles: if with_tiles {
                self.tile_timings.clone()
            } else {
                Vec::new()
            },
        }
    }

    /// Where frame `frame` is being assembled on disk: the scratch file, its width, and the
    /// frame's first row in it (a sequence's frames are stacked); `None` for a frame in memory,
    /// or once the frame was handed to encoding.
    pub(crate) fn disk_frame(&self, frame: u32) -> Option<(std::path::PathBuf, u32, u32)> {
        let Some(FrameTarget::Disk(fb)) = &self.frame else {
            return None;
        };
        (frame < self.frames).then(|| {
            let h = self.scene.camera.height;
            (fb.path().to_path_buf(), self.scene.camera.width, frame * h)
        })
    }

    /// Layer `layer` of frame `frame` as assembled so far, while the frame is in memory; `None`
    /// for a frame on disk ([`Self::disk_frame`]), or once the frame was handed to encoding.
    pub(crate) fn layer_pixels(&self, frame: u32, layer: ViewLayer) -> Option<LayerPixels> {
        let Some(FrameTarget::Memory(fb)) = &self.frame else {
            return None;
        };
        if frame >= self.frames {
            return None;
        }
        let (w, h) = (self.scene.camera.width, self.scene.camera.height);
        let n = w as usize * h as usize;
        let range = frame as usize * n..(frame as usize + 1) * n;
        let values: Vec<[f32; 3]> = match layer {
            ViewLayer::Combined => fb.combined[range.clone()].to_vec(),
            ViewLayer::Direct => fb.direct[range.clone()].to_vec(),
            ViewLayer::Indirect => fb.indirect[range.clone()]
                .iter()
                .zip(&fb.ambient[range.clone()])
                .map(|(i, a)| [i[0] - a[0], i[1] - a[1], i[2] - a[2]])
                .collect(),
            ViewLayer::Depth => fb.depth[range.clone()]
                .iter()
                .map(|&d| [d, 0.0, 0.0])
                .collect(),
            ViewLayer::Normal => fb.normal[range.clone()].to_vec(),
        };
        let r = &self.scene.render;
        Some(LayerPixels {
            width: w,
            height: h,
            values,
            covered: fb.coverage[range].iter().map(|&c| c > 0).collect(),
            exposure_ev: r.exposure_ev,
            tone_mapper: r.tone_mapper,
        })
    }
}

/// The partial sums of one tile of a progressive job ([`JobRecord::fold_pass`]).
struct TileAccumulator {
    /// The fold of passes `0..next`.
    sums: TileSums,
    /// The next pass to fold.
    next: usize,
    /// Passes that arrived before their turn, by pass index (a later pass can finish first when
    /// an earlier one was retried).
    held: BTreeMap<usize, TileSums>,
    /// Dispatch-to-result seconds of the passes received, summed (the tile's cost).
    seconds: f32,
}

impl TileAccumulator {
    fn new(tile: Tile) -> Self {
        Self {
            sums: TileSums::empty(tile, 0),
            next: 0,
            held: BTreeMap::new(),
            seconds: 0.0,
        }
    }
}
