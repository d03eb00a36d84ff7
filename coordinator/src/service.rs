//! The coordinator's gRPC edge: `RenderService`, `WorkerService` and `BlobService` over the shared
//! state, and [`Coordinator::serve`], which runs them with the lease-expiry ticker until shutdown.
//! Wire messages are checked and converted here; errors become `tonic::Status` only here.

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use sylva_core::lb::species::LbSpeciesLight;
use sylva_proto::convert::pixels_from_proto;
use sylva_proto::digest::{chunks, BlobDigest};
use sylva_proto::v1::{self, blob_service_server, render_service_server, worker_service_server};
use sylva_proto::{MAX_CHUNK_BYTES, MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use tokio::net::TcpListener;
use tokio::sync::{broadcast, mpsc, watch};
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream, UnboundedReceiverStream};
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use crate::error::CoordinatorError;
use crate::scheduler::{AttemptError, WorkerId};
use crate::state::{
    parse_job_id, worker_id_string, CoordinatorConfig, JobState, Shared, TaskKind, WorkerConn,
};

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// A coordinator: the state and the services over it.
#[derive(Clone)]
pub struct Coordinator {
    shared: Arc<Shared>,
}

impl Coordinator {
    /// A coordinator with no jobs and no workers.
    pub fn new(config: CoordinatorConfig) -> Self {
        Self {
            shared: Shared::new(config),
        }
    }

    /// Serves the three services on `listener` until `shutdown` resolves, then closes every worker
    /// stream and watcher and returns once the connections are done.
    pub async fn serve(
        self,
        listener: TcpListener,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), tonic::transport::Error> {
        let shared = Arc::clone(&self.shared);
        let (stop_tx, stop_rx) = watch::channel(false);
        let tick = (shared.config.scheduler.lease_timeout / 4).max(Duration::from_millis(20));
        let ticker = {
            let shared = Arc::clone(&shared);
            tokio::spawn(async move {
                let mut interval = tokio::time::interval(tick);
                loop {
                    interval.tick().await;
                    shared.expire(Instant::now());
                }
            })
        };
        let render = RenderApi {
            shared: Arc::clone(&shared),
            stop: stop_rx.clone(),
        };
        let workers = WorkerApi {
            shared: Arc::clone(&shared),
            stop: stop_rx.clone(),
        };
        let blobs = BlobApi {
            shared: Arc::clone(&shared),
        };
        let closing = {
            let shared = Arc::clone(&shared);
            async move {
                shutdown.await;
                tracing::info!("coordinator shutting down");
                let _ = stop_tx.send(true);
                shared.close_all_workers();
            }
        };
        let result = tonic::transport::Server::builder()
            .http2_keepalive_interval(Some(Duration::from_secs(10)))
            .add_service(
                render_service_server::RenderServiceServer::new(render)
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES),
            )
            .add_service(
                worker_service_server::WorkerServiceServer::new(workers)
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES),
            )
            .add_service(
                blob_service_server::BlobServiceServer::new(blobs)
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES),
            )
            .serve_with_incoming_shutdown(TcpListenerStream::new(listener), closing)
            .await;
        ticker.abort();
        result
    }
}

/// `RenderService` over the shared state.
struct RenderApi {
    shared: Arc<Shared>,
    /// Flips to true at shutdown, ending watch streams.
    stop: watch::Receiver<bool>,
}

#[tonic::async_trait]
impl render_service_server::RenderService for RenderApi {
    async fn submit_job(
        &self,
        req: Request<v1::SubmitJobRequest>,
    ) -> Result<Response<v1::SubmitJobResponse>, Status> {
        let shared = Arc::clone(&self.shared);
        let req = req.into_inner();
        // Parsing and validating a large scene is CPU work; keep it off the reactor.
        let resp = tokio::task::spawn_blocking(move || shared.submit(req))
            .await
            .map_err(|e| Status::internal(format!("submission task failed: {e}")))??;
        Ok(Response::new(resp))
    }

    async fn get_job(
        &self,
        req: Request<v1::GetJobRequest>,
    ) -> Result<Response<v1::JobStatus>, Status> {
        let id = parse_job_id(&req.get_ref().job_id)?;
        let inner = self.shared.lock();
        let job = inner
            .jobs
            .get(&id)
            .ok_or_else(|| CoordinatorError::UnknownJob(req.get_ref().job_id.clone()))?;
        Ok(Response::new(job.status(id)))
    }

    async fn list_jobs(
        &self,
        _req: Request<v1::ListJobsRequest>,
    ) -> Result<Response<v1::ListJobsResponse>, Status> {
        let inner = self.shared.lock();
        let jobs = inner
            .jobs
            .iter()
            .rev()
            .map(|(&id, j)| j.status(id))
            .collect();
        Ok(Response::new(v1::ListJobsResponse {
            jobs,
            workers: inner.worker_statuses(),
        }))
    }

    async fn cancel_job(
        &self,
        req: Request<v1::CancelJobRequest>,
    ) -> Result<Response<v1::JobStatus>, Status> {
        let id = parse_job_id(&req.get_ref().job_id)?;
        Ok(Response::new(self.shared.cancel(id)?))
    }

    type WatchJobStream = BoxStream<v1::JobEvent>;

    async fn watch_job(
        &self,
        req: Request<v1::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let req = req.into_inner();
        let id = parse_job_id(&req.job_id)?;
        let (tx, rx) = mpsc::channel::<Result<v1::JobEvent, Status>>(256);
        let (first, events) = {
            let inner = self.shared.lock();
            let job = inner
                .jobs
                .get(&id)
                .ok_or_else(|| CoordinatorError::UnknownJob(req.job_id.clone()))?;
            let status = job.status(id);
            if job.ended() {
                (v1::job_event::Event::Finished(status), None)
            } else {
                // Subscribing under the lock: no event between the snapshot and the subscription
                // is lost.
                (
                    v1::job_event::Event::Progress(status),
                    Some(job.events.subscribe()),
                )
            }
        };
        let include_tiles = req.include_tiles;
        let mut stop = self.stop.clone();
        tokio::spawn(async move {
            if tx
                .send(Ok(v1::JobEvent { event: Some(first) }))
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
                        let finished = matches!(e.event, Some(v1::job_event::Event::Finished(_)));
                        let is_tile = matches!(e.event, Some(v1::job_event::Event::Tile(_)));
                        if (!is_tile || include_tiles) && tx.send(Ok(e)).await.is_err() {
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
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type FetchResultStream = BoxStream<v1::FetchResultResponse>;

    async fn fetch_result(
        &self,
        req: Request<v1::FetchResultRequest>,
    ) -> Result<Response<Self::FetchResultStream>, Status> {
        let req = req.into_inner();
        let id = parse_job_id(&req.job_id)?;
        let (name, data) = {
            let inner = self.shared.lock();
            let job = inner
                .jobs
                .get(&id)
                .ok_or_else(|| CoordinatorError::UnknownJob(req.job_id.clone()))?;
            let outputs = match (&job.state, &job.outputs) {
                (JobState::Succeeded, Some(o)) => o.clone(),
                (JobState::Failed(e), _) => {
                    return Err(CoordinatorError::NotReady(format!(
                        "job {} failed: {e}",
                        req.job_id
                    ))
                    .into())
                }
                (JobState::Cancelled, _) => {
                    return Err(CoordinatorError::NotReady(format!(
                        "job {} was cancelled",
                        req.job_id
                    ))
                    .into())
                }
                _ => {
                    return Err(CoordinatorError::NotReady(format!(
                        "job {} is still running",
                        req.job_id
                    ))
                    .into())
                }
            };
            match req.format.as_str() {
                "exr" => ("image.exr", outputs.exr),
                "png" => ("image.png", outputs.png),
                other => {
                    return Err(CoordinatorError::InvalidArgument(format!(
                        "unknown output format {other:?}; use \"exr\" or \"png\""
                    ))
                    .into())
                }
            }
        };
        let digest = BlobDigest::of(&data);
        let mut messages = vec![Ok(v1::FetchResultResponse {
            part: Some(v1::fetch_result_response::Part::Header(v1::FileHeader {
                name: name.to_string(),
                size_bytes: digest.size_bytes,
                sha256_hex: digest.hex(),
            })),
        })];
        messages.extend(chunks(&data).map(|c| {
            Ok(v1::FetchResultResponse {
                part: Some(v1::fetch_result_response::Part::Data(c.to_vec())),
            })
        }));
        Ok(Response::new(Box::pin(tokio_stream::iter(messages))))
    }
}

/// `BlobService` over the blob store.
struct BlobApi {
    shared: Arc<Shared>,
}

#[tonic::async_trait]
impl blob_service_server::BlobService for BlobApi {
    async fn find_missing(
        &self,
        req: Request<v1::FindMissingRequest>,
    ) -> Result<Response<v1::FindMissingResponse>, Status> {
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
            if !self.shared.blobs.contains(&digest) {
                missing.push(d.clone());
            }
        }
        Ok(Response::new(v1::FindMissingResponse { missing }))
    }

    async fn write(
        &self,
        req: Request<Streaming<v1::WriteRequest>>,
    ) -> Result<Response<v1::WriteResponse>, Status> {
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
        self.shared.blobs.check_size(declared.size_bytes)?;
        let capacity = usize::try_from(declared.size_bytes)
            .unwrap_or(usize::MAX)
            .min(64 << 20);
        let mut data = Vec::with_capacity(capacity);
        let mut next = Some(first);
        while let Some(msg) = next {
            if msg.data.len() > MAX_CHUNK_BYTES {
                return Err(CoordinatorError::TooLarge(format!(
                    "a chunk of {} bytes is above the limit of {MAX_CHUNK_BYTES}",
                    msg.data.len()
                ))
                .into());
            }
            if (data.len() + msg.data.len()) as u64 > declared.size_bytes {
                return Err(CoordinatorError::InvalidArgument(format!(
                    "more bytes than the declared {} for blob {declared}",
                    declared.size_bytes
                ))
                .into());
            }
            data.extend_from_slice(&msg.data);
            next = stream.message().await?;
        }
        let committed_size_bytes = data.len() as u64;
        self.shared.blobs.put(declared, data)?;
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
        let digest =
            BlobDigest::from_proto_opt(req.get_ref().digest.as_ref()).map_err(|source| {
                CoordinatorError::BadDigest {
                    context: "digest".into(),
                    source,
                }
            })?;
        let data = self.shared.blobs.get(&digest)?;
        let messages: Vec<_> = chunks(&data)
            .map(|c| Ok(v1::ReadResponse { data: c.to_vec() }))
            .collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(messages))))
    }
}

/// `WorkerService` over the shared state.
struct WorkerApi {
    shared: Arc<Shared>,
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
        let mut uplink = req.into_inner();
        let hello = match uplink.message().await? {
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
        let (tx, rx) = mpsc::unbounded_channel();
        let worker = {
            let mut inner = self.shared.lock();
            let id = inner.sched.add_worker(Instant::now());
            inner.workers.insert(
                id,
                WorkerConn {
                    name: hello.name.clone(),
                    capabilities: hello.capabilities.unwrap_or_default(),
                    tx: tx.clone(),
                    tasks_done: 0,
                    tasks_failed: 0,
                    draining: false,
                },
            );
            id
        };
        tracing::info!(worker, name = %hello.name, "worker connected");
        let config = &self.shared.config;
        let welcome = v1::Welcome {
            worker_id: worker_id_string(worker),
            heartbeat_interval_ms: u32::try_from(config.heartbeat_interval.as_millis())
                .unwrap_or(u32::MAX),
            lease_timeout_ms: u32::try_from(config.scheduler.lease_timeout.as_millis())
                .unwrap_or(u32::MAX),
        };
        let _ = tx.send(Ok(v1::CoordinatorMessage {
            kind: Some(v1::coordinator_message::Kind::Welcome(welcome)),
        }));
        let shared = Arc::clone(&self.shared);
        let mut stop = self.stop.clone();
        tokio::spawn(async move {
            let mut conn = Connection {
                shared: Arc::clone(&shared),
                worker,
                partial: HashMap::new(),
            };
            loop {
                let msg = tokio::select! {
                    m = uplink.message() => m,
                    _ = stop.changed() => break,
                };
                match msg {
                    Ok(Some(m)) => {
                        if let Err(e) = conn.handle(m) {
                            tracing::warn!(worker, "closing worker stream: {e}");
                            let _ = tx.send(Err(e.into()));
                            break;
                        }
                        if !conn.still_registered() {
                            break;
                        }
                    }
                    Ok(None) => break,
                    Err(status) => {
                        tracing::info!(worker, "worker stream broke: {status}");
                        break;
                    }
                }
            }
            shared.remove_worker(worker);
            tracing::info!(worker, "worker disconnected");
        });
        Ok(Response::new(Box::pin(UnboundedReceiverStream::new(rx))))
    }
}

/// One worker stream's uplink state: its id and its partly received results.
struct Connection {
    shared: Arc<Shared>,
    worker: WorkerId,
    /// Result bytes received so far, by attempt.
    partial: HashMap<u64, Vec<u8>>,
}

impl Connection {
    fn still_registered(&self) -> bool {
        self.shared.lock().workers.contains_key(&self.worker)
    }

    /// Handles one uplink message; an error ends the stream with that status.
    fn handle(&mut self, msg: v1::WorkerMessage) -> Result<(), CoordinatorError> {
        use v1::worker_message::Kind;
        let now = Instant::now();
        match msg.kind {
            None => Err(CoordinatorError::Protocol("an empty WorkerMessage".into())),
            Some(Kind::Hello(_)) => Err(CoordinatorError::Protocol(
                "a second `hello` on the same stream".into(),
            )),
            Some(Kind::Heartbeat(_)) => {
                self.shared.lock().sched.heartbeat(self.worker, now);
                Ok(())
            }
            Some(Kind::Credit(c)) => {
                let mut inner = self.shared.lock();
                inner.sched.grant_credits(self.worker, c.tasks, now);
                inner.pump(now);
                Ok(())
            }
            Some(Kind::Drain(_)) => {
                let mut inner = self.shared.lock();
                inner.sched.set_draining(self.worker);
                if let Some(w) = inner.workers.get_mut(&self.worker) {
                    w.draining = true;
                }
                tracing::info!(worker = self.worker, "worker draining");
                Ok(())
            }
            Some(Kind::Failed(f)) => {
                self.partial.remove(&f.task_id);
                self.check(f.task_id)?;
                self.shared.fail_task(self.worker, f.task_id, &f.error);
                Ok(())
            }
            Some(Kind::Result(chunk)) => self.result_chunk(chunk),
        }
    }

    /// Checks that `attempt` is this worker's; `Ok(false)` for a stale attempt to be ignored.
    fn check(&self, attempt: u64) -> Result<bool, CoordinatorError> {
        match self.shared.lock().sched.check_lease(self.worker, attempt) {
            Ok(_) => Ok(true),
            Err(AttemptError::Stale(_)) => Ok(false),
            Err(e) => Err(CoordinatorError::Protocol(e.to_string())),
        }
    }

    fn result_chunk(&mut self, chunk: v1::ResultChunk) -> Result<(), CoordinatorError> {
        let attempt = chunk.task_id;
        if chunk.data.len() > MAX_CHUNK_BYTES {
            return Err(CoordinatorError::Protocol(format!(
                "a result chunk of {} bytes is above the limit of {MAX_CHUNK_BYTES}",
                chunk.data.len()
            )));
        }
        if chunk.total_size_bytes > self.shared.config.max_result_bytes {
            return Err(CoordinatorError::Protocol(format!(
                "a result of {} bytes is above the limit of {}",
                chunk.total_size_bytes, self.shared.config.max_result_bytes
            )));
        }
        if !self.check(attempt)? {
            self.partial.remove(&attempt);
            return Ok(());
        }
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
            return Ok(());
        }
        let bytes = self.partial.remove(&attempt).unwrap_or_default();
        let kind = match self.shared.task_kind(self.worker, attempt) {
            Ok(k) => k,
            Err(AttemptError::Stale(_)) => return Ok(()),
            Err(e) => return Err(CoordinatorError::Protocol(e.to_string())),
        };
        let accepted = match kind {
            TaskKind::Tile(_) => {
                let decoded = <v1::TilePixels as prost::Message>::decode(bytes.as_slice())
                    .map_err(|e| e.to_string())
                    .and_then(|p| pixels_from_proto(&p).map_err(|e| e.to_string()));
                match decoded {
                    Ok(image) => self.shared.complete_tile(self.worker, attempt, image),
                    Err(e) => {
                        let error = format!("malformed tile result: {e}");
                        self.shared.fail_task(self.worker, attempt, &error);
                        Ok(())
                    }
                }
            }
            TaskKind::Lighting(_) => {
                // Checked here (magic, format version, header, sizes, trailing sha256) so that a
                // broken solve is retried elsewhere instead of failing every tile that reads it.
                match LbSpeciesLight::from_bytes(&bytes) {
                    Ok(_) => self.shared.complete_lighting(self.worker, attempt, bytes),
                    Err(e) => {
                        let error = format!("malformed species lighting result: {e}");
                        self.shared.fail_task(self.worker, attempt, &error);
                        Ok(())
                    }
                }
            }
        };
        match accepted {
            Ok(()) | Err(AttemptError::Stale(_)) => Ok(()),
            Err(e) => Err(CoordinatorError::Protocol(e.to_string())),
        }
    }
}
