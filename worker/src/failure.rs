//! How a task failed, in the terms the coordinator acts on (proto `FailureKind`): a transient
//! failure is retried, an unsupported one keeps the task off this worker's backend, a fatal one
//! (a bad scene) fails the job, and an unusable lighting blob is solved again. Every error on the
//! way from an assignment to its result carries its kind here, so that the kind reaches the wire
//! without being flattened into a string and guessed back.

use sylva_proto::v1;

use crate::backend::BackendError;

/// What the coordinator should do about a failed task.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FailureKind {
    /// Might work on another try: a device error, a failed fetch, an abandoned hung task.
    Transient,
    /// This worker's backend cannot do the task.
    Unsupported,
    /// No worker can: the scene or its assets are bad.
    Fatal,
    /// The assignment's lighting blob of species `species` (its index in the scene) could not be
    /// attached (corrupt, or solved for another species or settings).
    LightingUnusable {
        /// The species' index in the scene's `[[species]]` list.
        species: usize,
    },
}

/// A failed task: its kind and what went wrong, with context.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct TaskFailure {
    /// What the coordinator should do about it.
    pub kind: FailureKind,
    /// What went wrong.
    pub message: String,
}

impl TaskFailure {
    /// A failure of `kind`.
    pub fn new(kind: FailureKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
        }
    }

    /// A transient failure.
    pub fn transient(message: impl Into<String>) -> Self {
        Self::new(FailureKind::Transient, message)
    }

    /// A fatal failure (bad input).
    pub fn fatal(message: impl Into<String>) -> Self {
        Self::new(FailureKind::Fatal, message)
    }

    /// The same failure with `context` in front of its message.
    #[must_use]
    pub fn context(self, context: impl std::fmt::Display) -> Self {
        Self {
            kind: self.kind,
            message: format!("{context}: {}", self.message),
        }
    }

    /// The wire report of this failure of task `task_id`.
    pub fn to_proto(&self, task_id: u64) -> v1::TaskFailed {
        let (kind, species) = match self.kind {
            FailureKind::Transient => (v1::FailureKind::Transient, 0),
            FailureKind::Unsupported => (v1::FailureKind::Unsupported, 0),
            FailureKind::Fatal => (v1::FailureKind::Fatal, 0),
            FailureKind::LightingUnusable { species } => (
                v1::FailureKind::LightingUnusable,
                u32::try_from(species).unwrap_or(u32::MAX),
            ),
        };
        v1::TaskFailed {
            task_id,
            error: self.message.clone(),
            kind: kind as i32,
            species_index: species,
        }
    }
}

impl From<BackendError> for TaskFailure {
    /// A device error is transient, an unsupported task unsupported, and a lighting solve that
    /// fails (bad settings, a mesh that cannot be voxelised, no convergence) fatal: another
    /// worker would fail the same way.
    fn from(e: BackendError) -> Self {
        let kind = match &e {
            BackendError::Device(_) => FailureKind::Transient,
            BackendError::Unsupported(_) => FailureKind::Unsupported,
            BackendError::Solve(_) => FailureKind::Fatal,
        };
        Self::new(kind, e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_kind_reaches_the_wire_as_its_own_proto_kind_with_the_species() {
        let cases = [
            (FailureKind::Transient, v1::FailureKind::Transient, 0),
            (FailureKind::Unsupported, v1::FailureKind::Unsupported, 0),
            (FailureKind::Fatal, v1::FailureKind::Fatal, 0),
            (
                FailureKind::LightingUnusable { species: 3 },
                v1::FailureKind::LightingUnusable,
                3,
            ),
        ];
        for (kind, wire, species) in cases {
            let p = TaskFailure::new(kind, "why").context("tile 1").to_proto(7);
            assert_eq!(p.task_id, 7);
            assert_eq!(p.kind, wire as i32, "{kind:?}");
            assert_eq!(p.species_index, species);
            assert_eq!(p.error, "tile 1: why");
        }
    }

    #[test]
    fn backend_errors_keep_their_meaning() {
        let kind = |e| TaskFailure::from(e).kind;
        assert_eq!(
            kind(BackendError::Device("lost".into())),
            FailureKind::Transient
        );
        assert_eq!(
            kind(BackendError::Unsupported("path tracing".into())),
            FailureKind::Unsupported
        );
        assert_eq!(
            kind(BackendError::Solve("did not converge".into())),
            FailureKind::Fatal
        );
    }
}
