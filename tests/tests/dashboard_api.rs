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
use sylva_coordinator::auth::TokenTable;
use sylva_coordinator::client;
use sylva_coordinator::CoordinatorConfig;
use sylva_proto::auth::{BearerToken, Credentials};
use sylva_tests::backend::TestBackend;
use sylva_tests::http::{self, SseStream};
use sylva_tests::{tiny_tree_scene, within, Farm};

const ALICE: &str = "alice-submit-token-0001";
const BOB: &str = "bob-submit-token-000002";
const WORKER: &str = "farm-worker-token-00003";
const ADMIN: &str = "root-admin-token-000004";

fn token(t: &str) -> Credentials {
    Credentials {
        token: BearerToken::new(t, "test").unwrap(),
        tls: Default::default(),
    }
}

fn config() -> CoordinatorConfig {
    let list =
        format!("submit:alice:{ALICE} submit:bob:{BOB} worker:farm:{WORKER} admin:root:{ADMIN}");
    CoordinatorConfig {
        tokens: Arc::new(TokenTable::from_list(&list, "test").unwrap()),
        ..CoordinatorConfig::default()
    }
}

/// A farm with the dashboard and one CPU worker whose tiles each take at least `delay`.
async fn farm(delay: Duration) -> Farm {
    let mut farm = Farm::start_with_dashboard(config(), token(ADMIN))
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
    let path = tiny_tree_scene(dir, width, 32, 8, 1).unwrap();
    let scene = std::fs::read_to_string(&path).unwrap();
    let mesh = std::fs::read(dir.join("tiny_tree.obj")).unwrap();
    json!({
        "name": name,
        "scene": scene,
        "assets": { "tiny_tree.obj": base64::engine::general_purpose::STANDARD.encode(mesh) },
    })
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
    let (w, h) = (48usize, 32usize);
    let mut canvas = vec![0u8; w * h * 4];
    let mut tiles = 0;
    let finished = within(async {
        loop {
            let e = events
                .next()
                .await
                .unwrap()
                .expect("the stream ends with `finished`");
            match e.event.as_str() {
                "tile" => {
                    let t: serde_json::Value = serde_json::from_str(&e.data).unwrap();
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
                }
                "progress" => {}
                "finished" => break serde_json::from_str::<serde_json::Value>(&e.data).unwrap(),
                other => panic!("unexpected event {other}: {}", e.data),
            }
        }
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
    let detail = http::get(addr, &format!("/api/jobs/{job}"), Some(&alice))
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
    // 96 tiles at 100 ms each: the job runs for seconds.
    let farm = farm(Duration::from_millis(100)).await;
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

    // Bob may not cancel it; Alice may.
    let bob = login(addr, BOB).await;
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
