//! Where jobs' frames are assembled and their outputs kept: one folder per job under the
//! coordinator's data folder (`DATA/frames/`), removed when the job fails, is cancelled or is
//! forgotten.
//!
//! A job's frame is a [`FrameTarget`]: a [`Framebuffer`] in memory when it fits the memory
//! budget, else a [`DiskFramebuffer`] (a scratch file in the job's folder that finished tiles are
//! written into at their offsets). Either way its outputs are encoded in one streaming pass
//! ([`encode_outputs`]) into `image.exr` and `image.png` in the job's folder (a sequence job's
//! frames, stacked from top to bottom in one frame, into `frame_0001.exr`, `frame_0001.png`,
//! … one frame at a time), and served from
//! there in chunks; no output is ever held in memory whole. What a frame costs on disk is priced
//! by [`disk_bytes_for`] before the job is admitted.
//!
//! At start the folder keeps only the folders of the jobs recovered from the state database
//! (`state/`): a running job's scratch frame, a finished job's outputs. In a durable
//! coordinator (one with a data folder of its own) every frame is on disk and nothing is removed
//! when the coordinator stops, only when a job ends or is forgotten; the next coordinator resumes
//! from the files.

use std::collections::HashSet;
use std::fs::File;
use std::io::{BufWriter, Read as _};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use sha2::{Digest as _, Sha256};
use sylva_core::disk_frame::{DiskFramebuffer, TileChecksum};
use sylva_core::output::{encoded_bytes_bound, FrameRows, Framebuffer, OutputError, Rows};
use sylva_core::scene::Scene;
use sylva_core::tile::TileImage;
use sylva_proto::digest::BlobDigest;

use crate::domain::{FrameFiles, OutputFile, Outputs};
use crate::error::CoordinatorError;

/// Where a job's frame is assembled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Placement {
    /// In memory, within the framebuffer memory budget.
    Memory,
    /// In a scratch file, within the disk budget.
    Disk,
}

/// The bytes of disk a job of `frames` frames of `width × height` may take: each frame's
/// outputs (at most [`encoded_bytes_bound`], its fixed per-file allowance counted per frame)
/// and, for frames assembled on disk, the scratch file of their stack.
pub(crate) fn disk_bytes_for(placement: Placement, width: u32, height: u32, frames: u32) -> u64 {
    let scratch = match placement {
        Placement::Memory => 0,
        Placement::Disk => DiskFramebuffer::bytes_for(width, height.saturating_mul(frames)),
    };
    scratch + u64::from(frames) * encoded_bytes_bound(width, height)
}

/// A job's frame while its tiles come in.
#[derive(Debug)]
pub(crate) enum FrameTarget {
    /// The whole frame in memory.
    Memory(Framebuffer),
    /// The frame in a scratch file (removed when this is dropped).
    Disk(DiskFramebuffer),
}

impl FrameTarget {
    /// Puts a finished tile's pixels into the frame; on disk, returns the checksum of what was
    /// written (recorded so that the tile can be recovered after a restart).
    pub(crate) fn insert(&mut self, tile: &TileImage) -> Result<Option<TileChecksum>, OutputError> {
        match self {
            FrameTarget::Memory(fb) => fb.insert(tile).map(|()| None),
            FrameTarget::Disk(fb) => fb.insert(tile).map(Some),
        }
    }
}

/// The `frames` folder of the data folder.
#[derive(Debug)]
pub(crate) struct FrameStore {
    dir: PathBuf,
    /// Names the job folders (independent of job ids, which the scheduler hands out later).
    next: AtomicU64,
    /// Whether job folders and scratch frames outlive the coordinator (see the module docs).
    durable: bool,
}

/// The name of the `n`th job folder.
fn folder_name(n: u64) -> String {
    format!("frame-{n}")
}

impl FrameStore {
    /// Opens (or creates) `dir`, removing every folder but those named in `keep` (the recovered
    /// jobs'): the files of a previous run that no recorded job claims belong to jobs that are
    /// gone. New folders are numbered after every kept one.
    pub(crate) fn open(
        dir: &Path,
        keep: &HashSet<String>,
        durable: bool,
    ) -> Result<Self, CoordinatorError> {
        let storage = |what: String| move |source| CoordinatorError::Storage { what, source };
        std::fs::create_dir_all(dir).map_err(storage(format!("creating {}", dir.display())))?;
        let mut next = 0;
        let entries =
            std::fs::read_dir(dir).map_err(storage(format!("listing {}", dir.display())))?;
        for entry in entries {
            let entry = entry.map_err(storage(format!("listing {}", dir.display())))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if keep.contains(&name) {
                if let Some(n) = name
                    .strip_prefix("frame-")
                    .and_then(|n| n.parse::<u64>().ok())
                {
                    next = next.max(n + 1);
                }
                continue;
            }
            let path = entry.path();
            let removed = if path.is_dir() {
                std::fs::remove_dir_all(&path)
            } else {
                std::fs::remove_file(&path)
            };
            removed.map_err(storage(format!("removing {}", path.display())))?;
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            next: AtomicU64::new(next),
            durable,
        })
    }

    /// The folder of a new job (created when the job's frame is).
    pub(crate) fn new_job(&self) -> JobFiles {
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        self.existing_job(&folder_name(n))
    }

    /// The folder `name` of a recovered job.
    pub(crate) fn existing_job(&self, name: &str) -> JobFiles {
        JobFiles {
            dir: self.dir.join(name),
            keep_on_drop: self.durable,
        }
    }
}

/// One job's folder: its scratch frame while it runs, its outputs once it succeeded. Removed on
/// [`JobFiles::remove`], and when this is dropped (the job forgotten, or the coordinator
/// stopped) unless the coordinator is durable.
#[derive(Debug)]
pub(crate) struct JobFiles {
    dir: PathBuf,
    keep_on_drop: bool,
}

/// The scratch frame's name in a job's folder.
const SCRATCH_FILE_NAME: &str = "frame.scratch";

impl JobFiles {
    /// The job's folder.
    pub(crate) fn dir(&self) -> &Path {
        &self.dir
    }

    /// The folder's name (what the state database records).
    pub(crate) fn name(&self) -> String {
        self.dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    /// Creates the folder and the frame for a `width × height` job with `placement`.
    pub(crate) fn frame(
        &self,
        placement: Placement,
        width: u32,
        height: u32,
    ) -> Result<FrameTarget, CoordinatorError> {
        std::fs::create_dir_all(&self.dir).map_err(|source| CoordinatorError::Storage {
            what: format!("creating {}", self.dir.display()),
            source,
        })?;
        Ok(match placement {
            Placement::Memory => FrameTarget::Memory(Framebuffer::new(width, height)),
            Placement::Disk => {
                let mut fb =
                    DiskFramebuffer::create(&self.dir.join(SCRATCH_FILE_NAME), width, height)
                        .map_err(|e| CoordinatorError::Internal(e.0))?;
                fb.set_keep_on_drop(self.keep_on_drop);
                FrameTarget::Disk(fb)
            }
        })
    }

    /// The scratch frame a previous coordinator left in this folder for a `width × height` job,
    /// with no tile counted yet (see [`DiskFramebuffer::reopen`]); `None` when there is none or
    /// it does not fit the job.
    pub(crate) fn reopen_frame(&self, width: u32, height: u32) -> Option<DiskFramebuffer> {
        let path = self.dir.join(SCRATCH_FILE_NAME);
        if !path.exists() {
            return None;
        }
        match DiskFramebuffer::reopen(&path, width, height) {
            Ok(mut fb) => {
                fb.set_keep_on_drop(self.keep_on_drop);
                Some(fb)
            }
            Err(e) => {
                tracing::warn!("a recovered job's frame is started again: {}", e.0);
                let _ = std::fs::remove_file(&path);
                None
            }
        }
    }

    /// Removes the folder and everything in it.
    pub(crate) fn remove(&self) {
        match std::fs::remove_dir_all(&self.dir) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                tracing::warn!(path = %self.dir.display(), "cannot remove a job's files: {e}");
            }
            _ => {}
        }
    }
}

impl Drop for JobFiles {
    fn drop(&mut self) {
        if !self.keep_on_drop {
            self.remove();
        }
    }
}

/// Where the outputs of frame `frame` (0-based) of a job of `frames` frames go in its folder
/// `dir`: `image.exr` and `image.png` for one frame, `frame_0001.exr` and `frame_0001.png`
/// (1-based, at least 4 digits) and so on for a sequence.
pub(crate) fn output_paths(dir: &Path, frame: u32, frames: u32) -> (PathBuf, PathBuf) {
    if frames <= 1 {
        (dir.join("image.exr"), dir.join("image.png"))
    } else {
        let stem = format!("frame_{:04}", u64::from(frame) + 1);
        (
            dir.join(format!("{stem}.exr")),
            dir.join(format!("{stem}.png")),
        )
    }
}

/// Rows `y0..y0 + height` of a stack of frames, seen as one frame of its own.
struct FrameSlice<'a, F: FrameRows> {
    stack: &'a mut F,
    y0: u32,
    height: u32,
}

impl<F: FrameRows> FrameRows for FrameSlice<'_, F> {
    fn width(&self) -> u32 {
        self.stack.width()
    }

    fn height(&self) -> u32 {
        self.height
    }

    fn rows(&mut self, y0: u32, count: u32) -> Result<Rows<'_>, OutputError> {
        self.stack.rows(self.y0 + y0, count)
    }
}

/// Encodes `frame` (a stack of `frames` frames of `scene`'s size, see
/// [`crate::jobs::ValidJob::frame_size`]) with `scene`'s settings into each frame's EXR and PNG
/// ([`output_paths`]; one pass over each frame's rows), then hashes the files; the frame (and a
/// scratch file) is dropped. On error the files are removed and the error says which output
/// failed.
pub(crate) fn encode_outputs(
    scene: &Scene,
    frame: FrameTarget,
    dir: &Path,
    frames: u32,
) -> Result<Outputs, String> {
    let paths: Vec<(PathBuf, PathBuf)> = (0..frames.max(1))
        .map(|f| output_paths(dir, f, frames))
        .collect();
    let outcome = write_outputs(scene, frame, &paths).and_then(|()| {
        let mut files = paths
            .iter()
            .map(|(exr, png)| {
                Ok(FrameFiles {
                    exr: output_file(exr.clone())?,
                    png: output_file(png.clone())?,
                })
            })
            .collect::<Result<Vec<FrameFiles>, String>>()?
            .into_iter();
        let first = files.next().ok_or("a job has at least one frame")?;
        Ok(Outputs {
            exr: first.exr,
            png: first.png,
            later_frames: files.collect(),
        })
    });
    if outcome.is_err() {
        for (exr, png) in &paths {
            let _ = std::fs::remove_file(exr);
            let _ = std::fs::remove_file(png);
        }
    }
    outcome
}

fn write_outputs(
    scene: &Scene,
    mut frame: FrameTarget,
    paths: &[(PathBuf, PathBuf)],
) -> Result<(), String> {
    let height = scene.camera.height;
    for (f, (exr_path, png_path)) in paths.iter().enumerate() {
        let y0 = u32::try_from(f).unwrap_or(u32::MAX).saturating_mul(height);
        match &mut frame {
            FrameTarget::Memory(fb) => {
                let mut stack = &*fb;
                let mut slice = FrameSlice {
                    stack: &mut stack,
                    y0,
                    height,
                };
                write_frame(scene, &mut slice, exr_path, png_path)?;
            }
            FrameTarget::Disk(fb) => {
                let mut slice = FrameSlice {
                    stack: fb,
                    y0,
                    height,
                };
                write_frame(scene, &mut slice, exr_path, png_path)?;
            }
        }
    }
    // The frame (and its scratch file, kept or not on drop) goes once every output is written.
    if let FrameTarget::Disk(fb) = &mut frame {
        fb.set_keep_on_drop(false);
    }
    drop(frame);
    Ok(())
}

/// Encodes one frame's rows into its EXR and PNG, flushed.
fn write_frame(
    scene: &Scene,
    frame: &mut impl FrameRows,
    exr_path: &Path,
    png_path: &Path,
) -> Result<(), String> {
    let create = |path: &Path| {
        File::create(path)
            .map(BufWriter::new)
            .map_err(|e| format!("cannot create {}: {e}", path.display()))
    };
    let (mut exr, mut png) = (create(exr_path)?, create(png_path)?);
    let r = &scene.render;
    let layer = sylva_core::render::indirect_layer_name(scene);
    sylva_core::output::encode_exr_and_png_to(
        frame,
        layer,
        &mut exr,
        r.exposure_ev,
        r.tone_mapper,
        &mut png,
    )
    .map_err(|e| format!("cannot encode the outputs: {e}"))?;
    for (out, path) in [(exr, exr_path), (png, png_path)] {
        out.into_inner()
            .map_err(|e| format!("cannot write {}: {}", path.display(), e.error()))?;
    }
    Ok(())
}

/// An output file and its digest (read back once to hash it).
fn output_file(path: PathBuf) -> Result<OutputFile, String> {
    let digest = digest_file(&path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    Ok(OutputFile { path, digest })
}

/// The digest of a file's bytes, read in 1 MiB chunks.
fn digest_file(path: &Path) -> std::io::Result<BlobDigest> {
    let mut file = File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0; 1 << 20];
    let mut size_bytes = 0u64;
    loop {
        match file.read(&mut buf)? {
            0 => break,
            n => {
                hasher.update(&buf[..n]);
                size_bytes += n as u64;
            }
        }
    }
    Ok(BlobDigest {
        sha256: hasher.finalize().into(),
        size_bytes,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use sylva_core::tile::split_frame;

    fn scene(width: u32, height: u32) -> Scene {
        Scene::from_toml_str(&format!(
            "[[species]]\nname = \"m\"\nprocedural = {{ preset = \"red_maple\", seed = 1 }}\n\
             [[instances]]\nspecies = \"m\"\nposition = [0.0, 0.0, 0.0]\n\
             [camera]\nposition = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n\
             width = {width}\nheight = {height}\n[lighting]\nmodel = \"ambient\"\n"
        ))
        .unwrap()
    }

    fn tile_image(t: sylva_core::tile::Tile) -> TileImage {
        let mut image = TileImage::zeroed(t);
        for (i, c) in image.combined.iter_mut().enumerate() {
            *c = [i as f32 * 0.01, t.x0 as f32 * 0.1, t.y0 as f32 * 0.1];
        }
        image
    }

    #[test]
    fn a_frame_on_disk_gives_the_same_output_files_as_in_memory_and_its_folder_goes_with_it() {
        let dir = tempfile::tempdir().unwrap();
        let store = FrameStore::open(&dir.path().join("frames"), &HashSet::new(), false).unwrap();
        let (w, h) = (70, 33);
        let scene = scene(w, h);
        let mut outputs = Vec::new();
        let mut folders = Vec::new();
        for placement in [Placement::Memory, Placement::Disk] {
            let files = store.new_job();
            let mut frame = files.frame(placement, w, h).unwrap();
            for t in split_frame(w, h, 16) {
                frame.insert(&tile_image(t)).unwrap();
            }
            let scratch = files.dir().join("frame.scratch");
            assert_eq!(scratch.exists(), placement == Placement::Disk);
            outputs.push(encode_outputs(&scene, frame, files.dir(), 1).unwrap());
            assert!(!scratch.exists(), "the scratch file goes once encoded");
            folders.push(files);
        }
        let read = |f: &OutputFile| std::fs::read(&f.path).unwrap();
        assert_eq!(read(&outputs[0].exr), read(&outputs[1].exr));
        assert_eq!(read(&outputs[0].png), read(&outputs[1].png));
        assert_eq!(
            outputs[0].exr.digest,
            BlobDigest::of(&read(&outputs[1].exr))
        );
        assert!(read(&outputs[1].png).starts_with(b"\x89PNG"));
        assert!(outputs[1].size_bytes() <= disk_bytes_for(Placement::Memory, w, h, 1));
        let dirs: Vec<PathBuf> = folders.iter().map(|f| f.dir().to_path_buf()).collect();
        drop(folders);
        assert!(
            dirs.iter().all(|d| !d.exists()),
            "forgotten jobs leave no files"
        );
    }

    #[test]
    fn opening_keeps_only_the_recovered_jobs_folders_and_numbers_new_ones_after_them() {
        let dir = tempfile::tempdir().unwrap();
        let frames = dir.path().join("frames");
        for n in [3, 8] {
            std::fs::create_dir_all(frames.join(format!("frame-{n}"))).unwrap();
            std::fs::write(frames.join(format!("frame-{n}/frame.scratch")), b"old").unwrap();
        }
        std::fs::write(frames.join("stray"), b"x").unwrap();
        let keep = HashSet::from(["frame-3".to_string()]);
        let store = FrameStore::open(&frames, &keep, true).unwrap();
        let left: Vec<String> = std::fs::read_dir(&frames)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(left, vec!["frame-3".to_string()]);
        let next = store.new_job();
        assert_eq!(next.name(), "frame-4");
        // A durable store keeps a job's files when it is dropped; only `remove` takes them.
        let frame = next.frame(Placement::Disk, 8, 8).unwrap();
        drop(frame);
        drop(next);
        assert!(frames.join("frame-4/frame.scratch").exists());
        let again = store.existing_job("frame-4");
        assert!(again.reopen_frame(8, 8).is_some());
        assert!(
            again.reopen_frame(9, 8).is_none(),
            "a frame of another size is dropped"
        );
        again.remove();
        assert!(!frames.join("frame-4").exists());
    }
}
