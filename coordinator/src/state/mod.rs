//! The coordinator's durable state: an embedded SQLite database, `DATA/state.sqlite3`, that
//! records every job (its scene, assets and settings), every tile that entered a job's frame,
//! every failed attempt, every job's end and outputs, and the stored species lighting solutions,
//! so that a coordinator started again on the same data folder resumes where the last one died.
//!
//! - **Who writes.** The hub, under its lock, at each transition of a job (see `hub.rs` and
//!   `results.rs`): the scheduler stays a pure state machine, and this store only records what
//!   happened. Recovery (`recovery.rs`) reads it back once, at start.
//! - **Durability.** WAL journal, `synchronous = NORMAL`. A submission, a job's end, a forgotten
//!   job and a lighting solution are committed before the call returns; tile and failure rows
//!   go into a batch (one transaction) committed at [`MAX_BATCH_STATEMENTS`] rows, by the first
//!   row [`MAX_BATCH_AGE`] after it began, or else by the hub's periodic tick, so that
//!   recording costs little dispatch capacity. A
//!   committed transaction reaches the operating system before the commit returns, so a killed
//!   process (`kill -9`, an out-of-memory kill) loses only the open batch (its tiles are rendered
//!   again) and never leaves a database that does not open. A power loss may roll back the last
//!   transactions since a checkpoint, never corrupt the file. Tile pixels are not in the
//!   database: they are in the job's scratch frame, and each tile row carries the checksum of what
//!   was written there, checked when the tile is recovered.
//! - **Schema.** Versioned with migrations from the first version on ([`schema`]).
//! - **Job ids.** The secret that keys the job-id tags ([`crate::domain::job_id_string`]) and the
//!   last job number are kept in the `meta` table, so ids handed out before a restart stay valid
//!   and are never handed out again.

mod schema;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use rusqlite::{params, Connection, OptionalExtension as _};
use sylva_proto::digest::BlobDigest;

use crate::domain::{Asset, JobId, JobState, Outputs};
use crate::error::CoordinatorError;
use crate::lighting::SolveKey;

/// The database's file name in the data folder.
pub const STATE_FILE_NAME: &str = "state.sqlite3";

/// The newest schema version this build knows.
pub(crate) const SCHEMA_VERSION: u32 = schema::MIGRATIONS.len() as u32;

/// Milliseconds since the Unix epoch, now.
pub(crate) fn unix_ms_now() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
}

/// A new job as it is recorded at submission.
pub(crate) struct NewJob<'a> {
    pub(crate) id: JobId,
    pub(crate) name: &'a str,
    pub(crate) owner: &'a str,
    pub(crate) scene_toml: &'a str,
    pub(crate) scene: BlobDigest,
    pub(crate) assets: &'a [Asset],
    /// The job's folder under `frames/`.
    pub(crate) folder: &'a str,
    pub(crate) submitted_unix_ms: i64,
    /// Rendered progressively (decides its tasks when it is resumed).
    pub(crate) progressive: bool,
}

/// A tile that entered a job's frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct StoredTile {
    /// Its index in the job's tile list.
    pub(crate) tile: u32,
    /// Rays it cast.
    pub(crate) rays: u64,
    /// The checksum of its pixels as written to the scratch frame, when the frame is on disk.
    pub(crate) checksum: Option<[u8; 16]>,
    /// The key of the worker loop that rendered it, if it gave one.
    pub(crate) worker_key: Option<String>,
}

/// A failed attempt as the database holds it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct StoredFailure {
    /// The tile index, or `None` for a lighting task.
    pub(crate) tile: Option<u32>,
    /// Whether it was transient (counts toward the task's retry limit and the worker's blocklist).
    pub(crate) transient: bool,
    /// The key of the worker loop that failed, if it gave one.
    pub(crate) worker_key: Option<String>,
}

/// How a recorded job stands.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum StoredState {
    Running,
    /// Succeeded with the EXR and PNG of its first frame and of every later frame (a
    /// sequence's; empty for one frame).
    Succeeded {
        outputs: (BlobDigest, BlobDigest),
        later_frames: Vec<(BlobDigest, BlobDigest)>,
    },
    Failed(String),
    Cancelled,
}

/// A job as the database holds it.
#[derive(Clone, Debug)]
pub(crate) struct StoredJob {
    pub(crate) id: JobId,
    pub(crate) name: String,
    pub(crate) owner: String,
    pub(crate) scene_toml: String,
    pub(crate) scene: BlobDigest,
    pub(crate) assets: Vec<Asset>,
    pub(crate) folder: String,
    /// Rendered progressively.
    pub(crate) progressive: bool,
    pub(crate) state: StoredState,
    pub(crate) submitted_unix_ms: i64,
    pub(crate) ended_unix_ms: Option<i64>,
    /// Seconds from submission to its end, for an ended job.
    pub(crate) elapsed_s: Option<f64>,
    /// Every tile row, in the order they were recorded (a tile recorded twice appears twice).
    pub(crate) tiles: Vec<StoredTile>,
    /// Failed attempts, in the order they were recorded.
    pub(crate) failures: Vec<StoredFailure>,
}

/// Everything a coordinator starting on this database recovers.
#[derive(Debug, Default)]
pub(crate) struct Recovered {
    /// Every job, oldest first.
    pub(crate) jobs: Vec<StoredJob>,
    /// Stored lighting solutions.
    pub(crate) solutions: Vec<(SolveKey, BlobDigest)>,
}

/// The most statements one batch (one transaction) holds before it is committed.
pub(crate) const MAX_BATCH_STATEMENTS: u32 = 512;

/// The longest a batch stays open while rows come in (the next row commits an older one); the
/// hub's periodic tick commits one that no row follows.
pub(crate) const MAX_BATCH_AGE: Duration = Duration::from_millis(50);

/// An open transaction of tile and failure rows.
#[derive(Debug)]
struct Batch {
    /// Its number ([`StateStore::last_batch`] when it began).
    seq: u64,
    started: Instant,
    statements: u32,
}

/// Where the store's batches stand, for acknowledging results once their rows are durable: every
/// batch up to `committed` that is not in `rolled_back` reached the database.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub(crate) struct BatchMarks {
    /// The highest batch number committed.
    pub(crate) committed: u64,
    /// The last [`MAX_ROLLED_BACK_KEPT`] batches rolled back (a failed statement or commit).
    pub(crate) rolled_back: std::collections::VecDeque<u64>,
}

/// How many rolled-back batch numbers [`BatchMarks`] remembers (a rollback is a database error,
/// rare; a result waits for its batch for at most [`MAX_BATCH_AGE`] and a tick).
const MAX_ROLLED_BACK_KEPT: usize = 64;

impl BatchMarks {
    fn rolled_back(&mut self, seq: u64) {
        if self.rolled_back.len() == MAX_ROLLED_BACK_KEPT {
            self.rolled_back.pop_front();
        }
        self.rolled_back.push_back(seq);
    }
}

/// The open state database.
pub(crate) struct StateStore {
    conn: Connection,
    path: PathBuf,
    /// The open batch, if any: tile and failure rows are written in transactions of up to
    /// [`MAX_BATCH_STATEMENTS`], committed within [`MAX_BATCH_AGE`] (or at once by any other
    /// write), so that recording does not cost dispatch capacity.
    batch: Option<Batch>,
    /// The number of the last batch begun (0: none yet).
    last_batch: u64,
    /// The highest batch number committed, and those rolled back since last taken.
    marks: BatchMarks,
}

impl Drop for StateStore {
    fn drop(&mut self) {
        if let Err(e) = self.commit() {
            tracing::error!("{e}");
        }
    }
}

impl std::fmt::Debug for StateStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StateStore")
            .field("path", &self.path)
            .finish()
    }
}

impl StateStore {
    /// Opens (or creates) the database `dir/state.sqlite3` and brings its schema up to date.
    pub(crate) fn open(dir: &Path) -> Result<Self, CoordinatorError> {
        let path = dir.join(STATE_FILE_NAME);
        let conn = Connection::open(&path).map_err(|e| state_error(&path, "opening", &e))?;
        let store = Self {
            conn,
            path,
            batch: None,
            last_batch: 0,
            marks: BatchMarks::default(),
        };
        store
            .conn
            .execute_batch(
                "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL; PRAGMA foreign_keys = ON;",
            )
            .map_err(|e| store.error("configuring", &e))?;
        store.migrate()?;
        Ok(store)
    }

    fn error(&self, what: &str, e: &rusqlite::Error) -> CoordinatorError {
        state_error(&self.path, what, e)
    }

    /// The schema version recorded in the file.
    pub(crate) fn schema_version(&self) -> Result<u32, CoordinatorError> {
        self.conn
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .map_err(|e| self.error("reading the schema version of", &e))
    }

    fn migrate(&self) -> Result<(), CoordinatorError> {
        let found = self.schema_version()?;
        if found > SCHEMA_VERSION {
            return Err(CoordinatorError::State(format!(
                "{} has schema version {found}, newer than this coordinator knows \
                 ({SCHEMA_VERSION}): it was written by a newer sylva; run that version, or \
                 start on another data folder",
                self.path.display()
            )));
        }
        for (i, sql) in schema::MIGRATIONS.iter().enumerate().skip(found as usize) {
            let version = i + 1;
            let batch = format!("BEGIN; {sql}; PRAGMA user_version = {version}; COMMIT;");
            if let Err(e) = self.conn.execute_batch(&batch) {
                let _ = self.conn.execute_batch("ROLLBACK");
                return Err(self.error(&format!("migrating to schema version {version}"), &e));
            }
        }
        Ok(())
    }

    /// The secret keying job-id tags: the one recorded, or `fresh()` (recorded now) in a new
    /// database.
    pub(crate) fn job_id_key(
        &self,
        fresh: impl FnOnce() -> [u8; 32],
    ) -> Result<[u8; 32], CoordinatorError> {
        let stored: Option<Vec<u8>> = self
            .conn
            .query_row("SELECT value FROM meta WHERE key = 'job_id_key'", [], |r| {
                r.get(0)
            })
            .optional()
            .map_err(|e| self.error("reading the job-id key from", &e))?;
        match stored {
            Some(v) => <[u8; 32]>::try_from(v.as_slice()).map_err(|_| {
                CoordinatorError::State(format!(
                    "{}: the stored job-id key has {} bytes, not 32",
                    self.path.display(),
                    v.len()
                ))
            }),
            None => {
                let fresh = fresh();
                self.conn
                    .execute(
                        "INSERT INTO meta (key, value) VALUES ('job_id_key', ?1)",
                        [fresh.as_slice()],
                    )
                    .map_err(|e| self.error("recording the job-id key in", &e))?;
                Ok(fresh)
            }
        }
    }

    /// The highest job number ever handed out (0 in a new database).
    pub(crate) fn last_job_id(&self) -> Result<JobId, CoordinatorError> {
        let v: Option<i64> = self
            .conn
            .query_row(
                "SELECT value FROM meta WHERE key = 'last_job_id'",
                [],
                |r| r.get(0),
            )
            .optional()
            .map_err(|e| self.error("reading the last job id from", &e))?;
        Ok(v.map_or(0, |v| v.max(0) as JobId))
    }

    /// Runs `statements` in the open batch (beginning one if none is open), then commits the
    /// batch if `now`, if it holds [`MAX_BATCH_STATEMENTS`] or if it began [`MAX_BATCH_AGE`] ago. On an error the batch is rolled
    /// back: what it held is not recorded (the tiles in it are rendered again after a restart).
    fn write(
        &mut self,
        what: &str,
        now: bool,
        statements: impl FnOnce(&Connection) -> rusqlite::Result<()>,
    ) -> Result<(), CoordinatorError> {
        if self.batch.is_none() {
            self.conn
                .execute_batch("BEGIN")
                .map_err(|e| self.error(what, &e))?;
            self.last_batch += 1;
            self.batch = Some(Batch {
                seq: self.last_batch,
                started: Instant::now(),
                statements: 0,
            });
        }
        if let Err(e) = statements(&self.conn) {
            if let Some(b) = self.batch.take() {
                self.marks.rolled_back(b.seq);
            }
            let _ = self.conn.execute_batch("ROLLBACK");
            return Err(self.error(what, &e));
        }
        let batch = self.batch.as_mut().expect("a batch is open");
        batch.statements += 1;
        if now
            || batch.statements >= MAX_BATCH_STATEMENTS
            || batch.started.elapsed() >= MAX_BATCH_AGE
        {
            self.commit()?;
        }
        Ok(())
    }

    /// The number of the batch that holds the rows written so far: the open one, or the last one
    /// begun. Rows written before this call are durable once [`BatchMarks::committed`] reaches it
    /// and it was not rolled back.
    pub(crate) fn current_batch(&self) -> u64 {
        self.last_batch
    }

    /// Makes a statement of the open batch fail, as a database error would: the batch is rolled
    /// back.
    #[cfg(test)]
    pub(crate) fn fail_a_statement(&mut self) {
        let failed = self.write("failing on purpose in", false, |c| {
            c.execute_batch("INSERT INTO no_such_table VALUES (1)")
        });
        assert!(failed.is_err(), "the statement was meant to fail");
    }

    /// The highest batch committed, and the last batches rolled back.
    pub(crate) fn marks(&self) -> &BatchMarks {
        &self.marks
    }

    /// Commits the open batch, if any.
    pub(crate) fn commit(&mut self) -> Result<(), CoordinatorError> {
        if let Some(b) = self.batch.take() {
            if let Err(e) = self.conn.execute_batch("COMMIT") {
                let _ = self.conn.execute_batch("ROLLBACK");
                self.marks.rolled_back(b.seq);
                return Err(self.error("committing to", &e));
            }
            self.marks.committed = b.seq;
        }
        Ok(())
    }

    /// Commits the open batch if it began [`MAX_BATCH_AGE`] or longer ago (the hub's periodic
    /// tick calls this, so no row waits long).
    pub(crate) fn commit_if_due(&mut self) -> Result<(), CoordinatorError> {
        match &self.batch {
            Some(b) if b.started.elapsed() >= MAX_BATCH_AGE => self.commit(),
            _ => Ok(()),
        }
    }

    /// Records a new, running job (and that its number is taken), at once: a job is accepted
    /// only once it is recorded.
    pub(crate) fn insert_job(&mut self, job: &NewJob<'_>) -> Result<(), CoordinatorError> {
        let id = to_i64(job.id);
        self.write("recording a job in", true, |conn| {
            conn.execute(
                "INSERT INTO jobs (id, name, owner, scene_toml, scene_sha256, scene_size, folder, \
                 state, submitted_unix_ms, progressive) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, 'running', ?8, ?9)",
                params![
                    id,
                    job.name,
                    job.owner,
                    job.scene_toml,
                    job.scene.sha256.as_slice(),
                    to_i64(job.scene.size_bytes),
                    job.folder,
                    job.submitted_unix_ms,
                    i64::from(job.progressive)
                ],
            )?;
            let mut insert = conn.prepare_cached(
                "INSERT INTO assets (job, position, path, sha256, size) VALUES (?1, ?2, ?3, ?4, ?5)",
            )?;
            for (i, a) in job.assets.iter().enumerate() {
                insert.execute(params![
                    id,
                    i as i64,
                    a.path,
                    a.digest.sha256.as_slice(),
                    to_i64(a.digest.size_bytes)
                ])?;
            }
            conn.execute(
                "INSERT INTO meta (key, value) VALUES ('last_job_id', ?1) \
                 ON CONFLICT (key) DO UPDATE SET value = max(value, excluded.value)",
                [id],
            )?;
            Ok(())
        })
    }

    /// Records that tile `tile` of job `job` entered its frame, from `worker` (in the open batch).
    pub(crate) fn record_tile(
        &mut self,
        job: JobId,
        tile: &StoredTile,
        worker: &str,
    ) -> Result<(), CoordinatorError> {
        self.write("recording a tile in", false, |conn| {
            conn.prepare_cached(
                "INSERT INTO tiles (job, tile, rays, checksum, worker, at_unix_ms, worker_key) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            )?
            .execute(params![
                to_i64(job),
                tile.tile,
                to_i64(tile.rays),
                tile.checksum.as_ref().map(<[u8; 16]>::as_slice),
                worker,
                unix_ms_now(),
                tile.worker_key,
            ])
            .map(drop)
        })
    }

    /// Records a failed attempt of job `job`'s task `task` (tile index `tile` when it is a tile)
    /// by `worker` (its listing name, and its key when it gave one), in the open batch.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn record_failure(
        &mut self,
        job: JobId,
        task: &str,
        tile: Option<u32>,
        worker: &str,
        worker_key: Option<&str>,
        kind: &str,
        error: &str,
    ) -> Result<(), CoordinatorError> {
        self.write("recording a failure in", false, |conn| {
            conn.prepare_cached(
                "INSERT INTO failures (job, task, tile, worker, kind, error, at_unix_ms, \
                 worker_key) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
            )?
            .execute(params![
                to_i64(job),
                task,
                tile,
                worker,
                kind,
                error,
                unix_ms_now(),
                worker_key,
            ])
            .map(drop)
        })
    }

    /// Records the end of job `job`, at once: its state, its outputs when it succeeded, and how
    /// long it took. Its tile rows stay until the job is forgotten.
    pub(crate) fn end_job(
        &mut self,
        job: JobId,
        state: &JobState,
        outputs: Option<&Outputs>,
        elapsed_s: f64,
    ) -> Result<(), CoordinatorError> {
        let (name, error) = match state {
            JobState::Succeeded => ("succeeded", None),
            JobState::Failed(e) => ("failed", Some(e.as_str())),
            JobState::Cancelled => ("cancelled", None),
            JobState::Running | JobState::Finalizing => return Ok(()),
        };
        let digest = |d: Option<&BlobDigest>| {
            (
                d.map(|d| d.sha256.to_vec()),
                d.map(|d| to_i64(d.size_bytes)),
            )
        };
        let (exr_sha, exr_size) = digest(outputs.map(|o| &o.exr.digest));
        let (png_sha, png_size) = digest(outputs.map(|o| &o.png.digest));
        let later = outputs.map(|o| o.later_frames.as_slice()).unwrap_or(&[]);
        self.write("recording the end of a job in", true, |conn| {
            for (i, f) in later.iter().enumerate() {
                conn.execute(
                    "INSERT OR REPLACE INTO frame_outputs (job, frame, exr_sha256, exr_size, \
                     png_sha256, png_size) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                    params![
                        to_i64(job),
                        to_i64(i as u64 + 1),
                        f.exr.digest.sha256.to_vec(),
                        to_i64(f.exr.digest.size_bytes),
                        f.png.digest.sha256.to_vec(),
                        to_i64(f.png.digest.size_bytes)
                    ],
                )?;
            }
            conn.execute(
                "UPDATE jobs SET state = ?2, error = ?3, ended_unix_ms = ?4, elapsed_s = ?5, \
                 exr_sha256 = ?6, exr_size = ?7, png_sha256 = ?8, png_size = ?9 WHERE id = ?1",
                params![
                    to_i64(job),
                    name,
                    error,
                    unix_ms_now(),
                    elapsed_s,
                    exr_sha,
                    exr_size,
                    png_sha,
                    png_size
                ],
            )
            .map(drop)
        })
    }

    /// Forgets job `job` and everything recorded of it.
    pub(crate) fn delete_job(&mut self, job: JobId) -> Result<(), CoordinatorError> {
        self.write("forgetting a job in", true, |conn| {
            conn.execute("DELETE FROM jobs WHERE id = ?1", [to_i64(job)])
                .map(drop)
        })
    }

    /// Records `digest` as the stored solution of solve key `key`.
    pub(crate) fn put_solution(
        &mut self,
        key: &SolveKey,
        digest: &BlobDigest,
    ) -> Result<(), CoordinatorError> {
        self.write("recording a lighting solution in", true, |conn| {
            conn.execute(
                "INSERT INTO solutions (solve_key, sha256, size, at_unix_ms) \
                 VALUES (?1, ?2, ?3, ?4) ON CONFLICT (solve_key) DO UPDATE SET \
                 sha256 = excluded.sha256, size = excluded.size, at_unix_ms = excluded.at_unix_ms",
                params![
                    key.as_slice(),
                    digest.sha256.as_slice(),
                    to_i64(digest.size_bytes),
                    unix_ms_now()
                ],
            )
            .map(drop)
        })
    }

    /// Forgets the stored solution of `key` if it is `digest`.
    pub(crate) fn delete_solution(
        &mut self,
        key: &SolveKey,
        digest: &BlobDigest,
    ) -> Result<(), CoordinatorError> {
        self.write("forgetting a lighting solution in", true, |conn| {
            conn.execute(
                "DELETE FROM solutions WHERE solve_key = ?1 AND sha256 = ?2",
                params![key.as_slice(), digest.sha256.as_slice()],
            )
            .map(drop)
        })
    }

    /// Everything recorded, for a coordinator starting on this database.
    pub(crate) fn load(&self) -> Result<Recovered, CoordinatorError> {
        self.load_inner()
            .map_err(|e| self.error("reading the recorded jobs from", &e))
    }

    fn load_inner(&self) -> rusqlite::Result<Recovered> {
        let mut jobs = Vec::new();
        let mut select = self.conn.prepare(
            "SELECT id, name, owner, scene_toml, scene_sha256, scene_size, folder, state, error, \
             submitted_unix_ms, ended_unix_ms, elapsed_s, exr_sha256, exr_size, png_sha256, \
             png_size, progressive FROM jobs ORDER BY id",
        )?;
        let mut rows = select.query([])?;
        while let Some(r) = rows.next()? {
            let digest = |sha: usize, size: usize| -> rusqlite::Result<Option<BlobDigest>> {
                let sha: Option<Vec<u8>> = r.get(sha)?;
                let size: Option<i64> = r.get(size)?;
                Ok(match (sha, size) {
                    (Some(sha), Some(size)) => Some(blob_digest(&sha, size)?),
                    _ => None,
                })
            };
            let state: String = r.get(7)?;
            let state = match state.as_str() {
                "running" => StoredState::Running,
                "succeeded" => match (digest(12, 13)?, digest(14, 15)?) {
                    (Some(exr), Some(png)) => StoredState::Succeeded {
                        outputs: (exr, png),
                        later_frames: Vec::new(),
                    },
                    _ => StoredState::Failed("its outputs were not recorded".into()),
                },
                "failed" => StoredState::Failed(r.get::<_, Option<String>>(8)?.unwrap_or_default()),
                _ => StoredState::Cancelled,
            };
            jobs.push(StoredJob {
                id: r.get::<_, i64>(0)? as JobId,
                name: r.get(1)?,
                owner: r.get(2)?,
                scene_toml: r.get(3)?,
                scene: blob_digest(&r.get::<_, Vec<u8>>(4)?, r.get(5)?)?,
                assets: Vec::new(),
                folder: r.get(6)?,
                progressive: r.get::<_, i64>(16)? != 0,
                state,
                submitted_unix_ms: r.get(9)?,
                ended_unix_ms: r.get(10)?,
                elapsed_s: r.get(11)?,
                tiles: Vec::new(),
                failures: Vec::new(),
            });
        }
        let index: std::collections::HashMap<JobId, usize> =
            jobs.iter().enumerate().map(|(i, j)| (j.id, i)).collect();
        let mut assets = self
            .conn
            .prepare("SELECT job, path, sha256, size FROM assets ORDER BY job, position")?;
        let mut rows = assets.query([])?;
        while let Some(r) = rows.next()? {
            if let Some(&i) = index.get(&(r.get::<_, i64>(0)? as JobId)) {
                jobs[i].assets.push(Asset {
                    path: r.get(1)?,
                    digest: blob_digest(&r.get::<_, Vec<u8>>(2)?, r.get(3)?)?,
                });
            }
        }
        let mut frame_outputs = self.conn.prepare(
            "SELECT job, exr_sha256, exr_size, png_sha256, png_size FROM frame_outputs \
             ORDER BY job, frame",
        )?;
        let mut rows = frame_outputs.query([])?;
        while let Some(r) = rows.next()? {
            if let Some(&i) = index.get(&(r.get::<_, i64>(0)? as JobId)) {
                let exr = blob_digest(&r.get::<_, Vec<u8>>(1)?, r.get(2)?)?;
                let png = blob_digest(&r.get::<_, Vec<u8>>(3)?, r.get(4)?)?;
                if let StoredState::Succeeded { later_frames, .. } = &mut jobs[i].state {
                    later_frames.push((exr, png));
                }
            }
        }
        let mut tiles = self
            .conn
            .prepare("SELECT job, tile, rays, checksum, worker_key FROM tiles ORDER BY id")?;
        let mut rows = tiles.query([])?;
        while let Some(r) = rows.next()? {
            if let Some(&i) = index.get(&(r.get::<_, i64>(0)? as JobId)) {
                let checksum: Option<Vec<u8>> = r.get(3)?;
                jobs[i].tiles.push(StoredTile {
                    tile: r.get(1)?,
                    rays: r.get::<_, i64>(2)?.max(0) as u64,
                    checksum: checksum.and_then(|c| <[u8; 16]>::try_from(c.as_slice()).ok()),
                    worker_key: r.get(4)?,
                });
            }
        }
        let mut failures = self
            .conn
            .prepare("SELECT job, tile, kind, worker_key FROM failures ORDER BY id")?;
        let mut rows = failures.query([])?;
        while let Some(r) = rows.next()? {
            if let Some(&i) = index.get(&(r.get::<_, i64>(0)? as JobId)) {
                let kind: String = r.get(2)?;
                jobs[i].failures.push(StoredFailure {
                    tile: r.get(1)?,
                    transient: kind == "transient",
                    worker_key: r.get(3)?,
                });
            }
        }
        let mut solutions = Vec::new();
        let mut select = self
            .conn
            .prepare("SELECT solve_key, sha256, size FROM solutions")?;
        let mut rows = select.query([])?;
        while let Some(r) = rows.next()? {
            let key: Vec<u8> = r.get(0)?;
            if let Ok(key) = SolveKey::try_from(key.as_slice()) {
                solutions.push((key, blob_digest(&r.get::<_, Vec<u8>>(1)?, r.get(2)?)?));
            }
        }
        Ok(Recovered { jobs, solutions })
    }

    /// `PRAGMA integrity_check`: `Ok` when SQLite finds the file sound, else what it found.
    #[cfg(test)]
    pub(crate) fn integrity_check(&self) -> Result<(), CoordinatorError> {
        let report: String = self
            .conn
            .query_row("PRAGMA integrity_check", [], |r| r.get(0))
            .map_err(|e| self.error("checking", &e))?;
        if report == "ok" {
            Ok(())
        } else {
            Err(CoordinatorError::State(format!(
                "{} failed its integrity check: {report}",
                self.path.display()
            )))
        }
    }
}

/// What [`inspect`] finds in a data folder's state database.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct StateReport {
    /// Whether `PRAGMA integrity_check` found the file sound.
    pub integrity_ok: bool,
    /// The schema version recorded in the file.
    pub schema_version: u32,
    /// Jobs recorded, by state (`running`, `succeeded`, `failed`, `cancelled`).
    pub jobs_by_state: Vec<(String, u64)>,
    /// Tile rows: tiles that entered a frame from a worker.
    pub tiles_recorded: u64,
    /// Tiles (job, tile index) that entered their frame more than once, as rows beyond the first.
    pub tiles_recorded_again: u64,
    /// Failed attempts recorded.
    pub failures: u64,
    /// Stored lighting solutions.
    pub solutions: u64,
}

/// Opens the state database of data folder `data_dir` (read only, beside a running coordinator
/// or after one died) and reports what it holds and whether it is sound: for operators and the
/// chaos test.
pub fn inspect(data_dir: &Path) -> Result<StateReport, CoordinatorError> {
    let path = data_dir.join(STATE_FILE_NAME);
    let conn = Connection::open_with_flags(&path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
        .map_err(|e| state_error(&path, "opening", &e))?;
    let count = |sql: &str| -> Result<u64, CoordinatorError> {
        conn.query_row(sql, [], |r| r.get::<_, i64>(0))
            .map(|n| n.max(0) as u64)
            .map_err(|e| state_error(&path, "reading", &e))
    };
    let integrity: String = conn
        .query_row("PRAGMA integrity_check", [], |r| r.get(0))
        .map_err(|e| state_error(&path, "checking", &e))?;
    let mut jobs_by_state = Vec::new();
    let mut select = conn
        .prepare("SELECT state, count(*) FROM jobs GROUP BY state ORDER BY state")
        .map_err(|e| state_error(&path, "reading", &e))?;
    let rows = select
        .query_map([], |r| {
            Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)?.max(0) as u64))
        })
        .map_err(|e| state_error(&path, "reading", &e))?;
    for row in rows {
        jobs_by_state.push(row.map_err(|e| state_error(&path, "reading", &e))?);
    }
    let tiles_recorded = count("SELECT count(*) FROM tiles")?;
    let distinct = count("SELECT count(*) FROM (SELECT DISTINCT job, tile FROM tiles)")?;
    Ok(StateReport {
        integrity_ok: integrity == "ok",
        schema_version: conn
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .map_err(|e| state_error(&path, "reading", &e))?,
        jobs_by_state,
        tiles_recorded,
        tiles_recorded_again: tiles_recorded - distinct,
        failures: count("SELECT count(*) FROM failures")?,
        solutions: count("SELECT count(*) FROM solutions")?,
    })
}

/// A digest read back from its two columns.
fn blob_digest(sha256: &[u8], size: i64) -> rusqlite::Result<BlobDigest> {
    let sha256 = <[u8; 32]>::try_from(sha256).map_err(|_| {
        rusqlite::Error::FromSqlConversionFailure(
            sha256.len(),
            rusqlite::types::Type::Blob,
            "a sha256 of other than 32 bytes".into(),
        )
    })?;
    Ok(BlobDigest {
        sha256,
        size_bytes: size.max(0) as u64,
    })
}

/// SQLite integers are signed 64-bit; every count and size here is far below `i64::MAX`.
fn to_i64(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

fn state_error(path: &Path, what: &str, e: &rusqlite::Error) -> CoordinatorError {
    CoordinatorError::State(format!("{what} the state database {}: {e}", path.display()))
}

#[cfg(test)]
mod tests;
