//! Binds the lattice-Boltzmann passes (`sylva_shaders::lb`): uploads one species' site densities
//! and classes, iterates the D3Q19 step on the device until the relative change of φ per step
//! falls below the tolerance (LB-SPEC §4.6), and reads φ = Σ_{m≥1} f_m back (§6).
//!
//! One channel (R, G or B) is solved per call; the populations live on the device only. The
//! 19 direction planes are spread over as many storage buffers as the binding limit requires.

use sylva_shaders::lb::{
    self as kernel, LbReduceParams, LbScatterKernels, LbStepParams, PlaneSplit, DIRECTIONS,
};

use super::buffers::{self, layout_entry, STORAGE_RO, STORAGE_RW, UNIFORM};
use super::{dispatch_grid, GpuContext, GpuError, Result};

/// The lattice geometry of one species: densities and green/brown classes per site.
#[derive(Clone, Copy, Debug)]
pub struct LbGrid<'a> {
    /// Sites along x, y, z.
    pub size: [u32; 3],
    /// Site density d ∈ [0, 1], index `x + nx·(y + ny·z)`.
    pub density: &'a [f32],
    /// True where the site is "brown" (bark: back-scattering only), same indexing.
    pub brown: &'a [bool],
}

/// The optics of one colour channel, per class (index 0 green, 1 brown).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LbChannelOptics {
    /// Absorption probability per step at d = 1.
    pub sigma_a: [f32; 2],
    /// Scattering probability per step at d = 1.
    pub sigma_s: [f32; 2],
    /// Henyey–Greenstein asymmetry g ∈ [−1, 1] (−1: bounce-back, +1: no deflection).
    pub g: [f32; 2],
}

/// How the iteration runs.
#[derive(Clone, Debug, PartialEq)]
pub struct LbRunConfig {
    /// True for `Reemit` (absorbed density re-emitted isotropically next step), false for `Sink`.
    pub reemit: bool,
    /// Inflow f_m written into each direction's inflow set B_m (sun and sky, LB-SPEC §4).
    pub inflow: [f32; 19],
    /// Faces along x, y, z that wrap around (slab tests) instead of taking inflow.
    pub periodic: [bool; 3],
    /// Iteration cap.
    pub max_steps: u32,
    /// Steps between residual checks (k of LB-SPEC §4.6); the last step is always a check.
    pub check_every_steps: u32,
    /// Stop when ‖φ_t − φ_{t−k}‖₁ / (k ‖φ_t‖₁) falls below this; 0 runs exactly `max_steps`.
    pub tolerance_per_step: f32,
}

/// The result of one channel's solve.
#[derive(Clone, Debug, PartialEq)]
pub struct LbSolution {
    /// φ per site after the last step.
    pub phi: Vec<f32>,
    /// Steps run.
    pub steps: u32,
    /// The last measured relative change of φ per step.
    pub residual_per_step: f32,
}

/// HG scattering kernel K_ij = w_i p̂_ij(g) for i, j = 1..18 (LB-SPEC §2.4), row i = outgoing,
/// with the exact limits at g = ±1. Σ_i K_ij = 1 for every j.
pub fn scatter_kernel(g: f64) -> [[f64; 18]; 18] {
    let unit = |m: usize| {
        let e = DIRECTIONS[m].map(f64::from);
        let len = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
        e.map(|c| c / len)
    };
    let mut k = [[0.0; 18]; 18];
    let opposite = |m: usize| if m % 2 == 1 { m + 1 } else { m - 1 };
    if g <= -1.0 {
        for j in 1..19 {
            k[opposite(j) - 1][j - 1] = 1.0;
        }
        return k;
    }
    if g >= 1.0 {
        for (j, row) in k.iter_mut().enumerate() {
            row[j] = 1.0;
        }
        return k;
    }
    for j in 1..19 {
        let nj = unit(j);
        let p: Vec<f64> = (1..19)
            .map(|i| {
                let ni = unit(i);
                let cos = ni[0] * nj[0] + ni[1] * nj[1] + ni[2] * nj[2];
                (1.0 - g * g) / (1.0 - 2.0 * g * cos + g * g).powf(1.5)
            })
            .collect();
        let norm: f64 = (1..19).map(|i| kernel::weight(i) * p[i - 1]).sum();
        for i in 1..19 {
            k[i - 1][j - 1] = kernel::weight(i) * p[i - 1] / norm;
        }
    }
    k
}

/// The compiled LB passes for one plane split.
pub struct GpuLbSolver {
    split: PlaneSplit,
    step_layout: wgpu::BindGroupLayout,
    step_pipeline: wgpu::ComputePipeline,
    reduce_layout: wgpu::BindGroupLayout,
    reduce_pipeline: wgpu::ComputePipeline,
}

/// Bytes of one direction plane.
fn plane_bytes(site_count: u64) -> u64 {
    site_count * 4
}

impl GpuLbSolver {
    /// Builds the passes for lattices of up to `max_site_count` sites. `max_planes_per_buffer`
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
        let planes_per_buffer = fit.min(max_planes_per_buffer.unwrap_or(19));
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
        let storage_needed = 3 + 2 * buffers;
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
        let source = kernel::step_source(split);
        let step_pipeline = buffers::compute_pipeline(
            ctx,
            "lb step",
            &source,
            kernel::STEP_ENTRY_POINT,
            &[&step_layout],
        )?;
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
        Ok(Self {
            split,
            step_layout,
            step_pipeline,
            reduce_layout,
            reduce_pipeline,
        })
    }

    /// How the direction planes are spread over buffers.
    pub fn split(&self) -> PlaneSplit {
        self.split
    }

    /// Solves one channel on `grid` and returns φ.
    pub fn solve(
        &self,
        ctx: &GpuContext,
        grid: &LbGrid<'_>,
        optics: &LbChannelOptics,
        config: &LbRunConfig,
    ) -> Result<LbSolution> {
        let [nx, ny, nz] = grid.size;
        let site_count = nx as u64 * ny as u64 * nz as u64;
        if site_count == 0
            || grid.density.len() as u64 != site_count
            || grid.brown.len() as u64 != site_count
        {
            return Err(GpuError::Input(format!(
                "LB grid {nx}x{ny}x{nz} with {} densities and {} classes",
                grid.density.len(),
                grid.brown.len()
            )));
        }
        if let Some(bad) = grid.density.iter().find(|d| !(0.0..=1.0).contains(*d)) {
            return Err(GpuError::Input(format!(
                "LB site density {bad} outside [0, 1]"
            )));
        }
        let planes_per_buffer = self.split.planes_per_buffer as u64;
        if plane_bytes(site_count) * planes_per_buffer
            > ctx
                .limits
                .max_storage_buffer_binding_size
                .min(ctx.limits.max_buffer_size)
        {
            return Err(GpuError::Limits(format!(
                "LB grid {nx}x{ny}x{nz} is larger than this solver was built for"
            )));
        }
        let n = site_count as u32;
        let workgroups = n.div_ceil(kernel::STEP_WORKGROUP_SIZE);
        let (grid_x, grid_y) =
            dispatch_grid(workgroups, ctx.limits.max_compute_workgroups_per_dimension);
        let partial_count = grid_x * grid_y;

        let mut geometry: Vec<u32> = grid.density.iter().map(|d| d.to_bits()).collect();
        let mut bits = vec![0u32; site_count.div_ceil(32) as usize];
        for (i, _) in grid.brown.iter().enumerate().filter(|(_, b)| **b) {
            bits[i / 32] |= 1 << (i % 32);
        }
        geometry.extend_from_slice(&bits);

        let mut kernels = LbScatterKernels { k: [0.0; 648] };
        for (class, g) in optics.g.iter().enumerate() {
            let k = scatter_kernel(f64::from(*g));
            for (i, row) in k.iter().enumerate() {
                for (j, value) in row.iter().enumerate() {
                    kernels.k[class * 324 + i * 18 + j] = *value as f32;
                }
            }
        }
        let mut inflow = [0.0; 20];
        inflow[..19].copy_from_slice(&config.inflow);
        let periodic_mask = config
            .periodic
            .iter()
            .enumerate()
            .map(|(a, p)| u32::from(*p) << a)
            .sum();
        let step_params = |check: bool| LbStepParams {
            nx,
            ny,
            nz,
            site_count: n,
            periodic_mask,
            reemit: u32::from(config.reemit),
            check: u32::from(check),
            grid_x_workgroups: grid_x,
            inflow,
            sigma_a: [optics.sigma_a[0], optics.sigma_a[1], 0.0, 0.0],
            sigma_s: [optics.sigma_s[0], optics.sigma_s[1], 0.0, 0.0],
        };

        let usage_none = wgpu::BufferUsages::empty();
        let resources = ctx.checked("allocating LB buffers", || {
            let params =
                [false, true].map(|c| buffers::uniform_init(ctx, "lb params", &step_params(c)));
            let kernels_buf = buffers::uniform_init(ctx, "lb kernels", &kernels);
            let geometry_buf = buffers::storage_init(ctx, "lb geometry", &geometry, usage_none);
            let phi = buffers::storage_zeroed(
                ctx,
                "lb phi",
                site_count * 4,
                wgpu::BufferUsages::COPY_SRC,
            );
            let partials =
                buffers::storage_zeroed(ctx, "lb partials", partial_count as u64 * 8, usage_none);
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
                (0..self.split.buffer_count())
                    .map(|b| {
                        let size = plane_bytes(site_count) * self.split.planes_in(b) as u64;
                        buffers::storage_zeroed(
                            ctx,
                            &format!("lb populations {copy}.{b}"),
                            size,
                            usage_none,
                        )
                    })
                    .collect()
            });
            // bind_groups[source copy][check]
            let bind_groups = [0usize, 1].map(|src| {
                [0usize, 1].map(|check| {
                    let mut entries = vec![
                        wgpu::BindGroupEntry {
                            binding: 0,
                            resource: params[check].as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 1,
                            resource: kernels_buf.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 2,
                            resource: geometry_buf.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 3,
                            resource: phi.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 4,
                            resource: partials.as_entire_binding(),
                        },
                    ];
                    let count = self.split.buffer_count();
                    for b in 0..count {
                        entries.push(wgpu::BindGroupEntry {
                            binding: kernel::FIRST_POPULATION_BINDING + b,
                            resource: populations[src][b as usize].as_entire_binding(),
                        });
                        entries.push(wgpu::BindGroupEntry {
                            binding: kernel::FIRST_POPULATION_BINDING + count + b,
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
                phi,
                total,
                staging,
                populations,
                params,
            )
        })?;
        let (bind_groups, reduce_group, phi, total, staging, _populations, _params) = resources;

        let check_every = config.check_every_steps.max(1);
        let mut steps = 0u32;
        let mut residual = f32::INFINITY;
        while steps < config.max_steps {
            let batch = check_every.min(config.max_steps - steps);
            let mut encoder = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("lb steps"),
                });
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                pass.set_pipeline(&self.step_pipeline);
                for s in 0..batch {
                    let src = ((steps + s) % 2) as usize;
                    let check = usize::from(s + 1 == batch);
                    pass.set_bind_group(0, &bind_groups[src][check], &[]);
                    pass.dispatch_workgroups(grid_x, grid_y, 1);
                }
                pass.set_pipeline(&self.reduce_pipeline);
                pass.set_bind_group(0, &reduce_group, &[]);
                pass.dispatch_workgroups(1, 1, 1);
            }
            encoder.copy_buffer_to_buffer(&total, 0, &staging, 0, 8);
            ctx.queue.submit([encoder.finish()]);
            let (tx, rx) = std::sync::mpsc::channel();
            staging.map_async(wgpu::MapMode::Read, .., move |r| {
                // The receiver is alive until after the poll below.
                let _ = tx.send(r);
            });
            ctx.wait("running LB steps")?;
            rx.recv()
                .map_err(|e| GpuError::Poll {
                    what: "LB residual".into(),
                    message: e.to_string(),
                })?
                .map_err(|e| GpuError::Wgpu {
                    what: "mapping LB residual".into(),
                    message: e.to_string(),
                })?;
            let [delta_sum, phi_sum]: [f32; 2] = {
                let view = staging.get_mapped_range(..).map_err(|e| GpuError::Wgpu {
                    what: "viewing LB residual".into(),
                    message: e.to_string(),
                })?;
                bytemuck::pod_read_unaligned(&view[..8])
            };
            staging.unmap();
            steps += batch;
            residual = if phi_sum > 0.0 {
                delta_sum / (batch as f32 * phi_sum)
            } else if delta_sum == 0.0 {
                0.0
            } else {
                f32::INFINITY
            };
            if !residual.is_finite() && phi_sum.is_nan() {
                return Err(GpuError::Input("LB iteration produced NaN".into()));
            }
            if config.tolerance_per_step > 0.0 && residual < config.tolerance_per_step {
                break;
            }
        }
        let phi = buffers::read_back(ctx, "reading LB phi", &phi, site_count * 4)?;
        Ok(LbSolution {
            phi,
            steps,
            residual_per_step: residual,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scatter_kernel_columns_sum_to_one_and_limits_are_exact() {
        for g in [-1.0, -0.826, -0.5, 0.0, 0.2, 0.5, 0.9, 1.0] {
            let k = scatter_kernel(g);
            for j in 0..18 {
                let column: f64 = k.iter().map(|row| row[j]).sum();
                assert!((column - 1.0).abs() < 1e-13, "g={g} column {j}: {column}");
            }
        }
        // g = 0 is isotropic: K_ij = w_i.
        let k = scatter_kernel(0.0);
        assert!((k[0][7] - 1.0 / 12.0).abs() < 1e-15 && (k[7][0] - 1.0 / 24.0).abs() < 1e-15);
        // g = -1 is bounce-back into the opposite direction.
        assert_eq!(scatter_kernel(-1.0)[1][0], 1.0);
        // LB-SPEC §2.4: N_axis(0.5) = 1.14499 means w_j p̂_jj... check via p̂ = K / w.
        let k = scatter_kernel(0.5);
        let p_hat_forward_axis = k[0][0] / kernel::weight(1);
        let p_forward = (1.0 - 0.25) / (1.0f64 - 1.0 + 0.25).powf(1.5);
        assert!((p_forward / p_hat_forward_axis - 1.14499).abs() < 1e-5);
    }
}
