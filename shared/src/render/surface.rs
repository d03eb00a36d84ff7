//! What a ray hits and how that surface takes the sun, shared by both integrators: the closest
//! hit among the trees and the ground plane z = 0 ([`intersect`]), the material there (two-sided
//! leaf, bark, ground) with its texel albedo and normals ([`SurfaceHit`]), and the sun's
//! next-event term with its shadow ray ([`sun_direct`]). The `shade` and `path` integrators both
//! evaluate their first hit through these functions, so their `direct` AOVs are the same numbers
//! for the same primary rays.

use glam::Vec3;

use super::PreparedScene;
use crate::accel::cols_to_affine;
use crate::trace::{self, Ray, RAY_EPSILON_M};

/// What the surface at a hit is made of.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Material {
    /// A leaf triangle: two-sided, reflects `albedo` on the side the ray came from and transmits
    /// `albedo ⊙ T/R` (its species' ratio, [`SurfaceHit::leaf_t_over_r`]) to the other side.
    Leaf,
    /// A bark triangle: opaque Lambertian with the texel albedo.
    Bark,
    /// The ground plane: opaque Lambertian with `ground.albedo`.
    Ground,
}

/// A ray's closest hit, with what shading needs.
#[derive(Clone, Copy, Debug)]
pub(super) struct SurfaceHit {
    /// Distance along the ray, metres for a unit direction.
    pub t: f32,
    /// The hit point, world space.
    pub p: Vec3,
    /// The unit shading normal (interpolated, world space), flipped to the side the ray came
    /// from.
    pub n: Vec3,
    /// The unit geometric normal, flipped to the side the ray came from: the side a ray leaving
    /// the surface starts on is decided with it.
    pub geo_n: Vec3,
    /// Linear RGB albedo: the texel's colour for trees, `ground.albedo` for the ground.
    pub albedo: Vec3,
    /// The surface kind.
    pub material: Material,
    /// Leaf transmittance over reflectance per channel of the hit tree's species
    /// (`PreparedScene::leaf_t_over_r`); zero for the ground.
    pub leaf_t_over_r: Vec3,
    /// Index into `accel.instances` of the tree hit (0 for the ground, where it is unused).
    pub instance: u32,
    /// How far off the surface rays leaving it start, metres: `RAY_EPSILON_M · (1 + t)`, which
    /// steps over the surface at the distance it was seen from (the path integrator widens it
    /// for short segments far from the origin).
    pub offset_m: f32,
}

/// The closest surface along `ray` (unit direction): a tree (alpha-tested inside traversal, so
/// cut-out texels let the ray through) or the ground plane; `None` when the ray escapes to the
/// sky.
#[inline]
pub(super) fn intersect(ps: &PreparedScene, ray: Ray) -> Option<SurfaceHit> {
    let accel = &ps.accel;
    let ground_t = trace::ground_hit(ray).unwrap_or(f32::INFINITY);
    match trace::closest_hit(accel, ray, RAY_EPSILON_M, ground_t) {
        Some(h) => {
            let g = &accel.triangles[h.triangle as usize];
            let inst = &accel.instances[h.instance as usize];
            let world_from_object = cols_to_affine(&inst.world_from_object);
            let s = &accel.shading[h.triangle as usize];
            let (u, v) = (h.u, h.v);
            let n_obj = Vec3::from(s.normals[0]) * (1.0 - u - v)
                + Vec3::from(s.normals[1]) * u
                + Vec3::from(s.normals[2]) * v;
            // Uniform scale and rotation only: the normal transforms like a vector.
            let mut n = world_from_object
                .transform_vector3(n_obj)
                .normalize_or_zero();
            let mut geo_n = world_from_object
                .transform_vector3(Vec3::from(g.e1).cross(Vec3::from(g.e2)))
                .normalize_or_zero();
            if n == Vec3::ZERO {
                n = geo_n;
            }
            if n.dot(ray.dir) > 0.0 {
                n = -n;
            }
            if geo_n.dot(ray.dir) > 0.0 {
                geo_n = -geo_n;
            }
            let uv = trace::interpolate_uv(accel, h.triangle, u, v);
            Some(SurfaceHit {
                t: h.t,
                p: ray.origin + ray.dir * h.t,
                n,
                geo_n,
                albedo: texel_linear(accel.texel(g.texture, uv.into())),
                material: if g.is_leaf != 0 {
                    Material::Leaf
                } else {
                    Material::Bark
                },
                leaf_t_over_r: ps.leaf_t_over_r[inst.species as usize],
                instance: h.instance,
                offset_m: RAY_EPSILON_M * (1.0 + h.t),
            })
        }
        None if ground_t.is_finite() => Some(SurfaceHit {
            t: ground_t,
            p: ray.origin + ray.dir * ground_t,
            n: Vec3::Z,
            geo_n: Vec3::Z,
            albedo: Vec3::from(ps.scene.ground.albedo),
            material: Material::Ground,
            leaf_t_over_r: Vec3::ZERO,
            instance: 0,
            offset_m: RAY_EPSILON_M * (1.0 + ground_t),
        }),
        None => None,
    }
}

/// The radiance that the sun, a delta directional light, sends off `hit` back along the ray
/// (next-event estimation with one shadow ray), and the number of rays cast for it (0 or 1).
///
/// On the side facing the sun a surface reflects `albedo · E_sun cos θ / π`; a leaf lit from
/// behind transmits `albedo ⊙ T/R · E_sun |cos θ| / π` (T/R of its species); bark and ground lit from behind get
/// nothing. The shadow ray starts [`SurfaceHit::offset_m`] off the surface on the sun's side.
#[inline]
pub(super) fn sun_direct(ps: &PreparedScene, hit: &SurfaceHit) -> (Vec3, u64) {
    let sun = ps.sun_dir;
    let cos_sun = hit.n.dot(sun);
    let (side_factor, cos, offset_n) = if cos_sun > 0.0 {
        (Vec3::ONE, cos_sun, hit.n)
    } else if cos_sun < 0.0 && hit.material == Material::Leaf {
        (hit.leaf_t_over_r, -cos_sun, -hit.n)
    } else {
        // Grazing, or bark and ground lit from behind.
        return (Vec3::ZERO, 0);
    };
    let shadow = Ray {
        origin: hit.p + offset_n * hit.offset_m,
        dir: sun,
    };
    if trace::occluded(&ps.accel, shadow, 0.0, f32::INFINITY) {
        return (Vec3::ZERO, 1);
    }
    let sun_e = Vec3::from(ps.scene.sun_irradiance());
    (
        hit.albedo * side_factor * sun_e * (cos / std::f32::consts::PI),
        1,
    )
}

/// Linear RGB of an sRGB texel.
#[inline]
pub(super) fn texel_linear(t: [u8; 4]) -> Vec3 {
    Vec3::new(
        crate::texture::srgb_to_linear(t[0]),
        crate::texture::srgb_to_linear(t[1]),
        crate::texture::srgb_to_linear(t[2]),
    )
}
