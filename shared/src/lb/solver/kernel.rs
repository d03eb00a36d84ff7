//! The collision kernels of the [`Solver`]: per material the scatter kernel of its direction
//! classes, and the collision of one row of arrivals.

use super::{Real, Solver};
use crate::lb::lattice::{self, Q, W};
use crate::lb::optics::{dense_kernel, AbsorptionMode, ScatterKernel, ScatterParams};

#[derive(Clone, Copy)]
pub(super) struct Material<T> {
    pub(super) sigma_a: T,
    pub(super) sigma_s: T,
    pub(super) sigma_t: T,
}

pub(super) struct DenseKernel<T> {
    pub(super) k: Vec<T>, // 18 × 18 row-major
}

pub(super) enum Kernel<T> {
    None,
    Isotropic,
    BounceBack,
    Forward,
    Dense(DenseKernel<T>),
}

impl<T: Real> Kernel<T> {
    pub(super) fn new(params: &ScatterParams) -> Self {
        match ScatterKernel::new(params) {
            ScatterKernel::None => Self::None,
            ScatterKernel::Isotropic => Self::Isotropic,
            ScatterKernel::BounceBack => Self::BounceBack,
            ScatterKernel::Forward => Self::Forward,
            ScatterKernel::Dense => Self::Dense(DenseKernel {
                k: dense_kernel(params)
                    .iter()
                    .flat_map(|row| row.iter().map(|&v| T::from_f64(v)))
                    .collect(),
            }),
        }
    }
}

impl<T: Real> Solver<T> {
    /// Collision of one row of arrivals `a` into the output plane; only the span `x0..x1` holds
    /// density, the rest of the row streams unchanged. Returns the density absorbed (sink mode).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn collide_row(
        &self,
        site0: usize,
        (x0, x1): (usize, usize),
        a: &[T],
        b: &mut [T],
        absorbed: &mut [T],
        sum_b: &mut [T],
        s0: &mut [T],
        out: &mut [T],
        y: usize,
    ) -> f64 {
        let d = self.dims;
        let nx = d.nx;
        let w = x1 - x0;
        let zero = T::default();
        // post = arrivals, then add the collision terms over the span.
        for m in 0..Q {
            let dst = (m * d.ny + y) * nx;
            out[dst..dst + nx].copy_from_slice(&a[m * nx..(m + 1) * nx]);
        }
        let absorbed = &mut absorbed[..w];
        let sum_b = &mut sum_b[..w];
        let s0 = &mut s0[..w];
        absorbed.fill(zero);
        let span = site0 + x0..site0 + x1;
        let classes: [(&[T], &[T]); 2] = [
            (
                &self.green_axis[span.clone()],
                &self.green_diag[span.clone()],
            ),
            if self.has_brown {
                (
                    &self.brown_axis[span.clone()],
                    &self.brown_diag[span.clone()],
                )
            } else {
                (&[], &[])
            },
        ];
        let arow = |m: usize| &a[m * nx + x0..m * nx + x1];
        let orow = |m: usize| (m * d.ny + y) * nx + x0;
        for (c, (s_axis, s_diag)) in classes.iter().enumerate() {
            if s_axis.is_empty() || s_axis.iter().all(|&v| v == zero) {
                continue;
            }
            let mat = self.materials[c];
            if mat.sigma_t == zero {
                continue;
            }
            // b_j = s_j a_j
            for m in 1..Q {
                let s = if m <= 6 { s_axis } else { s_diag };
                for ((dst, &sv), &av) in b[m * nx..m * nx + w].iter_mut().zip(s.iter()).zip(arow(m))
                {
                    *dst = sv * av;
                }
            }
            // Out-scatter and absorption: post_i -= σ_t b_i; absorbed += σ_a Σ b.
            sum_b.fill(zero);
            for m in 1..Q {
                let o0 = orow(m);
                let bm = &b[m * nx..m * nx + w];
                for ((o, &bv), sb) in out[o0..o0 + w].iter_mut().zip(bm).zip(sum_b.iter_mut()) {
                    *o -= mat.sigma_t * bv;
                    *sb += bv;
                }
            }
            for (ab, &sb) in absorbed.iter_mut().zip(sum_b.iter()) {
                *ab += mat.sigma_a * sb;
            }
            // In-scatter.
            match &self.kernels[c] {
                Kernel::None => {}
                Kernel::Isotropic => {
                    for m in 1..Q {
                        let f = mat.sigma_s * T::from_f64(W[m]);
                        let o0 = orow(m);
                        for (o, &sb) in out[o0..o0 + w].iter_mut().zip(sum_b.iter()) {
                            *o += f * sb;
                        }
                    }
                }
                Kernel::BounceBack | Kernel::Forward => {
                    let bounce = matches!(self.kernels[c], Kernel::BounceBack);
                    for m in 1..Q {
                        let src = if bounce { lattice::OPPOSITE[m] } else { m };
                        let o0 = orow(m);
                        for (o, &bv) in out[o0..o0 + w].iter_mut().zip(&b[src * nx..src * nx + w]) {
                            *o += mat.sigma_s * bv;
                        }
                    }
                }
                Kernel::Dense(k) => {
                    for i in 1..Q {
                        let o0 = orow(i);
                        let o = &mut out[o0..o0 + w];
                        let krow = &k.k[(i - 1) * (Q - 1)..i * (Q - 1)];
                        for j in 1..Q {
                            let kij = krow[j - 1];
                            for (ov, &bv) in o.iter_mut().zip(&b[j * nx..j * nx + w]) {
                                *ov += kij * bv;
                            }
                        }
                    }
                }
            }
        }
        // Rest slot.
        let dst0 = y * nx;
        match self.config.mode {
            AbsorptionMode::Sink => {
                out[dst0..dst0 + nx].fill(zero);
                out[dst0 + x0..dst0 + x1].copy_from_slice(absorbed);
                absorbed.iter().map(|v| v.to_f64()).sum()
            }
            AbsorptionMode::Reemit => {
                // s0 = d_green + d_brown drains f_0 and re-emits it with weights w_i.
                let g = &self.green_axis[span.clone()];
                for (k, sv) in s0.iter_mut().enumerate() {
                    *sv = if self.has_brown {
                        g[k] + self.brown_axis[site0 + x0 + k]
                    } else {
                        g[k]
                    };
                }
                let a0 = arow(0);
                for m in 1..Q {
                    let wm = T::from_f64(W[m]);
                    let o0 = orow(m);
                    for ((o, &sv), &av) in out[o0..o0 + w].iter_mut().zip(s0.iter()).zip(a0) {
                        *o += wm * sv * av;
                    }
                }
                for k in 0..w {
                    out[dst0 + x0 + k] = a0[k] - s0[k] * a0[k] + absorbed[k];
                }
                0.0
            }
        }
    }
}
