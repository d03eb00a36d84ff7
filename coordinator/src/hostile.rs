//! Hostile workers: the coordinator's handling of arbitrary worker messages, as one function
//! that the `worker_messages` fuzz target (`fuzz/`, with this crate's `fuzzing` feature) and the
//! property tests (`hub_fuzz_tests.rs`) share.
//!
//! [`worker_messages`] reads its bytes as a script: every byte string is one. Its steps connect
//! and drop fake workers (channel downlinks, no sockets), submit and cancel jobs, expire leases,
//! and send wire messages up a worker's stream through the same uplink code as the gRPC service
//! (`service.rs`): raw bytes decoded with prost as a `WorkerMessage`, credits, heartbeats, drains,
//! honest results in chunks, corrupted, partial, misplaced and oversized results, failures, and
//! reports about attempts that are unknown, another worker's, or already answered. After every
//! step it checks that the hub's books balance (scheduler leases, task states and ready queues,
//! the worker registry and the job store agree; counters stay within their totals) and what a
//! worker can observe: no more assignments than credits granted, every attempt id new, cancels
//! only for its own attempts, nothing for a draining worker or a cancelled job, protocol errors
//! for reports about attempts never issued and none for honest ones, ended jobs staying ended.
//! At the end an honest worker finishes whatever is left: every job must then end (succeeded,
//! failed or cancelled).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use prost::Message as _;
use sylva_core::lb::field::Precision;
use sylva_core::tile::{Tile, TileImage};
use sylva_proto::v1;
use sylva_proto::v1::worker_message::Kind;
use tokio::sync::mpsc;

use crate::config::{AdmissionLimits, CoordinatorConfig};
use crate::domain::{
    Assignment, AttemptId, Capabilities, JobId, JobSpec, JobState, JobStatus, TaskSpec,
    WorkerCommand, WorkerHello, WorkerId,
};
use crate::error::CoordinatorError;
use crate::hub::Hub;
use crate::scheduler::{JobPhase, SchedulerConfig};
use crate::service::Uplink;

/// Fake workers connected at once (slots a script names by a byte, modulo this).
const SLOTS: usize = 4;
/// The most steps one script runs.
const MAX_STEPS: usize = 512;

/// What one script did, summed by the property tests to show that their scripts reach every
/// kind of outcome.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Summary {
    /// Steps run.
    pub steps: usize,
    /// Jobs accepted.
    pub jobs: usize,
    /// Assignments received by fake workers.
    pub assignments: usize,
    /// Results and failures the hub accepted from the script's workers (not the final honest
    /// worker).
    pub reports: usize,
    /// Worker streams ended by a protocol error.
    pub protocol_errors: usize,
    /// Results acknowledged to the script's workers.
    pub acknowledged: usize,
    /// Jobs that succeeded, failed or were cancelled.
    pub succeeded: usize,
    /// See `succeeded`.
    pub failed: usize,
    /// See `succeeded`.
    pub cancelled: usize,
}

/// Runs `script` against a fresh hub (see the module docs); `Err` describes the first broken
/// invariant. A panic in the coordinator propagates.
pub fn worker_messages(script: &[u8]) -> Result<Summary, String> {
    // Finished jobs encode their outputs on a runtime's blocking threads; one runtime serves
    // every script, so that its threads are started once.
    static RUNTIME: OnceLock<Result<tokio::runtime::Runtime, String>> = OnceLock::new();
    let runtime = RUNTIME
        .get_or_init(|| {
            tokio::runtime::Builder::new_current_thread()
                .build()
                .map_err(|e| format!("cannot start a tokio runtime for the hub: {e}"))
        })
        .as_ref()
        .map_err(Clone::clone)?;
    let _context = runtime.enter();
    let mut run = Run::new();
    let mut bytes = Bytes(script);
    while let Some(op) = bytes.next() {
        if run.summary.steps == MAX_STEPS {
            break;
        }
        run.summary.steps += 1;
        run.step(op, &mut bytes)?;
        run.pump()?;
        run.check()?;
    }
    run.finish()?;
    Ok(run.summary)
}

/// The script's opcodes (a step's first byte, modulo their number).
pub mod op {
    /// Connect a worker in slot `b` (dropping the one there).
    pub const CONNECT: u8 = 0;
    /// Drop slot `b`'s worker (its stream ends).
    pub const DISCONNECT: u8 = 1;
    /// Submit scene variant `b` (see `SCENES`).
    pub const SUBMIT: u8 = 2;
    /// Cancel the `b`-th job submitted.
    pub const CANCEL: u8 = 3;
    /// Let every lease but slot `b`'s expire.
    pub const EXPIRE: u8 = 4;
    /// Slot `b` sends the next `n` bytes as a prost-encoded `WorkerMessage`.
    pub const RAW: u8 = 5;
    /// Slot `b` grants `n % 10` credits.
    pub const CREDIT: u8 = 6;
    /// Slot `b` sends a heartbeat.
    pub const HEARTBEAT: u8 = 7;
    /// Slot `b` answers its `k`-th live assignment honestly, in chunks of `1 + 8c` bytes.
    pub const HONEST: u8 = 8;
    /// Slot `b` answers its `k`-th live assignment with corruption kind `c` (see `CORRUPTIONS`).
    pub const CORRUPT: u8 = 9;
    /// Slot `b` reports its `k`-th live assignment failed, with the next `n` bytes as the error.
    pub const FAIL: u8 = 10;
    /// Slot `b` drains.
    pub const DRAIN: u8 = 11;
    /// Slot `b` reports about attempt choice `c`: unknown, another worker's, or its own old one.
    pub const FOREIGN: u8 = 12;
    /// Slot `b` sends its last finished result again.
    pub const DUPLICATE: u8 = 13;
    /// How many opcodes there are.
    pub const COUNT: u8 = 14;
}

/// The scenes a script submits: small frames, ambient and lattice-Boltzmann lit, one with a mesh
/// species, and three a hub must refuse (bad TOML, too many tasks, not UTF-8).
const SCENES: usize = 8;

fn scene(variant: usize) -> Vec<u8> {
    let species = |name: &str| {
        format!("[[species]]\nname = \"{name}\"\nprocedural = {{ preset = \"red_maple\" }}\n")
    };
    let frame = |w: u32, h: u32, tile: u32, lighting: &str| {
        format!(
            "[camera]\nposition = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\nwidth = {w}\n\
             height = {h}\n\n[render]\ntile_size = {tile}\n\n[lighting]\n{lighting}\n"
        )
    };
    let lb = "model = \"lb\"\nlattice_size = 8";
    let ambient = "model = \"ambient\"";
    match variant % SCENES {
        0 => format!("{}{}", species("maple"), frame(8, 4, 4, ambient)),
        1 => format!("{}{}", species("maple"), frame(8, 4, 4, lb)),
        2 => format!("{}{}{}", species("a"), species("b"), frame(4, 4, 4, lb)),
        3 => format!("{}{}", species("maple"), frame(12, 8, 4, ambient)),
        4 => format!(
            "[[species]]\nname = \"scan\"\nmesh = \"scan.obj\"\n{}",
            frame(8, 4, 4, lb)
        ),
        5 => "[[species]]\nname = \"maple\"\n[camera\n".to_string(),
        6 => format!("{}{}", species("maple"), frame(64, 64, 1, ambient)),
        _ => return vec![0xff, 0xfe, b'[', 0x80],
    }
    .into_bytes()
}

/// The corrupted answers of [`op::CORRUPT`].
const CORRUPTIONS: usize = 6;

/// The script's bytes, read one at a time.
struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn next(&mut self) -> Option<u8> {
        let (&b, rest) = self.0.split_first()?;
        self.0 = rest;
        Some(b)
    }

    /// The next byte, or 0 past the end.
    fn byte(&mut self) -> usize {
        self.next().map_or(0, usize::from)
    }

    /// The next `n` bytes (fewer past the end).
    fn take(&mut self, n: usize) -> Vec<u8> {
        let (taken, rest) = self.0.split_at(n.min(self.0.len()));
        self.0 = rest;
        taken.to_vec()
    }
}

/// A fake worker: its uplink (the service's own message handling) and what it has seen.
struct Fake {
    id: WorkerId,
    uplink: Uplink,
    commands: mpsc::UnboundedReceiver<WorkerCommand>,
    /// Assignments neither answered nor cancelled, oldest first.
    live: Vec<Assignment>,
    /// Every attempt ever assigned to this worker.
    issued: HashSet<AttemptId>,
    /// Credits granted and assignments received, over the stream's life.
    granted: u64,
    received: u64,
    /// Set once its drain message was accepted: nothing may be assigned after it.
    draining: bool,
    /// The last result it finished, for duplicates.
    last_result: Option<(AttemptId, Vec<u8>)>,
    /// Results sent in part: the bytes and how many went up. The rest must follow at that
    /// offset.
    partial: HashMap<AttemptId, (Vec<u8>, usize)>,
}

/// What a script has seen of one job.
struct SeenJob {
    id: JobId,
    tiles_total: u32,
    /// The last status read; `None` once the hub forgot the job (only an ended one may go).
    last: Option<JobStatus>,
}

/// One script's hub and fake workers.
struct Run {
    hub: Arc<Hub>,
    slots: Vec<Option<Fake>>,
    jobs: Vec<SeenJob>,
    /// Every attempt ever assigned, and to whom.
    attempts: HashMap<AttemptId, WorkerId>,
    /// Jobs cancelled by the script; nothing of theirs may be assigned afterwards.
    cancelled: HashSet<JobId>,
    /// The expiry clock: each [`op::EXPIRE`] moves it two lease timeouts on.
    clock: Instant,
    summary: Summary,
}

/// A small hub, so that scripts reach its limits: few credits, small results, few kept jobs.
fn config() -> CoordinatorConfig {
    CoordinatorConfig {
        scheduler: SchedulerConfig {
            max_credits: 8,
            ..SchedulerConfig::default()
        },
        max_result_bytes: 64 << 10,
        keep_finished_jobs: 3,
        admission: AdmissionLimits {
            max_running_jobs_per_owner: 6,
            ..AdmissionLimits::default()
        },
        ..CoordinatorConfig::default()
    }
}

/// The encoded honest result of an assignment: zero pixels for a tile, a well-formed lighting
/// blob for a lighting solve.
fn honest_result(a: &Assignment) -> Vec<u8> {
    match &a.task {
        TaskSpec::Tile(tile) => tile_bytes(&TileImage::zeroed(*tile)),
        TaskSpec::TilePass { tile, samples } => {
            let mut sums = sylva_core::tile::TileSums::empty(*tile, samples.start);
            sums.samples = samples.clone();
            prost::Message::encode_to_vec(&sylva_proto::convert::sums_to_proto(&sums))
        }
        TaskSpec::Lighting { .. } => sylva_core::hostile::lb_blob(2, Precision::F16, &[1, 5]),
    }
}

fn tile_bytes(image: &TileImage) -> Vec<u8> {
    sylva_proto::convert::pixels_to_proto(image).encode_to_vec()
}

/// `bytes` as result chunks of at most `chunk` bytes for attempt `attempt`.
fn chunks(attempt: AttemptId, bytes: &[u8], chunk: usize) -> Vec<v1::WorkerMessage> {
    chunks_from(attempt, bytes, 0, chunk)
}

/// The chunks of `bytes[start..]`, for a result whose first `start` bytes went up already.
fn chunks_from(
    attempt: AttemptId,
    bytes: &[u8],
    start: usize,
    chunk: usize,
) -> Vec<v1::WorkerMessage> {
    let total = bytes.len() as u64;
    let rest = &bytes[start.min(bytes.len())..];
    let pieces: Vec<&[u8]> = if rest.is_empty() {
        vec![&[]]
    } else {
        rest.chunks(chunk.max(1)).collect()
    };
    let mut offset = start as u64;
    pieces
        .into_iter()
        .map(|data| {
            let msg = message(Kind::Result(v1::ResultChunk {
                task_id: attempt,
                offset_bytes: offset,
                data: data.to_vec(),
                total_size_bytes: total,
            }));
            offset += data.len() as u64;
            msg
        })
        .collect()
}

fn message(kind: Kind) -> v1::WorkerMessage {
    v1::WorkerMessage { kind: Some(kind) }
}

/// A failure report of every kind (and one unknown to the protocol), chosen by the error's
/// length so that scripts exercise them all.
fn failed(attempt: AttemptId, error: String) -> v1::WorkerMessage {
    let (kind, species_index) = ((error.len() % 6) as i32, (error.len() % 3) as u32);
    message(Kind::Failed(v1::TaskFailed {
        task_id: attempt,
        error,
        kind,
        species_index,
    }))
}

/// What delivering a message did.
#[derive(Debug, PartialEq, Eq)]
enum Delivery {
    /// Handled; the stream goes on.
    Handled,
    /// The hub refused it as a protocol violation; the stream ended.
    ProtocolError,
    /// The worker was no longer connected afterwards (its stream ended).
    Gone,
    /// The slot is empty.
    NoWorker,
}

impl Run {
    fn new() -> Self {
        Self {
            hub: Hub::new(config()).expect("a coordinator with a temporary data folder starts"),
            slots: (0..SLOTS).map(|_| None).collect(),
            jobs: Vec::new(),
            attempts: HashMap::new(),
            cancelled: HashSet::new(),
            clock: Instant::now(),
            summary: Summary::default(),
        }
    }

    fn step(&mut self, op: u8, bytes: &mut Bytes<'_>) -> Result<(), String> {
        let slot = bytes.byte() % SLOTS;
        match op % op::COUNT {
            op::CONNECT => {
                self.disconnect(slot);
                self.connect(slot, &format!("w{}", bytes.byte()));
            }
            op::DISCONNECT => self.disconnect(slot),
            op::SUBMIT => self.submit(slot + SLOTS * bytes.byte())?,
            op::CANCEL => {
                if !self.jobs.is_empty() {
                    let id = self.jobs[(slot + SLOTS * bytes.byte()) % self.jobs.len()].id;
                    self.cancel(id)?;
                }
            }
            op::EXPIRE => self.expire(slot),
            op::RAW => {
                let len = bytes.byte();
                let raw = bytes.take(len);
                match v1::WorkerMessage::decode(raw.as_slice()) {
                    Ok(msg) => {
                        let credit = match &msg.kind {
                            Some(Kind::Credit(c)) => u64::from(c.tasks),
                            _ => 0,
                        };
                        if self.deliver(slot, msg) == Delivery::Handled {
                            if let Some(f) = self.slots[slot].as_mut() {
                                f.granted += credit;
                            }
                        }
                    }
                    // What the gRPC edge does with bytes that do not decode: the stream breaks.
                    Err(_) => self.disconnect(slot),
                }
            }
            op::CREDIT => {
                let n = (bytes.byte() % 10) as u32;
                let msg = message(Kind::Credit(v1::Credit { tasks: n }));
                if self.deliver(slot, msg) == Delivery::Handled {
                    if let Some(f) = self.slots[slot].as_mut() {
                        f.granted += u64::from(n);
                    }
                }
            }
            op::HEARTBEAT => {
                self.deliver(slot, message(Kind::Heartbeat(v1::Heartbeat {})));
            }
            op::HONEST => {
                let (k, chunk) = (bytes.byte(), 1 + 8 * bytes.byte());
                self.honest(slot, k, chunk)?;
            }
            op::CORRUPT => {
                let (k, kind, noise) = (bytes.byte(), bytes.byte(), bytes.byte());
                self.corrupt(slot, k, kind, noise)?;
            }
            op::FAIL => {
                let k = bytes.byte();
                let n = bytes.byte();
                let error = String::from_utf8_lossy(&bytes.take(n)).into_owned();
                self.fail(slot, k, error)?;
            }
            op::DRAIN => {
                if self.deliver(slot, message(Kind::Drain(v1::Drain {}))) == Delivery::Handled {
                    if let Some(f) = self.slots[slot].as_mut() {
                        f.draining = true;
                    }
                }
            }
            op::FOREIGN => {
                let choice = bytes.byte();
                self.foreign(slot, choice)?;
            }
            _ => self.duplicate(slot)?,
        }
        Ok(())
    }

    fn connect(&mut self, slot: usize, name: &str) {
        let (downlink, commands) = mpsc::unbounded_channel();
        let hello = WorkerHello {
            name: name.to_string(),
            capabilities: Capabilities {
                backend: "cpu".into(),
                ..Capabilities::default()
            },
            // The same name, the same key: a worker that comes back keeps its blocklists.
            key: name.to_string(),
        };
        let id = self.hub.connect_worker(hello, downlink);
        self.slots[slot] = Some(Fake {
            id,
            uplink: Uplink::new(Arc::clone(&self.hub), id),
            commands,
            live: Vec::new(),
            issued: HashSet::new(),
            granted: 0,
            received: 0,
            draining: false,
            last_result: None,
            partial: HashMap::new(),
        });
    }

    /// Ends slot `slot`'s stream, as the service does when a stream ends for any reason. Its
    /// last assignments still count as issued.
    fn disconnect(&mut self, slot: usize) {
        if let Some(mut f) = self.slots[slot].take() {
            while let Ok(command) = f.commands.try_recv() {
                if let WorkerCommand::Assign(a) = command {
                    self.attempts.insert(a.attempt, f.id);
                }
            }
            self.hub.disconnect_worker(f.id);
        }
    }

    fn submit(&mut self, variant: usize) -> Result<(), String> {
        let blobs = self.hub.blobs();
        let scene = blobs
            .insert(&scene(variant))
            .map_err(|e| format!("the blob store refused a small scene: {e}"))?;
        let mut assets = Vec::new();
        if variant % SCENES == 4 {
            let digest = blobs
                .insert(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
                .map_err(|e| format!("the blob store refused a small mesh: {e}"))?;
            assets.push(crate::domain::Asset {
                path: "scan.obj".into(),
                digest,
            });
        }
        let spec = JobSpec {
            name: format!("scene {}", variant % SCENES),
            owner: String::new(),
            scene,
            assets,
            progressive: false,
        };
        match self.hub.submit(spec) {
            Ok(job) => {
                if variant % SCENES >= 5 {
                    return Err(format!(
                        "scene variant {} should be refused",
                        variant % SCENES
                    ));
                }
                self.summary.jobs += 1;
                self.jobs.push(SeenJob {
                    id: job.job,
                    tiles_total: job.tiles_total,
                    last: None,
                });
                Ok(())
            }
            Err(e) if e.to_string().trim().is_empty() => {
                Err("a submission was refused without a message".into())
            }
            Err(CoordinatorError::TooLarge(m)) if m.contains("jobs of") => Ok(()),
            Err(e) if variant % SCENES < 5 => Err(format!(
                "valid scene variant {} refused: {e}",
                variant % SCENES
            )),
            Err(_) => Ok(()),
        }
    }

    fn cancel(&mut self, id: JobId) -> Result<(), String> {
        match self.hub.cancel(id) {
            Ok(status) => {
                if status.state == JobState::Running {
                    return Err(format!("job {id} still runs after its cancel"));
                }
                self.cancelled.insert(id);
                Ok(())
            }
            // A forgotten (ended) job.
            Err(CoordinatorError::UnknownJob(_)) => Ok(()),
            Err(e) => Err(format!("cancelling job {id}: {e}")),
        }
    }

    fn expire(&mut self, survivor: usize) {
        self.clock += self.hub.config().scheduler.lease_timeout * 2;
        if let Some(f) = &self.slots[survivor] {
            self.hub.lock().sched.heartbeat(f.id, self.clock);
        }
        self.hub.expire(self.clock);
    }

    /// Hands `msg` to slot `slot`'s uplink, as the service's stream loop does.
    fn deliver(&mut self, slot: usize, msg: v1::WorkerMessage) -> Delivery {
        let Some(f) = self.slots[slot].as_mut() else {
            return Delivery::NoWorker;
        };
        match f.uplink.handle(msg) {
            Ok(()) if self.hub.is_connected(f.id) => Delivery::Handled,
            Ok(()) => {
                self.disconnect(slot);
                Delivery::Gone
            }
            Err(_) => {
                self.summary.protocol_errors += 1;
                self.disconnect(slot);
                Delivery::ProtocolError
            }
        }
    }

    /// Sends every message; returns how the last went (stops at the first that is not handled).
    fn deliver_all(&mut self, slot: usize, msgs: Vec<v1::WorkerMessage>) -> Delivery {
        let mut last = Delivery::NoWorker;
        for msg in msgs {
            last = self.deliver(slot, msg);
            if last != Delivery::Handled {
                break;
            }
        }
        last
    }

    /// Takes slot `slot`'s `k`-th live assignment (modulo how many it has).
    fn take_live(&mut self, slot: usize, k: usize) -> Option<Assignment> {
        let f = self.slots[slot].as_mut()?;
        if f.live.is_empty() {
            return None;
        }
        let k = k % f.live.len();
        Some(f.live.remove(k))
    }

    /// Tasks done (tiles and lighting solves) and failed attempts of job `id`, if known.
    fn counters(&self, id: JobId) -> Option<(u32, u32)> {
        let s = self.hub.job_status(id).ok()?;
        Some((
            s.progress.tiles_done + s.progress.lighting_done,
            s.progress.failed_attempts,
        ))
    }

    fn honest(&mut self, slot: usize, k: usize, chunk: usize) -> Result<(), String> {
        let Some(a) = self.take_live(slot, k) else {
            return Ok(());
        };
        let sent = self.slots[slot]
            .as_mut()
            .and_then(|f| f.partial.remove(&a.attempt));
        let (result, start) = sent.unwrap_or_else(|| (honest_result(&a), 0));
        let before = self.counters(a.job);
        let outcome = self.deliver_all(slot, chunks_from(a.attempt, &result, start, chunk));
        if outcome == Delivery::ProtocolError {
            return Err(format!(
                "an honest result of attempt {} in chunks of {chunk} bytes was a protocol error",
                a.attempt
            ));
        }
        // A live attempt is leased: its honest result counts once.
        let after = self.counters(a.job);
        match (before, after) {
            (Some((done, _)), Some((done_after, _))) if done_after != done + 1 => {
                return Err(format!(
                    "job {}: an honest result of live attempt {} took the tasks done from \
                     {done} to {done_after}",
                    a.job, a.attempt
                ))
            }
            _ => {}
        }
        self.summary.reports += 1;
        if let Some(f) = self.slots[slot].as_mut() {
            f.last_result = Some((a.attempt, result));
        }
        Ok(())
    }

    fn corrupt(&mut self, slot: usize, k: usize, kind: usize, noise: usize) -> Result<(), String> {
        let Some(a) = self.take_live(slot, k) else {
            return Ok(());
        };
        // Anything but its continuation breaks a result sent in part: no expectation then.
        let continues = self.slots[slot]
            .as_mut()
            .and_then(|f| f.partial.remove(&a.attempt))
            .is_some();
        let mut result = honest_result(&a);
        let (msgs, expect) = match kind % CORRUPTIONS {
            // Flipped bytes: a malformed result is a failed attempt, never a protocol error.
            0 => {
                let at = noise % result.len().max(1);
                if let Some(b) = result.get_mut(at) {
                    *b ^= 0x5a;
                }
                result.truncate(result.len().saturating_sub(noise % 3));
                (chunks(a.attempt, &result, 1 + noise * 4), Some(false))
            }
            // Pixels for another tile, or pixels for a lighting task.
            1 => {
                // Every tile a script's scenes have is 4 × 4.
                let other = Tile {
                    x0: noise as u32,
                    y0: 0,
                    width: 5,
                    height: 4,
                };
                let bytes = tile_bytes(&TileImage::zeroed(other));
                (chunks(a.attempt, &bytes, 4096), Some(false))
            }
            // NaN or negative radiance.
            2 => {
                let bytes = match &a.task {
                    TaskSpec::Tile(tile) => {
                        let mut image = TileImage::zeroed(*tile);
                        let bad = if noise.is_multiple_of(2) {
                            f32::NAN
                        } else {
                            -1.0
                        };
                        let at = noise % image.combined.len();
                        image.combined[at][noise % 3] = bad;
                        tile_bytes(&image)
                    }
                    // Scripts submit no progressive jobs; an honest result stands in.
                    TaskSpec::TilePass { .. } => honest_result(&a),
                    TaskSpec::Lighting { .. } => {
                        // A NaN among the last field's values, behind a valid checksum.
                        let mut blob = sylva_core::hostile::lb_blob(2, Precision::F32, &[1]);
                        let at = blob.len() - 32 - 4 * (1 + noise % 8);
                        blob[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
                        sylva_core::hostile::reseal_lb_blob(&blob)
                    }
                };
                (chunks(a.attempt, &bytes, 512), Some(false))
            }
            // Only the first chunk of several: the result stays unfinished, the attempt leased.
            3 => {
                let chunk = 1 + noise;
                let mut msgs = chunks(a.attempt, &result, chunk);
                msgs.truncate(1);
                if let Some(f) = self.slots[slot].as_mut().filter(|_| !continues) {
                    f.live.push(a.clone());
                    f.partial.insert(a.attempt, (result, chunk));
                }
                (msgs, None)
            }
            // A chunk at the wrong offset.
            4 => {
                let mut msgs = chunks(a.attempt, &result, 64);
                if let Some(Kind::Result(c)) = msgs.first_mut().and_then(|m| m.kind.as_mut()) {
                    c.offset_bytes = 1 + noise as u64;
                }
                (msgs, Some(true))
            }
            // A declared size above the coordinator's result limit.
            _ => {
                let mut msgs = chunks(a.attempt, &result, 64);
                msgs.truncate(1);
                if let Some(Kind::Result(c)) = msgs.first_mut().and_then(|m| m.kind.as_mut()) {
                    c.total_size_bytes = u64::MAX >> (noise % 40);
                }
                (msgs, Some(true))
            }
        };
        let expect = expect.filter(|_| !continues);
        let before = self.counters(a.job);
        let outcome = self.deliver_all(slot, msgs);
        match expect {
            Some(true) if outcome != Delivery::ProtocolError => {
                return Err(format!(
                    "corruption {} of attempt {} was not a protocol error: {outcome:?}",
                    kind % CORRUPTIONS,
                    a.attempt
                ))
            }
            Some(false) if outcome == Delivery::ProtocolError => {
                return Err(format!(
                    "corruption {} of attempt {} was a protocol error instead of a failed \
                     attempt",
                    kind % CORRUPTIONS,
                    a.attempt
                ))
            }
            _ => {}
        }
        if expect == Some(false) && outcome == Delivery::Handled {
            // A result that is not the assigned one fails the attempt (or the job), never counts.
            if let (Some((done, fails)), Some((done_after, fails_after))) =
                (before, self.counters(a.job))
            {
                let bad_bytes_passed = kind.is_multiple_of(CORRUPTIONS) && done_after == done + 1;
                if !(bad_bytes_passed || (done_after == done && fails_after == fails + 1)) {
                    return Err(format!(
                        "corruption {} of attempt {}: tasks done {done} → {done_after}, failed \
                         attempts {fails} → {fails_after}",
                        kind % CORRUPTIONS,
                        a.attempt
                    ));
                }
            }
            self.summary.reports += 1;
        }
        Ok(())
    }

    fn fail(&mut self, slot: usize, k: usize, error: String) -> Result<(), String> {
        let Some(a) = self.take_live(slot, k) else {
            return Ok(());
        };
        if let Some(f) = self.slots[slot].as_mut() {
            f.partial.remove(&a.attempt);
        }
        let before = self.counters(a.job);
        let outcome = self.deliver(slot, failed(a.attempt, error));
        if outcome == Delivery::ProtocolError {
            return Err(format!(
                "a failure report of live attempt {} was a protocol error",
                a.attempt
            ));
        }
        if let (Some((_, fails)), Some((_, fails_after))) = (before, self.counters(a.job)) {
            if fails_after != fails + 1 {
                return Err(format!(
                    "job {}: a failure of live attempt {} took failed attempts from {fails} to \
                     {fails_after}",
                    a.job, a.attempt
                ));
            }
        }
        self.summary.reports += 1;
        Ok(())
    }

    fn foreign(&mut self, slot: usize, choice: usize) -> Result<(), String> {
        let Some(me) = self.slots[slot].as_ref().map(|f| f.id) else {
            return Ok(());
        };
        let newest = self.attempts.keys().copied().max().unwrap_or(0);
        let others: Vec<AttemptId> = {
            let mut v: Vec<AttemptId> = self
                .attempts
                .iter()
                .filter(|(_, &w)| w != me)
                .map(|(&a, _)| a)
                .collect();
            v.sort_unstable();
            v
        };
        let mine: Vec<AttemptId> = {
            let mut v: Vec<AttemptId> = self
                .attempts
                .iter()
                .filter(|(_, &w)| w == me)
                .map(|(&a, _)| a)
                .collect();
            v.sort_unstable();
            v
        };
        let attempt = match choice % 6 {
            0 => 0,
            1 => u64::MAX,
            2 => newest + 1 + (choice / 6) as u64,
            3 if !others.is_empty() => others[choice % others.len()],
            4 if !mine.is_empty() => mine[choice % mine.len()],
            _ => newest.max(1),
        };
        let live_here = self.slots[slot]
            .as_ref()
            .is_some_and(|f| f.live.iter().any(|a| a.attempt == attempt));
        if live_here {
            // Its own live attempt is no foreign report; leave it to the other steps.
            return Ok(());
        }
        let msg = if choice.is_multiple_of(2) {
            failed(attempt, "not mine".into())
        } else {
            chunks(attempt, b"\x0a\x00", 16).remove(0)
        };
        let outcome = self.deliver(slot, msg);
        let owner = self.attempts.get(&attempt).copied();
        match owner {
            None if outcome != Delivery::ProtocolError => Err(format!(
                "a report about attempt {attempt}, never issued, was not a protocol error: \
                 {outcome:?}"
            )),
            Some(w) if w == me && outcome == Delivery::ProtocolError => Err(format!(
                "a report about its own answered attempt {attempt} was a protocol error"
            )),
            _ => Ok(()),
        }
    }

    fn duplicate(&mut self, slot: usize) -> Result<(), String> {
        let Some((attempt, bytes)) = self.slots[slot]
            .as_ref()
            .and_then(|f| f.last_result.clone())
        else {
            return Ok(());
        };
        let totals: Vec<Option<(u32, u32)>> =
            self.jobs.iter().map(|j| self.counters(j.id)).collect();
        let outcome = self.deliver_all(slot, chunks(attempt, &bytes, 1 << 12));
        if outcome == Delivery::ProtocolError {
            return Err(format!(
                "a repeated result of attempt {attempt} was a protocol error"
            ));
        }
        let after: Vec<Option<(u32, u32)>> =
            self.jobs.iter().map(|j| self.counters(j.id)).collect();
        for ((job, b), a) in self.jobs.iter().zip(&totals).zip(&after) {
            if let (Some((done, _)), Some((done_after, _))) = (b, a) {
                if done_after != done {
                    return Err(format!(
                        "a repeated result of attempt {attempt} changed job {}'s tasks done from \
                         {done} to {done_after}",
                        job.id
                    ));
                }
            }
        }
        Ok(())
    }

    /// Reads every command sent to the fake workers and checks what a worker may see.
    fn pump(&mut self) -> Result<(), String> {
        let mut closed = Vec::new();
        for (slot, fake) in self.slots.iter_mut().enumerate() {
            let Some(f) = fake.as_mut() else { continue };
            while let Ok(command) = f.commands.try_recv() {
                match command {
                    WorkerCommand::Assign(a) => {
                        self.summary.assignments += 1;
                        f.received += 1;
                        if f.received > f.granted {
                            return Err(format!(
                                "worker {} received {} assignments for {} credits",
                                f.id, f.received, f.granted
                            ));
                        }
                        if f.draining {
                            return Err(format!("draining worker {} was assigned a task", f.id));
                        }
                        if self.cancelled.contains(&a.job) {
                            return Err(format!("cancelled job {} was assigned a task", a.job));
                        }
                        if let Some(w) = self.attempts.insert(a.attempt, f.id) {
                            return Err(format!(
                                "attempt {} was issued twice (to {w} and {})",
                                a.attempt, f.id
                            ));
                        }
                        f.issued.insert(a.attempt);
                        f.live.push(a);
                    }
                    WorkerCommand::Cancel(attempts) => {
                        if let Some(a) = attempts.iter().find(|a| !f.issued.contains(a)) {
                            return Err(format!(
                                "worker {} was told to cancel attempt {a}, never its own",
                                f.id
                            ));
                        }
                        f.live.retain(|a| !attempts.contains(&a.attempt));
                        f.partial.retain(|a, _| !attempts.contains(a));
                    }
                    WorkerCommand::Ack(attempts) => {
                        if let Some(a) = attempts.iter().find(|a| !f.issued.contains(a)) {
                            return Err(format!(
                                "worker {} was sent an acknowledgement of attempt {a}, never its \
                                 own",
                                f.id
                            ));
                        }
                        self.summary.acknowledged += attempts.len();
                    }
                    WorkerCommand::Close(_) => closed.push(slot),
                }
            }
        }
        for slot in closed {
            self.disconnect(slot);
        }
        Ok(())
    }

    /// The hub's books and every job's history.
    fn check(&mut self) -> Result<(), String> {
        ledger_invariants(&self.hub)?;
        for job in &mut self.jobs {
            let now = match self.hub.job_status(job.id) {
                Ok(s) => Some(s),
                Err(CoordinatorError::UnknownJob(_)) => None,
                Err(e) => return Err(format!("job {}: {e}", job.id)),
            };
            match (&job.last, &now) {
                (Some(last), None) if !last.state.ended() => {
                    return Err(format!(
                        "job {} was forgotten while {:?}",
                        job.id, last.state
                    ))
                }
                (Some(last), Some(now)) => {
                    if last.state.ended() && now.state != last.state {
                        return Err(format!(
                            "job {} ended {:?}, then became {:?}",
                            job.id, last.state, now.state
                        ));
                    }
                    let (p, q) = (&last.progress, &now.progress);
                    if q.tiles_done < p.tiles_done
                        || q.lighting_done < p.lighting_done
                        || q.failed_attempts < p.failed_attempts
                    {
                        return Err(format!(
                            "job {}'s counters went back: {p:?} → {q:?}",
                            job.id
                        ));
                    }
                    if q.tiles_total != job.tiles_total {
                        return Err(format!("job {}'s tile total changed", job.id));
                    }
                }
                _ => {}
            }
            if now.is_some() {
                job.last = now;
            }
        }
        Ok(())
    }

    /// Drops the script's workers; an honest worker finishes what is left; every job must end.
    fn finish(&mut self) -> Result<(), String> {
        for slot in 0..SLOTS {
            self.disconnect(slot);
        }
        self.connect(0, "honest");
        for _ in 0..256 {
            let credit = message(Kind::Credit(v1::Credit { tasks: 8 }));
            if self.deliver(0, credit) != Delivery::Handled {
                return Err("the honest worker's credit was refused".into());
            }
            if let Some(f) = self.slots[0].as_mut() {
                f.granted += 8;
            }
            self.pump()?;
            let live = self.slots[0].as_ref().map_or(0, |f| f.live.len());
            if live == 0 {
                break;
            }
            for _ in 0..live {
                self.honest(0, 0, 1 << 12)?;
                self.pump()?;
            }
            self.check()?;
        }
        // Finished jobs encode their outputs on a blocking thread: wait for them.
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let statuses: Vec<JobStatus> = self
                .jobs
                .iter()
                .filter_map(|j| self.hub.job_status(j.id).ok())
                .collect();
            if statuses.iter().all(|s| s.state != JobState::Finalizing) {
                break;
            }
            if Instant::now() > deadline {
                return Err("a job did not finish encoding its outputs within 60 s".into());
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.check()?;
        for job in &self.jobs {
            match self.hub.job_status(job.id) {
                Ok(s) => match s.state {
                    JobState::Succeeded => self.summary.succeeded += 1,
                    JobState::Failed(_) => self.summary.failed += 1,
                    JobState::Cancelled => self.summary.cancelled += 1,
                    other => {
                        return Err(format!(
                            "job {} is still {other:?} after an honest worker ran out of work: \
                             {:?}",
                            job.id, s.progress
                        ))
                    }
                },
                Err(CoordinatorError::UnknownJob(_)) => {}
                Err(e) => return Err(format!("job {}: {e}", job.id)),
            }
        }
        self.disconnect(0);
        let ledger = self.hub.lock();
        if !ledger.sched.worker_ids().is_empty() {
            return Err("workers are left in the scheduler after every stream ended".into());
        }
        Ok(())
    }
}

/// The hub's books balance: the scheduler's own invariants, the same workers in the scheduler
/// and the registry, every scheduled job in the store, each job's state matching its scheduler
/// phase, and its counters matching the scheduler's and within their totals.
pub(crate) fn ledger_invariants(hub: &Hub) -> Result<(), String> {
    let ledger = hub.lock();
    ledger.sched.check_invariants()?;
    let registered: Vec<WorkerId> = ledger
        .workers
        .statuses(&ledger.sched, |_, _| None)
        .iter()
        .map(|w| w.worker)
        .collect();
    if registered != ledger.sched.worker_ids() {
        return Err(format!(
            "registry workers {registered:?}, scheduler workers {:?}",
            ledger.sched.worker_ids()
        ));
    }
    let store: BTreeMap<JobId, JobStatus> = ledger
        .jobs
        .newest_first()
        .map(|(id, j)| (id, j.status(id)))
        .collect();
    if let Some(id) = ledger
        .sched
        .job_ids()
        .into_iter()
        .find(|id| !store.contains_key(id))
    {
        return Err(format!(
            "the scheduler tracks job {id}, which the store forgot"
        ));
    }
    for (&id, s) in &store {
        let phase = ledger.sched.job_phase(id);
        let agree = matches!(
            (&s.state, phase),
            (JobState::Running, Some(JobPhase::Running))
                | (JobState::Finalizing, Some(JobPhase::AllTasksDone))
                | (JobState::Succeeded, None)
                | (JobState::Failed(_), None | Some(JobPhase::Failed(_)))
                | (JobState::Cancelled, None)
        );
        if !agree {
            return Err(format!(
                "job {id} is {:?} in the store but {phase:?} in the scheduler",
                s.state
            ));
        }
        let p = &s.progress;
        if p.tiles_done > p.tiles_total || p.lighting_done > p.lighting_total {
            return Err(format!("job {id}'s counters exceed their totals: {p:?}"));
        }
        if let Some((done, total)) = ledger.sched.job_counts(id) {
            let tasks = (p.tiles_total + p.lighting_total) as usize;
            let finished = (p.tiles_done + p.lighting_done) as usize;
            if total != tasks || done != finished {
                return Err(format!(
                    "job {id}: the scheduler has {done} of {total} tasks done, the store \
                     {finished} of {tasks}"
                ));
            }
        }
        if s.state == JobState::Succeeded
            && (p.tiles_done != p.tiles_total || p.lighting_done != p.lighting_total)
        {
            return Err(format!("job {id} succeeded with {p:?}"));
        }
    }
    Ok(())
}

/// Builds scripts for [`worker_messages`] step by step (the seeds and the tests' scripts).
#[derive(Clone, Debug, Default)]
pub struct Script(Vec<u8>);

impl Script {
    /// An empty script.
    pub fn new() -> Self {
        Self::default()
    }

    /// The script's bytes.
    pub fn bytes(&self) -> Vec<u8> {
        self.0.clone()
    }

    fn push(mut self, op: u8, args: &[u8]) -> Self {
        self.0.push(op);
        self.0.extend_from_slice(args);
        self
    }

    /// Connects a worker in `slot`.
    pub fn connect(self, slot: u8) -> Self {
        self.push(op::CONNECT, &[slot, slot])
    }

    /// Drops `slot`'s worker.
    pub fn disconnect(self, slot: u8) -> Self {
        self.push(op::DISCONNECT, &[slot])
    }

    /// Submits scene `variant` (0 ambient 8×4, 1 LB-lit 8×4, 2 two LB species, 3 ambient 12×8,
    /// 4 an LB-lit mesh species; 5, 6 and 7 are refused).
    pub fn submit(self, variant: u8) -> Self {
        let v = variant % SCENES as u8;
        self.push(op::SUBMIT, &[v % SLOTS as u8, v / SLOTS as u8])
    }

    /// Cancels the `job`-th job submitted.
    pub fn cancel(self, job: u8) -> Self {
        self.push(op::CANCEL, &[job % SLOTS as u8, job / SLOTS as u8])
    }

    /// Lets every lease but `survivor`'s expire.
    pub fn expire(self, survivor: u8) -> Self {
        self.push(op::EXPIRE, &[survivor])
    }

    /// `slot` sends `msg`, prost-encoded (at most 255 bytes).
    pub fn raw(self, slot: u8, msg: &v1::WorkerMessage) -> Self {
        self.raw_bytes(slot, &msg.encode_to_vec())
    }

    /// `slot` sends `bytes` as they are (at most 255), whether or not they decode.
    pub fn raw_bytes(self, slot: u8, bytes: &[u8]) -> Self {
        let len = u8::try_from(bytes.len()).unwrap_or(u8::MAX);
        let mut args = vec![slot, len];
        args.extend_from_slice(&bytes[..usize::from(len)]);
        self.push(op::RAW, &args)
    }

    /// `slot` grants `n` (< 10) credits.
    pub fn credit(self, slot: u8, n: u8) -> Self {
        self.push(op::CREDIT, &[slot, n])
    }

    /// `slot` sends a heartbeat.
    pub fn heartbeat(self, slot: u8) -> Self {
        self.push(op::HEARTBEAT, &[slot])
    }

    /// `slot` answers its `k`-th live assignment honestly in chunks of `1 + 8 chunk` bytes.
    pub fn honest(self, slot: u8, k: u8, chunk: u8) -> Self {
        self.push(op::HONEST, &[slot, k, chunk])
    }

    /// `slot` answers its `k`-th live assignment with corruption `kind` (0 flipped bytes, 1
    /// another tile, 2 NaN or negative values, 3 only the first chunk, 4 a wrong offset, 5 an
    /// oversized total).
    pub fn corrupt(self, slot: u8, k: u8, kind: u8, noise: u8) -> Self {
        self.push(op::CORRUPT, &[slot, k, kind, noise])
    }

    /// `slot` reports its `k`-th live assignment failed with `error`.
    pub fn fail(self, slot: u8, k: u8, error: &str) -> Self {
        let len = u8::try_from(error.len()).unwrap_or(u8::MAX);
        let mut args = vec![slot, k, len];
        args.extend_from_slice(&error.as_bytes()[..usize::from(len)]);
        self.push(op::FAIL, &args)
    }

    /// `slot` drains.
    pub fn drain(self, slot: u8) -> Self {
        self.push(op::DRAIN, &[slot])
    }

    /// `slot` reports about attempt choice `choice` (0 attempt 0, 1 `u64::MAX`, 2 one never
    /// issued, 3 another worker's, 4 its own answered one).
    pub fn foreign(self, slot: u8, choice: u8) -> Self {
        self.push(op::FOREIGN, &[slot, choice])
    }

    /// `slot` sends its last finished result again.
    pub fn duplicate(self, slot: u8) -> Self {
        self.push(op::DUPLICATE, &[slot])
    }
}

/// Scripts that reach every ending: the seeds of the `worker_messages` fuzz target and of the
/// property tests' mutations.
pub fn seed_scripts() -> Vec<Vec<u8>> {
    let honest = Script::new()
        .submit(0)
        .connect(0)
        .credit(0, 2)
        .honest(0, 0, 3)
        .heartbeat(0)
        .honest(0, 0, 200);
    let lb_with_retries = Script::new()
        .connect(0)
        .connect(1)
        .submit(1)
        .credit(0, 4)
        .corrupt(0, 0, 0, 17)
        .credit(1, 4)
        .honest(1, 0, 20)
        .corrupt(1, 0, 2, 3)
        .honest(1, 0, 255)
        .duplicate(1)
        .credit(0, 3)
        .honest(0, 0, 9);
    let failing = Script::new()
        .connect(0)
        .connect(1)
        .connect(2)
        .submit(0)
        .credit(0, 1)
        .fail(0, 0, "out of memory")
        .credit(1, 1)
        .fail(1, 0, "out of memory")
        .credit(2, 1)
        .fail(2, 0, "device lost");
    let cancelled = Script::new()
        .submit(3)
        .connect(0)
        .credit(0, 5)
        .honest(0, 0, 1)
        .cancel(0)
        .foreign(0, 4)
        .duplicate(0)
        .submit(2)
        .credit(0, 2);
    let hostile = Script::new()
        .connect(0)
        .connect(1)
        .submit(4)
        .submit(5)
        .submit(6)
        .submit(7)
        .credit(1, 2)
        .corrupt(1, 0, 3, 5)
        .drain(1)
        .credit(1, 9)
        .foreign(0, 0)
        .connect(0)
        .foreign(0, 3)
        .connect(2)
        .credit(2, 3)
        .expire(2)
        .corrupt(2, 0, 4, 1)
        .connect(3)
        .credit(3, 1)
        .corrupt(3, 0, 5, 0)
        .connect(3)
        .raw(3, &message(Kind::Credit(v1::Credit { tasks: u32::MAX })))
        .raw(3, &message(Kind::Hello(v1::Hello::default())))
        .connect(3)
        .raw(3, &v1::WorkerMessage { kind: None });
    [honest, lb_with_retries, failing, cancelled, hostile]
        .iter()
        .map(Script::bytes)
        .collect()
}
