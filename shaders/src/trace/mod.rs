//! The ray-tracing passes: traversal (`trace.wgsl`, entry [`PRIMARY_HITS_ENTRY_POINT`]) and
//! tile shading (`shade.wgsl`, appended to the traversal code, entry [`SHADE_ENTRY_POINT`]), with
//! their parameter blocks; [`GpuScene`] uploads a prepared scene once and [`GpuTracer`] builds
//! both pipelines, binds a scene and a batch of tiles with a sample range
//! (`TraceParams::sample_begin..sample_end`), dispatches and reads the tiles back (shading: the
//! range's per-pixel sums). The scene arrays they read are `sylva_core::accel`'s Pod types,
//! uploaded as they are (`BvhNode`, `TriangleGeom`, `TriangleShading`, `InstanceData`,
//! `TextureInfo`), mirrored by WGSL structs of the same names. The lattice-Boltzmann indirect
//! term reads [`LbInstance`] records (one per instance: lattice frame and the range of its
//! [`LbTerm`]s), the terms (a field's weight and where its values start) and the fields' values,
//! packed as stored (f16 pairs or f32 words) and split over [`LB_DATA_BINDINGS`] buffers of
//! 2^`TraceParams::lb_chunk_words_log2` words each, sized to the device's storage-binding limit
//! (128 MiB on lavapipe).

use bytemuck::{Pod, Zeroable};

mod scene;
mod tracer;

pub use scene::{GpuScene, LbUpload};
pub use tracer::{GpuHit, GpuTracer};

/// Traversal only: one closest hit per primary sample.
pub const TRACE_SOURCE: &str = include_str!("trace.wgsl");
/// Traversal plus shading: the tile-rendering module.
pub const SHADE_SOURCE: &str = concat!(include_str!("trace.wgsl"), include_str!("shade.wgsl"));
/// Entry point writing [`WORDS_PER_HIT`] words per primary sample of the parameters' range.
pub const PRIMARY_HITS_ENTRY_POINT: &str = "primary_hits_main";
/// Entry point writing [`WORDS_PER_PIXEL`] words of sample sums per tile pixel.
pub const SHADE_ENTRY_POINT: &str = "shade_tile_main";
/// Tile pixels per workgroup along x and y.
pub const WORKGROUP_SIDE_PX: u32 = 8;
/// Output words per primary sample: t (f32 bits), instance, triangle (`NO_HIT` on a miss), 0.
pub const WORDS_PER_HIT: u32 = 4;
/// Output words per shaded pixel, the sums of the parameters' sample range (one pixel of
/// `sylva_core::tile::TileSums`): direct, indirect, ambient, normal (3 f32 each), depth (f32),
/// depth hits (u32), rays (u32).
pub const WORDS_PER_PIXEL: u32 = 15;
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
    /// First sample to trace or shade (of `samples_per_pixel`): a progressive pass renders only
    /// its samples, each still stratified over the full count.
    pub sample_begin: u32,
    /// One past the last sample to trace or shade (`samples_per_pixel` for a whole tile).
    pub sample_end: u32,
    /// Padding (the leaf T/R is per species, [`ShadeConstants::leaf_t_over_r`]).
    pub _pad_leaf: u32,
    /// Sample strata along y, ⌈spp / strata_x⌉.
    pub strata_y: u32,
    /// Low 32 bits of the job seed.
    pub seed_lo: u32,
    /// High 32 bits of the job seed.
    pub seed_hi: u32,
    /// Number of instances (0: nothing to hit).
    pub instance_count: u32,
    /// 1: the indirect term of tree hits is the lattice-Boltzmann lookup (`lighting.model =
    /// "lb"`); 0: the ambient sky term.
    pub indirect_lb: u32,
    /// log2 of the words per LB data buffer: value word w is word `w & (2^k − 1)` of buffer
    /// `w >> k` (k ≤ [`MAX_LB_CHUNK_WORDS_LOG2`]).
    pub lb_chunk_words_log2: u32,
    /// 1: the scene-level lighting (lb-model §12) scales tree light and lights the ground.
    pub scene_light: u32,
    /// First word of the scene lattice's node values (f32, `sylva_core::lb::scene::NODE_VALUES`
    /// per node) in the LB value stream.
    pub scene_first_word: u32,
    /// Index in the LB instance array of the first alone record (one per instance, after the
    /// instances' own records; `term_count = 0` where the species has none).
    pub alone_first: u32,
    /// World position of the scene lattice's node (0, 0, 0), metres.
    pub scene_origin_m: [f32; 3],
    /// Scene lattice spacing, metres.
    pub scene_spacing_m: f32,
    /// Scene lattice nodes along x, y, z.
    pub scene_dims: [u32; 3],
    /// Padding to 16 bytes.
    pub _pad0: u32,
    /// ε of the scene/alone ratio per channel.
    pub scene_epsilon: [f32; 3],
    /// Padding to 16 bytes.
    pub _pad1: u32,
}
const _: () = assert!(size_of::<TraceParams>() == 224);

/// Entries of [`ShadeConstants::leaf_t_over_r`]: one per species a scene may hold (the WGSL
/// constant `MAX_SPECIES`).
pub const MAX_SPECIES: usize = sylva_core::scene::MAX_SPECIES;

/// Constant tables and per-species values; mirrored by `struct ShadeConstants` in WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct ShadeConstants {
    /// `srgb_to_linear(v)` for v = 0..255 (the CPU's own values, so texture colours agree).
    pub srgb_to_linear: [f32; 256],
    /// Back-lit leaf colour factor T/R per channel (xyz; w unused) per species, indexed by
    /// `InstanceData::species`: `PreparedScene::leaf_t_over_r`, zero past the scene's species.
    pub leaf_t_over_r: [[f32; 4]; MAX_SPECIES],
}
const _: () = assert!(size_of::<ShadeConstants>() == 1024 + 16 * MAX_SPECIES);

/// Binding of the [`LbInstance`] array in the shading module (after the output at 9).
pub const LB_INSTANCES_BINDING: u32 = 10;
/// Binding of the [`LbTerm`] array.
pub const LB_TERMS_BINDING: u32 = 11;
/// First of the [`LB_DATA_BINDINGS`] bindings holding field values (`lb_data0`, `lb_data1`, …).
pub const FIRST_LB_DATA_BINDING: u32 = 12;
/// Buffers the field values are split over (see [`TraceParams::lb_chunk_words_log2`]). Four keep
/// the shading module at 14 storage buffers, within lavapipe's 16 per shader stage.
pub const LB_DATA_BINDINGS: u32 = 4;
/// The largest chunk: 2^30 words (4 GiB), the most a u32 word index can address per buffer.
pub const MAX_LB_CHUNK_WORDS_LOG2: u32 = 30;

/// log2 of the words per LB data chunk for a device whose storage bindings hold at most
/// `binding_limit_bytes` (the largest power of two that fits, at most
/// [`MAX_LB_CHUNK_WORDS_LOG2`]).
pub fn lb_chunk_words_log2(binding_limit_bytes: u64) -> u32 {
    let words = (binding_limit_bytes / 4).max(1);
    (63 - words.leading_zeros()).min(MAX_LB_CHUNK_WORDS_LOG2)
}

/// The LB lookup of one instance (index = `SceneAccel::instances` index); mirrored by
/// `struct LbInstance` in WGSL. φ = Σ_t weight_t ⊙ trilinear(field_t, (p_object − origin)/λ),
/// the terms in the order `sylva_core::lb::species::InstanceLight::sample` adds them (sky first).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct LbInstance {
    /// Lattice origin (node 0,0,0) in the species frame, metres.
    pub origin_m: [f32; 3],
    /// Lattice spacing λ, metres.
    pub spacing_m: f32,
    /// Nodes per axis N (≥ 2).
    pub n: u32,
    /// First of this instance's terms in the term array.
    pub first_term: u32,
    /// Number of terms (1 sky + the sun basis fields the instance's rotation uses).
    pub term_count: u32,
    /// 1: the fields' values are f16, two per word (low half first); 0: f32 words.
    pub is_f16: u32,
}
const _: () = assert!(size_of::<LbInstance>() == 32);

/// One weighted field of an instance's LB lookup; mirrored by `struct LbTerm` in WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct LbTerm {
    /// RGB weight: the sky radiance for the sky field, E_sun ⊙ a_k for sun basis field k.
    pub weight: [f32; 3],
    /// Index of the field's first value (node 0, red) in the value stream: a half index for f16
    /// fields (word = index / 2), a word index for f32 fields. Values are RGB per node, x fastest.
    pub value_offset: u32,
}
const _: () = assert!(size_of::<LbTerm>() == 16);
