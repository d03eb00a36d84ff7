//! Compiles the `.proto` files under `sylva/v1/` with protox (a pure-Rust protobuf compiler, so no
//! system `protoc` is needed) and generates prost messages plus tonic clients and servers.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = [
        "sylva/v1/common.proto",
        "sylva/v1/blob.proto",
        "sylva/v1/render.proto",
        "sylva/v1/worker.proto",
    ];
    for f in &files {
        println!("cargo:rerun-if-changed={f}");
    }
    let fds = protox::compile(files, ["."])?;
    tonic_prost_build::configure()
        // No transport constructors on the clients: `WorkerService.Connect` would clash with the
        // generated `connect(addr)`, and every client is built from a `Channel` anyway.
        .build_transport(false)
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
