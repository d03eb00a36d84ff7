//! A solved light field on a species lattice: φ per colour channel at the N³ nodes, stored as f16
//! or f32, with the trilinear lookup the renderer uses (lb-model §6: u = (p − o)/λ clamped to
//! [0, N−1], interpolated over the 8 surrounding nodes; §10 T18).

use glam::Vec3;
use half::f16;

use super::voxel::LatticeFrame;

/// Storage precision of a field.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// IEEE half: 6 bytes per node for RGB (lb-model §6: ≈ 12.6 MB per 128³ species).
    F16,
    /// IEEE single.
    F32,
}

#[derive(Clone, Debug, PartialEq)]
enum Data {
    F16(Vec<u16>),
    F32(Vec<f32>),
}

/// φ^R, φ^G, φ^B at every node of a lattice, interleaved per node (index x fastest).
#[derive(Clone, Debug, PartialEq)]
pub struct LbField {
    frame: LatticeFrame,
    data: Data,
}

impl LbField {
    /// Builds a field from three per-node channels (each N³ long, index x fastest).
    pub fn from_channels(frame: LatticeFrame, channels: [&[f64]; 3], precision: Precision) -> Self {
        let n = frame.dims().sites();
        debug_assert!(channels.iter().all(|c| c.len() == n));
        let data = match precision {
            Precision::F16 => Data::F16(
                (0..n * 3)
                    .map(|k| f16::from_f64(channels[k % 3][k / 3]).to_bits())
                    .collect(),
            ),
            Precision::F32 => {
                Data::F32((0..n * 3).map(|k| channels[k % 3][k / 3] as f32).collect())
            }
        };
        Self { frame, data }
    }

    /// Builds a field from raw interleaved values (3 per node), as read from a blob.
    pub(crate) fn from_raw_f16(frame: LatticeFrame, bits: Vec<u16>) -> Self {
        Self {
            frame,
            data: Data::F16(bits),
        }
    }

    /// Builds a field from raw interleaved f32 values (3 per node).
    pub(crate) fn from_raw_f32(frame: LatticeFrame, values: Vec<f32>) -> Self {
        Self {
            frame,
            data: Data::F32(values),
        }
    }

    /// The lattice frame.
    pub fn frame(&self) -> &LatticeFrame {
        &self.frame
    }

    /// Storage precision.
    pub fn precision(&self) -> Precision {
        match self.data {
            Data::F16(_) => Precision::F16,
            Data::F32(_) => Precision::F32,
        }
    }

    /// Raw storage bytes (little endian), 3 values per node (what the blob and the GPU store).
    pub fn raw_bytes(&self) -> Vec<u8> {
        match &self.data {
            Data::F16(v) => v.iter().flat_map(|b| b.to_le_bytes()).collect(),
            Data::F32(v) => v.iter().flat_map(|b| b.to_le_bytes()).collect(),
        }
    }

    #[inline]
    fn value(&self, k: usize) -> f32 {
        match &self.data {
            Data::F16(v) => f16::from_bits(v[k]).to_f32(),
            Data::F32(v) => v[k],
        }
    }

    /// φ at node (i, j, k).
    pub fn node(&self, i: usize, j: usize, k: usize) -> [f32; 3] {
        let base = 3 * self.frame.dims().index(i, j, k);
        [self.value(base), self.value(base + 1), self.value(base + 2)]
    }

    /// Channel `c` at every node, as f32.
    pub fn channel(&self, c: usize) -> Vec<f32> {
        let n = self.frame.dims().sites();
        (0..n).map(|i| self.value(3 * i + c)).collect()
    }

    /// Trilinear φ at a position in the species frame, metres; clamped to the lattice.
    pub fn sample(&self, pos_m: Vec3) -> [f32; 3] {
        self.sample_lattice(self.frame.lattice_coords(pos_m))
    }

    /// Trilinear φ at continuous lattice coordinates u, clamped to [0, N − 1].
    pub fn sample_lattice(&self, u: Vec3) -> [f32; 3] {
        let top = (self.frame.n - 1) as f32;
        let u = u.clamp(Vec3::ZERO, Vec3::splat(top));
        let u = if u.is_nan() { Vec3::ZERO } else { u };
        let n = self.frame.n as usize;
        let i0 = (u.x.floor() as usize).min(n.saturating_sub(2));
        let j0 = (u.y.floor() as usize).min(n.saturating_sub(2));
        let k0 = (u.z.floor() as usize).min(n.saturating_sub(2));
        let (fx, fy, fz) = (u.x - i0 as f32, u.y - j0 as f32, u.z - k0 as f32);
        let i1 = (i0 + 1).min(n - 1);
        let j1 = (j0 + 1).min(n - 1);
        let k1 = (k0 + 1).min(n - 1);
        let mut out = [0.0f32; 3];
        for (k, wz) in [(k0, 1.0 - fz), (k1, fz)] {
            for (j, wy) in [(j0, 1.0 - fy), (j1, fy)] {
                for (i, wx) in [(i0, 1.0 - fx), (i1, fx)] {
                    let w = wx * wy * wz;
                    if w == 0.0 {
                        continue;
                    }
                    let v = self.node(i, j, k);
                    for c in 0..3 {
                        out[c] += w * v[c];
                    }
                }
            }
        }
        out
    }

    /// Largest value per channel.
    pub fn max(&self) -> [f32; 3] {
        let n = self.frame.dims().sites();
        let mut m = [0.0f32; 3];
        for i in 0..n {
            for (c, mc) in m.iter_mut().enumerate() {
                *mc = mc.max(self.value(3 * i + c));
            }
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(n: u32) -> LatticeFrame {
        LatticeFrame {
            n,
            origin_m: [-1.0, 2.0, 0.5],
            spacing_m: 0.25,
        }
    }

    fn linear_field(n: u32, precision: Precision) -> LbField {
        let f = frame(n);
        let d = f.dims();
        let mut ch = [
            vec![0.0; d.sites()],
            vec![0.0; d.sites()],
            vec![0.0; d.sites()],
        ];
        for k in 0..d.nz {
            for j in 0..d.ny {
                for i in 0..d.nx {
                    // Values exactly representable in f16.
                    ch[0][d.index(i, j, k)] = (i + 2 * j + 3 * k) as f64 * 0.125;
                    ch[1][d.index(i, j, k)] = 4.0 + i as f64 - 0.5 * k as f64;
                    ch[2][d.index(i, j, k)] = 1.0 + j as f64 * 0.25;
                }
            }
        }
        LbField::from_channels(f, [&ch[0], &ch[1], &ch[2]], precision)
    }

    #[test]
    fn spec_10_18_trilinear_lookup_reproduces_nodes_and_linear_fields() {
        for precision in [Precision::F16, Precision::F32] {
            let field = linear_field(8, precision);
            let f = *field.frame();
            for (i, j, k) in [(0, 0, 0), (7, 7, 7), (3, 5, 1), (7, 0, 4)] {
                let p = f.node_position_m(i, j, k);
                assert_eq!(
                    field.sample(p),
                    field.node(i as usize, j as usize, k as usize)
                );
            }
            for &(x, y, z) in &[(0.3f32, 1.7f32, 2.25f32), (6.9, 0.1, 6.5), (3.5, 3.5, 3.5)] {
                let p = Vec3::from(f.origin_m) + Vec3::new(x, y, z) * f.spacing_m;
                let got = field.sample(p);
                let want = [
                    (x + 2.0 * y + 3.0 * z) * 0.125,
                    4.0 + x - 0.5 * z,
                    1.0 + y * 0.25,
                ];
                for c in 0..3 {
                    assert!(
                        (got[c] - want[c]).abs() < 1e-5,
                        "channel {c} at ({x},{y},{z}): {} vs {}",
                        got[c],
                        want[c]
                    );
                }
            }
        }
    }

    #[test]
    fn lookup_outside_the_lattice_clamps_to_the_nearest_face() {
        let field = linear_field(6, Precision::F32);
        let f = *field.frame();
        let inside = f.node_position_m(5, 0, 2);
        let outside = inside + Vec3::new(10.0, -3.0, 0.0);
        assert_eq!(field.sample(outside), field.node(5, 0, 2));
        assert_eq!(field.sample(Vec3::splat(f32::NAN)), field.node(0, 0, 0));
    }
}
