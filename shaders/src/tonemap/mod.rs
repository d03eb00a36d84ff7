//! The tone-mapping and downsampling pass: its source (`tonemap.wgsl`), its parameter block, and
//! [`GpuToneMap`], which builds its pipeline, binds one image's buffers and dispatches it (one
//! pipeline per device, one dispatch per image).

use bytemuck::{Pod, Zeroable};
use sylva_core::scene::ToneMapper;

use crate::buffers::{self, layout_entry, STORAGE_RO, STORAGE_RW, UNIFORM};
use crate::context::{GpuContext, GpuError, Result};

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

/// One image to tone-map.
#[derive(Clone, Copy, Debug)]
pub struct ToneMapInput<'a> {
    /// Linear RGB samples, row-major, `out_width_px · samples_per_side` samples wide.
    pub linear_rgb: &'a [[f32; 3]],
    /// Output width in pixels.
    pub out_width_px: u32,
    /// Output height in pixels.
    pub out_height_px: u32,
    /// Supersampling factor per axis (1: no downsampling).
    pub samples_per_side: u32,
    /// Exposure in stops.
    pub exposure_ev: f32,
    /// Tone mapper.
    pub mapper: ToneMapper,
}

/// The compiled pass and its explicit bind group layout.
pub struct GpuToneMap {
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::ComputePipeline,
}

/// The shader's code for a CPU tone mapper.
pub fn mapper_code(mapper: ToneMapper) -> u32 {
    match mapper {
        ToneMapper::Aces => MAPPER_ACES,
        ToneMapper::Reinhard => MAPPER_REINHARD,
        ToneMapper::Clamp => MAPPER_CLAMP,
    }
}

impl GpuToneMap {
    /// Builds the pipeline (the driver compiles it on first dispatch).
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("tonemap"),
                entries: &[
                    layout_entry(0, UNIFORM),
                    layout_entry(1, STORAGE_RO),
                    layout_entry(2, STORAGE_RW),
                ],
            });
        let pipeline = buffers::compute_pipeline(ctx, "tonemap", SOURCE, ENTRY_POINT, &[&layout])?;
        Ok(Self { layout, pipeline })
    }

    /// Averages each `samples_per_side`² block of the input, tone-maps and sRGB-encodes it.
    pub fn run(&self, ctx: &GpuContext, input: &ToneMapInput<'_>) -> Result<Vec<[u8; 3]>> {
        let ToneMapInput {
            linear_rgb,
            out_width_px,
            out_height_px,
            samples_per_side,
            exposure_ev,
            mapper,
        } = *input;
        let expected =
            out_width_px as usize * out_height_px as usize * (samples_per_side as usize).pow(2);
        if samples_per_side == 0 || linear_rgb.len() != expected {
            return Err(GpuError::Input(format!(
                "tone map: {} samples for {out_width_px}x{out_height_px} px at {samples_per_side}² \
                 samples per pixel (expected {expected})",
                linear_rgb.len()
            )));
        }
        let params = ToneMapParams {
            out_width_px,
            out_height_px,
            samples_per_side,
            mapper: mapper_code(mapper),
            exposure_scale: exposure_ev.exp2(),
            _pad: [0; 3],
        };
        let pixel_count = out_width_px as u64 * out_height_px as u64;
        let output_bytes = pixel_count * 4;
        let packed = ctx.checked("tone mapping", || {
            let uniform = buffers::uniform_init(ctx, "tonemap params", &params);
            let input = buffers::storage_init(
                ctx,
                "tonemap input",
                linear_rgb,
                wgpu::BufferUsages::empty(),
            );
            let output = buffers::storage_zeroed(
                ctx,
                "tonemap output",
                output_bytes,
                wgpu::BufferUsages::COPY_SRC,
            );
            let bind_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("tonemap"),
                layout: &self.layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: uniform.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: input.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: output.as_entire_binding(),
                    },
                ],
            });
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &bind_group, &[]);
                pass.dispatch_workgroups(
                    out_width_px.div_ceil(WORKGROUP_SIDE_PX),
                    out_height_px.div_ceil(WORKGROUP_SIDE_PX),
                    1,
                );
            }
            ctx.queue.submit([encoder.finish()]);
            output
        })?;
        let words: Vec<u32> = buffers::read_back(ctx, "tone-mapped pixels", &packed, output_bytes)?;
        Ok(words
            .iter()
            .map(|w| [*w as u8, (w >> 8) as u8, (w >> 16) as u8])
            .collect())
    }
}
