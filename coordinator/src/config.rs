//! How a coordinator runs: its scheduling rules, timing and size limits.

use std::time::Duration;

use crate::scheduler::SchedulerConfig;

/// How the coordinator runs.
#[derive(Clone, Debug)]
pub struct CoordinatorConfig {
    /// Scheduling rules (lease timeout, retries, blocklists).
    pub scheduler: SchedulerConfig,
    /// How often workers are told to send heartbeats. Default 1 s.
    pub heartbeat_interval: Duration,
    /// The most bytes the blob store holds. Default 8 GiB.
    pub max_blob_store_bytes: u64,
    /// The largest blob accepted. Default 1 GiB.
    pub max_blob_bytes: u64,
    /// The largest encoded task result accepted from a worker. Default 1 GiB.
    pub max_result_bytes: u64,
    /// Ended jobs kept for GetJob/FetchResult before the oldest are forgotten. Default 64.
    pub keep_finished_jobs: usize,
}

impl Default for CoordinatorConfig {
    fn default() -> Self {
        Self {
            scheduler: SchedulerConfig::default(),
            heartbeat_interval: Duration::from_secs(1),
            max_blob_store_bytes: 8 << 30,
            max_blob_bytes: 1 << 30,
            max_result_bytes: 1 << 30,
            keep_finished_jobs: 64,
        }
    }
}
