//! The part of the lattice a species solve runs on: the sites holding density plus one empty
//! layer.

use crate::lb::solver::{Dims, Medium};

/// The box of lattice sites that holds all density, grown by one empty site on every side
/// (clamped to the lattice). The solve runs on this box only: outside it light only streams, so
/// its boundary inflow is the uniform sky and sun inflow of the whole lattice, and the ground
/// sits under the box's bottom face, which is the base of the trunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActiveBox {
    /// First site per axis.
    pub lo: [usize; 3],
    /// Sites per axis.
    pub dims: Dims,
}

impl ActiveBox {
    /// The active box of a medium (the whole lattice if it is empty).
    pub fn of(medium: &Medium) -> Self {
        let d = medium.dims;
        let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
        for z in 0..d.nz {
            for y in 0..d.ny {
                for x in 0..d.nx {
                    let i = d.index(x, y, z);
                    if medium.green[i] > 0.0 || medium.brown.get(i).is_some_and(|&b| b > 0.0) {
                        for (a, v) in [x, y, z].into_iter().enumerate() {
                            lo[a] = lo[a].min(v);
                            hi[a] = hi[a].max(v);
                        }
                    }
                }
            }
        }
        if lo[0] == usize::MAX {
            return Self {
                lo: [0; 3],
                dims: d,
            };
        }
        let n = [d.nx, d.ny, d.nz];
        let lo = [0, 1, 2].map(|a| lo[a].saturating_sub(1));
        let hi = [0, 1, 2].map(|a| (hi[a] + 1).min(n[a] - 1));
        Self {
            lo,
            dims: Dims {
                nx: hi[0] - lo[0] + 1,
                ny: hi[1] - lo[1] + 1,
                nz: hi[2] - lo[2] + 1,
            },
        }
    }

    /// The medium restricted to the box.
    pub fn crop(&self, medium: &Medium) -> Medium {
        let d = medium.dims;
        let b = self.dims;
        let mut out = Medium::empty(b);
        let has_brown = !medium.brown.is_empty();
        if has_brown {
            out.brown = vec![0.0; b.sites()];
        }
        for z in 0..b.nz {
            for y in 0..b.ny {
                for x in 0..b.nx {
                    let src = d.index(x + self.lo[0], y + self.lo[1], z + self.lo[2]);
                    let dst = b.index(x, y, z);
                    out.green[dst] = medium.green[src];
                    if has_brown {
                        out.brown[dst] = medium.brown[src];
                    }
                }
            }
        }
        out
    }

    /// A box field placed into the full lattice, `outside` elsewhere.
    pub fn embed(&self, values: &[f64], full: Dims, outside: f64) -> Vec<f64> {
        let mut out = vec![outside; full.sites()];
        let b = self.dims;
        for z in 0..b.nz {
            for y in 0..b.ny {
                let src = b.index(0, y, z);
                let dst = full.index(self.lo[0], y + self.lo[1], z + self.lo[2]);
                out[dst..dst + b.nx].copy_from_slice(&values[src..src + b.nx]);
            }
        }
        out
    }
}
