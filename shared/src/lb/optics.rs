//! Per-channel scattering parameters and the collision matrices of lb-model §2: the leaf-optics
//! mapping of §2.5 (σ_a, σ_s and g from reflectance and transmittance), the normalised lattice
//! Henyey–Greenstein kernel p̂ of §2.4 with its g = ±1 limits, the dense reference matrix Ω of
//! §2.3/§2.4/§2.6, and the compact kernels the solver applies per site.

use serde::{Deserialize, Serialize};

use super::lattice::{self, DirectionClass, Q, W};

/// What happens to the density absorbed into the rest slot f_0 (lb-model §2.6).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AbsorptionMode {
    /// The faithful form: f_0 re-emits isotropically on the next step (mass conserving).
    Reemit,
    /// The physical form and the default for forests: absorbed density leaves the system.
    #[default]
    Sink,
}

/// Scattering parameters of one material in one colour channel, as per-step probabilities at a
/// full-density site (lb-model §1.4: dimensionless, not per-length).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScatterParams {
    /// Absorption probability per step, σ_a ∈ [0, 1].
    pub sigma_a: f64,
    /// Scattering probability per step, σ_s ∈ [0, 1], σ_a + σ_s ≤ 1.
    pub sigma_s: f64,
    /// Henyey–Greenstein asymmetry g ∈ [−1, 1]; −1 is exact bounce-back, +1 no scattering.
    pub g: f64,
}

/// Error for parameters outside their documented ranges.
#[derive(Debug, thiserror::Error)]
#[error("invalid scattering parameters: {0}")]
pub struct ParamsError(pub String);

impl ScatterParams {
    /// σ_t = σ_a + σ_s.
    pub fn sigma_t(&self) -> f64 {
        self.sigma_a + self.sigma_s
    }

    /// Leaf parameters from reflectance `r` and transmittance `t` (lb-model §2.5): σ_a = k(1 − R − T),
    /// σ_s = 1 − σ_a, g = (T − R)/(T + R) (0 when R + T = 0).
    pub fn from_leaf(r: f64, t: f64, absorptance_scale: f64) -> Result<Self, ParamsError> {
        if !(r.is_finite() && t.is_finite() && r >= 0.0 && t >= 0.0 && r + t <= 1.0) {
            return Err(ParamsError(format!(
                "leaf R = {r}, T = {t}: need R, T ≥ 0 and R + T ≤ 1"
            )));
        }
        if !(absorptance_scale.is_finite() && absorptance_scale >= 0.0) {
            return Err(ParamsError(format!(
                "absorptance scale {absorptance_scale} must be ≥ 0"
            )));
        }
        let sigma_a = (absorptance_scale * (1.0 - r - t)).min(1.0);
        let g = if r + t > 0.0 { (t - r) / (t + r) } else { 0.0 };
        Ok(Self {
            sigma_a,
            sigma_s: 1.0 - sigma_a,
            g,
        })
    }

    /// Brown (bark) parameters: scattering albedo `albedo`, σ_t = 1, g = −1 (lb-model §2.5 item 4).
    pub fn brown(albedo: f64) -> Self {
        Self {
            sigma_a: 1.0 - albedo,
            sigma_s: albedo,
            g: -1.0,
        }
    }

    /// Checks the documented ranges.
    pub fn validate(&self) -> Result<(), ParamsError> {
        let ok = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
        if !ok(self.sigma_a) || !ok(self.sigma_s) || self.sigma_t() > 1.0 + 1e-12 {
            return Err(ParamsError(format!(
                "σ_a = {}, σ_s = {}: need both in [0, 1] and σ_a + σ_s ≤ 1",
                self.sigma_a, self.sigma_s
            )));
        }
        if !(self.g.is_finite() && (-1.0..=1.0).contains(&self.g)) {
            return Err(ParamsError(format!("g = {} must be in [−1, 1]", self.g)));
        }
        Ok(())
    }
}

/// |g| within this distance of 1 uses the exact limits of lb-model §2.4.
const G_LIMIT_EPS: f64 = 1e-9;

/// The unnormalised lattice HG value p(g) = (1 − g²)/(1 − 2g cos + g²)^{3/2} (lb-model §2.4).
pub fn hg(g: f64, cos: f64) -> f64 {
    (1.0 - g * g) / (1.0 - 2.0 * g * cos + g * g).powf(1.5)
}

/// N_j(g) = Σ_{i≥1} w_i p_ij(g), the normalisation for incoming direction `j` (lb-model §2.4).
pub fn hg_normalisation(g: f64, j: usize) -> f64 {
    let nj = lattice::unit(j);
    (1..Q)
        .map(|i| W[i] * hg(g, lattice::dot(lattice::unit(i), nj)))
        .sum()
}

/// The normalised lattice phase function p̂_ij(g), i = out, j = in, both ≥ 1 (row/column 0 zero).
/// Uses the exact limits at g = −1 (bounce-back) and g = +1 (no deflection).
pub fn phase_matrix(g: f64) -> [[f64; Q]; Q] {
    let mut p = [[0.0; Q]; Q];
    if g <= -1.0 + G_LIMIT_EPS {
        for j in 1..Q {
            let jb = lattice::OPPOSITE[j];
            p[jb][j] = 1.0 / W[jb];
        }
        return p;
    }
    if g >= 1.0 - G_LIMIT_EPS {
        for (j, row) in p.iter_mut().enumerate().skip(1) {
            row[j] = 1.0 / W[j];
        }
        return p;
    }
    for j in 1..Q {
        let norm = hg_normalisation(g, j);
        let nj = lattice::unit(j);
        for (i, row) in p.iter_mut().enumerate().skip(1) {
            row[j] = hg(g, lattice::dot(lattice::unit(i), nj)) / norm;
        }
    }
    p
}

/// The normalised phase function for a continuous incoming direction `dir` (unit vector):
/// `q[i] = w_i p(g; n̂_i·dir) / Σ_k w_k p(g; n̂_k·dir)`, so Σ_i q_i = 1. Used by the first-collision
/// source (lb-model §4.3). At g = ±1 the lobe is split over the lattice directions spanning ±dir.
pub fn phase_for_direction(g: f64, dir: [f64; 3]) -> [f64; Q] {
    let mut q = [0.0; Q];
    if g.abs() >= 1.0 - G_LIMIT_EPS {
        let target = if g > 0.0 {
            dir
        } else {
            [-dir[0], -dir[1], -dir[2]]
        };
        let split = super::sun::split_direction(target);
        let total: f64 = split.iter().map(|&(_, a)| a).sum();
        for (i, a) in split {
            q[i] += a / total;
        }
        return q;
    }
    let mut total = 0.0;
    for (i, qi) in q.iter_mut().enumerate().skip(1) {
        *qi = W[i] * hg(g, lattice::dot(lattice::unit(i), dir));
        total += *qi;
    }
    for qi in q.iter_mut() {
        *qi /= total;
    }
    q
}

/// The dense 19×19 collision matrix Ω of one material (lb-model §2.3, §2.4, §2.6): Ω_ij is the
/// rate from incoming j into outgoing i. This is the reference the compact kernels are tested
/// against; the solver does not multiply by it.
pub fn collision_matrix(params: &ScatterParams, mode: AbsorptionMode) -> [[f64; Q]; Q] {
    let p = phase_matrix(params.g);
    let mut omega = [[0.0; Q]; Q];
    omega[0][0] = -1.0;
    for j in 1..Q {
        omega[0][j] = params.sigma_a;
    }
    if mode == AbsorptionMode::Reemit {
        for (i, row) in omega.iter_mut().enumerate().skip(1) {
            row[0] = W[i];
        }
    }
    for j in 1..Q {
        for i in 1..Q {
            if i != j {
                omega[i][j] = params.sigma_s * W[i] * p[i][j];
            }
        }
        // Ω_jj = −σ_t + σ_s w_j p̂_jj, written as minus the rest of the column so that the column
        // sum is zero to round-off (mathematically identical because Σ_i w_i p̂_ij = 1).
        let others: f64 = (0..Q).filter(|&i| i != j).map(|i| omega[i][j]).sum();
        omega[j][j] = -others;
    }
    omega
}

/// How the in-scattering part of a material's collision is applied per site: the one
/// classification that the CPU solver and the generated GPU step both branch on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ScatterKernel {
    /// σ_s = 0: no in-scattering.
    None,
    /// g = 0: in_i = σ_s w_i Σ_j b_j.
    Isotropic,
    /// g = −1: in_i = σ_s b_ī (lattice bounce-back).
    BounceBack,
    /// g = +1: in_i = σ_s b_i (straight through).
    Forward,
    /// General g: in_i = Σ_j K_ij b_j with K = [`dense_kernel`].
    Dense,
}

impl ScatterKernel {
    /// The kernel for a material.
    pub fn new(params: &ScatterParams) -> Self {
        if params.sigma_s == 0.0 {
            Self::None
        } else if params.g == 0.0 {
            Self::Isotropic
        } else if params.g <= -1.0 + G_LIMIT_EPS {
            Self::BounceBack
        } else if params.g >= 1.0 - G_LIMIT_EPS {
            Self::Forward
        } else {
            Self::Dense
        }
    }
}

/// K_ij = σ_s w_i p̂_ij(g) for the moving directions i, j = 1..18, row-major (K[i − 1][j − 1]):
/// the in-scattering matrix of a [`ScatterKernel::Dense`] material.
pub fn dense_kernel(params: &ScatterParams) -> Box<[[f64; Q - 1]; Q - 1]> {
    let p = phase_matrix(params.g);
    let mut k = Box::new([[0.0; Q - 1]; Q - 1]);
    for i in 1..Q {
        for j in 1..Q {
            k[i - 1][j - 1] = params.sigma_s * W[i] * p[i][j];
        }
    }
    k
}

/// Σ_i Ω_ij e_i = κ_j e_j: the momentum relaxation rates (κ_axis, κ_diag) of a material, read off
/// the dense matrix (lb-model §2.2, §10 T4).
pub fn momentum_relaxation(params: &ScatterParams) -> (f64, f64) {
    let omega = collision_matrix(params, AbsorptionMode::Reemit);
    let kappa = |j: usize| {
        let ej = lattice::e_f64(j);
        let mut s = [0.0; 3];
        for (i, row) in omega.iter().enumerate() {
            let ei = lattice::e_f64(i);
            for k in 0..3 {
                s[k] += row[j] * ei[k];
            }
        }
        lattice::dot(s, ej) / lattice::dot(ej, ej)
    };
    (kappa(1), kappa(7))
}

/// Whether direction `m` is an axis direction (for the per-class scale factors).
pub fn is_axis(m: usize) -> bool {
    lattice::class(m) == DirectionClass::Axis
}
