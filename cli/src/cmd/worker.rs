//! `sylva worker`: one worker loop per adapter, dialling the coordinator. On Ctrl-C or SIGTERM
//! it drains: takes no new tasks, finishes those in flight, then exits.

use std::path::PathBuf;
use std::sync::Arc;

use super::credentials::CredentialArgs;
use anyhow::Context;
use clap::{Args, ValueEnum};
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::Backend;
use sylva_worker::blob_cache::BlobCache;
use sylva_worker::local_farm::{drain_all, link_with, LocalWorker};
use sylva_worker::runner::WorkerConfig;
use sylva_worker::scenes::SceneCache;

/// Which backend a worker runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BackendChoice {
    /// A GPU adapter when this build has one, else the CPU.
    Auto,
    /// The CPU reference on all cores.
    Cpu,
    /// The wgpu backend (fails when this build or machine has none).
    Wgpu,
}

/// Arguments of `sylva worker`.
#[derive(Args)]
pub struct WorkerArgs {
    /// The coordinator's URL, e.g. `http://render-head:7400`.
    #[arg(long)]
    pub coordinator: String,
    /// Backend to run.
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    /// CPU backend threads (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Folder of the blob cache (default: the system temporary folder's `sylva-blobs`).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Most bytes the blob cache keeps on disk.
    #[arg(long, default_value_t = 4 << 30)]
    pub cache_max_bytes: u64,
    /// Prepared scenes kept in memory.
    #[arg(long, default_value_t = 2)]
    pub scene_cache: usize,
    /// Tasks kept in flight. Default: twice the backend's tile batch (2 for `cpu`, 32 for `wgpu`,
    /// which renders up to 16 queued tiles of one scene in one submission).
    #[arg(long)]
    pub credits: Option<u32>,
    /// With `--backend wgpu`: run on this adapter only (its index in the list the worker logs at
    /// start); default: one worker loop per adapter.
    #[arg(long)]
    pub adapter: Option<usize>,
    /// Name shown by `sylva status` (default: host name and backend).
    #[arg(long)]
    pub name: Option<String>,
    /// Serve this process's Prometheus metrics (`GET /metrics`, HTTP) on this address, e.g.
    /// `0.0.0.0:9401`: device busy time, tasks, scene preparation times, cache hits.
    #[arg(long)]
    pub metrics_listen: Option<String>,
    /// Token and TLS settings.
    #[command(flatten)]
    pub credentials: CredentialArgs,
}

/// The backends (one per adapter) for a choice: `cpu` is what `cpu` builds (the CPU reference);
/// `wgpu` opens every adapter wgpu finds (or only `adapter`), software ones included, and fails
/// when none opens; `auto` opens the hardware GPU adapters and falls back to `cpu` when there
/// are none. Shared by `sylva worker` and `sylva render`. Both backends render ambient- and LB-lit tiles and solve species lighting tasks.
pub fn backends(
    choice: BackendChoice,
    adapter: Option<usize>,
    cpu: impl FnOnce() -> anyhow::Result<Vec<Arc<dyn Backend>>>,
) -> anyhow::Result<Vec<Arc<dyn Backend>>> {
    match choice {
        BackendChoice::Cpu => cpu(),
        BackendChoice::Wgpu => Ok(sylva_worker::backend::wgpu::open_backends(adapter)?),
        BackendChoice::Auto => {
            let gpus = sylva_worker::backend::wgpu::open_hardware_backends();
            if gpus.is_empty() {
                tracing::info!("no hardware GPU adapter; using the CPU backend");
                cpu()
            } else {
                Ok(gpus)
            }
        }
    }
}

fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "localhost".into())
}

/// Runs `sylva worker`.
pub fn run(args: WorkerArgs) -> anyhow::Result<()> {
    let threads = args.threads;
    let backends = backends(args.backend, args.adapter, || {
        Ok(vec![Arc::new(CpuBackend::new(threads)?) as Arc<dyn Backend>])
    })?;
    let cache_dir = args
        .cache_dir
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join("sylva-blobs"));
    let blobs = Arc::new(BlobCache::open(&cache_dir, args.cache_max_bytes)?);
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        if let Some(addr) = &args.metrics_listen {
            let listener = tokio::net::TcpListener::bind(addr)
                .await
                .with_context(|| format!("cannot listen on {addr} (--metrics-listen)"))?;
            tracing::info!("metrics on http://{}/metrics", listener.local_addr()?);
            // Served until the process exits.
            tokio::spawn(sylva_proto::metrics_http::serve(
                listener,
                || sylva_worker::metrics::global().text(),
                std::future::pending(),
            ));
        }
        let link = link_with(&args.coordinator, &args.credentials.load()?)?;
        let mut workers = Vec::new();
        for (i, backend) in backends.into_iter().enumerate() {
            let info = backend.describe();
            let name = args
                .name
                .clone()
                .unwrap_or_else(|| format!("{}/{}{i}", host_name(), info.backend.as_str()));
            tracing::info!(
                "worker {name}: {} ({}, {} cores)",
                info.adapter_name,
                info.adapter_type.as_str(),
                info.cores
            );
            let config = WorkerConfig {
                name,
                credits: args.credits,
                ..WorkerConfig::default()
            };
            // Solved species lighting lives beside the blobs, named by its solve key.
            let scenes = Arc::new(
                SceneCache::new(args.scene_cache, Arc::clone(&blobs))
                    .with_lb_cache(Some(cache_dir.join("lb"))),
            );
            workers.push(LocalWorker::spawn(
                Arc::clone(&link),
                config,
                backend,
                scenes,
            ));
        }
        // Every loop runs until the coordinator is gone for good or a signal asks for a drain.
        let all_ended = async {
            for w in &mut workers {
                w.join().await?;
            }
            anyhow::Ok(())
        };
        tokio::select! {
            result = all_ended => return result,
            () = super::coordinator::shutdown_signal() => {
                tracing::info!("signal received: draining");
            }
        }
        // Every loop stops taking tasks at once, then each finishes what it holds.
        Ok(drain_all(&mut workers).await?)
    })
}
