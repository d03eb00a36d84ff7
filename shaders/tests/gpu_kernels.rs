//! GPU kernels against the CPU references and against analytic answers (lb-model §10).
//! Tolerances were set on Mesa's lavapipe (llvmpipe, Vulkan) and are stated per test.

mod common;

use common::gpu_or_skip;
use common::parity::relative_l2;
use sylva_core::lb::lattice;
use sylva_core::lb::solver::VolumeSource;
use sylva_core::lb::sun::beam_fluxes;
use sylva_core::lb::{
    AbsorptionMode, ChannelOptics, Dims, Extinction, Medium, ScatterParams, Solver, SolverConfig,
    Sources, SunForm,
};
use sylva_core::scene::ToneMapper;
use sylva_core::tonemap::to_display_srgb8;
use sylva_shaders::enumerate_adapters;
use sylva_shaders::lb::GpuLbSolver;
use sylva_shaders::tonemap::{GpuToneMap, ToneMapInput};

/// A small deterministic generator for test inputs (SplitMix64).
struct TestRng(u64);
impl TestRng {
    fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }
}

#[test]
fn enumerate_adapters_lists_the_adapter_the_tests_use() {
    let Some(ctx) = gpu_or_skip("enumerate_adapters_lists_the_adapter_the_tests_use") else {
        return;
    };
    let all = enumerate_adapters();
    assert!(all
        .iter()
        .any(|a| a.name == ctx.adapter.name && a.backend == ctx.adapter.backend));
    for (i, a) in all.iter().enumerate() {
        assert_eq!(a.index, i);
        assert!(a.max_storage_binding_size_bytes > 0 && a.max_buffer_size_bytes > 0);
    }
}

/// Parity tolerance: ≤ 1/255 per channel against `to_display_srgb8` of the block mean
/// (set on lavapipe; the GPU's `pow` may round a value on an 8-bit boundary the other way).
#[test]
fn tonemap_kernel_matches_cpu_display_transform_within_one_step() {
    let Some(ctx) = gpu_or_skip("tonemap_kernel_matches_cpu_display_transform_within_one_step")
    else {
        return;
    };
    let tonemap = GpuToneMap::new(ctx).expect("tonemap pipeline");
    let mut rng = TestRng(7);
    let (w, h) = (37u32, 21u32);
    for s in [1u32, 2, 3] {
        let mut samples: Vec<[f32; 3]> = (0..(w * h * s * s))
            .map(|_| [0; 3].map(|_| (rng.next_f32() * 8.0).powi(2) * 0.25))
            .collect();
        samples[0] = [f32::NAN, f32::INFINITY, -2.0];
        for (mapper, ev) in [
            (ToneMapper::Aces, 0.0),
            (ToneMapper::Reinhard, 1.5),
            (ToneMapper::Clamp, -2.0),
        ] {
            let input = ToneMapInput {
                linear_rgb: &samples,
                out_width_px: w,
                out_height_px: h,
                samples_per_side: s,
                exposure_ev: ev,
                mapper,
            };
            let gpu = tonemap.run(ctx, &input).expect("tonemap run");
            let mut worst = 0i32;
            let mut exact = 0usize;
            for y in 0..h {
                for x in 0..w {
                    let mut sum = [0.0f32; 3];
                    for sy in 0..s {
                        for sx in 0..s {
                            let v = samples[((y * s + sy) * w * s + x * s + sx) as usize];
                            for c in 0..3 {
                                sum[c] += v[c];
                            }
                        }
                    }
                    let mean = sum.map(|v| v / (s * s) as f32);
                    let cpu = to_display_srgb8(mean, ev, mapper);
                    let got = gpu[(y * w + x) as usize];
                    let diff = (0..3)
                        .map(|c| (cpu[c] as i32 - got[c] as i32).abs())
                        .max()
                        .unwrap_or(0);
                    worst = worst.max(diff);
                    exact += usize::from(diff == 0);
                }
            }
            assert!(
                worst <= 1,
                "{mapper:?} ev {ev} s {s}: worst difference {worst}/255"
            );
            assert!(
                exact * 100 >= (w * h) as usize * 99,
                "{mapper:?}: only {exact} exact pixels"
            );
        }
    }
}

#[test]
fn tonemap_kernel_rejects_a_sample_count_that_does_not_match_the_size() {
    let Some(ctx) =
        gpu_or_skip("tonemap_kernel_rejects_a_sample_count_that_does_not_match_the_size")
    else {
        return;
    };
    let tonemap = GpuToneMap::new(ctx).expect("tonemap pipeline");
    let input = ToneMapInput {
        linear_rgb: &[[0.0; 3]; 5],
        out_width_px: 2,
        out_height_px: 2,
        samples_per_side: 1,
        exposure_ev: 0.0,
        mapper: ToneMapper::Aces,
    };
    let err = tonemap
        .run(ctx, &input)
        .expect_err("5 samples cannot fill 2x2 pixels");
    assert!(err.to_string().contains("expected 4"), "{err}");
}

fn slab_sources(inflow_direction: usize) -> Sources {
    let mut inflow = [0.0; 19];
    inflow[inflow_direction] = 1.0;
    Sources {
        inflow,
        ..Sources::default()
    }
}

fn fixed_steps(steps: u32, mode: AbsorptionMode, periodic: [bool; 3]) -> SolverConfig {
    SolverConfig {
        mode,
        periodic,
        max_steps: steps,
        tolerance: 0.0,
        check_interval: 8,
        warm_start: false,
        ..SolverConfig::default()
    }
}

fn material(sigma_a: f64, sigma_s: f64, g: f64) -> ScatterParams {
    ScatterParams {
        sigma_a,
        sigma_s,
        g,
    }
}

/// lb-model §10 T8: a beam through N collision sites (Sink, σ_s = 0) keeps (1 − σ_a)^N; N = 40,
/// σ_a = 0.1 → 0.014781 (φ carries |e_m|, so √2 times that for the diagonal beam). Axis and
/// face-diagonal beams, with the 19 planes split over 3 buffers as a 128³ lattice is on
/// lavapipe's 128 MiB bindings. Tolerance 1e-5 relative (f32 on lavapipe).
#[test]
fn lb_kernel_beam_follows_beer_lambert_through_a_slab() {
    let Some(ctx) = gpu_or_skip("lb_kernel_beam_follows_beer_lambert_through_a_slab") else {
        return;
    };
    let dims = Dims {
        nx: 4,
        ny: 4,
        nz: 44,
    };
    let solver = GpuLbSolver::new(ctx, dims.sites() as u64, Some(7)).expect("lb pipeline");
    assert_eq!(solver.split().buffer_count(), 3);
    let mut medium = Medium::empty(dims);
    for (i, d) in medium.green.iter_mut().enumerate() {
        let z = i / (dims.nx * dims.ny);
        *d = if (1..=40).contains(&z) { 1.0 } else { 0.0 };
    }
    let optics = ChannelOptics::single(material(0.1, 0.0, 0.0));
    let config = fixed_steps(80, AbsorptionMode::Sink, [true, true, false]);
    for (m, length) in [(5usize, 1.0), (15, std::f64::consts::SQRT_2)] {
        let expected = 0.9f64.powi(40) * length;
        let report = solver
            .solve(ctx, &medium, &optics, &slab_sources(m), &config)
            .expect("lb solve");
        assert_eq!(report.steps, 80);
        for z in 41..dims.nz {
            for i in 0..(dims.nx * dims.ny) {
                let phi = report.phi[z * dims.nx * dims.ny + i] as f64;
                assert!(
                    (phi / expected - 1.0).abs() < 1e-5,
                    "m={m} z={z}: φ {phi} vs {expected}"
                );
            }
        }
        let before = report.phi[0] as f64;
        assert!(
            (before - length).abs() < 1e-6,
            "m={m}: φ before the slab {before}"
        );
    }
}

/// lb-model §10 T12: a brown wall (d = 1, g = −1, σ_t = 1, Sink) reflects 1 − σ_a straight back
/// and transmits nothing: φ = 1 + 0.7 in front of it, 0 behind it (σ_a = 0.3).
#[test]
fn lb_kernel_brown_wall_bounces_back_one_minus_sigma_a() {
    let Some(ctx) = gpu_or_skip("lb_kernel_brown_wall_bounces_back_one_minus_sigma_a") else {
        return;
    };
    let dims = Dims {
        nx: 3,
        ny: 3,
        nz: 6,
    };
    let solver = GpuLbSolver::new(ctx, dims.sites() as u64, None).expect("lb pipeline");
    let layer = |i: usize| i / (dims.nx * dims.ny);
    let mut medium = Medium::empty(dims);
    medium.brown = (0..dims.sites())
        .map(|i| if layer(i) == 3 { 1.0 } else { 0.0 })
        .collect();
    // Green optics would scatter isotropically; only the brown class may act here.
    let optics = ChannelOptics {
        green: material(0.9, 0.1, 0.0),
        brown: ScatterParams::brown(0.7),
    };
    let config = fixed_steps(24, AbsorptionMode::Sink, [true, true, false]);
    let report = solver
        .solve(ctx, &medium, &optics, &slab_sources(5), &config)
        .expect("lb solve");
    for (i, phi) in report.phi.iter().enumerate() {
        let expected = match layer(i) {
            0..=2 => 1.7,
            3 => 1.0,
            _ => 0.0,
        };
        assert!(
            (phi - expected).abs() < 1e-6,
            "site {i} (z {}): φ {phi} vs {expected}",
            layer(i)
        );
    }
}

/// lb-model §10 T13: with d ≡ 0 every direction's inflow streams through unchanged: after one step
/// only the inflow sets are lit, and after max(n) steps φ ≡ Σ |e_m| F_m everywhere (all faces
/// open).
#[test]
fn lb_kernel_empty_lattice_passes_inflow_through_unchanged() {
    let Some(ctx) = gpu_or_skip("lb_kernel_empty_lattice_passes_inflow_through_unchanged") else {
        return;
    };
    let dims = Dims {
        nx: 5,
        ny: 4,
        nz: 6,
    };
    let solver = GpuLbSolver::new(ctx, dims.sites() as u64, None).expect("lb pipeline");
    let medium = Medium::empty(dims);
    let optics = ChannelOptics::single(material(0.5, 0.5, 0.3));
    let mut sources = Sources::default();
    for (m, f) in sources.inflow.iter_mut().enumerate().skip(1) {
        *f = 0.25 + m as f64 / 16.0;
    }
    let length = |m: usize| {
        if m <= 6 {
            1.0
        } else {
            std::f64::consts::SQRT_2
        }
    };
    let total: f64 = (1..19).map(|m| length(m) * sources.inflow[m]).sum();
    let one = solver
        .solve(
            ctx,
            &medium,
            &optics,
            &sources,
            &fixed_steps(1, AbsorptionMode::Reemit, [false; 3]),
        )
        .expect("lb solve");
    let size = [dims.nx, dims.ny, dims.nz];
    for (i, phi) in one.phi.iter().enumerate() {
        let r = [
            i % dims.nx,
            (i / dims.nx) % dims.ny,
            i / (dims.nx * dims.ny),
        ];
        let expected: f64 = (1..19)
            .filter(|&m| {
                let e = lattice::E[m];
                (0..3).any(|a| {
                    let s = r[a] as i32 - e[a];
                    s < 0 || s >= size[a] as i32
                })
            })
            .map(|m| length(m) * sources.inflow[m])
            .sum();
        assert!(
            (*phi as f64 - expected).abs() < 1e-5,
            "site {r:?}: φ {phi} vs {expected}"
        );
    }
    let steady = solver
        .solve(
            ctx,
            &medium,
            &optics,
            &sources,
            &fixed_steps(6, AbsorptionMode::Reemit, [false; 3]),
        )
        .expect("lb solve");
    assert!(
        steady
            .phi
            .iter()
            .all(|phi| (*phi as f64 - total).abs() < 1e-4),
        "not Σ F = {total}"
    );
    // One transport sweep marches every lattice line of every direction from its entry face, so
    // on the empty lattice one sweep and one step already give the steady state everywhere; a
    // line start missed or a site marched twice would leave a site off it.
    let swept = solver
        .solve(
            ctx,
            &medium,
            &optics,
            &sources,
            &SolverConfig {
                warm_start: true,
                max_sweeps: 1,
                ..fixed_steps(1, AbsorptionMode::Sink, [false; 3])
            },
        )
        .expect("lb solve with a sweep");
    assert_eq!((swept.sweeps, swept.steps), (1, 1));
    for (i, phi) in swept.phi.iter().enumerate() {
        assert!(
            (*phi as f64 - total).abs() < 1e-4,
            "site {i} after one sweep: φ {phi}, not Σ F = {total}"
        );
    }
}

/// A small tree-like medium: a crown of varying leaf density over a bark trunk, on a lattice with
/// an empty margin, lit by a split sun beam and an isotropic sky.
fn tree_problem(dims: Dims) -> (Medium, Sources) {
    let mut medium = Medium::empty(dims);
    medium.brown = vec![0.0; dims.sites()];
    let c = [
        dims.nx as f64 / 2.0,
        dims.ny as f64 / 2.0,
        dims.nz as f64 * 0.6,
    ];
    let radius = dims.nx as f64 * 0.35;
    let mut rng = TestRng(11);
    for z in 0..dims.nz {
        for y in 0..dims.ny {
            for x in 0..dims.nx {
                let i = dims.index(x, y, z);
                let p = [x as f64 - c[0], y as f64 - c[1], (z as f64 - c[2]) * 1.3];
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                let leaf = if r < radius {
                    0.8 * rng.next_f32()
                } else {
                    0.0
                };
                let trunk = p[0].abs() < 1.5 && p[1].abs() < 1.5 && (z as f64) < c[2];
                let bark = if trunk { 0.9 } else { 0.0 };
                medium.green[i] = leaf.min(1.0 - bark as f32);
                medium.brown[i] = bark as f32;
            }
        }
    }
    let mut sources = Sources::default();
    let travel = [0.3f64, -0.2, -0.933];
    let norm = (travel.iter().map(|v| v * v).sum::<f64>()).sqrt();
    let travel = travel.map(|v| v / norm);
    for (m, flux) in beam_fluxes(SunForm::Split, travel, 1.0) {
        sources.inflow[m] += flux
            / if m <= 6 {
                1.0
            } else {
                std::f64::consts::SQRT_2
            };
    }
    for m in 1..19 {
        let ez = lattice::E[m][2];
        let w = lattice::W[m];
        sources.inflow[m] += match ez {
            -1 => 4.0 * 0.3 * w,
            0 => 2.0 * 0.3 * w,
            _ => 0.0,
        };
    }
    (medium, sources)
}

/// Parity with `sylva_core::lb::Solver<f32>` step by step: leaf HG (the stand-in optics of
/// lb-model §7, green channel: dense kernel) and bark bounce-back in Sink mode, and isotropic
/// leaves with per-direction extinction in Reemit mode, 3-buffer split. Tolerance: relative L2
/// of φ ≤ 1e-4 (set on lavapipe; measured values are printed).
#[test]
fn lb_kernel_matches_cpu_solver_step_for_step() {
    let Some(ctx) = gpu_or_skip("lb_kernel_matches_cpu_solver_step_for_step") else {
        return;
    };
    let dims = Dims {
        nx: 20,
        ny: 18,
        nz: 24,
    };
    let (medium, sources) = tree_problem(dims);
    let solver = GpuLbSolver::new(ctx, dims.sites() as u64, Some(8)).expect("lb pipeline");
    let leaf = ScatterParams::from_leaf(0.114, 0.107, 1.0).expect("leaf optics");
    let cases = [
        (
            ChannelOptics {
                green: leaf,
                brown: ScatterParams::brown(0.2),
            },
            AbsorptionMode::Sink,
            Extinction::PerStep,
            0.0,
        ),
        (
            ChannelOptics {
                green: material(0.2, 0.7, 0.0),
                brown: material(0.5, 0.3, 0.6),
            },
            AbsorptionMode::Reemit,
            Extinction::PerDirection,
            0.0,
        ),
        (
            ChannelOptics {
                green: leaf,
                brown: ScatterParams::brown(0.2),
            },
            AbsorptionMode::Sink,
            Extinction::PerStep,
            0.35,
        ),
    ];
    let mut sink_without_ground: Option<Vec<f32>> = None;
    for (optics, mode, extinction, ground_albedo) in cases {
        let sources = Sources {
            ground_albedo,
            ..sources.clone()
        };
        let steps = 70;
        let config = SolverConfig {
            extinction,
            ..fixed_steps(steps, mode, [false; 3])
        };
        let mut cpu = Solver::<f32>::new(&medium, &optics, &sources, &config).expect("cpu solver");
        for _ in 0..steps {
            cpu.step();
        }
        let gpu = solver
            .solve(ctx, &medium, &optics, &sources, &config)
            .expect("gpu solve");
        assert_eq!(gpu.steps, steps);
        let err = relative_l2(&gpu.phi, cpu.phi());
        eprintln!(
            "{mode:?} {extinction:?} ground {ground_albedo}: relative L2 of φ after {steps} steps \
             = {err:.3e} on {}",
            ctx.adapter.name
        );
        assert!(err <= 1e-4, "{mode:?}: relative L2 {err}");
        assert!(cpu.phi().iter().any(|p| *p > 0.1), "the problem is lit");
        if mode == AbsorptionMode::Sink && ground_albedo == 0.0 {
            sink_without_ground = Some(gpu.phi.clone());
        } else if let (true, Some(dark)) = (ground_albedo > 0.0, &sink_without_ground) {
            let cpu_f64: Vec<f64> = dark.iter().map(|v| f64::from(*v)).collect();
            let effect = relative_l2(&gpu.phi, &cpu_f64);
            assert!(
                effect > 1e-3,
                "the ground bounce should change φ (relative {effect})"
            );
        }
    }
}

/// The warm start (the uncollided boundary field, lb-model §4.5) matches the CPU solver's
/// `warm_start_uncollided`, seen through φ after a few steps: relative L2 ≤ 1e-4 (lavapipe).
#[test]
fn lb_kernel_warm_start_matches_the_cpu_uncollided_field() {
    let Some(ctx) = gpu_or_skip("lb_kernel_warm_start_matches_the_cpu_uncollided_field") else {
        return;
    };
    let dims = Dims {
        nx: 18,
        ny: 16,
        nz: 22,
    };
    let (medium, sources) = tree_problem(dims);
    let solver = GpuLbSolver::new(ctx, dims.sites() as u64, Some(10)).expect("lb pipeline");
    let optics = ChannelOptics {
        green: ScatterParams::from_leaf(0.055, 0.038, 1.0).expect("leaf optics"),
        brown: ScatterParams::brown(0.2),
    };
    for extinction in [Extinction::PerStep, Extinction::PerDirection] {
        let steps = 3;
        // The uncollided start, not the transport sweeps that replace it by default in sink mode.
        let config = SolverConfig {
            extinction,
            warm_start: true,
            max_sweeps: 0,
            ..fixed_steps(steps, AbsorptionMode::Sink, [false; 3])
        };
        let mut cpu = Solver::<f32>::new(&medium, &optics, &sources, &config).expect("cpu solver");
        cpu.warm_start_uncollided();
        for _ in 0..steps {
            cpu.step();
        }
        let cold = solver
            .solve(
                ctx,
                &medium,
                &optics,
                &sources,
                &SolverConfig {
                    warm_start: false,
                    ..config.clone()
                },
            )
            .expect("gpu solve");
        let gpu = solver
            .solve(ctx, &medium, &optics, &sources, &config)
            .expect("gpu solve");
        let err = relative_l2(&gpu.phi, cpu.phi());
        let effect = relative_l2(&cold.phi, cpu.phi());
        eprintln!(
            "warm start {extinction:?}: relative L2 of φ after {steps} steps = {err:.3e} (cold \
             start differs by {effect:.3e}) on {}",
            ctx.adapter.name
        );
        assert!(err <= 1e-4, "relative L2 {err}");
        assert!(
            effect > 0.1,
            "the warm start should matter after {steps} steps ({effect})"
        );
    }
}

/// Parity at steady state: the CPU solver's `run()` (warm start, both criteria) against the GPU
/// solve from zero to the same relative-change tolerance. Relative L2 of φ ≤ 1e-4 (lavapipe).
#[test]
fn lb_kernel_reaches_the_cpu_steady_state() {
    let Some(ctx) = gpu_or_skip("lb_kernel_reaches_the_cpu_steady_state") else {
        return;
    };
    let dims = Dims {
        nx: 16,
        ny: 16,
        nz: 20,
    };
    let (medium, sources) = tree_problem(dims);
    let solver = GpuLbSolver::new(ctx, dims.sites() as u64, None).expect("lb pipeline");
    let optics = ChannelOptics {
        green: ScatterParams::from_leaf(0.055, 0.038, 1.0).expect("leaf optics"),
        brown: ScatterParams::brown(0.2),
    };
    let config = SolverConfig {
        tolerance: 1e-7,
        ..SolverConfig::default()
    };
    let mut cpu = Solver::<f32>::new(&medium, &optics, &sources, &config).expect("cpu solver");
    let cpu_report = cpu.run();
    assert!(cpu_report.converged);
    let gpu = solver
        .solve(ctx, &medium, &optics, &sources, &config)
        .expect("gpu solve");
    assert!(gpu.converged, "GPU did not converge in {} steps", gpu.steps);
    let err = relative_l2(&gpu.phi, cpu.phi());
    eprintln!(
        "steady state: CPU {} steps, GPU {} steps, relative L2 of φ = {err:.3e} on {}",
        cpu_report.steps, gpu.steps, ctx.adapter.name
    );
    assert!(err <= 1e-4, "relative L2 {err}");
}

/// The transport-sweep start on the device (the CPU's `sweep_start`, lb-model §11): on the tree
/// problem with a dense leaf kernel, bark and a reflecting ground, split over 3 buffers, the
/// solve from sweeps reaches the steady state of the solve without them (relative L2 of φ ≤ 1e-4,
/// lavapipe) in at most half the steps, and matches the CPU's `run()`, which also starts with
/// sweeps (relative L2 ≤ 1e-4). On this small lattice light crosses in a few dozen steps; on a
/// crown's 128³ box the saving is larger (BENCHMARKS.md).
#[test]
fn lb_kernel_sweep_start_reaches_the_steady_state_in_fewer_steps() {
    let Some(ctx) = gpu_or_skip("lb_kernel_sweep_start_reaches_the_steady_state_in_fewer_steps")
    else {
        return;
    };
    let dims = Dims {
        nx: 18,
        ny: 16,
        nz: 22,
    };
    let (medium, sources) = tree_problem(dims);
    let solver = GpuLbSolver::new(ctx, dims.sites() as u64, Some(7)).expect("lb pipeline");
    let optics = ChannelOptics {
        green: ScatterParams::from_leaf(0.114, 0.107, 1.0).expect("leaf optics"),
        brown: ScatterParams::brown(0.2),
    };
    for (ground_albedo, extinction) in [(0.0, Extinction::PerStep), (0.3, Extinction::PerDirection)]
    {
        let sources = Sources {
            ground_albedo,
            ..sources.clone()
        };
        let config = SolverConfig {
            tolerance: 1e-7,
            extinction,
            ..SolverConfig::default()
        };
        let swept = solver
            .solve(ctx, &medium, &optics, &sources, &config)
            .expect("gpu solve with sweeps");
        let stepped = solver
            .solve(
                ctx,
                &medium,
                &optics,
                &sources,
                &SolverConfig {
                    max_sweeps: 0,
                    ..config.clone()
                },
            )
            .expect("gpu solve from the uncollided field");
        let mut cpu = Solver::<f32>::new(&medium, &optics, &sources, &config).expect("cpu solver");
        let cpu_report = cpu.run();
        let stepped_f64: Vec<f64> = stepped.phi.iter().map(|&v| f64::from(v)).collect();
        let err = relative_l2(&swept.phi, &stepped_f64);
        let err_cpu = relative_l2(&swept.phi, cpu.phi());
        eprintln!(
            "ground {ground_albedo} {extinction:?}: GPU {} sweeps + {} steps vs {} steps without \
             sweeps (CPU {} sweeps + {} steps); relative L2 of φ {err:.3e} to the unswept GPU \
             solve, {err_cpu:.3e} to the CPU, on {}",
            swept.sweeps,
            swept.steps,
            stepped.steps,
            cpu_report.sweeps,
            cpu_report.steps,
            ctx.adapter.name
        );
        assert!(swept.converged && stepped.converged);
        assert!(swept.sweeps >= 2, "{} sweeps", swept.sweeps);
        // The swept state is already steady: the first check or the one after it stops.
        assert!(
            swept.steps <= 2 * config.check_interval,
            "{} steps after the sweeps",
            swept.steps
        );
        assert_eq!(stepped.sweeps, 0);
        assert!(
            swept.steps * 2 <= stepped.steps,
            "{} steps after the sweeps, {} without",
            swept.steps,
            stepped.steps
        );
        assert!(err <= 1e-4, "relative L2 to the unswept solve {err}");
        assert!(err_cpu <= 1e-4, "relative L2 to the CPU {err_cpu}");
    }
}

/// Inputs the GPU solver does not implement are refused, not approximated.
#[test]
fn lb_kernel_refuses_volume_sources() {
    let Some(ctx) = gpu_or_skip("lb_kernel_refuses_volume_sources") else {
        return;
    };
    let dims = Dims::cube(4);
    let solver = GpuLbSolver::new(ctx, dims.sites() as u64, None).expect("lb pipeline");
    let sources = Sources {
        volume: vec![VolumeSource {
            sites: vec![(0, 1.0)],
            weights: [1.0 / 18.0; 19],
        }],
        ..slab_sources(6)
    };
    let err = solver
        .solve(
            ctx,
            &Medium::empty(dims),
            &ChannelOptics::single(material(0.1, 0.1, 0.0)),
            &sources,
            &SolverConfig::default(),
        )
        .expect_err("volume sources are not supported on the GPU");
    assert!(err.to_string().contains("volume sources"), "{err}");
}

/// The one material model on the device (lb-model §5.1): a paper birch, whose bark texture is
/// nearly white and whose leaves are cut out of their cards, solved species-wide through
/// `GpuChannelSolver` matches the CPU species solve field by field (sky and every sun basis
/// direction, per channel) within a relative L2 of 1e-4. Both receive the optics that
/// `SpeciesMaterial::optics` derives from the textures, so the brown sites carry the bark's
/// albedo, not the leaves'. 16³ lattice, f32 fields, tolerance 1e-7 (as the worker's species
/// parity test); set on lavapipe, measured values are printed.
#[test]
fn gpu_species_solve_with_texture_optics_matches_the_cpu_species_solve() {
    use sylva_core::lb::field::Precision;
    use sylva_core::lb::settings::LightingSettings;
    use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
    use sylva_core::lb::SpeciesMaterial;
    use sylva_shaders::lb::GpuChannelSolver;

    let test = "gpu_species_solve_with_texture_optics_matches_the_cpu_species_solve";
    let Some(ctx) = gpu_or_skip(test) else {
        return;
    };
    let def = sylva_core::scene::SpeciesDef {
        name: "birch".into(),
        procedural: Some(sylva_core::scene::ProceduralRecipe {
            preset: "paper_birch".into(),
            seed: 3,
        }),
        mesh: None,
        gltf: None,
    };
    let model = sylva_core::species::load(&def).expect("species");
    let settings = LightingSettings {
        lattice_size: 16,
        precision: Precision::F32,
        tolerance: 1e-7,
        max_steps: Some(20_000),
        ..LightingSettings::default()
    };
    let optics = SpeciesMaterial::of(&model)
        .optics(&settings)
        .expect("texture optics");
    for c in 0..3 {
        let o = optics.channels[c];
        assert_eq!(o.brown.g, -1.0);
        assert!(
            o.brown.sigma_s > o.green.sigma_s + 0.1,
            "channel {c}: birch bark scatters {} against its leaves' {}",
            o.brown.sigma_s,
            o.green.sigma_s
        );
    }
    let (el, az) = (45f32.to_radians(), 30f32.to_radians());
    let lights = SceneLights {
        direction_to_sun: [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()],
        sun_irradiance: [3.0, 2.85, 2.6],
        sky_radiance: [0.35, 0.45, 0.65],
        ground_albedo: [0.16, 0.13, 0.08],
    };
    let (cpu, stats) =
        LbSpeciesLight::solve(&model, &settings, &lights, &mut |_| {}).expect("CPU solve");
    assert!(stats.solves.iter().all(|s| s.report.converged));
    let solver =
        GpuLbSolver::new(ctx, u64::from(settings.lattice_size).pow(3), None).expect("lb pipeline");
    let channel = GpuChannelSolver {
        ctx,
        solver: &solver,
    };
    let (gpu, _) =
        LbSpeciesLight::solve_with_solver(&model, &settings, &lights, &mut |_| {}, &channel)
            .expect("GPU solve");
    assert_eq!(gpu.key(), cpu.key());
    let ((cpu_sky, cpu_basis), (gpu_sky, gpu_basis)) = (cpu.fields(), gpu.fields());
    assert_eq!(cpu_basis.len(), gpu_basis.len());
    assert!(!cpu_basis.is_empty());
    let mut worst = 0.0f64;
    let pairs = std::iter::once((cpu_sky, gpu_sky)).chain(
        cpu_basis
            .iter()
            .zip(gpu_basis)
            .map(|(c, g)| (&c.field, &g.field)),
    );
    for (k, (c, g)) in pairs.enumerate() {
        for channel in 0..3 {
            let cpu_values: Vec<f64> = c.channel(channel).iter().map(|&v| f64::from(v)).collect();
            assert!(
                cpu_values.iter().any(|&v| v > 0.0),
                "field {k} channel {channel} is empty"
            );
            let err = relative_l2(&g.channel(channel), &cpu_values);
            worst = worst.max(err);
            assert!(
                err <= 1e-4,
                "field {k} channel {channel}: relative L2 {err:.3e}"
            );
        }
    }
    eprintln!(
        "{test}: {} fields × 3 channels, worst relative L2 {worst:.3e}, on {}",
        1 + cpu_basis.len(),
        ctx.adapter.name
    );
}
