//! Conversions between the wire (`sylva_proto::v1`) and the coordinator's domain types
//! ([`crate::domain`]), with the checks on the way in (digests, ids, task results). Only the
//! services call these; the hub, the job store and the worker registry never see a wire type.

use sylva_proto::convert::{pixels_from_proto, sums_from_proto, tile_to_proto};
use sylva_proto::digest::BlobDigest;
use sylva_proto::v1;

use crate::domain::{
    job_id_string, worker_id_string, Asset, Assignment, Capabilities, FailureKind, JobEvent, JobId,
    JobSpec, JobState, JobStatus, SubmittedJob, TaskKind, TaskResult, TaskSpec, WorkerCommand,
    WorkerHello, WorkerStatus,
};
use crate::error::CoordinatorError;

/// Parses a wire job id ([`crate::domain::job_id_string`]); an id this coordinator did not hand
/// out is an unknown job.
pub fn job_id_from_proto(s: &str) -> Result<JobId, CoordinatorError> {
    crate::domain::job_id_from_string(s).ok_or_else(|| CoordinatorError::UnknownJob(s.to_string()))
}

fn digest_from_proto(
    d: Option<&v1::Digest>,
    context: impl FnOnce() -> String,
) -> Result<BlobDigest, CoordinatorError> {
    BlobDigest::from_proto_opt(d).map_err(|source| CoordinatorError::BadDigest {
        context: context(),
        source,
    })
}

/// A submission, its digests checked.
pub fn job_spec_from_proto(req: v1::SubmitJobRequest) -> Result<JobSpec, CoordinatorError> {
    let scene = digest_from_proto(req.scene.as_ref(), || "scene".into())?;
    let assets = req
        .assets
        .into_iter()
        .map(|a| {
            let digest = digest_from_proto(a.digest.as_ref(), || format!("asset {:?}", a.path))?;
            Ok(Asset {
                path: a.path,
                digest,
            })
        })
        .collect::<Result<_, CoordinatorError>>()?;
    Ok(JobSpec {
        name: req.name,
        // The service sets the owner from the authenticated caller, never from the request.
        owner: String::new(),
        scene,
        assets,
        progressive: req.options.is_some_and(|o| o.progressive),
    })
}

/// An accepted job as the wire describes it.
pub fn submitted_to_proto(s: SubmittedJob) -> v1::SubmitJobResponse {
    v1::SubmitJobResponse {
        job_id: job_id_string(s.job),
        tiles_total: s.tiles_total,
        lighting_tasks: s.lighting_tasks,
        frames_total: s.frames_total,
        passes_per_tile: s.passes_per_tile,
    }
}

/// A job's status as the wire describes it (a finalizing job is still running there).
pub fn job_status_to_proto(s: &JobStatus) -> v1::JobStatus {
    let (state, error) = match &s.state {
        JobState::Running | JobState::Finalizing => (v1::JobState::Running, String::new()),
        JobState::Succeeded => (v1::JobState::Succeeded, String::new()),
        JobState::Failed(e) => (v1::JobState::Failed, e.clone()),
        JobState::Cancelled => (v1::JobState::Cancelled, String::new()),
    };
    let p = &s.progress;
    v1::JobStatus {
        job_id: job_id_string(s.job),
        name: s.name.clone(),
        state: state as i32,
        progress: Some(v1::Progress {
            tiles_done: p.tiles_done,
            tiles_total: p.tiles_total,
            tiles_per_s: p.tiles_per_s,
            eta_s: p.eta_s,
            elapsed_s: p.elapsed_s,
            tasks_per_worker: p
                .tasks_per_worker
                .iter()
                .map(|(&w, &n)| v1::WorkerTasks {
                    worker_id: worker_id_string(w),
                    tasks_done: n,
                })
                .collect(),
            rays_cast: p.rays_cast,
            failed_attempts: p.failed_attempts,
            lighting_done: p.lighting_done,
            lighting_total: p.lighting_total,
            frames_total: p.frames_total,
            frames_done: p.frames_done,
            frame_tiles_done: p.frame_tiles_done.clone(),
            passes_per_tile: p.passes_per_tile,
            passes_done: p.passes_done,
            passes_total: p.passes_total,
        }),
        error,
        width: s.width,
        height: s.height,
    }
}

/// A watcher's event as the wire describes it.
pub fn job_event_to_proto(e: &JobEvent) -> v1::JobEvent {
    use v1::job_event::Event;
    let event = match e {
        JobEvent::Progress(s) => Event::Progress(job_status_to_proto(s)),
        JobEvent::Finished(s) => Event::Finished(job_status_to_proto(s)),
        JobEvent::Tile(p) => Event::Tile(v1::TilePreview {
            tile: Some(tile_to_proto(p.tile)),
            rgb8: p.rgb8(),
            frame: p.frame,
            samples: p.samples,
            passes_done: p.passes_done,
        }),
    };
    v1::JobEvent { event: Some(event) }
}

/// A worker's hello in domain terms (missing capabilities are empty ones).
pub fn hello_from_proto(h: v1::Hello) -> WorkerHello {
    let c = h.capabilities.unwrap_or_default();
    WorkerHello {
        name: h.name,
        key: h.worker_key,
        capabilities: Capabilities {
            backend: c.backend,
            adapter_name: c.adapter_name,
            adapter_type: c.adapter_type,
            memory_bytes: c.memory_bytes,
            cores: c.cores,
            version: c.version,
        },
    }
}

fn capabilities_to_proto(c: &Capabilities) -> v1::Capabilities {
    v1::Capabilities {
        backend: c.backend.clone(),
        adapter_name: c.adapter_name.clone(),
        adapter_type: c.adapter_type.clone(),
        memory_bytes: c.memory_bytes,
        cores: c.cores,
        version: c.version.clone(),
    }
}

/// A connected worker as the wire describes it.
pub fn worker_status_to_proto(w: &WorkerStatus, caller: &crate::auth::Caller) -> v1::WorkerStatus {
    v1::WorkerStatus {
        worker_id: worker_id_string(w.worker),
        name: w.name.clone(),
        capabilities: Some(capabilities_to_proto(&w.capabilities)),
        tasks_in_flight: w.tasks_in_flight,
        tasks_done: w.tasks_done,
        tasks_failed: w.tasks_failed,
        draining: w.draining,
        current_tasks: w
            .current_tasks
            .iter()
            .map(|t| t.describe_for(caller))
            .collect(),
        last_seen_ms: w.last_seen_ms,
    }
}

fn asset_to_proto(a: &Asset) -> v1::WorkerAsset {
    v1::WorkerAsset {
        path: a.path.clone(),
        digest: Some(a.digest.to_proto()),
    }
}

/// An assignment as the wire describes it.
pub fn assignment_to_proto(a: Assignment) -> v1::Assignment {
    let task = match a.task {
        TaskSpec::Tile(tile) => v1::assignment::Task::Tile(v1::TileTask {
            tile: Some(tile_to_proto(tile)),
            sample_begin: 0,
            sample_end: 0,
        }),
        TaskSpec::TilePass { tile, samples } => v1::assignment::Task::Tile(v1::TileTask {
            tile: Some(tile_to_proto(tile)),
            sample_begin: samples.start,
            sample_end: samples.end,
        }),
        TaskSpec::Lighting {
            species_index,
            species_name,
        } => v1::assignment::Task::Lb(v1::LbTask {
            species_index: u32::try_from(species_index).unwrap_or(u32::MAX),
            species_name,
        }),
    };
    v1::Assignment {
        task_id: a.attempt,
        job_id: job_id_string(a.job),
        scene: Some(a.scene.to_proto()),
        assets: a.assets.iter().map(asset_to_proto).collect(),
        task: Some(task),
        lb_lighting: a.lighting.iter().map(BlobDigest::to_proto).collect(),
        deadline_ms: u64::try_from(a.deadline.as_millis()).unwrap_or(u64::MAX),
    }
}

/// A worker's failure report's kind in domain terms; an unspecified (or unknown) kind is
/// transient, the cautious reading.
pub fn failure_kind_from_proto(f: &v1::TaskFailed) -> FailureKind {
    match v1::FailureKind::try_from(f.kind).unwrap_or(v1::FailureKind::Unspecified) {
        v1::FailureKind::Unspecified | v1::FailureKind::Transient => FailureKind::Transient,
        v1::FailureKind::Unsupported => FailureKind::Unsupported,
        v1::FailureKind::Fatal => FailureKind::Fatal,
        v1::FailureKind::LightingUnusable => FailureKind::LightingUnusable {
            species: usize::try_from(f.species_index).unwrap_or(usize::MAX),
        },
    }
}

/// A downlink command as the next message of the worker's stream; [`WorkerCommand::Close`] ends
/// the stream with its error's status.
pub fn worker_command_to_proto(c: WorkerCommand) -> Result<v1::CoordinatorMessage, tonic::Status> {
    use v1::coordinator_message::Kind;
    let kind = match c {
        WorkerCommand::Assign(a) => Kind::Assignment(assignment_to_proto(a)),
        WorkerCommand::Cancel(task_ids) => Kind::Cancel(v1::Cancel { task_ids }),
        WorkerCommand::Ack(task_ids) => Kind::Ack(v1::ResultAck { task_ids }),
        WorkerCommand::Close(e) => return Err(e.into()),
    };
    Ok(v1::CoordinatorMessage { kind: Some(kind) })
}

/// A task's reassembled result bytes as the result of a task of `kind`: an encoded `TilePixels`
/// for a tile (its every AOV checked against its tile), an encoded `TileSums` for a progressive
/// pass, the lighting blob itself for a lighting solve. The error says what is malformed.
pub fn task_result_from_bytes(kind: &TaskKind, bytes: Vec<u8>) -> Result<TaskResult, String> {
    match kind {
        TaskKind::Tile(_) => {
            let pixels = <v1::TilePixels as prost::Message>::decode(bytes.as_slice())
                .map_err(|e| format!("malformed tile result: {e}"))?;
            pixels_from_proto(&pixels)
                .map(TaskResult::Tile)
                .map_err(|e| format!("malformed tile result: {e}"))
        }
        TaskKind::TilePass { .. } => {
            let sums = <v1::TileSums as prost::Message>::decode(bytes.as_slice())
                .map_err(|e| format!("malformed pass result: {e}"))?;
            sums_from_proto(&sums)
                .map(TaskResult::Sums)
                .map_err(|e| format!("malformed pass result: {e}"))
        }
        TaskKind::Lighting(_) => Ok(TaskResult::Lighting(bytes)),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn job_ids_round_trip_and_foreign_ids_are_unknown_jobs() {
        let id = job_id_string(42);
        assert_eq!(job_id_from_proto(&id).unwrap(), 42);
        // `job-42-` and 128 bits of tag: another job's id does not give this one away.
        let tag = id.strip_prefix("job-42-").expect("job-N-TAG");
        assert_eq!(tag.len(), 32);
        assert_ne!(job_id_string(43).strip_prefix("job-43-"), Some(tag));
        let mut forged = id.clone();
        let last = forged.pop().expect("non-empty");
        forged.push(if last == '0' { '1' } else { '0' });
        let untagged = "job-42".to_string();
        for bad in ["42", "job-", "job-x", "worker-1", &untagged, &forged] {
            assert!(matches!(
                job_id_from_proto(bad),
                Err(CoordinatorError::UnknownJob(s)) if s == bad
            ));
        }
    }

    #[test]
    fn a_malformed_asset_digest_names_its_asset() {
        let req = v1::SubmitJobRequest {
            scene: Some(BlobDigest::of(b"scene").to_proto()),
            assets: vec![v1::Asset {
                path: "tree.obj".into(),
                digest: Some(v1::Digest {
                    sha256_hex: "not hex".into(),
                    size_bytes: 1,
                }),
            }],
            name: String::new(),
            options: None,
        };
        let e = job_spec_from_proto(req).unwrap_err();
        assert!(e.to_string().contains("tree.obj"), "{e}");
    }

    #[test]
    fn a_close_command_ends_the_stream_with_its_status() {
        let status = worker_command_to_proto(WorkerCommand::Close(CoordinatorError::Unavailable(
            "bye".into(),
        )))
        .unwrap_err();
        assert_eq!(status.code(), tonic::Code::Unavailable);
        assert!(status.message().contains("bye"));
    }

    #[test]
    fn tile_results_are_decoded_and_checked_and_lighting_results_pass_through() {
        use sylva_core::tile::{Tile, TileImage};
        let tile = Tile {
            x0: 0,
            y0: 0,
            width: 2,
            height: 1,
        };
        let image = TileImage::zeroed(tile);
        let bytes = prost::Message::encode_to_vec(&sylva_proto::convert::pixels_to_proto(&image));
        assert_eq!(
            task_result_from_bytes(&TaskKind::Tile(tile), bytes.clone()),
            Ok(TaskResult::Tile(image))
        );
        let mut short = bytes;
        short.truncate(short.len() - 3);
        assert!(task_result_from_bytes(&TaskKind::Tile(tile), short).is_err());
        assert_eq!(
            task_result_from_bytes(&TaskKind::Lighting(0), vec![1, 2]),
            Ok(TaskResult::Lighting(vec![1, 2]))
        );
    }
}
