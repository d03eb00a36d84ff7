//! End-to-end tests of progressive rendering (`RenderOptions.progressive`): a job whose tiles
//! render in passes of the canonical sample groups, pass 0 of the whole frame first, comes out
//! byte-identical to the same job in one pass and to a local render; watchers see every tile
//! after every pass; a pass lost to a killed worker, a pass abandoned after its deadline and a
//! coordinator restart in the middle change nothing in the image; cancelling mid-way ends the
//! job; a backend that cannot render sample ranges leaves the passes to one that can. Real gRPC
//! on 127.0.0.1, real CPU workers.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use sylva_coordinator::client::{self, RenderApi as _};
use sylva_coordinator::scheduler::SchedulerConfig;
use sylva_coordinator::CoordinatorConfig;
use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbSpeciesLight, Progress, SceneLights};
use sylva_core::species::SpeciesModel;
use sylva_core::tile::{Tile, TileImage};
use sylva_proto::v1;
use sylva_tests::backend::TestBackend;
use sylva_tests::{reference_render, tiny_tree_scene, within, Farm};
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::{AdapterInfo, Backend, BackendError, WorkerScene};

/// 8 samples per pixel: passes [0,1), [1,2), [2,4), [4,8).
const SPP: u32 = 8;
const PASSES: u32 = 4;

fn progress(status: &v1::JobStatus) -> &v1::Progress {
    status.progress.as_ref().unwrap()
}

/// Uploads and submits the scene at `path` as a progressive job; returns the response.
async fn submit_progressive(farm: &Farm, path: &Path) -> v1::SubmitJobResponse {
    let mut c = farm.client().await.unwrap();
    let blobs = client::read_scene_blobs(path).unwrap();
    client::upload_missing(&mut c, &blobs).await.unwrap();
    c.submit_job(client::submit_request_with(
        &blobs,
        "progressive",
        Some(v1::RenderOptions { progressive: true }),
    ))
    .await
    .unwrap()
}

/// Watches `job` to its end and fetches its EXR and PNG; panics unless it succeeded.
async fn finish_and_fetch(farm: &Farm, job: &str) -> (v1::JobStatus, Vec<u8>, Vec<u8>) {
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    let exr = client::fetch_output(&mut c, job, "exr").await.unwrap();
    let png = client::fetch_output(&mut c, job, "png").await.unwrap();
    (status, exr, png)
}

/// Polls `job` until at least `passes` pass tasks are done; returns that progress.
async fn wait_for_passes(farm: &Farm, job: &str, passes: u32) -> v1::Progress {
    let mut c = farm.client().await.unwrap();
    loop {
        let s = c.get_job(job).await.unwrap();
        let p = s.progress.clone().unwrap_or_default();
        if p.passes_done >= passes || s.state != v1::JobState::Running as i32 {
            return p;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_progressive_job_is_byte_identical_to_one_pass_and_previews_every_tile_after_each_pass() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, SPP).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    // One worker whose first render waits a little, so the watch below is subscribed before any
    // pass is in; one worker runs its tasks in the order they were handed out.
    let (backend, stats) = TestBackend::cpu()
        .unwrap()
        .hanging_first_render(Duration::from_millis(400))
        .build();
    farm.add_worker_with(backend).await.unwrap();

    let submitted = submit_progressive(&farm, &scene).await;
    assert_eq!(submitted.tiles_total, 4);
    assert_eq!(submitted.passes_per_tile, PASSES);
    let mut c = farm.client().await.unwrap();
    let mut events = Vec::new();
    let status = within(client::watch_until_done(
        &mut c,
        &submitted.job_id,
        true,
        |e| events.push(e.clone()),
    ))
    .await
    .unwrap();
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    let p = progress(&status);
    assert_eq!((p.tiles_done, p.tiles_total), (4, 4));
    assert_eq!(
        (p.passes_per_tile, p.passes_done, p.passes_total),
        (PASSES, 16, 16)
    );
    assert_eq!(stats.renders_started(), 16, "one render per pass task");

    // Every tile is previewed after every pass, its samples doubling; the whole frame's first
    // pass comes before any tile's second.
    let previews: Vec<&v1::TilePreview> = events
        .iter()
        .filter_map(|e| match &e.event {
            Some(v1::job_event::Event::Tile(t)) => Some(t),
            _ => None,
        })
        .collect();
    assert_eq!(previews.len(), 16, "4 tiles × 4 passes");
    let first_four: Vec<(u32, u32)> = previews[..4]
        .iter()
        .map(|t| (t.passes_done, t.samples))
        .collect();
    assert_eq!(first_four, vec![(1, 1); 4], "pass 0 of every tile first");
    for tile in previews[..4].iter().map(|t| t.tile.unwrap()) {
        let of_tile: Vec<(u32, u32)> = previews
            .iter()
            .filter(|t| t.tile == Some(tile))
            .map(|t| (t.passes_done, t.samples))
            .collect();
        assert_eq!(of_tile, vec![(1, 1), (2, 2), (3, 4), (4, SPP)], "{tile:?}");
    }
    let coarse = previews
        .iter()
        .find(|t| t.passes_done == 1)
        .map(|t| (t.tile, t.rgb8.clone()))
        .unwrap();
    let fine = previews
        .iter()
        .find(|t| t.tile == coarse.0 && t.passes_done == PASSES)
        .unwrap();
    assert_eq!(coarse.1.len(), 16 * 16 * 3);
    assert_ne!(coarse.1, fine.rgb8, "the preview refines");

    // Byte-identical to the local render and to the same job in one pass.
    let exr = client::fetch_output(&mut c, &submitted.job_id, "exr")
        .await
        .unwrap();
    let png = client::fetch_output(&mut c, &submitted.job_id, "png")
        .await
        .unwrap();
    assert!(
        exr == ref_exr,
        "the progressive EXR differs from the local render"
    );
    assert!(
        png == ref_png,
        "the progressive PNG differs from the local render"
    );
    let (single, single_exr, single_png) = within(farm.render(&scene)).await.unwrap();
    let sp = progress(&single);
    assert_eq!((sp.passes_per_tile, sp.passes_done), (1, 4));
    assert!(single_exr == exr && single_png == png);
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_pass_lost_to_a_killed_worker_is_rendered_again_and_the_image_is_still_identical() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 48, 32, 16, SPP).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let slow = |ms| {
        TestBackend::cpu()
            .unwrap()
            .tile_delay(Duration::from_millis(ms))
            .build()
            .0
    };
    let doomed = farm.add_worker_with(slow(150)).await.unwrap();
    farm.add_worker_with(slow(30)).await.unwrap();
    let submitted = submit_progressive(&farm, &scene).await;
    let before = within(wait_for_passes(&farm, &submitted.job_id, 3)).await;
    assert!(before.passes_done < before.passes_total, "{before:?}");
    // Its leased passes (some of them later passes of tiles whose earlier ones are in) go back.
    farm.worker(doomed).kill();
    let (status, exr, _) = finish_and_fetch(&farm, &submitted.job_id).await;
    let p = progress(&status);
    assert_eq!((p.tiles_done, p.passes_done), (6, 24), "{p:?}");
    assert!(exr == ref_exr, "the image differs after a lost worker");
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_pass_abandoned_after_its_deadline_is_redone_and_the_image_is_still_identical() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, SPP).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let deadline = Duration::from_millis(1500);
    let config = CoordinatorConfig {
        scheduler: SchedulerConfig {
            task_deadline_first: deadline,
            task_deadline_min: deadline,
            retry_backoff: Duration::from_millis(100),
            retry_backoff_max: Duration::from_millis(400),
            ..SchedulerConfig::default()
        },
        ..CoordinatorConfig::default()
    };
    let mut farm = Farm::start(config).await.unwrap();
    // The first pass hangs past its deadline while the worker's heartbeats go on.
    let (hung, _) = TestBackend::cpu()
        .unwrap()
        .hanging_first_render(Duration::from_secs(5))
        .build();
    farm.add_worker_with(hung).await.unwrap();
    farm.add_cpu_worker(1).await.unwrap();
    let submitted = submit_progressive(&farm, &scene).await;
    let (status, exr, _) = finish_and_fetch(&farm, &submitted.job_id).await;
    assert!(
        progress(&status).failed_attempts >= 1,
        "the hung pass was abandoned"
    );
    assert!(exr == ref_exr, "the image differs after an abandoned pass");
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_progressive_job_resumes_after_a_coordinator_restart_with_the_same_image() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(&dir.path().join("scene"), 48, 32, 16, SPP).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    let config = || CoordinatorConfig {
        data_dir: Some(dir.path().join("data")),
        ..CoordinatorConfig::default()
    };
    let mut farm = Farm::start(config()).await.unwrap();
    let (backend, _) = TestBackend::cpu()
        .unwrap()
        .tile_delay(Duration::from_millis(60))
        .build();
    farm.add_worker_with(backend).await.unwrap();
    let submitted = submit_progressive(&farm, &scene).await;
    // Pass 0 of all six tiles and some later passes: every tile is partly folded, in memory.
    let before = within(wait_for_passes(&farm, &submitted.job_id, 8)).await;
    assert!(before.passes_done < before.passes_total, "{before:?}");
    within(farm.restart_coordinator(config())).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let resumed = c.get_job(&submitted.job_id).await.unwrap();
    assert_eq!(
        resumed.state,
        v1::JobState::Running as i32,
        "{}",
        resumed.error
    );
    let p = progress(&resumed);
    assert_eq!(p.passes_per_tile, PASSES, "the job is still progressive");
    assert_eq!(
        p.passes_done,
        p.tiles_done * PASSES,
        "finished tiles are kept, partial ones start again: {p:?}"
    );
    let (status, exr, png) = finish_and_fetch(&farm, &submitted.job_id).await;
    assert_eq!(progress(&status).tiles_done, 6);
    assert!(
        exr == ref_exr && png == ref_png,
        "the resumed image differs"
    );
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cancelling_a_progressive_job_mid_way_ends_it_and_the_farm_renders_on() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, SPP).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let (backend, _) = TestBackend::cpu()
        .unwrap()
        .tile_delay(Duration::from_millis(100))
        .build();
    farm.add_worker_with(backend).await.unwrap();
    let submitted = submit_progressive(&farm, &scene).await;
    let before = within(wait_for_passes(&farm, &submitted.job_id, 2)).await;
    assert!(before.passes_done < before.passes_total, "{before:?}");
    let mut c = farm.client().await.unwrap();
    let cancelled = c.cancel_job(&submitted.job_id).await.unwrap();
    assert_eq!(cancelled.state, v1::JobState::Cancelled as i32);
    let ended = within(client::watch_until_done(
        &mut c,
        &submitted.job_id,
        false,
        |_| {},
    ))
    .await
    .unwrap();
    assert_eq!(ended.state, v1::JobState::Cancelled as i32);
    assert!(progress(&ended).tiles_done < 4);
    // The worker is free for the next job.
    let (status, _, _) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32);
    farm.shutdown().await.unwrap();
}

/// A CPU backend that renders whole tiles only, as a backend without sample ranges does: its
/// `render_tile_samples` is the trait's default, which declines.
struct WholeTilesOnly(CpuBackend);

impl Backend for WholeTilesOnly {
    fn describe(&self) -> AdapterInfo {
        self.0.describe()
    }

    fn render_tiles(
        &self,
        scene: &WorkerScene,
        tiles: &[Tile],
    ) -> Result<Vec<TileImage>, BackendError> {
        self.0.render_tiles(scene, tiles)
    }

    fn solve_lb(
        &self,
        species: &SpeciesModel,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut (dyn FnMut(Progress) + Send),
    ) -> Result<LbSpeciesLight, BackendError> {
        self.0.solve_lb(species, settings, lights, progress)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn passes_a_backend_cannot_render_go_to_one_that_can_and_without_one_the_job_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, SPP).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let whole = Arc::new(WholeTilesOnly(CpuBackend::new(Some(1)).unwrap()));
    farm.add_worker_with(whole).await.unwrap();
    let alone = submit_progressive(&farm, &scene).await;
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(
        &mut c,
        &alone.job_id,
        false,
        |_| {},
    ))
    .await
    .unwrap();
    assert_eq!(status.state, v1::JobState::Failed as i32);
    assert!(
        status.error.contains("no connected worker may run it")
            && status.error.contains("cannot render a sample range"),
        "{}",
        status.error
    );
    // The same worker still renders one-pass jobs, and with a CPU worker beside it the
    // progressive job's passes go there.
    let (one_pass, _, _) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(one_pass.state, v1::JobState::Succeeded as i32);
    farm.add_cpu_worker(1).await.unwrap();
    let submitted = submit_progressive(&farm, &scene).await;
    let (_, exr, _) = finish_and_fetch(&farm, &submitted.job_id).await;
    assert!(exr == ref_exr);
    farm.shutdown().await.unwrap();
}
