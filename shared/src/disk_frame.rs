//! A framebuffer assembled in a scratch file instead of memory, for frames larger than a memory
//! budget: [`DiskFramebuffer`]. Tiles are written at their offsets with positioned writes as they
//! arrive; the streaming encoders of [`crate::output`] read it back a block of rows at a time
//! ([`FrameRows`]), so neither assembling nor encoding ever holds the frame in memory.
//!
//! The file holds the frame row-major, [`DISK_BYTES_PER_PIXEL`] bytes a pixel: 16 little-endian
//! `f32`s, in order `combined` RGB, `direct` RGB, `indirect` RGB, `ambient` RGB, `normal` XYZ and
//! `depth`. It is created at its full length (sparse where the file system allows) and removed
//! when the framebuffer is dropped. There is no memory mapping: the workspace forbids unsafe code.

use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use crate::output::{check_tile_fits, FrameRows, OutputError, Rows};
use crate::tile::TileImage;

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

    /// Creates the scratch file `path` (which must not exist) for an empty `width × height`
    /// frame.
    pub fn create(path: &Path, width: u32, height: u32) -> Result<Self, OutputError> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|e| OutputError(format!("cannot create {}: {e}", path.display())))?;
        let frame = Self {
            width,
            height,
            file,
            path: path.to_path_buf(),
            pixels_written: 0,
            rays_cast: 0,
            io: Vec::new(),
            block: RowBlock::default(),
        };
        // Dropping `frame` on error removes the file again.
        frame
            .file
            .set_len(Self::bytes_for(width, height))
            .map_err(|e| frame.io_error("cannot size", &e))?;
        Ok(frame)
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

    /// Writes a tile's pixels at their offsets, one positioned write per tile row. Errors if the
    /// tile does not lie inside the frame, its arrays have the wrong length, or the write fails.
    pub fn insert(&mut self, t: &TileImage) -> Result<(), OutputError> {
        check_tile_fits(t, self.width, self.height)?;
        let tile = t.tile;
        let w = tile.width as usize;
        let mut io = std::mem::take(&mut self.io);
        io.resize(w * DISK_BYTES_PER_PIXEL as usize, 0);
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
        }
        self.io = io;
        self.pixels_written += tile.pixel_count() as u64;
        self.rays_cast += t.rays_cast;
        Ok(())
    }

    /// The file offset of pixel `(x, y)`.
    fn pixel_offset(&self, x: u32, y: u32) -> u64 {
        (u64::from(y) * u64::from(self.width) + u64::from(x)) * DISK_BYTES_PER_PIXEL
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
