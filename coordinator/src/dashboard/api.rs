//! The dashboard's JSON API: jobs, one job with its failures and tile timings, workers,
//! cancelling, checking a scene (the errors of `sylva scene check`, with their lines) and
//! submitting one from the browser. The role and ownership rules are the gRPC API's.

use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, Uri};
use axum::Json;
use base64::Engine as _;
use serde::Deserialize;
use serde_json::{json, Value};
use sylva_core::scene::Scene;

use super::session::{acting_caller, caller, json_body};
use super::{ApiError, App};
use crate::auth::{Caller, Role};
use crate::domain::{
    job_id_string, worker_id_string, Asset, FailureNote, JobDetail, JobId, JobSpec, JobState,
    JobStatus, WorkerStatus,
};

/// The largest scene check body, bytes.
const MAX_CHECK_BYTES: usize = 16 << 20;

/// The largest submission from the browser (scene and base64 assets), bytes; larger scenes go
/// through `sylva submit`, which streams its files.
pub const MAX_SUBMIT_BYTES: usize = 256 << 20;

/// Submissions from browsers read, decoded and stored at once (each may hold a few times
/// [`MAX_SUBMIT_BYTES`] while it is decoded); more are refused with 429 until one is done.
static SUBMISSIONS: tokio::sync::Semaphore = tokio::sync::Semaphore::const_new(2);

/// A job state as the page names it.
pub(super) fn state_name(state: &JobState) -> &'static str {
    match state {
        JobState::Running => "running",
        JobState::Finalizing => "finishing",
        JobState::Succeeded => "done",
        JobState::Failed(_) => "failed",
        JobState::Cancelled => "cancelled",
    }
}

/// A job's status as JSON; `caller` decides `may_cancel`.
pub(super) fn status_json(s: &JobStatus, caller: &Caller) -> Value {
    let p = &s.progress;
    let error = match &s.state {
        JobState::Failed(e) => Some(e.as_str()),
        _ => None,
    };
    json!({
        "id": job_id_string(s.job),
        "name": s.name,
        "owner": s.owner,
        "state": state_name(&s.state),
        "error": error,
        "tiles_done": p.tiles_done,
        "tiles_total": p.tiles_total,
        "lighting_done": p.lighting_done,
        "lighting_total": p.lighting_total,
        "frames_done": p.frames_done,
        "frames_total": p.frames_total,
        "tiles_per_s": p.tiles_per_s,
        "eta_s": p.eta_s,
        "elapsed_s": p.elapsed_s,
        "failed_attempts": p.failed_attempts,
        "passes_per_tile": p.passes_per_tile,
        "passes_done": p.passes_done,
        "passes_total": p.passes_total,
        "rays_cast": p.rays_cast,
        "width": s.width,
        "height": s.height,
        "may_cancel": s.state == JobState::Running && caller.may_access(&s.owner),
    })
}

fn failures_json(failures: &[FailureNote]) -> Value {
    failures
        .iter()
        .map(|f| {
            json!({
                "task": f.task,
                "worker": f.worker,
                "kind": f.kind,
                "message": f.message,
            })
        })
        .collect()
}

fn detail_json(d: &JobDetail, caller: &Caller, with_tiles: bool) -> Value {
    let mut v = status_json(&d.status, caller);
    v["errors"] = failures_json(&d.failures);
    if with_tiles {
        v["tiles"] = d
            .tiles
            .iter()
            .map(|t| {
                json!([
                    t.frame,
                    t.tile.x0,
                    t.tile.y0,
                    t.tile.width,
                    t.tile.height,
                    t.seconds
                ])
            })
            .collect();
    }
    v
}

/// The job a path names, if the caller may see it: 404 for an unknown id, 403 for another
/// user's job.
pub(super) fn own_job(app: &App, caller: &Caller, id: &str) -> Result<JobId, ApiError> {
    let job = crate::convert::job_id_from_proto(id)?;
    let owner = app.hub.job_owner(job)?;
    if caller.may_access(&owner) {
        Ok(job)
    } else {
        Err(ApiError::new(
            StatusCode::FORBIDDEN,
            format!(
                "job {id} belongs to another user; the {} token {:?} may see only its own jobs",
                caller.role.as_str(),
                caller.name
            ),
        ))
    }
}

/// `GET /api/jobs`: the caller's jobs (an admin's: every job), newest first, each with its
/// latest failures.
pub(super) async fn jobs(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
) -> Result<Json<Value>, ApiError> {
    let caller = caller(&app, &uri, &headers)?;
    let (jobs, _) = app.hub.overview();
    let mut out = Vec::new();
    for s in jobs.iter().filter(|s| caller.may_access(&s.owner)) {
        // A job forgotten between the two calls is left out.
        if let Ok(d) = app.hub.job_detail(s.job, false) {
            out.push(detail_json(&d, &caller, false));
        }
    }
    Ok(Json(Value::Array(out)))
}

#[derive(Deserialize)]
pub(super) struct JobQuery {
    /// Also list the finished tiles' times.
    #[serde(default)]
    tiles: bool,
    /// Only those of this frame.
    frame: Option<u32>,
}

/// `GET /api/jobs/{id}[?tiles=true[&frame=F]]`: one job with its failures and, asked, every
/// finished tile's time (of frame `F`).
pub(super) async fn job(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
    axum::extract::Query(query): axum::extract::Query<JobQuery>,
) -> Result<Json<Value>, ApiError> {
    let caller = caller(&app, &uri, &headers)?;
    let job = own_job(&app, &caller, &id)?;
    let mut detail = app.hub.job_detail(job, query.tiles)?;
    if let Some(frame) = query.frame {
        detail.tiles.retain(|t| t.frame == frame);
    }
    Ok(Json(detail_json(&detail, &caller, query.tiles)))
}

/// `POST /api/jobs/{id}/cancel`: cancels a running job (the owner's or an admin's).
pub(super) async fn cancel(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let caller = acting_caller(&app, &uri, &headers)?;
    let job = own_job(&app, &caller, &id)?;
    let status = app.hub.cancel(job)?;
    tracing::info!(job, by = %caller.name, "cancelled from the dashboard");
    Ok(Json(status_json(&status, &caller)))
}

fn worker_json(w: &WorkerStatus, caller: &Caller) -> Value {
    let c = &w.capabilities;
    let state = if w.draining {
        "draining"
    } else if w.tasks_in_flight > 0 {
        "busy"
    } else {
        "idle"
    };
    json!({
        "id": worker_id_string(w.worker),
        "name": w.name,
        "backend": c.backend,
        "adapter": c.adapter_name,
        "adapter_type": c.adapter_type,
        "cores": c.cores,
        "memory_bytes": c.memory_bytes,
        "version": c.version,
        "state": state,
        "current_tasks": w
            .current_tasks
            .iter()
            .map(|t| t.describe_for(caller))
            .collect::<Vec<_>>(),
        "tasks_in_flight": w.tasks_in_flight,
        "tasks_done": w.tasks_done,
        "tasks_failed": w.tasks_failed,
        "last_heartbeat_s": w.last_seen_ms as f64 / 1000.0,
    })
}

/// `GET /api/workers`: every connected worker. A submitter sees which job and task a worker
/// runs only for its own jobs.
pub(super) async fn workers(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
) -> Result<Json<Value>, ApiError> {
    let caller = caller(&app, &uri, &headers)?;
    let (_, workers) = app.hub.overview();
    Ok(Json(
        workers.iter().map(|w| worker_json(w, &caller)).collect(),
    ))
}

#[derive(Deserialize)]
pub(super) struct Check {
    scene: String,
}

/// One scene error for the page: its 1-based line when known, and what is wrong.
fn scene_errors(e: &sylva_core::scene::SceneError) -> Value {
    let message = match &e.field {
        Some(field) => format!("{field}: {}", e.message),
        None => e.message.clone(),
    };
    json!([{ "line": e.line, "message": message }])
}

/// `POST /api/check`: the scene's errors as `sylva scene check` finds them, with lines.
pub(super) async fn check(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
    body: axum::body::Body,
) -> Result<Json<Value>, ApiError> {
    acting_caller(&app, &uri, &headers)?;
    let Check { scene } = json_body(&headers, body, MAX_CHECK_BYTES).await?;
    let checked = tokio::task::spawn_blocking(move || Scene::from_toml_str(&scene))
        .await
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    Ok(Json(match checked {
        Ok(s) => json!({
            "ok": true,
            "errors": [],
            "summary": summary(&s),
        }),
        Err(e) => json!({ "ok": false, "errors": scene_errors(&e) }),
    }))
}

/// What `sylva scene check` prints first about a valid scene.
fn summary(s: &Scene) -> String {
    format!(
        "{} species, {} instances, {}×{} px, {} spp; sun: {}",
        s.species.len(),
        s.instances.len(),
        s.camera.width,
        s.camera.height,
        s.render.samples_per_pixel,
        s.sun.describe()
    )
}

#[derive(Deserialize)]
pub(super) struct Submit {
    #[serde(default)]
    name: String,
    scene: String,
    /// File name as the scene spells it → base64 contents.
    #[serde(default)]
    assets: std::collections::BTreeMap<String, String>,
    /// A quick first pass over the frame, then refinement passes doubling the samples (the
    /// image is byte-identical to one pass).
    #[serde(default)]
    progressive: bool,
}

/// `POST /api/submit`: checks the scene (400 with its errors and lines), stores it and its
/// files as blobs and submits the job as `SubmitJob` would; answers the new job's id.
pub(super) async fn submit(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
    body: axum::body::Body,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let caller = acting_caller(&app, &uri, &headers)?;
    caller.require(&[Role::Submit], "submit jobs")?;
    let _permit = SUBMISSIONS.try_acquire().map_err(|_| {
        ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "two submissions from browsers are being stored now; try again in a moment (large \
             scenes: sylva submit)",
        )
    })?;
    let Submit {
        name,
        scene,
        assets,
        progressive,
    } = json_body(&headers, body, MAX_SUBMIT_BYTES).await?;
    let hub = std::sync::Arc::clone(&app.hub);
    let owner = caller.name.clone();
    let outcome =
        tokio::task::spawn_blocking(move || -> Result<Result<String, Value>, ApiError> {
            if let Err(e) = Scene::from_toml_str(&scene) {
                return Ok(Err(scene_errors(&e)));
            }
            let mut decoded = Vec::with_capacity(assets.len());
            for (path, data) in &assets {
                let bytes = base64::engine::general_purpose::STANDARD
                    .decode(data)
                    .map_err(|e| {
                        ApiError::new(
                            StatusCode::BAD_REQUEST,
                            format!("asset {path:?} is not valid base64: {e}"),
                        )
                    })?;
                decoded.push((path.clone(), bytes));
            }
            // Pinned until the job holds them, so that nothing evicts them in between.
            let mut pins = hub.blobs().insert_pinned(scene.as_bytes())?;
            let scene_digest = pins.digests()[0];
            let mut spec_assets = Vec::with_capacity(decoded.len());
            for (path, bytes) in decoded {
                let asset = hub.blobs().insert_pinned(&bytes)?;
                spec_assets.push(Asset {
                    path,
                    digest: asset.digests()[0],
                });
                pins.absorb(asset);
            }
            let spec = JobSpec {
                name,
                owner,
                scene: scene_digest,
                assets: spec_assets,
                progressive,
            };
            match hub.submit(spec) {
                Ok(job) => Ok(Ok(job_id_string(job.job))),
                Err(e) => {
                    let status = tonic::Status::from(e);
                    if status.code() == tonic::Code::InvalidArgument {
                        Ok(Err(json!([{ "line": null, "message": status.message() }])))
                    } else {
                        Err(status.into())
                    }
                }
            }
        })
        .await
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
    match outcome {
        Ok(job) => {
            tracing::info!(%job, by = %caller.name, "submitted from the dashboard");
            Ok((StatusCode::CREATED, Json(json!({ "job": job }))))
        }
        Err(errors) => Ok((
            StatusCode::BAD_REQUEST,
            Json(json!({ "ok": false, "errors": errors })),
        )),
    }
}
