//! `sylva bench scaling`: how the farm would scale beyond this machine, by simulation.
//!
//! The coordinator's real [`Scheduler`] (a pure state machine that takes the time as an argument)
//! is driven on a virtual clock by simulated workers, so 256 workers and 100 frames cost seconds
//! of this machine, and the figures do not depend on its load. Each simulated worker:
//!
//! - grants `--credits` credits and gets one more after each result, like `sylva worker`;
//! - runs its tasks one after another; a tile of frame `f` costs its entry of the cost map (the
//!   beech demo frame's measured per-tile seconds, 98 tiles of 64 px that differ by up to ~10×)
//!   times the frame's own variation;
//! - before its first tile of a frame it has not prepared, pays `--prep-s` (the measured scene
//!   preparation: the geometry's BVHs, the scene-level lighting solve and the species' lighting
//!   attached) or, when it holds a prepared frame of a camera path (`--frames-differ camera`),
//!   `--reaim-s` (the measured copy of that preparation with the new camera,
//!   `PreparedScene::reaimed`), and, before its first tile at all,
//!   `--download-s` (the measured fetch of the species' lighting blobs, once: the frames share
//!   their lighting); it keeps `--scene-cache` prepared scenes;
//! - adds `--latency-ms` of network round trip to every task.
//!
//! Reported per worker count: the makespan of one frame and of a `--frames`-frame sequence (all
//! frames submitted at once, as `sylva submit` of each frame would), and the scaling efficiency
//! `T(1) / (N · T(N))` of each, against the seed paper's 1.96 / 3.42 / 6.49 / 13.4 speedups on
//! 2 / 4 / 8 / 16 GPUs. `--order cost` hands each frame's tiles out expensive-first instead of
//! in raster order (as a coordinator that knew the cost map would).

use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, ValueEnum};
use sylva_coordinator::scheduler::{
    AttemptId, CostClass, JobId, Scheduler, SchedulerConfig, TaskCost, WorkerId,
};

/// The beech demo frame's measured per-tile seconds (`docs/scaling/beech_tile_costs.csv`, how it
/// was measured is in BENCHMARKS.md, "Scaling by simulation").
const BEECH_TILE_COSTS: &str = include_str!("../../../docs/scaling/beech_tile_costs.csv");

/// In which order a frame's tiles go out.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TileOrder {
    /// Raster order, as the coordinator does today.
    Raster,
    /// Most expensive first (by the cost map).
    Cost,
}

/// Arguments of `sylva bench scaling`.
#[derive(Args)]
pub struct ScalingBenchArgs {
    /// Worker counts to simulate.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8,16,64,256")]
    pub workers: Vec<usize>,
    /// Frames of the sequence.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    /// Per-tile cost map: a CSV of `tile,seconds` lines (default: the beech demo's, measured).
    #[arg(long)]
    pub cost_map: Option<PathBuf>,
    /// Seconds a worker takes to prepare a frame's scene.
    #[arg(long, default_value_t = 5.2)]
    pub prep_s: f64,
    /// Seconds a worker takes to fetch the species lighting blobs (once).
    #[arg(long, default_value_t = 0.31)]
    pub download_s: f64,
    /// Tasks each worker keeps in flight.
    #[arg(long, default_value_t = 2)]
    pub credits: u32,
    /// Prepared scenes a worker keeps.
    #[arg(long, default_value_t = 2)]
    pub scene_cache: usize,
    /// Network round trip added to every task, milliseconds.
    #[arg(long, default_value_t = 0.5)]
    pub latency_ms: f64,
    /// Relative variation of a tile's cost from frame to frame (a camera path changes the view
    /// slowly): each frame scales each tile by a deterministic factor in [1 − v, 1 + v].
    #[arg(long, default_value_t = 0.2)]
    pub frame_variation: f64,
    /// The order in which a frame's tiles go out.
    #[arg(long, value_enum, default_value_t = TileOrder::Raster)]
    pub order: TileOrder,
    /// How the sequence's frames differ: `camera` (a camera path: a worker holding a prepared
    /// frame re-aims it for the next in `--reaim-s`) or `scene` (every frame a new scene,
    /// prepared in full).
    #[arg(long, value_enum, default_value_t = FramesDiffer::Camera)]
    pub frames_differ: FramesDiffer,
    /// Seconds a worker takes to re-aim a prepared frame for the next one of a camera path.
    #[arg(long, default_value_t = 0.5)]
    pub reaim_s: f64,
    /// Run the scheduler without scene affinity (every worker takes the oldest frame's tiles
    /// first), as before it had any.
    #[arg(long)]
    pub no_affinity: bool,
}

/// What changes from one frame of the sequence to the next.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FramesDiffer {
    /// Only the camera.
    Camera,
    /// The scene.
    Scene,
}

/// Reads a `tile,seconds` CSV (a header line and `#` comments allowed).
fn parse_costs(text: &str, from: &str) -> anyhow::Result<Vec<f64>> {
    let mut costs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with("tile") {
            continue;
        }
        let seconds = line
            .split(',')
            .nth(1)
            .and_then(|s| s.trim().parse::<f64>().ok())
            .filter(|s| s.is_finite() && *s > 0.0)
            .with_context(|| {
                format!("{from}:{}: expected `tile,seconds` with seconds > 0", n + 1)
            })?;
        costs.push(seconds);
    }
    anyhow::ensure!(!costs.is_empty(), "{from}: no tile costs");
    Ok(costs)
}

/// A deterministic factor in [1 − v, 1 + v] for tile `tile` of frame `frame`.
fn variation(frame: usize, tile: usize, v: f64) -> f64 {
    let mut x = (frame as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (tile as u64);
    x ^= x >> 31;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 29;
    let unit = (x >> 11) as f64 / (1u64 << 53) as f64;
    1.0 + v * (2.0 * unit - 1.0)
}

struct SimWorker {
    id: WorkerId,
    queue: VecDeque<(AttemptId, JobId, usize)>,
    busy: bool,
    prepared: VecDeque<JobId>,
    downloaded: bool,
}

/// Simulates `workers` workers rendering `frames` frames; returns the makespan in seconds.
fn simulate(args: &ScalingBenchArgs, costs: &[f64], workers: usize, frames: usize) -> f64 {
    let t0 = Instant::now();
    let at = |s: f64| t0 + Duration::from_secs_f64(s);
    let mut sched = Scheduler::new(SchedulerConfig {
        lease_timeout: Duration::from_secs(1 << 30),
        task_deadline_first: Duration::from_secs(1 << 30),
        task_deadline_min: Duration::from_secs(1 << 30),
        max_credits: args.credits.max(1),
        scene_affinity: !args.no_affinity,
        ..SchedulerConfig::default()
    });
    // Task index → tile, per frame: raster order or most expensive first.
    let mut order: Vec<usize> = (0..costs.len()).collect();
    if args.order == TileOrder::Cost {
        order.sort_by(|&a, &b| costs[b].total_cmp(&costs[a]));
    }
    let mut frame_of = std::collections::HashMap::new();
    for f in 0..frames {
        let cost = TaskCost {
            class: CostClass::Tile,
            units: 1.0,
        };
        let job = sched.add_job(vec![Vec::new(); costs.len()], vec![cost; costs.len()]);
        frame_of.insert(job, f);
    }
    let mut sim: Vec<SimWorker> = (0..workers)
        .map(|_| SimWorker {
            id: sched.add_worker(t0),
            queue: VecDeque::new(),
            busy: false,
            prepared: VecDeque::new(),
            downloaded: false,
        })
        .collect();
    let index_of: std::collections::HashMap<WorkerId, usize> =
        sim.iter().enumerate().map(|(i, w)| (w.id, i)).collect();
    for w in &sim {
        sched.grant_credits(w.id, args.credits, t0);
    }
    let latency = args.latency_ms / 1000.0;
    // (finish time in µs, worker index, attempt) of the task each busy worker runs.
    let mut events: BinaryHeap<Reverse<(u64, usize, AttemptId)>> = BinaryHeap::new();
    let mut now = 0.0f64;
    let mut makespan = 0.0f64;
    let total = frames * costs.len();
    let mut done = 0usize;
    loop {
        for d in sched.dispatch(at(now)) {
            sim[index_of[&d.worker]]
                .queue
                .push_back((d.attempt, d.job, d.task));
        }
        for (i, w) in sim.iter_mut().enumerate() {
            if w.busy {
                continue;
            }
            let Some((attempt, job, task)) = w.queue.pop_front() else {
                continue;
            };
            let frame = frame_of[&job];
            let tile = order[task];
            let mut seconds = latency + costs[tile] * variation(frame, tile, args.frame_variation);
            if !w.downloaded {
                w.downloaded = true;
                seconds += args.download_s;
            }
            if let Some(pos) = w.prepared.iter().position(|&j| j == job) {
                w.prepared.remove(pos);
            } else if args.frames_differ == FramesDiffer::Camera && !w.prepared.is_empty() {
                seconds += args.reaim_s;
            } else {
                seconds += args.prep_s;
            }
            w.prepared.push_front(job);
            w.prepared.truncate(args.scene_cache.max(1));
            w.busy = true;
            let finish = ((now + seconds) * 1e6).round() as u64;
            events.push(Reverse((finish, i, attempt)));
        }
        let Some(Reverse((finish, i, attempt))) = events.pop() else {
            break;
        };
        now = finish as f64 / 1e6;
        let w = &mut sim[i];
        w.busy = false;
        sched
            .complete(w.id, attempt, at(now))
            .expect("the simulated worker holds the lease");
        sched.grant_credits(w.id, 1, at(now));
        done += 1;
        makespan = now;
    }
    assert_eq!(done, total, "every tile of every frame was simulated");
    makespan
}

/// Runs `sylva bench scaling`.
pub fn run(args: ScalingBenchArgs) -> anyhow::Result<()> {
    let costs = match &args.cost_map {
        Some(path) => parse_costs(
            &std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?,
            &path.display().to_string(),
        )?,
        None => parse_costs(BEECH_TILE_COSTS, "docs/scaling/beech_tile_costs.csv")?,
    };
    anyhow::ensure!(
        args.workers.iter().all(|&n| (1..=4096).contains(&n)),
        "--workers: each count must be from 1 to 4096"
    );
    anyhow::ensure!(
        (1..=10_000).contains(&args.frames),
        "--frames must be from 1 to 10000"
    );
    for (name, v) in [
        ("--prep-s", args.prep_s),
        ("--download-s", args.download_s),
        ("--latency-ms", args.latency_ms),
        ("--reaim-s", args.reaim_s),
    ] {
        anyhow::ensure!(
            v.is_finite() && (0.0..=3600.0).contains(&v),
            "{name} must be from 0 to 3600"
        );
    }
    anyhow::ensure!(
        (0.0..1.0).contains(&args.frame_variation),
        "--frame-variation must be from 0 to below 1"
    );
    let (max, min) = costs
        .iter()
        .fold((0.0f64, f64::INFINITY), |(a, b), &c| (a.max(c), b.min(c)));
    println!(
        "cost map: {} tiles, {:.3} s in all, {:.3}–{:.3} s per tile ({:.1}×); prep {:.2} s, \
         download {:.2} s, re-aim {:.2} s, frames differ in {:?}, {} credits, latency {} ms, \
         order {:?}, scene affinity {}",
        costs.len(),
        costs.iter().sum::<f64>(),
        min,
        max,
        max / min,
        args.prep_s,
        args.download_s,
        args.reaim_s,
        args.frames_differ,
        args.credits,
        args.latency_ms,
        args.order,
        if args.no_affinity { "off" } else { "on" }
    );
    let seed = [(2, 1.96), (4, 3.42), (8, 6.49), (16, 13.4)];
    let one_frame = simulate(&args, &costs, 1, 1);
    let one_seq = simulate(&args, &costs, 1, args.frames);
    println!(
        "{:>8} {:>12} {:>10} {:>14} {:>10} {:>10}",
        "workers", "frame (s)", "frame eff", "sequence (s)", "seq eff", "seed eff"
    );
    for &n in &args.workers {
        let frame = simulate(&args, &costs, n, 1);
        let seq = simulate(&args, &costs, n, args.frames);
        let seed_eff = seed
            .iter()
            .find(|(k, _)| *k == n)
            .map(|(k, s)| format!("{:.1} %", 100.0 * s / *k as f64))
            .unwrap_or_else(|| "—".into());
        println!(
            "{n:>8} {frame:>12.3} {:>9.1} % {seq:>14.2} {:>9.1} % {seed_eff:>10}",
            100.0 * one_frame / (n as f64 * frame),
            100.0 * one_seq / (n as f64 * seq),
        );
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn args(order: TileOrder) -> ScalingBenchArgs {
        ScalingBenchArgs {
            workers: vec![1],
            frames: 3,
            cost_map: None,
            prep_s: 1.0,
            download_s: 0.5,
            credits: 2,
            scene_cache: 2,
            latency_ms: 0.0,
            frame_variation: 0.0,
            order,
            frames_differ: FramesDiffer::Scene,
            reaim_s: 0.25,
            no_affinity: false,
        }
    }

    #[test]
    fn one_worker_takes_the_sum_of_the_costs_plus_one_preparation_per_frame_and_one_download() {
        let costs = [1.0, 2.0, 3.0];
        let a = args(TileOrder::Raster);
        let t = simulate(&a, &costs, 1, 3);
        assert!((t - (3.0 * 6.0 + 3.0 * 1.0 + 0.5)).abs() < 1e-5, "{t}");
    }

    #[test]
    fn a_camera_path_prepares_once_and_re_aims_for_each_later_frame() {
        let costs = [1.0, 2.0, 3.0];
        let a = ScalingBenchArgs {
            frames_differ: FramesDiffer::Camera,
            ..args(TileOrder::Raster)
        };
        let t = simulate(&a, &costs, 1, 3);
        assert!(
            (t - (3.0 * 6.0 + 1.0 + 2.0 * 0.25 + 0.5)).abs() < 1e-5,
            "{t}"
        );
    }

    #[test]
    fn expensive_first_shortens_a_frame_whose_costliest_tile_comes_last() {
        // Two workers, tiles 1, 1, 1, 1, 4 s: raster order leaves the 4 s tile for the end.
        let costs = [1.0, 1.0, 1.0, 1.0, 4.0];
        let mut raster = args(TileOrder::Raster);
        raster.prep_s = 0.0;
        raster.download_s = 0.0;
        raster.credits = 1;
        let cost_first = ScalingBenchArgs {
            order: TileOrder::Cost,
            ..args(TileOrder::Cost)
        };
        let cost_first = ScalingBenchArgs {
            prep_s: 0.0,
            download_s: 0.0,
            credits: 1,
            ..cost_first
        };
        let slow = simulate(&raster, &costs, 2, 1);
        let fast = simulate(&cost_first, &costs, 2, 1);
        assert!((slow - 6.0).abs() < 1e-5, "{slow}");
        assert!((fast - 4.0).abs() < 1e-5, "{fast}");
    }

    #[test]
    fn the_measured_cost_map_parses_and_bad_lines_name_their_line() {
        let costs = parse_costs(BEECH_TILE_COSTS, "beech").unwrap();
        assert_eq!(costs.len(), 98);
        let e = parse_costs("tile,seconds\n0,0.5\n1,NaN\n", "x.csv").unwrap_err();
        assert!(e.to_string().contains("x.csv:3"), "{e}");
    }
}
