//! Tiles: the pixel rectangles that are the unit of rendering work, the per-tile result with its
//! AOVs, and the split of a frame into tiles. A finished tile carries all samples of its pixels,
//! so a frame assembled from tiles is the same whatever the tile size or order.
//!
//! Also the canonical sample groups of a pixel ([`sample_passes`]) and the per-tile sums of some
//! of them ([`TileSums`]): every render, in one pass or progressively, accumulates a pixel's
//! samples group by group in this order, so a tile folded from its passes is bit-identical to
//! the tile rendered at once.

use std::ops::Range;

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

/// The canonical sample groups of a pixel with `n` samples: the doubling ranges `[0, 1)`,
/// `[1, 2)`, `[2, 4)`, `[4, 8)`, …, the last cut at `n` (empty for `n = 0`). A renderer sums the
/// samples of a group in order and the group sums in group order, whether it renders the groups
/// at once or as passes of a progressive render: float addition is not associative, and this
/// order, a function of `n` alone, is what makes both bit-identical. Each group is one pass of a
/// progressive render, so the pass `k ≥ 1` doubles the samples so far.
pub fn sample_passes(n: u32) -> Vec<Range<u32>> {
    let mut passes = Vec::new();
    let mut begin = 0u32;
    while begin < n {
        let end = if begin == 0 {
            1
        } else {
            begin.saturating_mul(2).min(n)
        };
        passes.push(begin..end);
        begin = end;
    }
    passes
}

/// The per-pixel sums of the contiguous sample range `samples` of a tile's pixels (whole groups of
/// [`sample_passes`]): what one pass of a progressive render returns. Sums, not averages, so that
/// passes fold exactly ([`TileSums::fold`]) and the average is taken once ([`TileSums::finish`]).
/// 56 bytes per pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct TileSums {
    /// Where the pixels belong.
    pub tile: Tile,
    /// The samples summed (of the job's `n`); empty for [`TileSums::empty`].
    pub samples: Range<u32>,
    /// Sum of the direct light of the samples.
    pub direct: Vec<[f32; 3]>,
    /// Sum of the indirect light (its ambient part included).
    pub indirect: Vec<[f32; 3]>,
    /// Sum of the ambient part of the indirect light.
    pub ambient: Vec<[f32; 3]>,
    /// Sum of the first-hit shading normals (zero for sky samples).
    pub normal: Vec<[f32; 3]>,
    /// Sum of the first-hit distances of the samples that hit, metres.
    pub depth: Vec<f32>,
    /// How many samples hit something.
    pub depth_hits: Vec<u32>,
    /// Rays traced for these samples.
    pub rays_cast: u64,
}

impl TileSums {
    /// Sums of no samples yet, starting at sample `at` (0 for a tile's first pass).
    pub fn empty(tile: Tile, at: u32) -> Self {
        let n = tile.pixel_count();
        Self {
            tile,
            samples: at..at,
            direct: vec![[0.0; 3]; n],
            indirect: vec![[0.0; 3]; n],
            ambient: vec![[0.0; 3]; n],
            normal: vec![[0.0; 3]; n],
            depth: vec![0.0; n],
            depth_hits: vec![0; n],
            rays_cast: 0,
        }
    }

    /// Adds `next`, the sums of the samples right after these (its range starts where this one
    /// ends), pixel by pixel: an empty accumulator takes `next` as it is, so a pixel's sums are
    /// the left fold of its group sums in group order, as [`sample_passes`] prescribes.
    pub fn fold(&mut self, next: &TileSums) {
        debug_assert_eq!(self.tile, next.tile, "sums of one tile");
        debug_assert_eq!(self.samples.end, next.samples.start, "sums fold in order");
        if self.samples.is_empty() {
            let start = self.samples.start;
            *self = next.clone();
            self.samples.start = start;
            return;
        }
        let add3 = |a: &mut [[f32; 3]], b: &[[f32; 3]]| {
            for (a, b) in a.iter_mut().zip(b) {
                *a = (glam::Vec3::from(*a) + glam::Vec3::from(*b)).into();
            }
        };
        add3(&mut self.direct, &next.direct);
        add3(&mut self.indirect, &next.indirect);
        add3(&mut self.ambient, &next.ambient);
        add3(&mut self.normal, &next.normal);
        for (a, b) in self.depth.iter_mut().zip(&next.depth) {
            *a += *b;
        }
        for (a, b) in self.depth_hits.iter_mut().zip(&next.depth_hits) {
            *a += *b;
        }
        self.rays_cast += next.rays_cast;
        self.samples.end = next.samples.end;
    }

    /// The tile image of these sums as the average of `n` samples (the job's count for a finished
    /// tile, the samples so far for a preview): radiance times `1 / n`, the normal normalised,
    /// depth averaged over the samples that hit (infinite where none did).
    pub fn finish(&self, n: u32) -> TileImage {
        let mut img = TileImage::zeroed(self.tile);
        let inv = 1.0 / n.max(1) as f32;
        for p in 0..self.tile.pixel_count() {
            let d = glam::Vec3::from(self.direct[p]);
            let i = glam::Vec3::from(self.indirect[p]);
            img.direct[p] = (d * inv).into();
            img.indirect[p] = (i * inv).into();
            img.ambient[p] = (glam::Vec3::from(self.ambient[p]) * inv).into();
            img.combined[p] = ((d + i) * inv).into();
            img.normal[p] = glam::Vec3::from(self.normal[p]).normalize_or_zero().into();
            if self.depth_hits[p] > 0 {
                img.depth[p] = self.depth[p] / self.depth_hits[p] as f32;
            }
        }
        img.rays_cast = self.rays_cast;
        img
    }

    /// Checks what a renderer can produce for the sums of `samples` (results from workers are
    /// untrusted): every layer one value per pixel, radiance and depth sums finite and ≥ 0,
    /// normals finite, no more hits than samples.
    pub fn check_plausible(&self) -> Result<(), String> {
        let n = self.tile.pixel_count();
        let count = self.samples.end.saturating_sub(self.samples.start);
        for (name, layer) in [
            ("direct", &self.direct),
            ("indirect", &self.indirect),
            ("ambient", &self.ambient),
        ] {
            if layer.len() != n {
                return Err(format!("{name} has {} pixels for {n}", layer.len()));
            }
            if layer
                .iter()
                .any(|p| p.iter().any(|v| !v.is_finite() || *v < 0.0))
            {
                return Err(format!("{name} sums are not finite and non-negative"));
            }
        }
        if self.normal.len() != n || self.depth.len() != n || self.depth_hits.len() != n {
            return Err(format!("normal, depth or hits do not have {n} pixels"));
        }
        if self.normal.iter().any(|p| p.iter().any(|v| !v.is_finite())) {
            return Err("normal sums are not finite".into());
        }
        if self.depth.iter().any(|d| !d.is_finite() || *d < 0.0) {
            return Err("depth sums are not finite and non-negative".into());
        }
        if self.depth_hits.iter().any(|&h| h > count) {
            return Err(format!("more depth hits than the {count} samples"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_passes_double_from_one_and_cover_every_sample_once() {
        assert!(sample_passes(0).is_empty());
        assert_eq!(sample_passes(1), vec![0..1]);
        assert_eq!(sample_passes(2), vec![0..1, 1..2]);
        assert_eq!(sample_passes(3), vec![0..1, 1..2, 2..3]);
        assert_eq!(sample_passes(4), vec![0..1, 1..2, 2..4]);
        assert_eq!(sample_passes(7), vec![0..1, 1..2, 2..4, 4..7]);
        assert_eq!(sample_passes(16), vec![0..1, 1..2, 2..4, 4..8, 8..16]);
        for n in 1..300 {
            let p = sample_passes(n);
            assert_eq!(p[0].start, 0);
            assert_eq!(p.last().map(|r| r.end), Some(n));
            assert!(p
                .windows(2)
                .all(|w| w[0].end == w[1].start && !w[1].is_empty()));
            assert_eq!(p.len(), 1 + (32 - (n - 1).leading_zeros()) as usize, "{n}");
        }
    }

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
