//! The live view of a job: its tiles as they finish, pushed to the page as server-sent events
//! (`GET /api/jobs/{id}/events`), the frame as it stands (`layer.png`, drawn once when the page
//! opens or switches layer, never polled), and the finished outputs (`image.png`,
//! `image.exr`).
//!
//! Nothing is made for a job nobody watches: the hub sends a tile to its watchers only while one
//! is subscribed, sharing the tile's linear pixels; each viewer's stream tone-maps just the layer
//! it shows, outside the hub's lock. A viewer too slow to keep up misses tiles and is told to
//! `resync` (draw `layer.png` again).
//!
//! Layers: `combined` and `direct` with the job's exposure and tone mapper, exactly as its PNG;
//! `lb` the indirect light without its ambient part (lattice-Boltzmann light; every bounce for the
//! path integrator) the same way; `depth` on a log scale from 0 (white) to 1 km (black); `normal`
//! as (n + 1) / 2, black for the sky.

use std::convert::Infallible;
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode, Uri};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use base64::Engine as _;
use serde::Deserialize;
use serde_json::json;
use sylva_core::scene::ToneMapper;
use sylva_core::tile::TileImage;
use sylva_core::tonemap::to_display_srgb8;
use tokio::sync::{broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt as _;

use super::api::{own_job, status_json};
use super::session::caller;
use super::{ApiError, App};
use crate::domain::{JobEvent, LayerPixels, OutputFile, ViewLayer};
use crate::hub::JobWatch;

/// The most pixels of a finished job's EXR decoded for a layer other than `combined` (every
/// channel is decoded, 64 bytes a pixel); larger frames show only `combined`.
pub const MAX_EXR_VIEW_PIXELS: u64 = 1 << 22;

/// The most pixels of a running job's frame a live view shows (4096 × 4096, as the page draws).
pub const MAX_LIVE_VIEW_PIXELS: u64 = 1 << 24;

/// Live event streams open at once, all jobs and viewers together; more are refused with 429.
pub const MAX_LIVE_STREAMS: usize = 256;

/// Live event streams open now.
static LIVE_STREAMS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// A slot among [`MAX_LIVE_STREAMS`], given back when dropped (when its stream's task ends).
struct StreamSlot;

impl StreamSlot {
    fn take() -> Result<StreamSlot, ApiError> {
        use std::sync::atomic::Ordering;
        let taken = LIVE_STREAMS.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
            (n < MAX_LIVE_STREAMS).then_some(n + 1)
        });
        taken.map(|_| StreamSlot).map_err(|_| {
            ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                format!(
                    "{MAX_LIVE_STREAMS} live views are open on this coordinator; close one and \
                     try again"
                ),
            )
        })
    }
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        LIVE_STREAMS.fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
    }
}

/// Snapshots of running frames made at once.
static SNAPSHOTS: tokio::sync::Semaphore = tokio::sync::Semaphore::const_new(2);

/// A scratch-file pixel (its 16 values, [`sylva_core::disk_frame`]) of `layer` as RGBA;
/// transparent where no tile was written yet (depth 0).
fn disk_pixel_rgba(
    p: &[f32; 16],
    layer: ViewLayer,
    exposure_ev: f32,
    mapper: ToneMapper,
) -> [u8; 4] {
    if p[15] == 0.0 {
        return [0; 4];
    }
    let rgb = |k: usize| [p[k], p[k + 1], p[k + 2]];
    let value = layer_value(layer, rgb(0), rgb(3), rgb(6), rgb(9), p[15], rgb(12));
    pixel_rgba(value, layer, exposure_ev, mapper)
}

/// The far end of the depth layer's log scale, metres.
const DEPTH_VIEW_FAR_M: f32 = 1000.0;

/// EXR decodes at once (each may take up to [`MAX_EXR_VIEW_PIXELS`] × 64 bytes).
static EXR_DECODES: tokio::sync::Semaphore = tokio::sync::Semaphore::const_new(1);

#[derive(Deserialize)]
pub(super) struct View {
    #[serde(default)]
    layer: Option<String>,
    #[serde(default)]
    frame: Option<u32>,
}

impl View {
    /// The layer asked for, if job `job` has it.
    fn layer_of(&self, app: &App, job: crate::domain::JobId) -> Result<ViewLayer, ApiError> {
        let layer = self.layer()?;
        if layer == ViewLayer::Indirect && app.hub.job_indirect_layer(job)? == "ambient" {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "this job is lit by the ambient model: it has no lb layer (its indirect light is \
                 the uniform sky term)",
            ));
        }
        Ok(layer)
    }

    fn layer(&self) -> Result<ViewLayer, ApiError> {
        match self.layer.as_deref().unwrap_or("combined") {
            "combined" => Ok(ViewLayer::Combined),
            "direct" => Ok(ViewLayer::Direct),
            "lb" | "indirect" => Ok(ViewLayer::Indirect),
            "depth" => Ok(ViewLayer::Depth),
            "normal" => Ok(ViewLayer::Normal),
            other => Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                format!("unknown layer {other:?}: use combined, direct, lb, depth or normal"),
            )),
        }
    }
}

/// One pixel of `layer` as 8-bit RGBA.
fn pixel_rgba(value: [f32; 3], layer: ViewLayer, exposure_ev: f32, mapper: ToneMapper) -> [u8; 4] {
    let [r, g, b] = match layer {
        ViewLayer::Combined | ViewLayer::Direct | ViewLayer::Indirect => {
            to_display_srgb8(value, exposure_ev, mapper)
        }
        ViewLayer::Depth => {
            let d = value[0];
            let v = if d.is_finite() {
                1.0 - ((1.0 + d.max(0.0)).ln() / (1.0 + DEPTH_VIEW_FAR_M).ln()).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let v = (v * 255.0).round() as u8;
            [v, v, v]
        }
        ViewLayer::Normal => {
            if value == [0.0; 3] {
                [0, 0, 0]
            } else {
                value.map(|c| (((c.clamp(-1.0, 1.0) + 1.0) * 0.5) * 255.0).round() as u8)
            }
        }
    };
    [r, g, b, 255]
}

/// A finished tile's `layer` as RGBA, row-major.
fn tile_rgba(image: &TileImage, layer: ViewLayer, exposure_ev: f32, mapper: ToneMapper) -> Vec<u8> {
    let n = image.combined.len();
    let mut out = Vec::with_capacity(n * 4);
    for i in 0..n {
        let value = layer_value(
            layer,
            image.combined[i],
            image.direct[i],
            image.indirect[i],
            image.ambient[i],
            image.depth[i],
            image.normal[i],
        );
        out.extend_from_slice(&pixel_rgba(value, layer, exposure_ev, mapper));
    }
    out
}

/// `layer`'s value of one pixel from its AOVs: `lb` is indirect minus ambient, depth goes in
/// the first channel. Shared by finished tiles and scratch-file pixels.
fn layer_value(
    layer: ViewLayer,
    combined: [f32; 3],
    direct: [f32; 3],
    indirect: [f32; 3],
    ambient: [f32; 3],
    depth: f32,
    normal: [f32; 3],
) -> [f32; 3] {
    match layer {
        ViewLayer::Combined => combined,
        ViewLayer::Direct => direct,
        ViewLayer::Indirect => [
            indirect[0] - ambient[0],
            indirect[1] - ambient[1],
            indirect[2] - ambient[2],
        ],
        ViewLayer::Depth => [depth, 0.0, 0.0],
        ViewLayer::Normal => normal,
    }
}

/// What a live-view request is about: its caller, the job (if the caller may see it), the layer
/// (if the job has it) and the frame.
fn viewed(
    app: &App,
    uri: &Uri,
    headers: &HeaderMap,
    id: &str,
    view: &View,
) -> Result<(crate::auth::Caller, crate::domain::JobId, ViewLayer, u32), ApiError> {
    let caller = caller(app, uri, headers)?;
    let job = own_job(app, &caller, id)?;
    let layer = view.layer_of(app, job)?;
    Ok((caller, job, layer, view.frame.unwrap_or(0)))
}

/// `GET /api/jobs/{id}/events?layer=…&frame=…`: `progress` (the job's status, at most ten a
/// second), `tile` (`{"frame","x","y","w","h","s","samples","passes","rgba"}`, `s` its seconds
/// from dispatch to result, `samples` and `passes` how refined it is (a progressive job's tile
/// comes once per pass, each replacing the last), `rgba` base64 pixels of the layer) for tiles of
/// the frame shown, `resync` after missed tiles, and `finished` last.
pub(super) async fn events(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
    Query(view): Query<View>,
) -> Result<Response, ApiError> {
    let (caller, job, layer, frame) = viewed(&app, &uri, &headers, &id, &view)?;
    let slot = StreamSlot::take()?;
    let JobWatch { first, events } = app.hub.watch(job)?;
    let (tx, rx) = mpsc::channel::<Event>(64);
    let mut stop = app.stop.clone();
    tokio::spawn(async move {
        let _slot = slot;
        let send = |e: &JobEvent| -> Option<Event> {
            match e {
                JobEvent::Progress(s) => Some(
                    Event::default()
                        .event("progress")
                        .data(status_json(s, &caller).to_string()),
                ),
                JobEvent::Finished(s) => Some(
                    Event::default()
                        .event("finished")
                        .data(status_json(s, &caller).to_string()),
                ),
                JobEvent::Tile(t) if t.frame == frame => {
                    let rgba = tile_rgba(&t.image, layer, t.exposure_ev, t.tone_mapper);
                    let data = json!({
                        "frame": t.frame,
                        "x": t.tile.x0,
                        "y": t.tile.y0,
                        "w": t.tile.width,
                        "h": t.tile.height,
                        "s": t.seconds,
                        "samples": t.samples,
                        "passes": t.passes_done,
                        "rgba": base64::engine::general_purpose::STANDARD.encode(rgba),
                    });
                    Some(Event::default().event("tile").data(data.to_string()))
                }
                JobEvent::Tile(_) => None,
            }
        };
        let first_is_final = matches!(first, JobEvent::Finished(_));
        if let Some(e) = send(&first) {
            if tx.send(e).await.is_err() {
                return;
            }
        }
        let Some(mut events) = events.filter(|_| !first_is_final) else {
            return;
        };
        loop {
            let next = tokio::select! {
                next = events.recv() => next,
                _ = stop.wait_for(|s| *s) => return,
                () = tx.closed() => return,
            };
            let event = match next {
                Ok(e) => {
                    let last = matches!(e, JobEvent::Finished(_));
                    let Some(out) = send(&e) else { continue };
                    if tx.send(out).await.is_err() || last {
                        return;
                    }
                    continue;
                }
                Err(broadcast::error::RecvError::Lagged(missed)) => Event::default()
                    .event("resync")
                    .data(json!({ "missed": missed }).to_string()),
                Err(broadcast::error::RecvError::Closed) => return,
            };
            if tx.send(event).await.is_err() {
                return;
            }
        }
    });
    let stream = ReceiverStream::new(rx).map(Ok::<_, Infallible>);
    Ok(Sse::new(stream)
        .keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
        .into_response())
}

/// Encodes RGBA pixels as a PNG.
fn encode_rgba_png(width: u32, height: u32, rgba: &[u8]) -> Result<Vec<u8>, ApiError> {
    let mut out = Vec::new();
    let fail = |e: png::EncodingError| {
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("encoding PNG: {e}"),
        )
    };
    {
        let mut encoder = png::Encoder::new(&mut out, width, height);
        encoder.set_color(png::ColorType::Rgba);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_compression(png::Compression::Fast);
        let mut writer = encoder.write_header().map_err(fail)?;
        writer.write_image_data(rgba).map_err(fail)?;
    }
    Ok(out)
}

fn png_response(bytes: Vec<u8>) -> Response {
    (
        [
            (header::CONTENT_TYPE, "image/png"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        bytes,
    )
        .into_response()
}

/// A live frame's layer as RGBA, unrendered pixels transparent.
fn live_rgba(p: &LayerPixels, layer: ViewLayer) -> Vec<u8> {
    let mut out = Vec::with_capacity(p.values.len() * 4);
    for (&v, &covered) in p.values.iter().zip(&p.covered) {
        if covered {
            out.extend_from_slice(&pixel_rgba(v, layer, p.exposure_ev, p.tone_mapper));
        } else {
            out.extend_from_slice(&[0, 0, 0, 0]);
        }
    }
    out
}

/// `GET /api/jobs/{id}/layer.png?layer=…&frame=…`: the layer as it stands: the tiles in so far
/// (the rest transparent) while the frame is assembled, in memory or in its scratch file on
/// disk; the outputs once done. 409 for a frame too large for a live view, a failed or
/// cancelled job, or a layer the job does not have.
pub(super) async fn layer_png(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
    Query(view): Query<View>,
) -> Result<Response, ApiError> {
    let (_, job, layer, frame) = viewed(&app, &uri, &headers, &id, &view)?;
    let detail = app.hub.job_detail(job, false)?;
    let (w, h) = (detail.status.width, detail.status.height);
    if frame >= detail.status.progress.frames_total.max(1) {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!(
                "the job has {} frame(s); there is no frame {frame}",
                detail.status.progress.frames_total.max(1)
            ),
        ));
    }
    if u64::from(w) * u64::from(h) > MAX_LIVE_VIEW_PIXELS {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            format!(
                "a {w}×{h} frame is too large for the live view (at most {MAX_LIVE_VIEW_PIXELS} \
                 pixels); download its outputs once it is done"
            ),
        ));
    }
    // One snapshot at a time: each copies the layer (in memory, under the hub's lock, or read
    // from the scratch file) and encodes a PNG of the frame.
    let permit = SNAPSHOTS
        .acquire()
        .await
        .map_err(|e| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string()))?;
    if let Some(pixels) = app.hub.layer_pixels(job, frame, layer)? {
        let png = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            encode_rgba_png(pixels.width, pixels.height, &live_rgba(&pixels, layer))
        })
        .await
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
        return Ok(png_response(png));
    }
    if let Some((path, width, y0)) = app.hub.disk_frame(job, frame)? {
        let (exposure_ev, tone_mapper) = app.hub.job_display(job)?;
        let png = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let mut rgba = Vec::with_capacity(w as usize * h as usize * 4);
            sylva_core::disk_frame::DiskFramebuffer::read_pixels(&path, width, y0, h, |p| {
                rgba.extend_from_slice(&disk_pixel_rgba(p, layer, exposure_ev, tone_mapper));
            })
            .map_err(|e| {
                ApiError::new(
                    StatusCode::CONFLICT,
                    format!("the job's frame cannot be read now (it may have just ended): {e}"),
                )
            })?;
            encode_rgba_png(w, h, &rgba)
        })
        .await
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
        return Ok(png_response(png));
    }
    drop(permit);
    if !detail.status.state.ended() {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "the frame is being encoded; try again in a moment",
        ));
    }
    let outputs = app.hub.outputs(job)?;
    let Some((exr, png)) = outputs.frame(frame as usize) else {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!(
                "the job has {} frame(s); there is no frame {frame}",
                outputs.frames()
            ),
        ));
    };
    if layer == ViewLayer::Combined {
        let path = png.path.clone();
        let bytes = tokio::fs::read(&path).await.map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("reading the PNG: {e}"),
            )
        })?;
        return Ok(png_response(bytes));
    }
    if u64::from(w) * u64::from(h) > MAX_EXR_VIEW_PIXELS {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            format!(
                "a {w}×{h} frame is too large to show its other layers here (at most \
                 {MAX_EXR_VIEW_PIXELS} pixels); download the EXR"
            ),
        ));
    }
    let path = exr.path.clone();
    let permit = EXR_DECODES
        .acquire()
        .await
        .map_err(|e| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string()))?;
    let (exposure_ev, tone_mapper) = app.hub.job_display(job)?;
    let png = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        let pixels = exr_layer(&path, layer)?;
        let rgba: Vec<u8> = pixels
            .values
            .iter()
            .flat_map(|&v| pixel_rgba(v, layer, exposure_ev, tone_mapper))
            .collect();
        encode_rgba_png(pixels.width, pixels.height, &rgba)
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
    Ok(png_response(png))
}

/// Reads one layer of a job's EXR (the names `SYLVA` writes: `direct.*`, `lb.*` or
/// `indirect.*`, `depth.Z`, `normal.*`).
fn exr_layer(path: &std::path::Path, layer: ViewLayer) -> Result<LayerPixels, ApiError> {
    use exr::prelude::*;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_file(path)
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("reading the job's EXR: {e}"),
            )
        })?;
    let size = image.layer_data.size;
    let channel = |name: &str| -> Option<Vec<f32>> {
        image
            .layer_data
            .channel_data
            .list
            .iter()
            .find(|c| c.name.to_string() == name)
            .map(|c| match &c.sample_data {
                FlatSamples::F32(v) => v.clone(),
                FlatSamples::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
                FlatSamples::U32(v) => v.iter().map(|&x| x as f32).collect(),
            })
    };
    let names: Vec<String> = match layer {
        ViewLayer::Combined => vec!["R".into(), "G".into(), "B".into()],
        ViewLayer::Direct => ["R", "G", "B"].map(|c| format!("direct.{c}")).to_vec(),
        ViewLayer::Indirect => {
            let prefix = if channel("lb.R").is_some() {
                "lb"
            } else {
                "indirect"
            };
            ["R", "G", "B"].map(|c| format!("{prefix}.{c}")).to_vec()
        }
        ViewLayer::Depth => vec!["depth.Z".into()],
        ViewLayer::Normal => ["X", "Y", "Z"].map(|c| format!("normal.{c}")).to_vec(),
    };
    let mut planes = Vec::new();
    for name in &names {
        planes.push(channel(name).ok_or_else(|| {
            ApiError::new(
                StatusCode::CONFLICT,
                format!(
                    "this job's EXR has no {name} channel (its lighting model has no such layer)"
                ),
            )
        })?);
    }
    let n = size.area();
    let values = (0..n)
        .map(|i| match planes.len() {
            1 => [planes[0][i], 0.0, 0.0],
            _ => [planes[0][i], planes[1][i], planes[2][i]],
        })
        .collect();
    Ok(LayerPixels {
        width: size.width() as u32,
        height: size.height() as u32,
        values,
        covered: vec![true; n],
        exposure_ev: 0.0,
        tone_mapper: ToneMapper::Aces,
    })
}

/// Streams one output file, checked against its digest as it is read.
fn download(file: &OutputFile, kind: &'static str) -> Result<Response, ApiError> {
    let name = file
        .path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "output".into());
    let handle = std::fs::File::open(&file.path)
        .map_err(|e| ApiError::new(StatusCode::GONE, format!("the output {name} is gone: {e}")))?;
    let stream = crate::service::stream_verified(
        handle,
        file.digest,
        Bytes::from,
        move || tracing::error!(file = %name, "an output file is corrupt"),
    )
    .map(|chunk| chunk.map_err(|s| std::io::Error::other(s.message().to_string())));
    let disposition = format!(
        "attachment; filename=\"{}\"",
        file.path
            .file_name()
            .map(|n| n.to_string_lossy().replace('"', ""))
            .unwrap_or_default()
    );
    Ok((
        [
            (header::CONTENT_TYPE, kind.to_string()),
            (header::CONTENT_LENGTH, file.digest.size_bytes.to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}

/// The output of frame `view.frame` of a finished job, `png` or else EXR.
async fn output(
    app: &App,
    uri: &Uri,
    headers: &HeaderMap,
    id: &str,
    view: &View,
    png: bool,
) -> Result<Response, ApiError> {
    let caller = caller(app, uri, headers)?;
    let job = own_job(app, &caller, id)?;
    let outputs = app.hub.outputs(job)?;
    let frame = view.frame.unwrap_or(0);
    let Some((exr, png_file)) = outputs.frame(frame as usize) else {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!(
                "the job has {} frame(s); there is no frame {frame}",
                outputs.frames()
            ),
        ));
    };
    if png {
        download(png_file, "image/png")
    } else {
        download(exr, "image/x-exr")
    }
}

/// `GET /api/jobs/{id}/image.png?frame=…`: the finished job's PNG.
pub(super) async fn image_png(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
    Query(view): Query<View>,
) -> Result<Response, ApiError> {
    output(&app, &uri, &headers, &id, &view, true).await
}

/// `GET /api/jobs/{id}/image.exr?frame=…`: the finished job's EXR.
pub(super) async fn image_exr(
    State(app): State<App>,
    uri: Uri,
    headers: HeaderMap,
    Path(id): Path<String>,
    Query(view): Query<View>,
) -> Result<Response, ApiError> {
    output(&app, &uri, &headers, &id, &view, false).await
}
