//! Authentication and roles over real sockets: a coordinator with tokens on 127.0.0.1, workers and
//! clients presenting (or not) their bearer tokens. Each role is allowed what it may do and refused
//! the rest with UNAUTHENTICATED (no or unknown token) or PERMISSION_DENIED (the wrong role, or
//! another user's job); job ids cannot be guessed from one another.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use sylva_coordinator::client::{self, GrpcClient, RenderApi};
use sylva_proto::auth::Credentials;
use sylva_proto::v1::{self, blob_service_client::BlobServiceClient};
use sylva_tests::tokens::{config, token, ADMIN, ALICE, BOB, WORKER};
use sylva_tests::{reference_render, tiny_tree_scene, within, Farm};
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::Backend;

fn cpu() -> Arc<dyn Backend> {
    Arc::new(CpuBackend::new(Some(1)).unwrap())
}

async fn submit_as(c: &mut GrpcClient, scene: &std::path::Path) -> String {
    let blobs = client::read_scene_blobs(scene).unwrap();
    client::upload_missing(c, &blobs).await.unwrap();
    c.submit_job(client::submit_request(&blobs, "auth test"))
        .await
        .unwrap()
        .job_id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn each_role_is_allowed_its_calls_and_refused_the_others() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    // The farm's own listings (its connection checks) use the admin token.
    let mut farm = Farm::start_with(config(), token(ADMIN)).await.unwrap();
    farm.spawn_worker_with(cpu(), &token(WORKER)).unwrap();
    within(farm.wait_for_connected(1)).await.unwrap();

    // No token, or an unknown one: UNAUTHENTICATED, and the token is not echoed.
    let mut anonymous = GrpcClient::connect(&farm.url).await.unwrap();
    let e = anonymous.list_jobs().await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e:?}");
    let mut stranger = farm
        .client_with(&token("not-a-token-of-this-farm"))
        .await
        .unwrap();
    let e = stranger.list_jobs().await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e:?}");
    assert!(!e.message().contains("not-a-token"), "{}", e.message());

    // A worker token may not use RenderService.
    let mut as_worker = farm.client_with(&token(WORKER)).await.unwrap();
    let e = as_worker.list_jobs().await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");

    // Alice submits and gets her image, rendered by the worker with the worker token.
    let mut alice = farm.client_with(&token(ALICE)).await.unwrap();
    let job = within(submit_as(&mut alice, &scene)).await;
    let status = within(client::watch_until_done(&mut alice, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32, "{status:?}");
    let png = within(client::fetch_output(&mut alice, &job, "png"))
        .await
        .unwrap();
    assert_eq!(png, reference_render(&scene).unwrap().1);

    // Bob neither sees nor touches Alice's job; the admin does.
    let mut bob = farm.client_with(&token(BOB)).await.unwrap();
    for e in [
        bob.get_job(&job).await.unwrap_err(),
        bob.cancel_job(&job).await.unwrap_err(),
        bob.fetch_result(&job, "png").await.unwrap_err(),
        bob.watch_job(&job, false).await.unwrap_err(),
    ] {
        assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
        assert!(e.message().contains("another user"), "{}", e.message());
    }
    assert!(bob.list_jobs().await.unwrap().jobs.is_empty());
    assert_eq!(alice.list_jobs().await.unwrap().jobs.len(), 1);
    let mut admin = farm.client_with(&token(ADMIN)).await.unwrap();
    assert_eq!(admin.get_job(&job).await.unwrap().job_id, job);
    assert_eq!(admin.list_jobs().await.unwrap().jobs.len(), 1);

    // A submitter may upload but not read blobs; a worker may read but not upload.
    let blobs = client::read_scene_blobs(&scene).unwrap();
    let read = |t: &str| {
        let channel = tonic::transport::Endpoint::from_shared(farm.url.clone())
            .unwrap()
            .connect_lazy();
        let mut c = BlobServiceClient::with_interceptor(channel, token(t).token);
        let digest = blobs.scene.to_proto();
        async move {
            c.read(v1::ReadRequest {
                digest: Some(digest),
            })
            .await
            .map(|_| ())
        }
    };
    assert_eq!(
        read(ALICE).await.unwrap_err().code(),
        tonic::Code::PermissionDenied
    );
    read(WORKER).await.unwrap();
    let e = client::upload_missing(&mut as_worker, &blobs)
        .await
        .unwrap_err();
    assert!(e.to_string().contains("PermissionDenied"), "{e}");
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_without_a_worker_token_cannot_connect_and_says_why() {
    let mut farm = Farm::start(config()).await.unwrap();
    let none = farm.spawn_worker_with(cpu(), &Credentials::none()).unwrap();
    let submitter = farm.spawn_worker_with(cpu(), &token(ALICE)).unwrap();
    for index in [none, submitter] {
        let e = within(farm.worker(index).join()).await.unwrap_err();
        let message = e.to_string();
        assert!(message.contains("refused this worker"), "{message}");
        assert!(message.contains("token"), "{message}");
    }
    let mut admin = farm.client_with(&token(ADMIN)).await.unwrap();
    assert!(admin.list_jobs().await.unwrap().workers.is_empty());
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn job_ids_carry_128_unguessable_bits_and_a_forged_id_is_not_found() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 16, 16, 16, 1).unwrap();
    let farm = Farm::start(config()).await.unwrap();
    let mut alice = farm.client_with(&token(ALICE)).await.unwrap();
    let first = within(submit_as(&mut alice, &scene)).await;
    let second = within(submit_as(&mut alice, &scene)).await;
    for id in [&first, &second] {
        let tag = id.rsplit('-').next().unwrap();
        assert_eq!(tag.len(), 32, "{id}: 128 bits in hex");
        assert!(tag.bytes().all(|b| b.is_ascii_hexdigit()), "{id}");
    }
    assert_ne!(
        first.rsplit('-').next(),
        second.rsplit('-').next(),
        "two jobs share a tag"
    );
    // The number of the next job with the tag of this one is not a job.
    let number: u64 = second.split('-').nth(1).unwrap().parse().unwrap();
    let forged = format!("job-{}-{}", number + 1, second.rsplit('-').next().unwrap());
    let e = alice.get_job(&forged).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");
    farm.shutdown().await.unwrap();
}
