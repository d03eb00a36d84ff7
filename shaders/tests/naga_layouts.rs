//! Every shader parses and validates with naga, and every WGSL struct that mirrors a Rust Pod
//! type has the Rust type's size and field offsets (naga's layout is what the driver will see).

use std::mem::{offset_of, size_of};

use sylva_core::lb::lattice;
use sylva_core::lb::optics::ScatterKernel;
use sylva_shaders::{lb, tonemap, trace};

fn parse_and_validate(name: &str, source: &str) -> naga::Module {
    let module = naga::front::wgsl::parse_str(source)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(source)));
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(source)));
    module
}

/// Asserts that WGSL struct `name` has `size` bytes and exactly the given (member, offset) list.
fn assert_layout(module: &naga::Module, name: &str, size: usize, fields: &[(&str, usize)]) {
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).expect("layout");
    let (handle, ty) = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("struct {name} not in module"));
    let naga::TypeInner::Struct { members, span } = &ty.inner else {
        panic!("{name} is not a struct")
    };
    assert_eq!(
        *span as usize, size,
        "{name}: WGSL size {span} vs Rust {size}"
    );
    assert_eq!(
        layouter[handle].size as usize, size,
        "{name}: layouter size"
    );
    let wgsl: Vec<(String, usize)> = members
        .iter()
        .map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize))
        .filter(|(n, _)| !n.starts_with("_pad"))
        .collect();
    let rust: Vec<(String, usize)> = fields.iter().map(|(n, o)| (n.to_string(), *o)).collect();
    assert_eq!(wgsl, rust, "{name}: member offsets differ");
}

#[test]
fn tonemap_shader_validates_and_params_match_rust_layout() {
    use tonemap::ToneMapParams as P;
    let module = parse_and_validate("tonemap.wgsl", tonemap::SOURCE);
    assert_layout(
        &module,
        "ToneMapParams",
        size_of::<P>(),
        &[
            ("out_width_px", offset_of!(P, out_width_px)),
            ("out_height_px", offset_of!(P, out_height_px)),
            ("samples_per_side", offset_of!(P, samples_per_side)),
            ("mapper", offset_of!(P, mapper)),
            ("exposure_scale", offset_of!(P, exposure_scale)),
        ],
    );
}

#[test]
fn lb_step_shader_validates_for_every_plane_split_and_kernel_pair() {
    use ScatterKernel::{BounceBack, Dense, Forward, Isotropic};
    let kinds = [
        (Dense, Some(BounceBack)),
        (Isotropic, None),
        (ScatterKernel::None, Some(Forward)),
        (Dense, Some(Dense)),
    ];
    for (planes_per_buffer, (green, brown)) in (1..=19).zip(kinds.iter().cycle()) {
        let split = lb::PlaneSplit { planes_per_buffer };
        let variant = lb::StepVariant {
            split,
            green: *green,
            brown: *brown,
        };
        let source = lb::step_source(variant);
        assert!(
            source.len() > lb::STEP_TEMPLATE.len() + 2000,
            "generated sections missing"
        );
        parse_and_validate(&format!("lb/step.wgsl ({variant:?})"), &source);
    }
}

#[test]
fn lb_step_generated_code_reads_and_writes_each_plane_once() {
    let split = lb::PlaneSplit {
        planes_per_buffer: 7,
    };
    let variant = lb::StepVariant {
        split,
        green: ScatterKernel::Dense,
        brown: Some(ScatterKernel::BounceBack),
    };
    let source = lb::step_source(variant);
    for m in 0..19u32 {
        let (b, p) = split.locate(m);
        let value = if m == 0 {
            "f0".to_string()
        } else {
            format!("o{m}")
        };
        let store = format!("f_out_{b}[{p}u * n + idx] = {value};");
        assert_eq!(source.matches(&store).count(), 1, "direction {m}");
        let read = if m == 0 {
            format!("f_in_{b}[{p}u * n + idx]")
        } else {
            format!("f_in_{b}[{p}u * n + u32(s{m})]")
        };
        assert_eq!(source.matches(&read).count(), 1, "direction {m}");
    }
    // The dense green kernel reads all 324 entries in the collision and its diagonal once per
    // direction in the sweep marches; the bounce-back bark kernel none.
    assert_eq!(source.matches("kernel_entry(").count(), 324 + 18 + 1);
    // Each moving direction is marched once, in the phase of the sign of its e_z, and its plane
    // of the output copy is updated there once.
    for m in 1..19u32 {
        let (b, p) = split.locate(m);
        let update = format!("f_out_{b}[{p}u * n + i] = post;");
        assert_eq!(source.matches(&update).count(), 1, "direction {m}");
    }
    let entry = |name: &str| source.find(&format!("fn {name}(")).expect(name);
    let (down, up, bottom) = (
        entry(lb::MARCH_DOWN_ENTRY_POINT),
        entry(lb::MARCH_UP_ENTRY_POINT),
        entry(lb::BOTTOM_ENTRY_POINT),
    );
    assert_eq!(source[down..up].matches("case ").count(), 13, "e_z ≤ 0");
    assert_eq!(source[up..bottom].matches("case ").count(), 5, "e_z > 0");
    assert_eq!(
        source[up..bottom].matches("ground_inflow_at(").count(),
        10,
        "new and old ground inflow of each upward direction"
    );
    assert_eq!(split.buffer_count(), 3);
    assert_eq!((0..3).map(|b| split.planes_in(b)).sum::<u32>(), 19);
}

#[test]
fn lb_params_match_rust_layout() {
    use lb::{LbReduceParams as R, LbScatterKernels as K, LbStepParams as P};
    let variant = lb::StepVariant {
        split: lb::PlaneSplit {
            planes_per_buffer: 19,
        },
        green: ScatterKernel::Dense,
        brown: None,
    };
    let module = parse_and_validate("lb/step.wgsl", &lb::step_source(variant));
    assert_layout(
        &module,
        "LbStepParams",
        size_of::<P>(),
        &[
            ("nx", offset_of!(P, nx)),
            ("ny", offset_of!(P, ny)),
            ("nz", offset_of!(P, nz)),
            ("site_count", offset_of!(P, site_count)),
            ("periodic_mask", offset_of!(P, periodic_mask)),
            ("reemit", offset_of!(P, reemit)),
            ("check", offset_of!(P, check)),
            ("grid_x_workgroups", offset_of!(P, grid_x_workgroups)),
            ("per_direction", offset_of!(P, per_direction)),
            ("ground_albedo", offset_of!(P, ground_albedo)),
            ("ground_in_offset", offset_of!(P, ground_in_offset)),
            ("ground_out_offset", offset_of!(P, ground_out_offset)),
            ("inflow", offset_of!(P, inflow)),
            ("sigma_a", offset_of!(P, sigma_a)),
            ("sigma_s", offset_of!(P, sigma_s)),
            ("ground_weight", offset_of!(P, ground_weight)),
        ],
    );
    assert_layout(
        &module,
        "LbScatterKernels",
        size_of::<K>(),
        &[("k", offset_of!(K, k))],
    );
    let ground = parse_and_validate("lb/ground.wgsl", lb::GROUND_SOURCE);
    assert_layout(
        &ground,
        "LbGroundParams",
        size_of::<lb::LbGroundParams>(),
        &[
            ("column_count", offset_of!(lb::LbGroundParams, column_count)),
            ("offset", offset_of!(lb::LbGroundParams, offset)),
            ("total_index", offset_of!(lb::LbGroundParams, total_index)),
        ],
    );
    let reduce = parse_and_validate("lb/reduce.wgsl", lb::REDUCE_SOURCE);
    assert_layout(
        &reduce,
        "LbReduceParams",
        size_of::<R>(),
        &[("partial_count", offset_of!(R, partial_count))],
    );
}

#[test]
fn lb_directions_match_the_spec_order_and_weights() {
    // The generator's tables are sylva-core's. lb-model §1.1: opposite pairs are adjacent
    // (m, m+1) for m odd; §1.2: weights sum to 1.
    for m in (1..19).step_by(2) {
        let (a, b) = (lattice::E[m], lattice::E[m + 1]);
        assert_eq!(
            [a[0] + b[0], a[1] + b[1], a[2] + b[2]],
            [0, 0, 0],
            "pair {m}"
        );
    }
    let total: f64 = (1..19).map(|m| lattice::W[m]).sum();
    assert!((total - 1.0).abs() < 1e-15);
}

#[test]
fn trace_and_shade_shaders_validate_and_mirror_the_accel_pod_types() {
    use sylva_core::accel::{BvhNode, InstanceData, TextureInfo, TriangleGeom, TriangleShading};
    use sylva_shaders::trace::{ShadeConstants as C, TraceParams as P};
    parse_and_validate("trace.wgsl", trace::TRACE_SOURCE);
    let module = parse_and_validate("trace.wgsl + shade.wgsl", trace::SHADE_SOURCE);
    assert_layout(
        &module,
        "BvhNode",
        size_of::<BvhNode>(),
        &[
            ("min", offset_of!(BvhNode, min)),
            ("prim_count", offset_of!(BvhNode, prim_count)),
            ("max", offset_of!(BvhNode, max)),
            ("first_index", offset_of!(BvhNode, first_index)),
        ],
    );
    assert_layout(
        &module,
        "TriangleGeom",
        size_of::<TriangleGeom>(),
        &[
            ("v0", offset_of!(TriangleGeom, v0)),
            ("texture", offset_of!(TriangleGeom, texture)),
            ("e1", offset_of!(TriangleGeom, e1)),
            ("is_leaf", offset_of!(TriangleGeom, is_leaf)),
            ("e2", offset_of!(TriangleGeom, e2)),
            ("species", offset_of!(TriangleGeom, species)),
        ],
    );
    assert_layout(
        &module,
        "TriangleShading",
        size_of::<TriangleShading>(),
        &[
            ("normals", offset_of!(TriangleShading, normals)),
            ("uvs", offset_of!(TriangleShading, uvs)),
        ],
    );
    assert_layout(
        &module,
        "InstanceData",
        size_of::<InstanceData>(),
        &[
            (
                "world_from_object",
                offset_of!(InstanceData, world_from_object),
            ),
            (
                "object_from_world",
                offset_of!(InstanceData, object_from_world),
            ),
            ("root_node", offset_of!(InstanceData, root_node)),
            ("species", offset_of!(InstanceData, species)),
            ("rotation_rad", offset_of!(InstanceData, rotation_rad)),
            ("scene_index", offset_of!(InstanceData, scene_index)),
        ],
    );
    assert_layout(
        &module,
        "TextureInfo",
        size_of::<TextureInfo>(),
        &[
            ("offset", offset_of!(TextureInfo, offset)),
            ("width", offset_of!(TextureInfo, width)),
            ("height", offset_of!(TextureInfo, height)),
        ],
    );
    assert_layout(
        &module,
        "TraceParams",
        size_of::<P>(),
        &[
            ("origin", offset_of!(P, origin)),
            ("image_width_px", offset_of!(P, image_width_px)),
            ("forward", offset_of!(P, forward)),
            ("image_height_px", offset_of!(P, image_height_px)),
            ("right", offset_of!(P, right)),
            ("tile_x0", offset_of!(P, tile_x0)),
            ("up", offset_of!(P, up)),
            ("tile_y0", offset_of!(P, tile_y0)),
            ("sun_dir", offset_of!(P, sun_dir)),
            ("tile_width_px", offset_of!(P, tile_width_px)),
            ("sun_irradiance", offset_of!(P, sun_irradiance)),
            ("tile_height_px", offset_of!(P, tile_height_px)),
            ("sky_radiance", offset_of!(P, sky_radiance)),
            ("samples_per_pixel", offset_of!(P, samples_per_pixel)),
            ("ground_albedo", offset_of!(P, ground_albedo)),
            ("strata_x", offset_of!(P, strata_x)),
            ("sample_begin", offset_of!(P, sample_begin)),
            ("sample_end", offset_of!(P, sample_end)),
            ("strata_y", offset_of!(P, strata_y)),
            ("seed_lo", offset_of!(P, seed_lo)),
            ("seed_hi", offset_of!(P, seed_hi)),
            ("instance_count", offset_of!(P, instance_count)),
            ("indirect_lb", offset_of!(P, indirect_lb)),
            ("lb_chunk_words_log2", offset_of!(P, lb_chunk_words_log2)),
            ("scene_light", offset_of!(P, scene_light)),
            ("scene_first_word", offset_of!(P, scene_first_word)),
            ("alone_first", offset_of!(P, alone_first)),
            ("scene_origin_m", offset_of!(P, scene_origin_m)),
            ("scene_spacing_m", offset_of!(P, scene_spacing_m)),
            ("scene_dims", offset_of!(P, scene_dims)),
            ("scene_epsilon", offset_of!(P, scene_epsilon)),
        ],
    );
    use sylva_shaders::trace::{LbInstance as I, LbTerm as T};
    assert_layout(
        &module,
        "LbInstance",
        size_of::<I>(),
        &[
            ("origin_m", offset_of!(I, origin_m)),
            ("spacing_m", offset_of!(I, spacing_m)),
            ("n", offset_of!(I, n)),
            ("first_term", offset_of!(I, first_term)),
            ("term_count", offset_of!(I, term_count)),
            ("is_f16", offset_of!(I, is_f16)),
        ],
    );
    assert_layout(
        &module,
        "LbTerm",
        size_of::<T>(),
        &[
            ("weight", offset_of!(T, weight)),
            ("value_offset", offset_of!(T, value_offset)),
        ],
    );
    assert_layout(
        &module,
        "ShadeConstants",
        size_of::<C>(),
        &[
            ("srgb_to_linear", offset_of!(C, srgb_to_linear)),
            ("leaf_t_over_r", offset_of!(C, leaf_t_over_r)),
        ],
    );
}

#[test]
fn shade_shader_declares_the_lb_bindings_and_chunk_size_of_the_rust_side() {
    let source = trace::SHADE_SOURCE;
    let module = parse_and_validate("trace.wgsl + shade.wgsl", source);
    let binding_of = |name: &str| {
        module
            .global_variables
            .iter()
            .find(|(_, v)| v.name.as_deref() == Some(name))
            .and_then(|(_, v)| v.binding.as_ref())
            .map(|b| (b.group, b.binding))
            .unwrap_or_else(|| panic!("global {name} not bound"))
    };
    assert_eq!(binding_of("lb_instances"), (0, trace::LB_INSTANCES_BINDING));
    assert_eq!(binding_of("lb_terms"), (0, trace::LB_TERMS_BINDING));
    for k in 0..trace::LB_DATA_BINDINGS {
        assert_eq!(
            binding_of(&format!("lb_data{k}")),
            (0, trace::FIRST_LB_DATA_BINDING + k)
        );
    }
    // The switch in lb_word names every data binding, and no more.
    for k in 0..trace::LB_DATA_BINDINGS {
        assert!(
            source.contains(&format!("return lb_data{k}[i];")),
            "lb_data{k}"
        );
    }
    assert!(!source.contains(&format!("lb_data{}", trace::LB_DATA_BINDINGS)));
}

#[test]
fn lb_chunk_size_is_the_largest_power_of_two_within_the_binding_limit() {
    // lavapipe and WebGPU's default: 128 MiB = 2^25 words.
    assert_eq!(trace::lb_chunk_words_log2(128 << 20), 25);
    assert_eq!(trace::lb_chunk_words_log2((128 << 20) - 4), 24);
    // NVIDIA's Vulkan limit (4 GiB − 1 bytes) gives 2^29 words; nothing exceeds 2^30.
    assert_eq!(trace::lb_chunk_words_log2(u64::from(u32::MAX)), 29);
    assert_eq!(
        trace::lb_chunk_words_log2(u64::MAX),
        trace::MAX_LB_CHUNK_WORDS_LOG2
    );
    assert_eq!(trace::lb_chunk_words_log2(0), 0);
}
