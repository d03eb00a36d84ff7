//! End-to-end tests of the farm: a coordinator and workers on 127.0.0.1 with ephemeral ports,
//! driven through the real gRPC clients.

#![allow(clippy::unwrap_used)]

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use sylva_coordinator::client::{self, RenderApi};
use sylva_coordinator::scheduler::SchedulerConfig;
use sylva_coordinator::CoordinatorConfig;
use sylva_proto::digest::BlobDigest;
use sylva_proto::v1;
use sylva_tests::backend::{BackendStats, TestBackend};
use sylva_tests::{reference_render, stream_error, tiny_tree_scene, within, Farm, HandWorker};
use sylva_worker::backend::Backend;

/// A one-thread CPU backend that sleeps `delay_ms` before each tile, so tests can act while
/// tasks are in flight, and its counters.
fn slow(delay_ms: u64) -> (Arc<dyn Backend>, Arc<BackendStats>) {
    TestBackend::cpu()
        .unwrap()
        .tile_delay(Duration::from_millis(delay_ms))
        .build()
}

/// A backend whose every task fails.
fn broken() -> Arc<dyn Backend> {
    TestBackend::cpu().unwrap().broken().build().0
}

fn sum_tasks(status: &v1::JobStatus) -> u32 {
    status
        .progress
        .as_ref()
        .unwrap()
        .tasks_per_worker
        .iter()
        .map(|w| w.tasks_done)
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn one_two_and_four_workers_render_the_direct_image_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 2).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    for n in [1usize, 2, 4] {
        let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
        for _ in 0..n {
            farm.add_cpu_worker(1).await.unwrap();
        }
        let (status, exr, png) = within(farm.render(&scene)).await.unwrap();
        let p = status.progress.as_ref().unwrap();
        assert_eq!((p.tiles_done, p.tiles_total), (24, 24), "{n} workers");
        assert_eq!(
            sum_tasks(&status),
            24,
            "{n} workers: every tile counted once"
        );
        assert!(
            exr == ref_exr,
            "{n} workers: EXR differs from the direct render"
        );
        assert!(
            png == ref_png,
            "{n} workers: PNG differs from the direct render"
        );
        farm.shutdown().await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn worker_killed_mid_job_leaves_the_image_identical_and_no_tile_counted_twice() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 1).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let (victim, victim_started) = slow(150);
    farm.add_worker_with(victim).await.unwrap();
    let (survivor, _) = slow(20);
    farm.add_worker_with(survivor).await.unwrap();
    let job = farm.submit(&scene).await.unwrap();
    // Kill the victim while it is inside a tile.
    within(async {
        while victim_started.renders_started() < 2 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await;
    farm.worker(0).kill();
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
    let p = status.progress.as_ref().unwrap();
    assert_eq!((p.tiles_done, p.tiles_total), (24, 24));
    assert_eq!(sum_tasks(&status), 24, "no tile missing or counted twice");
    let exr = client::fetch_output(&mut c, &job, "exr").await.unwrap();
    assert!(exr == ref_exr, "image differs after a worker was lost");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn worker_whose_tasks_fail_is_blocklisted_and_the_job_completes_on_the_others() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 1).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_worker_with(broken()).await.unwrap();
    let (good, _) = slow(10);
    farm.add_worker_with(good).await.unwrap();
    let (status, exr, _) = within(farm.render(&scene)).await.unwrap();
    let p = status.progress.as_ref().unwrap();
    // Blocklisted at the third failure; one more task may already have been leased to it.
    assert!(
        (3..=4).contains(&p.failed_attempts),
        "failed attempts: {}",
        p.failed_attempts
    );
    assert_eq!(sum_tasks(&status), 24);
    assert!(exr == ref_exr);
    let mut c = farm.client().await.unwrap();
    let workers = c.list_jobs().await.unwrap().workers;
    let broken = workers.iter().find(|w| w.name == "test-worker-0").unwrap();
    assert_eq!(broken.tasks_done, 0);
    assert_eq!(broken.tasks_in_flight, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn task_failing_on_three_workers_fails_the_job_with_its_error() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 32, 1).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    for _ in 0..3 {
        farm.add_worker_with(broken()).await.unwrap();
    }
    let job = farm.submit(&scene).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Failed as i32);
    assert!(
        status.error.contains("simulated device loss"),
        "{}",
        status.error
    );
    assert!(status.error.contains("3 workers"), "{}", status.error);
    let err = c.fetch_result(&job, "png").await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::FailedPrecondition);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cancel_stops_the_job_and_frees_the_workers() {
    let dir = tempfile::tempdir().unwrap();
    let big = tiny_tree_scene(&dir.path().join("big"), 256, 256, 16, 1).unwrap();
    let small = tiny_tree_scene(&dir.path().join("small"), 32, 32, 16, 1).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let (b, started) = slow(50);
    farm.add_worker_with(b).await.unwrap();
    let job = farm.submit(&big).await.unwrap();
    within(async {
        while started.renders_started() < 1 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await;
    let mut c = farm.client().await.unwrap();
    let status = c.cancel_job(&job).await.unwrap();
    assert_eq!(status.state, v1::JobState::Cancelled as i32);
    let done_at_cancel = status.progress.as_ref().unwrap().tiles_done;
    assert!(done_at_cancel < 256);
    // The freed worker renders the next job.
    let (next, _, _) = within(farm.render(&small)).await.unwrap();
    assert_eq!(next.state, v1::JobState::Succeeded as i32);
    let after = c.get_job(&job).await.unwrap();
    assert_eq!(after.state, v1::JobState::Cancelled as i32);
    assert!(
        after.progress.unwrap().tiles_done <= done_at_cancel + 2,
        "at most the tiles in flight were accepted"
    );
    let w = &c.list_jobs().await.unwrap().workers[0];
    assert_eq!(w.tasks_in_flight, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn watchers_see_every_tile_preview_and_a_final_event() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 64, 48, 16, 1).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let (b, _) = slow(5);
    farm.add_worker_with(b).await.unwrap();
    // Submit with no worker credits yet would race; the slow worker gives the watcher time.
    let job = farm.submit(&scene).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let previews = Arc::new(Mutex::new(Vec::new()));
    let seen = Arc::clone(&previews);
    let status = within(client::watch_until_done(&mut c, &job, true, move |e| {
        if let Some(v1::job_event::Event::Tile(t)) = &e.event {
            let tile = t.tile.unwrap();
            assert_eq!(t.rgb8.len(), (tile.width * tile.height * 3) as usize);
            seen.lock().unwrap().push((tile.x0, tile.y0));
        }
    }))
    .await
    .unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32);
    let mut p = previews.lock().unwrap().clone();
    p.sort_unstable();
    p.dedup();
    // Tiles finished before the watch began have no preview; none is duplicated.
    assert!(p.len() == previews.lock().unwrap().len());
    assert!(!p.is_empty() && p.len() <= 12);
    // Watching a finished job yields its final event at once.
    let again = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(again.state, v1::JobState::Succeeded as i32);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn worker_prepares_a_scene_once_and_reuses_it_across_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_cpu_worker(1).await.unwrap();
    let (_, a, _) = within(farm.render(&scene)).await.unwrap();
    let (_, b, _) = within(farm.render(&scene)).await.unwrap();
    assert!(a == b);
    assert_eq!(farm.worker(0).scenes.len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn draining_worker_finishes_its_tasks_then_exits() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 1).unwrap();
    let (ref_exr, _) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let (d, started) = slow(60);
    farm.add_worker_with(d).await.unwrap();
    let (other, _) = slow(10);
    farm.add_worker_with(other).await.unwrap();
    let job = farm.submit(&scene).await.unwrap();
    within(async {
        while started.renders_started() < 1 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await;
    within(farm.worker(0).drain()).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32);
    assert_eq!(sum_tasks(&status), 24);
    let drained = status
        .progress
        .unwrap()
        .tasks_per_worker
        .iter()
        .find(|w| w.worker_id == "worker-1")
        .map(|w| w.tasks_done);
    assert!(
        drained.unwrap_or(0) >= 1,
        "the draining worker delivered the tile it was rendering"
    );
    assert!(client::fetch_output(&mut c, &job, "exr").await.unwrap() == ref_exr);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_requests_get_clear_status_codes_and_the_coordinator_keeps_serving() {
    use sylva_proto::v1::blob_service_client::BlobServiceClient;
    use sylva_proto::v1::worker_service_client::WorkerServiceClient;
    let dir = tempfile::tempdir().unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_cpu_worker(1).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let channel = tonic::transport::Endpoint::from_shared(farm.url.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut blobs = BlobServiceClient::new(channel.clone()).max_encoding_message_size(64 << 20);

    // Unknown job.
    let e = c.get_job("job-999").await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    assert!(e.message().contains("job-999"));
    assert_eq!(
        c.cancel_job("nonsense").await.unwrap_err().code(),
        tonic::Code::NotFound
    );
    assert_eq!(
        c.watch_job("job-7", false).await.unwrap_err().code(),
        tonic::Code::NotFound
    );

    async fn submit_text(
        c: &mut sylva_coordinator::client::GrpcClient,
        text: &str,
    ) -> tonic::Status {
        let d = BlobDigest::of(text.as_bytes());
        sylva_coordinator::client::BlobApi::write(c, d, text.as_bytes().to_vec())
            .await
            .unwrap();
        c.submit_job(v1::SubmitJobRequest {
            scene: Some(d.to_proto()),
            assets: vec![],
            name: String::new(),
            options: None,
        })
        .await
        .unwrap_err()
    }
    // Resolution above the limit.
    let path = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    let good = std::fs::read_to_string(&path).unwrap();
    let huge = good.replace("width = 32", "width = 20000");
    let e = submit_text(&mut c, &huge).await;
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("camera.width"), "{}", e.message());
    // Malformed scene.
    let e = submit_text(&mut c, "this is [not a scene").await;
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("invalid scene"), "{}", e.message());
    // Mesh asset not submitted.
    let e = submit_text(&mut c, &good).await;
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("tiny_tree.obj"), "{}", e.message());
    // Missing blob.
    let absent = BlobDigest::of(b"never uploaded");
    let e = c
        .submit_job(v1::SubmitJobRequest {
            scene: Some(absent.to_proto()),
            assets: vec![],
            name: String::new(),
            options: None,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(
        e.message().contains("not in the blob store"),
        "{}",
        e.message()
    );
    // Malformed digest.
    let e = c
        .submit_job(v1::SubmitJobRequest {
            scene: Some(v1::Digest {
                sha256_hex: "xyz".into(),
                size_bytes: 3,
            }),
            assets: vec![],
            name: String::new(),
            options: None,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    // Wrong digest on write.
    let claimed = BlobDigest::of(b"abc");
    let e = blobs
        .write(tokio_stream::iter(vec![v1::WriteRequest {
            digest: Some(claimed.to_proto()),
            data: b"abd".to_vec(),
        }]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("do not match"), "{}", e.message());
    // Oversized message: one 5 MiB chunk, above the 4 MiB message limit.
    let big = vec![0u8; 5 << 20];
    let e = blobs
        .write(tokio_stream::iter(vec![v1::WriteRequest {
            digest: Some(BlobDigest::of(&big).to_proto()),
            data: big,
        }]))
        .await
        .unwrap_err();
    // The server refuses to decode it: OUT_OF_RANGE, naming the limit.
    assert_eq!(e.code(), tonic::Code::OutOfRange, "{}", e.message());
    assert!(e.message().contains("too large"), "{}", e.message());
    // A worker that speaks before saying hello.
    let mut workers = WorkerServiceClient::new(channel.clone());
    let heartbeat = v1::WorkerMessage {
        kind: Some(v1::worker_message::Kind::Heartbeat(v1::Heartbeat {})),
    };
    let e = workers
        .connect(tokio_stream::iter(vec![heartbeat]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(e.message().contains("hello"), "{}", e.message());
    // A worker that reports a result for a task it was never given.
    let hello = v1::WorkerMessage {
        kind: Some(v1::worker_message::Kind::Hello(v1::Hello {
            name: "rogue".into(),
            capabilities: None,
            protocol_version: sylva_proto::PROTOCOL_VERSION,
            worker_key: String::new(),
        })),
    };
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(hello).await.unwrap();
    let mut down = workers
        .connect(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let welcome = down.message().await.unwrap().unwrap();
    assert!(matches!(
        welcome.kind,
        Some(v1::coordinator_message::Kind::Welcome(_))
    ));
    let bogus = v1::ResultChunk {
        task_id: 1 << 40,
        offset_bytes: 0,
        data: vec![1, 2, 3],
        total_size_bytes: 3,
    };
    tx.send(v1::WorkerMessage {
        kind: Some(v1::worker_message::Kind::Result(bogus)),
    })
    .await
    .unwrap();
    let e = within(stream_error(&mut down)).await;
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(e.message().contains("never leased"), "{}", e.message());
    // Unknown output format and a running/unknown job's result.
    assert_eq!(
        c.fetch_result("job-424242", "png")
            .await
            .unwrap_err()
            .code(),
        tonic::Code::NotFound
    );

    // After all that, the coordinator still renders.
    let (status, _, png) = within(farm.render(&path)).await.unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32);
    assert!(png.starts_with(b"\x89PNG"));
    let e = c.fetch_result(&status.job_id, "tiff").await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
}

fn percentile(sorted: &[Duration], q: f64) -> Duration {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Measures and prints tile throughput; asserts only correctness, never timing.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn tile_throughput_is_measured_for_one_two_and_four_workers() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 192, 128, 16, 2).unwrap();
    for n in [1usize, 2, 4] {
        let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
        let mut stats = Vec::new();
        for _ in 0..n {
            let (b, s) = TestBackend::cpu().unwrap().build();
            farm.add_worker_with(b).await.unwrap();
            stats.push(s);
        }
        let t0 = Instant::now();
        let (status, _, _) = within(farm.render(&scene)).await.unwrap();
        let wall_s = t0.elapsed().as_secs_f64();
        let tiles = status.progress.as_ref().unwrap().tiles_total;
        assert_eq!(sum_tasks(&status), tiles);
        let mut l: Vec<Duration> = stats.iter().flat_map(|s| s.render_times()).collect();
        l.sort();
        println!(
            "throughput: {n} worker(s): {tiles} tiles in {wall_s:.3} s = {:.1} tiles/s; per-tile render p50 {:.2} ms, p99 {:.2} ms",
            f64::from(tiles) / wall_s,
            percentile(&l, 0.5).as_secs_f64() * 1e3,
            percentile(&l, 0.99).as_secs_f64() * 1e3
        );
        farm.shutdown().await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn silent_worker_loses_its_lease_and_its_tiles_go_elsewhere() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    let config = CoordinatorConfig {
        scheduler: SchedulerConfig {
            lease_timeout: Duration::from_millis(400),
            ..SchedulerConfig::default()
        },
        heartbeat_interval: Duration::from_millis(100),
        ..CoordinatorConfig::default()
    };
    let mut farm = Farm::start(config).await.unwrap();
    // A hand-driven worker that takes two tasks and then says nothing more.
    let mut mute = HandWorker::connect(&farm.url, "mute", 2).await.unwrap();
    let job = farm.submit(&scene).await.unwrap();
    for _ in 0..2 {
        within(mute.next_assignment()).await.unwrap();
    }
    farm.add_cpu_worker(1).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32);
    assert_eq!(sum_tasks(&status), 4);
    let e = within(mute.end_status()).await;
    assert_eq!(
        e.map(|e| e.code()),
        Some(tonic::Code::Unavailable),
        "the mute worker's stream was ended"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn scene_that_cannot_be_prepared_fails_the_job_instead_of_hanging() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    // Same scene, but the mesh names a vertex that does not exist.
    std::fs::write(
        dir.path().join("tiny_tree.obj"),
        "v 0 0 0\nv 1 0 0\nf 1 2 99\n",
    )
    .unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_cpu_worker(1).await.unwrap();
    let job = farm.submit(&scene).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Failed as i32);
    assert_eq!(
        status.progress.as_ref().unwrap().failed_attempts,
        1,
        "a mesh that does not parse is fatal: no retries ({})",
        status.error
    );
    assert!(
        status.error.contains("tiny") && status.error.contains("99"),
        "the error names the species and the bad index: {}",
        status.error
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn worker_reconnects_after_the_coordinator_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_cpu_worker(1).await.unwrap();
    within(farm.render(&scene)).await.unwrap();
    farm.restart_coordinator(CoordinatorConfig::default())
        .await
        .unwrap();
    // The new coordinator has never seen this worker nor the scene's blobs.
    within(farm.wait_for_connected(1)).await.unwrap();
    let (status, _, _) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32);
    assert_eq!(sum_tasks(&status), 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn tile_results_larger_than_a_chunk_arrive_in_pieces_and_assemble_identically() {
    let dir = tempfile::tempdir().unwrap();
    // A 256x200 tile encodes to about 2.6 MB: three result chunks of at most 1 MiB.
    let scene = tiny_tree_scene(dir.path(), 300, 200, 256, 1).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_cpu_worker(2).await.unwrap();
    let (status, exr, png) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(status.progress.as_ref().unwrap().tiles_total, 2);
    assert!(exr == ref_exr && png == ref_png);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn lattice_boltzmann_lit_scene_renders_identically_on_two_workers() {
    let dir = tempfile::tempdir().unwrap();
    let scene = sylva_tests::tiny_tree_scene_lb(dir.path(), 64, 48, 16, 16).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    farm.add_cpu_worker(1).await.unwrap();
    farm.add_cpu_worker(1).await.unwrap();
    let (status, exr, png) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(status.progress.as_ref().unwrap().lighting_total, 1);
    assert_eq!(
        sum_tasks(&status),
        12 + 1,
        "12 tiles and one species lighting solve"
    );
    assert!(
        exr == ref_exr,
        "EXR (with its `lb` layer) differs from the direct render"
    );
    assert!(png == ref_png);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_returning_nan_tiles_costs_attempts_not_the_job_and_the_image_is_right() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 64, 32, 16, 1).unwrap();
    let (_, ref_png) = reference_render(&scene).unwrap();
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let (liar, liar_stats) = TestBackend::cpu().unwrap().nan_tiles().build();
    farm.add_worker_with(liar).await.unwrap();
    farm.add_cpu_worker(1).await.unwrap();
    let (status, _, png) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(png, ref_png, "no NaN pixel entered the frame");
    let p = status.progress.as_ref().unwrap();
    assert_eq!(p.tiles_done, p.tiles_total);
    // The lying worker rendered and was refused at least once (it is then blocklisted).
    assert!(
        liar_stats.tiles_started() > 0,
        "the lying worker got no tile"
    );
    assert!(p.failed_attempts > 0, "{p:?}");
    farm.shutdown().await.unwrap();
}
