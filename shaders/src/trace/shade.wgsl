// Shading of a tile (appended to trace.wgsl): per pixel and sample, a primary ray, the sun term
// with a shadow ray (two-sided leaves transmit when back-lit), the indirect term (the ambient sky,
// or at tree hits the lattice-Boltzmann fluence of the instance's species, lb-model §6), the
// ground plane and the sky, summed over the samples `sample_begin..sample_end` into the per-pixel
// sums of sylva_core::tile::TileSums (the host averages a whole tile, TileSums::finish). The sums
// follow the CPU's canonical order (sylva_core::tile::sample_passes): each group's samples in
// order from zero, then the group sums in group order from zero, so a range's sums equal the fold
// of its groups' sums and a tile rendered in passes equals one rendered at once, bit for bit.
// It mirrors sylva_core::render::shade::trace_primary and render_samples, and
// the LB lookup mirrors sylva_core::lb::species::InstanceLight::sample and
// sylva_core::lb::field::LbField::sample_lattice; with the scene-level lighting (lb-model §12) a tree's
// φ is scaled by the scene/alone ratio and the ground takes the scene lattice's upward irradiance,
// mirroring sylva_core::lb::scene::SceneLight.

const PI: f32 = 3.14159265358979;
const WORDS_PER_PIXEL: u32 = 15u;
// sylva_core::lb::scene::{NODE_VALUES, MAX_RATIO} and the value offset of the upward face.
const SCENE_NODE_VALUES: u32 = 21u;
const SCENE_MAX_RATIO: f32 = 4.0;
const SCENE_FACE_UP: u32 = 15u;

struct Sample {
    direct: vec3<f32>,
    // All indirect light, `ambient` included.
    indirect: vec3<f32>,
    // The uniform-sky part of `indirect`: the ambient term and the sky background.
    ambient: vec3<f32>,
    depth: f32,
    normal: vec3<f32>,
    rays: u32,
}

// Mirrors sylva_shaders::trace::LbInstance (32 bytes).
struct LbInstance {
    origin_m: vec3<f32>,
    spacing_m: f32,
    n: u32,
    first_term: u32,
    term_count: u32,
    is_f16: u32,
}

// Mirrors sylva_shaders::trace::LbTerm (16 bytes).
struct LbTerm {
    weight: vec3<f32>,
    value_offset: u32,
}

@group(0) @binding(10) var<storage, read> lb_instances: array<LbInstance>;
@group(0) @binding(11) var<storage, read> lb_terms: array<LbTerm>;
@group(0) @binding(12) var<storage, read> lb_data0: array<u32>;
@group(0) @binding(13) var<storage, read> lb_data1: array<u32>;
@group(0) @binding(14) var<storage, read> lb_data2: array<u32>;
@group(0) @binding(15) var<storage, read> lb_data3: array<u32>;

// Word w of the LB value stream, split over the lb_data buffers in chunks of
// 2^params.lb_chunk_words_log2 words.
fn lb_word(w: u32) -> u32 {
    let shift = params.lb_chunk_words_log2;
    let i = w & ((1u << shift) - 1u);
    switch w >> shift {
        case 0u: { return lb_data0[i]; }
        case 1u: { return lb_data1[i]; }
        case 2u: { return lb_data2[i]; }
        default: { return lb_data3[i]; }
    }
}

// IEEE half bits (low 16 bits of h) to f32, exactly (the integer form needs no f16 capability,
// unlike unpack2x16float).
fn half_to_f32(h: u32) -> f32 {
    let sign = (h & 0x8000u) << 16u;
    let e = (h >> 10u) & 0x1fu;
    let m = h & 0x3ffu;
    if e == 0u {
        // Zero or subnormal: m · 2^-24, exact in f32.
        return bitcast<f32>(bitcast<u32>(ldexp(f32(m), -24)) | sign);
    }
    if e == 31u {
        return bitcast<f32>(sign | 0x7f800000u | (m << 13u));
    }
    return bitcast<f32>(sign | ((e + 112u) << 23u) | (m << 13u));
}

// Value k of the stream: a half (two per word, low half first) or an f32 word.
fn lb_value(is_f16: bool, k: u32) -> f32 {
    if is_f16 {
        let w = lb_word(k >> 1u);
        if (k & 1u) == 0u {
            return half_to_f32(w & 0xffffu);
        }
        return half_to_f32(w >> 16u);
    }
    return bitcast<f32>(lb_word(k));
}

fn lb_node(is_f16: bool, base: u32) -> vec3<f32> {
    return vec3<f32>(lb_value(is_f16, base), lb_value(is_f16, base + 1u), lb_value(is_f16, base + 2u));
}

// One corner of the trilinear sum; zero weights are skipped as on the CPU.
fn lb_corner(acc: vec3<f32>, is_f16: bool, w: f32, base: u32) -> vec3<f32> {
    if w == 0.0 {
        return acc;
    }
    return acc + w * lb_node(is_f16, base);
}

// φ of one instance at continuous lattice coordinates u: Σ_terms weight ⊙ trilinear(field), with
// the trilinear lookup of LbField::sample_lattice (clamped to [0, N − 1], NaN to 0, corners in
// z, y, x order, zero weights skipped).
fn lb_phi(li: LbInstance, u_in: vec3<f32>) -> vec3<f32> {
    let n = li.n;
    let top = f32(n - 1u);
    // glam's clamp maps NaN to the lower bound (f32::max returns the other operand).
    let u = clamp(select(u_in, vec3<f32>(0.0), u_in != u_in), vec3<f32>(0.0), vec3<f32>(top));
    let i0 = min(u32(floor(u.x)), n - 2u);
    let j0 = min(u32(floor(u.y)), n - 2u);
    let k0 = min(u32(floor(u.z)), n - 2u);
    let fx = u.x - f32(i0);
    let fy = u.y - f32(j0);
    let fz = u.z - f32(k0);
    let i1 = min(i0 + 1u, n - 1u);
    let j1 = min(j0 + 1u, n - 1u);
    let k1 = min(k0 + 1u, n - 1u);
    let wx0 = 1.0 - fx;
    let wy0 = 1.0 - fy;
    let wz0 = 1.0 - fz;
    let z0 = n * (j0 + n * k0);
    let z1 = n * (j1 + n * k0);
    let z2 = n * (j0 + n * k1);
    let z3 = n * (j1 + n * k1);
    let is_f16 = li.is_f16 != 0u;
    var out = vec3<f32>(0.0);
    for (var t = 0u; t < li.term_count; t++) {
        let term = lb_terms[li.first_term + t];
        let o = term.value_offset;
        var field = vec3<f32>(0.0);
        field = lb_corner(field, is_f16, wx0 * wy0 * wz0, o + 3u * (i0 + z0));
        field = lb_corner(field, is_f16, fx * wy0 * wz0, o + 3u * (i1 + z0));
        field = lb_corner(field, is_f16, wx0 * fy * wz0, o + 3u * (i0 + z1));
        field = lb_corner(field, is_f16, fx * fy * wz0, o + 3u * (i1 + z1));
        field = lb_corner(field, is_f16, wx0 * wy0 * fz, o + 3u * (i0 + z2));
        field = lb_corner(field, is_f16, fx * wy0 * fz, o + 3u * (i1 + z2));
        field = lb_corner(field, is_f16, wx0 * fy * fz, o + 3u * (i0 + z3));
        field = lb_corner(field, is_f16, fx * fy * fz, o + 3u * (i1 + z3));
        if t == 0u {
            out = term.weight * field;
        } else {
            out += term.weight * field;
        }
    }
    return out;
}

// The scene lattice's values `value`..`value + 3` (one per channel) of every node, trilinear at
// world position p: mirrors sylva_core::lb::scene::SceneLight's lookup (clamped to the lattice,
// NaN to 0, corners with x fastest then y then z, zero weights skipped).
fn scene_values(p: vec3<f32>, value: u32) -> vec3<f32> {
    let d = params.scene_dims;
    let u_raw = (p - params.scene_origin_m) / params.scene_spacing_m;
    let top = vec3<f32>(d - vec3<u32>(1u));
    let u = clamp(select(u_raw, vec3<f32>(0.0), u_raw != u_raw), vec3<f32>(0.0), top);
    let i0 = min(vec3<u32>(floor(u)), max(d, vec3<u32>(2u)) - vec3<u32>(2u));
    let i1 = min(i0 + vec3<u32>(1u), d - vec3<u32>(1u));
    let f = clamp(u - vec3<f32>(i0), vec3<f32>(0.0), vec3<f32>(1.0));
    var out = vec3<f32>(0.0);
    for (var k = 0u; k < 8u; k++) {
        let hi = vec3<bool>((k & 1u) == 1u, ((k >> 1u) & 1u) == 1u, (k >> 2u) == 1u);
        let wv = select(vec3<f32>(1.0) - f, f, hi);
        let w = wv.x * wv.y * wv.z;
        if w != 0.0 {
            let c = select(i0, i1, hi);
            let base = params.scene_first_word + (c.x + d.x * (c.y + d.y * c.z)) * SCENE_NODE_VALUES
                + value;
            out += w * vec3<f32>(
                bitcast<f32>(lb_word(base)),
                bitcast<f32>(lb_word(base + 1u)),
                bitcast<f32>(lb_word(base + 2u)),
            );
        }
    }
    return out;
}

// SceneLight::ratio: the scene fluence over the alone fluence, both with ε, capped.
fn scene_ratio(p: vec3<f32>, alone_phi: vec3<f32>) -> vec3<f32> {
    let eps = params.scene_epsilon;
    let r = (scene_values(p, 0u) + eps) / (max(alone_phi, vec3<f32>(0.0)) + eps);
    return clamp(r, vec3<f32>(0.0), vec3<f32>(SCENE_MAX_RATIO));
}

// SceneLight::covers_xy.
fn scene_covers_xy(p: vec3<f32>) -> bool {
    let u = (p - params.scene_origin_m) / params.scene_spacing_m;
    let d = vec3<f32>(params.scene_dims);
    return u.x >= -0.5 && u.y >= -0.5 && u.x <= d.x - 0.5 && u.y <= d.y - 0.5;
}

fn texel_linear(t: u32) -> vec3<f32> {
    let r = t & 255u;
    let g = (t >> 8u) & 255u;
    let b = (t >> 16u) & 255u;
    return vec3<f32>(
        constants.srgb_to_linear[r / 4u][r % 4u],
        constants.srgb_to_linear[g / 4u][g % 4u],
        constants.srgb_to_linear[b / 4u][b % 4u],
    );
}

fn shade_primary(ray: Ray) -> Sample {
    var out = Sample(vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0), -1.0, vec3<f32>(0.0), 1u);
    let sun_e = params.sun_irradiance;
    let sky_l = params.sky_radiance;
    let sun = params.sun_dir;
    let ground_t = ground_hit(ray);
    let hit = trace_scene(ray, RAY_EPSILON_M, ground_t, false);
    if hit.triangle != NO_HIT {
        let g = triangles[hit.triangle];
        let inst = instances[hit.instance];
        let s = shading[hit.triangle];
        let u = hit.u;
        let v = hit.v;
        let n_obj = vec3<f32>(s.normals[0], s.normals[1], s.normals[2]) * (1.0 - u - v)
            + vec3<f32>(s.normals[3], s.normals[4], s.normals[5]) * u
            + vec3<f32>(s.normals[6], s.normals[7], s.normals[8]) * v;
        var n = normalize_or_zero(transform_vector(inst.world_from_object, n_obj));
        let geo_n = normalize_or_zero(transform_vector(inst.world_from_object, cross(g.e1, g.e2)));
        if all(n == vec3<f32>(0.0)) {
            n = geo_n;
        }
        if dot(n, ray.dir) > 0.0 {
            n = -n;
        }
        let p = ray.origin + ray.dir * hit.t;
        let albedo = texel_linear(texel(g.texture, interpolate_uv(hit.triangle, u, v)));
        let cos_sun = dot(n, sun);
        let leaf_t_over_r = constants.leaf_t_over_r[inst.species].xyz;
        var side = vec3<f32>(0.0);
        var cos = 0.0;
        if cos_sun >= 0.0 {
            side = vec3<f32>(1.0);
            cos = cos_sun;
        } else if g.is_leaf != 0u {
            side = leaf_t_over_r;
            cos = -cos_sun;
        }
        if cos > 0.0 {
            var offset_n = n;
            if cos_sun < 0.0 {
                offset_n = -n;
            }
            let shadow = Ray(p + offset_n * (RAY_EPSILON_M * (1.0 + hit.t)), sun);
            out.rays += 1u;
            if trace_scene(shadow, 0.0, INFINITY, true).triangle == NO_HIT {
                out.direct = albedo * side * sun_e * (cos / PI);
            }
        }
        if params.indirect_lb != 0u {
            let li = lb_instances[hit.instance];
            let local = transform_point(inst.object_from_world, p);
            var phi = lb_phi(li, (local - li.origin_m) / li.spacing_m);
            if params.scene_light != 0u {
                let la = lb_instances[params.alone_first + hit.instance];
                if la.term_count > 0u {
                    phi *= scene_ratio(p, lb_phi(la, (local - la.origin_m) / la.spacing_m));
                }
            }
            var sides = vec3<f32>(1.0);
            if g.is_leaf != 0u {
                sides = vec3<f32>(1.0) + leaf_t_over_r;
            }
            out.indirect = albedo * sides * phi * (0.25 / PI);
        } else {
            out.ambient = albedo * sky_l;
            out.indirect = out.ambient;
        }
        out.depth = hit.t;
        out.normal = n;
    } else if ground_t < INFINITY {
        let albedo = params.ground_albedo;
        let p = ray.origin + ray.dir * ground_t;
        let cos = sun.z;
        if cos > 0.0 {
            let shadow = Ray(p + vec3<f32>(0.0, 0.0, 1.0) * RAY_EPSILON_M * (1.0 + ground_t), sun);
            out.rays += 1u;
            if trace_scene(shadow, 0.0, INFINITY, true).triangle == NO_HIT {
                out.direct = albedo * sun_e * (cos / PI);
            }
        }
        if params.indirect_lb != 0u && params.scene_light != 0u && scene_covers_xy(p) {
            out.indirect = albedo * scene_values(p, SCENE_FACE_UP) * (1.0 / PI);
        } else {
            out.ambient = albedo * sky_l;
            out.indirect = out.ambient;
        }
        out.depth = ground_t;
        out.normal = vec3<f32>(0.0, 0.0, 1.0);
    } else {
        out.ambient = sky_l;
        out.indirect = sky_l;
    }
    return out;
}

fn store3(base: u32, v: vec3<f32>) {
    output[base] = bitcast<u32>(v.x);
    output[base + 1u] = bitcast<u32>(v.y);
    output[base + 2u] = bitcast<u32>(v.z);
}

// One pixel's running sums over samples (sylva_core::tile::TileSums, one pixel of it).
struct PixelSums {
    direct: vec3<f32>,
    indirect: vec3<f32>,
    ambient: vec3<f32>,
    normal: vec3<f32>,
    depth: f32,
    depth_hits: u32,
}

fn pixel_sums_zero() -> PixelSums {
    return PixelSums(vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0), 0.0, 0u);
}

fn pixel_sums_add(a: PixelSums, b: PixelSums) -> PixelSums {
    return PixelSums(
        a.direct + b.direct,
        a.indirect + b.indirect,
        a.ambient + b.ambient,
        a.normal + b.normal,
        a.depth + b.depth,
        a.depth_hits + b.depth_hits,
    );
}

// One past the last sample of the canonical group that starts at `begin`
// (sylva_core::tile::sample_passes: [0, 1), then doubling, the last cut at samples_per_pixel).
fn group_end(begin: u32) -> u32 {
    let n = params.samples_per_pixel;
    if begin == 0u {
        return 1u;
    }
    if begin > n / 2u {
        return n;
    }
    return min(2u * begin, n);
}

// Per tile pixel, 15 words: the sums of direct, indirect, ambient and normal (3 each), the depth
// sum of the samples that hit, how many hit, and the rays traced.
@compute @workgroup_size(8, 8, 1)
fn shade_tile_main(@builtin(global_invocation_id) id: vec3<u32>) {
    if id.x >= params.tile_width_px || id.y >= params.tile_height_px {
        return;
    }
    let x = params.tile_x0 + id.x;
    let y = params.tile_y0 + id.y;
    let pixel = y * params.image_width_px + x;
    let end = params.sample_end;
    var total = pixel_sums_zero();
    var rays = 0u;
    var g = params.sample_begin;
    while g < end {
        let g_end = min(group_end(g), end);
        var sums = pixel_sums_zero();
        for (var s = g; s < g_end; s++) {
            let off = stratified_offset(pixel, s);
            let sample = shade_primary(camera_ray(f32(x) + off.x, f32(y) + off.y));
            var one = PixelSums(sample.direct, sample.indirect, sample.ambient, sample.normal, 0.0, 0u);
            if sample.depth >= 0.0 {
                one.depth = sample.depth;
                one.depth_hits = 1u;
            }
            sums = pixel_sums_add(sums, one);
            rays += sample.rays;
        }
        total = pixel_sums_add(total, sums);
        g = g_end;
    }
    let base = (id.y * params.tile_width_px + id.x) * WORDS_PER_PIXEL;
    store3(base, total.direct);
    store3(base + 3u, total.indirect);
    store3(base + 6u, total.ambient);
    store3(base + 9u, total.normal);
    output[base + 12u] = bitcast<u32>(total.depth);
    output[base + 13u] = total.depth_hits;
    output[base + 14u] = rays;
}
