//! The worker loop for one adapter: dial the coordinator, say hello, grant credits, run
//! assignments on the backend (up to `Backend::tile_batch` queued tile tasks of one scene in one
//! backend call, LB tasks alone), stream results back in chunks, heartbeat, and reconnect with
//! exponential backoff when the stream breaks. On shutdown it drains: it tells the coordinator,
//! takes no new tasks, finishes those it holds, delivers their results, then closes the stream.

use std::collections::{HashSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use sylva_core::tile::{Tile, TileImage, TileSums};
use sylva_proto::convert::{pixels_to_proto, sums_to_proto, tile_from_proto};
use sylva_proto::digest::chunks;
use sylva_proto::v1::{self, coordinator_message, worker_message};
use sylva_proto::PROTOCOL_VERSION;
use tokio::sync::{mpsc, watch, Notify};
use tracing::Instrument;

use crate::backend::{Backend, WorkerScene};
use crate::client::{BlobSource, CoordinatorLink, Downlink};
use crate::failure::TaskFailure;
use crate::scenes::SceneCache;

/// How a worker loop behaves.
#[derive(Clone, Debug)]
pub struct WorkerConfig {
    /// The name shown in listings. Default: host name and backend.
    pub name: String,
    /// Tasks kept in flight (credits granted). `None` (the default): twice the backend's
    /// [`Backend::tile_batch`], so that one batch runs while the next one queues behind it (2 for
    /// the CPU backend).
    pub credits: Option<u32>,
    /// First reconnect delay; doubles on each failure up to `max_backoff`. Default 200 ms.
    pub initial_backoff: Duration,
    /// Longest reconnect delay. Default 10 s.
    pub max_backoff: Duration,
    /// Stop retrying after this many consecutive failed connections (`None`: never). Default none.
    pub max_connect_attempts: Option<u32>,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        Self {
            name: "worker".into(),
            credits: None,
            initial_backoff: Duration::from_millis(200),
            max_backoff: Duration::from_secs(10),
            max_connect_attempts: None,
        }
    }
}

/// Why a worker loop ended.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The coordinator refused the worker's token (missing, unknown, or not a worker token).
    #[error(
        "the coordinator refused this worker: {message} (give a worker token with --token-file \
         or SYLVA_TOKEN)"
    )]
    Refused {
        /// The coordinator's reason.
        message: String,
    },
    /// The coordinator could not be reached within the allowed attempts.
    #[error("cannot reach the coordinator after {attempts} attempts: {last}")]
    Unreachable {
        /// Attempts made.
        attempts: u32,
        /// The last error.
        last: String,
    },
}

/// The credits a worker loop grants: the configured number, else two batches' worth.
fn credits_for(config: &WorkerConfig, backend: &dyn Backend) -> u32 {
    config
        .credits
        .unwrap_or_else(|| 2 * u32::try_from(tile_batch(backend)).unwrap_or(1))
        .max(1)
}

/// The tiles per backend call: what the backend asks for, within 1..=[`MAX_TILE_BATCH`].
fn tile_batch(backend: &dyn Backend) -> usize {
    backend.tile_batch().clamp(1, MAX_TILE_BATCH)
}

/// How one session ended.
enum SessionEnd {
    /// Shutdown was requested and the worker drained.
    Drained,
    /// The stream broke after a welcome (reconnect at once, backoff reset).
    Lost(String),
    /// The stream never got going.
    Failed(String),
    /// The coordinator refused this worker's token or role: retrying cannot help.
    Refused(tonic::Status),
}

/// Runs one worker loop until `shutdown` flips to true (then drains) or the coordinator stays
/// unreachable for `config.max_connect_attempts`.
pub async fn run_worker<L: CoordinatorLink + BlobSource>(
    config: WorkerConfig,
    link: Arc<L>,
    backend: Arc<dyn Backend>,
    scenes: Arc<SceneCache>,
    shutdown: watch::Receiver<bool>,
) -> Result<(), WorkerError> {
    // Every log line of this loop, its sessions and its tasks names the worker.
    let span = tracing::info_span!("worker", name = %config.name);
    reconnect_loop(config, link, backend, scenes, shutdown)
        .instrument(span)
        .await
}

/// A new worker key: 128 random bits in hex, drawn once per worker loop and sent on each of its
/// connections (the coordinator keeps its failure counts and blocklists under it).
fn new_worker_key() -> String {
    let mut bytes = [0u8; 16];
    // Without the OS random source the key is still unique enough within one farm: the time and
    // the process id.
    if getrandom::fill(&mut bytes).is_err() {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        bytes = (nanos ^ (u128::from(std::process::id()) << 96)).to_le_bytes();
    }
    hex::encode(bytes)
}

async fn reconnect_loop<L: CoordinatorLink + BlobSource>(
    config: WorkerConfig,
    link: Arc<L>,
    backend: Arc<dyn Backend>,
    scenes: Arc<SceneCache>,
    mut shutdown: watch::Receiver<bool>,
) -> Result<(), WorkerError> {
    let mut backoff = config.initial_backoff;
    let mut failures = 0u32;
    let key = new_worker_key();
    loop {
        if *shutdown.borrow() {
            return Ok(());
        }
        match session(&config, &key, &link, &backend, &scenes, &mut shutdown).await {
            SessionEnd::Drained => return Ok(()),
            SessionEnd::Refused(status) => {
                return Err(WorkerError::Refused {
                    message: status.message().to_string(),
                })
            }
            SessionEnd::Lost(e) => {
                tracing::warn!("lost the coordinator: {e}; reconnecting");
                backoff = config.initial_backoff;
                failures = 0;
            }
            SessionEnd::Failed(e) => {
                failures += 1;
                if config.max_connect_attempts.is_some_and(|m| failures >= m) {
                    return Err(WorkerError::Unreachable {
                        attempts: failures,
                        last: e,
                    });
                }
                tracing::info!("cannot connect to the coordinator ({e}); retrying in {backoff:?}");
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(backoff) => {}
            _ = shutdown.changed() => return Ok(()),
        }
        backoff = (backoff * 2).min(config.max_backoff);
    }
}

/// What the session's main loop and its executor share.
struct Queue {
    tasks: Mutex<VecDeque<v1::Assignment>>,
    /// When each queued or running task arrived, by task id: its deadline counts from then.
    arrived: Mutex<std::collections::HashMap<u64, std::time::Instant>>,
    cancelled: Mutex<HashSet<u64>>,
    /// Wakes the executor when a task arrives or the queue closes.
    wake: Notify,
    /// Set when draining: the executor stops after the queue is empty and grants no more credits.
    closing: std::sync::atomic::AtomicBool,
    /// Tasks whose result was sent and not yet acknowledged by the coordinator.
    unacked: Mutex<HashSet<u64>>,
}

impl Queue {
    fn lock_tasks(&self) -> std::sync::MutexGuard<'_, VecDeque<v1::Assignment>> {
        self.tasks
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
    fn lock_cancelled(&self) -> std::sync::MutexGuard<'_, HashSet<u64>> {
        self.cancelled
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
    fn lock_unacked(&self) -> std::sync::MutexGuard<'_, HashSet<u64>> {
        self.unacked
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The coordinator cancelled `task_ids`: they are not run or reported, and a result already
    /// sent for one is dropped by the coordinator unacknowledged, so it is no longer waited for.
    /// (Holds the cancelled set while it forgets them, as [`Self::take_for_reporting`] does.)
    fn cancel(&self, task_ids: Vec<u64>) {
        let mut cancelled = self.lock_cancelled();
        let mut unacked = self.lock_unacked();
        for id in &task_ids {
            unacked.remove(id);
        }
        cancelled.extend(task_ids);
    }

    /// Whether the finished task `id` is to be reported: false if it was cancelled (then it is
    /// forgotten). One that is to be reported with a result counts as sent and unacknowledged,
    /// under the same lock as the cancel check, so a cancel cannot slip in between.
    fn take_for_reporting(&self, id: u64, with_result: bool) -> bool {
        let mut cancelled = self.lock_cancelled();
        if cancelled.remove(&id) {
            return false;
        }
        if with_result {
            self.lock_unacked().insert(id);
            crate::metrics::global().results("sent", 1);
        }
        true
    }

    /// The coordinator acknowledged the results of `task_ids`.
    fn acknowledged(&self, task_ids: &[u64]) {
        let mut unacked = self.lock_unacked();
        let n = task_ids.iter().filter(|id| unacked.remove(id)).count();
        crate::metrics::global().results("acknowledged", n as u64);
    }

    /// Counts (and logs) the results still unacknowledged when the session ended, and forgets
    /// them: the coordinator hands out again any task whose result it did not record.
    fn count_unacknowledged(&self) -> usize {
        let n = std::mem::take(&mut *self.lock_unacked()).len();
        crate::metrics::global().results("unacknowledged", n as u64);
        if n > 0 {
            tracing::warn!(
                results = n,
                "the session ended before the coordinator acknowledged these results; it hands \
                 their tasks out again unless it recorded them"
            );
        }
        n
    }

    fn is_closing(&self) -> bool {
        self.closing.load(std::sync::atomic::Ordering::SeqCst)
    }
    fn lock_arrived(
        &self,
    ) -> std::sync::MutexGuard<'_, std::collections::HashMap<u64, std::time::Instant>> {
        self.arrived
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Forgets when the tasks of `batch` arrived (they are done with).
    fn forget_arrivals(&self, batch: &[v1::Assignment]) {
        let mut arrived = self.lock_arrived();
        for t in batch {
            arrived.remove(&t.task_id);
        }
    }

    /// How long the worker may still wait for `batch`: the shortest remaining deadline of its
    /// tasks (`None`: no deadline).
    fn time_left(&self, batch: &[v1::Assignment]) -> Option<Duration> {
        let arrived = self.lock_arrived();
        batch
            .iter()
            .filter(|t| t.deadline_ms > 0)
            .map(|t| {
                let waited = arrived
                    .get(&t.task_id)
                    .map_or(Duration::ZERO, |at| at.elapsed());
                Duration::from_millis(t.deadline_ms).saturating_sub(waited)
            })
            .min()
    }
}

fn msg(kind: worker_message::Kind) -> v1::WorkerMessage {
    v1::WorkerMessage { kind: Some(kind) }
}

async fn session<L: CoordinatorLink + BlobSource>(
    config: &WorkerConfig,
    key: &str,
    link: &Arc<L>,
    backend: &Arc<dyn Backend>,
    scenes: &Arc<SceneCache>,
    shutdown: &mut watch::Receiver<bool>,
) -> SessionEnd {
    let (up, up_rx) = mpsc::channel::<v1::WorkerMessage>(64);
    let info = backend.describe();
    let hello = v1::Hello {
        name: config.name.clone(),
        capabilities: Some(v1::Capabilities {
            backend: info.backend.as_str().into(),
            adapter_name: info.adapter_name,
            adapter_type: info.adapter_type.as_str().into(),
            memory_bytes: info.memory_bytes,
            cores: info.cores,
            version: env!("CARGO_PKG_VERSION").into(),
        }),
        protocol_version: PROTOCOL_VERSION,
        worker_key: key.to_string(),
    };
    // The channel has room: these cannot block.
    let _ = up.send(msg(worker_message::Kind::Hello(hello))).await;
    let mut down = match link.connect(up_rx).await {
        Ok(d) => d,
        Err(status)
            if matches!(
                status.code(),
                tonic::Code::Unauthenticated | tonic::Code::PermissionDenied
            ) =>
        {
            return SessionEnd::Refused(status)
        }
        Err(status) => return SessionEnd::Failed(status.to_string()),
    };
    let welcome = match tokio_stream::StreamExt::next(&mut down).await {
        Some(Ok(v1::CoordinatorMessage {
            kind: Some(coordinator_message::Kind::Welcome(w)),
        })) => w,
        Some(Ok(_)) => {
            return SessionEnd::Failed("the coordinator's first message was not a welcome".into())
        }
        Some(Err(status)) => return SessionEnd::Failed(status.to_string()),
        None => {
            return SessionEnd::Failed(
                "the coordinator closed the stream before its welcome".into(),
            )
        }
    };
    // One span per session: its lines carry the id the coordinator gave this worker.
    let span = tracing::info_span!("session", worker_id = %welcome.worker_id);
    serve_session(config, link, backend, scenes, shutdown, up, down, welcome)
        .instrument(span)
        .await
}

/// The connected part of a session: credits, the executor, heartbeats, assignments, cancels and
/// the drain.
#[allow(clippy::too_many_arguments)]
async fn serve_session<L: CoordinatorLink + BlobSource>(
    config: &WorkerConfig,
    link: &Arc<L>,
    backend: &Arc<dyn Backend>,
    scenes: &Arc<SceneCache>,
    shutdown: &mut watch::Receiver<bool>,
    up: mpsc::Sender<v1::WorkerMessage>,
    mut down: Downlink,
    welcome: v1::Welcome,
) -> SessionEnd {
    tracing::info!("connected to the coordinator");
    let _ = up
        .send(msg(worker_message::Kind::Credit(v1::Credit {
            tasks: credits_for(config, &**backend),
        })))
        .await;
    let queue = Arc::new(Queue {
        tasks: Mutex::new(VecDeque::new()),
        arrived: Mutex::default(),
        cancelled: Mutex::new(HashSet::new()),
        wake: Notify::new(),
        closing: std::sync::atomic::AtomicBool::new(false),
        unacked: Mutex::new(HashSet::new()),
    });
    // Aborted with the session, however it ends (even when the worker loop itself is dropped or
    // aborted): an executor outliving its session would keep the uplink open and take tasks.
    let mut executor = AbortOnDrop(tokio::spawn(
        execute(
            Arc::clone(&queue),
            up.clone(),
            Arc::clone(link),
            Arc::clone(backend),
            Arc::clone(scenes),
        )
        .in_current_span(),
    ));
    let beat = Duration::from_millis(u64::from(welcome.heartbeat_interval_ms.max(50)));
    let mut heartbeat = tokio::time::interval(beat);
    let mut draining = *shutdown.borrow();
    if draining {
        begin_drain(&queue, &up).await;
    }
    let end = loop {
        tokio::select! {
            m = tokio_stream::StreamExt::next(&mut down) => match m {
                Some(Ok(v1::CoordinatorMessage { kind: Some(coordinator_message::Kind::Assignment(a)) })) => {
                    queue.lock_arrived().insert(a.task_id, std::time::Instant::now());
                    queue.lock_tasks().push_back(a);
                    queue.wake.notify_one();
                }
                Some(Ok(v1::CoordinatorMessage { kind: Some(coordinator_message::Kind::Cancel(c)) })) => {
                    queue.cancel(c.task_ids);
                    queue.wake.notify_one();
                }
                Some(Ok(v1::CoordinatorMessage { kind: Some(coordinator_message::Kind::Ack(a)) })) => {
                    queue.acknowledged(&a.task_ids);
                }
                Some(Ok(_)) => {}
                Some(Err(status)) => break SessionEnd::Lost(status.to_string()),
                None => break SessionEnd::Lost("the coordinator closed the stream".into()),
            },
            _ = heartbeat.tick() => {
                if up.send(msg(worker_message::Kind::Heartbeat(v1::Heartbeat {}))).await.is_err() {
                    break SessionEnd::Lost("the uplink closed".into());
                }
            }
            _ = shutdown.changed(), if !draining => {
                draining = true;
                begin_drain(&queue, &up).await;
            }
            r = &mut executor.0, if draining => {
                if let Err(e) = r {
                    tracing::error!("task executor ended abnormally: {e}");
                }
                return finish_drain(up, down, &queue).await;
            }
        }
    };
    drop(executor);
    queue.count_unacknowledged();
    end
}

/// A task handle that aborts its task when dropped.
struct AbortOnDrop<T>(tokio::task::JoinHandle<T>);

impl<T> Drop for AbortOnDrop<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// How long a drained worker waits for the coordinator to take its last results.
const DRAIN_FLUSH_TIMEOUT: Duration = Duration::from_secs(10);

/// Ends a drained session without losing what is still queued on the uplink: closes the uplink
/// (the executor's sender is already gone), so the request stream ends after its last result,
/// then waits for the coordinator to close its side (it does once it has read the end of the
/// uplink, after acknowledging the results it recorded). Dropping the streams at once would
/// reset the call and could lose the last results.
async fn finish_drain(
    up: mpsc::Sender<v1::WorkerMessage>,
    mut down: Downlink,
    queue: &Queue,
) -> SessionEnd {
    drop(up);
    let flushed = tokio::time::timeout(DRAIN_FLUSH_TIMEOUT, async {
        while let Some(Ok(m)) = tokio_stream::StreamExt::next(&mut down).await {
            if let Some(coordinator_message::Kind::Ack(a)) = m.kind {
                queue.acknowledged(&a.task_ids);
            }
        }
    })
    .await;
    if flushed.is_err() {
        tracing::warn!(
            "drained, but the coordinator did not close the stream within {DRAIN_FLUSH_TIMEOUT:?}"
        );
    }
    if queue.count_unacknowledged() == 0 {
        tracing::info!(
            "drained: the tasks it took are done, and the coordinator acknowledged every result"
        );
    }
    SessionEnd::Drained
}

async fn begin_drain(queue: &Queue, up: &mpsc::Sender<v1::WorkerMessage>) {
    tracing::info!("draining: finishing the tasks in flight, taking no new ones");
    queue
        .closing
        .store(true, std::sync::atomic::Ordering::SeqCst);
    queue.wake.notify_one();
    let _ = up
        .send(msg(worker_message::Kind::Drain(v1::Drain {})))
        .await;
}

/// The most tile tasks rendered in one backend call, whatever the backend asks for (twice it,
/// the default credits, stays within the coordinator's default credit cap of 64).
const MAX_TILE_BATCH: usize = 32;

/// Takes the next batch from the queue: an LB task alone, or a tile task together with the tile
/// tasks of the same scene and lighting queued right behind it, up to `max_tiles` (so a GPU
/// renders them in one submission). Empty when the queue is.
fn take_batch(queue: &Queue, max_tiles: usize) -> Vec<v1::Assignment> {
    let mut tasks = queue.lock_tasks();
    let Some(first) = tasks.pop_front() else {
        return Vec::new();
    };
    // Whole-tile tasks batch; a progressive pass (a sample range) runs on its own.
    let is_tile = |a: &v1::Assignment| matches!(&a.task, Some(v1::assignment::Task::Tile(t)) if t.sample_end == 0);
    let mut batch = vec![first];
    if is_tile(&batch[0]) {
        while batch.len() < max_tiles {
            let same = tasks.front().is_some_and(|next| {
                is_tile(next)
                    && next.scene == batch[0].scene
                    && next.assets == batch[0].assets
                    && next.lb_lighting == batch[0].lb_lighting
            });
            match tasks.pop_front() {
                Some(next) if same => batch.push(next),
                Some(other) => {
                    tasks.push_front(other);
                    break;
                }
                None => break,
            }
        }
    }
    batch
}

/// Runs queued assignments in batches ([`take_batch`]), reporting each task's result or failure
/// and returning one credit per task.
async fn execute<L: BlobSource>(
    queue: Arc<Queue>,
    up: mpsc::Sender<v1::WorkerMessage>,
    link: Arc<L>,
    backend: Arc<dyn Backend>,
    scenes: Arc<SceneCache>,
) {
    let max_tiles = tile_batch(&*backend);
    loop {
        let batch = take_batch(&queue, max_tiles);
        if batch.is_empty() {
            if queue.is_closing() {
                return;
            }
            queue.wake.notified().await;
            continue;
        }
        let taken = batch.len() as u32;
        // Tasks cancelled before they started are dropped unreported.
        let live: Vec<v1::Assignment> = batch
            .into_iter()
            .filter(|t| {
                let cancelled = queue.lock_cancelled().remove(&t.task_id);
                if cancelled {
                    queue.lock_arrived().remove(&t.task_id);
                }
                !cancelled
            })
            .collect();
        let span = match live.as_slice() {
            [first, _, ..] => {
                tracing::info_span!("batch", job = %first.job_id, tiles = live.len())
            }
            _ => tracing::Span::none(),
        };
        let run = run_batch(&live, &*link, &backend, &scenes).instrument(span);
        // The coordinator abandons a task after its deadline; so does the worker, rather than
        // wait for ever on a backend that hangs (the blocking call is left to finish on its own).
        let outcomes = match queue.time_left(&live) {
            // Expired while queued (behind a task that hung): the coordinator has abandoned it or
            // is about to; running it would only be thrown away.
            Some(Duration::ZERO) => live
                .iter()
                .map(|_| {
                    Err(TaskFailure::transient(
                        "abandoned: its deadline passed while it waited in the worker's queue",
                    ))
                })
                .collect(),
            Some(left) => match tokio::time::timeout(left, run).await {
                Ok(outcomes) => outcomes,
                Err(_) => {
                    tracing::warn!(
                        tasks = live.len(),
                        "the backend did not return within the tasks' deadline; abandoning them"
                    );
                    live.iter()
                        .map(|t| {
                            Err(TaskFailure::transient(format!(
                                "abandoned: the backend did not return within the task's \
                                 deadline of {:.1} s",
                                t.deadline_ms as f64 / 1000.0
                            )))
                        })
                        .collect()
                }
            },
            None => run.await,
        };
        queue.forget_arrivals(&live);
        for (task, outcome) in live.iter().zip(outcomes) {
            let id = task.task_id;
            // A task cancelled while it ran is not reported. A result is noted as unacknowledged
            // before it is sent: its acknowledgement may come back at once.
            if !queue.take_for_reporting(id, outcome.is_ok()) {
                continue;
            }
            let sent = match outcome {
                Ok(bytes) => send_result(&up, id, &bytes).await,
                Err(failure) => {
                    tracing::warn!(
                        job = %task.job_id,
                        task = id,
                        kind = ?failure.kind,
                        "task failed: {failure}"
                    );
                    up.send(msg(worker_message::Kind::Failed(failure.to_proto(id))))
                        .await
                        .is_ok()
                }
            };
            if !sent {
                return;
            }
        }
        if !queue.is_closing()
            && up
                .send(msg(worker_message::Kind::Credit(v1::Credit {
                    tasks: taken,
                })))
                .await
                .is_err()
        {
            return;
        }
    }
}

/// What a task is, for its log span: `tile 64,128 64x64` or `lighting of american_beech`.
fn task_label(task: &v1::Assignment) -> String {
    match &task.task {
        Some(v1::assignment::Task::Tile(t)) => match t.tile.as_ref() {
            Some(r) => format!("tile {},{} {}x{}", r.x0, r.y0, r.width, r.height),
            None => "tile (missing rectangle)".into(),
        },
        Some(v1::assignment::Task::Lb(lb)) => format!("lighting of {}", lb.species_name),
        None => "unknown".into(),
    }
}

/// Runs a batch from [`take_batch`]: several tile tasks of one scene in one `render_tiles` call,
/// anything else one by one. Returns one outcome per task, in order.
async fn run_batch<L: BlobSource>(
    batch: &[v1::Assignment],
    link: &L,
    backend: &Arc<dyn Backend>,
    scenes: &SceneCache,
) -> Vec<Result<Vec<u8>, TaskFailure>> {
    if batch.len() <= 1 {
        return run_one_by_one(batch, link, backend, scenes).await;
    }
    let first = &batch[0];
    let tiles = batch
        .iter()
        .map(|task| match &task.task {
            Some(v1::assignment::Task::Tile(t)) => tile_from_proto(t.tile.as_ref())
                .map_err(|e| TaskFailure::transient(format!("assignment {}: {e}", task.task_id))),
            _ => Err(TaskFailure::transient(format!(
                "assignment {} is not a tile task in a tile batch",
                task.task_id
            ))),
        })
        .collect::<Vec<_>>();
    let valid: Vec<Tile> = tiles
        .iter()
        .filter_map(|t| t.as_ref().ok().copied())
        .collect();
    // One preparation for the batch: a scene that cannot be prepared fails every task of it.
    let scene = match scenes
        .get_or_prepare(
            link,
            first.scene.as_ref(),
            &first.assets,
            &first.lb_lighting,
        )
        .await
    {
        Ok(scene) => scene,
        Err(e) => return batch.iter().map(|_| Err(e.clone())).collect(),
    };
    let rendered = render_on_backend(backend, &scene, valid.clone()).await;
    let mut images = match rendered {
        Ok(images) => images.into_iter(),
        Err(e) => {
            // One bad tile or a transient device error must not fail (and count against this
            // worker) every task of the batch: render them one by one, each with its own outcome.
            tracing::warn!(
                tiles = valid.len(),
                "a batch failed ({e}); rendering its tiles one at a time"
            );
            return run_one_by_one(batch, link, backend, scenes).await;
        }
    };
    tiles
        .into_iter()
        .map(|t| {
            let _tile = t?;
            let image = images
                .next()
                .ok_or_else(|| TaskFailure::transient("the backend returned too few images"))?;
            Ok(prost::Message::encode_to_vec(&pixels_to_proto(&image)))
        })
        .collect()
}

/// Runs each task of `batch` on its own ([`run_task`]), in order.
async fn run_one_by_one<L: BlobSource>(
    batch: &[v1::Assignment],
    link: &L,
    backend: &Arc<dyn Backend>,
    scenes: &SceneCache,
) -> Vec<Result<Vec<u8>, TaskFailure>> {
    let mut out = Vec::with_capacity(batch.len());
    for task in batch {
        let span = tracing::info_span!("task", job = %task.job_id, task = task.task_id, what = %task_label(task));
        out.push(run_task(task, link, backend, scenes).instrument(span).await);
    }
    out
}

/// Renders `tiles` of `scene` on a blocking thread; exactly one image per tile or an error.
async fn render_on_backend(
    backend: &Arc<dyn Backend>,
    scene: &WorkerScene,
    tiles: Vec<Tile>,
) -> Result<Vec<TileImage>, TaskFailure> {
    let backend = Arc::clone(backend);
    let scene = scene.clone();
    let count = tiles.len();
    let what = match tiles.as_slice() {
        [tile] => format!("rendering tile {tile:?}"),
        _ => format!("rendering {count} tiles"),
    };
    let images = tokio::task::spawn_blocking(move || {
        let started = std::time::Instant::now();
        let images = backend.render_tiles(&scene, &tiles);
        crate::metrics::global().device_ran(
            &crate::metrics::device_of(backend.as_ref()),
            "tile",
            count as u64,
            started.elapsed().as_secs_f64(),
        );
        images
    })
    .await
    .map_err(|e| TaskFailure::transient(format!("render task panicked: {e}")))?
    .map_err(|e| TaskFailure::from(e).context(what))?;
    if images.len() != count {
        return Err(TaskFailure::transient(format!(
            "the backend returned {} images for {count} tiles",
            images.len()
        )));
    }
    Ok(images)
}

/// Renders samples `samples` of `tile` on a blocking thread, after checking that they are whole
/// canonical sample groups of the scene's count (a range that is not would fold into a tile that
/// differs from the single-pass one).
async fn render_samples_on_backend(
    backend: &Arc<dyn Backend>,
    scene: &WorkerScene,
    tile: Tile,
    samples: std::ops::Range<u32>,
) -> Result<TileSums, TaskFailure> {
    let spp = scene.prepared.scene.render.samples_per_pixel;
    if !sylva_core::render::is_whole_groups(&samples, spp) {
        return Err(TaskFailure::transient(format!(
            "sample range {samples:?} is not whole sample groups of the scene's {spp} samples"
        )));
    }
    let backend = Arc::clone(backend);
    let scene = scene.clone();
    let what = format!("rendering samples {samples:?} of tile {tile:?}");
    let expected = samples.clone();
    let sums = tokio::task::spawn_blocking(move || {
        let started = std::time::Instant::now();
        let sums = backend.render_tile_samples(&scene, tile, samples);
        crate::metrics::global().device_ran(
            &crate::metrics::device_of(backend.as_ref()),
            "tile",
            1,
            started.elapsed().as_secs_f64(),
        );
        sums
    })
    .await
    .map_err(|e| TaskFailure::transient(format!("render task panicked: {e}")))?
    .map_err(|e| TaskFailure::from(e).context(what))?;
    if sums.tile != tile || sums.samples != expected {
        return Err(TaskFailure::transient(
            "the backend returned sums of other pixels or samples than asked",
        ));
    }
    Ok(sums)
}

async fn send_result(up: &mpsc::Sender<v1::WorkerMessage>, task_id: u64, bytes: &[u8]) -> bool {
    let total_size_bytes = bytes.len() as u64;
    let mut offset_bytes = 0u64;
    for c in chunks(bytes) {
        let chunk = v1::ResultChunk {
            task_id,
            offset_bytes,
            data: c.to_vec(),
            total_size_bytes,
        };
        offset_bytes += c.len() as u64;
        if up
            .send(msg(worker_message::Kind::Result(chunk)))
            .await
            .is_err()
        {
            return false;
        }
    }
    true
}

/// Runs one assignment: a tile task renders its tile on the prepared scene (cached per scene and
/// lighting) and returns the encoded `TilePixels`, or, for a sample range (a progressive pass),
/// the encoded `TileSums` of those samples; an LB task solves one species' lighting and
/// returns the sylva-lb blob.
async fn run_task<L: BlobSource>(
    task: &v1::Assignment,
    link: &L,
    backend: &Arc<dyn Backend>,
    scenes: &SceneCache,
) -> Result<Vec<u8>, TaskFailure> {
    let (tile, samples) = match &task.task {
        Some(v1::assignment::Task::Tile(t)) => (
            tile_from_proto(t.tile.as_ref())
                .map_err(|e| TaskFailure::transient(format!("assignment {}: {e}", task.task_id)))?,
            (t.sample_end > 0).then_some(t.sample_begin..t.sample_end),
        ),
        Some(v1::assignment::Task::Lb(lb)) => {
            let species = usize::try_from(lb.species_index).map_err(|e| {
                TaskFailure::transient(format!("assignment {}: species index: {e}", task.task_id))
            })?;
            tracing::info!(task = task.task_id, species = %lb.species_name, "solving species lighting");
            return scenes
                .solve_lighting(
                    link,
                    task.scene.as_ref(),
                    &task.assets,
                    species,
                    Arc::clone(backend),
                )
                .await;
        }
        None => {
            return Err(TaskFailure::transient(format!(
                "assignment {} carries no task this worker knows",
                task.task_id
            )))
        }
    };
    let scene = scenes
        .get_or_prepare(link, task.scene.as_ref(), &task.assets, &task.lb_lighting)
        .await?;
    if let Some(samples) = samples {
        let sums = render_samples_on_backend(backend, &scene, tile, samples).await?;
        return Ok(prost::Message::encode_to_vec(&sums_to_proto(&sums)));
    }
    let images = render_on_backend(backend, &scene, vec![tile]).await?;
    let image = images
        .into_iter()
        .next()
        .ok_or_else(|| TaskFailure::transient("the backend returned no image"))?;
    Ok(prost::Message::encode_to_vec(&pixels_to_proto(&image)))
}
