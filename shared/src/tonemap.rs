//! Display transform: exposure, the tone mappers of [`ToneMapper`], and sRGB encoding. This is the
//! CPU reference for the GPU tone-mapping kernel; both must agree to within one 8-bit step.

use crate::scene::ToneMapper;
use crate::texture::linear_to_srgb8;

/// Maps one linear channel value (already multiplied by the exposure scale) to display [0, 1].
#[inline]
pub fn tone_map_channel(x: f32, mapper: ToneMapper) -> f32 {
    let x = if x.is_finite() { x.max(0.0) } else { 0.0 };
    match mapper {
        // Narkowicz 2015, "ACES Filmic Tone Mapping Curve".
        ToneMapper::Aces => {
            (x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14)).clamp(0.0, 1.0)
        }
        ToneMapper::Reinhard => x / (1.0 + x),
        ToneMapper::Clamp => x.min(1.0),
    }
}

/// Linear RGB to 8-bit sRGB after exposure (in stops) and tone mapping.
#[inline]
pub fn to_display_srgb8(rgb: [f32; 3], exposure_ev: f32, mapper: ToneMapper) -> [u8; 3] {
    let scale = exposure_ev.exp2();
    rgb.map(|c| linear_to_srgb8(tone_map_channel(c * scale, mapper)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tone_mappers_are_monotonic_and_bounded() {
        for mapper in [ToneMapper::Aces, ToneMapper::Reinhard, ToneMapper::Clamp] {
            let mut last = -1.0;
            for i in 0..2000 {
                let y = tone_map_channel(i as f32 * 0.01, mapper);
                assert!((0.0..=1.0).contains(&y));
                assert!(y >= last, "{mapper:?} not monotonic at {i}");
                last = y;
            }
        }
    }

    #[test]
    fn non_finite_and_negative_radiance_maps_to_black() {
        for v in [f32::NAN, f32::NEG_INFINITY, -3.0] {
            assert_eq!(to_display_srgb8([v; 3], 0.0, ToneMapper::Aces), [0, 0, 0]);
        }
        assert_eq!(
            to_display_srgb8([1.0; 3], 0.0, ToneMapper::Reinhard),
            [188, 188, 188]
        );
    }
}
