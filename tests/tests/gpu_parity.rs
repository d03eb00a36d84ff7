//! The farm with wgpu workers: a coordinator and workers whose backend is
//! `sylva_worker::backend::wgpu::WgpuBackend` render the same image as the direct CPU render,
//! within the GPU backend's tolerance (mean absolute difference ≤ 1/255 of the tone-mapped PNG;
//! set on lavapipe). With `CI=true` a missing adapter fails; elsewhere the test says it skipped.

use std::sync::Arc;
use std::time::Duration;

use sylva_coordinator::CoordinatorConfig;
use sylva_tests::{reference_render, tiny_tree_scene, Farm};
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
        .expect("the farm's PNG decodes")
        .to_rgb8()
        .into_raw()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn farm_with_two_wgpu_workers_renders_the_cpu_image() {
    let test = "farm_with_two_wgpu_workers_renders_the_cpu_image";
    let Some(first) = wgpu_backend_or_skip(test) else {
        return;
    };
    let second = WgpuBackend::open(Some(first.context().adapter.index))
        .expect("second device on the adapter");
    assert_eq!(first.describe().backend, BackendKind::Wgpu);
    eprintln!("{test}: running on {}", first.context().adapter);
    let dir = tempfile::tempdir().expect("scratch dir");
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 2).expect("scene");
    // This test covers the ambient term (`tiny_tree_scene` is ambient-lit); farm_gpu_lb.rs covers
    // the lattice-Boltzmann one.
    assert!(std::fs::read_to_string(&scene)
        .expect("scene text")
        .contains("model = \"ambient\""));
    let (_, ref_png) = reference_render(&scene).expect("reference render");
    let mut farm = Farm::start(CoordinatorConfig::default())
        .await
        .expect("coordinator");
    farm.add_worker_with(Arc::new(first))
        .await
        .expect("worker 1");
    farm.add_worker_with(Arc::new(second))
        .await
        .expect("worker 2");
    let (status, _exr, png) = tokio::time::timeout(Duration::from_secs(300), farm.render(&scene))
        .await
        .expect("in time")
        .expect("render");
    let p = status.progress.as_ref().expect("progress");
    assert_eq!((p.tiles_done, p.tiles_total), (24, 24));
    let (gpu, cpu) = (decode_png(&png), decode_png(&ref_png));
    assert_eq!(gpu.len(), cpu.len());
    let total: u64 = gpu
        .iter()
        .zip(&cpu)
        .map(|(a, b)| (*a as i32 - *b as i32).unsigned_abs() as u64)
        .sum();
    let mean = total as f64 / gpu.len() as f64;
    eprintln!("{test}: mean |Δ| of the PNG = {mean:.4}/255");
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
    farm.shutdown().await.expect("shutdown");
}
