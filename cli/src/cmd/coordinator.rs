//! `sylva coordinator`: runs the coordinator's gRPC services on an address until Ctrl-C or
//! SIGTERM.

use std::time::Duration;

use anyhow::Context;
use clap::Args;
use sylva_coordinator::scheduler::SchedulerConfig;
use sylva_coordinator::{Coordinator, CoordinatorConfig};

/// Arguments of `sylva coordinator`.
#[derive(Args)]
pub struct CoordinatorArgs {
    /// Address to listen on.
    #[arg(long, default_value = "0.0.0.0:7400")]
    pub listen: String,
    /// Seconds of silence after which a worker is lost and its tasks requeued.
    #[arg(long, default_value_t = 10.0)]
    pub lease_timeout_s: f64,
    /// Most bytes the in-memory blob store holds.
    #[arg(long, default_value_t = 8 << 30)]
    pub max_blob_store_bytes: u64,
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Runs `sylva coordinator`.
pub fn run(args: CoordinatorArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(&args.listen)
            .await
            .with_context(|| format!("cannot listen on {}", args.listen))?;
        let addr = listener.local_addr()?;
        anyhow::ensure!(
            args.lease_timeout_s.is_finite() && args.lease_timeout_s > 0.0,
            "--lease-timeout-s must be a positive number of seconds"
        );
        let config = CoordinatorConfig {
            scheduler: SchedulerConfig {
                lease_timeout: Duration::from_secs_f64(args.lease_timeout_s),
                ..SchedulerConfig::default()
            },
            max_blob_store_bytes: args.max_blob_store_bytes,
            ..CoordinatorConfig::default()
        };
        tracing::info!("coordinator listening on {addr}");
        Coordinator::new(config)
            .serve(listener, shutdown_signal())
            .await
            .context("serving")?;
        Ok(())
    })
}
