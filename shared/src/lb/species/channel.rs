//! The seam where channel solvers plug in: one colour channel of one source to steady state,
//! on the CPU reference or any other implementation (the worker's GPU solver).

use super::LbError;
use crate::lb::solver::{ChannelOptics, Medium, SolveReport, Solver, SolverConfig, Sources};

/// Solves one colour channel of one source to steady state: what a species solve runs
/// 3 × (1 + basis) times. Implementations must step the same model as [`Solver`] (lb-model §2,
/// §4) and return φ = Σ_{m≥1} |e_m| f_m per site ([`Dims::index`] order).
pub trait ChannelSolver {
    /// φ and the solve's report for `medium` lit by `sources`. With `subtract_uncollided` the
    /// uncollided fluence of the boundary inflow ([`Solver::uncollided_fluence`]) is subtracted
    /// and the result clamped at 0 (the sun basis: the renderer adds the direct beam itself).
    fn solve_channel(
        &self,
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
        subtract_uncollided: bool,
    ) -> Result<(Vec<f64>, SolveReport), LbError>;
}

/// The CPU reference: [`Solver`] in f32, run to steady state (relative change and energy
/// balance, lb-model §4.6).
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuChannelSolver;

impl ChannelSolver for CpuChannelSolver {
    fn solve_channel(
        &self,
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
        subtract_uncollided: bool,
    ) -> Result<(Vec<f64>, SolveReport), LbError> {
        let mut solver = Solver::<f32>::new(medium, optics, sources, config)?;
        let report = solver.run();
        let mut phi = solver.phi().to_vec();
        if subtract_uncollided {
            subtract_clamped(&mut phi, &solver.uncollided_fluence());
        }
        Ok((phi, report))
    }
}

/// `phi ← max(phi − uncollided, 0)` per site.
pub fn subtract_clamped(phi: &mut [f64], uncollided: &[f64]) {
    debug_assert_eq!(phi.len(), uncollided.len());
    for (p, u) in phi.iter_mut().zip(uncollided) {
        *p = (*p - u).max(0.0);
    }
}

/// One channel solve of a species.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ChannelSolve {
    /// `sky` or `sun e<m>`.
    pub source: String,
    /// 0, 1, 2 for R, G, B.
    pub channel: usize,
    /// Steps, residuals, energy.
    pub report: SolveReport,
    /// Wall time, seconds.
    pub wall_s: f64,
}
