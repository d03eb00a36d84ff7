//! The farm with wgpu workers: a coordinator and two workers whose backend is
//! `sylva_worker::backend::wgpu::WgpuBackend` render the same image as the direct CPU render,
//! within the GPU backend's tolerance (mean absolute difference ≤ 1/255 of the tone-mapped PNG;
//! set on lavapipe), with the queued tiles of a scene reaching the device in batches. The ambient
//! test covers the ambient term; the lattice-Boltzmann test has the species lighting solved on a
//! worker's device (`Backend::solve_lb`) and shaded with the LB indirect term, and its image must
//! differ from the ambient-lit render so that it fails if the LB term were dropped. A progressive
//! job on a farm whose only worker is a wgpu one renders its passes on the device (sample-range
//! sums folded by the coordinator) and gives the CPU image within the same tolerance, and the
//! wgpu worker's own one-pass image byte for byte. With `CI=true` a missing adapter fails;
//! elsewhere the tests say they skipped.

use std::sync::Arc;
use std::time::Duration;

use sylva_coordinator::client::{self, RenderApi as _};
use sylva_coordinator::CoordinatorConfig;
use sylva_proto::v1;
use sylva_tests::backend::{BackendStats, TestBackend};
use sylva_tests::{reference_render, tiny_tree_scene, tiny_tree_scene_lb, within, Farm};
use sylva_worker::backend::wgpu::WgpuBackend;
use sylva_worker::backend::{Backend, BackendKind};

fn wgpu_backend_or_skip(test: &str) -> Option<WgpuBackend> {
    match WgpuBackend::open(None) {
        Ok(b) => Some(b),
        Err(e) => {
            if std::env::var("CI").as_deref() == Ok("true") {
                panic!("{test}: CI=true and no usable GPU adapter: {e}");
            }
            eprintln!(
                "SKIPPED {test}: no usable GPU adapter ({e}). Install a Vulkan driver (Debian: \
                 mesa-vulkan-drivers) and set WGPU_BACKEND=vulkan to run it."
            );
            None
        }
    }
}

fn decode_png(bytes: &[u8]) -> Vec<u8> {
    image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .expect("the PNG decodes")
        .to_rgb8()
        .into_raw()
}

fn mean_abs(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    let total: u64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as i32 - *y as i32).unsigned_abs() as u64)
        .sum();
    total as f64 / a.len() as f64
}

/// Two wgpu backends (two devices) on the first adapter, or `None` after saying why they are
/// skipped.
fn two_wgpu_backends_or_skip(test: &str) -> Option<[WgpuBackend; 2]> {
    let first = wgpu_backend_or_skip(test)?;
    let second = WgpuBackend::open(Some(first.context().adapter.index))
        .expect("second device on the adapter");
    assert_eq!(first.describe().backend, BackendKind::Wgpu);
    eprintln!("{test}: running on {}", first.context().adapter);
    Some([first, second])
}

/// Renders `scene` on a fresh farm with one worker per backend (each wrapped to count what it is
/// asked to do), checks that all 24 tiles came back, and returns the PNG (decoded to RGB8) and
/// the workers' counters.
async fn render_on_wgpu_workers(
    scene: &std::path::Path,
    backends: [WgpuBackend; 2],
) -> (Vec<u8>, Vec<Arc<BackendStats>>) {
    let mut farm = Farm::start(CoordinatorConfig::default())
        .await
        .expect("coordinator");
    let mut stats = Vec::new();
    for (i, inner) in backends.into_iter().enumerate() {
        let (backend, s) = TestBackend::over(Arc::new(inner)).build();
        farm.add_worker_with(backend)
            .await
            .unwrap_or_else(|e| panic!("worker {i}: {e}"));
        stats.push(s);
    }
    let (status, _exr, png) = tokio::time::timeout(Duration::from_secs(300), farm.render(scene))
        .await
        .expect("in time")
        .expect("render");
    let p = status.progress.as_ref().expect("progress");
    assert_eq!((p.tiles_done, p.tiles_total), (24, 24));
    farm.shutdown().await.expect("shutdown");
    (decode_png(&png), stats)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn farm_with_two_wgpu_workers_renders_the_cpu_image() {
    let test = "farm_with_two_wgpu_workers_renders_the_cpu_image";
    let Some([first, second]) = two_wgpu_backends_or_skip(test) else {
        return;
    };
    let dir = tempfile::tempdir().expect("scratch dir");
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 2).expect("scene");
    // This test covers the ambient term (`tiny_tree_scene` is ambient-lit); the next one covers
    // the lattice-Boltzmann one.
    assert!(std::fs::read_to_string(&scene)
        .expect("scene text")
        .contains("model = \"ambient\""));
    let (_, ref_png) = reference_render(&scene).expect("reference render");
    let (gpu, stats) = render_on_wgpu_workers(&scene, [first, second]).await;
    let cpu = decode_png(&ref_png);
    let mean = mean_abs(&gpu, &cpu);
    eprintln!("{test}: mean |Δ| of the PNG = {mean:.4}/255");
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
    // The wgpu backend asks for batches of 16: the tiles queued behind the first reach the device
    // together.
    let calls: Vec<usize> = stats.iter().flat_map(|s| s.render_calls()).collect();
    eprintln!("{test}: tiles per render call: {calls:?}");
    assert_eq!(calls.iter().sum::<usize>(), 24, "{calls:?}");
    assert!(calls.iter().any(|&n| n > 1), "no batch: {calls:?}");
    assert!(calls.iter().all(|&n| n <= 16), "{calls:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn farm_with_two_wgpu_workers_renders_the_lb_lit_cpu_image() {
    let test = "farm_with_two_wgpu_workers_renders_the_lb_lit_cpu_image";
    let Some([first, second]) = two_wgpu_backends_or_skip(test) else {
        return;
    };
    let dir = tempfile::tempdir().expect("scratch dir");
    let scene = tiny_tree_scene_lb(&dir.path().join("lb"), 96, 64, 16, 16).expect("LB scene");
    let ambient = tiny_tree_scene(&dir.path().join("ambient"), 96, 64, 16, 1).expect("scene");
    let (_, ref_png) = reference_render(&scene).expect("reference render");
    let (_, ambient_png) = reference_render(&ambient).expect("ambient render");
    let (gpu, stats) = render_on_wgpu_workers(&scene, [first, second]).await;
    let (cpu, amb) = (decode_png(&ref_png), decode_png(&ambient_png));
    let mean = mean_abs(&gpu, &cpu);
    // Where the LB term visibly changes the CPU image (≥ 2/255 against the ambient render), the
    // GPU image must be the LB one, not the ambient one.
    let changed: Vec<usize> = (0..cpu.len())
        .filter(|&i| (cpu[i] as i32 - amb[i] as i32).abs() >= 2)
        .collect();
    let lb_like = changed
        .iter()
        .filter(|&&i| (gpu[i] as i32 - cpu[i] as i32).abs() < (gpu[i] as i32 - amb[i] as i32).abs())
        .count();
    eprintln!(
        "{test}: mean |Δ| of the PNG vs the CPU render = {mean:.4}/255; {} of {} values differ \
         from the ambient render by ≥ 2/255, the GPU's is the LB value at {lb_like}",
        changed.len(),
        cpu.len()
    );
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
    // The scene's one species was lit by a wgpu worker, on its device.
    assert_eq!(
        stats.iter().map(|s| s.solves_started()).sum::<usize>(),
        1,
        "species lighting solves"
    );
    assert!(
        changed.len() * 20 > cpu.len(),
        "the LB term changes too few values ({}) to be tested",
        changed.len()
    );
    assert!(
        lb_like * 100 >= changed.len() * 99,
        "the GPU image follows the LB render at only {lb_like} of {} values",
        changed.len()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_progressive_job_on_a_farm_of_one_wgpu_worker_renders_its_passes_on_the_device() {
    let test = "a_progressive_job_on_a_farm_of_one_wgpu_worker_renders_its_passes_on_the_device";
    let Some(gpu) = wgpu_backend_or_skip(test) else {
        return;
    };
    eprintln!("{test}: running on {}", gpu.context().adapter);
    let dir = tempfile::tempdir().expect("scratch dir");
    // 48×32 pixels in 16-pixel tiles (6 tiles), 8 samples per pixel: passes [0,1), [1,2),
    // [2,4), [4,8).
    let scene = tiny_tree_scene(dir.path(), 48, 32, 16, 8).expect("scene");
    let (_, ref_png) = reference_render(&scene).expect("reference render");
    let mut farm = Farm::start(CoordinatorConfig::default())
        .await
        .expect("coordinator");
    let (backend, stats) = TestBackend::over(Arc::new(gpu)).build();
    farm.add_worker_with(backend).await.expect("wgpu worker");
    let mut c = farm.client().await.expect("client");
    let blobs = client::read_scene_blobs(&scene).expect("scene blobs");
    client::upload_missing(&mut c, &blobs)
        .await
        .expect("upload");
    let submitted = c
        .submit_job(client::submit_request_with(
            &blobs,
            "progressive on wgpu",
            Some(v1::RenderOptions { progressive: true }),
        ))
        .await
        .expect("submit");
    assert_eq!(submitted.passes_per_tile, 4);
    let status = within(client::watch_until_done(
        &mut c,
        &submitted.job_id,
        false,
        |_| {},
    ))
    .await
    .expect("watch");
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    let p = status.progress.as_ref().expect("progress");
    assert_eq!((p.tiles_done, p.passes_done, p.passes_total), (6, 24, 24));
    // Every pass ran on the wgpu worker, one render per pass task.
    assert_eq!(stats.renders_started(), 24, "one device render per pass");
    let exr = client::fetch_output(&mut c, &submitted.job_id, "exr")
        .await
        .expect("exr");
    let png = client::fetch_output(&mut c, &submitted.job_id, "png")
        .await
        .expect("png");
    let mean = mean_abs(&decode_png(&png), &decode_png(&ref_png));
    eprintln!("{test}: mean |Δ| of the PNG vs the CPU render = {mean:.4}/255");
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
    // The device sums a tile's samples in the canonical order whether in passes or at once, so
    // the same job in one pass on the same worker is byte-identical.
    let (_, one_pass_exr, one_pass_png) = within(farm.render(&scene)).await.expect("one pass");
    assert!(
        one_pass_exr == exr && one_pass_png == png,
        "the progressive wgpu image differs from the one-pass wgpu image"
    );
    farm.shutdown().await.expect("shutdown");
}
