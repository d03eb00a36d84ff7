//! A worker with several tasks in flight renders the queued tiles of one scene in one backend
//! call (so a GPU gets them in one submission), and the image stays byte-identical.

#![allow(clippy::unwrap_used)]

use std::sync::{Arc, Mutex};
use std::time::Duration;

use sylva_coordinator::CoordinatorConfig;
use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbSpeciesLight, Progress, SceneLights};
use sylva_core::mesh::Mesh;
use sylva_core::tile::{Tile, TileImage};
use sylva_tests::{reference_render, tiny_tree_scene, Farm};
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::{AdapterInfo, Backend, BackendError, WorkerScene};

/// A CPU backend that records how many tiles each call got, and takes 40 ms per call so the
/// queue fills behind it.
struct RecordingBackend {
    inner: CpuBackend,
    calls: Arc<Mutex<Vec<usize>>>,
}

impl Backend for RecordingBackend {
    fn describe(&self) -> AdapterInfo {
        self.inner.describe()
    }
    fn render_tiles(
        &self,
        scene: &WorkerScene,
        tiles: &[Tile],
    ) -> Result<Vec<TileImage>, BackendError> {
        self.calls.lock().unwrap().push(tiles.len());
        std::thread::sleep(Duration::from_millis(40));
        self.inner.render_tiles(scene, tiles)
    }
    fn solve_lb(
        &self,
        mesh: &Mesh,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut (dyn FnMut(Progress) + Send),
    ) -> Result<LbSpeciesLight, BackendError> {
        self.inner.solve_lb(mesh, settings, lights, progress)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn queued_tiles_of_one_scene_are_rendered_in_one_backend_call_with_the_same_image() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 1).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    let calls = Arc::new(Mutex::new(Vec::new()));
    let backend = Arc::new(RecordingBackend {
        inner: CpuBackend::new(Some(1)).unwrap(),
        calls: Arc::clone(&calls),
    });
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_worker_with_credits(backend, 8).await.unwrap();
    let (status, exr, png) = tokio::time::timeout(Duration::from_secs(120), farm.render(&scene))
        .await
        .expect("render timed out")
        .unwrap();
    assert_eq!(status.progress.as_ref().unwrap().tiles_done, 24);
    assert!(
        exr == ref_exr && png == ref_png,
        "batched tiles changed the image"
    );
    let calls = calls.lock().unwrap().clone();
    assert_eq!(
        calls.iter().sum::<usize>(),
        24,
        "every tile rendered once: {calls:?}"
    );
    assert!(
        calls.iter().any(|&n| n > 1),
        "with 8 tasks in flight some call renders several tiles: {calls:?}"
    );
    assert!(calls.iter().all(|&n| n <= 16), "{calls:?}");
    farm.shutdown().await.unwrap();
}
