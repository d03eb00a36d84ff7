//! sylva-worker: task execution on CPU and GPU backends.
//!
//! [`gpu`] owns the wgpu side: adapters, devices, buffers and the pipelines of the WGSL kernels.

pub mod gpu;
