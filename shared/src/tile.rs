//! Tiles: the pixel rectangles that are the unit of rendering work, the per-tile result with its
//! AOVs, and the split of a frame into tiles. A tile carries all samples of its pixels, so a frame
//! assembled from tiles is the same whatever the tile size or order.

use serde::{Deserialize, Serialize};

/// A pixel rectangle of the frame; `x0, y0` is its top-left pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Tile {
    /// Left pixel column.
    pub x0: u32,
    /// Top pixel row.
    pub y0: u32,
    /// Width in pixels, > 0.
    pub width: u32,
    /// Height in pixels, > 0.
    pub height: u32,
}

impl Tile {
    /// Number of pixels.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// Splits a `width × height` frame into tiles of at most `tile_size` pixels on a side, row by row.
pub fn split_frame(width: u32, height: u32, tile_size: u32) -> Vec<Tile> {
    debug_assert!(tile_size > 0);
    let mut tiles = Vec::new();
    for y0 in (0..height).step_by(tile_size as usize) {
        for x0 in (0..width).step_by(tile_size as usize) {
            tiles.push(Tile {
                x0,
                y0,
                width: tile_size.min(width - x0),
                height: tile_size.min(height - y0),
            });
        }
    }
    tiles
}

/// A rendered tile: linear radiance and AOVs per pixel, row-major within the tile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileImage {
    /// Where the pixels belong.
    pub tile: Tile,
    /// Final linear RGB (local illumination plus the ambient or lattice-Boltzmann term; for the
    /// path integrator, all light the paths found).
    pub combined: Vec<[f32; 3]>,
    /// Local illumination only: sun with shadows (path integrator: the sun's next-event term at
    /// the first hit, the same value).
    pub direct: Vec<[f32; 3]>,
    /// The indirect term only: the lattice-Boltzmann light of tree hits plus the ambient part
    /// below (so `combined = direct + indirect`); for the path integrator every other path
    /// contribution (sky and sun after bounces, and the sky background).
    pub indirect: Vec<[f32; 3]>,
    /// The ambient part of `indirect`: the uniform-sky term `albedo · L_sky` of surfaces the
    /// lattice does not light (the ground in both models, trees under the ambient model) and the
    /// sky background. `indirect − ambient` is the lattice-Boltzmann light alone. For the path
    /// integrator only the sky background seen directly by the camera ray.
    pub ambient: Vec<[f32; 3]>,
    /// Distance along the primary ray to the first hit, metres, averaged over samples that hit;
    /// `f32::INFINITY` where every sample saw the sky.
    pub depth: Vec<f32>,
    /// World-space shading normal of the first hit, averaged over samples (zero for sky).
    pub normal: Vec<[f32; 3]>,
    /// Rays traced for this tile (primary and shadow; for the path integrator also bounce
    /// rays).
    pub rays_cast: u64,
}

impl TileImage {
    /// Checks what a renderer can produce: radiance layers finite and ≥ 0, depth ≥ 0 (infinite
    /// for sky), normals finite, every layer one value per pixel. The error names the layer and
    /// the first bad pixel (in frame coordinates). Results from workers are untrusted input.
    pub fn check_plausible(&self) -> Result<(), String> {
        let n = self.tile.pixel_count();
        let at = |i: usize| {
            let w = self.tile.width as usize;
            (self.tile.x0 as usize + i % w, self.tile.y0 as usize + i / w)
        };
        let layers = [
            ("combined", &self.combined),
            ("direct", &self.direct),
            ("indirect", &self.indirect),
            ("ambient", &self.ambient),
        ];
        for (name, layer) in layers {
            if layer.len() != n {
                return Err(format!("{name} has {} pixels for {n}", layer.len()));
            }
            if let Some(i) = layer
                .iter()
                .position(|p| p.iter().any(|v| !v.is_finite() || *v < 0.0))
            {
                return Err(format!(
                    "{name} radiance {:?} at pixel {:?} is not finite and non-negative",
                    layer[i],
                    at(i)
                ));
            }
        }
        if self.depth.len() != n || self.normal.len() != n {
            return Err(format!("depth or normal does not have {n} pixels"));
        }
        if let Some(i) = self.depth.iter().position(|d| d.is_nan() || *d < 0.0) {
            return Err(format!(
                "depth {} at pixel {:?} is negative or NaN",
                self.depth[i],
                at(i)
            ));
        }
        if let Some(i) = self
            .normal
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            return Err(format!(
                "normal {:?} at pixel {:?} is not finite",
                self.normal[i],
                at(i)
            ));
        }
        Ok(())
    }

    /// An all-zero image for `tile`.
    pub fn zeroed(tile: Tile) -> Self {
        let n = tile.pixel_count();
        Self {
            tile,
            combined: vec![[0.0; 3]; n],
            direct: vec![[0.0; 3]; n],
            indirect: vec![[0.0; 3]; n],
            ambient: vec![[0.0; 3]; n],
            depth: vec![f32::INFINITY; n],
            normal: vec![[0.0; 3]; n],
            rays_cast: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_frame_covers_every_pixel_exactly_once() {
        for &(w, h, t) in &[(896, 448, 64), (100, 37, 16), (5, 5, 64), (64, 64, 64)] {
            let mut seen = vec![0u8; (w * h) as usize];
            for tile in split_frame(w, h, t) {
                assert!(tile.width > 0 && tile.height > 0 && tile.width <= t && tile.height <= t);
                for y in tile.y0..tile.y0 + tile.height {
                    for x in tile.x0..tile.x0 + tile.width {
                        seen[(y * w + x) as usize] += 1;
                    }
                }
            }
            assert!(seen.iter().all(|&c| c == 1), "{w}x{h} tile {t}");
        }
    }
}
