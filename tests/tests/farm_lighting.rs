//! End-to-end tests of species lighting as farm tasks: the coordinator turns each species of an
//! LB-lit scene into an LB task, tiles wait for them, the solved lighting travels as a blob, and
//! a later job with the same solve reuses it. Real gRPC on 127.0.0.1, real workers.

#![allow(clippy::unwrap_used)]

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use sylva_coordinator::client::{self, RenderApi};
use sylva_coordinator::CoordinatorConfig;
use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbSpeciesLight, Progress, SceneLights};
use sylva_core::mesh::Mesh;
use sylva_core::tile::{Tile, TileImage};
use sylva_proto::v1;
use sylva_tests::{reference_render, tiny_tree_scene_lb, Farm};
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::{AdapterInfo, Backend, BackendError, WorkerScene};

const TIMEOUT: Duration = Duration::from_secs(180);

async fn within<T>(f: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(TIMEOUT, f)
        .await
        .expect("test step timed out")
}

/// A CPU backend that counts lighting solves and can be told to fail them after a delay.
struct CountingBackend {
    inner: CpuBackend,
    solves: Arc<AtomicUsize>,
    /// `Some(delay)`: every solve waits this long, then fails.
    fail_after: Option<Duration>,
}

impl CountingBackend {
    fn shared(solves: &Arc<AtomicUsize>, fail_after: Option<Duration>) -> Arc<dyn Backend> {
        Arc::new(Self {
            inner: CpuBackend::new(Some(1)).unwrap(),
            solves: Arc::clone(solves),
            fail_after,
        })
    }
}

impl Backend for CountingBackend {
    fn describe(&self) -> AdapterInfo {
        self.inner.describe()
    }
    fn render_tiles(
        &self,
        scene: &WorkerScene,
        tiles: &[Tile],
    ) -> Result<Vec<TileImage>, BackendError> {
        self.inner.render_tiles(scene, tiles)
    }
    fn solve_lb(
        &self,
        mesh: &Mesh,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut (dyn FnMut(Progress) + Send),
    ) -> Result<LbSpeciesLight, BackendError> {
        self.solves.fetch_add(1, Ordering::SeqCst);
        if let Some(delay) = self.fail_after {
            std::thread::sleep(delay);
            return Err(BackendError::Device("simulated device loss".into()));
        }
        self.inner.solve_lb(mesh, settings, lights, progress)
    }
}

fn progress(status: &v1::JobStatus) -> &v1::Progress {
    status.progress.as_ref().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn species_lighting_is_solved_once_per_farm_and_reused_by_a_later_job() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 64, 48, 16, 16).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    let solves = Arc::new(AtomicUsize::new(0));
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_worker_with(CountingBackend::shared(&solves, None))
        .await
        .unwrap();
    farm.add_worker_with(CountingBackend::shared(&solves, None))
        .await
        .unwrap();

    let (first, exr, png) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(
        progress(&first).lighting_total,
        1,
        "one species, one LB task"
    );
    assert_eq!(progress(&first).lighting_done, 1);
    assert_eq!(
        solves.load(Ordering::SeqCst),
        1,
        "two workers, one solve: the tile workers fetch the solved blob"
    );
    assert!(
        exr == ref_exr,
        "the farm's EXR differs from the direct render"
    );
    assert!(png == ref_png);

    let (second, exr2, png2) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(
        progress(&second).lighting_total,
        0,
        "the second job reuses the stored solve"
    );
    assert_eq!(solves.load(Ordering::SeqCst), 1, "no second solve");
    assert_eq!(progress(&second).tiles_done, 12);
    assert!(exr2 == ref_exr && png2 == ref_png);
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn tiles_wait_for_the_lighting_and_a_failed_solve_is_retried_on_another_worker() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 64, 48, 16, 16).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let broken_solves = Arc::new(AtomicUsize::new(0));
    let good_solves = Arc::new(AtomicUsize::new(0));
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    // Only the failing worker is connected when the job arrives, so it takes the LB task.
    farm.add_worker_with(CountingBackend::shared(
        &broken_solves,
        Some(Duration::from_secs(3)),
    ))
    .await
    .unwrap();
    let job = farm.submit(&scene).await.unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while broken_solves.load(Ordering::SeqCst) == 0 {
        assert!(std::time::Instant::now() < deadline, "no LB task started");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // While the lighting is unsolved no tile may run.
    let mut c = farm.client().await.unwrap();
    let status = c.get_job(&job).await.unwrap();
    assert_eq!(progress(&status).tiles_done, 0);
    assert_eq!(progress(&status).lighting_done, 0);
    farm.add_worker_with(CountingBackend::shared(&good_solves, None))
        .await
        .unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    assert_eq!(broken_solves.load(Ordering::SeqCst), 1);
    assert_eq!(good_solves.load(Ordering::SeqCst), 1);
    assert_eq!(progress(&status).failed_attempts, 1);
    assert_eq!(progress(&status).lighting_done, 1);
    let exr = client::fetch_output(&mut c, &job, "exr").await.unwrap();
    assert!(exr == ref_exr, "the retried solve gives the same image");
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_lighting_solve_failing_everywhere_fails_the_job_naming_the_species() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 32, 32, 16, 16).unwrap();
    let solves = Arc::new(AtomicUsize::new(0));
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_worker_with(CountingBackend::shared(&solves, Some(Duration::ZERO)))
        .await
        .unwrap();
    let job = farm.submit(&scene).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Failed as i32);
    assert!(
        status.error.contains("lighting solve of species \"tiny\"")
            && status.error.contains("simulated device loss"),
        "{}",
        status.error
    );
    assert_eq!(progress(&status).tiles_done, 0);
    // The coordinator keeps serving: an ambient job still renders on the same worker.
    let ambient = sylva_tests::tiny_tree_scene(&dir.path().join("ambient"), 32, 32, 16, 1).unwrap();
    let (status, _, png) = within(farm.render(&ambient)).await.unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32);
    assert!(png.starts_with(b"\x89PNG"));
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_returning_garbage_for_a_lighting_task_fails_that_attempt_with_a_clear_error() {
    use sylva_proto::v1::worker_service_client::WorkerServiceClient;
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 32, 32, 16, 16).unwrap();
    let farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    // A hand-driven worker: hello, one credit, then garbage as the LB task's result.
    let channel = tonic::transport::Endpoint::from_shared(farm.url.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut workers = WorkerServiceClient::new(channel);
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let send = |kind| v1::WorkerMessage { kind: Some(kind) };
    tx.send(send(v1::worker_message::Kind::Hello(v1::Hello {
        name: "rogue".into(),
        capabilities: None,
        protocol_version: sylva_proto::PROTOCOL_VERSION,
    })))
    .await
    .unwrap();
    tx.send(send(v1::worker_message::Kind::Credit(v1::Credit {
        tasks: 1,
    })))
    .await
    .unwrap();
    let mut down = workers
        .connect(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let job = farm.submit(&scene).await.unwrap();
    let assignment = within(async {
        loop {
            match down.message().await.unwrap().unwrap().kind {
                Some(v1::coordinator_message::Kind::Assignment(a)) => break a,
                _ => continue,
            }
        }
    })
    .await;
    let Some(v1::assignment::Task::Lb(lb)) = &assignment.task else {
        panic!("the first task of an LB-lit job is its lighting solve");
    };
    assert_eq!((lb.species_index, lb.species_name.as_str()), (0, "tiny"));
    assert!(assignment.lb_lighting.is_empty());
    let garbage = b"not a lighting blob".to_vec();
    tx.send(send(v1::worker_message::Kind::Result(v1::ResultChunk {
        task_id: assignment.task_id,
        offset_bytes: 0,
        total_size_bytes: garbage.len() as u64,
        data: garbage,
    })))
    .await
    .unwrap();
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Failed as i32);
    assert!(
        status.error.contains("malformed species lighting result"),
        "{}",
        status.error
    );
    // The coordinator keeps serving: nothing was stored as that species' solution, so a new job
    // schedules the solve again.
    let again = farm.submit(&scene).await.unwrap();
    let status = c.get_job(&again).await.unwrap();
    assert_eq!(progress(&status).lighting_total, 1);
    drop(tx);
    farm.shutdown().await.unwrap();
}
