//! Results and failures of task attempts: what a finished tile, a solved species lighting or a
//! failed attempt does to its job (framebuffer, stored solves, retries, job failure), and the
//! encoding of a job's outputs once its last tile is in.
//!
//! These are the hub's methods for [`WorkerEvent::Finished`](crate::domain::WorkerEvent) and
//! [`WorkerEvent::Failed`](crate::domain::WorkerEvent); each takes the hub's lock once, records
//! what happened in the state database ([`crate::state`]) and ends with a dispatch pass, since a
//! finished or failed task can make other tasks ready.

use std::sync::Arc;
use std::time::Instant;

use sylva_core::lb::species::LbSpeciesLight;
use sylva_core::tile::{TileImage, TileSums};

use crate::domain::{AttemptId, FailureNote, JobId, JobState, TaskKind, TaskResult, WorkerId};
use crate::frame_store::{encode_outputs, FrameTarget};
use crate::hub::{Hub, Ledger};
use crate::jobs::LightingRedo;
use crate::scheduler::{AttemptError, AttemptRef, Failure, JobFailure, JobPhase};
use crate::state::StoredTile;

impl Hub {
    /// Accepts the result of `worker`'s attempt `attempt`. A result that does not fit its task (a
    /// tile other than the one assigned, an unreadable lighting blob) is a failed attempt, not a
    /// protocol error.
    pub(crate) fn complete(
        self: &Arc<Self>,
        worker: WorkerId,
        attempt: AttemptId,
        result: TaskResult,
    ) -> Result<(), AttemptError> {
        let kind = {
            let ledger = self.lock();
            let at = ledger.sched.check_lease(worker, attempt)?;
            ledger.task_kind(at)
        };
        match (kind, result) {
            (TaskKind::Tile(tile), TaskResult::Tile(image)) if tile == image.tile => {
                // Untrusted: a NaN or negative pixel fails this attempt, never the frame.
                match image.check_plausible() {
                    Ok(()) => self.complete_tile(worker, attempt, image),
                    Err(e) => {
                        let error = format!("the worker returned implausible pixels: {e}");
                        self.fail_task(worker, attempt, Failure::Transient, &error);
                        Ok(())
                    }
                }
            }
            (TaskKind::Tile(_), TaskResult::Tile(_)) => {
                self.fail_task(
                    worker,
                    attempt,
                    Failure::Transient,
                    "the worker returned pixels for a different tile than assigned",
                );
                Ok(())
            }
            (TaskKind::TilePass { tile, samples }, TaskResult::Sums(sums))
                if tile == sums.tile && samples == sums.samples =>
            {
                match sums.check_plausible() {
                    Ok(()) => self.complete_pass(worker, attempt, sums),
                    Err(e) => {
                        let error = format!("the worker returned implausible sums: {e}");
                        self.fail_task(worker, attempt, Failure::Transient, &error);
                        Ok(())
                    }
                }
            }
            (TaskKind::TilePass { .. }, TaskResult::Sums(_)) => {
                self.fail_task(
                    worker,
                    attempt,
                    Failure::Transient,
                    "the worker returned sums for a different tile or samples than assigned",
                );
                Ok(())
            }
            (TaskKind::TilePass { .. } | TaskKind::Lighting(_), TaskResult::Tile(_))
            | (TaskKind::Tile(_) | TaskKind::Lighting(_), TaskResult::Sums(_)) => {
                self.fail_task(
                    worker,
                    attempt,
                    Failure::Transient,
                    "the worker returned a result of another kind than its task",
                );
                Ok(())
            }
            (TaskKind::Lighting(index), TaskResult::Lighting(blob)) => {
                // Checked here (magic, format version, header, sizes, trailing sha256) so that a
                // broken solve is retried elsewhere instead of failing every tile that reads it.
                match LbSpeciesLight::from_bytes(&blob) {
                    Ok(_) => self.complete_lighting(worker, attempt, index, blob),
                    Err(e) => {
                        let error = format!("malformed species lighting result: {e}");
                        self.fail_task(worker, attempt, Failure::Transient, &error);
                        Ok(())
                    }
                }
            }
            (TaskKind::Tile(_) | TaskKind::TilePass { .. }, TaskResult::Lighting(_)) => {
                self.fail_task(
                    worker,
                    attempt,
                    Failure::Transient,
                    "the worker returned lighting for a tile task",
                );
                Ok(())
            }
        }
    }

    /// Ends the lease of a finished attempt in the scheduler, counting the task and its
    /// dispatch-to-result time in the metrics.
    fn complete_lease(
        &self,
        ledger: &mut Ledger,
        worker: WorkerId,
        attempt: AttemptId,
        now: Instant,
    ) -> Result<(AttemptRef, f32), AttemptError> {
        let age = ledger.sched.lease_age(attempt, now);
        let at = ledger.sched.complete(worker, attempt, now)?;
        let mut seconds = 0.0;
        if let Some((class, age)) = age {
            self.metrics().task_completed(class, age.as_secs_f64());
            seconds = age.as_secs_f32();
        }
        Ok((at, seconds))
    }

    /// Puts a finished tile (already checked to be the assigned one) into its job; after the
    /// job's last tile, encodes the outputs on a blocking thread.
    fn complete_tile(
        self: &Arc<Self>,
        worker: WorkerId,
        attempt: AttemptId,
        image: TileImage,
    ) -> Result<(), AttemptError> {
        let now = Instant::now();
        let mut ledger = self.lock();
        let (at, seconds) = self.complete_lease(&mut ledger, worker, attempt, now)?;
        ledger.workers.count_done(worker);
        self.finish_tile(ledger, at, worker, attempt, (image, seconds), now);
        Ok(())
    }

    /// Folds the sums of a finished progressive pass (already checked to be the assigned tile
    /// and samples) into its tile ([`crate::jobs::JobRecord::fold_pass`]); the pass that
    /// completes the tile puts it into the frame as [`Self::complete_tile`] does.
    fn complete_pass(
        self: &Arc<Self>,
        worker: WorkerId,
        attempt: AttemptId,
        sums: TileSums,
    ) -> Result<(), AttemptError> {
        let now = Instant::now();
        let mut ledger = self.lock();
        let (at, seconds) = self.complete_lease(&mut ledger, worker, attempt, now)?;
        ledger.workers.count_done(worker);
        let job = ledger
            .jobs
            .get_mut(at.job)
            .expect("a leased task's job is in the store");
        let finished = {
            let span = job.task_span(at.job, at.task, attempt);
            let _entered = span.enter();
            let finished = job.fold_pass(at.task, worker, sums, seconds);
            if finished.is_none() {
                tracing::debug!(worker, "pass done");
                job.maybe_send_progress(at.job, now, false);
            }
            finished
        };
        match finished {
            Some(finished) => self.finish_tile(ledger, at, worker, attempt, finished, now),
            None => ledger.dispatch_ready(now),
        }
        Ok(())
    }

    /// Records the finished tile `image` of the completed attempt `at` (its lease already
    /// ended), which took `seconds` from dispatch to result (all its passes): into the frame and
    /// the state database; after the job's last tile, encodes the outputs on a blocking thread.
    fn finish_tile(
        self: &Arc<Self>,
        mut ledger: std::sync::MutexGuard<'_, Ledger>,
        at: AttemptRef,
        worker: WorkerId,
        attempt: AttemptId,
        (image, seconds): (TileImage, f32),
        now: Instant,
    ) {
        let all_done = ledger.sched.job_phase(at.job) == Some(&JobPhase::AllTasksDone);
        let job = ledger
            .jobs
            .get_mut(at.job)
            .expect("a leased task's job is in the store");
        let span = job.task_span(at.job, at.task, attempt);
        let _entered = span.enter();
        let tile = job.tile_index(at.task).expect("a tile task");
        let rays = image.rays_cast;
        let recorded = job
            .record_tile(at.job, at.task, worker, image, seconds)
            .and_then(|checksum| {
                let row = StoredTile {
                    tile,
                    rays,
                    checksum,
                    worker_key: ledger.workers.key(worker).map(str::to_string),
                };
                let name = ledger.workers.name(worker);
                ledger
                    .store
                    .record_tile(at.job, &row, &name)
                    .map_err(|e| format!("cannot record the tile: {e}"))
            });
        if let Err(error) = recorded {
            // The frame cannot be assembled (its scratch file cannot be written) or its progress
            // not recorded: the job fails.
            let revoked = ledger.sched.cancel_job(at.job);
            ledger.end_job(at.job, JobState::Failed(error), &revoked, now);
            ledger.sched.remove_job(at.job);
            ledger.dispatch_ready(now);
            return;
        }
        let job = ledger
            .jobs
            .get_mut(at.job)
            .expect("a leased task's job is in the store");
        tracing::debug!(worker, rays, "tile done");
        let framebuffer = if all_done {
            job.start_finalizing(now)
        } else {
            None
        };
        job.maybe_send_progress(at.job, now, all_done);
        ledger.dispatch_ready(now);
        drop(ledger);
        if let Some(frame) = framebuffer {
            let hub = Arc::clone(self);
            let job_span = tracing::info_span!("job", job = at.job);
            tokio::task::spawn_blocking(move || job_span.in_scope(|| hub.finalize(at.job, frame)));
        }
    }

    /// Accepts the solved lighting of the job's lighting task `index` (already checked to be a
    /// readable sylva-lb blob): it enters the blob store, becomes the stored solution of its solve key and the
    /// species' lighting in this job; tiles become ready once every species is lit.
    fn complete_lighting(
        &self,
        worker: WorkerId,
        attempt: AttemptId,
        index: usize,
        blob: Vec<u8>,
    ) -> Result<(), AttemptError> {
        // Pinned at once: no upload may evict it before the job holds it.
        let pin = match self.blobs().insert_pinned(&blob) {
            Ok(pin) => pin,
            Err(e) => {
                let error = format!("cannot store the species lighting: {e}");
                self.fail_task(worker, attempt, Failure::Transient, &error);
                return Ok(());
            }
        };
        let digest = pin.digests()[0];
        let now = Instant::now();
        let mut ledger = self.lock();
        let (at, _) = self.complete_lease(&mut ledger, worker, attempt, now)?;
        ledger.workers.count_done(worker);
        if let Some(job) = ledger.jobs.get_mut(at.job) {
            job.keep_blobs(pin);
        }
        let span = ledger
            .jobs
            .get(at.job)
            .map(|j| j.task_span(at.job, at.task, attempt));
        let _entered = span.as_ref().map(tracing::Span::enter);
        if let Some(key) = ledger.jobs.record_lighting(at.job, index, worker, digest) {
            if let Err(e) = ledger.store.put_solution(&key, &digest) {
                // Only reuse after a restart is lost: the job has its lighting.
                tracing::error!("{e}");
            }
        }
        tracing::info!(worker, blob = %digest, "species lighting solved");
        if let Some(job) = ledger.jobs.get_mut(at.job) {
            job.maybe_send_progress(at.job, now, true);
        }
        ledger.dispatch_ready(now);
        Ok(())
    }

    /// Encodes the outputs of a job whose tiles are all in into its folder, then marks it
    /// succeeded (or failed).
    pub(crate) fn finalize(&self, id: JobId, frame: FrameTarget) {
        let Some((scene, dir, frames)) = self.lock().jobs.get(id).map(|j| {
            (
                j.scene.clone(),
                j.files_dir().to_path_buf(),
                j.frames_total(),
            )
        }) else {
            return;
        };
        let outcome = encode_outputs(&scene, frame, &dir, frames);
        let mut ledger = self.lock();
        let Some(job) = ledger.jobs.get_mut(id) else {
            return;
        };
        job.finish(id, outcome);
        tracing::info!(job = id, state = ?job.state, "job ended");
        ledger.record_end(id);
        ledger.sched.remove_job(id);
    }

    /// Records a failed attempt of kind `failure` and its consequences (retry, blocklist, job
    /// failure). A report the scheduler does not accept (stale, or not this worker's) is ignored.
    pub(crate) fn fail_task(
        &self,
        worker: WorkerId,
        attempt: AttemptId,
        failure: Failure,
        error: &str,
    ) {
        let now = Instant::now();
        let mut ledger = self.lock();
        let outcome = match ledger.sched.fail(worker, attempt, failure, error, now) {
            Ok(o) => o,
            Err(e) => {
                tracing::debug!(worker, attempt, "ignored failure report: {e}");
                return;
            }
        };
        let (job_id, task) = (outcome.attempt.job, outcome.attempt.task);
        ledger
            .workers
            .count_failed(worker, job_id, failure == Failure::Transient);
        self.metrics().task_failed(failure.as_str());
        let name = ledger.workers.name(worker);
        let Some(job) = ledger.jobs.get_mut(job_id) else {
            ledger.dispatch_ready(now);
            return;
        };
        let span = job.task_span(job_id, task, attempt);
        let _entered = span.enter();
        job.record_failed_attempt();
        let label = job.task_label(task);
        let tile = job.tile_index(task);
        let kind = failure.as_str();
        job.note_failure(FailureNote {
            task: label.clone(),
            worker: name.clone(),
            kind,
            message: error.to_string(),
        });
        let key = ledger.workers.key(worker).map(str::to_string);
        if let Err(e) =
            ledger
                .store
                .record_failure(job_id, &label, tile, &name, key.as_deref(), kind, error)
        {
            tracing::error!("{e}");
        }
        if outcome.worker_blocklisted {
            tracing::warn!(
                worker,
                "worker blocklisted for the job after repeated failures"
            );
        }
        match outcome.retry_after {
            Some(wait) => tracing::warn!(
                worker,
                kind = ?failure,
                "task failed: {error}; it may return to this worker after {wait:?} if no other can \
                 take it"
            ),
            None => tracing::warn!(worker, kind = ?failure, "task failed: {error}"),
        }
        if let Some((reason, revoked)) = outcome.job_failed {
            let message = match reason {
                JobFailure::Fatal => format!("{label} failed: {error}"),
                JobFailure::NoEligibleWorker => format!(
                    "{label} failed, and no connected worker may run it any more (all are \
                     blocklisted for this job, draining, or cannot run it); last error: {error}"
                ),
                JobFailure::TooManyFailures { workers } => {
                    let n = ledger.sched.config().max_task_failures;
                    let on = if workers == 1 {
                        "on its only worker".to_string()
                    } else {
                        format!("on {workers} workers")
                    };
                    format!("{label} failed {n} times {on}; last error: {error}")
                }
            };
            ledger.end_job(job_id, JobState::Failed(message), &revoked, now);
        }
        ledger.dispatch_ready(now);
    }

    /// A worker could not attach the lighting of species `species` to its tile task (corrupt, or
    /// solved for another species or settings): unless the job already solved that species again
    /// too often, the stored solution is forgotten, the species gets a new lighting task that
    /// every unfinished tile of the frames sharing that solve waits for, and the tile goes back
    /// in line without counting against the worker. Otherwise the report is an ordinary transient failure.
    pub(crate) fn lighting_unusable(
        &self,
        worker: WorkerId,
        attempt: AttemptId,
        species: usize,
        error: &str,
    ) {
        let now = Instant::now();
        let mut ledger = self.lock();
        let Ok(at) = ledger.sched.check_lease(worker, attempt) else {
            return;
        };
        let frame = ledger
            .jobs
            .get(at.job)
            .and_then(|j| j.task_frame(at.task))
            .unwrap_or(0);
        let redo = match ledger.task_kind(at) {
            TaskKind::Tile(_) | TaskKind::TilePass { .. } => ledger
                .jobs
                .get(at.job)
                .expect("a leased task's job is in the store")
                .check_redo_lighting(frame, species),
            TaskKind::Lighting(_) => {
                LightingRedo::Refused("the report came from a lighting task".into())
            }
        };
        match redo {
            LightingRedo::Plan => self.metrics().task_failed("lighting_unusable"),
            LightingRedo::Pending => {
                if let Err(e) = ledger.sched.requeue(worker, attempt, now) {
                    tracing::debug!(worker, attempt, "requeue after unusable lighting: {e}");
                }
                ledger.dispatch_ready(now);
                return;
            }
            LightingRedo::Refused(why) => {
                drop(ledger);
                let error = format!("{error} (not solved again: {why})");
                self.fail_task(worker, attempt, Failure::Transient, &error);
                return;
            }
        }
        let job = ledger
            .jobs
            .get(at.job)
            .expect("a leased task's job is in the store");
        let (cost, tiles) = (
            job.lighting_cost(),
            job.tile_tasks_sharing_lighting(frame, species),
        );
        let Some(index) = ledger.sched.add_prerequisite(at.job, cost, &tiles) else {
            return;
        };
        let job = ledger
            .jobs
            .get_mut(at.job)
            .expect("a leased task's job is in the store");
        let (key, dropped) = job.redo_lighting(frame, species, index);
        let name = job.scene.species[species].name.clone();
        if let Some(digest) = dropped {
            ledger.jobs.forget_solution(&key, digest);
            if let Err(e) = ledger.store.delete_solution(&key, &digest) {
                tracing::error!("{e}");
            }
            tracing::warn!(
                job = at.job,
                worker,
                blob = %digest,
                "species {name:?}: a worker could not attach its lighting ({error}); solving it \
                 again"
            );
        }
        if let Err(e) = ledger.sched.requeue(worker, attempt, now) {
            tracing::debug!(worker, attempt, "requeue after unusable lighting: {e}");
        }
        ledger.dispatch_ready(now);
    }
}
