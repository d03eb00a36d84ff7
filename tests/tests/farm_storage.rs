//! The coordinator's storage on disk, over real sockets: the blob store's byte cap with
//! least-recently-used eviction of blobs no running job uses (a running job's blobs are kept, a
//! finished job's and a stored lighting solve are evictable), uploads refused while they stream
//! when they cannot fit, and frames over the memory budget assembled in a scratch file with the
//! same outputs as in memory.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::time::Duration;

use sylva_coordinator::client::{self, BlobApi, RenderApi};
use sylva_coordinator::{AdmissionLimits, CoordinatorConfig};
use sylva_core::output::Framebuffer;
use sylva_proto::digest::BlobDigest;
use sylva_proto::v1::{self, blob_service_client::BlobServiceClient};
use sylva_tests::backend::TestBackend;
use sylva_tests::{reference_render, tiny_tree_scene, tiny_tree_scene_lb, within, Farm};
use tokio_stream::wrappers::ReceiverStream;

const MIB: u64 = 1 << 20;

/// `n` bytes that no other blob of the test shares.
fn junk(seed: u8, n: u64) -> Vec<u8> {
    (0..n).map(|i| (i as u8).wrapping_mul(31) ^ seed).collect()
}

/// Uploads `data` as one blob; returns its digest.
async fn upload(farm: &Farm, data: &[u8]) -> BlobDigest {
    let d = BlobDigest::of(data);
    farm.client()
        .await
        .unwrap()
        .write(d, data.to_vec())
        .await
        .unwrap();
    d
}

/// Which of `digests` the coordinator holds, in order.
async fn held(farm: &Farm, digests: &[BlobDigest]) -> Vec<bool> {
    let mut c = farm.client().await.unwrap();
    let missing = c
        .find_missing(digests.iter().map(BlobDigest::to_proto).collect())
        .await
        .unwrap();
    digests
        .iter()
        .map(|d| !missing.contains(&d.to_proto()))
        .collect()
}

/// A farm whose coordinator keeps its files in `data_dir` with a blob store of `cap_bytes`.
async fn farm_with_cap(data_dir: &Path, cap_bytes: u64) -> Farm {
    Farm::start(CoordinatorConfig {
        data_dir: Some(data_dir.to_path_buf()),
        max_blob_store_bytes: cap_bytes,
        max_blob_bytes: cap_bytes,
        ..CoordinatorConfig::default()
    })
    .await
    .unwrap()
}

/// Whether each of `digests` has its file in the store's folder (`blobs/<sha256>-<size>`); unlike
/// `FindMissing`, looking does not count as a use.
fn stored(data_dir: &Path, digests: &[BlobDigest]) -> Vec<bool> {
    digests
        .iter()
        .map(|d| {
            data_dir
                .join("blobs")
                .join(format!("{}-{}", d.hex(), d.size_bytes))
                .exists()
        })
        .collect()
}

/// Blob files in the store's folder.
fn blob_files(data_dir: &Path) -> usize {
    std::fs::read_dir(data_dir.join("blobs"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name() != "tmp")
        .count()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn blob_eviction_under_the_cap_keeps_a_running_jobs_blobs() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(&dir.path().join("scene"), 32, 16, 16, 1).unwrap();
    let data_dir = dir.path().join("data");
    let mut farm = farm_with_cap(&data_dir, 4 * MIB).await;
    // A job with no worker yet: it stays running, holding its scene and mesh.
    let job = farm.submit(&scene).await.unwrap();
    let scene_blobs = client::read_scene_blobs(&scene).unwrap();
    let job_blobs: Vec<BlobDigest> = scene_blobs.blobs.iter().map(|(d, _)| *d).collect();
    assert_eq!(job_blobs.len(), 2, "the scene and its mesh");
    // Blobs of 1.5 MiB: two fit beside the job's, a third pushes out the oldest.
    let a = upload(&farm, &junk(1, 3 * MIB / 2)).await;
    let b = upload(&farm, &junk(2, 3 * MIB / 2)).await;
    let c = upload(&farm, &junk(3, 3 * MIB / 2)).await;
    assert_eq!(stored(&data_dir, &[a, b, c]), [false, true, true]);
    let d = upload(&farm, &junk(4, 3 * MIB / 2)).await;
    assert_eq!(stored(&data_dir, &[b, c, d]), [false, true, true]);
    assert_eq!(
        stored(&data_dir, &job_blobs),
        [true, true],
        "the job's blobs are kept"
    );
    assert_eq!(blob_files(&data_dir), 4);
    assert_eq!(held(&farm, &[a, b, c, d]).await, [false, false, true, true]);
    // The job's blobs were there for its worker to read.
    farm.add_cpu_worker(1).await.unwrap();
    let mut cl = farm.client().await.unwrap();
    let status = within(client::watch_until_done(&mut cl, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32, "{status:?}");
    // Once the job has ended its blobs are evictable like any other, least recently used first:
    // the worker's reads made them newer than `c` and `d`, which go first...
    let e = upload(&farm, &junk(5, 3 * MIB / 2)).await;
    let f = upload(&farm, &junk(6, 3 * MIB / 2)).await;
    assert_eq!(stored(&data_dir, &[c, d, e, f]), [false, false, true, true]);
    assert_eq!(stored(&data_dir, &job_blobs), [true, true]);
    // ... and then they go, before the newer `e`.
    let g = upload(&farm, &junk(7, 3 * MIB / 2)).await;
    assert_eq!(stored(&data_dir, &job_blobs), [false, false]);
    assert_eq!(stored(&data_dir, &[e, f, g]), [false, true, true]);
    assert_eq!(blob_files(&data_dir), 2, "evicted blobs leave no file");
    assert_eq!(held(&farm, &job_blobs).await, [false, false]);
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_upload_that_cannot_fit_is_refused_while_it_streams_and_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene(&dir.path().join("scene"), 32, 16, 16, 1).unwrap();
    let data_dir = dir.path().join("data");
    let farm = farm_with_cap(&data_dir, 4 * MIB).await;
    // A running job (no workers) holds its scene, its mesh and a 3 MiB asset.
    let mut c = farm.client().await.unwrap();
    let blobs = client::read_scene_blobs(&scene).unwrap();
    client::upload_missing(&mut c, &blobs).await.unwrap();
    let big = junk(9, 3 * MIB);
    let big_digest = upload(&farm, &big).await;
    let mut request = client::submit_request(&blobs, "holder");
    request.assets.push(v1::Asset {
        path: "extra.bin".into(),
        digest: Some(big_digest.to_proto()),
    });
    c.submit_job(request).await.unwrap();
    // A 2 MiB upload: its first chunk goes out and the rest is never sent (the sender stays
    // open), yet the refusal comes: the cap is checked as the upload starts, not at its end.
    let blob = junk(10, 2 * MIB);
    let digest = BlobDigest::of(&blob);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(v1::WriteRequest {
        digest: Some(digest.to_proto()),
        data: blob[..MIB as usize].to_vec(),
    })
    .await
    .unwrap();
    let channel = tonic::transport::Endpoint::from_shared(farm.url.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut raw = BlobServiceClient::new(channel);
    let refusal = within(raw.write(ReceiverStream::new(rx)))
        .await
        .unwrap_err();
    assert_eq!(
        refusal.code(),
        tonic::Code::ResourceExhausted,
        "{refusal:?}"
    );
    assert!(
        refusal.message().contains("no room"),
        "{}",
        refusal.message()
    );
    assert!(
        refusal.message().contains("max_blob_store_bytes"),
        "{}",
        refusal.message()
    );
    drop(tx);
    // A stream with more bytes than it declared is refused at the chunk that overflows.
    let short = BlobDigest::of(&blob[..MIB as usize / 2]);
    let overflowing = vec![
        v1::WriteRequest {
            digest: Some(short.to_proto()),
            data: blob[..MIB as usize / 2].to_vec(),
        },
        v1::WriteRequest {
            digest: None,
            data: blob[..10].to_vec(),
        },
    ];
    let e = raw
        .write(tokio_stream::iter(overflowing))
        .await
        .unwrap_err();
    assert!(
        e.message().contains("more bytes than the declared"),
        "{e:?}"
    );
    // Neither left a file: no blob, no temporary upload.
    assert_eq!(held(&farm, &[digest, short]).await, [false, false]);
    assert!(
        std::fs::read_dir(data_dir.join("blobs/tmp"))
            .unwrap()
            .next()
            .is_none(),
        "no temporary file is left behind"
    );
    farm.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_frame_over_the_memory_budget_is_assembled_on_disk_with_the_outputs_of_the_memory_path() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (96, 64);
    let scene = tiny_tree_scene(&dir.path().join("scene"), w, h, 16, 1).unwrap();
    let (ref_exr, ref_png) = reference_render(&scene).unwrap();
    // In memory: the default budget.
    let mut memory = Farm::start(CoordinatorConfig::default()).await.unwrap();
    memory.add_cpu_worker(1).await.unwrap();
    let (_, mem_exr, mem_png) = within(memory.render(&scene)).await.unwrap();
    memory.shutdown().await.unwrap();
    // On disk: a memory budget one byte short of the frame; tiles slowed so the scratch file
    // can be seen while they come in.
    let data_dir = dir.path().join("data");
    let mut disk = Farm::start(CoordinatorConfig {
        data_dir: Some(data_dir.clone()),
        admission: AdmissionLimits {
            max_job_framebuffer_bytes: Framebuffer::bytes_for(w, h) - 1,
            ..AdmissionLimits::default()
        },
        ..CoordinatorConfig::default()
    })
    .await
    .unwrap();
    let (backend, _) = TestBackend::cpu()
        .unwrap()
        .tile_delay(Duration::from_millis(30))
        .build();
    disk.add_worker_with(backend).await.unwrap();
    let job = disk.submit(&scene).await.unwrap();
    let scratch = data_dir.join("frames/frame-0/frame.scratch");
    let seen = within(async {
        loop {
            if let Ok(meta) = std::fs::metadata(&scratch) {
                break meta.len();
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await;
    assert_eq!(
        seen,
        u64::from(w * h) * 64,
        "the frame is in a scratch file"
    );
    let mut c = disk.client().await.unwrap();
    let status = within(client::watch_until_done(&mut c, &job, false, |_| {}))
        .await
        .unwrap();
    assert_eq!(status.state, v1::JobState::Succeeded as i32, "{status:?}");
    let exr = client::fetch_output(&mut c, &job, "exr").await.unwrap();
    let png = client::fetch_output(&mut c, &job, "png").await.unwrap();
    // Bit-exact: the same bytes as the frame assembled in memory, and as the direct render.
    assert!(exr == mem_exr, "the EXR assembled on disk differs");
    assert!(png == mem_png, "the PNG assembled on disk differs");
    assert!(exr == ref_exr && png == ref_png);
    assert!(
        !scratch.exists(),
        "the scratch file goes once the outputs are written"
    );
    let mut kept: Vec<String> = std::fs::read_dir(data_dir.join("frames/frame-0"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    kept.sort();
    assert_eq!(kept, ["image.exr", "image.png"]);
    disk.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_evicted_lighting_solve_is_not_handed_out_but_solved_again() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_tree_scene_lb(&dir.path().join("scene"), 32, 16, 16, 16).unwrap();
    let mut farm = farm_with_cap(&dir.path().join("data"), 8 * MIB).await;
    farm.add_cpu_worker(1).await.unwrap();
    let lighting_total = |s: &v1::JobStatus| s.progress.as_ref().unwrap().lighting_total;
    let (first, exr, _) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(lighting_total(&first), 1);
    let (second, _, _) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(lighting_total(&second), 0, "the stored solve is reused");
    // Eight MiB of newer blobs push out everything no running job uses, the solve included.
    for i in 0..8 {
        upload(&farm, &junk(20 + i, MIB)).await;
    }
    let (third, again, _) = within(farm.render(&scene)).await.unwrap();
    assert_eq!(
        lighting_total(&third),
        1,
        "an evicted solve is solved again"
    );
    assert!(again == exr);
    farm.shutdown().await.unwrap();
}
