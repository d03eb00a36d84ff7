//! The coordinator's operations edge over real sockets: gRPC health on the ops port (NOT_SERVING
//! before the hub is ready and after shutdown) and on the main port without a token, server
//! reflection listing sylva's services, KEDA's external scaler answering as the queue fills and
//! drains, and the Prometheus metrics of coordinator and worker after a job.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;
use std::time::Duration;

use sylva_coordinator::auth::TokenTable;
use sylva_coordinator::client::{self, GrpcClient, RenderApi};
use sylva_coordinator::ops::Ops;
use sylva_coordinator::{Coordinator, CoordinatorConfig};
use sylva_proto::auth::{BearerToken, Credentials};
use sylva_proto::externalscaler::{
    external_scaler_client::ExternalScalerClient, GetMetricsRequest, ScaledObjectRef,
};
use sylva_proto::metrics_http;
use sylva_proto::v1;
use sylva_tests::{tiny_tree_scene, within};
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::Backend;
use sylva_worker::local_farm::{link_with, scene_cache_in, LocalWorker};
use sylva_worker::runner::WorkerConfig;
use tokio::net::TcpListener;
use tokio_stream::StreamExt as _;
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

async fn channel(addr: std::net::SocketAddr) -> Channel {
    tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap()
}

async fn health(channel: &Channel, service: &str) -> ServingStatus {
    let status = HealthClient::new(channel.clone())
        .check(HealthCheckRequest {
            service: service.into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    ServingStatus::try_from(status).unwrap()
}

fn scaled_object(tasks_per_worker: Option<&str>) -> ScaledObjectRef {
    ScaledObjectRef {
        name: "sylva-workers".into(),
        namespace: "sylva".into(),
        scaler_metadata: tasks_per_worker
            .map(|n| [("tasksPerWorker".to_string(), n.to_string())].into())
            .unwrap_or_default(),
    }
}

async fn outstanding(scaler: &mut ExternalScalerClient<Channel>) -> (bool, i64) {
    let active = scaler
        .is_active(scaled_object(Some("4")))
        .await
        .unwrap()
        .into_inner()
        .result;
    let metrics = scaler
        .get_metrics(GetMetricsRequest {
            scaled_object_ref: Some(scaled_object(Some("4"))),
            metric_name: "s0-sylva_outstanding_tasks".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .metric_values;
    assert_eq!(metrics.len(), 1);
    assert_eq!(metrics[0].metric_name, "s0-sylva_outstanding_tasks");
    assert_eq!(
        metrics[0].metric_value as f64,
        metrics[0].metric_value_float
    );
    (active, metrics[0].metric_value)
}

/// The value of the sample `series` (name and labels, exactly as exported) in `text`.
fn sample(text: &str, series: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
        .unwrap_or_else(|| panic!("no sample {series} in\n{text}"))
        .parse()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn health_scaler_reflection_and_metrics_follow_the_coordinator_and_its_queue() {
    let dir = tempfile::tempdir().unwrap();
    // 64×64 pixels in tiles of 16: 16 tile tasks.
    let scene = tiny_tree_scene(dir.path(), 64, 64, 16, 1).unwrap();

    // The ops port serves before the coordinator exists, and says NOT_SERVING.
    let ops = Ops::new();
    let ops_listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let ops_addr = ops_listener.local_addr().unwrap();
    let (stop_ops, ops_stopped) = tokio::sync::oneshot::channel::<()>();
    let ops_server = {
        let ops = ops.clone();
        tokio::spawn(async move {
            ops.serve(ops_listener, async {
                let _ = ops_stopped.await;
            })
            .await
        })
    };
    let ops_channel = channel(ops_addr).await;
    assert_eq!(health(&ops_channel, "").await, ServingStatus::NotServing);
    let mut scaler = ExternalScalerClient::new(ops_channel.clone());
    let early = scaler.is_active(scaled_object(None)).await.unwrap_err();
    assert_eq!(early.code(), tonic::Code::Unavailable, "{early:?}");

    // The main port has tokens: health and reflection need none, the services do.
    let tokens = TokenTable::from_list(
        "submit:alice:alice-token-0123456789 worker:farm:worker-token-0123456789",
        "test",
    )
    .unwrap();
    let config = CoordinatorConfig {
        tokens: Arc::new(tokens),
        ..CoordinatorConfig::default()
    };
    let coordinator = Coordinator::with_ops(config, ops.clone()).unwrap();
    let hub = Arc::clone(coordinator.hub());
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop_main, main_stopped) = tokio::sync::oneshot::channel::<()>();
    let main_server = tokio::spawn(coordinator.serve(listener, async {
        let _ = main_stopped.await;
    }));
    let main_channel = channel(addr).await;
    within(async {
        while health(&ops_channel, "").await != ServingStatus::Serving {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
    for service in ["", "sylva.v1.RenderService", "sylva.v1.WorkerService"] {
        assert_eq!(health(&main_channel, service).await, ServingStatus::Serving);
    }

    // Reflection lists the three services and health.
    let mut reflection =
        tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient::new(
            main_channel.clone(),
        );
    let request = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            tonic_reflection::pb::v1::server_reflection_request::MessageRequest::ListServices(
                String::new(),
            ),
        ),
    };
    let mut answers = reflection
        .server_reflection_info(tokio_stream::iter(vec![request]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.next().await.unwrap().unwrap();
    let Some(
        tonic_reflection::pb::v1::server_reflection_response::MessageResponse::ListServicesResponse(
            list,
        ),
    ) = answer.message_response
    else {
        panic!("not a list of services: {answer:?}");
    };
    let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
    for name in [
        "sylva.v1.RenderService",
        "sylva.v1.WorkerService",
        "sylva.v1.BlobService",
        "grpc.health.v1.Health",
    ] {
        assert!(names.contains(&name), "{name} missing from {names:?}");
    }

    // The scaler: the spec carries the trigger's target; a bad target is refused.
    let spec = scaler
        .get_metric_spec(scaled_object(Some("4")))
        .await
        .unwrap()
        .into_inner()
        .metric_specs;
    assert_eq!(spec.len(), 1);
    assert_eq!(spec[0].metric_name, "sylva_outstanding_tasks");
    assert_eq!((spec[0].target_size, spec[0].target_size_float), (4, 4.0));
    let default = scaler
        .get_metric_spec(scaled_object(None))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(default.metric_specs[0].target_size, 32);
    for bad in ["0", "-3", "many", "1e9"] {
        let e = scaler
            .get_metric_spec(scaled_object(Some(bad)))
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{bad}: {e:?}");
        assert!(e.message().contains("tasksPerWorker"), "{}", e.message());
    }
    let unknown = scaler
        .get_metrics(GetMetricsRequest {
            scaled_object_ref: Some(scaled_object(None)),
            metric_name: "queue_length".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), tonic::Code::NotFound, "{unknown:?}");

    // An idle farm is inactive; the push stream says so first.
    assert_eq!(outstanding(&mut scaler).await, (false, 0));
    let mut pushed = scaler
        .stream_is_active(scaled_object(None))
        .await
        .unwrap()
        .into_inner();
    let first = within(pushed.next()).await.unwrap().unwrap();
    assert!(!first.result);

    // A job with no worker fills the queue: 16 tiles outstanding, active, pushed at once.
    let credentials = Credentials {
        token: BearerToken::new("alice-token-0123456789", "test").unwrap(),
        ..Credentials::none()
    };
    let mut c = GrpcClient::connect_with(&format!("http://{addr}"), &credentials)
        .await
        .unwrap();
    let blobs = client::read_scene_blobs(&scene).unwrap();
    client::upload_missing(&mut c, &blobs).await.unwrap();
    let job = c
        .submit_job(client::submit_request(&blobs, "ops test"))
        .await
        .unwrap()
        .job_id;
    assert_eq!(outstanding(&mut scaler).await, (true, 16));
    let pushed_active = within(pushed.next()).await.unwrap().unwrap();
    assert!(pushed_active.result, "the stream pushes the change");
    let queued = hub.metrics_text();
    assert_eq!(
        sample(&queued, "sylva_tasks{kind=\"tile\",state=\"queued\"}"),
        16.0
    );
    assert_eq!(sample(&queued, "sylva_jobs{state=\"running\"}"), 1.0);

    // A worker drains it.
    let scenes = scene_cache_in(&dir.path().join("worker"), 1 << 30, 2).unwrap();
    let backend: Arc<dyn Backend> = Arc::new(CpuBackend::new(Some(1)).unwrap());
    let mut worker = LocalWorker::spawn(
        link_with(
            &format!("http://{addr}"),
            &Credentials {
                token: BearerToken::new("worker-token-0123456789", "test").unwrap(),
                ..Credentials::none()
            },
        )
        .unwrap(),
        WorkerConfig {
            name: "ops-worker".into(),
            ..WorkerConfig::default()
        },
        backend,
        scenes,
    );
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32, "{status:?}");
    assert_eq!(outstanding(&mut scaler).await, (false, 0));
    let pushed_idle = within(pushed.next()).await.unwrap().unwrap();
    assert!(!pushed_idle.result, "the stream pushes the drained queue");

    // The coordinator's metrics, scraped over HTTP, count what happened.
    let metrics_listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let metrics_addr = metrics_listener.local_addr().unwrap();
    let scraped_hub = Arc::clone(&hub);
    let metrics_server = tokio::spawn(metrics_http::serve(
        metrics_listener,
        move || scraped_hub.metrics_text(),
        std::future::pending(),
    ));
    let text = within(metrics_http::scrape(metrics_addr)).await.unwrap();
    assert_eq!(
        sample(&text, "sylva_tasks_completed_total{kind=\"tile\"}"),
        16.0
    );
    assert_eq!(
        sample(&text, "sylva_task_latency_seconds_count{kind=\"tile\"}"),
        16.0
    );
    assert!(sample(&text, "sylva_task_latency_seconds_sum{kind=\"tile\"}") > 0.0);
    assert_eq!(
        sample(&text, "sylva_tasks{kind=\"tile\",state=\"queued\"}"),
        0.0
    );
    assert_eq!(sample(&text, "sylva_jobs{state=\"succeeded\"}"), 1.0);
    assert_eq!(
        sample(&text, "sylva_workers{backend=\"cpu\",state=\"idle\"}"),
        1.0
    );
    assert_eq!(
        sample(&text, "sylva_task_failures_total{kind=\"transient\"}"),
        0.0
    );
    assert!(sample(&text, "sylva_blob_store_bytes") > 0.0);
    metrics_server.abort();

    // The worker process's metrics saw the same tiles on its device.
    let worker_text = sylva_worker::metrics::global().text();
    let tiles_on_device: f64 = worker_text
        .lines()
        .filter(|l| l.starts_with("sylva_worker_tasks_total{") && l.contains("kind=\"tile\""))
        .map(|l| l.rsplit(' ').next().unwrap().parse::<f64>().unwrap())
        .sum();
    assert_eq!(tiles_on_device, 16.0, "{worker_text}");
    assert!(worker_text.contains("sylva_worker_scene_preparation_seconds_count 1"));

    // At shutdown health turns NOT_SERVING before the ops port closes.
    worker.kill();
    let _ = stop_main.send(());
    within(main_server).await.unwrap().unwrap();
    assert_eq!(health(&ops_channel, "").await, ServingStatus::NotServing);
    let _ = stop_ops.send(());
    within(ops_server).await.unwrap().unwrap();
}
