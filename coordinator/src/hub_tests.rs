//! Unit tests of the hub without sockets: jobs are submitted as [`JobSpec`]s, workers are plain
//! channels, results are delivered as [`WorkerEvent`]s.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use sylva_core::tile::{Tile, TileImage};
use tokio::sync::mpsc;

use super::*;
use crate::domain::{Assignment, Capabilities, FailureKind, TaskResult, TaskSpec, WorkerCommand};

/// An 8×4 frame in two 4×4 tiles, lit by `lighting` (a `[lighting]` body).
fn scene_toml(lighting: &str) -> String {
    format!(
        r#"
[[species]]
name = "maple"
procedural = {{ preset = "red_maple", seed = 1 }}

[[instances]]
species = "maple"
position = [0.0, 0.0, 0.0]

[camera]
position = [0.0, -10.0, 2.0]
look_at = [0.0, 0.0, 2.0]
width = 8
height = 4

[render]
tile_size = 4

[lighting]
{lighting}
"#
    )
}

fn hub() -> Arc<Hub> {
    Hub::new(CoordinatorConfig::default()).unwrap()
}

fn submit(hub: &Hub, lighting: &str) -> SubmittedJob {
    let scene = hub.blobs().insert(scene_toml(lighting).as_bytes()).unwrap();
    hub.submit(JobSpec {
        name: "test".into(),
        owner: String::new(),
        scene,
        assets: Vec::new(),
        progressive: false,
    })
    .unwrap()
}

fn submit_ambient(hub: &Hub) -> SubmittedJob {
    submit(hub, "model = \"ambient\"")
}

/// A worker as the hub sees it: an id and the receiving end of its downlink.
struct FakeWorker {
    id: WorkerId,
    commands: mpsc::UnboundedReceiver<WorkerCommand>,
}

impl FakeWorker {
    fn connect(hub: &Hub, name: &str) -> Self {
        Self::connect_with_key(hub, name, "")
    }

    /// A worker loop that gives `key` on its connections.
    fn connect_with_key(hub: &Hub, name: &str, key: &str) -> Self {
        let (downlink, commands) = mpsc::unbounded_channel();
        let hello = WorkerHello {
            name: name.into(),
            capabilities: Capabilities {
                backend: "cpu".into(),
                ..Capabilities::default()
            },
            key: key.into(),
        };
        let id = hub.connect_worker(hello, downlink);
        Self { id, commands }
    }

    /// Every command sent so far.
    fn drain(&mut self) -> Vec<WorkerCommand> {
        std::iter::from_fn(|| self.commands.try_recv().ok()).collect()
    }

    /// Every assignment sent so far (other commands are dropped).
    fn assignments(&mut self) -> Vec<Assignment> {
        self.drain()
            .into_iter()
            .filter_map(|c| match c {
                WorkerCommand::Assign(a) => Some(a),
                _ => None,
            })
            .collect()
    }

    fn credit(&self, hub: &Arc<Hub>, tasks: u32) {
        hub.handle(self.id, WorkerEvent::Credit(tasks)).unwrap();
    }
}

fn tile_of(a: &Assignment) -> Tile {
    match a.task {
        TaskSpec::Tile(t) => t,
        ref other => panic!("expected a tile task, got {other:?}"),
    }
}

/// The pixels of `a`'s tile, every pixel `value`, with `rays` rays.
fn pixels(a: &Assignment, value: f32, rays: u64) -> TaskResult {
    let mut image = TileImage::zeroed(tile_of(a));
    image.combined.iter_mut().for_each(|c| *c = [value; 3]);
    image.rays_cast = rays;
    TaskResult::Tile(image)
}

fn finish(hub: &Arc<Hub>, worker: &FakeWorker, attempt: AttemptId, result: TaskResult) {
    hub.handle(worker.id, WorkerEvent::Finished { attempt, result })
        .unwrap();
}

fn fail(hub: &Arc<Hub>, worker: &FakeWorker, attempt: AttemptId, error: &str) {
    fail_as(hub, worker, attempt, FailureKind::Transient, error);
}

fn fail_as(
    hub: &Arc<Hub>,
    worker: &FakeWorker,
    attempt: AttemptId,
    kind: FailureKind,
    error: &str,
) {
    hub.handle(
        worker.id,
        WorkerEvent::Failed {
            attempt,
            kind,
            error: error.into(),
        },
    )
    .unwrap();
}

/// A well-formed sylva-lb blob solved for a lone leaf triangle of edge `edge_m` at height
/// `height_m`, not for the scene's maple: it passes the coordinator's format checks but no worker
/// can attach it to the maple. Other sizes give other blobs.
fn lighting_of_a_triangle(edge_m: f32, height_m: f32) -> Vec<u8> {
    use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
    use sylva_core::mesh::{Mesh, Surface};
    let scene = sylva_core::scene::Scene::from_toml_str(&scene_toml(LB)).unwrap();
    let mut mesh = Mesh::default();
    let n = glam::Vec3::Z;
    let a = mesh.push_vertex(glam::Vec3::new(0.0, 0.0, height_m), n, glam::Vec2::ZERO);
    let b = mesh.push_vertex(glam::Vec3::new(edge_m, 0.0, height_m), n, glam::Vec2::X);
    let c = mesh.push_vertex(glam::Vec3::new(0.0, edge_m, height_m), n, glam::Vec2::Y);
    mesh.push_triangle([a, b, c], Surface::Leaf);
    let model = sylva_core::species::SpeciesModel {
        name: "triangle".into(),
        mesh,
        bark_texture: sylva_core::texture::Texture::solid([90, 70, 50, 255]),
        leaf_texture: sylva_core::texture::Texture::solid([60, 140, 40, 255]),
        leaf_t_over_r: None,
    };
    let lights = SceneLights::from_scene(&scene);
    let (light, _) = LbSpeciesLight::solve_sky_only(&model, &scene.lighting, &lights).unwrap();
    light.to_bytes()
}

/// A well-formed blob solved for another species than the maple.
fn lighting_of_another_species() -> Vec<u8> {
    lighting_of_a_triangle(1.0, 1.0)
}

const LB: &str = "model = \"lb\"\nlattice_size = 16";

#[test]
fn hubs_started_at_once_in_one_process_agree_on_the_job_id_key() {
    // Each on a fresh temporary folder, as the tests' farms start in parallel: none may find
    // that another already handed out ids under a different key.
    let barrier = std::sync::Arc::new(std::sync::Barrier::new(8));
    let starts: Vec<_> = (0..8)
        .map(|_| {
            let barrier = std::sync::Arc::clone(&barrier);
            std::thread::spawn(move || {
                barrier.wait();
                Hub::new(CoordinatorConfig::default()).map(|_| ())
            })
        })
        .collect();
    for start in starts {
        let started = start.join().expect("no panic");
        assert!(started.is_ok(), "{:?}", started.err());
    }
}

#[test]
fn a_submitted_job_is_split_into_tiles_that_go_out_only_against_credits() {
    let hub = hub();
    let job = submit_ambient(&hub);
    assert_eq!((job.tiles_total, job.lighting_tasks), (2, 0));
    let mut w = FakeWorker::connect(&hub, "a");
    assert!(w.drain().is_empty(), "no credits, no assignments");
    w.credit(&hub, 1);
    let a = w.assignments();
    assert_eq!(a.len(), 1);
    assert_eq!(a[0].job, job.job);
    assert_eq!(
        tile_of(&a[0]),
        Tile {
            x0: 0,
            y0: 0,
            width: 4,
            height: 4
        }
    );
    assert!(a[0].lighting.is_empty(), "ambient tiles carry no lighting");
    w.credit(&hub, 5);
    assert_eq!(w.assignments().len(), 1, "only one tile was left");
    let (jobs, workers) = hub.overview();
    assert_eq!(jobs[0].state, JobState::Running);
    assert_eq!(workers[0].tasks_in_flight, 2);
    assert_eq!(workers[0].capabilities.backend, "cpu");
}

#[tokio::test]
async fn finished_tiles_fill_the_frame_and_the_job_succeeds_with_its_outputs() {
    let hub = hub();
    let job = submit_ambient(&hub).job;
    let JobWatch { first, events } = hub.watch(job).unwrap();
    assert!(matches!(first, JobEvent::Progress(ref s) if s.progress.tiles_done == 0));
    let mut events = events.expect("a running job has a subscription");
    let mut w = FakeWorker::connect(&hub, "a");
    w.credit(&hub, 2);
    let a = w.assignments();
    finish(&hub, &w, a[0].attempt, pixels(&a[0], 0.25, 10));
    finish(&hub, &w, a[1].attempt, pixels(&a[1], 0.5, 32));

    let mut previews = Vec::new();
    let finished = loop {
        match tokio::time::timeout(Duration::from_secs(30), events.recv())
            .await
            .expect("the job finishes")
            .unwrap()
        {
            JobEvent::Tile(p) => previews.push(p),
            JobEvent::Progress(_) => {}
            JobEvent::Finished(s) => break s,
        }
    };
    assert_eq!(finished.state, JobState::Succeeded);
    assert_eq!(finished.progress.tiles_done, 2);
    assert_eq!(finished.progress.rays_cast, 42);
    assert_eq!(finished.progress.tasks_per_worker.get(&w.id), Some(&2));
    assert_eq!(previews.len(), 2);
    let scene =
        sylva_core::scene::Scene::from_toml_str(&scene_toml("model = \"ambient\"")).unwrap();
    let r = &scene.render;
    let expected =
        sylva_core::tonemap::to_display_srgb8([0.5; 3], r.exposure_ev, r.tone_mapper).to_vec();
    assert_eq!(previews[1].tile, tile_of(&a[1]));
    assert_eq!(
        previews[1].rgb8()[..3],
        expected[..],
        "the preview is tone-mapped"
    );
    assert_eq!(previews[1].rgb8().len(), 16 * 3);
    let outputs = hub.outputs(job).unwrap();
    assert!(std::fs::read(&outputs.png.path)
        .unwrap()
        .starts_with(b"\x89PNG"));
    assert_eq!(
        std::fs::read(&outputs.exr.path).unwrap().len() as u64,
        outputs.exr.digest.size_bytes
    );
    assert_eq!(hub.job_status(job).unwrap().state, JobState::Succeeded);
}

#[test]
fn a_lost_worker_requeues_its_tasks_for_another_worker() {
    let hub = hub();
    submit_ambient(&hub);
    let mut a = FakeWorker::connect(&hub, "a");
    a.credit(&hub, 2);
    let leased: Vec<Tile> = a.assignments().iter().map(tile_of).collect();
    assert_eq!(leased.len(), 2);
    hub.disconnect_worker(a.id);
    let mut b = FakeWorker::connect(&hub, "b");
    b.credit(&hub, 2);
    let again: Vec<Tile> = b.assignments().iter().map(tile_of).collect();
    assert_eq!(again.len(), 2);
    assert!(leased.iter().all(|t| again.contains(t)));
    let (jobs, workers) = hub.overview();
    assert_eq!(
        jobs[0].progress.failed_attempts, 0,
        "a loss is not a failure"
    );
    assert_eq!(workers.len(), 1);
}

#[test]
fn a_silent_worker_is_closed_and_its_tasks_requeued_when_its_lease_expires() {
    let hub = hub();
    submit_ambient(&hub);
    let mut a = FakeWorker::connect(&hub, "a");
    a.credit(&hub, 2);
    assert_eq!(a.assignments().len(), 2);
    let mut b = FakeWorker::connect(&hub, "b");
    b.credit(&hub, 2);
    assert!(b.assignments().is_empty());
    // b keeps its lease fresh; a stays silent.
    let later = Instant::now() + hub.config().scheduler.lease_timeout * 2;
    hub.lock().sched.heartbeat(b.id, later);
    hub.expire(later);
    assert!(!hub.is_connected(a.id));
    let closed = a.drain();
    assert!(matches!(
        closed.as_slice(),
        [WorkerCommand::Close(CoordinatorError::Unavailable(_))]
    ));
    assert_eq!(b.assignments().len(), 2);
}

#[test]
fn a_cancelled_job_stops_and_its_leases_are_cancelled_on_their_worker() {
    let hub = hub();
    let job = submit_ambient(&hub).job;
    let mut w = FakeWorker::connect(&hub, "a");
    w.credit(&hub, 1);
    let a = w.assignments();
    let status = hub.cancel(job).unwrap();
    assert_eq!(status.state, JobState::Cancelled);
    match w.drain().as_slice() {
        [WorkerCommand::Cancel(attempts)] => assert_eq!(attempts, &vec![a[0].attempt]),
        other => panic!("expected one cancel, got {other:?}"),
    }
    // A late result of the cancelled attempt is dropped quietly.
    finish(&hub, &w, a[0].attempt, pixels(&a[0], 1.0, 1));
    w.credit(&hub, 4);
    assert!(w.drain().is_empty(), "nothing more goes out");
    let status = hub.job_status(job).unwrap();
    assert_eq!(status.state, JobState::Cancelled);
    assert_eq!(status.progress.tiles_done, 0);
    assert!(matches!(
        hub.outputs(job),
        Err(CoordinatorError::NotReady(m)) if m.contains("cancelled")
    ));
    assert_eq!(hub.cancel(job).unwrap().state, JobState::Cancelled);
}

#[test]
fn pixels_for_another_tile_are_a_failed_attempt_retried_on_another_worker() {
    let hub = hub();
    let job = submit_ambient(&hub).job;
    let mut a = FakeWorker::connect(&hub, "a");
    // Connected before the failure, so that the tile has a worker left to retry on.
    let mut b = FakeWorker::connect(&hub, "b");
    a.credit(&hub, 1);
    let first = a.assignments().remove(0);
    let wrong = TileImage::zeroed(Tile {
        x0: 4,
        y0: 0,
        width: 4,
        height: 4,
    });
    finish(&hub, &a, first.attempt, TaskResult::Tile(wrong));
    let status = hub.job_status(job).unwrap();
    assert_eq!(status.progress.failed_attempts, 1);
    assert_eq!(status.progress.tiles_done, 0);
    a.credit(&hub, 1);
    let next = a.assignments();
    assert!(
        next.iter().all(|n| tile_of(n) != tile_of(&first)),
        "a task is never retried on a worker it failed on"
    );
    b.credit(&hub, 1);
    assert_eq!(tile_of(&b.assignments()[0]), tile_of(&first));
}

#[test]
fn nan_or_negative_pixels_are_a_failed_attempt_retried_on_another_worker() {
    for (layer, bad) in [
        ("combined", f32::NAN),
        ("direct", -1.0),
        ("ambient", f32::INFINITY),
    ] {
        let hub = hub();
        let job = submit_ambient(&hub).job;
        let mut a = FakeWorker::connect(&hub, "a");
        let mut b = FakeWorker::connect(&hub, "b");
        a.credit(&hub, 1);
        let first = a.assignments().remove(0);
        let mut image = TileImage::zeroed(tile_of(&first));
        let pixel = match layer {
            "combined" => &mut image.combined[3],
            "direct" => &mut image.direct[3],
            _ => &mut image.ambient[3],
        };
        pixel[1] = bad;
        finish(&hub, &a, first.attempt, TaskResult::Tile(image));
        let status = hub.job_status(job).unwrap();
        assert_eq!(status.progress.failed_attempts, 1, "{layer}");
        assert_eq!(
            status.progress.tiles_done, 0,
            "{layer}: nothing entered the frame"
        );
        assert_eq!(status.state, JobState::Running, "{layer}: the job goes on");
        b.credit(&hub, 1);
        assert_eq!(tile_of(&b.assignments()[0]), tile_of(&first), "{layer}");
    }
}

#[test]
fn a_tile_failing_on_three_workers_fails_its_job_with_the_last_error() {
    let hub = hub();
    let job = submit_ambient(&hub).job;
    let mut workers: Vec<FakeWorker> = (0..3)
        .map(|i| FakeWorker::connect(&hub, &format!("w{i}")))
        .collect();
    let mut failing = None;
    for w in &mut workers {
        w.credit(&hub, 1);
        let a = w.assignments();
        let a = a
            .iter()
            .find(|a| failing.is_none_or(|t| tile_of(a) == t))
            .expect("the failing tile goes to the next worker");
        failing = Some(tile_of(a));
        fail(&hub, w, a.attempt, "out of memory");
    }
    let status = hub.job_status(job).unwrap();
    match status.state {
        JobState::Failed(e) => {
            assert!(e.contains("tile 0"), "{e}");
            assert!(e.contains("out of memory"), "{e}");
        }
        other => panic!("expected a failed job, got {other:?}"),
    }
    assert_eq!(status.progress.failed_attempts, 3);
    let failed = hub.overview().1.iter().map(|w| w.tasks_failed).sum::<u64>();
    assert_eq!(failed, 3);
}

#[test]
fn lighting_solves_go_out_before_tiles_and_a_malformed_solve_is_retried() {
    let hub = hub();
    let job = submit(&hub, LB);
    assert_eq!((job.tiles_total, job.lighting_tasks), (2, 1));
    let mut a = FakeWorker::connect(&hub, "a");
    let mut b = FakeWorker::connect(&hub, "b");
    a.credit(&hub, 4);
    let sent = a.assignments();
    assert_eq!(sent.len(), 1, "tiles wait for the species lighting");
    assert_eq!(
        sent[0].task,
        TaskSpec::Lighting {
            species_index: 0,
            species_name: "maple".into()
        }
    );
    finish(
        &hub,
        &a,
        sent[0].attempt,
        TaskResult::Lighting(b"junk".to_vec()),
    );
    let status = hub.job_status(job.job).unwrap();
    assert_eq!(status.progress.failed_attempts, 1);
    assert_eq!(status.progress.lighting_done, 0);
    assert!(
        a.assignments().is_empty(),
        "not retried on the worker it failed on while another may take it"
    );
    b.credit(&hub, 1);
    assert!(matches!(
        b.assignments()[..],
        [Assignment {
            task: TaskSpec::Lighting { .. },
            ..
        }]
    ));
}

#[test]
fn a_report_about_an_attempt_never_leased_to_the_worker_is_a_protocol_error() {
    let hub = hub();
    submit_ambient(&hub);
    let mut a = FakeWorker::connect(&hub, "a");
    let b = FakeWorker::connect(&hub, "b");
    a.credit(&hub, 1);
    let leased = a.assignments().remove(0);
    let stolen = WorkerEvent::Finished {
        attempt: leased.attempt,
        result: pixels(&leased, 0.0, 0),
    };
    assert!(matches!(
        hub.handle(b.id, stolen),
        Err(CoordinatorError::Protocol(_))
    ));
    assert!(matches!(
        hub.leased_task(b.id, 999),
        Err(CoordinatorError::Protocol(_))
    ));
    assert_eq!(
        hub.leased_task(a.id, leased.attempt).unwrap(),
        Some(TaskKind::Tile(tile_of(&leased)))
    );
}

#[test]
fn a_submission_with_a_missing_scene_or_mesh_asset_is_rejected() {
    let hub = hub();
    let missing = hub.submit(JobSpec {
        name: String::new(),
        owner: String::new(),
        scene: sylva_proto::digest::BlobDigest::of(b"never uploaded"),
        assets: Vec::new(),
        progressive: false,
    });
    assert!(matches!(
        missing,
        Err(CoordinatorError::MissingBlob { ref what, .. }) if what == "scene"
    ));
    let with_mesh = scene_toml("model = \"ambient\"").replace(
        "procedural = { preset = \"red_maple\", seed = 1 }",
        "mesh = \"tree.obj\"",
    );
    let scene = hub.blobs().insert(with_mesh.as_bytes()).unwrap();
    let e = hub
        .submit(JobSpec {
            name: String::new(),
            owner: String::new(),
            scene,
            assets: Vec::new(),
            progressive: false,
        })
        .unwrap_err();
    assert!(matches!(e, CoordinatorError::InvalidArgument(ref m) if m.contains("tree.obj")));
    assert!(hub.overview().0.is_empty());
}

/// Submits an ambient-lit `width × height` frame in tiles of `tile` pixels as `owner`.
fn submit_sized(
    hub: &Hub,
    owner: &str,
    width: u32,
    height: u32,
    tile: u32,
) -> Result<SubmittedJob, CoordinatorError> {
    let text = scene_toml("model = \"ambient\"")
        .replace("width = 8", &format!("width = {width}"))
        .replace("height = 4", &format!("height = {height}"))
        .replace("tile_size = 4", &format!("tile_size = {tile}"));
    let scene = hub.blobs().insert(text.as_bytes()).unwrap();
    hub.submit(JobSpec {
        name: String::new(),
        owner: owner.into(),
        scene,
        assets: Vec::new(),
        progressive: false,
    })
}

/// Whether job `id`'s frame is assembled on disk, and the folder of its files.
fn frame_of(hub: &Hub, id: JobId) -> (bool, std::path::PathBuf) {
    let ledger = hub.lock();
    let job = ledger.jobs.get(id).unwrap();
    (job.frame_on_disk(), job.files_dir().to_path_buf())
}

#[test]
fn oversized_frames_and_task_counts_are_refused_before_allocation_naming_the_limit() {
    let hub = Hub::new(CoordinatorConfig {
        admission: crate::config::AdmissionLimits {
            max_frame_pixels: 1_000_000,
            max_tasks_per_job: 10_000,
            ..Default::default()
        },
        ..CoordinatorConfig::default()
    })
    .unwrap();
    let frame = submit_sized(&hub, "", 2000, 501, 256).unwrap_err();
    assert!(matches!(frame, CoordinatorError::TooLarge(_)), "{frame}");
    assert!(frame.to_string().contains("max_frame_pixels"), "{frame}");
    let tasks = submit_sized(&hub, "", 1000, 1000, 4).unwrap_err();
    assert!(tasks.to_string().contains("tasks per job"), "{tasks}");
    let tiny = submit_sized(&hub, "", 64, 64, 1).unwrap_err();
    assert!(tiny.to_string().contains("minimum tile size"), "{tiny}");
    assert_eq!(
        tonic::Status::from(frame).code(),
        tonic::Code::ResourceExhausted
    );
    // Nothing was kept of the refused jobs; a reasonable one goes on.
    assert!(hub.overview().0.is_empty());
    submit_sized(&hub, "", 64, 64, 16).unwrap();
    // A one-tile frame may have any tile size.
    submit_sized(&hub, "", 2, 2, 2).unwrap();
}

#[test]
fn a_16k_frame_beyond_the_memory_budget_is_admitted_on_disk_and_its_scratch_goes_when_cancelled() {
    let hub = hub();
    // 16384² takes about 16.3 GiB as a framebuffer, above the default 4 GiB per job.
    let job = submit_sized(&hub, "", 16_384, 16_384, 256).unwrap().job;
    let (on_disk, dir) = frame_of(&hub, job);
    assert!(on_disk);
    let scratch = dir.join("frame.scratch");
    assert_eq!(
        std::fs::metadata(&scratch).unwrap().len(),
        16_384 * 16_384 * 64,
        "a sparse scratch file of the frame's size"
    );
    hub.cancel(job).unwrap();
    assert!(!scratch.exists() && !dir.exists());
}

#[test]
fn running_jobs_share_a_memory_budget_beyond_which_frames_go_to_disk_within_a_disk_budget() {
    use crate::frame_store::{disk_bytes_for, Placement};
    let fb = sylva_core::output::Framebuffer::bytes_for(100, 100);
    let hub = Hub::new(CoordinatorConfig {
        admission: crate::config::AdmissionLimits {
            max_framebuffer_bytes: 3 * fb,
            // Three frames' outputs and one frame on disk.
            max_frame_disk_bytes: 3 * disk_bytes_for(Placement::Memory, 100, 100, 1)
                + disk_bytes_for(Placement::Disk, 100, 100, 1),
            max_running_jobs_per_owner: 2,
            ..Default::default()
        },
        ..CoordinatorConfig::default()
    })
    .unwrap();
    submit_sized(&hub, "alice", 100, 100, 50).unwrap();
    submit_sized(&hub, "alice", 100, 100, 50).unwrap();
    let e = submit_sized(&hub, "alice", 10, 10, 10).unwrap_err();
    assert!(
        e.to_string().contains("2 jobs of \"alice\" are running"),
        "{e}"
    );
    let bob = submit_sized(&hub, "bob", 100, 100, 50).unwrap();
    assert!(!frame_of(&hub, bob.job).0, "three frames fit in memory");
    // The memory budget is full: the next frame is assembled on disk...
    let carol = submit_sized(&hub, "carol", 100, 100, 50).unwrap();
    assert!(frame_of(&hub, carol.job).0);
    // ... and the one after fits neither.
    let e = submit_sized(&hub, "dave", 100, 100, 50).unwrap_err();
    assert!(matches!(e, CoordinatorError::TooLarge(_)), "{e}");
    assert!(e.to_string().contains("max_frame_disk_bytes"), "{e}");
    // A job that ends frees its share.
    hub.cancel(bob.job).unwrap();
    let dave = submit_sized(&hub, "dave", 100, 100, 50).unwrap();
    assert!(!frame_of(&hub, dave.job).0, "memory was freed first");
}

/// Runs the ambient 8×4 job of [`scene_toml`] to its end on a fake worker; returns its id.
async fn run_to_end(hub: &Arc<Hub>) -> JobId {
    let job = submit_ambient(hub).job;
    let mut events = hub.watch(job).unwrap().events.unwrap();
    let mut w = FakeWorker::connect(hub, "w");
    w.credit(hub, 2);
    for (i, a) in w.assignments().iter().enumerate() {
        finish(hub, &w, a.attempt, pixels(a, 0.25 * (i + 1) as f32, 1));
    }
    loop {
        let event = tokio::time::timeout(Duration::from_secs(30), events.recv())
            .await
            .expect("the job finishes")
            .unwrap();
        if let JobEvent::Finished(s) = event {
            assert_eq!(s.state, JobState::Succeeded);
            return job;
        }
    }
}

#[tokio::test]
async fn a_frame_on_disk_has_the_outputs_of_the_same_frame_in_memory() {
    let memory = hub();
    let disk = Hub::new(CoordinatorConfig {
        admission: crate::config::AdmissionLimits {
            max_job_framebuffer_bytes: 1,
            ..Default::default()
        },
        ..CoordinatorConfig::default()
    })
    .unwrap();
    let (in_memory, on_disk) = (run_to_end(&memory).await, run_to_end(&disk).await);
    let read = |hub: &Hub, job| {
        let o = hub.outputs(job).unwrap();
        (
            std::fs::read(o.exr.path).unwrap(),
            std::fs::read(o.png.path).unwrap(),
        )
    };
    let (exr, png) = read(&disk, on_disk);
    assert!(exr.starts_with(&[0x76, 0x2f, 0x31, 0x01]), "an EXR");
    assert!((exr, png) == read(&memory, in_memory));
}

#[tokio::test]
async fn ended_jobs_outputs_are_forgotten_oldest_first_to_make_room_on_disk() {
    use crate::frame_store::{disk_bytes_for, Placement};
    // What the outputs of the 8×4 job take (every run writes the same files).
    let probe = hub();
    let job = run_to_end(&probe).await;
    let outputs_bytes = probe.outputs(job).unwrap().size_bytes();
    // Room for two running 8×4 jobs and one finished job's outputs.
    let bound = disk_bytes_for(Placement::Memory, 8, 4, 1);
    let hub = Hub::new(CoordinatorConfig {
        admission: crate::config::AdmissionLimits {
            max_frame_disk_bytes: 2 * bound + outputs_bytes,
            ..Default::default()
        },
        ..CoordinatorConfig::default()
    })
    .unwrap();
    let first = run_to_end(&hub).await;
    let second = run_to_end(&hub).await;
    let first_dir = frame_of(&hub, first).1;
    assert!(first_dir.join("image.exr").exists());
    // The first running job fits beside both finished ones; the second only beside one: the
    // oldest finished job is forgotten, with its files.
    submit_ambient(&hub);
    assert_eq!(hub.job_status(first).unwrap().state, JobState::Succeeded);
    submit_ambient(&hub);
    assert!(matches!(
        hub.job_status(first),
        Err(CoordinatorError::UnknownJob(_))
    ));
    assert!(!first_dir.exists(), "its files went with it");
    assert_eq!(hub.job_status(second).unwrap().state, JobState::Succeeded);
    // Running jobs are never forgotten for room: a third does not fit.
    let e = submit_ambient_err(&hub);
    assert!(e.to_string().contains("max_frame_disk_bytes"), "{e}");
    assert_eq!(hub.job_status(second).unwrap().state, JobState::Succeeded);
}

/// [`submit_ambient`], expecting a refusal.
fn submit_ambient_err(hub: &Hub) -> CoordinatorError {
    let scene = hub
        .blobs()
        .insert(scene_toml("model = \"ambient\"").as_bytes())
        .unwrap();
    hub.submit(JobSpec {
        name: String::new(),
        owner: String::new(),
        scene,
        assets: Vec::new(),
        progressive: false,
    })
    .unwrap_err()
}

#[test]
fn a_running_jobs_blobs_are_pinned_until_it_ends() {
    let hub = hub();
    let scene_text = scene_toml("model = \"ambient\"");
    let job = submit_ambient(&hub).job;
    let scene = sylva_proto::digest::BlobDigest::of(scene_text.as_bytes());
    assert!(hub.blobs().is_pinned(&scene));
    hub.cancel(job).unwrap();
    assert!(!hub.blobs().is_pinned(&scene));
    assert!(hub.blobs().contains(&scene), "unpinned, not removed");
}

#[tokio::test]
async fn an_attempt_past_its_deadline_is_cancelled_on_its_worker_and_retried_elsewhere() {
    let mut config = CoordinatorConfig::default();
    config.scheduler.task_deadline_first = Duration::from_millis(50);
    let hub = Hub::new(config).unwrap();
    let job = submit_ambient(&hub).job;
    let mut hung = FakeWorker::connect(&hub, "hung");
    let mut honest = FakeWorker::connect(&hub, "honest");
    hung.credit(&hub, 1);
    let stuck = hung.assignments().remove(0);
    assert_eq!(stuck.deadline, Duration::from_millis(50));
    // The hung worker keeps heartbeating: only the deadline can take the task back.
    hub.handle(hung.id, WorkerEvent::Heartbeat).unwrap();
    hub.expire(Instant::now());
    assert!(
        hung.drain().is_empty(),
        "within its deadline nothing happens"
    );
    std::thread::sleep(Duration::from_millis(60));
    hub.expire(Instant::now());
    let cancelled: Vec<_> = hung
        .drain()
        .into_iter()
        .filter_map(|c| match c {
            WorkerCommand::Cancel(ids) => Some(ids),
            _ => None,
        })
        .collect();
    assert_eq!(cancelled, vec![vec![stuck.attempt]]);
    honest.credit(&hub, 2);
    let retried = honest.assignments();
    assert!(
        retried.iter().any(|a| tile_of(a) == tile_of(&stuck)),
        "the abandoned tile goes to the other worker"
    );
    for a in &retried {
        finish(&hub, &honest, a.attempt, pixels(a, 0.5, 1));
    }
    let status = hub.job_status(job).unwrap();
    assert_eq!(status.progress.failed_attempts, 1);
    assert_eq!(status.progress.tiles_done, 2);
    // The hung worker's late result is stale: dropped, not counted twice.
    finish(&hub, &hung, stuck.attempt, pixels(&stuck, 9.0, 1));
    assert_eq!(hub.job_status(job).unwrap().progress.tiles_done, 2);
}

#[test]
fn a_fatal_failure_fails_the_job_at_once_naming_the_task() {
    let hub = hub();
    let job = submit_ambient(&hub).job;
    let mut a = FakeWorker::connect(&hub, "a");
    let _idle = FakeWorker::connect(&hub, "b");
    a.credit(&hub, 1);
    let t = a.assignments().remove(0);
    fail_as(
        &hub,
        &a,
        t.attempt,
        FailureKind::Fatal,
        "mesh line 3: bad face",
    );
    match hub.job_status(job).unwrap().state {
        JobState::Failed(e) => {
            assert!(
                e.contains("tile 0") && e.contains("mesh line 3: bad face"),
                "{e}"
            );
        }
        other => panic!("expected a failed job, got {other:?}"),
    }
}

#[tokio::test]
async fn a_transient_failure_on_the_only_worker_is_retried_on_it_after_the_backoff() {
    let mut config = CoordinatorConfig::default();
    config.scheduler.retry_backoff = Duration::from_millis(30);
    let hub = Hub::new(config).unwrap();
    let job = submit_ambient(&hub).job;
    let mut only = FakeWorker::connect(&hub, "only");
    only.credit(&hub, 1);
    let first = only.assignments().remove(0);
    fail(&hub, &only, first.attempt, "device lost");
    only.credit(&hub, 1);
    let next = only.assignments();
    assert!(
        next.iter().all(|a| tile_of(a) != tile_of(&first)),
        "not before the backoff"
    );
    for a in &next {
        finish(&hub, &only, a.attempt, pixels(a, 0.5, 1));
    }
    std::thread::sleep(Duration::from_millis(40));
    hub.expire(Instant::now());
    only.credit(&hub, 1);
    let again = only.assignments();
    assert_eq!(again.len(), 1);
    assert_eq!(
        tile_of(&again[0]),
        tile_of(&first),
        "retried on the same worker"
    );
    finish(&hub, &only, again[0].attempt, pixels(&again[0], 0.5, 1));
    assert_eq!(hub.job_status(job).unwrap().progress.tiles_done, 2);
}

#[tokio::test]
async fn lighting_no_worker_can_attach_is_forgotten_and_solved_again_before_the_tiles() {
    let hub = hub();
    let job = submit(&hub, LB).job;
    let mut a = FakeWorker::connect(&hub, "a");
    a.credit(&hub, 1);
    let solve = a.assignments().remove(0);
    // A well-formed blob, solved for another mesh: accepted, then unusable on every worker.
    let wrong = lighting_of_another_species();
    finish(&hub, &a, solve.attempt, TaskResult::Lighting(wrong.clone()));
    a.credit(&hub, 2);
    let tiles = a.assignments();
    assert_eq!(tiles.len(), 2);
    let wrong_digest = tiles[0].lighting[0];
    fail_as(
        &hub,
        &a,
        tiles[0].attempt,
        FailureKind::LightingUnusable { species: 0 },
        "species \"maple\": LB result was solved for another species",
    );
    // A later job of the same scene must not reuse the unusable solution.
    let second = submit(&hub, LB);
    assert_eq!(second.lighting_tasks, 1, "the bad solution was forgotten");
    let status = hub.job_status(job).unwrap();
    assert_eq!(
        status.progress.failed_attempts, 0,
        "not the reporter's fault"
    );
    assert_eq!(
        status.progress.lighting_total, 2,
        "a second solve of the maple"
    );
    // The other tile still holds the old lighting; it fails the same way.
    fail_as(
        &hub,
        &a,
        tiles[1].attempt,
        FailureKind::LightingUnusable { species: 0 },
        "unusable",
    );
    a.credit(&hub, 4);
    let next = a.assignments();
    assert!(
        next.iter().all(|x| matches!(
            x.task,
            TaskSpec::Lighting {
                species_index: 0,
                ..
            }
        )),
        "only lighting solves go out until the maple is lit again: {next:?}"
    );
    let redo = next
        .iter()
        .find(|x| x.job == job)
        .expect("the job's redo")
        .clone();
    let good = lighting_of_another_species_but_distinct();
    finish(&hub, &a, redo.attempt, TaskResult::Lighting(good.clone()));
    a.credit(&hub, 2);
    let tiles: Vec<_> = a
        .assignments()
        .into_iter()
        .filter(|x| x.job == job)
        .collect();
    assert_eq!(tiles.len(), 2, "both tiles go out again");
    for t in &tiles {
        assert_ne!(t.lighting[0], wrong_digest, "with the new lighting");
        finish(&hub, &a, t.attempt, pixels(t, 0.5, 1));
    }
    let status = hub.job_status(job).unwrap();
    assert_eq!(status.progress.tiles_done, 2);
    assert_eq!(status.progress.lighting_done, 2);
}

/// Another well-formed blob than [`lighting_of_another_species`] (a larger triangle, higher).
fn lighting_of_another_species_but_distinct() -> Vec<u8> {
    lighting_of_a_triangle(2.0, 2.0)
}

#[test]
fn a_species_solved_again_too_often_in_one_job_is_an_ordinary_failure_of_the_reporter() {
    let hub = hub();
    let job = submit(&hub, LB).job;
    let mut a = FakeWorker::connect(&hub, "a");
    let mut b = FakeWorker::connect(&hub, "b");
    let blob = lighting_of_another_species();
    for round in 0..=crate::jobs::MAX_LIGHTING_REDOS {
        a.credit(&hub, 1);
        let solve = a.assignments().remove(0);
        assert!(
            matches!(solve.task, TaskSpec::Lighting { .. }),
            "round {round}"
        );
        finish(&hub, &a, solve.attempt, TaskResult::Lighting(blob.clone()));
        b.credit(&hub, 1);
        let tile = b.assignments().remove(0);
        fail_as(
            &hub,
            &b,
            tile.attempt,
            FailureKind::LightingUnusable { species: 0 },
            "unusable",
        );
    }
    let status = hub.job_status(job).unwrap();
    assert_eq!(
        status.progress.lighting_total,
        1 + crate::jobs::MAX_LIGHTING_REDOS,
        "no solve beyond the limit"
    );
    assert_eq!(
        status.progress.failed_attempts, 1,
        "the last report counts against b"
    );
}

#[test]
fn a_second_hub_on_a_data_folder_in_use_is_refused_and_leaves_the_first_ones_jobs_alone() {
    let temp = tempfile::tempdir().unwrap();
    let data_dir = temp.path().join("data");
    let on = |dir: &std::path::Path| {
        Hub::new(CoordinatorConfig {
            data_dir: Some(dir.to_path_buf()),
            ..CoordinatorConfig::default()
        })
    };
    let first = on(&data_dir).unwrap();
    let job = submit_sized(&first, "", 8, 4, 4).unwrap().job;
    let (_, job_dir) = frame_of(&first, job);
    assert!(job_dir.exists());

    let e = match on(&data_dir) {
        Ok(_) => panic!("a second hub started on a folder in use"),
        Err(e) => e,
    };
    assert!(matches!(e, CoordinatorError::DataDirInUse { .. }), "{e:?}");
    let message = e.to_string();
    assert!(
        message.contains(&data_dir.display().to_string()) && message.contains("in use"),
        "{message}"
    );
    // The refused hub emptied nothing: the first one's job folder and job are still there.
    assert!(job_dir.exists(), "the refused hub emptied frames/");
    assert_eq!(first.overview().0.len(), 1);

    drop(first);
    let second = on(&data_dir).expect("the folder is free once the first hub is dropped");
    assert!(
        job_dir.exists(),
        "the new hub resumes the job in its folder"
    );
    assert_eq!(second.job_status(job).unwrap().state, JobState::Running);
    submit_sized(&second, "", 8, 4, 4).unwrap();
}

/// A hub on data folder `dir` with `config`'s other settings.
fn hub_on(dir: &std::path::Path, config: CoordinatorConfig) -> Arc<Hub> {
    Hub::new(CoordinatorConfig {
        data_dir: Some(dir.to_path_buf()),
        ..config
    })
    .unwrap()
}

/// Pixels that depend on where the tile is, so a tile in the wrong place would show.
fn placed_pixels(a: &Assignment) -> TaskResult {
    let t = tile_of(a);
    let mut image = TileImage::zeroed(t);
    for (i, c) in image.combined.iter_mut().enumerate() {
        *c = [t.x0 as f32 * 0.01, t.y0 as f32 * 0.02, i as f32 * 0.001];
    }
    image.rays_cast = 3;
    TaskResult::Tile(image)
}

/// Drops `hub` once nothing else holds it (the thread that encoded a job's outputs lets go of it
/// just after the job ends), so that its data folder is free for the next hub.
async fn stop(hub: Arc<Hub>) {
    for _ in 0..3000 {
        if Arc::strong_count(&hub) == 1 {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("the hub is still held elsewhere");
}

/// Waits until job `job` has ended; returns its final status.
async fn ended(hub: &Arc<Hub>, job: JobId) -> JobStatus {
    for _ in 0..3000 {
        let s = hub.job_status(job).unwrap();
        if s.state.ended() {
            return s;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("job {job} did not end");
}

fn output_bytes(hub: &Hub, job: JobId) -> (Vec<u8>, Vec<u8>) {
    let o = hub.outputs(job).unwrap();
    (
        std::fs::read(o.exr.path).unwrap(),
        std::fs::read(o.png.path).unwrap(),
    )
}

#[tokio::test]
async fn a_hub_started_again_on_its_folder_resumes_a_job_under_its_id_rendering_only_the_tiles_it_lacked(
) {
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("data");
    // 16×8 in 4×4 tiles: eight tiles, three done before the restart.
    let first = hub_on(&dir, CoordinatorConfig::default());
    let job = submit_sized(&first, "carol", 16, 8, 4).unwrap().job;
    let wire_id = crate::domain::job_id_string(job);
    let mut a = FakeWorker::connect(&first, "a");
    a.credit(&first, 5);
    let leased = a.assignments();
    let done_before: Vec<Tile> = leased[..3].iter().map(tile_of).collect();
    for x in &leased[..3] {
        finish(&first, &a, x.attempt, placed_pixels(x));
    }
    // Two tiles were leased and unfinished when the coordinator stopped.
    drop(a);
    drop(first);

    let second = hub_on(&dir, CoordinatorConfig::default());
    assert_eq!(
        crate::domain::job_id_from_string(&wire_id),
        Some(job),
        "the id handed out before the restart names the job after it"
    );
    let status = second.job_status(job).unwrap();
    assert_eq!(status.state, JobState::Running);
    assert_eq!(status.owner, "carol");
    assert_eq!(
        (status.progress.tiles_done, status.progress.tiles_total),
        (3, 8)
    );
    assert_eq!(status.progress.rays_cast, 9);
    let mut b = FakeWorker::connect(&second, "b");
    b.credit(&second, 64);
    let rest = b.assignments();
    assert_eq!(
        rest.len(),
        5,
        "only the tiles not in the frame go out again"
    );
    assert!(rest.iter().all(|x| !done_before.contains(&tile_of(x))));
    for x in &rest {
        finish(&second, &b, x.attempt, placed_pixels(x));
    }
    assert_eq!(ended(&second, job).await.state, JobState::Succeeded);
    // A job after the restart gets a new number.
    let later = submit_sized(&second, "", 8, 4, 4).unwrap().job;
    assert!(later > job);

    // The same frame rendered without a restart gives the same files, byte for byte.
    let reference = hub();
    let rjob = submit_sized(&reference, "", 16, 8, 4).unwrap().job;
    let mut r = FakeWorker::connect(&reference, "r");
    r.credit(&reference, 64);
    for x in r.assignments() {
        finish(&reference, &r, x.attempt, placed_pixels(&x));
    }
    ended(&reference, rjob).await;
    assert!(output_bytes(&second, job) == output_bytes(&reference, rjob));
    drop(second);
    let report = crate::state::inspect(&dir).unwrap();
    assert!(report.integrity_ok);
    assert_eq!(report.tiles_recorded, 8, "{report:?}");
    assert_eq!(
        report.tiles_recorded_again, 0,
        "no tile entered the frame twice"
    );
}

#[tokio::test]
async fn a_finished_job_stays_fetchable_after_a_restart_until_its_retention_passes() {
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("data");
    let first = hub_on(&dir, CoordinatorConfig::default());
    let job = run_to_end(&first).await;
    let outputs = output_bytes(&first, job);
    let cancelled = submit_ambient(&first).job;
    first.cancel(cancelled).unwrap();
    let folder = frame_of(&first, job).1;
    stop(first).await;

    let second = hub_on(&dir, CoordinatorConfig::default());
    assert_eq!(second.job_status(job).unwrap().state, JobState::Succeeded);
    assert_eq!(second.job_status(job).unwrap().progress.tiles_done, 2);
    assert!(output_bytes(&second, job) == outputs);
    assert_eq!(
        second.job_status(cancelled).unwrap().state,
        JobState::Cancelled
    );
    drop(second);

    // A coordinator keeping ended jobs for no time forgets them at start, files and all.
    let third = hub_on(
        &dir,
        CoordinatorConfig {
            finished_job_retention: Duration::ZERO,
            ..CoordinatorConfig::default()
        },
    );
    third.expire(std::time::Instant::now() + Duration::from_millis(5));
    assert!(matches!(
        third.job_status(job),
        Err(CoordinatorError::UnknownJob(_))
    ));
    assert!(!folder.exists(), "its outputs went with it");
    drop(third);
    assert_eq!(crate::state::inspect(&dir).unwrap().jobs_by_state, vec![]);
}

#[tokio::test]
async fn a_species_solved_before_a_restart_is_not_solved_again_after_it() {
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("data");
    let first = hub_on(&dir, CoordinatorConfig::default());
    let job = submit(&first, LB).job;
    let mut a = FakeWorker::connect(&first, "a");
    a.credit(&first, 1);
    let solve = a.assignments().remove(0);
    assert!(matches!(solve.task, TaskSpec::Lighting { .. }));
    let blob = lighting_of_a_triangle(1.0, 1.0);
    finish(&first, &a, solve.attempt, TaskResult::Lighting(blob));
    drop(a);
    drop(first);

    let second = hub_on(&dir, CoordinatorConfig::default());
    let status = second.job_status(job).unwrap();
    assert_eq!(status.progress.lighting_total, 0, "{status:?}");
    let mut b = FakeWorker::connect(&second, "b");
    b.credit(&second, 8);
    let tiles = b.assignments();
    assert_eq!(tiles.len(), 2, "the tiles go out at once");
    assert!(tiles.iter().all(|t| matches!(t.task, TaskSpec::Tile(_))));
    // A new job of the same scene reuses the solution too.
    let again = submit(&second, LB);
    assert_eq!(again.lighting_tasks, 0);
}

/// `a`'s tile result as its worker sends it: one chunk of encoded `TilePixels`.
fn result_message(a: &Assignment) -> sylva_proto::v1::WorkerMessage {
    use prost::Message as _;
    use sylva_proto::v1;
    let TaskResult::Tile(image) = placed_pixels(a) else {
        unreachable!("placed_pixels makes a tile")
    };
    let bytes = sylva_proto::convert::pixels_to_proto(&image).encode_to_vec();
    v1::WorkerMessage {
        kind: Some(v1::worker_message::Kind::Result(v1::ResultChunk {
            task_id: a.attempt,
            offset_bytes: 0,
            total_size_bytes: bytes.len() as u64,
            data: bytes,
        })),
    }
}

/// The attempts acknowledged among `commands`.
fn acks(commands: &[WorkerCommand]) -> Vec<AttemptId> {
    commands
        .iter()
        .filter_map(|c| match c {
            WorkerCommand::Ack(ids) => Some(ids.clone()),
            _ => None,
        })
        .flatten()
        .collect()
}

#[tokio::test]
async fn a_result_is_acknowledged_to_its_worker_only_once_its_tile_row_is_committed() {
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("data");
    let hub = hub_on(&dir, CoordinatorConfig::default());
    let job = submit_sized(&hub, "", 8, 4, 4).unwrap().job;
    let mut w = FakeWorker::connect_with_key(&hub, "w", "key-w");
    w.credit(&hub, 2);
    let leased = w.assignments();
    let mut uplink = crate::service::Uplink::new(Arc::clone(&hub), w.id);
    uplink.handle(result_message(&leased[0])).unwrap();
    // In the frame, its row in the open batch: not durable yet, so not acknowledged.
    assert_eq!(hub.job_status(job).unwrap().progress.tiles_done, 1);
    assert!(
        acks(&w.drain()).is_empty(),
        "acknowledged before it is durable"
    );
    assert_eq!(crate::state::inspect(&dir).unwrap().tiles_recorded, 0);
    // The periodic pass commits the batch once it is due, then acknowledges the result.
    tokio::time::sleep(crate::state::MAX_BATCH_AGE + Duration::from_millis(10)).await;
    hub.expire(Instant::now());
    assert_eq!(crate::state::inspect(&dir).unwrap().tiles_recorded, 1);
    assert_eq!(acks(&w.drain()), vec![leased[0].attempt]);
    // A result whose task is no longer this worker's (its job was cancelled) is dropped, not
    // acknowledged: the worker was told to cancel the task instead.
    hub.cancel(job).unwrap();
    uplink.handle(result_message(&leased[1])).unwrap();
    hub.expire(Instant::now());
    let commands = w.drain();
    assert!(acks(&commands).is_empty());
    assert!(commands
        .iter()
        .any(|c| matches!(c, WorkerCommand::Cancel(ids) if ids.contains(&leased[1].attempt))));
    assert_eq!(crate::state::inspect(&dir).unwrap().tiles_recorded, 1);
}

#[tokio::test]
async fn a_draining_workers_last_results_are_committed_and_acknowledged_before_its_stream_closes() {
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("data");
    let hub = hub_on(&dir, CoordinatorConfig::default());
    submit_sized(&hub, "", 8, 4, 4).unwrap();
    let mut w = FakeWorker::connect(&hub, "w");
    w.credit(&hub, 1);
    let a = w.assignments().remove(0);
    hub.handle(w.id, WorkerEvent::Drain).unwrap();
    let mut uplink = crate::service::Uplink::new(Arc::clone(&hub), w.id);
    uplink.handle(result_message(&a)).unwrap();
    assert!(acks(&w.drain()).is_empty());
    // Its uplink ended: the batch is committed at once and the result acknowledged.
    hub.disconnect_worker(w.id);
    assert_eq!(acks(&w.drain()), vec![a.attempt]);
    assert_eq!(crate::state::inspect(&dir).unwrap().tiles_recorded, 1);
}

#[tokio::test]
async fn a_worker_blocklisted_for_a_job_stays_so_when_it_reconnects_and_after_a_restart() {
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("data");
    let first = hub_on(&dir, CoordinatorConfig::default());
    // Eight tiles; the bad worker fails three different ones (each once: no tile reaches its
    // own limit), which blocklists it for the job.
    let job = submit_sized(&first, "", 16, 8, 4).unwrap().job;
    let mut good = FakeWorker::connect_with_key(&first, "good", "key-good");
    let mut bad = FakeWorker::connect_with_key(&first, "bad", "key-bad");
    bad.credit(&first, 3);
    for a in bad.assignments() {
        fail(&first, &bad, a.attempt, "device lost");
    }
    assert!(first.lock().sched.is_blocklisted(job, bad.id));
    // A reconnect under the same key: still blocklisted, its counters kept.
    first.disconnect_worker(bad.id);
    let mut again = FakeWorker::connect_with_key(&first, "bad", "key-bad");
    again.credit(&first, 8);
    assert!(
        again.assignments().is_empty(),
        "a blocklisted worker got work"
    );
    let listed = |hub: &Hub, id| {
        let (_, workers) = hub.overview();
        workers.into_iter().find(|w| w.worker == id).unwrap()
    };
    assert_eq!(listed(&first, again.id).tasks_failed, 3);
    // A new key is a new worker: it may take the job's tiles.
    let mut fresh = FakeWorker::connect_with_key(&first, "bad", "key-new");
    fresh.credit(&first, 1);
    assert_eq!(fresh.assignments().len(), 1);
    drop((good.drain(), again, fresh));
    drop(first);

    let second = hub_on(&dir, CoordinatorConfig::default());
    let mut bad = FakeWorker::connect_with_key(&second, "bad", "key-bad");
    assert!(second.lock().sched.is_blocklisted(job, bad.id));
    assert_eq!(listed(&second, bad.id).tasks_failed, 3);
    bad.credit(&second, 8);
    assert!(
        bad.assignments().is_empty(),
        "blocklisted after the restart"
    );
    good = FakeWorker::connect_with_key(&second, "good", "key-good");
    good.credit(&second, 64);
    let rest = good.assignments();
    assert_eq!(rest.len(), 8, "every tile is still to do");
    for a in &rest {
        finish(&second, &good, a.attempt, placed_pixels(a));
    }
    assert_eq!(ended(&second, job).await.state, JobState::Succeeded);
    assert_eq!(listed(&second, good.id).tasks_done, 8);
}

#[tokio::test]
async fn a_result_whose_rows_were_rolled_back_is_never_acknowledged() {
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("data");
    let hub = hub_on(&dir, CoordinatorConfig::default());
    submit_sized(&hub, "", 8, 4, 4).unwrap();
    let mut w = FakeWorker::connect(&hub, "w");
    w.credit(&hub, 2);
    let leased = w.assignments();
    let mut uplink = crate::service::Uplink::new(Arc::clone(&hub), w.id);
    uplink.handle(result_message(&leased[0])).unwrap();
    // A database error rolls back the batch that holds the first tile's row.
    hub.lock().store.fail_a_statement();
    uplink.handle(result_message(&leased[1])).unwrap();
    tokio::time::sleep(crate::state::MAX_BATCH_AGE + Duration::from_millis(10)).await;
    hub.expire(Instant::now());
    assert_eq!(
        acks(&w.drain()),
        vec![leased[1].attempt],
        "only the result whose row was committed is acknowledged"
    );
    assert_eq!(crate::state::inspect(&dir).unwrap().tiles_recorded, 1);
}

#[test]
fn a_lighting_solve_done_again_holds_back_only_the_frames_that_share_it() {
    let hub = hub();
    // Two frames of a shadow study whose suns select two sun bases: a solve each.
    let study = format!(
        "{LB}\n\n[sun]\ntime = \"2026-06-21T07:00:00+02:00\"\nlatitude_deg = 48.137\n\
         longitude_deg = 11.575\n\n[sequence]\nsun_times = [\"2026-06-21T07:00:00+02:00\", \
         \"2026-06-21T13:00:00+02:00\"]\n"
    );
    let job = submit(&hub, &study);
    assert_eq!(job.lighting_tasks, 2, "one solve per sun basis");
    let mut a = FakeWorker::connect(&hub, "a");
    a.credit(&hub, 2);
    let solves = a.assignments();
    assert_eq!(solves.len(), 2);
    finish(
        &hub,
        &a,
        solves[0].attempt,
        TaskResult::Lighting(lighting_of_another_species()),
    );
    finish(
        &hub,
        &a,
        solves[1].attempt,
        TaskResult::Lighting(lighting_of_another_species_but_distinct()),
    );
    a.credit(&hub, 1);
    let first = a.assignments().remove(0);
    assert!(matches!(first.task, TaskSpec::Tile(_)), "{first:?}");
    fail_as(
        &hub,
        &a,
        first.attempt,
        FailureKind::LightingUnusable { species: 0 },
        "species \"maple\": LB result was solved for another species",
    );
    // The redo holds back the tiles of the failed tile's frame only: the other frame's tiles
    // go out beside the new solve.
    a.credit(&hub, 8);
    let next = a.assignments();
    let solves_again = next
        .iter()
        .filter(|x| matches!(x.task, TaskSpec::Lighting { .. }))
        .count();
    assert_eq!(
        solves_again, 1,
        "the failed frame's species is solved again"
    );
    let tiles: Vec<_> = next
        .iter()
        .filter(|x| matches!(x.task, TaskSpec::Tile(_)))
        .collect();
    assert_eq!(tiles.len(), 2, "the other frame's two tiles: {next:?}");
    assert!(
        tiles.iter().all(|t| t.scene != first.scene),
        "no tile of the frame waiting for its new solve goes out"
    );
}

#[test]
fn a_sequence_is_priced_on_disk_for_every_frames_outputs() {
    use crate::frame_store::{disk_bytes_for, Placement};
    // Room for the outputs of two 8×4 frames: a single frame fits, three frames do not.
    let hub = Hub::new(CoordinatorConfig {
        admission: crate::config::AdmissionLimits {
            max_frame_disk_bytes: 2 * disk_bytes_for(Placement::Memory, 8, 4, 1),
            ..Default::default()
        },
        ..CoordinatorConfig::default()
    })
    .unwrap();
    assert_eq!(
        disk_bytes_for(Placement::Memory, 8, 4, 3),
        3 * disk_bytes_for(Placement::Memory, 8, 4, 1),
        "each frame's files have their own allowance"
    );
    let three_frames = "model = \"ambient\"\n\n[sequence]\ncameras = [\
        { position = [0.0, -10.0, 2.0], look_at = [0.0, 0.0, 2.0] }, \
        { position = [1.0, -10.0, 2.0], look_at = [0.0, 0.0, 2.0] }, \
        { position = [2.0, -10.0, 2.0], look_at = [0.0, 0.0, 2.0] }]\n";
    let scene = hub
        .blobs()
        .insert(scene_toml(three_frames).as_bytes())
        .unwrap();
    let e = hub
        .submit(JobSpec {
            name: "three frames".into(),
            owner: String::new(),
            scene,
            assets: Vec::new(),
            progressive: false,
        })
        .expect_err("three frames' outputs need more than the budget");
    assert!(e.to_string().contains("max_frame_disk_bytes"), "{e}");
    submit_ambient(&hub);
}

/// The sums of progressive pass `a`: every sample of every pixel `value` (so every estimate is
/// `value`), with `rays` rays.
fn pass_sums(a: &Assignment, value: f32, rays: u64) -> TaskResult {
    let TaskSpec::TilePass { tile, samples } = &a.task else {
        panic!("expected a progressive pass, got {:?}", a.task);
    };
    let mut sums = sylva_core::tile::TileSums::empty(*tile, samples.start);
    sums.samples = samples.clone();
    let n = (samples.end - samples.start) as f32;
    sums.direct.iter_mut().for_each(|c| *c = [value * n; 3]);
    sums.rays_cast = rays;
    TaskResult::Sums(sums)
}

#[tokio::test]
async fn progressive_passes_go_out_pass_by_pass_and_one_before_its_turn_is_held_until_then() {
    let hub = hub();
    let toml = scene_toml("model = \"ambient\"")
        .replace("tile_size = 4", "tile_size = 4\nsamples_per_pixel = 4");
    let scene = hub.blobs().insert(toml.as_bytes()).unwrap();
    let submitted = hub
        .submit(JobSpec {
            name: "progressive".into(),
            owner: String::new(),
            scene,
            assets: Vec::new(),
            progressive: true,
        })
        .unwrap();
    assert_eq!((submitted.tiles_total, submitted.passes_per_tile), (2, 3));
    let job = submitted.job;
    let mut events = hub.watch(job).unwrap().events.unwrap();
    let mut w = FakeWorker::connect(&hub, "a");
    w.credit(&hub, 6);
    let a = w.assignments();
    // Pass 0 of both tiles, then pass 1 of both, then pass 2: samples 0..1, 1..2, 2..4.
    let order: Vec<(u32, std::ops::Range<u32>)> = a
        .iter()
        .map(|x| match &x.task {
            TaskSpec::TilePass { tile, samples } => (tile.x0, samples.clone()),
            other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(
        order,
        vec![
            (0, 0..1),
            (4, 0..1),
            (0, 1..2),
            (4, 1..2),
            (0, 2..4),
            (4, 2..4)
        ]
    );
    let previews = |events: &mut tokio::sync::broadcast::Receiver<JobEvent>| {
        std::iter::from_fn(|| events.try_recv().ok())
            .filter_map(|e| match e {
                JobEvent::Tile(p) => Some((p.tile.x0, p.passes_done, p.samples)),
                _ => None,
            })
            .collect::<Vec<_>>()
    };
    // Tile 0's second pass first: held, nothing to show.
    finish(&hub, &w, a[2].attempt, pass_sums(&a[2], 0.5, 3));
    assert!(previews(&mut events).is_empty());
    let p = hub.job_status(job).unwrap().progress;
    assert_eq!((p.passes_done, p.passes_total, p.tiles_done), (1, 6, 0));
    // Its first pass folds both.
    finish(&hub, &w, a[0].attempt, pass_sums(&a[0], 0.5, 1));
    assert_eq!(previews(&mut events), vec![(0, 2, 2)]);
    finish(&hub, &w, a[1].attempt, pass_sums(&a[1], 0.5, 1));
    assert_eq!(previews(&mut events), vec![(4, 1, 1)]);
    // The last pass finishes tile 0 (the final preview: all 4 samples, 3 passes).
    finish(&hub, &w, a[4].attempt, pass_sums(&a[4], 0.5, 5));
    assert_eq!(previews(&mut events), vec![(0, 3, 4)]);
    let p = hub.job_status(job).unwrap().progress;
    assert_eq!((p.passes_done, p.tiles_done, p.rays_cast), (4, 1, 9));
    finish(&hub, &w, a[3].attempt, pass_sums(&a[3], 0.5, 1));
    finish(&hub, &w, a[5].attempt, pass_sums(&a[5], 0.5, 1));
    let finished = loop {
        match tokio::time::timeout(Duration::from_secs(30), events.recv())
            .await
            .expect("the job finishes")
            .unwrap()
        {
            JobEvent::Finished(s) => break s,
            _ => continue,
        }
    };
    assert_eq!(finished.state, JobState::Succeeded, "{:?}", finished.state);
    assert_eq!(finished.progress.tiles_done, 2);
    assert_eq!(finished.progress.tasks_per_worker.get(&w.id), Some(&6));
}
