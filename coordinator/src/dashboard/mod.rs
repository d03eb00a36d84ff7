//! The web dashboard: a window onto the farm in a browser, served by the coordinator on its own
//! HTTP port (`sylva coordinator --http-listen`), with the same tokens and TLS as the gRPC API.
//!
//! - `session.rs`: logging in with a token (kept server-side; the browser holds only a random
//!   session id in an `HttpOnly`, `SameSite=Strict` cookie), who the caller is, and the checks on
//!   every request that changes something (JSON bodies, same origin).
//! - `api.rs`: jobs, one job, workers, cancelling, checking and submitting a scene, as JSON.
//! - `live.rs`: the live view: a job's tiles pushed as server-sent events as they finish (only
//!   while a viewer is connected), a layer of the frame as it stands, and the finished outputs.
//! - `assets/`: the page itself (plain HTML, CSS and JavaScript, no build step), embedded in the
//!   binary.
//!
//! Everything goes through the [`Hub`], as the gRPC services do, with the same role and ownership
//! rules: a `submit` token sees and cancels its own jobs, an `admin` every job; `worker` tokens
//! may not log in. docs/dashboard.md explains its use.

use std::future::Future;
use std::sync::Arc;

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;

use crate::config::ServerTls;
use crate::error::CoordinatorError;
use crate::hub::Hub;

mod api;
mod live;
mod session;

pub use session::SESSION_COOKIE;

/// The dashboard's shared state: the hub and the logged-in sessions.
#[derive(Clone)]
struct App {
    hub: Arc<Hub>,
    sessions: Arc<session::Sessions>,
    /// Whether the page is served over TLS (cookies are then `Secure`).
    tls: bool,
    /// Flips to true at shutdown, ending the event streams.
    stop: tokio::sync::watch::Receiver<bool>,
}

/// Why the dashboard could not be served.
#[derive(Debug, thiserror::Error)]
pub enum DashboardError {
    /// The TLS configuration was refused.
    #[error("dashboard TLS: {0}")]
    Tls(#[from] tonic::transport::Error),
}

/// Serves the dashboard for `hub` on `listener` (TLS with `tls`, as the gRPC port) until
/// `shutdown` resolves.
pub async fn serve(
    hub: Arc<Hub>,
    listener: TcpListener,
    tls: Option<&ServerTls>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), DashboardError> {
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    let app = App {
        hub,
        sessions: Arc::new(session::Sessions::default()),
        tls: tls.is_some(),
        stop,
    };
    let mut server = tonic::transport::Server::builder().accept_http1(true);
    if let Some(tls) = tls {
        server = server.tls_config(tls.server_config())?;
    }
    let closing = async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    };
    server
        .add_routes(tonic::service::Routes::from(router(app)))
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), closing)
        .await?;
    Ok(())
}

/// Every route of the page and its API.
fn router(app: App) -> Router {
    Router::new()
        .route("/", get(|| async { page(Asset::Index) }))
        .route("/app.js", get(|| async { page(Asset::Script) }))
        .route("/style.css", get(|| async { page(Asset::Style) }))
        .route("/favicon.svg", get(|| async { page(Asset::Icon) }))
        .route("/api/login", post(session::login))
        .route("/api/logout", post(session::logout))
        .route("/api/session", get(session::current))
        .route("/api/jobs", get(api::jobs))
        .route("/api/jobs/{id}", get(api::job))
        .route("/api/jobs/{id}/cancel", post(api::cancel))
        .route("/api/jobs/{id}/events", get(live::events))
        .route("/api/jobs/{id}/layer.png", get(live::layer_png))
        .route("/api/jobs/{id}/image.png", get(live::image_png))
        .route("/api/jobs/{id}/image.exr", get(live::image_exr))
        .route("/api/workers", get(api::workers))
        .route("/api/check", post(api::check))
        .route("/api/submit", post(api::submit))
        .fallback(|| async { ApiError::new(StatusCode::NOT_FOUND, "no such page").into_response() })
        // Bodies are read by the handlers with their own limits (`session::json_body`).
        .layer(axum::extract::DefaultBodyLimit::disable())
        .layer(axum::middleware::map_response(security_headers))
        .with_state(app)
}

/// The page's files, embedded in the binary.
#[derive(Clone, Copy)]
enum Asset {
    Index,
    Script,
    Style,
    Icon,
}

/// One of the page's files with its type; the page is never cached stale.
fn page(asset: Asset) -> Response {
    let (body, kind): (&'static str, &'static str) = match asset {
        Asset::Index => (
            include_str!("assets/index.html"),
            "text/html; charset=utf-8",
        ),
        Asset::Script => (
            include_str!("assets/app.js"),
            "text/javascript; charset=utf-8",
        ),
        Asset::Style => (include_str!("assets/style.css"), "text/css; charset=utf-8"),
        Asset::Icon => (include_str!("assets/favicon.svg"), "image/svg+xml"),
    };
    (
        [
            (header::CONTENT_TYPE, kind),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

/// Headers on every answer: the page runs only its own script and styles, cannot be framed,
/// and sends no referrer.
async fn security_headers(mut response: Response) -> Response {
    let h = response.headers_mut();
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; \
             script-src 'self'; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; \
             form-action 'self'",
        ),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    response
}

/// An error answer: an HTTP status and a JSON body `{"error": message}`.
#[derive(Debug)]
pub(crate) struct ApiError {
    status: StatusCode,
    message: String,
}

impl ApiError {
    fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (
            self.status,
            axum::Json(serde_json::json!({ "error": self.message })),
        )
            .into_response()
    }
}

impl From<CoordinatorError> for ApiError {
    fn from(e: CoordinatorError) -> Self {
        tonic::Status::from(e).into()
    }
}

impl From<tonic::Status> for ApiError {
    /// The HTTP status of a gRPC one, with its message.
    fn from(s: tonic::Status) -> Self {
        use tonic::Code;
        let status = match s.code() {
            Code::InvalidArgument | Code::OutOfRange => StatusCode::BAD_REQUEST,
            Code::NotFound => StatusCode::NOT_FOUND,
            Code::PermissionDenied => StatusCode::FORBIDDEN,
            Code::Unauthenticated => StatusCode::UNAUTHORIZED,
            Code::FailedPrecondition | Code::AlreadyExists | Code::Aborted => StatusCode::CONFLICT,
            Code::ResourceExhausted => StatusCode::PAYLOAD_TOO_LARGE,
            Code::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        Self::new(status, s.message())
    }
}
