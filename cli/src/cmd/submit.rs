//! `sylva submit`: uploads a scene's missing blobs to a coordinator, submits it, shows a progress
//! bar while it renders (and, for a frame sequence, a line as each frame completes), and writes
//! the outputs (a sequence's as numbered files, [`frame_path`]). The embedded `sylva render` uses the same
//! [`submit_and_fetch`]. A coordinator that goes away while the job renders (a restart, a
//! crash) is waited for: the client reconnects with backoff for up to
//! [`RECONNECT_FOR`] and keeps watching the job, which the coordinator resumed.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::credentials::CredentialArgs;
use anyhow::Context;
use clap::Args;
use sylva_coordinator::client::{self, GrpcClient, RenderApi, SceneBlobs};
use sylva_core::output::ImageFormat;
use sylva_proto::auth::Credentials;
use sylva_proto::v1;

/// Arguments of `sylva submit`.
#[derive(Args)]
pub struct SubmitArgs {
    /// Scene file (TOML); mesh files it names are uploaded with it.
    pub scene: PathBuf,
    /// The coordinator's URL, e.g. `http://render-head:7400`.
    #[arg(long)]
    pub coordinator: String,
    /// Output image(s); the format follows the extension (.exr linear with AOV layers, .png
    /// tone-mapped). Repeat to write several.
    #[arg(short, long = "output", default_value = "out.exr")]
    pub outputs: Vec<PathBuf>,
    /// A label for `sylva status`.
    #[arg(long)]
    pub name: Option<String>,
    /// Render progressively: the whole frame first at 1 sample per pixel, then refinement
    /// passes that double the samples so far up to the scene's `samples_per_pixel`, each pass a
    /// set of tile tasks (watchers see every tile refine). The image is byte-identical to a
    /// render without it. Needs workers whose backend renders sample ranges (the CPU backend;
    /// the wgpu backend for `shade`-integrator scenes).
    #[arg(long)]
    pub progressive: bool,
    /// Token and TLS settings.
    #[command(flatten)]
    pub credentials: CredentialArgs,
}

/// Submits `blobs` to the coordinator at `url` with render `options` (`None`: the defaults),
/// follows it with a progress bar, and writes each of `outputs`. Returns the final status.
pub async fn submit_and_fetch(
    url: &str,
    blobs: &SceneBlobs,
    name: &str,
    options: Option<v1::RenderOptions>,
    outputs: &[PathBuf],
    credentials: &Credentials,
) -> anyhow::Result<v1::JobStatus> {
    let formats = outputs
        .iter()
        .map(|p| ImageFormat::from_path(p).map_err(anyhow::Error::msg))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut c = GrpcClient::connect_with(url, credentials).await?;
    let sent = client::upload_missing(&mut c, blobs).await?;
    tracing::debug!("uploaded {sent} bytes of blobs");
    let job = c
        .submit_job(client::submit_request_with(blobs, name, options))
        .await
        .map_err(|s| {
            anyhow::anyhow!(
                "the coordinator refused the job: {} ({:?})",
                s.message(),
                s.code()
            )
        })?;
    // Species lighting first (when the job solves any), then the tiles.
    let mut lighting = (job.lighting_tasks > 0).then(|| {
        crate::progress::Progress::new(u64::from(job.lighting_tasks), "species lighting solves")
    });
    let mut tiles: Option<crate::progress::Progress> = None;
    // 0 from a coordinator older than frame sequences: one frame.
    let frames = job.frames_total.max(1);
    // 0 from a coordinator older than progressive rendering: one pass per tile.
    let passes = job.passes_per_tile.max(1);
    let mut frames_reported = 0u32;
    let status = watch_riding_out_restarts(&mut c, url, credentials, &job.job_id, |e| {
        if let Some(v1::job_event::Event::Progress(s) | v1::job_event::Event::Finished(s)) =
            &e.event
        {
            if let Some(p) = &s.progress {
                if let Some(l) = &lighting {
                    l.set(u64::from(p.lighting_done));
                    if p.lighting_done < p.lighting_total {
                        return;
                    }
                    l.finish();
                    lighting = None;
                }
                let bar = tiles.get_or_insert_with(|| {
                    let unit = match (frames > 1, passes > 1) {
                        (true, false) => "tiles of all frames",
                        (false, false) => "tiles",
                        (true, true) => "tile passes of all frames",
                        (false, true) => "tile passes",
                    };
                    let total = u64::from(job.tiles_total) * u64::from(passes);
                    crate::progress::Progress::new(total, unit)
                });
                bar.set(if passes > 1 {
                    u64::from(p.passes_done)
                } else {
                    u64::from(p.tiles_done)
                });
                if frames > 1 && p.frames_done > frames_reported {
                    frames_reported = p.frames_done;
                    let per_frame = job.tiles_total / frames;
                    let busy: Vec<String> = p
                        .frame_tiles_done
                        .iter()
                        .enumerate()
                        .filter(|(_, &n)| n > 0 && n < per_frame)
                        .map(|(f, n)| format!("frame {} at {n}/{per_frame} tiles", f + 1))
                        .collect();
                    let busy = if busy.is_empty() {
                        String::new()
                    } else {
                        format!("; {}", busy.join(", "))
                    };
                    bar.println(&format!("frames done: {frames_reported}/{frames}{busy}"));
                }
            }
        }
    })
    .await?;
    for p in lighting.iter().chain(&tiles) {
        p.finish();
    }
    if status.state != v1::JobState::Succeeded as i32 {
        let state = v1::JobState::try_from(status.state).map_or("unknown", |s| s.as_str_name());
        anyhow::bail!("job {} ended as {state}: {}", job.job_id, status.error);
    }
    for (path, format) in outputs.iter().zip(formats) {
        for frame in 0..frames {
            let path = frame_path(path, frame, frames);
            for attempt in 1.. {
                match fetch_to_file(&mut c, &job.job_id, format, frame, &path).await {
                    Ok(()) => break,
                    Err(e)
                        if attempt < MAX_FETCH_ATTEMPTS
                            && e.downcast_ref().is_some_and(is_connection_loss) =>
                    {
                        tracing::warn!(
                            "lost the coordinator ({e}); reconnecting to fetch the outputs"
                        );
                        c = reconnect(url, credentials, &job.job_id).await?;
                    }
                    Err(e) => return Err(e),
                }
            }
            println!("wrote {}", path.display());
        }
    }
    Ok(status)
}

/// Where frame `frame` (0-based) of a job of `frames` frames goes for the output `path`: `path`
/// itself for one frame, else `path` with `_0001`, `_0002`, … (1-based, at least 4 digits)
/// before its extension: `out/shadow.png` → `out/shadow_0001.png`.
pub fn frame_path(path: &Path, frame: u32, frames: u32) -> PathBuf {
    if frames <= 1 {
        return path.to_path_buf();
    }
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = match path.extension() {
        Some(ext) => format!(
            "{stem}_{:04}.{}",
            u64::from(frame) + 1,
            ext.to_string_lossy()
        ),
        None => format!("{stem}_{:04}", u64::from(frame) + 1),
    };
    path.with_file_name(name)
}

/// How long a client keeps trying to reach a coordinator that went away while its job rendered.
pub const RECONNECT_FOR: Duration = Duration::from_secs(600);

/// How many times one output is fetched when the connection keeps breaking.
const MAX_FETCH_ATTEMPTS: u32 = 20;

/// Whether `e` means the connection to the coordinator was lost (it stopped or restarted), not
/// that the coordinator refused something.
fn is_connection_loss(e: &client::ClientError) -> bool {
    match e {
        client::ClientError::Rpc { status, .. } => matches!(
            status.code(),
            tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Cancelled
        ),
        client::ClientError::Protocol(_) | client::ClientError::Local { .. } => false,
    }
}

/// Watches job `job_id` to its end like [`client::watch_until_done`]; when the connection is
/// lost, reconnects to `url` ([`reconnect`]) and watches again. `c` is the connection in use at
/// the end.
async fn watch_riding_out_restarts(
    c: &mut GrpcClient,
    url: &str,
    credentials: &Credentials,
    job_id: &str,
    mut on_event: impl FnMut(&v1::JobEvent) + Send,
) -> anyhow::Result<v1::JobStatus> {
    loop {
        let lost = match client::watch_until_done(c, job_id, false, &mut on_event).await {
            Ok(status) => return Ok(status),
            // A stream that ended without the job's end: the coordinator shut down.
            Err(e) if is_connection_loss(&e) || matches!(e, client::ClientError::Protocol(_)) => e,
            Err(e) => return Err(e.into()),
        };
        tracing::warn!("lost the coordinator ({lost}); reconnecting to follow {job_id}");
        *c = reconnect(url, credentials, job_id).await?;
    }
}

/// Connects to `url` again after the connection was lost, with backoff (0.2 s doubling to 5 s)
/// for up to [`RECONNECT_FOR`]; the error names job `job_id` and how to fetch it later.
async fn reconnect(
    url: &str,
    credentials: &Credentials,
    job_id: &str,
) -> anyhow::Result<GrpcClient> {
    let deadline = Instant::now() + RECONNECT_FOR;
    let mut backoff = Duration::from_millis(200);
    loop {
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(5));
        match GrpcClient::connect_with(url, credentials).await {
            Ok(fresh) => return Ok(fresh),
            Err(e) if Instant::now() < deadline => {
                tracing::debug!("coordinator not reachable yet: {e}");
            }
            Err(e) => {
                return Err(anyhow::Error::from(e).context(format!(
                    "the coordinator stayed unreachable for {} s while job {job_id} was followed; \
                     `sylva fetch {job_id}` gets its outputs once it is back",
                    RECONNECT_FOR.as_secs()
                )))
            }
        }
    }
}

/// Streams one output of frame `frame` (0-based) of job `job_id` in `format` into the file
/// `path` (never whole in memory); a failed or corrupt download leaves no file behind.
pub async fn fetch_to_file(
    c: &mut GrpcClient,
    job_id: &str,
    format: ImageFormat,
    frame: u32,
    path: &Path,
) -> anyhow::Result<()> {
    let format = match format {
        ImageFormat::Png => "png",
        ImageFormat::Exr => "exr",
    };
    let file =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut out = std::io::BufWriter::new(file);
    let fetched = client::fetch_frame_output_to(c, job_id, format, frame, &mut out)
        .await
        .map_err(anyhow::Error::from)
        .and_then(|_| {
            out.into_inner()
                .map_err(|e| anyhow::anyhow!("{}", e.error()))
                .with_context(|| format!("cannot write {}", path.display()))
        });
    if fetched.is_err() {
        let _ = std::fs::remove_file(path);
    }
    fetched.map(|_| ())
}

/// Runs `sylva submit`.
pub fn run(args: SubmitArgs) -> anyhow::Result<()> {
    let blobs = client::read_scene_blobs(&args.scene)?;
    let name = args
        .name
        .clone()
        .unwrap_or_else(|| args.scene.display().to_string());
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let status = runtime.block_on(submit_and_fetch(
        &args.coordinator,
        &blobs,
        &name,
        args.progressive
            .then_some(v1::RenderOptions { progressive: true }),
        &args.outputs,
        &args.credentials.load()?,
    ))?;
    let p = status.progress.unwrap_or_default();
    println!(
        "{}: {} species lighting solves and {} tiles{} in {:.2} s ({:.1} tiles/s), {} rays, {} failed attempts",
        status.job_id,
        p.lighting_total,
        p.tiles_total,
        if p.frames_total > 1 {
            format!(" of {} frames", p.frames_total)
        } else {
            String::new()
        },
        p.elapsed_s,
        p.tiles_per_s,
        p.rays_cast,
        p.failed_attempts
    );
    Ok(())
}
