//! sylva-worker: runs render tasks for a coordinator.
//!
//! Owns the [`backend::Backend`] trait and its CPU implementation (the wgpu one lives in
//! `backend/wgpu*`), the bounded on-disk blob cache, the per-digest prepared-scene cache and the
//! worker loop that dials the coordinator, grants credits, runs assignments and streams results.
//! [`gpu`] owns the wgpu side: adapters, devices, buffers and the pipelines of the WGSL kernels.

pub mod backend;
pub mod blob_cache;
pub mod client;
pub mod gpu;
pub mod runner;
pub mod scenes;
