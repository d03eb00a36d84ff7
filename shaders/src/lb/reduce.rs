//! The two single-workgroup sums that follow the step: the residual reduction (`reduce.wgsl`,
//! Σ|Δφ| and Σφ over the step's per-workgroup partials) and the ground pass (`ground.wgsl`, a
//! step's downward flux summed over the bottom face), with their parameter blocks, layouts and
//! pipelines.

use bytemuck::{Pod, Zeroable};

use crate::buffers::{self, layout_entry, STORAGE_RO, STORAGE_RW, UNIFORM};
use crate::context::{GpuContext, Result};

/// WGSL source of the reduction pass.
pub const REDUCE_SOURCE: &str = include_str!("reduce.wgsl");
/// Reduction entry point (a single workgroup).
pub const REDUCE_ENTRY_POINT: &str = "lb_reduce_main";

/// WGSL source of the ground pass (sums a step's downward flux over the bottom face).
pub const GROUND_SOURCE: &str = include_str!("ground.wgsl");
/// Ground pass entry point (a single workgroup).
pub const GROUND_ENTRY_POINT: &str = "lb_ground_main";

/// Uniform parameters of the reduction; mirrored by `struct LbReduceParams` in WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct LbReduceParams {
    /// Number of `vec2<f32>` partials to sum.
    pub partial_count: u32,
    /// Padding to 16 bytes.
    pub _pad: [u32; 3],
}
const _: () = assert!(size_of::<LbReduceParams>() == 16);

/// Uniform parameters of the ground pass; mirrored by `struct LbGroundParams` in WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct LbGroundParams {
    /// Bottom-face columns, nx·ny.
    pub column_count: u32,
    /// Offset of the region to sum.
    pub offset: u32,
    /// Where the total goes: 2·nx·ny + 0 or 1, the index of the region summed (so each region
    /// keeps its own total).
    pub total_index: u32,
    /// Padding to 16 bytes.
    pub _pad: u32,
}
const _: () = assert!(size_of::<LbGroundParams>() == 16);

/// A compiled single-workgroup pass and its explicit bind group layout.
pub(crate) struct SumPass {
    label: &'static str,
    layout: wgpu::BindGroupLayout,
    pub(crate) pipeline: wgpu::ComputePipeline,
}

impl SumPass {
    /// The residual reduction: binding 0 its parameters, 1 the partials, 2 the (Σ|Δφ|, Σφ) total.
    pub(crate) fn reduce(ctx: &GpuContext) -> Result<Self> {
        let entries = [
            layout_entry(0, UNIFORM),
            layout_entry(1, STORAGE_RO),
            layout_entry(2, STORAGE_RW),
        ];
        Self::new(
            ctx,
            "lb reduce",
            &entries,
            REDUCE_SOURCE,
            REDUCE_ENTRY_POINT,
        )
    }

    /// The ground pass: binding 0 its parameters, 1 the ground buffer (regions and totals).
    pub(crate) fn ground(ctx: &GpuContext) -> Result<Self> {
        let entries = [layout_entry(0, UNIFORM), layout_entry(1, STORAGE_RW)];
        Self::new(
            ctx,
            "lb ground",
            &entries,
            GROUND_SOURCE,
            GROUND_ENTRY_POINT,
        )
    }

    fn new(
        ctx: &GpuContext,
        label: &'static str,
        entries: &[wgpu::BindGroupLayoutEntry],
        source: &str,
        entry_point: &str,
    ) -> Result<Self> {
        let layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(label),
                entries,
            });
        let pipeline = buffers::compute_pipeline(ctx, label, source, entry_point, &[&layout])?;
        Ok(Self {
            label,
            layout,
            pipeline,
        })
    }

    /// A bind group of `resources` in binding order 0, 1, ….
    pub(crate) fn bind(&self, ctx: &GpuContext, resources: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry<'_>> = resources
            .iter()
            .enumerate()
            .map(|(binding, buffer)| wgpu::BindGroupEntry {
                binding: binding as u32,
                resource: buffer.as_entire_binding(),
            })
            .collect();
        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(self.label),
            layout: &self.layout,
            entries: &entries,
        })
    }
}
