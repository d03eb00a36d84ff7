// Ray traversal: the camera model, the counter-based sample hash, ray–box and ray–triangle tests
// and the two-level walk (top level over instances, bottom level per species) over the flattened
// BVH2 arrays of sylva_core::accel, uploaded as they are, with the leaf alpha test inside the
// triangle loop. It mirrors sylva_core::trace operation for operation so that both backends find
// the same hits. Entry point `primary_hits_main` traces one closest hit per primary sample of the
// range `sample_begin..sample_end` (of `samples_per_pixel`: strata and hashes use the full count
// and the absolute sample index, as on the CPU, so a sample's ray does not depend on the range).
// shade.wgsl is appended to this file to form the tile-rendering module.

struct TraceParams {
    origin: vec3<f32>,
    image_width_px: u32,
    forward: vec3<f32>,
    image_height_px: u32,
    right: vec3<f32>,
    tile_x0: u32,
    up: vec3<f32>,
    tile_y0: u32,
    sun_dir: vec3<f32>,
    tile_width_px: u32,
    sun_irradiance: vec3<f32>,
    tile_height_px: u32,
    sky_radiance: vec3<f32>,
    samples_per_pixel: u32,
    ground_albedo: vec3<f32>,
    strata_x: u32,
    sample_begin: u32,
    sample_end: u32,
    _pad_leaf: u32,
    strata_y: u32,
    seed_lo: u32,
    seed_hi: u32,
    instance_count: u32,
    indirect_lb: u32,
    lb_chunk_words_log2: u32,
    scene_light: u32,
    scene_first_word: u32,
    alone_first: u32,
    scene_origin_m: vec3<f32>,
    scene_spacing_m: f32,
    scene_dims: vec3<u32>,
    _pad0: u32,
    scene_epsilon: vec3<f32>,
    _pad1: u32,
}

// Mirrors sylva_core::accel::BvhNode (32 bytes).
struct BvhNode {
    min: vec3<f32>,
    prim_count: u32,
    max: vec3<f32>,
    first_index: u32,
}

// Mirrors sylva_core::accel::TriangleGeom (48 bytes).
struct TriangleGeom {
    v0: vec3<f32>,
    texture: u32,
    e1: vec3<f32>,
    is_leaf: u32,
    e2: vec3<f32>,
    species: u32,
}

// Mirrors sylva_core::accel::TriangleShading (64 bytes).
struct TriangleShading {
    normals: array<f32, 9>,
    uvs: array<f32, 6>,
    _pad0: f32,
}

// Mirrors sylva_core::accel::InstanceData (112 bytes); transforms are 3×4 column-major.
struct InstanceData {
    world_from_object: array<f32, 12>,
    object_from_world: array<f32, 12>,
    root_node: u32,
    species: u32,
    rotation_rad: f32,
    scene_index: u32,
}

// Mirrors sylva_core::accel::TextureInfo (16 bytes).
struct TextureInfo {
    offset: u32,
    width: u32,
    height: u32,
    _pad0: u32,
}

// Entries of ShadeConstants.leaf_t_over_r (sylva_core::scene::MAX_SPECIES).
const MAX_SPECIES: u32 = 1024u;

struct ShadeConstants {
    // srgb_to_linear(v) for v = 0..255, component v % 4 of entry v / 4 (exactly the CPU's values).
    srgb_to_linear: array<vec4<f32>, 64>,
    // Leaf transmittance over reflectance (xyz) per species, indexed by InstanceData.species
    // (PreparedScene::leaf_t_over_r); w unused.
    leaf_t_over_r: array<vec4<f32>, MAX_SPECIES>,
}

@group(0) @binding(0) var<uniform> params: TraceParams;
@group(0) @binding(1) var<uniform> constants: ShadeConstants;
@group(0) @binding(2) var<storage, read> tlas_nodes: array<BvhNode>;
@group(0) @binding(3) var<storage, read> instances: array<InstanceData>;
@group(0) @binding(4) var<storage, read> blas_nodes: array<BvhNode>;
@group(0) @binding(5) var<storage, read> triangles: array<TriangleGeom>;
@group(0) @binding(6) var<storage, read> shading: array<TriangleShading>;
@group(0) @binding(7) var<storage, read> textures: array<TextureInfo>;
@group(0) @binding(8) var<storage, read> texels: array<u32>;
// primary_hits_main: 4 words per sample of the range (t bits, instance, triangle, 0); shade: 15
// per pixel.
@group(0) @binding(9) var<storage, read_write> output: array<u32>;

const STACK_DEPTH: u32 = 64u;
const RAY_EPSILON_M: f32 = 1e-4;
const ALPHA_CUTOFF: u32 = 128u;
const NO_HIT: u32 = 0xffffffffu;
// The largest finite f32 stands for "unbounded" (WGSL constants cannot be infinite); the host
// turns it back into infinity where it reaches an output (depth of sky pixels).
const INFINITY: f32 = 3.40282347e38;

struct Ray {
    origin: vec3<f32>,
    dir: vec3<f32>,
}

struct Hit {
    t: f32,
    instance: u32,
    triangle: u32,
    u: f32,
    v: f32,
}

fn hash_u32(x: u32) -> u32 {
    let state = x * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

fn sample_random(pixel: u32, sample: u32, dim: u32) -> f32 {
    let h = hash_u32(params.seed_lo ^ hash_u32(params.seed_hi ^ hash_u32(pixel ^ hash_u32(sample * 16u + dim))));
    return f32(h >> 8u) * (1.0 / 16777216.0);
}

fn stratified_offset(pixel: u32, i: u32) -> vec2<f32> {
    let kx = params.strata_x;
    let ky = params.strata_y;
    let cx = i % kx;
    let cy = i / kx;
    let jx = sample_random(pixel, i, 0u);
    let jy = sample_random(pixel, i, 1u);
    return vec2<f32>((f32(cx) + jx) / f32(kx), (f32(cy) + jy) / f32(ky));
}

// glam's normalize: v times the reciprocal of its length.
fn normalize_glam(v: vec3<f32>) -> vec3<f32> {
    return v * (1.0 / sqrt(dot(v, v)));
}

fn normalize_or_zero(v: vec3<f32>) -> vec3<f32> {
    let rcp = 1.0 / sqrt(dot(v, v));
    if rcp > 0.0 && rcp <= INFINITY {
        return v * rcp;
    }
    return vec3<f32>(0.0);
}

fn camera_ray(x: f32, y: f32) -> Ray {
    let sx = 2.0 * x / f32(params.image_width_px) - 1.0;
    let sy = 1.0 - 2.0 * y / f32(params.image_height_px);
    return Ray(params.origin, normalize_glam(params.forward + params.right * sx + params.up * sy));
}

fn transform_point(m: array<f32, 12>, p: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(m[0], m[1], m[2]) * p.x + vec3<f32>(m[3], m[4], m[5]) * p.y
        + vec3<f32>(m[6], m[7], m[8]) * p.z + vec3<f32>(m[9], m[10], m[11]);
}

fn transform_vector(m: array<f32, 12>, v: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(m[0], m[1], m[2]) * v.x + vec3<f32>(m[3], m[4], m[5]) * v.y
        + vec3<f32>(m[6], m[7], m[8]) * v.z;
}

// Slab test: entry distance, or INFINITY on a miss or beyond t_max.
fn ray_box(bmin: vec3<f32>, bmax: vec3<f32>, origin: vec3<f32>, inv_dir: vec3<f32>, t_max: f32) -> f32 {
    let t1 = (bmin - origin) * inv_dir;
    let t2 = (bmax - origin) * inv_dir;
    let lo = min(t1, t2);
    let hi = max(t1, t2);
    let t_near = max(max(max(lo.x, lo.y), lo.z), 0.0);
    let t_far = min(min(min(hi.x, hi.y), hi.z), t_max);
    if t_near <= t_far {
        return t_near;
    }
    return INFINITY;
}

// Möller–Trumbore, two-sided; returns (t, u, v) with t < 0 for a miss.
fn ray_triangle(origin: vec3<f32>, dir: vec3<f32>, tri: TriangleGeom, t_min: f32, t_max: f32) -> vec3<f32> {
    let miss = vec3<f32>(-1.0, 0.0, 0.0);
    let p = cross(dir, tri.e2);
    let det = dot(tri.e1, p);
    if abs(det) < 1e-20 {
        return miss;
    }
    let inv = 1.0 / det;
    let s = origin - tri.v0;
    let u = dot(s, p) * inv;
    if !(u >= 0.0 && u <= 1.0) {
        return miss;
    }
    let q = cross(s, tri.e1);
    let v = dot(dir, q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return miss;
    }
    let t = dot(tri.e2, q) * inv;
    if t > t_min && t < t_max {
        return vec3<f32>(t, u, v);
    }
    return miss;
}

fn interpolate_uv(tri: u32, u: f32, v: f32) -> vec2<f32> {
    let s = shading[tri];
    return vec2<f32>(s.uvs[0], s.uvs[1]) * (1.0 - u - v) + vec2<f32>(s.uvs[2], s.uvs[3]) * u
        + vec2<f32>(s.uvs[4], s.uvs[5]) * v;
}

// The RGBA8 texel under uv (nearest, repeating), packed with r in the low byte.
fn texel(texture: u32, uv: vec2<f32>) -> u32 {
    let info = textures[texture];
    let fx = uv.x - floor(uv.x);
    let fy = uv.y - floor(uv.y);
    let x = min(u32(fx * f32(info.width)), info.width - 1u);
    let y = min(u32(fy * f32(info.height)), info.height - 1u);
    return texels[info.offset + y * info.width + x];
}

fn surface_is_solid(tri: u32, u: f32, v: f32) -> bool {
    let g = triangles[tri];
    if g.is_leaf == 0u {
        return true;
    }
    return (texel(g.texture, interpolate_uv(tri, u, v)) >> 24u) >= ALPHA_CUTOFF;
}

// Walks one species' BVH for `ray` in its frame. Closest hit: returns the nearest solid hit
// below t_max (t = t_max and triangle NO_HIT when none). Any hit: stops at the first solid hit.
fn walk_blas(root: u32, origin: vec3<f32>, dir: vec3<f32>, t_min: f32, t_max_in: f32, any_hit: bool) -> Hit {
    var best = Hit(t_max_in, NO_HIT, NO_HIT, 0.0, 0.0);
    let inv_dir = 1.0 / dir;
    var stack: array<u32, 64>;
    var sp = 0u;
    var node_id = root;
    loop {
        let node = blas_nodes[node_id];
        var descend = false;
        if node.prim_count > 0u {
            for (var tri = node.first_index; tri < node.first_index + node.prim_count; tri++) {
                let h = ray_triangle(origin, dir, triangles[tri], t_min, best.t);
                if h.x >= 0.0 && surface_is_solid(tri, h.y, h.z) {
                    best = Hit(h.x, NO_HIT, tri, h.y, h.z);
                    if any_hit {
                        return best;
                    }
                }
            }
        } else {
            let a = node.first_index;
            let b = a + 1u;
            let na = blas_nodes[a];
            let nb = blas_nodes[b];
            let ta = ray_box(na.min, na.max, origin, inv_dir, best.t);
            let tb = ray_box(nb.min, nb.max, origin, inv_dir, best.t);
            var near = a;
            var far = b;
            var t_near = ta;
            var t_far = tb;
            if !(ta <= tb) {
                near = b;
                far = a;
                t_near = tb;
                t_far = ta;
            }
            if t_near < INFINITY {
                if t_far < INFINITY && sp < STACK_DEPTH {
                    stack[sp] = far;
                    sp += 1u;
                }
                node_id = near;
                descend = true;
            }
        }
        if !descend {
            if sp == 0u {
                break;
            }
            sp -= 1u;
            node_id = stack[sp];
        }
    }
    return best;
}

// The two-level walk: closest solid hit with t in (t_min, t_max), or (any_hit) the first one.
fn trace_scene(ray: Ray, t_min: f32, t_max_in: f32, any_hit: bool) -> Hit {
    var best = Hit(t_max_in, NO_HIT, NO_HIT, 0.0, 0.0);
    if params.instance_count == 0u {
        return best;
    }
    let inv_dir = 1.0 / ray.dir;
    var stack: array<u32, 64>;
    var sp = 0u;
    var node_id = 0u;
    loop {
        let node = tlas_nodes[node_id];
        var descend = false;
        if node.prim_count > 0u {
            for (var i = node.first_index; i < node.first_index + node.prim_count; i++) {
                let inst = instances[i];
                let o = transform_point(inst.object_from_world, ray.origin);
                let d = transform_vector(inst.object_from_world, ray.dir);
                let h = walk_blas(inst.root_node, o, d, t_min, best.t, any_hit);
                if h.triangle != NO_HIT {
                    best = Hit(h.t, i, h.triangle, h.u, h.v);
                    if any_hit {
                        return best;
                    }
                }
            }
        } else {
            let a = node.first_index;
            let b = a + 1u;
            let na = tlas_nodes[a];
            let nb = tlas_nodes[b];
            let ta = ray_box(na.min, na.max, ray.origin, inv_dir, best.t);
            let tb = ray_box(nb.min, nb.max, ray.origin, inv_dir, best.t);
            var near = a;
            var far = b;
            var t_near = ta;
            var t_far = tb;
            if !(ta <= tb) {
                near = b;
                far = a;
                t_near = tb;
                t_far = ta;
            }
            if t_near < INFINITY {
                if t_far < INFINITY && sp < STACK_DEPTH {
                    stack[sp] = far;
                    sp += 1u;
                }
                node_id = near;
                descend = true;
            }
        }
        if !descend {
            if sp == 0u {
                break;
            }
            sp -= 1u;
            node_id = stack[sp];
        }
    }
    return best;
}

fn ground_hit(ray: Ray) -> f32 {
    if ray.dir.z < 0.0 && ray.origin.z > 0.0 {
        return -ray.origin.z / ray.dir.z;
    }
    return INFINITY;
}

// One closest hit per primary sample of the range sample_begin..sample_end of the tile: 4 words
// per sample, sample-major per pixel (the output holds only the range's samples).
@compute @workgroup_size(8, 8, 1)
fn primary_hits_main(@builtin(global_invocation_id) id: vec3<u32>) {
    if id.x >= params.tile_width_px || id.y >= params.tile_height_px {
        return;
    }
    let x = params.tile_x0 + id.x;
    let y = params.tile_y0 + id.y;
    let pixel = y * params.image_width_px + x;
    let begin = params.sample_begin;
    let count = params.sample_end - begin;
    for (var s = begin; s < params.sample_end; s++) {
        let off = stratified_offset(pixel, s);
        let ray = camera_ray(f32(x) + off.x, f32(y) + off.y);
        let h = trace_scene(ray, RAY_EPSILON_M, ground_hit(ray), false);
        let base = ((id.y * params.tile_width_px + id.x) * count + (s - begin)) * 4u;
        output[base] = bitcast<u32>(h.t);
        output[base + 1u] = h.instance;
        output[base + 2u] = h.triangle;
        output[base + 3u] = 0u;
    }
}
