//! The coordinator's errors, with context, and their one conversion to `tonic::Status` at the edge.

use sylva_proto::digest::{BlobDigest, DigestError};

/// Everything a coordinator call can fail with.
#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    /// A digest on the wire is malformed.
    #[error("{context}: {source}")]
    BadDigest {
        /// Which field held it.
        context: String,
        /// What is wrong with it.
        source: DigestError,
    },
    /// A referenced blob is not in the store.
    #[error("{what} {digest} is not in the blob store; upload it with BlobService.Write first")]
    MissingBlob {
        /// What the blob was meant to be.
        what: String,
        /// Its name.
        digest: BlobDigest,
    },
    /// Uploaded bytes do not match their declared digest.
    #[error(
        "uploaded bytes do not match the declared digest: declared {declared}, received {actual}"
    )]
    WrongDigest {
        /// What the client said.
        declared: BlobDigest,
        /// What arrived.
        actual: BlobDigest,
    },
    /// Stored bytes no longer hash to their name (memory or disk corruption).
    #[error("blob {0} is corrupt in the store")]
    CorruptBlob(BlobDigest),
    /// A request field is invalid.
    #[error("{0}")]
    InvalidArgument(String),
    /// The scene does not parse or validate.
    #[error("invalid scene: {0}")]
    InvalidScene(String),
    /// A size limit was exceeded.
    #[error("{0}")]
    TooLarge(String),
    /// No job has this id.
    #[error("no job with id {0:?}")]
    UnknownJob(String),
    /// The request is valid but not now (e.g. fetching the result of a running job).
    #[error("{0}")]
    NotReady(String),
    /// A worker broke the protocol.
    #[error("protocol violation: {0}")]
    Protocol(String),
    /// The coordinator ends a worker's stream (lease expired, shutting down).
    #[error("{0}")]
    Unavailable(String),
    /// An output could not be produced.
    #[error("{0}")]
    Internal(String),
    /// The coordinator's own files (blob store, scratch frames, outputs) could not be read or
    /// written.
    #[error("{what}: {source}")]
    Storage {
        /// What was being done, with the path.
        what: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The state database (see `state/`) could not be opened, read or written.
    #[error("{0}")]
    State(String),
    /// Another coordinator holds the data folder's lock (see `data_lock.rs`).
    #[error("{}", in_use_message(dir, *holder_pid))]
    DataDirInUse {
        /// The data folder.
        dir: std::path::PathBuf,
        /// The holder's process id, as it wrote it into the lock file.
        holder_pid: Option<u32>,
    },
}

/// The message of [`CoordinatorError::DataDirInUse`].
fn in_use_message(dir: &std::path::Path, holder_pid: Option<u32>) -> String {
    let holder = match holder_pid {
        Some(pid) => format!("another coordinator (pid {pid})"),
        None => "another coordinator".to_string(),
    };
    format!(
        "the data folder {} is in use by {holder}: one coordinator per data folder; stop that \
         one or give this one another data_dir (--data-dir)",
        dir.display()
    )
}

impl From<CoordinatorError> for tonic::Status {
    fn from(e: CoordinatorError) -> Self {
        use CoordinatorError as E;
        let message = e.to_string();
        match e {
            E::BadDigest { .. }
            | E::WrongDigest { .. }
            | E::InvalidArgument(_)
            | E::InvalidScene(_) => tonic::Status::invalid_argument(message),
            E::MissingBlob { .. } | E::NotReady(_) | E::Protocol(_) => {
                tonic::Status::failed_precondition(message)
            }
            E::CorruptBlob(_) => tonic::Status::data_loss(message),
            E::TooLarge(_) => tonic::Status::resource_exhausted(message),
            E::UnknownJob(_) => tonic::Status::not_found(message),
            E::Unavailable(_) => tonic::Status::unavailable(message),
            E::Internal(_) | E::Storage { .. } | E::State(_) | E::DataDirInUse { .. } => {
                tonic::Status::internal(message)
            }
        }
    }
}
