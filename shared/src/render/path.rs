//! The `path` integrator (`render.integrator = "path"`): the reference, an unbiased Monte Carlo
//! path tracer on the same BVHs and materials as the `shade` integrator (docs/path-tracer.md).
//!
//! - **Materials** (`surface.rs`): leaves are two-sided Lambertian sheets that reflect the
//!   texel albedo `a` on the side the light came from and transmit `a ⊙ T/R` (the scene's leaf
//!   optics) to the other side, exactly the factors of the `shade` integrator's sun term; bark is
//!   opaque Lambertian with the texel albedo; the ground plane z = 0 opaque Lambertian with
//!   `ground.albedo`. Cut-out texels let every ray through (the alpha test is inside traversal).
//! - **Lights:** the uniform sky `sky.radiance` on every ray that escapes, and the sun, a delta
//!   directional light, by next-event estimation at every vertex (one shadow ray, the
//!   `shade` integrator's sun term), so a surface facing it receives `sun.irradiance · cos θ`.
//! - **Sampling:** leaves pick reflection or transmission with probability proportional to the
//!   channel sums of `a` and `a ⊙ T/R`, then a cosine-weighted direction in that hemisphere; bark
//!   and ground a cosine-weighted direction. The path weight is multiplied by BSDF · cos / pdf
//!   (the albedo, or `a / p_R` and `a ⊙ T/R / (1 − p_R)` for leaves). A direction that the
//!   shading normal allows but the geometric surface does not (it would cross the surface the
//!   wrong way) ends the path: nothing passes through an opaque surface.
//! - **Termination:** after [`ROULETTE_START_BOUNCE`] bounces, Russian roulette keeps a path
//!   with probability `q = min(max channel of the weight, ROULETTE_MAX_SURVIVAL)` and divides
//!   its weight by `q` (unbiased); `render.max_bounces` caps the scatterings.
//! - **Random numbers:** the camera ray is the `shade` integrator's (the same stratified
//!   sub-pixel jitter), the rest come from the counter-based sampler of `sampler.rs`; both are pure
//!   functions of (seed, pixel, sample, bounce, dimension).
//!
//! AOVs: `direct` is the sun's next-event term at the first hit (the same value as the `shade`
//! integrator's `direct` for the same ray); `indirect` is everything else, the sky seen directly
//! or after any number of bounces and the sun after at least one; of it, `ambient` is the sky
//! background seen directly by the camera ray only. `combined = direct + indirect` as for
//! `shade`; depth and normal are those of the first hit.

use glam::Vec3;

use super::sampler::{PathSampler, DIM_DIR_U, DIM_DIR_V, DIM_LOBE, DIM_ROULETTE};
use super::surface::{intersect, sun_direct, Material, SurfaceHit};
use super::{PreparedScene, Sample};
use crate::tile::{Tile, TileSums};
use crate::trace::{Ray, RAY_EPSILON_M};

/// Bounces (scatterings) a path makes before Russian roulette may end it: the first few carry
/// most of the light, and their weights are close to the albedos.
pub const ROULETTE_START_BOUNCE: u32 = 3;

/// The highest survival probability of Russian roulette. Below 1, so that a path through
/// surfaces that absorb nothing (a white furnace) still ends, after about 20 bounces on
/// average, instead of always running to `render.max_bounces`.
pub const ROULETTE_MAX_SURVIVAL: f32 = 0.95;

/// The sums of samples `samples` of `tile` with the path integrator.
pub(super) fn render_tile(
    ps: &PreparedScene,
    tile: Tile,
    samples: std::ops::Range<u32>,
) -> TileSums {
    let seed = ps.scene.render.seed;
    let max_bounces = ps.scene.render.max_bounces;
    super::render_samples(ps, tile, samples, |ray, pixel, sample| {
        trace_path(ps, ray, PathSampler::new(seed, pixel, sample), max_bounces)
    })
}

/// The radiance one path from the camera ray `camera_ray` brings back, split into the AOVs.
fn trace_path(
    ps: &PreparedScene,
    camera_ray: Ray,
    sampler: PathSampler,
    max_bounces: u32,
) -> Sample {
    let sky_l = Vec3::from(ps.scene.sky_radiance());
    let mut out = Sample::default();
    // The path weight: product of BSDF · cos / pdf (and 1/q of each roulette survival).
    let mut throughput = Vec3::ONE;
    let mut ray = camera_ray;
    let mut bounce = 0u32;
    loop {
        out.rays += 1;
        let Some(mut hit) = intersect(ps, ray) else {
            let sky = throughput * sky_l;
            if bounce == 0 {
                out.ambient = sky;
            }
            out.indirect += sky;
            break;
        };
        if bounce == 0 {
            out.depth = Some(hit.t);
            out.normal = hit.n;
        } else {
            // A short segment far from the origin: the offset must also clear the rounding of
            // the hit point's coordinates. (The first hit keeps the `shade` integrator's offset,
            // so that the two `direct` terms are the same numbers.)
            hit.offset_m = RAY_EPSILON_M * (1.0 + hit.t.max(hit.p.abs().max_element()));
        }
        let (sun, shadow_rays) = sun_direct(ps, &hit);
        out.rays += shadow_rays;
        if bounce == 0 {
            out.direct = sun;
        } else {
            out.indirect += throughput * sun;
        }
        if bounce == max_bounces {
            break;
        }
        let Some((dir, weight, side)) = scatter(&hit, &sampler, bounce) else {
            break;
        };
        throughput *= weight;
        if bounce >= ROULETTE_START_BOUNCE {
            let q = throughput.max_element().min(ROULETTE_MAX_SURVIVAL);
            // False also for a weight that is zero or not a number: such paths end.
            let survives = sampler.uniform(bounce, DIM_ROULETTE) < q;
            if !survives {
                break;
            }
            throughput /= q;
        } else {
            let carries_light = throughput.max_element() > 0.0;
            if !carries_light {
                break;
            }
        }
        ray = Ray {
            origin: hit.p + side * hit.offset_m,
            dir,
        };
        bounce += 1;
    }
    out
}

/// Samples the direction a path leaves `hit` in: `(direction, BSDF · cos / pdf, the unit
/// normal of the side it leaves from)`, or `None` when the path ends there (a black leaf, or a
/// direction that would cross the surface the wrong way).
#[inline]
fn scatter(hit: &SurfaceHit, sampler: &PathSampler, bounce: u32) -> Option<(Vec3, Vec3, Vec3)> {
    // `n` and `geo_n` face the side the path arrived from.
    let (lobe_n, weight, leaves_front) = match hit.material {
        Material::Ground | Material::Bark => (hit.n, hit.albedo, true),
        Material::Leaf => {
            let reflectance = hit.albedo;
            let transmittance = hit.albedo * hit.leaf_t_over_r;
            let (r_sum, t_sum) = (reflectance.element_sum(), transmittance.element_sum());
            if r_sum + t_sum <= 0.0 {
                // A black leaf absorbs the path.
                return None;
            }
            let p_reflect = r_sum / (r_sum + t_sum);
            if sampler.uniform(bounce, DIM_LOBE) < p_reflect {
                (hit.n, reflectance / p_reflect, true)
            } else {
                (-hit.n, transmittance / (1.0 - p_reflect), false)
            }
        }
    };
    let dir = cosine_direction(
        lobe_n,
        sampler.uniform(bounce, DIM_DIR_U),
        sampler.uniform(bounce, DIM_DIR_V),
    );
    let cos_geo = dir.dot(hit.geo_n);
    let (on_its_side, side) = if leaves_front {
        (cos_geo > 0.0, hit.geo_n)
    } else {
        (cos_geo < 0.0, -hit.geo_n)
    };
    on_its_side.then_some((dir, weight, side))
}

/// The unit direction of the cosine-weighted hemisphere around the unit normal `n` (pdf
/// `cos θ / π`) at the uniform numbers `u`, `v` in [0, 1): Malley's method, a uniform point of
/// the unit disc (radius √u, angle 2πv) lifted onto the hemisphere.
#[inline]
fn cosine_direction(n: Vec3, u: f32, v: f32) -> Vec3 {
    let (tangent, bitangent) = n.any_orthonormal_pair();
    let r = u.sqrt();
    let (sin_phi, cos_phi) = (std::f32::consts::TAU * v).sin_cos();
    let z = (1.0 - u).max(0.0).sqrt();
    (tangent * (r * cos_phi) + bitangent * (r * sin_phi) + n * z).normalize()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Moments of the cosine-weighted hemisphere: E[cos θ] = 2/3 and E[cos² θ] = 1/2, and no
    /// direction below the surface; the tolerance is 5 standard errors of the sample means
    /// (Var cos θ = 1/18, Var cos² θ = 1/12 for the pdf cos θ / π).
    #[test]
    fn cosine_directions_have_the_cosine_moments() {
        let n = Vec3::new(0.3, -0.5, 0.8).normalize();
        let s = PathSampler::new(3, 17, 0);
        let count = 20_000u32;
        let (mut m1, mut m2) = (0.0f64, 0.0f64);
        for i in 0..count {
            let d = cosine_direction(n, s.uniform(i, DIM_DIR_U), s.uniform(i, DIM_DIR_V));
            assert!((d.length() - 1.0).abs() < 1e-5);
            let c = f64::from(d.dot(n));
            assert!(c >= 0.0, "direction below the surface: cos = {c}");
            m1 += c;
            m2 += c * c;
        }
        let k = f64::from(count);
        let (m1, m2) = (m1 / k, m2 / k);
        assert!(
            (m1 - 2.0 / 3.0).abs() < 5.0 * (1.0 / 18.0 / k).sqrt(),
            "E[cos] = {m1}"
        );
        assert!(
            (m2 - 0.5).abs() < 5.0 * (1.0 / 12.0 / k).sqrt(),
            "E[cos²] = {m2}"
        );
    }
}
