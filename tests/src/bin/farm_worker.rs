//! `farm_worker`: a worker process for the end-to-end tests, so that a test can kill a real
//! process (SIGKILL) in the middle of a job. It runs the same worker loop as `sylva worker
//! --backend cpu`, over a CPU backend that can be slowed down per tile.
//!
//! Usage: `farm_worker COORDINATOR_URL CACHE_DIR [TILE_DELAY_MS]`. It prints `ready` once its
//! worker loop is started and exits when the coordinator is gone for good or on SIGTERM (drain).

use std::path::PathBuf;

use std::time::Duration;

use anyhow::Context as _;
use sylva_tests::backend::TestBackend;
use sylva_worker::local_farm::{link_to, scene_cache_in, LocalWorker};
use sylva_worker::runner::WorkerConfig;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let url = args
        .next()
        .context("usage: farm_worker COORDINATOR_URL CACHE_DIR [TILE_DELAY_MS]")?;
    let cache_dir = PathBuf::from(args.next().context("missing CACHE_DIR")?);
    let tile_delay_ms: u64 = match args.next() {
        Some(s) => s
            .parse()
            .with_context(|| format!("TILE_DELAY_MS {s:?} is not a number"))?,
        None => 0,
    };
    let (backend, _) = TestBackend::cpu()?
        .tile_delay(Duration::from_millis(tile_delay_ms))
        .build();
    let scenes = scene_cache_in(&cache_dir, 1 << 30, 2)?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let link = link_to(&url)?;
        let config = WorkerConfig {
            name: format!("farm_worker/{}", std::process::id()),
            max_connect_attempts: Some(50),
            ..WorkerConfig::default()
        };
        let mut worker = LocalWorker::spawn(link, config, backend, scenes);
        println!("ready");
        worker.join().await?;
        Ok(())
    })
}
