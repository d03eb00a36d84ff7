//! The hub: the coordinator without its sockets. The gRPC services hand it submissions, queries
//! and worker events in domain types; it updates the scheduler, the job store and the worker
//! registry together and sends assignments and cancels down the workers' downlinks.
//!
//! Everything it knows sits in one [`Ledger`] behind one mutex. Every event takes the lock,
//! updates the ledger and runs one dispatch pass ([`Ledger::dispatch_ready`]) whose assignments
//! go straight onto the downlinks. Nothing awaits while holding the lock; output encoding runs on
//! a blocking thread. How results change a job is in `results.rs`; the unit tests below drive a
//! hub with channel downlinks and no sockets.
//!
//! The hub owns the coordinator's data folder: the blob store (`blobs/`, its own lock), the
//! jobs' frames and outputs (`frames/`, see [`crate::frame_store`]) and the state database
//! (`state.sqlite3`, see [`crate::state`]), behind the folder's lock ([`crate::data_lock`]), taken
//! before any of them is opened. Every transition of a job is recorded in the database under the
//! ledger's lock; a hub started on a folder with recorded jobs resumes them (`recovery.rs`).

use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use tokio::sync::broadcast;

use crate::blob_store::BlobStore;
use crate::config::CoordinatorConfig;
use crate::data_lock::DataDirLock;
use crate::domain::{
    AttemptId, FailureKind, JobDetail, JobEvent, JobId, JobSpec, JobState, JobStatus, LayerPixels,
    Outputs, SubmittedJob, TaskKind, ViewLayer, WorkerEvent, WorkerHello, WorkerId, WorkerStatus,
};
use crate::error::CoordinatorError;
use crate::frame_store::FrameStore;
use crate::jobs::{JobStorage, JobStore, ValidJob};
use crate::ops::metrics::{job_state_index, CoordinatorMetrics, Snapshot};
use crate::scheduler::TaskCounts;
use crate::scheduler::{AttemptError, AttemptRef, Failure, Scheduler};
use crate::state::{unix_ms_now, NewJob, StateStore};
use crate::workers::{Downlink, WorkerRegistry};

/// Everything the hub knows, behind its lock: the three must change together.
pub(crate) struct Ledger {
    /// Task states, credits, leases and retries.
    pub(crate) sched: Scheduler,
    /// What every task is, and what its results make.
    pub(crate) jobs: JobStore,
    /// Where assignments go.
    pub(crate) workers: WorkerRegistry,
    /// The record of every job's transitions, for a restart.
    pub(crate) store: StateStore,
    /// Results dealt with but not yet acknowledged, with the store batch that holds their rows
    /// ([`Ledger::send_durable_acks`]), oldest first: their batch numbers never decrease.
    pub(crate) unacked: std::collections::VecDeque<PendingAck>,
}

/// A result to acknowledge once the store batch holding its rows is committed.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PendingAck {
    pub(crate) worker: WorkerId,
    pub(crate) attempt: AttemptId,
    /// [`StateStore::current_batch`] when the result had been dealt with.
    pub(crate) batch: u64,
}

impl Ledger {
    /// Every connected worker, with the labels of the tasks it runs.
    pub(crate) fn workers_now(&self) -> Vec<WorkerStatus> {
        self.workers.statuses(&self.sched, |job, task| {
            self.jobs.get(job).map(|j| crate::domain::CurrentTask {
                job,
                owner: j.owner.clone(),
                label: j.task_label(task),
            })
        })
    }
}

/// A new watcher's view of a job: its current state, and the events after it unless it ended.
pub struct JobWatch {
    /// The job's progress now, or its final status if it has ended.
    pub first: JobEvent,
    /// Every later event, the final one last; `None` when `first` is final.
    pub events: Option<broadcast::Receiver<JobEvent>>,
}

/// The coordinator's core, shared by the three services and the lease-expiry ticker.
pub struct Hub {
    ledger: Mutex<Ledger>,
    /// The blob store (its own lock).
    blobs: Arc<BlobStore>,
    /// The jobs' folders.
    frames: FrameStore,
    /// The configuration.
    config: CoordinatorConfig,
    /// Counters and histograms for the metrics endpoint.
    metrics: CoordinatorMetrics,
    /// This hub's hold on the data folder (released before a temporary folder is removed).
    _data_lock: DataDirLock,
    /// The data folder when the configuration names none: removed when the hub is dropped,
    /// after everything in it (declared last, so dropped last).
    _temporary_data_dir: Option<tempfile::TempDir>,
}

impl Hub {
    /// See [`DataDirLock::released`]: fails its `changed()` once this hub is dropped and its
    /// data folder unlocked.
    pub(crate) fn data_folder_released(&self) -> tokio::sync::watch::Receiver<()> {
        self._data_lock.released()
    }

    /// A hub with no jobs and no workers, keeping its files in `config.data_dir` (or a temporary
    /// folder). Fails if the folder cannot be made ready, or with
    /// [`CoordinatorError::DataDirInUse`] if another coordinator holds it.
    pub fn new(config: CoordinatorConfig) -> Result<Arc<Self>, CoordinatorError> {
        let (temporary, data_dir) = match &config.data_dir {
            Some(dir) => (None, dir.clone()),
            None => {
                let temp = tempfile::Builder::new()
                    .prefix("sylva-coordinator-")
                    .tempdir()
                    .map_err(|source| CoordinatorError::Storage {
                        what: "creating a temporary data folder".into(),
                        source,
                    })?;
                let path = temp.path().to_path_buf();
                (Some(temp), path)
            }
        };
        // Locked before anything in it is emptied or indexed.
        let data_lock = DataDirLock::acquire(&data_dir)?;
        let blobs = BlobStore::open(
            &data_dir.join("blobs"),
            config.max_blob_store_bytes,
            config.max_blob_bytes,
        )?;
        let store = StateStore::open(&data_dir)?;
        let key = store.job_id_key(crate::domain::process_job_id_key)?;
        crate::domain::adopt_job_id_key(key).map_err(CoordinatorError::State)?;
        let recovered = store.load()?;
        let frames = FrameStore::open(
            &data_dir.join("frames"),
            &crate::recovery::folders_to_keep(&recovered),
            temporary.is_none(),
        )?;
        let mut sched = Scheduler::new(config.scheduler.clone());
        sched.set_next_job_id(store.last_job_id()? + 1);
        tracing::debug!(data_dir = %data_dir.display(), "coordinator data folder ready");
        let hub = Arc::new(Self {
            ledger: Mutex::new(Ledger {
                sched,
                jobs: JobStore::default(),
                workers: WorkerRegistry::default(),
                store,
                unacked: std::collections::VecDeque::new(),
            }),
            blobs,
            frames,
            config,
            metrics: CoordinatorMetrics::new(),
            _data_lock: data_lock,
            _temporary_data_dir: temporary,
        });
        hub.recover(recovered);
        Ok(hub)
    }

    /// Whether this hub's jobs survive it: it has a data folder of its own (not a temporary
    /// one), so every frame is assembled on disk and its files stay when it stops.
    pub fn is_durable(&self) -> bool {
        self._temporary_data_dir.is_none()
    }

    /// The jobs' folders.
    pub(crate) fn frames(&self) -> &FrameStore {
        &self.frames
    }

    /// The configuration.
    pub fn config(&self) -> &CoordinatorConfig {
        &self.config
    }

    /// The blob store.
    pub fn blobs(&self) -> &Arc<BlobStore> {
        &self.blobs
    }

    /// Takes the lock (a panic elsewhere does not make the state unusable: every update is
    /// completed before anything that could panic).
    pub(crate) fn lock(&self) -> MutexGuard<'_, Ledger> {
        self.ledger.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Validates and accepts a job; its first tasks go out at once.
    pub fn submit(&self, spec: JobSpec) -> Result<SubmittedJob, CoordinatorError> {
        // Pinned first, so that no upload evicts the job's blobs between the checks and the job.
        let mut wanted = vec![("scene".to_string(), spec.scene)];
        wanted.extend(
            spec.assets
                .iter()
                .map(|a| (format!("asset {:?}", a.path), a.digest)),
        );
        let pins = self.blobs.pin(&wanted)?;
        // Parsing and validating the scene happens before the lock.
        let valid = ValidJob::check(spec, &self.blobs, &self.config.admission)?;
        let mut ledger = self.lock();
        let now = Instant::now();
        let admitted = ledger
            .jobs
            .admit(&valid, &self.config.admission, self.is_durable())?;
        ledger.forget(&admitted.forgotten);
        let files = self.frames.new_job();
        let (width, height) = valid.frame_size();
        let frame = files.frame(admitted.placement, width, height)?;
        let folder = files.name();
        let (scene_toml, scene_digest, assets) = valid.recorded_parts();
        let (scene_toml, assets) = (scene_toml.to_string(), assets.to_vec());
        let progressive = valid.progressive();
        let storage = JobStorage {
            pins,
            files,
            frame: Some(frame),
            disk_bytes: admitted.disk_bytes,
        };
        let record = ledger.jobs.new_record(valid, storage);
        let id = ledger
            .sched
            .add_job(record.task_dependencies(), record.task_costs());
        let recorded = ledger.store.insert_job(&NewJob {
            id,
            name: &record.name,
            owner: &record.owner,
            scene_toml: &scene_toml,
            scene: scene_digest,
            assets: &assets,
            folder: &folder,
            submitted_unix_ms: unix_ms_now(),
            progressive,
        });
        if let Err(e) = recorded {
            // Not durable, so not accepted: the client may submit again.
            ledger.sched.cancel_job(id);
            ledger.sched.remove_job(id);
            record.remove_files();
            return Err(e);
        }
        let submitted = SubmittedJob {
            job: id,
            tiles_total: record.tiles_total(),
            lighting_tasks: record.lighting_total(),
            frames_total: record.frames_total(),
            passes_per_tile: record.passes_per_tile(),
        };
        ledger.jobs.insert(id, record);
        self.forget_old_jobs(&mut ledger, now);
        ledger.dispatch_ready(now);
        tracing::info!(
            job = id,
            tiles = submitted.tiles_total,
            lighting_tasks = submitted.lighting_tasks,
            frame = ?admitted.placement,
            "job submitted"
        );
        Ok(submitted)
    }

    /// Forgets the ended jobs beyond the retention limits (count and age).
    fn forget_old_jobs(&self, ledger: &mut Ledger, now: Instant) {
        let forgotten = ledger.jobs.forget_old(
            self.config.keep_finished_jobs,
            self.config.finished_job_retention,
            now,
        );
        ledger.forget(&forgotten);
    }

    /// Who submitted job `id` (a token name; empty in open mode).
    pub fn job_owner(&self, id: JobId) -> Result<String, CoordinatorError> {
        Ok(self.lock().jobs.find(id)?.owner.clone())
    }

    /// The state and progress of job `id`.
    pub fn job_status(&self, id: JobId) -> Result<JobStatus, CoordinatorError> {
        Ok(self.lock().jobs.find(id)?.status(id))
    }

    /// Every job, newest first, and every connected worker.
    pub fn overview(&self) -> (Vec<JobStatus>, Vec<WorkerStatus>) {
        let ledger = self.lock();
        let jobs = ledger
            .jobs
            .newest_first()
            .map(|(id, j)| j.status(id))
            .collect();
        (jobs, ledger.workers_now())
    }

    /// Job `id` with its latest failures and, `with_tiles`, its tiles' timings (else none).
    pub fn job_detail(&self, id: JobId, with_tiles: bool) -> Result<JobDetail, CoordinatorError> {
        Ok(self.lock().jobs.find(id)?.detail(id, with_tiles))
    }

    /// The name of job `id`'s indirect layer: `lb`, `path` or `ambient` (no indirect layer of
    /// its own).
    pub fn job_indirect_layer(&self, id: JobId) -> Result<&'static str, CoordinatorError> {
        let ledger = self.lock();
        Ok(sylva_core::render::indirect_layer_name(
            &ledger.jobs.find(id)?.scene,
        ))
    }

    /// Job `id`'s display transform: its exposure (stops) and tone mapper.
    pub fn job_display(
        &self,
        id: JobId,
    ) -> Result<(f32, sylva_core::scene::ToneMapper), CoordinatorError> {
        let ledger = self.lock();
        let r = &ledger.jobs.find(id)?.scene.render;
        Ok((r.exposure_ev, r.tone_mapper))
    }

    /// Layer `layer` of frame `frame` of job `id` as assembled so far (copied under the lock;
    /// tone-map it outside). `None` when the frame is not in memory: assembled on disk, or
    /// already handed to encoding (its outputs are then the view).
    pub fn layer_pixels(
        &self,
        id: JobId,
        frame: u32,
        layer: ViewLayer,
    ) -> Result<Option<LayerPixels>, CoordinatorError> {
        Ok(self.lock().jobs.find(id)?.layer_pixels(frame, layer))
    }

    /// Unfinished tasks of running jobs by class and state (the autoscaling signal).
    pub fn task_counts(&self) -> TaskCounts {
        self.lock().sched.task_counts()
    }

    /// The hub's counters and histograms.
    pub(crate) fn metrics(&self) -> &CoordinatorMetrics {
        &self.metrics
    }

    /// What the metrics' gauges show now.
    pub(crate) fn metrics_snapshot(&self) -> Snapshot {
        let ledger = self.lock();
        let mut jobs = [0usize; 5];
        for (_, job) in ledger.jobs.newest_first() {
            jobs[job_state_index(&job.state)] += 1;
        }
        Snapshot {
            tasks: ledger.sched.task_counts(),
            workers: ledger.workers.statuses(&ledger.sched, |_, _| None),
            jobs,
            blob_store_bytes: self.blobs.stored_bytes(),
            blob_store_capacity_bytes: self.config.max_blob_store_bytes,
        }
    }

    /// Starts watching job `id`.
    pub fn watch(&self, id: JobId) -> Result<JobWatch, CoordinatorError> {
        let (first, events) = self.lock().jobs.find(id)?.watch(id);
        Ok(JobWatch { first, events })
    }

    /// The outputs of job `id`, once it succeeded.
    pub fn outputs(&self, id: JobId) -> Result<Outputs, CoordinatorError> {
        let ledger = self.lock();
        let job = ledger.jobs.find(id)?;
        let name = crate::domain::job_id_string(id);
        match (&job.state, &job.outputs) {
            (JobState::Succeeded, Some(o)) => Ok(o.clone()),
            (JobState::Failed(e), _) => Err(CoordinatorError::NotReady(format!(
                "job {name} failed: {e}"
            ))),
            (JobState::Cancelled, _) => Err(CoordinatorError::NotReady(format!(
                "job {name} was cancelled"
            ))),
            _ => Err(CoordinatorError::NotReady(format!(
                "job {name} is still running"
            ))),
        }
    }

    /// Cancels job `id` (a no-op once it ended); returns its status afterwards.
    pub fn cancel(&self, id: JobId) -> Result<JobStatus, CoordinatorError> {
        let now = Instant::now();
        let mut ledger = self.lock();
        if ledger.jobs.find(id)?.state == JobState::Running {
            let revoked = ledger.sched.cancel_job(id);
            ledger.end_job(id, JobState::Cancelled, &revoked, now);
            ledger.sched.remove_job(id);
            ledger.dispatch_ready(now);
            tracing::info!(job = id, "job cancelled");
        }
        Ok(ledger.jobs.find(id)?.status(id))
    }

    /// Registers a worker whose commands go to `downlink`; returns its id. A worker whose key
    /// has a history gets its counters and its failures per job back, blocklists included.
    pub fn connect_worker(&self, hello: WorkerHello, downlink: Downlink) -> WorkerId {
        let mut ledger = self.lock();
        let id = ledger.sched.add_worker(Instant::now());
        for (job, failures) in ledger.workers.insert(id, hello, downlink) {
            if ledger.sched.restore_worker_failures(job, id, failures) {
                tracing::info!(
                    worker = id,
                    job,
                    failures,
                    "a reconnected worker stays blocklisted for a job it failed"
                );
            }
        }
        id
    }

    /// Acknowledges `worker`'s result of attempt `attempt` (dealt with: recorded, refused or no
    /// longer needed) once what it caused is durable.
    pub fn acknowledge(&self, worker: WorkerId, attempt: AttemptId) {
        let mut ledger = self.lock();
        let batch = ledger.store.current_batch();
        ledger.unacked.push_back(PendingAck {
            worker,
            attempt,
            batch,
        });
        ledger.send_durable_acks();
    }

    /// Whether `worker` is still connected (it is not once its lease expired).
    pub fn is_connected(&self, worker: WorkerId) -> bool {
        self.lock().workers.contains(worker)
    }

    /// Drops a worker whose stream ended and requeues its tasks.
    pub fn disconnect_worker(&self, worker: WorkerId) {
        let mut ledger = self.lock();
        // A draining worker's last results: made durable and acknowledged while its downlink is
        // still open, so that it knows none is lost.
        if ledger.unacked.iter().any(|a| a.worker == worker) {
            ledger.commit_and_acknowledge(false);
        }
        ledger.unacked.retain(|a| a.worker != worker);
        ledger.workers.remove(worker);
        let requeued = ledger.sched.remove_worker(worker);
        if !requeued.is_empty() {
            tracing::info!(
                worker,
                tasks = requeued.len(),
                "worker gone; its tasks are back in the queue"
            );
        }
        ledger.dispatch_ready(Instant::now());
    }

    /// What `worker`'s attempt `attempt` is, so its result can be decoded: `None` when the attempt
    /// is stale (cancelled, expired, done) and its result is to be dropped, an error when it was
    /// never leased to this worker.
    pub fn leased_task(
        &self,
        worker: WorkerId,
        attempt: AttemptId,
    ) -> Result<Option<TaskKind>, CoordinatorError> {
        let ledger = self.lock();
        match ledger.sched.check_lease(worker, attempt) {
            Ok(at) => Ok(Some(ledger.task_kind(at))),
            Err(AttemptError::Stale(_)) => Ok(None),
            Err(e) => Err(CoordinatorError::Protocol(e.to_string())),
        }
    }

    /// Handles one event from `worker`. An error is a protocol violation that should end the
    /// worker's stream; stale reports are dropped quietly.
    pub fn handle(
        self: &Arc<Self>,
        worker: WorkerId,
        event: WorkerEvent,
    ) -> Result<(), CoordinatorError> {
        let now = Instant::now();
        match event {
            WorkerEvent::Heartbeat => self.lock().sched.heartbeat(worker, now),
            WorkerEvent::Credit(tasks) => {
                let mut ledger = self.lock();
                ledger.sched.grant_credits(worker, tasks, now);
                ledger.dispatch_ready(now);
            }
            WorkerEvent::Drain => {
                let mut ledger = self.lock();
                ledger.sched.set_draining(worker);
                ledger.workers.set_draining(worker);
                tracing::info!(worker, "worker draining");
            }
            WorkerEvent::Failed {
                attempt,
                kind,
                error,
            } => {
                if self.leased_task(worker, attempt)?.is_some() {
                    match kind {
                        FailureKind::Transient => {
                            self.fail_task(worker, attempt, Failure::Transient, &error);
                        }
                        FailureKind::Unsupported => {
                            self.fail_task(worker, attempt, Failure::Unsupported, &error);
                        }
                        FailureKind::Fatal => {
                            self.fail_task(worker, attempt, Failure::Fatal, &error);
                        }
                        FailureKind::LightingUnusable { species } => {
                            self.lighting_unusable(worker, attempt, species, &error);
                        }
                    }
                }
            }
            WorkerEvent::Finished { attempt, result } => {
                match self.complete(worker, attempt, result) {
                    Ok(()) | Err(AttemptError::Stale(_)) => {}
                    Err(e) => return Err(CoordinatorError::Protocol(e.to_string())),
                }
            }
        }
        Ok(())
    }

    /// The periodic pass: expires workers silent since before `now` minus the lease timeout
    /// (ends their streams and requeues their tasks), abandons attempts past their deadline
    /// (cancelled on their worker, failed as transient), commits a due batch of rows and
    /// acknowledges its results, forgets jobs past their retention, and hands out tasks whose
    /// retry backoff has passed.
    pub fn expire(&self, now: Instant) {
        let overdue = self.lock().sched.overdue(now);
        for o in overdue {
            self.lock().workers.cancel(&[(o.worker, o.attempt)]);
            let error = format!(
                "abandoned: no result within its deadline of {:.1} s",
                o.deadline.as_secs_f64()
            );
            self.metrics.task_abandoned();
            self.fail_task(o.worker, o.attempt, Failure::Transient, &error);
        }
        let mut ledger = self.lock();
        ledger.commit_and_acknowledge(true);
        self.forget_old_jobs(&mut ledger, now);
        let lost = ledger.sched.expire(now);
        for l in lost {
            self.metrics.worker_lost(l.requeued.len());
            tracing::warn!(
                worker = l.worker,
                tasks = l.requeued.len(),
                "worker missed its heartbeats; lease expired"
            );
            ledger.workers.close(
                l.worker,
                CoordinatorError::Unavailable("no heartbeat within the lease timeout".into()),
            );
        }
        ledger.dispatch_ready(now);
    }

    /// Commits the store's batch of rows if it is due and acknowledges the results it held (the
    /// service's batch tick, every [`crate::state::MAX_BATCH_AGE`]).
    pub fn commit_due(&self) {
        self.lock().commit_and_acknowledge(true);
    }

    /// Ends every worker stream (coordinator shutdown).
    pub fn close_all_workers(&self) {
        let mut ledger = self.lock();
        // What the workers sent last is committed and acknowledged before their streams end.
        ledger.commit_and_acknowledge(false);
        ledger
            .workers
            .close_all(|| CoordinatorError::Unavailable("the coordinator is shutting down".into()));
    }
}

impl Ledger {
    /// What the task of a leased attempt is.
    pub(crate) fn task_kind(&self, at: AttemptRef) -> TaskKind {
        self.jobs
            .get(at.job)
            .expect("a leased task's job is in the store")
            .task_kind(at.task)
    }

    /// One dispatch pass: every assignment the scheduler can make now (ready tasks, workers with
    /// credits) goes down its worker's downlink.
    pub(crate) fn dispatch_ready(&mut self, now: Instant) {
        for d in self.sched.dispatch(now) {
            let Some(job) = self.jobs.get(d.job) else {
                continue;
            };
            if tracing::enabled!(tracing::Level::DEBUG) {
                let span = job.task_span(d.job, d.task, d.attempt);
                tracing::debug!(parent: &span, worker = d.worker, "task assigned");
            }
            self.workers.assign(
                d.worker,
                job.assignment(d.job, d.task, d.attempt, d.deadline),
            );
        }
    }

    /// Commits the store's open batch (only if it is due, with `only_if_due`) and sends the
    /// acknowledgements that makes due. A commit error is logged: the batch is rolled back and
    /// its results are not acknowledged.
    pub(crate) fn commit_and_acknowledge(&mut self, only_if_due: bool) {
        let committed = if only_if_due {
            self.store.commit_if_due()
        } else {
            self.store.commit()
        };
        if let Err(e) = committed {
            tracing::error!("{e}");
        }
        self.send_durable_acks();
    }

    /// Sends the acknowledgements whose store batch is committed. Those whose batch was rolled
    /// back are dropped unsent: their rows never reached the database, and the worker counts
    /// them as unacknowledged.
    pub(crate) fn send_durable_acks(&mut self) {
        let marks = self.store.marks();
        // Entries come in batch order, so those whose batch is settled are at the front: the
        // cost is what is sent, not what waits.
        let mut due = Vec::new();
        while let Some(a) = self.unacked.front().copied() {
            if a.batch > marks.committed {
                break;
            }
            self.unacked.pop_front();
            if !marks.rolled_back.contains(&a.batch) {
                due.push((a.worker, a.attempt));
            }
        }
        if !due.is_empty() {
            self.workers.acknowledge(&due);
        }
    }

    /// Ends job `id` with `state`, cancelling `revoked` leases on their workers and telling
    /// watchers.
    pub(crate) fn end_job(
        &mut self,
        id: JobId,
        state: JobState,
        revoked: &[(WorkerId, AttemptId)],
        now: Instant,
    ) {
        self.workers.cancel(revoked);
        if let Some(job) = self.jobs.get_mut(id) {
            job.end(id, state, now);
            self.record_end(id);
        }
    }

    /// Records in the state database how job `id` ended (as its record now says). A job whose end
    /// cannot be recorded is resumed after a restart, never lost; the error is logged.
    pub(crate) fn record_end(&mut self, id: JobId) {
        self.workers.forget_job(id);
        let Some(job) = self.jobs.get(id) else {
            return;
        };
        let status = job.status(id);
        if let Err(e) = self.store.end_job(
            id,
            &job.state,
            job.outputs.as_ref(),
            status.progress.elapsed_s,
        ) {
            tracing::error!(job = id, "{e}");
        }
    }

    /// Drops forgotten jobs from the scheduler and the state database.
    pub(crate) fn forget(&mut self, forgotten: &[JobId]) {
        for &id in forgotten {
            self.sched.remove_job(id);
            if let Err(e) = self.store.delete_job(id) {
                tracing::error!(job = id, "{e}");
            }
        }
    }
}

#[cfg(test)]
#[path = "hub_tests.rs"]
mod tests;

#[cfg(test)]
#[path = "hub_fuzz_tests.rs"]
mod fuzz_tests;
