//! The path integrator's random numbers: a counter-based sampler in which every number is a pure
//! function of (seed, pixel, sample, bounce, dimension), built from the same PCG hash as
//! [`crate::trace::sample_random`] (which gives the camera ray's sub-pixel jitter). No state is
//! carried from one number to the next, so a pixel's path is the same whichever tile, thread or
//! worker traces it, and any bounce's numbers can be drawn in any order.

use crate::trace::hash_u32;

/// Dimensions drawn per bounce: [`DIM_LOBE`], [`DIM_DIR_U`], [`DIM_DIR_V`], [`DIM_ROULETTE`].
pub(super) const DIMS_PER_BOUNCE: u32 = 4;
/// Which lobe a leaf scatters into (reflection or transmission).
pub(super) const DIM_LOBE: u32 = 0;
/// First coordinate of the cosine-weighted direction.
pub(super) const DIM_DIR_U: u32 = 1;
/// Second coordinate of the cosine-weighted direction.
pub(super) const DIM_DIR_V: u32 = 2;
/// Russian roulette.
pub(super) const DIM_ROULETTE: u32 = 3;

/// Separates this sampler's streams from those of [`crate::trace::sample_random`] (an
/// arbitrary odd constant mixed into the innermost hash).
const PATH_DOMAIN: u32 = 0x7A3C_5E1B;

/// The random numbers of one sample of one pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct PathSampler {
    seed: u64,
    pixel: u32,
    sample: u32,
}

impl PathSampler {
    /// The sampler of sample `sample` of pixel `pixel` (index `y * width + x`) under `seed`.
    #[inline]
    pub(super) fn new(seed: u64, pixel: u32, sample: u32) -> Self {
        Self {
            seed,
            pixel,
            sample,
        }
    }

    /// The uniform number in [0, 1) of dimension `dim` (< [`DIMS_PER_BOUNCE`]) at bounce
    /// `bounce`.
    #[inline]
    pub(super) fn uniform(&self, bounce: u32, dim: u32) -> f32 {
        debug_assert!(dim < DIMS_PER_BOUNCE);
        let counter = bounce.wrapping_mul(DIMS_PER_BOUNCE).wrapping_add(dim);
        let h = hash_u32(
            (self.seed as u32)
                ^ hash_u32(
                    (self.seed >> 32) as u32
                        ^ hash_u32(
                            self.pixel ^ hash_u32(self.sample ^ hash_u32(counter ^ PATH_DOMAIN)),
                        ),
                ),
        );
        // 24 bits: every value is exactly representable and strictly below 1.
        (h >> 8) as f32 * (1.0 / 16_777_216.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_pure_functions_of_their_counters() {
        let a = PathSampler::new(7, 1234, 5);
        let b = PathSampler::new(7, 1234, 5);
        for bounce in 0..8 {
            for dim in 0..DIMS_PER_BOUNCE {
                assert_eq!(
                    a.uniform(bounce, dim).to_bits(),
                    b.uniform(bounce, dim).to_bits()
                );
            }
        }
        // Each counter changes the number (with overwhelming probability for a good hash).
        let base = a.uniform(2, 1);
        assert_ne!(base, PathSampler::new(8, 1234, 5).uniform(2, 1));
        assert_ne!(base, PathSampler::new(7 | (1 << 40), 1234, 5).uniform(2, 1));
        assert_ne!(base, PathSampler::new(7, 1235, 5).uniform(2, 1));
        assert_ne!(base, PathSampler::new(7, 1234, 6).uniform(2, 1));
        assert_ne!(base, a.uniform(3, 1));
        assert_ne!(base, a.uniform(2, 2));
    }

    /// 2-D equidistribution over an 8 × 8 grid of pairs (direction u, v) across pixels,
    /// samples and bounces: Pearson's χ² with 63 degrees of freedom has mean 63 and standard
    /// deviation √126 ≈ 11.2; 63 + 5·11.2 ≈ 119 bounds it unless the pairs are correlated.
    /// Also the mean of all numbers, 0.5 ± 5σ with σ = √(1/12 / n).
    #[test]
    fn pairs_are_equidistributed_and_the_mean_is_one_half() {
        let mut bins = [0u32; 64];
        let (mut sum, mut n) = (0.0f64, 0u32);
        for pixel in 0..400u32 {
            for sample in 0..4 {
                let s = PathSampler::new(1, pixel, sample);
                for bounce in 0..16 {
                    let (u, v) = (s.uniform(bounce, DIM_DIR_U), s.uniform(bounce, DIM_DIR_V));
                    assert!((0.0..1.0).contains(&u) && (0.0..1.0).contains(&v));
                    bins[(u * 8.0) as usize * 8 + (v * 8.0) as usize] += 1;
                    sum += f64::from(u) + f64::from(v);
                    n += 2;
                }
            }
        }
        let pairs = f64::from(n / 2);
        let expected = pairs / 64.0;
        let chi2: f64 = bins
            .iter()
            .map(|&b| (f64::from(b) - expected).powi(2) / expected)
            .sum();
        assert!(chi2 < 119.0, "χ² = {chi2:.1} over 63 degrees of freedom");
        let mean = sum / f64::from(n);
        let sigma = (1.0 / 12.0 / f64::from(n)).sqrt();
        assert!(
            (mean - 0.5).abs() < 5.0 * sigma,
            "mean {mean} (σ {sigma:.2e})"
        );
    }
}
