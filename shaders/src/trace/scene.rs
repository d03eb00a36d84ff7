//! A prepared scene on the device ([`GpuScene`]): its flattened BVHs, triangles, instances and
//! textures uploaded once, as they are, with the traversal's base parameters.
//!
//! For scenes prepared with lattice-Boltzmann lighting the upload adds, per instance, its lattice
//! frame and basis weights (`InstanceLight`'s sky and sun-basis weights for its rotation), and
//! every species' fields (sky and sun basis) as stored: f16 pairs or f32 words, split over
//! [`kernel::LB_DATA_BINDINGS`] buffers of at most 128 MiB ([`LbUpload`]).

use sylva_core::lb::field::Precision;
use sylva_core::lb::species::LbSpeciesLight;
use sylva_core::render::{IndirectLight, PreparedScene};
use sylva_core::texture::srgb_to_linear;

use super::{self as kernel, LbInstance, LbTerm, ShadeConstants, TraceParams};
use crate::buffers;
use crate::context::{GpuContext, GpuError, Result};

/// A prepared scene on the device; built once per scene digest and reused for every tile.
pub struct GpuScene {
    pub(super) bind_inputs: [wgpu::Buffer; 8],
    /// Bindings 10 (LB instances), 11 (LB terms) and the LB data chunks, in binding order
    /// (placeholders when the scene is ambient-lit).
    pub(super) lb_inputs: Vec<wgpu::Buffer>,
    /// Bytes uploaded (the scene's device footprint, without per-tile outputs).
    pub size_bytes: u64,
    pub(super) base_params: TraceParams,
}

/// The lattice-Boltzmann arrays of a prepared scene as the shading kernel reads them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LbUpload {
    /// One record per `SceneAccel::instances` entry; with the scene-level lighting, then one
    /// alone record per entry (from [`Self::alone_first`]).
    pub instances: Vec<LbInstance>,
    /// The weighted fields of every instance, instance after instance.
    pub terms: Vec<LbTerm>,
    /// Every species' fields (sky, then sun basis), each starting on a word boundary; then the
    /// species' alone fields and the scene lattice's node values (f32 words).
    pub words: Vec<u32>,
    /// With the scene-level lighting: the first word of the scene lattice's node values.
    pub scene_first_word: Option<u32>,
    /// Index in [`Self::instances`] of the first alone record.
    pub alone_first: u32,
}

impl LbUpload {
    /// Builds the arrays from `ps`'s LB lighting; `None` for an ambient-lit scene.
    pub fn from_scene(ps: &PreparedScene) -> Result<Option<Self>> {
        let IndirectLight::Lb(lights) = &ps.indirect else {
            return Ok(None);
        };
        let mut up = Self::default();
        // Per species: the value offset of its sky field and of each basis field.
        let field_offsets = lights
            .iter()
            .enumerate()
            .map(|(s, light)| up.push_fields(&format!("species {s}"), light))
            .collect::<Result<Vec<_>>>()?;
        let scene = &ps.scene;
        let species_of = |i: usize, scene_index: u32| -> Result<(usize, f32)> {
            let def = scene.instances.get(scene_index as usize).ok_or_else(|| {
                GpuError::Input(format!(
                    "accel instance {i} names scene instance {scene_index} of {}",
                    scene.instances.len()
                ))
            })?;
            let s = scene.species_index(&def.species).ok_or_else(|| {
                GpuError::Input(format!("instance {i}: unknown species {:?}", def.species))
            })?;
            Ok((s, def.rotation_deg.to_radians()))
        };
        for (i, inst) in ps.accel.instances.iter().enumerate() {
            let (s, rotation_rad) = species_of(i, inst.scene_index)?;
            up.push_instance(&lights[s], &field_offsets[s], rotation_rad);
        }
        if let Some(sl) = &ps.scene_light {
            let alone_offsets = sl
                .alone()
                .iter()
                .enumerate()
                .map(|(s, light)| {
                    light
                        .as_ref()
                        .map(|l| up.push_fields(&format!("species {s} alone"), l))
                        .transpose()
                })
                .collect::<Result<Vec<_>>>()?;
            up.alone_first = up.instances.len() as u32;
            for (i, inst) in ps.accel.instances.iter().enumerate() {
                let (s, rotation_rad) = species_of(i, inst.scene_index)?;
                match (&sl.alone()[s], &alone_offsets[s]) {
                    (Some(light), Some(offsets)) => up.push_instance(light, offsets, rotation_rad),
                    _ => up.instances.push(LbInstance::default()),
                }
            }
            up.scene_first_word = Some(u32::try_from(up.words.len()).map_err(|_| {
                GpuError::Limits("the scene lattice starts beyond 2^32 LB words".into())
            })?);
            up.words
                .extend(sl.node_values().iter().map(|v| v.to_bits()));
        }
        Ok(Some(up))
    }

    /// Appends a species light's fields (sky, then sun basis) to the value stream; returns the
    /// value offset of each.
    fn push_fields(&mut self, what: &str, light: &LbSpeciesLight) -> Result<Vec<u32>> {
        let (sky, basis) = light.fields();
        let frame = light.frame();
        if frame.n < 2 {
            return Err(GpuError::Input(format!(
                "{what}: an LB lattice of {} nodes per axis cannot be interpolated",
                frame.n
            )));
        }
        let is_f16 = sky.precision() == Precision::F16;
        let mut offsets = Vec::with_capacity(1 + basis.len());
        for field in std::iter::once(sky).chain(basis.iter().map(|b| &b.field)) {
            if field.precision() != sky.precision() || field.frame() != frame {
                return Err(GpuError::Input(format!(
                    "{what}: LB fields differ in precision or lattice frame"
                )));
            }
            let word = self.words.len() as u64;
            let value = if is_f16 { 2 * word } else { word };
            offsets.push(u32::try_from(value).map_err(|_| {
                GpuError::Limits(format!("LB fields of {what} start beyond 2^32 values"))
            })?);
            let bytes = field.raw_bytes();
            self.words.extend(bytes.chunks(4).map(|c| {
                let mut w = [0u8; 4];
                w[..c.len()].copy_from_slice(c);
                u32::from_le_bytes(w)
            }));
        }
        Ok(offsets)
    }

    /// Appends one instance record and its terms: the same weights as `render_tile`,
    /// `InstanceLight` for the instance's rotation.
    fn push_instance(&mut self, light: &LbSpeciesLight, offsets: &[u32], rotation_rad: f32) {
        let view = light.instance(rotation_rad);
        let first_term = self.terms.len() as u32;
        self.terms.push(LbTerm {
            weight: view.sky_weight(),
            value_offset: offsets[0],
        });
        for &(b, weight) in view.weights() {
            self.terms.push(LbTerm {
                weight,
                value_offset: offsets[1 + b],
            });
        }
        let frame = light.frame();
        self.instances.push(LbInstance {
            origin_m: frame.origin_m,
            spacing_m: frame.spacing_m,
            n: frame.n,
            first_term,
            term_count: self.terms.len() as u32 - first_term,
            is_f16: u32::from(light.fields().0.precision() == Precision::F16),
        });
    }

    /// The value words split into chunks of 2^`chunk_words_log2` words, one per data binding.
    pub fn chunks(&self, chunk_words_log2: u32) -> Result<Vec<&[u32]>> {
        split_words(
            &self.words,
            chunk_words_log2,
            kernel::LB_DATA_BINDINGS as usize,
        )
    }
}

/// `words` in chunks of 2^`chunk_log2` words, at most `max_chunks` of them.
fn split_words(words: &[u32], chunk_log2: u32, max_chunks: usize) -> Result<Vec<&[u32]>> {
    let chunk = 1usize << chunk_log2;
    let chunks: Vec<&[u32]> = words.chunks(chunk).collect();
    if chunks.len() > max_chunks {
        return Err(GpuError::Limits(format!(
            "LB fields of {} KiB exceed the {max_chunks} × {} KiB the shading kernel binds",
            (words.len() * 4) >> 10,
            (chunk * 4) >> 10
        )));
    }
    Ok(chunks)
}

impl GpuScene {
    /// Uploads `ps`'s arrays as they are, with its LB lighting when it has one.
    pub fn upload(ctx: &GpuContext, ps: &PreparedScene) -> Result<Self> {
        let lb = LbUpload::from_scene(ps)?;
        let binding_limit = ctx
            .limits
            .max_storage_buffer_binding_size
            .min(ctx.limits.max_buffer_size);
        let chunk_words_log2 = kernel::lb_chunk_words_log2(binding_limit);
        let lb_chunks = match &lb {
            Some(up) => up.chunks(chunk_words_log2).map_err(|e| {
                GpuError::Limits(format!("{e} (storage bindings of {})", ctx.adapter.name))
            })?,
            None => Vec::new(),
        };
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
            leaf_t_over_r: [[0.0; 4]; kernel::MAX_SPECIES],
        };
        for (v, out) in constants.srgb_to_linear.iter_mut().enumerate() {
            *out = srgb_to_linear(v as u8);
        }
        if ps.leaf_t_over_r.len() > kernel::MAX_SPECIES {
            return Err(GpuError::Input(format!(
                "{} species is above the limit of {}",
                ps.leaf_t_over_r.len(),
                kernel::MAX_SPECIES
            )));
        }
        for (out, ratio) in constants.leaf_t_over_r.iter_mut().zip(&ps.leaf_t_over_r) {
            *out = ratio.extend(0.0).to_array();
        }
        let mut size_bytes = arrays.iter().map(|(_, b)| b.len() as u64).sum::<u64>()
            + size_of::<ShadeConstants>() as u64;
        if let Some(up) = &lb {
            size_bytes += (up.words.len() * 4
                + up.instances.len() * size_of::<LbInstance>()
                + up.terms.len() * size_of::<LbTerm>()) as u64;
        }
        let lb_inputs = ctx.checked("uploading the scene's LB lighting", || {
            // Unused bindings get one zeroed placeholder, large enough for any element type.
            let placeholder = buffers::storage_zeroed(
                ctx,
                "unused LB binding",
                size_of::<LbInstance>() as u64,
                wgpu::BufferUsages::empty(),
            );
            let none = wgpu::BufferUsages::empty();
            let mut out = Vec::with_capacity(2 + kernel::LB_DATA_BINDINGS as usize);
            match &lb {
                Some(up) => {
                    out.push(buffers::storage_init(
                        ctx,
                        "LB instances",
                        &up.instances,
                        none,
                    ));
                    out.push(buffers::storage_init(ctx, "LB terms", &up.terms, none));
                }
                None => {
                    out.push(placeholder.clone());
                    out.push(placeholder.clone());
                }
            }
            for k in 0..kernel::LB_DATA_BINDINGS as usize {
                out.push(match lb_chunks.get(k) {
                    Some(words) => {
                        buffers::storage_init(ctx, &format!("LB fields {k}"), words, none)
                    }
                    None => placeholder.clone(),
                });
            }
            out
        })?;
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
        let mut base_params = TraceParams {
            origin: camera.origin.into(),
            image_width_px: camera.width,
            forward: camera.forward.into(),
            image_height_px: camera.height,
            right: camera.right.into(),
            up: camera.up.into(),
            sun_dir: ps.sun_dir.into(),
            sun_irradiance: scene.sun_irradiance(),
            sky_radiance: scene.sky_radiance(),
            samples_per_pixel: spp,
            sample_begin: 0,
            sample_end: spp,
            ground_albedo: scene.ground.albedo,
            strata_x,
            strata_y: spp.div_ceil(strata_x),
            seed_lo: scene.render.seed as u32,
            seed_hi: (scene.render.seed >> 32) as u32,
            instance_count: accel.instances.len() as u32,
            indirect_lb: u32::from(lb.is_some()),
            lb_chunk_words_log2: chunk_words_log2,
            ..TraceParams::default()
        };
        if let (Some(sl), Some(first_word)) = (
            &ps.scene_light,
            lb.as_ref().and_then(|up| up.scene_first_word),
        ) {
            let frame = sl.frame();
            base_params.scene_light = 1;
            base_params.scene_first_word = first_word;
            base_params.alone_first = lb.as_ref().map_or(0, |up| up.alone_first);
            base_params.scene_origin_m = frame.origin_m;
            base_params.scene_spacing_m = frame.spacing_m;
            base_params.scene_dims =
                [frame.dims.nx, frame.dims.ny, frame.dims.nz].map(|n| n as u32);
            base_params.scene_epsilon = sl.epsilon();
        }
        Ok(Self {
            bind_inputs: buffers,
            lb_inputs,
            size_bytes,
            base_params,
        })
    }

    /// Samples per pixel of the scene.
    pub fn samples_per_pixel(&self) -> u32 {
        self.base_params.samples_per_pixel
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shading_kernel_reads_the_scene_lattice_with_the_cpu_layout() {
        use sylva_core::lb::scene::{face_offset, MAX_RATIO, NODE_VALUES};
        let src = include_str!("shade.wgsl");
        for line in [
            format!("const SCENE_NODE_VALUES: u32 = {NODE_VALUES}u;"),
            format!("const SCENE_MAX_RATIO: f32 = {MAX_RATIO:.1};"),
            format!("const SCENE_FACE_UP: u32 = {}u;", face_offset(2, true)),
        ] {
            assert!(src.contains(&line), "shade.wgsl lacks `{line}`");
        }
    }
    use glam::Vec3;
    use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
    use sylva_core::scene::Scene;

    /// shade.wgsl's `lb_value`, `lb_node` and `lb_phi` transcribed over an [`LbUpload`], so that
    /// the packing is checked on machines without a GPU.
    fn kernel_phi(up: &LbUpload, instance: usize, u_in: Vec3) -> [f32; 3] {
        let li = up.instances[instance];
        let value = |k: u32| -> f32 {
            if li.is_f16 != 0 {
                let w = up.words[(k >> 1) as usize];
                let bits = if k & 1 == 0 {
                    w as u16
                } else {
                    (w >> 16) as u16
                };
                half::f16::from_bits(bits).to_f32()
            } else {
                f32::from_bits(up.words[k as usize])
            }
        };
        let n = li.n;
        let top = (n - 1) as f32;
        let u = Vec3::from_array(u_in.to_array().map(|v| if v.is_nan() { 0.0 } else { v }))
            .clamp(Vec3::ZERO, Vec3::splat(top));
        let lo = u.to_array().map(|v| (v.floor() as u32).min(n - 2));
        let f = [u.x - lo[0] as f32, u.y - lo[1] as f32, u.z - lo[2] as f32];
        let mut out = [0.0f32; 3];
        for t in 0..li.term_count {
            let term = up.terms[(li.first_term + t) as usize];
            let mut field = [0.0f32; 3];
            for c in 0..8u32 {
                let (dx, dy, dz) = (c & 1, (c >> 1) & 1, c >> 2);
                let w = |d: u32, a: usize| if d == 0 { 1.0 - f[a] } else { f[a] };
                let weight = w(dx, 0) * w(dy, 1) * w(dz, 2);
                if weight == 0.0 {
                    continue;
                }
                let idx = (lo[0] + dx).min(n - 1)
                    + n * ((lo[1] + dy).min(n - 1) + n * (lo[2] + dz).min(n - 1));
                let base = term.value_offset + 3 * idx;
                for (ch, acc) in field.iter_mut().enumerate() {
                    *acc += weight * value(base + ch as u32);
                }
            }
            for ch in 0..3 {
                let v = term.weight[ch] * field[ch];
                out[ch] = if t == 0 { v } else { out[ch] + v };
            }
        }
        out
    }

    fn lb_scene(precision: &str) -> PreparedScene {
        let text = format!(
            r#"
[[species]]
name = "maple"
procedural = {{ preset = "red_maple", seed = 3 }}

[[species]]
name = "birch"
procedural = {{ preset = "paper_birch", seed = 4 }}

[[instances]]
species = "maple"
position = [0.0, 0.0, 0.0]

[[instances]]
species = "birch"
position = [5.0, 1.0, 0.0]
rotation_deg = 75.0

[[instances]]
species = "maple"
position = [-4.0, 3.0, 0.0]
rotation_deg = 200.0
scale = 1.2

[camera]
position = [1.0, -9.0, 4.0]
look_at = [0.0, 2.0, 6.0]
width = 16
height = 16

[lighting]
model = "lb"
lattice_size = 8
precision = "{precision}"
"#
        );
        let scene = Scene::from_toml_str(&text).expect("scene parses");
        let models = scene
            .species
            .iter()
            .map(|d| sylva_core::species::load(d).expect("species"))
            .collect();
        let mut ps = PreparedScene::from_models(&scene, models).expect("prepares");
        let lights = SceneLights::from_scene(&scene);
        let solved = ps
            .species
            .iter()
            .map(|m| {
                LbSpeciesLight::solve(m, &scene.lighting, &lights, &mut |_| {})
                    .expect("solves")
                    .0
            })
            .collect();
        ps.attach_lb(solved).expect("attaches");
        ps
    }

    #[test]
    fn lb_upload_lookup_equals_instance_light_sample_for_f16_and_f32_fields() {
        for precision in ["f16", "f32"] {
            let ps = lb_scene(precision);
            let up = LbUpload::from_scene(&ps)
                .expect("packs")
                .expect("the scene is LB-lit");
            let IndirectLight::Lb(lights) = &ps.indirect else {
                panic!("LB-lit scene");
            };
            // The instances' own records, then (scene-level lighting) one alone record each.
            let count = ps.accel.instances.len();
            let scene_light = ps.scene_light.as_ref().expect("the scene solve is on");
            assert_eq!(up.alone_first as usize, count);
            assert_eq!(up.instances.len(), 2 * count);
            assert_eq!(
                up.words[up.scene_first_word.expect("scene values") as usize..],
                scene_light
                    .node_values()
                    .iter()
                    .map(|v| v.to_bits())
                    .collect::<Vec<_>>()[..]
            );
            let expected_f16 = u32::from(precision == "f16");
            let mut checked = 0;
            for (i, inst) in (0..2 * count).map(|i| (i, &ps.accel.instances[i % count])) {
                let li = up.instances[i];
                assert_eq!(li.is_f16, expected_f16);
                let def = &ps.scene.instances[inst.scene_index as usize];
                let s = ps.scene.species_index(&def.species).expect("species");
                let light = if i < count {
                    &lights[s]
                } else {
                    scene_light.alone()[s].as_ref().expect("alone light")
                };
                let view = light.instance(def.rotation_deg.to_radians());
                assert_eq!(li.term_count as usize, 1 + view.weights().len());
                let frame = light.frame();
                let extent = frame.spacing_m * (frame.n - 1) as f32;
                // Nodes, cell interiors, faces and points outside the lattice (clamped).
                for k in 0..64 {
                    let t = Vec3::new(
                        (k % 4) as f32 / 3.0,
                        ((k / 4) % 4) as f32 / 3.0,
                        (k / 16) as f32 / 3.0,
                    ) * 1.2
                        - Vec3::splat(0.1)
                        + Vec3::new(0.013, 0.027, 0.041) * (k % 5) as f32;
                    let p = Vec3::from(frame.origin_m) + t * extent;
                    let want = view.sample(p);
                    let got = kernel_phi(&up, i, frame.lattice_coords(p));
                    for c in 0..3 {
                        assert!(
                            (got[c] - want[c]).abs() <= 1e-6 * want[c].abs().max(1e-3),
                            "{precision} instance {i} at {p}: {got:?} vs {want:?}"
                        );
                    }
                    checked += usize::from(want.iter().any(|&v| v > 0.0));
                }
            }
            assert!(checked > 100, "too few lit sample points ({checked})");
        }
    }

    #[test]
    fn lb_words_split_into_chunks_and_refuse_more_than_the_bindings() {
        let words: Vec<u32> = (0..10).collect();
        let chunks = split_words(&words, 2, 3).expect("fits 3 chunks of 4");
        assert_eq!(chunks, vec![&words[0..4], &words[4..8], &words[8..10]]);
        let err = split_words(&words, 1, 3).expect_err("5 chunks of 2 do not fit 3 bindings");
        assert!(err.to_string().contains("3 ×"), "{err}");
        assert!(LbUpload::from_scene(&ambient_scene())
            .expect("ambient scene")
            .is_none());
    }

    fn ambient_scene() -> PreparedScene {
        let scene = Scene::from_toml_str(
            r#"
[[species]]
name = "maple"
procedural = { preset = "red_maple", seed = 3 }

[[instances]]
species = "maple"
position = [0.0, 0.0, 0.0]

[camera]
position = [1.0, -9.0, 4.0]
look_at = [0.0, 2.0, 6.0]
width = 16
height = 16

[lighting]
model = "ambient"
"#,
        )
        .expect("scene parses");
        let models = scene
            .species
            .iter()
            .map(|d| sylva_core::species::load(d).expect("species"))
            .collect();
        PreparedScene::from_models(&scene, models).expect("prepares")
    }
}
