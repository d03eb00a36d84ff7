//! The state database on real files: schema versions, what a reopened database gives back, and
//! what ending and forgetting a job leave.

#![allow(clippy::unwrap_used)]

use super::*;
use crate::domain::OutputFile;

fn new_job(id: JobId, assets: &[Asset]) -> NewJob<'_> {
    NewJob {
        id,
        name: "stand",
        owner: "alice",
        scene_toml: "[camera]\n",
        scene: BlobDigest::of(b"scene"),
        assets,
        folder: "frame-0",
        submitted_unix_ms: 1_000,
        progressive: false,
    }
}

fn tile(tile: u32) -> StoredTile {
    StoredTile {
        tile,
        rays: 64 + u64::from(tile),
        checksum: Some([tile as u8; 16]),
        worker_key: (tile % 2 == 1).then(|| format!("key-{tile}")),
    }
}

fn failure(tile: Option<u32>, transient: bool, key: Option<&str>) -> StoredFailure {
    StoredFailure {
        tile,
        transient,
        worker_key: key.map(str::to_string),
    }
}

#[test]
fn a_new_database_gets_the_latest_schema_and_one_newer_than_this_build_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let store = StateStore::open(dir.path()).unwrap();
    assert_eq!(store.schema_version().unwrap(), SCHEMA_VERSION);
    store.integrity_check().unwrap();
    store
        .conn
        .execute_batch(&format!("PRAGMA user_version = {}", SCHEMA_VERSION + 1))
        .unwrap();
    drop(store);
    let e = StateStore::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains("newer than this coordinator knows"), "{e}");
    assert!(e.contains(STATE_FILE_NAME), "{e}");
}

#[test]
fn jobs_tiles_failures_solutions_and_the_job_id_key_survive_a_reopen() {
    let dir = tempfile::tempdir().unwrap();
    let assets = [
        Asset {
            path: "meshes/oak.obj".into(),
            digest: BlobDigest::of(b"oak"),
        },
        Asset {
            path: "leaf.png".into(),
            digest: BlobDigest::of(b"leaf"),
        },
    ];
    let key = {
        let mut store = StateStore::open(dir.path()).unwrap();
        assert_eq!(store.last_job_id().unwrap(), 0);
        let key = store.job_id_key(|| [7; 32]).unwrap();
        assert_eq!(key, [7; 32]);
        store.insert_job(&new_job(3, &assets)).unwrap();
        store
            .insert_job(&NewJob {
                progressive: true,
                ..new_job(5, &[])
            })
            .unwrap();
        store.record_tile(3, &tile(1), "w-a").unwrap();
        store.record_tile(3, &tile(0), "w-b").unwrap();
        store
            .record_failure(
                3,
                "tile 2",
                Some(2),
                "w-a",
                Some("key-a"),
                "transient",
                "boom",
            )
            .unwrap();
        store
            .record_failure(3, "lighting", None, "w-a", None, "unsupported", "no lb")
            .unwrap();
        store
            .put_solution(&[1; 32], &BlobDigest::of(b"lb"))
            .unwrap();
        store.put_solution(&[2; 32], &BlobDigest::of(b"x")).unwrap();
        store
            .delete_solution(&[2; 32], &BlobDigest::of(b"x"))
            .unwrap();
        // Only the named digest is forgotten.
        store
            .delete_solution(&[1; 32], &BlobDigest::of(b"other"))
            .unwrap();
        key
    };
    let store = StateStore::open(dir.path()).unwrap();
    assert_eq!(
        store.job_id_key(|| [9; 32]).unwrap(),
        key,
        "the recorded key wins"
    );
    assert_eq!(store.last_job_id().unwrap(), 5);
    let r = store.load().unwrap();
    assert_eq!(r.jobs.len(), 2);
    let j = &r.jobs[0];
    assert_eq!(
        (j.id, j.name.as_str(), j.owner.as_str()),
        (3, "stand", "alice")
    );
    assert_eq!(j.scene, BlobDigest::of(b"scene"));
    assert_eq!(j.scene_toml, "[camera]\n");
    assert_eq!(j.assets, assets);
    assert_eq!(j.state, StoredState::Running);
    assert_eq!(j.tiles, vec![tile(1), tile(0)], "in the order recorded");
    assert_eq!(
        j.failures,
        vec![
            failure(Some(2), true, Some("key-a")),
            failure(None, false, None)
        ]
    );
    assert!(r.jobs[1].tiles.is_empty() && r.jobs[1].assets.is_empty());
    assert!(
        !j.progressive && r.jobs[1].progressive,
        "the progressive flag is kept"
    );
    assert_eq!(r.solutions, vec![([1; 32], BlobDigest::of(b"lb"))]);
}

#[test]
fn an_ended_job_keeps_its_outputs_and_a_forgotten_one_leaves_no_rows() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = StateStore::open(dir.path()).unwrap();
    for id in [1, 2, 3] {
        store.insert_job(&new_job(id, &[])).unwrap();
        store.record_tile(id, &tile(0), "w").unwrap();
    }
    let outputs = Outputs {
        exr: OutputFile {
            path: "x/image.exr".into(),
            digest: BlobDigest::of(b"exr"),
        },
        png: OutputFile {
            path: "x/image.png".into(),
            digest: BlobDigest::of(b"png"),
        },
        // A sequence's second frame: its outputs come back from their own table.
        later_frames: vec![crate::domain::FrameFiles {
            exr: OutputFile {
                path: "x/frame_0002.exr".into(),
                digest: BlobDigest::of(b"exr 2"),
            },
            png: OutputFile {
                path: "x/frame_0002.png".into(),
                digest: BlobDigest::of(b"png 2"),
            },
        }],
    };
    store
        .end_job(1, &JobState::Succeeded, Some(&outputs), 2.5)
        .unwrap();
    store
        .end_job(2, &JobState::Failed("no workers".into()), None, 1.0)
        .unwrap();
    store.delete_job(3).unwrap();
    let r = store.load().unwrap();
    assert_eq!(r.jobs.len(), 2);
    assert_eq!(
        r.jobs[0].state,
        StoredState::Succeeded {
            outputs: (outputs.exr.digest, outputs.png.digest),
            later_frames: vec![(BlobDigest::of(b"exr 2"), BlobDigest::of(b"png 2"))],
        }
    );
    assert_eq!(r.jobs[0].elapsed_s, Some(2.5));
    assert!(r.jobs[0].ended_unix_ms.is_some());
    assert_eq!(r.jobs[1].state, StoredState::Failed("no workers".into()));
    let orphans: i64 = store
        .conn
        .query_row("SELECT count(*) FROM tiles WHERE job = 3", [], |r| r.get(0))
        .unwrap();
    assert_eq!(orphans, 0, "a forgotten job's tiles go with it");
    assert_eq!(
        store.last_job_id().unwrap(),
        3,
        "a forgotten job's number is never handed out again"
    );
}

#[test]
fn a_first_version_database_is_migrated_and_its_rows_read_without_worker_keys() {
    let dir = tempfile::tempdir().unwrap();
    // A database as the first schema version left it, with one job, a tile and a failure.
    let conn = rusqlite::Connection::open(dir.path().join(STATE_FILE_NAME)).unwrap();
    conn.execute_batch(&format!(
        "BEGIN; {}; PRAGMA user_version = 1; COMMIT;",
        super::schema::MIGRATIONS[0]
    ))
    .unwrap();
    conn.execute(
        "INSERT INTO jobs (id, name, owner, scene_toml, scene_sha256, scene_size, folder, state, \
         submitted_unix_ms) VALUES (4, 'old', 'bob', '', ?1, 0, 'frame-4', 'running', 1)",
        [BlobDigest::of(b"").sha256.to_vec()],
    )
    .unwrap();
    conn.execute_batch(
        "INSERT INTO tiles (job, tile, rays, checksum, worker, at_unix_ms) \
         VALUES (4, 7, 9, NULL, 'worker-1', 2);
         INSERT INTO failures (job, task, tile, worker, kind, error, at_unix_ms) \
         VALUES (4, 'tile 7', 7, 'worker-1', 'transient', 'boom', 3);",
    )
    .unwrap();
    drop(conn);
    let store = StateStore::open(dir.path()).unwrap();
    assert_eq!(store.schema_version().unwrap(), SCHEMA_VERSION);
    store.integrity_check().unwrap();
    let r = store.load().unwrap();
    let j = &r.jobs[0];
    assert_eq!(j.id, 4);
    assert_eq!(
        j.tiles,
        vec![StoredTile {
            tile: 7,
            rays: 9,
            checksum: None,
            worker_key: None
        }]
    );
    assert_eq!(j.failures, vec![failure(Some(7), true, None)]);
}
