//! Ray-tracing parity between the traversal and shading passes and the CPU reference
//! (`sylva_core::trace`, `sylva_core::render`) on a procedural forest patch with alpha-tested
//! leaves. Tolerances from the GPU backend's contract: ≥ 99.9% identical primary hits, mean
//! absolute difference ≤ 1/255 in the tone-mapped image. Set on lavapipe (Mesa llvmpipe);
//! measured values are printed. The same tolerances hold with lattice-Boltzmann lighting (the
//! `lb` indirect term, looked up on the device from the uploaded species fields), and for a tile
//! folded from its progressive passes (the sample-range sums of `GpuTracer::render_tile_sums`),
//! which also equals the GPU's own single-pass tile bit for bit.

mod common;

use common::gpu_or_skip;
use common::parity::{prepared, prepared_patch, prepared_patch_lb, tone_mapped_mean_abs, PATCH};
use sylva_core::render::{render_tile, render_tile_samples, PreparedScene};
use sylva_core::scene::ToneMapper;
use sylva_core::tile::{sample_passes, split_frame, Tile, TileImage, TileSums};
use sylva_core::tonemap::to_display_srgb8;
use sylva_core::trace::{closest_hit, ground_hit, stratified_offset, RAY_EPSILON_M};
use sylva_shaders::trace::{GpuScene, GpuTracer, NO_HIT};
use sylva_shaders::GpuContext;

/// Identical primary hits of the GPU and CPU tracers over the whole frame: (same, total, hits
/// on trees).
fn primary_hit_agreement(ctx: &GpuContext, ps: &PreparedScene) -> (usize, usize, usize) {
    let gpu_scene = GpuScene::upload(ctx, ps).expect("upload");
    let tracer = GpuTracer::new(ctx).expect("pipelines");
    let (w, h) = (ps.camera.width, ps.camera.height);
    let spp = ps.scene.render.samples_per_pixel;
    let seed = ps.scene.render.seed;
    let hits = tracer
        .primary_hits(
            ctx,
            &gpu_scene,
            Tile {
                x0: 0,
                y0: 0,
                width: w,
                height: h,
            },
        )
        .expect("trace");
    let (mut same, mut tree_hits) = (0usize, 0usize);
    for y in 0..h {
        for x in 0..w {
            let pixel = y * w + x;
            for s in 0..spp {
                let off = stratified_offset(seed, pixel, s, spp);
                let ray = ps.camera.ray(x as f32 + off.x, y as f32 + off.y);
                let ground_t = ground_hit(ray).unwrap_or(f32::INFINITY);
                let cpu = closest_hit(&ps.accel, ray, RAY_EPSILON_M, ground_t);
                let gpu = hits[(pixel * spp + s) as usize];
                let matches = match cpu {
                    Some(c) => {
                        tree_hits += 1;
                        gpu.instance == c.instance
                            && gpu.triangle == c.triangle
                            && (gpu.t - c.t).abs() <= 1e-4 * c.t
                    }
                    None => gpu.triangle == NO_HIT,
                };
                same += usize::from(matches);
            }
        }
    }
    (same, (w * h * spp) as usize, tree_hits)
}

#[test]
fn gpu_primary_hits_match_the_cpu_tracer() {
    let Some(ctx) = gpu_or_skip("gpu_primary_hits_match_the_cpu_tracer") else {
        return;
    };
    let ps = prepared_patch();
    let (same, total, tree_hits) = primary_hit_agreement(ctx, &ps);
    let fraction = same as f64 / total as f64;
    eprintln!(
        "primary hits: {same}/{total} identical ({:.4}%), {tree_hits} on trees, on {}",
        100.0 * fraction,
        ctx.adapter.name
    );
    assert!(
        tree_hits * 4 > total,
        "the camera should see mostly trees ({tree_hits}/{total})"
    );
    assert!(
        fraction >= 0.999,
        "only {:.4}% identical primary hits",
        100.0 * fraction
    );
}

#[test]
fn gpu_tiles_match_the_cpu_renderer_after_tone_mapping() {
    let Some(ctx) = gpu_or_skip("gpu_tiles_match_the_cpu_renderer_after_tone_mapping") else {
        return;
    };
    let ps = prepared_patch();
    let gpu_scene = GpuScene::upload(ctx, &ps).expect("upload");
    let tracer = GpuTracer::new(ctx).expect("pipelines");
    let tiles = split_frame(ps.camera.width, ps.camera.height, 32);
    let gpu_tiles = tracer
        .render_tiles(ctx, &gpu_scene, &tiles)
        .expect("render");
    let (mut abs_sum, mut count, mut worst) = (0u64, 0u64, 0i32);
    let (mut gpu_rays, mut cpu_rays) = (0u64, 0u64);
    for (tile, gpu) in tiles.iter().zip(&gpu_tiles) {
        let cpu = render_tile(&ps, *tile);
        assert_eq!(gpu.tile, cpu.tile);
        cpu_rays += cpu.rays_cast;
        gpu_rays += gpu.rays_cast;
        for i in 0..tile.pixel_count() {
            let a = to_display_srgb8(cpu.combined[i], 0.0, ToneMapper::Aces);
            let b = to_display_srgb8(gpu.combined[i], 0.0, ToneMapper::Aces);
            for c in 0..3 {
                let d = (a[c] as i32 - b[c] as i32).abs();
                abs_sum += d as u64;
                worst = worst.max(d);
                count += 1;
            }
            assert_eq!(
                cpu.depth[i].is_finite(),
                gpu.depth[i].is_finite(),
                "tile {tile:?} pixel {i}"
            );
        }
    }
    let mean = abs_sum as f64 / count as f64;
    eprintln!(
        "tone-mapped image: mean |Δ| = {mean:.4}/255, worst {worst}/255; rays CPU {cpu_rays} GPU \
         {gpu_rays}; on {}",
        ctx.adapter.name
    );
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
    let ray_diff = (gpu_rays as f64 - cpu_rays as f64).abs() / cpu_rays as f64;
    assert!(
        ray_diff < 0.01,
        "ray counts differ by {:.3}%",
        100.0 * ray_diff
    );
    // The batch comes back through one staging buffer; split over several submissions (here at
    // most two tiles' output each) it gives the same images bit for bit.
    let two_tiles = 2 * 32 * 32 * 4 * u64::from(sylva_shaders::trace::WORDS_PER_PIXEL);
    let split = GpuTracer::new(ctx)
        .expect("pipelines")
        .with_batch_bytes(two_tiles)
        .render_tiles(ctx, &gpu_scene, &tiles)
        .expect("render in several submissions");
    assert_eq!(split.len(), tiles.len());
    for (a, b) in split.iter().zip(&gpu_tiles) {
        assert_eq!(a.tile, b.tile);
        assert!(
            a.combined == b.combined
                && a.depth
                    .iter()
                    .zip(&b.depth)
                    .all(|(x, y)| x.to_bits() == y.to_bits()),
            "tile {:?} differs when the batch is split",
            a.tile
        );
    }
}

#[test]
fn gpu_lb_lit_tiles_match_the_cpu_renderer_and_the_lb_term_is_not_ambient() {
    let test = "gpu_lb_lit_tiles_match_the_cpu_renderer_and_the_lb_term_is_not_ambient";
    let Some(ctx) = gpu_or_skip(test) else {
        return;
    };
    let ps = prepared_patch_lb();
    assert!(
        ps.scene_light.is_some(),
        "the scene-level lighting is on by default"
    );
    let (same, total, tree_hits) = primary_hit_agreement(ctx, &ps);
    let hit_fraction = same as f64 / total as f64;
    assert!(tree_hits * 4 > total, "the camera should see mostly trees");
    assert!(
        hit_fraction >= 0.999,
        "only {:.4}% identical primary hits",
        100.0 * hit_fraction
    );

    let gpu_scene = GpuScene::upload(ctx, &ps).expect("upload with LB lighting");
    let tracer = GpuTracer::new(ctx).expect("pipelines");
    let tiles = split_frame(ps.camera.width, ps.camera.height, 32);
    let gpu_tiles = tracer
        .render_tiles(ctx, &gpu_scene, &tiles)
        .expect("render");
    // The same scene with the ambient term, to show that the LB term is what the GPU rendered.
    let ambient = prepared_patch();
    let (mut gpu_combined, mut cpu_combined) = (Vec::new(), Vec::new());
    let (mut lb_diff, mut lb_sum, mut lb_vs_ambient) = (0.0f64, 0.0f64, 0.0f64);
    let (mut ambient_diff, mut ambient_sum) = (0.0f64, 0.0f64);
    for (tile, gpu) in tiles.iter().zip(&gpu_tiles) {
        let cpu = render_tile(&ps, *tile);
        let amb = render_tile(&ambient, *tile);
        assert_eq!(gpu.tile, cpu.tile);
        gpu_combined.extend_from_slice(&gpu.combined);
        cpu_combined.extend_from_slice(&cpu.combined);
        for i in 0..tile.pixel_count() {
            for c in 0..3 {
                let (g, k, a) = (
                    f64::from(gpu.indirect[i][c]),
                    f64::from(cpu.indirect[i][c]),
                    f64::from(amb.indirect[i][c]),
                );
                lb_diff += (g - k).abs();
                lb_sum += k.abs();
                lb_vs_ambient += (k - a).abs();
                let (ga, ka) = (f64::from(gpu.ambient[i][c]), f64::from(cpu.ambient[i][c]));
                ambient_diff += (ga - ka).abs();
                ambient_sum += ka.abs();
            }
        }
    }
    let mean = tone_mapped_mean_abs(&cpu_combined, &gpu_combined);
    let lb_rel = lb_diff / lb_sum;
    let ambient_rel = lb_vs_ambient / lb_sum;
    eprintln!(
        "{test}: hits {same}/{total} identical ({:.4}%); tone-mapped mean |Δ| = {mean:.4}/255; \
         LB layer relative L1 GPU vs CPU {lb_rel:.2e}, LB vs ambient {ambient_rel:.3}; on {}",
        100.0 * hit_fraction,
        ctx.adapter.name
    );
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
    assert!(lb_sum > 0.0, "the LB layer is black");
    // The LB term differs from the ambient one by far more than the GPU differs from the CPU
    // (lavapipe: 9% vs 2e-9; the bound 1e-5 leaves room for fused multiply-adds elsewhere).
    assert!(
        ambient_rel > 0.05,
        "LB light is indistinguishable from ambient ({ambient_rel})"
    );
    assert!(
        lb_rel < 0.1 * ambient_rel && lb_rel <= 1e-5,
        "the GPU's LB layer differs from the CPU's by {lb_rel} (relative L1)"
    );
    // The ambient layer (the sky background; the ground lies under the scene lattice and is LB
    // light) agrees too.
    assert!(
        ambient_diff <= 1e-5 * ambient_sum.max(1e-9),
        "the GPU's ambient layer differs from the CPU's by {ambient_diff} of {ambient_sum}"
    );
}

#[test]
fn gpu_tiles_follow_a_per_species_leaf_transmission_as_the_cpu_does() {
    let test = "gpu_tiles_follow_a_per_species_leaf_transmission_as_the_cpu_does";
    let Some(ctx) = gpu_or_skip(test) else {
        return;
    };
    let plain = prepared_patch_lb();
    // The species' own leaf T/R (as a glTF transmission extension gives it), far from the
    // scene's: its leaves pass four times the scene's light.
    let mut ps = plain.clone();
    for ratio in ps.leaf_t_over_r.iter_mut() {
        *ratio *= 4.0;
    }
    let gpu_scene = GpuScene::upload(ctx, &ps).expect("upload");
    let tracer = GpuTracer::new(ctx).expect("pipelines");
    let tiles = split_frame(ps.camera.width, ps.camera.height, 32);
    let gpu_tiles = tracer
        .render_tiles(ctx, &gpu_scene, &tiles)
        .expect("render");
    let (mut gpu, mut cpu, mut cpu_plain) = (Vec::new(), Vec::new(), Vec::new());
    for (tile, g) in tiles.iter().zip(&gpu_tiles) {
        gpu.extend_from_slice(&g.combined);
        cpu.extend_from_slice(&render_tile(&ps, *tile).combined);
        cpu_plain.extend_from_slice(&render_tile(&plain, *tile).combined);
    }
    let l1 = |a: &[[f32; 3]], b: &[[f32; 3]]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (0..3).map(|c| f64::from((x[c] - y[c]).abs())).sum::<f64>())
            .sum()
    };
    let (gpu_vs_cpu, override_effect) = (l1(&gpu, &cpu), l1(&cpu, &cpu_plain));
    let mean = tone_mapped_mean_abs(&cpu, &gpu);
    eprintln!(
        "{test}: tone-mapped mean |Δ| = {mean:.4}/255; L1 GPU vs CPU {gpu_vs_cpu:.3e}, override \
         vs scene ratio {override_effect:.3e}; on {}",
        ctx.adapter.name
    );
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
    assert!(
        override_effect > 0.0 && gpu_vs_cpu < 0.01 * override_effect,
        "the GPU does not follow the species' own T/R: it differs from the CPU by {gpu_vs_cpu}, \
         the override changes the CPU image by {override_effect}"
    );
}

/// [`PATCH`] at 8 samples per pixel: four progressive passes, [0,1), [1,2), [2,4), [4,8).
fn prepared_patch_8spp() -> PreparedScene {
    let text = PATCH.replace("samples_per_pixel = 2", "samples_per_pixel = 8");
    assert!(text.contains("samples_per_pixel = 8"));
    prepared(&text)
}

#[test]
fn gpu_passes_fold_into_the_gpu_single_pass_tile_exactly_and_match_the_cpu() {
    let test = "gpu_passes_fold_into_the_gpu_single_pass_tile_exactly_and_match_the_cpu";
    let Some(ctx) = gpu_or_skip(test) else {
        return;
    };
    let ps = prepared_patch_8spp();
    let spp = ps.scene.render.samples_per_pixel;
    let passes = sample_passes(spp);
    assert_eq!(passes, vec![0..1, 1..2, 2..4, 4..8]);
    let gpu_scene = GpuScene::upload(ctx, &ps).expect("upload");
    let tracer = GpuTracer::new(ctx).expect("pipelines");
    let tiles = split_frame(ps.camera.width, ps.camera.height, 32);
    let mut folded: Vec<TileSums> = tiles.iter().map(|t| TileSums::empty(*t, 0)).collect();
    for pass in &passes {
        let sums = tracer
            .render_tile_sums(ctx, &gpu_scene, &tiles, pass.clone())
            .expect("render a pass");
        assert_eq!(sums.len(), tiles.len());
        for ((acc, s), tile) in folded.iter_mut().zip(&sums).zip(&tiles) {
            assert_eq!((s.tile, s.samples.clone()), (*tile, pass.clone()));
            s.check_plausible().expect("plausible sums");
            // Each pass agrees with the CPU's sums of the same samples: the same hits.
            let cpu = render_tile_samples(&ps, *tile, pass.clone());
            let same_hits = s
                .depth_hits
                .iter()
                .zip(&cpu.depth_hits)
                .filter(|(a, b)| a == b)
                .count();
            assert!(
                same_hits * 1000 >= 999 * tile.pixel_count(),
                "pass {pass:?} tile {tile:?}: hit counts agree at {same_hits} of {} pixels",
                tile.pixel_count()
            );
            acc.fold(s);
        }
    }
    let single = tracer
        .render_tiles(ctx, &gpu_scene, &tiles)
        .expect("single-pass render");
    let (mut gpu_combined, mut cpu_combined) = (Vec::new(), Vec::new());
    let (mut gpu_rays, mut cpu_rays) = (0u64, 0u64);
    for ((acc, one), tile) in folded.iter().zip(&single).zip(&tiles) {
        assert_eq!(acc.samples, 0..spp);
        let progressive: TileImage = acc.finish(spp);
        // The kernel sums a range group by group in the CPU's order: the fold of the passes is
        // the single-pass tile bit for bit (not only within float rounding).
        assert!(
            progressive == *one
                && progressive
                    .depth
                    .iter()
                    .zip(&one.depth)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
            "tile {tile:?}: the folded passes differ from the single-pass GPU tile"
        );
        let cpu = render_tile(&ps, *tile);
        for i in 0..tile.pixel_count() {
            assert_eq!(
                cpu.depth[i].is_finite(),
                progressive.depth[i].is_finite(),
                "tile {tile:?} pixel {i}"
            );
        }
        gpu_rays += progressive.rays_cast;
        cpu_rays += cpu.rays_cast;
        gpu_combined.extend_from_slice(&progressive.combined);
        cpu_combined.extend_from_slice(&cpu.combined);
    }
    let mean = tone_mapped_mean_abs(&cpu_combined, &gpu_combined);
    eprintln!(
        "{test}: folded passes vs CPU render_tile: tone-mapped mean |Δ| = {mean:.4}/255; rays CPU \
         {cpu_rays} GPU {gpu_rays}; on {}",
        ctx.adapter.name
    );
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
    let ray_diff = (gpu_rays as f64 - cpu_rays as f64).abs() / cpu_rays as f64;
    assert!(
        ray_diff < 0.01,
        "ray counts differ by {:.3}%",
        100.0 * ray_diff
    );
}

#[test]
fn gpu_primary_hits_of_a_sample_range_are_those_samples_of_the_whole_pixel() {
    let test = "gpu_primary_hits_of_a_sample_range_are_those_samples_of_the_whole_pixel";
    let Some(ctx) = gpu_or_skip(test) else {
        return;
    };
    let ps = prepared_patch_8spp();
    let gpu_scene = GpuScene::upload(ctx, &ps).expect("upload");
    let tracer = GpuTracer::new(ctx).expect("pipelines");
    let tile = Tile {
        x0: 40,
        y0: 16,
        width: 24,
        height: 16,
    };
    let all = tracer
        .primary_hits(ctx, &gpu_scene, tile)
        .expect("all samples");
    let range = tracer
        .primary_hits_samples(ctx, &gpu_scene, tile, 4..8)
        .expect("samples 4..8");
    // The output holds only the range's samples, each the same ray as in the whole pixel.
    assert_eq!(range.len(), tile.pixel_count() * 4);
    assert_eq!(all.len(), tile.pixel_count() * 8);
    for p in 0..tile.pixel_count() {
        assert_eq!(
            range[p * 4..p * 4 + 4],
            all[p * 8 + 4..p * 8 + 8],
            "pixel {p}"
        );
    }
}

#[test]
fn gpu_sample_ranges_that_are_not_whole_groups_or_exceed_the_count_are_refused() {
    let test = "gpu_sample_ranges_that_are_not_whole_groups_or_exceed_the_count_are_refused";
    let Some(ctx) = gpu_or_skip(test) else {
        return;
    };
    let ps = prepared_patch_8spp();
    let gpu_scene = GpuScene::upload(ctx, &ps).expect("upload");
    let tracer = GpuTracer::new(ctx).expect("pipelines");
    let tile = Tile {
        x0: 0,
        y0: 0,
        width: 8,
        height: 8,
    };
    for bad in [1..3, 3..8, 0..9, 4..4] {
        let err = tracer
            .render_tile_sums(ctx, &gpu_scene, &[tile], bad.clone())
            .expect_err("not whole groups of 8");
        assert!(err.to_string().contains("sample range"), "{bad:?}: {err}");
    }
    let err = tracer
        .primary_hits_samples(ctx, &gpu_scene, tile, 6..9)
        .expect_err("past the count");
    assert!(err.to_string().contains("sample range"), "{err}");
}
