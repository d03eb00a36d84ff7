//! End-to-end tests of failures that say what they are: a transient failure on the only worker is
//! retried on it after a backoff, a hung render is abandoned after its deadline, a backend that
//! cannot run a task leaves it to one that can (a fatal failure is tested in `farm.rs`), and a
//! lighting blob that no worker can attach is solved again. Real gRPC on 127.0.0.1, real workers;
//! the lying worker is driven by hand over the worker protocol.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use sylva_coordinator::client::{self, RenderApi as _};
use sylva_coordinator::scheduler::SchedulerConfig;
use sylva_coordinator::CoordinatorConfig;
use sylva_proto::v1;
use sylva_tests::backend::TestBackend;
use sylva_tests::{
    reference_render, tiny_tree_scene, tiny_tree_scene_lb, within, Farm, HandWorker,
};

fn progress(status: &v1::JobStatus) -> &v1::Progress {
    status.progress.as_ref().unwrap()
}

/// A coordinator whose retries and deadlines are short enough for a test.
fn quick_config(deadline: Duration) -> CoordinatorConfig {
    CoordinatorConfig {
        scheduler: SchedulerConfig {
            retry_backoff: Duration::from_millis(100),
            retry_backoff_max: Duration::from_millis(400),
            task_deadline_first: deadline,
            task_deadline_min: deadline,
            ..SchedulerConfig::default()
        },
        ..CoordinatorConfig::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn transient_failures_on_the_only_worker_are_retried_on_it_and_the_image_is_right() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(quick_config(Duration::from_secs(60)))
        .await
        .unwrap();
    // Two device losses in a row: the first tile fails twice (max_task_failures is 3).
    let (backend, stats) = TestBackend::cpu().unwrap().failing_first_renders(2).build();
    farm.add_worker_with(backend).await.unwrap();
    let (status, exr, _) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    assert_eq!(progress(&status).failed_attempts, 2);
    assert_eq!(
        stats.renders_started(),
        4 + 2,
        "four tiles and two failed calls"
    );
    assert!(exr == ref_exr, "the retried tiles are the same pixels");
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_render_that_hangs_is_abandoned_after_its_deadline_and_the_image_is_right() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(quick_config(Duration::from_millis(1500)))
        .await
        .unwrap();
    // The only worker's first render hangs (a device wait that does not return) far past the
    // deadline, while its heartbeats go on: only the deadline can take the task back.
    let (backend, stats) = TestBackend::cpu()
        .unwrap()
        .hanging_first_render(Duration::from_secs(6))
        .build();
    farm.add_worker_with(backend).await.unwrap();
    let started = std::time::Instant::now();
    let (status, exr, _) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "the job did not wait for the hung render: {:?}",
        started.elapsed()
    );
    // The hung tile is abandoned; so may be the tile queued behind it on the same worker, whose
    // deadline runs while it waits (it is then cancelled before or just after it starts).
    let abandoned = progress(&status).failed_attempts;
    assert!(
        (1..=2).contains(&abandoned),
        "{abandoned} abandoned attempts"
    );
    let renders = stats.renders_started();
    assert!(
        (5..=6).contains(&renders),
        "four tiles and the hung one again (and perhaps the one behind it): {renders}"
    );
    assert!(exr == ref_exr);
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn tiles_a_backend_cannot_render_go_to_one_that_can_and_without_one_the_job_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    let mut farm = Farm::start(quick_config(Duration::from_secs(60)))
        .await
        .unwrap();
    let (unable, unable_stats) = TestBackend::cpu().unwrap().unsupported_tiles().build();
    farm.add_worker_with(unable).await.unwrap();

    // Alone, the worker that cannot render fails the job at once, saying so.
    let job = farm.submit(&scene).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Failed as i32);
    assert!(
        status.error.contains("no connected worker may run it")
            && status.error.contains("renders no tiles"),
        "{}",
        status.error
    );

    // With a worker that can, every tile goes there, and the other is not blocklisted.
    farm.add_cpu_worker(1).await.unwrap();
    let (status, _, _) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    assert!(unable_stats.renders_started() >= 1);
    let listing = c.list_jobs().await.unwrap();
    let failed: u64 = listing.workers.iter().map(|w| w.tasks_failed).sum();
    assert!(failed >= 2, "each refusal is reported: {failed}");
    farm.shutdown().await.unwrap();
}

/// A well-formed sylva-lb blob for the scene's settings, solved for a lone leaf triangle rather
/// than the scene's tree: it passes every format check, and no worker can attach it.
fn lighting_of_a_triangle(scene_path: &std::path::Path) -> Vec<u8> {
    use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
    use sylva_core::mesh::{Mesh, Surface};
    let scene = sylva_core::scene::Scene::load(scene_path).unwrap();
    let mut mesh = Mesh::default();
    let n = glam::Vec3::Z;
    let a = mesh.push_vertex(glam::Vec3::new(0.0, 0.0, 1.0), n, glam::Vec2::ZERO);
    let b = mesh.push_vertex(glam::Vec3::new(1.0, 0.0, 1.0), n, glam::Vec2::X);
    let c = mesh.push_vertex(glam::Vec3::new(0.0, 1.0, 1.0), n, glam::Vec2::Y);
    mesh.push_triangle([a, b, c], Surface::Leaf);
    let lights = SceneLights::from_scene(&scene);
    let model = sylva_core::species::SpeciesModel {
        name: "triangle".into(),
        mesh,
        bark_texture: sylva_core::texture::Texture::solid([90, 70, 50, 255]),
        leaf_texture: sylva_core::texture::Texture::solid([60, 140, 40, 255]),
        leaf_t_over_r: None,
    };
    let (light, _) = LbSpeciesLight::solve_sky_only(&model, &scene.lighting, &lights).unwrap();
    light.to_bytes()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn lighting_blobs_from_a_lying_worker_are_solved_again_and_the_image_is_right() {
    let dir = tempfile::tempdir().unwrap();
    let farm_config = CoordinatorConfig::default();
    let mut farm = Farm::start(farm_config).await.unwrap();
    for (case, lattice) in [("corrupt", 12), ("solved for another mesh", 16)] {
        let scene = tiny_tree_scene_lb(&dir.path().join(case), 48, 32, 16, lattice).unwrap();
        let (ref_exr, _) = reference_render(&scene).unwrap();
        let mut liar = HandWorker::connect(&farm.url, "liar", 1).await.unwrap();
        let job = farm.submit(&scene).await.unwrap();
        let solve = within(liar.next_assignment()).await.unwrap();
        assert!(
            matches!(solve.task, Some(v1::assignment::Task::Lb(_))),
            "{case}: the lighting solve goes out first"
        );
        let lie = match case {
            "corrupt" => {
                let mut blob = lighting_of_a_triangle(&scene);
                let middle = blob.len() / 2;
                blob[middle] ^= 0xff;
                blob
            }
            _ => lighting_of_a_triangle(&scene),
        };
        liar.answer(solve.task_id, &lie).await.unwrap();
        // An honest worker takes the rest; the liar holds no more credits.
        let honest = farm.add_cpu_worker(1).await.unwrap();
        let mut c = farm.client().await.unwrap();
        let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
            .await
            .unwrap();
        assert_eq!(
            status.state,
            v1::JobState::Succeeded as i32,
            "{case}: {}",
            status.error
        );
        assert_eq!(
            progress(&status).lighting_total,
            if case == "corrupt" { 1 } else { 2 },
            "{case}: a corrupt blob fails its attempt at once; a well-formed wrong one is \
             found by the tile workers and solved again"
        );
        let exr = client::fetch_output(&mut c, &job, "exr").await.unwrap();
        assert!(
            exr == ref_exr,
            "{case}: the image is lit by the right lighting"
        );
        // A later job of the same scene reuses only the honest solve.
        let (again, exr, _) = within(farm.render(&scene)).await.unwrap();
        assert_eq!(progress(&again).lighting_total, 0, "{case}");
        assert!(exr == ref_exr, "{case}");
        drop(liar);
        farm.worker(honest).kill();
    }
    farm.shutdown().await.unwrap();
}
