//! Tests of the species entry points and the presets.

use super::*;
use crate::mesh::Surface;

fn recipe(preset: &str, seed: u64) -> ProceduralRecipe {
    ProceduralRecipe {
        preset: preset.to_string(),
        seed,
    }
}

fn model(preset: &str, seed: u64) -> SpeciesModel {
    generate(&recipe(preset, seed)).expect("built-in presets generate")
}

/// The seed's per-species triangle counts (Geist and Steele 2008), and ours for the conifer.
const EXPECTED_TRIANGLES: [(&str, usize); 6] = [
    ("red_maple", 115_529),
    ("ohio_buckeye", 168_520),
    ("paper_birch", 372_896),
    ("southern_catalpa", 155_342),
    ("american_beech", 496_719),
    ("eastern_white_pine", 240_000),
];

#[test]
fn every_preset_hits_its_triangle_count_exactly_for_seeds_1_to_5_and_extremes() {
    for (name, expected) in EXPECTED_TRIANGLES {
        assert_eq!(preset_triangle_target(name), Some(expected));
        for seed in (1..=5).chain([0, u64::MAX]) {
            let count = model(name, seed).mesh.triangle_count();
            // The brief allows 5%; the generator meets the seed's counts exactly.
            assert_eq!(count, expected, "{name} seed {seed}");
        }
    }
}

#[test]
fn same_seed_gives_a_bit_identical_tree_and_another_seed_a_different_one() {
    for name in preset_names() {
        let a = model(name, 3);
        let b = model(name, 3);
        assert!(a.mesh == b.mesh, "{name}: same seed, different meshes");
        assert_eq!(a.leaf_texture, b.leaf_texture);
        assert_eq!(a.bark_texture, b.bark_texture);
        let bits = |m: &Mesh| {
            m.positions
                .iter()
                .flat_map(|p| p.to_array().map(f32::to_bits))
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&a.mesh), bits(&b.mesh));
        let c = model(name, 4);
        assert!(
            a.mesh.positions != c.mesh.positions,
            "{name}: seeds 3 and 4 give the same tree"
        );
    }
}

#[test]
fn generated_meshes_are_consistent_with_unit_normals_and_leaf_uvs_in_the_unit_square() {
    for name in preset_names() {
        let m = model(name, 2);
        m.mesh.check().unwrap_or_else(|e| panic!("{name}: {e}"));
        for (i, n) in m.mesh.normals.iter().enumerate() {
            assert!(
                (n.length() - 1.0).abs() < 1e-4,
                "{name}: normal {i} has length {}",
                n.length()
            );
        }
        let mut leaf_triangles = 0;
        for (t, tri) in m.mesh.triangles.iter().enumerate() {
            let [a, b, c] = m.mesh.triangle_positions(t);
            assert!(
                (b - a).cross(c - a).length() > 0.0,
                "{name}: triangle {t} is degenerate"
            );
            if m.mesh.surfaces[t] == Surface::Leaf {
                leaf_triangles += 1;
                for &v in tri {
                    let uv = m.mesh.uvs[v as usize];
                    assert!(
                        (0.0..=1.0).contains(&uv.x) && (0.0..=1.0).contains(&uv.y),
                        "{name}: leaf uv {uv}"
                    );
                }
            }
        }
        let bark_triangles = m.mesh.triangle_count() - leaf_triangles;
        assert!(
            leaf_triangles > m.mesh.triangle_count() / 2,
            "{name}: mostly leaves"
        );
        assert!(bark_triangles > 2_000, "{name}: has branches");
        assert_eq!(m.leaf_texture.width, textures::LEAF_TEXTURE_PX);
    }
}

#[test]
fn trees_stand_on_the_origin_and_grow_up() {
    for name in preset_names() {
        let m = model(name, 1);
        let (lo, hi) = m.mesh.bounds().expect("a tree has vertices");
        assert!(lo.z > -0.5 && lo.z < 0.5, "{name}: lowest point {lo}");
        assert!(hi.z > 5.0, "{name}: top {hi}");
        // The trunk's first ring is centred on the origin.
        let base: Vec<_> = m
            .mesh
            .positions
            .iter()
            .filter(|p| p.z.abs() < 0.05)
            .collect();
        assert!(!base.is_empty());
        let centre = base.iter().fold(glam::Vec3::ZERO, |s, p| s + **p) / base.len() as f32;
        assert!(centre.length() < 0.05, "{name}: trunk base centre {centre}");
    }
}

#[test]
fn species_heights_match_their_habits_and_differ_in_shape() {
    // (preset, expected height in metres, ± tolerance)
    let habits = [
        ("red_maple", 15.0, 3.0),
        ("ohio_buckeye", 10.0, 2.0),
        ("paper_birch", 18.0, 3.0),
        ("southern_catalpa", 12.0, 2.0),
        ("american_beech", 22.0, 3.0),
        ("eastern_white_pine", 25.0, 3.0),
    ];
    let measured: Vec<(&str, f32, f32)> = habits
        .iter()
        .map(|&(name, expected, tolerance)| {
            let m = model(name, 1);
            let (height_m, width_m) = height_and_width_m(&m.mesh);
            assert!(
                (height_m - expected).abs() <= tolerance,
                "{name}: height {height_m} m, expected ~{expected} m"
            );
            (name, height_m, width_m / height_m)
        })
        .collect();
    for i in 0..measured.len() {
        for j in i + 1..measured.len() {
            let (a, ha, ra) = measured[i];
            let (b, hb, rb) = measured[j];
            assert!(
                (ha - hb).abs() > 1.0 || (ra - rb).abs() > 0.1,
                "{a} ({ha} m, width/height {ra}) and {b} ({hb} m, {rb}) look alike"
            );
        }
    }
    let ratio = |name: &str| {
        measured
            .iter()
            .find(|m| m.0 == name)
            .map(|m| m.2)
            .expect("measured")
    };
    assert!(
        ratio("paper_birch") < ratio("american_beech"),
        "birch is slender, beech broad"
    );
    assert!(ratio("paper_birch") < ratio("southern_catalpa"));
}

#[test]
fn presets_use_different_leaf_and_bark_textures() {
    let models: Vec<SpeciesModel> = preset_names().iter().map(|n| model(n, 1)).collect();
    for i in 0..models.len() {
        for j in i + 1..models.len() {
            assert_ne!(models[i].leaf_texture, models[j].leaf_texture);
            assert_ne!(models[i].bark_texture, models[j].bark_texture);
        }
    }
    for m in &models {
        let alpha: Vec<u8> = m.leaf_texture.texels.iter().map(|t| t[3]).collect();
        assert!(
            alpha.contains(&0) && alpha.contains(&255),
            "{}: leaf texture needs holes and solid texels",
            m.name
        );
    }
}

#[test]
fn unknown_preset_is_an_error_listing_the_known_ones() {
    let e = generate(&recipe("baobab", 1)).expect_err("no such preset");
    let text = e.to_string();
    assert!(text.contains("\"baobab\""), "{text}");
    for name in preset_names() {
        assert!(text.contains(name), "{text} lists {name}");
    }
}

#[test]
fn load_uses_the_recipe_or_the_obj_file_and_the_scene_name() {
    let def = SpeciesDef {
        name: "beech-1".into(),
        procedural: Some(recipe("american_beech", 1)),
        mesh: None,
        gltf: None,
    };
    let m = load(&def).expect("procedural species loads");
    assert_eq!(m.name, "beech-1");
    assert_eq!(m.mesh.triangle_count(), 496_719);

    let dir = std::env::temp_dir().join(format!("sylva-species-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("stick.obj");
    std::fs::write(
        &path,
        "v 0 0 0\nv 1 0 0\nv 0 0 1\nusemtl oak_leaf\nf 1 2 3\n",
    )
    .expect("write obj");
    let def = SpeciesDef {
        name: "stick".into(),
        procedural: None,
        mesh: Some(path.clone()),
        gltf: None,
    };
    let m = load(&def).expect("obj species loads");
    assert_eq!(m.name, "stick");
    assert_eq!(m.mesh.surfaces, vec![Surface::Leaf]);
    assert!(
        m.leaf_texture.is_opaque(glam::Vec2::splat(0.5)),
        "default uv hits the generic leaf"
    );
    std::fs::remove_dir_all(&dir).expect("clean up");

    let neither = SpeciesDef {
        name: "ghost".into(),
        procedural: None,
        mesh: None,
        gltf: None,
    };
    assert!(load(&neither)
        .expect_err("nothing to load")
        .to_string()
        .contains("ghost"));
}
