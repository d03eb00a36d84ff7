//! Boundary inflow for the sky and the sun (lb-model §4.2–4.3), as uniform populations per lattice
//! direction for [`super::solver::Sources::inflow`].
//!
//! Units. A population is energy per site; one moving along e_m crosses |e_m| sites per step, so a
//! beam population f carries the flux f·|e_m| through a plane normal to it. Sky radiance L in the
//! lattice bin of direction m, of solid angle 4π w_m, carries the flux 4π w_m L, hence
//! f_m = 4π w_m L/|e_m|. With this choice the fluence φ = Σ |e_m| f_m of free space is exactly
//! 4πL under a full-sphere sky, 2πL under a hemisphere sky, and E under a beam of irradiance E.
//! (lb-model §4.2 writes 4 E_sky w_m, which matches the downward irradiance instead of the fluence;
//! both are lattice quadratures of the same sky and differ by the quadrature error.)

use serde::{Deserialize, Serialize};

use super::lattice::{self, Q, W};
use super::sun::{self, SunForm};

/// Which directions a uniform sky fills.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SkyMode {
    /// Radiance from every direction (a medium floating in a uniform environment).
    Sphere,
    /// Radiance from the upper hemisphere only: light travelling down gets full weight,
    /// horizontal directions half weight (lb-model §4.2), upward none.
    #[default]
    Hemisphere,
}

/// Boundary populations of a uniform sky of radiance `radiance`.
pub fn sky_inflow(radiance: f64, mode: SkyMode) -> [f64; Q] {
    let mut f = [0.0; Q];
    for (m, fm) in f.iter_mut().enumerate().skip(1) {
        let ez = lattice::E[m][2];
        let share = match mode {
            SkyMode::Sphere => 1.0,
            SkyMode::Hemisphere => match ez {
                z if z < 0 => 1.0,
                0 => 0.5,
                _ => 0.0,
            },
        };
        *fm = share * 4.0 * std::f64::consts::PI * W[m] * radiance / lattice::length(m);
    }
    f
}

/// Boundary populations of a sun of irradiance `irradiance` (on a plane normal to the beam)
/// travelling along the unit vector `travel`. Empty for [`SunForm::FirstCollision`], which uses a
/// volume source instead.
pub fn sun_inflow(form: SunForm, travel: [f64; 3], irradiance: f64) -> [f64; Q] {
    let mut f = [0.0; Q];
    for (m, flux) in sun::beam_fluxes(form, travel, irradiance) {
        f[m] += flux / lattice::length(m);
    }
    f
}

/// Element-wise sum of two inflow sets.
pub fn add(a: [f64; Q], b: [f64; Q]) -> [f64; Q] {
    let mut out = a;
    for (o, v) in out.iter_mut().zip(b) {
        *o += v;
    }
    out
}
