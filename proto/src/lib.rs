//! sylva-proto: the gRPC protocol of sylva, generated from `proto/sylva/v1/*.proto`.
//!
//! Owns the generated code, the protocol constants, content digests ([`digest`]), bearer tokens
//! on the wire ([`auth`]), the Prometheus text endpoint ([`metrics_http`]), clients' TLS settings ([`tls`]) and the wire form of `sylva_core`'s tiles and tile pixels
//! ([`convert`]). The generated types stop at the edges: the coordinator converts them to its domain types in its `convert` module, called only
//! by its services; the worker crate converts them on its side.

/// Version 1 of the protocol: messages, clients (`*_client`) and servers (`*_server`).
pub mod v1 {
    #![allow(missing_docs, clippy::all, clippy::pedantic, rust_2018_idioms)]
    tonic::include_proto!("sylva.v1");
}

/// KEDA's external scaler protocol (`proto/externalscaler/`), which the coordinator serves on
/// its ops port so that KEDA can scale workers by the queue.
pub mod externalscaler {
    #![allow(missing_docs, clippy::all, clippy::pedantic, rust_2018_idioms)]
    tonic::include_proto!("externalscaler");
}

/// The encoded `FileDescriptorSet` of `proto/sylva/v1`, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/sylva_descriptor.bin"));

/// The protocol revision of `proto/sylva/v1`, sent in a worker's hello. 3: `TilePixels` carries
/// the `ambient` AOV (a revision-2 worker's tiles would lack it). 4: `TaskFailed` carries a
/// failure kind and assignments a deadline. 5: the coordinator acknowledges results once they
/// are durable, and a hello carries the worker's key. 6: scenes may hold glTF species and frame
/// sequences (a revision-5 worker would refuse such a scene as invalid and fail its job). 7: tile
/// tasks may carry a sample range answered with `TileSums` (progressive rendering; a revision-6
/// worker would ignore the range and answer with the whole tile's pixels), and every renderer
/// sums a pixel's samples in the canonical groups of `sylva_core::tile::sample_passes`.
pub const PROTOCOL_VERSION: u32 = 7;

/// The largest payload of any chunked message (blob chunks, result chunks, output chunks): 1 MiB,
/// well under gRPC's 4 MiB default message limit.
pub const MAX_CHUNK_BYTES: usize = 1 << 20;

/// The largest message the services accept, bytes: a chunk plus generous framing.
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;

pub mod auth;
pub mod convert;
pub mod digest;
pub mod metrics_http;
pub mod tls;
