//! Binds the lattice-Boltzmann passes (`sylva_shaders::lb`): uploads one species' medium
//! (green and brown site densities), iterates the D3Q19 step on the device until the relative
//! change of φ per step falls below the tolerance (LB-SPEC §4.6), and reads φ back.
//!
//! It takes the CPU reference's own inputs (`sylva_core::lb::{Medium, ChannelOptics, Sources,
//! SolverConfig}`) and runs the same step as `sylva_core::lb::Solver`: the same arrivals,
//! collision, rest slot, per-direction extinction, ground bounce, start (transport sweeps in sink
//! mode with open faces, `lb_march_*_main`; else the uncollided field) and φ = Σ_{m≥1} |e_m| f_m,
//! one channel per call, with the populations on the device only.
//! Differences, each refused or stated rather than approximated:
//! - volume sources are refused ([`GpuError::Input`]);
//! - convergence uses the relative change of φ only (the CPU also checks the energy balance);
//!   the sweeps stop on the relative change of φ per sweep (the CPU: of the arrivals).
//!
//! The 19 direction planes are spread over as many storage buffers as the binding limit needs.
//! [`GpuChannelSolver`] plugs the solver into a species solve (sky and sun basis, every channel).

use std::collections::HashMap;
use std::sync::Mutex;

use sylva_core::lb::lattice;
use sylva_core::lb::optics::ScatterKernel;
use sylva_core::lb::species::{subtract_clamped, ChannelSolver, LbError};
use sylva_core::lb::{
    AbsorptionMode, ChannelOptics, EnergyBalance, Extinction, Medium, SolveReport, Solver,
    SolverConfig, Sources,
};
use sylva_shaders::lb::{
    self as kernel, LbGroundParams, LbReduceParams, LbScatterKernels, LbStepParams, PlaneSplit,
    ScatterKind, StepVariant,
};

use super::buffers::{self, layout_entry, STORAGE_RO, STORAGE_RW, UNIFORM};
use super::{dispatch_grid, GpuContext, GpuError, Result};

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

/// The shader's kernel kind for a material, and its dense matrix when it has one.
fn scatter_kind(
    params: &sylva_core::lb::ScatterParams,
) -> (ScatterKind, Option<Box<[[f64; 18]; 18]>>) {
    match ScatterKernel::new(params) {
        ScatterKernel::None => (ScatterKind::None, None),
        ScatterKernel::Isotropic => (ScatterKind::Isotropic, None),
        ScatterKernel::BounceBack => (ScatterKind::BounceBack, None),
        ScatterKernel::Forward => (ScatterKind::Forward, None),
        ScatterKernel::Dense(k) => (ScatterKind::Dense, Some(k)),
    }
}

/// The compiled LB passes for one plane split.
pub struct GpuLbSolver {
    split: PlaneSplit,
    step_layout: wgpu::BindGroupLayout,
    /// The step module's pipelines per (green, brown) kernel pair, built on first use.
    step_pipelines: Mutex<HashMap<StepVariant, StepPipelines>>,
    reduce_layout: wgpu::BindGroupLayout,
    reduce_pipeline: wgpu::ComputePipeline,
    ground_layout: wgpu::BindGroupLayout,
    ground_pipeline: wgpu::ComputePipeline,
}

/// The entry points of one generated step module.
#[derive(Clone)]
struct StepPipelines {
    step: wgpu::ComputePipeline,
    warm: wgpu::ComputePipeline,
    march_down: wgpu::ComputePipeline,
    march_up: wgpu::ComputePipeline,
    bottom: wgpu::ComputePipeline,
}

/// `W_m / |e_m| / c_up` for upward directions m, with c_up = Σ_{e_z > 0} W_m e_z / |e_m|: the
/// lattice Lambertian distribution of the CPU solver's ground re-emission.
fn ground_weights() -> [f32; 20] {
    let up = |m: usize| lattice::E[m][2] > 0;
    let norm: f64 = (1..lattice::Q)
        .filter(|&m| up(m))
        .map(|m| lattice::W[m] * f64::from(lattice::E[m][2]) / lattice::length(m))
        .sum();
    let mut w = [0.0; 20];
    for m in (1..lattice::Q).filter(|&m| up(m)) {
        w[m] = (lattice::W[m] / lattice::length(m) / norm) as f32;
    }
    w
}

/// Bytes of one direction plane.
fn plane_bytes(site_count: u64) -> u64 {
    site_count * 4
}

impl GpuLbSolver {
    /// Prepares the passes for lattices of up to `max_site_count` sites. `max_planes_per_buffer`
    /// caps the planes per buffer below what the device allows (tests use it to exercise splits).
    pub fn new(
        ctx: &GpuContext,
        max_site_count: u64,
        max_planes_per_buffer: Option<u32>,
    ) -> Result<Self> {
        let binding_limit = ctx
            .limits
            .max_storage_buffer_binding_size
            .min(ctx.limits.max_buffer_size);
        let fit = (binding_limit / plane_bytes(max_site_count).max(4)).min(19) as u32;
        let planes_per_buffer = fit.min(max_planes_per_buffer.unwrap_or(19).max(1));
        if planes_per_buffer == 0 {
            return Err(GpuError::Limits(format!(
                "an LB direction plane of {max_site_count} sites ({} MiB) exceeds the {} MiB \
                 storage-binding limit of {}",
                plane_bytes(max_site_count) >> 20,
                binding_limit >> 20,
                ctx.adapter.name
            )));
        }
        let split = PlaneSplit { planes_per_buffer };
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
            entries.push(layout_entry(
                kernel::FIRST_POPULATION_BINDING + b,
                STORAGE_RO,
            ));
            entries.push(layout_entry(
                kernel::FIRST_POPULATION_BINDING + buffers + b,
                STORAGE_RW,
            ));
        }
        let step_layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("lb step"),
                entries: &entries,
            });
        let reduce_layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("lb reduce"),
                entries: &[
                    layout_entry(0, UNIFORM),
                    layout_entry(1, STORAGE_RO),
                    layout_entry(2, STORAGE_RW),
                ],
            });
        let reduce_pipeline = buffers::compute_pipeline(
            ctx,
            "lb reduce",
            kernel::REDUCE_SOURCE,
            kernel::REDUCE_ENTRY_POINT,
            &[&reduce_layout],
        )?;
        let ground_layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("lb ground"),
                entries: &[layout_entry(0, UNIFORM), layout_entry(1, STORAGE_RW)],
            });
        let ground_pipeline = buffers::compute_pipeline(
            ctx,
            "lb ground",
            kernel::GROUND_SOURCE,
            kernel::GROUND_ENTRY_POINT,
            &[&ground_layout],
        )?;
        Ok(Self {
            split,
            step_layout,
            step_pipelines: Mutex::new(HashMap::new()),
            reduce_layout,
            reduce_pipeline,
            ground_layout,
            ground_pipeline,
        })
    }

    /// How the direction planes are spread over buffers.
    pub fn split(&self) -> PlaneSplit {
        self.split
    }

    fn step_pipeline(&self, ctx: &GpuContext, variant: StepVariant) -> Result<StepPipelines> {
        let mut cache = self
            .step_pipelines
            .lock()
            .map_err(|_| GpuError::Input("LB pipeline cache poisoned by a panic".into()))?;
        if let Some(p) = cache.get(&variant) {
            return Ok(p.clone());
        }
        let source = kernel::step_source(variant);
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
            step: build("step", kernel::STEP_ENTRY_POINT)?,
            warm: build("warm start", kernel::WARM_ENTRY_POINT)?,
            march_down: build("march down", kernel::MARCH_DOWN_ENTRY_POINT)?,
            march_up: build("march up", kernel::MARCH_UP_ENTRY_POINT)?,
            bottom: build("bottom flux", kernel::BOTTOM_ENTRY_POINT)?,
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
        medium
            .validate()
            .map_err(|e| GpuError::Input(format!("LB medium: {e}")))?;
        for (name, p) in [("green", &optics.green), ("brown", &optics.brown)] {
            p.validate()
                .map_err(|e| GpuError::Input(format!("LB {name} optics: {e}")))?;
        }
        if !sources.volume.is_empty() {
            return Err(GpuError::Input(
                "the GPU LB solver supports boundary inflow and the ground, not volume sources; \
                 use the CPU backend for this solve"
                    .into(),
            ));
        }
        if !(sources.ground_albedo.is_finite() && (0.0..=1.0).contains(&sources.ground_albedo)) {
            return Err(GpuError::Input(format!(
                "ground albedo {} must be in [0, 1]",
                sources.ground_albedo
            )));
        }
        if sources.inflow.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(GpuError::Input(
                "LB boundary inflow must be finite and ≥ 0".into(),
            ));
        }
        if config.check_interval == 0 {
            return Err(GpuError::Input("LB check interval must be ≥ 1".into()));
        }
        let dims = medium.dims;
        let site_count = dims.sites() as u64;
        let binding_limit = ctx
            .limits
            .max_storage_buffer_binding_size
            .min(ctx.limits.max_buffer_size);
        if plane_bytes(site_count) * self.split.planes_per_buffer as u64 > binding_limit
            || site_count > u32::MAX as u64 / 2
        {
            return Err(GpuError::Limits(format!(
                "LB lattice {}x{}x{} is larger than this solver was prepared for",
                dims.nx, dims.ny, dims.nz
            )));
        }
        let n = site_count as u32;
        let workgroups = n.div_ceil(kernel::STEP_WORKGROUP_SIZE);
        let (grid_x, grid_y) =
            dispatch_grid(workgroups, ctx.limits.max_compute_workgroups_per_dimension);
        let partial_count = grid_x * grid_y;

        let has_brown = medium.brown.iter().any(|&b| b > 0.0);
        let mut density = medium.green.clone();
        if has_brown {
            density.extend_from_slice(&medium.brown);
        }
        let mut kernels = LbScatterKernels { k: [0.0; 648] };
        let (green_kind, green_dense) = scatter_kind(&optics.green);
        let (brown_kind, brown_dense) = scatter_kind(&optics.brown);
        for (class, dense) in [green_dense, brown_dense].into_iter().enumerate() {
            if let Some(k) = dense {
                for (i, row) in k.iter().enumerate() {
                    for (j, value) in row.iter().enumerate() {
                        kernels.k[class * 324 + i * 18 + j] = *value as f32;
                    }
                }
            }
        }
        let variant = StepVariant {
            split: self.split,
            green: green_kind,
            brown: has_brown.then_some(brown_kind),
        };
        let pipelines = self.step_pipeline(ctx, variant)?;
        let step_pipeline = &pipelines.step;

        let mut inflow = [0.0f32; 20];
        for (dst, src) in inflow.iter_mut().zip(sources.inflow.iter()) {
            *dst = *src as f32;
        }
        let periodic_mask = config
            .periodic
            .iter()
            .enumerate()
            .map(|(a, p)| u32::from(*p) << a)
            .sum();
        let columns = (dims.nx * dims.ny) as u32;
        // The CPU solver never updates the ground with a periodic z axis.
        let ground_albedo = if config.periodic[2] {
            0.0
        } else {
            sources.ground_albedo as f32
        };
        let ground_weight = ground_weights();
        let step_params = |src: u32, check: bool| LbStepParams {
            nx: dims.nx as u32,
            ny: dims.ny as u32,
            nz: dims.nz as u32,
            site_count: n,
            periodic_mask,
            reemit: u32::from(config.mode == AbsorptionMode::Reemit),
            check: u32::from(check),
            grid_x_workgroups: grid_x,
            per_direction: u32::from(config.extinction == Extinction::PerDirection),
            ground_albedo,
            ground_in_offset: src * columns,
            ground_out_offset: (1 - src) * columns,
            inflow,
            sigma_a: [
                optics.green.sigma_a as f32,
                optics.brown.sigma_a as f32,
                0.0,
                0.0,
            ],
            sigma_s: [
                optics.green.sigma_s as f32,
                optics.brown.sigma_s as f32,
                0.0,
                0.0,
            ],
            ground_weight,
        };

        let no_usage = wgpu::BufferUsages::empty();
        let buffer_count = self.split.buffer_count();
        let resources = ctx.checked("allocating LB buffers", || {
            // params[source copy][check]
            let params = [0u32, 1].map(|src| {
                [false, true].map(|c| buffers::uniform_init(ctx, "lb params", &step_params(src, c)))
            });
            // Two regions of downward flux per bottom column, then their two totals.
            let ground =
                buffers::storage_zeroed(ctx, "lb ground", (2 * columns as u64 + 2) * 4, no_usage);
            let ground_groups = [0u32, 1].map(|src| {
                let p = LbGroundParams {
                    column_count: columns,
                    offset: (1 - src) * columns,
                    total_index: 2 * columns + (1 - src),
                    _pad: 0,
                };
                let uniform = buffers::uniform_init(ctx, "lb ground params", &p);
                ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("lb ground"),
                    layout: &self.ground_layout,
                    entries: &[
                        wgpu::BindGroupEntry {
                            binding: 0,
                            resource: uniform.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 1,
                            resource: ground.as_entire_binding(),
                        },
                    ],
                })
            });
            let kernels_buf = buffers::uniform_init(ctx, "lb kernels", &kernels);
            let density_buf = buffers::storage_init(ctx, "lb density", &density, no_usage);
            let phi = buffers::storage_zeroed(
                ctx,
                "lb phi",
                site_count * 4,
                wgpu::BufferUsages::COPY_SRC,
            );
            let partials =
                buffers::storage_zeroed(ctx, "lb partials", partial_count as u64 * 8, no_usage);
            let total = buffers::storage_zeroed(ctx, "lb total", 8, wgpu::BufferUsages::COPY_SRC);
            let reduce_params = buffers::uniform_init(
                ctx,
                "lb reduce params",
                &LbReduceParams {
                    partial_count,
                    _pad: [0; 3],
                },
            );
            let populations: [Vec<wgpu::Buffer>; 2] = [0, 1].map(|copy| {
                (0..buffer_count)
                    .map(|b| {
                        let size = plane_bytes(site_count) * self.split.planes_in(b) as u64;
                        let label = format!("lb populations {copy}.{b}");
                        buffers::storage_zeroed(ctx, &label, size, no_usage)
                    })
                    .collect()
            });
            // bind_groups[source copy][check]
            let bind_groups = [0usize, 1].map(|src| {
                [0usize, 1].map(|check| {
                    let mut entries = vec![
                        wgpu::BindGroupEntry {
                            binding: 0,
                            resource: params[src][check].as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 1,
                            resource: kernels_buf.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 2,
                            resource: density_buf.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 3,
                            resource: phi.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 4,
                            resource: partials.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 5,
                            resource: ground.as_entire_binding(),
                        },
                    ];
                    for b in 0..buffer_count {
                        entries.push(wgpu::BindGroupEntry {
                            binding: kernel::FIRST_POPULATION_BINDING + b,
                            resource: populations[src][b as usize].as_entire_binding(),
                        });
                        entries.push(wgpu::BindGroupEntry {
                            binding: kernel::FIRST_POPULATION_BINDING + buffer_count + b,
                            resource: populations[1 - src][b as usize].as_entire_binding(),
                        });
                    }
                    ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: Some("lb step"),
                        layout: &self.step_layout,
                        entries: &entries,
                    })
                })
            });
            let reduce_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("lb reduce"),
                layout: &self.reduce_layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: reduce_params.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: partials.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: total.as_entire_binding(),
                    },
                ],
            });
            let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("lb total staging"),
                size: 8,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            (
                bind_groups,
                reduce_group,
                ground_groups,
                phi,
                total,
                staging,
                populations,
            )
        })?;
        let (bind_groups, reduce_group, ground_groups, phi, total, staging, _populations) =
            resources;
        let reduction = Reduction {
            pipeline: &self.reduce_pipeline,
            group: &reduce_group,
            total: &total,
            staging: &staging,
        };

        // The CPU solver's start, under the same conditions: transport sweeps in sink mode
        // (`Solver::sweep_start`), else the uncollided field written into the copy that step 0
        // reads.
        let open_faces = !config.periodic.iter().any(|&p| p);
        let warm = config.warm_start && open_faces && config.max_steps > 0;
        let sweep = warm && config.sweeps_apply();
        if warm && !sweep {
            ctx.checked("LB warm start", || {
                let mut encoder = ctx.device.create_command_encoder(&Default::default());
                {
                    let mut pass = encoder.begin_compute_pass(&Default::default());
                    pass.set_pipeline(&pipelines.warm);
                    pass.set_bind_group(0, &bind_groups[1][0], &[]);
                    pass.dispatch_workgroups(grid_x, grid_y, 1);
                }
                ctx.queue.submit([encoder.finish()]);
            })?;
        }
        let mut sweeps = 0u32;
        while sweep && sweeps < config.max_sweeps {
            let src = (sweeps % 2) as usize;
            let [delta_sum, phi_sum] = run_checked(ctx, "lb sweep", &reduction, |pass| {
                // A checked step: B = C(S(A)), and φ of the arrivals S(A) against the last
                // sweep's.
                pass.set_pipeline(step_pipeline);
                pass.set_bind_group(0, &bind_groups[src][1], &[]);
                pass.dispatch_workgroups(grid_x, grid_y, 1);
                pass.set_bind_group(0, &bind_groups[src][0], &[]);
                pass.set_pipeline(&pipelines.march_down);
                pass.dispatch_workgroups(grid_x, grid_y, 1);
                if ground_albedo > 0.0 {
                    pass.set_pipeline(&pipelines.bottom);
                    pass.dispatch_workgroups(grid_x, grid_y, 1);
                    pass.set_pipeline(&self.ground_pipeline);
                    pass.set_bind_group(0, &ground_groups[src], &[]);
                    pass.dispatch_workgroups(1, 1, 1);
                    pass.set_bind_group(0, &bind_groups[src][0], &[]);
                }
                pass.set_pipeline(&pipelines.march_up);
                pass.dispatch_workgroups(grid_x, grid_y, 1);
            })?;
            sweeps += 1;
            if !(delta_sum.is_finite() && phi_sum.is_finite()) {
                return Err(GpuError::Input(format!(
                    "LB transport sweeps diverged or produced NaN after {sweeps} sweeps"
                )));
            }
            // The CPU stops on the relative change of the arrivals per sweep; φ's is the
            // device's measure of the same.
            if phi_sum <= 0.0 || f64::from(delta_sum / phi_sum) < config.tolerance {
                break;
            }
        }
        let check_every = config.check_interval;
        let mut steps = 0u32;
        let mut relative_change = f32::INFINITY;
        let mut converged = false;
        while steps < config.max_steps {
            let batch = check_every.min(config.max_steps - steps);
            let [delta_sum, phi_sum] = run_checked(ctx, "lb steps", &reduction, |pass| {
                pass.set_pipeline(step_pipeline);
                for s in 0..batch {
                    // Each sweep's step flipped the copies too.
                    let src = ((sweeps + steps + s) % 2) as usize;
                    let check = usize::from(s + 1 == batch);
                    pass.set_bind_group(0, &bind_groups[src][check], &[]);
                    pass.dispatch_workgroups(grid_x, grid_y, 1);
                    if ground_albedo > 0.0 {
                        pass.set_pipeline(&self.ground_pipeline);
                        pass.set_bind_group(0, &ground_groups[src], &[]);
                        pass.dispatch_workgroups(1, 1, 1);
                        pass.set_pipeline(step_pipeline);
                    }
                }
            })?;
            steps += batch;
            if !(delta_sum.is_finite() && phi_sum.is_finite()) {
                return Err(GpuError::Input(format!(
                    "LB iteration diverged or produced NaN after {steps} steps"
                )));
            }
            relative_change = if phi_sum > 0.0 {
                delta_sum / (batch as f32 * phi_sum)
            } else {
                0.0
            };
            if config.tolerance > 0.0 && f64::from(relative_change) < config.tolerance {
                converged = true;
                break;
            }
        }
        let phi = buffers::read_back(ctx, "reading LB phi", &phi, site_count * 4)?;
        Ok(GpuSolveReport {
            phi,
            sweeps,
            steps,
            converged,
            relative_change,
        })
    }
}

/// The residual reduction that ends every checked submission.
struct Reduction<'a> {
    pipeline: &'a wgpu::ComputePipeline,
    group: &'a wgpu::BindGroup,
    total: &'a wgpu::Buffer,
    staging: &'a wgpu::Buffer,
}

/// Records `passes` and the residual reduction in one compute pass, submits them, and returns the
/// reduced (Σ|Δφ|, Σφ) of the checked step among them.
fn run_checked(
    ctx: &GpuContext,
    label: &str,
    reduction: &Reduction<'_>,
    passes: impl FnOnce(&mut wgpu::ComputePass<'_>),
) -> Result<[f32; 2]> {
    let mut encoder = ctx
        .device
        .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
    {
        let mut pass = encoder.begin_compute_pass(&Default::default());
        passes(&mut pass);
        pass.set_pipeline(reduction.pipeline);
        pass.set_bind_group(0, reduction.group, &[]);
        pass.dispatch_workgroups(1, 1, 1);
    }
    encoder.copy_buffer_to_buffer(reduction.total, 0, reduction.staging, 0, 8);
    ctx.queue.submit([encoder.finish()]);
    read_mapped_pair(ctx, reduction.staging)
}

/// Maps an 8-byte staging buffer after the submitted copy into it, and reads two f32s.
fn read_mapped_pair(ctx: &GpuContext, staging: &wgpu::Buffer) -> Result<[f32; 2]> {
    let words: Vec<f32> = buffers::map_staging(ctx, "LB residual", staging, &[8])?
        .pop()
        .unwrap_or_default();
    match words[..] {
        [delta, phi] => Ok([delta, phi]),
        _ => Err(GpuError::Wgpu {
            what: "reading the LB residual".into(),
            message: format!("{} values instead of 2", words.len()),
        }),
    }
}

/// [`GpuLbSolver`] as the [`ChannelSolver`] of a species solve
/// (`LbSpeciesLight::solve_with_solver`): every channel's steps run on the device; the uncollided
/// fluence that the sun-basis solves subtract is the CPU reference's own march
/// (`Solver::uncollided_fluence`: one pass along each inflow direction, no stepping), so both
/// backends subtract the same field. The report's energy balance is not measured on the device
/// (left at zero); `converged` is the relative-change test only.
pub struct GpuChannelSolver<'a> {
    /// The device.
    pub ctx: &'a GpuContext,
    /// Its compiled LB passes, prepared for the largest lattice to be solved.
    pub solver: &'a GpuLbSolver,
}

impl ChannelSolver for GpuChannelSolver<'_> {
    fn solve_channel(
        &self,
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
        subtract_uncollided: bool,
    ) -> std::result::Result<(Vec<f64>, SolveReport), LbError> {
        let report = self
            .solver
            .solve(self.ctx, medium, optics, sources, config)
            .map_err(|e| LbError::Channel {
                solver: format!("GPU ({})", self.ctx.adapter.name),
                message: e.to_string(),
            })?;
        let mut phi: Vec<f64> = report.phi.iter().map(|&v| f64::from(v)).collect();
        if subtract_uncollided {
            let reference = Solver::<f32>::new(medium, optics, sources, config)?;
            subtract_clamped(&mut phi, &reference.uncollided_fluence());
        }
        Ok((
            phi,
            SolveReport {
                steps: report.steps,
                sweeps: report.sweeps,
                converged: report.converged,
                relative_change: f64::from(report.relative_change),
                energy: EnergyBalance::default(),
            },
        ))
    }
}
