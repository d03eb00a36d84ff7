//! The prepare stage of a GPU LB solve: packs one channel's inputs into the step's parameter
//! blocks, densities and dense kernels ([`Packed`]), allocates the device buffers and builds the
//! bind groups ([`Prepared`]) that the run stage dispatches.

use sylva_core::lb::lattice;
use sylva_core::lb::optics::{dense_kernel, ScatterKernel};
use sylva_core::lb::{
    AbsorptionMode, ChannelOptics, Dims, Extinction, Medium, ScatterParams, SolverConfig, Sources,
};

use super::reduce::{LbGroundParams, LbReduceParams};
use super::solver::{plane_bytes, GpuLbSolver, StepPipelines};
use super::step::{self, LbScatterKernels, LbStepParams, PlaneSplit, StepVariant};
use crate::buffers;
use crate::context::{dispatch_grid, GpuContext, Result};

/// One channel's inputs as the passes read them, before anything is on the device.
pub(super) struct Packed {
    /// The generated step module to run.
    pub(super) variant: StepVariant,
    /// Green site densities, then brown ones when the medium has any.
    density: Vec<f32>,
    /// The dense in-scatter matrices of the classes whose kernel is `Dense`.
    kernels: LbScatterKernels,
    /// Step parameters indexed `[source copy][check]`.
    step_params: [[LbStepParams; 2]; 2],
    /// Ground-pass parameters per source copy: each sums the region its step wrote.
    ground_params: [LbGroundParams; 2],
    reduce_params: LbReduceParams,
    /// Lattice sites.
    pub(super) site_count: u64,
    /// Bottom-face columns, nx·ny.
    columns: u32,
    /// The 2-D dispatch grid of the step (and of the marches), in workgroups.
    pub(super) grid: (u32, u32),
    /// The ground albedo the step applies (0 with a periodic z axis).
    pub(super) ground_albedo: f32,
}

/// The buffers and bind groups of one solve, with the pipelines of its step module.
pub(super) struct Prepared<'a> {
    pub(super) solver: &'a GpuLbSolver,
    pub(super) pipelines: StepPipelines,
    pub(super) packed: Packed,
    /// Step bind groups indexed `[source copy][check]`.
    pub(super) step_groups: [[wgpu::BindGroup; 2]; 2],
    /// Ground-pass bind groups per source copy.
    pub(super) ground_groups: [wgpu::BindGroup; 2],
    pub(super) reduce_group: wgpu::BindGroup,
    pub(super) phi: wgpu::Buffer,
    /// The reduced (Σ|Δφ|, Σφ) of the last checked step.
    pub(super) total: wgpu::Buffer,
    /// Where `total` is copied to be mapped.
    pub(super) staging: wgpu::Buffer,
}

/// The buffers a solve allocates; the bind groups hold the ones not named here.
struct Allocated {
    step_params: [[wgpu::Buffer; 2]; 2],
    kernels: wgpu::Buffer,
    density: wgpu::Buffer,
    phi: wgpu::Buffer,
    partials: wgpu::Buffer,
    /// Two regions of downward flux per bottom column, then their two totals.
    ground: wgpu::Buffer,
    ground_params: [wgpu::Buffer; 2],
    total: wgpu::Buffer,
    reduce_params: wgpu::Buffer,
    /// `[copy][buffer]`: the two copies of the populations, each over the split's buffers.
    populations: [Vec<wgpu::Buffer>; 2],
    staging: wgpu::Buffer,
}

/// The kernel of a material and, for `Dense`, its matrix as `LbScatterKernels` stores it.
fn pack_kernel(class: usize, params: &ScatterParams, out: &mut LbScatterKernels) -> ScatterKernel {
    let kind = ScatterKernel::new(params);
    if kind == ScatterKernel::Dense {
        for (i, row) in dense_kernel(params).iter().enumerate() {
            for (j, value) in row.iter().enumerate() {
                out.k[class * 324 + i * 18 + j] = *value as f32;
            }
        }
    }
    kind
}

impl Packed {
    /// Packs validated inputs for `split` on `ctx` (whose limits bound the dispatch grid).
    pub(super) fn new(
        ctx: &GpuContext,
        split: PlaneSplit,
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
    ) -> Self {
        let dims = medium.dims;
        let site_count = dims.sites() as u64;
        let workgroups = (site_count as u32).div_ceil(step::STEP_WORKGROUP_SIZE);
        let grid = dispatch_grid(workgroups, ctx.limits.max_compute_workgroups_per_dimension);
        let partial_count = grid.0 * grid.1;
        let has_brown = medium.brown.iter().any(|&b| b > 0.0);
        let mut density = medium.green.clone();
        if has_brown {
            density.extend_from_slice(&medium.brown);
        }
        let mut kernels = LbScatterKernels { k: [0.0; 648] };
        let green = pack_kernel(0, &optics.green, &mut kernels);
        let brown = pack_kernel(1, &optics.brown, &mut kernels);
        let columns = (dims.nx * dims.ny) as u32;
        // The CPU solver never updates the ground with a periodic z axis.
        let ground_albedo = if config.periodic[2] {
            0.0
        } else {
            sources.ground_albedo as f32
        };
        let base = base_step_params(dims, optics, sources, config, grid.0, ground_albedo);
        let step_params = [0u32, 1].map(|src| {
            [false, true].map(|check| LbStepParams {
                check: u32::from(check),
                ground_in_offset: src * columns,
                ground_out_offset: (1 - src) * columns,
                ..base
            })
        });
        let ground_params = [0u32, 1].map(|src| LbGroundParams {
            column_count: columns,
            offset: (1 - src) * columns,
            total_index: 2 * columns + (1 - src),
            _pad: 0,
        });
        Self {
            variant: StepVariant {
                split,
                green,
                brown: has_brown.then_some(brown),
            },
            density,
            kernels,
            step_params,
            ground_params,
            reduce_params: LbReduceParams {
                partial_count,
                _pad: [0; 3],
            },
            site_count,
            columns,
            grid,
            ground_albedo,
        }
    }
}

/// The step parameters common to every step of a solve (`check` and the ground offsets 0).
fn base_step_params(
    dims: Dims,
    optics: &ChannelOptics,
    sources: &Sources,
    config: &SolverConfig,
    grid_x_workgroups: u32,
    ground_albedo: f32,
) -> LbStepParams {
    let mut inflow = [0.0f32; 20];
    for (dst, src) in inflow.iter_mut().zip(sources.inflow.iter()) {
        *dst = *src as f32;
    }
    let mut ground_weight = [0.0f32; 20];
    for (dst, src) in ground_weight.iter_mut().zip(lattice::ground_weights()) {
        *dst = src as f32;
    }
    let periodic_mask = config
        .periodic
        .iter()
        .enumerate()
        .map(|(a, p)| u32::from(*p) << a)
        .sum();
    let (green, brown) = (&optics.green, &optics.brown);
    LbStepParams {
        nx: dims.nx as u32,
        ny: dims.ny as u32,
        nz: dims.nz as u32,
        site_count: dims.sites() as u32,
        periodic_mask,
        reemit: u32::from(config.mode == AbsorptionMode::Reemit),
        check: 0,
        grid_x_workgroups,
        per_direction: u32::from(config.extinction == Extinction::PerDirection),
        ground_albedo,
        ground_in_offset: 0,
        ground_out_offset: 0,
        inflow,
        sigma_a: [green.sigma_a as f32, brown.sigma_a as f32, 0.0, 0.0],
        sigma_s: [green.sigma_s as f32, brown.sigma_s as f32, 0.0, 0.0],
        ground_weight,
    }
}

impl GpuLbSolver {
    /// Packs validated inputs, builds (or reuses) their step module, allocates the buffers and
    /// binds them.
    pub(super) fn prepare(
        &self,
        ctx: &GpuContext,
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
    ) -> Result<Prepared<'_>> {
        let packed = Packed::new(ctx, self.split, medium, optics, sources, config);
        let pipelines = self.step_pipelines(ctx, packed.variant)?;
        let (a, step_groups, ground_groups, reduce_group) =
            ctx.checked("allocating LB buffers", || {
                let a = self.allocate(ctx, &packed);
                let step_groups = [0usize, 1]
                    .map(|src| [0usize, 1].map(|check| self.step_group(ctx, &a, src, check)));
                let ground_groups = [0usize, 1]
                    .map(|src| self.ground.bind(ctx, &[&a.ground_params[src], &a.ground]));
                let reduce_group = self
                    .reduce
                    .bind(ctx, &[&a.reduce_params, &a.partials, &a.total]);
                (a, step_groups, ground_groups, reduce_group)
            })?;
        Ok(Prepared {
            solver: self,
            pipelines,
            packed,
            step_groups,
            ground_groups,
            reduce_group,
            phi: a.phi,
            total: a.total,
            staging: a.staging,
        })
    }

    /// Every buffer of a solve, initialised from `packed` or zeroed.
    fn allocate(&self, ctx: &GpuContext, packed: &Packed) -> Allocated {
        let none = wgpu::BufferUsages::empty();
        let copy_src = wgpu::BufferUsages::COPY_SRC;
        let columns = u64::from(packed.columns);
        let populations = [0, 1].map(|copy| {
            (0..self.split.buffer_count())
                .map(|b| {
                    let size = plane_bytes(packed.site_count) * self.split.planes_in(b) as u64;
                    let label = format!("lb populations {copy}.{b}");
                    buffers::storage_zeroed(ctx, &label, size, none)
                })
                .collect()
        });
        let partial_count = u64::from(packed.reduce_params.partial_count);
        Allocated {
            step_params: packed
                .step_params
                .map(|by_check| by_check.map(|p| buffers::uniform_init(ctx, "lb params", &p))),
            kernels: buffers::uniform_init(ctx, "lb kernels", &packed.kernels),
            density: buffers::storage_init(ctx, "lb density", &packed.density, none),
            phi: buffers::storage_zeroed(ctx, "lb phi", packed.site_count * 4, copy_src),
            partials: buffers::storage_zeroed(ctx, "lb partials", partial_count * 8, none),
            ground: buffers::storage_zeroed(ctx, "lb ground", (2 * columns + 2) * 4, none),
            ground_params: packed
                .ground_params
                .map(|p| buffers::uniform_init(ctx, "lb ground params", &p)),
            total: buffers::storage_zeroed(ctx, "lb total", 8, copy_src),
            reduce_params: buffers::uniform_init(ctx, "lb reduce params", &packed.reduce_params),
            populations,
            staging: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("lb total staging"),
                size: 8,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
        }
    }

    /// The step's bind group reading copy `src` and writing the other, with the parameters of a
    /// checked (`check` = 1) or unchecked step.
    fn step_group(
        &self,
        ctx: &GpuContext,
        a: &Allocated,
        src: usize,
        check: usize,
    ) -> wgpu::BindGroup {
        let fixed = [
            &a.step_params[src][check],
            &a.kernels,
            &a.density,
            &a.phi,
            &a.partials,
            &a.ground,
        ];
        let mut entries: Vec<wgpu::BindGroupEntry<'_>> = fixed
            .iter()
            .enumerate()
            .map(|(binding, buffer)| wgpu::BindGroupEntry {
                binding: binding as u32,
                resource: buffer.as_entire_binding(),
            })
            .collect();
        let buffer_count = self.split.buffer_count();
        for b in 0..buffer_count {
            entries.push(wgpu::BindGroupEntry {
                binding: step::FIRST_POPULATION_BINDING + b,
                resource: a.populations[src][b as usize].as_entire_binding(),
            });
            entries.push(wgpu::BindGroupEntry {
                binding: step::FIRST_POPULATION_BINDING + buffer_count + b,
                resource: a.populations[1 - src][b as usize].as_entire_binding(),
            });
        }
        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("lb step"),
            layout: self.step_layout(),
            entries: &entries,
        })
    }
}
