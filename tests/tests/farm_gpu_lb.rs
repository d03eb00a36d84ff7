//! The farm with wgpu workers on a lattice-Boltzmann-lit scene: two workers whose backend is
//! `sylva_worker::backend::wgpu::WgpuBackend` take the species lighting task (solved on the
//! device through `Backend::solve_lb`) and shade the tiles on the device with the LB indirect
//! term. The image
//! is compared with the direct CPU render of the same scene within the GPU backend's tolerance
//! (mean absolute difference ≤ 1/255 of the tone-mapped PNG; set on lavapipe), and must differ
//! from the ambient-lit render so that the test fails if the LB term were dropped. With `CI=true`
//! a missing adapter fails; elsewhere the test says it skipped.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use sylva_coordinator::CoordinatorConfig;
use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbSpeciesLight, Progress, SceneLights};
use sylva_core::mesh::Mesh;
use sylva_core::tile::{Tile, TileImage};
use sylva_tests::{reference_render, tiny_tree_scene, tiny_tree_scene_lb, Farm};
use sylva_worker::backend::wgpu::WgpuBackend;
use sylva_worker::backend::{AdapterInfo, Backend, BackendError, BackendKind, WorkerScene};

/// A wgpu backend that counts the species lighting solves it runs.
struct Counting {
    inner: WgpuBackend,
    solves: Arc<AtomicUsize>,
}

impl Backend for Counting {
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
        let light = self.inner.solve_lb(mesh, settings, lights, progress)?;
        self.solves.fetch_add(1, Ordering::SeqCst);
        Ok(light)
    }
}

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

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn farm_with_two_wgpu_workers_renders_the_lb_lit_cpu_image() {
    let test = "farm_with_two_wgpu_workers_renders_the_lb_lit_cpu_image";
    let Some(first) = wgpu_backend_or_skip(test) else {
        return;
    };
    let second = WgpuBackend::open(Some(first.context().adapter.index))
        .expect("second device on the adapter");
    assert_eq!(first.describe().backend, BackendKind::Wgpu);
    eprintln!("{test}: running on {}", first.context().adapter);
    let dir = tempfile::tempdir().expect("scratch dir");
    let scene = tiny_tree_scene_lb(&dir.path().join("lb"), 96, 64, 16, 16).expect("LB scene");
    let ambient = tiny_tree_scene(&dir.path().join("ambient"), 96, 64, 16, 1).expect("scene");
    let (_, ref_png) = reference_render(&scene).expect("reference render");
    let (_, ambient_png) = reference_render(&ambient).expect("ambient render");
    let mut farm = Farm::start(CoordinatorConfig::default())
        .await
        .expect("coordinator");
    let solves = Arc::new(AtomicUsize::new(0));
    for (i, inner) in [first, second].into_iter().enumerate() {
        farm.add_worker_with(Arc::new(Counting {
            inner,
            solves: solves.clone(),
        }))
        .await
        .unwrap_or_else(|e| panic!("worker {i}: {e}"));
    }
    let (status, _exr, png) = tokio::time::timeout(Duration::from_secs(300), farm.render(&scene))
        .await
        .expect("in time")
        .expect("render");
    let p = status.progress.as_ref().expect("progress");
    assert_eq!((p.tiles_done, p.tiles_total), (24, 24));
    let (gpu, cpu, amb) = (
        decode_png(&png),
        decode_png(&ref_png),
        decode_png(&ambient_png),
    );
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
    assert_eq!(solves.load(Ordering::SeqCst), 1, "species lighting solves");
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
    farm.shutdown().await.expect("shutdown");
}
