//! The web dashboard in a real browser: a coordinator with tokens, its dashboard on a second
//! loopback port and a slow CPU worker (a [`TestBackend`] that waits before each tile), driven by
//! headless Chromium over the DevTools protocol ([`sylva_tests::browser`]). The test logs in
//! (after a wrong token is refused), submits a small scene with its mesh through the submit form,
//! watches the job's canvas fill (a screenshot while it renders differs from the one when it is
//! done, and the finished canvas matches the job's PNG within 1/255), opens the worker list,
//! cancels a second job through the confirmation dialog and sees it cancelled, looks at the jobs
//! on a phone-size viewport, and is refused every API call without a session.
//!
//! Screenshots of each step are written under `$SYLVA_ARTIFACTS_DIR/dashboard` (CI keeps that
//! folder), else under the build's `target/tmp/dashboard`; the test prints the folder. Without
//! Chromium the test fails, saying to install Debian's `chromium` package (as `.ci/run` does).

#![allow(clippy::unwrap_used)]

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use base64::Engine as _;
use serde_json::{json, Value};
use sylva_coordinator::client::{self, GrpcClient, RenderApi};
use sylva_proto::v1;
use sylva_tests::backend::TestBackend;
use sylva_tests::browser::{js_string, Browser};
use sylva_tests::tokens::{config, token, ADMIN, ALICE, WORKER};
use sylva_tests::{reference_render, tiny_tree_scene, within, Farm};

/// The worker's name (the farm's first), as the worker list must show it.
const WORKER_NAME: &str = "test-worker-0";

/// The first job: 320 × 192 pixels in tiles of 32 (60 tiles), each tile held back this long by
/// the worker, so that the canvas is seen half-filled.
const TILE_DELAY: Duration = Duration::from_millis(120);
const WIDTH: u32 = 320;
const HEIGHT: u32 = 192;
const TILE: u32 = 32;

/// How long a step of the page may take (a tile, a listing, a state change).
const STEP: Duration = Duration::from_secs(30);
/// How long the first job may take to render.
const JOB: Duration = Duration::from_secs(120);

/// Where the screenshots go; made and printed (past the test harness's capture, so that a
/// passing run shows it too).
fn artifacts_dir() -> PathBuf {
    let base = std::env::var_os("SYLVA_ARTIFACTS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_TARGET_TMPDIR")));
    let dir = base.join("dashboard");
    std::fs::create_dir_all(&dir).unwrap();
    let _ = writeln!(
        std::io::stderr(),
        "dashboard_browser: screenshots in {}",
        dir.display()
    );
    dir
}

/// A farm with the dashboard and one CPU worker that holds back each tile for [`TILE_DELAY`].
async fn farm() -> Farm {
    let mut farm = Farm::start_with_dashboard(config(), token(ADMIN))
        .await
        .unwrap();
    let (backend, _) = TestBackend::cpu()
        .unwrap()
        .tile_delay(TILE_DELAY)
        .tile_batch(1)
        .build();
    farm.spawn_worker_with(backend, &token(WORKER)).unwrap();
    within(farm.wait_for_connected(1)).await.unwrap();
    farm
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_dashboard_logs_in_renders_lists_workers_cancels_and_refuses_strangers() {
    let farm = farm().await;
    let scenes = tempfile::tempdir().unwrap();
    let first = tiny_tree_scene(&scenes.path().join("first"), WIDTH, HEIGHT, TILE, 1).unwrap();
    // The second job, to cancel: 960 tiles, minutes at the worker's pace.
    let second = tiny_tree_scene(&scenes.path().join("second"), WIDTH, HEIGHT, 8, 1).unwrap();
    let url = format!("http://{}/", farm.dashboard_addr().unwrap());
    let shots = artifacts_dir();
    let runtime = tokio::runtime::Handle::current();
    let grpc_url = farm.url.clone();

    // The browser is synchronous: it runs on a blocking thread (and is killed there if a step
    // panics), calling back into the runtime for the gRPC checks.
    // What the first job's image must be, rendered before it is submitted.
    let expected_png = reference_render(&first).unwrap().1;
    let expected = image::load_from_memory(&expected_png).unwrap().to_rgba8();
    tokio::task::spawn_blocking(move || {
        let Some(mut b) = Browser::launch_for(
            "the_dashboard_logs_in_renders_lists_workers_cancels_and_refuses_strangers",
        ) else {
            return;
        };
        let grpc = |t: &str| {
            runtime
                .block_on(GrpcClient::connect_with(&grpc_url, &token(t)))
                .unwrap()
        };
        refused_without_a_session(&mut b, &url, None);
        let first_job = log_in_and_submit(&mut b, &url, &shots, &first);
        watch_the_canvas_fill(
            &mut b,
            &shots,
            &expected,
            &expected_png,
            &first_job,
            &runtime,
            grpc(ALICE),
        );
        list_the_workers(&mut b, &shots);
        let mut alice = grpc(ALICE);
        let second_job = runtime.block_on(async {
            let blobs = client::read_scene_blobs(&second).unwrap();
            client::upload_missing(&mut alice, &blobs).await.unwrap();
            alice
                .submit_job(client::submit_request(&blobs, "to cancel"))
                .await
                .unwrap()
                .job_id
        });
        cancel_through_the_dialog(&mut b, &shots, &first_job, &second_job);
        let cancelled = runtime.block_on(alice.get_job(&second_job)).unwrap();
        assert_eq!(
            cancelled.state,
            v1::JobState::Cancelled as i32,
            "{cancelled:?}"
        );
        phone_sized(&mut b, &shots);
        log_out(&mut b, &url, &shots);
        refused_without_a_session(&mut b, &url, Some(&first_job));
    })
    .await
    .unwrap();
    farm.shutdown().await.unwrap();
}

/// Every API call but logging in answers 401 with a JSON error without a session cookie (the
/// outputs and the event stream of `job` too, when given).
fn refused_without_a_session(b: &mut Browser, url: &str, job: Option<&str>) {
    b.navigate(url).unwrap();
    let mut paths = vec![
        "/api/session".to_string(),
        "/api/jobs".to_string(),
        "/api/workers".to_string(),
    ];
    if let Some(job) = job {
        for tail in ["", "/image.png", "/image.exr", "/events?layer=combined"] {
            paths.push(format!("/api/jobs/{job}{tail}"));
        }
    }
    for path in paths {
        let answer = b
            .evaluate(&format!(
                "fetch({}, {{credentials: 'omit'}}).then(async r => ({{status: r.status, body: await r.text()}}))",
                js_string(&path)
            ))
            .unwrap();
        assert_eq!(answer["status"], json!(401), "GET {path}: {answer}");
        let body: Value = serde_json::from_str(answer["body"].as_str().unwrap())
            .unwrap_or_else(|e| panic!("GET {path}: the 401 is not JSON ({e}): {answer}"));
        assert!(body["error"].is_string(), "GET {path}: {body}");
    }
    for (path, body) in [
        (
            "/api/submit",
            json!({"name": "x", "scene": "", "assets": {}, "progressive": false}),
        ),
        ("/api/check", json!({"scene": ""})),
        ("/api/jobs/0/cancel", json!({})),
    ] {
        let answer = post_without_session(b, path, &body);
        assert_eq!(answer["status"], json!(401), "POST {path}: {answer}");
    }
}

/// POSTs `body` as JSON from the page without its cookies; `{status, body}`.
fn post_without_session(b: &mut Browser, path: &str, body: &Value) -> Value {
    b.evaluate(&format!(
        "fetch({path}, {{method: 'POST', credentials: 'omit',
                headers: {{'Content-Type': 'application/json'}}, body: JSON.stringify({body})}})
            .then(async r => ({{status: r.status, body: await r.text()}}))",
        path = js_string(path),
    ))
    .unwrap()
}

/// GETs `path` from the page with its session and parses the JSON answer.
fn get_json(b: &mut Browser, path: &str) -> Value {
    let answer = b
        .evaluate(&format!(
            "fetch({}).then(async r => ({{status: r.status, body: await r.text()}}))",
            js_string(path)
        ))
        .unwrap();
    assert_eq!(answer["status"], json!(200), "GET {path}: {answer}");
    serde_json::from_str(answer["body"].as_str().unwrap()).unwrap()
}

/// Refused with a wrong token, logs in with Alice's (the session in an `HttpOnly`,
/// `SameSite=Strict` cookie, the token in no URL), then submits `scene` and its mesh through the
/// submit form; returns the new job's id once its view is shown.
fn log_in_and_submit(b: &mut Browser, url: &str, shots: &Path, scene: &Path) -> String {
    b.navigate(url).unwrap();
    let title = b.evaluate("document.title").unwrap();
    assert!(title.as_str().unwrap().contains("sylva"), "title {title}");
    b.wait_visible("#login", STEP).unwrap();
    assert!(
        !b.is_visible("#app").unwrap(),
        "the app is hidden before login"
    );
    for hidden in ["#nav-jobs", "#nav-workers", "#nav-submit"] {
        assert!(
            !b.is_visible(hidden).unwrap(),
            "{hidden} is shown before login (is the `hidden` attribute overridden by a CSS display?)"
        );
    }
    b.save_screenshot(&shots.join("login.png")).unwrap();

    b.fill("#token", "not-a-token-of-this-farm").unwrap();
    b.click("#login-button").unwrap();
    b.wait_until(
        "the login error for a wrong token",
        "document.getElementById('login-error').textContent.trim()",
        STEP,
    )
    .unwrap();
    b.wait_visible("#login-error", STEP).unwrap();
    assert!(
        !b.is_visible("#app").unwrap(),
        "a wrong token does not log in"
    );
    let error = b
        .evaluate("document.getElementById('login-error').textContent")
        .unwrap();
    assert!(!error.as_str().unwrap().contains("not-a-token"), "{error}");
    b.save_screenshot(&shots.join("login-refused.png")).unwrap();

    b.fill("#token", ALICE).unwrap();
    b.click("#login-button").unwrap();
    b.wait_visible("#app", STEP).unwrap();
    assert!(
        !b.is_visible("#login").unwrap(),
        "the login hides once logged in"
    );
    let session = get_json(b, "/api/session");
    assert_eq!(session["name"], json!("alice"), "{session}");
    assert_eq!(session["role"], json!("submit"), "{session}");
    let cookies = b.cookies().unwrap();
    let cookie = cookies
        .iter()
        .find(|c| c["name"] == json!("sylva_session"))
        .unwrap_or_else(|| panic!("no sylva_session cookie in {cookies:?}"));
    assert_eq!(cookie["httpOnly"], json!(true), "{cookie}");
    assert_eq!(cookie["sameSite"], json!("Strict"), "{cookie}");
    assert!(
        !cookie["value"].as_str().unwrap().contains(ALICE),
        "{cookie}"
    );
    let script_cookies = b.evaluate("document.cookie").unwrap();
    assert!(!script_cookies.as_str().unwrap().contains("sylva_session"));
    let urls = b
        .evaluate("[location.href, ...performance.getEntriesByType('resource').map(e => e.name)]")
        .unwrap();
    assert!(
        !urls.to_string().contains(ALICE),
        "the token is in a URL: {urls}"
    );

    // The scene typed into the form, its mesh chosen as an asset file.
    b.click("#nav-submit").unwrap();
    b.wait_visible("#scene-text", STEP).unwrap();
    let text = std::fs::read_to_string(scene).unwrap();
    b.fill("#submit-name", "browser test").unwrap();
    b.fill("#scene-text", &text).unwrap();
    b.set_files("#asset-files", &[&scene.with_file_name("tiny_tree.obj")])
        .unwrap();
    b.save_screenshot(&shots.join("submit.png")).unwrap();
    b.click("#submit-button").unwrap();
    b.wait_visible("#job-view", STEP).unwrap();
    b.wait_visible("#job-canvas", STEP).unwrap();
    let jobs = get_json(b, "/api/jobs");
    let jobs = jobs.as_array().unwrap();
    assert_eq!(jobs.len(), 1, "{jobs:?}");
    assert_eq!(jobs[0]["owner"], json!("alice"), "{jobs:?}");
    assert_eq!(jobs[0]["name"], json!("browser test"), "{jobs:?}");
    assert_eq!(jobs[0]["tiles_total"], json!(60), "{jobs:?}");
    jobs[0]["id"].as_str().unwrap().to_string()
}

/// The canvas, read back from the page as RGBA pixels.
fn canvas_pixels(b: &mut Browser) -> image::RgbaImage {
    let url = b
        .evaluate("document.getElementById('job-canvas').toDataURL('image/png')")
        .unwrap();
    let data = url
        .as_str()
        .and_then(|u| u.strip_prefix("data:image/png;base64,"))
        .unwrap_or_else(|| panic!("the canvas gave no PNG data URL: {url}"));
    let png = base64::engine::general_purpose::STANDARD
        .decode(data)
        .unwrap();
    image::load_from_memory(&png).unwrap().to_rgba8()
}

/// The largest difference of one channel between `a` and `b` over the rectangle at (`x`, `y`)
/// of `w × h` pixels (the alpha channel included).
fn max_difference(
    a: &image::RgbaImage,
    b: &image::RgbaImage,
    x: u32,
    y: u32,
    w: u32,
    h: u32,
) -> u8 {
    let mut max = 0;
    for py in y..y + h {
        for px in x..x + w {
            let (p, q) = (a.get_pixel(px, py), b.get_pixel(px, py));
            for c in 0..4 {
                max = max.max(p[c].abs_diff(q[c]));
            }
        }
    }
    max
}

/// The tiles of the frame whose canvas pixels are within 1/255 of `image`'s.
fn tiles_matching(canvas: &image::RgbaImage, image: &image::RgbaImage) -> usize {
    let mut matching = 0;
    for y in (0..HEIGHT).step_by(TILE as usize) {
        for x in (0..WIDTH).step_by(TILE as usize) {
            if max_difference(canvas, image, x, y, TILE, TILE) <= 1 {
                matching += 1;
            }
        }
    }
    matching
}

/// The part of a screenshot that shows the canvas.
fn canvas_in_screenshot(b: &mut Browser, png: &[u8]) -> image::RgbaImage {
    let rect = b
        .evaluate(
            "(() => { const r = document.getElementById('job-canvas').getBoundingClientRect();
                      const s = devicePixelRatio;
                      return [r.left * s, r.top * s, r.width * s, r.height * s].map(Math.round); })()",
        )
        .unwrap();
    let r: Vec<u32> = rect
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    let shot = image::load_from_memory(png).unwrap().to_rgba8();
    assert!(
        r[2] > 0 && r[3] > 0 && r[0] + r[2] <= shot.width() && r[1] + r[3] <= shot.height(),
        "the canvas at {r:?} is not inside the {}×{} screenshot",
        shot.width(),
        shot.height()
    );
    image::imageops::crop_imm(&shot, r[0], r[1], r[2], r[3]).to_image()
}

/// Watches `job`'s canvas while it renders and when it is done: a screenshot taken while it
/// fills differs, in the canvas, from the one taken at the end; the canvas then had some tiles
/// of the final image and not all; the finished canvas matches the job's PNG (fetched from the
/// dashboard, the same bytes as over gRPC and as a direct render) within 1/255.
fn watch_the_canvas_fill(
    b: &mut Browser,
    shots: &Path,
    expected: &image::RgbaImage,
    expected_png: &[u8],
    job: &str,
    runtime: &tokio::runtime::Handle,
    mut grpc: GrpcClient,
) {
    // The canvas takes the image's size once the job view has its facts.
    b.wait_until(
        "the canvas to take the image's size",
        &format!(
            "(c => c.width === {WIDTH} && c.height === {HEIGHT})(document.getElementById('job-canvas'))"
        ),
        STEP,
    )
    .unwrap();
    // The first tile of the final image (the scene rendered directly, which the job's PNG must
    // equal) appears on the canvas while the job runs.
    let deadline = std::time::Instant::now() + JOB;
    while tiles_matching(&canvas_pixels(b), expected) == 0 {
        assert!(
            std::time::Instant::now() < deadline,
            "no tile of the image appeared on the canvas within {JOB:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let filling_shot = b.save_screenshot(&shots.join("filling.png")).unwrap();
    let filling = canvas_pixels(b);
    let status = get_json(b, &format!("/api/jobs/{job}"));
    assert!(
        status["tiles_done"].as_u64().unwrap() < 60,
        "the job had finished when its first tile was seen on the canvas: {status}"
    );
    let filling_in_shot = canvas_in_screenshot(b, &filling_shot);
    for hidden in ["#download-png", "#download-exr"] {
        assert!(
            !b.is_visible(hidden).unwrap(),
            "{hidden} is shown while the job renders"
        );
    }
    // Half-way, for the record.
    b.wait_until(
        "half of the tiles",
        &format!(
            "fetch('/api/jobs/{job}').then(r => r.json()).then(j => j.tiles_done >= 30 || j.state !== 'running')"
        ),
        JOB,
    )
    .unwrap();
    b.save_screenshot(&shots.join("half.png")).unwrap();

    b.wait_until(
        "the job to be shown done",
        "document.getElementById('job-state').textContent.trim() === 'done'",
        JOB,
    )
    .unwrap();
    // The PNG as its download link fetches it.
    b.wait_visible("#download-png", STEP).unwrap();
    b.wait_visible("#download-exr", STEP).unwrap();
    let href = b
        .evaluate("document.getElementById('download-png').getAttribute('href')")
        .unwrap();
    let href = href.as_str().unwrap();
    assert!(
        href.starts_with(&format!("/api/jobs/{job}/image.png")),
        "the PNG link: {href}"
    );
    let png = b
        .evaluate(&format!(
            "fetch({}).then(async r => {{
                const bytes = new Uint8Array(await r.arrayBuffer());
                let s = '';
                for (const x of bytes) s += String.fromCharCode(x);
                return {{status: r.status, type: r.headers.get('content-type'), data: btoa(s)}};
            }})",
            js_string(href)
        ))
        .unwrap();
    assert_eq!(png["status"], json!(200), "{png}");
    assert_eq!(png["type"], json!("image/png"), "{png}");
    let png = base64::engine::general_purpose::STANDARD
        .decode(png["data"].as_str().unwrap())
        .unwrap();
    let over_grpc = runtime
        .block_on(client::fetch_output(&mut grpc, job, "png"))
        .unwrap();
    assert!(png == over_grpc, "the dashboard's PNG is the job's output");
    assert!(png == expected_png, "and the scene's image");
    let image = image::load_from_memory(&png).unwrap().to_rgba8();

    // The finished canvas: within 1/255 of the PNG (it may take a moment after the state).
    let deadline = std::time::Instant::now() + STEP;
    let finished = loop {
        let canvas = canvas_pixels(b);
        let diff = max_difference(&canvas, &image, 0, 0, WIDTH, HEIGHT);
        if diff <= 1 {
            break canvas;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the finished canvas differs from the job's PNG by up to {diff}/255"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let finished_shot = b.save_screenshot(&shots.join("finished.png")).unwrap();
    assert!(
        filling_in_shot != canvas_in_screenshot(b, &finished_shot),
        "the canvas looks the same in the screenshots while rendering and when done"
    );
    assert!(filling != finished);
    let drawn = tiles_matching(&filling, &image);
    assert!(
        (1..60).contains(&drawn),
        "while rendering the canvas had {drawn} of the 60 tiles of the final image"
    );
}

/// The worker list shows the connected worker with its backend.
fn list_the_workers(b: &mut Browser, shots: &Path) {
    b.click("#nav-workers").unwrap();
    b.wait_visible("#workers-table", STEP).unwrap();
    let row = b
        .wait_until(
            "the worker in the worker list",
            &format!(
                "[...document.querySelectorAll('#workers-table tr[data-worker]')]
                    .map(r => r.textContent).find(t => t.includes({}))",
                js_string(WORKER_NAME)
            ),
            STEP,
        )
        .unwrap();
    assert!(row.as_str().unwrap().contains("cpu"), "{row}");
    let workers = get_json(b, "/api/workers");
    assert_eq!(workers.as_array().unwrap().len(), 1, "{workers}");
    assert_eq!(workers[0]["name"], json!(WORKER_NAME), "{workers}");
    b.save_screenshot(&shots.join("workers.png")).unwrap();
}

/// The state cell of `job`'s row in the jobs table.
fn row_state(job: &str) -> String {
    format!(
        "(document.querySelector('#jobs-table tr[data-job=\"{job}\"] .state') || {{}}).textContent"
    )
}

/// Cancels `job` from the jobs table: the dialog's "no" leaves it running, its "yes" cancels
/// it, and the table says so; the finished `done` job stays done and offers no cancel.
fn cancel_through_the_dialog(b: &mut Browser, shots: &Path, done: &str, job: &str) {
    b.click("#nav-jobs").unwrap();
    b.wait_visible("#jobs-table", STEP).unwrap();
    let cancel = format!("#jobs-table tr[data-job=\"{job}\"] button.cancel");
    b.wait_visible(&cancel, STEP).unwrap();
    b.wait_until(
        "the first job's row to say done",
        &format!("{}.trim() === 'done'", row_state(done)),
        STEP,
    )
    .unwrap();
    let done_cancel = b
        .evaluate(&format!(
            "!!document.querySelector('#jobs-table tr[data-job=\"{done}\"] button.cancel')"
        ))
        .unwrap();
    assert_eq!(done_cancel, json!(false), "a finished job offers no cancel");

    b.click(&cancel).unwrap();
    b.wait_until(
        "the confirmation dialog",
        "document.getElementById('confirm').open",
        STEP,
    )
    .unwrap();
    b.save_screenshot(&shots.join("cancel-confirm.png"))
        .unwrap();
    b.click("#confirm-no").unwrap();
    b.wait_until(
        "the dialog to close",
        "!document.getElementById('confirm').open",
        STEP,
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let state = get_json(b, &format!("/api/jobs/{job}"))["state"].clone();
    assert!(
        state == json!("running") || state == json!("queued"),
        "after 'no': {state}"
    );

    b.click(&cancel).unwrap();
    b.wait_until(
        "the confirmation dialog",
        "document.getElementById('confirm').open",
        STEP,
    )
    .unwrap();
    b.click("#confirm-yes").unwrap();
    b.wait_until(
        "the second job's row to say cancelled",
        &format!("{}.trim() === 'cancelled'", row_state(job)),
        STEP,
    )
    .unwrap();
    b.save_screenshot(&shots.join("cancelled.png")).unwrap();
    assert_eq!(
        get_json(b, &format!("/api/jobs/{job}"))["state"],
        json!("cancelled")
    );
}

/// The jobs view on a phone-size viewport fits the screen's width.
fn phone_sized(b: &mut Browser, shots: &Path) {
    b.set_viewport(390, 844, 2.0, true).unwrap();
    b.wait_until(
        "the page to lay out for the phone",
        "innerWidth === 390",
        STEP,
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let widths = b
        .evaluate("[document.documentElement.scrollWidth, innerWidth]")
        .unwrap();
    b.save_screenshot(&shots.join("phone.png")).unwrap();
    assert!(
        widths[0].as_u64() <= widths[1].as_u64(),
        "the page scrolls sideways on a 390 px wide phone: [scrollWidth, innerWidth] = {widths}"
    );
    let (w, h) = sylva_tests::browser::DESKTOP_VIEWPORT;
    b.set_viewport(w, h, 1.0, false).unwrap();
}

/// Logging out (the page's button) ends the session: the page shows the login again, also
/// after a reload.
fn log_out(b: &mut Browser, url: &str, shots: &Path) {
    b.click("#logout").unwrap();
    b.wait_visible("#login", STEP).unwrap();
    assert!(!b.is_visible("#app").unwrap());
    let session = b
        .evaluate("fetch('/api/session').then(r => r.status)")
        .unwrap();
    assert_eq!(session, json!(401));
    b.navigate(url).unwrap();
    b.wait_visible("#login", STEP).unwrap();
    assert!(!b.is_visible("#app").unwrap());
    b.save_screenshot(&shots.join("logged-out.png")).unwrap();
}
