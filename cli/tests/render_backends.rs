//! `sylva render --backend`: the real binary renders a small lattice-Boltzmann-lit scene with its
//! local workers on the CPU and on a wgpu adapter (lavapipe in CI), and the two PNGs agree within
//! the GPU backend's tolerance (mean absolute difference ≤ 1/255, set on lavapipe). With
//! `CI=true` a missing adapter fails; elsewhere the GPU half says it skipped. A `--backend wgpu`
//! with no adapter fails with an error that says so.

use std::path::Path;
use std::process::{Command, Output};

fn sylva(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_sylva"));
    cmd.args(args).env("RUST_LOG", "sylva_worker=info");
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("running sylva")
}

fn decode_png(path: &Path) -> Vec<u8> {
    image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8()
        .into_raw()
}

fn render(scene: &Path, out: &Path, backend: &str, env: &[(&str, &str)]) -> Output {
    sylva(
        &[
            "render",
            scene.to_str().expect("UTF-8 path"),
            "-o",
            out.to_str().expect("UTF-8 path"),
            "--no-lb-cache",
            "--backend",
            backend,
        ],
        env,
    )
}

#[test]
fn render_on_a_wgpu_adapter_matches_the_cpu_render() {
    let test = "render_on_a_wgpu_adapter_matches_the_cpu_render";
    let dir = tempfile::tempdir().expect("scratch dir");
    let scene = sylva_tests::tiny_tree_scene_lb(dir.path(), 64, 48, 16, 16).expect("scene");
    let cpu_png = dir.path().join("cpu.png");
    let cpu = render(&scene, &cpu_png, "cpu", &[]);
    assert!(
        cpu.status.success(),
        "cpu render failed: {}",
        String::from_utf8_lossy(&cpu.stderr)
    );
    assert!(String::from_utf8_lossy(&cpu.stdout).contains("on 1 local worker"));

    let gpu_png = dir.path().join("gpu.png");
    let gpu = render(&scene, &gpu_png, "wgpu", &[]);
    let log = String::from_utf8_lossy(&gpu.stderr);
    if !gpu.status.success() && log.contains("no GPU adapter") {
        if std::env::var("CI").as_deref() == Ok("true") {
            panic!("{test}: CI=true and no usable GPU adapter: {log}");
        }
        eprintln!(
            "SKIPPED the wgpu half of {test}: no usable GPU adapter. Install a Vulkan driver \
             (Debian: mesa-vulkan-drivers) and set WGPU_BACKEND=vulkan to run it."
        );
        return;
    }
    assert!(gpu.status.success(), "wgpu render failed: {log}");
    // The scene went to the wgpu backend (its species lighting solved and its tiles shaded there).
    assert!(
        log.contains("scene uploaded"),
        "no wgpu upload in the log: {log}"
    );
    let (a, b) = (decode_png(&cpu_png), decode_png(&gpu_png));
    assert_eq!(a.len(), b.len());
    let mean = a
        .iter()
        .zip(&b)
        .map(|(x, y)| f64::from((i32::from(*x) - i32::from(*y)).unsigned_abs()))
        .sum::<f64>()
        / a.len() as f64;
    eprintln!("{test}: mean |Δ| of the PNGs = {mean:.4}/255");
    assert!(mean <= 1.0, "mean absolute difference {mean}/255");
}

#[test]
fn render_with_backend_wgpu_and_no_adapter_fails_saying_so() {
    let dir = tempfile::tempdir().expect("scratch dir");
    let scene = sylva_tests::tiny_tree_scene(dir.path(), 32, 32, 16, 1).expect("scene");
    let out = dir.path().join("out.png");
    // An API list that names no API this build has: no adapter can be found.
    let run = render(&scene, &out, "wgpu", &[("WGPU_BACKEND", "noapi")]);
    let log = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "rendered without an adapter: {log}");
    assert!(log.contains("no GPU adapter could be opened"), "{log}");
    assert!(!out.exists(), "no image is written");
}

#[test]
fn logs_to_a_pipe_carry_no_colour_codes_and_name_the_worker_job_and_task() {
    let dir = tempfile::tempdir().expect("scratch dir");
    let scene = sylva_tests::tiny_tree_scene_lb(dir.path(), 32, 24, 16, 16).expect("scene");
    let png = dir.path().join("out.png");
    // stderr is a pipe here, not a terminal.
    let out = render(&scene, &png, "cpu", &[]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "render failed: {log}");
    assert!(
        !log.contains('\u{1b}'),
        "a log written to a pipe contains ANSI escape codes: {log:?}"
    );
    // The species solve logs inside its worker, session and task spans.
    let line = log
        .lines()
        .find(|l| l.contains("solving species lighting"))
        .unwrap_or_else(|| panic!("no species solve in the log: {log}"));
    for part in [
        "worker{name=local/cpu0}",
        "session{worker_id=worker-",
        "task{job=job-",
        "what=lighting of ",
    ] {
        assert!(line.contains(part), "{part:?} missing from {line:?}");
    }
}
