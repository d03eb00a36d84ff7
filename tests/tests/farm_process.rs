//! A worker *process* killed in the middle of a job: two `farm_worker` child processes serve a
//! coordinator on 127.0.0.1; one is sent SIGKILL while it holds tasks. The job must complete with
//! the same image as a direct render, every tile counted exactly once.

#![allow(clippy::unwrap_used)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use sylva_coordinator::client::{self, RenderApi};
use sylva_coordinator::CoordinatorConfig;
use sylva_proto::v1;
use sylva_tests::{reference_render, tiny_tree_scene, Farm};

/// Kills the child on drop, so a failing test leaves no process behind.
struct WorkerProcess(Child);

impl Drop for WorkerProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_worker(url: &str, cache: &std::path::Path, tile_delay_ms: u64) -> WorkerProcess {
    let mut child = Command::new(env!("CARGO_BIN_EXE_farm_worker"))
        .arg(url)
        .arg(cache)
        .arg(tile_delay_ms.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("the farm_worker binary starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(line.trim(), "ready", "farm_worker said {line:?}");
    WorkerProcess(child)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn worker_process_killed_mid_job_leaves_the_image_identical_and_no_tile_counted_twice() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(dir.path(), 96, 64, 16, 1).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    let farm = Farm::start(CoordinatorConfig::default()).await.unwrap();
    let mut victim = spawn_worker(&farm.url, &dir.path().join("victim"), 300);
    farm.wait_for_connected(1).await.unwrap();
    let _survivor = spawn_worker(&farm.url, &dir.path().join("survivor"), 20);
    farm.wait_for_connected(2).await.unwrap();
    let victim_name = format!("farm_worker/{}", victim.0.id());

    let job = farm.submit(&scene).await.unwrap();
    let mut c = farm.client().await.unwrap();
    // Kill the victim once the job is under way and the victim holds leased tasks.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        assert!(Instant::now() < deadline, "the victim never held a task");
        let listing = c.list_jobs().await.unwrap();
        let done = c.get_job(&job).await.unwrap().progress.unwrap().tiles_done;
        let victim_busy = listing
            .workers
            .iter()
            .any(|w| w.name == victim_name && w.tasks_in_flight > 0 && w.tasks_done > 0);
        if done > 0 && victim_busy {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    victim.0.kill().unwrap();
    victim.0.wait().unwrap();

    let status = tokio::time::timeout(
        Duration::from_secs(120),
        client::watch_until_done(&mut c, &job, false, |_| {}),
    )
    .await
    .expect("the job finished after the kill")
    .unwrap();
    assert_eq!(
        status.state,
        v1::JobState::Succeeded as i32,
        "{}",
        status.error
    );
    let p = status.progress.as_ref().unwrap();
    assert_eq!((p.tiles_done, p.tiles_total), (24, 24));
    let counted: u32 = p.tasks_per_worker.iter().map(|w| w.tasks_done).sum();
    assert_eq!(counted, 24, "no tile missing or counted twice");
    assert!(
        p.tasks_per_worker.len() == 2,
        "both processes contributed tiles: {:?}",
        p.tasks_per_worker
    );
    let exr = client::fetch_output(&mut c, &job, "exr").await.unwrap();
    let png = client::fetch_output(&mut c, &job, "png").await.unwrap();
    assert!(
        exr == ref_exr,
        "EXR differs after a worker process was killed"
    );
    assert!(
        png == ref_png,
        "PNG differs after a worker process was killed"
    );
    // The dead worker is gone from the listing; the survivor stays.
    let names: Vec<String> = c
        .list_jobs()
        .await
        .unwrap()
        .workers
        .into_iter()
        .map(|w| w.name)
        .collect();
    assert!(!names.contains(&victim_name), "{names:?}");
    assert_eq!(names.len(), 1);
}
