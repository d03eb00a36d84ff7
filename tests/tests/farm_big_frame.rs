//! A frame far larger than the coordinator's memory budget, assembled on disk over real sockets
//! (tiles over loopback gRPC into a scratch file, outputs encoded from it in row blocks and
//! fetched in chunks into files), with the whole process's peak memory measured: it must stay far
//! below the frame's size.
//!
//! The test run by `cargo test` renders a 2048 × 2048 frame against a memory budget scaled down
//! with it, so that the frame-to-budget ratio is that of a 16384 × 16384 frame against the
//! default 4 GiB budget. The 16384 × 16384 frame itself took 8–10 minutes and 27 GiB of disk on
//! the two-core dev VM, more than the README's test command should take; it is the ignored test
//! below, which `.ci/run` runs as a step of its own after that command (its figures are in
//! `BENCHMARKS.md`, "Frames on disk"):
//!
//! ```sh
//! cargo test -p sylva-tests --test farm_big_frame -- --ignored --nocapture
//! ```
//!
//! Linux only: peak memory is read from `/proc/self/status` (reset through
//! `/proc/self/clear_refs`). The process holds the coordinator, the worker and the client, so
//! the bound covers all three. The test is alone in its binary so that no other test's memory
//! counts.

#![allow(clippy::unwrap_used)]
#![cfg(target_os = "linux")]

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use sylva_coordinator::client;
use sylva_coordinator::{AdmissionLimits, CoordinatorConfig};
use sylva_core::output::Framebuffer;
use sylva_proto::v1;
use sylva_tests::{tiny_tree_scene, Farm};

/// A field of `/proc/self/status` in bytes (`VmRSS`, `VmHWM`).
fn status_bytes(field: &str) -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status
        .lines()
        .find(|l| l.starts_with(field))
        .unwrap_or_else(|| panic!("no {field} in /proc/self/status"));
    let kib: u64 = line
        .trim_start_matches(field)
        .trim_start_matches(':')
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .unwrap();
    kib * 1024
}

/// Bytes of disk the files under `dir` take now (allocated blocks, so a sparse scratch file
/// counts only what was written).
fn disk_usage(dir: &Path) -> u64 {
    use std::os::unix::fs::MetadataExt as _;
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| match e.metadata() {
            Ok(m) if m.is_dir() => disk_usage(&e.path()),
            Ok(m) => m.blocks() * 512,
            Err(_) => 0,
        })
        .sum()
}

/// What one big render measured.
#[derive(Debug)]
struct Figures {
    /// From submission until both outputs were fetched, seconds.
    elapsed_s: f64,
    /// Until the job succeeded (tiles and encoding), seconds.
    render_s: f64,
    /// The process's peak resident memory above what it held before the job, bytes.
    peak_rss_growth_bytes: u64,
    /// The most disk the coordinator's frames folder took at once, bytes.
    peak_frames_disk_bytes: u64,
    /// The fetched EXR and PNG, bytes.
    exr_bytes: u64,
    png_bytes: u64,
}

/// Renders the tiny-tree scene at `width × height` in `tile`-pixel tiles on a farm whose
/// per-job memory budget is `memory_budget_bytes` (with one CPU worker of two threads), fetches
/// both outputs, and measures.
async fn render_on_disk(width: u32, height: u32, tile: u32, memory_budget_bytes: u64) -> Figures {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(&dir.path().join("scene"), width, height, tile, 1).unwrap();
    let data_dir = dir.path().join("data");
    let mut farm = Farm::start(CoordinatorConfig {
        data_dir: Some(data_dir.clone()),
        admission: AdmissionLimits {
            max_job_framebuffer_bytes: memory_budget_bytes,
            max_framebuffer_bytes: memory_budget_bytes,
            ..AdmissionLimits::default()
        },
        ..CoordinatorConfig::default()
    })
    .await
    .unwrap();
    farm.add_cpu_worker(2).await.unwrap();
    // Watch the frames folder's disk use while the job runs.
    let peak_disk = Arc::new(AtomicU64::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let watcher = {
        let (peak_disk, done, frames) = (
            Arc::clone(&peak_disk),
            Arc::clone(&done),
            data_dir.join("frames"),
        );
        std::thread::spawn(move || {
            while !done.load(Ordering::Relaxed) {
                peak_disk.fetch_max(disk_usage(&frames), Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(200));
            }
        })
    };
    // The peak from here on.
    std::fs::write("/proc/self/clear_refs", "5").unwrap();
    let baseline = status_bytes("VmRSS");
    let start = Instant::now();
    let job = farm.submit(&scene).await.unwrap();
    let mut c = farm.client().await.unwrap();
    let status = client::watch_until_done(&mut c, &job, false, |_| {})
        .await
        .unwrap();
    let render_s = start.elapsed().as_secs_f64();
    assert_eq!(status.state, v1::JobState::Succeeded as i32, "{status:?}");
    // Streamed and verified chunk by chunk; the EXR is hashed and dropped (the client's disk is
    // not what is measured), the small PNG kept to check it.
    let exr = client::fetch_output_to(&mut c, &job, "exr", &mut std::io::sink())
        .await
        .unwrap();
    let mut png = Vec::new();
    client::fetch_output_to(&mut c, &job, "png", &mut png)
        .await
        .unwrap();
    let elapsed_s = start.elapsed().as_secs_f64();
    let peak_rss_growth_bytes = status_bytes("VmHWM").saturating_sub(baseline);
    done.store(true, Ordering::Relaxed);
    watcher.join().unwrap();
    let dimensions = image::ImageReader::new(std::io::Cursor::new(&png))
        .with_guessed_format()
        .unwrap()
        .into_dimensions()
        .unwrap();
    assert_eq!(dimensions, (width, height));
    farm.shutdown().await.unwrap();
    Figures {
        elapsed_s,
        render_s,
        peak_rss_growth_bytes,
        peak_frames_disk_bytes: peak_disk.load(Ordering::Relaxed),
        exr_bytes: exr.size_bytes,
        png_bytes: png.len() as u64,
    }
}

/// The default per-job memory budget scaled from a 16384² frame down to `width × height`.
fn scaled_budget(width: u32, height: u32) -> u64 {
    let default = AdmissionLimits::default().max_job_framebuffer_bytes;
    let ratio = Framebuffer::bytes_for(16_384, 16_384) as f64 / default as f64;
    (Framebuffer::bytes_for(width, height) as f64 / ratio) as u64
}

fn report(label: &str, width: u32, height: u32, f: &Figures) {
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    println!(
        "{label}: {width}x{height}: {:.1} s to success, {:.1} s with both outputs fetched; peak \
         RSS growth {:.1} MiB against a {:.1} MiB framebuffer; frames folder peak {:.1} MiB; \
         EXR {:.1} MiB, PNG {:.1} MiB",
        f.render_s,
        f.elapsed_s,
        mib(f.peak_rss_growth_bytes),
        mib(Framebuffer::bytes_for(width, height)),
        mib(f.peak_frames_disk_bytes),
        mib(f.exr_bytes),
        mib(f.png_bytes)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_over_the_memory_budget_is_assembled_on_disk_in_bounded_memory() {
    let (w, h) = (2048, 2048);
    let figures = render_on_disk(w, h, 128, scaled_budget(w, h)).await;
    report("scaled", w, h, &figures);
    let frame_bytes = Framebuffer::bytes_for(w, h);
    assert!(
        figures.peak_rss_growth_bytes < frame_bytes / 4,
        "peak memory grew by {} bytes for a frame of {frame_bytes} bytes",
        figures.peak_rss_growth_bytes
    );
    // The scratch file was really written (allocated on disk), not just sized.
    assert!(figures.peak_frames_disk_bytes >= u64::from(w * h) * 64 * 9 / 10);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a 16384² frame, ~8 min and 27 GiB of disk on two cores: .ci/run runs it as its own step"]
async fn a_16k_frame_is_assembled_on_disk_in_bounded_memory() {
    let (w, h) = (16_384, 16_384);
    // The default budget: 4 GiB per job, far below the frame's 16.3 GiB.
    let figures = render_on_disk(
        w,
        h,
        256,
        AdmissionLimits::default().max_job_framebuffer_bytes,
    )
    .await;
    report("16k", w, h, &figures);
    let frame_bytes = Framebuffer::bytes_for(w, h);
    assert!(
        figures.peak_rss_growth_bytes < frame_bytes / 32,
        "peak memory grew by {} bytes for a frame of {frame_bytes} bytes",
        figures.peak_rss_growth_bytes
    );
}
