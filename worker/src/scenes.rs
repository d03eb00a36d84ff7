//! Scene preparation on the worker: fetching a scene's blobs through the on-disk cache, generating
//! or loading its species, building its BVHs, and keeping the result per scene digest so that
//! every tile and frame of that scene reuses it (Decision 6).

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use sylva_core::render::PreparedScene;
use sylva_core::scene::Scene;
use sylva_proto::digest::BlobDigest;
use sylva_proto::v1;
use tokio::sync::Mutex as AsyncMutex;

use crate::backend::WorkerScene;
use crate::blob_cache::BlobCache;
use crate::client::BlobSource;

/// Why a scene could not be prepared; reported as the task's failure.
#[derive(Debug, thiserror::Error)]
#[error("preparing scene {digest}: {message}")]
pub struct PrepareFailure {
    /// The scene blob.
    pub digest: String,
    /// What failed, with context.
    pub message: String,
}

/// Prepared scenes by digest, the most recently used first, at most `capacity`.
pub struct SceneCache {
    entries: Mutex<VecDeque<WorkerScene>>,
    capacity: usize,
    /// Held while preparing, so concurrent tasks of one new scene prepare it once.
    preparing: AsyncMutex<()>,
    blobs: Arc<BlobCache>,
    /// Seconds the most recent preparation took (for `sylva render`'s summary).
    last_prepare_s: Mutex<Option<f64>>,
    /// Folder of cached species lighting (`sylva_core::lb::cache`), if any: an unchanged species
    /// is never solved twice on this machine.
    lb_cache: Option<std::path::PathBuf>,
}

impl SceneCache {
    /// A cache of at most `capacity` prepared scenes over the blob cache `blobs`.
    pub fn new(capacity: usize, blobs: Arc<BlobCache>) -> Self {
        Self {
            entries: Mutex::new(VecDeque::new()),
            capacity: capacity.max(1),
            preparing: AsyncMutex::new(()),
            blobs,
            last_prepare_s: Mutex::new(None),
            lb_cache: None,
        }
    }

    /// Keeps solved species lighting in `dir` (or nowhere for `None`).
    pub fn with_lb_cache(mut self, dir: Option<std::path::PathBuf>) -> Self {
        self.lb_cache = dir;
        self
    }

    fn lookup(&self, digest_hex: &str) -> Option<WorkerScene> {
        let mut entries = self
            .entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let pos = entries.iter().position(|e| e.digest_hex == digest_hex)?;
        let entry = entries.remove(pos).expect("position is in range");
        entries.push_front(entry.clone());
        Some(entry)
    }

    /// The prepared scene of a digest, if held.
    pub fn get(&self, digest_hex: &str) -> Option<WorkerScene> {
        self.lookup(digest_hex)
    }

    /// Seconds the most recent preparation took, if any happened.
    pub fn last_prepare_s(&self) -> Option<f64> {
        *self
            .last_prepare_s
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Number of prepared scenes held.
    pub fn len(&self) -> usize {
        self.entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .len()
    }

    /// Whether no scene is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The prepared scene of an assignment, preparing it (and fetching its blobs) on first use.
    pub async fn get_or_prepare<S: BlobSource>(
        &self,
        source: &S,
        scene: Option<&v1::Digest>,
        assets: &[v1::WorkerAsset],
    ) -> Result<WorkerScene, PrepareFailure> {
        let digest = BlobDigest::from_proto_opt(scene).map_err(|e| PrepareFailure {
            digest: "?".into(),
            message: format!("assignment's scene digest: {e}"),
        })?;
        let hex = digest.hex();
        if let Some(hit) = self.lookup(&hex) {
            return Ok(hit);
        }
        let _guard = self.preparing.lock().await;
        if let Some(hit) = self.lookup(&hex) {
            return Ok(hit);
        }
        let fail = |message: String| PrepareFailure {
            digest: hex.clone(),
            message,
        };
        let text = self.fetch(source, digest).await.map_err(&fail)?;
        let text = String::from_utf8(text).map_err(|e| fail(format!("scene is not UTF-8: {e}")))?;
        let mut scene =
            Scene::from_toml_str(&text).map_err(|e| fail(format!("invalid scene: {e}")))?;
        // Mesh species point at the cached blob files of their assets.
        for s in &mut scene.species {
            if let Some(mesh) = &mut s.mesh {
                let written = mesh.to_string_lossy().into_owned();
                let asset = assets.iter().find(|a| a.path == written).ok_or_else(|| {
                    fail(format!(
                        "species {:?}: mesh {written:?} is not among the assets",
                        s.name
                    ))
                })?;
                let d = BlobDigest::from_proto_opt(asset.digest.as_ref())
                    .map_err(|e| fail(format!("asset {written:?}: {e}")))?;
                self.fetch(source, d).await.map_err(&fail)?;
                *mesh = self.blobs.path_of(&d);
            }
        }
        let started = std::time::Instant::now();
        let lb_cache = self.lb_cache.clone();
        let prepared = tokio::task::spawn_blocking(move || {
            PreparedScene::prepare_with_lb_cache(&scene, lb_cache.as_deref(), &|_, _| {})
        })
        .await
        .map_err(|e| fail(format!("preparation task failed: {e}")))?
        .map_err(|e| fail(e.to_string()))?;
        *self
            .last_prepare_s
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) =
            Some(started.elapsed().as_secs_f64());
        let entry = WorkerScene {
            digest_hex: hex.clone(),
            prepared: Arc::new(prepared),
        };
        let mut entries = self
            .entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        entries.push_front(entry.clone());
        entries.truncate(self.capacity);
        tracing::info!(scene = %hex, "scene prepared");
        Ok(entry)
    }

    /// A blob's bytes from the cache, or from the coordinator into the cache.
    async fn fetch<S: BlobSource>(
        &self,
        source: &S,
        digest: BlobDigest,
    ) -> Result<Vec<u8>, String> {
        if let Some(data) = self.blobs.get(&digest) {
            return Ok(data);
        }
        let data = source.read(digest).await.map_err(|e| e.to_string())?;
        // Verified here too, whatever the source: a corrupt blob must never enter the cache.
        let actual = BlobDigest::of(&data);
        if actual != digest {
            return Err(format!(
                "blob {digest} arrived as {actual}: corrupt in transit"
            ));
        }
        self.blobs.put(&digest, &data).map_err(|e| e.to_string())?;
        Ok(data)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::client::FetchError;

    /// Serves one fixed payload for every digest, counting reads.
    struct FixedSource {
        payload: Vec<u8>,
        reads: std::sync::atomic::AtomicUsize,
    }

    impl BlobSource for FixedSource {
        async fn read(&self, _digest: BlobDigest) -> Result<Vec<u8>, FetchError> {
            self.reads.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            Ok(self.payload.clone())
        }
    }

    const SCENE: &str = r#"
[[species]]
name = "t"
mesh = "t.obj"

[camera]
position = [0.0, -10.0, 2.0]
look_at = [0.0, 0.0, 2.0]
width = 8
height = 8

[lighting]
model = "ambient"
"#;

    #[tokio::test]
    async fn corrupt_blob_from_the_source_fails_preparation_and_is_not_cached() {
        let dir = tempfile::tempdir().unwrap();
        let blobs = Arc::new(BlobCache::open(dir.path(), 1 << 20).unwrap());
        let cache = SceneCache::new(2, Arc::clone(&blobs));
        let source = FixedSource {
            payload: b"not the scene".to_vec(),
            reads: Default::default(),
        };
        let digest = BlobDigest::of(SCENE.as_bytes());
        let err = cache
            .get_or_prepare(&source, Some(&digest.to_proto()), &[])
            .await
            .err()
            .unwrap();
        assert!(err.message.contains("corrupt in transit"), "{err}");
        assert_eq!(blobs.get(&digest), None);
        assert!(cache.is_empty());
    }

    #[tokio::test]
    async fn scene_is_prepared_once_and_served_from_memory_afterwards() {
        let dir = tempfile::tempdir().unwrap();
        let blobs = Arc::new(BlobCache::open(dir.path(), 1 << 20).unwrap());
        let obj = b"v 0 0 0\nv 1 0 0\nv 0 0 1\nusemtl bark\nf 1 2 3\n".to_vec();
        let obj_digest = BlobDigest::of(&obj);
        blobs.put(&obj_digest, &obj).unwrap();
        let cache = SceneCache::new(2, Arc::clone(&blobs));
        let source = FixedSource {
            payload: SCENE.as_bytes().to_vec(),
            reads: Default::default(),
        };
        let digest = BlobDigest::of(SCENE.as_bytes());
        let assets = [v1::WorkerAsset {
            path: "t.obj".into(),
            digest: Some(obj_digest.to_proto()),
        }];
        let a = cache
            .get_or_prepare(&source, Some(&digest.to_proto()), &assets)
            .await
            .unwrap();
        let b = cache
            .get_or_prepare(&source, Some(&digest.to_proto()), &assets)
            .await
            .unwrap();
        assert!(
            Arc::ptr_eq(&a.prepared, &b.prepared),
            "the second task reuses the prepared scene"
        );
        assert_eq!(
            source.reads.load(std::sync::atomic::Ordering::SeqCst),
            1,
            "the scene blob was fetched once"
        );
        assert_eq!(cache.len(), 1);
    }
}
