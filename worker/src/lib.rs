//! sylva-worker: runs render tasks for a coordinator.
//!
//! Owns the [`backend::Backend`] trait and its CPU implementation (the wgpu one, in
//! `backend/wgpu.rs`, calls the GPU passes of `sylva-shaders`), the bounded on-disk blob cache,
//! the per-digest prepared-scene cache and the worker loop that dials the coordinator, grants
//! credits, runs assignments and streams results. [`local_farm`] runs a coordinator and worker
//! loops in one process (the embedded mode, the benchmarks and the test harness). [`metrics`]
//! counts what the devices and caches did, for `sylva worker --metrics-listen`.

pub mod backend;
pub mod blob_cache;
pub mod client;
pub mod failure;
pub mod local_farm;
pub mod metrics;
pub mod runner;
pub mod scenes;
