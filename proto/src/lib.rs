//! sylva-proto: the gRPC protocol (filled by the distribution work).
