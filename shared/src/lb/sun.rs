//! Putting a collimated sun onto the lattice (lb-model §4.3): the faithful nearest-direction form
//! and the improved split over the two or three lattice directions that span the exact direction
//! (barycentric coordinates on the facet of the hull of the 18 unit vectors that the direction
//! hits). Both return beam *fluxes* per lattice direction; a boundary population is flux/|e_i|.

use serde::{Deserialize, Serialize};

use super::lattice::{self, Q};

/// How the sun enters the lattice.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SunForm {
    /// The faithful form: the whole beam on the nearest lattice direction.
    Nearest,
    /// Improved: split over the 2–3 lattice directions spanning the exact direction.
    #[default]
    Split,
    /// Best: the uncollided beam is marched along the exact direction and only its once-scattered
    /// light enters the lattice, as a volume source (lb-model §4.3, §6 improvement 1).
    FirstCollision,
}

/// Index of the lattice direction closest to the unit vector `d` (largest n̂_i·d; ties go to the
/// lower index).
pub fn nearest_direction(d: [f64; 3]) -> usize {
    let mut best = 1;
    let mut best_cos = f64::NEG_INFINITY;
    for i in 1..Q {
        let c = lattice::dot(lattice::unit(i), d);
        if c > best_cos + 1e-12 {
            best = i;
            best_cos = c;
        }
    }
    best
}

/// Non-negative weights a_i with Σ a_i n̂_i ∥ d, on the hull facet that `d` hits. Returns 1 to 3
/// (direction, weight) pairs with positive weights. `d` need not be normalised but must be non-zero.
pub fn split_direction(d: [f64; 3]) -> Vec<(usize, f64)> {
    let s = |v: f64| if v < 0.0 { -1 } else { 1 };
    let (sx, sy, sz) = (s(d[0]), s(d[1]), s(d[2]));
    let idx = |e: [i32; 3]| lattice::index_of(e).expect("octant vectors are D3Q19 directions");
    let x = idx([sx, 0, 0]);
    let y = idx([0, sy, 0]);
    let z = idx([0, 0, sz]);
    let xy = idx([sx, sy, 0]);
    let xz = idx([sx, 0, sz]);
    let yz = idx([0, sy, sz]);
    let facets = [[x, xy, xz], [y, xy, yz], [z, xz, yz], [xy, xz, yz]];
    let mut best: Option<([usize; 3], [f64; 3])> = None;
    let mut best_min = f64::NEG_INFINITY;
    for facet in facets {
        let [a, b, c] = facet.map(lattice::unit);
        let det = det3(a, b, c);
        if det.abs() < 1e-12 {
            continue;
        }
        let coeffs = [
            det3(d, b, c) / det,
            det3(a, d, c) / det,
            det3(a, b, d) / det,
        ];
        let min = coeffs.iter().copied().fold(f64::INFINITY, f64::min);
        if min > best_min {
            best_min = min;
            best = Some((facet, coeffs));
        }
    }
    let (facet, coeffs) = best.expect("four facets cover every octant");
    let mut out: Vec<(usize, f64)> = Vec::with_capacity(3);
    for (i, a) in facet.into_iter().zip(coeffs) {
        if a > 1e-12 {
            match out.iter_mut().find(|(j, _)| *j == i) {
                Some(entry) => entry.1 += a,
                None => out.push((i, a)),
            }
        }
    }
    out
}

fn det3(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
        + a[2] * (b[0] * c[1] - b[1] * c[0])
}

/// Beam fluxes per lattice direction for a sun of irradiance `irradiance` (on a plane normal to
/// the beam) travelling along the unit vector `travel`. For [`SunForm::Split`] the barycentric
/// weights make Σ F_i n̂_i parallel to `travel`, and they are scaled so that this flux vector is
/// exactly `irradiance`·`travel`: the energy through every plane is exact, while the fluence
/// Σ F_i exceeds `irradiance` by the factor Σ a_i / Σ a_i (n̂_i·d) (at most ≈ 1.15, between
/// directions).
/// [`SunForm::FirstCollision`] has no boundary beam and returns an empty list.
pub fn beam_fluxes(form: SunForm, travel: [f64; 3], irradiance: f64) -> Vec<(usize, f64)> {
    match form {
        SunForm::Nearest => vec![(nearest_direction(travel), irradiance)],
        SunForm::Split => {
            let split = split_direction(travel);
            let normal: f64 = split
                .iter()
                .map(|&(i, a)| a * lattice::dot(lattice::unit(i), travel))
                .sum();
            split
                .into_iter()
                .map(|(i, a)| (i, irradiance * a / normal))
                .collect()
        }
        SunForm::FirstCollision => Vec::new(),
    }
}
