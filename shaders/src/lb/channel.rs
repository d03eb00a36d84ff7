//! [`GpuChannelSolver`]: the GPU LB solver as the channel solver of a species solve.

use sylva_core::lb::species::{subtract_clamped, ChannelSolver, LbError};
use sylva_core::lb::{
    ChannelOptics, EnergyBalance, Medium, SolveReport, Solver, SolverConfig, Sources,
};

use super::GpuLbSolver;
use crate::context::GpuContext;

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
