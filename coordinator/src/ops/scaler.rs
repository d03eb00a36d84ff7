//! KEDA's external scaler (`externalscaler.ExternalScaler`) over the hub: the workers' autoscaling
//! signal. The metric is [`METRIC_NAME`], every task of a running job not yet done (waiting for
//! its lighting, queued or running, tiles and lighting solves alike), and the target per worker
//! replica is the trigger's `tasksPerWorker` metadata (default [`DEFAULT_TASKS_PER_WORKER`]), so
//! KEDA runs ⌈outstanding ÷ tasksPerWorker⌉ workers (within the ScaledObject's bounds). The
//! scaler is active while anything is outstanding: an idle farm scales to zero.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use sylva_proto::externalscaler::{
    self as pb, external_scaler_server::ExternalScaler, GetMetricSpecResponse, GetMetricsRequest,
    GetMetricsResponse, IsActiveResponse, MetricSpec, MetricValue, ScaledObjectRef,
};
use tokio::sync::watch;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use super::OpsShared;

/// The metric's name in `GetMetricSpec` and `GetMetrics`.
pub const METRIC_NAME: &str = "sylva_outstanding_tasks";
/// The target of outstanding tasks per worker replica when the trigger names none: the credits
/// a wgpu worker keeps in flight.
pub const DEFAULT_TASKS_PER_WORKER: i64 = 32;
/// The largest `tasksPerWorker` accepted.
const MAX_TASKS_PER_WORKER: i64 = 1_000_000;
/// How often `StreamIsActive` looks at the queue.
const STREAM_POLL: Duration = Duration::from_millis(500);

/// The `tasksPerWorker` of a trigger's metadata: a positive integer, or the default.
fn tasks_per_worker(object: &ScaledObjectRef) -> Result<i64, Status> {
    let Some(text) = object.scaler_metadata.get("tasksPerWorker") else {
        return Ok(DEFAULT_TASKS_PER_WORKER);
    };
    match text.trim().parse::<i64>() {
        Ok(n) if (1..=MAX_TASKS_PER_WORKER).contains(&n) => Ok(n),
        _ => Err(Status::invalid_argument(format!(
            "ScaledObject {}/{}: tasksPerWorker must be an integer from 1 to \
             {MAX_TASKS_PER_WORKER}, not {text:?}",
            object.namespace, object.name
        ))),
    }
}

/// The scaler service.
pub(crate) struct Scaler {
    pub(crate) shared: Arc<OpsShared>,
}

impl Scaler {
    fn outstanding(&self) -> Result<i64, Status> {
        let hub = self.shared.hub().ok_or_else(|| {
            Status::unavailable("the coordinator is still opening its state; ask again shortly")
        })?;
        Ok(i64::try_from(hub.task_counts().outstanding()).unwrap_or(i64::MAX))
    }
}

type ActiveStream = Pin<Box<dyn Stream<Item = Result<IsActiveResponse, Status>> + Send>>;

#[tonic::async_trait]
impl ExternalScaler for Scaler {
    async fn is_active(
        &self,
        req: Request<ScaledObjectRef>,
    ) -> Result<Response<IsActiveResponse>, Status> {
        tasks_per_worker(req.get_ref())?;
        Ok(Response::new(IsActiveResponse {
            result: self.outstanding()? > 0,
        }))
    }

    type StreamIsActiveStream = ActiveStream;

    async fn stream_is_active(
        &self,
        req: Request<ScaledObjectRef>,
    ) -> Result<Response<Self::StreamIsActiveStream>, Status> {
        tasks_per_worker(req.get_ref())?;
        let shared = Arc::clone(&self.shared);
        let mut stop: watch::Receiver<bool> = shared.stop.subscribe();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            let mut last = None;
            let mut tick = tokio::time::interval(STREAM_POLL);
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    _ = stop.changed() => return,
                    // KEDA hung up: stop looking.
                    _ = tx.closed() => return,
                }
                let Some(hub) = shared.hub() else { continue };
                let active = hub.task_counts().outstanding() > 0;
                if last != Some(active) {
                    last = Some(active);
                    if tx
                        .send(Ok(IsActiveResponse { result: active }))
                        .await
                        .is_err()
                    {
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn get_metric_spec(
        &self,
        req: Request<ScaledObjectRef>,
    ) -> Result<Response<GetMetricSpecResponse>, Status> {
        let target = tasks_per_worker(req.get_ref())?;
        Ok(Response::new(GetMetricSpecResponse {
            metric_specs: vec![MetricSpec {
                metric_name: METRIC_NAME.into(),
                target_size: target,
                target_size_float: target as f64,
            }],
        }))
    }

    async fn get_metrics(
        &self,
        req: Request<GetMetricsRequest>,
    ) -> Result<Response<GetMetricsResponse>, Status> {
        let req = req.into_inner();
        let object = req.scaled_object_ref.unwrap_or_default();
        tasks_per_worker(&object)?;
        // KEDA may prefix the name it was given (`s0-sylva_outstanding_tasks`); answer in its
        // words.
        if !req.metric_name.ends_with(METRIC_NAME) {
            return Err(Status::not_found(format!(
                "no metric {:?}: this scaler serves {METRIC_NAME}",
                req.metric_name
            )));
        }
        let value = self.outstanding()?;
        Ok(Response::new(GetMetricsResponse {
            metric_values: vec![MetricValue {
                metric_name: req.metric_name,
                metric_value: value,
                metric_value_float: value as f64,
            }],
        }))
    }
}

/// The generated server around a [`Scaler`].
pub(crate) fn server(
    shared: Arc<OpsShared>,
) -> pb::external_scaler_server::ExternalScalerServer<Scaler> {
    pb::external_scaler_server::ExternalScalerServer::new(Scaler { shared })
}
