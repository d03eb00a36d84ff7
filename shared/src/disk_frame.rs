//! A framebuffer assembled in a scratch file instead of memory, for frames larger than a memory
//! budget: [`DiskFramebuffer`]. Tiles are written at their offsets with positioned writes as they
//! arrive; the streaming encoders of [`crate::output`] read it back a block of rows at a time
//! ([`FrameRows`]), so neither assembling nor encoding ever holds the frame in memory.
//!
//! The file holds the frame row-major, [`DISK_BYTES_PER_PIXEL`] bytes a pixel: 16 little-endian
//! `f32`s, in order `combined` RGB, `direct` RGB, `indirect` RGB, `ambient` RGB, `normal` XYZ and
//! `depth`. It is created at its full length (sparse where the file system allows) and removed
//! when the framebuffer is dropped. There is no memory mapping: the workspace forbids unsafe code.
//!
//! A frame can outlive its process: a coordinator that recorded which tiles it wrote (with the
//! [`TileChecksum`] each write returns) reopens the file after a restart
//! ([`DiskFramebuffer::reopen`]) and takes back every tile whose bytes still match
//! ([`DiskFramebuffer::restore_tile`]); the others are rendered again.

use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use crate::output::{check_tile_fits, FrameRows, OutputError, Rows};
use crate::tile::TileImage;

/// A checksum of a tile's bytes as written to a scratch file, to find torn or lost writes after
/// a crash (not a defence against tampering: the file is the coordinator's own).
pub type TileChecksum = [u8; 16];

/// Two 64-bit lanes of a multiply-rotate hash over 8-byte words (scratch rows are whole
/// pixels, so always a multiple of 8 bytes).
#[derive(Clone, Copy)]
struct Checksum([u64; 2]);

impl Checksum {
    const K: [u64; 2] = [0x9E37_79B9_7F4A_7C15, 0xC2B2_AE3D_27D4_EB4F];

    fn new() -> Self {
        Checksum([0x243F_6A88_85A3_08D3, 0x1319_8A2E_0370_7344])
    }

    fn update(&mut self, bytes: &[u8]) {
        for w in bytes.chunks_exact(8) {
            let w = u64::from_le_bytes(w.try_into().expect("eight bytes"));
            for (h, k) in self.0.iter_mut().zip(Self::K) {
                *h = (*h ^ w).wrapping_mul(k).rotate_left(29);
            }
        }
    }

    fn finish(self, len: u64) -> TileChecksum {
        let mut out = [0; 16];
        for (i, (h, k)) in self.0.into_iter().zip(Self::K).enumerate() {
            let h = (h ^ len).wrapping_mul(k);
            out[8 * i..8 * i + 8].copy_from_slice(&(h ^ (h >> 31)).to_le_bytes());
        }
        out
    }
}

/// Bytes one pixel takes in a scratch file: 16 `f32`s (every layer; no coverage count).
pub const DISK_BYTES_PER_PIXEL: u64 = 16 * 4;

/// A frame's layers in a scratch file; see the module documentation.
#[derive(Debug)]
pub struct DiskFramebuffer {
    /// Width in pixels.
    width: u32,
    /// Height in pixels.
    height: u32,
    /// The scratch file, open for reading and writing.
    file: File,
    /// Its path, removed on drop.
    path: PathBuf,
    /// Pixels written so far, counted over inserted tiles (the caller inserts each tile once).
    pixels_written: u64,
    /// Rays traced, summed over the inserted tiles.
    rays_cast: u64,
    /// Bytes read or written at once; reused.
    io: Vec<u8>,
    /// The rows last lent by [`FrameRows::rows`]; reused.
    block: RowBlock,
    /// Whether the file outlives this value ([`Self::set_keep_on_drop`]).
    keep_on_drop: bool,
}

/// Rows of every layer, owned: what [`DiskFramebuffer::rows`] decodes a read into.
#[derive(Debug, Default)]
struct RowBlock {
    combined: Vec<[f32; 3]>,
    direct: Vec<[f32; 3]>,
    indirect: Vec<[f32; 3]>,
    ambient: Vec<[f32; 3]>,
    depth: Vec<f32>,
    normal: Vec<[f32; 3]>,
}

impl DiskFramebuffer {
    /// Bytes of disk a `width × height` scratch file takes once every tile is in.
    pub fn bytes_for(width: u32, height: u32) -> u64 {
        u64::from(width) * u64::from(height) * DISK_BYTES_PER_PIXEL
    }

    /// A frame over the open scratch file `file` at `path`, no tile counted yet.
    fn over(file: std::fs::File, path: &Path, width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            file,
            path: path.to_path_buf(),
            pixels_written: 0,
            rays_cast: 0,
            io: Vec::new(),
            block: RowBlock::default(),
            keep_on_drop: false,
        }
    }

    /// Creates the scratch file `path` (which must not exist) for an empty `width × height`
    /// frame.
    pub fn create(path: &Path, width: u32, height: u32) -> Result<Self, OutputError> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|e| OutputError(format!("cannot create {}: {e}", path.display())))?;
        let frame = Self::over(file, path, width, height);
        // Dropping `frame` on error removes the file again.
        frame
            .file
            .set_len(Self::bytes_for(width, height))
            .map_err(|e| frame.io_error("cannot size", &e))?;
        Ok(frame)
    }

    /// Opens the scratch file `path` of a `width × height` frame that a previous process left
    /// (it must have the frame's length), with no tile counted yet: [`Self::restore_tile`] takes
    /// back the tiles known to be in it.
    pub fn reopen(path: &Path, width: u32, height: u32) -> Result<Self, OutputError> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .map_err(|e| OutputError(format!("cannot open {}: {e}", path.display())))?;
        let frame = Self::over(file, path, width, height);
        let len = frame
            .file
            .metadata()
            .map_err(|e| frame.io_error("cannot read the length of", &e))?
            .len();
        if len != Self::bytes_for(width, height) {
            return Err(OutputError(format!(
                "the scratch frame {} has {len} bytes, not the {} of a {width}x{height} frame",
                path.display(),
                Self::bytes_for(width, height)
            )));
        }
        Ok(frame)
    }

    /// Takes back tile `tile` (which cast `rays_cast` rays) from the file if its bytes still have
    /// `checksum`, what [`Self::insert`] returned when it wrote them; `Ok(false)` when they do
    /// not (the write was lost or torn), and the tile must be rendered again.
    pub fn restore_tile(
        &mut self,
        tile: crate::tile::Tile,
        rays_cast: u64,
        checksum: &TileChecksum,
    ) -> Result<bool, OutputError> {
        check_tile_fits(&TileImage::zeroed(tile), self.width, self.height)?;
        let w = tile.width as usize;
        let mut io = std::mem::take(&mut self.io);
        io.resize(w * DISK_BYTES_PER_PIXEL as usize, 0);
        let mut sum = Checksum::new();
        for row in 0..tile.height {
            let offset = self.pixel_offset(tile.x0, tile.y0 + row);
            if let Err(e) = read_exact_at(&self.file, &mut io, offset) {
                self.io = io;
                return Err(self.io_error("cannot read a tile from", &e));
            }
            sum.update(&io);
        }
        let bytes = io.len() as u64 * u64::from(tile.height);
        self.io = io;
        if sum.finish(bytes) != *checksum {
            return Ok(false);
        }
        self.pixels_written += tile.pixel_count() as u64;
        self.rays_cast += rays_cast;
        Ok(true)
    }

    /// Whether the file stays when this is dropped (a coordinator shutting down leaves its
    /// running jobs' frames for the next one); by default it is removed.
    pub fn set_keep_on_drop(&mut self, keep: bool) {
        self.keep_on_drop = keep;
    }

    /// The scratch file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Rays traced, summed over the inserted tiles.
    pub fn rays_cast(&self) -> u64 {
        self.rays_cast
    }

    /// Whether as many pixels were written as the frame has (tiles that partition the frame,
    /// each inserted once).
    pub fn is_complete(&self) -> bool {
        self.pixels_written == u64::from(self.width) * u64::from(self.height)
    }

    fn io_error(&self, what: &str, e: &std::io::Error) -> OutputError {
        OutputError(format!(
            "{what} the scratch frame {}: {e}",
            self.path.display()
        ))
    }

    /// Writes a tile's pixels at their offsets, one positioned write per tile row, and returns
    /// the checksum of the bytes written. Errors if the tile does not lie inside the frame, its
    /// arrays have the wrong length, or the write fails.
    pub fn insert(&mut self, t: &TileImage) -> Result<TileChecksum, OutputError> {
        check_tile_fits(t, self.width, self.height)?;
        let tile = t.tile;
        let w = tile.width as usize;
        let mut io = std::mem::take(&mut self.io);
        io.resize(w * DISK_BYTES_PER_PIXEL as usize, 0);
        let mut sum = Checksum::new();
        for row in 0..tile.height as usize {
            let src = row * w;
            for (i, px) in io
                .chunks_exact_mut(DISK_BYTES_PER_PIXEL as usize)
                .enumerate()
            {
                let s = src + i;
                let values = [
                    t.combined[s],
                    t.direct[s],
                    t.indirect[s],
                    t.ambient[s],
                    t.normal[s],
                ];
                for (k, v) in values.iter().flatten().chain([&t.depth[s]]).enumerate() {
                    px[4 * k..4 * k + 4].copy_from_slice(&v.to_le_bytes());
                }
            }
            let offset = self.pixel_offset(tile.x0, tile.y0 + row as u32);
            if let Err(e) = write_all_at(&self.file, &io, offset) {
                self.io = io;
                return Err(self.io_error("cannot write a tile to", &e));
            }
            sum.update(&io);
        }
        let bytes = io.len() as u64 * u64::from(tile.height);
        self.io = io;
        self.pixels_written += tile.pixel_count() as u64;
        self.rays_cast += t.rays_cast;
        Ok(sum.finish(bytes))
    }

    /// The file offset of pixel `(x, y)`.
    fn pixel_offset(&self, x: u32, y: u32) -> u64 {
        (u64::from(y) * u64::from(self.width) + u64::from(x)) * DISK_BYTES_PER_PIXEL
    }

    /// Reads rows `y0 .. y0 + rows` of the `width`-pixel scratch file at `path` through a handle
    /// of its own (read-only, so the framebuffer that owns the file goes on writing tiles), 64
    /// rows at a time, calling `pixel` with each pixel's 16 values in file order (`combined`,
    /// `direct`, `indirect`, `ambient`, `normal`, `depth`). A pixel no tile has written yet reads
    /// as all zeros (depth 0, which no written pixel has: hits lie beyond the ray's start and the
    /// sky is infinite). For previews of a frame being assembled: a tile written meanwhile may be
    /// read half old, half new.
    pub fn read_pixels(
        path: &Path,
        width: u32,
        y0: u32,
        rows: u32,
        mut pixel: impl FnMut(&[f32; 16]),
    ) -> Result<(), OutputError> {
        let file = File::open(path).map_err(|e| {
            OutputError(format!(
                "cannot open the scratch frame {}: {e}",
                path.display()
            ))
        })?;
        let row_bytes = u64::from(width) * DISK_BYTES_PER_PIXEL;
        let mut buf = Vec::new();
        let mut values = [0f32; 16];
        let mut y = y0;
        while y < y0 + rows {
            let n = (y0 + rows - y).min(64);
            buf.resize((row_bytes * u64::from(n)) as usize, 0);
            read_exact_at(&file, &mut buf, u64::from(y) * row_bytes).map_err(|e| {
                OutputError(format!(
                    "cannot read the scratch frame {}: {e}",
                    path.display()
                ))
            })?;
            for px in buf.chunks_exact(DISK_BYTES_PER_PIXEL as usize) {
                for (k, v) in values.iter_mut().enumerate() {
                    *v = f32::from_le_bytes(px[4 * k..4 * k + 4].try_into().expect("four bytes"));
                }
                pixel(&values);
            }
            y += n;
        }
        Ok(())
    }
}

impl FrameRows for DiskFramebuffer {
    fn width(&self) -> u32 {
        self.width
    }

    fn height(&self) -> u32 {
        self.height
    }

    /// Reads rows `y0 .. y0 + count` with one positioned read and decodes them into the reused
    /// row block.
    fn rows(&mut self, y0: u32, count: u32) -> Result<Rows<'_>, OutputError> {
        if y0.checked_add(count).is_none_or(|y1| y1 > self.height) {
            return Err(OutputError(format!(
                "rows {y0}..{} lie outside the {}x{} frame",
                u64::from(y0) + u64::from(count),
                self.width,
                self.height
            )));
        }
        let n = count as usize * self.width as usize;
        let mut io = std::mem::take(&mut self.io);
        io.resize(n * DISK_BYTES_PER_PIXEL as usize, 0);
        if let Err(e) = read_exact_at(&self.file, &mut io, self.pixel_offset(0, y0)) {
            self.io = io;
            return Err(self.io_error("cannot read", &e));
        }
        let b = &mut self.block;
        for layer in [
            &mut b.combined,
            &mut b.direct,
            &mut b.indirect,
            &mut b.ambient,
            &mut b.normal,
        ] {
            layer.clear();
        }
        b.depth.clear();
        let f = |px: &[u8], k: usize| {
            f32::from_le_bytes(px[4 * k..4 * k + 4].try_into().expect("four bytes"))
        };
        let rgb = |px: &[u8], k: usize| [f(px, k), f(px, k + 1), f(px, k + 2)];
        for px in io.chunks_exact(DISK_BYTES_PER_PIXEL as usize) {
            b.combined.push(rgb(px, 0));
            b.direct.push(rgb(px, 3));
            b.indirect.push(rgb(px, 6));
            b.ambient.push(rgb(px, 9));
            b.normal.push(rgb(px, 12));
            b.depth.push(f(px, 15));
        }
        self.io = io;
        let b = &self.block;
        Ok(Rows {
            combined: &b.combined,
            direct: &b.direct,
            indirect: &b.indirect,
            ambient: &b.ambient,
            depth: &b.depth,
            normal: &b.normal,
        })
    }
}

impl Drop for DiskFramebuffer {
    fn drop(&mut self) {
        if self.keep_on_drop {
            return;
        }
        if let Err(e) = std::fs::remove_file(&self.path) {
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!(path = %self.path.display(), "cannot remove a scratch frame: {e}");
            }
        }
    }
}

/// Writes all of `buf` at `offset` without moving a file cursor.
#[cfg(unix)]
fn write_all_at(file: &File, buf: &[u8], offset: u64) -> std::io::Result<()> {
    std::os::unix::fs::FileExt::write_all_at(file, buf, offset)
}

/// Reads exactly `buf.len()` bytes at `offset` without moving a file cursor.
#[cfg(unix)]
fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
}

/// Writes all of `buf` at `offset` (Windows moves the cursor; nothing here relies on it).
#[cfg(windows)]
fn write_all_at(file: &File, mut buf: &[u8], mut offset: u64) -> std::io::Result<()> {
    use std::os::windows::fs::FileExt as _;
    while !buf.is_empty() {
        match file.seek_write(buf, offset)? {
            0 => return Err(std::io::ErrorKind::WriteZero.into()),
            n => {
                buf = &buf[n..];
                offset += n as u64;
            }
        }
    }
    Ok(())
}

/// Reads exactly `buf.len()` bytes at `offset` (Windows moves the cursor; nothing here relies
/// on it).
#[cfg(windows)]
fn read_exact_at(file: &File, mut buf: &mut [u8], mut offset: u64) -> std::io::Result<()> {
    use std::os::windows::fs::FileExt as _;
    while !buf.is_empty() {
        match file.seek_read(buf, offset)? {
            0 => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            n => {
                buf = &mut buf[n..];
                offset += n as u64;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::{encode_exr_and_png_to, encode_exr_to, encode_png_to, Framebuffer};
    use crate::scene::ToneMapper;
    use crate::tile::{split_frame, Tile};

    #[test]
    fn a_reopened_frame_takes_back_the_tiles_whose_bytes_match_and_encodes_like_the_original() {
        let dir = tempfile_dir("reopen");
        let path = dir.join("frame.scratch");
        let (w, h) = (40, 24);
        let tiles = split_frame(w, h, 16);
        let mut sums = Vec::new();
        let mut memory = Framebuffer::new(w, h);
        {
            let mut disk = DiskFramebuffer::create(&path, w, h).expect("create");
            disk.set_keep_on_drop(true);
            for &t in &tiles {
                let mut image = varied_tile(t);
                image.rays_cast = 5;
                sums.push(disk.insert(&image).expect("fits"));
                memory.insert(&image).expect("fits");
            }
        }
        assert!(path.exists(), "kept on drop");
        // One tile's bytes are damaged, as by a write lost in a crash.
        let damaged = tiles[2];
        let at =
            (u64::from(damaged.y0) * u64::from(w) + u64::from(damaged.x0)) * DISK_BYTES_PER_PIXEL;
        write_all_at(
            &File::options().write(true).open(&path).expect("open"),
            &[0xff; 4],
            at,
        )
        .expect("damage");
        let mut disk = DiskFramebuffer::reopen(&path, w, h).expect("reopen");
        let taken: Vec<bool> = tiles
            .iter()
            .zip(&sums)
            .map(|(&t, sum)| disk.restore_tile(t, 5, sum).expect("reads"))
            .collect();
        assert_eq!(taken.iter().filter(|&&ok| !ok).count(), 1);
        assert!(!taken[2], "the damaged tile is rendered again");
        assert!(!disk.is_complete());
        let mut again = varied_tile(damaged);
        again.rays_cast = 5;
        assert_eq!(
            disk.insert(&again).expect("fits"),
            sums[2],
            "same bytes, same checksum"
        );
        assert!(disk.is_complete());
        assert_eq!(disk.rays_cast(), 5 * tiles.len() as u64);
        fn encode(rows: &mut impl FrameRows) -> Vec<u8> {
            let mut exr = Vec::new();
            encode_exr_to(rows, "lb", std::io::Cursor::new(&mut exr)).expect("exr");
            exr
        }
        assert_eq!(encode(&mut disk), encode(&mut &memory));
        drop(disk);
        assert!(!path.exists(), "removed on drop by default");
        std::fs::write(&path, b"short").expect("write");
        let e = DiskFramebuffer::reopen(&path, w, h).expect_err("wrong length");
        assert!(e.0.contains("not the"), "{}", e.0);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A tile whose every layer varies per pixel, channel and layer (so a misplaced or mixed-up
    /// value shows), with a few sky pixels (infinite depth, zero normal).
    fn varied_tile(tile: Tile) -> TileImage {
        let mut t = TileImage::zeroed(tile);
        for row in 0..tile.height {
            for col in 0..tile.width {
                let i = (row * tile.width + col) as usize;
                let (x, y) = ((tile.x0 + col) as f32, (tile.y0 + row) as f32);
                let v = x * 0.37 + y * 1.91;
                t.combined[i] = [v, v * 0.5, 1.0 + x];
                t.direct[i] = [v * 0.25, y, 0.125];
                t.indirect[i] = [0.5, v * 0.75, x * y];
                t.ambient[i] = [0.25, v * 0.5, 0.0];
                t.normal[i] = [x.sin(), y.cos(), 0.5];
                t.depth[i] = if (tile.x0 + col).is_multiple_of(7) {
                    f32::INFINITY
                } else {
                    v
                };
            }
        }
        t.rays_cast = u64::from(tile.width * tile.height);
        t
    }

    #[test]
    fn a_frame_assembled_on_disk_encodes_byte_identical_to_the_same_frame_in_memory() {
        let dir = tempfile_dir("identical");
        // Several widths (a row block of many rows, and one narrower than a tile) and tile sizes;
        // tiles arrive in reverse order.
        for (w, h, tile) in [(37, 23, 8), (300, 9, 64), (5, 130, 3)] {
            let mut memory = Framebuffer::new(w, h);
            let path = dir.join(format!("frame-{w}x{h}.scratch"));
            let mut disk = DiskFramebuffer::create(&path, w, h).expect("scratch file");
            for t in split_frame(w, h, tile).into_iter().rev() {
                let image = varied_tile(t);
                memory.insert(&image).expect("fits");
                disk.insert(&image).expect("fits");
            }
            assert!(disk.is_complete() && memory.is_complete());
            assert_eq!(disk.rays_cast(), memory.rays_cast);
            for layer in ["lb", "ambient"] {
                let mut from_disk = std::io::Cursor::new(Vec::new());
                encode_exr_to(&mut disk, layer, &mut from_disk).expect("encodes");
                assert!(
                    from_disk.into_inner() == memory.encode_exr(layer).expect("encodes"),
                    "{w}x{h} EXR ({layer}) differs"
                );
            }
            let mut png = Vec::new();
            encode_png_to(&mut disk, 0.5, ToneMapper::Aces, &mut png).expect("encodes");
            let memory_png = memory.encode_png(0.5, ToneMapper::Aces).expect("encodes");
            assert!(png == memory_png, "{w}x{h} PNG differs");
            // Both in one pass over the scratch file: the same two files.
            let (mut exr, mut png) = (std::io::Cursor::new(Vec::new()), Vec::new());
            encode_exr_and_png_to(&mut disk, "lb", &mut exr, 0.5, ToneMapper::Aces, &mut png)
                .expect("encodes");
            assert!(exr.into_inner() == memory.encode_exr("lb").expect("encodes"));
            assert!(
                png == memory_png,
                "{w}x{h} PNG of the one-pass encoder differs"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn rows_read_back_what_the_tiles_wrote() {
        let dir = tempfile_dir("rows");
        let (w, h) = (10, 6);
        let mut disk = DiskFramebuffer::create(&dir.join("f.scratch"), w, h).expect("scratch");
        let mut memory = Framebuffer::new(w, h);
        for t in split_frame(w, h, 4) {
            disk.insert(&varied_tile(t)).expect("fits");
            memory.insert(&varied_tile(t)).expect("fits");
        }
        let rows = disk.rows(2, 3).expect("inside");
        let range = 20..50;
        assert_eq!(rows.combined, &memory.combined[range.clone()]);
        assert_eq!(rows.direct, &memory.direct[range.clone()]);
        assert_eq!(rows.indirect, &memory.indirect[range.clone()]);
        assert_eq!(rows.ambient, &memory.ambient[range.clone()]);
        assert_eq!(rows.normal, &memory.normal[range.clone()]);
        assert_eq!(rows.depth, &memory.depth[range]);
        assert!(disk.rows(4, 3).is_err(), "rows beyond the frame");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_second_reader_sees_the_written_tiles_and_zeros_where_none_was_written() {
        let dir = tempfile_dir("reader");
        let path = dir.join("f.scratch");
        let (w, h) = (10, 6);
        let mut disk = DiskFramebuffer::create(&path, w, h).expect("scratch");
        let mut memory = Framebuffer::new(w, h);
        // Only the top-left tile is written.
        let t = split_frame(w, h, 4)[0];
        disk.insert(&varied_tile(t)).expect("fits");
        memory.insert(&varied_tile(t)).expect("fits");
        let mut pixels = Vec::new();
        DiskFramebuffer::read_pixels(&path, w, 1, 3, |p| pixels.push(*p)).expect("reads");
        assert_eq!(pixels.len(), 30);
        for (i, p) in pixels.iter().enumerate() {
            let (x, y) = (i as u32 % w, 1 + i as u32 / w);
            let at = (y * w + x) as usize;
            if x < 4 && y < 4 {
                assert_eq!(p[0..3], memory.combined[at], "pixel {x},{y}");
                assert_eq!(p[12..15], memory.normal[at]);
                assert_eq!(p[15], memory.depth[at]);
                assert_ne!(p[15], 0.0, "a written pixel has a depth");
            } else {
                assert_eq!(*p, [0.0; 16], "pixel {x},{y} was not written");
            }
        }
        assert!(DiskFramebuffer::read_pixels(&dir.join("gone"), w, 0, 1, |_| {}).is_err());
        drop(disk);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn tiles_that_do_not_fit_are_refused_and_the_scratch_file_goes_with_the_frame() {
        let dir = tempfile_dir("refused");
        let path = dir.join("f.scratch");
        let mut disk = DiskFramebuffer::create(&path, 10, 10).expect("scratch");
        assert_eq!(
            std::fs::metadata(&path).expect("exists").len(),
            DiskFramebuffer::bytes_for(10, 10)
        );
        assert!(
            DiskFramebuffer::create(&path, 10, 10).is_err(),
            "exists already"
        );
        let outside = TileImage::zeroed(Tile {
            x0: 8,
            y0: 0,
            width: 4,
            height: 4,
        });
        assert!(disk.insert(&outside).is_err());
        let mut short = TileImage::zeroed(Tile {
            x0: 0,
            y0: 0,
            width: 4,
            height: 4,
        });
        short.depth.pop();
        assert!(disk.insert(&short).is_err());
        assert!(!disk.is_complete());
        drop(disk);
        assert!(!path.exists(), "the scratch file is removed with its frame");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A fresh folder under the system's temporary folder for one test.
    fn tempfile_dir(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("sylva-disk-frame-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        std::fs::create_dir_all(&dir).expect("temp folder");
        dir
    }
}
