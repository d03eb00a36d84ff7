//! `sylva status`: the coordinator's jobs, workers and throughput.

use super::credentials::CredentialArgs;
use anyhow::Context;
use clap::Args;
use sylva_coordinator::client::{GrpcClient, RenderApi};
use sylva_proto::v1;

/// Arguments of `sylva status`.
#[derive(Args)]
pub struct StatusArgs {
    /// The coordinator's URL, e.g. `http://render-head:7400`.
    #[arg(long)]
    pub coordinator: String,
    /// Token and TLS settings.
    #[command(flatten)]
    pub credentials: CredentialArgs,
}

fn state_name(state: i32) -> &'static str {
    match v1::JobState::try_from(state) {
        Ok(v1::JobState::Running) => "running",
        Ok(v1::JobState::Succeeded) => "succeeded",
        Ok(v1::JobState::Failed) => "failed",
        Ok(v1::JobState::Cancelled) => "cancelled",
        _ => "unknown",
    }
}

/// Runs `sylva status`.
pub fn run(args: StatusArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let list = runtime.block_on(async {
        let mut c = GrpcClient::connect_with(&args.coordinator, &args.credentials.load()?).await?;
        c.list_jobs()
            .await
            .map_err(|s| anyhow::anyhow!("ListJobs: {} ({:?})", s.message(), s.code()))
    })?;
    println!("workers: {}", list.workers.len());
    for w in &list.workers {
        let caps = w.capabilities.clone().unwrap_or_default();
        println!(
            "  {:<10} {:<24} {:<5} {:<40} cores {:>3}  in flight {:>2}  done {:>6}  failed {:>3}{}",
            w.worker_id,
            w.name,
            caps.backend,
            caps.adapter_name,
            caps.cores,
            w.tasks_in_flight,
            w.tasks_done,
            w.tasks_failed,
            if w.draining { "  draining" } else { "" }
        );
    }
    println!("jobs: {}", list.jobs.len());
    for j in &list.jobs {
        let p = j.progress.clone().unwrap_or_default();
        let eta = if p.eta_s >= 0.0 {
            format!("{:.1} s", p.eta_s)
        } else {
            "?".into()
        };
        println!(
            "  {:<8} {:<10} {:>5}/{:<5} tiles  {:>8.1} tiles/s  eta {:<8} {}x{}  {}{}",
            j.job_id,
            state_name(j.state),
            p.tiles_done,
            p.tiles_total,
            p.tiles_per_s,
            eta,
            j.width,
            j.height,
            j.name,
            if j.error.is_empty() {
                String::new()
            } else {
                format!("  error: {}", j.error)
            }
        );
    }
    Ok(())
}
