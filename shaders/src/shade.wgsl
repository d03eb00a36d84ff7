// Shading of a tile (appended to trace.wgsl): per pixel and sample, a primary ray, the sun term
// with a shadow ray (two-sided leaves transmit when back-lit), the ambient sky term, the ground
// plane and the sky, box-filtered over the samples into the AOVs of sylva_core::tile::TileImage.
// It mirrors sylva_core::render::trace_primary and render_tile.

const PI: f32 = 3.14159265358979;
const WORDS_PER_PIXEL: u32 = 14u;

struct Sample {
    direct: vec3<f32>,
    indirect: vec3<f32>,
    depth: f32,
    normal: vec3<f32>,
    rays: u32,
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
    var out = Sample(vec3<f32>(0.0), vec3<f32>(0.0), -1.0, vec3<f32>(0.0), 1u);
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
        var side = vec3<f32>(0.0);
        var cos = 0.0;
        if cos_sun >= 0.0 {
            side = vec3<f32>(1.0);
            cos = cos_sun;
        } else if g.is_leaf != 0u {
            side = params.leaf_transmittance_over_reflectance;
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
        out.indirect = albedo * sky_l;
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
        out.indirect = albedo * sky_l;
        out.depth = ground_t;
        out.normal = vec3<f32>(0.0, 0.0, 1.0);
    } else {
        out.indirect = sky_l;
    }
    return out;
}

fn store3(base: u32, v: vec3<f32>) {
    output[base] = bitcast<u32>(v.x);
    output[base + 1u] = bitcast<u32>(v.y);
    output[base + 2u] = bitcast<u32>(v.z);
}

// Per tile pixel, 14 words: combined, direct, indirect (3 each), depth, normal (3), rays.
@compute @workgroup_size(8, 8, 1)
fn shade_tile_main(@builtin(global_invocation_id) id: vec3<u32>) {
    if id.x >= params.tile_width_px || id.y >= params.tile_height_px {
        return;
    }
    let x = params.tile_x0 + id.x;
    let y = params.tile_y0 + id.y;
    let pixel = y * params.image_width_px + x;
    let spp = params.samples_per_pixel;
    var d_sum = vec3<f32>(0.0);
    var i_sum = vec3<f32>(0.0);
    var n_sum = vec3<f32>(0.0);
    var depth_sum = 0.0;
    var depth_hits = 0u;
    var rays = 0u;
    for (var s = 0u; s < spp; s++) {
        let off = stratified_offset(pixel, s);
        let sample = shade_primary(camera_ray(f32(x) + off.x, f32(y) + off.y));
        d_sum += sample.direct;
        i_sum += sample.indirect;
        n_sum += sample.normal;
        if sample.depth >= 0.0 {
            depth_sum += sample.depth;
            depth_hits += 1u;
        }
        rays += sample.rays;
    }
    let inv = 1.0 / f32(spp);
    let base = (id.y * params.tile_width_px + id.x) * WORDS_PER_PIXEL;
    store3(base, (d_sum + i_sum) * inv);
    store3(base + 3u, d_sum * inv);
    store3(base + 6u, i_sum * inv);
    var depth = INFINITY;
    if depth_hits > 0u {
        depth = depth_sum / f32(depth_hits);
    }
    output[base + 9u] = bitcast<u32>(depth);
    store3(base + 10u, normalize_or_zero(n_sum));
    output[base + 13u] = rays;
}
