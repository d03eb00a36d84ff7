//! Pictures of a light field, the seed's "volume visualisation of LB": two panels side by side,
//! the maximum projection along y (x to the right, z up) and the slice through the lattice
//! centre at constant y, normalised by the field's maximum and gamma-encoded.

use image::{Rgb, RgbImage};

/// Renders the two panels for an n³ field given by `value(x, y, z) -> [φ_R, φ_G, φ_B]`.
/// Each lattice cell becomes a square of `scale` pixels.
pub fn projection_and_slice(
    n: usize,
    scale: u32,
    value: impl Fn(usize, usize, usize) -> [f32; 3],
) -> RgbImage {
    let mut proj = vec![[0.0f32; 3]; n * n];
    let mut slice = vec![[0.0f32; 3]; n * n];
    let mid = n / 2;
    let mut max = 0.0f32;
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let v = value(x, y, z);
                let p = &mut proj[x + n * z];
                for c in 0..3 {
                    let v = if v[c].is_finite() { v[c].max(0.0) } else { 0.0 };
                    p[c] = p[c].max(v);
                    max = max.max(v);
                    if y == mid {
                        slice[x + n * z][c] = v;
                    }
                }
            }
        }
    }
    let scale = scale.max(1);
    let side = n as u32 * scale;
    let gap = 4;
    let mut img = RgbImage::from_pixel(2 * side + gap, side, Rgb([32, 32, 32]));
    let inv = if max > 0.0 { 1.0 / max } else { 0.0 };
    for (panel, data) in [&proj, &slice].into_iter().enumerate() {
        for z in 0..n {
            for x in 0..n {
                let v = data[x + n * z];
                let px =
                    Rgb(v.map(|c| {
                        ((c * inv).clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8
                    }));
                let (x0, y0) = (
                    panel as u32 * (side + gap) + x as u32 * scale,
                    (n - 1 - z) as u32 * scale,
                );
                for dy in 0..scale {
                    for dx in 0..scale {
                        img.put_pixel(x0 + dx, y0 + dy, px);
                    }
                }
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn picture_shows_the_bright_top_up_and_has_two_panels() {
        let n = 8;
        let img = projection_and_slice(n, 2, |_, _, z| [z as f32, 0.5 * z as f32, 0.0]);
        assert_eq!(img.dimensions(), (2 * 16 + 4, 16));
        // z = n − 1 (brightest) is the top row.
        assert_eq!(img.get_pixel(0, 0).0[0], 255);
        assert_eq!(img.get_pixel(0, 15).0[0], 0);
        assert_eq!(img.get_pixel(16 + 4, 0).0[0], 255);
    }
}
