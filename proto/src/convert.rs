//! Conversions between the wire's tile types and `sylva_core`'s: [`Tile`] and [`TileImage`] to and
//! from `v1::Tile` and `v1::TilePixels` (packed little-endian f32), and a pass's [`TileSums`] to
//! and from `v1::TileSums`, with length checks on the way in.

use sylva_core::tile::{Tile, TileImage, TileSums};

use crate::v1;

/// Why wire pixels are not a valid tile image.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PixelsError {
    /// The tile field was absent or empty.
    #[error("tile is missing or has zero size")]
    BadTile,
    /// The tile is too large for its pixels to fit in memory at all.
    #[error("a {width}x{height} tile is too large to hold")]
    TooLarge {
        /// Tile width.
        width: u32,
        /// Tile height.
        height: u32,
    },
    /// A pass's sample range is empty or reversed.
    #[error("sample range {begin}..{end} is empty")]
    BadSamples {
        /// First sample.
        begin: u32,
        /// One past the last.
        end: u32,
    },
    /// An AOV has the wrong number of bytes for the tile.
    #[error("AOV {aov} has {got} bytes, expected {expected} for a {width}x{height} tile")]
    BadLength {
        /// Which AOV.
        aov: &'static str,
        /// Bytes received.
        got: usize,
        /// Bytes expected.
        expected: usize,
        /// Tile width.
        width: u32,
        /// Tile height.
        height: u32,
    },
}

/// A domain tile as the wire spells it.
pub fn tile_to_proto(t: Tile) -> v1::Tile {
    v1::Tile {
        x0: t.x0,
        y0: t.y0,
        width: t.width,
        height: t.height,
    }
}

/// A wire tile, checked to be non-empty.
pub fn tile_from_proto(t: Option<&v1::Tile>) -> Result<Tile, PixelsError> {
    let t = t.ok_or(PixelsError::BadTile)?;
    if t.width == 0 || t.height == 0 {
        return Err(PixelsError::BadTile);
    }
    Ok(Tile {
        x0: t.x0,
        y0: t.y0,
        width: t.width,
        height: t.height,
    })
}

fn pack3(v: &[[f32; 3]]) -> Vec<u8> {
    v.iter().flatten().flat_map(|x| x.to_le_bytes()).collect()
}

fn pack1(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn floats(bytes: &[u8]) -> impl Iterator<Item = f32> + '_ {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}

fn unpack3(aov: &'static str, bytes: &[u8], tile: Tile) -> Result<Vec<[f32; 3]>, PixelsError> {
    check(aov, bytes, tile, 12)?;
    let f: Vec<f32> = floats(bytes).collect();
    Ok(f.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

fn check(aov: &'static str, bytes: &[u8], tile: Tile, per_pixel: usize) -> Result<(), PixelsError> {
    // A tile's size comes off the wire: its byte count may not fit in a usize.
    let expected = tile
        .pixel_count()
        .checked_mul(per_pixel)
        .ok_or(PixelsError::TooLarge {
            width: tile.width,
            height: tile.height,
        })?;
    if bytes.len() == expected {
        Ok(())
    } else {
        Err(PixelsError::BadLength {
            aov,
            got: bytes.len(),
            expected,
            width: tile.width,
            height: tile.height,
        })
    }
}

/// A tile image as wire pixels.
pub fn pixels_to_proto(image: &TileImage) -> v1::TilePixels {
    v1::TilePixels {
        tile: Some(tile_to_proto(image.tile)),
        combined: pack3(&image.combined),
        direct: pack3(&image.direct),
        indirect: pack3(&image.indirect),
        ambient: pack3(&image.ambient),
        depth: pack1(&image.depth),
        normal: pack3(&image.normal),
        rays_cast: image.rays_cast,
    }
}

/// Wire pixels as a tile image, every AOV checked against the tile's size.
pub fn pixels_from_proto(p: &v1::TilePixels) -> Result<TileImage, PixelsError> {
    let tile = tile_from_proto(p.tile.as_ref())?;
    check("depth", &p.depth, tile, 4)?;
    Ok(TileImage {
        tile,
        combined: unpack3("combined", &p.combined, tile)?,
        direct: unpack3("direct", &p.direct, tile)?,
        indirect: unpack3("indirect", &p.indirect, tile)?,
        ambient: unpack3("ambient", &p.ambient, tile)?,
        depth: floats(&p.depth).collect(),
        normal: unpack3("normal", &p.normal, tile)?,
        rays_cast: p.rays_cast,
    })
}

/// A pass's sums as the wire spells them.
pub fn sums_to_proto(s: &TileSums) -> v1::TileSums {
    v1::TileSums {
        tile: Some(tile_to_proto(s.tile)),
        sample_begin: s.samples.start,
        sample_end: s.samples.end,
        direct: pack3(&s.direct),
        indirect: pack3(&s.indirect),
        ambient: pack3(&s.ambient),
        normal: pack3(&s.normal),
        depth: pack1(&s.depth),
        depth_hits: s.depth_hits.iter().flat_map(|h| h.to_le_bytes()).collect(),
        rays_cast: s.rays_cast,
    }
}

/// Wire sums as a pass's [`TileSums`], every layer checked against the tile's size and the range
/// checked to be non-empty.
pub fn sums_from_proto(p: &v1::TileSums) -> Result<TileSums, PixelsError> {
    let tile = tile_from_proto(p.tile.as_ref())?;
    if p.sample_begin >= p.sample_end {
        return Err(PixelsError::BadSamples {
            begin: p.sample_begin,
            end: p.sample_end,
        });
    }
    check("depth", &p.depth, tile, 4)?;
    check("depth_hits", &p.depth_hits, tile, 4)?;
    Ok(TileSums {
        tile,
        samples: p.sample_begin..p.sample_end,
        direct: unpack3("direct", &p.direct, tile)?,
        indirect: unpack3("indirect", &p.indirect, tile)?,
        ambient: unpack3("ambient", &p.ambient, tile)?,
        normal: unpack3("normal", &p.normal, tile)?,
        depth: floats(&p.depth).collect(),
        depth_hits: p
            .depth_hits
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        rays_cast: p.rays_cast,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn tile_image_round_trips_bit_for_bit() {
        let tile = Tile {
            x0: 3,
            y0: 5,
            width: 2,
            height: 3,
        };
        let mut image = TileImage::zeroed(tile);
        image.combined[4] = [1.5, -0.0, f32::MIN_POSITIVE];
        image.depth[1] = 7.25;
        image.ambient[2] = [0.25, 0.5, 2.0];
        image.rays_cast = 42;
        assert_eq!(pixels_from_proto(&pixels_to_proto(&image)), Ok(image));
    }

    #[test]
    fn tile_sums_round_trip_bit_for_bit_and_an_empty_range_is_rejected() {
        let tile = Tile {
            x0: 1,
            y0: 2,
            width: 3,
            height: 2,
        };
        let mut sums = TileSums::empty(tile, 2);
        sums.samples = 2..4;
        sums.direct[5] = [1.5, 0.0, f32::MIN_POSITIVE];
        sums.normal[0] = [-0.5, 0.25, 1.0];
        sums.depth[3] = 9.5;
        sums.depth_hits[3] = 2;
        sums.rays_cast = 77;
        assert_eq!(sums_from_proto(&sums_to_proto(&sums)), Ok(sums.clone()));
        let mut p = sums_to_proto(&sums);
        p.sample_end = 2;
        assert!(matches!(
            sums_from_proto(&p),
            Err(PixelsError::BadSamples { .. })
        ));
        let mut p = sums_to_proto(&sums);
        p.depth_hits.pop();
        assert!(matches!(
            sums_from_proto(&p),
            Err(PixelsError::BadLength {
                aov: "depth_hits",
                ..
            })
        ));
    }

    #[test]
    fn pixels_of_the_wrong_length_are_rejected() {
        let tile = Tile {
            x0: 0,
            y0: 0,
            width: 2,
            height: 2,
        };
        let mut p = pixels_to_proto(&TileImage::zeroed(tile));
        p.normal.pop();
        assert!(matches!(
            pixels_from_proto(&p),
            Err(PixelsError::BadLength { aov: "normal", .. })
        ));
    }
}
