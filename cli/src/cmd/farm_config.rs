//! `sylva coordinator --config farm.toml`: every coordinator setting in one file, each one
//! overridable by its flag. A flag wins over the file, the file over the built-in default.
//! Unknown keys are errors with the file, line and key; out-of-range values are errors naming
//! the flag, or the key with its file and line, and the range, never panics. Paths in the file
//! are relative to the file.
//! `deploy/farm.example.toml` lists every key with its default.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::Args;
use serde::Deserialize;
use sylva_coordinator::scheduler::SchedulerConfig;
use sylva_coordinator::{AdmissionLimits, CoordinatorConfig};

/// The longest lease timeout and heartbeat interval accepted, seconds (one day).
pub const MAX_INTERVAL_S: f64 = 86_400.0;

/// The file, as written; every key optional.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FarmFile {
    /// Address to listen on.
    pub listen: Option<String>,
    /// Allow neither tokens nor TLS on a non-loopback address.
    pub insecure: Option<bool>,
    /// Address of the ops port (gRPC health and the KEDA scaler; plaintext, no tokens).
    pub ops_listen: Option<String>,
    /// Address of the Prometheus metrics endpoint (HTTP).
    pub metrics_listen: Option<String>,
    /// Address of the web dashboard (HTTP, or HTTPS with the TLS files).
    pub http_listen: Option<String>,
    /// The token file.
    pub tokens: Option<PathBuf>,
    /// Where the blob store and the jobs' frames and outputs live.
    pub data_dir: Option<PathBuf>,
    /// TLS files.
    #[serde(default)]
    pub tls: TlsSection,
    /// Scheduling.
    #[serde(default)]
    pub scheduler: SchedulerSection,
    /// Sizes and budgets.
    #[serde(default)]
    pub limits: LimitsSection,
    /// Where the file's `[scheduler]` and `[limits]` keys were written, for range errors.
    #[serde(skip)]
    pub origin: Origin,
}

/// The file a [`FarmFile`] was read from and the line of each of its `[scheduler]` and
/// `[limits]` keys (`scheduler.lease_timeout_s` → 2).
#[derive(Debug, Default)]
pub struct Origin {
    /// The file.
    pub path: PathBuf,
    /// The line (from 1) of each key's value.
    pub lines: BTreeMap<String, usize>,
}

/// The sections whose values are range-checked, each key with the span of its value.
#[derive(Default, Deserialize)]
struct KeySpans {
    #[serde(default)]
    scheduler: BTreeMap<String, toml::Spanned<serde::de::IgnoredAny>>,
    #[serde(default)]
    limits: BTreeMap<String, toml::Spanned<serde::de::IgnoredAny>>,
}

/// `[tls]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsSection {
    /// PEM certificate chain.
    pub cert: Option<PathBuf>,
    /// PEM private key.
    pub key: Option<PathBuf>,
    /// PEM CA of the client certificates required (mutual TLS).
    pub client_ca: Option<PathBuf>,
}

/// `[scheduler]` of the file, and the flags of the same names.
#[derive(Args, Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchedulerSection {
    /// Seconds of silence after which a worker is lost and its tasks requeued (0 < s ≤ 86400).
    /// Default 10.
    #[arg(long)]
    pub lease_timeout_s: Option<f64>,
    /// Seconds between a worker's heartbeats, shorter than the lease timeout. Default 1.
    #[arg(long)]
    pub heartbeat_interval_s: Option<f64>,
    /// Transient failures of one task (on any workers) after which its job fails. Default 3.
    #[arg(long)]
    pub max_task_failures: Option<usize>,
    /// Seconds before a task that failed transiently goes back to a worker it failed on (only when
    /// no other worker may run it); doubles with each failure (0 < s ≤ 86400). Default 1.
    #[arg(long)]
    pub retry_backoff_s: Option<f64>,
    /// The longest such wait, seconds, at least the first. Default 30.
    #[arg(long)]
    pub retry_backoff_max_s: Option<f64>,
    /// Seconds a task may take before any task of its kind (tiles, lighting solves) in its job
    /// has finished; a task past its deadline is abandoned and retried elsewhere. Default 1800.
    #[arg(long)]
    pub task_deadline_first_s: Option<f64>,
    /// The shortest deadline once a task kind's cost is known, seconds. Default 60.
    #[arg(long)]
    pub task_deadline_min_s: Option<f64>,
    /// A task's deadline is this many times its estimated duration (its cost times the slowest
    /// rate seen in its job), at least the minimum (1 ≤ factor ≤ 1000). Default 10.
    #[arg(long)]
    pub task_deadline_factor: Option<f64>,
    /// Failed tasks of one job after which a worker gets no more of its tasks. Default 3.
    #[arg(long)]
    pub blocklist_after_failures: Option<u32>,
    /// Most credits (tasks in flight) a worker may hold. Default 64.
    #[arg(long)]
    pub max_credits: Option<u32>,
    /// Scene affinity: a worker keeps to the job whose scene it holds prepared while that job
    /// has queued tasks, and otherwise joins the job with the most queued tasks per worker on
    /// it; `false`: every worker takes the oldest job's tasks first. Default true.
    #[arg(long)]
    pub scene_affinity: Option<bool>,
}

/// `[limits]` of the file, and the flags of the same names.
#[derive(Args, Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsSection {
    /// Most bytes the blob store holds on disk (uploads in progress included); blobs no running
    /// job uses are evicted, least recently used first, to make room. Default 8 GiB.
    #[arg(long)]
    pub max_blob_store_bytes: Option<u64>,
    /// Largest blob accepted, bytes. Default 1 GiB.
    #[arg(long)]
    pub max_blob_bytes: Option<u64>,
    /// Largest encoded task result accepted from a worker, and the most bytes of unfinished
    /// results one worker may hold. Default 1 GiB.
    #[arg(long)]
    pub max_result_bytes: Option<u64>,
    /// Most bytes all uploads in progress may hold together. Default 2 GiB.
    #[arg(long)]
    pub max_upload_bytes_in_flight: Option<u64>,
    /// Ended jobs kept for status and fetching. Default 64.
    #[arg(long)]
    pub keep_finished_jobs: Option<usize>,
    /// Seconds an ended job (and its outputs) is kept, across restarts, before it is forgotten.
    /// Default 604800 (7 days).
    #[arg(long)]
    pub finished_job_retention_s: Option<f64>,
    /// Most framebuffer memory one job may take, bytes (65 bytes a pixel); a larger frame is
    /// assembled on disk. Default 4 GiB.
    #[arg(long)]
    pub max_job_framebuffer_bytes: Option<u64>,
    /// Most framebuffer memory all running jobs may take together, bytes; a frame that does not
    /// fit beside them is assembled on disk. Default 8 GiB.
    #[arg(long)]
    pub max_framebuffer_bytes: Option<u64>,
    /// Most disk the jobs' frames may take together, bytes: scratch frames (64 bytes a pixel)
    /// and outputs (up to 79 bytes a pixel); finished jobs' outputs are forgotten, oldest first,
    /// to make room. A frame that fits neither budget is refused. Default 64 GiB.
    #[arg(long)]
    pub max_frame_disk_bytes: Option<u64>,
    /// Most pixels one job's frame may have. Default 268435456 (16384 × 16384).
    #[arg(long)]
    pub max_frame_pixels: Option<u64>,
    /// Most tasks (tiles and lighting solves) one job may have. Default 1,048,576.
    #[arg(long)]
    pub max_tasks_per_job: Option<u64>,
    /// Smallest `render.tile_size` accepted for frames of more than one tile, pixels. Default 4.
    #[arg(long)]
    pub min_tile_size_px: Option<u32>,
    /// Most running jobs one token may have at a time. Default 16.
    #[arg(long)]
    pub max_running_jobs_per_token: Option<usize>,
}

/// The scheduling and size settings given as flags (each `None` when not given); the same
/// sections as the file's.
#[derive(Args, Clone, Debug, Default)]
pub struct Tunables {
    /// `[scheduler]`.
    #[command(flatten)]
    pub scheduler: SchedulerSection,
    /// `[limits]`.
    #[command(flatten)]
    pub limits: LimitsSection,
}

impl FarmFile {
    /// Parses `text`; `path` names the file in errors and anchors its relative paths.
    pub fn parse(text: &str, path: &Path) -> anyhow::Result<Self> {
        let error = |e: toml::de::Error| {
            anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end())
        };
        let mut file: FarmFile = toml::from_str(text).map_err(error)?;
        let spans: KeySpans = toml::from_str(text).map_err(error)?;
        let line_of = |span: std::ops::Range<usize>| text[..span.start].matches('\n').count() + 1;
        let keys = |section: &str, keys: BTreeMap<String, toml::Spanned<_>>| {
            keys.into_iter()
                .map(move |(k, v)| (format!("{section}.{k}"), line_of(v.span())))
                .collect::<Vec<_>>()
        };
        file.origin = Origin {
            path: path.to_path_buf(),
            lines: keys("scheduler", spans.scheduler)
                .into_iter()
                .chain(keys("limits", spans.limits))
                .collect(),
        };
        let dir = path.parent().unwrap_or(Path::new("."));
        for p in [
            &mut file.tokens,
            &mut file.data_dir,
            &mut file.tls.cert,
            &mut file.tls.key,
            &mut file.tls.client_ca,
        ]
        .into_iter()
        .flatten()
        {
            if p.is_relative() {
                *p = dir.join(&*p);
            }
        }
        Ok(file)
    }

    /// Reads and parses a file.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Self::parse(&text, path)
    }
}

impl Origin {
    /// Where a setting came from, for its error: a flag; a key of the file, with the file and
    /// the key's line; or, set by neither, the key's default.
    fn source(&self, flag: &str, key: &str, from: Source) -> String {
        match from {
            Source::Flag => format!("--{flag}"),
            Source::File => match self.lines.get(key) {
                Some(line) => format!("{key} ({}, line {line})", self.path.display()),
                None => format!("{key} ({})", self.path.display()),
            },
            Source::Default => format!("{key} (default)"),
        }
    }

    /// A flag's value, else the file's, else `default`; with the name to blame if it is out of
    /// range, or in conflict with another setting.
    fn pick<T: Copy>(
        &self,
        flag: Option<T>,
        file: Option<T>,
        default: T,
        names: (&str, &str),
    ) -> (T, String) {
        let (value, from) = match (flag, file) {
            (Some(value), _) => (value, Source::Flag),
            (None, Some(value)) => (value, Source::File),
            (None, None) => (default, Source::Default),
        };
        (value, self.source(names.0, names.1, from))
    }
}

/// Which of the three places a setting's value was taken from.
#[derive(Clone, Copy)]
enum Source {
    /// A command-line flag, which overrides the file.
    Flag,
    /// A key of the config file.
    File,
    /// Neither: the built-in default.
    Default,
}

fn seconds(value: f64, name: &str) -> anyhow::Result<Duration> {
    anyhow::ensure!(
        value.is_finite() && value > 0.0 && value <= MAX_INTERVAL_S,
        "{name} must be a number of seconds in (0, {MAX_INTERVAL_S}], got {value}"
    );
    Ok(Duration::from_secs_f64(value))
}

/// A duration setting in seconds: the flag, else the file, else `default`, checked by
/// [`seconds`].
fn seconds_setting(
    origin: &Origin,
    flag: Option<f64>,
    file: Option<f64>,
    default: Duration,
    names: (&str, &str),
) -> anyhow::Result<Duration> {
    let (value, name) = origin.pick(flag, file, default.as_secs_f64(), names);
    seconds(value, &name)
}

fn at_least<T: PartialOrd + Copy + std::fmt::Display>(
    (value, name): (T, String),
    min: T,
) -> anyhow::Result<T> {
    anyhow::ensure!(value >= min, "{name} must be at least {min}, got {value}");
    Ok(value)
}

/// The scheduling, size and budget settings of a coordinator from the flags, the file and the
/// defaults (tokens and TLS are read by the caller), every value checked.
pub fn resolve(flags: &Tunables, file: &FarmFile) -> anyhow::Result<CoordinatorConfig> {
    let defaults = CoordinatorConfig::default();
    let (s, l, origin) = (&file.scheduler, &file.limits, &file.origin);
    let (fs, fl) = (&flags.scheduler, &flags.limits);
    let (sd, ad) = (SchedulerConfig::default(), AdmissionLimits::default());
    let (lease, lease_name) = origin.pick(
        fs.lease_timeout_s,
        s.lease_timeout_s,
        sd.lease_timeout.as_secs_f64(),
        ("lease-timeout-s", "scheduler.lease_timeout_s"),
    );
    let (beat, beat_name) = origin.pick(
        fs.heartbeat_interval_s,
        s.heartbeat_interval_s,
        defaults.heartbeat_interval.as_secs_f64(),
        ("heartbeat-interval-s", "scheduler.heartbeat_interval_s"),
    );
    let lease_timeout = seconds(lease, &lease_name)?;
    let heartbeat_interval = seconds(beat, &beat_name)?;
    anyhow::ensure!(
        heartbeat_interval < lease_timeout,
        "the heartbeat interval ({beat} s, {beat_name}) must be shorter than the lease timeout \
         ({lease} s, {lease_name}), or every worker would be lost between two heartbeats"
    );
    let (backoff, backoff_name) = origin.pick(
        fs.retry_backoff_s,
        s.retry_backoff_s,
        sd.retry_backoff.as_secs_f64(),
        ("retry-backoff-s", "scheduler.retry_backoff_s"),
    );
    let (backoff_max, backoff_max_name) = origin.pick(
        fs.retry_backoff_max_s,
        s.retry_backoff_max_s,
        sd.retry_backoff_max.as_secs_f64(),
        ("retry-backoff-max-s", "scheduler.retry_backoff_max_s"),
    );
    let retry_backoff = seconds(backoff, &backoff_name)?;
    let retry_backoff_max = seconds(backoff_max, &backoff_max_name)?;
    anyhow::ensure!(
        retry_backoff <= retry_backoff_max,
        "the longest retry backoff ({backoff_max} s, {backoff_max_name}) must be at least the \
         first ({backoff} s, {backoff_name})"
    );
    let scheduler = SchedulerConfig {
        lease_timeout,
        max_task_failures: at_least(
            origin.pick(
                fs.max_task_failures,
                s.max_task_failures,
                sd.max_task_failures,
                ("max-task-failures", "scheduler.max_task_failures"),
            ),
            1,
        )?,
        blocklist_after_failures: at_least(
            origin.pick(
                fs.blocklist_after_failures,
                s.blocklist_after_failures,
                sd.blocklist_after_failures,
                (
                    "blocklist-after-failures",
                    "scheduler.blocklist_after_failures",
                ),
            ),
            1,
        )?,
        max_credits: at_least(
            origin.pick(
                fs.max_credits,
                s.max_credits,
                sd.max_credits,
                ("max-credits", "scheduler.max_credits"),
            ),
            1,
        )?,
        retry_backoff,
        retry_backoff_max,
        task_deadline_first: seconds_setting(
            origin,
            fs.task_deadline_first_s,
            s.task_deadline_first_s,
            sd.task_deadline_first,
            ("task-deadline-first-s", "scheduler.task_deadline_first_s"),
        )?,
        task_deadline_min: seconds_setting(
            origin,
            fs.task_deadline_min_s,
            s.task_deadline_min_s,
            sd.task_deadline_min,
            ("task-deadline-min-s", "scheduler.task_deadline_min_s"),
        )?,
        task_deadline_factor: {
            let (factor, name) = origin.pick(
                fs.task_deadline_factor,
                s.task_deadline_factor,
                sd.task_deadline_factor,
                ("task-deadline-factor", "scheduler.task_deadline_factor"),
            );
            anyhow::ensure!(
                factor.is_finite() && (1.0..=1000.0).contains(&factor),
                "{name} must be a number in [1, 1000], got {factor}"
            );
            factor
        },
        scene_affinity: origin
            .pick(
                fs.scene_affinity,
                s.scene_affinity,
                sd.scene_affinity,
                ("scene-affinity", "scheduler.scene_affinity"),
            )
            .0,
    };
    let bytes = |flag, key, default, names| at_least(origin.pick(flag, key, default, names), 1u64);
    let admission = AdmissionLimits {
        max_job_framebuffer_bytes: bytes(
            fl.max_job_framebuffer_bytes,
            l.max_job_framebuffer_bytes,
            ad.max_job_framebuffer_bytes,
            (
                "max-job-framebuffer-bytes",
                "limits.max_job_framebuffer_bytes",
            ),
        )?,
        max_framebuffer_bytes: bytes(
            fl.max_framebuffer_bytes,
            l.max_framebuffer_bytes,
            ad.max_framebuffer_bytes,
            ("max-framebuffer-bytes", "limits.max_framebuffer_bytes"),
        )?,
        max_frame_disk_bytes: bytes(
            fl.max_frame_disk_bytes,
            l.max_frame_disk_bytes,
            ad.max_frame_disk_bytes,
            ("max-frame-disk-bytes", "limits.max_frame_disk_bytes"),
        )?,
        max_frame_pixels: bytes(
            fl.max_frame_pixels,
            l.max_frame_pixels,
            ad.max_frame_pixels,
            ("max-frame-pixels", "limits.max_frame_pixels"),
        )?,
        max_tasks_per_job: bytes(
            fl.max_tasks_per_job,
            l.max_tasks_per_job,
            ad.max_tasks_per_job,
            ("max-tasks-per-job", "limits.max_tasks_per_job"),
        )?,
        min_tile_size_px: at_least(
            origin.pick(
                fl.min_tile_size_px,
                l.min_tile_size_px,
                ad.min_tile_size_px,
                ("min-tile-size-px", "limits.min_tile_size_px"),
            ),
            1,
        )?,
        max_running_jobs_per_owner: at_least(
            origin.pick(
                fl.max_running_jobs_per_token,
                l.max_running_jobs_per_token,
                ad.max_running_jobs_per_owner,
                (
                    "max-running-jobs-per-token",
                    "limits.max_running_jobs_per_token",
                ),
            ),
            1,
        )?,
    };
    Ok(CoordinatorConfig {
        scheduler,
        heartbeat_interval,
        max_blob_store_bytes: bytes(
            fl.max_blob_store_bytes,
            l.max_blob_store_bytes,
            defaults.max_blob_store_bytes,
            ("max-blob-store-bytes", "limits.max_blob_store_bytes"),
        )?,
        max_blob_bytes: bytes(
            fl.max_blob_bytes,
            l.max_blob_bytes,
            defaults.max_blob_bytes,
            ("max-blob-bytes", "limits.max_blob_bytes"),
        )?,
        max_result_bytes: bytes(
            fl.max_result_bytes,
            l.max_result_bytes,
            defaults.max_result_bytes,
            ("max-result-bytes", "limits.max_result_bytes"),
        )?,
        max_upload_bytes_in_flight: bytes(
            fl.max_upload_bytes_in_flight,
            l.max_upload_bytes_in_flight,
            defaults.max_upload_bytes_in_flight,
            (
                "max-upload-bytes-in-flight",
                "limits.max_upload_bytes_in_flight",
            ),
        )?,
        keep_finished_jobs: at_least(
            origin.pick(
                fl.keep_finished_jobs,
                l.keep_finished_jobs,
                defaults.keep_finished_jobs,
                ("keep-finished-jobs", "limits.keep_finished_jobs"),
            ),
            1,
        )?,
        finished_job_retention: {
            let (value, name) = origin.pick(
                fl.finished_job_retention_s,
                l.finished_job_retention_s,
                defaults.finished_job_retention.as_secs_f64(),
                (
                    "finished-job-retention-s",
                    "limits.finished_job_retention_s",
                ),
            );
            anyhow::ensure!(
                value.is_finite() && (0.0..=MAX_RETENTION_S).contains(&value),
                "{name} must be a number of seconds in [0, {MAX_RETENTION_S}], got {value}"
            );
            Duration::from_secs_f64(value)
        },
        admission,
        ..defaults
    })
}

/// The longest retention accepted: ten years.
const MAX_RETENTION_S: f64 = 10.0 * 365.0 * 86400.0;

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = include_str!("../../../deploy/farm.example.toml");

    #[test]
    fn the_example_file_sets_every_key_to_its_default() {
        let path = Path::new("/etc/sylva/farm.toml");
        let file = FarmFile::parse(EXAMPLE, path).expect("the example parses");
        // Mutual TLS is written out but left off, so that the README's walkthrough (clients
        // without certificates) runs on the example as it is.
        let client_ca = "# client_ca = \"clients-ca.pem\"";
        assert!(
            EXAMPLE.contains(client_ca),
            "tls.client_ca is not in the example"
        );
        assert!(file.tls.client_ca.is_none());
        // The ops port and the metrics endpoint are written out but off by default too.
        let ops_listen = "# ops_listen = \"0.0.0.0:7401\"";
        let metrics_listen = "# metrics_listen = \"0.0.0.0:9400\"";
        let http_listen = "# http_listen = \"0.0.0.0:7480\"";
        for key in [ops_listen, metrics_listen, http_listen] {
            assert!(EXAMPLE.contains(key), "{key} is not in the example");
        }
        assert!(file.ops_listen.is_none() && file.metrics_listen.is_none());
        assert!(file.http_listen.is_none());
        // Every key is written out (Debug shows a None for a missing one).
        let every_key = [client_ca, ops_listen, metrics_listen, http_listen]
            .iter()
            .fold(EXAMPLE.to_string(), |text, key| {
                text.replace(key, &key[2..])
            });
        let shown = format!("{:?}", FarmFile::parse(&every_key, path).expect("parses"));
        assert!(
            !shown.contains("None"),
            "a key is missing from the example: {shown}"
        );
        let config = resolve(&Tunables::default(), &file).expect("valid");
        let defaults = CoordinatorConfig::default();
        assert_eq!(
            format!("{:?}", config.scheduler),
            format!("{:?}", defaults.scheduler)
        );
        assert_eq!(
            format!("{:?}", config.admission),
            format!("{:?}", defaults.admission)
        );
        assert_eq!(config.heartbeat_interval, defaults.heartbeat_interval);
        assert_eq!(config.max_blob_store_bytes, defaults.max_blob_store_bytes);
        assert_eq!(config.max_blob_bytes, defaults.max_blob_bytes);
        assert_eq!(config.max_result_bytes, defaults.max_result_bytes);
        assert_eq!(
            config.max_upload_bytes_in_flight,
            defaults.max_upload_bytes_in_flight
        );
        assert_eq!(config.keep_finished_jobs, defaults.keep_finished_jobs);
        assert_eq!(
            config.finished_job_retention,
            defaults.finished_job_retention
        );
        // Relative paths are taken from the file's folder; absolute ones are kept.
        assert_eq!(
            file.tokens.as_deref(),
            Some(Path::new("/etc/sylva/farm-tokens.toml"))
        );
        assert_eq!(file.data_dir.as_deref(), Some(Path::new("/var/lib/sylva")));
        let relative = FarmFile::parse("data_dir = \"data\"\n", path).expect("valid");
        assert_eq!(
            relative.data_dir.as_deref(),
            Some(Path::new("/etc/sylva/data"))
        );
    }

    #[test]
    fn flags_override_the_file_and_the_file_overrides_the_defaults() {
        let file = FarmFile::parse(
            "[scheduler]\nlease_timeout_s = 30\nmax_credits = 8\n[limits]\nmin_tile_size_px = 16\n",
            Path::new("farm.toml"),
        )
        .expect("valid");
        let flags = Tunables {
            scheduler: SchedulerSection {
                lease_timeout_s: Some(5.0),
                ..SchedulerSection::default()
            },
            ..Tunables::default()
        };
        let config = resolve(&flags, &file).expect("valid");
        assert_eq!(config.scheduler.lease_timeout, Duration::from_secs(5));
        assert_eq!(config.scheduler.max_credits, 8);
        assert_eq!(config.admission.min_tile_size_px, 16);
        assert_eq!(config.keep_finished_jobs, 64);
    }

    #[test]
    fn unknown_keys_and_out_of_range_values_are_errors_naming_file_line_and_key() {
        let e = FarmFile::parse(
            "listen = \"0.0.0.0:7400\"\n[limits]\nmax_jobs = 3\n",
            Path::new("farm.toml"),
        )
        .expect_err("unknown key");
        let message = e.to_string();
        assert!(message.starts_with("farm.toml"), "{message}");
        assert!(message.contains("line 3"), "{message}");
        assert!(message.contains("max_jobs"), "{message}");
        let cases = [
            (
                "[scheduler]\nlease_timeout_s = 1e30\n",
                "scheduler.lease_timeout_s",
            ),
            (
                "[scheduler]\nlease_timeout_s = 2\nheartbeat_interval_s = 3\n",
                "shorter than the lease",
            ),
            ("[scheduler]\nmax_credits = 0\n", "scheduler.max_credits"),
            (
                "[limits]\nmin_tile_size_px = 0\n",
                "limits.min_tile_size_px",
            ),
            ("[limits]\nmax_blob_bytes = 0\n", "limits.max_blob_bytes"),
            (
                "[limits]\nmax_frame_pixels = 0\n",
                "limits.max_frame_pixels",
            ),
            (
                "[limits]\nmax_frame_disk_bytes = 0\n",
                "limits.max_frame_disk_bytes",
            ),
            (
                "[limits]\nfinished_job_retention_s = -1\n",
                "limits.finished_job_retention_s",
            ),
        ];
        for (text, wanted) in cases {
            let file = FarmFile::parse(text, Path::new("farm.toml")).expect(text);
            let e = resolve(&Tunables::default(), &file).expect_err(text);
            assert!(e.to_string().contains(wanted), "{text}: {e}");
        }
        let e = FarmFile::parse(
            "[scheduler]\nlease_timeout_s = \"ten\"\n",
            Path::new("farm.toml"),
        )
        .expect_err("a string for a number");
        assert!(e.to_string().contains("lease_timeout_s"), "{e}");
        let flags = Tunables {
            scheduler: SchedulerSection {
                lease_timeout_s: Some(f64::NAN),
                ..SchedulerSection::default()
            },
            ..Tunables::default()
        };
        let e = resolve(&flags, &FarmFile::default()).expect_err("NaN");
        assert!(e.to_string().contains("--lease-timeout-s"), "{e}");
    }

    #[test]
    fn out_of_range_values_in_a_config_file_name_its_path_the_line_and_the_key() {
        let dir = tempfile::tempdir().expect("scratch dir");
        let path = dir.path().join("farm.toml");
        let cases = [
            (
                "# a farm\nlisten = \"127.0.0.1:7400\"\n\n[scheduler]\nmax_credits = 4\n\
                 lease_timeout_s = 1e30\n",
                "scheduler.lease_timeout_s",
                6,
            ),
            (
                "[scheduler]\nlease_timeout_s = 30\n[limits]\nmax_blob_bytes = 1\n\
                 min_tile_size_px = 0\n",
                "limits.min_tile_size_px",
                5,
            ),
            (
                "\nlimits = { max_frame_pixels = 0 }\n",
                "limits.max_frame_pixels",
                2,
            ),
            (
                "listen = \"127.0.0.1:7400\"\nscheduler.task_deadline_factor = 0.5\n",
                "scheduler.task_deadline_factor",
                2,
            ),
        ];
        for (text, key, line) in cases {
            std::fs::write(&path, text).expect("write");
            let file = FarmFile::load(&path).expect(text);
            let e = resolve(&Tunables::default(), &file)
                .expect_err(text)
                .to_string();
            let wanted = format!("{key} ({}, line {line})", path.display());
            assert!(e.contains(&wanted), "{text}: {e}");
        }
        // A flag that overrides the file's key is blamed as the flag.
        std::fs::write(&path, "[scheduler]\nlease_timeout_s = 30\n").expect("write");
        let file = FarmFile::load(&path).expect("valid");
        let mut flags = Tunables::default();
        flags.scheduler.lease_timeout_s = Some(1e30);
        let e = resolve(&flags, &file).expect_err("1e30").to_string();
        assert!(e.contains("--lease-timeout-s"), "{e}");
        assert!(!e.contains("line"), "{e}");
    }

    /// Resolves `text` written to a `farm.toml` under `flags`, expecting an error; returns it
    /// with the file's path as it is shown.
    fn resolve_error(text: &str, flags: &Tunables) -> (String, String) {
        let dir = tempfile::tempdir().expect("scratch dir");
        let path = dir.path().join("farm.toml");
        std::fs::write(&path, text).expect("write");
        let file = FarmFile::load(&path).expect(text);
        let e = resolve(flags, &file).expect_err(text).to_string();
        (e, path.display().to_string())
    }

    #[test]
    fn a_heartbeat_not_shorter_than_the_lease_names_both_keys_their_file_and_lines() {
        let text = "# a farm\n[scheduler]\nlease_timeout_s = 2\nmax_credits = 4\n\
                    heartbeat_interval_s = 3\n";
        let (e, path) = resolve_error(text, &Tunables::default());
        assert!(e.contains("must be shorter than the lease timeout"), "{e}");
        let beat = format!("3 s, scheduler.heartbeat_interval_s ({path}, line 5)");
        let lease = format!("2 s, scheduler.lease_timeout_s ({path}, line 3)");
        assert!(e.contains(&beat), "{e}");
        assert!(e.contains(&lease), "{e}");
        // Keys written as dotted keys of the top level have their lines too.
        let text = "listen = \"127.0.0.1:7400\"\nscheduler.heartbeat_interval_s = 20\n\
                    scheduler.lease_timeout_s = 20\n";
        let (e, path) = resolve_error(text, &Tunables::default());
        assert!(
            e.contains(&format!("scheduler.heartbeat_interval_s ({path}, line 2)")),
            "{e}"
        );
        assert!(
            e.contains(&format!("scheduler.lease_timeout_s ({path}, line 3)")),
            "{e}"
        );
        // A key the file leaves out is blamed as its default, a flag as the flag.
        let mut flags = Tunables::default();
        flags.scheduler.heartbeat_interval_s = Some(60.0);
        let (e, path) = resolve_error("[limits]\nmin_tile_size_px = 8\n", &flags);
        assert!(e.contains("60 s, --heartbeat-interval-s"), "{e}");
        assert!(e.contains("scheduler.lease_timeout_s (default)"), "{e}");
        assert!(!e.contains(&path), "{e}");
        let (e, path) = resolve_error("[scheduler]\nheartbeat_interval_s = 600\n", &flags);
        assert!(e.contains("--heartbeat-interval-s"), "{e}");
        assert!(!e.contains(&path), "the flag overrides the file's key: {e}");
    }

    #[test]
    fn a_retry_backoff_longer_than_its_maximum_names_both_keys_their_file_and_lines() {
        let text = "[scheduler]\nretry_backoff_max_s = 5\nlease_timeout_s = 30\n\n\
                    retry_backoff_s = 8\n";
        let (e, path) = resolve_error(text, &Tunables::default());
        assert!(
            e.contains("the longest retry backoff (5 s, scheduler.retry_backoff_max_s"),
            "{e}"
        );
        assert!(
            e.contains(&format!("scheduler.retry_backoff_max_s ({path}, line 2)")),
            "{e}"
        );
        assert!(e.contains("must be at least the first (8 s"), "{e}");
        assert!(
            e.contains(&format!("scheduler.retry_backoff_s ({path}, line 5)")),
            "{e}"
        );
        // An inline table's keys share its line.
        let text = "\nscheduler = { retry_backoff_s = 2, retry_backoff_max_s = 1 }\n";
        let (e, path) = resolve_error(text, &Tunables::default());
        assert!(
            e.contains(&format!("scheduler.retry_backoff_max_s ({path}, line 2)")),
            "{e}"
        );
        assert!(
            e.contains(&format!("scheduler.retry_backoff_s ({path}, line 2)")),
            "{e}"
        );
        // A first backoff above the default maximum (30 s) blames the maximum as the default.
        let (e, path) = resolve_error("[scheduler]\nretry_backoff_s = 45\n", &Tunables::default());
        assert!(e.contains("scheduler.retry_backoff_max_s (default)"), "{e}");
        assert!(
            e.contains(&format!("45 s, scheduler.retry_backoff_s ({path}, line 2)")),
            "{e}"
        );
        let mut flags = Tunables::default();
        flags.scheduler.retry_backoff_max_s = Some(0.5);
        let (e, _) = resolve_error("[scheduler]\nretry_backoff_s = 1\n", &flags);
        assert!(e.contains("0.5 s, --retry-backoff-max-s"), "{e}");
    }
}
