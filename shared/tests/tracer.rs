//! Ray tracer tests: ray–triangle and alpha-test unit cases, BVH traversal against brute force on
//! random rays, instance transforms, and tile-size / tile-order determinism of the assembled frame.

use glam::{Affine3A, Quat, Vec2, Vec3};
use sylva_core::accel::{cols_to_affine, Placement, SceneAccel};
use sylva_core::mesh::{Mesh, Surface};
use sylva_core::output::Framebuffer;
use sylva_core::render::{render_tile, render_tile_samples, PreparedScene};
use sylva_core::scene::{Camera, InstanceDef, RenderSettings, Scene, SpeciesDef};
use sylva_core::species::SpeciesModel;
use sylva_core::texture::Texture;
use sylva_core::tile::{sample_passes, split_frame, Tile, TileSums};
use sylva_core::trace::{closest_hit, occluded, ray_triangle, Ray};

/// A tiny deterministic generator for test data (xorshift64*).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32) / (1u64 << 24) as f32
    }
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.next()
    }
    fn vec3(&mut self, lo: f32, hi: f32) -> Vec3 {
        Vec3::new(self.range(lo, hi), self.range(lo, hi), self.range(lo, hi))
    }
}

/// A leaf texture whose left half (u < 0.5) is transparent and right half opaque green.
fn half_alpha_texture() -> Texture {
    let (w, h) = (8, 8);
    let texels = (0..w * h)
        .map(|i| {
            if i % w < w / 2 {
                [0, 0, 0, 0]
            } else {
                [40, 160, 40, 255]
            }
        })
        .collect();
    Texture {
        width: w,
        height: h,
        texels,
    }
}

fn model(name: &str, mesh: Mesh) -> SpeciesModel {
    SpeciesModel {
        name: name.into(),
        mesh,
        bark_texture: Texture::solid([120, 90, 60, 255]),
        leaf_texture: half_alpha_texture(),
        leaf_t_over_r: None,
    }
}

/// A unit leaf quad in the x–z plane at y = 0, x and z in [−0.5, 0.5] around height `z0`.
fn leaf_quad(z0: f32) -> Mesh {
    let mut m = Mesh::default();
    let n = Vec3::Y;
    let a = m.push_vertex(Vec3::new(-0.5, 0.0, z0 - 0.5), n, Vec2::new(0.0, 1.0));
    let b = m.push_vertex(Vec3::new(0.5, 0.0, z0 - 0.5), n, Vec2::new(1.0, 1.0));
    let c = m.push_vertex(Vec3::new(0.5, 0.0, z0 + 0.5), n, Vec2::new(1.0, 0.0));
    let d = m.push_vertex(Vec3::new(-0.5, 0.0, z0 + 0.5), n, Vec2::new(0.0, 0.0));
    m.push_triangle([a, b, c], Surface::Leaf);
    m.push_triangle([a, c, d], Surface::Leaf);
    m
}

fn random_soup(rng: &mut Rng, count: usize) -> Mesh {
    let mut m = Mesh::default();
    for i in 0..count {
        let c = rng.vec3(-2.0, 2.0) + Vec3::new(0.0, 0.0, 2.0);
        let p = [
            c + rng.vec3(-0.3, 0.3),
            c + rng.vec3(-0.3, 0.3),
            c + rng.vec3(-0.3, 0.3),
        ];
        let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
        let idx = p.map(|q| m.push_vertex(q, n, Vec2::new(0.75, 0.5)));
        m.push_triangle(
            idx,
            if i % 3 == 0 {
                Surface::Leaf
            } else {
                Surface::Bark
            },
        );
    }
    m
}

fn place(species: u32, pos: Vec3, rot_deg: f32, scale: f32, i: u32) -> Placement {
    let rotation_rad = rot_deg.to_radians();
    Placement {
        species,
        world_from_object: Affine3A::from_scale_rotation_translation(
            Vec3::splat(scale),
            Quat::from_rotation_z(rotation_rad),
            pos,
        ),
        rotation_rad,
        scene_index: i,
    }
}

#[test]
fn ray_triangle_hits_inside_and_misses_outside_and_parallel() {
    let (v0, e1, e2) = (Vec3::ZERO, Vec3::X, Vec3::Y);
    let hit =
        ray_triangle(Vec3::new(0.25, 0.25, 1.0), -Vec3::Z, v0, e1, e2, 0.0, 10.0).expect("hit");
    assert!(
        (hit.0 - 1.0).abs() < 1e-6 && (hit.1 - 0.25).abs() < 1e-6 && (hit.2 - 0.25).abs() < 1e-6
    );
    // From below: two-sided.
    assert!(ray_triangle(Vec3::new(0.25, 0.25, -1.0), Vec3::Z, v0, e1, e2, 0.0, 10.0).is_some());
    // Outside the edge u + v = 1.
    assert!(ray_triangle(Vec3::new(0.6, 0.6, 1.0), -Vec3::Z, v0, e1, e2, 0.0, 10.0).is_none());
    // Parallel to the plane.
    assert!(ray_triangle(Vec3::new(0.25, 0.25, 1.0), Vec3::X, v0, e1, e2, 0.0, 10.0).is_none());
    // Beyond t_max and behind the origin.
    assert!(ray_triangle(Vec3::new(0.25, 0.25, 1.0), -Vec3::Z, v0, e1, e2, 0.0, 0.5).is_none());
    assert!(ray_triangle(Vec3::new(0.25, 0.25, 1.0), Vec3::Z, v0, e1, e2, 0.0, 10.0).is_none());
}

#[test]
fn transparent_texels_let_primary_and_shadow_rays_through() {
    let accel = SceneAccel::build(
        &[model("leaf", leaf_quad(1.0))],
        &[place(0, Vec3::ZERO, 0.0, 1.0, 0)],
    );
    // u < 0.5 is transparent: x < 0 on the quad.
    let through = Ray {
        origin: Vec3::new(-0.25, -5.0, 1.0),
        dir: Vec3::Y,
    };
    let solid = Ray {
        origin: Vec3::new(0.25, -5.0, 1.0),
        dir: Vec3::Y,
    };
    assert!(closest_hit(&accel, through, 0.0, f32::INFINITY).is_none());
    let h = closest_hit(&accel, solid, 0.0, f32::INFINITY).expect("opaque half stops the ray");
    assert!((h.t - 5.0).abs() < 1e-5);
    assert!(!occluded(&accel, through, 0.0, f32::INFINITY));
    assert!(occluded(&accel, solid, 0.0, f32::INFINITY));
    assert!(
        !occluded(&accel, solid, 0.0, 4.0),
        "a shadow ray ending before the leaf is not occluded"
    );
}

/// Brute force over every instance and triangle, with the same alpha rule.
fn brute_force(accel: &SceneAccel, ray: Ray) -> Option<f32> {
    let mut best: Option<f32> = None;
    for inst in &accel.instances {
        let m = cols_to_affine(&inst.object_from_world);
        let (o, d) = (m.transform_point3(ray.origin), m.transform_vector3(ray.dir));
        let info = &accel.species[inst.species as usize];
        let first = accel
            .triangles
            .iter()
            .position(|t| t.species == inst.species)
            .expect("species has triangles");
        for tri in first..first + info.triangle_count as usize {
            let g = &accel.triangles[tri];
            if let Some((t, u, v)) = ray_triangle(
                o,
                d,
                g.v0.into(),
                g.e1.into(),
                g.e2.into(),
                0.0,
                best.unwrap_or(f32::INFINITY),
            ) {
                if sylva_core::trace::surface_is_solid(accel, tri as u32, u, v) {
                    best = Some(t);
                }
            }
        }
    }
    best
}

#[test]
fn two_level_traversal_matches_brute_force_on_random_rays() {
    let mut rng = Rng(0x5eed);
    let species = vec![
        model("a", random_soup(&mut rng, 400)),
        model("b", random_soup(&mut rng, 250)),
    ];
    let placements: Vec<Placement> = (0..12)
        .map(|i| {
            place(
                i % 2,
                Vec3::new(rng.range(-6.0, 6.0), rng.range(-6.0, 6.0), 0.0),
                rng.range(0.0, 360.0),
                rng.range(0.7, 1.3),
                i,
            )
        })
        .collect();
    let accel = SceneAccel::build(&species, &placements);
    let (mut hits, mut agree) = (0, 0);
    for _ in 0..3000 {
        let origin = rng.vec3(-10.0, 10.0) + Vec3::new(0.0, 0.0, 2.0);
        let target = rng.vec3(-6.0, 6.0) + Vec3::new(0.0, 0.0, 2.0);
        let ray = Ray {
            origin,
            dir: (target - origin).normalize(),
        };
        let fast = closest_hit(&accel, ray, 0.0, f32::INFINITY).map(|h| h.t);
        let slow = brute_force(&accel, ray);
        assert_eq!(
            fast.is_some(),
            slow.is_some(),
            "hit/miss disagree for {ray:?}"
        );
        if let (Some(a), Some(b)) = (fast, slow) {
            hits += 1;
            assert!(
                (a - b).abs() <= 1e-4 * b.max(1.0),
                "t {a} vs brute force {b}"
            );
            agree += 1;
            assert!(occluded(&accel, ray, 0.0, f32::INFINITY));
            assert!(!occluded(&accel, ray, 0.0, b * 0.999));
        }
    }
    assert!(hits > 500, "test rays should hit often ({hits})");
    assert_eq!(hits, agree);
}

#[test]
fn instance_transform_places_scaled_rotated_geometry_in_the_world() {
    // The quad's opaque half is x in (0, 0.5] in object space. Rotated 90° about z it lies along
    // y (x_obj → y_world), scaled 2× and moved to (10, 0, 0): opaque for world y in (0, 1].
    let accel = SceneAccel::build(
        &[model("leaf", leaf_quad(1.0))],
        &[place(0, Vec3::new(10.0, 0.0, 0.0), 90.0, 2.0, 0)],
    );
    let ray_opaque = Ray {
        origin: Vec3::new(0.0, 0.5, 2.0),
        dir: Vec3::X,
    };
    let ray_clear = Ray {
        origin: Vec3::new(0.0, -0.5, 2.0),
        dir: Vec3::X,
    };
    let h = closest_hit(&accel, ray_opaque, 0.0, f32::INFINITY).expect("hits the rotated quad");
    assert!((h.t - 10.0).abs() < 1e-4, "hit at x = {}", h.t);
    assert!(closest_hit(&accel, ray_clear, 0.0, f32::INFINITY).is_none());
    // Scaled height: the quad spans world z in [1, 3]; z = 3.2 misses.
    assert!(closest_hit(
        &accel,
        Ray {
            origin: Vec3::new(0.0, 0.5, 3.2),
            dir: Vec3::X
        },
        0.0,
        f32::INFINITY
    )
    .is_none());
}

fn small_scene(spp: u32) -> (Scene, Vec<SpeciesModel>) {
    let mut rng = Rng(42);
    let species_models = vec![
        model("soup", random_soup(&mut rng, 300)),
        model("leaf", leaf_quad(1.5)),
    ];
    let mut instances = Vec::new();
    for i in 0..9 {
        instances.push(InstanceDef {
            species: if i % 3 == 0 {
                "leaf".into()
            } else {
                "soup".into()
            },
            position: [(i % 3) as f32 * 4.0 - 4.0, (i / 3) as f32 * 4.0, 0.0],
            rotation_deg: i as f32 * 40.0,
            scale: 1.0,
        });
    }
    let scene = Scene {
        species: vec![
            SpeciesDef {
                name: "soup".into(),
                procedural: None,
                mesh: Some("unused.obj".into()),
                gltf: None,
            },
            SpeciesDef {
                name: "leaf".into(),
                procedural: None,
                mesh: Some("unused.obj".into()),
                gltf: None,
            },
        ],
        instances,
        sun: Default::default(),
        sky: Default::default(),
        ground: Default::default(),
        lighting: Default::default(),
        sequence: None,
        camera: Camera {
            position: [0.0, -12.0, 3.0],
            look_at: [0.0, 4.0, 2.0],
            vertical_fov_deg: 50.0,
            width: 83,
            height: 47,
        },
        render: RenderSettings {
            samples_per_pixel: spp,
            ..RenderSettings::default()
        },
    };
    (scene, species_models)
}

fn assemble(ps: &PreparedScene, tile_size: u32, reverse: bool) -> Framebuffer {
    let (w, h) = (ps.camera.width, ps.camera.height);
    let mut tiles = split_frame(w, h, tile_size);
    if reverse {
        tiles.reverse();
        let third = tiles.len() / 3;
        tiles.rotate_left(third);
    }
    let mut fb = Framebuffer::new(w, h);
    for t in tiles {
        fb.insert(&render_tile(ps, t)).expect("tile fits");
    }
    assert!(fb.is_complete());
    fb
}

/// The bits of every AOV of a tile image, for exact comparisons (`==` on floats would equate −0
/// and +0).
fn image_bits(img: &sylva_core::tile::TileImage) -> Vec<u32> {
    let mut bits: Vec<u32> = [
        &img.combined,
        &img.direct,
        &img.indirect,
        &img.ambient,
        &img.normal,
    ]
    .iter()
    .flat_map(|l| l.iter().flatten().map(|v| v.to_bits()))
    .collect();
    bits.extend(img.depth.iter().map(|v| v.to_bits()));
    bits.push(img.rays_cast as u32);
    bits
}

#[test]
fn progressive_passes_fold_to_the_single_pass_tile_bit_for_bit() {
    use sylva_core::scene::Integrator;
    for integrator in [Integrator::Shade, Integrator::Path] {
        for spp in [1, 4, 7, 16] {
            let (mut scene, models) = small_scene(spp);
            scene.render.integrator = integrator;
            if integrator == Integrator::Path {
                scene.render.max_bounces = 2;
            }
            let ps = PreparedScene::from_models(&scene, models).expect("prepares");
            let tile = Tile {
                x0: 30,
                y0: 10,
                width: 19,
                height: 13,
            };
            let single = render_tile(&ps, tile);
            let mut acc = TileSums::empty(tile, 0);
            let mut previews = Vec::new();
            for pass in sample_passes(spp) {
                let sums = render_tile_samples(&ps, tile, pass.clone());
                assert_eq!(sums.samples, pass);
                acc.fold(&sums);
                previews.push(acc.finish(pass.end));
            }
            assert_eq!(acc.samples, 0..spp);
            let folded = acc.finish(spp);
            assert_eq!(
                image_bits(&folded),
                image_bits(&single),
                "{integrator:?} at {spp} spp: the folded passes differ from one pass"
            );
            assert_eq!(folded.rays_cast, single.rays_cast);
            // The last preview is the final tile; earlier ones are coarser estimates of it.
            assert_eq!(previews.last().map(image_bits), Some(image_bits(&single)));
            if spp >= 4 {
                assert_ne!(image_bits(&previews[0]), image_bits(&single));
            }
        }
    }
}

#[test]
fn frame_is_bit_identical_for_tile_sizes_16_64_and_whole_frame_in_any_order() {
    let (scene, models) = small_scene(4);
    let ps = PreparedScene::from_models(&scene, models).expect("prepares");
    let reference = assemble(&ps, 4096, false);
    for (size, reverse) in [(16, false), (16, true), (64, true), (7, true)] {
        let fb = assemble(&ps, size, reverse);
        assert!(
            fb == reference,
            "tile size {size}, shuffled {reverse}: frame differs"
        );
    }
    // The frame is not trivially uniform: trees, ground and sky all appear.
    let distinct: std::collections::HashSet<[u32; 3]> = reference
        .combined
        .iter()
        .map(|p| p.map(f32::to_bits))
        .collect();
    assert!(distinct.len() > 100);
    assert!(
        reference.depth.iter().any(|d| d.is_infinite())
            && reference.depth.iter().any(|d| d.is_finite())
    );
}

#[test]
fn direct_plus_indirect_is_combined_and_shadows_darken_the_ground() {
    let (scene, models) = small_scene(1);
    let ps = PreparedScene::from_models(&scene, models).expect("prepares");
    let fb = assemble(&ps, 32, false);
    for i in 0..fb.combined.len() {
        for c in 0..3 {
            let sum = fb.direct[i][c] + fb.indirect[i][c];
            assert!((sum - fb.combined[i][c]).abs() <= 1e-6 * sum.abs().max(1.0));
        }
    }
    // Ground pixels (normal = +z, finite depth): some lit, some in shadow (direct = 0).
    let ground: Vec<usize> = (0..fb.normal.len())
        .filter(|&i| fb.normal[i] == [0.0, 0.0, 1.0])
        .collect();
    assert!(ground.iter().any(|&i| fb.direct[i][0] > 0.0));
    assert!(
        ground.iter().any(|&i| fb.direct[i][0] == 0.0),
        "trees should cast shadows on the ground"
    );
}

#[test]
fn bvh_depth_counts_levels_and_real_bvhs_fit_the_traversal_stack() {
    use sylva_core::accel::{bvh_depth, BvhNode};
    let leaf = BvhNode {
        min: [0.0; 3],
        prim_count: 1,
        max: [1.0; 3],
        first_index: 0,
    };
    let inner = |first_index| BvhNode {
        prim_count: 0,
        first_index,
        ..leaf
    };
    // 0 → (1 leaf, 2 inner → (3 leaf, 4 leaf)): three levels.
    let nodes = [inner(1), leaf, inner(3), leaf, leaf];
    assert_eq!(bvh_depth(&nodes, 0), 3);
    assert_eq!(bvh_depth(&nodes, 1), 1);
    let mut rng = Rng(7);
    let species = vec![model("soup", random_soup(&mut rng, 5000))];
    let placements: Vec<Placement> = (0..200)
        .map(|i| place(0, Vec3::new(i as f32, 0.0, 0.0), 0.0, 1.0, i))
        .collect();
    let accel = SceneAccel::build(&species, &placements);
    let blas = accel.blas_depths()[0];
    assert!(
        blas > 5 && blas <= sylva_core::trace::STACK_DEPTH + 1,
        "{blas}"
    );
    let tlas = accel.tlas_depth();
    assert!(
        tlas > 3 && tlas <= sylva_core::trace::STACK_DEPTH + 1,
        "{tlas}"
    );
}

#[test]
fn a_mesh_whose_bvh_is_deeper_than_the_traversal_stack_is_refused_at_preparation() {
    // Triangles nested at halving scales around one corner: every SAH split peels off the
    // largest, so the tree is about one level per triangle.
    let mut mesh = Mesh::default();
    for k in 0..120 {
        let s = 0.5f32.powi(k);
        let a = mesh.push_vertex(Vec3::ZERO, Vec3::Z, Vec2::ZERO);
        let b = mesh.push_vertex(Vec3::new(s, 0.0, 0.0), Vec3::Z, Vec2::X);
        let c = mesh.push_vertex(Vec3::new(0.0, s, s), Vec3::Z, Vec2::Y);
        mesh.push_triangle([a, b, c], Surface::Bark);
    }
    let species = vec![model("spiral", mesh)];
    let accel = SceneAccel::build(&species, &[place(0, Vec3::ZERO, 0.0, 1.0, 0)]);
    let depth = accel.blas_depths()[0];
    assert!(
        depth > sylva_core::trace::STACK_DEPTH + 1,
        "the test mesh should be deeper than the stack, got {depth}"
    );
    let (mut scene, _) = small_scene(1);
    scene.species.truncate(1);
    scene.species[0].name = "spiral".into();
    scene.instances.truncate(1);
    scene.instances[0].species = "spiral".into();
    let models = vec![model("spiral", species[0].mesh.clone())];
    let e = PreparedScene::from_models(&scene, models)
        .err()
        .expect("a BVH deeper than the stack is refused");
    assert!(e.to_string().contains("levels deep"), "{e}");
    assert!(e.to_string().contains("spiral"), "{e}");
}
