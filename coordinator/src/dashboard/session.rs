//! Who is using the dashboard. Logging in presents a token once (`POST /api/login`, checked by
//! the coordinator's [`TokenTable`](crate::auth::TokenTable) as a gRPC call's would be); the
//! browser then holds only a random 256-bit session id in the `sylva_session` cookie
//! (`HttpOnly`, `SameSite=Strict`, `Secure` over TLS, never in a URL), which maps here to the
//! token's name and role for [`SESSION_LIFETIME`]. Sessions live in memory: a restarted
//! coordinator asks everyone to log in again.
//!
//! Requests that change something must send JSON (`Content-Type: application/json`, which a
//! cross-site form cannot) and, when the browser says where they come from (`Origin`), come
//! from the dashboard's own origin.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::de::DeserializeOwned;
use serde::Deserialize;

use super::{ApiError, App};
use crate::auth::{Caller, Role};

/// The session cookie's name.
pub const SESSION_COOKIE: &str = "sylva_session";

/// How long a session lasts after logging in.
pub const SESSION_LIFETIME: Duration = Duration::from_secs(12 * 3600);

/// The most sessions kept at once; logging in beyond it drops the oldest.
const MAX_SESSIONS: usize = 10_000;

/// The largest login body, bytes.
const MAX_LOGIN_BYTES: usize = 4096;

/// Logged-in sessions by id.
#[derive(Default)]
pub(super) struct Sessions {
    by_id: Mutex<HashMap<String, Session>>,
}

struct Session {
    caller: Caller,
    started: Instant,
}

impl Sessions {
    /// A new session for `caller`; returns its id.
    fn open(&self, caller: Caller) -> String {
        let mut bytes = [0u8; 32];
        getrandom::fill(&mut bytes).expect("the operating system's random source is unavailable");
        let id = hex::encode(bytes);
        let now = Instant::now();
        let mut map = self.by_id.lock().unwrap_or_else(|p| p.into_inner());
        map.retain(|_, s| now.duration_since(s.started) < SESSION_LIFETIME);
        if map.len() >= MAX_SESSIONS {
            if let Some(oldest) = map
                .iter()
                .min_by_key(|(_, s)| s.started)
                .map(|(k, _)| k.clone())
            {
                map.remove(&oldest);
            }
        }
        map.insert(
            id.clone(),
            Session {
                caller,
                started: now,
            },
        );
        id
    }

    /// The caller of a live session `id`.
    fn get(&self, id: &str) -> Option<Caller> {
        let map = self.by_id.lock().unwrap_or_else(|p| p.into_inner());
        map.get(id)
            .filter(|s| s.started.elapsed() < SESSION_LIFETIME)
            .map(|s| s.caller.clone())
    }

    fn close(&self, id: &str) {
        self.by_id
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(id);
    }
}

/// The session id in a request's cookies.
fn session_id(headers: &HeaderMap) -> Option<&str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(name, _)| *name == SESSION_COOKIE)
        .map(|(_, value)| value)
}

/// The caller of a dashboard request: anonymous in open mode, else its session's; 401 without
/// a live session.
pub(super) fn caller(app: &App, headers: &HeaderMap) -> Result<Caller, ApiError> {
    if app.hub.config().tokens.is_open() {
        return Ok(Caller::anonymous());
    }
    session_id(headers)
        .and_then(|id| app.sessions.get(id))
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::UNAUTHORIZED,
                "log in with a submit or admin token first",
            )
        })
}

/// The caller of a request that changes something, after the checks against cross-site
/// requests ([`same_origin`]).
pub(super) fn acting_caller(app: &App, headers: &HeaderMap) -> Result<Caller, ApiError> {
    same_origin(headers)?;
    caller(app, headers)
}

/// Refuses a request whose `Origin` is not the host it was sent to.
fn same_origin(headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(origin) = headers.get(header::ORIGIN).and_then(|v| v.to_str().ok()) else {
        return Ok(());
    };
    let host = headers
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let origin_host = origin.split_once("://").map_or(origin, |(_, rest)| rest);
    if origin_host == host {
        Ok(())
    } else {
        Err(ApiError::new(
            StatusCode::FORBIDDEN,
            format!("a request from {origin} may not act on the dashboard at {host}"),
        ))
    }
}

/// Reads a JSON body of at most `limit` bytes into `T`, with errors naming what is wrong.
pub(super) async fn json_body<T: DeserializeOwned>(
    headers: &HeaderMap,
    body: axum::body::Body,
    limit: usize,
) -> Result<T, ApiError> {
    let json = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if !json {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "send the body as JSON (Content-Type: application/json)",
        ));
    }
    let bytes = axum::body::to_bytes(body, limit).await.map_err(|_| {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!(
                "the request body is larger than the {} MiB this call takes",
                limit as f64 / (1 << 20) as f64
            ),
        )
    })?;
    serde_json::from_slice(&bytes)
        .map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, format!("malformed request: {e}")))
}

#[derive(Deserialize)]
pub(super) struct Login {
    token: String,
}

/// `POST /api/login`: checks the token and opens a session.
pub(super) async fn login(
    State(app): State<App>,
    headers: HeaderMap,
    body: axum::body::Body,
) -> Result<Response, ApiError> {
    same_origin(&headers)?;
    let Login { token } = json_body(&headers, body, MAX_LOGIN_BYTES).await?;
    let caller = app.hub.config().tokens.authenticate_token(token.trim())?;
    if caller.role == Role::Worker {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            format!(
                "{:?} is a worker token; log in with a submit or admin token",
                caller.name
            ),
        ));
    }
    tracing::info!(name = %caller.name, role = caller.role.as_str(), "dashboard login");
    let body = who(&caller, app.hub.config().tokens.is_open());
    let id = app.sessions.open(caller);
    let secure = if app.tls { "; Secure" } else { "" };
    let cookie = format!(
        "{SESSION_COOKIE}={id}; Path=/; HttpOnly; SameSite=Strict; Max-Age={}{secure}",
        SESSION_LIFETIME.as_secs()
    );
    Ok(([(header::SET_COOKIE, cookie)], Json(body)).into_response())
}

/// `POST /api/logout`: ends the session.
pub(super) async fn logout(State(app): State<App>, headers: HeaderMap) -> Response {
    if let Some(id) = session_id(&headers) {
        app.sessions.close(id);
    }
    let cookie = format!("{SESSION_COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0");
    ([(header::SET_COOKIE, cookie)], StatusCode::NO_CONTENT).into_response()
}

/// `GET /api/session`: who is logged in.
pub(super) async fn current(
    State(app): State<App>,
    headers: HeaderMap,
) -> Result<Json<serde_json::Value>, ApiError> {
    let caller = caller(&app, &headers)?;
    Ok(Json(who(&caller, app.hub.config().tokens.is_open())))
}

fn who(caller: &Caller, open: bool) -> serde_json::Value {
    serde_json::json!({
        "name": caller.name,
        "role": caller.role.as_str(),
        "open": open,
    })
}
