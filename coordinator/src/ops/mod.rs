//! The coordinator's operations edge, for the cluster around it rather than its users:
//!
//! - gRPC health (`grpc.health.v1.Health`, tonic-health): NOT_SERVING until the hub has opened
//!   its data folder and state database and recovered its jobs, SERVING while it runs, and
//!   NOT_SERVING again once it shuts down. Served on the main port (no token needed) and on the
//!   ops port;
//! - KEDA's external scaler ([`scaler`]) on the ops port;
//! - gRPC server reflection (tonic-reflection) of sylva's services on the main port
//!   ([`reflection_service`]);
//! - Prometheus metrics ([`metrics`]), served over HTTP by `sylva_proto::metrics_http`.
//!
//! The ops port (`--ops-listen`) is plaintext and takes no token: Kubernetes' gRPC probes and
//! KEDA cannot present either. It answers only health and the queue depth, never a job, a blob
//! or a worker's name, and belongs on a cluster-internal address (docs/operations.md).

pub mod metrics;
pub mod scaler;

use std::future::Future;
use std::sync::{Arc, OnceLock};

use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_stream::wrappers::TcpListenerStream;
use tonic_health::pb::health_server::HealthServer;
use tonic_health::server::{HealthReporter, HealthService};
use tonic_health::ServingStatus;

use crate::hub::Hub;

/// The services whose health is reported besides the server as a whole (`""`).
pub const HEALTH_SERVICES: [&str; 3] = [
    "sylva.v1.RenderService",
    "sylva.v1.WorkerService",
    "sylva.v1.BlobService",
];

/// What the ops services share: the hub once it is ready, the health statuses, and a stop flag.
pub(crate) struct OpsShared {
    hub: OnceLock<Arc<Hub>>,
    health: HealthReporter,
    pub(crate) stop: watch::Sender<bool>,
}

impl OpsShared {
    /// The hub, once it is ready.
    pub(crate) fn hub(&self) -> Option<&Arc<Hub>> {
        self.hub.get()
    }
}

/// The coordinator's health statuses and ops services; clones share them.
#[derive(Clone)]
pub struct Ops {
    shared: Arc<OpsShared>,
}

impl Default for Ops {
    fn default() -> Self {
        Self::new()
    }
}

impl Ops {
    /// Ops services reporting NOT_SERVING until [`Ops::ready`].
    pub fn new() -> Self {
        let health = HealthReporter::new();
        let not_serving = health.clone();
        // A fresh reporter's statuses are in memory behind an async lock no one else holds
        // yet, so setting them cannot wait: poll the future once, without a runtime.
        set_all_now(&not_serving, ServingStatus::NotServing);
        let (stop, _) = watch::channel(false);
        Self {
            shared: Arc::new(OpsShared {
                hub: OnceLock::new(),
                health,
                stop,
            }),
        }
    }

    /// Reports SERVING for the server and each service, and answers the scaler from `hub`.
    pub async fn ready(&self, hub: &Arc<Hub>) {
        let _ = self.shared.hub.set(Arc::clone(hub));
        set_all(&self.shared.health, ServingStatus::Serving).await;
    }

    /// Reports NOT_SERVING (the coordinator is shutting down) and ends the scaler's streams.
    pub async fn stopping(&self) {
        set_all(&self.shared.health, ServingStatus::NotServing).await;
        let _ = self.shared.stop.send(true);
    }

    /// The health service over these statuses, for a gRPC server.
    pub fn health_service(&self) -> HealthServer<HealthService> {
        HealthServer::new(HealthService::from_health_reporter(
            self.shared.health.clone(),
        ))
    }

    /// Serves health and the KEDA scaler on `listener` (plaintext, no tokens) until `shutdown`.
    pub async fn serve(
        &self,
        listener: TcpListener,
        shutdown: impl Future<Output = ()> + Send,
    ) -> Result<(), tonic::transport::Error> {
        tonic::transport::Server::builder()
            .add_service(self.health_service())
            .add_service(scaler::server(Arc::clone(&self.shared)))
            .serve_with_incoming_shutdown(TcpListenerStream::new(listener), shutdown)
            .await
    }
}

async fn set_all(health: &HealthReporter, status: ServingStatus) {
    health.set_service_status("", status).await;
    for service in HEALTH_SERVICES {
        health.set_service_status(service, status).await;
    }
}

/// [`set_all`] on a reporter no task uses yet: its lock is free, so the future completes on its
/// first poll.
fn set_all_now(health: &HealthReporter, status: ServingStatus) {
    let mut future = std::pin::pin!(set_all(health, status));
    let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
    let done = future.as_mut().poll(&mut cx).is_ready();
    debug_assert!(done, "a fresh health reporter's lock is free");
}

/// gRPC server reflection (v1 and v1alpha, for older tools) of sylva's three services and health.
pub fn reflection_service() -> Result<
    (
        tonic_reflection::server::v1::ServerReflectionServer<
            impl tonic_reflection::server::v1::ServerReflection,
        >,
        tonic_reflection::server::v1alpha::ServerReflectionServer<
            impl tonic_reflection::server::v1alpha::ServerReflection,
        >,
    ),
    tonic_reflection::server::Error,
> {
    let builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(sylva_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    Ok((builder().build_v1()?, builder().build_v1alpha()?))
}
