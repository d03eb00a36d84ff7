//! The tone-mapping and downsampling pass (`tonemap.wgsl`) and its parameter block.

use bytemuck::{Pod, Zeroable};

/// WGSL source of the pass; entry point [`ENTRY_POINT`].
pub const SOURCE: &str = include_str!("tonemap.wgsl");
/// Compute entry point, workgroup 8×8 output pixels.
pub const ENTRY_POINT: &str = "tonemap_main";
/// Output pixels per workgroup along x and y.
pub const WORKGROUP_SIDE_PX: u32 = 8;

/// `mapper` code for ACES (Narkowicz 2015).
pub const MAPPER_ACES: u32 = 0;
/// `mapper` code for Reinhard.
pub const MAPPER_REINHARD: u32 = 1;
/// `mapper` code for clamping.
pub const MAPPER_CLAMP: u32 = 2;

/// Uniform parameters of the pass; mirrored by `struct ToneMapParams` in WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct ToneMapParams {
    /// Output width in pixels.
    pub out_width_px: u32,
    /// Output height in pixels.
    pub out_height_px: u32,
    /// Supersampling factor: each output pixel averages this many samples squared.
    pub samples_per_side: u32,
    /// One of the `MAPPER_*` codes.
    pub mapper: u32,
    /// Linear multiplier, `2^exposure_ev`, computed on the CPU so both sides use the same value.
    pub exposure_scale: f32,
    /// Padding to the 16-byte multiple that uniform buffers need.
    pub _pad: [u32; 3],
}
const _: () = assert!(size_of::<ToneMapParams>() == 32);
