//! Property tests of the hub against hostile workers: random and mutated scripts of worker
//! messages interleaved with job submissions, cancels and lease expiry, run by
//! [`crate::hostile::worker_messages`] (which the `worker_messages` fuzz target runs too). Each
//! script checks the hub's books and what workers observe after every step, and that every job
//! ends once an honest worker finishes the work. The runs are seeded: every run tries the same
//! scripts (`SYLVA_HOSTILE_SCALE=k` runs k times as many, `SYLVA_HOSTILE_SEED=s` others).
//!
//! The checked-in seed corpus of the fuzz target (`fuzz/seeds/worker_messages/`) is
//! [`hostile::seed_scripts`]; regenerate it with
//! `SYLVA_UPDATE_SNAPSHOTS=1 cargo test -p sylva-coordinator fuzz_tests`.

#![allow(clippy::unwrap_used)]

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use prost::Message as _;
use sylva_core::hostile::Mutator;
use sylva_core::tile::Tile;
use sylva_proto::v1;
use tokio::sync::mpsc;

use super::*;
use crate::domain::{Capabilities, TaskSpec, WorkerCommand};
use crate::hostile::{self, op, worker_messages, Script, Summary};
use crate::service::Uplink;

/// Runs one script; panics naming it on a broken invariant or a panic in the coordinator.
fn run(what: &str, script: &[u8]) -> Summary {
    match catch_unwind(AssertUnwindSafe(|| worker_messages(script))) {
        Ok(Ok(summary)) => summary,
        Ok(Err(e)) => panic!("{what}: {e}\nscript: {script:?}"),
        Err(_) => panic!("{what}: the coordinator panicked (message above)\nscript: {script:?}"),
    }
}

fn add(total: &mut Summary, s: &Summary) {
    total.steps += s.steps;
    total.jobs += s.jobs;
    total.assignments += s.assignments;
    total.reports += s.reports;
    total.protocol_errors += s.protocol_errors;
    total.succeeded += s.succeeded;
    total.failed += s.failed;
    total.cancelled += s.cancelled;
}

/// Scripts that reached every kind of outcome, so the runs are not vacuous.
fn assert_reaches_everything(what: &str, total: &Summary) {
    let reached = total.succeeded > 0
        && total.failed > 0
        && total.cancelled > 0
        && total.protocol_errors > 0
        && total.reports > 0
        && total.assignments > total.jobs;
    assert!(reached, "{what} did not reach every outcome: {total:?}");
}

fn scaled(cases: usize, seed: u64) -> (usize, u64) {
    let var = |name: &str| std::env::var(name).ok().and_then(|v| v.parse::<u64>().ok());
    let scale = var("SYLVA_HOSTILE_SCALE").unwrap_or(1) as usize;
    let offset = var("SYLVA_HOSTILE_SEED").unwrap_or(0);
    (
        cases * scale,
        seed ^ offset.wrapping_mul(0x9E37_79B9_7F4A_7C15),
    )
}

/// A random wire message: credits (huge ones too), heartbeats, drains, hellos, empty messages,
/// failures and result chunks for small and absurd attempt ids, offsets and sizes.
fn random_message(m: &mut Mutator) -> v1::WorkerMessage {
    use v1::worker_message::Kind;
    let id = |m: &mut Mutator| match m.below(4) {
        0 => m.next_u64(),
        _ => m.below(24) as u64,
    };
    let kind = match m.below(8) {
        0 => Some(Kind::Credit(v1::Credit {
            tasks: if m.one_in(3) {
                u32::MAX
            } else {
                m.below(12) as u32
            },
        })),
        1 => Some(Kind::Heartbeat(v1::Heartbeat {})),
        2 => Some(Kind::Drain(v1::Drain {})),
        3 => Some(Kind::Hello(v1::Hello::default())),
        4 => None,
        5 => {
            let len = m.below(40);
            Some(Kind::Failed(v1::TaskFailed {
                task_id: id(m),
                error: String::from_utf8_lossy(&m.bytes(len)).into_owned(),
                kind: m.below(6) as i32,
                species_index: m.below(3) as u32,
            }))
        }
        _ => {
            let len = m.below(64);
            let data = m.bytes(len);
            Some(Kind::Result(v1::ResultChunk {
                task_id: id(m),
                offset_bytes: if m.one_in(2) {
                    0
                } else {
                    m.next_u64() >> m.below(64)
                },
                total_size_bytes: match m.below(3) {
                    0 => data.len() as u64,
                    1 => m.next_u64(),
                    _ => data.len() as u64 + m.below(4096) as u64,
                },
                data,
            }))
        }
    };
    v1::WorkerMessage { kind }
}

/// A random script of `steps` well-formed steps (rarer disconnects, cancels and expiries, so
/// that jobs get somewhere).
fn random_script(m: &mut Mutator, steps: usize) -> Vec<u8> {
    let mut s = Script::new();
    for _ in 0..steps {
        let slot = m.below(4) as u8;
        let b = |m: &mut Mutator| m.next_u64() as u8;
        s = match m.below(usize::from(op::COUNT)) as u8 {
            op::CONNECT => s.connect(slot),
            op::DISCONNECT if m.one_in(3) => s.disconnect(slot),
            op::SUBMIT => s.submit(m.below(8) as u8),
            op::CANCEL if m.one_in(3) => s.cancel(b(m)),
            op::EXPIRE if m.one_in(3) => s.expire(slot),
            op::RAW if m.one_in(4) => {
                let len = m.below(32);
                s.raw_bytes(slot, &m.bytes(len))
            }
            op::RAW => s.raw(slot, &random_message(m)),
            op::CREDIT => s.credit(slot, 1 + m.below(9) as u8),
            op::HEARTBEAT => s.heartbeat(slot),
            op::HONEST | op::CANCEL => s.honest(slot, b(m), b(m)),
            op::CORRUPT => s.corrupt(slot, b(m), b(m), b(m)),
            op::FAIL => {
                let len = m.below(24);
                let error = String::from_utf8_lossy(&m.bytes(len)).into_owned();
                s.fail(slot, b(m), &error)
            }
            op::DRAIN if m.one_in(3) => s.drain(slot),
            op::FOREIGN => s.foreign(slot, b(m)),
            op::DUPLICATE => s.duplicate(slot),
            _ => s.credit(slot, 2),
        };
    }
    s.bytes()
}

#[test]
fn seed_scripts_end_their_jobs_as_scripted() {
    let seeds = hostile::seed_scripts();
    let summaries: Vec<Summary> = seeds
        .iter()
        .enumerate()
        .map(|(i, s)| run(&format!("seed {i}"), s))
        .collect();
    let ends = |s: &Summary| (s.succeeded, s.failed, s.cancelled);
    assert_eq!(ends(&summaries[0]), (1, 0, 0), "honest: {:?}", summaries[0]);
    assert_eq!(
        ends(&summaries[1]),
        (1, 0, 0),
        "retried: {:?}",
        summaries[1]
    );
    assert_eq!(
        ends(&summaries[2]),
        (0, 1, 0),
        "failing: {:?}",
        summaries[2]
    );
    assert_eq!(
        ends(&summaries[3]),
        (1, 0, 1),
        "cancelled: {:?}",
        summaries[3]
    );
    assert_eq!(
        ends(&summaries[4]),
        (1, 0, 0),
        "hostile: {:?}",
        summaries[4]
    );
    assert_eq!(summaries[0].protocol_errors, 0);
    assert!(summaries[4].protocol_errors >= 5, "{:?}", summaries[4]);
    assert_eq!(summaries[4].jobs, 1, "three of its four scenes are refused");
}

#[test]
fn random_worker_scripts_keep_the_hub_consistent_and_every_job_ends() {
    let (cases, seed) = scaled(300, 11);
    let mut m = Mutator::new(seed);
    let mut total = Summary::default();
    for case in 0..cases {
        let steps = 8 + m.below(120);
        let script = random_script(&mut m, steps);
        add(
            &mut total,
            &run(&format!("random script {case} (seed {seed})"), &script),
        );
    }
    assert_reaches_everything("random scripts", &total);
}

#[test]
fn mutated_seed_scripts_keep_the_hub_consistent_and_every_job_ends() {
    let (cases, seed) = scaled(300, 12);
    let seeds = hostile::seed_scripts();
    let mut m = Mutator::new(seed);
    let mut total = Summary::default();
    for case in 0..cases {
        let parent = &seeds[m.below(seeds.len())];
        let script = m.mutate(parent, &[], &seeds);
        add(
            &mut total,
            &run(&format!("mutated script {case} (seed {seed})"), &script),
        );
    }
    assert!(total.jobs > 0 && total.assignments > 0, "{total:?}");
}

#[test]
fn random_bytes_are_scripts_too() {
    let (cases, seed) = scaled(100, 13);
    let mut m = Mutator::new(seed);
    for case in 0..cases {
        let len = m.below(600);
        let script = m.bytes(len);
        run(&format!("random bytes {case} (seed {seed})"), &script);
    }
}

#[test]
fn a_tile_result_claiming_a_tile_of_u32_max_pixels_fails_the_attempt_without_a_panic() {
    let hub = Hub::new(CoordinatorConfig::default()).unwrap();
    let scene = "[[species]]\nname = \"maple\"\nprocedural = { preset = \"red_maple\" }\n\
                 [camera]\nposition = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\nwidth = 4\n\
                 height = 4\n[lighting]\nmodel = \"ambient\"\n";
    let scene = hub.blobs().insert(scene.as_bytes()).unwrap();
    let job = hub
        .submit(JobSpec {
            name: String::new(),
            owner: String::new(),
            scene,
            assets: Vec::new(),
            progressive: false,
        })
        .unwrap()
        .job;
    let (downlink, mut commands) = mpsc::unbounded_channel();
    let worker = hub.connect_worker(
        WorkerHello {
            name: "w".into(),
            capabilities: Capabilities::default(),
            key: String::new(),
        },
        downlink,
    );
    hub.handle(worker, WorkerEvent::Credit(1)).unwrap();
    let Some(WorkerCommand::Assign(a)) = commands.try_recv().ok() else {
        panic!("one assignment");
    };
    assert!(matches!(a.task, TaskSpec::Tile(_)));
    // u32::MAX² pixels times 12 bytes overflows usize: the length check must not.
    let huge = v1::TilePixels {
        tile: Some(sylva_proto::convert::tile_to_proto(Tile {
            x0: 0,
            y0: 0,
            width: u32::MAX,
            height: u32::MAX,
        })),
        ..v1::TilePixels::default()
    };
    let bytes = huge.encode_to_vec();
    let mut uplink = Uplink::new(Arc::clone(&hub), worker);
    let chunk = v1::WorkerMessage {
        kind: Some(v1::worker_message::Kind::Result(v1::ResultChunk {
            task_id: a.attempt,
            offset_bytes: 0,
            total_size_bytes: bytes.len() as u64,
            data: bytes,
        })),
    };
    uplink.handle(chunk).unwrap();
    let status = hub.job_status(job).unwrap();
    assert_eq!(status.progress.failed_attempts, 1);
    assert_eq!(status.progress.tiles_done, 0);
    hostile::ledger_invariants(&hub).unwrap();
}

#[test]
fn checked_in_worker_message_seeds_are_the_generated_ones() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/seeds/worker_messages");
    let update = std::env::var("SYLVA_UPDATE_SNAPSHOTS").as_deref() == Ok("1");
    if update {
        std::fs::create_dir_all(&dir).unwrap();
    }
    for (i, seed) in hostile::seed_scripts().iter().enumerate() {
        let path = dir.join(format!("seed-{i}.script"));
        if update {
            std::fs::write(&path, seed).unwrap();
        }
        let stored = std::fs::read(&path).unwrap_or_else(|e| {
            panic!("{}: {e}; see the module docs to regenerate", path.display())
        });
        assert!(
            stored == *seed,
            "{} differs from the generated seed; see the module docs to regenerate",
            path.display()
        );
    }
}
