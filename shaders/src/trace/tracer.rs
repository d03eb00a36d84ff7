//! The traversal and shading passes' pipelines ([`GpuTracer`]): traces primary hits or renders
//! tiles of a [`GpuScene`] in batches, mirroring `sylva_core::render::render_tile_samples` and
//! `render_tile`. The shading pass returns per-pixel sums of a sample range
//! ([`GpuTracer::render_tile_sums`], one pass of a progressive render); a whole tile
//! ([`GpuTracer::render_tiles`]) is the sums of all its samples averaged on the host, so it is the
//! fold of its passes bit for bit, as on the CPU.
//!
//! The shading is the CPU's: sun with shadow rays, two-sided translucent leaves (T/R from the
//! scene's leaf optics), the ground plane and the sky, and as the indirect term of tree hits
//! either the ambient sky or, for scenes prepared with lattice-Boltzmann lighting, the trilinear
//! φ of the instance's species (lb-model §6).

use std::ops::Range;

use sylva_core::tile::{Tile, TileImage, TileSums};

use super::{self as kernel, GpuScene, TraceParams};
use crate::buffers::{self, layout_entry, STORAGE_RO, STORAGE_RW, UNIFORM};
use crate::context::{GpuContext, GpuError, Result};

/// One primary hit as the kernel reports it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GpuHit {
    /// Distance along the ray (the ground distance or the f32 maximum on a miss).
    pub t: f32,
    /// Index into `SceneAccel::instances`, or [`kernel::NO_HIT`].
    pub instance: u32,
    /// Index into `SceneAccel::triangles`, or [`kernel::NO_HIT`].
    pub triangle: u32,
}

/// Which of the two passes a dispatch runs.
#[derive(Clone, Copy, Debug)]
enum Kernel {
    /// `primary_hits_main`: [`kernel::WORDS_PER_HIT`] words per sample of the range.
    PrimaryHits,
    /// `shade_tile_main`: [`kernel::WORDS_PER_PIXEL`] words of sums per pixel.
    Shade,
}

/// The compiled traversal and shading pipelines.
pub struct GpuTracer {
    layout: wgpu::BindGroupLayout,
    primary_pipeline: wgpu::ComputePipeline,
    shade_pipeline: wgpu::ComputePipeline,
    /// Most bytes of tile output per submission; `None`: the device's buffer limit.
    batch_bytes: Option<u64>,
}

impl GpuTracer {
    /// Builds both pipelines.
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let mut entries = vec![layout_entry(0, UNIFORM), layout_entry(1, UNIFORM)];
        for binding in 2..9 {
            entries.push(layout_entry(binding, STORAGE_RO));
        }
        entries.push(layout_entry(9, STORAGE_RW));
        let lb_bindings = kernel::FIRST_LB_DATA_BINDING + kernel::LB_DATA_BINDINGS;
        for binding in kernel::LB_INSTANCES_BINDING..lb_bindings {
            entries.push(layout_entry(binding, STORAGE_RO));
        }
        let storage_needed = entries.len() as u32 - 2;
        if storage_needed > ctx.limits.max_storage_buffers_per_shader_stage {
            return Err(GpuError::Limits(format!(
                "the shading kernel binds {storage_needed} storage buffers; {} allows {}",
                ctx.adapter.name, ctx.limits.max_storage_buffers_per_shader_stage
            )));
        }
        let layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("trace"),
                entries: &entries,
            });
        let primary_pipeline = buffers::compute_pipeline(
            ctx,
            "primary hits",
            kernel::TRACE_SOURCE,
            kernel::PRIMARY_HITS_ENTRY_POINT,
            &[&layout],
        )?;
        let shade_pipeline = buffers::compute_pipeline(
            ctx,
            "shade tile",
            kernel::SHADE_SOURCE,
            kernel::SHADE_ENTRY_POINT,
            &[&layout],
        )?;
        Ok(Self {
            layout,
            primary_pipeline,
            shade_pipeline,
            batch_bytes: None,
        })
    }

    /// Caps the tile output read back per submission at `bytes` (at least one tile per
    /// submission), so that a batch is split earlier than the device's buffer limit requires.
    #[must_use]
    pub fn with_batch_bytes(mut self, bytes: u64) -> Self {
        self.batch_bytes = Some(bytes);
        self
    }

    fn check_tile(scene: &GpuScene, tile: &Tile) -> Result<()> {
        let p = &scene.base_params;
        if tile.width == 0
            || tile.height == 0
            || tile.x0 + tile.width > p.image_width_px
            || tile.y0 + tile.height > p.image_height_px
        {
            return Err(GpuError::Input(format!(
                "tile {tile:?} is outside the {}x{} image",
                p.image_width_px, p.image_height_px
            )));
        }
        Ok(())
    }

    /// Refuses a sample range that is empty or reaches past the scene's samples per pixel.
    fn check_samples(scene: &GpuScene, samples: &Range<u32>) -> Result<()> {
        let spp = scene.samples_per_pixel();
        if samples.start >= samples.end || samples.end > spp {
            return Err(GpuError::Input(format!(
                "sample range {samples:?} is empty or outside the scene's {spp} samples per pixel"
            )));
        }
        Ok(())
    }

    /// Runs `which` kernel once per tile over samples `samples` and returns each tile's output words.
    /// Each tile writes its own output buffer, so the dispatches need no barrier between them and can overlap on the
    /// device; the batch is one submission, and the outputs come back through one staging buffer
    /// with one map. A batch whose outputs exceed the device's buffer limit (or
    /// [`Self::with_batch_bytes`]) is split into as few submissions as fit.
    fn dispatch_tiles(
        &self,
        ctx: &GpuContext,
        scene: &GpuScene,
        tiles: &[Tile],
        samples: Range<u32>,
        which: Kernel,
    ) -> Result<Vec<Vec<u32>>> {
        Self::check_samples(scene, &samples)?;
        let (pipeline, words_per_pixel, what) = match which {
            Kernel::PrimaryHits => (
                &self.primary_pipeline,
                u64::from(samples.end - samples.start) * u64::from(kernel::WORDS_PER_HIT),
                "tracing primary hits",
            ),
            Kernel::Shade => (
                &self.shade_pipeline,
                u64::from(kernel::WORDS_PER_PIXEL),
                "shading tiles",
            ),
        };
        for tile in tiles {
            Self::check_tile(scene, tile)?;
        }
        let buffer_limit = ctx.limits.max_buffer_size;
        let batch_limit = self.batch_bytes.unwrap_or(buffer_limit).min(buffer_limit);
        let size_of = |tile: &Tile| tile.pixel_count() as u64 * words_per_pixel * 4;
        if let Some(tile) = tiles
            .iter()
            .find(|t| size_of(t) > buffer_limit.min(ctx.limits.max_storage_buffer_binding_size))
        {
            return Err(GpuError::Limits(format!(
                "the output of tile {tile:?} ({} MiB) exceeds the storage-binding limit of {}",
                size_of(tile) >> 20,
                ctx.adapter.name
            )));
        }
        let mut outputs = Vec::with_capacity(tiles.len());
        let mut rest = tiles;
        while !rest.is_empty() {
            // As many tiles as fit in one staging buffer.
            let mut count = 0;
            let mut total = 0u64;
            for tile in rest {
                if count > 0 && total + size_of(tile) > batch_limit {
                    break;
                }
                total += size_of(tile);
                count += 1;
            }
            let (batch, later) = rest.split_at(count);
            rest = later;
            let buffers_out = ctx.checked(what, || {
                let groups: Vec<(wgpu::Buffer, wgpu::BindGroup)> = batch
                    .iter()
                    .map(|tile| {
                        let params = TraceParams {
                            tile_x0: tile.x0,
                            tile_y0: tile.y0,
                            tile_width_px: tile.width,
                            tile_height_px: tile.height,
                            sample_begin: samples.start,
                            sample_end: samples.end,
                            ..scene.base_params
                        };
                        let uniform = buffers::uniform_init(ctx, "trace params", &params);
                        let output = buffers::storage_zeroed(
                            ctx,
                            "trace output",
                            size_of(tile),
                            wgpu::BufferUsages::COPY_SRC,
                        );
                        let mut entries = vec![wgpu::BindGroupEntry {
                            binding: 0,
                            resource: uniform.as_entire_binding(),
                        }];
                        for (i, b) in scene.bind_inputs.iter().enumerate() {
                            entries.push(wgpu::BindGroupEntry {
                                binding: 1 + i as u32,
                                resource: b.as_entire_binding(),
                            });
                        }
                        entries.push(wgpu::BindGroupEntry {
                            binding: 9,
                            resource: output.as_entire_binding(),
                        });
                        for (i, b) in scene.lb_inputs.iter().enumerate() {
                            entries.push(wgpu::BindGroupEntry {
                                binding: kernel::LB_INSTANCES_BINDING + i as u32,
                                resource: b.as_entire_binding(),
                            });
                        }
                        let group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                            label: Some("trace"),
                            layout: &self.layout,
                            entries: &entries,
                        });
                        (output, group)
                    })
                    .collect();
                let mut encoder = ctx
                    .device
                    .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(what) });
                {
                    let mut pass = encoder.begin_compute_pass(&Default::default());
                    pass.set_pipeline(pipeline);
                    for (tile, (_, group)) in batch.iter().zip(&groups) {
                        pass.set_bind_group(0, group, &[]);
                        pass.dispatch_workgroups(
                            tile.width.div_ceil(kernel::WORKGROUP_SIDE_PX),
                            tile.height.div_ceil(kernel::WORKGROUP_SIDE_PX),
                            1,
                        );
                    }
                }
                ctx.queue.submit([encoder.finish()]);
                groups
                    .into_iter()
                    .map(|(output, _)| output)
                    .collect::<Vec<_>>()
            })?;
            let sources: Vec<(&wgpu::Buffer, u64)> = buffers_out
                .iter()
                .zip(batch)
                .map(|(b, tile)| (b, size_of(tile)))
                .collect();
            outputs.extend(buffers::read_back_all(ctx, what, &sources)?);
        }
        Ok(outputs)
    }

    /// The closest hit of every primary sample of `tile` (pixel-major, then sample).
    pub fn primary_hits(
        &self,
        ctx: &GpuContext,
        scene: &GpuScene,
        tile: Tile,
    ) -> Result<Vec<GpuHit>> {
        self.primary_hits_samples(ctx, scene, tile, 0..scene.samples_per_pixel())
    }

    /// The closest hit of the primary samples `samples` of `tile` (pixel-major, then sample; the
    /// output holds only the range's samples). A sample's ray is the one [`Self::primary_hits`]
    /// traces for it: strata and hashes use the scene's full count and the absolute index.
    pub fn primary_hits_samples(
        &self,
        ctx: &GpuContext,
        scene: &GpuScene,
        tile: Tile,
        samples: Range<u32>,
    ) -> Result<Vec<GpuHit>> {
        let words = self.dispatch_tiles(ctx, scene, &[tile], samples, Kernel::PrimaryHits)?;
        Ok(words[0]
            .chunks_exact(kernel::WORDS_PER_HIT as usize)
            .map(|w| GpuHit {
                t: f32::from_bits(w[0]),
                instance: w[1],
                triangle: w[2],
            })
            .collect())
    }

    /// Renders `tiles` (one submission for the batch) into the AOVs of [`TileImage`]: the sums of
    /// all samples ([`Self::render_tile_sums`]) averaged by [`TileSums::finish`], so a tile equals
    /// the fold of its progressive passes bit for bit.
    pub fn render_tiles(
        &self,
        ctx: &GpuContext,
        scene: &GpuScene,
        tiles: &[Tile],
    ) -> Result<Vec<TileImage>> {
        let spp = scene.samples_per_pixel();
        Ok(self
            .render_tile_sums(ctx, scene, tiles, 0..spp)?
            .iter()
            .map(|sums| sums.finish(spp))
            .collect())
    }

    /// The per-pixel sums of samples `samples` of each of `tiles` (one submission for the
    /// batch): one pass of a progressive render per tile. `samples` must be whole canonical
    /// sample groups of the scene's count (`sylva_core::tile::sample_passes`); the kernel sums
    /// them in the CPU's order, group by group, so the passes' sums fold
    /// ([`TileSums::fold`]) into the sums of the whole range exactly.
    pub fn render_tile_sums(
        &self,
        ctx: &GpuContext,
        scene: &GpuScene,
        tiles: &[Tile],
        samples: Range<u32>,
    ) -> Result<Vec<TileSums>> {
        let spp = scene.samples_per_pixel();
        if !sylva_core::render::is_whole_groups(&samples, spp) {
            return Err(GpuError::Input(format!(
                "sample range {samples:?} is not whole sample groups of {spp} samples per pixel"
            )));
        }
        let words = self.dispatch_tiles(ctx, scene, tiles, samples.clone(), Kernel::Shade)?;
        Ok(tiles
            .iter()
            .zip(words)
            .map(|(tile, words)| {
                let mut sums = TileSums::empty(*tile, samples.start);
                sums.samples = samples.clone();
                let f = |w: u32| f32::from_bits(w);
                for (i, px) in words
                    .chunks_exact(kernel::WORDS_PER_PIXEL as usize)
                    .enumerate()
                {
                    sums.direct[i] = [f(px[0]), f(px[1]), f(px[2])];
                    sums.indirect[i] = [f(px[3]), f(px[4]), f(px[5])];
                    sums.ambient[i] = [f(px[6]), f(px[7]), f(px[8])];
                    sums.normal[i] = [f(px[9]), f(px[10]), f(px[11])];
                    sums.depth[i] = f(px[12]);
                    sums.depth_hits[i] = px[13];
                    sums.rays_cast += u64::from(px[14]);
                }
                sums
            })
            .collect())
    }
}
