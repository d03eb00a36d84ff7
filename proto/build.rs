//! Compiles the `.proto` files under `sylva/v1/` and KEDA's external scaler protocol
//! (`externalscaler/`) with protox (a pure-Rust protobuf compiler, so no system `protoc` is
//! needed) and generates prost messages plus tonic clients and servers. The compiled descriptors
//! of sylva's own services are written beside the code for gRPC reflection.

use prost::Message as _;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let sylva = [
        "sylva/v1/common.proto",
        "sylva/v1/blob.proto",
        "sylva/v1/render.proto",
        "sylva/v1/worker.proto",
    ];
    let scaler = ["externalscaler/externalscaler.proto"];
    for f in sylva.iter().chain(&scaler) {
        println!("cargo:rerun-if-changed={f}");
    }
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let fds = protox::compile(sylva, ["."])?;
    std::fs::write(out_dir.join("sylva_descriptor.bin"), fds.encode_to_vec())?;
    let scaler_fds = protox::compile(scaler, ["."])?;
    for set in [fds, scaler_fds] {
        tonic_prost_build::configure()
            // No transport constructors on the clients: `WorkerService.Connect` would clash with
            // the generated `connect(addr)`, and every client is built from a `Channel` anyway.
            .build_transport(false)
            .build_client(true)
            .build_server(true)
            .compile_fds(set)?;
    }
    Ok(())
}
