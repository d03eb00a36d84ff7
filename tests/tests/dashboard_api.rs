//! The web dashboard's HTTP API over real loopback sockets, on a coordinator with tokens and a
//! CPU worker: logging in (and being refused without a session, with a worker token, from
//! another origin), checking and submitting a scene from the "browser", the live tile stream
//! adding up to the job's PNG, the layers and downloads, the per-tile timings, ownership, the
//! worker list, and cancelling.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;
use std::time::Duration;

use base64::Engine as _;
use serde_json::json;
use sylva_coordinator::client;
use sylva_coordinator::CoordinatorConfig;
use sylva_proto::auth::{BearerToken, Credentials};
use sylva_tests::backend::TestBackend;
use sylva_tests::http::{self, SseStream};
use sylva_tests::tokens::{config, token, ADMIN, ALICE, BOB, WORKER};
use sylva_tests::{tiny_tree_scene, within, Farm};

/// A farm with the dashboard and one CPU worker whose tiles each take at least `delay`.
async fn farm(delay: Duration) -> Farm {
    farm_with(config(), delay).await
}

/// [`farm`] with `config`.
async fn farm_with(config: CoordinatorConfig, delay: Duration) -> Farm {
    let mut farm = Farm::start_with_dashboard(config, token(ADMIN))
        .await
        .unwrap();
    let (backend, _) = TestBackend::cpu().unwrap().tile_delay(delay).build();
    farm.spawn_worker_with(backend, &token(WORKER)).unwrap();
    within(farm.wait_for_connected(1)).await.unwrap();
    farm
}

async fn login(addr: std::net::SocketAddr, token: &str) -> String {
    let r = http::json(addr, "POST", "/api/login", None, &json!({ "token": token }))
        .await
        .unwrap();
    assert_eq!(r.status, 200, "{:?}", String::from_utf8_lossy(&r.body));
    r.cookie().expect("a session cookie")
}

/// The scene text and its mesh as the submit form sends them.
fn scene_request(dir: &std::path::Path, width: u32, name: &str) -> serde_json::Value {
    scene_request_spp(dir, width, 1, name)
}

/// [`scene_request`] at `spp` samples per pixel.
fn scene_request_spp(dir: &std::path::Path, width: u32, spp: u32, name: &str) -> serde_json::Value {
    let path = tiny_tree_scene(dir, width, 32, 8, spp).unwrap();
    let scene = std::fs::read_to_string(&path).unwrap();
    let mesh = std::fs::read(dir.join("tiny_tree.obj")).unwrap();
    json!({
        "name": name,
        "scene": scene,
        "assets": { "tiny_tree.obj": base64::engine::general_purpose::STANDARD.encode(mesh) },
    })
}

/// Reads a job's event stream until `finished`, handing each `tile` event's data to `tile`;
/// returns the final status. Any event but `tile`, `progress` and `finished` fails the test.
async fn tiles_until_finished(
    events: &mut SseStream,
    mut tile: impl FnMut(serde_json::Value),
) -> serde_json::Value {
    within(async {
        loop {
            let e = events
                .next()
                .await
                .unwrap()
                .expect("the stream ends with `finished`");
            match e.event.as_str() {
                "tile" => tile(serde_json::from_str(&e.data).unwrap()),
                "progress" => {}
                "finished" => break serde_json::from_str(&e.data).unwrap(),
                other => panic!("unexpected event {other}: {}", e.data),
            }
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_dashboard_lets_in_only_a_logged_in_submit_or_admin_token() {
    let farm = farm(Duration::ZERO).await;
    let addr = farm.dashboard_addr().unwrap();

    // The page itself is public (it only shows the login form), with a strict policy.
    let page = http::get(addr, "/", None).await.unwrap();
    assert_eq!(page.status, 200);
    assert!(String::from_utf8_lossy(&page.body).contains("<title>sylva farm</title>"));
    let csp = page.header("content-security-policy").unwrap();
    assert!(csp.contains("script-src 'self'"), "{csp}");
    for asset in ["/app.js", "/style.css", "/favicon.svg"] {
        assert_eq!(
            http::get(addr, asset, None).await.unwrap().status,
            200,
            "{asset}"
        );
    }

    // Without a session every API call is refused, with a JSON error.
    for path in ["/api/jobs", "/api/workers", "/api/session"] {
        let r = http::get(addr, path, None).await.unwrap();
        assert_eq!(r.status, 401, "{path}");
        assert!(r.json().unwrap()["error"]
            .as_str()
            .unwrap()
            .contains("log in"));
    }
    let forged = http::get(addr, "/api/jobs", Some("sylva_session=00ff"))
        .await
        .unwrap();
    assert_eq!(forged.status, 401);

    // A wrong token, a worker token, a form post: refused; the token is not echoed.
    let r = http::json(
        addr,
        "POST",
        "/api/login",
        None,
        &json!({ "token": "not-a-token-here" }),
    )
    .await
    .unwrap();
    assert_eq!(r.status, 401);
    assert!(!String::from_utf8_lossy(&r.body).contains("not-a-token"));
    assert!(r.cookie().is_none());
    let r = http::json(
        addr,
        "POST",
        "/api/login",
        None,
        &json!({ "token": WORKER }),
    )
    .await
    .unwrap();
    assert_eq!(r.status, 403, "{:?}", r.json());
    let form = format!("token={ALICE}");
    let r = http::request(
        addr,
        "POST",
        "/api/login",
        &[("Content-Type", "application/x-www-form-urlencoded")],
        form.as_bytes(),
    )
    .await
    .unwrap();
    assert_eq!(r.status, 415);

    // Alice logs in: an HttpOnly, SameSite=Strict cookie holding a session id, not the token.
    let r = http::json(addr, "POST", "/api/login", None, &json!({ "token": ALICE }))
        .await
        .unwrap();
    assert_eq!(r.status, 200);
    assert_eq!(r.json().unwrap()["name"], "alice");
    assert_eq!(r.json().unwrap()["role"], "submit");
    let set_cookie = r.header("set-cookie").unwrap();
    assert!(set_cookie.contains("HttpOnly") && set_cookie.contains("SameSite=Strict"));
    assert!(!set_cookie.contains(ALICE));
    let cookie = r.cookie().unwrap();
    let me = http::get(addr, "/api/session", Some(&cookie))
        .await
        .unwrap();
    assert_eq!(me.json().unwrap()["name"], "alice");

    // A request from another origin may not act with her session.
    let r = http::request(
        addr,
        "POST",
        "/api/check",
        &[
            ("Content-Type", "application/json"),
            ("Cookie", &cookie),
            ("Origin", "http://evil.example"),
        ],
        br#"{"scene": ""}"#,
    )
    .await
    .unwrap();
    assert_eq!(r.status, 403, "{:?}", r.json());

    // Logging out ends the session.
    let r = http::request(addr, "POST", "/api/logout", &[("Cookie", &cookie)], b"")
        .await
        .unwrap();
    assert_eq!(r.status, 204);
    assert_eq!(
        http::get(addr, "/api/jobs", Some(&cookie))
            .await
            .unwrap()
            .status,
        401
    );
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_scene_submitted_from_the_dashboard_streams_its_tiles_into_the_farms_png() {
    let dir = tempfile::tempdir().unwrap();
    let farm = farm(Duration::from_millis(30)).await;
    let addr = farm.dashboard_addr().unwrap();
    let alice = login(addr, ALICE).await;

    // Checking: the errors of `sylva scene check`, with the line.
    let broken = "[camera]\nwidth = 64\nheight = \"tall\"\n";
    let r = http::json(
        addr,
        "POST",
        "/api/check",
        Some(&alice),
        &json!({ "scene": broken }),
    )
    .await
    .unwrap();
    let checked = r.json().unwrap();
    assert_eq!(checked["ok"], false);
    assert_eq!(checked["errors"][0]["line"], 3, "{checked}");
    let request = scene_request(dir.path(), 48, "from the browser");
    let r = http::json(
        addr,
        "POST",
        "/api/check",
        Some(&alice),
        &json!({ "scene": request["scene"] }),
    )
    .await
    .unwrap();
    assert_eq!(r.json().unwrap()["ok"], true, "{:?}", r.json());
    // A broken scene is refused at submission with the same errors.
    let r = http::json(
        addr,
        "POST",
        "/api/submit",
        Some(&alice),
        &json!({ "scene": broken }),
    )
    .await
    .unwrap();
    assert_eq!(r.status, 400);
    assert_eq!(r.json().unwrap()["errors"][0]["line"], 3);

    // Submitted, then watched: every tile arrives as RGBA and they add up to the job's PNG.
    let r = http::json(addr, "POST", "/api/submit", Some(&alice), &request)
        .await
        .unwrap();
    assert_eq!(r.status, 201, "{:?}", r.json());
    let job = r.json().unwrap()["job"].as_str().unwrap().to_string();
    let mut events = SseStream::open(addr, &format!("/api/jobs/{job}/events"), Some(&alice))
        .await
        .unwrap();
    assert_eq!(events.status, 200);
    // The frame so far, from memory (this coordinator is ephemeral): the frame's size.
    let r = http::get(
        addr,
        &format!("/api/jobs/{job}/layer.png?layer=depth"),
        Some(&alice),
    )
    .await
    .unwrap();
    assert_eq!(r.status, 200, "{:?}", String::from_utf8_lossy(&r.body));
    let snapshot = image::load_from_memory(&r.body).unwrap();
    assert_eq!((snapshot.width(), snapshot.height()), (48, 32));
    let (w, h) = (48usize, 32usize);
    let mut canvas = vec![0u8; w * h * 4];
    let mut tiles = 0;
    let finished = tiles_until_finished(&mut events, |t| {
        let rgba = base64::engine::general_purpose::STANDARD
            .decode(t["rgba"].as_str().unwrap())
            .unwrap();
        let (x, y) = (
            t["x"].as_u64().unwrap() as usize,
            t["y"].as_u64().unwrap() as usize,
        );
        let tw = t["w"].as_u64().unwrap() as usize;
        assert!(t["s"].as_f64().unwrap() >= 0.03 * 0.5, "{t}");
        for (row, chunk) in rgba.chunks(tw * 4).enumerate() {
            let at = ((y + row) * w + x) * 4;
            canvas[at..at + chunk.len()].copy_from_slice(chunk);
        }
        tiles += 1;
    })
    .await;
    assert_eq!(finished["state"], "done", "{finished}");
    // The stream opened after submission: most tiles came through it (the slow worker takes
    // 30 ms a tile), and the snapshot covers the rest, as the page draws it.
    assert!(tiles >= 12, "{tiles} of 24 tiles streamed");
    let png = http::get(addr, &format!("/api/jobs/{job}/image.png"), Some(&alice))
        .await
        .unwrap();
    assert_eq!(png.status, 200);
    assert_eq!(png.header("content-type"), Some("image/png"));
    let mut grpc = farm.client_with(&token(ALICE)).await.unwrap();
    assert_eq!(
        png.body,
        client::fetch_output(&mut grpc, &job, "png").await.unwrap()
    );
    let image = image::load_from_memory(&png.body).unwrap().to_rgba8();
    let mut streamed_pixels = 0;
    for (i, px) in image.pixels().enumerate() {
        if canvas[i * 4 + 3] == 255 {
            assert_eq!(&canvas[i * 4..i * 4 + 4], &px.0, "pixel {i}");
            streamed_pixels += 1;
        }
    }
    assert!(streamed_pixels >= 12 * 64);
    let exr = http::get(addr, &format!("/api/jobs/{job}/image.exr"), Some(&alice))
        .await
        .unwrap();
    assert_eq!(
        exr.body,
        client::fetch_output(&mut grpc, &job, "exr").await.unwrap()
    );

    // Every layer of the finished job, at the frame's size; combined is the PNG itself. The
    // scene is lit by the ambient model, so it has no lb layer, and says so.
    let r = http::get(
        addr,
        &format!("/api/jobs/{job}/layer.png?layer=lb"),
        Some(&alice),
    )
    .await
    .unwrap();
    assert_eq!(r.status, 409);
    assert!(r.json().unwrap()["error"]
        .as_str()
        .unwrap()
        .contains("ambient"));
    for layer in ["combined", "direct", "depth", "normal"] {
        let r = http::get(
            addr,
            &format!("/api/jobs/{job}/layer.png?layer={layer}"),
            Some(&alice),
        )
        .await
        .unwrap();
        assert_eq!(
            r.status,
            200,
            "{layer}: {:?}",
            String::from_utf8_lossy(&r.body)
        );
        let img = image::load_from_memory(&r.body).unwrap();
        assert_eq!((img.width(), img.height()), (48, 32), "{layer}");
        if layer == "combined" {
            assert_eq!(r.body, png.body);
        }
    }
    let r = http::get(
        addr,
        &format!("/api/jobs/{job}/layer.png?layer=albedo"),
        Some(&alice),
    )
    .await
    .unwrap();
    assert_eq!(r.status, 400);

    // The job's record: done, every tile timed, no failures.
    let detail = http::get(addr, &format!("/api/jobs/{job}?tiles=true"), Some(&alice))
        .await
        .unwrap();
    let detail = detail.json().unwrap();
    assert_eq!(detail["state"], "done");
    assert_eq!(detail["tiles_done"], 24);
    assert_eq!(detail["tiles"].as_array().unwrap().len(), 24);
    assert_eq!(detail["errors"].as_array().unwrap().len(), 0);
    assert_eq!(detail["owner"], "alice");

    // Bob sees neither the job nor its pixels; the admin sees it.
    let bob = login(addr, BOB).await;
    let listed = http::get(addr, "/api/jobs", Some(&bob))
        .await
        .unwrap()
        .json()
        .unwrap();
    assert!(listed.as_array().unwrap().is_empty(), "{listed}");
    for path in [
        format!("/api/jobs/{job}"),
        format!("/api/jobs/{job}/image.png"),
        format!("/api/jobs/{job}/events"),
    ] {
        assert_eq!(
            http::get(addr, &path, Some(&bob)).await.unwrap().status,
            403,
            "{path}"
        );
    }
    let root = login(addr, ADMIN).await;
    let listed = http::get(addr, "/api/jobs", Some(&root))
        .await
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(listed[0]["id"], job.as_str());

    // The worker list: the CPU worker, idle now.
    let workers = http::get(addr, "/api/workers", Some(&alice))
        .await
        .unwrap()
        .json()
        .unwrap();
    let workers = workers.as_array().unwrap();
    assert_eq!(workers.len(), 1);
    assert_eq!(workers[0]["backend"], "cpu");
    assert!(workers[0]["tasks_done"].as_u64().unwrap() >= 24);
    assert!(workers[0]["last_heartbeat_s"].as_f64().unwrap() < 30.0);
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_running_job_shows_its_frame_so_far_and_is_cancelled_by_its_owner_only() {
    let dir = tempfile::tempdir().unwrap();
    // A durable coordinator, as `sylva coordinator` runs by default: every frame is assembled
    // in a scratch file on disk, and the snapshot reads it there. 96 tiles at 100 ms each: the
    // job runs for seconds.
    let data = tempfile::tempdir().unwrap();
    let durable = CoordinatorConfig {
        data_dir: Some(data.path().to_path_buf()),
        ..config()
    };
    let farm = farm_with(durable, Duration::from_millis(100)).await;
    let addr = farm.dashboard_addr().unwrap();
    let alice = login(addr, ALICE).await;
    let request = scene_request(dir.path(), 192, "to cancel");
    let r = http::json(addr, "POST", "/api/submit", Some(&alice), &request)
        .await
        .unwrap();
    let job = r.json().unwrap()["job"].as_str().unwrap().to_string();

    // The frame so far: some tiles in, the rest transparent; the worker runs one of its tasks.
    let partial = within(async {
        loop {
            let r = http::get(addr, &format!("/api/jobs/{job}/layer.png"), Some(&alice))
                .await
                .unwrap();
            assert_eq!(r.status, 200, "{:?}", String::from_utf8_lossy(&r.body));
            let img = image::load_from_memory(&r.body).unwrap().to_rgba8();
            let covered = img.pixels().filter(|p| p.0[3] == 255).count();
            if covered > 0 {
                break (img, covered);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
    assert!(partial.1 < 192 * 32, "the job already ended");
    let workers = http::get(addr, "/api/workers", Some(&alice))
        .await
        .unwrap()
        .json()
        .unwrap();
    let current = workers[0]["current_tasks"].as_array().unwrap();
    assert!(
        current.iter().any(|t| t.as_str().unwrap().contains(&job)),
        "{workers}"
    );
    let listed = http::get(addr, "/api/jobs", Some(&alice))
        .await
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(listed[0]["state"], "running");
    assert_eq!(listed[0]["may_cancel"], true);

    // Bob sees that the worker is busy, not with which job: job ids are secrets, on the
    // dashboard and in gRPC's ListJobs alike.
    let bob = login(addr, BOB).await;
    let seen = http::get(addr, "/api/workers", Some(&bob)).await.unwrap();
    let seen = String::from_utf8_lossy(&seen.body).into_owned();
    assert!(
        !seen.contains(&job) && seen.contains("another user's task"),
        "{seen}"
    );
    let mut bob_grpc = farm.client_with(&token(BOB)).await.unwrap();
    let listed = sylva_coordinator::client::RenderApi::list_jobs(&mut bob_grpc)
        .await
        .unwrap();
    let tasks = &listed.workers[0].current_tasks;
    assert!(
        !tasks.is_empty() && tasks.iter().all(|t| !t.contains(&job)),
        "{tasks:?}"
    );

    // Bob may not cancel it; Alice may.
    let path = format!("/api/jobs/{job}/cancel");
    let r = http::json(addr, "POST", &path, Some(&bob), &json!({}))
        .await
        .unwrap();
    assert_eq!(r.status, 403);
    let r = http::json(addr, "POST", &path, Some(&alice), &json!({}))
        .await
        .unwrap();
    assert_eq!(r.status, 200, "{:?}", r.json());
    assert_eq!(r.json().unwrap()["state"], "cancelled");
    let detail = http::get(addr, &format!("/api/jobs/{job}"), Some(&alice))
        .await
        .unwrap();
    assert_eq!(detail.json().unwrap()["state"], "cancelled");
    let r = http::get(addr, &format!("/api/jobs/{job}/image.png"), Some(&alice))
        .await
        .unwrap();
    assert_eq!(r.status, 409, "{:?}", r.json());
    farm.shutdown().await.unwrap();
}

/// A request over TLS trusting `ca_pem`: the whole answer as text (HTTP/1.0, no ALPN).
async fn https(addr: std::net::SocketAddr, ca_pem: &[u8], request: String) -> String {
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    use tokio_rustls::rustls;
    let text = String::from_utf8(ca_pem.to_vec()).unwrap();
    let body: String = text.lines().filter(|l| !l.starts_with("-----")).collect();
    let der = base64::engine::general_purpose::STANDARD
        .decode(body)
        .unwrap();
    let mut roots = rustls::RootCertStore::empty();
    roots.add(der.into()).unwrap();
    // ring is rustls' only provider in this build (tonic's `tls-ring`), so it is the default;
    // rustls 0.23.49 deprecates the shortcut in favour of naming a provider, which for ring is
    // deprecated too (no post-quantum key exchange), irrelevant to a loopback test.
    #[allow(deprecated)]
    let config = rustls::ClientConfig::builder()
        .with_root_certificates(roots)
        .with_no_client_auth();
    let connector = tokio_rustls::TlsConnector::from(Arc::new(config));
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let mut tls = connector.connect(name, tcp).await.unwrap();
    tls.write_all(request.as_bytes()).await.unwrap();
    let mut out = Vec::new();
    // The server may close without a TLS close_notify; what arrived is the answer.
    let _ = tls.read_to_end(&mut out).await;
    String::from_utf8_lossy(&out).into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_dashboard_speaks_https_with_the_coordinators_certificate_and_secure_cookies() {
    use sylva_coordinator::ServerTls;
    let ca = sylva_tests::certs::TestCa::new().unwrap();
    let (cert_pem, key_pem) = ca.issue(&["localhost", "127.0.0.1"]).unwrap();
    let config = CoordinatorConfig {
        tls: Some(ServerTls {
            cert_pem,
            key_pem,
            client_ca_pem: None,
        }),
        ..config()
    };
    let credentials = Credentials {
        token: BearerToken::new(ADMIN, "test").unwrap(),
        tls: sylva_proto::tls::ClientTls::from_pem(Some(ca.pem()), None),
    };
    let farm = Farm::start_with_dashboard(config, credentials)
        .await
        .unwrap();
    let addr = farm.dashboard_addr().unwrap();

    let answer = https(
        addr,
        &ca.pem(),
        format!("GET /api/jobs HTTP/1.0\r\nHost: {addr}\r\n\r\n"),
    )
    .await;
    assert!(answer.starts_with("HTTP/1.0 401"), "{answer}");
    let body = format!(r#"{{"token": "{ALICE}"}}"#);
    let answer = https(
        addr,
        &ca.pem(),
        format!(
            "POST /api/login HTTP/1.0\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        ),
    )
    .await;
    assert!(answer.starts_with("HTTP/1.0 200"), "{answer}");
    let cookie_line = answer
        .lines()
        .find(|l| l.to_ascii_lowercase().starts_with("set-cookie:"))
        .unwrap();
    assert!(cookie_line.contains("; Secure"), "{cookie_line}");

    // Plain HTTP to the TLS port gets no dashboard.
    let plain = http::get(addr, "/api/session", None).await;
    assert!(plain.is_err() || plain.unwrap().status != 401);
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_progressive_submission_refines_every_tile_pass_by_pass_into_the_one_pass_image() {
    let dir = tempfile::tempdir().unwrap();
    let farm = farm(Duration::from_millis(5)).await;
    let addr = farm.dashboard_addr().unwrap();
    let alice = login(addr, ALICE).await;
    let mut request = scene_request_spp(dir.path(), 32, 8, "progressive");
    request["progressive"] = json!(true);
    let r = http::json(addr, "POST", "/api/submit", Some(&alice), &request)
        .await
        .unwrap();
    assert_eq!(r.status, 201, "{:?}", r.json());
    let job = r.json().unwrap()["job"].as_str().unwrap().to_string();
    let mut events = SseStream::open(addr, &format!("/api/jobs/{job}/events"), Some(&alice))
        .await
        .unwrap();
    // 8 spp: passes of 1, 1, 2 and 4 samples, so estimates of 1, 2, 4 and 8 samples per tile.
    let mut seen: std::collections::BTreeMap<(u64, u64), Vec<u64>> = Default::default();
    let finished = tiles_until_finished(&mut events, |t| {
        let key = (t["x"].as_u64().unwrap(), t["y"].as_u64().unwrap());
        seen.entry(key)
            .or_default()
            .push(t["samples"].as_u64().unwrap());
    })
    .await;
    assert_eq!(finished["state"], "done", "{finished}");
    assert_eq!(finished["passes_per_tile"], 4);
    assert_eq!(finished["passes_done"], finished["passes_total"]);
    // Each tile refines (the stream opened after submission may have missed a tile's first
    // pass), ending at the full count.
    assert_eq!(seen.len(), 16, "{seen:?}");
    for (tile, samples) in &seen {
        assert!(
            samples.windows(2).all(|w| w[0] < w[1]),
            "{tile:?}: {samples:?}"
        );
        assert_eq!(samples.last(), Some(&8), "{tile:?}: {samples:?}");
    }
    assert!(seen.values().any(|s| s.len() >= 3), "{seen:?}");
    let png = http::get(addr, &format!("/api/jobs/{job}/image.png"), Some(&alice))
        .await
        .unwrap();
    let (_, reference_png) = sylva_tests::reference_render(&dir.path().join("scene.toml")).unwrap();
    assert_eq!(
        png.body, reference_png,
        "the progressive image is the one-pass image"
    );
    farm.shutdown().await.unwrap();
}
