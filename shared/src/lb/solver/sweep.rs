//! Transport sweeps: the start [`Solver::run`] uses in `sink` mode with open faces, which brings
//! the populations to the lattice's own steady state in a few passes instead of the 150–200
//! steps that light needs to stream across a crown's box (lb-model §4.5, §11 "a better
//! iteration").
//!
//! The steady state of the step is the fixed point of `f = S(C f) + b(f)`: arrivals f, site
//! operator C = I + Σ_c Ω^c diag(s^c) (the collision of the module docs), streaming S with
//! vacuum faces, boundary inflow b (sky, sun and the ground, which reflects what leaves the
//! z = 0 face). Split C into the part that keeps a population in its own direction, a_m(r) =
//! 1 + Σ_c s^c_m(r)(K^c_mm − σ_t^c), and the in-scatter from the other directions, q_m(r) =
//! Σ_c Σ_{j≠m} K^c_mj s^c_j(r) f_j(r) (plus volume sources). One sweep computes q from the current
//! arrivals and then, per direction m, marches the lattice in the order of e_m so that every site
//! reads a source site already done in this sweep:
//!
//! ```text
//! f_m(r) = post_m(r − e_m)  (or the inflow where r − e_m is outside)
//! post_m(r) = a_m(r) f_m(r) + q_m(r)
//! ```
//!
//! which is streaming along the whole lattice line in one pass (the classic source iteration of
//! discrete-ordinates transport, with the step's own discrete operator). Starting from f = 0 the
//! first sweep is the uncollided field of [`Solver::warm_start_uncollided`] (self-scatter
//! included); each further sweep adds one order of scattering, so the error shrinks by about the
//! scattering ratio σ_s/σ_t per sweep (≈ 0.05–0.25 for leaves). The downward directions are swept
//! first, so the ground reflects the current sweep's downward flux into the upward ones.
//!
//! The fixed point is the step's fixed point exactly (a regular splitting of the same linear
//! system), so the sweeps change where the iteration starts, not where it ends: after them
//! [`Solver::run`] steps as before until both of its criteria hold, which also reports the energy
//! balance of a real step.

use rayon::prelude::*;

use super::{Kernel, Real, Solver};
use crate::lb::lattice::{self, OPPOSITE, Q, W};

/// Per-direction coefficient K_mm − σ_t of each class (green, brown): a_m = 1 + Σ_c s^c_m coef^c_m.
type SelfCoef<T> = [[T; Q]; 2];

/// Per-thread row buffers of the in-scatter pass.
struct QScratch<T> {
    b: Vec<T>,
    sum_b: Vec<T>,
}

/// Per-thread row buffers of the march.
struct MarchScratch<T> {
    f: Vec<T>,
    a: Vec<T>,
}

/// What one direction's march reports: weighted L1 of the arrival change and of the arrivals,
/// and (downward directions) the post-collision plane z = 0 that the ground reflects.
struct MarchStats {
    df_l1: f64,
    f_l1: f64,
    bottom: Option<Vec<f64>>,
}

impl<T: Real> Solver<T> {
    /// Whether [`Self::run`] starts with sweeps ([`super::SolverConfig::sweeps_apply`]).
    pub(super) fn sweeps_apply(&self) -> bool {
        self.config.sweeps_apply()
    }

    /// Runs sweeps from f = 0 until the relative change of the arrivals per sweep,
    /// Σ_m |e_m| ‖Δf_m‖₁ / Σ_m |e_m| ‖f_m‖₁, is below the step tolerance or the sweep cap is
    /// reached. Leaves the post-collision state, the ground and φ as a step would have left them
    /// (φ of the swept arrivals is also the reference of the first convergence check). Returns
    /// the number of sweeps.
    pub(super) fn sweep_start(&mut self) -> u32 {
        debug_assert!(self.sweeps_apply() && self.steps == 0);
        let d = self.dims;
        let area = d.nx * d.ny;
        let parallel = d.sites() >= 16_384;
        let coef = self.self_coefficients();
        // Rows with in-scatter or volume sources, and the x span that holds them.
        let qspan: Vec<(usize, usize)> = (0..d.ny * d.nz)
            .map(|r| {
                if self.source_rows[r] {
                    (0, d.nx)
                } else if self.row_active[r] {
                    let s = self.row_span[r];
                    (s.0 as usize, s.1 as usize)
                } else {
                    (0, 0)
                }
            })
            .collect();
        let mut post = std::mem::take(&mut self.post);
        let mut next = std::mem::take(&mut self.next);
        post.fill(T::default());
        next.fill(T::default());
        let (phase_a, phase_b): (Vec<usize>, Vec<usize>) =
            (1..Q).partition(|&m| lattice::E[m][2] <= 0);
        let mut sweeps = 0;
        while sweeps < self.config.max_sweeps {
            if sweeps > 0 {
                self.in_scatter(&mut post, &next, &qspan, parallel);
            }
            let (mut df, mut fl) = (0.0, 0.0);
            let mut post_dirs: Vec<Vec<&mut [T]>> = (0..Q).map(|_| Vec::new()).collect();
            for (k, chunk) in post.chunks_mut(area).enumerate() {
                post_dirs[k % Q].push(chunk);
            }
            let mut next_dirs: Vec<Vec<&mut [T]>> = (0..Q).map(|_| Vec::new()).collect();
            for (k, chunk) in next.chunks_mut(area).enumerate() {
                next_dirs[k % Q].push(chunk);
            }
            for phase in [&phase_a, &phase_b] {
                let work: Vec<_> = phase
                    .iter()
                    .map(|&m| {
                        (
                            m,
                            std::mem::take(&mut post_dirs[m]),
                            std::mem::take(&mut next_dirs[m]),
                        )
                    })
                    .collect();
                let ctx = &*self;
                let march = |(m, mut p, mut f): (usize, Vec<&mut [T]>, Vec<&mut [T]>)| {
                    ctx.march_direction(m, &mut p, &mut f, &qspan, &coef)
                };
                let stats: Vec<MarchStats> = if parallel {
                    work.into_par_iter().map(march).collect()
                } else {
                    work.into_iter().map(march).collect()
                };
                let mut down: Option<Vec<f64>> = None;
                for s in stats {
                    df += s.df_l1;
                    fl += s.f_l1;
                    if let Some(b) = s.bottom {
                        match &mut down {
                            None => down = Some(b),
                            Some(acc) => acc.iter_mut().zip(&b).for_each(|(a, v)| *a += v),
                        }
                    }
                }
                // After the downward directions: the ground reflects their flux into the
                // upward inflow of this same sweep (what `update_ground` does after a step).
                if let Some(down) = down {
                    if self.ground_albedo > 0.0 {
                        self.set_ground(&down);
                    }
                }
            }
            sweeps += 1;
            if fl == 0.0 || df / fl < self.config.tolerance {
                break;
            }
        }
        // φ of the swept arrivals.
        let mut phi = std::mem::take(&mut self.phi);
        let fill_phi = |(plane, out): (&[T], &mut [f64])| {
            out.fill(0.0);
            for m in 1..Q {
                let l = lattice::length(m);
                for (o, v) in out.iter_mut().zip(&plane[m * area..(m + 1) * area]) {
                    *o += l * v.to_f64();
                }
            }
        };
        if parallel {
            next.par_chunks(Q * area)
                .zip(phi.par_chunks_mut(area))
                .for_each(fill_phi);
        } else {
            next.chunks(Q * area)
                .zip(phi.chunks_mut(area))
                .for_each(fill_phi);
        }
        self.phi_prev.copy_from_slice(&phi);
        self.phi = phi;
        self.post = post;
        self.next = next;
        sweeps
    }

    /// K^c_mm − σ_t^c per class and direction.
    fn self_coefficients(&self) -> SelfCoef<T> {
        let mut coef = [[T::default(); Q]; 2];
        for c in 0..2 {
            let mat = self.materials[c];
            for m in 1..Q {
                let kmm = match &self.kernels[c] {
                    Kernel::None | Kernel::BounceBack => T::default(),
                    Kernel::Isotropic => mat.sigma_s * T::from_f64(W[m]),
                    Kernel::Forward => mat.sigma_s,
                    Kernel::Dense(k) => k.k[(m - 1) * (Q - 1) + (m - 1)],
                };
                coef[c][m] = kmm - mat.sigma_t;
            }
        }
        coef
    }

    /// q from the arrivals `next` into `post`, over each row's span (the rest of `post` is not
    /// read by the march).
    fn in_scatter(&self, post: &mut [T], next: &[T], qspan: &[(usize, usize)], parallel: bool) {
        let d = self.dims;
        let plane = Q * d.nx * d.ny;
        let new = || QScratch {
            b: vec![T::default(); Q * d.nx],
            sum_b: vec![T::default(); d.nx],
        };
        let run = |scratch: &mut QScratch<T>, (z, (q, f)): (usize, (&mut [T], &[T]))| {
            self.in_scatter_plane(z, q, f, qspan, scratch)
        };
        if parallel {
            post.par_chunks_mut(plane)
                .zip(next.par_chunks(plane))
                .enumerate()
                .for_each_init(new, run);
        } else {
            let mut scratch = new();
            post.chunks_mut(plane)
                .zip(next.chunks(plane))
                .enumerate()
                .for_each(|item| run(&mut scratch, item));
        }
    }

    fn in_scatter_plane(
        &self,
        z: usize,
        q: &mut [T],
        f: &[T],
        qspan: &[(usize, usize)],
        scratch: &mut QScratch<T>,
    ) {
        let d = self.dims;
        let nx = d.nx;
        let zero = T::default();
        let QScratch { b, sum_b } = scratch;
        for y in 0..d.ny {
            let row = y + d.ny * z;
            let (q0, q1) = qspan[row];
            if q0 == q1 {
                continue;
            }
            let at = |m: usize| (m * d.ny + y) * nx;
            for m in 1..Q {
                q[at(m) + q0..at(m) + q1].fill(zero);
            }
            if self.row_active[row] {
                let (x0, x1) = (self.row_span[row].0 as usize, self.row_span[row].1 as usize);
                let w = x1 - x0;
                let site0 = d.index(0, y, z);
                let span = site0 + x0..site0 + x1;
                for c in 0..2 {
                    if c == 1 && !self.has_brown {
                        continue;
                    }
                    let (s_axis, s_diag) = if c == 0 {
                        (
                            &self.green_axis[span.clone()],
                            &self.green_diag[span.clone()],
                        )
                    } else {
                        (
                            &self.brown_axis[span.clone()],
                            &self.brown_diag[span.clone()],
                        )
                    };
                    let mat = self.materials[c];
                    if mat.sigma_s == zero || s_axis.iter().all(|&v| v == zero) {
                        continue;
                    }
                    for m in 1..Q {
                        let s = if m <= 6 { s_axis } else { s_diag };
                        let src = &f[at(m) + x0..at(m) + x1];
                        for ((o, &sv), &fv) in b[m * nx..m * nx + w].iter_mut().zip(s).zip(src) {
                            *o = sv * fv;
                        }
                    }
                    let bm = |m: usize| &b[m * nx..m * nx + w];
                    match &self.kernels[c] {
                        Kernel::None | Kernel::Forward => {}
                        Kernel::Isotropic => {
                            let sum_b = &mut sum_b[..w];
                            sum_b.fill(zero);
                            for m in 1..Q {
                                for (s, &v) in sum_b.iter_mut().zip(bm(m)) {
                                    *s += v;
                                }
                            }
                            for m in 1..Q {
                                let k = mat.sigma_s * T::from_f64(W[m]);
                                let o = &mut q[at(m) + x0..at(m) + x1];
                                for ((o, &s), &v) in o.iter_mut().zip(sum_b.iter()).zip(bm(m)) {
                                    *o += k * (s - v);
                                }
                            }
                        }
                        Kernel::BounceBack => {
                            for m in 1..Q {
                                let o = &mut q[at(m) + x0..at(m) + x1];
                                for (o, &v) in o.iter_mut().zip(bm(OPPOSITE[m])) {
                                    *o += mat.sigma_s * v;
                                }
                            }
                        }
                        Kernel::Dense(k) => {
                            for i in 1..Q {
                                let krow = &k.k[(i - 1) * (Q - 1)..i * (Q - 1)];
                                let o = &mut q[at(i) + x0..at(i) + x1];
                                for j in 1..Q {
                                    if j == i {
                                        continue;
                                    }
                                    let kij = krow[j - 1];
                                    for (o, &v) in o.iter_mut().zip(bm(j)) {
                                        *o += kij * v;
                                    }
                                }
                            }
                        }
                    }
                }
            }
            if self.source_rows[row] {
                let site0 = d.index(0, y, z);
                for (amp, w) in self.source_amp.iter().zip(&self.source_weights) {
                    let amp = &amp[site0..site0 + nx];
                    for m in 1..Q {
                        if w[m] == zero {
                            continue;
                        }
                        for (o, &a) in q[at(m)..at(m) + nx].iter_mut().zip(amp) {
                            *o += a * w[m];
                        }
                    }
                }
            }
        }
    }

    /// One direction's march through the lattice: `post[z]` and `next[z]` are its [y][x] planes
    /// of the post-collision populations (q on entry, post on return) and of the arrivals.
    fn march_direction(
        &self,
        m: usize,
        post: &mut [&mut [T]],
        next: &mut [&mut [T]],
        qspan: &[(usize, usize)],
        coef: &SelfCoef<T>,
    ) -> MarchStats {
        let d = self.dims;
        let nx = d.nx;
        let e = lattice::E[m];
        let l = lattice::length(m);
        let mut scratch = MarchScratch {
            f: vec![T::default(); nx],
            a: vec![T::default(); nx],
        };
        let (mut df, mut fl) = (0.0, 0.0);
        let order = |n: usize, step: i32| -> Vec<usize> {
            if step < 0 {
                (0..n).rev().collect()
            } else {
                (0..n).collect()
            }
        };
        let inside = |v: i64, n: usize| (v >= 0 && (v as usize) < n).then_some(v as usize);
        for z in order(d.nz, e[2]) {
            let sz = inside(z as i64 - i64::from(e[2]), d.nz);
            for y in order(d.ny, e[1]) {
                let sy = inside(y as i64 - i64::from(e[1]), d.ny);
                let row = y * nx..(y + 1) * nx;
                let (src, dst): (Option<&[T]>, &mut [T]) = match (sz, sy) {
                    (Some(sz), Some(sy)) if sz != z => {
                        // The source row lies in another plane, done earlier in this march.
                        let (src_plane, dst_plane) = if sz < z {
                            let (lo, hi) = post.split_at_mut(z);
                            (&*lo[sz], &mut *hi[0])
                        } else {
                            let (lo, hi) = post.split_at_mut(sz);
                            (&*hi[0], &mut *lo[z])
                        };
                        (
                            Some(&src_plane[sy * nx..(sy + 1) * nx]),
                            &mut dst_plane[row.clone()],
                        )
                    }
                    (Some(_), Some(sy)) if sy != y => {
                        // Same plane, another row, done earlier in this march.
                        let plane = &mut *post[z];
                        let (src, dst) = if sy < y {
                            let (lo, hi) = plane.split_at_mut(y * nx);
                            (&lo[sy * nx..(sy + 1) * nx], &mut hi[..nx])
                        } else {
                            let (lo, hi) = plane.split_at_mut(sy * nx);
                            (&hi[..nx], &mut lo[row.clone()])
                        };
                        (Some(src), dst)
                    }
                    (Some(_), Some(_)) => {
                        // e_m = (±1, 0, 0): a recurrence along the row itself.
                        let (a, b) = self.march_row_x(
                            m,
                            y,
                            z,
                            &mut post[z][row.clone()],
                            &mut next[z][row],
                            qspan[y + d.ny * z],
                            coef,
                            &mut scratch,
                        );
                        df += l * a;
                        fl += l * b;
                        continue;
                    }
                    _ => (None, &mut post[z][row.clone()]),
                };
                let below = sz.is_none() && e[2] > 0;
                let (a, b) = self.march_row(
                    m,
                    y,
                    z,
                    src,
                    below,
                    dst,
                    &mut next[z][row],
                    qspan[y + d.ny * z],
                    coef,
                    &mut scratch,
                );
                df += l * a;
                fl += l * b;
            }
        }
        let bottom = (e[2] < 0).then(|| post[0].iter().map(|v| v.to_f64()).collect());
        MarchStats {
            df_l1: df,
            f_l1: fl,
            bottom,
        }
    }

    /// a_m over the row's span into `a` (1 elsewhere is implied by the callers).
    fn self_factor(
        &self,
        m: usize,
        site0: usize,
        (q0, q1): (usize, usize),
        coef: &SelfCoef<T>,
        a: &mut [T],
    ) {
        let one = T::from_f64(1.0);
        let span = site0 + q0..site0 + q1;
        let axis = m <= 6;
        let green = if axis {
            &self.green_axis[span.clone()]
        } else {
            &self.green_diag[span.clone()]
        };
        let a = &mut a[q0..q1];
        for (a, &g) in a.iter_mut().zip(green) {
            *a = one + g * coef[0][m];
        }
        if self.has_brown {
            let brown = if axis {
                &self.brown_axis[span]
            } else {
                &self.brown_diag[span]
            };
            for (a, &b) in a.iter_mut().zip(brown) {
                *a += b * coef[1][m];
            }
        }
    }

    /// One row whose source row `src` (post-collision, this sweep) lies elsewhere, or is outside
    /// the lattice (`None`: the whole row is inflow). Returns (‖Δf‖₁, ‖f‖₁) of the row.
    #[allow(clippy::too_many_arguments)]
    fn march_row(
        &self,
        m: usize,
        y: usize,
        z: usize,
        src: Option<&[T]>,
        below: bool,
        post: &mut [T],
        next: &mut [T],
        (q0, q1): (usize, usize),
        coef: &SelfCoef<T>,
        scratch: &mut MarchScratch<T>,
    ) -> (f64, f64) {
        let nx = self.dims.nx;
        let f = &mut scratch.f;
        match src {
            Some(src) => match lattice::E[m][0] {
                0 => f.copy_from_slice(src),
                1 => {
                    f[1..].copy_from_slice(&src[..nx - 1]);
                    f[0] = self.inflow_at(m, 0, y, z, false);
                }
                _ => {
                    f[..nx - 1].copy_from_slice(&src[1..]);
                    f[nx - 1] = self.inflow_at(m, nx - 1, y, z, false);
                }
            },
            None => {
                for (x, v) in f.iter_mut().enumerate() {
                    *v = self.inflow_at(m, x, y, z, below);
                }
            }
        }
        let (mut df, mut fl) = (0.0, 0.0);
        for (o, &v) in next.iter_mut().zip(f.iter()) {
            let (v64, o64) = (v.to_f64(), o.to_f64());
            df += (v64 - o64).abs();
            fl += v64.abs();
            *o = v;
        }
        if q0 == q1 {
            post.copy_from_slice(f);
        } else {
            self.self_factor(m, self.dims.index(0, y, z), (q0, q1), coef, &mut scratch.a);
            post[..q0].copy_from_slice(&f[..q0]);
            post[q1..].copy_from_slice(&f[q1..]);
            for ((p, &fv), &a) in post[q0..q1]
                .iter_mut()
                .zip(&f[q0..q1])
                .zip(&scratch.a[q0..q1])
            {
                *p = a * fv + *p;
            }
        }
        (df, fl)
    }

    /// A row marched along itself, e_m = (±1, 0, 0). Returns (‖Δf‖₁, ‖f‖₁) of the row.
    #[allow(clippy::too_many_arguments)]
    fn march_row_x(
        &self,
        m: usize,
        y: usize,
        z: usize,
        post: &mut [T],
        next: &mut [T],
        (q0, q1): (usize, usize),
        coef: &SelfCoef<T>,
        scratch: &mut MarchScratch<T>,
    ) -> (f64, f64) {
        let nx = self.dims.nx;
        let forward = lattice::E[m][0] > 0;
        if q0 != q1 {
            self.self_factor(m, self.dims.index(0, y, z), (q0, q1), coef, &mut scratch.a);
        }
        let first = if forward { 0 } else { nx - 1 };
        let mut carried = self.inflow_at(m, first, y, z, false);
        let (mut df, mut fl) = (0.0, 0.0);
        for k in 0..nx {
            let x = if forward { k } else { nx - 1 - k };
            let f = carried;
            let (v64, o64) = (f.to_f64(), next[x].to_f64());
            df += (v64 - o64).abs();
            fl += v64.abs();
            next[x] = f;
            let p = if (q0..q1).contains(&x) {
                scratch.a[x] * f + post[x]
            } else {
                f
            };
            post[x] = p;
            carried = p;
        }
        (df, fl)
    }
}
