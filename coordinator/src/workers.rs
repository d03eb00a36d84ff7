//! The worker registry: every connected worker's hello, counters and downlink.
//!
//! A downlink is the unbounded channel whose receiving end the worker service turns into the
//! worker's stream (unbounded, but bounded in practice by the worker's credits). Closing it, or
//! sending [`WorkerCommand::Close`], ends that stream. Tests attach a plain channel instead.

use std::collections::BTreeMap;

use tokio::sync::mpsc;

use crate::domain::{Assignment, AttemptId, WorkerCommand, WorkerHello, WorkerId, WorkerStatus};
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

/// Every connected worker by id.
#[derive(Default)]
pub(crate) struct WorkerRegistry {
    workers: BTreeMap<WorkerId, ConnectedWorker>,
}

impl WorkerRegistry {
    /// Registers worker `id` with its hello and downlink.
    pub(crate) fn insert(&mut self, id: WorkerId, hello: WorkerHello, downlink: Downlink) {
        self.workers.insert(
            id,
            ConnectedWorker {
                hello,
                downlink,
                tasks_done: 0,
                tasks_failed: 0,
                draining: false,
            },
        );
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
        let mut by_worker: BTreeMap<WorkerId, Vec<AttemptId>> = BTreeMap::new();
        for &(w, a) in revoked {
            by_worker.entry(w).or_default().push(a);
        }
        for (w, attempts) in by_worker {
            if let Some(conn) = self.workers.get(&w) {
                let _ = conn.downlink.send(WorkerCommand::Cancel(attempts));
            }
        }
    }

    /// Counts a task completed by worker `id`.
    pub(crate) fn count_done(&mut self, id: WorkerId) {
        if let Some(w) = self.workers.get_mut(&id) {
            w.tasks_done += 1;
        }
    }

    /// Counts an attempt failed by worker `id`.
    pub(crate) fn count_failed(&mut self, id: WorkerId) {
        if let Some(w) = self.workers.get_mut(&id) {
            w.tasks_failed += 1;
        }
    }

    /// Marks worker `id` draining.
    pub(crate) fn set_draining(&mut self, id: WorkerId) {
        if let Some(w) = self.workers.get_mut(&id) {
            w.draining = true;
        }
    }

    /// Every connected worker, with its leases as `sched` counts them.
    pub(crate) fn statuses(&self, sched: &Scheduler) -> Vec<WorkerStatus> {
        self.workers
            .iter()
            .map(|(&id, w)| WorkerStatus {
                worker: id,
                name: w.hello.name.clone(),
                capabilities: w.hello.capabilities.clone(),
                tasks_in_flight: u32::try_from(sched.in_flight(id)).unwrap_or(u32::MAX),
                tasks_done: w.tasks_done,
                tasks_failed: w.tasks_failed,
                draining: w.draining,
            })
            .collect()
    }
}
