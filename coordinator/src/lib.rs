//! sylva-coordinator: scheduler, job store and gRPC services (filled by the distribution work).
