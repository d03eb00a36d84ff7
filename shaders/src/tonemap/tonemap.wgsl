// Tone mapping and downsampling: box-filters each `samples_per_side`² block of linear RGB
// samples, applies the exposure scale and the tone mapper, and encodes 8-bit sRGB.
// CPU reference: sylva_core::tonemap::to_display_srgb8 on the block mean.

struct ToneMapParams {
    out_width_px: u32,
    out_height_px: u32,
    samples_per_side: u32,
    // 0 = ACES (Narkowicz 2015), 1 = Reinhard, 2 = clamp.
    mapper: u32,
    exposure_scale: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: ToneMapParams;
// Interleaved linear RGB, (out_width_px * s) x (out_height_px * s) samples, row-major.
@group(0) @binding(1) var<storage, read> linear_rgb: array<f32>;
// One packed RGBA8 (r in the low byte, alpha 255) per output pixel, row-major.
@group(0) @binding(2) var<storage, read_write> display_rgba8: array<u32>;

fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn tone_map_channel(x_in: f32, mapper: u32) -> f32 {
    var x = 0.0;
    if is_finite(x_in) {
        x = max(x_in, 0.0);
    }
    if mapper == 0u {
        return clamp(x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0);
    } else if mapper == 1u {
        return x / (1.0 + x);
    }
    return min(x, 1.0);
}

fn linear_to_srgb8(c_in: f32) -> u32 {
    let c = clamp(c_in, 0.0, 1.0);
    var s: f32;
    if c <= 0.0031308 {
        s = c * 12.92;
    } else {
        s = 1.055 * pow(c, 1.0 / 2.4) - 0.055;
    }
    return min(u32(s * 255.0 + 0.5), 255u);
}

@compute @workgroup_size(8, 8, 1)
fn tonemap_main(@builtin(global_invocation_id) id: vec3<u32>) {
    if id.x >= params.out_width_px || id.y >= params.out_height_px {
        return;
    }
    let s = params.samples_per_side;
    let in_width = params.out_width_px * s;
    var sum = vec3<f32>(0.0);
    for (var sy = 0u; sy < s; sy++) {
        for (var sx = 0u; sx < s; sx++) {
            let i = ((id.y * s + sy) * in_width + id.x * s + sx) * 3u;
            sum += vec3<f32>(linear_rgb[i], linear_rgb[i + 1u], linear_rgb[i + 2u]);
        }
    }
    let mean = sum / f32(s * s);
    let r = linear_to_srgb8(tone_map_channel(mean.x * params.exposure_scale, params.mapper));
    let g = linear_to_srgb8(tone_map_channel(mean.y * params.exposure_scale, params.mapper));
    let b = linear_to_srgb8(tone_map_channel(mean.z * params.exposure_scale, params.mapper));
    display_rgba8[id.y * params.out_width_px + id.x] = r | (g << 8u) | (b << 16u) | (255u << 24u);
}
