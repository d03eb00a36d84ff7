//! Frame assembly and image files: the [`Framebuffer`] that tiles are inserted into, and its
//! encodings: PNG (8-bit sRGB after exposure and tone mapping) and OpenEXR (linear 32-bit float,
//! one part with the layers `combined`, `direct`, `lb` (the lattice-Boltzmann light only; LB
//! scenes), `ambient` (the ambient sky term and the sky background), `depth.Z` and `normal.XYZ`;
//! `combined = direct + lb + ambient`; path-traced scenes write `indirect` (every bounce's light)
//! in place of `lb` and only the sky background as `ambient`; the bare `R,G,B` channels repeat
//! `combined` so any viewer shows the beauty image). The format follows the output file's
//! extension.
//!
//! Both encoders stream: they read any [`FrameRows`] (a [`Framebuffer`] in memory, or a
//! [`crate::disk_frame::DiskFramebuffer`] in a scratch file) a block of rows at a time and write
//! as they go, so encoding a frame takes a few row blocks of memory, not the frame.

use std::fmt;
use std::io::{Cursor, Seek, Write};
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
        check_tile_fits(t, self.width, self.height)?;
        let tile = t.tile;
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
        let mut out = Vec::new();
        encode_png_to(&mut &*self, exposure_ev, mapper, &mut out)?;
        Ok(out)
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

    /// OpenEXR file bytes with every layer ([`encode_exr_to`] into memory). `indirect_layer`
    /// names the scene's indirect model ([`crate::render::indirect_layer_name`]): `lb` writes the
    /// layer `lb` ([`Self::lb_only`]) and the layer `ambient` (the ambient term and the sky
    /// background); `ambient` writes the whole indirect term as `ambient`; `path` (the path
    /// integrator) writes `indirect`, the indirect term less its `ambient` part (the sky
    /// background), and `ambient`. Any other name is refused.
    pub fn encode_exr(&self, indirect_layer: &str) -> Result<Vec<u8>, OutputError> {
        let mut bytes = Cursor::new(Vec::new());
        encode_exr_to(&mut &*self, indirect_layer, &mut bytes)?;
        Ok(bytes.into_inner())
    }

    /// Writes the frame to `path` in the format its extension names, streaming it row by row.
    pub fn write(
        &self,
        path: &Path,
        exposure_ev: f32,
        mapper: ToneMapper,
        indirect_layer: &str,
    ) -> Result<(), OutputError> {
        let format = ImageFormat::from_path(path)?;
        let file = std::fs::File::create(path)
            .map_err(|e| OutputError(format!("cannot create {}: {e}", path.display())))?;
        let mut out = std::io::BufWriter::new(file);
        let written = match format {
            ImageFormat::Png => encode_png_to(&mut &*self, exposure_ev, mapper, &mut out),
            ImageFormat::Exr => encode_exr_to(&mut &*self, indirect_layer, &mut out),
        }
        .and_then(|()| {
            out.flush()
                .map_err(|e| OutputError(format!("cannot write {}: {e}", path.display())))
        });
        if written.is_err() {
            // No half-written image is left behind.
            let _ = std::fs::remove_file(path);
        }
        written
    }
}

/// Checks that tile image `t` lies inside a `width × height` frame and carries one value a pixel
/// in every layer.
pub(crate) fn check_tile_fits(t: &TileImage, width: u32, height: u32) -> Result<(), OutputError> {
    let tile = t.tile;
    if tile.width == 0
        || tile.height == 0
        || tile.x0.checked_add(tile.width).is_none_or(|x1| x1 > width)
        || tile
            .y0
            .checked_add(tile.height)
            .is_none_or(|y1| y1 > height)
    {
        return Err(OutputError(format!(
            "tile {tile:?} lies outside the {width}x{height} frame"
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
    Ok(())
}

/// Whole rows of a frame's layers, row-major, as [`FrameRows::rows`] lends them.
#[derive(Clone, Copy, Debug)]
pub struct Rows<'a> {
    /// Beauty, linear RGB.
    pub combined: &'a [[f32; 3]],
    /// Local illumination only.
    pub direct: &'a [[f32; 3]],
    /// The indirect term (lattice-Boltzmann light plus `ambient`).
    pub indirect: &'a [[f32; 3]],
    /// The ambient part of `indirect`.
    pub ambient: &'a [[f32; 3]],
    /// Primary hit distance, metres.
    pub depth: &'a [f32],
    /// World-space normal of the primary hit.
    pub normal: &'a [[f32; 3]],
}

/// A frame that the streaming encoders ([`encode_exr_to`], [`encode_png_to`]) read a block of
/// rows at a time, so that a frame kept on disk ([`crate::disk_frame::DiskFramebuffer`]) is
/// encoded without ever being in memory whole.
pub trait FrameRows {
    /// Width in pixels.
    fn width(&self) -> u32;
    /// Height in pixels.
    fn height(&self) -> u32;
    /// Rows `y0 .. y0 + count` of every layer (`y0 + count ≤ height`).
    fn rows(&mut self, y0: u32, count: u32) -> Result<Rows<'_>, OutputError>;
}

impl FrameRows for &Framebuffer {
    fn width(&self) -> u32 {
        self.width
    }

    fn height(&self) -> u32 {
        self.height
    }

    fn rows(&mut self, y0: u32, count: u32) -> Result<Rows<'_>, OutputError> {
        if y0.checked_add(count).is_none_or(|y1| y1 > self.height) {
            return Err(OutputError(format!(
                "rows {y0}..{} lie outside the {}x{} frame",
                u64::from(y0) + u64::from(count),
                self.width,
                self.height
            )));
        }
        let w = self.width as usize;
        let range = y0 as usize * w..(y0 + count) as usize * w;
        Ok(Rows {
            combined: &self.combined[range.clone()],
            direct: &self.direct[range.clone()],
            indirect: &self.indirect[range.clone()],
            ambient: &self.ambient[range.clone()],
            depth: &self.depth[range.clone()],
            normal: &self.normal[range],
        })
    }
}

/// About how many bytes of frame rows the streaming encoders ask for at once (at least one
/// row): with 64 bytes a pixel, 64 rows of a 1024-pixel-wide frame, 4 rows of a 16384-wide one.
pub const ROW_BLOCK_BYTES: u64 = 4 << 20;

/// How many rows of a `width`-pixel frame make one read of about [`ROW_BLOCK_BYTES`], rounded
/// down to a multiple of `multiple` (at least `multiple`).
fn rows_per_read(width: u32, multiple: u32) -> u32 {
    let row_bytes = u64::from(width.max(1)) * 64;
    let rows = u32::try_from(ROW_BLOCK_BYTES / row_bytes).unwrap_or(u32::MAX);
    (rows / multiple).max(1) * multiple
}

/// Where an EXR channel's samples come from.
#[derive(Clone, Copy, Debug)]
enum ExrSource {
    /// A component of `combined`.
    Combined(usize),
    /// A component of `direct`.
    Direct(usize),
    /// A component of `indirect − ambient` (the lattice-Boltzmann light alone).
    LbOnly(usize),
    /// A component of `ambient`.
    Ambient(usize),
    /// A component of the whole `indirect` term (written as `ambient` by the ambient model).
    Indirect(usize),
    /// A component of `normal`.
    Normal(usize),
    /// `depth`.
    Depth,
}

/// The EXR channels of a frame, sorted by name as the format requires: the bare `R,G,B` repeat
/// `combined`; `indirect_layer` (`lb`, `ambient` or `path`) decides how the indirect term is
/// written.
fn exr_channels(indirect_layer: &str) -> Result<Vec<(String, ExrSource)>, OutputError> {
    let rgb = ["R", "G", "B"];
    let xyz = ["X", "Y", "Z"];
    let mut channels = Vec::new();
    let mut layer = |prefix: &str, names: [&str; 3], source: fn(usize) -> ExrSource| {
        for (c, name) in names.iter().enumerate() {
            let name = if prefix.is_empty() {
                (*name).to_string()
            } else {
                format!("{prefix}.{name}")
            };
            channels.push((name, source(c)));
        }
    };
    layer("", rgb, ExrSource::Combined);
    layer("combined", rgb, ExrSource::Combined);
    layer("direct", rgb, ExrSource::Direct);
    match indirect_layer {
        "lb" => {
            layer("lb", rgb, ExrSource::LbOnly);
            layer("ambient", rgb, ExrSource::Ambient);
        }
        "path" => {
            layer("indirect", rgb, ExrSource::LbOnly);
            layer("ambient", rgb, ExrSource::Ambient);
        }
        "ambient" => layer("ambient", rgb, ExrSource::Indirect),
        other => {
            return Err(OutputError(format!(
                "EXR indirect layer {other:?}: expected \"lb\", \"ambient\" or \"path\""
            )))
        }
    }
    layer("normal", xyz, ExrSource::Normal);
    channels.push(("depth.Z".to_string(), ExrSource::Depth));
    channels.sort_by(|a, b| a.0.as_bytes().cmp(b.0.as_bytes()));
    Ok(channels)
}

/// Appends row `row` of `rows` (`width` pixels) for channel `source`, native-endian as the
/// exr crate's uncompressed blocks hold them.
fn push_exr_row(out: &mut Vec<u8>, rows: &Rows<'_>, row: usize, width: usize, source: ExrSource) {
    let range = row * width..(row + 1) * width;
    let mut put = |v: f32| out.extend_from_slice(&v.to_ne_bytes());
    match source {
        ExrSource::Combined(c) => rows.combined[range].iter().for_each(|p| put(p[c])),
        ExrSource::Direct(c) => rows.direct[range].iter().for_each(|p| put(p[c])),
        ExrSource::LbOnly(c) => rows.indirect[range.clone()]
            .iter()
            .zip(&rows.ambient[range])
            .for_each(|(i, a)| put(i[c] - a[c])),
        ExrSource::Ambient(c) => rows.ambient[range].iter().for_each(|p| put(p[c])),
        ExrSource::Indirect(c) => rows.indirect[range].iter().for_each(|p| put(p[c])),
        ExrSource::Normal(c) => rows.normal[range].iter().for_each(|p| put(p[c])),
        ExrSource::Depth => rows.depth[range].iter().for_each(|&d| put(d)),
    }
}

/// Encodes `frame` as OpenEXR into `out`: one part named `sylva`, linear 32-bit float, RLE
/// compressed scan lines in increasing order, with the layers of the module documentation
/// (`indirect_layer` as in [`Framebuffer::encode_exr`]). The frame is read a block of about
/// [`ROW_BLOCK_BYTES`] at a time and each scan line is compressed and written as it is made, so
/// memory stays a few row blocks whatever the frame's size. `out` should be buffered.
pub fn encode_exr_to<W: Write + Seek>(
    frame: &mut impl FrameRows,
    indirect_layer: &str,
    out: W,
) -> Result<(), OutputError> {
    use exr::block::writer::ChunksWriter as _;
    use exr::block::UncompressedBlock;
    use exr::meta::attribute::{ChannelDescription, LineOrder, SampleType};
    use exr::meta::header::Header;
    use exr::meta::BlockDescription;
    use exr::prelude::{Compression, SmallVec, Vec2};

    let channels = exr_channels(indirect_layer)?;
    let (width, height) = (frame.width(), frame.height());
    let descriptions = channels
        .iter()
        .map(|(name, _)| ChannelDescription::named(name.as_str(), SampleType::F32))
        .collect();
    let header = Header::new(
        "sylva".into(),
        Vec2(width as usize, height as usize),
        descriptions,
    )
    .with_encoding(
        Compression::RLE,
        BlockDescription::ScanLines,
        LineOrder::Increasing,
    );
    let lines_per_block = u32::try_from(header.max_block_pixel_size().height())
        .expect("an EXR block has at most 32 lines");
    let mut source_error = None;
    let written = exr::block::write(
        out,
        SmallVec::from_vec(vec![header]),
        true,
        |meta, chunk_writer| {
            let mut blocks =
                exr::block::enumerate_ordered_header_block_indices(&meta.headers).peekable();
            let mut compressor = chunk_writer.sequential_blocks_compressor(&meta);
            let step = rows_per_read(width, lines_per_block);
            let mut y0 = 0;
            while y0 < height {
                let count = step.min(height - y0);
                let rows = match frame.rows(y0, count) {
                    Ok(rows) => rows,
                    Err(e) => {
                        source_error = Some(e);
                        return Err(exr::error::Error::Aborted);
                    }
                };
                let end = (y0 + count) as usize;
                while let Some((index, block)) = blocks.next_if(|(_, b)| b.pixel_position.y() < end)
                {
                    let first = block.pixel_position.y() - y0 as usize;
                    let mut data = Vec::with_capacity(
                        meta.headers[0].channels.bytes_per_pixel * block.pixel_size.area(),
                    );
                    for row in first..first + block.pixel_size.height() {
                        for &(_, source) in &channels {
                            push_exr_row(&mut data, &rows, row, width as usize, source);
                        }
                    }
                    compressor.compress_block(index, UncompressedBlock { index: block, data })?;
                }
                y0 += count;
            }
            Ok(())
        },
    );
    match (written, source_error) {
        (_, Some(e)) => Err(e),
        (Err(e), None) => Err(OutputError(format!("cannot encode EXR: {e}"))),
        (Ok(()), None) => Ok(()),
    }
}

/// Encodes the tone-mapped beauty image of `frame` as an 8-bit sRGB PNG into `out`, a block of
/// rows at a time (memory stays a few row blocks whatever the frame's size).
pub fn encode_png_to<W: Write>(
    frame: &mut impl FrameRows,
    exposure_ev: f32,
    mapper: ToneMapper,
    out: W,
) -> Result<(), OutputError> {
    let (width, height) = (frame.width(), frame.height());
    let png_error = |e: png::EncodingError| OutputError(format!("cannot encode PNG: {e}"));
    let mut writer = png_encoder(out, width, height)
        .write_header()
        .map_err(png_error)?;
    let mut stream = writer.stream_writer().map_err(png_error)?;
    let step = rows_per_read(width, 1);
    let mut rgb8 = Vec::new();
    let mut y0 = 0;
    while y0 < height {
        let count = step.min(height - y0);
        let rows = frame.rows(y0, count)?;
        rgb8.clear();
        rgb8.extend(
            rows.combined
                .iter()
                .flat_map(|&p| to_display_srgb8(p, exposure_ev, mapper)),
        );
        stream
            .write_all(&rgb8)
            .map_err(|e| OutputError(format!("cannot encode PNG: {e}")))?;
        y0 += count;
    }
    stream.finish().map_err(png_error)?;
    writer.finish().map_err(png_error)
}

/// Encodes `frame` as both outputs in one pass over its rows: the EXR of [`encode_exr_to`] into
/// `exr_out` and the PNG of [`encode_png_to`] into `png_out`, each row block read once and fed
/// to both (what a frame kept on disk is encoded with, so its scratch file is read once).
pub fn encode_exr_and_png_to<E: Write + Seek, P: Write>(
    frame: &mut impl FrameRows,
    indirect_layer: &str,
    exr_out: E,
    exposure_ev: f32,
    mapper: ToneMapper,
    png_out: P,
) -> Result<(), OutputError> {
    let (width, height) = (frame.width(), frame.height());
    let png_error = |e: png::EncodingError| OutputError(format!("cannot encode PNG: {e}"));
    let mut writer = png_encoder(png_out, width, height)
        .write_header()
        .map_err(png_error)?;
    {
        let png = writer.stream_writer().map_err(png_error)?;
        let mut tee = PngTee {
            frame,
            png,
            exposure_ev,
            mapper,
            next_row: 0,
            rgb8: Vec::new(),
        };
        encode_exr_to(&mut tee, indirect_layer, exr_out)?;
        if tee.next_row != height {
            return Err(OutputError(format!(
                "the PNG got {} of {height} rows",
                tee.next_row
            )));
        }
        tee.png.finish().map_err(png_error)?;
    }
    writer.finish().map_err(png_error)
}

/// The PNG encoder both paths use: 8-bit RGB, fast deflate, adaptive filters.
fn png_encoder<'a, W: Write>(out: W, width: u32, height: u32) -> png::Encoder<'a, W> {
    let mut encoder = png::Encoder::new(out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    encoder.set_filter(png::Filter::Adaptive);
    encoder
}

/// A [`FrameRows`] that lends `frame`'s rows and writes each block's tone-mapped beauty to a PNG
/// stream on the way (rows must be asked for in order, each once, as [`encode_exr_to`] does).
struct PngTee<'f, 'w, F, P: Write> {
    frame: &'f mut F,
    png: png::StreamWriter<'w, P>,
    exposure_ev: f32,
    mapper: ToneMapper,
    /// The next row the PNG expects.
    next_row: u32,
    /// Tone-mapped bytes of the block; reused.
    rgb8: Vec<u8>,
}

impl<F: FrameRows, P: Write> FrameRows for PngTee<'_, '_, F, P> {
    fn width(&self) -> u32 {
        self.frame.width()
    }

    fn height(&self) -> u32 {
        self.frame.height()
    }

    fn rows(&mut self, y0: u32, count: u32) -> Result<Rows<'_>, OutputError> {
        if y0 != self.next_row {
            return Err(OutputError(format!(
                "rows read out of order for the PNG: {y0}, expected {}",
                self.next_row
            )));
        }
        let rows = self.frame.rows(y0, count)?;
        self.rgb8.clear();
        let (exposure_ev, mapper) = (self.exposure_ev, self.mapper);
        self.rgb8.extend(
            rows.combined
                .iter()
                .flat_map(|&p| to_display_srgb8(p, exposure_ev, mapper)),
        );
        self.png
            .write_all(&self.rgb8)
            .map_err(|e| OutputError(format!("cannot encode PNG: {e}")))?;
        self.next_row = y0 + count;
        Ok(rows)
    }
}

/// An upper bound on the bytes of a `width × height` frame's two outputs together: the EXR of
/// [`encode_exr_to`] (RLE falls back to raw samples where it would grow them: at most 19
/// channels of 4 bytes, plus 16 bytes of offset and chunk header a scan line and 64 KiB of
/// header) and the PNG of [`encode_png_to`] (3 bytes a pixel and a filter byte a row, plus 1 %
/// and 64 KiB for incompressible data). What the coordinator reserves for a job's outputs.
pub fn encoded_bytes_bound(width: u32, height: u32) -> u64 {
    let (w, h) = (u64::from(width), u64::from(height));
    let exr = 19 * 4 * w * h + 16 * h + (64 << 10);
    let png_raw = (3 * w + 1) * h;
    let png = png_raw + png_raw / 100 + (64 << 10);
    exr + png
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

    /// A frame of pseudo-random values (no run for RLE or deflate to shorten).
    fn noise_frame(w: u32, h: u32) -> Framebuffer {
        let mut fb = Framebuffer::new(w, h);
        let mut state = 0x9e37_79b9_u32;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state >> 8) as f32 / (1 << 20) as f32
        };
        for i in 0..(w * h) as usize {
            fb.combined[i] = [next(), next(), next()];
            fb.direct[i] = [next(), next(), next()];
            fb.indirect[i] = [next(), next(), next()];
            fb.ambient[i] = [next(), next(), next()];
            fb.normal[i] = [next(), next(), next()];
            fb.depth[i] = next();
        }
        fb
    }

    /// Every channel of the first layer of an EXR file, by name.
    fn exr_channels_of(bytes: &[u8]) -> Vec<(String, Vec<f32>)> {
        use exr::prelude::*;
        let image = read()
            .no_deep_data()
            .largest_resolution_level()
            .all_channels()
            .first_valid_layer()
            .all_attributes()
            .from_buffered(Cursor::new(bytes))
            .expect("decodes");
        image
            .layer_data
            .channel_data
            .list
            .iter()
            .map(|c| match &c.sample_data {
                FlatSamples::F32(v) => (c.name.to_string(), v.clone()),
                other => panic!("{} stored as {other:?}", c.name),
            })
            .collect()
    }

    #[test]
    fn streamed_exr_holds_every_channel_of_the_exr_crates_own_image_writer() {
        use exr::prelude::*;
        // Taller than one row block, so the encoder reads the frame in several blocks.
        let fb = noise_frame(1024, 150);
        let streamed = fb.encode_exr("lb").expect("encodes");
        // The reference: the crate's high-level writer over whole-frame channel vectors.
        let lb = fb.lb_only();
        let split = |prefix: &str, data: &[[f32; 3]], names: [&str; 3]| {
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
                .collect::<Vec<_>>()
        };
        let mut channels = Vec::new();
        channels.extend(split("", &fb.combined, ["R", "G", "B"]));
        channels.extend(split("combined", &fb.combined, ["R", "G", "B"]));
        channels.extend(split("direct", &fb.direct, ["R", "G", "B"]));
        channels.extend(split("lb", &lb, ["R", "G", "B"]));
        channels.extend(split("ambient", &fb.ambient, ["R", "G", "B"]));
        channels.extend(split("normal", &fb.normal, ["X", "Y", "Z"]));
        channels.push(AnyChannel::new(
            "depth.Z",
            FlatSamples::F32(fb.depth.clone()),
        ));
        let layer = Layer::new(
            Vec2(1024, 150),
            LayerAttributes::named("sylva"),
            Encoding::FAST_LOSSLESS,
            AnyChannels::sort(SmallVec::from_vec(channels)),
        );
        let mut reference = Cursor::new(Vec::new());
        Image::from_layer(layer)
            .write()
            .to_buffered(&mut reference)
            .expect("encodes");
        let ours = exr_channels_of(&streamed);
        assert_eq!(ours.len(), 19);
        assert!(
            ours == exr_channels_of(&reference.into_inner()),
            "the streamed EXR's channels differ from the crate writer's"
        );
    }

    #[test]
    fn png_streamed_in_row_blocks_decodes_to_the_tone_mapped_frame() {
        let fb = noise_frame(1024, 150);
        let png = fb.encode_png(1.0, ToneMapper::Reinhard).expect("encodes");
        let img = image::load_from_memory(&png).expect("decodes").to_rgb8();
        assert_eq!(img.dimensions(), (1024, 150));
        assert!(img.into_raw() == fb.to_srgb8(1.0, ToneMapper::Reinhard));
    }

    #[test]
    fn outputs_of_incompressible_frames_stay_within_their_size_bound() {
        for (w, h) in [(1, 1), (61, 17), (1024, 70)] {
            let fb = noise_frame(w, h);
            let exr = fb.encode_exr("lb").expect("encodes").len() as u64;
            // Exposure −4 EV keeps the noise (0 to 16) inside the clamp's range.
            let png = fb
                .encode_png(-4.0, ToneMapper::Clamp)
                .expect("encodes")
                .len() as u64;
            let bound = encoded_bytes_bound(w, h);
            assert!(exr + png <= bound, "{w}x{h}: {exr} + {png} > {bound}");
            if w * h > 10_000 {
                // Not a loose bound: noise fills most of it.
                assert!(
                    exr + png > bound * 3 / 4,
                    "{w}x{h}: {exr} + {png} ≪ {bound}"
                );
            }
        }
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
