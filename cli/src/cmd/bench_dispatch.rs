//! `sylva bench dispatch`: the coordinator's dispatch capacity and the farm's scaling.
//!
//! - **Dispatch**: a coordinator on loopback and 64 simulated workers that answer every
//!   assignment at once with a black tile; reports tiles dispatched, collected and assembled per
//!   second. Nothing is rendered, so this measures the scheduler, the protocol and the framebuffer.
//!   With `--viewers N` the job runs twice on fresh coordinators, first unwatched, then with N
//!   dashboard viewers streaming its tiles (server-sent events over HTTP, as the page does), and
//!   both rates are printed with their ratio.
//! - **Scaling** (`--scaling`): the same scene rendered by 1 and then 2 one-thread CPU workers
//!   through the embedded farm (after a warm-up job, so scene preparation is excluded); reports
//!   the wall-clock efficiency `t1 / (2 · t2)` and the CPU-time efficiency `cpu1 / cpu2` (how much
//!   extra work distribution costs, which stays meaningful on a loaded machine).

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use sylva_coordinator::client::{self, GrpcClient, RenderApi};
use sylva_coordinator::CoordinatorConfig;
use sylva_core::tile::{Tile, TileImage};
use sylva_proto::convert::{pixels_to_proto, tile_from_proto};
use sylva_proto::v1::{
    self, coordinator_message, worker_message, worker_service_client::WorkerServiceClient,
};
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::blob_cache::BlobCache;
use sylva_worker::local_farm::{LocalCoordinator, LocalFarm};
use sylva_worker::runner::WorkerConfig;
use sylva_worker::scenes::SceneCache;
use tokio_stream::wrappers::ReceiverStream;

/// Arguments of `sylva bench dispatch`.
#[derive(Args)]
pub struct DispatchBenchArgs {
    /// Simulated workers.
    #[arg(long, default_value_t = 64)]
    pub workers: usize,
    /// Frame edge in pixels of the dispatch job (square).
    #[arg(long, default_value_t = 1024)]
    pub size_px: u32,
    /// Tile edge in pixels of the dispatch job.
    #[arg(long, default_value_t = 4)]
    pub tile_px: u32,
    /// Also measure 1 → 2 CPU worker scaling on this demo scene (e.g. `beech`).
    #[arg(long)]
    pub scaling: Option<String>,
    /// Width of the scaling scene (its height keeps the aspect).
    #[arg(long, default_value_t = 448)]
    pub scaling_width: u32,
    /// Light the scaling scene with the constant ambient term instead of lattice-Boltzmann.
    #[arg(long)]
    pub scaling_ambient: bool,
    /// Lattice size of the scaling scene's LB solves (default: the scene's).
    #[arg(long)]
    pub scaling_lattice_size: Option<u32>,
    /// Run the dispatch coordinator on this data folder, as `sylva coordinator --data-dir` does:
    /// durable (its state database there, every frame on disk). Default: a temporary folder
    /// (state database there too, frames in memory). The folder must hold no other farm's jobs.
    #[arg(long)]
    pub data_dir: Option<std::path::PathBuf>,
    /// Also run the dispatch job with this many dashboard viewers watching its tiles live.
    #[arg(long, default_value_t = 0)]
    pub viewers: usize,
}

/// A dashboard viewer: streams job `job`'s events from the dashboard at `addr` as the page does
/// (`GET /api/jobs/{id}/events`, open mode) and counts the tiles it receives until `finished`.
async fn dashboard_viewer(addr: std::net::SocketAddr, job: String) -> anyhow::Result<u64> {
    use tokio::io::{AsyncBufReadExt as _, AsyncWriteExt as _};
    let mut stream = tokio::net::TcpStream::connect(addr).await?;
    let request = format!(
        "GET /api/jobs/{job}/events HTTP/1.0\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n"
    );
    stream.write_all(request.as_bytes()).await?;
    let mut lines = tokio::io::BufReader::new(stream).lines();
    let mut tiles = 0;
    while let Some(line) = lines.next_line().await? {
        match line.as_str() {
            "event: tile" => tiles += 1,
            "event: finished" => break,
            _ => {}
        }
    }
    Ok(tiles)
}

fn dispatch_scene(size_px: u32, tile_px: u32) -> String {
    format!(
        r#"
[[species]]
name = "beech"
procedural = {{ preset = "american_beech", seed = 1 }}

[[instances]]
species = "beech"
position = [0.0, 0.0, 0.0]

[camera]
position = [0.0, -20.0, 5.0]
look_at = [0.0, 0.0, 5.0]
width = {size_px}
height = {size_px}

[render]
tile_size = {tile_px}

[lighting]
model = "ambient"
"#
    )
}

/// One simulated worker: answers each assignment at once with a black tile of the right size.
async fn simulated_worker(channel: tonic::transport::Channel, index: usize) -> anyhow::Result<()> {
    let mut client = WorkerServiceClient::new(channel);
    let (up, rx) = tokio::sync::mpsc::channel(256);
    let send = |kind| v1::WorkerMessage { kind: Some(kind) };
    up.send(send(worker_message::Kind::Hello(v1::Hello {
        name: format!("simulated-{index}"),
        capabilities: None,
        protocol_version: sylva_proto::PROTOCOL_VERSION,
        worker_key: String::new(),
    })))
    .await?;
    up.send(send(worker_message::Kind::Credit(v1::Credit { tasks: 2 })))
        .await?;
    let mut down = client.connect(ReceiverStream::new(rx)).await?.into_inner();
    while let Ok(Some(m)) = down.message().await {
        if let Some(coordinator_message::Kind::Assignment(a)) = m.kind {
            let tile: Tile = match &a.task {
                Some(v1::assignment::Task::Tile(t)) => tile_from_proto(t.tile.as_ref())?,
                // The benchmark's scene is ambient-lit: the coordinator schedules no solves.
                Some(v1::assignment::Task::Lb(_)) => {
                    anyhow::bail!("a simulated worker got an LB task for an ambient-lit scene")
                }
                None => continue,
            };
            let data = prost::Message::encode_to_vec(&pixels_to_proto(&TileImage::zeroed(tile)));
            let chunk = v1::ResultChunk {
                task_id: a.task_id,
                offset_bytes: 0,
                total_size_bytes: data.len() as u64,
                data,
            };
            if up
                .send(send(worker_message::Kind::Result(chunk)))
                .await
                .is_err()
                || up
                    .send(send(worker_message::Kind::Credit(v1::Credit { tasks: 1 })))
                    .await
                    .is_err()
            {
                break;
            }
        }
    }
    Ok(())
}

/// What one dispatch run measured: the job's tiles, seconds until its last tile, seconds with
/// its outputs encoded, and the tiles each viewer received.
struct DispatchRun {
    tiles: u32,
    elapsed_s: f64,
    wall_s: f64,
    viewer_tiles: Vec<u64>,
}

async fn dispatch(args: &DispatchBenchArgs) -> anyhow::Result<()> {
    let quiet = dispatch_run(args, 0).await?;
    if args.viewers > 0 {
        let watched = dispatch_run(args, args.viewers).await?;
        let (r0, r1) = (
            f64::from(quiet.tiles) / quiet.elapsed_s,
            f64::from(watched.tiles) / watched.elapsed_s,
        );
        println!(
            "dispatch with {} dashboard viewer(s): {:.0} tiles/s against {:.0} unwatched (ratio {:.2}); tiles streamed to each viewer: {:?} of {}; job with outputs encoded: {:.3} s",
            args.viewers, r1, r0, r1 / r0, watched.viewer_tiles, watched.tiles, watched.wall_s
        );
    }
    Ok(())
}

async fn dispatch_run(args: &DispatchBenchArgs, viewers: usize) -> anyhow::Result<DispatchRun> {
    let config = CoordinatorConfig {
        data_dir: args.data_dir.clone(),
        ..CoordinatorConfig::default()
    };
    let mut coordinator = if viewers > 0 {
        LocalCoordinator::start_with_dashboard(config).await?
    } else {
        LocalCoordinator::start(config).await?
    };
    let url = coordinator.url();
    let channel = tonic::transport::Endpoint::from_shared(url.clone())?
        .connect()
        .await?;
    let sims: Vec<_> = (0..args.workers)
        .map(|i| tokio::spawn(simulated_worker(channel.clone(), i)))
        .collect();
    let mut c = GrpcClient::connect(&url).await?;
    // Let every simulated worker say hello before the clock starts.
    while c.list_jobs().await?.workers.len() < args.workers {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let text = dispatch_scene(args.size_px, args.tile_px).into_bytes();
    let blobs = client::SceneBlobs {
        scene: sylva_proto::digest::BlobDigest::of(&text),
        assets: Vec::new(),
        blobs: vec![(sylva_proto::digest::BlobDigest::of(&text), text)],
    };
    client::upload_missing(&mut c, &blobs).await?;
    let t0 = Instant::now();
    let job = c
        .submit_job(client::submit_request(&blobs, "dispatch bench"))
        .await?;
    let watching: Vec<_> = match coordinator.dashboard_addr() {
        Some(addr) => (0..viewers)
            .map(|_| tokio::spawn(dashboard_viewer(addr, job.job_id.clone())))
            .collect(),
        None => Vec::new(),
    };
    let status = client::watch_until_done(&mut c, &job.job_id, false, |_| {}).await?;
    let wall_s = t0.elapsed().as_secs_f64();
    let p = status.progress.unwrap_or_default();
    let busiest = p
        .tasks_per_worker
        .iter()
        .map(|w| w.tasks_done)
        .max()
        .unwrap_or(0);
    let idlest = p
        .tasks_per_worker
        .iter()
        .map(|w| w.tasks_done)
        .min()
        .unwrap_or(0);
    let mut viewer_tiles = Vec::new();
    for v in watching {
        viewer_tiles.push(v.await??);
    }
    println!(
        "dispatch ({viewers} viewers): {} simulated workers, {} tiles of {}x{} px: last tile in after {:.3} s = {:.0} tiles/s (job with outputs encoded: {:.3} s); tiles per worker {idlest}..{busiest}",
        args.workers,
        p.tiles_total,
        args.tile_px,
        args.tile_px,
        p.elapsed_s,
        f64::from(p.tiles_total) / p.elapsed_s,
        wall_s
    );
    coordinator.stop().await?;
    for s in sims {
        s.abort();
    }
    Ok(DispatchRun {
        tiles: p.tiles_total,
        elapsed_s: p.elapsed_s,
        wall_s,
        viewer_tiles,
    })
}

/// CPU seconds (user + system) this process has used so far, from `/proc/self/stat` (Linux; the
/// kernel reports them in clock ticks of 1/100 s).
pub(crate) fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

/// `(wall seconds, CPU seconds)` for `workers` one-thread CPU workers to render `scene` (a second,
/// warm job, so scene preparation is excluded).
async fn timed_farm(
    scene: &sylva_core::scene::Scene,
    workers: usize,
    lb_cache: &std::path::Path,
) -> anyhow::Result<(f64, f64)> {
    let mut farm = LocalFarm::start(CoordinatorConfig::default()).await?;
    let url = farm.url();
    let dir = tempfile::tempdir()?;
    let blobs_cache = Arc::new(BlobCache::open(dir.path(), u64::MAX)?);
    for i in 0..workers {
        let backend = Arc::new(CpuBackend::new(Some(1))?);
        let scenes = Arc::new(
            SceneCache::new(1, Arc::clone(&blobs_cache))
                .with_lb_cache(Some(lb_cache.to_path_buf())),
        );
        let config = WorkerConfig {
            name: format!("bench/cpu{i}"),
            ..WorkerConfig::default()
        };
        farm.add_worker(config, backend, scenes);
    }
    let blobs = client::scene_blobs_from_scene(scene)?;
    let mut c = GrpcClient::connect(&url).await?;
    client::upload_missing(&mut c, &blobs).await?;
    farm.wait_for_connected(workers, Duration::from_secs(60))
        .await?;
    let mut elapsed_s = 0.0;
    let mut cpu_s = 0.0;
    for round in 0..2 {
        let cpu_before = process_cpu_s().unwrap_or(0.0);
        let job = c
            .submit_job(client::submit_request(&blobs, "scaling bench"))
            .await?;
        let status = client::watch_until_done(&mut c, &job.job_id, false, |_| {}).await?;
        anyhow::ensure!(
            status.state == v1::JobState::Succeeded as i32,
            "job failed: {}",
            status.error
        );
        elapsed_s = status.progress.unwrap_or_default().elapsed_s;
        cpu_s = process_cpu_s().unwrap_or(0.0) - cpu_before;
        if round == 0 {
            tracing::info!(
                "{workers} worker(s): warm-up (with scene preparation) took {elapsed_s:.2} s"
            );
        }
    }
    farm.shutdown().await?;
    Ok((elapsed_s, cpu_s))
}

/// Runs `sylva bench dispatch`.
pub fn run(args: DispatchBenchArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        dispatch(&args).await?;
        if let Some(name) = &args.scaling {
            let mut scene = sylva_core::demo::by_name(name)
                .ok_or_else(|| anyhow::anyhow!("unknown demo scene {name:?}"))?;
            crate::cmd::render::apply_overrides(&mut scene, None, Some(args.scaling_width), None)?;
            if args.scaling_ambient {
                scene.lighting.model = sylva_core::lb::settings::LightingModel::Ambient;
            }
            if let Some(n) = args.scaling_lattice_size {
                scene.lighting.lattice_size = n;
                scene.validate().map_err(|e| anyhow::anyhow!("invalid lattice size: {e}"))?;
            }
            // Both farms share one LB cache: species are solved once, in the first warm-up.
            let lb_cache = tempfile::tempdir()?;
            let (t1, cpu1) = timed_farm(&scene, 1, lb_cache.path()).await?;
            let (t2, cpu2) = timed_farm(&scene, 2, lb_cache.path()).await?;
            println!(
                "scaling: {name} at {}x{}: 1 worker {t1:.2} s wall ({cpu1:.2} CPU s), 2 workers {t2:.2} s wall ({cpu2:.2} CPU s): wall speed-up {:.2}, wall efficiency {:.0}%, CPU-time efficiency {:.0}%",
                scene.camera.width,
                scene.camera.height,
                t1 / t2,
                100.0 * t1 / (2.0 * t2),
                100.0 * cpu1 / cpu2.max(1e-9)
            );
        }
        Ok(())
    })
}
