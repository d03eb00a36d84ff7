//! Scene preparation on the worker: fetching a scene's blobs through the on-disk cache, generating
//! or loading its species, building its BVHs, attaching the species lighting blobs that tile
//! tasks of LB-lit scenes carry, and keeping the result per scene and lighting so that every tile
//! and frame of that scene reuses it (Decision 6). Also the LB task: one species' lighting
//! solve on the worker's backend, through the worker's on-disk lighting cache.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use sha2::{Digest as _, Sha256};
use sylva_core::lb::cache::CacheOutcome;
use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
use sylva_core::render::PreparedScene;
use sylva_core::scene::Scene;
use sylva_proto::digest::BlobDigest;
use sylva_proto::v1;
use tokio::sync::Mutex as AsyncMutex;

use crate::backend::{Backend, WorkerScene};
use crate::blob_cache::BlobCache;
use crate::client::BlobSource;
use crate::failure::{FailureKind, TaskFailure};
use crate::metrics::Cache;

/// Why a scene could not be prepared or a species lit: a [`TaskFailure`] whose message names the
/// scene blob.
fn failure(digest: &str, kind: FailureKind, message: impl std::fmt::Display) -> TaskFailure {
    TaskFailure::new(kind, format!("preparing scene {digest}: {message}"))
}

/// A prepared scene and the species lighting it was prepared with.
struct Entry {
    scene: WorkerScene,
    lighting: Vec<BlobDigest>,
}

/// Prepared scenes by digest, the most recently used first, at most `capacity`. A scene that
/// differs from a held one only in its camera (the next frame of a camera path) reuses that
/// preparation ([`PreparedScene::reaimed`]) instead of building its BVHs and solving its
/// scene-level lighting again.
pub struct SceneCache {
    entries: Mutex<VecDeque<Entry>>,
    capacity: usize,
    /// Held while preparing, so concurrent tasks of one new scene prepare it once.
    preparing: AsyncMutex<()>,
    blobs: Arc<BlobCache>,
    /// Seconds the most recent preparation took (for `sylva render`'s summary).
    last_prepare_s: Mutex<Option<f64>>,
    /// Seconds spent in LB tasks, summed (for `sylva render`'s summary).
    lighting_s: Mutex<f64>,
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
            lighting_s: Mutex::new(0.0),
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
        let pos = entries
            .iter()
            .position(|e| e.scene.digest_hex == digest_hex)?;
        let entry = entries.remove(pos).expect("position is in range");
        let scene = entry.scene.clone();
        entries.push_front(entry);
        Some(scene)
    }

    /// The most recently used prepared scene, if any.
    pub fn most_recent(&self) -> Option<WorkerScene> {
        self.entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .front()
            .map(|e| e.scene.clone())
    }

    /// Seconds this worker spent in LB tasks (solving or reading its lighting cache), in all.
    pub fn lighting_s(&self) -> f64 {
        *self
            .lighting_s
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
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

    /// The assignment's scene, parsed, with every mesh species pointing at its cached asset file
    /// (fetched on first use). Returns the scene blob's digest too.
    async fn load_scene<S: BlobSource>(
        &self,
        source: &S,
        scene: Option<&v1::Digest>,
        assets: &[v1::WorkerAsset],
    ) -> Result<(BlobDigest, Scene), TaskFailure> {
        let digest = BlobDigest::from_proto_opt(scene).map_err(|e| {
            failure(
                "?",
                FailureKind::Transient,
                format!("assignment's scene digest: {e}"),
            )
        })?;
        let hex = digest.hex();
        // A blob that cannot be fetched may be fetched later; a scene that does not parse never
        // will.
        let transient = |message: String| failure(&hex, FailureKind::Transient, message);
        let fail = |message: String| failure(&hex, FailureKind::Fatal, message);
        let text = self.fetch(source, digest).await.map_err(transient)?;
        let text = String::from_utf8(text).map_err(|e| fail(format!("scene is not UTF-8: {e}")))?;
        let mut scene =
            Scene::from_toml_str(&text).map_err(|e| fail(format!("invalid scene: {e}")))?;
        // Mesh and glTF species point at the cached blob files of their assets (a glTF asset
        // has its external files embedded by the client, so the blob alone is the model).
        for s in &mut scene.species {
            let name = s.name.clone();
            let is_gltf = s.gltf.is_some();
            if let Some(mesh) = s.file_mut() {
                let written = mesh.to_string_lossy().into_owned();
                let asset = assets.iter().find(|a| a.path == written).ok_or_else(|| {
                    fail(format!(
                        "species {name:?}: file {written:?} is not among the assets"
                    ))
                })?;
                let d = BlobDigest::from_proto_opt(asset.digest.as_ref())
                    .map_err(|e| fail(format!("asset {written:?}: {e}")))?;
                let bytes = self.fetch(source, d).await.map_err(transient)?;
                // The blob alone is the model: a glTF naming other files would have them read
                // beside the blob, among this worker's cached blobs.
                if is_gltf {
                    let external = sylva_core::species::gltf::external_uris(&bytes)
                        .map_err(|e| fail(format!("species {name:?}: glTF {written:?}: {e}")))?;
                    if !external.is_empty() {
                        return Err(fail(format!(
                            "species {name:?}: glTF {written:?} names external files \
                             ({}); on the farm a glTF species is one self-contained file \
                             (`sylva submit` embeds a .gltf's files as data: URIs)",
                            external.join(", ")
                        )));
                    }
                }
                *mesh = self.blobs.path_of(&d);
            }
        }
        Ok((digest, scene))
    }

    /// The prepared scene of a tile assignment, preparing it (and fetching its blobs) on first
    /// use. `lighting` is the assignment's species lighting: one sylva-lb blob per species for a
    /// scene lit by the lattice-Boltzmann model, none for scenes that need none
    /// (ambient model, path integrator).
    pub async fn get_or_prepare<S: BlobSource>(
        &self,
        source: &S,
        scene: Option<&v1::Digest>,
        assets: &[v1::WorkerAsset],
        lighting: &[v1::Digest],
    ) -> Result<WorkerScene, TaskFailure> {
        let scene_digest = BlobDigest::from_proto_opt(scene).map_err(|e| {
            failure(
                "?",
                FailureKind::Transient,
                format!("assignment's scene digest: {e}"),
            )
        })?;
        let hex = scene_digest.hex();
        let fail = |kind: FailureKind, message: String| failure(&hex, kind, message);
        let lighting = lighting
            .iter()
            .enumerate()
            .map(|(i, d)| {
                BlobDigest::from_proto_opt(Some(d))
                    .map_err(|e| fail(FailureKind::Transient, format!("species lighting {i}: {e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let key = preparation_key(&scene_digest, &lighting);
        let metrics = crate::metrics::global();
        if let Some(hit) = self.lookup(&key) {
            metrics.cache_lookup(Cache::Scene, true);
            return Ok(hit);
        }
        let _guard = self.preparing.lock().await;
        if let Some(hit) = self.lookup(&key) {
            metrics.cache_lookup(Cache::Scene, true);
            return Ok(hit);
        }
        metrics.cache_lookup(Cache::Scene, false);
        let (_, scene) = self.load_scene(source, scene, assets).await?;
        if let Some(entry) = self.reaim(&scene, &lighting, &key) {
            metrics.cache_lookup(Cache::Scene, true);
            tracing::info!(
                scene = %scene_digest,
                preparation = %key,
                "scene prepared from a held one with another camera"
            );
            return Ok(entry);
        }
        // A frame of a shadow study (or any scene that differs from a held one only in its
        // camera, sun and sky) keeps that one's species models and BVHs and only attaches its
        // own lighting.
        let geometry = self.same_geometry(&scene);
        let started = std::time::Instant::now();
        let prepared = if scene.wants_lb() {
            if lighting.len() != scene.species.len() {
                return Err(fail(
                    FailureKind::Transient,
                    format!(
                        "the tile task carries {} species lighting blobs for {} species",
                        lighting.len(),
                        scene.species.len()
                    ),
                ));
            }
            let mut blobs = Vec::with_capacity(lighting.len());
            for (d, def) in lighting.iter().zip(&scene.species) {
                let bytes = self.fetch(source, *d).await.map_err(|e| {
                    fail(
                        FailureKind::Transient,
                        format!("species {:?} lighting: {e}", def.name),
                    )
                })?;
                blobs.push(bytes);
            }
            let hex = hex.clone();
            let geometry = geometry.clone();
            tokio::task::spawn_blocking(move || prepare_lit(&scene, &blobs, &hex, geometry))
                .await
                .map_err(|e| {
                    fail(
                        FailureKind::Transient,
                        format!("preparation task failed: {e}"),
                    )
                })??
        } else {
            if !lighting.is_empty() {
                return Err(fail(
                    FailureKind::Transient,
                    format!(
                        "the tile task carries {} species lighting blobs for a scene that needs \
                         none",
                        lighting.len()
                    ),
                ));
            }
            let geometry = geometry.clone();
            tokio::task::spawn_blocking(move || match geometry {
                Some(base) => Ok(base.relit(&scene)),
                None => PreparedScene::prepare_geometry(&scene),
            })
            .await
            .map_err(|e| {
                fail(
                    FailureKind::Transient,
                    format!("preparation task failed: {e}"),
                )
            })?
            .map_err(|e| fail(FailureKind::Fatal, e.to_string()))?
        };
        let prepare_s = started.elapsed().as_secs_f64();
        metrics.scene_prepared(prepare_s);
        *self
            .last_prepare_s
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(prepare_s);
        let entry = self.insert(key.clone(), Arc::new(prepared), lighting);
        if geometry.is_some() {
            tracing::info!(
                scene = %scene_digest,
                preparation = %key,
                "scene prepared on the geometry of a held one with another camera, sun or sky"
            );
        } else {
            tracing::info!(scene = %scene_digest, preparation = %key, "scene prepared");
        }
        Ok(entry)
    }

    /// Holds `prepared` under `key` as the most recent entry, dropping the oldest beyond the
    /// capacity.
    fn insert(
        &self,
        key: String,
        prepared: Arc<PreparedScene>,
        lighting: Vec<BlobDigest>,
    ) -> WorkerScene {
        let scene = WorkerScene {
            digest_hex: key,
            prepared,
        };
        let mut entries = self
            .entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        entries.push_front(Entry {
            scene: scene.clone(),
            lighting,
        });
        entries.truncate(self.capacity);
        scene
    }

    /// `scene` prepared from a held entry with the same species lighting whose scene differs
    /// from it only in the camera, if there is one; held under `key`.
    fn reaim(&self, scene: &Scene, lighting: &[BlobDigest], key: &str) -> Option<WorkerScene> {
        let base = self
            .entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .iter()
            .find(|e| e.lighting == lighting && e.scene.prepared.differs_only_in_camera(scene))
            .map(|e| Arc::clone(&e.scene.prepared))?;
        let reaimed = Arc::new(base.reaimed(scene));
        Some(self.insert(key.to_string(), reaimed, lighting.to_vec()))
    }

    /// A held prepared scene whose scene differs from `scene` only in its camera, sun and sky,
    /// if there is one: its species models and BVHs hold for `scene`.
    fn same_geometry(&self, scene: &Scene) -> Option<Arc<PreparedScene>> {
        self.entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .iter()
            .find(|e| e.scene.prepared.differs_only_in_view(scene))
            .map(|e| Arc::clone(&e.scene.prepared))
    }

    /// Runs an LB task: generates or loads species `species_index` of the assignment's scene and
    /// returns its solved lighting as a sylva-lb blob, solved on `backend` unless the on-disk
    /// lighting cache holds it. The blob also enters the blob cache, so this worker's own tile
    /// tasks do not fetch it back.
    pub async fn solve_lighting<S: BlobSource>(
        &self,
        source: &S,
        scene: Option<&v1::Digest>,
        assets: &[v1::WorkerAsset],
        species_index: usize,
        backend: Arc<dyn Backend>,
    ) -> Result<Vec<u8>, TaskFailure> {
        let (digest, scene) = self.load_scene(source, scene, assets).await?;
        let hex = digest.hex();
        let fail = |kind: FailureKind, message: String| failure(&hex, kind, message);
        let def = scene.species.get(species_index).cloned().ok_or_else(|| {
            fail(
                FailureKind::Transient,
                format!(
                    "the LB task names species {species_index}, but the scene has {}",
                    scene.species.len()
                ),
            )
        })?;
        if !scene.wants_lb() {
            return Err(fail(
                FailureKind::Transient,
                "an LB task for a scene that needs no LB lighting (ambient model or path \
                 integrator)"
                    .to_string(),
            ));
        }
        let lb_cache = self.lb_cache.clone();
        let started = std::time::Instant::now();
        let bytes = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, TaskFailure> {
            let name = &def.name;
            let model = sylva_core::species::load(&def)
                .map_err(|e| TaskFailure::fatal(format!("species {name:?}: {e}")))?;
            let lights = SceneLights::from_scene(&scene);
            let (light, outcome) = sylva_core::lb::cache::load_or_solve_with(
                lb_cache.as_deref(),
                &model,
                &scene.lighting,
                &lights,
                &mut || {
                    let solve_started = std::time::Instant::now();
                    let solved = backend.solve_lb(&model, &scene.lighting, &lights, &mut |_| {});
                    crate::metrics::global().device_ran(
                        &crate::metrics::device_of(backend.as_ref()),
                        "lighting",
                        1,
                        solve_started.elapsed().as_secs_f64(),
                    );
                    solved
                },
            )
            .map_err(|e| TaskFailure::from(e).context(format!("species {name:?}")))?;
            crate::metrics::global().cache_lookup(Cache::Lighting, outcome == CacheOutcome::Hit);
            tracing::info!(
                "species {name:?}: LB lighting {outcome:?} (key {})",
                light.key()
            );
            Ok(light.to_bytes())
        })
        .await
        .map_err(|e| fail(FailureKind::Transient, format!("lighting task failed: {e}")))?
        .map_err(|e| e.context(format!("preparing scene {hex}")))?;
        *self
            .lighting_s
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) += started.elapsed().as_secs_f64();
        let blob = BlobDigest::of(&bytes);
        if let Err(e) = self.blobs.put(&blob, &bytes) {
            tracing::warn!("cannot keep species lighting {blob} in the blob cache: {e}");
        }
        Ok(bytes)
    }

    /// A blob's bytes from the cache, or from the coordinator into the cache.
    ///
    /// (Errors are strings: every caller reports them as transient, since a fetch may succeed
    /// later or elsewhere.)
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

/// Names one preparation: the scene blob's sha256 for ambient lighting, and for LB lighting the
/// sha256 of it together with every species lighting blob's.
fn preparation_key(scene: &BlobDigest, lighting: &[BlobDigest]) -> String {
    if lighting.is_empty() {
        return scene.hex();
    }
    let mut h = Sha256::new();
    h.update(scene.hex().as_bytes());
    for d in lighting {
        h.update(b"\0");
        h.update(d.hex().as_bytes());
    }
    hex::encode(h.finalize())
}

/// Prepares an LB-lit scene with its species lighting `blobs` (one per species, in order). A blob
/// that does not decode, or was solved for another species or settings than the species it is
/// given for, is [`FailureKind::LightingUnusable`] naming that species, so that the coordinator
/// solves it again instead of failing every tile that carries it. With `geometry`, a prepared
/// scene that [`PreparedScene::differs_only_in_view`] from `scene`, its species models and BVHs
/// are reused ([`PreparedScene::relit`]) instead of built again.
fn prepare_lit(
    scene: &Scene,
    blobs: &[Vec<u8>],
    hex: &str,
    geometry: Option<Arc<PreparedScene>>,
) -> Result<PreparedScene, TaskFailure> {
    let unusable = |species: usize, message: String| {
        failure(hex, FailureKind::LightingUnusable { species }, message)
    };
    let lights = scene
        .species
        .iter()
        .zip(blobs)
        .enumerate()
        .map(|(i, (def, b))| {
            LbSpeciesLight::from_bytes(b)
                .map_err(|e| unusable(i, format!("species {:?} lighting blob: {e}", def.name)))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut ps = match geometry {
        Some(base) => base.relit(scene),
        None => PreparedScene::prepare_geometry(scene)
            .map_err(|e| failure(hex, FailureKind::Fatal, e.to_string()))?,
    };
    let given: Vec<_> = lights.iter().map(LbSpeciesLight::key).collect();
    if let Err(e) = ps.attach_lb(lights) {
        // Which species? Only on this path is every mesh hashed a second time.
        let wrong = ps
            .lb_keys()
            .iter()
            .zip(&given)
            .position(|(want, got)| want != got);
        return Err(match wrong {
            Some(i) => unusable(i, e.to_string()),
            None => failure(hex, FailureKind::Transient, e.to_string()),
        });
    }
    Ok(ps)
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
            .get_or_prepare(&source, Some(&digest.to_proto()), &[], &[])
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
            .get_or_prepare(&source, Some(&digest.to_proto()), &assets, &[])
            .await
            .unwrap();
        let b = cache
            .get_or_prepare(&source, Some(&digest.to_proto()), &assets, &[])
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

    /// Serves blobs by digest, counting reads.
    struct MapSource(std::collections::HashMap<BlobDigest, Vec<u8>>);

    impl BlobSource for MapSource {
        async fn read(&self, digest: BlobDigest) -> Result<Vec<u8>, FetchError> {
            Ok(self.0.get(&digest).cloned().unwrap_or_default())
        }
    }

    #[tokio::test]
    async fn a_frame_with_another_camera_or_sun_reuses_the_geometry_and_renders_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let blobs = Arc::new(BlobCache::open(dir.path(), 1 << 20).unwrap());
        let obj = b"v -1 0 0\nv 1 0 0\nv 0 0 3\nusemtl bark\nf 1 2 3\n".to_vec();
        let obj_digest = BlobDigest::of(&obj);
        blobs.put(&obj_digest, &obj).unwrap();
        let first = SCENE.replace(
            "[camera]",
            "[[instances]]\nspecies = \"t\"\nposition = [0.0, 0.0, 0.0]\n\n[camera]",
        );
        // The next frame of a camera path; and the same frame under another sun.
        let moved = first.replace(
            "position = [0.0, -10.0, 2.0]",
            "position = [0.5, -3.0, 1.5]",
        );
        let other_sun = format!("{first}\n[sun]\nelevation_deg = 20.0\n");
        let source = MapSource(
            [&first, &moved, &other_sun]
                .iter()
                .map(|t| (BlobDigest::of(t.as_bytes()), t.as_bytes().to_vec()))
                .collect(),
        );
        let assets = [v1::WorkerAsset {
            path: "t.obj".into(),
            digest: Some(obj_digest.to_proto()),
        }];
        let cache = SceneCache::new(4, Arc::clone(&blobs));
        let prepare = |text: &str| {
            let digest = BlobDigest::of(text.as_bytes()).to_proto();
            let (cache, source, assets) = (&cache, &source, &assets);
            async move {
                cache
                    .get_or_prepare(source, Some(&digest), assets, &[])
                    .await
                    .unwrap()
            }
        };
        let a = prepare(&first).await;
        let b = prepare(&moved).await;
        assert_ne!(a.digest_hex, b.digest_hex, "each frame has its own entry");
        let moved_scene = Scene::from_toml_str(&moved).unwrap();
        assert_eq!(b.prepared.scene.camera, moved_scene.camera);
        assert_eq!(
            b.prepared.accel.tlas_nodes.len(),
            a.prepared.accel.tlas_nodes.len()
        );
        // What a fresh preparation of the moved frame renders, the reused one renders too.
        let mut fresh_scene = moved_scene.clone();
        for s in &mut fresh_scene.species {
            s.mesh = Some(blobs.path_of(&obj_digest));
        }
        let fresh = PreparedScene::prepare_geometry(&fresh_scene).unwrap();
        let pixels = |ps: &PreparedScene| {
            sylva_core::render::render_frame(ps, 4, |_| {})
                .to_srgb8(0.0, ps.scene.render.tone_mapper)
        };
        assert_eq!(pixels(&b.prepared), pixels(&fresh));
        assert_ne!(pixels(&a.prepared), pixels(&b.prepared), "the camera moved");
        assert!(
            Arc::ptr_eq(&a.prepared.accel, &b.prepared.accel),
            "the moved frame shares the held BVHs"
        );
        // Another sun (a shadow study's next frame) keeps the geometry too: the species models
        // and BVHs are shared, the sun is its own, and it renders as a fresh preparation does.
        let c = prepare(&other_sun).await;
        assert_ne!(c.prepared.sun_dir, a.prepared.sun_dir);
        assert!(
            Arc::ptr_eq(&a.prepared.accel, &c.prepared.accel)
                && Arc::ptr_eq(&a.prepared.species, &c.prepared.species),
            "a frame under another sun shares the held species models and BVHs"
        );
        let mut fresh_sun = Scene::from_toml_str(&other_sun).unwrap();
        for s in &mut fresh_sun.species {
            s.mesh = Some(blobs.path_of(&obj_digest));
        }
        let fresh_sun = PreparedScene::prepare_geometry(&fresh_sun).unwrap();
        assert_eq!(fresh_sun.sun_dir, c.prepared.sun_dir);
        assert_eq!(pixels(&c.prepared), pixels(&fresh_sun));
        assert_ne!(pixels(&c.prepared), pixels(&a.prepared), "the sun moved");
        assert_eq!(cache.len(), 3);
    }
}
