//! Shared set-up of the GPU tests of the passes (here) and of the wgpu backend (the worker's
//! tests include this module by path): one device per test binary, or a plain skip notice, and
//! in [`parity`] the scenes and measures that the parity tests share.
//!
//! With `CI=true` a missing adapter fails the test, so that CI cannot pass by skipping.
//! Elsewhere the test prints that it was skipped and why, and passes.
//! `SYLVA_TEST_ADAPTER=<index>` picks an adapter of `enumerate_adapters()` (default: the first).

use std::sync::OnceLock;

use sylva_shaders::{enumerate_adapters, GpuContext};

pub mod parity;

static CONTEXT: OnceLock<Result<GpuContext, String>> = OnceLock::new();

/// The shared device, or `None` (after printing why) when there is none outside CI.
pub fn gpu_or_skip(test: &str) -> Option<&'static GpuContext> {
    let ctx = CONTEXT.get_or_init(|| {
        let index = std::env::var("SYLVA_TEST_ADAPTER")
            .ok()
            .and_then(|s| s.parse().ok());
        GpuContext::new(index).map_err(|e| e.to_string())
    });
    match ctx {
        Ok(ctx) => {
            eprintln!("{test}: running on {}", ctx.adapter);
            Some(ctx)
        }
        Err(why) => {
            let listed: Vec<String> = enumerate_adapters().iter().map(|a| a.to_string()).collect();
            if std::env::var("CI").as_deref() == Ok("true") {
                panic!("{test}: CI=true and no usable GPU adapter: {why}; adapters: {listed:?}");
            }
            eprintln!(
                "SKIPPED {test}: no usable GPU adapter ({why}; adapters: {listed:?}). Install a \
                 Vulkan driver (Debian: mesa-vulkan-drivers) and set WGPU_BACKEND=vulkan to run it."
            );
            None
        }
    }
}
