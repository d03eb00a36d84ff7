//! One pull-stream-collide step of the [`Solver`]: arrivals from the neighbours or the boundary
//! inflow, the collision of each row, outflow, the ground's reflected flux and φ.

use rayon::prelude::*;

use super::{EnergyBalance, Real, Solver};
use crate::lb::lattice::{self, Q};
use crate::lb::optics::AbsorptionMode;

/// Per-thread row buffers.
struct Scratch<T> {
    a: Vec<T>,
    b: Vec<T>,
    absorbed: Vec<T>,
    sum_b: Vec<T>,
    s0: Vec<T>,
    phi_row: Vec<f64>,
}

impl<T: Real> Scratch<T> {
    fn new(nx: usize) -> Self {
        Self {
            a: vec![T::default(); Q * nx],
            b: vec![T::default(); Q * nx],
            absorbed: vec![T::default(); nx],
            sum_b: vec![T::default(); nx],
            s0: vec![T::default(); nx],
            phi_row: vec![0.0; nx],
        }
    }
}

#[derive(Default)]
struct PlaneStats {
    energy: EnergyBalance,
    phi_l1: f64,
    dphi_l1: f64,
}

impl<T: Real> Solver<T> {
    pub(super) fn step_inner(&mut self, update_phi: bool) -> (f64, f64) {
        let d = self.dims;
        let plane = Q * d.nx * d.ny;
        let area = d.nx * d.ny;
        let parallel = d.sites() >= 16_384;
        let mut next = std::mem::take(&mut self.next);
        let mut phi = std::mem::take(&mut self.phi);
        if update_phi {
            std::mem::swap(&mut self.phi_prev, &mut phi);
        }
        let ctx = &*self;
        let stats: Vec<PlaneStats> = if parallel {
            next.par_chunks_mut(plane)
                .zip(phi.par_chunks_mut(area))
                .enumerate()
                .map_init(
                    || Scratch::new(d.nx),
                    |scratch, (z, (out, phi_plane))| {
                        ctx.plane(z, out, phi_plane, update_phi, scratch)
                    },
                )
                .collect()
        } else {
            let mut scratch = Scratch::new(d.nx);
            next.chunks_mut(plane)
                .zip(phi.chunks_mut(area))
                .enumerate()
                .map(|(z, (out, phi_plane))| ctx.plane(z, out, phi_plane, update_phi, &mut scratch))
                .collect()
        };
        let mut energy = EnergyBalance::default();
        let (mut phi_l1, mut dphi_l1) = (0.0, 0.0);
        for s in &stats {
            energy.add(&s.energy);
            phi_l1 += s.phi_l1;
            dphi_l1 += s.dphi_l1;
        }
        self.next = std::mem::replace(&mut self.post, next);
        self.phi = phi;
        self.last = energy;
        self.steps += 1;
        if self.ground_albedo > 0.0 && !self.config.periodic[2] {
            self.update_ground();
        }
        (phi_l1, dphi_l1)
    }

    /// Reflected flux per bottom column for the next step's upward inflow.
    pub(super) fn update_ground(&mut self) {
        let d = self.dims;
        let mut down = vec![0.0; d.nx * d.ny];
        for y in 0..d.ny {
            for x in 0..d.nx {
                for m in 1..Q {
                    if lattice::E[m][2] < 0 {
                        down[x + d.nx * y] += self.post[self.slot(x, y, 0, m)].to_f64();
                    }
                }
            }
        }
        self.set_ground(&down);
    }

    /// The ground's upward flux per bottom column from the downward flux leaving the z = 0 face
    /// there (index x + nx·y), and its mean.
    pub(super) fn set_ground(&mut self, down: &[f64]) {
        let mut total = 0.0;
        for (g, &v) in self.ground_flux.iter_mut().zip(down) {
            *g = self.ground_albedo * v;
            total += *g;
        }
        self.ground_mean = total / down.len() as f64;
    }

    /// Boundary inflow at site (x, y, z) for direction m whose source r − e_m is outside.
    pub(super) fn inflow_at(&self, m: usize, x: usize, y: usize, z: usize, below: bool) -> T {
        let base = self.inflow[m];
        if self.ground_albedo == 0.0 || lattice::E[m][2] <= 0 {
            return base;
        }
        let e = lattice::E[m];
        let flux = if below {
            let d = self.dims;
            let sx = (x as i64 - i64::from(e[0])).clamp(0, d.nx as i64 - 1) as usize;
            let sy = (y as i64 - i64::from(e[1])).clamp(0, d.ny as i64 - 1) as usize;
            let _ = z;
            self.ground_flux[sx + d.nx * sy]
        } else {
            self.ground_mean
        };
        base + T::from_f64(flux * self.ground_weight[m])
    }

    /// Computes output plane z: arrivals, collision, outflow and φ.
    fn plane(
        &self,
        z: usize,
        out: &mut [T],
        phi_plane: &mut [f64],
        update_phi: bool,
        scratch: &mut Scratch<T>,
    ) -> PlaneStats {
        let d = self.dims;
        let nx = d.nx;
        let mut stats = PlaneStats::default();
        let Scratch {
            a,
            b,
            absorbed,
            sum_b,
            s0,
            phi_row,
        } = scratch;
        let periodic = self.config.periodic;
        let wrap = |v: i64, n: usize, p: bool| -> Option<usize> {
            if v >= 0 && (v as usize) < n {
                Some(v as usize)
            } else if p {
                Some(v.rem_euclid(n as i64) as usize)
            } else {
                None
            }
        };
        for y in 0..d.ny {
            let row_index = y + d.ny * z;
            let active = self.row_active[row_index];
            // Gather arrivals: into the scratch row for a collision, or straight into the output
            // where the row has no density and only streams.
            let mut inflow_sum = 0.0;
            for m in 0..Q {
                let e = lattice::E[m];
                let row: &mut [T] = if active {
                    &mut a[m * nx..(m + 1) * nx]
                } else {
                    let dst = (m * d.ny + y) * nx;
                    &mut out[dst..dst + nx]
                };
                let sz = wrap(z as i64 - i64::from(e[2]), d.nz, periodic[2]);
                let sy = wrap(y as i64 - i64::from(e[1]), d.ny, periodic[1]);
                match (sz, sy) {
                    (Some(sz), Some(sy)) => {
                        let src_start = self.slot(0, sy, sz, m);
                        let src = &self.post[src_start..src_start + nx];
                        match e[0] {
                            0 => row.copy_from_slice(src),
                            1 => {
                                row[1..].copy_from_slice(&src[..nx - 1]);
                                row[0] = if periodic[0] {
                                    src[nx - 1]
                                } else {
                                    self.inflow_at(m, 0, y, z, false)
                                };
                                if !periodic[0] {
                                    inflow_sum += row[0].to_f64();
                                }
                            }
                            _ => {
                                row[..nx - 1].copy_from_slice(&src[1..]);
                                row[nx - 1] = if periodic[0] {
                                    src[0]
                                } else {
                                    self.inflow_at(m, nx - 1, y, z, false)
                                };
                                if !periodic[0] {
                                    inflow_sum += row[nx - 1].to_f64();
                                }
                            }
                        }
                    }
                    _ => {
                        let below = sz.is_none() && e[2] > 0;
                        for (x, v) in row.iter_mut().enumerate() {
                            *v = self.inflow_at(m, x, y, z, below);
                            inflow_sum += v.to_f64();
                        }
                    }
                }
            }
            stats.energy.inflow += inflow_sum;
            let site0 = d.index(0, y, z);
            // φ from the arrivals, before the collision.
            if update_phi {
                phi_row.fill(0.0);
                for m in 1..Q {
                    let l = lattice::length(m);
                    let src = if active {
                        &a[m * nx..(m + 1) * nx]
                    } else {
                        let dst = (m * d.ny + y) * nx;
                        &out[dst..dst + nx]
                    };
                    for (p, v) in phi_row.iter_mut().zip(src) {
                        *p += l * v.to_f64();
                    }
                }
                let dst = &mut phi_plane[y * nx..(y + 1) * nx];
                for (o, &p) in dst.iter_mut().zip(phi_row.iter()) {
                    stats.dphi_l1 += (p - *o).abs();
                    stats.phi_l1 += p.abs();
                    *o = p;
                }
            }
            // Collide.
            let mut abs_row = 0.0;
            if active {
                let span = self.row_span[row_index];
                abs_row = self.collide_row(
                    site0,
                    (span.0 as usize, span.1 as usize),
                    a,
                    b,
                    absorbed,
                    sum_b,
                    s0,
                    out,
                    y,
                );
            } else if self.config.mode == AbsorptionMode::Sink {
                out[y * nx..y * nx + nx].fill(T::default());
            }
            stats.energy.absorbed += abs_row;
            // Volume sources.
            if self.source_rows[row_index] {
                for (amp, w) in self.source_amp.iter().zip(&self.source_weights) {
                    let amp = &amp[site0..site0 + nx];
                    for m in 0..Q {
                        if w[m] == T::default() {
                            continue;
                        }
                        let dst = (m * d.ny + y) * nx;
                        for (o, &s) in out[dst..dst + nx].iter_mut().zip(amp) {
                            *o += s * w[m];
                        }
                    }
                    stats.energy.inflow += amp.iter().map(|v| v.to_f64()).sum::<f64>()
                        * w.iter().map(|v| v.to_f64()).sum::<f64>();
                }
            }
            // Outflow: post-collision populations whose next hop leaves an open face.
            for m in 1..Q {
                let e = lattice::E[m];
                let dst = (m * d.ny + y) * nx;
                let row = &out[dst..dst + nx];
                let tz = z as i64 + i64::from(e[2]);
                let ty = y as i64 + i64::from(e[1]);
                let z_out = !periodic[2] && (tz < 0 || tz >= d.nz as i64);
                let y_out = !periodic[1] && (ty < 0 || ty >= d.ny as i64);
                if z_out || y_out {
                    let face = if z_out {
                        if e[2] < 0 {
                            4
                        } else {
                            5
                        }
                    } else if e[1] < 0 {
                        2
                    } else {
                        3
                    };
                    stats.energy.outflow_faces[face] += row.iter().map(|v| v.to_f64()).sum::<f64>();
                } else if e[0] != 0 && !periodic[0] {
                    let (x, face) = if e[0] > 0 { (nx - 1, 1) } else { (0, 0) };
                    stats.energy.outflow_faces[face] += row[x].to_f64();
                }
            }
        }
        stats
    }
}
