//! GPU kernels against the CPU references and against analytic answers (LB-SPEC §10).
//! Tolerances were set on Mesa's lavapipe (llvmpipe, Vulkan) and are stated per test.

mod common;

use common::gpu_or_skip;
use sylva_core::scene::ToneMapper;
use sylva_core::tonemap::to_display_srgb8;
use sylva_worker::gpu::enumerate_adapters;
use sylva_worker::gpu::lb::{GpuLbSolver, LbChannelOptics, LbGrid, LbRunConfig};
use sylva_worker::gpu::tonemap::{GpuToneMap, ToneMapInput};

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
    let err = tonemap.run(ctx, &input).expect_err("5 samples cannot fill 2x2 pixels");
    assert!(err.to_string().contains("expected 4"), "{err}");
}

fn slab_config(inflow_direction: usize, steps: u32) -> LbRunConfig {
    let mut inflow = [0.0; 19];
    inflow[inflow_direction] = 1.0;
    LbRunConfig {
        reemit: false,
        inflow,
        periodic: [true, true, false],
        max_steps: steps,
        check_every_steps: 8,
        tolerance_per_step: 0.0,
    }
}

/// LB-SPEC §10 T8: a beam through N collision sites (Sink, σ_s = 0) keeps (1 − σ_a)^N; N = 40,
/// σ_a = 0.1 → 0.014781. Checked for an axis beam and a diagonal beam, with the 19 planes split
/// over 3 buffers (as a 128³ lattice is on lavapipe's 128 MiB bindings).
#[test]
fn lb_kernel_beam_follows_beer_lambert_through_a_slab() {
    let Some(ctx) = gpu_or_skip("lb_kernel_beam_follows_beer_lambert_through_a_slab") else {
        return;
    };
    let (nx, ny, nz) = (4u32, 4u32, 44u32);
    let n = (nx * ny * nz) as usize;
    let solver = GpuLbSolver::new(ctx, n as u64, Some(7)).expect("lb pipeline");
    assert_eq!(solver.split().buffer_count(), 3);
    let density: Vec<f32> = (0..n)
        .map(|i| {
            let z = i as u32 / (nx * ny);
            if (1..=40).contains(&z) {
                1.0
            } else {
                0.0
            }
        })
        .collect();
    let brown = vec![false; n];
    let grid = LbGrid {
        size: [nx, ny, nz],
        density: &density,
        brown: &brown,
    };
    let optics = LbChannelOptics {
        sigma_a: [0.1, 0.1],
        sigma_s: [0.0, 0.0],
        g: [0.0, 0.0],
    };
    // Axis beam +z (m = 5) and face-diagonal beam (0, 1, 1) (m = 15).
    for (m, expected) in [(5usize, 0.9f64.powi(40)), (15, 0.9f64.powi(40))] {
        let solution = solver
            .solve(ctx, &grid, &optics, &slab_config(m, 80))
            .expect("lb solve");
        for z in 41..nz {
            for i in 0..(nx * ny) {
                let phi = solution.phi[(z * nx * ny + i) as usize] as f64;
                assert!(
                    (phi / expected - 1.0).abs() < 1e-5,
                    "m={m} z={z}: φ {phi} vs {expected}"
                );
            }
        }
        let before = solution.phi[0] as f64;
        assert!(
            (before - 1.0).abs() < 1e-6,
            "m={m}: φ before the slab {before}"
        );
    }
}

/// LB-SPEC §10 T12: a brown wall (d = 1, g = −1, σ_t = 1, Sink) reflects 1 − σ_a straight back
/// and transmits nothing: φ = 1 + 0.7 in front of it, 0 behind it (σ_a = 0.3).
#[test]
fn lb_kernel_brown_wall_bounces_back_one_minus_sigma_a() {
    let Some(ctx) = gpu_or_skip("lb_kernel_brown_wall_bounces_back_one_minus_sigma_a") else {
        return;
    };
    let (nx, ny, nz) = (3u32, 3u32, 6u32);
    let n = (nx * ny * nz) as usize;
    let solver = GpuLbSolver::new(ctx, n as u64, None).expect("lb pipeline");
    let layer = |i: usize| i as u32 / (nx * ny);
    let density: Vec<f32> = (0..n)
        .map(|i| if layer(i) == 3 { 1.0 } else { 0.0 })
        .collect();
    let brown: Vec<bool> = (0..n).map(|i| layer(i) == 3).collect();
    let grid = LbGrid {
        size: [nx, ny, nz],
        density: &density,
        brown: &brown,
    };
    // Green optics would scatter isotropically; only the brown class may act here.
    let optics = LbChannelOptics {
        sigma_a: [0.9, 0.3],
        sigma_s: [0.1, 0.7],
        g: [0.0, -1.0],
    };
    let solution = solver
        .solve(ctx, &grid, &optics, &slab_config(5, 24))
        .expect("lb solve");
    for (i, phi) in solution.phi.iter().enumerate() {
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

/// LB-SPEC §10 T13: with d ≡ 0 every direction's inflow streams through unchanged: after one step
/// only the inflow sets are lit, and after max(n) steps φ ≡ Σ F everywhere. Open on all faces.
#[test]
fn lb_kernel_empty_lattice_passes_inflow_through_unchanged() {
    let Some(ctx) = gpu_or_skip("lb_kernel_empty_lattice_passes_inflow_through_unchanged") else {
        return;
    };
    let size = [5u32, 4, 6];
    let n = (size[0] * size[1] * size[2]) as usize;
    let solver = GpuLbSolver::new(ctx, n as u64, None).expect("lb pipeline");
    let density = vec![0.0f32; n];
    let brown = vec![false; n];
    let grid = LbGrid {
        size,
        density: &density,
        brown: &brown,
    };
    let optics = LbChannelOptics {
        sigma_a: [0.5, 0.5],
        sigma_s: [0.5, 0.5],
        g: [0.3, -1.0],
    };
    let mut inflow = [0.0f32; 19];
    for (m, f) in inflow.iter_mut().enumerate().skip(1) {
        *f = 0.25 + m as f32 / 16.0;
    }
    let total: f32 = inflow[1..].iter().sum();
    let config = |steps| LbRunConfig {
        reemit: true,
        inflow,
        periodic: [false; 3],
        max_steps: steps,
        check_every_steps: 4,
        tolerance_per_step: 0.0,
    };
    let one = solver
        .solve(ctx, &grid, &optics, &config(1))
        .expect("lb solve");
    for (i, phi) in one.phi.iter().enumerate() {
        let r = [
            i as u32 % size[0],
            (i as u32 / size[0]) % size[1],
            i as u32 / (size[0] * size[1]),
        ];
        let expected: f32 = (1..19)
            .filter(|&m| {
                let e = sylva_shaders::lb::DIRECTIONS[m];
                (0..3).any(|a| {
                    let s = r[a] as i32 - e[a];
                    s < 0 || s >= size[a] as i32
                })
            })
            .map(|m| inflow[m])
            .sum();
        assert!(
            (phi - expected).abs() < 1e-5,
            "site {r:?}: φ {phi} vs {expected}"
        );
    }
    let steady = solver
        .solve(ctx, &grid, &optics, &config(6))
        .expect("lb solve");
    assert!(
        steady.phi.iter().all(|phi| (phi - total).abs() < 1e-4),
        "not Σ F = {total}"
    );
    assert_eq!(steady.steps, 6);
}
