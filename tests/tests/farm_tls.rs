//! TLS over real sockets, with certificates made in the test (rcgen): a farm whose coordinator
//! serves TLS renders the same image as the direct render, clients that speak plain text or trust
//! another CA are refused, and with mutual TLS a worker without a client certificate signed by the
//! coordinator's client CA cannot connect.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use sylva_coordinator::client::{GrpcClient, RenderApi};
use sylva_coordinator::{CoordinatorConfig, ServerTls};
use sylva_proto::auth::Credentials;
use sylva_proto::tls::ClientTls;
use sylva_tests::certs::TestCa as Ca;
use sylva_tests::{reference_render, tiny_tree_scene, within, Farm};
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::Backend;

fn tls_config(server: &Ca, client_ca: Option<&Ca>) -> CoordinatorConfig {
    let (cert_pem, key_pem) = server.issue(&["localhost", "127.0.0.1"]).unwrap();
    CoordinatorConfig {
        tls: Some(ServerTls {
            cert_pem,
            key_pem,
            client_ca_pem: client_ca.map(Ca::pem),
        }),
        ..CoordinatorConfig::default()
    }
}

fn trusting(ca: &Ca, identity: Option<(Vec<u8>, Vec<u8>)>) -> Credentials {
    Credentials {
        token: Default::default(),
        tls: ClientTls::from_pem(Some(ca.pem()), identity),
    }
}

fn cpu() -> Arc<dyn Backend> {
    Arc::new(CpuBackend::new(Some(1)).unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_farm_over_tls_renders_the_direct_image_and_refuses_plain_or_untrusting_clients() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    let ca = Ca::new().unwrap();
    let mut farm = Farm::start_with(tls_config(&ca, None), trusting(&ca, None))
        .await
        .unwrap();
    assert!(farm.url.starts_with("https://"), "{}", farm.url);
    farm.add_cpu_worker(1).await.unwrap();
    let (_, exr, png) = within(farm.render(&scene)).await.unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    assert_eq!((exr, png), (ref_exr, ref_png));

    // Plain text to the TLS port, and TLS trusting another CA, get nowhere.
    let plain = farm.url.replacen("https://", "http://", 1);
    let refused = match GrpcClient::connect(&plain).await {
        Ok(mut c) => c.list_jobs().await.is_err(),
        Err(_) => true,
    };
    assert!(refused, "a plain-text client was served");
    let stranger = Ca::new().unwrap();
    assert!(
        GrpcClient::connect_with(&farm.url, &trusting(&stranger, None))
            .await
            .is_err(),
        "a client trusting another CA connected"
    );
    // An https URL without a CA is a clear local error.
    let e = GrpcClient::connect_with(&farm.url, &Credentials::none())
        .await
        .err()
        .unwrap();
    assert!(e.to_string().contains("--ca"), "{e}");
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mutual_tls_admits_only_workers_with_a_certificate_of_the_client_ca() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 32, 32, 16, 1).unwrap();
    let (server_ca, client_ca) = (Ca::new().unwrap(), Ca::new().unwrap());
    let with_cert = trusting(
        &server_ca,
        Some(client_ca.issue(&["render-node-1"]).unwrap()),
    );
    let mut farm = Farm::start_with(tls_config(&server_ca, Some(&client_ca)), with_cert.clone())
        .await
        .unwrap();
    // Without a client certificate, and with one from another CA: refused at the handshake.
    let bare = farm
        .spawn_worker_with(cpu(), &trusting(&server_ca, None))
        .unwrap();
    let foreign = farm
        .spawn_worker_with(
            cpu(),
            &trusting(&server_ca, Some(Ca::new().unwrap().issue(&["x"]).unwrap())),
        )
        .unwrap();
    for index in [bare, foreign] {
        let e = within(farm.worker(index).join()).await.unwrap_err();
        assert!(
            e.to_string().contains("cannot reach the coordinator"),
            "{e}"
        );
    }
    // With one: it renders.
    farm.add_cpu_worker(1).await.unwrap();
    let (_, _, png) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(png, reference_render(&scene).unwrap().1);
    farm.shutdown().await.unwrap();
}
