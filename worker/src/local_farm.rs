//! The in-process farm: a coordinator on a loopback port and worker loops in this process, each
//! task owned here and shut down cleanly. `sylva render` (the embedded mode: one code path for
//! local and distributed rendering), `sylva bench dispatch`, the end-to-end test harness and the
//! test worker binary all start their coordinators and workers through this module.
//!
//! - [`LocalWorker`] is one worker loop dialling a coordinator URL, with its scene cache; it can
//!   be drained (as SIGTERM does) or killed (as if its process died).
//! - [`LocalCoordinator`] is a coordinator serving on a loopback listener until stopped.
//! - [`LocalFarm`] is both: one coordinator and any number of local workers.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use sylva_coordinator::client::{GrpcClient, RenderApi};
use sylva_coordinator::{CoordinatorConfig, CoordinatorHandle, ServeError};
use sylva_proto::auth::Credentials;
use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::backend::Backend;
use crate::blob_cache::BlobCache;
use crate::client::GrpcCoordinator;
use crate::runner::{run_worker, WorkerConfig, WorkerError};
use crate::scenes::SceneCache;

/// Errors of starting, stopping or waiting for the in-process farm.
#[derive(Debug, thiserror::Error)]
pub enum LocalFarmError {
    /// A socket could not be bound or read.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The coordinator URL, or the TLS settings for it, are not usable.
    #[error("coordinator {url}: {source}")]
    Url {
        /// The URL given.
        url: String,
        /// Why it is not usable.
        source: sylva_proto::tls::TlsError,
    },
    /// The worker's blob cache could not be opened.
    #[error(transparent)]
    Cache(#[from] crate::blob_cache::CacheError),
    /// The coordinator's server failed or its task ended abnormally.
    #[error(transparent)]
    Server(#[from] ServeError),
    /// A worker loop gave up.
    #[error("worker {name}: {source}")]
    Worker {
        /// The worker's name.
        name: String,
        /// Why it stopped.
        source: WorkerError,
    },
    /// A task of the farm panicked.
    #[error("{what} panicked: {source}")]
    Panicked {
        /// Which task.
        what: String,
        /// The join error.
        source: tokio::task::JoinError,
    },
    /// The coordinator did not answer a listing.
    #[error("listing the coordinator's workers: {0}")]
    Listing(String),
    /// Fewer workers connected than expected within the wait.
    #[error("only {connected} of {expected} workers connected after {waited_s} s")]
    NotConnected {
        /// Workers connected at the end of the wait.
        connected: usize,
        /// Workers expected.
        expected: usize,
        /// How long we waited, seconds.
        waited_s: u64,
    },
}

/// Result of this module.
pub type Result<T, E = LocalFarmError> = std::result::Result<T, E>;

/// The scene cache a worker process keeps: a blob cache of at most `max_bytes` in `dir`, up to
/// `scenes` prepared scenes in memory, and solved species lighting in `dir/lb`.
pub fn scene_cache_in(dir: &Path, max_bytes: u64, scenes: usize) -> Result<Arc<SceneCache>> {
    let blobs = BlobCache::open(dir, max_bytes)?;
    Ok(Arc::new(
        SceneCache::new(scenes, Arc::new(blobs)).with_lb_cache(Some(dir.join("lb"))),
    ))
}

/// A gRPC link to the coordinator at `url`, connected on first use (so a worker may start
/// before its coordinator listens), without a token (a loopback farm in open mode).
pub fn link_to(url: &str) -> Result<Arc<GrpcCoordinator>> {
    link_with(url, &Credentials::none())
}

/// [`link_to`] over TLS for `https://` URLs, every request carrying the token.
pub fn link_with(url: &str, credentials: &Credentials) -> Result<Arc<GrpcCoordinator>> {
    let channel = credentials
        .tls
        .endpoint(url)
        .map_err(|source| LocalFarmError::Url {
            url: url.to_string(),
            source,
        })?
        .connect_lazy();
    Ok(Arc::new(GrpcCoordinator::with_token(
        channel,
        credentials.token.clone(),
    )))
}

/// One worker loop running in this process.
pub struct LocalWorker {
    name: String,
    shutdown: watch::Sender<bool>,
    task: Option<JoinHandle<Result<(), WorkerError>>>,
    /// Its prepared scenes (to check reuse, or read preparation and lighting times).
    pub scenes: Arc<SceneCache>,
}

impl LocalWorker {
    /// Starts a worker loop over `backend` that dials the coordinator through `link`.
    pub fn spawn(
        link: Arc<GrpcCoordinator>,
        config: WorkerConfig,
        backend: Arc<dyn Backend>,
        scenes: Arc<SceneCache>,
    ) -> Self {
        let (shutdown, shutdown_rx) = watch::channel(false);
        let name = config.name.clone();
        let task = tokio::spawn(run_worker(
            config,
            link,
            backend,
            Arc::clone(&scenes),
            shutdown_rx,
        ));
        Self {
            name,
            shutdown,
            task: Some(task),
            scenes,
        }
    }

    /// The name it registered with.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Whether its loop is still running (neither killed nor finished draining).
    pub fn is_running(&self) -> bool {
        self.task.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Tells it to drain (as SIGTERM does: finish the tasks in flight, take no new ones) without
    /// waiting; [`Self::join`] waits.
    pub fn request_drain(&self) {
        let _ = self.shutdown.send(true);
    }

    /// Kills it abruptly, as if its process died: its stream drops mid-task.
    pub fn kill(&mut self) {
        if let Some(t) = self.task.take() {
            t.abort();
        }
    }

    /// Waits for its loop to end (after a drain, or when it gives up on the coordinator). Safe to
    /// cancel: a later call waits again.
    pub async fn join(&mut self) -> Result<()> {
        let Some(task) = self.task.as_mut() else {
            return Ok(());
        };
        let ended = task.await;
        self.task = None;
        match ended {
            Ok(result) => result.map_err(|source| LocalFarmError::Worker {
                name: self.name.clone(),
                source,
            }),
            Err(e) if e.is_cancelled() => Ok(()),
            Err(source) => Err(LocalFarmError::Panicked {
                what: format!("worker {}", self.name),
                source,
            }),
        }
    }

    /// Drains it and waits for it to exit.
    pub async fn drain(&mut self) -> Result<()> {
        self.request_drain();
        self.join().await
    }
}

impl Drop for LocalWorker {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A coordinator serving on a loopback port in this process: `sylva_coordinator::start`'s
/// handle, stoppable in place and aware of whether it serves TLS.
pub struct LocalCoordinator {
    addr: SocketAddr,
    /// Where its web dashboard listens, when started with one.
    dashboard: Option<SocketAddr>,
    tls: bool,
    /// Dropping it stops the coordinator without waiting.
    handle: Option<CoordinatorHandle>,
}

impl LocalCoordinator {
    /// Starts a coordinator with `config` on an ephemeral loopback port.
    pub async fn start(config: CoordinatorConfig) -> Result<Self> {
        Self::start_on(SocketAddr::from(([127, 0, 0, 1], 0)), config).await
    }

    /// Starts a coordinator with `config` listening on `addr` (e.g. the port of a coordinator
    /// that was stopped, to restart it in place).
    pub async fn start_on(addr: SocketAddr, config: CoordinatorConfig) -> Result<Self> {
        Self::start_serving(addr, None, config).await
    }

    /// [`Self::start`], with the web dashboard on another ephemeral loopback port
    /// ([`Self::dashboard_addr`]).
    pub async fn start_with_dashboard(config: CoordinatorConfig) -> Result<Self> {
        let loopback = SocketAddr::from(([127, 0, 0, 1], 0));
        Self::start_serving(loopback, Some(loopback), config).await
    }

    async fn start_serving(
        addr: SocketAddr,
        dashboard: Option<SocketAddr>,
        config: CoordinatorConfig,
    ) -> Result<Self> {
        let io = |what: String| move |source| LocalFarmError::Io { what, source };
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(io(format!("binding {addr}")))?;
        let dashboard = match dashboard {
            Some(at) => Some(
                tokio::net::TcpListener::bind(at)
                    .await
                    .map_err(io(format!("binding {at}")))?,
            ),
            None => None,
        };
        let dashboard_addr = match &dashboard {
            Some(l) => Some(
                l.local_addr()
                    .map_err(io("the dashboard's address".into()))?,
            ),
            None => None,
        };
        let tls = config.tls.is_some();
        let handle = sylva_coordinator::start_with_dashboard(listener, dashboard, config)
            .map_err(io("starting the coordinator".into()))?;
        let addr = handle.local_addr();
        tracing::debug!(%addr, "local coordinator listening");
        Ok(Self {
            addr,
            dashboard: dashboard_addr,
            tls,
            handle: Some(handle),
        })
    }

    /// Where its web dashboard listens, when started with one.
    pub fn dashboard_addr(&self) -> Option<SocketAddr> {
        self.dashboard
    }

    /// Its address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Its URL: `http://127.0.0.1:PORT`, or `https://…` when it serves TLS.
    pub fn url(&self) -> String {
        let scheme = if self.tls { "https" } else { "http" };
        format!("{scheme}://{}", self.addr)
    }

    /// Stops it (closing every worker stream and watcher) and waits until it has.
    pub async fn stop(&mut self) -> Result<()> {
        match self.handle.take() {
            None => Ok(()),
            Some(handle) => Ok(handle.shutdown().await?),
        }
    }
}

/// Drains every running worker of `workers` at once (they finish their tasks in flight and take
/// no new ones) and waits for them all; returns the first error after every worker has ended.
pub async fn drain_all(workers: &mut [LocalWorker]) -> Result<()> {
    for w in workers.iter() {
        w.request_drain();
    }
    let mut first_error = None;
    for w in workers.iter_mut() {
        if let Err(e) = w.join().await {
            first_error.get_or_insert(e);
        }
    }
    first_error.map_or(Ok(()), Err)
}

/// Number of workers the coordinator behind `client` lists as connected.
async fn connected_workers(client: &mut GrpcClient) -> Result<usize> {
    let listing = client
        .list_jobs()
        .await
        .map_err(|e| LocalFarmError::Listing(e.to_string()))?;
    Ok(listing.workers.len())
}

/// A coordinator and its local workers.
pub struct LocalFarm {
    coordinator: LocalCoordinator,
    link: Arc<GrpcCoordinator>,
    credentials: Credentials,
    /// The workers started so far, in order.
    pub workers: Vec<LocalWorker>,
}

impl LocalFarm {
    /// Starts a coordinator with `config` on an ephemeral loopback port, with no workers yet.
    pub async fn start(config: CoordinatorConfig) -> Result<Self> {
        Self::start_with(config, Credentials::none()).await
    }

    /// [`Self::start`] for a coordinator with tokens or TLS: its workers and its listings connect
    /// with `credentials`.
    pub async fn start_with(config: CoordinatorConfig, credentials: Credentials) -> Result<Self> {
        let coordinator = LocalCoordinator::start(config).await?;
        Self::around(coordinator, credentials)
    }

    /// [`Self::start_with`], with the coordinator's web dashboard on its own loopback port
    /// ([`Self::dashboard_addr`]).
    pub async fn start_with_dashboard(
        config: CoordinatorConfig,
        credentials: Credentials,
    ) -> Result<Self> {
        let coordinator = LocalCoordinator::start_with_dashboard(config).await?;
        Self::around(coordinator, credentials)
    }

    /// Where the coordinator's web dashboard listens, when started with one.
    pub fn dashboard_addr(&self) -> Option<SocketAddr> {
        self.coordinator.dashboard_addr()
    }

    fn around(coordinator: LocalCoordinator, credentials: Credentials) -> Result<Self> {
        let link = link_with(&coordinator.url(), &credentials)?;
        Ok(Self {
            coordinator,
            link,
            credentials,
            workers: Vec::new(),
        })
    }

    /// The coordinator's URL.
    pub fn url(&self) -> String {
        self.coordinator.url()
    }

    /// What its workers and listings connect with.
    pub fn credentials(&self) -> &Credentials {
        &self.credentials
    }

    /// The coordinator's address.
    pub fn addr(&self) -> SocketAddr {
        self.coordinator.addr()
    }

    /// Starts a worker loop over `backend` with `config` and `scenes`; returns its index.
    pub fn add_worker(
        &mut self,
        config: WorkerConfig,
        backend: Arc<dyn Backend>,
        scenes: Arc<SceneCache>,
    ) -> usize {
        self.workers.push(LocalWorker::spawn(
            Arc::clone(&self.link),
            config,
            backend,
            scenes,
        ));
        self.workers.len() - 1
    }

    /// Number of workers the coordinator lists as connected now.
    pub async fn connected(&self) -> Result<usize> {
        connected_workers(&mut self.listing_client().await?).await
    }

    async fn listing_client(&self) -> Result<GrpcClient> {
        GrpcClient::connect_with(&self.url(), &self.credentials)
            .await
            .map_err(|e| LocalFarmError::Listing(e.to_string()))
    }

    /// Waits until at least `n` workers are connected, for at most `timeout`.
    pub async fn wait_for_connected(&self, n: usize, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        // One client for the whole wait: polls are listings, not new connections.
        let mut client = self.listing_client().await?;
        loop {
            let connected = connected_workers(&mut client).await?;
            if connected >= n {
                return Ok(());
            }
            if Instant::now() >= deadline {
                return Err(LocalFarmError::NotConnected {
                    connected,
                    expected: n,
                    waited_s: timeout.as_secs(),
                });
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    /// Stops the coordinator (the workers keep running and start reconnecting), then starts a
    /// fresh one with `config` on the same port.
    pub async fn restart_coordinator(&mut self, config: CoordinatorConfig) -> Result<()> {
        let addr = self.coordinator.addr();
        self.coordinator.stop().await?;
        self.coordinator = LocalCoordinator::start_on(addr, config).await?;
        Ok(())
    }

    /// Drains every running worker (they finish their tasks in flight) and waits for them all;
    /// returns the first error after every worker has ended.
    pub async fn drain_workers(&mut self) -> Result<()> {
        drain_all(&mut self.workers).await
    }

    /// Drains the workers, then stops the coordinator and waits for it.
    pub async fn shutdown(mut self) -> Result<()> {
        let drained = self.drain_workers().await;
        self.coordinator.stop().await?;
        drained
    }

    /// Kills every worker abruptly, then stops the coordinator and waits for it.
    pub async fn abort(mut self) -> Result<()> {
        for w in &mut self.workers {
            w.kill();
        }
        self.coordinator.stop().await
    }
}
