//! `sylva bench`: benchmarks that print figures for `BENCHMARKS.md` (never pass/fail tests).
//! `bench trace` times the CPU ray tracer on a scene (the beech demo by default).

use std::path::PathBuf;
use std::time::Instant;

use clap::{Args, Subcommand};
use rayon::prelude::*;
use sylva_core::render::{render_frame, PreparedScene};
use sylva_core::trace::{self, Ray, RAY_EPSILON_M};

/// Benchmarks.
#[derive(Subcommand)]
pub enum BenchCommand {
    /// CPU ray tracer: BVH build time, primary and shadow Mrays/s, frame times at 1 and 4 spp,
    /// peak memory.
    Trace(TraceBenchArgs),
    /// Lattice-Boltzmann solver: MLUPS at 64³ and 128³, steps and wall time to steady state per
    /// species, peak memory.
    Lb(super::bench_lb::LbBenchArgs),
    /// Coordinator dispatch capacity with 64 simulated workers, and 1 → 2 CPU worker scaling.
    Dispatch(crate::cmd::bench_dispatch::DispatchBenchArgs),
    /// Scaling beyond this machine, by simulation: the real scheduler on a virtual clock with
    /// 1–256 simulated workers whose tile costs follow the beech frame's measured cost map;
    /// efficiency of one frame and of a frame sequence.
    Scaling(crate::cmd::bench_scaling::ScalingBenchArgs),
    /// Lighting fidelity: the LB and ambient models against the path-traced reference on a
    /// forest patch and a single tree, per surface class, with wall times.
    Fidelity(crate::cmd::bench_fidelity::FidelityBenchArgs),
}

/// Arguments of `sylva bench trace`.
#[derive(Args)]
pub struct TraceBenchArgs {
    /// Scene file; default: the built-in beech demo at its 896×448.
    pub scene: Option<PathBuf>,
    /// Frames per measurement; the best is reported.
    #[arg(long, default_value_t = 3)]
    pub repeats: u32,
}

/// Runs a benchmark.
pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Trace(args) => trace_bench(args),
        BenchCommand::Lb(args) => super::bench_lb::run_lb_bench(args),
        BenchCommand::Dispatch(args) => crate::cmd::bench_dispatch::run(args),
        BenchCommand::Scaling(args) => crate::cmd::bench_scaling::run(args),
        BenchCommand::Fidelity(args) => crate::cmd::bench_fidelity::run(args),
    }
}

/// Peak resident memory of this process, bytes (Linux `VmHWM`), if the platform tells.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

fn best_of<T>(repeats: u32, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut last = None;
    for _ in 0..repeats.max(1) {
        let start = Instant::now();
        let out = f();
        best = best.min(start.elapsed().as_secs_f64());
        last = Some(out);
    }
    (best, last.expect("at least one repeat"))
}

fn trace_bench(args: TraceBenchArgs) -> anyhow::Result<()> {
    let scene = super::render::load_scene(args.scene.as_ref())?;
    let start = Instant::now();
    let species: Vec<_> = scene
        .species
        .par_iter()
        .map(sylva_core::species::load)
        .collect::<Result<_, _>>()
        .map_err(anyhow::Error::msg)?;
    let gen_s = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let ps = PreparedScene::from_models(&scene, species).map_err(anyhow::Error::msg)?;
    let build_s = start.elapsed().as_secs_f64();
    let (w, h) = (ps.camera.width, ps.camera.height);
    let threads = rayon::current_num_threads();
    println!(
        "scene: {} species, {} instances, {} instanced triangles, {w}x{h}, {threads} threads",
        scene.species.len(),
        scene.instances.len(),
        ps.instanced_triangles()
    );
    println!("species generation: {gen_s:.3} s");
    println!(
        "BVH build: {build_s:.3} s (bottom level {:.3} s, top level {:.4} s), {} BVH nodes, {:.1} MiB of arrays",
        ps.accel.blas_build_time.as_secs_f64(),
        ps.accel.tlas_build_time.as_secs_f64(),
        ps.accel.blas_nodes.len() + ps.accel.tlas_nodes.len(),
        ps.accel.size_bytes() as f64 / (1 << 20) as f64
    );

    // Primary rays through pixel centres; keep the hit points for the shadow pass.
    let rays: Vec<Ray> = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| ps.camera.ray(x as f32 + 0.5, y as f32 + 0.5))
        .collect();
    let (primary_s, hits) = best_of(args.repeats, || {
        rays.par_iter()
            .map(|&r| {
                let ground = trace::ground_hit(r).unwrap_or(f32::INFINITY);
                let t =
                    trace::closest_hit(&ps.accel, r, RAY_EPSILON_M, ground).map_or(ground, |h| h.t);
                t.is_finite().then(|| r.origin + r.dir * t)
            })
            .collect::<Vec<_>>()
    });
    let points: Vec<_> = hits.into_iter().flatten().collect();
    let (shadow_s, blocked) = best_of(args.repeats, || {
        points
            .par_iter()
            .filter(|&&p| {
                let r = Ray {
                    origin: p + ps.sun_dir * 1e-3,
                    dir: ps.sun_dir,
                };
                trace::occluded(&ps.accel, r, 0.0, f32::INFINITY)
            })
            .count()
    });
    let mrays = |n: usize, s: f64| n as f64 / s / 1e6;
    println!(
        "primary rays: {} in {primary_s:.3} s = {:.2} Mrays/s",
        rays.len(),
        mrays(rays.len(), primary_s),
    );
    println!(
        "shadow rays: {} in {shadow_s:.3} s = {:.2} Mrays/s ({:.0}% in shadow)",
        points.len(),
        mrays(points.len(), shadow_s),
        100.0 * blocked as f64 / points.len().max(1) as f64
    );
    let mut ps = ps;
    for spp in [1u32, 4] {
        ps.scene.render.samples_per_pixel = spp;
        let (frame_s, fb) = best_of(args.repeats, || {
            render_frame(&ps, ps.scene.render.tile_size, |_| {})
        });
        println!(
            "frame {w}x{h} at {spp} spp with shadows: {frame_s:.3} s ({} rays, {:.2} Mrays/s)",
            fb.rays_cast,
            fb.rays_cast as f64 / frame_s / 1e6
        );
    }
    match peak_rss_bytes() {
        Some(b) => println!(
            "peak memory (RSS high-water mark): {:.0} MiB",
            b as f64 / (1 << 20) as f64
        ),
        None => println!("peak memory: not available on this platform"),
    }
    Ok(())
}
