//! The scheduler: a pure state machine over jobs, their tasks and the connected workers.
//!
//! It owns task states (waiting on dependencies, ready, leased, done), worker credits and leases,
//! retry counting, per-job blocklists and lease expiry. It does no I/O and reads no clock: every
//! call that depends on time takes `now`, so the unit tests below drive it with a fake clock and no
//! sockets. It knows tasks only by `(JobId, task index)`; what a task *is* (a tile, its scene) lives
//! in the job store.
//!
//! Rules (docs/architecture.md, decision 2):
//! - a worker receives at most as many assignments as it granted credits (pull scheduling);
//! - every assignment is a fresh [`AttemptId`] leased to one worker; a result for an attempt that is
//!   no longer leased (cancelled, expired, already done) is ignored, so nothing is counted twice;
//! - a worker silent for longer than the lease timeout is lost, and its leased tasks go back to the
//!   front of their job's queue without counting as failures;
//! - a task that fails on [`SchedulerConfig::max_task_failures`] distinct workers fails its job;
//! - a worker that fails [`SchedulerConfig::blocklist_after_failures`] tasks of a job is
//!   blocklisted for that job, and a task is never retried on a worker it already failed on.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

/// A job's scheduler-wide id.
pub type JobId = u64;
/// A connected worker stream's id.
pub type WorkerId = u64;
/// One assignment of one task to one worker; a retry is a new attempt.
pub type AttemptId = u64;

/// The scheduler's rules.
#[derive(Clone, Debug)]
pub struct SchedulerConfig {
    /// A worker silent for longer than this is lost. Default 10 s.
    pub lease_timeout: Duration,
    /// A task failing on this many distinct workers fails its job. Default 3.
    pub max_task_failures: usize,
    /// A worker failing this many tasks of one job is blocklisted for that job. Default 3.
    pub blocklist_after_failures: u32,
    /// The most credits a worker may hold at once; larger grants are clamped. Default 64.
    pub max_credits: u32,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            lease_timeout: Duration::from_secs(10),
            max_task_failures: 3,
            blocklist_after_failures: 3,
            max_credits: 64,
        }
    }
}

/// Where a job is, as far as scheduling goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum JobPhase {
    /// Tasks remain.
    Running,
    /// Every task is done.
    AllTasksDone,
    /// A task failed on too many workers; the error is that task's last error.
    Failed(String),
    /// Cancelled by a client.
    Cancelled,
}

/// A task handed to a worker by [`Scheduler::dispatch`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dispatch {
    /// Who runs it.
    pub worker: WorkerId,
    /// The lease, echoed back by the worker.
    pub attempt: AttemptId,
    /// The task's job.
    pub job: JobId,
    /// The task's index in its job.
    pub task: usize,
}

/// What a result or failure referred to, when it was accepted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttemptRef {
    /// The task's job.
    pub job: JobId,
    /// The task's index in its job.
    pub task: usize,
}

/// Why the scheduler did not accept a report about an attempt.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum AttemptError {
    /// The attempt was leased once but is no longer (cancelled, expired, or its job ended): the
    /// report is stale and must be dropped quietly.
    #[error("attempt {0} is no longer leased")]
    Stale(AttemptId),
    /// The attempt was never issued, or is leased to another worker: the worker is misbehaving.
    #[error("attempt {attempt} was never leased to worker {worker}")]
    NotLeasedToWorker {
        /// The attempt named.
        attempt: AttemptId,
        /// The worker that named it.
        worker: WorkerId,
    },
}

/// What an accepted failure report led to.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FailureOutcome {
    /// The task that failed.
    pub attempt: AttemptRef,
    /// The worker is now blocklisted for the job.
    pub worker_blocklisted: bool,
    /// The job failed; these leases of it were revoked and should be cancelled on their workers.
    pub job_failed: Option<Vec<(WorkerId, AttemptId)>>,
    /// The job failed because no connected worker may retry the task (all failed it, are
    /// blocklisted or are draining), before `max_task_failures` was reached.
    pub no_eligible_worker: bool,
}

/// Something that needs a downstream message after lease expiry.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LostWorker {
    /// The worker declared lost.
    pub worker: WorkerId,
    /// Tasks that went back to their queues.
    pub requeued: Vec<AttemptRef>,
}

#[derive(Clone, Debug, PartialEq, Eq)]
enum TaskState {
    /// Waiting for this many dependencies to finish.
    Waiting(usize),
    Ready,
    Leased(AttemptId),
    Done,
}

#[derive(Debug)]
struct TaskSched {
    state: TaskState,
    /// Workers this task failed on; it is never retried on them.
    failed_on: BTreeSet<WorkerId>,
    /// Tasks of the same job that wait for this one.
    dependents: Vec<usize>,
}

#[derive(Debug)]
struct JobSched {
    phase: JobPhase,
    tasks: Vec<TaskSched>,
    /// Ready task indices, in the order they should go out.
    ready: VecDeque<usize>,
    done: usize,
    failures_by_worker: HashMap<WorkerId, u32>,
    blocklist: HashSet<WorkerId>,
}

#[derive(Debug)]
struct WorkerSched {
    credits: u32,
    leases: BTreeSet<AttemptId>,
    last_seen: Instant,
    draining: bool,
}

#[derive(Clone, Copy, Debug)]
struct Lease {
    worker: WorkerId,
    job: JobId,
    task: usize,
}

/// The scheduler state machine; see the module docs for its rules.
#[derive(Debug)]
pub struct Scheduler {
    config: SchedulerConfig,
    jobs: BTreeMap<JobId, JobSched>,
    workers: BTreeMap<WorkerId, WorkerSched>,
    leases: HashMap<AttemptId, Lease>,
    next_job: JobId,
    next_worker: WorkerId,
    next_attempt: AttemptId,
}

impl Scheduler {
    /// An empty scheduler.
    pub fn new(config: SchedulerConfig) -> Self {
        Self {
            config,
            jobs: BTreeMap::new(),
            workers: BTreeMap::new(),
            leases: HashMap::new(),
            next_job: 1,
            next_worker: 1,
            next_attempt: 1,
        }
    }

    /// The rules in force.
    pub fn config(&self) -> &SchedulerConfig {
        &self.config
    }

    /// Adds a job whose task `i` depends on the tasks listed in `deps[i]` (indices into the same
    /// list, in any order, forming no cycle). Tasks with no
    /// dependencies are ready at once. A job with no tasks is done immediately.
    pub fn add_job(&mut self, deps: Vec<Vec<usize>>) -> JobId {
        let id = self.next_job;
        self.next_job += 1;
        let n = deps.len();
        let mut tasks: Vec<TaskSched> = deps
            .iter()
            .map(|d| TaskSched {
                state: TaskState::Waiting(d.len()),
                failed_on: BTreeSet::new(),
                dependents: Vec::new(),
            })
            .collect();
        for (i, d) in deps.iter().enumerate() {
            for &dep in d {
                debug_assert!(
                    dep < n && dep != i,
                    "dependency {dep} of task {i} is out of range"
                );
                tasks[dep].dependents.push(i);
            }
        }
        let mut ready = VecDeque::new();
        for (i, t) in tasks.iter_mut().enumerate() {
            if t.state == TaskState::Waiting(0) {
                t.state = TaskState::Ready;
                ready.push_back(i);
            }
        }
        let phase = if n == 0 {
            JobPhase::AllTasksDone
        } else {
            JobPhase::Running
        };
        self.jobs.insert(
            id,
            JobSched {
                phase,
                tasks,
                ready,
                done: 0,
                failures_by_worker: HashMap::new(),
                blocklist: HashSet::new(),
            },
        );
        id
    }

    /// Forgets a job that has ended (its outputs were written); returns false if it was unknown or
    /// still running.
    pub fn remove_job(&mut self, job: JobId) -> bool {
        match self.jobs.get(&job) {
            Some(j) if j.phase != JobPhase::Running => {
                self.jobs.remove(&job);
                true
            }
            _ => false,
        }
    }

    /// The job's phase, if known.
    pub fn job_phase(&self, job: JobId) -> Option<&JobPhase> {
        self.jobs.get(&job).map(|j| &j.phase)
    }

    /// Tasks done and total for a job.
    pub fn job_counts(&self, job: JobId) -> Option<(usize, usize)> {
        self.jobs.get(&job).map(|j| (j.done, j.tasks.len()))
    }

    /// Whether `worker` is blocklisted for `job`.
    pub fn is_blocklisted(&self, job: JobId, worker: WorkerId) -> bool {
        self.jobs
            .get(&job)
            .is_some_and(|j| j.blocklist.contains(&worker))
    }

    /// Registers a new worker stream with no credits.
    pub fn add_worker(&mut self, now: Instant) -> WorkerId {
        let id = self.next_worker;
        self.next_worker += 1;
        self.workers.insert(
            id,
            WorkerSched {
                credits: 0,
                leases: BTreeSet::new(),
                last_seen: now,
                draining: false,
            },
        );
        id
    }

    /// Number of tasks leased to `worker`.
    pub fn in_flight(&self, worker: WorkerId) -> usize {
        self.workers.get(&worker).map_or(0, |w| w.leases.len())
    }

    /// Credits `worker` holds.
    pub fn credits(&self, worker: WorkerId) -> u32 {
        self.workers.get(&worker).map_or(0, |w| w.credits)
    }

    /// Records that `worker` is alive.
    pub fn heartbeat(&mut self, worker: WorkerId, now: Instant) {
        if let Some(w) = self.workers.get_mut(&worker) {
            w.last_seen = now;
        }
    }

    /// Adds `tasks` credits to `worker` (clamped to `max_credits` held). Also counts as a heartbeat.
    pub fn grant_credits(&mut self, worker: WorkerId, tasks: u32, now: Instant) {
        let max = self.config.max_credits;
        if let Some(w) = self.workers.get_mut(&worker) {
            w.credits = w.credits.saturating_add(tasks).min(max);
            w.last_seen = now;
        }
    }

    /// Marks `worker` as draining: it keeps its leases but receives nothing new.
    pub fn set_draining(&mut self, worker: WorkerId) {
        if let Some(w) = self.workers.get_mut(&worker) {
            w.draining = true;
        }
    }

    /// Removes a worker whose stream ended; its leased tasks go back to the front of their queues.
    pub fn remove_worker(&mut self, worker: WorkerId) -> Vec<AttemptRef> {
        let Some(w) = self.workers.remove(&worker) else {
            return Vec::new();
        };
        let mut requeued = Vec::new();
        // Newest lease first, so that after `push_front` the oldest is first in line again.
        for attempt in w.leases.into_iter().rev() {
            if let Some(lease) = self.leases.remove(&attempt) {
                if let Some(job) = self.jobs.get_mut(&lease.job) {
                    let t = &mut job.tasks[lease.task];
                    if t.state == TaskState::Leased(attempt) {
                        t.state = TaskState::Ready;
                        job.ready.push_front(lease.task);
                        requeued.push(AttemptRef {
                            job: lease.job,
                            task: lease.task,
                        });
                    }
                }
            }
        }
        requeued
    }

    /// Declares every worker silent for longer than the lease timeout lost, removing it as
    /// [`Scheduler::remove_worker`] does.
    pub fn expire(&mut self, now: Instant) -> Vec<LostWorker> {
        let timeout = self.config.lease_timeout;
        let lost: Vec<WorkerId> = self
            .workers
            .iter()
            .filter(|(_, w)| now.saturating_duration_since(w.last_seen) > timeout)
            .map(|(&id, _)| id)
            .collect();
        lost.into_iter()
            .map(|worker| LostWorker {
                worker,
                requeued: self.remove_worker(worker),
            })
            .collect()
    }

    /// Hands ready tasks to workers with credits, oldest job first, spreading them over workers in
    /// turn. Each dispatch consumes one credit and creates a lease.
    pub fn dispatch(&mut self, _now: Instant) -> Vec<Dispatch> {
        let mut out = Vec::new();
        if !self
            .jobs
            .values()
            .any(|j| j.phase == JobPhase::Running && !j.ready.is_empty())
        {
            return out;
        }
        loop {
            let mut progressed = false;
            let hungry: Vec<WorkerId> = self
                .workers
                .iter()
                .filter(|(_, w)| w.credits > 0 && !w.draining)
                .map(|(&id, _)| id)
                .collect();
            if hungry.is_empty() {
                break;
            }
            for worker in hungry {
                let Some((job_id, task)) = self.take_ready_for(worker) else {
                    continue;
                };
                let attempt = self.next_attempt;
                self.next_attempt += 1;
                let job = self
                    .jobs
                    .get_mut(&job_id)
                    .expect("take_ready_for returned a known job");
                job.tasks[task].state = TaskState::Leased(attempt);
                let w = self
                    .workers
                    .get_mut(&worker)
                    .expect("hungry workers are registered");
                w.credits -= 1;
                w.leases.insert(attempt);
                self.leases.insert(
                    attempt,
                    Lease {
                        worker,
                        job: job_id,
                        task,
                    },
                );
                out.push(Dispatch {
                    worker,
                    attempt,
                    job: job_id,
                    task,
                });
                progressed = true;
            }
            if !progressed {
                break;
            }
        }
        out
    }

    /// Pops the first ready task (oldest job first) that `worker` may run.
    fn take_ready_for(&mut self, worker: WorkerId) -> Option<(JobId, usize)> {
        for (&job_id, job) in self.jobs.iter_mut() {
            if job.phase != JobPhase::Running || job.blocklist.contains(&worker) {
                continue;
            }
            let pos = job
                .ready
                .iter()
                .position(|&t| !job.tasks[t].failed_on.contains(&worker));
            if let Some(pos) = pos {
                let task = job.ready.remove(pos).expect("position is in range");
                return Some((job_id, task));
            }
        }
        None
    }

    /// Validates that `attempt` is leased to `worker` and removes the lease.
    fn take_lease(&mut self, worker: WorkerId, attempt: AttemptId) -> Result<Lease, AttemptError> {
        match self.leases.get(&attempt) {
            Some(lease) if lease.worker == worker => {
                let lease = *lease;
                self.leases.remove(&attempt);
                if let Some(w) = self.workers.get_mut(&worker) {
                    w.leases.remove(&attempt);
                }
                Ok(lease)
            }
            Some(_) => Err(AttemptError::NotLeasedToWorker { attempt, worker }),
            None if attempt > 0 && attempt < self.next_attempt => Err(AttemptError::Stale(attempt)),
            None => Err(AttemptError::NotLeasedToWorker { attempt, worker }),
        }
    }

    /// Whether `attempt` is leased to `worker` right now (checked before accepting result bytes).
    pub fn check_lease(
        &self,
        worker: WorkerId,
        attempt: AttemptId,
    ) -> Result<AttemptRef, AttemptError> {
        match self.leases.get(&attempt) {
            Some(lease) if lease.worker == worker => Ok(AttemptRef {
                job: lease.job,
                task: lease.task,
            }),
            Some(_) => Err(AttemptError::NotLeasedToWorker { attempt, worker }),
            None if attempt > 0 && attempt < self.next_attempt => Err(AttemptError::Stale(attempt)),
            None => Err(AttemptError::NotLeasedToWorker { attempt, worker }),
        }
    }

    /// Records a finished attempt. Dependents whose last dependency this was become ready, and the
    /// job becomes [`JobPhase::AllTasksDone`] with its last task.
    pub fn complete(
        &mut self,
        worker: WorkerId,
        attempt: AttemptId,
        now: Instant,
    ) -> Result<AttemptRef, AttemptError> {
        let lease = self.take_lease(worker, attempt)?;
        self.heartbeat(worker, now);
        let job = self
            .jobs
            .get_mut(&lease.job)
            .expect("a lease's job exists while the lease does");
        job.tasks[lease.task].state = TaskState::Done;
        job.done += 1;
        let dependents = std::mem::take(&mut job.tasks[lease.task].dependents);
        for d in dependents {
            if let TaskState::Waiting(n) = &mut job.tasks[d].state {
                *n -= 1;
                if *n == 0 {
                    job.tasks[d].state = TaskState::Ready;
                    job.ready.push_back(d);
                }
            }
        }
        if job.done == job.tasks.len() {
            job.phase = JobPhase::AllTasksDone;
        }
        Ok(AttemptRef {
            job: lease.job,
            task: lease.task,
        })
    }

    /// Records a failed attempt: the task goes back to the queue (never again to this worker), or
    /// fails its job once it has failed on `max_task_failures` distinct workers.
    pub fn fail(
        &mut self,
        worker: WorkerId,
        attempt: AttemptId,
        error: &str,
        now: Instant,
    ) -> Result<FailureOutcome, AttemptError> {
        let lease = self.take_lease(worker, attempt)?;
        self.heartbeat(worker, now);
        let job = self
            .jobs
            .get_mut(&lease.job)
            .expect("a lease's job exists while the lease does");
        let task = &mut job.tasks[lease.task];
        task.failed_on.insert(worker);
        let failures = job.failures_by_worker.entry(worker).or_insert(0);
        *failures += 1;
        let worker_blocklisted =
            *failures >= self.config.blocklist_after_failures && job.blocklist.insert(worker);
        let attempt_ref = AttemptRef {
            job: lease.job,
            task: lease.task,
        };
        if task.failed_on.len() >= self.config.max_task_failures {
            task.state = TaskState::Ready;
            let revoked = self.end_job(lease.job, JobPhase::Failed(error.to_string()));
            return Ok(FailureOutcome {
                attempt: attempt_ref,
                worker_blocklisted,
                job_failed: Some(revoked),
                no_eligible_worker: false,
            });
        }
        task.state = TaskState::Ready;
        job.ready.push_front(lease.task);
        // With fewer workers than `max_task_failures`, a task that failed on every one of them
        // would wait forever: fail the job now instead.
        let (failed_on, blocklist) = (&job.tasks[lease.task].failed_on, &job.blocklist);
        let eligible = self
            .workers
            .iter()
            .any(|(id, w)| !w.draining && !blocklist.contains(id) && !failed_on.contains(id));
        if !eligible {
            let revoked = self.end_job(lease.job, JobPhase::Failed(error.to_string()));
            return Ok(FailureOutcome {
                attempt: attempt_ref,
                worker_blocklisted,
                job_failed: Some(revoked),
                no_eligible_worker: true,
            });
        }
        Ok(FailureOutcome {
            attempt: attempt_ref,
            worker_blocklisted,
            job_failed: None,
            no_eligible_worker: false,
        })
    }

    /// Cancels a running job; returns the leases revoked, to be cancelled on their workers. A job
    /// that already ended keeps its phase and nothing is revoked.
    pub fn cancel_job(&mut self, job: JobId) -> Vec<(WorkerId, AttemptId)> {
        match self.jobs.get(&job) {
            Some(j) if j.phase == JobPhase::Running => self.end_job(job, JobPhase::Cancelled),
            _ => Vec::new(),
        }
    }

    /// Ends a job with `phase`, dropping its queue and revoking its leases.
    fn end_job(&mut self, job_id: JobId, phase: JobPhase) -> Vec<(WorkerId, AttemptId)> {
        let Some(job) = self.jobs.get_mut(&job_id) else {
            return Vec::new();
        };
        job.phase = phase;
        job.ready.clear();
        let revoked: Vec<(WorkerId, AttemptId)> = job
            .tasks
            .iter()
            .filter_map(|t| match t.state {
                TaskState::Leased(a) => self.leases.get(&a).map(|l| (l.worker, a)),
                _ => None,
            })
            .collect();
        for &(worker, attempt) in &revoked {
            self.leases.remove(&attempt);
            if let Some(w) = self.workers.get_mut(&worker) {
                w.leases.remove(&attempt);
            }
        }
        revoked
    }
}

#[cfg(any(test, feature = "fuzzing"))]
#[path = "scheduler_invariants.rs"]
mod invariants;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn sched() -> (Scheduler, Instant) {
        (Scheduler::new(SchedulerConfig::default()), Instant::now())
    }

    fn independent(n: usize) -> Vec<Vec<usize>> {
        vec![Vec::new(); n]
    }

    #[test]
    fn worker_gets_no_more_tasks_than_its_credits() {
        let (mut s, t0) = sched();
        s.add_job(independent(10));
        let w = s.add_worker(t0);
        assert!(s.dispatch(t0).is_empty(), "no credits, no tasks");
        s.grant_credits(w, 2, t0);
        let d = s.dispatch(t0);
        assert_eq!(d.len(), 2);
        assert_eq!(s.in_flight(w), 2);
        assert!(s.dispatch(t0).is_empty());
        s.complete(w, d[0].attempt, t0).unwrap();
        assert!(
            s.dispatch(t0).is_empty(),
            "completing does not grant credit by itself"
        );
        s.grant_credits(w, 1, t0);
        assert_eq!(s.dispatch(t0).len(), 1);
    }

    #[test]
    fn tasks_are_spread_over_workers_in_turn() {
        let (mut s, t0) = sched();
        s.add_job(independent(4));
        let a = s.add_worker(t0);
        let b = s.add_worker(t0);
        s.grant_credits(a, 2, t0);
        s.grant_credits(b, 2, t0);
        let d = s.dispatch(t0);
        let workers: Vec<_> = d.iter().map(|d| d.worker).collect();
        assert_eq!(workers, vec![a, b, a, b]);
        let tasks: Vec<_> = d.iter().map(|d| d.task).collect();
        assert_eq!(tasks, vec![0, 1, 2, 3]);
    }

    #[test]
    fn credits_are_clamped_to_the_maximum() {
        let (mut s, t0) = sched();
        let w = s.add_worker(t0);
        s.grant_credits(w, u32::MAX, t0);
        assert_eq!(s.credits(w), 64);
    }

    #[test]
    fn job_completes_when_every_task_is_done_exactly_once() {
        let (mut s, t0) = sched();
        let job = s.add_job(independent(3));
        let w = s.add_worker(t0);
        s.grant_credits(w, 3, t0);
        let d = s.dispatch(t0);
        for x in &d {
            assert_eq!(s.job_phase(job), Some(&JobPhase::Running));
            s.complete(w, x.attempt, t0).unwrap();
        }
        assert_eq!(s.job_phase(job), Some(&JobPhase::AllTasksDone));
        assert_eq!(s.job_counts(job), Some((3, 3)));
        assert_eq!(
            s.complete(w, d[0].attempt, t0),
            Err(AttemptError::Stale(d[0].attempt)),
            "no double count"
        );
        assert_eq!(s.job_counts(job), Some((3, 3)));
    }

    #[test]
    fn empty_job_is_done_at_once() {
        let (mut s, _) = sched();
        let job = s.add_job(Vec::new());
        assert_eq!(s.job_phase(job), Some(&JobPhase::AllTasksDone));
    }

    #[test]
    fn dependent_tasks_become_ready_only_after_their_dependencies() {
        let (mut s, t0) = sched();
        // Task 0 is a prerequisite (an LB solve, say) of tasks 1 and 2.
        s.add_job(vec![vec![], vec![0], vec![0]]);
        let w = s.add_worker(t0);
        s.grant_credits(w, 3, t0);
        let d = s.dispatch(t0);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].task, 0);
        s.complete(w, d[0].attempt, t0).unwrap();
        let d: Vec<_> = s.dispatch(t0).iter().map(|d| d.task).collect();
        assert_eq!(d, vec![1, 2]);
    }

    #[test]
    fn worker_lost_mid_tile_requeues_its_tasks() {
        let (mut s, t0) = sched();
        let job = s.add_job(independent(3));
        let a = s.add_worker(t0);
        s.grant_credits(a, 2, t0);
        let d = s.dispatch(t0);
        assert_eq!(d.len(), 2);
        let requeued = s.remove_worker(a);
        assert_eq!(requeued.len(), 2);
        let b = s.add_worker(t0);
        s.grant_credits(b, 3, t0);
        let d2 = s.dispatch(t0);
        let tasks: Vec<_> = d2.iter().map(|d| d.task).collect();
        assert_eq!(
            tasks,
            vec![0, 1, 2],
            "requeued tasks go first, in their original order"
        );
        // The lost worker's late result is stale and changes nothing.
        assert!(matches!(
            s.complete(a, d[0].attempt, t0),
            Err(AttemptError::Stale(_))
        ));
        for x in d2 {
            s.complete(b, x.attempt, t0).unwrap();
        }
        assert_eq!(s.job_phase(job), Some(&JobPhase::AllTasksDone));
    }

    #[test]
    fn silent_worker_is_expired_after_the_lease_timeout_and_its_tasks_requeued() {
        let (mut s, t0) = sched();
        s.add_job(independent(2));
        let quiet = s.add_worker(t0);
        let chatty = s.add_worker(t0);
        s.grant_credits(quiet, 1, t0);
        assert_eq!(s.dispatch(t0).len(), 1);
        let t1 = t0 + Duration::from_secs(9);
        s.heartbeat(chatty, t1);
        assert!(s.expire(t1).is_empty(), "within the timeout nobody is lost");
        let t2 = t0 + Duration::from_secs(11);
        let lost = s.expire(t2);
        assert_eq!(
            lost,
            vec![LostWorker {
                worker: quiet,
                requeued: vec![AttemptRef { job: 1, task: 0 }]
            }]
        );
        s.grant_credits(chatty, 2, t2);
        assert_eq!(s.dispatch(t2).len(), 2);
    }

    #[test]
    fn failed_task_is_retried_on_another_worker_never_the_same() {
        let (mut s, t0) = sched();
        s.add_job(independent(1));
        let a = s.add_worker(t0);
        let b = s.add_worker(t0);
        s.grant_credits(a, 1, t0);
        let d = s.dispatch(t0);
        let out = s.fail(a, d[0].attempt, "boom", t0).unwrap();
        assert_eq!(out.job_failed, None);
        s.grant_credits(a, 1, t0);
        assert!(
            s.dispatch(t0).is_empty(),
            "a does not get the task it failed"
        );
        s.grant_credits(b, 1, t0);
        let d = s.dispatch(t0);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].worker, b);
    }

    #[test]
    fn task_that_failed_on_every_connected_worker_fails_the_job_at_once() {
        let (mut s, t0) = sched();
        let job = s.add_job(independent(2));
        let only = s.add_worker(t0);
        s.grant_credits(only, 1, t0);
        let d = s.dispatch(t0);
        let out = s.fail(only, d[0].attempt, "cannot load mesh", t0).unwrap();
        assert!(out.no_eligible_worker);
        assert_eq!(out.job_failed, Some(vec![]));
        assert_eq!(
            s.job_phase(job),
            Some(&JobPhase::Failed("cannot load mesh".into()))
        );
    }

    #[test]
    fn task_failing_on_three_workers_fails_the_job_and_revokes_its_leases() {
        let (mut s, t0) = sched();
        let job = s.add_job(independent(2));
        let ws: Vec<_> = (0..4).map(|_| s.add_worker(t0)).collect();
        // The last worker holds task 0 throughout; task 1 fails on the three others.
        s.grant_credits(ws[3], 1, t0);
        let held = s.dispatch(t0);
        assert_eq!(held[0].task, 0);
        for (i, &w) in ws[..3].iter().enumerate() {
            s.grant_credits(w, 1, t0);
            let d = s.dispatch(t0);
            assert_eq!(d.len(), 1);
            assert_eq!(d[0].task, 1);
            let out = s.fail(w, d[0].attempt, &format!("error {i}"), t0).unwrap();
            if i < 2 {
                assert_eq!(out.job_failed, None);
            } else {
                assert_eq!(out.job_failed, Some(vec![(ws[3], held[0].attempt)]));
            }
        }
        assert_eq!(s.job_phase(job), Some(&JobPhase::Failed("error 2".into())));
        assert!(matches!(
            s.complete(ws[3], held[0].attempt, t0),
            Err(AttemptError::Stale(_))
        ));
        s.grant_credits(ws[3], 4, t0);
        assert!(s.dispatch(t0).is_empty(), "a failed job dispatches nothing");
    }

    #[test]
    fn worker_failing_three_tasks_of_a_job_is_blocklisted_for_that_job_only() {
        let (mut s, t0) = sched();
        let job1 = s.add_job(independent(5));
        let bad = s.add_worker(t0);
        // Connected but without credits: keeps the failed tasks eligible for a retry.
        let _spare = s.add_worker(t0);
        for _ in 0..3 {
            s.grant_credits(bad, 1, t0);
            let d = s.dispatch(t0);
            let out = s.fail(bad, d[0].attempt, "bad", t0).unwrap();
            assert_eq!(out.job_failed, None, "one worker alone never fails the job");
        }
        assert!(s.is_blocklisted(job1, bad));
        s.grant_credits(bad, 1, t0);
        assert!(
            s.dispatch(t0).is_empty(),
            "blocklisted: job 1 has tasks but bad gets none"
        );
        let job2 = s.add_job(independent(1));
        let d = s.dispatch(t0);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].job, job2);
        let good = s.add_worker(t0);
        s.grant_credits(good, 8, t0);
        let d = s.dispatch(t0);
        assert_eq!(d.len(), 5);
        for x in d {
            s.complete(good, x.attempt, t0).unwrap();
        }
        assert_eq!(s.job_phase(job1), Some(&JobPhase::AllTasksDone));
    }

    #[test]
    fn cancel_revokes_leases_and_drops_the_queue() {
        let (mut s, t0) = sched();
        let job = s.add_job(independent(10));
        let w = s.add_worker(t0);
        s.grant_credits(w, 2, t0);
        let d = s.dispatch(t0);
        let revoked = s.cancel_job(job);
        assert_eq!(revoked.len(), 2);
        assert_eq!(s.in_flight(w), 0);
        assert_eq!(s.job_phase(job), Some(&JobPhase::Cancelled));
        assert!(matches!(
            s.complete(w, d[0].attempt, t0),
            Err(AttemptError::Stale(_))
        ));
        s.grant_credits(w, 2, t0);
        assert!(s.dispatch(t0).is_empty());
        assert!(s.cancel_job(job).is_empty(), "cancelling twice is a no-op");
        assert!(s.remove_job(job));
    }

    #[test]
    fn reports_for_attempts_never_leased_to_the_worker_are_rejected() {
        let (mut s, t0) = sched();
        s.add_job(independent(1));
        let a = s.add_worker(t0);
        let b = s.add_worker(t0);
        s.grant_credits(a, 1, t0);
        let d = s.dispatch(t0);
        assert_eq!(
            s.complete(b, d[0].attempt, t0),
            Err(AttemptError::NotLeasedToWorker {
                attempt: d[0].attempt,
                worker: b
            })
        );
        assert_eq!(
            s.complete(a, 999, t0),
            Err(AttemptError::NotLeasedToWorker {
                attempt: 999,
                worker: a
            })
        );
        assert!(
            s.complete(a, d[0].attempt, t0).is_ok(),
            "the rightful holder is unaffected"
        );
    }

    #[test]
    fn draining_worker_keeps_its_leases_but_gets_nothing_new() {
        let (mut s, t0) = sched();
        s.add_job(independent(4));
        let w = s.add_worker(t0);
        s.grant_credits(w, 1, t0);
        let d = s.dispatch(t0);
        s.set_draining(w);
        s.grant_credits(w, 3, t0);
        assert!(s.dispatch(t0).is_empty());
        assert!(s.complete(w, d[0].attempt, t0).is_ok());
    }
}
