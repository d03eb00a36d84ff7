//! End-to-end tests of frame sequences: one job of many frames (a camera path, a shadow study)
//! renders each frame exactly as a single-frame job of that frame's scene would, solves each
//! species' lighting once per distinct sun elevation, and serves numbered outputs. Real gRPC on
//! 127.0.0.1, real workers.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use sylva_coordinator::client::{self, RenderApi};
use sylva_coordinator::CoordinatorConfig;
use sylva_core::scene::Scene;
use sylva_proto::v1;
use sylva_tests::backend::{BackendStats, TestBackend};
use sylva_tests::{tiny_tree_scene_lb, within, Farm};

/// Appends `extra` TOML to the scene file at `path` (after its last table).
fn append(path: &Path, extra: &str) {
    let mut text = std::fs::read_to_string(path).unwrap();
    text.push_str(extra);
    std::fs::write(path, text).unwrap();
}

/// Writes frame `frame`'s single-frame scene next to the sequence scene (same mesh path).
fn write_frame_scene(sequence: &Path, frame: u32) -> PathBuf {
    let text = std::fs::read_to_string(sequence).unwrap();
    let single = Scene::from_toml_str(&text).unwrap().frame(frame).unwrap();
    let path = sequence.with_file_name(format!("frame{frame}.toml"));
    std::fs::write(&path, single.to_toml_string()).unwrap();
    path
}

/// A farm of two counting CPU workers; returns it and a function summing their solves.
async fn farm() -> (Farm, Vec<Arc<BackendStats>>) {
    let mut farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let mut stats = Vec::new();
    for _ in 0..2 {
        let (backend, s) = TestBackend::cpu().unwrap().build();
        farm.add_worker_with(backend).await.unwrap();
        stats.push(s);
    }
    (farm, stats)
}

/// Runs the sequence job of `scene` to its end; returns its status and each frame's outputs.
async fn render_sequence(farm: &Farm, scene: &Path) -> (v1::JobStatus, Vec<(Vec<u8>, Vec<u8>)>) {
    let job = farm.submit(scene).await.unwrap();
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
    let frames = status.progress.as_ref().unwrap().frames_total;
    let mut outputs = Vec::new();
    for f in 0..frames {
        let exr = client::fetch_frame_output(&mut c, &job, "exr", f)
            .await
            .unwrap();
        let png = client::fetch_frame_output(&mut c, &job, "png", f)
            .await
            .unwrap();
        outputs.push((exr, png));
    }
    let past_the_end = client::fetch_frame_output(&mut c, &job, "png", frames).await;
    match past_the_end {
        Err(client::ClientError::Rpc { status, .. }) => assert_eq!(
            status.code(),
            tonic::Code::OutOfRange,
            "there is no frame {frames}: {status:?}"
        ),
        other => panic!(
            "there is no frame {frames}, yet: {:?}",
            other.map(|b| b.len())
        ),
    }
    (status, outputs)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_path_renders_each_frame_as_its_single_frame_job_with_one_lighting_solve() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 48, 32, 16, 16).unwrap();
    append(
        &scene,
        "\n[sequence]\nframes = 3\n\
         [[sequence.camera_keys]]\nframe = 1\nposition = [0.0, -14.0, 3.0]\nlook_at = [0.0, 0.0, 2.5]\n\
         [[sequence.camera_keys]]\nframe = 3\nposition = [6.0, -12.0, 4.0]\nlook_at = [0.0, 0.0, 2.5]\n",
    );
    let (farm, stats) = farm().await;
    let solves = || stats.iter().map(|s| s.solves_started()).sum::<usize>();
    let (status, frames) = render_sequence(&farm, &scene).await;
    let p = status.progress.as_ref().unwrap();
    assert_eq!(p.frames_total, 3);
    assert_eq!(p.frames_done, 3);
    assert_eq!(p.tiles_total, 18, "3 frames of 3×2 tiles");
    assert_eq!(p.frame_tiles_done, vec![6, 6, 6]);
    assert_eq!(
        p.lighting_total, 1,
        "one species, one camera path: one solve"
    );
    assert_eq!(solves(), 1, "the lighting is solved once for all frames");
    assert!(
        frames[0].1 != frames[2].1,
        "the camera moved between frames"
    );
    for (f, (exr, png)) in frames.iter().enumerate() {
        let single = write_frame_scene(&scene, f as u32);
        let (_, ref_exr, ref_png) = within(farm.render(&single)).await.unwrap();
        assert!(
            *exr == ref_exr,
            "frame {f}: the EXR differs from its single-frame job"
        );
        assert!(
            *png == ref_png,
            "frame {f}: the PNG differs from its single-frame job"
        );
    }
    assert_eq!(solves(), 1, "the single-frame jobs reuse the stored solve");
    farm.shutdown().await.unwrap();
}

/// How many distinct sun bases (lattice directions the sun's elevation selects) the frames of
/// the sequence scene at `path` have.
fn distinct_bases(path: &Path) -> usize {
    use sylva_core::lb::species::{basis_directions, SceneLights};
    let scene = Scene::from_toml_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let mut bases: Vec<Vec<usize>> = (0..scene.frame_count())
        .map(|f| {
            let frame = scene.frame(f).unwrap();
            let travel = SceneLights::from_scene(&frame).travel();
            basis_directions(frame.lighting.sun_form, travel[2])
        })
        .collect();
    bases.sort();
    bases.dedup();
    bases.len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_shadow_study_solves_once_per_sun_basis_and_matches_single_frame_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 48, 32, 16, 16).unwrap();
    // A low morning sun and a high midday sun select different sun bases; the third frame
    // repeats the first's time, so two bases among three frames.
    append(
        &scene,
        "\n[sun]\ntime = \"2026-06-21T07:00:00+02:00\"\nlatitude_deg = 48.137\nlongitude_deg = 11.575\n\
         \n[sequence]\nsun_times = [\"2026-06-21T07:00:00+02:00\", \"2026-06-21T13:00:00+02:00\", \
         \"2026-06-21T07:00:00+02:00\"]\n",
    );
    let (farm, stats) = farm().await;
    let solves = || stats.iter().map(|s| s.solves_started()).sum::<usize>();
    let (status, frames) = render_sequence(&farm, &scene).await;
    let p = status.progress.as_ref().unwrap();
    assert_eq!(p.frames_total, 3);
    // The species solves depend on the sun through the lattice directions its elevation
    // selects (the sun basis): one solve per species and distinct basis among the frames.
    let bases = distinct_bases(&scene);
    assert_eq!(bases, 2, "the test's times must select two sun bases");
    assert_eq!(p.lighting_total, 2, "1 species × 2 distinct sun bases");
    assert_eq!(solves(), 2);
    assert!(frames[0] == frames[2], "the same sun gives the same frame");
    assert!(frames[0].1 != frames[1].1, "the sun moved between frames");
    for (f, (exr, png)) in frames.iter().enumerate() {
        let single = write_frame_scene(&scene, f as u32);
        let (s, ref_exr, ref_png) = within(farm.render(&single)).await.unwrap();
        assert_eq!(
            s.progress.unwrap().lighting_total,
            0,
            "stored solves reused"
        );
        assert!(
            *exr == ref_exr,
            "frame {f}: the EXR differs from its single-frame job"
        );
        assert!(
            *png == ref_png,
            "frame {f}: the PNG differs from its single-frame job"
        );
    }
    farm.shutdown().await.unwrap();
}

/// Polls the job until at least `tiles` of its tiles are done; returns its progress then.
async fn wait_for_tiles(farm: &Farm, job: &str, tiles: u32) -> v1::Progress {
    let mut c = farm.client().await.unwrap();
    loop {
        let status = c.get_job(job).await.unwrap();
        let p = status.progress.clone().unwrap_or_default();
        if p.tiles_done >= tiles {
            return p;
        }
        assert_eq!(
            status.state,
            v1::JobState::Running as i32,
            "the job ended before {tiles} tiles were done: {}",
            status.error
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A coordinator stopped while a 3-frame job is part done and started again on the same data
/// folder (in the same process, as soon as the stopped one's shutdown returns) takes the job
/// back with its recorded tiles, finishes it, and serves each frame byte for byte as its
/// single-frame job renders it.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_sequence_job_resumes_after_a_coordinator_restart_and_its_frames_match_single_frame_jobs()
{
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(&dir.path().join("scene"), 48, 32, 16, 16).unwrap();
    append(
        &scene,
        "\n[sequence]\nframes = 3\n\
         [[sequence.camera_keys]]\nframe = 1\nposition = [0.0, -14.0, 3.0]\nlook_at = [0.0, 0.0, 2.5]\n\
         [[sequence.camera_keys]]\nframe = 3\nposition = [6.0, -12.0, 4.0]\nlook_at = [0.0, 0.0, 2.5]\n",
    );
    let config = || CoordinatorConfig {
        data_dir: Some(dir.path().join("data")),
        ..CoordinatorConfig::default()
    };
    let mut farm = Farm::start(config()).await.unwrap();
    // Slow workers, so that the restart lands in the middle of the job: 18 tiles at 150 ms
    // each take over a second on two workers.
    for _ in 0..2 {
        let (backend, _) = TestBackend::cpu()
            .unwrap()
            .tile_delay(Duration::from_millis(150))
            .build();
        farm.add_worker_with(backend).await.unwrap();
    }
    let job = farm.submit(&scene).await.unwrap();
    let before = within(wait_for_tiles(&farm, &job, 4)).await;
    assert!(
        before.tiles_done < before.tiles_total,
        "the restart must come before the job ends: {before:?}"
    );
    within(farm.restart_coordinator(config())).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let resumed = c.get_job(&job).await.unwrap();
    assert_eq!(
        resumed.state,
        v1::JobState::Running as i32,
        "the restarted coordinator took the job back: {}",
        resumed.error
    );
    let p = resumed.progress.as_ref().unwrap();
    assert_eq!(p.frames_total, 3);
    assert!(
        p.tiles_done >= 1,
        "the tiles recorded before the restart are kept: {p:?}"
    );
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
    assert_eq!((p.frames_done, p.tiles_done), (3, 18), "{p:?}");
    assert_eq!(p.frame_tiles_done, vec![6, 6, 6]);
    for f in 0..3 {
        let exr = client::fetch_frame_output(&mut c, &job, "exr", f)
            .await
            .unwrap();
        let png = client::fetch_frame_output(&mut c, &job, "png", f)
            .await
            .unwrap();
        let single = write_frame_scene(&scene, f);
        let (_, ref_exr, ref_png) = within(farm.render(&single)).await.unwrap();
        assert!(
            exr == ref_exr,
            "frame {f}: the EXR differs from its single-frame job"
        );
        assert!(
            png == ref_png,
            "frame {f}: the PNG differs from its single-frame job"
        );
    }
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn absurd_sequences_are_refused_at_submission_with_the_limit_named() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(dir.path(), 1024, 1024, 16, 16).unwrap();
    append(&scene, "\n[sequence]\nframes = 10000\n");
    let farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let e = farm.submit(&scene).await.unwrap_err();
    let text = format!("{e:#}");
    assert!(
        text.contains("over 10000 frames") && text.contains("fewer frames"),
        "{text}"
    );
    let mut c = farm.client().await.unwrap();
    assert!(c.list_jobs().await.unwrap().jobs.is_empty());
    farm.shutdown().await.unwrap();
}
