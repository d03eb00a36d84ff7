//! The worker's bounded on-disk blob cache: one file per blob, named by its sha256, evicting the
//! least recently used files when the total exceeds the bound. Every read re-verifies the digest,
//! so a corrupt file is dropped and fetched again instead of being used.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::SystemTime;

use sylva_proto::digest::BlobDigest;

/// Why the cache could not store or read a blob.
#[derive(Debug, thiserror::Error)]
#[error("blob cache {}: {message}", dir.display())]
pub struct CacheError {
    /// The cache folder.
    pub dir: PathBuf,
    /// What failed.
    pub message: String,
}

/// Blobs on disk under one folder, at most `max_bytes` in all.
#[derive(Debug)]
pub struct BlobCache {
    dir: PathBuf,
    max_bytes: u64,
    /// Serialises writes and evictions (reads need no lock: files are written atomically).
    write_lock: Mutex<()>,
}

impl BlobCache {
    /// Opens (creating) a cache folder bounded to `max_bytes`.
    pub fn open(dir: &Path, max_bytes: u64) -> Result<Self, CacheError> {
        std::fs::create_dir_all(dir).map_err(|e| CacheError {
            dir: dir.to_path_buf(),
            message: format!("cannot create the folder: {e}"),
        })?;
        Ok(Self {
            dir: dir.to_path_buf(),
            max_bytes,
            write_lock: Mutex::new(()),
        })
    }

    /// Where a blob's file lives (whether or not it is present).
    pub fn path_of(&self, digest: &BlobDigest) -> PathBuf {
        self.dir.join(format!("{}.blob", digest.hex()))
    }

    /// The blob's bytes if cached and intact; a corrupt file is removed.
    pub fn get(&self, digest: &BlobDigest) -> Option<Vec<u8>> {
        let found = self.read_intact(digest);
        crate::metrics::global().cache_lookup(crate::metrics::Cache::Blob, found.is_some());
        found
    }

    fn read_intact(&self, digest: &BlobDigest) -> Option<Vec<u8>> {
        let path = self.path_of(digest);
        let data = std::fs::read(&path).ok()?;
        if BlobDigest::of(&data) != *digest {
            tracing::warn!(path = %path.display(), "cached blob is corrupt; dropping it");
            let _ = std::fs::remove_file(&path);
            return None;
        }
        // Mark it recently used for eviction.
        if let Ok(f) = std::fs::File::options().append(true).open(&path) {
            let _ = f.set_modified(SystemTime::now());
        }
        Some(data)
    }

    /// Stores a verified blob, then evicts the least recently used others beyond the bound.
    pub fn put(&self, digest: &BlobDigest, data: &[u8]) -> Result<(), CacheError> {
        debug_assert_eq!(BlobDigest::of(data), *digest);
        let err = |message: String| CacheError {
            dir: self.dir.clone(),
            message,
        };
        let _guard = self
            .write_lock
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let path = self.path_of(digest);
        let tmp = self
            .dir
            .join(format!("{}.tmp-{}", digest.hex(), std::process::id()));
        std::fs::write(&tmp, data)
            .map_err(|e| err(format!("cannot write {}: {e}", tmp.display())))?;
        std::fs::rename(&tmp, &path)
            .map_err(|e| err(format!("cannot rename into {}: {e}", path.display())))?;
        self.evict(&path);
        Ok(())
    }

    /// Removes the least recently used blobs until the total is within the bound, never `keep`.
    fn evict(&self, keep: &Path) {
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return;
        };
        let mut files: Vec<(SystemTime, u64, PathBuf)> = entries
            .filter_map(Result::ok)
            .filter(|e| e.path().extension().is_some_and(|x| x == "blob"))
            .filter_map(|e| {
                let m = e.metadata().ok()?;
                Some((
                    m.modified().unwrap_or(SystemTime::UNIX_EPOCH),
                    m.len(),
                    e.path(),
                ))
            })
            .collect();
        let mut total: u64 = files.iter().map(|f| f.1).sum();
        files.sort();
        for (_, len, path) in files {
            if total <= self.max_bytes {
                break;
            }
            if path != keep && std::fs::remove_file(&path).is_ok() {
                total -= len;
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn cached_blob_reads_back_and_a_corrupt_one_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let cache = BlobCache::open(dir.path(), 1 << 20).unwrap();
        let d = BlobDigest::of(b"leaves");
        assert_eq!(cache.get(&d), None);
        cache.put(&d, b"leaves").unwrap();
        assert_eq!(cache.get(&d).as_deref(), Some(&b"leaves"[..]));
        std::fs::write(cache.path_of(&d), b"leavez").unwrap();
        assert_eq!(cache.get(&d), None);
        assert!(!cache.path_of(&d).exists());
    }

    #[test]
    fn cache_evicts_least_recently_used_blobs_beyond_its_bound() {
        let dir = tempfile::tempdir().unwrap();
        let cache = BlobCache::open(dir.path(), 10).unwrap();
        let blobs: Vec<Vec<u8>> = (0..3u8).map(|i| vec![i; 4]).collect();
        for (i, b) in blobs.iter().enumerate() {
            cache.put(&BlobDigest::of(b), b).unwrap();
            // Distinct modification times even on coarse file systems.
            let t = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_000 + i as u64);
            std::fs::File::options()
                .append(true)
                .open(cache.path_of(&BlobDigest::of(b)))
                .unwrap()
                .set_modified(t)
                .unwrap();
        }
        let d3 = BlobDigest::of(b"zzzz");
        cache.put(&d3, b"zzzz").unwrap();
        assert_eq!(
            cache.get(&BlobDigest::of(&blobs[0])),
            None,
            "oldest evicted"
        );
        assert_eq!(
            cache.get(&BlobDigest::of(&blobs[1])),
            None,
            "second oldest evicted to fit 10 bytes"
        );
        assert!(cache.get(&BlobDigest::of(&blobs[2])).is_some());
        assert!(cache.get(&d3).is_some());
    }
}
