//! The coordinator's content-addressed blob store: one file per blob under its folder, named by
//! [`BlobDigest`], at most a byte cap in all, with least-recently-used eviction of the blobs no
//! live job references.
//!
//! - **Layout.** `DIR/<sha256 hex>-<size>` per blob; uploads in progress in `DIR/tmp/`.
//! - **Writes** ([`BlobUpload`]). An upload reserves its declared size against the cap before its
//!   first byte is written (evicting unreferenced blobs to make room, or refusing it if even that
//!   would not), may not write more than it declared, streams into a temporary file while its
//!   sha256 is computed, and is flushed to disk and renamed into place only once its digest verifies
//!   (so a crash leaves no partial blob under a blob's name). Uploads in
//!   progress therefore count against the cap as they stream, never after.
//! - **Reads** re-verify: [`BlobStore::get`] hashes the bytes before handing them out (a corrupt
//!   file is removed and reported), and a streamed read ([`BlobStore::open_blob`]) is verified by its
//!   reader before the last chunk goes out.
//! - **References** ([`BlobPins`]). A running or finalizing job pins its scene, its assets and its
//!   lighting blobs; a pinned blob is never evicted. Everything else (the blobs of finished jobs,
//!   stored lighting solutions, uploads no job used yet) is evicted oldest use first when room is
//!   needed. Using a blob (a read, a `FindMissing` that finds it, a pin) makes it the newest.
//! - **Restart.** [`BlobStore::open`] removes every temporary file and indexes the blobs a
//!   previous run left (their last modification as their last use, each verified when it is
//!   next read); a file whose length disagrees with its name is removed. Blobs are kept across
//!   restarts, jobs are not (that is the job store's durability, not this store's).
//!
//! One coordinator uses a folder at a time.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{Read as _, Write as _};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use sha2::{Digest as _, Sha256};
use sylva_proto::digest::BlobDigest;

use crate::error::CoordinatorError;

/// Blobs by digest in files, at most `max_total_bytes` in all; see the module documentation.
#[derive(Debug)]
pub struct BlobStore {
    /// Where the blobs are.
    dir: PathBuf,
    /// Where uploads in progress are written (inside `dir`, so a rename moves them in place).
    tmp_dir: PathBuf,
    /// The most bytes stored and reserved by uploads in progress together.
    max_total_bytes: u64,
    /// The largest single blob accepted.
    max_blob_bytes: u64,
    /// Names of temporary files.
    next_upload: AtomicU64,
    inner: Mutex<Index>,
}

/// What the store holds, behind its lock.
#[derive(Debug, Default)]
struct Index {
    entries: HashMap<BlobDigest, Entry>,
    /// Every stored blob by its last use, oldest first (eviction order).
    by_last_use: BTreeMap<u64, BlobDigest>,
    /// The last use handed out.
    clock: u64,
    /// Bytes of the stored blobs.
    stored_bytes: u64,
    /// Bytes reserved by uploads in progress.
    reserved_bytes: u64,
}

/// One stored blob.
#[derive(Debug)]
struct Entry {
    /// Its key in `by_last_use`.
    last_use: u64,
    /// Live jobs (and in-flight handovers) holding it; never evicted while above zero.
    pins: u32,
}

impl Index {
    fn tick(&mut self) -> u64 {
        self.clock += 1;
        self.clock
    }

    /// Marks `digest` as just used.
    fn touch(&mut self, digest: &BlobDigest) {
        let now = self.tick();
        if let Some(e) = self.entries.get_mut(digest) {
            self.by_last_use.remove(&e.last_use);
            e.last_use = now;
            self.by_last_use.insert(now, *digest);
        }
    }

    fn insert(&mut self, digest: BlobDigest) {
        let now = self.tick();
        self.entries.insert(
            digest,
            Entry {
                last_use: now,
                pins: 0,
            },
        );
        self.by_last_use.insert(now, digest);
        self.stored_bytes += digest.size_bytes;
    }

    fn remove(&mut self, digest: &BlobDigest) {
        if let Some(e) = self.entries.remove(digest) {
            self.by_last_use.remove(&e.last_use);
            self.stored_bytes -= digest.size_bytes;
        }
    }

    /// Bytes of the blobs nothing pins.
    fn evictable_bytes(&self) -> u64 {
        self.entries
            .iter()
            .filter(|(_, e)| e.pins == 0)
            .map(|(d, _)| d.size_bytes)
            .sum()
    }

    /// The unpinned blobs to evict, oldest use first, so that `wanted` more bytes fit under
    /// `cap`; `None` (and nothing chosen) when evicting all of them would not make the room.
    fn choose_victims(&self, wanted: u64, cap: u64) -> Option<Vec<BlobDigest>> {
        let used = self.stored_bytes + self.reserved_bytes;
        let mut excess = (used + wanted).saturating_sub(cap);
        if excess == 0 {
            return Some(Vec::new());
        }
        if self.evictable_bytes() < excess {
            return None;
        }
        let mut victims = Vec::new();
        for digest in self.by_last_use.values() {
            if self.entries[digest].pins == 0 {
                victims.push(*digest);
                excess = excess.saturating_sub(digest.size_bytes);
                if excess == 0 {
                    break;
                }
            }
        }
        Some(victims)
    }
}

/// A blob's file name: `<sha256 hex>-<size>`.
fn file_name(digest: &BlobDigest) -> String {
    format!("{}-{}", digest.hex(), digest.size_bytes)
}

/// The digest a blob file's name states, if it is one.
fn parse_file_name(name: &str) -> Option<BlobDigest> {
    let (hex_part, size) = name.split_once('-')?;
    let mut sha256 = [0u8; 32];
    hex::decode_to_slice(hex_part, &mut sha256).ok()?;
    Some(BlobDigest {
        sha256,
        size_bytes: size.parse().ok()?,
    })
}

fn storage(what: String) -> impl FnOnce(std::io::Error) -> CoordinatorError {
    move |source| CoordinatorError::Storage { what, source }
}

impl BlobStore {
    /// Opens the store in `dir` (created if missing) with the given limits: removes what uploads
    /// of a previous run left and indexes its blobs (evicting the oldest if they exceed the cap).
    pub fn open(
        dir: &Path,
        max_total_bytes: u64,
        max_blob_bytes: u64,
    ) -> Result<Arc<Self>, CoordinatorError> {
        let tmp_dir = dir.join("tmp");
        match std::fs::remove_dir_all(&tmp_dir) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(storage(format!("removing {}", tmp_dir.display()))(e))
            }
            _ => {}
        }
        std::fs::create_dir_all(&tmp_dir)
            .map_err(storage(format!("creating {}", tmp_dir.display())))?;
        let mut found = Vec::new();
        let listing =
            std::fs::read_dir(dir).map_err(storage(format!("listing {}", dir.display())))?;
        for entry in listing {
            let entry = entry.map_err(storage(format!("listing {}", dir.display())))?;
            let path = entry.path();
            let Ok(meta) = entry.metadata() else { continue };
            if !meta.is_file() {
                continue;
            }
            match entry.file_name().to_str().and_then(parse_file_name) {
                Some(d) if meta.len() == d.size_bytes => {
                    let modified = meta.modified().unwrap_or(std::time::UNIX_EPOCH);
                    found.push((modified, d));
                }
                Some(_) => {
                    tracing::warn!(path = %path.display(), "removing a truncated blob file");
                    std::fs::remove_file(&path)
                        .map_err(storage(format!("removing {}", path.display())))?;
                }
                None => tracing::warn!(path = %path.display(), "not a blob; left alone"),
            }
        }
        found.sort();
        let store = Self {
            dir: dir.to_path_buf(),
            tmp_dir,
            max_total_bytes,
            max_blob_bytes,
            next_upload: AtomicU64::new(0),
            inner: Mutex::new(Index::default()),
        };
        {
            let mut index = store.lock();
            for (_, d) in &found {
                index.insert(*d);
            }
            let victims = index.choose_victims(0, max_total_bytes).unwrap_or_default();
            store.evict(&mut index, &victims);
            if !found.is_empty() {
                tracing::info!(
                    blobs = index.entries.len(),
                    stored_bytes = index.stored_bytes,
                    "blob store reopened"
                );
            }
        }
        Ok(Arc::new(store))
    }

    fn lock(&self) -> MutexGuard<'_, Index> {
        self.inner.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn path_of(&self, digest: &BlobDigest) -> PathBuf {
        self.dir.join(file_name(digest))
    }

    /// Removes `victims` (unpinned) from the index and the disk, under the caller's lock (so that
    /// no upload of the same blob can land in between).
    fn evict(&self, index: &mut Index, victims: &[BlobDigest]) {
        for d in victims {
            index.remove(d);
            let path = self.path_of(d);
            if let Err(e) = std::fs::remove_file(&path) {
                tracing::warn!(path = %path.display(), "cannot remove an evicted blob: {e}");
            }
            tracing::debug!(blob = %d, "blob evicted");
        }
    }

    /// Whether the store holds `digest`; a blob found counts as used.
    pub fn contains(&self, digest: &BlobDigest) -> bool {
        let mut index = self.lock();
        let found = index.entries.contains_key(digest);
        index.touch(digest);
        found
    }

    /// Bytes of the stored blobs (uploads in progress not included).
    pub fn stored_bytes(&self) -> u64 {
        self.lock().stored_bytes
    }

    /// Checks that a blob of `size_bytes` is within the largest blob accepted.
    pub fn check_blob_size(&self, size_bytes: u64) -> Result<(), CoordinatorError> {
        if size_bytes > self.max_blob_bytes {
            return Err(CoordinatorError::TooLarge(format!(
                "a blob of {size_bytes} bytes is above this coordinator's limit of {} bytes \
                 (max_blob_bytes)",
                self.max_blob_bytes
            )));
        }
        Ok(())
    }

    /// Starts an upload of `declared`: checks its size against the limits and reserves it within
    /// the cap, evicting unreferenced blobs, oldest use first, if it does not fit beside the
    /// others. A blob already stored is only hashed, not written again.
    pub fn begin_upload(
        self: &Arc<Self>,
        declared: BlobDigest,
    ) -> Result<BlobUpload, CoordinatorError> {
        let size = declared.size_bytes;
        self.check_blob_size(size)?;
        let mut upload = BlobUpload {
            store: Arc::clone(self),
            declared,
            file: None,
            hasher: Sha256::new(),
            received_bytes: 0,
            reserved_bytes: 0,
        };
        let mut index = self.lock();
        if index.entries.contains_key(&declared) {
            index.touch(&declared);
            return Ok(upload);
        }
        let Some(victims) = index.choose_victims(size, self.max_total_bytes) else {
            let held = index.stored_bytes + index.reserved_bytes - index.evictable_bytes();
            return Err(CoordinatorError::TooLarge(format!(
                "the blob store has no room for a blob of {} MiB: {} MiB of its {} MiB cap \
                 (max_blob_store_bytes) hold blobs that running jobs use and uploads in \
                 progress; try again when a job has finished",
                size.div_ceil(1 << 20),
                held >> 20,
                self.max_total_bytes >> 20
            )));
        };
        self.evict(&mut index, &victims);
        index.reserved_bytes += size;
        upload.reserved_bytes = size;
        drop(index);
        let n = self.next_upload.fetch_add(1, Ordering::Relaxed);
        let path = self.tmp_dir.join(format!("upload-{n}"));
        // On error `upload` is dropped, which gives the reservation back.
        let file =
            File::create_new(&path).map_err(storage(format!("creating {}", path.display())))?;
        upload.file = Some((file, path));
        Ok(upload)
    }

    /// Stores `data` the coordinator produced itself (no digest was declared); returns its
    /// digest. The blob is not pinned: see [`Self::insert_pinned`].
    pub fn insert(self: &Arc<Self>, data: &[u8]) -> Result<BlobDigest, CoordinatorError> {
        let mut upload = self.begin_upload(BlobDigest::of(data))?;
        upload.append(data)?;
        upload.commit()
    }

    /// [`Self::insert`], pinned at once, so that nothing evicts the blob before its job holds it.
    pub fn insert_pinned(self: &Arc<Self>, data: &[u8]) -> Result<BlobPins, CoordinatorError> {
        let mut upload = self.begin_upload(BlobDigest::of(data))?;
        upload.append(data)?;
        let digest = upload.commit_inner(true)?;
        Ok(BlobPins {
            store: Arc::clone(self),
            digests: vec![digest],
        })
    }

    /// Pins every blob of `wanted` (what each is, for the error, and its digest) for a job, or
    /// none: a blob not in the store is [`CoordinatorError::MissingBlob`] naming it.
    pub fn pin(
        self: &Arc<Self>,
        wanted: &[(String, BlobDigest)],
    ) -> Result<BlobPins, CoordinatorError> {
        let mut index = self.lock();
        if let Some((what, digest)) = wanted.iter().find(|(_, d)| !index.entries.contains_key(d)) {
            return Err(CoordinatorError::MissingBlob {
                what: what.clone(),
                digest: *digest,
            });
        }
        for (_, d) in wanted {
            index.touch(d);
            if let Some(e) = index.entries.get_mut(d) {
                e.pins += 1;
            }
        }
        Ok(BlobPins {
            store: Arc::clone(self),
            digests: wanted.iter().map(|(_, d)| *d).collect(),
        })
    }

    fn unpin(&self, digests: &[BlobDigest]) {
        let mut index = self.lock();
        for d in digests {
            if let Some(e) = index.entries.get_mut(d) {
                e.pins = e.pins.saturating_sub(1);
            }
        }
    }

    /// Whether `digest` is pinned now (by any job).
    pub fn is_pinned(&self, digest: &BlobDigest) -> bool {
        self.lock().entries.get(digest).is_some_and(|e| e.pins > 0)
    }

    /// The bytes of `digest`, verified against it. A file that no longer hashes to its name is
    /// removed and reported as [`CoordinatorError::CorruptBlob`].
    pub fn get(&self, digest: &BlobDigest) -> Result<Vec<u8>, CoordinatorError> {
        let (mut file, _) = self.open_blob(digest)?;
        let capacity = usize::try_from(digest.size_bytes).unwrap_or(usize::MAX);
        let mut data = Vec::with_capacity(capacity);
        file.read_to_end(&mut data)
            .map_err(storage(format!("reading blob {digest}")))?;
        if BlobDigest::of(&data) != *digest {
            self.report_corrupt(digest);
            return Err(CoordinatorError::CorruptBlob(*digest));
        }
        Ok(data)
    }

    /// The open file of `digest`, to stream it; the reader verifies the bytes as they go (and
    /// calls [`Self::report_corrupt`] if they do not hash to `digest`). Counts as a use.
    pub fn open_blob(&self, digest: &BlobDigest) -> Result<(File, BlobDigest), CoordinatorError> {
        let missing = || CoordinatorError::MissingBlob {
            what: "blob".into(),
            digest: *digest,
        };
        let mut index = self.lock();
        if !index.entries.contains_key(digest) {
            return Err(missing());
        }
        index.touch(digest);
        let path = self.path_of(digest);
        match File::open(&path) {
            Ok(file) => Ok((file, *digest)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                // Removed behind the store's back: forget it, so that it can be uploaded again.
                tracing::warn!(path = %path.display(), "a stored blob's file is gone");
                index.remove(digest);
                Err(missing())
            }
            Err(e) => Err(storage(format!("opening {}", path.display()))(e)),
        }
    }

    /// Removes a blob whose bytes no longer hash to its name, so that it can be uploaded again.
    pub fn report_corrupt(&self, digest: &BlobDigest) {
        tracing::error!(blob = %digest, "stored blob is corrupt; removed");
        let mut index = self.lock();
        index.remove(digest);
        let path = self.path_of(digest);
        if let Err(e) = std::fs::remove_file(&path) {
            tracing::warn!(path = %path.display(), "cannot remove a corrupt blob: {e}");
        }
    }
}

/// Blobs a job holds: never evicted while held. Dropping it lets them go (they stay stored, and
/// become evictable once nothing else holds them).
#[derive(Debug)]
pub struct BlobPins {
    store: Arc<BlobStore>,
    digests: Vec<BlobDigest>,
}

impl BlobPins {
    /// The pinned blobs, in pinning order.
    pub fn digests(&self) -> &[BlobDigest] {
        &self.digests
    }

    /// Pins `digest` too if the store holds it; whether it does.
    pub fn try_add(&mut self, digest: &BlobDigest) -> bool {
        let mut index = self.store.lock();
        index.touch(digest);
        match index.entries.get_mut(digest) {
            Some(e) => {
                e.pins += 1;
                self.digests.push(*digest);
                true
            }
            None => false,
        }
    }

    /// Takes over the pins of `other` (of the same store).
    pub fn absorb(&mut self, mut other: BlobPins) {
        debug_assert!(Arc::ptr_eq(&self.store, &other.store));
        self.digests.append(&mut other.digests);
    }
}

impl Drop for BlobPins {
    fn drop(&mut self) {
        self.store.unpin(&self.digests);
    }
}

/// An upload in progress, from [`BlobStore::begin_upload`]: bytes go to a temporary file while
/// they are hashed; [`Self::commit`] moves the file into place once the digest verifies.
/// Dropping an uncommitted upload removes its file and gives its reservation back.
#[derive(Debug)]
pub struct BlobUpload {
    store: Arc<BlobStore>,
    declared: BlobDigest,
    /// The temporary file and its path; `None` when the blob is stored already (then the bytes
    /// are only hashed) or once committed.
    file: Option<(File, PathBuf)>,
    hasher: Sha256,
    received_bytes: u64,
    /// Bytes of the store's cap this upload holds.
    reserved_bytes: u64,
}

impl BlobUpload {
    /// The blob being uploaded.
    pub fn declared(&self) -> BlobDigest {
        self.declared
    }

    /// Bytes received so far.
    pub fn received_bytes(&self) -> u64 {
        self.received_bytes
    }

    /// Appends the next bytes; more than the declared size in all is refused.
    pub fn append(&mut self, data: &[u8]) -> Result<(), CoordinatorError> {
        let total = self.received_bytes + data.len() as u64;
        if total > self.declared.size_bytes {
            return Err(CoordinatorError::InvalidArgument(format!(
                "more bytes than the declared {} for blob {}",
                self.declared.size_bytes, self.declared
            )));
        }
        self.hasher.update(data);
        if let Some((file, path)) = &mut self.file {
            file.write_all(data)
                .map_err(storage(format!("writing {}", path.display())))?;
        }
        self.received_bytes = total;
        Ok(())
    }

    /// Verifies the bytes against the declared digest and stores the blob; returns its digest.
    pub fn commit(self) -> Result<BlobDigest, CoordinatorError> {
        self.commit_inner(false)
    }

    fn commit_inner(mut self, pin: bool) -> Result<BlobDigest, CoordinatorError> {
        let actual = BlobDigest {
            sha256: std::mem::take(&mut self.hasher).finalize().into(),
            size_bytes: self.received_bytes,
        };
        if actual != self.declared {
            return Err(CoordinatorError::WrongDigest {
                declared: self.declared,
                actual,
            });
        }
        // On disk before it is renamed into place, and the rename before the blob is handed
        // out: a crash at any moment leaves either no file under the blob's name or all of it.
        if let Some((file, tmp)) = &self.file {
            if let Err(e) = file.sync_all() {
                return Err(storage(format!("flushing {} to disk", tmp.display()))(e));
            }
        }
        let store = Arc::clone(&self.store);
        let mut index = store.lock();
        if let Some((file, tmp)) = self.file.take() {
            drop(file);
            if index.entries.contains_key(&actual) {
                // Another upload of the same blob finished first.
                let _ = std::fs::remove_file(&tmp);
            } else {
                let path = store.path_of(&actual);
                if let Err(e) = std::fs::rename(&tmp, &path) {
                    let _ = std::fs::remove_file(&tmp);
                    return Err(storage(format!("moving {} into place", path.display()))(e));
                }
                // The rename itself is durable once the folder is.
                if let Err(e) = File::open(&store.dir).and_then(|d| d.sync_all()) {
                    tracing::warn!(dir = %store.dir.display(), "cannot flush the blob folder: {e}");
                }
                index.insert(actual);
            }
        }
        index.reserved_bytes -= self.reserved_bytes;
        self.reserved_bytes = 0;
        match index.entries.get_mut(&actual) {
            Some(e) => e.pins += u32::from(pin),
            // Stored already when the upload began, and evicted since: not an error of the
            // upload, but nothing to hand out either.
            None => {
                return Err(CoordinatorError::MissingBlob {
                    what: "the blob just uploaded".into(),
                    digest: actual,
                })
            }
        }
        index.touch(&actual);
        Ok(actual)
    }
}

impl Drop for BlobUpload {
    fn drop(&mut self) {
        if let Some((file, path)) = self.file.take() {
            drop(file);
            if let Err(e) = std::fs::remove_file(&path) {
                tracing::warn!(path = %path.display(), "cannot remove an unfinished upload: {e}");
            }
        }
        if self.reserved_bytes > 0 {
            self.store.lock().reserved_bytes -= self.reserved_bytes;
        }
    }
}

/// A streamed read of a stored blob or output file that verifies the bytes as they go: chunks
/// come out one behind, and the last only after the whole file hashed to what it should.
pub(crate) struct VerifiedChunks {
    file: File,
    expected: BlobDigest,
    hasher: Sha256,
    read_bytes: u64,
    /// The chunk read but not yet handed out.
    held: Option<Vec<u8>>,
    chunk_bytes: usize,
}

/// Why a verified read stopped.
#[derive(Debug)]
pub(crate) enum ReadError {
    /// The file could not be read.
    Io(std::io::Error),
    /// The bytes do not hash to the expected digest.
    Corrupt,
}

impl VerifiedChunks {
    /// Reads `file`, expected to hold `expected`, in chunks of `chunk_bytes`.
    pub(crate) fn new(file: File, expected: BlobDigest, chunk_bytes: usize) -> Self {
        Self {
            file,
            expected,
            hasher: Sha256::new(),
            read_bytes: 0,
            held: None,
            chunk_bytes,
        }
    }

    fn read_chunk(&mut self) -> Result<Vec<u8>, ReadError> {
        let remaining = self.expected.size_bytes.saturating_sub(self.read_bytes);
        let want = usize::try_from(remaining)
            .unwrap_or(usize::MAX)
            .min(self.chunk_bytes);
        let mut chunk = vec![0; want];
        self.file
            .read_exact(&mut chunk)
            .map_err(|e| match e.kind() {
                std::io::ErrorKind::UnexpectedEof => ReadError::Corrupt,
                _ => ReadError::Io(e),
            })?;
        self.hasher.update(&chunk);
        self.read_bytes += want as u64;
        Ok(chunk)
    }

    /// The next chunk, `None` at the end; the last chunk only after the whole file verified.
    pub(crate) fn next_chunk(&mut self) -> Result<Option<Vec<u8>>, ReadError> {
        if self.held.is_none() && self.read_bytes == 0 && self.expected.size_bytes > 0 {
            self.held = Some(self.read_chunk()?);
        }
        let Some(held) = self.held.take() else {
            return Ok(None);
        };
        if self.read_bytes < self.expected.size_bytes {
            self.held = Some(self.read_chunk()?);
            return Ok(Some(held));
        }
        // `held` is the last chunk: the whole file has been hashed.
        let mut trailing = [0u8; 1];
        let longer = self.file.read(&mut trailing).map_err(ReadError::Io)? > 0;
        let sha256: [u8; 32] = std::mem::take(&mut self.hasher).finalize().into();
        if longer || sha256 != self.expected.sha256 {
            return Err(ReadError::Corrupt);
        }
        Ok(Some(held))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn store(dir: &Path, max_total_bytes: u64, max_blob_bytes: u64) -> Arc<BlobStore> {
        BlobStore::open(dir, max_total_bytes, max_blob_bytes).unwrap()
    }

    fn files_in(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn blob_with_wrong_digest_is_refused_and_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let store = store(dir.path(), 1 << 20, 1 << 20);
        let declared = BlobDigest::of(b"one");
        let mut upload = store.begin_upload(declared).unwrap();
        upload.append(b"two").unwrap();
        assert!(matches!(
            upload.commit(),
            Err(CoordinatorError::WrongDigest { .. })
        ));
        assert!(!store.contains(&declared));
        assert_eq!(files_in(dir.path()), ["tmp"]);
        assert!(files_in(&dir.path().join("tmp")).is_empty());
        // The failed upload gave its reservation back: the whole cap is free.
        let big = vec![7u8; 1 << 20];
        store.insert(&big).unwrap();
    }

    #[test]
    fn stored_blob_reads_back_verified_and_a_corrupted_file_is_reported() {
        let dir = tempfile::tempdir().unwrap();
        let store = store(dir.path(), 1 << 20, 1 << 20);
        let d = store.insert(b"forest").unwrap();
        assert_eq!(d, BlobDigest::of(b"forest"));
        assert_eq!(store.get(&d).unwrap(), b"forest");
        assert!(matches!(
            store.get(&BlobDigest::of(b"x")),
            Err(CoordinatorError::MissingBlob { .. })
        ));
        std::fs::write(dir.path().join(file_name(&d)), b"f0rest").unwrap();
        assert!(matches!(
            store.get(&d),
            Err(CoordinatorError::CorruptBlob(_))
        ));
        assert!(!store.contains(&d), "a corrupt blob is forgotten");
        store.insert(b"forest").unwrap();
        assert_eq!(store.get(&d).unwrap(), b"forest");
    }

    #[test]
    fn a_streamed_read_withholds_its_last_chunk_from_a_corrupt_file() {
        let dir = tempfile::tempdir().unwrap();
        let store = store(dir.path(), 1 << 20, 1 << 20);
        let data: Vec<u8> = (0..10u8).collect();
        let d = store.insert(&data).unwrap();
        let read_all = |store: &BlobStore| {
            let (file, d) = store.open_blob(&d).unwrap();
            let mut chunks = VerifiedChunks::new(file, d, 4);
            let mut out = Vec::new();
            loop {
                match chunks.next_chunk() {
                    Ok(Some(c)) => out.push(c),
                    Ok(None) => return Ok(out),
                    Err(e) => return Err((out, e)),
                }
            }
        };
        let chunks = read_all(&store).unwrap();
        assert_eq!(chunks, [vec![0, 1, 2, 3], vec![4, 5, 6, 7], vec![8, 9]]);
        std::fs::write(
            dir.path().join(file_name(&d)),
            [0, 1, 2, 3, 4, 5, 6, 7, 8, 0],
        )
        .unwrap();
        let (sent, e) = read_all(&store).unwrap_err();
        assert!(matches!(e, ReadError::Corrupt), "{e:?}");
        assert_eq!(sent.len(), 2, "the last chunk is not sent");
    }

    #[test]
    fn least_recently_used_unpinned_blobs_are_evicted_and_pinned_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let store = store(dir.path(), 30, 30);
        let blob = |c: u8| vec![c; 10];
        let (a, b, c) = (
            store.insert(&blob(b'a')).unwrap(),
            store.insert(&blob(b'b')).unwrap(),
            store.insert(&blob(b'c')).unwrap(),
        );
        // `a` is pinned by a job; `b` is used after `c`, so `c` is the oldest unpinned blob.
        let pins = store.pin(&[("scene".into(), a)]).unwrap();
        assert!(store.contains(&b));
        let d = store.insert(&blob(b'd')).unwrap();
        assert!(store.contains(&a) && store.contains(&b) && store.contains(&d));
        assert!(
            !store.contains(&c),
            "the least recently used unpinned blob goes"
        );
        assert!(!dir.path().join(file_name(&c)).exists());
        // Two at once: both unpinned blobs go, the pinned one stays.
        let e = store.insert(&[b'e'; 20]).unwrap();
        assert!(store.contains(&a) && store.contains(&e));
        assert!(!store.contains(&b) && !store.contains(&d));
        assert_eq!(store.stored_bytes(), 30);
        // Once the job lets go, its blob is evictable like any other.
        drop(pins);
        assert!(!store.is_pinned(&a));
        store.insert(&blob(b'f')).unwrap();
        assert!(!store.contains(&a));
    }

    #[test]
    fn an_upload_that_cannot_fit_even_after_eviction_is_refused_before_its_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let store = store(dir.path(), 30, 25);
        let pinned = store.insert(&[1; 20]).unwrap();
        let _pins = store.pin(&[("scene".into(), pinned)]).unwrap();
        let loose = store.insert(&[2; 5]).unwrap();
        let e = store.begin_upload(BlobDigest::of(&[3; 11])).unwrap_err();
        assert!(matches!(e, CoordinatorError::TooLarge(_)), "{e}");
        assert!(e.to_string().contains("no room"), "{e}");
        assert!(
            store.contains(&loose),
            "nothing is evicted for a refused upload"
        );
        let e = store.begin_upload(BlobDigest::of(&[3; 26])).unwrap_err();
        assert!(e.to_string().contains("max_blob_bytes"), "{e}");
        // Uploads in progress count against the cap: the first of 5 bytes fills it, the second
        // needs the unreferenced blob's room, and a third finds none.
        let first = store.begin_upload(BlobDigest::of(&[4; 5])).unwrap();
        assert!(store.contains(&loose));
        let second = store.begin_upload(BlobDigest::of(&[5; 5])).unwrap();
        assert!(
            !store.contains(&loose),
            "evicted to make room for an upload"
        );
        assert!(store.begin_upload(BlobDigest::of(&[6; 5])).is_err());
        drop(first);
        drop(second);
        store.insert(&[6; 5]).unwrap();
    }

    #[test]
    fn an_upload_may_not_write_more_than_it_declared() {
        let dir = tempfile::tempdir().unwrap();
        let store = store(dir.path(), 100, 100);
        let mut upload = store.begin_upload(BlobDigest::of(b"abc")).unwrap();
        upload.append(b"ab").unwrap();
        let e = upload.append(b"cd").unwrap_err();
        assert!(
            e.to_string().contains("more bytes than the declared 3"),
            "{e}"
        );
        assert_eq!(upload.received_bytes(), 2);
    }

    #[test]
    fn reopening_keeps_stored_blobs_and_removes_temporary_and_truncated_files() {
        let dir = tempfile::tempdir().unwrap();
        let (kept, truncated) = {
            let store = store(dir.path(), 100, 100);
            let kept = store.insert(b"kept").unwrap();
            let truncated = store.insert(b"truncated").unwrap();
            let mut unfinished = store.begin_upload(BlobDigest::of(b"unfinished")).unwrap();
            unfinished.append(b"unfin").unwrap();
            // As if the process died mid-upload: the temporary file stays behind.
            std::mem::forget(unfinished);
            (kept, truncated)
        };
        std::fs::write(dir.path().join(file_name(&truncated)), b"trunc").unwrap();
        assert_eq!(files_in(&dir.path().join("tmp")).len(), 1);
        let store = store(dir.path(), 100, 100);
        assert!(files_in(&dir.path().join("tmp")).is_empty());
        assert_eq!(store.get(&kept).unwrap(), b"kept");
        assert!(!store.contains(&truncated));
        assert!(!dir.path().join(file_name(&truncated)).exists());
        assert_eq!(store.stored_bytes(), 4);
    }
}
