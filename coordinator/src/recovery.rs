//! Recovery: what a hub started on a data folder takes back from the state database
//! ([`crate::state`]) before it accepts any call.
//!
//! - **Stored lighting solutions** whose blob is still in the store serve later jobs again.
//! - **Running jobs** are planned again from their recorded scene and assets (species with a
//!   stored solution need no solve), keep their job number, and reopen their scratch frame: every
//!   recorded tile whose bytes still match its checksum is marked done in the scheduler, the rest
//!   are rendered again. Tasks that were leased when the last coordinator died simply are not
//!   done: their leases died with it. Transient failures recorded against a tile still count
//!   toward its limit. A job whose every tile is back is encoded at once. A job that cannot be
//!   resumed (its blobs are gone) ends as failed, saying why.
//! - **Ended jobs** keep their state, their times and, for succeeded ones whose files are still
//!   there, their outputs, until the retention limits forget them.
//!
//! - **Worker histories**: what each worker key did (tiles, failures, and the transient failures
//!   per running job that make blocklists) is rebuilt from the tile and failure rows, so a worker
//!   blocklisted for a job stays so when it reconnects.
//!
//! Workers hold no state the coordinator needs: they reconnect by themselves and get the
//! remaining tasks.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::domain::{FrameFiles, JobState, OutputFile, Outputs};
use crate::error::CoordinatorError;
use crate::frame_store::{output_paths, FrameTarget, Placement};
use crate::hub::{Hub, Ledger};
use crate::jobs::{JobStorage, ValidJob};
use crate::scheduler::JobPhase;
use crate::state::{unix_ms_now, Recovered, StoredJob, StoredState};

/// The job folders under `frames/` that recovered jobs still use: running jobs' scratch frames
/// and succeeded jobs' outputs.
pub(crate) fn folders_to_keep(recovered: &Recovered) -> HashSet<String> {
    recovered
        .jobs
        .iter()
        .filter(|j| {
            matches!(
                j.state,
                StoredState::Running | StoredState::Succeeded { .. }
            )
        })
        .map(|j| j.folder.clone())
        .collect()
}

/// What one recovery took back, for the log line at start.
#[derive(Debug, Default)]
struct Summary {
    resumed: usize,
    ended: usize,
    failed_to_resume: usize,
    tiles_recovered: usize,
    tiles_again: usize,
    solutions: usize,
}

/// The `Instant` of a wall-clock time `unix_ms`, given that `now` is `now_unix_ms`; `now` when it
/// lies before what an `Instant` can express.
fn instant_of(unix_ms: i64, now: Instant, now_unix_ms: i64) -> Instant {
    let ago = Duration::from_millis(u64::try_from(now_unix_ms - unix_ms).unwrap_or(0));
    now.checked_sub(ago).unwrap_or(now)
}

/// Gives the worker registry what the recorded jobs say of each worker key: tasks done (tile
/// rows), attempts failed, and the transient failures per running job that make blocklists.
fn restore_worker_histories(ledger: &mut Ledger, jobs: &[StoredJob]) {
    #[derive(Default)]
    struct Counts {
        done: u64,
        failed: u64,
        job_failures: HashMap<crate::domain::JobId, u32>,
    }
    let mut by_key: HashMap<&str, Counts> = HashMap::new();
    for job in jobs {
        for key in job.tiles.iter().filter_map(|t| t.worker_key.as_deref()) {
            by_key.entry(key).or_default().done += 1;
        }
        for f in &job.failures {
            let Some(key) = f.worker_key.as_deref() else {
                continue;
            };
            let counts = by_key.entry(key).or_default();
            counts.failed += 1;
            if f.transient && job.state == StoredState::Running {
                *counts.job_failures.entry(job.id).or_insert(0) += 1;
            }
        }
    }
    for (key, c) in by_key {
        let failures: Vec<_> = c.job_failures.into_iter().collect();
        ledger
            .workers
            .restore_history(key, c.done, c.failed, &failures);
    }
}

impl Hub {
    /// Takes back everything `recovered` holds (see the module docs); logs what it took.
    pub(crate) fn recover(self: &Arc<Self>, recovered: Recovered) {
        let (now, now_ms) = (Instant::now(), unix_ms_now());
        let mut summary = Summary::default();
        let mut to_finalize = Vec::new();
        let mut ledger = self.lock();
        for (key, digest) in recovered.solutions {
            if self.blobs().contains(&digest) {
                ledger.jobs.restore_solution(key, digest);
                summary.solutions += 1;
            } else if let Err(e) = ledger.store.delete_solution(&key, &digest) {
                tracing::error!("{e}");
            }
        }
        restore_worker_histories(&mut ledger, &recovered.jobs);
        for job in recovered.jobs {
            let submitted_at = instant_of(job.submitted_unix_ms, now, now_ms);
            if job.state != StoredState::Running {
                summary.ended += usize::from(self.restore_ended(&mut ledger, job, submitted_at));
                continue;
            }
            let id = job.id;
            match self.resume(&mut ledger, &job, submitted_at) {
                Ok((recovered_tiles, again)) => {
                    summary.resumed += 1;
                    summary.tiles_recovered += recovered_tiles;
                    summary.tiles_again += again;
                    if ledger.sched.job_phase(id) == Some(&JobPhase::AllTasksDone) {
                        let record = ledger.jobs.get_mut(id).expect("just resumed");
                        if let Some(frame) = record.start_finalizing(now) {
                            to_finalize.push((id, frame));
                        }
                    }
                }
                Err(e) => {
                    tracing::warn!(job = id, "job cannot be resumed: {e}");
                    summary.failed_to_resume += 1;
                    let mut failed = job;
                    failed.state = StoredState::Failed(format!(
                        "the coordinator restarted and could not resume the job: {e}"
                    ));
                    if self.restore_ended(&mut ledger, failed, submitted_at) {
                        ledger.record_end(id);
                    }
                }
            }
        }
        drop(ledger);
        for (id, frame) in to_finalize {
            let hub = Arc::clone(self);
            std::thread::spawn(move || {
                tracing::info_span!("job", job = id).in_scope(|| hub.finalize(id, frame));
            });
        }
        if summary.resumed + summary.ended + summary.failed_to_resume + summary.solutions > 0 {
            tracing::info!(
                jobs_resumed = summary.resumed,
                tiles_recovered = summary.tiles_recovered,
                tiles_to_render_again = summary.tiles_again,
                jobs_ended = summary.ended,
                jobs_not_resumable = summary.failed_to_resume,
                lighting_solutions = summary.solutions,
                "recovered the previous coordinator's state"
            );
        }
    }

    /// Plans running job `job` again under its number and takes back its recorded tiles from
    /// its scratch frame. Returns the tiles taken back and those to render again.
    fn resume(
        &self,
        ledger: &mut Ledger,
        job: &StoredJob,
        submitted_at: Instant,
    ) -> Result<(usize, usize), CoordinatorError> {
        let mut wanted = vec![("scene".to_string(), job.scene)];
        wanted.extend(
            job.assets
                .iter()
                .map(|a| (format!("asset {:?}", a.path), a.digest)),
        );
        let pins = self.blobs().pin(&wanted)?;
        let valid = ValidJob::restored(
            job.name.clone(),
            job.owner.clone(),
            job.scene_toml.clone(),
            job.scene,
            job.assets.clone(),
            job.progressive,
            Some(self.blobs()),
        )?;
        let files = self.frames().existing_job(&job.folder);
        let (width, height) = valid.frame_size();
        let frame = match files.reopen_frame(width, height) {
            Some(fb) => FrameTarget::Disk(fb),
            None => files.frame(Placement::Disk, width, height)?,
        };
        let storage = JobStorage {
            pins,
            files,
            frame: Some(frame),
            disk_bytes: valid.disk_bytes(Placement::Disk),
        };
        let mut record = ledger.jobs.new_record(valid, storage);
        ledger
            .sched
            .restore_job(job.id, record.task_dependencies(), record.task_costs());
        // The last row of a tile is what its bytes in the frame are.
        let latest: HashMap<u32, &crate::state::StoredTile> =
            job.tiles.iter().map(|t| (t.tile, t)).collect();
        let mut done = Vec::new();
        for (&tile, row) in &latest {
            let back = row
                .checksum
                .is_some_and(|sum| record.restore_tile(tile, row.rays, &sum));
            if back {
                // Every pass of a finished tile; a progressive tile whose passes were only
                // partly folded was in memory only and is rendered again from its first pass.
                done.extend(record.tile_tasks_of(tile));
            }
        }
        ledger.sched.restore_done(job.id, &done);
        let mut transient: HashMap<u32, u32> = HashMap::new();
        for f in &job.failures {
            if let (Some(tile), true) = (f.tile, f.transient) {
                *transient.entry(tile).or_insert(0) += 1;
            }
        }
        for (tile, n) in transient {
            // Counted against the tile's first pass (a failure row names its tile only).
            if let Some(&task) = record.tile_tasks_of(tile).first() {
                ledger.sched.restore_failures(job.id, task, n);
            }
        }
        let failed_attempts = u32::try_from(job.failures.len()).unwrap_or(u32::MAX);
        record.restore_history(submitted_at, failed_attempts);
        let again = latest.len() - done.len();
        ledger.jobs.insert(job.id, record);
        Ok((done.len(), again))
    }

    /// Takes back ended job `job` as it ended (a succeeded one only while both its output files
    /// are there); returns false when it is forgotten instead.
    fn restore_ended(&self, ledger: &mut Ledger, job: StoredJob, submitted_at: Instant) -> bool {
        let id = job.id;
        let files = self.frames().existing_job(&job.folder);
        let (state, outputs) = match job.state {
            StoredState::Succeeded {
                outputs: (exr, png),
                later_frames,
            } => {
                let frames = u32::try_from(1 + later_frames.len()).unwrap_or(u32::MAX);
                let intact = |path: &std::path::Path, size: u64| {
                    std::fs::metadata(path).is_ok_and(|m| m.len() == size)
                };
                let mut files_of_frames = Vec::new();
                for (f, (exr, png)) in std::iter::once((exr, png)).chain(later_frames).enumerate() {
                    let (exr_path, png_path) =
                        output_paths(files.dir(), u32::try_from(f).unwrap_or(u32::MAX), frames);
                    if !intact(&exr_path, exr.size_bytes) || !intact(&png_path, png.size_bytes) {
                        tracing::warn!(job = id, "a finished job's outputs are gone; forgotten");
                        ledger.forget(&[id]);
                        return false;
                    }
                    files_of_frames.push(FrameFiles {
                        exr: OutputFile {
                            path: exr_path,
                            digest: exr,
                        },
                        png: OutputFile {
                            path: png_path,
                            digest: png,
                        },
                    });
                }
                let mut frames_iter = files_of_frames.into_iter();
                let Some(first) = frames_iter.next() else {
                    return false;
                };
                let outputs = Outputs {
                    exr: first.exr,
                    png: first.png,
                    later_frames: frames_iter.collect(),
                };
                (JobState::Succeeded, Some(outputs))
            }
            StoredState::Failed(e) => (JobState::Failed(e), None),
            StoredState::Cancelled | StoredState::Running => (JobState::Cancelled, None),
        };
        if outputs.is_none() {
            files.remove();
        }
        let restored = ValidJob::restored(
            job.name,
            job.owner,
            job.scene_toml,
            job.scene,
            job.assets,
            job.progressive,
            None,
        )
        .and_then(|valid| {
            let pins = self.blobs().pin(&[])?;
            Ok(ledger.jobs.new_record(
                valid,
                JobStorage {
                    pins,
                    files,
                    frame: None,
                    disk_bytes: 0,
                },
            ))
        });
        let mut record = match restored {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!(
                    job = id,
                    "a recorded job cannot be read back ({e}); forgotten"
                );
                ledger.forget(&[id]);
                return false;
            }
        };
        let failed_attempts = u32::try_from(job.failures.len()).unwrap_or(u32::MAX);
        let elapsed = Duration::from_secs_f64(job.elapsed_s.unwrap_or(0.0).clamp(0.0, 1e9));
        let ended_at = job.ended_unix_ms.map_or(submitted_at + elapsed, |ms| {
            instant_of(ms, Instant::now(), unix_ms_now())
        });
        // Its elapsed time stays what it was, whatever the clocks did.
        record.restore_history(
            ended_at.checked_sub(elapsed).unwrap_or(submitted_at),
            failed_attempts,
        );
        record.restore_end(state, outputs, ended_at);
        ledger.jobs.insert(id, record);
        true
    }
}
