//! GPU benchmarks against the CPU reference, printed as one table for `BENCHMARKS.md`: the passes
//! of `sylva-shaders` directly, and the species solve through the worker's wgpu backend.
//!
//! - `lb`: D3Q19 steps on a synthetic tree lattice, MLUPS (million lattice-site updates per
//!   second) of the wgpu kernel and of `sylva_core::lb::Solver<f32>` (rayon, all cores);
//! - `species`: the beech demo's five species voxelised at the default 128³, each solved to
//!   steady state on the GPU for R, G, B × (sky + the nearest sun basis direction), the work of
//!   the per-species LB lighting (`LbSpeciesLight::solve`, with the scene's ground bounce; the
//!   subtraction of the uncollided sun, a CPU post-process, is not included) from transport
//!   sweeps (the default) and from the uncollided field (`max_sweeps = 0`), and then the same
//!   five species end to end through `Backend::solve_lb` of the wgpu backend (voxelisation,
//!   active box, every channel on the device, the uncollided subtraction on the CPU);
//! - `trace`: primary rays of the beech demo at its 896×448 (1 ray per pixel), Mrays/s of the
//!   wgpu traversal kernel and of `sylva_core::trace::closest_hit` (rayon, all cores);
//! - `shade`: whole shaded tiles of the beech demo (primary and shadow rays, 1 sample per pixel,
//!   64×64 tiles in one batch), LB-lit (species lighting solved on the CPU on an N³ lattice
//!   first, not timed) and ambient-lit, Mrays/s (rays cast per second) of the wgpu shading
//!   kernel and of `sylva_core::render::render_tile` (rayon, all cores); `--shade-div D` divides
//!   the image size (lavapipe needs minutes at full size);
//! - `batch`: the ambient-lit shaded tiles of `shade` submitted 1, 4 and 16 per `render_tiles`
//!   call (the worker's tile batches), tiles/s and the ratio to 1-tile calls, in one run
//!   (`--shade-div` applies).
//!
//! Usage: `gpu_bench [all|lb|species|trace|shade|batch] [--lb-size N] [--lb-steps S]
//! [--species-lattice N] [--shade-lattice N] [--shade-div D] [--no-cpu]` (defaults: 128, 20,
//! 128, 32, 1).
//! Set `WGPU_BACKEND` and `SYLVA_BENCH_ADAPTER=<index>` to choose the adapter.

use std::time::Instant;

use rayon::prelude::*;
use sylva_core::lb::boundary::{sky_inflow, SkyMode};
use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::{
    lattice, voxel, ChannelOptics, Dims, Medium, ScatterParams, Solver, SolverConfig, Sources,
    SpeciesMaterial,
};
use sylva_core::render::PreparedScene;
use sylva_core::tile::Tile;
use sylva_core::trace::{self, RAY_EPSILON_M};
use sylva_shaders::lb::GpuLbSolver;
use sylva_shaders::trace::{GpuScene, GpuTracer};
use sylva_shaders::GpuContext;

struct Row {
    metric: String,
    device: String,
    value: String,
}

fn arg_value(args: &[String], name: &str, default: u32) -> u32 {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn tree_medium(n: usize) -> Medium {
    let dims = Dims::cube(n);
    let mut medium = Medium::empty(dims);
    medium.brown = vec![0.0; dims.sites()];
    let c = [n as f64 / 2.0, n as f64 / 2.0, n as f64 * 0.6];
    let radius = n as f64 * 0.35;
    let mut state = 0x1234_5678_u32;
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let i = dims.index(x, y, z);
                let p = [x as f64 - c[0], y as f64 - c[1], z as f64 - c[2]];
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let leaf = if r < radius {
                    0.6 * (state >> 8) as f32 / (1 << 24) as f32
                } else {
                    0.0
                };
                let trunk = p[0].abs() < 2.0 && p[1].abs() < 2.0 && (z as f64) < c[2];
                medium.brown[i] = if trunk { 0.9 } else { 0.0 };
                medium.green[i] = if trunk { 0.0 } else { leaf };
            }
        }
    }
    medium
}

fn lb_bench(
    ctx: &GpuContext,
    size: usize,
    steps: u32,
    cpu: bool,
    rows: &mut Vec<Row>,
) -> anyhow::Result<()> {
    let medium = tree_medium(size);
    let optics = ChannelOptics {
        green: ScatterParams::from_leaf(0.114, 0.107, 1.0)?,
        brown: ScatterParams::brown(0.2),
    };
    let sources = Sources {
        inflow: sky_inflow(1.0, SkyMode::Hemisphere),
        ..Sources::default()
    };
    let config = SolverConfig {
        max_steps: steps,
        tolerance: 0.0,
        check_interval: steps,
        warm_start: false,
        ..SolverConfig::default()
    };
    let sites = medium.dims.sites() as f64;
    let solver = GpuLbSolver::new(ctx, sites as u64, None)?;
    // Warm-up: the first dispatch compiles the pipeline.
    let warm = SolverConfig {
        max_steps: 2,
        check_interval: 2,
        ..config.clone()
    };
    solver.solve(ctx, &medium, &optics, &sources, &warm)?;
    let start = Instant::now();
    let report = solver.solve(ctx, &medium, &optics, &sources, &config)?;
    let gpu_s = start.elapsed().as_secs_f64();
    let metric = format!(
        "LB D3Q19 step, {size}³, {} buffers, green HG + bark",
        solver.split().buffer_count()
    );
    rows.push(Row {
        metric: metric.clone(),
        device: ctx.adapter.name.clone(),
        value: format!(
            "{:.1} MLUPS ({} steps in {gpu_s:.3} s)",
            sites * report.steps as f64 / gpu_s / 1e6,
            report.steps
        ),
    });
    if cpu {
        let mut cpu_solver = Solver::<f32>::new(&medium, &optics, &sources, &config)?;
        let start = Instant::now();
        for _ in 0..steps {
            cpu_solver.step();
        }
        let cpu_s = start.elapsed().as_secs_f64();
        rows.push(Row {
            metric,
            device: format!("CPU, {} threads", rayon::current_num_threads()),
            value: format!(
                "{:.1} MLUPS ({steps} steps in {cpu_s:.3} s)",
                sites * steps as f64 / cpu_s / 1e6
            ),
        });
    }
    Ok(())
}

fn species_bench(
    ctx: &GpuContext,
    lattice_size: u32,
    cpu: bool,
    rows: &mut Vec<Row>,
) -> anyhow::Result<()> {
    let scene = sylva_core::demo::beech();
    let settings = LightingSettings {
        lattice_size,
        ..LightingSettings::default()
    };
    let models: Vec<sylva_core::species::SpeciesModel> = scene
        .species
        .par_iter()
        .map(sylva_core::species::load)
        .collect::<Result<_, _>>()?;
    let lights = sylva_core::lb::species::SceneLights::from_scene(&scene);
    let sun = lights.direction_to_sun.map(f64::from);
    let norm = (sun[0] * sun[0] + sun[1] * sun[1] + sun[2] * sun[2]).sqrt();
    let basis = sylva_core::lb::species::basis_directions(settings.sun_form, -sun[2] / norm);
    let config = SolverConfig {
        mode: settings.absorption,
        extinction: settings.extinction,
        max_steps: settings.step_budget(),
        tolerance: settings.tolerance,
        check_interval: 10,
        ..SolverConfig::default()
    };
    // Each species' medium and optics (from its textures, lb-model §5.1).
    let mut voxelized = Vec::new();
    let mut optics = Vec::new();
    for m in &models {
        voxelized.push(voxel::voxelize(
            &m.mesh,
            &m.leaf_texture,
            &settings.voxel_settings(),
        )?);
        optics.push(SpeciesMaterial::of(m).optics(&settings)?.channels);
    }
    let max_sites = voxelized
        .iter()
        .map(|v| v.medium.dims.sites())
        .max()
        .unwrap_or(1) as u64;
    let solver = GpuLbSolver::new(ctx, max_sites, None)?;
    let mut inflows = vec![sky_inflow(1.0, SkyMode::Hemisphere)];
    for &m in &basis {
        let mut inflow = [0.0; lattice::Q];
        inflow[m] = 1.0 / lattice::length(m);
        inflows.push(inflow);
    }
    // Warm-up: compiles every species' kernel variant (step, sweeps) before the timed runs.
    let warm = SolverConfig {
        max_steps: 2,
        max_sweeps: 1,
        tolerance: 0.0,
        check_interval: 2,
        ..config.clone()
    };
    let sources0 = Sources {
        inflow: inflows[0],
        ground_albedo: 0.1,
        ..Sources::default()
    };
    for (v, optics) in voxelized.iter().zip(&optics) {
        for channel in optics {
            solver.solve(ctx, &v.medium, channel, &sources0, &warm)?;
        }
    }
    // The raw channel solves from transport sweeps (the default) and from the uncollided field
    // (`max_sweeps = 0`), in one run.
    let mut raw = Vec::new();
    for max_sweeps in [config.max_sweeps, 0] {
        let config = SolverConfig {
            max_sweeps,
            ..config.clone()
        };
        let start = Instant::now();
        let (mut solves, mut sweeps, mut steps, mut site_steps) = (0u32, 0u64, 0u64, 0f64);
        for (v, optics) in voxelized.iter().zip(&optics) {
            for inflow in &inflows {
                for (c, channel) in optics.iter().enumerate() {
                    let sources = Sources {
                        inflow: *inflow,
                        ground_albedo: f64::from(lights.ground_albedo[c]),
                        ..Sources::default()
                    };
                    let report = solver.solve(ctx, &v.medium, channel, &sources, &config)?;
                    solves += 1;
                    sweeps += u64::from(report.sweeps);
                    steps += u64::from(report.steps);
                    site_steps += v.medium.dims.sites() as f64 * report.steps as f64;
                }
            }
        }
        raw.push((
            max_sweeps,
            start.elapsed().as_secs_f64(),
            solves,
            sweeps,
            steps,
            site_steps,
        ));
    }
    let backend = sylva_worker::backend::wgpu::WgpuBackend::open(Some(ctx.adapter.index))?;
    let start = Instant::now();
    for m in &models {
        sylva_worker::backend::Backend::solve_lb(&backend, m, &settings, &lights, &mut |_| {})?;
    }
    let end_to_end_s = start.elapsed().as_secs_f64();
    let metric = format!(
        "beech LB lighting end to end (`Backend::solve_lb`, {lattice_size}³, sky + {} sun, RGB, to {:e}), 5 species",
        basis.len(),
        settings.tolerance
    );
    rows.push(Row {
        metric: metric.clone(),
        device: ctx.adapter.name.clone(),
        value: format!("{end_to_end_s:.2} s total"),
    });
    if cpu {
        let cpu_backend = sylva_worker::backend::cpu::CpuBackend::new(None)?;
        let start = Instant::now();
        for m in &models {
            sylva_worker::backend::Backend::solve_lb(
                &cpu_backend,
                m,
                &settings,
                &lights,
                &mut |_| {},
            )?;
        }
        rows.push(Row {
            metric,
            device: format!("CPU, {} threads", rayon::current_num_threads()),
            value: format!("{:.2} s total", start.elapsed().as_secs_f64()),
        });
    }
    let d = voxelized[0].medium.dims;
    let cold_s = raw[1].1;
    for (max_sweeps, total_s, solves, sweeps, steps, site_steps) in raw {
        let start = if max_sweeps > 0 {
            "from transport sweeps"
        } else {
            "from the uncollided field"
        };
        rows.push(Row {
            metric: format!(
                "beech LB lighting {start}: 5 species × RGB × (sky + {} sun), lattice {}x{}x{}, to tolerance {:e}",
                basis.len(),
                d.nx,
                d.ny,
                d.nz,
                settings.tolerance
            ),
            device: ctx.adapter.name.clone(),
            value: format!(
                "{total_s:.2} s total, {:.2}x the unswept ({solves} solves, {sweeps} sweeps + {steps} steps, {:.1} MLUPS over the steps)",
                cold_s / total_s,
                site_steps / total_s / 1e6
            ),
        });
    }
    Ok(())
}

fn trace_bench(ctx: &GpuContext, cpu: bool, rows: &mut Vec<Row>) -> anyhow::Result<()> {
    let mut scene = sylva_core::demo::beech();
    scene.render.samples_per_pixel = 1;
    // Traversal only: the indirect model does not change primary hits, and ambient skips the
    // CPU LB solve in `prepare`.
    scene.lighting.model = sylva_core::lb::settings::LightingModel::Ambient;
    let start = Instant::now();
    let ps = PreparedScene::prepare(&scene).map_err(anyhow::Error::msg)?;
    let prep_s = start.elapsed().as_secs_f64();
    let (w, h) = (ps.camera.width, ps.camera.height);
    let gpu_scene = GpuScene::upload(ctx, &ps)?;
    let tracer = GpuTracer::new(ctx)?;
    let frame = Tile {
        x0: 0,
        y0: 0,
        width: w,
        height: h,
    };
    tracer.primary_hits(
        ctx,
        &gpu_scene,
        Tile {
            width: 8,
            height: 8,
            ..frame
        },
    )?;
    let start = Instant::now();
    let hits = tracer.primary_hits(ctx, &gpu_scene, frame)?;
    let gpu_s = start.elapsed().as_secs_f64();
    let rays = (w * h) as f64;
    let metric = format!(
        "primary rays, beech demo {w}x{h} ({} instanced triangles; prepared in {prep_s:.1} s, {} MiB on the device)",
        ps.instanced_triangles(),
        gpu_scene.size_bytes >> 20
    );
    let tree_hits = hits.iter().filter(|h| h.triangle != u32::MAX).count();
    rows.push(Row {
        metric: metric.clone(),
        device: ctx.adapter.name.clone(),
        value: format!(
            "{:.2} Mrays/s ({gpu_s:.3} s incl. read-back, {:.0}% on trees)",
            rays / gpu_s / 1e6,
            100.0 * tree_hits as f64 / rays
        ),
    });
    if cpu {
        let seed = ps.scene.render.seed;
        let start = Instant::now();
        let cpu_hits = (0..h * w)
            .into_par_iter()
            .filter(|&pixel| {
                let (x, y) = (pixel % w, pixel / w);
                let off = trace::stratified_offset(seed, pixel, 0, 1);
                let ray = ps.camera.ray(x as f32 + off.x, y as f32 + off.y);
                let ground = trace::ground_hit(ray).unwrap_or(f32::INFINITY);
                trace::closest_hit(&ps.accel, ray, RAY_EPSILON_M, ground).is_some()
            })
            .count();
        let cpu_s = start.elapsed().as_secs_f64();
        rows.push(Row {
            metric,
            device: format!("CPU, {} threads", rayon::current_num_threads()),
            value: format!(
                "{:.2} Mrays/s ({cpu_s:.3} s, {:.0}% on trees)",
                rays / cpu_s / 1e6,
                100.0 * cpu_hits as f64 / rays
            ),
        });
    }
    Ok(())
}

fn shade_bench(
    ctx: &GpuContext,
    lattice_size: u32,
    div: u32,
    cpu: bool,
    rows: &mut Vec<Row>,
) -> anyhow::Result<()> {
    let tracer = GpuTracer::new(ctx)?;
    for lb in [true, false] {
        let mut scene = sylva_core::demo::beech();
        scene.render.samples_per_pixel = 1;
        scene.camera.width = (scene.camera.width / div.max(1)).max(8);
        scene.camera.height = (scene.camera.height / div.max(1)).max(8);
        scene.lighting.lattice_size = lattice_size;
        scene.lighting.model = if lb {
            sylva_core::lb::settings::LightingModel::Lb
        } else {
            sylva_core::lb::settings::LightingModel::Ambient
        };
        let start = Instant::now();
        let ps = PreparedScene::prepare(&scene).map_err(anyhow::Error::msg)?;
        let prep_s = start.elapsed().as_secs_f64();
        let (w, h) = (ps.camera.width, ps.camera.height);
        let gpu_scene = GpuScene::upload(ctx, &ps)?;
        let tiles = sylva_core::tile::split_frame(w, h, 64);
        // Compiles the pipeline and touches the scene once.
        tracer.render_tiles(ctx, &gpu_scene, &tiles[..1])?;
        let start = Instant::now();
        let images = tracer.render_tiles(ctx, &gpu_scene, &tiles)?;
        let gpu_s = start.elapsed().as_secs_f64();
        let gpu_rays: u64 = images.iter().map(|i| i.rays_cast).sum();
        let metric = if lb {
            format!(
                "shaded tiles, LB-lit ({lattice_size}³ lattices, solved on the CPU in {prep_s:.1} s), beech demo {w}x{h}, 1 spp, {} MiB on the device",
                gpu_scene.size_bytes >> 20
            )
        } else {
            format!(
                "shaded tiles, ambient-lit, beech demo {w}x{h}, 1 spp, {} MiB on the device",
                gpu_scene.size_bytes >> 20
            )
        };
        rows.push(Row {
            metric: metric.clone(),
            device: ctx.adapter.name.clone(),
            value: format!(
                "{:.3} Mrays/s ({gpu_s:.2} s incl. read-back, {gpu_rays} rays)",
                gpu_rays as f64 / gpu_s / 1e6
            ),
        });
        if cpu {
            let start = Instant::now();
            let cpu_rays: u64 = tiles
                .par_iter()
                .map(|&t| sylva_core::render::render_tile(&ps, t).rays_cast)
                .sum();
            let cpu_s = start.elapsed().as_secs_f64();
            rows.push(Row {
                metric,
                device: format!("CPU, {} threads", rayon::current_num_threads()),
                value: format!(
                    "{:.3} Mrays/s ({cpu_s:.2} s, {cpu_rays} rays)",
                    cpu_rays as f64 / cpu_s / 1e6
                ),
            });
        }
    }
    Ok(())
}

/// Tile batches: the same shaded tiles submitted 1, 4 and 16 per `render_tiles` call (what a
/// worker's batch size changes), in one run so that the ratios hold on a noisy machine.
fn batch_bench(ctx: &GpuContext, div: u32, rows: &mut Vec<Row>) -> anyhow::Result<()> {
    let tracer = GpuTracer::new(ctx)?;
    let mut scene = sylva_core::demo::beech();
    scene.render.samples_per_pixel = 1;
    scene.camera.width = (scene.camera.width / div.max(1)).max(8);
    scene.camera.height = (scene.camera.height / div.max(1)).max(8);
    scene.lighting.model = sylva_core::lb::settings::LightingModel::Ambient;
    let ps = PreparedScene::prepare(&scene).map_err(anyhow::Error::msg)?;
    let (w, h) = (ps.camera.width, ps.camera.height);
    let gpu_scene = GpuScene::upload(ctx, &ps)?;
    let tiles = sylva_core::tile::split_frame(w, h, 64);
    tracer.render_tiles(ctx, &gpu_scene, &tiles[..1])?;
    let mut single_s = None;
    for batch in [1usize, 4, 16] {
        let start = Instant::now();
        let mut rays = 0u64;
        for chunk in tiles.chunks(batch) {
            rays += tracer
                .render_tiles(ctx, &gpu_scene, chunk)?
                .iter()
                .map(|i| i.rays_cast)
                .sum::<u64>();
        }
        let s = start.elapsed().as_secs_f64();
        let base = *single_s.get_or_insert(s);
        rows.push(Row {
            metric: format!(
                "shaded 64-px tiles, {batch} per render_tiles call, ambient beech demo {w}x{h}, 1 spp"
            ),
            device: ctx.adapter.name.clone(),
            value: format!(
                "{:.1} tiles/s, {:.3} Mrays/s ({s:.2} s; {:.2}x the 1-tile calls)",
                tiles.len() as f64 / s,
                rays as f64 / s / 1e6,
                base / s
            ),
        });
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let what = args
        .first()
        .filter(|a| !a.starts_with("--"))
        .map(String::as_str)
        .unwrap_or("all");
    let cpu = !args.iter().any(|a| a == "--no-cpu");
    let adapter = std::env::var("SYLVA_BENCH_ADAPTER")
        .ok()
        .and_then(|s| s.parse().ok());
    let ctx = GpuContext::new(adapter)?;
    println!("adapter: {}", ctx.adapter);
    let mut rows = Vec::new();
    if matches!(what, "all" | "lb") {
        let size = arg_value(&args, "--lb-size", 128) as usize;
        let steps = arg_value(&args, "--lb-steps", 20);
        lb_bench(&ctx, size, steps, cpu, &mut rows)?;
    }
    if matches!(what, "all" | "species") {
        species_bench(
            &ctx,
            arg_value(&args, "--species-lattice", 128),
            cpu,
            &mut rows,
        )?;
    }
    if matches!(what, "all" | "trace") {
        trace_bench(&ctx, cpu, &mut rows)?;
    }
    if matches!(what, "all" | "shade") {
        shade_bench(
            &ctx,
            arg_value(&args, "--shade-lattice", 32),
            arg_value(&args, "--shade-div", 1),
            cpu,
            &mut rows,
        )?;
    }
    if matches!(what, "all" | "batch") {
        batch_bench(&ctx, arg_value(&args, "--shade-div", 1), &mut rows)?;
    }
    let widths = [
        rows.iter()
            .map(|r| r.metric.len())
            .max()
            .unwrap_or(6)
            .max(6),
        rows.iter()
            .map(|r| r.device.len())
            .max()
            .unwrap_or(6)
            .max(6),
    ];
    println!(
        "| {:w0$} | {:w1$} | result |",
        "metric",
        "device",
        w0 = widths[0],
        w1 = widths[1]
    );
    println!(
        "|{}|{}|---|",
        "-".repeat(widths[0] + 2),
        "-".repeat(widths[1] + 2)
    );
    for r in &rows {
        println!(
            "| {:w0$} | {:w1$} | {} |",
            r.metric,
            r.device,
            r.value,
            w0 = widths[0],
            w1 = widths[1]
        );
    }
    Ok(())
}
