//! sylva-shaders: every GPU pass of the wgpu backend, end to end. Each pass's `.wgsl` file sits
//! beside the Rust that generates or includes its source, declares its `#[repr(C)]` Pod
//! parameter blocks, builds its pipeline with an explicit bind group layout, binds its buffers
//! and dispatches it:
//!
//! - [`lb`]: the lattice-Boltzmann step (`lb/step.wgsl`, completed by a generator), its residual
//!   reduction and ground flux sums (`lb/reduce.wgsl`, `lb/ground.wgsl`), and the solver that
//!   runs them on `sylva_core::lb`'s inputs with `sylva_core`'s lattice tables and kernels;
//! - [`trace`]: traversal (`trace/trace.wgsl`) and tile shading (`trace/shade.wgsl`) over a
//!   prepared scene uploaded once;
//! - [`tonemap`]: tone mapping and downsampling (`tonemap/tonemap.wgsl`).
//!
//! [`context`] opens adapters and devices; [`buffers`] creates, reads back and binds buffers.
//! The CPU references the passes must match live in `sylva-core`; the worker's `Backend`
//! implementation calls this crate. Tests validate every shader with naga, compare naga's struct
//! layouts with the Rust types, and run the passes on a software adapter (lavapipe) against the
//! CPU references.

pub mod buffers;
pub mod context;
pub mod lb;
pub mod tonemap;
pub mod trace;

pub use context::{
    backends_from_env, dispatch_grid, enumerate_adapters, AdapterSummary, GpuContext, GpuError,
    Result,
};
