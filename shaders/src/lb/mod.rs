//! The lattice-Boltzmann passes and the solver that runs them.
//!
//! - [`step`]: the D3Q19 step (`step.wgsl`, completed per [`StepVariant`] by [`step_source`]),
//!   with the warm start, the transport-sweep marches and the bottom flux in the same module;
//! - [`reduce`]: the residual reduction (`reduce.wgsl`) and the ground sum (`ground.wgsl`);
//! - [`GpuLbSolver`] (`solver.rs`): validates one channel's inputs, prepares the device
//!   (packing, allocation, bind groups; `prepare.rs`) and runs the sweeps and steps with their
//!   convergence checks and the read-back of φ (`run.rs`);
//! - [`GpuChannelSolver`] (`channel.rs`): the solver as a species solve's channel solver.
//!
//! The lattice tables, scatter kernels, ground weights and input validation are
//! `sylva_core::lb`'s, shared with the CPU reference solver.

mod channel;
mod prepare;
pub mod reduce;
mod run;
mod solver;
pub mod step;

pub use channel::GpuChannelSolver;
pub use reduce::{
    LbGroundParams, LbReduceParams, GROUND_ENTRY_POINT, GROUND_SOURCE, REDUCE_ENTRY_POINT,
    REDUCE_SOURCE,
};
pub use solver::{GpuLbSolver, GpuSolveReport};
pub use step::{
    step_source, LbScatterKernels, LbStepParams, PlaneSplit, StepVariant, BOTTOM_ENTRY_POINT,
    FIRST_POPULATION_BINDING, MARCH_DOWN_ENTRY_POINT, MARCH_UP_ENTRY_POINT, STEP_ENTRY_POINT,
    STEP_TEMPLATE, STEP_WORKGROUP_SIZE, WARM_ENTRY_POINT,
};
