//! The D3Q19 direction set of lb-model §1.1 in the spec's fixed order, the emission weights of
//! §1.2, the opposite map, direction classes, and the lattice-symmetry permutations used by the
//! symmetry tests and the instance-rotation basis.

/// Number of lattice directions, rest direction included.
pub const Q: usize = 19;

/// Lattice vectors e_m, m = 0..18, in the order of lb-model §1.1.
pub const E: [[i32; 3]; Q] = [
    [0, 0, 0],
    [1, 0, 0],
    [-1, 0, 0],
    [0, 1, 0],
    [0, -1, 0],
    [0, 0, 1],
    [0, 0, -1],
    [1, 1, 0],
    [-1, -1, 0],
    [1, -1, 0],
    [-1, 1, 0],
    [1, 0, 1],
    [-1, 0, -1],
    [1, 0, -1],
    [-1, 0, 1],
    [0, 1, 1],
    [0, -1, -1],
    [0, 1, -1],
    [0, -1, 1],
];

/// Index of the opposite direction m̄ (e_m̄ = −e_m); an involution, 0 ↦ 0.
pub const OPPOSITE: [usize; Q] = [
    0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15, 18, 17,
];

/// Weight of an axis direction (m = 1..6), lb-model §1.2.
pub const W_AXIS: f64 = 1.0 / 12.0;
/// Weight of a face-diagonal direction (m = 7..18), lb-model §1.2.
pub const W_DIAG: f64 = 1.0 / 24.0;

/// Emission weights w_m; w_0 is unused and set to 0.
pub const W: [f64; Q] = [
    0.0, W_AXIS, W_AXIS, W_AXIS, W_AXIS, W_AXIS, W_AXIS, W_DIAG, W_DIAG, W_DIAG, W_DIAG, W_DIAG,
    W_DIAG, W_DIAG, W_DIAG, W_DIAG, W_DIAG, W_DIAG, W_DIAG,
];

/// The class of a direction, lb-model §1.1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DirectionClass {
    /// m = 0, does not move.
    Rest,
    /// m = 1..6, |e| = 1.
    Axis,
    /// m = 7..18, |e| = √2.
    Diagonal,
}

/// The class of direction `m`.
pub const fn class(m: usize) -> DirectionClass {
    match m {
        0 => DirectionClass::Rest,
        1..=6 => DirectionClass::Axis,
        _ => DirectionClass::Diagonal,
    }
}

/// |e_m| in lattice units (0, 1 or √2).
pub fn length(m: usize) -> f64 {
    match class(m) {
        DirectionClass::Rest => 0.0,
        DirectionClass::Axis => 1.0,
        DirectionClass::Diagonal => std::f64::consts::SQRT_2,
    }
}

/// e_m as floating point.
pub fn e_f64(m: usize) -> [f64; 3] {
    let e = E[m];
    [f64::from(e[0]), f64::from(e[1]), f64::from(e[2])]
}

/// The unit vector n̂_m = e_m/|e_m| (m ≥ 1); zero for m = 0.
pub fn unit(m: usize) -> [f64; 3] {
    let e = e_f64(m);
    let l = length(m);
    if l == 0.0 {
        [0.0; 3]
    } else {
        [e[0] / l, e[1] / l, e[2] / l]
    }
}

/// Dot product of two 3-vectors.
pub fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The lattice Lambertian distribution of the ground's re-emission: `W_m / |e_m| / c_up` for the
/// upward directions m (e_z > 0) and 0 for the others, with c_up = Σ_{e_z > 0} W_m e_z / |e_m|.
/// A reflected flux F re-emitted as f_m = F · weight_m carries an upward flux of exactly F. The
/// CPU and GPU solvers both take their ground from this table.
pub fn ground_weights() -> [f64; Q] {
    let up = |m: usize| E[m][2] > 0;
    let c_up: f64 = (1..Q)
        .filter(|&m| up(m))
        .map(|m| W[m] * f64::from(E[m][2]) / length(m))
        .sum();
    let mut weights = [0.0; Q];
    for m in (1..Q).filter(|&m| up(m)) {
        weights[m] = W[m] / length(m) / c_up;
    }
    weights
}

/// The direction index whose lattice vector is `e`, if any.
pub fn index_of(e: [i32; 3]) -> Option<usize> {
    E.iter().position(|&v| v == e)
}

/// An orthogonal map of the lattice onto itself: a signed permutation of the axes,
/// `image[k] = sign[k] * v[axis[k]]`. Rotations by 90° and mirrors are of this form.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LatticeSymmetry {
    /// Source axis of each output axis.
    pub axis: [usize; 3],
    /// Sign (+1 or −1) of each output axis.
    pub sign: [i32; 3],
}

impl LatticeSymmetry {
    /// A 90° rotation about the z axis (x → y, y → −x).
    pub const ROT_Z_90: LatticeSymmetry = LatticeSymmetry {
        axis: [1, 0, 2],
        sign: [-1, 1, 1],
    };
    /// A 90° rotation about the x axis (y → z, z → −y).
    pub const ROT_X_90: LatticeSymmetry = LatticeSymmetry {
        axis: [0, 2, 1],
        sign: [1, -1, 1],
    };
    /// The mirror x → −x.
    pub const MIRROR_X: LatticeSymmetry = LatticeSymmetry {
        axis: [0, 1, 2],
        sign: [-1, 1, 1],
    };

    /// Applies the map to an integer vector.
    pub fn apply(&self, v: [i32; 3]) -> [i32; 3] {
        [
            self.sign[0] * v[self.axis[0]],
            self.sign[1] * v[self.axis[1]],
            self.sign[2] * v[self.axis[2]],
        ]
    }

    /// Applies the map to a real vector.
    pub fn apply_f64(&self, v: [f64; 3]) -> [f64; 3] {
        [
            f64::from(self.sign[0]) * v[self.axis[0]],
            f64::from(self.sign[1]) * v[self.axis[1]],
            f64::from(self.sign[2]) * v[self.axis[2]],
        ]
    }

    /// The induced permutation of direction indices: `perm[m]` is the index of the image of e_m.
    pub fn direction_permutation(&self) -> [usize; Q] {
        let mut perm = [0; Q];
        for (m, p) in perm.iter_mut().enumerate() {
            *p = index_of(self.apply(E[m]))
                .expect("a signed axis permutation maps D3Q19 onto itself");
        }
        perm
    }
}
