//! The run stage of a GPU LB solve: the start (uncollided warm start or transport sweeps), the
//! batches of steps that each end in a residual check, and the read-back of φ.

use sylva_core::lb::SolverConfig;

use super::prepare::Prepared;
use super::solver::GpuSolveReport;
use crate::buffers;
use crate::context::{GpuContext, GpuError, Result};

/// Where the steps stopped.
struct Steps {
    steps: u32,
    converged: bool,
    relative_change: f32,
}

impl Prepared<'_> {
    /// Starts as the CPU solver does, steps to convergence or the step cap, and reads φ back.
    pub(super) fn run(&self, ctx: &GpuContext, config: &SolverConfig) -> Result<GpuSolveReport> {
        // The CPU solver's start, under the same conditions: transport sweeps in sink mode
        // (`Solver::sweep_start`), else the uncollided field written into the copy that step 0
        // reads.
        let open_faces = !config.periodic.iter().any(|&p| p);
        let warm = config.warm_start && open_faces && config.max_steps > 0;
        let sweep = warm && config.sweeps_apply();
        if warm && !sweep {
            self.warm_start(ctx)?;
        }
        let sweeps = if sweep { self.sweeps(ctx, config)? } else { 0 };
        let Steps {
            steps,
            converged,
            relative_change,
        } = self.steps(ctx, config, sweeps)?;
        let site_count = self.packed.site_count;
        let phi = buffers::read_back(ctx, "reading LB phi", &self.phi, site_count * 4)?;
        Ok(GpuSolveReport {
            phi,
            sweeps,
            steps,
            converged,
            relative_change,
        })
    }

    /// The uncollided field, written into the copy that step 0 reads.
    fn warm_start(&self, ctx: &GpuContext) -> Result<()> {
        let (grid_x, grid_y) = self.packed.grid;
        ctx.checked("LB warm start", || {
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                pass.set_pipeline(&self.pipelines.warm);
                pass.set_bind_group(0, &self.step_groups[1][0], &[]);
                pass.dispatch_workgroups(grid_x, grid_y, 1);
            }
            ctx.queue.submit([encoder.finish()]);
        })
    }

    /// Transport sweeps until the relative change of φ per sweep is below the tolerance or
    /// `config.max_sweeps`; returns the sweeps run.
    fn sweeps(&self, ctx: &GpuContext, config: &SolverConfig) -> Result<u32> {
        let (grid_x, grid_y) = self.packed.grid;
        let ground = self.packed.ground_albedo > 0.0;
        let mut sweeps = 0u32;
        while sweeps < config.max_sweeps {
            let src = (sweeps % 2) as usize;
            let [delta_sum, phi_sum] = self.checked(ctx, "lb sweep", |pass| {
                // A checked step: B = C(S(A)), and φ of the arrivals S(A) against the last
                // sweep's.
                pass.set_pipeline(&self.pipelines.step);
                pass.set_bind_group(0, &self.step_groups[src][1], &[]);
                pass.dispatch_workgroups(grid_x, grid_y, 1);
                pass.set_bind_group(0, &self.step_groups[src][0], &[]);
                pass.set_pipeline(&self.pipelines.march_down);
                pass.dispatch_workgroups(grid_x, grid_y, 1);
                if ground {
                    pass.set_pipeline(&self.pipelines.bottom);
                    pass.dispatch_workgroups(grid_x, grid_y, 1);
                    pass.set_pipeline(&self.solver.ground.pipeline);
                    pass.set_bind_group(0, &self.ground_groups[src], &[]);
                    pass.dispatch_workgroups(1, 1, 1);
                    pass.set_bind_group(0, &self.step_groups[src][0], &[]);
                }
                pass.set_pipeline(&self.pipelines.march_up);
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
        Ok(sweeps)
    }

    /// Batches of `config.check_interval` steps after `sweeps` sweeps, each batch ending in a
    /// checked step, until the relative change per step is below the tolerance or
    /// `config.max_steps`.
    fn steps(&self, ctx: &GpuContext, config: &SolverConfig, sweeps: u32) -> Result<Steps> {
        let (grid_x, grid_y) = self.packed.grid;
        let ground = self.packed.ground_albedo > 0.0;
        let mut done = Steps {
            steps: 0,
            converged: false,
            relative_change: f32::INFINITY,
        };
        while done.steps < config.max_steps {
            let steps = done.steps;
            let batch = config.check_interval.min(config.max_steps - steps);
            let [delta_sum, phi_sum] = self.checked(ctx, "lb steps", |pass| {
                pass.set_pipeline(&self.pipelines.step);
                for s in 0..batch {
                    // Each sweep's step flipped the copies too.
                    let src = ((sweeps + steps + s) % 2) as usize;
                    let check = usize::from(s + 1 == batch);
                    pass.set_bind_group(0, &self.step_groups[src][check], &[]);
                    pass.dispatch_workgroups(grid_x, grid_y, 1);
                    if ground {
                        pass.set_pipeline(&self.solver.ground.pipeline);
                        pass.set_bind_group(0, &self.ground_groups[src], &[]);
                        pass.dispatch_workgroups(1, 1, 1);
                        pass.set_pipeline(&self.pipelines.step);
                    }
                }
            })?;
            done.steps += batch;
            if !(delta_sum.is_finite() && phi_sum.is_finite()) {
                return Err(GpuError::Input(format!(
                    "LB iteration diverged or produced NaN after {} steps",
                    done.steps
                )));
            }
            done.relative_change = if phi_sum > 0.0 {
                delta_sum / (batch as f32 * phi_sum)
            } else {
                0.0
            };
            if config.tolerance > 0.0 && f64::from(done.relative_change) < config.tolerance {
                done.converged = true;
                break;
            }
        }
        Ok(done)
    }

    /// Records `passes` and the residual reduction in one compute pass, submits them, and
    /// returns the reduced (Σ|Δφ|, Σφ) of the checked step among them.
    fn checked(
        &self,
        ctx: &GpuContext,
        label: &str,
        passes: impl FnOnce(&mut wgpu::ComputePass<'_>),
    ) -> Result<[f32; 2]> {
        let mut encoder = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            passes(&mut pass);
            pass.set_pipeline(&self.solver.reduce.pipeline);
            pass.set_bind_group(0, &self.reduce_group, &[]);
            pass.dispatch_workgroups(1, 1, 1);
        }
        encoder.copy_buffer_to_buffer(&self.total, 0, &self.staging, 0, 8);
        ctx.queue.submit([encoder.finish()]);
        let words: Vec<f32> = buffers::map_staging(ctx, "LB residual", &self.staging, &[8])?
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
}
