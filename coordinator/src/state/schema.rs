//! The state database's schema and its migrations: version `n` of the schema is what the first
//! `n` entries of [`MIGRATIONS`] make of an empty database, and `PRAGMA user_version` records how
//! many have run. A database is brought up to date when it is opened, each migration in its own
//! transaction; one newer than this build knows is refused (a downgrade would lose state).
//!
//! Add a migration at the end; never edit one that has shipped.

/// The migrations, oldest first.
pub(crate) const MIGRATIONS: &[&str] = &[
    // 1: jobs and their assets, the tiles that entered their frames, failed attempts, stored lighting solutions.
    "CREATE TABLE meta (
         key TEXT PRIMARY KEY,
         value ANY NOT NULL
     ) STRICT;
     CREATE TABLE jobs (
         id INTEGER PRIMARY KEY,
         name TEXT NOT NULL,
         owner TEXT NOT NULL,
         scene_toml TEXT NOT NULL,
         scene_sha256 BLOB NOT NULL,
         scene_size INTEGER NOT NULL,
         folder TEXT NOT NULL,
         state TEXT NOT NULL CHECK (state IN ('running', 'succeeded', 'failed', 'cancelled')),
         error TEXT,
         submitted_unix_ms INTEGER NOT NULL,
         ended_unix_ms INTEGER,
         elapsed_s REAL,
         exr_sha256 BLOB,
         exr_size INTEGER,
         png_sha256 BLOB,
         png_size INTEGER
     ) STRICT;
     CREATE TABLE assets (
         job INTEGER NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
         position INTEGER NOT NULL,
         path TEXT NOT NULL,
         sha256 BLOB NOT NULL,
         size INTEGER NOT NULL,
         PRIMARY KEY (job, position)
     ) STRICT;
     CREATE TABLE tiles (
         id INTEGER PRIMARY KEY,
         job INTEGER NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
         tile INTEGER NOT NULL,
         rays INTEGER NOT NULL,
         checksum BLOB,
         worker TEXT NOT NULL,
         at_unix_ms INTEGER NOT NULL
     ) STRICT;
     CREATE INDEX tiles_by_job ON tiles(job, tile);
     CREATE TABLE failures (
         id INTEGER PRIMARY KEY,
         job INTEGER NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
         task TEXT NOT NULL,
         tile INTEGER,
         worker TEXT NOT NULL,
         kind TEXT NOT NULL,
         error TEXT NOT NULL,
         at_unix_ms INTEGER NOT NULL
     ) STRICT;
     CREATE INDEX failures_by_job ON failures(job);
     CREATE TABLE solutions (
         solve_key BLOB PRIMARY KEY,
         sha256 BLOB NOT NULL,
         size INTEGER NOT NULL,
         at_unix_ms INTEGER NOT NULL
     ) STRICT;",
    // 2: the key of the worker loop behind each tile and failure (its failure counts and
    // blocklists outlive its connection and the coordinator); NULL for rows of older versions and
    // of workers that give no key.
    "ALTER TABLE tiles ADD COLUMN worker_key TEXT;
     ALTER TABLE failures ADD COLUMN worker_key TEXT;",
    // 3: the outputs of the second and later frames of a succeeded sequence job (frame 0's stay
    // in `jobs`); `frame` is 0-based.
    "CREATE TABLE frame_outputs (
         job INTEGER NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
         frame INTEGER NOT NULL,
         exr_sha256 BLOB NOT NULL,
         exr_size INTEGER NOT NULL,
         png_sha256 BLOB NOT NULL,
         png_size INTEGER NOT NULL,
         PRIMARY KEY (job, frame)
     ) STRICT;",
    // 4: whether a job renders progressively (its tiles in passes of sample groups, which
    // decides its task layout when it is resumed); 0 for jobs of older versions.
    "ALTER TABLE jobs ADD COLUMN progressive INTEGER NOT NULL DEFAULT 0;",
];
