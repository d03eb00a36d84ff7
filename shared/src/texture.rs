//! RGBA8 textures as stored in memory and sampled by the tracer: colour in sRGB, alpha linear.
//! Owns texel lookup (nearest, repeating) and the alpha cut-out rule shared by every backend.

use glam::{Vec2, Vec3};

/// Texels with alpha below this value (of 255) are holes: rays pass through them.
pub const ALPHA_CUTOFF: u8 = 128;

/// An RGBA8 image; rows top to bottom, `v = 0` at the top row.
#[derive(Clone, Debug, PartialEq)]
pub struct Texture {
    /// Width in texels, > 0.
    pub width: u32,
    /// Height in texels, > 0.
    pub height: u32,
    /// `width * height` texels, row-major; RGB in sRGB, A linear.
    pub texels: Vec<[u8; 4]>,
}

impl Texture {
    /// A texture of one colour.
    pub fn solid(rgba: [u8; 4]) -> Self {
        Self {
            width: 1,
            height: 1,
            texels: vec![rgba],
        }
    }

    /// The texel under `uv`, nearest, repeating in both directions.
    #[inline]
    pub fn texel(&self, uv: Vec2) -> [u8; 4] {
        let fx = uv.x - uv.x.floor();
        let fy = uv.y - uv.y.floor();
        let x = ((fx * self.width as f32) as u32).min(self.width - 1);
        let y = ((fy * self.height as f32) as u32).min(self.height - 1);
        self.texels[(y * self.width + x) as usize]
    }

    /// Whether the texel under `uv` is solid (alpha at or above [`ALPHA_CUTOFF`]).
    #[inline]
    pub fn is_opaque(&self, uv: Vec2) -> bool {
        self.texel(uv)[3] >= ALPHA_CUTOFF
    }

    /// Linear RGB reflectance of the texel under `uv`.
    #[inline]
    pub fn rgb_linear(&self, uv: Vec2) -> Vec3 {
        let t = self.texel(uv);
        Vec3::new(
            srgb_to_linear(t[0]),
            srgb_to_linear(t[1]),
            srgb_to_linear(t[2]),
        )
    }
}

/// sRGB-encoded 8-bit value to linear [0, 1] (IEC 61966-2-1).
#[inline]
pub fn srgb_to_linear(v: u8) -> f32 {
    let c = v as f32 / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear [0, 1] to an sRGB-encoded 8-bit value (IEC 61966-2-1), rounded.
#[inline]
pub fn linear_to_srgb8(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_round_trip_is_exact_for_every_byte() {
        for v in 0..=255u8 {
            assert_eq!(linear_to_srgb8(srgb_to_linear(v)), v);
        }
    }

    #[test]
    fn texel_lookup_repeats_and_cuts_out_by_alpha() {
        let t = Texture {
            width: 2,
            height: 1,
            texels: vec![[0, 0, 0, 0], [255, 255, 255, 255]],
        };
        assert!(!t.is_opaque(Vec2::new(0.25, 0.5)));
        assert!(t.is_opaque(Vec2::new(0.75, 0.5)));
        assert!(t.is_opaque(Vec2::new(1.75, -3.5)));
        assert!(!t.is_opaque(Vec2::new(-0.75, 0.0)));
    }
}
