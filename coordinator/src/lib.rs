//! sylva-coordinator: splits render jobs into tasks, leases them to workers and assembles results.
//!
//! Owns the scheduler state machine ([`scheduler`]), the content-addressed blob store
//! ([`blob_store`]), the job store with framebuffer assembly ([`jobs`]), the three gRPC services
//! ([`service`]) and the clients of those services used by `sylva submit`, `sylva status` and the
//! embedded `sylva render` ([`client`]).

pub mod blob_store;
pub mod error;
pub mod scheduler;
pub mod service;
pub mod state;

pub use service::Coordinator;
pub use state::CoordinatorConfig;
pub mod client;
