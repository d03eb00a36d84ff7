//! The coordinator's gRPC edge: `RenderService`, `WorkerService` and `BlobService` over the
//! [`Hub`], and [`Coordinator::serve`] (or [`start`]), which runs them with the lease-expiry
//! ticker until shutdown. Wire messages are checked and converted here (with [`crate::convert`]);
//! errors become `tonic::Status` only here. Each worker stream runs in a tracing span naming the
//! worker and its adapter; job calls run in a span naming the job.

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use sylva_proto::digest::BlobDigest;
use sylva_proto::v1::{self, blob_service_server, render_service_server, worker_service_server};
use sylva_proto::{MAX_CHUNK_BYTES, MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use tokio::net::TcpListener;
use tokio::sync::{broadcast, mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream, UnboundedReceiverStream};
use tokio_stream::{Stream, StreamExt as _};
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument as _;

use crate::auth::{Caller, Gate, Role};
use crate::blob_store::{ReadError, VerifiedChunks};
use crate::config::CoordinatorConfig;
use crate::convert;
use crate::domain::{
    worker_id_string, AttemptId, FailureKind, JobEvent, JobId, WorkerEvent, WorkerId,
};
use crate::error::CoordinatorError;
use crate::hub::{Hub, JobWatch};
use crate::ops::Ops;

pub(crate) type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// A coordinator: the hub, the services over it, and its health statuses.
#[derive(Clone)]
pub struct Coordinator {
    hub: Arc<Hub>,
    ops: Ops,
}

impl Coordinator {
    /// A coordinator with no jobs and no workers, its files in `config.data_dir` (or a temporary
    /// folder); fails if that folder cannot be made ready.
    pub fn new(config: CoordinatorConfig) -> Result<Self, CoordinatorError> {
        Self::with_ops(config, Ops::new())
    }

    /// [`Coordinator::new`] reporting its health through `ops`, which may already be serving
    /// (NOT_SERVING while the data folder is opened and jobs recovered; SERVING from
    /// [`Coordinator::serve`] on).
    pub fn with_ops(config: CoordinatorConfig, ops: Ops) -> Result<Self, CoordinatorError> {
        Ok(Self {
            hub: Hub::new(config)?,
            ops,
        })
    }

    /// Its health statuses and ops services.
    pub fn ops(&self) -> &Ops {
        &self.ops
    }

    /// The hub the services run over.
    pub fn hub(&self) -> &Arc<Hub> {
        &self.hub
    }

    /// Serves the three services on `listener` until `shutdown` resolves, then closes every worker
    /// stream and watcher and returns once the connections are done.
    pub async fn serve(
        self,
        listener: TcpListener,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        self.serve_with_dashboard(listener, None, shutdown).await
    }

    /// [`Self::serve`], and the web dashboard ([`crate::dashboard`]) on `dashboard` when given,
    /// with the same TLS, until the same shutdown.
    pub async fn serve_with_dashboard(
        self,
        listener: TcpListener,
        dashboard: Option<TcpListener>,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        let (hub, ops) = (self.hub, self.ops);
        let (stop_tx, stop_rx) = watch::channel(false);
        // Often enough to notice a lost worker, an attempt past its deadline, or a retry whose
        // backoff has passed, soon after it happens.
        let scheduler = &hub.config().scheduler;
        let tick = (scheduler.lease_timeout / 4)
            .min(scheduler.retry_backoff)
            .max(Duration::from_millis(20));
        let ticker = {
            let hub = Arc::clone(&hub);
            tokio::spawn(async move {
                let mut interval = tokio::time::interval(tick);
                // A lighter pass, as often as a batch of tile rows falls due: commits it and
                // acknowledges its results.
                let mut commits = tokio::time::interval(crate::state::MAX_BATCH_AGE);
                loop {
                    tokio::select! {
                        _ = interval.tick() => hub.expire(Instant::now()),
                        _ = commits.tick() => hub.commit_due(),
                    }
                }
            })
        };
        let render = RenderApi {
            hub: Arc::clone(&hub),
            stop: stop_rx.clone(),
        };
        let workers = WorkerApi {
            hub: Arc::clone(&hub),
            stop: stop_rx.clone(),
        };
        let blobs = BlobApi {
            uploads: Arc::new(tokio::sync::Semaphore::new(mib_permits(
                hub.config().max_upload_bytes_in_flight,
            ))),
            hub: Arc::clone(&hub),
        };
        let dashboard = dashboard.map(|listener| {
            let (hub, mut stop) = (Arc::clone(&hub), stop_rx.clone());
            tokio::spawn(async move {
                let tls = hub.config().tls.clone();
                let stopped = async move {
                    let _ = stop.wait_for(|s| *s).await;
                };
                if let Err(e) = crate::dashboard::serve(hub, listener, tls.as_ref(), stopped).await
                {
                    tracing::error!("the dashboard failed: {e}");
                }
            })
        });
        let closing = {
            let (hub, ops) = (Arc::clone(&hub), ops.clone());
            async move {
                shutdown.await;
                tracing::info!("coordinator shutting down");
                ops.stopping().await;
                let _ = stop_tx.send(true);
                hub.close_all_workers();
            }
        };
        // Every service behind a gate: the caller's token and role are checked before a handler
        // runs; the handlers check job ownership and blob writes.
        let tokens = Arc::clone(&hub.config().tokens);
        let gate = |service, roles| Gate::new(Arc::clone(&tokens), service, roles);
        let mut server = tonic::transport::Server::builder();
        if let Some(tls) = &hub.config().tls {
            server = server.tls_config(tls.server_config())?;
        }
        // Health and reflection need no token: they say whether the coordinator serves and
        // what its services are, nothing about jobs.
        let (reflection_v1, reflection_v1alpha) = crate::ops::reflection_service()?;
        ops.ready(&hub).await;
        let result = server
            .http2_keepalive_interval(Some(Duration::from_secs(10)))
            .add_service(ops.health_service())
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(InterceptedService::new(
                render_service_server::RenderServiceServer::new(render)
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES),
                gate("RenderService", &[Role::Submit, Role::Admin]),
            ))
            .add_service(InterceptedService::new(
                worker_service_server::WorkerServiceServer::new(workers)
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES),
                gate("WorkerService", &[Role::Worker, Role::Admin]),
            ))
            .add_service(InterceptedService::new(
                blob_service_server::BlobServiceServer::new(blobs)
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES),
                gate("BlobService", &[Role::Submit, Role::Worker, Role::Admin]),
            ))
            .serve_with_incoming_shutdown(TcpListenerStream::new(listener), closing)
            .await;
        ticker.abort();
        if let Some(mut dashboard) = dashboard {
            // Its graceful end waits for downloads in flight; a slow one is cut off.
            if tokio::time::timeout(DASHBOARD_DRAIN, &mut dashboard)
                .await
                .is_err()
            {
                tracing::warn!("the dashboard's connections outlived the shutdown; closing them");
                dashboard.abort();
            }
        }
        Ok(result?)
    }
}

/// Why a coordinator started with [`start`] did not stop cleanly.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The gRPC server failed.
    #[error("the coordinator's server failed: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The server task panicked or was aborted.
    #[error("the coordinator's server task ended abnormally: {0}")]
    Task(#[from] tokio::task::JoinError),
    /// The reflection service could not be built from the compiled descriptors.
    #[error("cannot build the gRPC reflection service: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
}

/// A coordinator serving in a tokio task, from [`start`]. Dropping it shuts the coordinator down
/// without waiting; [`CoordinatorHandle::shutdown`] waits.
pub struct CoordinatorHandle {
    /// Where it listens.
    addr: SocketAddr,
    /// Resolves the server's shutdown future when sent or dropped.
    stop: Option<oneshot::Sender<()>>,
    /// The server.
    server: JoinHandle<Result<(), ServeError>>,
}

impl CoordinatorHandle {
    /// The address it listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Its URL for clients and workers: `http://ADDR`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Shuts it down (worker streams and watchers end) and waits until its connections are done
    /// and its hub is released (the data folder unlocked, so that another coordinator may start
    /// on it).
    pub async fn shutdown(mut self) -> Result<(), ServeError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        (&mut self.server).await??;
        Ok(())
    }
}

/// Starts a coordinator with `config` serving on `listener` in a new tokio task (call it inside a
/// tokio runtime). Fails if the listener has no local address or the data folder cannot be made
/// ready.
pub fn start(
    listener: TcpListener,
    config: CoordinatorConfig,
) -> std::io::Result<CoordinatorHandle> {
    start_with_dashboard(listener, None, config)
}

/// [`start`], with the web dashboard on `dashboard` when given.
pub fn start_with_dashboard(
    listener: TcpListener,
    dashboard: Option<TcpListener>,
    config: CoordinatorConfig,
) -> std::io::Result<CoordinatorHandle> {
    let addr = listener.local_addr()?;
    let coordinator = Coordinator::new(config).map_err(|e| match e {
        CoordinatorError::Storage { what, source } => {
            std::io::Error::new(source.kind(), format!("{what}: {source}"))
        }
        other => std::io::Error::other(other.to_string()),
    })?;
    let (stop, stopped) = oneshot::channel::<()>();
    let released = coordinator.hub().data_folder_released();
    let server = tokio::spawn(async move {
        let served = coordinator
            .serve_with_dashboard(listener, dashboard, async {
                // Sent or dropped: either way the coordinator stops.
                let _ = stopped.await;
            })
            .await;
        data_folder_released(released).await;
        served
    });
    Ok(CoordinatorHandle {
        addr,
        stop: Some(stop),
        server,
    })
}

/// How long a stopping coordinator lets the dashboard's open connections (downloads) finish.
const DASHBOARD_DRAIN: Duration = Duration::from_secs(10);

/// How long a stopped coordinator waits for the tasks still holding its hub (worker uplinks
/// and watchers ending, an encoding in flight) before it returns anyway.
const HUB_RELEASE_TIMEOUT: Duration = Duration::from_secs(30);

/// Waits until the hub has been dropped (no task holds it any more) and its data folder's
/// lock released, so that another coordinator may start on the folder in this process once
/// [`CoordinatorHandle::shutdown`] returns; gives up, saying so, after [`HUB_RELEASE_TIMEOUT`].
async fn data_folder_released(mut released: watch::Receiver<()>) {
    let dropped = async { while released.changed().await.is_ok() {} };
    if tokio::time::timeout(HUB_RELEASE_TIMEOUT, dropped)
        .await
        .is_err()
    {
        tracing::warn!(
            "the stopped coordinator's hub is still held after {HUB_RELEASE_TIMEOUT:?}: its data \
             folder stays locked until the last task holding it ends"
        );
    }
}

/// `RenderService` over the hub.
struct RenderApi {
    hub: Arc<Hub>,
    /// Flips to true at shutdown, ending watch streams.
    stop: watch::Receiver<bool>,
}

impl RenderApi {
    /// The job a request names, if its caller may act on it: NOT_FOUND for an id this
    /// coordinator never handed out, PERMISSION_DENIED for another user's job (admins excepted).
    fn own_job<T>(&self, req: &Request<T>, job_id: &str) -> Result<JobId, Status> {
        let id = convert::job_id_from_proto(job_id)?;
        let caller = Caller::of(req);
        if !caller.may_access(&self.hub.job_owner(id)?) {
            return Err(Status::permission_denied(format!(
                "job {job_id} belongs to another user; the {} token {:?} may act only on its own \
                 jobs",
                caller.role.as_str(),
                caller.name
            )));
        }
        Ok(id)
    }
}

#[tonic::async_trait]
impl render_service_server::RenderService for RenderApi {
    async fn submit_job(
        &self,
        req: Request<v1::SubmitJobRequest>,
    ) -> Result<Response<v1::SubmitJobResponse>, Status> {
        let hub = Arc::clone(&self.hub);
        let caller = Caller::of(&req);
        let mut spec = convert::job_spec_from_proto(req.into_inner())?;
        spec.owner = caller.name;
        let span = tracing::info_span!("submit", name = %spec.name);
        // Parsing and validating a large scene is CPU work; keep it off the reactor.
        let submitted = tokio::task::spawn_blocking(move || span.in_scope(|| hub.submit(spec)))
            .await
            .map_err(|e| Status::internal(format!("submission task failed: {e}")))??;
        Ok(Response::new(convert::submitted_to_proto(submitted)))
    }

    async fn get_job(
        &self,
        req: Request<v1::GetJobRequest>,
    ) -> Result<Response<v1::JobStatus>, Status> {
        let id = self.own_job(&req, &req.get_ref().job_id)?;
        let status = self.hub.job_status(id)?;
        Ok(Response::new(convert::job_status_to_proto(&status)))
    }

    async fn list_jobs(
        &self,
        req: Request<v1::ListJobsRequest>,
    ) -> Result<Response<v1::ListJobsResponse>, Status> {
        let caller = Caller::of(&req);
        let (jobs, workers) = self.hub.overview();
        Ok(Response::new(v1::ListJobsResponse {
            // A submitter lists its own jobs; an admin every job.
            jobs: jobs
                .iter()
                .filter(|j| caller.may_access(&j.owner))
                .map(convert::job_status_to_proto)
                .collect(),
            workers: workers
                .iter()
                .map(|w| convert::worker_status_to_proto(w, &caller))
                .collect(),
        }))
    }

    async fn cancel_job(
        &self,
        req: Request<v1::CancelJobRequest>,
    ) -> Result<Response<v1::JobStatus>, Status> {
        let id = self.own_job(&req, &req.get_ref().job_id)?;
        let status = tracing::info_span!("job", job = id).in_scope(|| self.hub.cancel(id))?;
        Ok(Response::new(convert::job_status_to_proto(&status)))
    }

    type WatchJobStream = BoxStream<v1::JobEvent>;

    async fn watch_job(
        &self,
        req: Request<v1::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let id = self.own_job(&req, &req.get_ref().job_id)?;
        let req = req.into_inner();
        let JobWatch { first, events } = self.hub.watch(id)?;
        let (tx, rx) = mpsc::channel::<Result<v1::JobEvent, Status>>(256);
        let forward = forward_job_events(first, events, req.include_tiles, self.stop.clone(), tx);
        tokio::spawn(forward.instrument(tracing::info_span!("watch", job = id)));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type FetchResultStream = BoxStream<v1::FetchResultResponse>;

    async fn fetch_result(
        &self,
        req: Request<v1::FetchResultRequest>,
    ) -> Result<Response<Self::FetchResultStream>, Status> {
        let id = self.own_job(&req, &req.get_ref().job_id)?;
        let req = req.into_inner();
        let outputs = self.hub.outputs(id)?;
        let frames = outputs.frames();
        let Some((exr, png)) = outputs.frame(req.frame as usize) else {
            // OUT_OF_RANGE, as render.proto says: a valid request past the job's last frame.
            return Err(Status::out_of_range(format!(
                "job {} has {frames} frame(s), 0..={} (0-based); there is no frame {}",
                req.job_id,
                frames.saturating_sub(1),
                req.frame
            )));
        };
        let output = match req.format.as_str() {
            "exr" => exr.clone(),
            "png" => png.clone(),
            other => {
                return Err(CoordinatorError::InvalidArgument(format!(
                    "unknown output format {other:?}; use \"exr\" or \"png\""
                ))
                .into())
            }
        };
        let name: String = output
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let file = std::fs::File::open(&output.path).map_err(|source| {
            if source.kind() == std::io::ErrorKind::NotFound {
                CoordinatorError::UnknownJob(format!(
                    "{} (its outputs were forgotten just now)",
                    req.job_id
                ))
            } else {
                CoordinatorError::Storage {
                    what: format!("opening {}", output.path.display()),
                    source,
                }
            }
        })?;
        let digest = output.digest;
        tracing::debug!(
            job = id,
            file = %name,
            size_bytes = digest.size_bytes,
            "sending output"
        );
        let header = v1::FetchResultResponse {
            part: Some(v1::fetch_result_response::Part::Header(v1::FileHeader {
                name: name.clone(),
                size_bytes: digest.size_bytes,
                sha256_hex: digest.hex(),
            })),
        };
        let data = stream_verified(
            file,
            digest,
            |c| v1::FetchResultResponse {
                part: Some(v1::fetch_result_response::Part::Data(c)),
            },
            move || tracing::error!(job = id, file = %name, "an output file is corrupt"),
        );
        Ok(Response::new(Box::pin(
            tokio_stream::once(Ok(header)).chain(data),
        )))
    }
}

/// Chunks of a file in flight between the thread that reads it and a client, at most.
const STREAM_CHUNKS_IN_FLIGHT: usize = 4;

/// Streams `file`, which should hold `digest`, in chunks of at most [`MAX_CHUNK_BYTES`] from a
/// blocking thread (at most [`STREAM_CHUNKS_IN_FLIGHT`] chunks in memory), each wrapped by `wrap`.
/// The bytes are verified as they are read: a file that does not hash to `digest` ends the stream
/// with DATA_LOSS instead of its last chunk, after `on_corrupt`.
pub(crate) fn stream_verified<T: Send + 'static>(
    file: std::fs::File,
    digest: BlobDigest,
    wrap: fn(Vec<u8>) -> T,
    on_corrupt: impl FnOnce() + Send + 'static,
) -> BoxStream<T> {
    let (tx, rx) = mpsc::channel::<Result<T, Status>>(STREAM_CHUNKS_IN_FLIGHT);
    tokio::task::spawn_blocking(move || {
        let mut chunks = VerifiedChunks::new(file, digest, MAX_CHUNK_BYTES);
        let mut on_corrupt = Some(on_corrupt);
        loop {
            let message = match chunks.next_chunk() {
                Ok(Some(chunk)) => Ok(wrap(chunk)),
                Ok(None) => return,
                Err(ReadError::Corrupt) => {
                    if let Some(f) = on_corrupt.take() {
                        f();
                    }
                    Err(CoordinatorError::CorruptBlob(digest).into())
                }
                Err(ReadError::Io(e)) => Err(Status::internal(format!("reading {digest}: {e}"))),
            };
            let last = message.is_err();
            // A client that hung up ends the read.
            if tx.blocking_send(message).is_err() || last {
                return;
            }
        }
    });
    Box::pin(ReceiverStream::new(rx))
}

/// Runs blocking store work (file I/O, hashing) off the reactor.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, CoordinatorError> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Status::internal(format!("blob store task failed: {e}")))?
        .map_err(Status::from)
}

/// Sends a watcher `first`, then every later event (previews only with `include_tiles`) until the
/// job's final event, the watcher's hang-up or the coordinator's shutdown.
async fn forward_job_events(
    first: JobEvent,
    events: Option<broadcast::Receiver<JobEvent>>,
    include_tiles: bool,
    mut stop: watch::Receiver<bool>,
    tx: mpsc::Sender<Result<v1::JobEvent, Status>>,
) {
    if tx
        .send(Ok(convert::job_event_to_proto(&first)))
        .await
        .is_err()
    {
        return;
    }
    let Some(mut events) = events else { return };
    loop {
        let event = tokio::select! {
            e = events.recv() => e,
            _ = stop.changed() => {
                let _ = tx.send(Err(Status::unavailable("the coordinator is shutting down"))).await;
                return;
            }
        };
        match event {
            Ok(e) => {
                let finished = matches!(e, JobEvent::Finished(_));
                let wanted = include_tiles || !matches!(e, JobEvent::Tile(_));
                if wanted && tx.send(Ok(convert::job_event_to_proto(&e))).await.is_err() {
                    return;
                }
                if finished {
                    return;
                }
            }
            // A slow watcher misses some previews and progress; the final event still comes.
            Err(broadcast::error::RecvError::Lagged(_)) => continue,
            Err(broadcast::error::RecvError::Closed) => return,
        }
    }
}

/// `BlobService` over the blob store.
struct BlobApi {
    hub: Arc<Hub>,
    /// Bytes that uploads in progress may buffer together, in MiB permits.
    uploads: Arc<tokio::sync::Semaphore>,
}

/// `bytes` as whole MiB permits (rounded up), within what a semaphore holds.
fn mib_permits(bytes: u64) -> usize {
    usize::try_from(bytes.div_ceil(1 << 20))
        .unwrap_or(usize::MAX)
        .min(tokio::sync::Semaphore::MAX_PERMITS)
}

#[tonic::async_trait]
impl blob_service_server::BlobService for BlobApi {
    async fn find_missing(
        &self,
        req: Request<v1::FindMissingRequest>,
    ) -> Result<Response<v1::FindMissingResponse>, Status> {
        Caller::of(&req).require(&[Role::Submit, Role::Admin], "look up blobs")?;
        let req = req.into_inner();
        if req.digests.len() > 10_000 {
            return Err(CoordinatorError::TooLarge(format!(
                "{} digests in one request; at most 10000",
                req.digests.len()
            ))
            .into());
        }
        let mut missing = Vec::new();
        for (i, d) in req.digests.iter().enumerate() {
            let digest =
                BlobDigest::from_proto(d).map_err(|source| CoordinatorError::BadDigest {
                    context: format!("digests[{i}]"),
                    source,
                })?;
            if !self.hub.blobs().contains(&digest) {
                missing.push(d.clone());
            }
        }
        Ok(Response::new(v1::FindMissingResponse { missing }))
    }

    async fn write(
        &self,
        req: Request<Streaming<v1::WriteRequest>>,
    ) -> Result<Response<v1::WriteResponse>, Status> {
        Caller::of(&req).require(&[Role::Submit, Role::Admin], "upload blobs")?;
        let mut stream = req.into_inner();
        let first = stream.message().await?.ok_or_else(|| {
            CoordinatorError::InvalidArgument("an empty Write stream names no blob".into())
        })?;
        let declared = BlobDigest::from_proto_opt(first.digest.as_ref()).map_err(|source| {
            CoordinatorError::BadDigest {
                context: "the first WriteRequest's digest".into(),
                source,
            }
        })?;
        self.hub.blobs().check_blob_size(declared.size_bytes)?;
        // Concurrent uploads together hold at most the configured bytes: a blob is refused, not
        // queued, when its declared size does not fit beside the uploads in progress.
        let permits = u32::try_from(mib_permits(declared.size_bytes)).unwrap_or(u32::MAX);
        let _budget = Arc::clone(&self.uploads)
            .try_acquire_many_owned(permits)
            .map_err(|_| {
                CoordinatorError::TooLarge(format!(
                    "uploads in progress leave no room for a blob of {} MiB (at most {} MiB of \
                     uploads are in progress at once); try again when they have finished",
                    declared.size_bytes.div_ceil(1 << 20),
                    self.hub.config().max_upload_bytes_in_flight >> 20
                ))
            })?;
        // Reserves the declared size within the store's cap before any byte is written, so an
        // upload that cannot fit is refused while the client is still streaming it.
        let store = Arc::clone(self.hub.blobs());
        let mut upload = blocking(move || store.begin_upload(declared)).await?;
        let mut next = Some(first);
        while let Some(msg) = next {
            if msg.data.len() > MAX_CHUNK_BYTES {
                return Err(CoordinatorError::TooLarge(format!(
                    "a chunk of {} bytes is above the limit of {MAX_CHUNK_BYTES}",
                    msg.data.len()
                ))
                .into());
            }
            if upload.received_bytes() + msg.data.len() as u64 > declared.size_bytes {
                return Err(CoordinatorError::InvalidArgument(format!(
                    "more bytes than the declared {} for blob {declared}",
                    declared.size_bytes
                ))
                .into());
            }
            upload = blocking(move || {
                let mut upload = upload;
                upload.append(&msg.data).map(|()| upload)
            })
            .await?;
            next = stream.message().await?;
        }
        let committed_size_bytes = upload.received_bytes();
        blocking(move || upload.commit()).await?;
        Ok(Response::new(v1::WriteResponse {
            digest: Some(declared.to_proto()),
            committed_size_bytes,
        }))
    }

    type ReadStream = BoxStream<v1::ReadResponse>;

    async fn read(
        &self,
        req: Request<v1::ReadRequest>,
    ) -> Result<Response<Self::ReadStream>, Status> {
        Caller::of(&req).require(&[Role::Worker, Role::Admin], "read blobs")?;
        let digest =
            BlobDigest::from_proto_opt(req.get_ref().digest.as_ref()).map_err(|source| {
                CoordinatorError::BadDigest {
                    context: "digest".into(),
                    source,
                }
            })?;
        let (file, digest) = self.hub.blobs().open_blob(&digest)?;
        let store = Arc::clone(self.hub.blobs());
        Ok(Response::new(stream_verified(
            file,
            digest,
            |data| v1::ReadResponse { data },
            move || store.report_corrupt(&digest),
        )))
    }
}

/// `WorkerService` over the hub.
struct WorkerApi {
    hub: Arc<Hub>,
    /// Flips to true at shutdown, ending uplink loops.
    stop: watch::Receiver<bool>,
}

#[tonic::async_trait]
impl worker_service_server::WorkerService for WorkerApi {
    type ConnectStream = BoxStream<v1::CoordinatorMessage>;

    async fn connect(
        &self,
        req: Request<Streaming<v1::WorkerMessage>>,
    ) -> Result<Response<Self::ConnectStream>, Status> {
        let mut messages = req.into_inner();
        let hello = match messages.message().await? {
            Some(v1::WorkerMessage {
                kind: Some(v1::worker_message::Kind::Hello(h)),
            }) => h,
            _ => {
                return Err(CoordinatorError::Protocol(
                    "the first message on a Connect stream must be `hello`".into(),
                )
                .into())
            }
        };
        if hello.protocol_version != PROTOCOL_VERSION {
            return Err(CoordinatorError::Protocol(format!(
                "worker speaks protocol revision {}, this coordinator speaks {PROTOCOL_VERSION}",
                hello.protocol_version
            ))
            .into());
        }
        if hello.worker_key.len() > crate::domain::MAX_WORKER_KEY_BYTES {
            return Err(CoordinatorError::Protocol(format!(
                "the hello's worker_key is {} bytes; at most {} are allowed",
                hello.worker_key.len(),
                crate::domain::MAX_WORKER_KEY_BYTES
            ))
            .into());
        }
        let hello = convert::hello_from_proto(hello);
        let span = tracing::info_span!(
            "worker",
            worker = tracing::field::Empty,
            name = %hello.name,
            backend = %hello.capabilities.backend,
            adapter = %hello.capabilities.adapter_name,
        );
        let (downlink, commands) = mpsc::unbounded_channel();
        let worker = self.hub.connect_worker(hello, downlink.clone());
        span.record("worker", worker);
        span.in_scope(|| tracing::info!("worker connected"));
        let config = self.hub.config();
        let welcome = v1::Welcome {
            worker_id: worker_id_string(worker),
            heartbeat_interval_ms: u32::try_from(config.heartbeat_interval.as_millis())
                .unwrap_or(u32::MAX),
            lease_timeout_ms: u32::try_from(config.scheduler.lease_timeout.as_millis())
                .unwrap_or(u32::MAX),
        };
        let uplink = Uplink::new(Arc::clone(&self.hub), worker);
        tokio::spawn(
            uplink
                .run(messages, downlink, self.stop.clone())
                .instrument(span),
        );
        // The welcome goes first; assignments follow only after the worker's credits.
        let welcome = v1::CoordinatorMessage {
            kind: Some(v1::coordinator_message::Kind::Welcome(welcome)),
        };
        let stream = tokio_stream::once(Ok(welcome))
            .chain(UnboundedReceiverStream::new(commands).map(convert::worker_command_to_proto));
        Ok(Response::new(Box::pin(stream)))
    }
}

/// One worker stream's uplink: its id and its partly received results.
pub(crate) struct Uplink {
    hub: Arc<Hub>,
    worker: WorkerId,
    /// Result bytes received so far, by attempt.
    partial: HashMap<AttemptId, Vec<u8>>,
    /// Their sum: at most `max_result_bytes` (one largest result) per worker.
    partial_bytes: u64,
}

impl Uplink {
    /// The uplink of connected worker `worker`, with nothing received yet.
    pub(crate) fn new(hub: Arc<Hub>, worker: WorkerId) -> Self {
        Self {
            hub,
            worker,
            partial: HashMap::new(),
            partial_bytes: 0,
        }
    }

    /// Handles the worker's messages until its stream ends, it breaks the protocol, its lease
    /// expires or the coordinator stops; then disconnects it, which requeues its tasks.
    async fn run(
        mut self,
        mut messages: Streaming<v1::WorkerMessage>,
        downlink: crate::workers::Downlink,
        mut stop: watch::Receiver<bool>,
    ) {
        let worker = self.worker;
        loop {
            let msg = tokio::select! {
                m = messages.message() => m,
                _ = stop.changed() => break,
            };
            match msg {
                Ok(Some(m)) => {
                    if let Err(e) = self.handle(m) {
                        tracing::warn!("closing worker stream: {e}");
                        let _ = downlink.send(crate::domain::WorkerCommand::Close(e));
                        break;
                    }
                    if !self.hub.is_connected(worker) {
                        break;
                    }
                }
                Ok(None) => break,
                Err(status) => {
                    tracing::info!("worker stream broke: {status}");
                    break;
                }
            }
        }
        self.hub.disconnect_worker(worker);
        tracing::info!("worker disconnected");
    }

    /// Handles one uplink message; an error ends the stream with that status.
    pub(crate) fn handle(&mut self, msg: v1::WorkerMessage) -> Result<(), CoordinatorError> {
        use v1::worker_message::Kind;
        let event = match msg.kind {
            None => return Err(CoordinatorError::Protocol("an empty WorkerMessage".into())),
            Some(Kind::Hello(_)) => {
                return Err(CoordinatorError::Protocol(
                    "a second `hello` on the same stream".into(),
                ))
            }
            Some(Kind::Heartbeat(_)) => WorkerEvent::Heartbeat,
            Some(Kind::Credit(c)) => WorkerEvent::Credit(c.tasks),
            Some(Kind::Drain(_)) => WorkerEvent::Drain,
            Some(Kind::Failed(f)) => {
                self.drop_partial(f.task_id);
                WorkerEvent::Failed {
                    attempt: f.task_id,
                    kind: convert::failure_kind_from_proto(&f),
                    error: f.error,
                }
            }
            Some(Kind::Result(chunk)) => {
                let attempt = chunk.task_id;
                let Some(event) = self.result_chunk(chunk)? else {
                    return Ok(());
                };
                self.hub.handle(self.worker, event)?;
                // A whole result of this worker's lease, recorded or refused: acknowledged once
                // that is durable. (One already stale when it arrived is dropped unacknowledged:
                // its task was cancelled on the worker, which forgets it.)
                self.hub.acknowledge(self.worker, attempt);
                return Ok(());
            }
        };
        self.hub.handle(self.worker, event)
    }

    /// Forgets attempt `attempt`'s partial result; returns its bytes.
    fn drop_partial(&mut self, attempt: AttemptId) -> Vec<u8> {
        let bytes = self.partial.remove(&attempt).unwrap_or_default();
        self.partial_bytes -= bytes.len() as u64;
        bytes
    }

    /// Adds one result chunk; after the last, the decoded result (or the failure a malformed one
    /// is). `None` while chunks remain or for a stale attempt, whose bytes are dropped.
    fn result_chunk(
        &mut self,
        chunk: v1::ResultChunk,
    ) -> Result<Option<WorkerEvent>, CoordinatorError> {
        let attempt = chunk.task_id;
        if chunk.data.len() > MAX_CHUNK_BYTES {
            return Err(CoordinatorError::Protocol(format!(
                "a result chunk of {} bytes is above the limit of {MAX_CHUNK_BYTES}",
                chunk.data.len()
            )));
        }
        let max_result_bytes = self.hub.config().max_result_bytes;
        if chunk.total_size_bytes > max_result_bytes {
            return Err(CoordinatorError::Protocol(format!(
                "a result of {} bytes is above the limit of {max_result_bytes}",
                chunk.total_size_bytes
            )));
        }
        if self.hub.leased_task(self.worker, attempt)?.is_none() {
            self.drop_partial(attempt);
            return Ok(None);
        }
        let held = self.partial_bytes + chunk.data.len() as u64;
        if held > max_result_bytes {
            return Err(CoordinatorError::Protocol(format!(
                "{held} bytes of unfinished results, above the limit of {max_result_bytes} per \
                 worker: finish a result before starting the next"
            )));
        }
        self.partial_bytes = held;
        let buf = self.partial.entry(attempt).or_default();
        if chunk.offset_bytes != buf.len() as u64 {
            return Err(CoordinatorError::Protocol(format!(
                "result chunk for task {attempt} at offset {} but {} bytes were received",
                chunk.offset_bytes,
                buf.len()
            )));
        }
        buf.extend_from_slice(&chunk.data);
        if buf.len() as u64 > chunk.total_size_bytes {
            return Err(CoordinatorError::Protocol(format!(
                "result for task {attempt} is longer than its declared {} bytes",
                chunk.total_size_bytes
            )));
        }
        if (buf.len() as u64) < chunk.total_size_bytes {
            return Ok(None);
        }
        let bytes = self.drop_partial(attempt);
        let Some(kind) = self.hub.leased_task(self.worker, attempt)? else {
            return Ok(None);
        };
        Ok(Some(match convert::task_result_from_bytes(&kind, bytes) {
            Ok(result) => WorkerEvent::Finished { attempt, result },
            Err(error) => WorkerEvent::Failed {
                attempt,
                kind: FailureKind::Transient,
                error,
            },
        }))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::client::{GrpcClient, RenderApi as _};

    #[tokio::test]
    async fn a_started_coordinator_answers_on_its_url_and_shuts_down_cleanly() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let handle = start(listener, CoordinatorConfig::default()).unwrap();
        assert!(handle
            .url()
            .ends_with(&handle.local_addr().port().to_string()));
        let mut client = GrpcClient::connect(&handle.url()).await.unwrap();
        let listing = client.list_jobs().await.unwrap();
        assert!(listing.jobs.is_empty() && listing.workers.is_empty());
        let unknown = client.get_job("job-9").await.unwrap_err();
        assert_eq!(unknown.code(), tonic::Code::NotFound);
        drop(client);
        handle.shutdown().await.unwrap();
    }
}
