//! [`GpuLbSolver`]: uploads one species' medium (green and brown site densities), iterates the
//! D3Q19 step on the device until the relative change of φ per step falls below the tolerance
//! (lb-model §4.6), and reads φ back. A solve reads as validate ([`GpuLbSolver::solve`], here) →
//! prepare (packing, allocation, bind groups; `prepare.rs`) → run (sweeps, steps, checks,
//! read-back; `run.rs`).
//!
//! It takes the CPU reference's own inputs (`sylva_core::lb::{Medium, ChannelOptics, Sources,
//! SolverConfig}`), validated by the same `sylva_core::lb::validate_inputs`, and runs the same
//! step as `sylva_core::lb::Solver`: the same arrivals, collision, rest slot, per-direction
//! extinction, ground bounce, start (transport sweeps in sink mode with open faces,
//! `lb_march_*_main`; else the uncollided field) and φ = Σ_{m≥1} |e_m| f_m, one channel per
//! call, with the populations on the device only.
//! Differences, each refused or stated rather than approximated:
//! - volume sources are refused ([`GpuError::Input`]);
//! - convergence uses the relative change of φ only (the CPU also checks the energy balance);
//!   the sweeps stop on the relative change of φ per sweep (the CPU: of the arrivals).
//!
//! The 19 direction planes are spread over as many storage buffers as the binding limit needs.

use std::collections::HashMap;
use std::sync::Mutex;

use sylva_core::lb::{validate_inputs, ChannelOptics, Medium, SolverConfig, Sources};

use super::reduce::SumPass;
use super::step::{self, PlaneSplit, StepVariant};
use crate::buffers::{self, layout_entry, STORAGE_RO, STORAGE_RW, UNIFORM};
use crate::context::{GpuContext, GpuError, Result};

/// The result of one channel's solve on the device.
#[derive(Clone, Debug, PartialEq)]
pub struct GpuSolveReport {
    /// φ = Σ_{m≥1} |e_m| f_m per site after the last step, index `x + nx·(y + ny·z)`.
    pub phi: Vec<f32>,
    /// Transport sweeps run before the steps (sink mode with open faces; 0 otherwise).
    pub sweeps: u32,
    /// Steps run after them.
    pub steps: u32,
    /// Whether the relative change fell below the tolerance before the step cap.
    pub converged: bool,
    /// The last measured relative change of φ per step.
    pub relative_change: f32,
}

/// The compiled LB passes for one plane split.
pub struct GpuLbSolver {
    pub(super) split: PlaneSplit,
    step_layout: wgpu::BindGroupLayout,
    /// The step module's pipelines per (green, brown) kernel pair, built on first use.
    step_pipelines: Mutex<HashMap<StepVariant, StepPipelines>>,
    pub(super) reduce: SumPass,
    pub(super) ground: SumPass,
}

/// The entry points of one generated step module.
#[derive(Clone)]
pub(super) struct StepPipelines {
    pub(super) step: wgpu::ComputePipeline,
    pub(super) warm: wgpu::ComputePipeline,
    pub(super) march_down: wgpu::ComputePipeline,
    pub(super) march_up: wgpu::ComputePipeline,
    pub(super) bottom: wgpu::ComputePipeline,
}

/// Bytes of one direction plane.
pub(super) fn plane_bytes(site_count: u64) -> u64 {
    site_count * 4
}

/// The largest storage binding the device allows (the buffer limit included).
fn binding_limit(ctx: &GpuContext) -> u64 {
    ctx.limits
        .max_storage_buffer_binding_size
        .min(ctx.limits.max_buffer_size)
}

impl GpuLbSolver {
    /// Prepares the passes for lattices of up to `max_site_count` sites. `max_planes_per_buffer`
    /// caps the planes per buffer below what the device allows (tests use it to exercise splits).
    pub fn new(
        ctx: &GpuContext,
        max_site_count: u64,
        max_planes_per_buffer: Option<u32>,
    ) -> Result<Self> {
        let limit = binding_limit(ctx);
        let fit = (limit / plane_bytes(max_site_count).max(4)).min(19) as u32;
        let planes_per_buffer = fit.min(max_planes_per_buffer.unwrap_or(19).max(1));
        if planes_per_buffer == 0 {
            return Err(GpuError::Limits(format!(
                "an LB direction plane of {max_site_count} sites ({} MiB) exceeds the {} MiB \
                 storage-binding limit of {}",
                plane_bytes(max_site_count) >> 20,
                limit >> 20,
                ctx.adapter.name
            )));
        }
        let split = PlaneSplit { planes_per_buffer };
        Ok(Self {
            split,
            step_layout: step_layout(ctx, split)?,
            step_pipelines: Mutex::new(HashMap::new()),
            reduce: SumPass::reduce(ctx)?,
            ground: SumPass::ground(ctx)?,
        })
    }

    /// How the direction planes are spread over buffers.
    pub fn split(&self) -> PlaneSplit {
        self.split
    }

    /// The explicit layout of the step module's bind group.
    pub(super) fn step_layout(&self) -> &wgpu::BindGroupLayout {
        &self.step_layout
    }

    /// The pipelines of `variant`'s step module, generated and built on first use.
    pub(super) fn step_pipelines(
        &self,
        ctx: &GpuContext,
        variant: StepVariant,
    ) -> Result<StepPipelines> {
        let mut cache = self
            .step_pipelines
            .lock()
            .map_err(|_| GpuError::Input("LB pipeline cache poisoned by a panic".into()))?;
        if let Some(p) = cache.get(&variant) {
            return Ok(p.clone());
        }
        let source = step::step_source(variant);
        let build = |what: &str, entry: &str| {
            buffers::compute_pipeline(
                ctx,
                &format!("lb {what} {variant:?}"),
                &source,
                entry,
                &[&self.step_layout],
            )
        };
        let pipelines = StepPipelines {
            step: build("step", step::STEP_ENTRY_POINT)?,
            warm: build("warm start", step::WARM_ENTRY_POINT)?,
            march_down: build("march down", step::MARCH_DOWN_ENTRY_POINT)?,
            march_up: build("march up", step::MARCH_UP_ENTRY_POINT)?,
            bottom: build("bottom flux", step::BOTTOM_ENTRY_POINT)?,
        };
        cache.insert(variant, pipelines.clone());
        Ok(pipelines)
    }

    /// Solves one channel: starts as the CPU solver does (see the module documentation), then
    /// steps until the relative change of φ per step, checked every
    /// `config.check_interval` steps, is below `config.tolerance`, or `config.max_steps` steps
    /// (a tolerance of 0 runs exactly `max_steps`).
    pub fn solve(
        &self,
        ctx: &GpuContext,
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
    ) -> Result<GpuSolveReport> {
        self.validate(ctx, medium, optics, sources, config)?;
        let prepared = self.prepare(ctx, medium, optics, sources, config)?;
        prepared.run(ctx, config)
    }

    /// Refuses what the CPU solver refuses (`sylva_core::lb::validate_inputs`), volume sources,
    /// and lattices larger than these passes were prepared for.
    fn validate(
        &self,
        ctx: &GpuContext,
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
    ) -> Result<()> {
        validate_inputs(medium, optics, sources, config)
            .map_err(|e| GpuError::Input(format!("LB solver inputs: {e}")))?;
        if !sources.volume.is_empty() {
            return Err(GpuError::Input(
                "the GPU LB solver supports boundary inflow and the ground, not volume sources; \
                 use the CPU backend for this solve"
                    .into(),
            ));
        }
        let dims = medium.dims;
        let site_count = dims.sites() as u64;
        if plane_bytes(site_count) * self.split.planes_per_buffer as u64 > binding_limit(ctx)
            || site_count > u32::MAX as u64 / 2
        {
            return Err(GpuError::Limits(format!(
                "LB lattice {}x{}x{} is larger than this solver was prepared for",
                dims.nx, dims.ny, dims.nz
            )));
        }
        Ok(())
    }
}

/// The step module's bind group layout: 0 the step parameters, 1 the dense kernels, 2 the
/// densities, 3 φ, 4 the residual partials, 5 the ground buffer, then the populations (see
/// [`step::FIRST_POPULATION_BINDING`]).
fn step_layout(ctx: &GpuContext, split: PlaneSplit) -> Result<wgpu::BindGroupLayout> {
    let buffers = split.buffer_count();
    let storage_needed = 4 + 2 * buffers;
    if storage_needed > ctx.limits.max_storage_buffers_per_shader_stage {
        return Err(GpuError::Limits(format!(
            "the LB step needs {storage_needed} storage buffers, {} allows {}",
            ctx.adapter.name, ctx.limits.max_storage_buffers_per_shader_stage
        )));
    }
    let mut entries = vec![
        layout_entry(0, UNIFORM),
        layout_entry(1, UNIFORM),
        layout_entry(2, STORAGE_RO),
        layout_entry(3, STORAGE_RW),
        layout_entry(4, STORAGE_RW),
        layout_entry(5, STORAGE_RW),
    ];
    for b in 0..buffers {
        entries.push(layout_entry(step::FIRST_POPULATION_BINDING + b, STORAGE_RO));
        entries.push(layout_entry(
            step::FIRST_POPULATION_BINDING + buffers + b,
            STORAGE_RW,
        ));
    }
    Ok(ctx
        .device
        .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("lb step"),
            entries: &entries,
        }))
}
