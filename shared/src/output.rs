//! Frame assembly and image files: the [`Framebuffer`] that tiles are inserted into, and its
//! encodings: PNG (8-bit sRGB after exposure and tone mapping) and OpenEXR (linear 32-bit float,
//! one part with the layers `combined`, `direct`, `lb` (the lattice-Boltzmann light only; LB
//! scenes), `ambient` (the ambient sky term and the sky background), `depth.Z` and `normal.XYZ`;
//! `combined = direct + lb + ambient`; path-traced scenes write `indirect` (every bounce's light)
//! in place of `lb` and only the sky background as `ambient`; the bare `R,G,B` channels repeat
//! `combined` so any viewer shows the beauty image). The format follows the output file's
//! extension.

use std::fmt;
use std::io::Cursor;
use std::path::Path;

use crate::scene::ToneMapper;
use crate::tile::TileImage;
use crate::tonemap::to_display_srgb8;

/// An output problem: a tile that does not fit, an unknown extension, an encoder or I/O error.
#[derive(Debug)]
pub struct OutputError(pub String);

impl fmt::Display for OutputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for OutputError {}

/// Image file formats sylva writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageFormat {
    /// 8-bit sRGB PNG, tone-mapped.
    Png,
    /// Linear float OpenEXR with AOV layers.
    Exr,
}

impl ImageFormat {
    /// The format named by a path's extension (`.png`, `.exr`, case-insensitive).
    pub fn from_path(path: &Path) -> Result<ImageFormat, OutputError> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("png") => Ok(ImageFormat::Png),
            Some("exr") => Ok(ImageFormat::Exr),
            _ => Err(OutputError(format!(
                "{}: unknown image format; use a .png or .exr file name",
                path.display()
            ))),
        }
    }
}

/// A whole frame's linear radiance and AOVs, filled tile by tile.
#[derive(Clone, Debug, PartialEq)]
pub struct Framebuffer {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Beauty, linear RGB, row-major.
    pub combined: Vec<[f32; 3]>,
    /// Local illumination only.
    pub direct: Vec<[f32; 3]>,
    /// The indirect term only: lattice-Boltzmann light plus `ambient`.
    pub indirect: Vec<[f32; 3]>,
    /// The ambient part of `indirect`: the uniform-sky term and the sky background
    /// ([`TileImage::ambient`]).
    pub ambient: Vec<[f32; 3]>,
    /// Primary hit distance, metres (infinite for sky).
    pub depth: Vec<f32>,
    /// World-space normal of the primary hit.
    pub normal: Vec<[f32; 3]>,
    /// How many times each pixel was written (to detect holes and overlaps).
    pub coverage: Vec<u8>,
    /// Rays traced, summed over the inserted tiles.
    pub rays_cast: u64,
}

impl Framebuffer {
    /// Bytes of memory one pixel takes in a framebuffer (every layer and the coverage count).
    pub const BYTES_PER_PIXEL: u64 = 5 * 12 + 4 + 1;

    /// Bytes of memory a `width × height` framebuffer takes, without allocating it: what the
    /// coordinator prices a job's frame at before accepting it.
    pub fn bytes_for(width: u32, height: u32) -> u64 {
        u64::from(width) * u64::from(height) * Self::BYTES_PER_PIXEL
    }

    /// Bytes of memory this framebuffer's layers take.
    pub fn heap_bytes(&self) -> u64 {
        let bytes = std::mem::size_of_val(self.combined.as_slice())
            + std::mem::size_of_val(self.direct.as_slice())
            + std::mem::size_of_val(self.indirect.as_slice())
            + std::mem::size_of_val(self.ambient.as_slice())
            + std::mem::size_of_val(self.depth.as_slice())
            + std::mem::size_of_val(self.normal.as_slice())
            + std::mem::size_of_val(self.coverage.as_slice());
        bytes as u64
    }

    /// An empty (black, uncovered) frame.
    pub fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        Self {
            width,
            height,
            combined: vec![[0.0; 3]; n],
            direct: vec![[0.0; 3]; n],
            indirect: vec![[0.0; 3]; n],
            ambient: vec![[0.0; 3]; n],
            depth: vec![f32::INFINITY; n],
            normal: vec![[0.0; 3]; n],
            coverage: vec![0; n],
            rays_cast: 0,
        }
    }

    /// Copies a tile's pixels in. Errors if the tile does not lie inside the frame or its
    /// arrays have the wrong length.
    pub fn insert(&mut self, t: &TileImage) -> Result<(), OutputError> {
        let tile = t.tile;
        if tile.width == 0
            || tile.height == 0
            || tile
                .x0
                .checked_add(tile.width)
                .is_none_or(|x1| x1 > self.width)
            || tile
                .y0
                .checked_add(tile.height)
                .is_none_or(|y1| y1 > self.height)
        {
            return Err(OutputError(format!(
                "tile {tile:?} lies outside the {}x{} frame",
                self.width, self.height
            )));
        }
        let n = tile.pixel_count();
        if [
            t.combined.len(),
            t.direct.len(),
            t.indirect.len(),
            t.ambient.len(),
            t.depth.len(),
            t.normal.len(),
        ]
        .iter()
        .any(|&l| l != n)
        {
            return Err(OutputError(format!(
                "tile {tile:?} carries arrays of the wrong length for {n} pixels"
            )));
        }
        for row in 0..tile.height as usize {
            let src = row * tile.width as usize;
            let dst = (tile.y0 as usize + row) * self.width as usize + tile.x0 as usize;
            let w = tile.width as usize;
            self.combined[dst..dst + w].copy_from_slice(&t.combined[src..src + w]);
            self.direct[dst..dst + w].copy_from_slice(&t.direct[src..src + w]);
            self.indirect[dst..dst + w].copy_from_slice(&t.indirect[src..src + w]);
            self.ambient[dst..dst + w].copy_from_slice(&t.ambient[src..src + w]);
            self.depth[dst..dst + w].copy_from_slice(&t.depth[src..src + w]);
            self.normal[dst..dst + w].copy_from_slice(&t.normal[src..src + w]);
            for c in &mut self.coverage[dst..dst + w] {
                *c = c.saturating_add(1);
            }
        }
        self.rays_cast += t.rays_cast;
        Ok(())
    }

    /// Whether every pixel was written exactly once.
    pub fn is_complete(&self) -> bool {
        self.coverage.iter().all(|&c| c == 1)
    }

    /// Tone-mapped 8-bit sRGB pixels, row-major RGB.
    pub fn to_srgb8(&self, exposure_ev: f32, mapper: ToneMapper) -> Vec<u8> {
        self.combined
            .iter()
            .flat_map(|&p| to_display_srgb8(p, exposure_ev, mapper))
            .collect()
    }

    /// PNG file bytes of the tone-mapped beauty image.
    pub fn encode_png(&self, exposure_ev: f32, mapper: ToneMapper) -> Result<Vec<u8>, OutputError> {
        encode_png_rgb8(self.width, self.height, &self.to_srgb8(exposure_ev, mapper))
    }

    /// The lattice-Boltzmann light alone per pixel: `indirect − ambient` (0 where only the
    /// ambient term or the sky was seen; up to f32 rounding where both were). For a path-traced
    /// frame the same difference is the light of every bounce but the sky background.
    pub fn lb_only(&self) -> Vec<[f32; 3]> {
        self.indirect
            .iter()
            .zip(&self.ambient)
            .map(|(i, a)| [i[0] - a[0], i[1] - a[1], i[2] - a[2]])
            .collect()
    }

    /// OpenEXR file bytes with every layer. `indirect_layer` names the scene's indirect model
    /// ([`crate::render::indirect_layer_name`]): `lb` writes the layer `lb` ([`Self::lb_only`])
    /// and the layer `ambient` (the ambient term and the sky background); `ambient` writes the
    /// whole indirect term as `ambient`; `path` (the path integrator) writes `indirect`, the
    /// indirect term less its `ambient` part (the sky background), and `ambient`. Any other name
    /// is refused.
    pub fn encode_exr(&self, indirect_layer: &str) -> Result<Vec<u8>, OutputError> {
        use exr::prelude::*;
        // The layer that holds the indirect term less its ambient part, when it is split.
        let split = match indirect_layer {
            "lb" => Some(("lb", self.lb_only())),
            "path" => Some(("indirect", self.lb_only())),
            "ambient" => None,
            other => {
                return Err(OutputError(format!(
                    "EXR indirect layer {other:?}: expected \"lb\", \"ambient\" or \"path\""
                )))
            }
        };
        let size = Vec2(self.width as usize, self.height as usize);
        let rgb =
            |prefix: &str, data: &[[f32; 3]], names: [&str; 3]| -> Vec<AnyChannel<FlatSamples>> {
                (0..3)
                    .map(|c| {
                        let name = if prefix.is_empty() {
                            names[c].to_string()
                        } else {
                            format!("{prefix}.{}", names[c])
                        };
                        AnyChannel::new(
                            name.as_str(),
                            FlatSamples::F32(data.iter().map(|p| p[c]).collect()),
                        )
                    })
                    .collect()
            };
        let mut channels = Vec::new();
        channels.extend(rgb("", &self.combined, ["R", "G", "B"]));
        channels.extend(rgb("combined", &self.combined, ["R", "G", "B"]));
        channels.extend(rgb("direct", &self.direct, ["R", "G", "B"]));
        match &split {
            Some((name, rest)) => {
                channels.extend(rgb(name, rest, ["R", "G", "B"]));
                channels.extend(rgb("ambient", &self.ambient, ["R", "G", "B"]));
            }
            None => channels.extend(rgb("ambient", &self.indirect, ["R", "G", "B"])),
        }
        channels.extend(rgb("normal", &self.normal, ["X", "Y", "Z"]));
        channels.push(AnyChannel::new(
            "depth.Z",
            FlatSamples::F32(self.depth.clone()),
        ));
        let layer = Layer::new(
            size,
            LayerAttributes::named("sylva"),
            Encoding::FAST_LOSSLESS,
            AnyChannels::sort(SmallVec::from_vec(channels)),
        );
        let mut bytes = Cursor::new(Vec::new());
        Image::from_layer(layer)
            .write()
            .to_buffered(&mut bytes)
            .map_err(|e| OutputError(format!("cannot encode EXR: {e}")))?;
        Ok(bytes.into_inner())
    }

    /// Writes the frame to `path` in the format its extension names.
    pub fn write(
        &self,
        path: &Path,
        exposure_ev: f32,
        mapper: ToneMapper,
        indirect_layer: &str,
    ) -> Result<(), OutputError> {
        let bytes = match ImageFormat::from_path(path)? {
            ImageFormat::Png => self.encode_png(exposure_ev, mapper)?,
            ImageFormat::Exr => self.encode_exr(indirect_layer)?,
        };
        std::fs::write(path, bytes)
            .map_err(|e| OutputError(format!("cannot write {}: {e}", path.display())))
    }
}

/// PNG bytes of an 8-bit RGB image.
pub fn encode_png_rgb8(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>, OutputError> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(rgb, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| OutputError(format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tile::{split_frame, Tile};

    #[test]
    fn framebuffer_price_equals_the_memory_of_an_allocated_framebuffer() {
        for (w, h) in [(1, 1), (3, 2), (64, 48)] {
            assert_eq!(
                Framebuffer::new(w, h).heap_bytes(),
                Framebuffer::bytes_for(w, h)
            );
        }
    }

    fn gradient_tile(tile: Tile, frame_w: u32) -> TileImage {
        let mut t = TileImage::zeroed(tile);
        for row in 0..tile.height {
            for col in 0..tile.width {
                let i = (row * tile.width + col) as usize;
                let (x, y) = (tile.x0 + col, tile.y0 + row);
                let v = (y * frame_w + x) as f32;
                t.combined[i] = [v, v * 0.5, 1.0];
                t.direct[i] = [v, 0.0, 0.0];
                t.indirect[i] = [0.0, v * 0.5, 1.0];
                t.ambient[i] = [0.0, v * 0.25, 1.0];
                t.depth[i] = v;
            }
        }
        t
    }

    #[test]
    fn framebuffer_rejects_tiles_outside_the_frame() {
        let mut fb = Framebuffer::new(10, 10);
        let t = TileImage::zeroed(Tile {
            x0: 8,
            y0: 0,
            width: 4,
            height: 4,
        });
        assert!(fb.insert(&t).is_err());
        let mut bad = TileImage::zeroed(Tile {
            x0: 0,
            y0: 0,
            width: 4,
            height: 4,
        });
        bad.depth.pop();
        assert!(fb.insert(&bad).is_err());
    }

    #[test]
    fn exr_round_trips_every_layer_exactly() {
        let (w, h) = (13, 7);
        let mut fb = Framebuffer::new(w, h);
        for tile in split_frame(w, h, 4) {
            fb.insert(&gradient_tile(tile, w)).expect("tile fits");
        }
        assert!(fb.is_complete());
        let bytes = fb.encode_exr("lb").expect("encodes");
        let path =
            std::env::temp_dir().join(format!("sylva-exr-roundtrip-{}.exr", std::process::id()));
        std::fs::write(&path, bytes).expect("temp file");
        let image = exr::prelude::read_all_flat_layers_from_file(&path).expect("decodes");
        std::fs::remove_file(&path).ok();
        let layer = &image.layer_data[0];
        let names: Vec<String> = layer
            .channel_data
            .list
            .iter()
            .map(|c| c.name.to_string())
            .collect();
        for expected in [
            "R",
            "G",
            "B",
            "combined.R",
            "direct.R",
            "lb.G",
            "ambient.B",
            "depth.Z",
            "normal.X",
        ] {
            assert!(
                names.iter().any(|n| n == expected),
                "missing channel {expected} in {names:?}"
            );
        }
        let depth = layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name.to_string() == "depth.Z")
            .expect("depth");
        match &depth.sample_data {
            exr::prelude::FlatSamples::F32(v) => assert_eq!(*v, fb.depth),
            other => panic!("depth stored as {other:?}"),
        }
        let channel = |name: &str| -> Vec<f32> {
            let c = layer
                .channel_data
                .list
                .iter()
                .find(|c| c.name.to_string() == name)
                .unwrap_or_else(|| panic!("channel {name}"));
            match &c.sample_data {
                exr::prelude::FlatSamples::F32(v) => v.clone(),
                other => panic!("{name} stored as {other:?}"),
            }
        };
        // `lb` is the indirect light less its ambient part; `ambient` is that part.
        let want_lb: Vec<f32> = fb.lb_only().iter().map(|p| p[1]).collect();
        assert_eq!(channel("lb.G"), want_lb);
        assert_eq!(channel("lb.B"), vec![0.0; fb.combined.len()]);
        let want_ambient: Vec<f32> = fb.ambient.iter().map(|p| p[1]).collect();
        assert_eq!(channel("ambient.G"), want_ambient);
        assert!(want_lb.iter().any(|&v| v > 0.0));
    }

    #[test]
    fn exr_of_an_ambient_scene_has_no_lb_layer_and_unknown_models_are_refused() {
        let mut fb = Framebuffer::new(2, 1);
        fb.indirect = vec![[0.5, 0.25, 1.0], [0.0, 2.0, 3.0]];
        fb.ambient = fb.indirect.clone();
        let bytes = fb.encode_exr("ambient").expect("encodes");
        let path =
            std::env::temp_dir().join(format!("sylva-exr-ambient-{}.exr", std::process::id()));
        std::fs::write(&path, bytes).expect("temp file");
        let image = exr::prelude::read_all_flat_layers_from_file(&path).expect("decodes");
        std::fs::remove_file(&path).ok();
        let names: Vec<String> = image.layer_data[0]
            .channel_data
            .list
            .iter()
            .map(|c| c.name.to_string())
            .collect();
        assert!(names.iter().any(|n| n == "ambient.G"), "{names:?}");
        assert!(!names.iter().any(|n| n.starts_with("lb.")), "{names:?}");
        let e = fb.encode_exr("indirect").expect_err("unknown model");
        assert!(e.to_string().contains("\"indirect\""), "{e}");
    }

    #[test]
    fn exr_of_a_path_traced_scene_writes_indirect_and_sky_background_layers() {
        let mut fb = Framebuffer::new(2, 1);
        fb.indirect = vec![[0.5, 0.25, 1.0], [0.25, 2.0, 3.0]];
        fb.ambient = vec![[0.5, 0.25, 1.0], [0.0, 0.0, 0.0]];
        let bytes = fb.encode_exr("path").expect("encodes");
        let path = std::env::temp_dir().join(format!("sylva-exr-path-{}.exr", std::process::id()));
        std::fs::write(&path, bytes).expect("temp file");
        let image = exr::prelude::read_all_flat_layers_from_file(&path).expect("decodes");
        std::fs::remove_file(&path).ok();
        let list = &image.layer_data[0].channel_data.list;
        let channel = |name: &str| -> Option<Vec<f32>> {
            list.iter()
                .find(|c| c.name.to_string() == name)
                .map(|c| match &c.sample_data {
                    exr::prelude::FlatSamples::F32(v) => v.clone(),
                    other => panic!("{name} stored as {other:?}"),
                })
        };
        assert_eq!(channel("indirect.G"), Some(vec![0.0, 2.0]));
        assert_eq!(channel("ambient.R"), Some(vec![0.5, 0.0]));
        assert!(
            channel("lb.G").is_none(),
            "a path-traced frame has no lb layer"
        );
    }

    #[test]
    fn png_has_the_frame_size_and_tone_mapped_pixels() {
        let mut fb = Framebuffer::new(3, 2);
        fb.combined = vec![[0.0; 3], [1.0; 3], [100.0; 3], [0.0; 3], [0.0; 3], [0.0; 3]];
        let png = fb.encode_png(0.0, ToneMapper::Clamp).expect("encodes");
        let img = image::load_from_memory(&png).expect("decodes").to_rgb8();
        assert_eq!(img.dimensions(), (3, 2));
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(1, 0).0, [255, 255, 255]);
        assert_eq!(img.get_pixel(2, 0).0, [255, 255, 255]);
    }

    #[test]
    fn format_follows_the_extension() {
        assert_eq!(
            ImageFormat::from_path(Path::new("a/b.PNG")).ok(),
            Some(ImageFormat::Png)
        );
        assert_eq!(
            ImageFormat::from_path(Path::new("x.exr")).ok(),
            Some(ImageFormat::Exr)
        );
        assert!(ImageFormat::from_path(Path::new("x.jpg")).is_err());
    }
}
