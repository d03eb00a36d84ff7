//! sylva-coordinator: splits render jobs into tasks, leases them to workers and assembles results.
//!
//! Owns the scheduler state machine ([`scheduler`]), the content-addressed blob store
//! ([`blob_store`]), species lighting solves as tasks and their reuse across jobs ([`lighting`]),
//! the job store with framebuffer assembly and progress ([`state`]), the three
//! gRPC services and their server ([`service`]), the errors and their mapping to gRPC status codes
//! ([`error`]), and the clients of those services used by `sylva submit`, `sylva status` and the
//! embedded `sylva render` ([`client`]).

pub mod blob_store;
pub mod client;
pub mod error;
pub mod lighting;
pub mod scheduler;
pub mod service;
pub mod state;

pub use service::Coordinator;
pub use state::CoordinatorConfig;
