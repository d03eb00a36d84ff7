//! The CPU ray tracer: the camera model, the counter-based sample hash, ray–box and ray–triangle
//! tests, and two-level traversal (top level over instances, bottom level per species) with the
//! leaf alpha test done inside traversal, for closest hits (primary rays) and any hits (shadow
//! rays). It walks the same flattened arrays as the GPU kernels ([`crate::accel`]), with the same
//! arithmetic, so the two backends agree hit for hit.

use glam::{BVec4A, Mat4, Vec2, Vec3, Vec4};

use crate::accel::{BvhNode, SceneAccel};
use crate::scene::Camera;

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

/// Lanes x, y, z of a [`Vec4`] (the slab test's mask).
const XYZ: BVec4A = BVec4A::new(true, true, true, false);

/// A ray's slab-test constants in SIMD lanes: x, y, z hold the origin and the inverse direction,
/// lane w of the origin is 0 (lane w of the inverse direction takes `t_max` at each test).
#[derive(Clone, Copy, Debug)]
struct RaySlabs {
    origin: Vec4,
    inv_dir: Vec4,
}

impl RaySlabs {
    #[inline]
    fn new(origin: Vec3, dir: Vec3) -> Self {
        Self {
            origin: origin.extend(0.0),
            inv_dir: dir.recip().extend(0.0),
        }
    }
}

/// Slab distances of the ray to the planes of one box: `(t1, t2)` for the min and max corners.
///
/// The box is read as two 4-lane vectors straight from the node (`min, prim_count` and
/// `max, first_index`). Lane w is replaced so that it carries the `t_max` clamp: `min.w = −1`,
/// `max.w = 1`, `origin.w = 0` and `inv_dir.w = t_max` give `t1.w = −t_max ≤ 0` and
/// `t2.w = t_max` (no `0 · ∞` even when `t_max` is infinite, and no denormal index bits in the
/// arithmetic).
#[inline]
fn slab_distances(node: &BvhNode, ray: &RaySlabs, inv_dir: Vec4) -> (Vec4, Vec4) {
    let words: &[f32; 8] = bytemuck::cast_ref(node);
    let lo = Vec4::select(XYZ, Vec4::from_slice(&words[0..4]), Vec4::NEG_W);
    let hi = Vec4::select(XYZ, Vec4::from_slice(&words[4..8]), Vec4::W);
    ((lo - ray.origin) * inv_dir, (hi - ray.origin) * inv_dir)
}

/// Slab test of both children of an inner node (`a`, `b`): the entry distance of the
/// ray into each, or `f32::INFINITY` on a miss or when the box lies beyond `t_max`.
///
/// The four horizontal reductions (max of the near distances, min of the far ones, per child)
/// are done at once: a 4×4 transpose and three lane-wise maxima, the far distances negated so
/// that their min is a max. Per child this is `max(t_near_xyz, 0)` and `min(t_far_xyz, t_max)`
/// from the same IEEE operations as the scalar `(bound − origin) · inv_dir` slab test, hence the
/// same decisions.
#[inline]
fn ray_box_pair(a: &BvhNode, b: &BvhNode, ray: &RaySlabs, t_max: f32) -> (f32, f32) {
    let inv_dir = Vec4::select(XYZ, ray.inv_dir, Vec4::splat(t_max));
    let (t1a, t2a) = slab_distances(a, ray, inv_dir);
    let (t1b, t2b) = slab_distances(b, ray, inv_dir);
    let m = Mat4::from_cols(t1a.min(t2a), t1b.min(t2b), -t1a.max(t2a), -t1b.max(t2b)).transpose();
    let r = m.x_axis.max(m.y_axis).max(m.z_axis.max(m.w_axis));
    let (near_a, near_b) = (r.x.max(0.0), r.y.max(0.0));
    let (far_a, far_b) = (-r.z, -r.w);
    (
        if near_a <= far_a {
            near_a
        } else {
            f32::INFINITY
        },
        if near_b <= far_b {
            near_b
        } else {
            f32::INFINITY
        },
    )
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
/// where the leaf texture's alpha reaches [`crate::texture::ALPHA_CUTOFF`] (read from
/// [`SceneAccel::solid_bits`]).
#[inline]
pub fn surface_is_solid(accel: &SceneAccel, tri: u32, u: f32, v: f32) -> bool {
    let g = &accel.triangles[tri as usize];
    if g.is_leaf == 0 {
        return true;
    }
    let uv = interpolate_uv(accel, tri, u, v);
    accel.texel_is_solid(g.texture, uv.into())
}

/// Texture coordinates of triangle `tri` at barycentrics (u, v).
#[inline]
pub fn interpolate_uv(accel: &SceneAccel, tri: u32, u: f32, v: f32) -> Vec2 {
    let s = &accel.shading[tri as usize];
    Vec2::from(s.uvs[0]) * (1.0 - u - v) + Vec2::from(s.uvs[1]) * u + Vec2::from(s.uvs[2]) * v
}

/// A traversal stack: node index and entry distance of each deferred far child.
type TraversalStack = [(u32, f32); STACK_DEPTH];

/// An empty [`TraversalStack`].
const EMPTY_STACK: TraversalStack = [(0, 0.0); STACK_DEPTH];

/// Walks one BVH from `root` with the fixed `stack` (its contents on entry do not matter),
/// calling `leaf(first, count, t_max)` for each leaf the ray reaches; `leaf` returns the new
/// `t_max` (or a negative value to stop).
///
/// The far child goes on the stack with its entry distance; when it is popped after `t_max` has
/// shrunk below that distance it is dropped without a visit. That is the same decision a fresh
/// box test at the current `t_max` would take (the entry distance does not depend on `t_max`), so
/// the hits found are unchanged; only wasted visits go.
#[inline]
fn walk(
    nodes: &[BvhNode],
    root: u32,
    origin: Vec3,
    dir: Vec3,
    mut t_max: f32,
    stack: &mut TraversalStack,
    mut leaf: impl FnMut(u32, u32, f32) -> f32,
) -> f32 {
    let slabs = RaySlabs::new(origin, dir);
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
            let (ta, tb) = ray_box_pair(&nodes[a as usize], &nodes[b as usize], &slabs, t_max);
            let (near, far, t_near, t_far) = if ta <= tb {
                (a, b, ta, tb)
            } else {
                (b, a, tb, ta)
            };
            if t_near.is_finite() {
                if t_far.is_finite() {
                    debug_assert!(sp < STACK_DEPTH, "BVH deeper than the traversal stack");
                    if sp < STACK_DEPTH {
                        stack[sp] = (far, t_far);
                        sp += 1;
                    }
                }
                node_id = near;
                continue;
            }
        }
        loop {
            if sp == 0 {
                return t_max;
            }
            sp -= 1;
            let (id, t_entry) = stack[sp];
            if t_entry <= t_max {
                node_id = id;
                break;
            }
        }
    }
}

/// Object-space origin and direction of `ray` in instance `inst_id`.
#[inline]
fn ray_in_instance(accel: &SceneAccel, inst_id: u32, ray: Ray) -> (Vec3, Vec3) {
    let object_from_world = &accel.object_from_world[inst_id as usize];
    (
        object_from_world.transform_point3(ray.origin),
        object_from_world.transform_vector3(ray.dir),
    )
}

/// Closest hit on any tree along `ray` with `t` in (`t_min`, `t_max`), alpha-tested.
pub fn closest_hit(accel: &SceneAccel, ray: Ray, t_min: f32, t_max: f32) -> Option<Hit> {
    if accel.instances.is_empty() {
        return None;
    }
    let mut best: Option<Hit> = None;
    // Bottom-level walks never nest, so they share one stack.
    let mut tlas_stack = EMPTY_STACK;
    let mut blas_stack = EMPTY_STACK;
    walk(
        &accel.tlas_nodes,
        0,
        ray.origin,
        ray.dir,
        t_max,
        &mut tlas_stack,
        |first, count, mut t_max| {
            for inst_id in first..first + count {
                let (o, d) = ray_in_instance(accel, inst_id, ray);
                t_max = walk(
                    &accel.blas_nodes,
                    accel.instances[inst_id as usize].root_node,
                    o,
                    d,
                    t_max,
                    &mut blas_stack,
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

/// Whether instance `inst_id` has anything solid along `ray` with `t` in (`t_min`, `t_max`).
fn instance_occludes(
    accel: &SceneAccel,
    inst_id: u32,
    ray: Ray,
    t_min: f32,
    t_max: f32,
    stack: &mut TraversalStack,
) -> bool {
    let (o, d) = ray_in_instance(accel, inst_id, ray);
    let mut hit = false;
    walk(
        &accel.blas_nodes,
        accel.instances[inst_id as usize].root_node,
        o,
        d,
        t_max,
        stack,
        |tf, tc, t_max| {
            for tri in tf..tf + tc {
                let g = &accel.triangles[tri as usize];
                if let Some((_, u, v)) =
                    ray_triangle(o, d, g.v0.into(), g.e1.into(), g.e2.into(), t_min, t_max)
                {
                    if surface_is_solid(accel, tri, u, v) {
                        hit = true;
                        return -1.0;
                    }
                }
            }
            t_max
        },
    );
    hit
}

thread_local! {
    /// The instance that blocked this thread's last occluded shadow ray (`u32::MAX`: none).
    /// Neighbouring pixels' shadow rays, traced one after the other on the same thread, are
    /// mostly blocked by the same tree, so [`occluded`] tries it before walking the top level.
    /// Only the order of the tests depends on it, never the answer: an any-hit query is true
    /// exactly when some instance blocks the ray, whichever is found first.
    static LAST_OCCLUDER: std::cell::Cell<u32> = const { std::cell::Cell::new(u32::MAX) };
}

/// Whether anything solid lies along `ray` with `t` in (`t_min`, `t_max`) (a shadow ray).
pub fn occluded(accel: &SceneAccel, ray: Ray, t_min: f32, t_max: f32) -> bool {
    if accel.instances.is_empty() {
        return false;
    }
    let mut blas_stack = EMPTY_STACK;
    let last = LAST_OCCLUDER.with(std::cell::Cell::get);
    if (last as usize) < accel.instances.len()
        && instance_occludes(accel, last, ray, t_min, t_max, &mut blas_stack)
    {
        return true;
    }
    let mut tlas_stack = EMPTY_STACK;
    let mut blocker = None;
    walk(
        &accel.tlas_nodes,
        0,
        ray.origin,
        ray.dir,
        t_max,
        &mut tlas_stack,
        |first, count, t_max| {
            for inst_id in first..first + count {
                if inst_id != last
                    && instance_occludes(accel, inst_id, ray, t_min, t_max, &mut blas_stack)
                {
                    blocker = Some(inst_id);
                    return -1.0;
                }
            }
            t_max
        },
    );
    match blocker {
        Some(inst_id) => {
            LAST_OCCLUDER.with(|c| c.set(inst_id));
            true
        }
        None => false,
    }
}

/// Distance to the ground plane z = 0 along `ray`, if it goes down towards it from above.
#[inline]
pub fn ground_hit(ray: Ray) -> Option<f32> {
    (ray.dir.z < 0.0 && ray.origin.z > 0.0).then(|| -ray.origin.z / ray.dir.z)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The plain scalar slab test that [`ray_box_pair`] must agree with.
    fn scalar_ray_box(node: &BvhNode, origin: Vec3, dir: Vec3, t_max: f32) -> f32 {
        let inv_dir = dir.recip();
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

    #[test]
    fn paired_simd_slab_test_agrees_with_the_scalar_one() {
        let mut state = 0x9E37_79B9_u32;
        let mut next = move || {
            state = hash_u32(state);
            (state >> 8) as f32 / 16_777_216.0
        };
        let mut v3 = |lo: f32, hi: f32| {
            Vec3::new(
                lo + (hi - lo) * next(),
                lo + (hi - lo) * next(),
                lo + (hi - lo) * next(),
            )
        };
        for i in 0..20_000u32 {
            let node = |c: Vec3, h: Vec3, prim_count: u32, first_index: u32| BvhNode {
                min: (c - h).into(),
                max: (c + h).into(),
                prim_count,
                first_index,
            };
            // Leaves and inner nodes, so lane w holds index bits of every kind.
            let a = node(v3(-4.0, 4.0), v3(0.0, 2.0), i % 5, i * 7919);
            let b = node(
                v3(-4.0, 4.0),
                v3(0.0, 2.0),
                (i + 2) % 5,
                u32::MAX >> (i % 9),
            );
            let origin = v3(-6.0, 6.0);
            let mut dir = v3(-1.0, 1.0);
            // Some axis-parallel rays (an infinite inverse direction).
            if i % 7 == 0 {
                dir.x = 0.0;
            }
            if i % 11 == 0 {
                dir.z = -0.0;
            }
            let t_max = match i % 3 {
                0 => f32::INFINITY,
                1 => 10.0 * v3(0.0, 1.0).x,
                _ => 0.0,
            };
            let slabs = RaySlabs::new(origin, dir);
            let (ta, tb) = ray_box_pair(&a, &b, &slabs, t_max);
            assert_eq!(ta, scalar_ray_box(&a, origin, dir, t_max), "ray {i}, box a");
            assert_eq!(tb, scalar_ray_box(&b, origin, dir, t_max), "ray {i}, box b");
        }
    }
}
