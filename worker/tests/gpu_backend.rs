//! The wgpu backend (`sylva_worker::backend::wgpu`) against the CPU backend and the CPU
//! reference: tiles of a procedural forest patch, ambient and lattice-Boltzmann lit (mean
//! absolute difference ≤ 1/255 after tone mapping), progressive passes (sample-range sums that
//! fold into the backend's own tile exactly), adapter selection, and a species LB solve on the
//! device. Set on lavapipe (Mesa llvmpipe); measured values are printed. The device set-up
//! and the shared scenes are the GPU pass tests' own (`shaders/tests/common`).

#[path = "../../shaders/tests/common/mod.rs"]
mod common;

use std::sync::Arc;

use common::gpu_or_skip;
use common::parity::{prepared_patch, prepared_patch_lb, relative_l2, tone_mapped_mean_abs};
use sylva_core::scene::ToneMapper;
use sylva_core::tile::{sample_passes, split_frame, Tile, TileSums};
use sylva_core::tonemap::to_display_srgb8;
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::wgpu::{open_backends, WgpuBackend};
use sylva_worker::backend::{Backend, BackendKind, WorkerScene};

#[test]
fn wgpu_backend_renders_the_same_tiles_as_the_cpu_backend() {
    let Some(ctx) = gpu_or_skip("wgpu_backend_renders_the_same_tiles_as_the_cpu_backend") else {
        return;
    };
    let index = Some(ctx.adapter.index);
    let gpu = WgpuBackend::open(index).expect("wgpu backend");
    let cpu = CpuBackend::new(Some(2)).expect("cpu backend");
    let info = gpu.describe();
    assert_eq!(info.backend, BackendKind::Wgpu);
    assert_eq!(info.adapter_name, ctx.adapter.name);
    let scene = WorkerScene {
        digest_hex: "ab".repeat(32),
        prepared: Arc::new(prepared_patch()),
    };
    let tiles = split_frame(
        scene.prepared.camera.width,
        scene.prepared.camera.height,
        48,
    );
    // Two calls with the same digest reuse the uploaded scene; both must give the CPU's image.
    for batch in [&tiles[..1], &tiles[1..]] {
        let from_gpu = gpu.render_tiles(&scene, batch).expect("gpu tiles");
        let from_cpu = cpu.render_tiles(&scene, batch).expect("cpu tiles");
        assert_eq!(from_gpu.len(), batch.len());
        for (g, c) in from_gpu.iter().zip(&from_cpu) {
            assert_eq!(g.tile, c.tile);
            let mean: f64 = g
                .combined
                .iter()
                .zip(&c.combined)
                .map(|(a, b)| {
                    let (a, b) = (
                        to_display_srgb8(*a, 0.0, ToneMapper::Aces),
                        to_display_srgb8(*b, 0.0, ToneMapper::Aces),
                    );
                    (0..3)
                        .map(|k| (a[k] as i32 - b[k] as i32).abs() as f64)
                        .sum::<f64>()
                        / 3.0
                })
                .sum::<f64>()
                / g.combined.len() as f64;
            assert!(mean <= 1.0, "tile {:?}: mean |Δ| {mean}/255", g.tile);
        }
    }
    let outside = Tile {
        x0: 90,
        y0: 0,
        width: 16,
        height: 16,
    };
    let err = gpu
        .render_tiles(&scene, &[outside])
        .expect_err("tile outside the image");
    assert!(err.to_string().contains("outside"), "{err}");
}

#[test]
fn open_backends_picks_the_requested_adapter_and_rejects_a_missing_one() {
    let Some(ctx) =
        gpu_or_skip("open_backends_picks_the_requested_adapter_and_rejects_a_missing_one")
    else {
        return;
    };
    let one = open_backends(Some(ctx.adapter.index)).expect("the test adapter opens");
    assert_eq!(one.len(), 1);
    assert_eq!(one[0].describe().adapter_name, ctx.adapter.name);
    let count = sylva_shaders::enumerate_adapters().len();
    let err = open_backends(Some(count + 3))
        .err()
        .expect("no such adapter");
    assert!(err.to_string().contains("requested"), "{err}");
}

#[test]
fn wgpu_backend_renders_lb_lit_tiles_like_the_cpu_backend() {
    let test = "wgpu_backend_renders_lb_lit_tiles_like_the_cpu_backend";
    let Some(ctx) = gpu_or_skip(test) else {
        return;
    };
    let gpu = WgpuBackend::open(Some(ctx.adapter.index)).expect("wgpu backend");
    let cpu = CpuBackend::new(Some(2)).expect("cpu backend");
    let scene = WorkerScene {
        digest_hex: "cd".repeat(32),
        prepared: Arc::new(prepared_patch_lb()),
    };
    let tiles = split_frame(
        scene.prepared.camera.width,
        scene.prepared.camera.height,
        48,
    );
    let from_gpu = gpu
        .render_tiles(&scene, &tiles)
        .expect("gpu renders LB tiles");
    let from_cpu = cpu.render_tiles(&scene, &tiles).expect("cpu tiles");
    for (g, c) in from_gpu.iter().zip(&from_cpu) {
        assert_eq!(g.tile, c.tile);
        let mean = tone_mapped_mean_abs(&c.combined, &g.combined);
        assert!(mean <= 1.0, "tile {:?}: mean |Δ| {mean}/255", g.tile);
        let lb: f32 = g.indirect.iter().map(|p| p[0] + p[1] + p[2]).sum();
        assert!(lb > 0.0, "tile {:?}: black LB layer", g.tile);
    }
}

/// The species solve (`LbSpeciesLight::solve_with_solver`) with every channel on the device
/// matches the CPU reference's `LbSpeciesLight::solve`: the same key, frame and basis, and every
/// field (sky and each sun basis direction, per channel) within a relative L2 of 1e-4. Settings:
/// a procedural maple on a 16³ lattice, f32 storage (so that f16 rounding of nearly equal values
/// does not hide solver differences), and a relative-change tolerance of 1e-7 so that the GPU's
/// relative-change-only stopping test and the CPU's (relative change and energy balance) stop
/// at practically the same steady state. Set on lavapipe; measured values are printed.
#[test]
fn gpu_species_solve_matches_the_cpu_species_solve() {
    use sylva_core::lb::field::Precision;
    use sylva_core::lb::settings::LightingSettings;
    use sylva_core::lb::species::{LbSpeciesLight, SceneLights};

    let test = "gpu_species_solve_matches_the_cpu_species_solve";
    let Some(ctx) = gpu_or_skip(test) else {
        return;
    };
    let scene = sylva_core::scene::Scene::from_toml_str(
        r#"
[[species]]
name = "maple"
procedural = { preset = "red_maple", seed = 5 }

[[instances]]
species = "maple"
position = [0.0, 0.0, 0.0]

[camera]
position = [1.0, -9.0, 4.0]
look_at = [0.0, 2.0, 6.0]
width = 16
height = 16
"#,
    )
    .expect("scene parses");
    let model = sylva_core::species::load(&scene.species[0]).expect("species");
    let settings = LightingSettings {
        lattice_size: 16,
        precision: Precision::F32,
        tolerance: 1e-7,
        max_steps: Some(20_000),
        ..LightingSettings::default()
    };
    let lights = SceneLights::from_scene(&scene);
    let t0 = std::time::Instant::now();
    let (cpu, stats) =
        LbSpeciesLight::solve(&model, &settings, &lights, &mut |_| {}).expect("CPU solve");
    let cpu_s = t0.elapsed().as_secs_f64();
    assert!(
        stats.solves.iter().all(|s| s.report.converged),
        "CPU solve converged"
    );
    let backend = WgpuBackend::open(Some(ctx.adapter.index)).expect("wgpu backend");
    let t0 = std::time::Instant::now();
    let mut calls = 0;
    let gpu = backend
        .solve_lb(&model, &settings, &lights, &mut |_| calls += 1)
        .expect("GPU solve");
    let gpu_s = t0.elapsed().as_secs_f64();
    assert_eq!(
        calls,
        stats.solves.len() + 1,
        "progress after every channel solve"
    );
    assert_eq!(gpu.key(), cpu.key());
    assert_eq!(gpu.frame(), cpu.frame());
    let ((cpu_sky, cpu_basis), (gpu_sky, gpu_basis)) = (cpu.fields(), gpu.fields());
    assert_eq!(cpu_basis.len(), gpu_basis.len());
    assert!(!cpu_basis.is_empty());
    let mut worst = 0.0f64;
    let fields = std::iter::once(("sky".to_string(), cpu_sky, gpu_sky)).chain(
        cpu_basis.iter().zip(gpu_basis).map(|(c, g)| {
            assert_eq!(c.direction, g.direction);
            (format!("sun e{}", c.direction), &c.field, &g.field)
        }),
    );
    for (label, c, g) in fields {
        for channel in 0..3 {
            let cpu_values: Vec<f64> = c.channel(channel).iter().map(|&v| f64::from(v)).collect();
            let err = relative_l2(&g.channel(channel), &cpu_values);
            worst = worst.max(err);
            assert!(
                cpu_values.iter().any(|&v| v > 0.0),
                "{label} channel {channel}: the CPU field is empty"
            );
            assert!(
                err <= 1e-4,
                "{label} channel {channel}: relative L2 {err:.3e}"
            );
        }
    }
    eprintln!(
        "{test}: {} fields × 3 channels, worst relative L2 {worst:.3e}; CPU {cpu_s:.2} s, GPU \
         {gpu_s:.2} s, on {}",
        1 + cpu_basis.len(),
        ctx.adapter.name
    );
}

#[test]
fn wgpu_backend_refuses_path_traced_tiles_as_unsupported_naming_the_integrator() {
    let Some(ctx) =
        gpu_or_skip("wgpu_backend_refuses_path_traced_tiles_as_unsupported_naming_the_integrator")
    else {
        return;
    };
    let gpu = WgpuBackend::open(Some(ctx.adapter.index)).expect("wgpu backend");
    let mut prepared = prepared_patch();
    prepared.scene.render.integrator = sylva_core::scene::Integrator::Path;
    let scene = WorkerScene {
        digest_hex: "cd".repeat(32),
        prepared: Arc::new(prepared),
    };
    let tile = Tile {
        x0: 0,
        y0: 0,
        width: 8,
        height: 8,
    };
    // A progressive pass of the scene is refused the same way.
    match gpu.render_tile_samples(&scene, tile, 0..1) {
        Err(e @ sylva_worker::backend::BackendError::Unsupported(_)) => {
            assert!(e.to_string().contains("path"), "{e}");
        }
        other => panic!(
            "expected an unsupported error, got {:?}",
            other.map(|s| s.samples)
        ),
    }
    match gpu.render_tiles(&scene, &[tile]) {
        Err(e @ sylva_worker::backend::BackendError::Unsupported(_)) => {
            assert!(e.to_string().contains("path"), "{e}");
            // The kind the coordinator acts on: keep the task off this worker, count it
            // against nobody.
            let failure = sylva_worker::failure::TaskFailure::from(e);
            assert_eq!(
                failure.kind,
                sylva_worker::failure::FailureKind::Unsupported
            );
        }
        other => panic!(
            "expected an unsupported error, got {:?}",
            other.map(|v| v.len())
        ),
    }
}

#[test]
fn wgpu_backend_renders_progressive_passes_that_fold_into_its_own_tile_and_the_cpus() {
    let test = "wgpu_backend_renders_progressive_passes_that_fold_into_its_own_tile_and_the_cpus";
    let Some(ctx) = gpu_or_skip(test) else {
        return;
    };
    let gpu = WgpuBackend::open(Some(ctx.adapter.index)).expect("wgpu backend");
    let cpu = CpuBackend::new(Some(2)).expect("cpu backend");
    // The LB-lit patch at 8 samples per pixel (four passes); the preparation (geometry and
    // species lighting) does not depend on the sample count.
    let mut prepared = prepared_patch_lb();
    prepared.scene.render.samples_per_pixel = 8;
    let scene = WorkerScene {
        digest_hex: "ef".repeat(32),
        prepared: Arc::new(prepared),
    };
    let spp = 8;
    let tile = Tile {
        x0: 32,
        y0: 16,
        width: 32,
        height: 32,
    };
    let mut folded = TileSums::empty(tile, 0);
    for pass in sample_passes(spp) {
        let sums = gpu
            .render_tile_samples(&scene, tile, pass.clone())
            .expect("a pass on the device");
        assert_eq!((sums.tile, sums.samples.clone()), (tile, pass));
        sums.check_plausible().expect("plausible sums");
        folded.fold(&sums);
    }
    let progressive = folded.finish(spp);
    let one_pass = gpu.render_tiles(&scene, &[tile]).expect("gpu tile");
    assert!(
        progressive == one_pass[0],
        "the folded passes differ from the backend's single-pass tile"
    );
    let reference = cpu.render_tiles(&scene, &[tile]).expect("cpu tile");
    let mean = tone_mapped_mean_abs(&reference[0].combined, &progressive.combined);
    eprintln!(
        "{test}: folded GPU passes vs the CPU tile: tone-mapped mean |Δ| = {mean:.4}/255 on {}",
        ctx.adapter.name
    );
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
}
