//! Binds the ray-tracing passes (`sylva_shaders::trace`): uploads a prepared scene's flattened
//! BVHs, triangles, instances and textures once ([`GpuScene`]), then traces primary hits or
//! renders whole tiles in batches ([`GpuTracer`]), mirroring `sylva_core::render::render_tile`.
//!
//! The shading is the CPU's with `lighting.model = "ambient"`: sun with shadow rays, two-sided
//! translucent leaves (T/R from the scene's leaf optics), the ambient sky term, the ground plane
//! and the sky. The lattice-Boltzmann indirect term (trilinear φ per instance) is not in the
//! kernel yet: scenes prepared with LB lighting are refused, so the coordinator gives their tiles
//! to a CPU worker.

use sylva_core::render::{IndirectLight, PreparedScene};
use sylva_core::texture::srgb_to_linear;
use sylva_core::tile::{Tile, TileImage};
use sylva_shaders::trace::{self as kernel, ShadeConstants, TraceParams};

use super::buffers::{self, layout_entry, STORAGE_RO, STORAGE_RW, UNIFORM};
use super::{GpuContext, GpuError, Result};

/// A prepared scene on the device; built once per scene digest and reused for every tile.
pub struct GpuScene {
    bind_inputs: [wgpu::Buffer; 8],
    /// Bytes uploaded (the scene's device footprint, without per-tile outputs).
    pub size_bytes: u64,
    base_params: TraceParams,
}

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

impl GpuScene {
    /// Uploads `ps`'s arrays as they are.
    pub fn upload(ctx: &GpuContext, ps: &PreparedScene) -> Result<Self> {
        if let IndirectLight::Lb(_) = ps.indirect {
            return Err(GpuError::Input(
                "the wgpu shading kernel has the ambient indirect term only; scenes with \
                 lattice-Boltzmann lighting render on the CPU backend"
                    .into(),
            ));
        }
        let accel = &ps.accel;
        let limit = ctx
            .limits
            .max_storage_buffer_binding_size
            .min(ctx.limits.max_buffer_size);
        let arrays: [(&str, &[u8]); 7] = [
            ("top-level nodes", bytemuck::cast_slice(&accel.tlas_nodes)),
            ("instances", bytemuck::cast_slice(&accel.instances)),
            (
                "bottom-level nodes",
                bytemuck::cast_slice(&accel.blas_nodes),
            ),
            ("triangles", bytemuck::cast_slice(&accel.triangles)),
            ("triangle shading", bytemuck::cast_slice(&accel.shading)),
            ("textures", bytemuck::cast_slice(&accel.textures)),
            ("texels", bytemuck::cast_slice(&accel.texels)),
        ];
        for (name, bytes) in &arrays {
            if bytes.len() as u64 > limit {
                return Err(GpuError::Limits(format!(
                    "scene {name}: {} MiB exceed the {} MiB storage binding of {}",
                    bytes.len() >> 20,
                    limit >> 20,
                    ctx.adapter.name
                )));
            }
        }
        let mut constants = ShadeConstants {
            srgb_to_linear: [0.0; 256],
        };
        for (v, out) in constants.srgb_to_linear.iter_mut().enumerate() {
            *out = srgb_to_linear(v as u8);
        }
        let size_bytes = arrays.iter().map(|(_, b)| b.len() as u64).sum::<u64>() + 1024;
        let buffers = ctx.checked("uploading the scene", || {
            let storage = arrays.map(|(name, bytes)| {
                buffers::storage_init(ctx, name, bytes, wgpu::BufferUsages::empty())
            });
            let constants = buffers::uniform_init(ctx, "shade constants", &constants);
            let [a, b, c, d, e, f, g] = storage;
            [constants, a, b, c, d, e, f, g]
        })?;
        let scene = &ps.scene;
        let spp = scene.render.samples_per_pixel.max(1);
        let strata_x = (spp as f32).sqrt().ceil() as u32;
        let camera = &ps.camera;
        let base_params = TraceParams {
            origin: camera.origin.into(),
            image_width_px: camera.width,
            forward: camera.forward.into(),
            image_height_px: camera.height,
            right: camera.right.into(),
            up: camera.up.into(),
            sun_dir: ps.sun_dir.into(),
            sun_irradiance: scene.sun.irradiance,
            sky_radiance: scene.sky.radiance,
            samples_per_pixel: spp,
            ground_albedo: scene.ground.albedo,
            strata_x,
            leaf_transmittance_over_reflectance: ps.leaf_t_over_r.into(),
            strata_y: spp.div_ceil(strata_x),
            seed_lo: scene.render.seed as u32,
            seed_hi: (scene.render.seed >> 32) as u32,
            instance_count: accel.instances.len() as u32,
            ..TraceParams::default()
        };
        Ok(Self {
            bind_inputs: buffers,
            size_bytes,
            base_params,
        })
    }

    /// Samples per pixel of the scene.
    pub fn samples_per_pixel(&self) -> u32 {
        self.base_params.samples_per_pixel
    }
}

/// The compiled traversal and shading pipelines.
pub struct GpuTracer {
    layout: wgpu::BindGroupLayout,
    primary_pipeline: wgpu::ComputePipeline,
    shade_pipeline: wgpu::ComputePipeline,
}

impl GpuTracer {
    /// Builds both pipelines.
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let mut entries = vec![layout_entry(0, UNIFORM), layout_entry(1, UNIFORM)];
        for binding in 2..9 {
            entries.push(layout_entry(binding, STORAGE_RO));
        }
        entries.push(layout_entry(9, STORAGE_RW));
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
        })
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

    /// Runs `pipeline` once per tile in one submission and returns each tile's output words.
    fn dispatch_tiles(
        &self,
        ctx: &GpuContext,
        scene: &GpuScene,
        tiles: &[Tile],
        pipeline: &wgpu::ComputePipeline,
        words_per_pixel: u64,
        what: &str,
    ) -> Result<Vec<Vec<u32>>> {
        for tile in tiles {
            Self::check_tile(scene, tile)?;
        }
        let outputs = ctx.checked(what, || {
            let mut encoder = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(what) });
            let mut outputs = Vec::with_capacity(tiles.len());
            for tile in tiles {
                let params = TraceParams {
                    tile_x0: tile.x0,
                    tile_y0: tile.y0,
                    tile_width_px: tile.width,
                    tile_height_px: tile.height,
                    ..scene.base_params
                };
                let size = tile.pixel_count() as u64 * words_per_pixel * 4;
                let uniform = buffers::uniform_init(ctx, "trace params", &params);
                let output = buffers::storage_zeroed(
                    ctx,
                    "trace output",
                    size,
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
                let group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("trace"),
                    layout: &self.layout,
                    entries: &entries,
                });
                {
                    let mut pass = encoder.begin_compute_pass(&Default::default());
                    pass.set_pipeline(pipeline);
                    pass.set_bind_group(0, &group, &[]);
                    pass.dispatch_workgroups(
                        tile.width.div_ceil(kernel::WORKGROUP_SIDE_PX),
                        tile.height.div_ceil(kernel::WORKGROUP_SIDE_PX),
                        1,
                    );
                }
                outputs.push((output, size));
            }
            ctx.queue.submit([encoder.finish()]);
            outputs
        })?;
        outputs
            .iter()
            .map(|(buffer, size)| buffers::read_back(ctx, what, buffer, *size))
            .collect()
    }

    /// The closest hit of every primary sample of `tile` (pixel-major, then sample).
    pub fn primary_hits(
        &self,
        ctx: &GpuContext,
        scene: &GpuScene,
        tile: Tile,
    ) -> Result<Vec<GpuHit>> {
        let spp = scene.samples_per_pixel() as u64;
        let words = self.dispatch_tiles(
            ctx,
            scene,
            &[tile],
            &self.primary_pipeline,
            spp * kernel::WORDS_PER_HIT as u64,
            "tracing primary hits",
        )?;
        Ok(words[0]
            .chunks_exact(kernel::WORDS_PER_HIT as usize)
            .map(|w| GpuHit {
                t: f32::from_bits(w[0]),
                instance: w[1],
                triangle: w[2],
            })
            .collect())
    }

    /// Renders `tiles` (one submission for the batch) into the AOVs of [`TileImage`].
    pub fn render_tiles(
        &self,
        ctx: &GpuContext,
        scene: &GpuScene,
        tiles: &[Tile],
    ) -> Result<Vec<TileImage>> {
        let words = self.dispatch_tiles(
            ctx,
            scene,
            tiles,
            &self.shade_pipeline,
            kernel::WORDS_PER_PIXEL as u64,
            "shading tiles",
        )?;
        Ok(tiles
            .iter()
            .zip(words)
            .map(|(tile, words)| {
                let mut img = TileImage::zeroed(*tile);
                let f = |w: u32| f32::from_bits(w);
                for (i, px) in words
                    .chunks_exact(kernel::WORDS_PER_PIXEL as usize)
                    .enumerate()
                {
                    img.combined[i] = [f(px[0]), f(px[1]), f(px[2])];
                    img.direct[i] = [f(px[3]), f(px[4]), f(px[5])];
                    img.indirect[i] = [f(px[6]), f(px[7]), f(px[8])];
                    let depth = f(px[9]);
                    img.depth[i] = if depth >= f32::MAX {
                        f32::INFINITY
                    } else {
                        depth
                    };
                    img.normal[i] = [f(px[10]), f(px[11]), f(px[12])];
                    img.rays_cast += u64::from(px[13]);
                }
                img
            })
            .collect())
    }
}
