//! sylva-coordinator: splits render jobs into tasks, leases them to workers and assembles results.
//!
//! Its core speaks its own language ([`domain`]: job specs, assignments, task results, worker
//! events, job statuses) and has no sockets: the [`hub`] ties together the scheduler state
//! machine ([`scheduler`]), the job store with framebuffer assembly and progress (`jobs`), the
//! connected workers and their downlinks (`workers`) and what results and failures do to a job
//! (`results`). Species lighting solves as tasks and their reuse across jobs are in [`lighting`],
//! the content-addressed blob store on disk in [`blob_store`], where frames are assembled (memory
//! or a scratch file) and outputs kept in `frame_store`, the configuration in [`config`], and the lock
//! that keeps a data folder to one coordinator in [`data_lock`]. Every job's transitions are
//! recorded in an SQLite database ([`state`]), from which a restarted coordinator resumes its jobs
//! (`recovery`).
//!
//! For people, [`dashboard`] serves the web dashboard (jobs, workers, the live view, submitting
//! from a browser) on its own HTTP port. For the cluster around it, [`ops`] has gRPC health, the KEDA external scaler, server
//! reflection and the Prometheus metrics.
//!
//! At the edge, the three gRPC services and their server ([`service`]), each behind the token
//! and role gate of [`auth`], convert wire messages with [`convert`]; errors map to gRPC status codes once, in [`error`]. The clients of those services
//! used by `sylva submit`, `sylva status` and the embedded `sylva render` are in [`client`].
//!
//! With the `fuzzing` feature (and in its tests) `hostile` drives a hub with scripts of hostile
//! worker messages and checks its invariants: the `worker_messages` fuzz target and the hub's
//! property tests share it.

pub mod auth;
pub mod blob_store;
pub mod client;
pub mod config;
pub mod convert;
pub mod dashboard;
pub mod data_lock;
pub mod domain;
pub mod error;
mod frame_store;
#[cfg(any(test, feature = "fuzzing"))]
pub mod hostile;
pub mod hub;
mod jobs;
pub mod lighting;
pub mod ops;
mod recovery;
mod results;
pub mod scheduler;
pub mod service;
pub mod state;
mod workers;

pub use config::{AdmissionLimits, CoordinatorConfig, ServerTls};
pub use service::{start, start_with_dashboard, Coordinator, CoordinatorHandle, ServeError};
pub use workers::Downlink;
