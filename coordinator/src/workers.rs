//! The worker registry: every connected worker's hello, counters and downlink, and the history
//! of every worker loop that gave a key (`Hello.worker_key`).
//!
//! **Histories.** A worker loop draws its key once and sends it on every connection, so what the
//! coordinator counts against it outlives its connection: the tasks it did and failed, and per
//! running job its transient failures (which make blocklists, see [`crate::scheduler`]). The
//! state database records the key of each tile and failure row, and recovery rebuilds the
//! histories from them, so neither a reconnect nor a coordinator restart wipes a blocklist. At
//! most [`MAX_HISTORIES`] keys are kept; beyond that the history of a disconnected key makes room.
//!
//! A downlink is the unbounded channel whose receiving end the worker service turns into the
//! worker's stream (unbounded, but bounded in practice by the worker's credits). Closing it, or
//! sending [`WorkerCommand::Close`], ends that stream. Tests attach a plain channel instead.

use std::collections::{BTreeMap, HashMap};

use tokio::sync::mpsc;

use crate::domain::{
    Assignment, AttemptId, CurrentTask, JobId, WorkerCommand, WorkerHello, WorkerId, WorkerStatus,
};
use crate::error::CoordinatorError;
use crate::scheduler::Scheduler;

/// The sending end of a worker's downlink.
pub type Downlink = mpsc::UnboundedSender<WorkerCommand>;

/// One connected worker.
struct ConnectedWorker {
    /// Who it said it is.
    hello: WorkerHello,
    /// Where its commands go.
    downlink: Downlink,
    /// Tasks it completed.
    tasks_done: u64,
    /// Attempts it failed.
    tasks_failed: u64,
    /// True after its drain message.
    draining: bool,
}

/// The most worker keys whose history is kept.
pub(crate) const MAX_HISTORIES: usize = 4096;

/// What a worker loop (one key) did, over all its connections.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub(crate) struct WorkerHistory {
    /// Tasks it completed.
    pub(crate) tasks_done: u64,
    /// Attempts it failed.
    pub(crate) tasks_failed: u64,
    /// Its transient failures per running job (what blocklists count).
    pub(crate) job_failures: HashMap<JobId, u32>,
}

/// Every connected worker by id, and the histories by worker key.
#[derive(Default)]
pub(crate) struct WorkerRegistry {
    workers: BTreeMap<WorkerId, ConnectedWorker>,
    histories: HashMap<String, WorkerHistory>,
}

impl WorkerRegistry {
    /// Registers worker `id` with its hello and downlink; its counters start from its key's
    /// history. Returns that history's transient failures per job, for the scheduler.
    pub(crate) fn insert(
        &mut self,
        id: WorkerId,
        hello: WorkerHello,
        downlink: Downlink,
    ) -> Vec<(JobId, u32)> {
        let history = self.histories.get(&hello.key).cloned().unwrap_or_default();
        self.workers.insert(
            id,
            ConnectedWorker {
                hello,
                downlink,
                tasks_done: history.tasks_done,
                tasks_failed: history.tasks_failed,
                draining: false,
            },
        );
        history.job_failures.into_iter().collect()
    }

    /// The key worker `id` gave, if it gave one.
    pub(crate) fn key(&self, id: WorkerId) -> Option<&str> {
        self.workers
            .get(&id)
            .map(|w| w.hello.key.as_str())
            .filter(|k| !k.is_empty())
    }

    /// The history of `key` in `histories`, made if it is new and there is room (see the module
    /// docs; `workers` says which keys are connected). A kept key costs one lookup, no copy of
    /// the key: this runs for every finished tile.
    fn history_in<'h>(
        histories: &'h mut HashMap<String, WorkerHistory>,
        workers: &BTreeMap<WorkerId, ConnectedWorker>,
        key: &str,
    ) -> Option<&'h mut WorkerHistory> {
        if key.is_empty() {
            return None;
        }
        if !histories.contains_key(key) {
            if histories.len() >= MAX_HISTORIES {
                let connected: std::collections::HashSet<&str> =
                    workers.values().map(|w| w.hello.key.as_str()).collect();
                let idle = histories
                    .keys()
                    .find(|k| !connected.contains(k.as_str()))
                    .cloned();
                histories.remove(&idle?);
            }
            histories.insert(key.to_string(), WorkerHistory::default());
        }
        histories.get_mut(key)
    }

    /// The history of `key`, as [`Self::history_in`].
    fn history_mut(&mut self, key: &str) -> Option<&mut WorkerHistory> {
        Self::history_in(&mut self.histories, &self.workers, key)
    }

    /// Counts one more task done, or failed, by connected worker `id`, and returns its key's
    /// history (if it gave a key and there is room).
    fn count(&mut self, id: WorkerId, failed: bool) -> Option<&mut WorkerHistory> {
        let w = self.workers.get_mut(&id)?;
        if failed {
            w.tasks_failed += 1;
        } else {
            w.tasks_done += 1;
        }
        let key = self.workers.get(&id)?.hello.key.as_str();
        Self::history_in(&mut self.histories, &self.workers, key)
    }

    /// Takes back what the state database recorded of `key`: `done` tasks, `failed` attempts,
    /// and transient failures of running jobs.
    pub(crate) fn restore_history(
        &mut self,
        key: &str,
        done: u64,
        failed: u64,
        job_failures: &[(JobId, u32)],
    ) {
        if let Some(h) = self.history_mut(key) {
            h.tasks_done += done;
            h.tasks_failed += failed;
            for &(job, n) in job_failures {
                *h.job_failures.entry(job).or_insert(0) += n;
            }
        }
    }

    /// Forgets job `job` in every history (it ended: its blocklist is moot).
    pub(crate) fn forget_job(&mut self, job: JobId) {
        for h in self.histories.values_mut() {
            h.job_failures.remove(&job);
        }
    }

    /// How the state database names worker `id`: its id and the name it gave, `worker-3 (gpu-a)`.
    pub(crate) fn name(&self, id: WorkerId) -> String {
        let w = crate::domain::worker_id_string(id);
        match self.workers.get(&id) {
            Some(c) => format!("{w} ({})", c.hello.name),
            None => w,
        }
    }

    /// Whether worker `id` is still registered.
    pub(crate) fn contains(&self, id: WorkerId) -> bool {
        self.workers.contains_key(&id)
    }

    /// Forgets worker `id` (its stream has ended); its downlink closes with it.
    pub(crate) fn remove(&mut self, id: WorkerId) -> bool {
        self.workers.remove(&id).is_some()
    }

    /// Forgets worker `id` and ends its stream with `error`.
    pub(crate) fn close(&mut self, id: WorkerId, error: CoordinatorError) {
        if let Some(w) = self.workers.remove(&id) {
            let _ = w.downlink.send(WorkerCommand::Close(error));
        }
    }

    /// Ends every worker's stream with an error made by `error`.
    pub(crate) fn close_all(&mut self, error: impl Fn() -> CoordinatorError) {
        for (_, w) in std::mem::take(&mut self.workers) {
            let _ = w.downlink.send(WorkerCommand::Close(error()));
        }
    }

    /// Sends `assignment` to worker `id`.
    pub(crate) fn assign(&self, id: WorkerId, assignment: Assignment) {
        if let Some(w) = self.workers.get(&id) {
            // A closed downlink means the stream is ending; its uplink removes the worker, and
            // the scheduler requeues this lease.
            let _ = w.downlink.send(WorkerCommand::Assign(assignment));
        }
    }

    /// Tells each worker to drop its attempts among `revoked`.
    pub(crate) fn cancel(&self, revoked: &[(WorkerId, AttemptId)]) {
        self.send_per_worker(revoked, WorkerCommand::Cancel);
    }

    /// Sends each worker among `pairs` one command made by `command` from its attempts there.
    fn send_per_worker(
        &self,
        pairs: &[(WorkerId, AttemptId)],
        command: impl Fn(Vec<AttemptId>) -> WorkerCommand,
    ) {
        let mut by_worker: BTreeMap<WorkerId, Vec<AttemptId>> = BTreeMap::new();
        for &(w, a) in pairs {
            by_worker.entry(w).or_default().push(a);
        }
        for (w, attempts) in by_worker {
            if let Some(conn) = self.workers.get(&w) {
                let _ = conn.downlink.send(command(attempts));
            }
        }
    }

    /// Acknowledges the results of `acks`, `(worker, attempt)` pairs, to their workers.
    pub(crate) fn acknowledge(&self, acks: &[(WorkerId, AttemptId)]) {
        self.send_per_worker(acks, WorkerCommand::Ack);
    }

    /// Counts a task completed by worker `id`, in its key's history too.
    pub(crate) fn count_done(&mut self, id: WorkerId) {
        if let Some(h) = self.count(id, false) {
            h.tasks_done += 1;
        }
    }

    /// Counts an attempt of job `job` failed by worker `id`, in its key's history too;
    /// `transient` failures also count toward the worker's blocklist for the job.
    pub(crate) fn count_failed(&mut self, id: WorkerId, job: JobId, transient: bool) {
        if let Some(h) = self.count(id, true) {
            h.tasks_failed += 1;
            if transient {
                *h.job_failures.entry(job).or_insert(0) += 1;
            }
        }
    }

    /// Marks worker `id` draining.
    pub(crate) fn set_draining(&mut self, id: WorkerId) {
        if let Some(w) = self.workers.get_mut(&id) {
            w.draining = true;
        }
    }

    /// Every connected worker, with its leases as `sched` counts them; `task` describes a leased
    /// (job, task) for [`WorkerStatus::current_tasks`] (`None`: left out).
    pub(crate) fn statuses(
        &self,
        sched: &Scheduler,
        task: impl Fn(JobId, usize) -> Option<CurrentTask>,
    ) -> Vec<WorkerStatus> {
        let now = std::time::Instant::now();
        self.workers
            .iter()
            .map(|(&id, w)| {
                let (last_seen, leases) = sched.worker_activity(id).unwrap_or((now, Vec::new()));
                WorkerStatus {
                    worker: id,
                    name: w.hello.name.clone(),
                    capabilities: w.hello.capabilities.clone(),
                    tasks_in_flight: u32::try_from(leases.len()).unwrap_or(u32::MAX),
                    tasks_done: w.tasks_done,
                    tasks_failed: w.tasks_failed,
                    draining: w.draining,
                    current_tasks: leases.into_iter().filter_map(|(j, t)| task(j, t)).collect(),
                    last_seen_ms: u64::try_from(
                        now.saturating_duration_since(last_seen).as_millis(),
                    )
                    .unwrap_or(u64::MAX),
                }
            })
            .collect()
    }
}
