//! sylva-shaders: the WGSL kernels of the GPU backend, one `.wgsl` file per pass, and the
//! `#[repr(C)]` Pod parameter blocks they read.
//!
//! Each pass module exposes its source (`include_str!`, or generated text where unrolling pays),
//! its entry points and its Pod mirrors. Tests validate every shader with naga and compare naga's
//! struct layouts with the Rust types' sizes and offsets. Binding the passes (pipelines, buffers)
//! is the worker's job.

pub mod lb;
pub mod tonemap;
pub mod trace;
