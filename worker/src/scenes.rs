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
        self.blobs.put(&digest, &data).map_err(|e| e.to_string())?;
        Ok(data)
    }
}
