//! The CPU ray tracer: the camera model, the counter-based sample hash, ray–box and ray–triangle
//! tests, and two-level traversal (top level over instances, bottom level per species) with the
//! leaf alpha test done inside traversal, for closest hits (primary rays) and any hits (shadow
//! rays). It walks the same flattened arrays as the GPU kernels ([`crate::accel`]), with the same
//! arithmetic, so the two backends agree hit for hit.

use glam::{Vec2, Vec3};

use crate::accel::{cols_to_affine, BvhNode, SceneAccel};
use crate::scene::Camera;
use crate::texture::ALPHA_CUTOFF;

/// Depth of the fixed traversal stack, per level. obvhs BVHs over the presets stay far below it;
/// a deeper tree makes traversal skip nodes rather than overflow (checked in debug builds).
pub const STACK_DEPTH: usize = 64;

/// Primary rays start this far in front of the camera and secondary rays this far off the
/// surface, metres, to step over self-intersection.
pub const RAY_EPSILON_M: f32 = 1e-4;

/// A ray; `dir` need not be unit length in object space (t stays comparable across levels).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    /// Origin.
    pub origin: Vec3,
    /// Direction.
    pub dir: Vec3,
}

/// A closest hit on a tree.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Distance along the ray (in units of the world ray's direction).
    pub t: f32,
    /// Index into [`SceneAccel::instances`].
    pub instance: u32,
    /// Index into [`SceneAccel::triangles`].
    pub triangle: u32,
    /// Barycentric coordinate of the second vertex.
    pub u: f32,
    /// Barycentric coordinate of the third vertex.
    pub v: f32,
}

/// Counters of the work one traversal did (for benchmarks and the GPU parity report).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TraversalStats {
    /// Rays traced.
    pub rays: u64,
}

/// The camera's orthonormal frame and image plane scale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraFrame {
    /// Eye position.
    pub origin: Vec3,
    /// Unit viewing direction.
    pub forward: Vec3,
    /// Unit vector to the right of the image, scaled by the half-width of the image plane at
    /// distance 1.
    pub right: Vec3,
    /// Unit vector up the image, scaled by the half-height of the image plane at distance 1.
    pub up: Vec3,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl CameraFrame {
    /// The frame of a validated camera (z is up).
    pub fn new(c: &Camera) -> Self {
        let origin = Vec3::from(c.position);
        let forward = (Vec3::from(c.look_at) - origin).normalize();
        let right = forward.cross(Vec3::Z).normalize();
        let up = right.cross(forward);
        let half_h = (c.vertical_fov_deg.to_radians() * 0.5).tan();
        let half_w = half_h * c.width as f32 / c.height as f32;
        Self {
            origin,
            forward,
            right: right * half_w,
            up: up * half_h,
            width: c.width,
            height: c.height,
        }
    }

    /// The unit-direction primary ray through image position (`x`, `y`) in pixels, y down.
    #[inline]
    pub fn ray(&self, x: f32, y: f32) -> Ray {
        let sx = 2.0 * x / self.width as f32 - 1.0;
        let sy = 1.0 - 2.0 * y / self.height as f32;
        Ray {
            origin: self.origin,
            dir: (self.forward + self.right * sx + self.up * sy).normalize(),
        }
    }
}

/// PCG-style 32-bit integer hash (O'Neill's PCG output permutation on an LCG step). Used for
/// every random number, so the CPU and GPU backends draw the same values.
#[inline]
pub fn hash_u32(x: u32) -> u32 {
    let state = x.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

/// The uniform random number in [0, 1) of dimension `dim` of sample `sample` of pixel `pixel`
/// (index `y * width + x`) under `seed`: a pure function of its arguments (Decision 4).
#[inline]
pub fn sample_random(seed: u64, pixel: u32, sample: u32, dim: u32) -> f32 {
    let h = hash_u32(
        (seed as u32)
            ^ hash_u32(
                (seed >> 32) as u32
                    ^ hash_u32(pixel ^ hash_u32(sample.wrapping_mul(16).wrapping_add(dim))),
            ),
    );
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Sub-pixel position of sample `i` of `n`: stratified on a `kx × ky` grid (`kx = ⌈√n⌉`,
/// `ky = ⌈n / kx⌉`) with a hashed jitter inside the stratum.
#[inline]
pub fn stratified_offset(seed: u64, pixel: u32, i: u32, n: u32) -> Vec2 {
    let kx = (n as f32).sqrt().ceil() as u32;
    let ky = n.div_ceil(kx);
    let (cx, cy) = (i % kx, i / kx);
    let jx = sample_random(seed, pixel, i, 0);
    let jy = sample_random(seed, pixel, i, 1);
    Vec2::new((cx as f32 + jx) / kx as f32, (cy as f32 + jy) / ky as f32)
}

/// Slab test: entry distance of the ray into the box, or `f32::INFINITY` on a miss or when the
/// box lies beyond `t_max`.
#[inline]
fn ray_box(node: &BvhNode, origin: Vec3, inv_dir: Vec3, t_max: f32) -> f32 {
    let t1 = (Vec3::from(node.min) - origin) * inv_dir;
    let t2 = (Vec3::from(node.max) - origin) * inv_dir;
    let t_near = t1.min(t2).max_element().max(0.0);
    let t_far = t1.max(t2).min_element().min(t_max);
    if t_near <= t_far {
        t_near
    } else {
        f32::INFINITY
    }
}

/// Möller–Trumbore, two-sided. Returns `(t, u, v)` for `t_min < t < t_max`.
#[inline]
pub fn ray_triangle(
    origin: Vec3,
    dir: Vec3,
    v0: Vec3,
    e1: Vec3,
    e2: Vec3,
    t_min: f32,
    t_max: f32,
) -> Option<(f32, f32, f32)> {
    let p = dir.cross(e2);
    let det = e1.dot(p);
    if det.abs() < 1e-20 {
        return None;
    }
    let inv = 1.0 / det;
    let s = origin - v0;
    let u = s.dot(p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = s.cross(e1);
    let v = dir.dot(q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let t = e2.dot(q) * inv;
    (t > t_min && t < t_max).then_some((t, u, v))
}

/// Whether the surface of triangle `tri` at barycentrics (u, v) stops a ray: bark always, leaves
/// where the leaf texture's alpha reaches [`ALPHA_CUTOFF`].
#[inline]
pub fn surface_is_solid(accel: &SceneAccel, tri: u32, u: f32, v: f32) -> bool {
    let g = &accel.triangles[tri as usize];
    if g.is_leaf == 0 {
        return true;
    }
    let uv = interpolate_uv(accel, tri, u, v);
    accel.texel(g.texture, uv.into())[3] >= ALPHA_CUTOFF
}

/// Texture coordinates of triangle `tri` at barycentrics (u, v).
#[inline]
pub fn interpolate_uv(accel: &SceneAccel, tri: u32, u: f32, v: f32) -> Vec2 {
    let s = &accel.shading[tri as usize];
    Vec2::from(s.uvs[0]) * (1.0 - u - v) + Vec2::from(s.uvs[1]) * u + Vec2::from(s.uvs[2]) * v
}

/// Walks one BVH from `root` with a fixed stack, calling `leaf(first, count, t_max)` for each
/// leaf the ray reaches; `leaf` returns the new `t_max` (or a negative value to stop).
#[inline]
fn walk(
    nodes: &[BvhNode],
    root: u32,
    origin: Vec3,
    dir: Vec3,
    mut t_max: f32,
    mut leaf: impl FnMut(u32, u32, f32) -> f32,
) -> f32 {
    let inv_dir = dir.recip();
    let mut stack = [0u32; STACK_DEPTH];
    let mut sp = 0usize;
    let mut node_id = root;
    loop {
        let node = &nodes[node_id as usize];
        if node.prim_count > 0 {
            t_max = leaf(node.first_index, node.prim_count, t_max);
            if t_max < 0.0 {
                return t_max;
            }
        } else {
            let (a, b) = (node.first_index, node.first_index + 1);
            let ta = ray_box(&nodes[a as usize], origin, inv_dir, t_max);
            let tb = ray_box(&nodes[b as usize], origin, inv_dir, t_max);
            let (near, far, t_near, t_far) = if ta <= tb {
                (a, b, ta, tb)
            } else {
                (b, a, tb, ta)
            };
            if t_near.is_finite() {
                if t_far.is_finite() {
                    debug_assert!(sp < STACK_DEPTH, "BVH deeper than the traversal stack");
                    if sp < STACK_DEPTH {
                        stack[sp] = far;
                        sp += 1;
                    }
                }
                node_id = near;
                continue;
            }
        }
        if sp == 0 {
            return t_max;
        }
        sp -= 1;
        node_id = stack[sp];
    }
}

/// Closest hit on any tree along `ray` with `t` in (`RAY_EPSILON_M`·0, `t_max`), alpha-tested.
pub fn closest_hit(accel: &SceneAccel, ray: Ray, t_min: f32, t_max: f32) -> Option<Hit> {
    if accel.instances.is_empty() {
        return None;
    }
    let mut best: Option<Hit> = None;
    walk(
        &accel.tlas_nodes,
        0,
        ray.origin,
        ray.dir,
        t_max,
        |first, count, mut t_max| {
            for inst_id in first..first + count {
                let inst = &accel.instances[inst_id as usize];
                let object_from_world = cols_to_affine(&inst.object_from_world);
                let o = object_from_world.transform_point3(ray.origin);
                let d = object_from_world.transform_vector3(ray.dir);
                t_max = walk(
                    &accel.blas_nodes,
                    inst.root_node,
                    o,
                    d,
                    t_max,
                    |tf, tc, mut t_max| {
                        for tri in tf..tf + tc {
                            let g = &accel.triangles[tri as usize];
                            if let Some((t, u, v)) = ray_triangle(
                                o,
                                d,
                                g.v0.into(),
                                g.e1.into(),
                                g.e2.into(),
                                t_min,
                                t_max,
                            ) {
                                if surface_is_solid(accel, tri, u, v) {
                                    t_max = t;
                                    best = Some(Hit {
                                        t,
                                        instance: inst_id,
                                        triangle: tri,
                                        u,
                                        v,
                                    });
                                }
                            }
                        }
                        t_max
                    },
                );
            }
            t_max
        },
    );
    best
}

/// Whether anything solid lies along `ray` with `t` in (`t_min`, `t_max`) (a shadow ray).
pub fn occluded(accel: &SceneAccel, ray: Ray, t_min: f32, t_max: f32) -> bool {
    if accel.instances.is_empty() {
        return false;
    }
    let mut hit = false;
    walk(
        &accel.tlas_nodes,
        0,
        ray.origin,
        ray.dir,
        t_max,
        |first, count, t_max| {
            for inst_id in first..first + count {
                let inst = &accel.instances[inst_id as usize];
                let object_from_world = cols_to_affine(&inst.object_from_world);
                let o = object_from_world.transform_point3(ray.origin);
                let d = object_from_world.transform_vector3(ray.dir);
                walk(
                    &accel.blas_nodes,
                    inst.root_node,
                    o,
                    d,
                    t_max,
                    |tf, tc, t_max| {
                        for tri in tf..tf + tc {
                            let g = &accel.triangles[tri as usize];
                            if let Some((_, u, v)) = ray_triangle(
                                o,
                                d,
                                g.v0.into(),
                                g.e1.into(),
                                g.e2.into(),
                                t_min,
                                t_max,
                            ) {
                                if surface_is_solid(accel, tri, u, v) {
                                    hit = true;
                                    return -1.0;
                                }
                            }
                        }
                        t_max
                    },
                );
                if hit {
                    return -1.0;
                }
            }
            t_max
        },
    );
    hit
}

/// Distance to the ground plane z = 0 along `ray`, if it goes down towards it from above.
#[inline]
pub fn ground_hit(ray: Ray) -> Option<f32> {
    (ray.dir.z < 0.0 && ray.origin.z > 0.0).then(|| -ray.origin.z / ray.dir.z)
}
