//! The coordinator's content-addressed blob store: bytes in memory, named by [`BlobDigest`], with a
//! bound on the total size. Every write is verified against its declared digest and every read
//! re-verified, so a corrupt blob is reported instead of served.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use sylva_proto::digest::BlobDigest;

use crate::error::CoordinatorError;

/// Blobs by digest, at most `max_total_bytes` in all.
#[derive(Debug)]
pub struct BlobStore {
    inner: Mutex<StoreInner>,
    /// The most bytes held at once; writes beyond it are refused (the store never evicts, since
    /// running jobs reference their blobs).
    max_total_bytes: u64,
    /// The largest single blob accepted.
    max_blob_bytes: u64,
}

#[derive(Debug, Default)]
struct StoreInner {
    blobs: HashMap<BlobDigest, Arc<Vec<u8>>>,
    total_bytes: u64,
}

impl BlobStore {
    /// An empty store with the given limits.
    pub fn new(max_total_bytes: u64, max_blob_bytes: u64) -> Self {
        Self {
            inner: Mutex::new(StoreInner::default()),
            max_total_bytes,
            max_blob_bytes,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, StoreInner> {
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Whether the store holds `digest`.
    pub fn contains(&self, digest: &BlobDigest) -> bool {
        self.lock().blobs.contains_key(digest)
    }

    /// Checks that a blob of `size_bytes` could be accepted, before its bytes are read.
    pub fn check_size(&self, size_bytes: u64) -> Result<(), CoordinatorError> {
        if size_bytes > self.max_blob_bytes {
            return Err(CoordinatorError::TooLarge(format!(
                "a blob of {size_bytes} bytes is above the limit of {} bytes",
                self.max_blob_bytes
            )));
        }
        let inner = self.lock();
        if inner.total_bytes + size_bytes > self.max_total_bytes {
            return Err(CoordinatorError::TooLarge(format!(
                "the blob store is full ({} of {} bytes used)",
                inner.total_bytes, self.max_total_bytes
            )));
        }
        Ok(())
    }

    /// Stores `data` under `declared` after verifying that it hashes to it.
    pub fn put(&self, declared: BlobDigest, data: Vec<u8>) -> Result<(), CoordinatorError> {
        let actual = BlobDigest::of(&data);
        if actual != declared {
            return Err(CoordinatorError::WrongDigest { declared, actual });
        }
        self.store(actual, data)
    }

    /// Stores `data` the coordinator produced itself (no digest was declared) and returns its
    /// digest; the bytes are hashed once.
    pub fn insert(&self, data: Vec<u8>) -> Result<BlobDigest, CoordinatorError> {
        let digest = BlobDigest::of(&data);
        self.store(digest, data)?;
        Ok(digest)
    }

    /// Stores `data` under `actual`, its verified digest, within the limits.
    fn store(&self, actual: BlobDigest, data: Vec<u8>) -> Result<(), CoordinatorError> {
        self.check_size(actual.size_bytes)?;
        let mut inner = self.lock();
        if !inner.blobs.contains_key(&actual) {
            inner.total_bytes += actual.size_bytes;
            inner.blobs.insert(actual, Arc::new(data));
        }
        Ok(())
    }

    /// The bytes of `digest`, verified against it.
    pub fn get(&self, digest: &BlobDigest) -> Result<Arc<Vec<u8>>, CoordinatorError> {
        let data = self.lock().blobs.get(digest).cloned().ok_or_else(|| {
            CoordinatorError::MissingBlob {
                what: "blob".into(),
                digest: *digest,
            }
        })?;
        if BlobDigest::of(&data) != *digest {
            return Err(CoordinatorError::CorruptBlob(*digest));
        }
        Ok(data)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn blob_with_wrong_digest_is_refused() {
        let store = BlobStore::new(1 << 20, 1 << 20);
        let declared = BlobDigest::of(b"one");
        assert!(matches!(
            store.put(declared, b"two".to_vec()),
            Err(CoordinatorError::WrongDigest { .. })
        ));
        assert!(!store.contains(&declared));
    }

    #[test]
    fn stored_blob_reads_back_verified() {
        let store = BlobStore::new(1 << 20, 1 << 20);
        let d = BlobDigest::of(b"forest");
        store.put(d, b"forest".to_vec()).unwrap();
        assert_eq!(store.get(&d).unwrap().as_slice(), b"forest");
        assert!(matches!(
            store.get(&BlobDigest::of(b"x")),
            Err(CoordinatorError::MissingBlob { .. })
        ));
    }

    #[test]
    fn store_refuses_blobs_beyond_its_limits() {
        let store = BlobStore::new(8, 6);
        assert!(matches!(
            store.check_size(7),
            Err(CoordinatorError::TooLarge(_))
        ));
        store
            .put(BlobDigest::of(b"12345"), b"12345".to_vec())
            .unwrap();
        assert!(matches!(
            store.put(BlobDigest::of(b"6789"), b"6789".to_vec()),
            Err(CoordinatorError::TooLarge(_))
        ));
    }
}
