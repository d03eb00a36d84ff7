//! Buffer management shared by the passes: creating storage and uniform buffers from Pod slices,
//! reading results back through a mappable staging buffer, bind group layout entries, and compute
//! pipelines from WGSL source with an explicit layout.

use crate::context::{GpuContext, GpuError, Result};
use wgpu::util::DeviceExt;

/// A storage buffer initialised from `data` (at least 4 bytes, as zero-sized bindings are invalid).
pub fn storage_init<T: bytemuck::Pod>(
    ctx: &GpuContext,
    label: &str,
    data: &[T],
    extra_usage: wgpu::BufferUsages,
) -> wgpu::Buffer {
    let bytes: &[u8] = bytemuck::cast_slice(data);
    let padded;
    let contents = if bytes.len() < 4 {
        padded = [0u8; 4];
        &padded[..]
    } else {
        bytes
    };
    ctx.device
        .create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents,
            usage: wgpu::BufferUsages::STORAGE | extra_usage,
        })
}

/// A zeroed storage buffer of `size_bytes`.
pub fn storage_zeroed(
    ctx: &GpuContext,
    label: &str,
    size_bytes: u64,
    extra_usage: wgpu::BufferUsages,
) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: size_bytes.max(4),
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | extra_usage,
        mapped_at_creation: false,
    })
}

/// A uniform buffer holding one Pod value.
pub fn uniform_init<T: bytemuck::Pod>(ctx: &GpuContext, label: &str, value: &T) -> wgpu::Buffer {
    ctx.device
        .create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytemuck::bytes_of(value),
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        })
}

/// Copies every `(buffer, size_bytes)` into one staging buffer (at consecutive offsets; sizes
/// are multiples of 4) in one submission, maps it once, and returns each buffer's contents.
pub fn read_back_all<T: bytemuck::Pod>(
    ctx: &GpuContext,
    what: &str,
    sources: &[(&wgpu::Buffer, u64)],
) -> Result<Vec<Vec<T>>> {
    let total: u64 = sources.iter().map(|(_, size)| size).sum();
    let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("read-back staging"),
        size: total.max(4),
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut encoder = ctx
        .device
        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("read-back copies"),
        });
    let mut offset = 0;
    for (buffer, size) in sources {
        encoder.copy_buffer_to_buffer(buffer, 0, &staging, offset, *size);
        offset += size;
    }
    ctx.queue.submit([encoder.finish()]);
    let sizes: Vec<u64> = sources.iter().map(|(_, size)| *size).collect();
    map_staging(ctx, what, &staging, &sizes)
}

/// Maps `staging` (a `MAP_READ` buffer whose copies are submitted), waits for the device, and
/// returns consecutive regions of `sizes` bytes as `T`s; unmaps it again.
pub fn map_staging<T: bytemuck::Pod>(
    ctx: &GpuContext,
    what: &str,
    staging: &wgpu::Buffer,
    sizes: &[u64],
) -> Result<Vec<Vec<T>>> {
    let (tx, rx) = std::sync::mpsc::channel();
    staging.map_async(wgpu::MapMode::Read, .., move |r| {
        // The receiver outlives the poll below; a failed send only means nobody is listening.
        let _ = tx.send(r);
    });
    ctx.wait(what)?;
    rx.recv()
        .map_err(|e| GpuError::Poll {
            what: what.to_string(),
            message: e.to_string(),
        })?
        .map_err(|e| GpuError::Wgpu {
            what: format!("mapping {what}"),
            message: e.to_string(),
        })?;
    let out = {
        let view = staging.get_mapped_range(..).map_err(|e| GpuError::Wgpu {
            what: format!("viewing {what}"),
            message: e.to_string(),
        })?;
        let mut at = 0usize;
        sizes
            .iter()
            .map(|size| {
                let bytes = &view[at..at + *size as usize];
                at += *size as usize;
                bytemuck::pod_collect_to_vec(bytes)
            })
            .collect()
    };
    staging.unmap();
    Ok(out)
}

/// Copies `size_bytes` from the start of `source` (which needs `COPY_SRC`) and returns them as
/// `T`s. Blocks until the copy is done.
pub fn read_back<T: bytemuck::Pod>(
    ctx: &GpuContext,
    what: &str,
    source: &wgpu::Buffer,
    size_bytes: u64,
) -> Result<Vec<T>> {
    let mut all = read_back_all(ctx, what, &[(source, size_bytes)])?;
    Ok(all.pop().unwrap_or_default())
}

/// A bind group layout entry for a compute-stage buffer binding.
pub fn layout_entry(binding: u32, ty: wgpu::BufferBindingType) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

/// Read-only storage binding type.
pub const STORAGE_RO: wgpu::BufferBindingType =
    wgpu::BufferBindingType::Storage { read_only: true };
/// Read-write storage binding type.
pub const STORAGE_RW: wgpu::BufferBindingType =
    wgpu::BufferBindingType::Storage { read_only: false };
/// Uniform binding type.
pub const UNIFORM: wgpu::BufferBindingType = wgpu::BufferBindingType::Uniform;

/// A compute pipeline from WGSL source with an explicit layout, validated inside an error scope.
pub fn compute_pipeline(
    ctx: &GpuContext,
    label: &str,
    source: &str,
    entry_point: &str,
    layouts: &[&wgpu::BindGroupLayout],
) -> Result<wgpu::ComputePipeline> {
    ctx.checked(&format!("building pipeline {label}"), || {
        let module = ctx
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            });
        let bind_group_layouts: Vec<Option<&wgpu::BindGroupLayout>> =
            layouts.iter().map(|l| Some(*l)).collect();
        let layout = ctx
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(label),
                bind_group_layouts: &bind_group_layouts,
                immediate_size: 0,
            });
        ctx.device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(label),
                layout: Some(&layout),
                module: &module,
                entry_point: Some(entry_point),
                compilation_options: Default::default(),
                cache: None,
            })
    })
}
