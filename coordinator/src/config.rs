//! How a coordinator runs: its scheduling rules, timing and size limits, and where it keeps its
//! files.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use crate::auth::TokenTable;

use crate::scheduler::SchedulerConfig;

/// How the coordinator runs.
#[derive(Clone, Debug)]
pub struct CoordinatorConfig {
    /// Scheduling rules (lease timeout, retries, blocklists).
    pub scheduler: SchedulerConfig,
    /// How often workers are told to send heartbeats. Default 1 s.
    pub heartbeat_interval: Duration,
    /// Where the coordinator keeps its files: the blob store in `blobs/`, the jobs' scratch
    /// frames and outputs in `frames/` and the state database `state.sqlite3`, all kept across
    /// restarts (a coordinator started on the folder again resumes its jobs). Default `None`: a
    /// fresh temporary folder, removed when the coordinator is dropped (tests, `sylva render`),
    /// where frames may be assembled in memory.
    pub data_dir: Option<PathBuf>,
    /// The most bytes the blob store holds on disk, uploads in progress included; blobs no
    /// running job uses are evicted, least recently used first, to make room. Default 8 GiB.
    pub max_blob_store_bytes: u64,
    /// The largest blob accepted. Default 1 GiB.
    pub max_blob_bytes: u64,
    /// The largest encoded task result accepted from a worker, and the most bytes of unfinished
    /// results one worker may hold. Default 1 GiB.
    pub max_result_bytes: u64,
    /// The most bytes all uploads in progress may hold together (in temporary files, within the
    /// blob store's cap); a blob that does not fit is refused with RESOURCE_EXHAUSTED.
    /// Default 2 GiB.
    pub max_upload_bytes_in_flight: u64,
    /// Ended jobs kept for GetJob/FetchResult before the oldest are forgotten. Default 64.
    pub keep_finished_jobs: usize,
    /// How long an ended job (and its outputs) is kept before it is forgotten, across restarts.
    /// Default 7 days.
    pub finished_job_retention: Duration,
    /// What one job, and all running jobs together, may cost.
    pub admission: AdmissionLimits,
    /// TLS for every connection (and mutual TLS when it names a client CA); default none.
    pub tls: Option<ServerTls>,
    /// The tokens callers must present; default none (open mode: every caller is an anonymous
    /// admin, for loopback farms).
    pub tokens: Arc<TokenTable>,
}

impl Default for CoordinatorConfig {
    fn default() -> Self {
        Self {
            scheduler: SchedulerConfig::default(),
            heartbeat_interval: Duration::from_secs(1),
            data_dir: None,
            max_blob_store_bytes: 8 << 30,
            max_blob_bytes: 1 << 30,
            max_result_bytes: 1 << 30,
            max_upload_bytes_in_flight: 2 << 30,
            keep_finished_jobs: 64,
            finished_job_retention: Duration::from_secs(7 * 24 * 3600),
            tokens: Arc::new(TokenTable::open()),
            admission: AdmissionLimits::default(),
            tls: None,
        }
    }
}

/// The coordinator's TLS: its certificate chain and key, and optionally the CA whose client
/// certificates it requires (mutual TLS: a client without one is refused at the handshake).
#[derive(Clone)]
pub struct ServerTls {
    /// PEM certificate chain.
    pub cert_pem: Vec<u8>,
    /// PEM private key.
    pub key_pem: Vec<u8>,
    /// PEM CA certificate(s) that client certificates must chain to.
    pub client_ca_pem: Option<Vec<u8>>,
}

impl std::fmt::Debug for ServerTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the key.
        f.debug_struct("ServerTls")
            .field("mutual", &self.client_ca_pem.is_some())
            .finish()
    }
}

impl ServerTls {
    /// The tonic server configuration.
    pub fn server_config(&self) -> tonic::transport::ServerTlsConfig {
        use tonic::transport::{Certificate, Identity, ServerTlsConfig};
        let config =
            ServerTlsConfig::new().identity(Identity::from_pem(&self.cert_pem, &self.key_pem));
        match &self.client_ca_pem {
            Some(ca) => config.client_ca_root(Certificate::from_pem(ca)),
            None => config,
        }
    }
}

/// The price limits a submission is checked against before anything is allocated for it. A job
/// over a limit is refused with `RESOURCE_EXHAUSTED` and a message naming the limit; other jobs go
/// on.
///
/// A frame is assembled in memory when it fits the memory budget (per job and for all running
/// jobs together), else in a scratch file within the disk budget; only a frame that fits neither
/// is refused.
#[derive(Clone, Debug)]
pub struct AdmissionLimits {
    /// The most framebuffer memory one job may take, bytes (65 bytes a pixel); a larger frame is
    /// assembled on disk. Default 4 GiB (about 66 megapixels, e.g. 8000 × 8000).
    pub max_job_framebuffer_bytes: u64,
    /// The most framebuffer memory all running jobs may take together, bytes; a frame that does
    /// not fit beside them is assembled on disk. Default 8 GiB.
    pub max_framebuffer_bytes: u64,
    /// The most disk the jobs' frames may take together, bytes: the scratch files of frames on
    /// disk (64 bytes a pixel) and the outputs of every job (priced at their upper bound, about
    /// 79 bytes a pixel, until they are written; then at their size). The outputs of finished
    /// jobs are forgotten, oldest first, to make room for a new job. Default 64 GiB (a
    /// 16384 × 16384 frame on disk takes at most 36 GiB).
    pub max_frame_disk_bytes: u64,
    /// The most pixels one job's frame may have. Default 268,435,456 (16384 × 16384, the largest
    /// frame a scene may ask for).
    pub max_frame_pixels: u64,
    /// The most tasks (tiles plus lighting solves) one job may have. Default 1,048,576.
    pub max_tasks_per_job: u64,
    /// The smallest tile edge accepted, pixels (for frames of more than one tile). Default 4.
    pub min_tile_size_px: u32,
    /// The most running jobs one token may have at a time. Default 16.
    pub max_running_jobs_per_owner: usize,
}

impl Default for AdmissionLimits {
    fn default() -> Self {
        Self {
            max_job_framebuffer_bytes: 4 << 30,
            max_framebuffer_bytes: 8 << 30,
            max_frame_disk_bytes: 64 << 30,
            max_frame_pixels: 16_384 * 16_384,
            max_tasks_per_job: 1 << 20,
            min_tile_size_px: 4,
            max_running_jobs_per_owner: 16,
        }
    }
}
