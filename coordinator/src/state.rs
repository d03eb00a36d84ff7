//! The coordinator's shared state: the scheduler, the job store (scene, tiles, framebuffer,
//! progress counters, watchers, outputs) and the connected workers' downlinks, behind one mutex.
//!
//! Every event (a worker's credit, result or failure, a submission, a cancel, a lost worker) takes
//! the lock, updates the scheduler and the job, and runs one dispatch pass whose assignments are
//! sent on the workers' unbounded downlinks (bounded in practice by their credits). Nothing here
//! awaits while holding the lock; output encoding runs on a blocking thread.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use sylva_core::output::Framebuffer;
use sylva_core::scene::Scene;
use sylva_core::tile::{split_frame, Tile, TileImage};
use sylva_proto::convert::tile_to_proto;
use sylva_proto::digest::BlobDigest;
use sylva_proto::v1;
use tokio::sync::{broadcast, mpsc};

use crate::blob_store::BlobStore;
use crate::error::CoordinatorError;
use crate::lighting::{solve_keys, LightingTask, SolveKey};
use crate::scheduler::{
    AttemptError, AttemptId, JobId, JobPhase, Scheduler, SchedulerConfig, WorkerId,
};

/// How the coordinator runs.
#[derive(Clone, Debug)]
pub struct CoordinatorConfig {
    /// Scheduling rules (lease timeout, retries, blocklists).
    pub scheduler: SchedulerConfig,
    /// How often workers are told to send heartbeats. Default 1 s.
    pub heartbeat_interval: Duration,
    /// The most bytes the blob store holds. Default 8 GiB.
    pub max_blob_store_bytes: u64,
    /// The largest blob accepted. Default 1 GiB.
    pub max_blob_bytes: u64,
    /// The largest encoded task result accepted from a worker. Default 1 GiB.
    pub max_result_bytes: u64,
    /// Ended jobs kept for GetJob/FetchResult before the oldest are forgotten. Default 64.
    pub keep_finished_jobs: usize,
}

impl Default for CoordinatorConfig {
    fn default() -> Self {
        Self {
            scheduler: SchedulerConfig::default(),
            heartbeat_interval: Duration::from_secs(1),
            max_blob_store_bytes: 8 << 30,
            max_blob_bytes: 1 << 30,
            max_result_bytes: 1 << 30,
            keep_finished_jobs: 64,
        }
    }
}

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
    fn ended(&self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed(_) | JobState::Cancelled
        )
    }
}

/// The encoded outputs of a finished job.
#[derive(Clone, Debug)]
pub struct Outputs {
    /// Linear OpenEXR with AOV layers.
    pub exr: Arc<Vec<u8>>,
    /// Tone-mapped 8-bit sRGB PNG.
    pub png: Arc<Vec<u8>>,
}

/// What the coordinator knows about one job.
pub struct JobRecord {
    /// The label given at submission.
    pub name: String,
    /// The parsed scene (for its camera and render settings).
    pub scene: Scene,
    /// The scene blob, sent with every assignment.
    pub scene_digest: BlobDigest,
    /// The scene's files, sent with every assignment.
    pub assets: Vec<v1::WorkerAsset>,
    /// Species lighting solves: LB task `i` is scheduler task `i`.
    pub lighting_tasks: Vec<LightingTask>,
    /// The solved lighting blob of every species (in scene order) once known; filled from the
    /// coordinator's solutions at submission and by the LB tasks. Empty for ambient lighting.
    pub lighting: Vec<Option<BlobDigest>>,
    /// LB tasks finished.
    pub lighting_done: u32,
    /// Tile `i` is scheduler task `lighting_tasks.len() + i`; every tile depends on every LB task.
    pub tiles: Vec<Tile>,
    /// Where tile pixels are assembled; taken out when the outputs are encoded.
    pub framebuffer: Option<Framebuffer>,
    /// Where the job is.
    pub state: JobState,
    /// When it was submitted.
    pub submitted_at: Instant,
    /// When its last tile arrived or it ended otherwise.
    pub ended_at: Option<Instant>,
    /// Tiles in the framebuffer.
    pub tiles_done: u32,
    /// Sum of the finished tiles' rays.
    pub rays_cast: u64,
    /// Failed attempts so far.
    pub failed_attempts: u32,
    /// Tasks completed per worker.
    pub tasks_per_worker: BTreeMap<WorkerId, u32>,
    /// Set when the job succeeded.
    pub outputs: Option<Outputs>,
    /// Progress, previews and the final event go to every watcher.
    pub events: broadcast::Sender<v1::JobEvent>,
    /// When progress was last broadcast (progress is throttled to 10 per second).
    last_progress_at: Option<Instant>,
}

/// A connected worker's stream.
pub struct WorkerConn {
    /// The name from its hello.
    pub name: String,
    /// What it can do.
    pub capabilities: v1::Capabilities,
    /// Its downlink; closing it (or sending an error) ends its stream.
    pub tx: mpsc::UnboundedSender<Result<v1::CoordinatorMessage, tonic::Status>>,
    /// Tasks it completed.
    pub tasks_done: u64,
    /// Attempts it failed.
    pub tasks_failed: u64,
    /// True after its drain message.
    pub draining: bool,
}

/// Everything behind the lock.
pub struct Inner {
    /// The state machine.
    pub sched: Scheduler,
    /// Jobs by id.
    pub jobs: BTreeMap<JobId, JobRecord>,
    /// Connected workers by id.
    pub workers: BTreeMap<WorkerId, WorkerConn>,
    /// Finished species lighting solves by solve key: the blob every later job reuses.
    pub solutions: HashMap<SolveKey, BlobDigest>,
}

/// What one scheduler task of a job is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TaskKind {
    /// Solve the lighting of species `species` (an index into `JobRecord::lighting`).
    Lighting(usize),
    /// Render this tile.
    Tile(Tile),
}

/// State shared by the three services and the expiry ticker.
pub struct Shared {
    inner: Mutex<Inner>,
    /// The blob store (its own lock).
    pub blobs: BlobStore,
    /// The configuration.
    pub config: CoordinatorConfig,
}

/// The job id as the wire spells it.
pub fn job_id_string(id: JobId) -> String {
    format!("job-{id}")
}

/// Parses a wire job id.
pub fn parse_job_id(s: &str) -> Result<JobId, CoordinatorError> {
    s.strip_prefix("job-")
        .and_then(|n| n.parse().ok())
        .ok_or_else(|| CoordinatorError::UnknownJob(s.to_string()))
}

/// The worker id as the wire spells it.
pub fn worker_id_string(id: WorkerId) -> String {
    format!("worker-{id}")
}

impl Shared {
    /// Fresh state.
    pub fn new(config: CoordinatorConfig) -> Arc<Self> {
        Arc::new(Self {
            inner: Mutex::new(Inner {
                sched: Scheduler::new(config.scheduler.clone()),
                jobs: BTreeMap::new(),
                workers: BTreeMap::new(),
                solutions: HashMap::new(),
            }),
            blobs: BlobStore::new(config.max_blob_store_bytes, config.max_blob_bytes),
            config,
        })
    }

    /// Takes the lock (a panic elsewhere does not make the state unusable: every update is
    /// completed before anything that could panic).
    pub fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Validates and accepts a job.
    pub fn submit(
        &self,
        req: v1::SubmitJobRequest,
    ) -> Result<v1::SubmitJobResponse, CoordinatorError> {
        let scene_digest = BlobDigest::from_proto_opt(req.scene.as_ref()).map_err(|source| {
            CoordinatorError::BadDigest {
                context: "scene".into(),
                source,
            }
        })?;
        let scene_bytes = self.blobs.get(&scene_digest).map_err(|e| match e {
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
        let mut assets = Vec::new();
        for a in &req.assets {
            let digest = BlobDigest::from_proto_opt(a.digest.as_ref()).map_err(|source| {
                CoordinatorError::BadDigest {
                    context: format!("asset {:?}", a.path),
                    source,
                }
            })?;
            if !self.blobs.contains(&digest) {
                return Err(CoordinatorError::MissingBlob {
                    what: format!("asset {:?}", a.path),
                    digest,
                });
            }
            assets.push(v1::WorkerAsset {
                path: a.path.clone(),
                digest: Some(digest.to_proto()),
            });
        }
        for s in &scene.species {
            if let Some(mesh) = &s.mesh {
                let path = mesh.to_string_lossy();
                if !assets.iter().any(|a| a.path == path) {
                    return Err(CoordinatorError::InvalidArgument(format!(
                        "species {:?} uses mesh {path:?}, which is not among the submitted assets",
                        s.name
                    )));
                }
            }
        }
        let (width, height) = (scene.camera.width, scene.camera.height);
        let tiles = split_frame(width, height, scene.render.tile_size);
        let tiles_total = u32::try_from(tiles.len()).map_err(|_| {
            CoordinatorError::TooLarge(format!("{} tiles is too many", tiles.len()))
        })?;
        let (events, _) = broadcast::channel(1024);
        let mut inner = self.lock();
        // Species lighting: reuse stored solves, schedule the others before every tile.
        let mut lighting = Vec::new();
        let mut lighting_tasks = Vec::new();
        if scene.lighting.model == sylva_core::lb::settings::LightingModel::Lb {
            for (i, key) in solve_keys(&scene, &assets).into_iter().enumerate() {
                let stored = inner
                    .solutions
                    .get(&key)
                    .copied()
                    .filter(|d| self.blobs.contains(d));
                if stored.is_none() {
                    lighting_tasks.push(LightingTask {
                        species: i,
                        species_name: scene.species[i].name.clone(),
                        key,
                    });
                }
                lighting.push(stored);
            }
        }
        let n_lighting = lighting_tasks.len();
        let mut deps = vec![Vec::new(); n_lighting];
        deps.extend(std::iter::repeat_n(
            (0..n_lighting).collect::<Vec<_>>(),
            tiles.len(),
        ));
        let id = inner.sched.add_job(deps);
        inner.jobs.insert(
            id,
            JobRecord {
                name: req.name,
                scene,
                scene_digest,
                assets,
                lighting_tasks,
                lighting,
                lighting_done: 0,
                tiles,
                framebuffer: Some(Framebuffer::new(width, height)),
                state: JobState::Running,
                submitted_at: Instant::now(),
                ended_at: None,
                tiles_done: 0,
                rays_cast: 0,
                failed_attempts: 0,
                tasks_per_worker: BTreeMap::new(),
                outputs: None,
                events,
                last_progress_at: None,
            },
        );
        inner.forget_old_jobs(self.config.keep_finished_jobs);
        inner.pump(Instant::now());
        tracing::info!(
            job = id,
            tiles = tiles_total,
            lighting_tasks = n_lighting,
            "job submitted"
        );
        Ok(v1::SubmitJobResponse {
            job_id: job_id_string(id),
            tiles_total,
            lighting_tasks: n_lighting as u32,
        })
    }

    /// Accepts a finished tile from `worker`. Returns whether the job's last tile just arrived (the
    /// caller then encodes the outputs).
    pub fn complete_tile(
        self: &Arc<Self>,
        worker: WorkerId,
        attempt: AttemptId,
        image: TileImage,
    ) -> Result<(), AttemptError> {
        let now = Instant::now();
        let mut inner = self.lock();
        let at = inner.sched.check_lease(worker, attempt)?;
        let kind = inner
            .jobs
            .get(&at.job)
            .expect("a leased task's job is in the store")
            .task_kind(at.task);
        if kind != TaskKind::Tile(image.tile) {
            drop(inner);
            // A wrong tile is a failed attempt, not a result.
            self.fail_task(
                worker,
                attempt,
                "the worker returned pixels for a different tile than assigned",
            );
            return Ok(());
        }
        inner.sched.complete(worker, attempt, now)?;
        let Inner {
            sched,
            jobs,
            workers,
            ..
        } = &mut *inner;
        let job = jobs
            .get_mut(&at.job)
            .expect("a leased task's job is in the store");
        if let Some(fb) = job.framebuffer.as_mut() {
            if let Err(e) = fb.insert(&image) {
                // Cannot happen for a tile that matches its assignment and passed the length checks
                // of `pixels_from_proto`; logged rather than trusted.
                tracing::error!(job = at.job, "tile rejected by the framebuffer: {e}");
            }
        }
        job.tiles_done += 1;
        job.rays_cast += image.rays_cast;
        *job.tasks_per_worker.entry(worker).or_insert(0) += 1;
        if let Some(w) = workers.get_mut(&worker) {
            w.tasks_done += 1;
        }
        if job.events.receiver_count() > 0 {
            let _ = job.events.send(v1::JobEvent {
                event: Some(v1::job_event::Event::Tile(preview(job, &image))),
            });
        }
        let all_done = sched.job_phase(at.job) == Some(&JobPhase::AllTasksDone);
        if all_done {
            job.state = JobState::Finalizing;
            job.ended_at = Some(now);
        }
        job.maybe_send_progress(at.job, now, all_done);
        let framebuffer = if all_done {
            job.framebuffer.take()
        } else {
            None
        };
        inner.pump(now);
        drop(inner);
        if let Some(fb) = framebuffer {
            let shared = Arc::clone(self);
            let job_id = at.job;
            tokio::task::spawn_blocking(move || shared.finalize(job_id, fb));
        }
        Ok(())
    }

    /// What the leased attempt `attempt` of `worker` is, so its result can be decoded.
    pub fn task_kind(
        &self,
        worker: WorkerId,
        attempt: AttemptId,
    ) -> Result<TaskKind, AttemptError> {
        let inner = self.lock();
        let at = inner.sched.check_lease(worker, attempt)?;
        Ok(inner
            .jobs
            .get(&at.job)
            .expect("a leased task's job is in the store")
            .task_kind(at.task))
    }

    /// Accepts the solved lighting of one species from `worker`: the blob (already checked to be
    /// a readable sylva-lb blob) enters the blob store, becomes the stored solution of its solve
    /// key and the species' lighting in this job; tiles become ready once every species is lit.
    pub fn complete_lighting(
        &self,
        worker: WorkerId,
        attempt: AttemptId,
        blob: Vec<u8>,
    ) -> Result<(), AttemptError> {
        let digest = match self.blobs.insert(blob) {
            Ok(d) => d,
            Err(e) => {
                self.fail_task(
                    worker,
                    attempt,
                    &format!("cannot store the species lighting: {e}"),
                );
                return Ok(());
            }
        };
        let now = Instant::now();
        let mut inner = self.lock();
        let at = inner.sched.check_lease(worker, attempt)?;
        inner.sched.complete(worker, attempt, now)?;
        let Inner {
            jobs,
            workers,
            solutions,
            ..
        } = &mut *inner;
        let job = jobs
            .get_mut(&at.job)
            .expect("a leased task's job is in the store");
        let task = job.lighting_tasks[at.task].clone();
        job.lighting[task.species] = Some(digest);
        solutions.insert(task.key, digest);
        job.lighting_done += 1;
        *job.tasks_per_worker.entry(worker).or_insert(0) += 1;
        if let Some(w) = workers.get_mut(&worker) {
            w.tasks_done += 1;
        }
        tracing::info!(
            job = at.job,
            worker,
            species = %task.species_name,
            blob = %digest,
            "species lighting solved"
        );
        job.maybe_send_progress(at.job, now, true);
        inner.pump(now);
        Ok(())
    }

    /// Encodes the outputs of a job whose tiles are all in, then marks it succeeded (or failed).
    fn finalize(&self, job_id: JobId, fb: Framebuffer) {
        let (settings, indirect_layer) = {
            let inner = self.lock();
            match inner.jobs.get(&job_id) {
                Some(j) => (
                    j.scene.render.clone(),
                    sylva_core::render::indirect_layer_name(&j.scene),
                ),
                None => return,
            }
        };
        let encoded = fb
            .encode_exr(indirect_layer)
            .map_err(|e| format!("cannot encode the EXR output: {e}"))
            .and_then(|exr| {
                fb.encode_png(settings.exposure_ev, settings.tone_mapper)
                    .map(|png| (exr, png))
                    .map_err(|e| format!("cannot encode the PNG output: {e}"))
            });
        let mut inner = self.lock();
        let Some(job) = inner.jobs.get_mut(&job_id) else {
            return;
        };
        match encoded {
            Ok((exr, png)) => {
                job.outputs = Some(Outputs {
                    exr: Arc::new(exr),
                    png: Arc::new(png),
                });
                job.state = JobState::Succeeded;
            }
            Err(e) => job.state = JobState::Failed(e),
        }
        let status = job.status(job_id);
        tracing::info!(job = job_id, state = ?job.state, "job ended");
        let _ = job.events.send(v1::JobEvent {
            event: Some(v1::job_event::Event::Finished(status)),
        });
        inner.sched.remove_job(job_id);
    }

    /// Records a failed attempt and its consequences (retry, blocklist, job failure).
    pub fn fail_task(&self, worker: WorkerId, attempt: AttemptId, error: &str) {
        let now = Instant::now();
        let mut inner = self.lock();
        let outcome = match inner.sched.fail(worker, attempt, error, now) {
            Ok(o) => o,
            Err(e) => {
                tracing::debug!(worker, attempt, "ignored failure report: {e}");
                return;
            }
        };
        let job_id = outcome.attempt.job;
        if let Some(w) = inner.workers.get_mut(&worker) {
            w.tasks_failed += 1;
        }
        if outcome.worker_blocklisted {
            tracing::warn!(
                job = job_id,
                worker,
                "worker blocklisted for the job after repeated failures"
            );
        }
        tracing::warn!(
            job = job_id,
            worker,
            task = outcome.attempt.task,
            "task failed: {error}"
        );
        if let Some(job) = inner.jobs.get_mut(&job_id) {
            job.failed_attempts += 1;
        }
        if let Some(revoked) = outcome.job_failed {
            let task = inner
                .jobs
                .get(&job_id)
                .map(|j| j.task_label(outcome.attempt.task))
                .unwrap_or_else(|| format!("task {}", outcome.attempt.task));
            let message = if outcome.no_eligible_worker {
                format!(
                    "{task} failed on every connected worker that may run it; last error: {error}"
                )
            } else {
                let n = inner.sched.config().max_task_failures;
                format!("{task} failed on {n} workers; last error: {error}")
            };
            inner.end_job(job_id, JobState::Failed(message), &revoked, now);
        }
        inner.pump(now);
    }

    /// Cancels a job; returns its status afterwards.
    pub fn cancel(&self, job_id: JobId) -> Result<v1::JobStatus, CoordinatorError> {
        let now = Instant::now();
        let mut inner = self.lock();
        let state = inner
            .jobs
            .get(&job_id)
            .map(|j| j.state.clone())
            .ok_or_else(|| unknown(job_id))?;
        if state == JobState::Running {
            let revoked = inner.sched.cancel_job(job_id);
            inner.end_job(job_id, JobState::Cancelled, &revoked, now);
            inner.sched.remove_job(job_id);
            inner.pump(now);
            tracing::info!(job = job_id, "job cancelled");
        }
        Ok(inner
            .jobs
            .get(&job_id)
            .ok_or_else(|| unknown(job_id))?
            .status(job_id))
    }

    /// Drops a worker whose stream ended and requeues its tasks.
    pub fn remove_worker(&self, worker: WorkerId) {
        let mut inner = self.lock();
        inner.workers.remove(&worker);
        let requeued = inner.sched.remove_worker(worker);
        if !requeued.is_empty() {
            tracing::info!(
                worker,
                tasks = requeued.len(),
                "worker gone; its tasks are back in the queue"
            );
        }
        inner.pump(Instant::now());
    }

    /// Expires silent workers: ends their streams and requeues their tasks.
    pub fn expire(&self, now: Instant) {
        let mut inner = self.lock();
        let lost = inner.sched.expire(now);
        if lost.is_empty() {
            return;
        }
        for l in lost {
            tracing::warn!(
                worker = l.worker,
                tasks = l.requeued.len(),
                "worker missed its heartbeats; lease expired"
            );
            if let Some(w) = inner.workers.remove(&l.worker) {
                let _ = w.tx.send(Err(tonic::Status::unavailable(
                    "no heartbeat within the lease timeout",
                )));
            }
        }
        inner.pump(now);
    }

    /// Ends every worker stream (coordinator shutdown).
    pub fn close_all_workers(&self) {
        let mut inner = self.lock();
        for (_, w) in std::mem::take(&mut inner.workers) {
            let _ = w.tx.send(Err(tonic::Status::unavailable(
                "the coordinator is shutting down",
            )));
        }
    }
}

fn unknown(job_id: JobId) -> CoordinatorError {
    CoordinatorError::UnknownJob(job_id_string(job_id))
}

impl Inner {
    /// One dispatch pass: sends every possible assignment.
    pub fn pump(&mut self, now: Instant) {
        for d in self.sched.dispatch(now) {
            let Some(job) = self.jobs.get(&d.job) else {
                continue;
            };
            let (task, lb_lighting) = match job.task_kind(d.task) {
                TaskKind::Lighting(i) => {
                    let t = &job.lighting_tasks[i];
                    let lb = v1::LbTask {
                        species_index: t.species as u32,
                        species_name: t.species_name.clone(),
                    };
                    (v1::assignment::Task::Lb(lb), Vec::new())
                }
                TaskKind::Tile(tile) => {
                    let tile = v1::TileTask {
                        tile: Some(tile_to_proto(tile)),
                    };
                    // A tile is ready only after every LB task of its job, so every species
                    // has its lighting here.
                    let lighting = job
                        .lighting
                        .iter()
                        .map(|d| {
                            d.expect("tiles wait for every species' lighting")
                                .to_proto()
                        })
                        .collect();
                    (v1::assignment::Task::Tile(tile), lighting)
                }
            };
            let msg = v1::CoordinatorMessage {
                kind: Some(v1::coordinator_message::Kind::Assignment(v1::Assignment {
                    task_id: d.attempt,
                    job_id: job_id_string(d.job),
                    scene: Some(job.scene_digest.to_proto()),
                    assets: job.assets.clone(),
                    task: Some(task),
                    lb_lighting,
                })),
            };
            if let Some(w) = self.workers.get(&d.worker) {
                // A closed downlink means the stream is ending; its uplink task removes the worker
                // and requeues this lease.
                let _ = w.tx.send(Ok(msg));
            }
        }
    }

    /// Ends a job with `state`, cancelling `revoked` leases on their workers and telling watchers.
    fn end_job(
        &mut self,
        job_id: JobId,
        state: JobState,
        revoked: &[(WorkerId, AttemptId)],
        now: Instant,
    ) {
        let mut by_worker: BTreeMap<WorkerId, Vec<AttemptId>> = BTreeMap::new();
        for &(w, a) in revoked {
            by_worker.entry(w).or_default().push(a);
        }
        for (w, task_ids) in by_worker {
            if let Some(conn) = self.workers.get(&w) {
                let cancel = v1::Cancel { task_ids };
                let _ = conn.tx.send(Ok(v1::CoordinatorMessage {
                    kind: Some(v1::coordinator_message::Kind::Cancel(cancel)),
                }));
            }
        }
        if let Some(job) = self.jobs.get_mut(&job_id) {
            job.state = state;
            job.ended_at = Some(now);
            job.framebuffer = None;
            let status = job.status(job_id);
            let _ = job.events.send(v1::JobEvent {
                event: Some(v1::job_event::Event::Finished(status)),
            });
        }
    }

    /// Forgets the oldest ended jobs beyond `keep`.
    fn forget_old_jobs(&mut self, keep: usize) {
        let ended: Vec<JobId> = self
            .jobs
            .iter()
            .filter(|(_, j)| j.state.ended())
            .map(|(&id, _)| id)
            .collect();
        if ended.len() > keep {
            for id in &ended[..ended.len() - keep] {
                self.jobs.remove(id);
                self.sched.remove_job(*id);
            }
        }
    }

    /// Every connected worker as the wire describes it.
    pub fn worker_statuses(&self) -> Vec<v1::WorkerStatus> {
        self.workers
            .iter()
            .map(|(&id, w)| v1::WorkerStatus {
                worker_id: worker_id_string(id),
                name: w.name.clone(),
                capabilities: Some(w.capabilities.clone()),
                tasks_in_flight: u32::try_from(self.sched.in_flight(id)).unwrap_or(u32::MAX),
                tasks_done: w.tasks_done,
                tasks_failed: w.tasks_failed,
                draining: w.draining,
            })
            .collect()
    }
}

impl JobRecord {
    /// What scheduler task `task` of this job is.
    pub fn task_kind(&self, task: usize) -> TaskKind {
        match task.checked_sub(self.lighting_tasks.len()) {
            None => TaskKind::Lighting(task),
            Some(t) => TaskKind::Tile(self.tiles[t]),
        }
    }

    /// A task's name for errors: `tile 12 (at 0, 64, 64×64)` or `the lighting solve of species
    /// "beech"`.
    pub fn task_label(&self, task: usize) -> String {
        match self.task_kind(task) {
            TaskKind::Lighting(i) => format!(
                "the lighting solve of species {:?}",
                self.lighting_tasks[i].species_name
            ),
            TaskKind::Tile(t) => format!(
                "tile {} (at {}, {}, {}×{})",
                task - self.lighting_tasks.len(),
                t.x0,
                t.y0,
                t.width,
                t.height
            ),
        }
    }

    /// The job's status as the wire describes it.
    pub fn status(&self, id: JobId) -> v1::JobStatus {
        let end = self.ended_at.unwrap_or_else(Instant::now);
        let elapsed_s = end.duration_since(self.submitted_at).as_secs_f64();
        let tiles_total = u32::try_from(self.tiles.len()).unwrap_or(u32::MAX);
        let tiles_per_s = if elapsed_s > 0.0 {
            f64::from(self.tiles_done) / elapsed_s
        } else {
            0.0
        };
        let remaining = f64::from(tiles_total - self.tiles_done.min(tiles_total));
        let eta_s = if remaining == 0.0 {
            0.0
        } else if tiles_per_s > 0.0 {
            remaining / tiles_per_s
        } else {
            -1.0
        };
        let (state, error) = match &self.state {
            JobState::Running | JobState::Finalizing => (v1::JobState::Running, String::new()),
            JobState::Succeeded => (v1::JobState::Succeeded, String::new()),
            JobState::Failed(e) => (v1::JobState::Failed, e.clone()),
            JobState::Cancelled => (v1::JobState::Cancelled, String::new()),
        };
        v1::JobStatus {
            job_id: job_id_string(id),
            name: self.name.clone(),
            state: state as i32,
            progress: Some(v1::Progress {
                tiles_done: self.tiles_done,
                tiles_total,
                tiles_per_s,
                eta_s,
                elapsed_s,
                tasks_per_worker: self
                    .tasks_per_worker
                    .iter()
                    .map(|(&w, &n)| v1::WorkerTasks {
                        worker_id: worker_id_string(w),
                        tasks_done: n,
                    })
                    .collect(),
                rays_cast: self.rays_cast,
                failed_attempts: self.failed_attempts,
                lighting_done: self.lighting_done,
                lighting_total: self.lighting_tasks.len() as u32,
            }),
            error,
            width: self.scene.camera.width,
            height: self.scene.camera.height,
        }
    }

    /// Whether the job has ended (succeeded, failed or cancelled).
    pub fn ended(&self) -> bool {
        self.state.ended()
    }

    /// Broadcasts progress if watchers exist and 100 ms passed since the last broadcast (or `force`).
    fn maybe_send_progress(&mut self, id: JobId, now: Instant, force: bool) {
        if self.events.receiver_count() == 0 {
            return;
        }
        let due = self
            .last_progress_at
            .is_none_or(|t| now.duration_since(t) >= Duration::from_millis(100));
        if due || force {
            self.last_progress_at = Some(now);
            let status = self.status(id);
            let _ = self.events.send(v1::JobEvent {
                event: Some(v1::job_event::Event::Progress(status)),
            });
        }
    }
}

/// An 8-bit preview of a finished tile, with the job's exposure and tone mapper.
fn preview(job: &JobRecord, image: &TileImage) -> v1::TilePreview {
    let r = &job.scene.render;
    let rgb8 = image
        .combined
        .iter()
        .flat_map(|&c| sylva_core::tonemap::to_display_srgb8(c, r.exposure_ev, r.tone_mapper))
        .collect();
    v1::TilePreview {
        tile: Some(tile_to_proto(image.tile)),
        rgb8,
    }
}
