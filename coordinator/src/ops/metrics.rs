//! The coordinator's Prometheus metrics (`--metrics-listen`; each one is documented in
//! docs/operations.md, "Metrics"). Counters and histograms are updated by the hub as things
//! happen (a task finished, an attempt failed, a worker lost); gauges are read from the hub's
//! ledger at each scrape ([`Hub::metrics_text`]), so they are never stale. Encoding is
//! `prometheus-client`'s.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

use crate::domain::{JobState, WorkerStatus};
use crate::hub::Hub;
use crate::scheduler::{CostClass, TaskCounts};

/// A task kind label: `tile` or `lighting`.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct KindLabel {
    kind: &'static str,
}

/// A task kind and state: `waiting`, `queued` or `running`.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct TaskLabels {
    kind: &'static str,
    state: &'static str,
}

/// A failure kind: `transient`, `unsupported`, `fatal`, `lighting_unusable`.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct FailureLabel {
    kind: &'static str,
}

/// A worker's backend (`cpu`, `wgpu` or `other`) and state (`idle`, `busy`, `draining`).
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct WorkerLabels {
    backend: &'static str,
    state: &'static str,
}

/// A job state.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct JobLabel {
    state: &'static str,
}

const WORKER_BACKENDS: [&str; 3] = ["cpu", "wgpu", "other"];
const WORKER_STATES: [&str; 3] = ["idle", "busy", "draining"];
const JOB_STATES: [&str; 5] = ["running", "finalizing", "succeeded", "failed", "cancelled"];
/// The failure kinds, as [`crate::domain::FailureKind`] and the scheduler name them.
pub(crate) const FAILURE_KINDS: [&str; 4] =
    ["transient", "unsupported", "fatal", "lighting_unusable"];

/// Every metric the coordinator exports, registered once.
pub(crate) struct CoordinatorMetrics {
    registry: Registry,
    tasks: Family<TaskLabels, Gauge>,
    tasks_completed: Family<KindLabel, Counter>,
    task_latency: Family<KindLabel, Histogram>,
    failures: Family<FailureLabel, Counter>,
    abandoned: Counter,
    requeued: Counter,
    workers_lost: Counter,
    workers: Family<WorkerLabels, Gauge>,
    jobs: Family<JobLabel, Gauge>,
    blob_store_bytes: Gauge,
    blob_store_capacity_bytes: Gauge,
}

fn latency_histogram() -> Histogram {
    // 5 ms … about 45 min in factors of two: a small tile on a GPU to a 128³ species solve on
    // one slow core.
    Histogram::new(exponential_buckets(0.005, 2.0, 20))
}

impl CoordinatorMetrics {
    pub(crate) fn new() -> Self {
        let mut registry = Registry::with_prefix("sylva");
        let tasks = Family::<TaskLabels, Gauge>::default();
        registry.register(
            "tasks",
            "Unfinished tasks of running jobs by kind (tile, lighting) and state (waiting: for \
             a prerequisite such as its species' lighting; queued: ready for a worker; running: \
             leased to one)",
            tasks.clone(),
        );
        let tasks_completed = Family::<KindLabel, Counter>::default();
        registry.register(
            "tasks_completed",
            "Tasks whose result was accepted, by kind; rate(sylva_tasks_completed_total{kind=\
             \"tile\"}[1m]) is the farm's tiles per second",
            tasks_completed.clone(),
        );
        let task_latency = Family::<KindLabel, Histogram>::new_with_constructor(
            latency_histogram as fn() -> Histogram,
        );
        registry.register(
            "task_latency_seconds",
            "Seconds from handing a task to a worker to accepting its result, by kind (kind=\
             \"lighting\" is the species lighting solve time)",
            task_latency.clone(),
        );
        let failures = Family::<FailureLabel, Counter>::default();
        registry.register(
            "task_failures",
            "Failed attempts by kind: transient (retried), unsupported (not on that backend), \
             fatal (fails the job), lighting_unusable (the solve is redone)",
            failures.clone(),
        );
        let abandoned = Counter::default();
        registry.register(
            "tasks_abandoned",
            "Attempts abandoned past their deadline (also counted as transient failures)",
            abandoned.clone(),
        );
        let requeued = Counter::default();
        registry.register(
            "tasks_requeued",
            "Tasks put back in their queue because their worker was lost (not failures)",
            requeued.clone(),
        );
        let workers_lost = Counter::default();
        registry.register(
            "workers_lost",
            "Workers dropped for missing their heartbeats within the lease timeout",
            workers_lost.clone(),
        );
        let workers = Family::<WorkerLabels, Gauge>::default();
        registry.register(
            "workers",
            "Connected workers by backend (cpu, wgpu, other) and state (idle: no task; busy; \
             draining)",
            workers.clone(),
        );
        let jobs = Family::<JobLabel, Gauge>::default();
        registry.register("jobs", "Jobs the coordinator holds, by state", jobs.clone());
        let blob_store_bytes = Gauge::default();
        registry.register(
            "blob_store_bytes",
            "Bytes in the blob store (uploads in progress included)",
            blob_store_bytes.clone(),
        );
        let blob_store_capacity_bytes = Gauge::default();
        registry.register(
            "blob_store_capacity_bytes",
            "The blob store's cap (max_blob_store_bytes)",
            blob_store_capacity_bytes.clone(),
        );
        // Every label value a scrape can show, present from the start (at 0), so a rate or a
        // sum has a series before the first event.
        for class in CostClass::ALL {
            let kind = KindLabel {
                kind: class.as_str(),
            };
            let _ = tasks_completed.get_or_create(&kind);
            let _ = task_latency.get_or_create(&kind);
        }
        for kind in FAILURE_KINDS {
            let _ = failures.get_or_create(&FailureLabel { kind });
        }
        Self {
            registry,
            tasks,
            tasks_completed,
            task_latency,
            failures,
            abandoned,
            requeued,
            workers_lost,
            workers,
            jobs,
            blob_store_bytes,
            blob_store_capacity_bytes,
        }
    }

    /// A task of `class` finished `seconds` after it was handed out.
    pub(crate) fn task_completed(&self, class: CostClass, seconds: f64) {
        let kind = KindLabel {
            kind: class.as_str(),
        };
        self.tasks_completed.get_or_create(&kind).inc();
        self.task_latency.get_or_create(&kind).observe(seconds);
    }

    /// An attempt failed with `kind` (one of [`FAILURE_KINDS`]).
    pub(crate) fn task_failed(&self, kind: &'static str) {
        self.failures.get_or_create(&FailureLabel { kind }).inc();
    }

    /// An attempt was abandoned past its deadline.
    pub(crate) fn task_abandoned(&self) {
        self.abandoned.inc();
    }

    /// A worker was lost with `requeued` tasks leased to it.
    pub(crate) fn worker_lost(&self, requeued: usize) {
        self.workers_lost.inc();
        self.requeued.inc_by(requeued as u64);
    }

    /// Sets the gauges from a snapshot and encodes everything.
    fn encode(&self, snapshot: &Snapshot) -> String {
        for class in CostClass::ALL {
            let c = snapshot.tasks.class(class);
            for (state, n) in [
                ("waiting", c.waiting),
                ("queued", c.ready),
                ("running", c.leased),
            ] {
                self.tasks
                    .get_or_create(&TaskLabels {
                        kind: class.as_str(),
                        state,
                    })
                    .set(gauge_value(n));
            }
        }
        let mut workers = [[0usize; 3]; 3];
        for w in &snapshot.workers {
            let backend = match w.capabilities.backend.as_str() {
                "cpu" => 0,
                "wgpu" => 1,
                _ => 2,
            };
            let state = if w.draining {
                2
            } else if w.tasks_in_flight > 0 {
                1
            } else {
                0
            };
            workers[backend][state] += 1;
        }
        for (b, backend) in WORKER_BACKENDS.into_iter().enumerate() {
            for (s, state) in WORKER_STATES.into_iter().enumerate() {
                self.workers
                    .get_or_create(&WorkerLabels { backend, state })
                    .set(gauge_value(workers[b][s]));
            }
        }
        for (i, state) in JOB_STATES.into_iter().enumerate() {
            self.jobs
                .get_or_create(&JobLabel { state })
                .set(gauge_value(snapshot.jobs[i]));
        }
        self.blob_store_bytes
            .set(i64::try_from(snapshot.blob_store_bytes).unwrap_or(i64::MAX));
        self.blob_store_capacity_bytes
            .set(i64::try_from(snapshot.blob_store_capacity_bytes).unwrap_or(i64::MAX));
        let mut text = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::prometheus_text::encode(&mut text, &self.registry);
        text
    }
}

fn gauge_value(n: usize) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

/// What the gauges show, read from the hub in one go.
pub(crate) struct Snapshot {
    pub(crate) tasks: TaskCounts,
    pub(crate) workers: Vec<WorkerStatus>,
    /// Job counts in [`JOB_STATES`] order.
    pub(crate) jobs: [usize; 5],
    pub(crate) blob_store_bytes: u64,
    pub(crate) blob_store_capacity_bytes: u64,
}

/// The index of a job state in [`JOB_STATES`].
pub(crate) fn job_state_index(state: &JobState) -> usize {
    match state {
        JobState::Running => 0,
        JobState::Finalizing => 1,
        JobState::Succeeded => 2,
        JobState::Failed(_) => 3,
        JobState::Cancelled => 4,
    }
}

impl Hub {
    /// Every coordinator metric in the Prometheus text format, gauges read now.
    pub fn metrics_text(&self) -> String {
        let snapshot = self.metrics_snapshot();
        self.metrics().encode(&snapshot)
    }
}
