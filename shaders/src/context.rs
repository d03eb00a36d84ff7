//! Adapters and devices: enumerating adapters, opening a device on one with the adapter's own
//! limits, the errors of every GPU pass ([`GpuError`]), error scopes around wgpu calls and the
//! dispatch grid that respects the per-dimension workgroup limit.
//!
//! Backend selection honours `WGPU_BACKEND` (e.g. `WGPU_BACKEND=vulkan`), so that CI can insist
//! on the Vulkan software adapter (lavapipe) instead of silently falling back to another backend.

use std::fmt;

/// Errors of the GPU backend, with enough context to say which adapter and which step failed.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter matched the request (none installed, or `WGPU_BACKEND` excludes them all).
    #[error("no GPU adapter available for backends {backends:?}{detail}")]
    NoAdapter {
        /// The backends that were searched.
        backends: wgpu::Backends,
        /// Why the pick failed, e.g. an out-of-range `--adapter` index.
        detail: String,
    },
    /// The adapter refused to create a device.
    #[error("adapter {adapter:?} refused to create a device: {source}")]
    RequestDevice {
        /// Adapter name.
        adapter: String,
        /// wgpu's reason.
        source: wgpu::RequestDeviceError,
    },
    /// A validation or out-of-memory error reported by wgpu while doing `what`.
    #[error("wgpu error while {what}: {message}")]
    Wgpu {
        /// The step that failed.
        what: String,
        /// wgpu's message.
        message: String,
    },
    /// Waiting for the device failed (device lost or timeout).
    #[error("waiting for the device while {what}: {message}")]
    Poll {
        /// The step that failed.
        what: String,
        /// wgpu's message.
        message: String,
    },
    /// The problem does not fit this device's limits.
    #[error("{0}")]
    Limits(String),
    /// Input that the kernels cannot accept.
    #[error("invalid input: {0}")]
    Input(String),
}

/// Result alias of the GPU passes.
pub type Result<T, E = GpuError> = std::result::Result<T, E>;

/// What a worker reports about one adapter (also the `--adapter` menu).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AdapterSummary {
    /// Position in [`enumerate_adapters`]'s list; what `--adapter` takes.
    pub index: usize,
    /// Adapter name as the driver reports it, e.g. "llvmpipe (LLVM 15.0.6, 256 bits)".
    pub name: String,
    /// Discrete, integrated, virtual, CPU or other.
    pub device_type: wgpu::DeviceType,
    /// Vulkan, Metal, DX12 or GL.
    pub backend: wgpu::Backend,
    /// Driver name and version.
    pub driver: String,
    /// Largest single buffer the adapter allows; the closest portable hint of its memory size.
    pub max_buffer_size_bytes: u64,
    /// Largest storage-buffer binding (128 MiB on lavapipe); the lattice is split to fit it.
    pub max_storage_binding_size_bytes: u64,
}

impl AdapterSummary {
    /// True for software rasterisers such as lavapipe (llvmpipe).
    pub fn is_software(&self) -> bool {
        self.device_type == wgpu::DeviceType::Cpu
    }
}

impl fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "[{}] {} ({:?}, {:?}, driver {:?}, max buffer {} MiB, max storage binding {} MiB)",
            self.index,
            self.name,
            self.device_type,
            self.backend,
            self.driver,
            self.max_buffer_size_bytes >> 20,
            self.max_storage_binding_size_bytes >> 20
        )
    }
}

/// The backends to search: `WGPU_BACKEND` if set, otherwise every native backend.
pub fn backends_from_env() -> wgpu::Backends {
    wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY)
}

fn new_instance(backends: wgpu::Backends) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends;
    wgpu::Instance::new(desc)
}

fn summarize(index: usize, adapter: &wgpu::Adapter) -> AdapterSummary {
    let info = adapter.get_info();
    let limits = adapter.limits();
    AdapterSummary {
        index,
        name: info.name,
        device_type: info.device_type,
        backend: info.backend,
        driver: format!("{} {}", info.driver, info.driver_info)
            .trim()
            .to_string(),
        max_buffer_size_bytes: limits.max_buffer_size,
        max_storage_binding_size_bytes: limits.max_storage_buffer_binding_size,
    }
}

fn adapters(instance: &wgpu::Instance, backends: wgpu::Backends) -> Vec<wgpu::Adapter> {
    pollster::block_on(instance.enumerate_adapters(backends))
}

/// Every adapter of the backends in `WGPU_BACKEND` (or all native ones), in a stable order.
pub fn enumerate_adapters() -> Vec<AdapterSummary> {
    let backends = backends_from_env();
    let instance = new_instance(backends);
    adapters(&instance, backends)
        .iter()
        .enumerate()
        .map(|(i, a)| summarize(i, a))
        .collect()
}

/// A device and queue on one adapter, with the limits the kernels were sized against.
pub struct GpuContext {
    /// The logical device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// The adapter it runs on.
    pub adapter: AdapterSummary,
    /// The limits granted (the adapter's own, so large GPUs are not held to WebGPU defaults).
    pub limits: wgpu::Limits,
    /// The longest [`GpuContext::wait`] for submitted work before it gives up with
    /// [`GpuError::Poll`] (a hung device must not hang its worker). Default
    /// [`DEFAULT_WAIT_TIMEOUT`].
    pub wait_timeout: std::time::Duration,
}

/// How long [`GpuContext::wait`] waits for one submission by default: far longer than any one
/// submission of the passes here takes (they are split into bounded batches), far shorter than
/// for ever.
pub const DEFAULT_WAIT_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(300);

impl fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.adapter)
            .finish_non_exhaustive()
    }
}

impl GpuContext {
    /// Opens adapter `index` of [`enumerate_adapters`], or the first one when `None`.
    pub fn new(index: Option<usize>) -> Result<Self> {
        let backends = backends_from_env();
        let instance = new_instance(backends);
        let mut all = adapters(&instance, backends);
        let count = all.len();
        let pick = index.unwrap_or(0);
        if pick >= count {
            return Err(GpuError::NoAdapter {
                backends,
                detail: if count == 0 {
                    String::new()
                } else {
                    format!(": adapter index {pick} requested, {count} present")
                },
            });
        }
        let adapter = all.swap_remove(pick);
        let summary = summarize(pick, &adapter);
        let limits = adapter.limits();
        let desc = wgpu::DeviceDescriptor {
            label: Some("sylva worker device"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        };
        let (device, queue) =
            pollster::block_on(adapter.request_device(&desc)).map_err(|source| {
                GpuError::RequestDevice {
                    adapter: summary.name.clone(),
                    source,
                }
            })?;
        tracing::info!(adapter = %summary, "GPU device created");
        Ok(Self {
            device,
            queue,
            adapter: summary,
            limits,
            wait_timeout: DEFAULT_WAIT_TIMEOUT,
        })
    }

    /// Runs `f` inside a validation and an out-of-memory error scope and turns a captured error
    /// into [`GpuError::Wgpu`] naming `what`.
    pub fn checked<T>(&self, what: &str, f: impl FnOnce() -> T) -> Result<T> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = f();
        let errors = [
            pollster::block_on(validation.pop()),
            pollster::block_on(oom.pop()),
        ];
        match errors.into_iter().flatten().next() {
            Some(e) => Err(GpuError::Wgpu {
                what: what.to_string(),
                message: e.to_string(),
            }),
            None => Ok(value),
        }
    }

    /// Blocks until all submitted work has finished, at most [`GpuContext::wait_timeout`].
    pub fn wait(&self, what: &str) -> Result<()> {
        let timeout = self.wait_timeout;
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: Some(timeout),
            })
            .map(|_| ())
            .map_err(|e| GpuError::Poll {
                what: what.to_string(),
                message: match e {
                    wgpu::PollError::Timeout => format!(
                        "the device did not finish within {:.0} s; abandoned",
                        timeout.as_secs_f64()
                    ),
                    other => other.to_string(),
                },
            })
    }
}

/// Splits `workgroups` into a 2-D grid that respects the per-dimension limit; kernels rebuild
/// the linear index as `id.x + id.y * grid_x * workgroup_size`.
pub fn dispatch_grid(workgroups: u32, max_per_dimension: u32) -> (u32, u32) {
    if workgroups <= max_per_dimension {
        (workgroups.max(1), 1)
    } else {
        let y = workgroups.div_ceil(max_per_dimension);
        (workgroups.div_ceil(y), y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dispatch_grid_covers_every_workgroup_within_the_limit() {
        for (n, max) in [
            (1u32, 65535u32),
            (65535, 65535),
            (65536, 65535),
            (200_000, 65535),
            (7, 3),
        ] {
            let (x, y) = dispatch_grid(n, max);
            assert!(x <= max && y <= max, "{n} {max}: {x}x{y}");
            assert!(x as u64 * y as u64 >= n as u64, "{n} {max}: {x}x{y}");
            assert!(
                (x as u64) * (y as u64 - 1) < n as u64,
                "{n} {max}: wasteful {x}x{y}"
            );
        }
    }
}
