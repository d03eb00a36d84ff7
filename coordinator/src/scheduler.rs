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
//! - every lease has a deadline derived from its task's estimated cost ([`TaskCost`]): at first
//!   [`SchedulerConfig::task_deadline_first`], then [`SchedulerConfig::task_deadline_factor`]
//!   times what the slowest finished task of the same class in the job took per unit of cost, at
//!   least [`SchedulerConfig::task_deadline_min`]; an attempt past its deadline is abandoned
//!   ([`Scheduler::overdue`]) and counts as a transient failure;
//! - a failure has a kind ([`Failure`]): a *fatal* one fails the job at once; an *unsupported*
//!   one never returns the task to that worker and counts against nobody; a *transient* one is
//!   retried on another worker, or, when no other may run it, on the same worker after a backoff
//!   that doubles from [`SchedulerConfig::retry_backoff`] up to
//!   [`SchedulerConfig::retry_backoff_max`];
//! - a task that failed transiently [`SchedulerConfig::max_task_failures`] times fails its job, and
//!   so does a task that no connected worker may run any more;
//! - a worker that fails [`SchedulerConfig::blocklist_after_failures`] tasks of a job is
//!   blocklisted for that job;
//! - with scene affinity ([`SchedulerConfig::scene_affinity`], on by default) a worker keeps to
//!   the job it last worked on while that job has queued tasks, and otherwise joins the job
//!   with the most queued tasks per worker already on it (the oldest of equals), so that the
//!   frames of a sequence are spread over the workers instead of every worker preparing every
//!   frame;
//! - a running job can gain a prerequisite ([`Scheduler::add_prerequisite`]: a lighting solve
//!   redone because its first result could not be used), which the tasks not yet done then wait
//!   for.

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
    /// A task failing transiently this many times (on any workers) fails its job. Default 3.
    pub max_task_failures: usize,
    /// A worker failing this many tasks of one job is blocklisted for that job. Default 3.
    pub blocklist_after_failures: u32,
    /// The most credits a worker may hold at once; larger grants are clamped. Default 64.
    pub max_credits: u32,
    /// The wait before a task that failed transiently is retried on a worker it failed on (only
    /// when no other worker may run it); doubles with each failure of the task. Default 1 s.
    pub retry_backoff: Duration,
    /// The longest such wait. Default 30 s.
    pub retry_backoff_max: Duration,
    /// The deadline of a task before any task of its class (tiles, lighting solves) in its job
    /// has finished, so nothing is known of its cost. Default 30 min.
    pub task_deadline_first: Duration,
    /// The shortest deadline once the cost is known. Default 60 s.
    pub task_deadline_min: Duration,
    /// A task's deadline, once the cost of its class is known, is this many times its estimated
    /// duration (its cost units times the slowest rate seen in the job). Default 10.
    pub task_deadline_factor: f64,
    /// Scene affinity: a worker keeps getting tasks of the job it last worked on (whose scene it
    /// holds prepared) while that job has any queued; otherwise it joins the job with the most
    /// queued tasks per worker already on it, the oldest of equals. Off: every worker takes the
    /// oldest job's tasks first. Default on.
    pub scene_affinity: bool,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            lease_timeout: Duration::from_secs(10),
            max_task_failures: 3,
            blocklist_after_failures: 3,
            max_credits: 64,
            retry_backoff: Duration::from_secs(1),
            retry_backoff_max: Duration::from_secs(30),
            task_deadline_first: Duration::from_secs(30 * 60),
            task_deadline_min: Duration::from_secs(60),
            task_deadline_factor: 10.0,
            scene_affinity: true,
        }
    }
}

/// Which tasks share a learned rate of seconds per cost unit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CostClass {
    /// Tile renders; units are pixel samples.
    Tile,
    /// Species lighting solves; units are lattice site-steps times solves.
    Lighting,
}

impl CostClass {
    /// Both classes, in [`TaskCounts::by_class`] order.
    pub const ALL: [CostClass; 2] = [CostClass::Tile, CostClass::Lighting];

    /// Its name in metrics: `tile` or `lighting`.
    pub fn as_str(self) -> &'static str {
        match self {
            CostClass::Tile => "tile",
            CostClass::Lighting => "lighting",
        }
    }

    fn index(self) -> usize {
        match self {
            CostClass::Tile => 0,
            CostClass::Lighting => 1,
        }
    }
}

/// How many tasks of one class are in each unfinished state, over every job.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ClassCounts {
    /// Waiting for prerequisites (tiles waiting for their species' lighting).
    pub waiting: usize,
    /// Queued: ready to go to the next worker with a credit.
    pub ready: usize,
    /// Leased to a worker now.
    pub leased: usize,
}

impl ClassCounts {
    /// Every task of the class not yet done.
    pub fn outstanding(&self) -> usize {
        self.waiting + self.ready + self.leased
    }

    /// The count of tasks in `state` (`None` for done ones, which are not counted).
    fn slot(&mut self, state: &TaskState) -> Option<&mut usize> {
        match state {
            TaskState::Waiting(_) => Some(&mut self.waiting),
            TaskState::Ready => Some(&mut self.ready),
            TaskState::Leased(_) => Some(&mut self.leased),
            TaskState::Done => None,
        }
    }
}

impl TaskCounts {
    /// Counts a task of `class` moving from state `from` (`None`: a new task) to `to`.
    fn moved(&mut self, class: CostClass, from: Option<&TaskState>, to: &TaskState) {
        let c = &mut self.by_class[class.index()];
        if let Some(n) = from.and_then(|f| c.slot(f)) {
            *n -= 1;
        }
        if let Some(n) = c.slot(to) {
            *n += 1;
        }
    }

    /// Adds `other`'s counts to these.
    fn add(&mut self, other: &TaskCounts) {
        for (c, o) in self.by_class.iter_mut().zip(&other.by_class) {
            c.waiting += o.waiting;
            c.ready += o.ready;
            c.leased += o.leased;
        }
    }
}

/// Unfinished tasks by class and state ([`Scheduler::task_counts`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TaskCounts {
    /// Indexed as [`CostClass::ALL`].
    pub by_class: [ClassCounts; 2],
}

impl TaskCounts {
    /// The counts of one class.
    pub fn class(&self, class: CostClass) -> ClassCounts {
        self.by_class[class.index()]
    }

    /// Every task not yet done, of either class.
    pub fn outstanding(&self) -> usize {
        self.by_class.iter().map(ClassCounts::outstanding).sum()
    }
}

/// A task's estimated cost, from which its deadline follows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskCost {
    /// The class whose rate applies.
    pub class: CostClass,
    /// Units of work (> 0).
    pub units: f64,
}

/// What kind of failure an attempt met (see the module docs for what each does).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Failure {
    /// Might work on another try.
    Transient,
    /// The worker's backend cannot run the task.
    Unsupported,
    /// No worker can run it: the job fails.
    Fatal,
}

impl Failure {
    /// Its name in logs, the state database and metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            Failure::Transient => "transient",
            Failure::Unsupported => "unsupported",
            Failure::Fatal => "fatal",
        }
    }
}

/// Why a failure ended its job.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JobFailure {
    /// The task failed transiently `max_task_failures` times, on this many distinct workers.
    TooManyFailures {
        /// Distinct workers it failed on.
        workers: usize,
    },
    /// No connected worker may run the task any more (all are blocklisted, draining, or cannot run
    /// it).
    NoEligibleWorker,
    /// The failure was fatal.
    Fatal,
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
    /// How long the lease lasts before the attempt is abandoned.
    pub deadline: Duration,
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
    /// The job failed, and why; these leases of it were revoked and should be cancelled on their
    /// workers.
    pub job_failed: Option<(JobFailure, Vec<(WorkerId, AttemptId)>)>,
    /// The wait before the task may go back to a worker it failed on.
    pub retry_after: Option<Duration>,
}

/// An attempt past its deadline, found by [`Scheduler::overdue`]; the caller fails it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Overdue {
    /// Who holds it.
    pub worker: WorkerId,
    /// The attempt.
    pub attempt: AttemptId,
    /// The deadline it was given.
    pub deadline: Duration,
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
    /// Workers this task failed on transiently; it goes back to them only when no other worker
    /// may run it, and not before `retry_at`.
    failed_on: BTreeSet<WorkerId>,
    /// Workers whose backend cannot run it; it never goes back to them.
    unsupported_on: BTreeSet<WorkerId>,
    /// Transient failures so far.
    failures: u32,
    /// When the task may go back to a worker in `failed_on`.
    retry_at: Option<Instant>,
    /// Prerequisites added while the task was leased: if that attempt does not finish, the task
    /// waits for them instead of becoming ready.
    pending_prerequisites: usize,
    /// Tasks of the same job that wait for this one.
    dependents: Vec<usize>,
    /// What it costs, for its deadline.
    cost: TaskCost,
}

impl TaskSched {
    fn new(waiting_for: usize, cost: TaskCost) -> Self {
        TaskSched {
            state: TaskState::Waiting(waiting_for),
            failed_on: BTreeSet::new(),
            unsupported_on: BTreeSet::new(),
            failures: 0,
            retry_at: None,
            pending_prerequisites: 0,
            dependents: Vec::new(),
            cost,
        }
    }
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
    /// Per [`CostClass`], the most seconds per cost unit a finished task of the class took.
    seconds_per_unit: [Option<f64>; 2],
    /// Workers whose last task was one of this job's (so they hold its scene prepared).
    affine_workers: usize,
    /// Its tasks by class and state, kept with every change of a task's state
    /// ([`JobSched::set_state`]), so that counting the farm's queue does not walk every task.
    counts: TaskCounts,
}

impl JobSched {
    /// Sets task `task`'s state, keeping [`JobSched::counts`]. Every change of a task's state
    /// between waiting, ready, leased and done goes through here (a waiting task's count of
    /// prerequisites may change in place).
    fn set_state(&mut self, task: usize, to: TaskState) {
        let t = &mut self.tasks[task];
        self.counts.moved(t.cost.class, Some(&t.state), &to);
        t.state = to;
    }

    /// Adds task `t` (in its state) to the job, counted.
    fn push_task(&mut self, t: TaskSched) {
        self.counts.moved(t.cost.class, None, &t.state);
        self.tasks.push(t);
    }

    /// Puts task `task`, whose attempt ended without a result, back in line: at the front of the
    /// queue, or waiting for the prerequisites added while it was leased.
    fn release(&mut self, task: usize) {
        let pending = std::mem::take(&mut self.tasks[task].pending_prerequisites);
        if pending > 0 {
            self.set_state(task, TaskState::Waiting(pending));
        } else {
            self.set_state(task, TaskState::Ready);
            self.ready.push_front(task);
        }
    }
}

#[derive(Debug)]
struct WorkerSched {
    credits: u32,
    leases: BTreeSet<AttemptId>,
    last_seen: Instant,
    draining: bool,
    /// The job of the last task it was given: the scene it holds prepared.
    last_job: Option<JobId>,
}

#[derive(Clone, Copy, Debug)]
struct Lease {
    worker: WorkerId,
    job: JobId,
    task: usize,
    /// When it was handed out.
    started: Instant,
    /// How long it lasts.
    deadline: Duration,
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

    /// Adds a job whose task `i` costs `costs[i]` and depends on the tasks listed in `deps[i]`
    /// (indices into the same list, in any order, forming no cycle). Tasks with no dependencies
    /// are ready at once. A job with no tasks is done immediately.
    pub fn add_job(&mut self, deps: Vec<Vec<usize>>, costs: Vec<TaskCost>) -> JobId {
        let id = self.next_job;
        self.restore_job(id, deps, costs);
        id
    }

    /// Job numbers from `next` on are handed out by [`Self::add_job`] (a coordinator that
    /// recovered its jobs continues after the last number it ever handed out).
    pub fn set_next_job_id(&mut self, next: JobId) {
        self.next_job = self.next_job.max(next);
    }

    /// [`Self::add_job`] under a given id: a job recovered after a restart keeps its number (and
    /// later ones come after it). Tasks done before the restart are then marked with
    /// [`Self::restore_done`].
    pub fn restore_job(&mut self, id: JobId, deps: Vec<Vec<usize>>, costs: Vec<TaskCost>) {
        debug_assert_eq!(deps.len(), costs.len(), "one cost per task");
        debug_assert!(!self.jobs.contains_key(&id), "job {id} added twice");
        self.next_job = self.next_job.max(id + 1);
        let n = deps.len();
        let mut tasks: Vec<TaskSched> = deps
            .iter()
            .zip(costs)
            .map(|(d, cost)| TaskSched::new(d.len(), cost))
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
        let mut counts = TaskCounts::default();
        for (i, t) in tasks.iter_mut().enumerate() {
            if t.state == TaskState::Waiting(0) {
                t.state = TaskState::Ready;
                ready.push_back(i);
            }
            counts.moved(t.cost.class, None, &t.state);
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
                seconds_per_unit: [None; 2],
                affine_workers: 0,
                counts,
            },
        );
    }

    /// Marks tasks `tasks` of running job `job` done without an attempt: work finished before a
    /// restart (its results recovered). Their dependents may become ready; the job is
    /// [`JobPhase::AllTasksDone`] if nothing is left. Tasks already done, leased or out of range
    /// are skipped. Returns how many were marked.
    pub fn restore_done(&mut self, job: JobId, tasks: &[usize]) -> usize {
        let Some(j) = self.jobs.get_mut(&job) else {
            return 0;
        };
        let mut marked = HashSet::new();
        for &task in tasks {
            let Some(t) = j.tasks.get_mut(task) else {
                continue;
            };
            if !matches!(t.state, TaskState::Ready | TaskState::Waiting(_)) {
                continue;
            }
            let dependents = std::mem::take(&mut t.dependents);
            j.set_state(task, TaskState::Done);
            j.done += 1;
            marked.insert(task);
            for d in dependents {
                if let TaskState::Waiting(n) = &mut j.tasks[d].state {
                    *n -= 1;
                    if *n == 0 {
                        j.set_state(d, TaskState::Ready);
                        j.ready.push_back(d);
                    }
                }
            }
        }
        j.ready.retain(|t| !marked.contains(t));
        if j.done == j.tasks.len() {
            j.phase = JobPhase::AllTasksDone;
        }
        marked.len()
    }

    /// Sets how many transient failures task `task` of job `job` had before a restart (they
    /// count toward [`SchedulerConfig::max_task_failures`]).
    pub fn restore_failures(&mut self, job: JobId, task: usize, failures: u32) {
        if let Some(t) = self.jobs.get_mut(&job).and_then(|j| j.tasks.get_mut(task)) {
            t.failures = failures;
        }
    }

    /// Gives connected worker `worker` the `failures` transient failures of job `job` it had
    /// before (under its key, on an earlier connection or before a restart); it is blocklisted
    /// for the job when they reach [`SchedulerConfig::blocklist_after_failures`]. Returns whether
    /// it is blocklisted for the job now.
    pub fn restore_worker_failures(&mut self, job: JobId, worker: WorkerId, failures: u32) -> bool {
        let blocklist_after = self.config.blocklist_after_failures;
        let Some(j) = self.jobs.get_mut(&job) else {
            return false;
        };
        let count = j.failures_by_worker.entry(worker).or_insert(0);
        *count = (*count).max(failures);
        if *count >= blocklist_after {
            j.blocklist.insert(worker);
        }
        j.blocklist.contains(&worker)
    }

    /// Adds to running job `job` a new task costing `cost` that the tasks `dependents` (not done
    /// ones; done ones are skipped) must wait for, and returns its index (the job's task count
    /// before the call). A dependent that is leased keeps its lease: if that attempt finishes, the
    /// new task no longer holds it back; if not, it waits for it. `None` if the job is not running.
    pub fn add_prerequisite(
        &mut self,
        job: JobId,
        cost: TaskCost,
        dependents: &[usize],
    ) -> Option<usize> {
        let j = self.jobs.get_mut(&job)?;
        if j.phase != JobPhase::Running {
            return None;
        }
        let index = j.tasks.len();
        let mut waiting = Vec::new();
        let mut unready = HashSet::new();
        for &d in dependents {
            let Some(t) = j.tasks.get_mut(d) else {
                continue;
            };
            match &mut t.state {
                TaskState::Done => continue,
                TaskState::Waiting(n) => *n += 1,
                TaskState::Ready => {
                    j.set_state(d, TaskState::Waiting(1));
                    unready.insert(d);
                }
                TaskState::Leased(_) => t.pending_prerequisites += 1,
            }
            waiting.push(d);
        }
        j.ready.retain(|t| !unready.contains(t));
        let mut task = TaskSched::new(0, cost);
        task.state = TaskState::Ready;
        task.dependents = waiting;
        j.push_task(task);
        j.ready.push_front(index);
        Some(index)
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

    /// Unfinished tasks of jobs still running, by class and state: the sum of the counts each job
    /// keeps as its tasks change state, so one call costs a step per job, not per task.
    pub fn task_counts(&self) -> TaskCounts {
        let mut counts = TaskCounts::default();
        for job in self.jobs.values().filter(|j| j.phase == JobPhase::Running) {
            counts.add(&job.counts);
        }
        counts
    }

    /// The class of the task leased as `attempt` and how long ago it was handed out, while the
    /// lease lasts (for the dispatch-to-result latency).
    pub fn lease_age(&self, attempt: AttemptId, now: Instant) -> Option<(CostClass, Duration)> {
        let lease = self.leases.get(&attempt)?;
        let class = self.jobs.get(&lease.job)?.tasks[lease.task].cost.class;
        Some((class, now.saturating_duration_since(lease.started)))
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
                last_job: None,
            },
        );
        id
    }

    /// Number of tasks leased to `worker`.
    pub fn in_flight(&self, worker: WorkerId) -> usize {
        self.workers.get(&worker).map_or(0, |w| w.leases.len())
    }

    /// When `worker` was last heard from, and the (job, task) of each of its leases.
    pub fn worker_activity(&self, worker: WorkerId) -> Option<(Instant, Vec<(JobId, usize)>)> {
        let w = self.workers.get(&worker)?;
        let leases = w
            .leases
            .iter()
            .filter_map(|a| self.leases.get(a))
            .map(|l| (l.job, l.task))
            .collect();
        Some((w.last_seen, leases))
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
        if let Some(job) = w.last_job.and_then(|j| self.jobs.get_mut(&j)) {
            job.affine_workers = job.affine_workers.saturating_sub(1);
        }
        // Its failure counts and blocklists die with its id (a worker that comes back under its
        // key has them restored, see `restore_worker_failures`), so a worker that reconnects
        // again and again does not grow them.
        for job in self.jobs.values_mut() {
            job.failures_by_worker.remove(&worker);
            job.blocklist.remove(&worker);
        }
        let mut requeued = Vec::new();
        // Newest lease first, so that after `push_front` the oldest is first in line again.
        for attempt in w.leases.into_iter().rev() {
            if let Some(lease) = self.leases.remove(&attempt) {
                if let Some(job) = self.jobs.get_mut(&lease.job) {
                    if job.tasks[lease.task].state == TaskState::Leased(attempt) {
                        job.release(lease.task);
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

    /// Every attempt whose deadline has passed at `now`, oldest lease first. The leases stay in
    /// place: the caller reports each as a transient failure ([`Scheduler::fail`]) and cancels it
    /// on its worker.
    pub fn overdue(&self, now: Instant) -> Vec<Overdue> {
        let mut out: Vec<(Instant, Overdue)> = self
            .leases
            .iter()
            .filter(|(_, l)| now.saturating_duration_since(l.started) > l.deadline)
            .map(|(&attempt, l)| {
                (
                    l.started,
                    Overdue {
                        worker: l.worker,
                        attempt,
                        deadline: l.deadline,
                    },
                )
            })
            .collect();
        out.sort_by_key(|(started, o)| (*started, o.attempt));
        out.into_iter().map(|(_, o)| o).collect()
    }

    /// The deadline of a task of `job` costing `cost`.
    fn deadline_for(&self, job: &JobSched, cost: TaskCost) -> Duration {
        match job.seconds_per_unit[cost.class.index()] {
            None => self.config.task_deadline_first,
            Some(rate) => {
                let estimate_s = self.config.task_deadline_factor * rate * cost.units;
                let estimate = Duration::try_from_secs_f64(estimate_s)
                    .unwrap_or(self.config.task_deadline_first);
                estimate.max(self.config.task_deadline_min)
            }
        }
    }

    /// Hands ready tasks to workers with credits (by scene affinity, else oldest job first),
    /// spreading them over workers in turn. Each dispatch consumes one credit and creates a lease with a deadline.
    pub fn dispatch(&mut self, now: Instant) -> Vec<Dispatch> {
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
                let Some((job_id, task)) = self.take_ready_for(worker, now) else {
                    continue;
                };
                let attempt = self.next_attempt;
                self.next_attempt += 1;
                let job = self
                    .jobs
                    .get(&job_id)
                    .expect("take_ready_for returned a known job");
                let deadline = self.deadline_for(job, job.tasks[task].cost);
                let job = self
                    .jobs
                    .get_mut(&job_id)
                    .expect("take_ready_for returned a known job");
                job.set_state(task, TaskState::Leased(attempt));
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
                        started: now,
                        deadline,
                    },
                );
                out.push(Dispatch {
                    worker,
                    attempt,
                    job: job_id,
                    task,
                    deadline,
                });
                progressed = true;
            }
            if !progressed {
                break;
            }
        }
        out
    }

    /// Pops the first ready task that `worker` may run at `now`, of its job by scene affinity
    /// (or of the oldest job): one it never
    /// failed on, or, once its backoff has passed, one that no other connected worker may run.
    fn take_ready_for(&mut self, worker: WorkerId, now: Instant) -> Option<(JobId, usize)> {
        let workers = &self.workers;
        let last_job = workers.get(&worker).and_then(|w| w.last_job);
        // (job, position in its queue, score) of the best candidate so far.
        let mut best: Option<(JobId, usize, f64)> = None;
        for (&job_id, job) in self.jobs.iter() {
            if job.phase != JobPhase::Running || job.blocklist.contains(&worker) {
                continue;
            }
            let may_run = |t: &TaskSched| {
                if t.unsupported_on.contains(&worker) {
                    return false;
                }
                if !t.failed_on.contains(&worker) {
                    return true;
                }
                let backed_off = t.retry_at.is_none_or(|at| now >= at);
                let someone_else = workers.iter().any(|(id, w)| {
                    *id != worker
                        && !w.draining
                        && !job.blocklist.contains(id)
                        && !t.unsupported_on.contains(id)
                        && !t.failed_on.contains(id)
                });
                backed_off && !someone_else
            };
            let Some(pos) = job.ready.iter().position(|&t| may_run(&job.tasks[t])) else {
                continue;
            };
            if !self.config.scene_affinity {
                best = Some((job_id, pos, 0.0));
                break;
            }
            if last_job == Some(job_id) {
                // Its scene is prepared on this worker: stay.
                best = Some((job_id, pos, f64::INFINITY));
                break;
            }
            // Elsewhere, the job with the most queued tasks per worker already on it; the oldest
            // of equals (strictly greater replaces).
            let score = job.ready.len() as f64 / (1 + job.affine_workers) as f64;
            if best.is_none_or(|(_, _, b)| score > b) {
                best = Some((job_id, pos, score));
            }
        }
        let (job_id, pos, _) = best?;
        let task = self
            .jobs
            .get_mut(&job_id)
            .expect("a job just seen")
            .ready
            .remove(pos)
            .expect("position is in range");
        if last_job != Some(job_id) {
            if let Some(old) = last_job.and_then(|j| self.jobs.get_mut(&j)) {
                old.affine_workers = old.affine_workers.saturating_sub(1);
            }
            if let Some(job) = self.jobs.get_mut(&job_id) {
                job.affine_workers += 1;
            }
            if let Some(w) = self.workers.get_mut(&worker) {
                w.last_job = Some(job_id);
            }
        }
        Some((job_id, task))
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

    /// Ends `worker`'s lease `attempt` (a report about it arrived at `now`, which also counts as a
    /// heartbeat) and returns it with its job.
    fn end_lease(
        &mut self,
        worker: WorkerId,
        attempt: AttemptId,
        now: Instant,
    ) -> Result<(Lease, &mut JobSched), AttemptError> {
        let lease = self.take_lease(worker, attempt)?;
        self.heartbeat(worker, now);
        let job = self
            .jobs
            .get_mut(&lease.job)
            .expect("a lease's job exists while the lease does");
        Ok((lease, job))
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
        let (lease, job) = self.end_lease(worker, attempt, now)?;
        job.set_state(lease.task, TaskState::Done);
        let t = &mut job.tasks[lease.task];
        t.pending_prerequisites = 0;
        let cost = t.cost;
        if cost.units > 0.0 {
            let rate = now.saturating_duration_since(lease.started).as_secs_f64() / cost.units;
            let learned = &mut job.seconds_per_unit[cost.class.index()];
            *learned = Some(learned.map_or(rate, |r| r.max(rate)));
        }
        job.done += 1;
        let dependents = std::mem::take(&mut job.tasks[lease.task].dependents);
        for d in dependents {
            let t = &mut job.tasks[d];
            match &mut t.state {
                TaskState::Waiting(n) => {
                    *n -= 1;
                    if *n == 0 {
                        job.set_state(d, TaskState::Ready);
                        job.ready.push_back(d);
                    }
                }
                TaskState::Leased(_) if t.pending_prerequisites > 0 => {
                    t.pending_prerequisites -= 1;
                }
                _ => {}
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

    /// Records a failed attempt of kind `failure` (see the module docs): the task goes back to
    /// the queue, or the job fails.
    pub fn fail(
        &mut self,
        worker: WorkerId,
        attempt: AttemptId,
        failure: Failure,
        error: &str,
        now: Instant,
    ) -> Result<FailureOutcome, AttemptError> {
        let lease = self.take_lease(worker, attempt)?;
        self.heartbeat(worker, now);
        let attempt_ref = AttemptRef {
            job: lease.job,
            task: lease.task,
        };
        let mut outcome = FailureOutcome {
            attempt: attempt_ref,
            worker_blocklisted: false,
            job_failed: None,
            retry_after: None,
        };
        let (backoff, backoff_max, max_failures, blocklist_after) = (
            self.config.retry_backoff,
            self.config.retry_backoff_max,
            self.config.max_task_failures,
            self.config.blocklist_after_failures,
        );
        let job = self
            .jobs
            .get_mut(&lease.job)
            .expect("a lease's job exists while the lease does");
        let task = &mut job.tasks[lease.task];
        let reason = match failure {
            Failure::Fatal => Some(JobFailure::Fatal),
            Failure::Unsupported => {
                task.unsupported_on.insert(worker);
                None
            }
            Failure::Transient => {
                task.failed_on.insert(worker);
                task.failures += 1;
                let doublings = task.failures.saturating_sub(1).min(16);
                let wait = backoff.saturating_mul(1 << doublings).min(backoff_max);
                task.retry_at = Some(now + wait);
                outcome.retry_after = Some(wait);
                let failures = job.failures_by_worker.entry(worker).or_insert(0);
                *failures += 1;
                outcome.worker_blocklisted =
                    *failures >= blocklist_after && job.blocklist.insert(worker);
                let t = &job.tasks[lease.task];
                (t.failures as usize >= max_failures).then_some(JobFailure::TooManyFailures {
                    workers: t.failed_on.len(),
                })
            }
        };
        if let Some(reason) = reason {
            job.set_state(lease.task, TaskState::Ready);
            let revoked = self.end_job(lease.job, JobPhase::Failed(error.to_string()));
            outcome.job_failed = Some((reason, revoked));
            return Ok(outcome);
        }
        job.release(lease.task);
        // A task that no connected worker may run any more would wait forever: fail the job now.
        let (t, blocklist) = (&job.tasks[lease.task], &job.blocklist);
        let eligible = self.workers.iter().any(|(id, w)| {
            !w.draining && !blocklist.contains(id) && !t.unsupported_on.contains(id)
        });
        if !eligible {
            let revoked = self.end_job(lease.job, JobPhase::Failed(error.to_string()));
            outcome.job_failed = Some((JobFailure::NoEligibleWorker, revoked));
        }
        Ok(outcome)
    }

    /// Takes back `worker`'s attempt `attempt` without counting it against anyone (its task could
    /// not run for a reason outside the worker, such as a prerequisite's result that turned out
    /// unusable): the task goes back in line, or waits for the prerequisites added meanwhile.
    pub fn requeue(
        &mut self,
        worker: WorkerId,
        attempt: AttemptId,
        now: Instant,
    ) -> Result<AttemptRef, AttemptError> {
        let (lease, job) = self.end_lease(worker, attempt, now)?;
        job.release(lease.task);
        Ok(AttemptRef {
            job: lease.job,
            task: lease.task,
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

    const TILE: TaskCost = TaskCost {
        class: CostClass::Tile,
        units: 1.0,
    };

    /// Adds a job of tiles costing one unit each.
    fn add(s: &mut Scheduler, deps: Vec<Vec<usize>>) -> JobId {
        let n = deps.len();
        s.add_job(deps, vec![TILE; n])
    }

    #[test]
    fn kept_task_counts_match_the_tasks_through_restores_prerequisites_failures_and_lost_workers() {
        let (mut s, t0) = sched();
        let job = add(&mut s, vec![vec![], vec![0], vec![0], vec![]]);
        assert_eq!(s.restore_done(job, &[3]), 1);
        s.check_invariants().unwrap();
        let w = s.add_worker(t0);
        s.grant_credits(w, 4, t0);
        let first = s.dispatch(t0);
        assert_eq!(first.len(), 1, "only task 0 is ready");
        s.check_invariants().unwrap();
        // A prerequisite of the leased task and of the two waiting on it.
        let pre = s.add_prerequisite(job, TILE, &[0, 1, 2]).unwrap();
        s.check_invariants().unwrap();
        s.fail(w, first[0].attempt, Failure::Transient, "boom", t0)
            .unwrap();
        s.check_invariants().unwrap();
        let second = s.dispatch(t0);
        assert_eq!(second.iter().map(|d| d.task).collect::<Vec<_>>(), vec![pre]);
        assert_eq!(s.task_counts().class(CostClass::Tile).leased, 1);
        assert_eq!(s.remove_worker(w).len(), 1, "its lease goes back");
        s.check_invariants().unwrap();
        let w2 = s.add_worker(t0);
        s.grant_credits(w2, 8, t0);
        while s.task_counts().outstanding() > 0 {
            let out = s.dispatch(t0);
            assert!(!out.is_empty(), "tasks remain but none goes out");
            for d in out {
                s.complete(w2, d.attempt, t0).unwrap();
                s.check_invariants().unwrap();
            }
        }
        assert_eq!(s.job_phase(job), Some(&JobPhase::AllTasksDone));
    }

    #[test]
    fn worker_gets_no_more_tasks_than_its_credits() {
        let (mut s, t0) = sched();
        add(&mut s, independent(10));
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
    fn a_restored_job_keeps_its_number_and_hands_out_only_the_tasks_not_done_before() {
        let (mut s, t0) = sched();
        // Task 0 is a lighting solve the tiles 1..=3 wait for; tiles 1 and 3 were done before.
        let deps = vec![vec![], vec![0], vec![0], vec![0]];
        s.restore_job(7, deps, vec![TILE; 4]);
        assert_eq!(s.restore_done(7, &[1, 3, 3, 99]), 2, "once each, in range");
        assert_eq!(s.job_counts(7), Some((2, 4)));
        s.restore_failures(7, 2, 2);
        let w = s.add_worker(t0);
        s.grant_credits(w, 8, t0);
        let first = s.dispatch(t0);
        assert_eq!(first.iter().map(|d| d.task).collect::<Vec<_>>(), vec![0]);
        s.complete(w, first[0].attempt, t0).unwrap();
        let next = s.dispatch(t0);
        assert_eq!(next.iter().map(|d| d.task).collect::<Vec<_>>(), vec![2]);
        // Its restored failures count: one more failure ends the job (3 by default).
        let out = s
            .fail(w, next[0].attempt, Failure::Transient, "boom", t0)
            .unwrap();
        assert!(out.job_failed.is_some(), "{out:?}");
        assert_eq!(add(&mut s, independent(1)), 8, "later jobs come after it");
        s.set_next_job_id(20);
        assert_eq!(add(&mut s, independent(1)), 20);
        // A job whose every task was done before the restart is done at once.
        s.restore_job(30, independent(2), vec![TILE; 2]);
        s.restore_done(30, &[0, 1]);
        assert_eq!(s.job_phase(30), Some(&JobPhase::AllTasksDone));
    }

    #[test]
    fn task_counts_follow_tasks_from_waiting_to_done_by_class_and_the_lease_age_by_its_start() {
        let (mut s, t0) = sched();
        let lighting = TaskCost {
            class: CostClass::Lighting,
            units: 1.0,
        };
        // Task 0 is a lighting solve the three tiles wait for.
        let job = s.add_job(
            vec![vec![], vec![0], vec![0], vec![0]],
            vec![lighting, TILE, TILE, TILE],
        );
        let counts = s.task_counts();
        let class = |c: TaskCounts, k| c.class(k);
        assert_eq!(
            class(counts, CostClass::Lighting),
            ClassCounts {
                waiting: 0,
                ready: 1,
                leased: 0
            }
        );
        assert_eq!(
            class(counts, CostClass::Tile),
            ClassCounts {
                waiting: 3,
                ready: 0,
                leased: 0
            }
        );
        let w = s.add_worker(t0);
        s.grant_credits(w, 2, t0);
        let d = s.dispatch(t0);
        assert_eq!(s.task_counts().class(CostClass::Lighting).leased, 1);
        let later = t0 + Duration::from_millis(1500);
        assert_eq!(
            s.lease_age(d[0].attempt, later),
            Some((CostClass::Lighting, Duration::from_millis(1500)))
        );
        s.complete(w, d[0].attempt, later).unwrap();
        assert_eq!(s.lease_age(d[0].attempt, later), None, "the lease ended");
        let counts = s.task_counts();
        assert_eq!(counts.class(CostClass::Lighting).outstanding(), 0);
        assert_eq!(counts.class(CostClass::Tile).ready, 3);
        assert_eq!(counts.outstanding(), 3);
        let d = s.dispatch(later);
        assert_eq!(d.len(), 1, "one credit left");
        assert_eq!(s.task_counts().class(CostClass::Tile).leased, 1);
        s.cancel_job(job);
        assert_eq!(
            s.task_counts(),
            TaskCounts::default(),
            "a cancelled job has no work left"
        );
    }

    #[test]
    fn with_scene_affinity_workers_keep_to_their_job_and_spread_over_frames_without_it_the_oldest_first(
    ) {
        for affinity in [true, false] {
            let t0 = Instant::now();
            let mut s = Scheduler::new(SchedulerConfig {
                scene_affinity: affinity,
                ..SchedulerConfig::default()
            });
            let first = add(&mut s, independent(4));
            let second = add(&mut s, independent(4));
            let a = s.add_worker(t0);
            s.grant_credits(a, 1, t0);
            let d = s.dispatch(t0);
            assert_eq!(
                d[0].job, first,
                "a fresh worker starts on the oldest of equals"
            );
            // A second worker: the first job has 3 queued tasks for 1 worker, the second 4 for
            // none.
            let b = s.add_worker(t0);
            s.grant_credits(b, 1, t0);
            let d = s.dispatch(t0);
            assert_eq!(d[0].job, if affinity { second } else { first });
            // Each keeps to its job while it has tasks queued.
            let mut jobs_of = |w| {
                (0..3)
                    .map(|_| {
                        s.grant_credits(w, 1, t0);
                        s.dispatch(t0)[0].job
                    })
                    .collect::<Vec<_>>()
            };
            if affinity {
                assert_eq!(jobs_of(a), vec![first; 3]);
                assert_eq!(jobs_of(b), vec![second; 3]);
            } else {
                assert_eq!(jobs_of(a), vec![first, first, second]);
            }
        }
    }

    #[test]
    fn a_worker_whose_job_ran_dry_joins_the_job_with_the_most_queued_tasks_per_worker() {
        let (mut s, t0) = sched();
        let one = add(&mut s, independent(1));
        let six = add(&mut s, independent(6));
        let two = add(&mut s, independent(2));
        let next = |s: &mut Scheduler, w| {
            s.grant_credits(w, 1, t0);
            let d = s.dispatch(t0);
            assert_eq!(d.len(), 1);
            s.complete(w, d[0].attempt, t0).unwrap();
            d[0].job
        };
        // Queued per worker on it: 1, 6, 2 → a joins `six`; then 1, 5/2, 2 → b too; then
        // 1, 4/3, 2 → c joins `two`.
        let (a, b, c) = (s.add_worker(t0), s.add_worker(t0), s.add_worker(t0));
        assert_eq!(next(&mut s, a), six);
        assert_eq!(next(&mut s, b), six);
        assert_eq!(next(&mut s, c), two);
        // c keeps to `two` until it runs dry, then joins `six` (3 queued for 2 others: 1.5 per
        // worker) rather than `one` (1 for none).
        assert_eq!(next(&mut s, c), two);
        assert_eq!(next(&mut s, c), six);
        // `six` now has 2 queued for 3 workers; a worker without a job takes `one`.
        let d = s.add_worker(t0);
        assert_eq!(next(&mut s, d), one);
    }

    #[test]
    fn tasks_are_spread_over_workers_in_turn() {
        let (mut s, t0) = sched();
        add(&mut s, independent(4));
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
        let job = add(&mut s, independent(3));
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
        let job = add(&mut s, Vec::new());
        assert_eq!(s.job_phase(job), Some(&JobPhase::AllTasksDone));
    }

    #[test]
    fn dependent_tasks_become_ready_only_after_their_dependencies() {
        let (mut s, t0) = sched();
        // Task 0 is a prerequisite (an LB solve, say) of tasks 1 and 2.
        add(&mut s, vec![vec![], vec![0], vec![0]]);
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
        let job = add(&mut s, independent(3));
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
        add(&mut s, independent(2));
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
    fn failed_task_is_retried_on_another_worker_not_the_same() {
        let (mut s, t0) = sched();
        add(&mut s, independent(1));
        let a = s.add_worker(t0);
        let b = s.add_worker(t0);
        s.grant_credits(a, 1, t0);
        let d = s.dispatch(t0);
        let out = s
            .fail(a, d[0].attempt, Failure::Transient, "boom", t0)
            .unwrap();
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
    fn task_failing_on_the_only_worker_is_retried_on_it_after_a_doubling_backoff() {
        let (mut s, t0) = sched();
        let job = add(&mut s, independent(1));
        let only = s.add_worker(t0);
        s.grant_credits(only, 8, t0);
        let d = s.dispatch(t0);
        let out = s
            .fail(only, d[0].attempt, Failure::Transient, "device lost", t0)
            .unwrap();
        assert_eq!(
            out.job_failed, None,
            "one transient failure does not fail the job"
        );
        assert_eq!(out.retry_after, Some(Duration::from_secs(1)));
        assert!(
            s.dispatch(t0).is_empty(),
            "not before the backoff has passed"
        );
        let t1 = t0 + Duration::from_millis(1001);
        let d = s.dispatch(t1);
        assert_eq!(
            d.len(),
            1,
            "after the backoff the only worker gets it again"
        );
        let out = s
            .fail(only, d[0].attempt, Failure::Transient, "device lost", t1)
            .unwrap();
        assert_eq!(
            out.retry_after,
            Some(Duration::from_secs(2)),
            "the backoff doubles"
        );
        assert!(s.dispatch(t1 + Duration::from_millis(1500)).is_empty());
        let t2 = t1 + Duration::from_millis(2001);
        let d = s.dispatch(t2);
        assert_eq!(d.len(), 1);
        let out = s
            .fail(only, d[0].attempt, Failure::Transient, "device lost", t2)
            .unwrap();
        assert!(
            matches!(
                out.job_failed,
                Some((JobFailure::TooManyFailures { workers: 1 }, _))
            ),
            "the third failure fails the job: {out:?}"
        );
        assert_eq!(
            s.job_phase(job),
            Some(&JobPhase::Failed("device lost".into()))
        );
    }

    #[test]
    fn task_failed_on_one_worker_goes_to_another_at_once_not_back_after_its_backoff() {
        let (mut s, t0) = sched();
        add(&mut s, independent(1));
        let a = s.add_worker(t0);
        let b = s.add_worker(t0);
        s.grant_credits(a, 1, t0);
        let d = s.dispatch(t0);
        s.fail(a, d[0].attempt, Failure::Transient, "boom", t0)
            .unwrap();
        s.grant_credits(a, 1, t0);
        let later = t0 + Duration::from_secs(60);
        assert!(
            s.dispatch(later).is_empty(),
            "while b may run it, a does not get the task back, even after the backoff"
        );
        s.grant_credits(b, 1, t0);
        assert_eq!(s.dispatch(t0)[0].worker, b, "b gets it without waiting");
    }

    #[test]
    fn unsupported_task_never_returns_to_that_worker_and_counts_against_nobody() {
        let (mut s, t0) = sched();
        let job = add(&mut s, independent(4));
        let gpu = s.add_worker(t0);
        let _cpu = s.add_worker(t0);
        for _ in 0..4 {
            s.grant_credits(gpu, 1, t0);
            let d = s.dispatch(t0);
            let out = s
                .fail(
                    gpu,
                    d[0].attempt,
                    Failure::Unsupported,
                    "no path tracing on wgpu",
                    t0,
                )
                .unwrap();
            assert_eq!(out.job_failed, None);
            assert!(!out.worker_blocklisted, "unsupported is not misbehaviour");
        }
        s.grant_credits(gpu, 4, t0 + Duration::from_secs(3600));
        assert!(s.dispatch(t0 + Duration::from_secs(3600)).is_empty());
        assert!(!s.is_blocklisted(job, gpu));
        assert_eq!(s.job_phase(job), Some(&JobPhase::Running));
    }

    #[test]
    fn unsupported_task_with_no_other_worker_fails_the_job_saying_so() {
        let (mut s, t0) = sched();
        let job = add(&mut s, independent(2));
        let gpu = s.add_worker(t0);
        s.grant_credits(gpu, 1, t0);
        let d = s.dispatch(t0);
        let out = s
            .fail(
                gpu,
                d[0].attempt,
                Failure::Unsupported,
                "no path tracing",
                t0,
            )
            .unwrap();
        assert_eq!(out.job_failed, Some((JobFailure::NoEligibleWorker, vec![])));
        assert_eq!(
            s.job_phase(job),
            Some(&JobPhase::Failed("no path tracing".into()))
        );
    }

    #[test]
    fn fatal_failure_fails_the_job_at_once_and_revokes_its_other_leases() {
        let (mut s, t0) = sched();
        let job = add(&mut s, independent(3));
        let a = s.add_worker(t0);
        let b = s.add_worker(t0);
        s.grant_credits(a, 1, t0);
        s.grant_credits(b, 1, t0);
        let d = s.dispatch(t0);
        let out = s
            .fail(a, d[0].attempt, Failure::Fatal, "mesh does not parse", t0)
            .unwrap();
        assert_eq!(
            out.job_failed,
            Some((JobFailure::Fatal, vec![(b, d[1].attempt)]))
        );
        assert_eq!(
            s.job_phase(job),
            Some(&JobPhase::Failed("mesh does not parse".into()))
        );
    }

    #[test]
    fn deadline_is_the_first_one_until_a_task_of_the_class_finishes_then_scales_with_cost() {
        let config = SchedulerConfig {
            task_deadline_first: Duration::from_secs(100),
            task_deadline_min: Duration::from_secs(5),
            task_deadline_factor: 10.0,
            ..SchedulerConfig::default()
        };
        let mut s = Scheduler::new(config);
        let t0 = Instant::now();
        let tile = |units| TaskCost {
            class: CostClass::Tile,
            units,
        };
        let lighting = TaskCost {
            class: CostClass::Lighting,
            units: 1e6,
        };
        s.add_job(
            independent(4),
            vec![tile(100.0), tile(100.0), tile(400.0), lighting],
        );
        let w = s.add_worker(t0);
        s.grant_credits(w, 1, t0);
        let d = s.dispatch(t0);
        assert_eq!(d[0].deadline, Duration::from_secs(100), "nothing known yet");
        // 100 units in 2 s: 0.02 s per unit.
        s.complete(w, d[0].attempt, t0 + Duration::from_secs(2))
            .unwrap();
        let t1 = t0 + Duration::from_secs(2);
        s.grant_credits(w, 3, t1);
        let d: Vec<_> = s.dispatch(t1);
        let deadlines: Vec<_> = d.iter().map(|d| d.deadline.as_secs_f64()).collect();
        assert!(
            (deadlines[0] - 20.0).abs() < 1e-6,
            "10 × 100 × 0.02 s: {deadlines:?}"
        );
        assert!(
            (deadlines[1] - 80.0).abs() < 1e-6,
            "10 × 400 × 0.02 s: {deadlines:?}"
        );
        assert_eq!(
            deadlines[2], 100.0,
            "lighting has its own, still unknown, rate"
        );
        assert!(s.overdue(t1 + Duration::from_secs(20)).is_empty());
        let late = s.overdue(t1 + Duration::from_secs(21));
        assert_eq!(
            late,
            vec![Overdue {
                worker: w,
                attempt: d[0].attempt,
                deadline: d[0].deadline
            }]
        );
    }

    #[test]
    fn deadline_never_falls_below_the_minimum() {
        let config = SchedulerConfig {
            task_deadline_min: Duration::from_secs(5),
            ..SchedulerConfig::default()
        };
        let mut s = Scheduler::new(config);
        let t0 = Instant::now();
        add(&mut s, independent(2));
        let w = s.add_worker(t0);
        s.grant_credits(w, 1, t0);
        let d = s.dispatch(t0);
        s.complete(w, d[0].attempt, t0 + Duration::from_millis(1))
            .unwrap();
        s.grant_credits(w, 1, t0);
        assert_eq!(s.dispatch(t0)[0].deadline, Duration::from_secs(5));
    }

    #[test]
    fn a_prerequisite_added_to_a_running_job_holds_back_every_unfinished_dependent() {
        let (mut s, t0) = sched();
        // Task 0 is a lighting solve; tiles 1..=4 depend on it.
        let job = add(&mut s, vec![vec![], vec![0], vec![0], vec![0], vec![0]]);
        let w = s.add_worker(t0);
        s.grant_credits(w, 1, t0);
        let solve = s.dispatch(t0);
        s.complete(w, solve[0].attempt, t0).unwrap();
        s.grant_credits(w, 2, t0);
        let tiles = s.dispatch(t0);
        assert_eq!(tiles.iter().map(|d| d.task).collect::<Vec<_>>(), vec![1, 2]);
        s.complete(w, tiles[0].attempt, t0).unwrap();
        // Tile 2 is leased, 3 and 4 are ready, 1 is done: the lighting must be solved again.
        let redo = s
            .add_prerequisite(
                job,
                TaskCost {
                    class: CostClass::Lighting,
                    units: 1.0,
                },
                &[1, 2, 3, 4],
            )
            .unwrap();
        assert_eq!(redo, 5);
        assert_eq!(s.job_counts(job), Some((2, 6)));
        // The leased tile's worker could not use the old lighting: it waits for the new solve.
        assert_eq!(s.requeue(w, tiles[1].attempt, t0).unwrap().task, 2);
        s.grant_credits(w, 4, t0);
        let d = s.dispatch(t0);
        assert_eq!(
            d.iter().map(|d| d.task).collect::<Vec<_>>(),
            vec![5],
            "only the new solve is ready"
        );
        s.complete(w, d[0].attempt, t0).unwrap();
        let d = s.dispatch(t0);
        let mut tasks: Vec<_> = d.iter().map(|d| d.task).collect();
        tasks.sort_unstable();
        assert_eq!(
            tasks,
            vec![2, 3, 4],
            "the unfinished tiles, and not the done one"
        );
        for x in d {
            s.complete(w, x.attempt, t0).unwrap();
        }
        assert_eq!(s.job_phase(job), Some(&JobPhase::AllTasksDone));
    }

    #[test]
    fn a_leased_dependent_that_finishes_is_not_held_back_by_a_later_prerequisite() {
        let (mut s, t0) = sched();
        let job = add(&mut s, vec![vec![], vec![0]]);
        let w = s.add_worker(t0);
        s.grant_credits(w, 1, t0);
        let d = s.dispatch(t0);
        s.complete(w, d[0].attempt, t0).unwrap();
        s.grant_credits(w, 1, t0);
        let tile = s.dispatch(t0);
        s.add_prerequisite(job, TILE, &[1]).unwrap();
        s.complete(w, tile[0].attempt, t0).unwrap();
        s.grant_credits(w, 1, t0);
        let d = s.dispatch(t0);
        s.complete(w, d[0].attempt, t0).unwrap();
        assert_eq!(s.job_phase(job), Some(&JobPhase::AllTasksDone));
        assert_eq!(s.job_counts(job), Some((3, 3)));
    }

    #[test]
    fn task_failing_on_three_workers_fails_the_job_and_revokes_its_leases() {
        let (mut s, t0) = sched();
        let job = add(&mut s, independent(2));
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
            let out = s
                .fail(
                    w,
                    d[0].attempt,
                    Failure::Transient,
                    &format!("error {i}"),
                    t0,
                )
                .unwrap();
            if i < 2 {
                assert_eq!(out.job_failed, None);
            } else {
                assert_eq!(
                    out.job_failed,
                    Some((
                        JobFailure::TooManyFailures { workers: 3 },
                        vec![(ws[3], held[0].attempt)]
                    ))
                );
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
        let job1 = add(&mut s, independent(5));
        let bad = s.add_worker(t0);
        // Connected but without credits: keeps the failed tasks eligible for a retry.
        let _spare = s.add_worker(t0);
        for _ in 0..3 {
            s.grant_credits(bad, 1, t0);
            let d = s.dispatch(t0);
            let out = s
                .fail(bad, d[0].attempt, Failure::Transient, "bad", t0)
                .unwrap();
            assert_eq!(out.job_failed, None, "one worker alone never fails the job");
        }
        assert!(s.is_blocklisted(job1, bad));
        s.grant_credits(bad, 1, t0);
        assert!(
            s.dispatch(t0).is_empty(),
            "blocklisted: job 1 has tasks but bad gets none"
        );
        let job2 = add(&mut s, independent(1));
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
        let job = add(&mut s, independent(10));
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
        add(&mut s, independent(1));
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
        add(&mut s, independent(4));
        let w = s.add_worker(t0);
        s.grant_credits(w, 1, t0);
        let d = s.dispatch(t0);
        s.set_draining(w);
        s.grant_credits(w, 3, t0);
        assert!(s.dispatch(t0).is_empty());
        assert!(s.complete(w, d[0].attempt, t0).is_ok());
    }
}
