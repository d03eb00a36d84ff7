//! The ray-tracing passes: traversal (`trace.wgsl`, entry [`PRIMARY_HITS_ENTRY_POINT`]) and
//! tile shading (`shade.wgsl`, appended to the traversal code, entry [`SHADE_ENTRY_POINT`]), with
//! their parameter blocks. The scene arrays they read are `sylva_core::accel`'s Pod types,
//! uploaded as they are (`BvhNode`, `TriangleGeom`, `TriangleShading`, `InstanceData`,
//! `TextureInfo`), mirrored by WGSL structs of the same names.

use bytemuck::{Pod, Zeroable};

/// Traversal only: one closest hit per primary sample.
pub const TRACE_SOURCE: &str = include_str!("trace.wgsl");
/// Traversal plus shading: the tile-rendering module.
pub const SHADE_SOURCE: &str = concat!(include_str!("trace.wgsl"), include_str!("shade.wgsl"));
/// Entry point writing [`WORDS_PER_HIT`] words per primary sample.
pub const PRIMARY_HITS_ENTRY_POINT: &str = "primary_hits_main";
/// Entry point writing [`WORDS_PER_PIXEL`] words per tile pixel.
pub const SHADE_ENTRY_POINT: &str = "shade_tile_main";
/// Tile pixels per workgroup along x and y.
pub const WORKGROUP_SIDE_PX: u32 = 8;
/// Output words per primary sample: t (f32 bits), instance, triangle (`NO_HIT` on a miss), 0.
pub const WORDS_PER_HIT: u32 = 4;
/// Output words per shaded pixel: combined, direct, indirect (3 each), depth, normal (3), rays.
pub const WORDS_PER_PIXEL: u32 = 14;
/// Triangle index of a miss.
pub const NO_HIT: u32 = u32::MAX;
/// Traversal stack depth per level (matches `sylva_core::trace::STACK_DEPTH`).
pub const STACK_DEPTH: u32 = 64;

/// Uniform parameters of both passes; mirrored by `struct TraceParams` in WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct TraceParams {
    /// Camera position, world metres.
    pub origin: [f32; 3],
    /// Image width, pixels.
    pub image_width_px: u32,
    /// Unit viewing direction.
    pub forward: [f32; 3],
    /// Image height, pixels.
    pub image_height_px: u32,
    /// Right vector scaled by the half-width of the image plane at distance 1.
    pub right: [f32; 3],
    /// Tile's first column.
    pub tile_x0: u32,
    /// Up vector scaled by the half-height of the image plane at distance 1.
    pub up: [f32; 3],
    /// Tile's first row.
    pub tile_y0: u32,
    /// Unit vector towards the sun.
    pub sun_dir: [f32; 3],
    /// Tile width, pixels.
    pub tile_width_px: u32,
    /// Sun irradiance per channel, W/m².
    pub sun_irradiance: [f32; 3],
    /// Tile height, pixels.
    pub tile_height_px: u32,
    /// Uniform sky radiance per channel.
    pub sky_radiance: [f32; 3],
    /// Samples per pixel.
    pub samples_per_pixel: u32,
    /// Ground plane albedo per channel.
    pub ground_albedo: [f32; 3],
    /// Sample strata along x, ⌈√spp⌉ (computed on the CPU so both sides agree).
    pub strata_x: u32,
    /// Back-lit leaf colour factor, T/R per channel (`PreparedScene::leaf_t_over_r`).
    pub leaf_transmittance_over_reflectance: [f32; 3],
    /// Sample strata along y, ⌈spp / strata_x⌉.
    pub strata_y: u32,
    /// Low 32 bits of the job seed.
    pub seed_lo: u32,
    /// High 32 bits of the job seed.
    pub seed_hi: u32,
    /// Number of instances (0: nothing to hit).
    pub instance_count: u32,
    /// Padding to 16 bytes.
    pub _pad: u32,
}
const _: () = assert!(size_of::<TraceParams>() == 160);

/// Constant tables; mirrored by `struct ShadeConstants` in WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct ShadeConstants {
    /// `srgb_to_linear(v)` for v = 0..255 (the CPU's own values, so texture colours agree).
    pub srgb_to_linear: [f32; 256],
}
const _: () = assert!(size_of::<ShadeConstants>() == 1024);
