//! Tile batches: a worker whose backend asks for batches (as the wgpu backend does) renders the
//! queued tiles of one scene in one backend call, keeps two batches of tasks in flight by default,
//! the image stays byte-identical, a failed batch is retried tile by tile on the same worker
//! without failing its tasks, and a draining worker delivers every tile of the batch it was
//! rendering before it leaves.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use sylva_coordinator::client;
use sylva_coordinator::CoordinatorConfig;
use sylva_proto::v1;
use sylva_tests::backend::TestBackend;
use sylva_tests::{reference_render, tiny_tree_scene, within, Farm};

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn queued_tiles_of_one_scene_are_rendered_in_one_backend_call_with_the_same_image() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 1).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    // 40 ms per call so that the queue fills behind the running batch.
    let (backend, stats) = TestBackend::cpu()
        .unwrap()
        .tile_batch(4)
        .tile_delay(Duration::from_millis(40))
        .build();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_worker_with(backend).await.unwrap();
    let (status, exr, png) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(status.progress.as_ref().unwrap().tiles_done, 24);
    assert!(
        exr == ref_exr && png == ref_png,
        "batched tiles changed the image"
    );
    let calls = stats.render_calls();
    assert_eq!(
        calls.iter().sum::<usize>(),
        24,
        "every tile rendered once: {calls:?}"
    );
    assert!(
        calls.iter().any(|&n| n > 1),
        "with the default 8 credits (twice the batch of 4) some call renders several tiles: {calls:?}"
    );
    assert!(
        calls.iter().all(|&n| n <= 4),
        "no call renders more than the backend's batch of 4: {calls:?}"
    );
    assert!(
        calls.contains(&4),
        "a full batch of 4 reaches the backend: {calls:?}"
    );
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_failed_batch_is_rendered_tile_by_tile_without_failing_its_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 1).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let (backend, stats) = TestBackend::cpu()
        .unwrap()
        .tile_batch(4)
        .tile_delay(Duration::from_millis(40))
        .failing_batches()
        .build();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_worker_with(backend).await.unwrap();
    let (status, exr, _) = within(farm.render(&scene)).await.unwrap();
    let progress = status.progress.as_ref().unwrap();
    assert_eq!(progress.tiles_done, 24);
    assert_eq!(
        progress.failed_attempts, 0,
        "the batch's failure was not reported against its tasks"
    );
    assert!(exr == ref_exr);
    let calls = stats.render_calls();
    assert!(
        calls.iter().any(|&n| n > 1),
        "some batch was attempted: {calls:?}"
    );
    assert_eq!(
        calls.iter().filter(|&&n| n == 1).count(),
        24,
        "every tile rendered alone once: {calls:?}"
    );
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_draining_worker_delivers_every_tile_of_the_batch_it_was_rendering() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 192, 128, 32, 1).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let (draining, stats) = TestBackend::cpu()
        .unwrap()
        .tile_batch(4)
        .tile_delay(Duration::from_millis(300))
        .build();
    farm.add_worker_with(draining).await.unwrap();
    let job = farm.submit(&scene).await.unwrap();
    // Wait until the worker is inside a batch of several tiles (its 8 credits fill the queue).
    within(async {
        while !stats.render_calls().iter().any(|&n| n > 1) {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await;
    let (other, _) = TestBackend::cpu().unwrap().build();
    farm.add_worker_with(other).await.unwrap();
    within(farm.worker(0).drain()).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    let progress = status.progress.unwrap();
    let per_worker = |id: &str| {
        progress
            .tasks_per_worker
            .iter()
            .find(|w| w.worker_id == id)
            .map_or(0, |w| w.tasks_done)
    };
    let rendered = stats.tiles_started();
    assert!(rendered >= 2, "{:?}", stats.render_calls());
    assert_eq!(
        per_worker("worker-1") as usize,
        rendered,
        "the draining worker delivered every tile it rendered ({:?})",
        stats.render_calls()
    );
    assert_eq!(
        progress
            .tasks_per_worker
            .iter()
            .map(|w| w.tasks_done)
            .sum::<u32>(),
        24,
        "no tile missing or counted twice"
    );
    assert!(client::fetch_output(&mut c, &job, "exr").await.unwrap() == ref_exr);
}
