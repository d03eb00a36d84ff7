//! `sylva fetch`: writes the outputs of a finished job (one submitted earlier, perhaps before a
//! restart of the coordinator) to files.

use std::path::PathBuf;

use super::credentials::CredentialArgs;
use anyhow::Context;
use clap::Args;
use sylva_coordinator::client::{GrpcClient, RenderApi};
use sylva_core::output::ImageFormat;

/// Arguments of `sylva fetch`.
#[derive(Args)]
pub struct FetchArgs {
    /// The job's id, as `sylva submit` and `sylva status` print it.
    pub job_id: String,
    /// The coordinator's URL, e.g. `http://render-head:7400`.
    #[arg(long)]
    pub coordinator: String,
    /// Output file(s); the format follows the extension (.exr linear with AOV layers, .png
    /// tone-mapped). Repeat to write several.
    #[arg(short, long = "output", default_value = "out.exr")]
    pub outputs: Vec<PathBuf>,
    /// Token and TLS settings.
    #[command(flatten)]
    pub credentials: CredentialArgs,
}

/// Runs `sylva fetch`.
pub fn run(args: FetchArgs) -> anyhow::Result<()> {
    let formats = args
        .outputs
        .iter()
        .map(|p| ImageFormat::from_path(p).map_err(anyhow::Error::msg))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let mut c = GrpcClient::connect_with(&args.coordinator, &args.credentials.load()?).await?;
        // A sequence job's frames go to numbered files (0 from older coordinators: one frame).
        let frames = c
            .get_job(&args.job_id)
            .await
            .with_context(|| format!("looking up job {}", args.job_id))?
            .progress
            .map_or(1, |p| p.frames_total.max(1));
        for (path, format) in args.outputs.iter().zip(formats) {
            for frame in 0..frames {
                let path = super::submit::frame_path(path, frame, frames);
                super::submit::fetch_to_file(&mut c, &args.job_id, format, frame, &path)
                    .await
                    .with_context(|| format!("fetching job {}", args.job_id))?;
                println!("wrote {}", path.display());
            }
        }
        Ok(())
    })
}
