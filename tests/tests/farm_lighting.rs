//! End-to-end tests of species lighting as farm tasks: the coordinator turns each species of an
//! LB-lit scene into an LB task, tiles wait for them, the solved lighting travels as a blob, and
//! a later job with the same solve reuses it. Real gRPC on 127.0.0.1, real workers.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;
use std::time::Duration;

use sylva_coordinator::client::{self, RenderApi};
use sylva_coordinator::CoordinatorConfig;
use sylva_proto::v1;
use sylva_tests::backend::{BackendStats, TestBackend};
use sylva_tests::{reference_render, tiny_tree_scene_lb, within, Farm, HandWorker};
use sylva_worker::backend::Backend;

/// A one-thread CPU backend whose solves fail after `fail_after` when that is given, and its
/// counters.
fn counting(fail_after: Option<Duration>) -> (Arc<dyn Backend>, Arc<BackendStats>) {
    let backend = TestBackend::cpu().unwrap();
    match fail_after {
        Some(delay) => backend.failing_solves_after(delay),
        None => backend,
    }
    .build()
}

fn progress(status: &v1::JobStatus) -> &v1::Progress {
    status.progress.as_ref().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn species_lighting_is_solved_once_per_farm_and_reused_by_a_later_job() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 64, 48, 16, 16).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let mut stats = Vec::new();
    for _ in 0..2 {
        let (backend, s) = counting(None);
        farm.add_worker_with(backend).await.unwrap();
        stats.push(s);
    }
    let solves = || stats.iter().map(|s| s.solves_started()).sum::<usize>();

    let (first, exr, png) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(
        progress(&first).lighting_total,
        1,
        "one species, one LB task"
    );
    assert_eq!(progress(&first).lighting_done, 1);
    assert_eq!(
        solves(),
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
    assert_eq!(solves(), 1, "no second solve");
    assert_eq!(progress(&second).tiles_done, 12);
    assert!(exr2 == ref_exr && png2 == ref_png);
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn tiles_wait_for_the_lighting_and_a_failed_solve_is_retried_on_another_worker() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 64, 48, 16, 16).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    // Only the failing worker is connected when the job arrives, so it takes the LB task.
    let (broken, broken_stats) = counting(Some(Duration::from_secs(3)));
    farm.add_worker_with(broken).await.unwrap();
    let job = farm.submit(&scene).await.unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while broken_stats.solves_started() == 0 {
        assert!(std::time::Instant::now() < deadline, "no LB task started");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // While the lighting is unsolved no tile may run.
    let mut c = farm.client().await.unwrap();
    let status = c.get_job(&job).await.unwrap();
    assert_eq!(progress(&status).tiles_done, 0);
    assert_eq!(progress(&status).lighting_done, 0);
    let (good, good_stats) = counting(None);
    farm.add_worker_with(good).await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    assert_eq!(broken_stats.solves_started(), 1);
    assert_eq!(good_stats.solves_started(), 1);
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
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let (backend, _) = counting(Some(Duration::ZERO));
    farm.add_worker_with(backend).await.unwrap();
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
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 32, 32, 16, 16).unwrap();
    let farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    // A hand-driven worker: hello, one credit, then garbage as the LB task's result.
    let mut rogue = HandWorker::connect(&farm.url, "rogue", 1).await.unwrap();
    let job = farm.submit(&scene).await.unwrap();
    // As the only worker, it gets the solve back after each failure (after a backoff), until the
    // task has failed `max_task_failures` (3) times.
    for attempt in 0..3 {
        let assignment = within(rogue.next_assignment()).await.unwrap();
        let Some(v1::assignment::Task::Lb(lb)) = &assignment.task else {
            panic!("the first task of an LB-lit job is its lighting solve");
        };
        assert_eq!((lb.species_index, lb.species_name.as_str()), (0, "tiny"));
        assert!(assignment.lb_lighting.is_empty());
        let garbage = format!("not a lighting blob ({attempt})").into_bytes();
        rogue.answer(assignment.task_id, &garbage).await.unwrap();
        rogue.grant(1).await.unwrap();
    }
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Failed as i32);
    assert!(
        status.error.contains("malformed species lighting result")
            && status.error.contains("3 times on its only worker"),
        "{}",
        status.error
    );
    // The coordinator keeps serving: nothing was stored as that species' solution, so a new job
    // schedules the solve again.
    let again = farm.submit(&scene).await.unwrap();
    let status = c.get_job(&again).await.unwrap();
    assert_eq!(progress(&status).lighting_total, 1);
    drop(rogue);
    farm.shutdown().await.unwrap();
}
