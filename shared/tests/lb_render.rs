//! Lattice-Boltzmann lighting in the renderer: attaching solved species lighting, the LB term at
//! tree hits, and the on-disk cache keyed by the solve digest.

use sylva_core::lb::cache::{load_or_solve, CacheOutcome};
use sylva_core::lb::settings::LightingModel;
use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
use sylva_core::render::{render_frame, IndirectLight, PreparedScene};
use sylva_core::scene::Scene;

const SCENE: &str = r#"
[[species]]
name = "maple"
procedural = { preset = "red_maple", seed = 4 }

[[species]]
name = "buckeye"
procedural = { preset = "ohio_buckeye", seed = 2 }

[[instances]]
species = "maple"
position = [0.0, 12.0, 0.0]
rotation_deg = 25.0

[[instances]]
species = "buckeye"
position = [7.0, 16.0, 0.0]

[camera]
position = [0.0, -6.0, 2.0]
look_at = [2.0, 14.0, 6.0]
width = 48
height = 32

[lighting]
lattice_size = 16
"#;

fn scene() -> Scene {
    Scene::from_toml_str(SCENE).expect("valid test scene")
}

/// The scene with each tree lit alone (no scene-level solve, lb-model §12): the LB term then
/// lights the trees only.
fn per_tree_scene() -> Scene {
    let mut scene = scene();
    scene.lighting.scene_solve = false;
    scene
}

#[test]
fn lb_lighting_replaces_the_ambient_term_on_trees_only() {
    let scene = per_tree_scene();
    let lb = PreparedScene::prepare(&scene).expect("prepares with LB");
    assert!(lb.scene_light.is_none());
    assert!(matches!(lb.indirect, IndirectLight::Lb(_)));
    assert_eq!(lb.indirect.layer_name(), "lb");
    let mut ambient_scene = scene.clone();
    ambient_scene.lighting.model = LightingModel::Ambient;
    let amb = PreparedScene::prepare(&ambient_scene).expect("prepares with ambient");
    assert_eq!(amb.indirect.layer_name(), "ambient");

    let f_lb = render_frame(&lb, 16, |_| {});
    let f_amb = render_frame(&amb, 16, |_| {});
    // Direct light (sun and shadows) is the same; the indirect term differs exactly on trees.
    assert_eq!(f_lb.direct, f_amb.direct);
    let mut tree_pixels = 0;
    for i in 0..f_lb.combined.len() {
        let is_tree = f_lb.depth[i].is_finite() && f_lb.normal[i] != [0.0, 0.0, 1.0];
        if is_tree {
            tree_pixels += 1;
            assert!(f_lb.indirect[i].iter().all(|&c| c.is_finite() && c >= 0.0));
        } else {
            assert_eq!(
                f_lb.indirect[i], f_amb.indirect[i],
                "sky and ground keep the ambient term"
            );
        }
    }
    assert!(
        tree_pixels > 100,
        "the trees fill part of the frame ({tree_pixels} px)"
    );
    let lb_sum: f32 = f_lb.indirect.iter().map(|p| p[1]).sum();
    let amb_sum: f32 = f_amb.indirect.iter().map(|p| p[1]).sum();
    assert!(lb_sum != amb_sum && lb_sum > 0.0);
}

#[test]
fn attaching_lighting_solved_for_another_species_is_rejected() {
    let scene = scene();
    let mut ps = PreparedScene::prepare(&scene).expect("prepares");
    let IndirectLight::Lb(lights) = std::mem::replace(&mut ps.indirect, IndirectLight::Ambient)
    else {
        panic!("LB scene");
    };
    let swapped: Vec<LbSpeciesLight> = lights.iter().rev().cloned().collect();
    let e = ps
        .attach_lb(swapped)
        .expect_err("keys do not match")
        .to_string();
    assert!(
        e.contains("\"maple\"") && e.contains("another species"),
        "{e}"
    );
    assert!(
        ps.attach_lb(lights[..1].to_vec()).is_err(),
        "one result for two species"
    );
    ps.attach_lb(lights).expect("the right lights attach");
}

#[test]
fn cache_returns_the_solved_lighting_and_replaces_corrupt_entries() {
    let scene = scene();
    let model = sylva_core::species::load(&scene.species[0]).expect("species");
    let lights = SceneLights::from_scene(&scene);
    let dir = std::env::temp_dir().join(format!("sylva-lb-cache-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (solved, o1) =
        load_or_solve(Some(&dir), &model, &scene.lighting, &lights, &mut |_| {}).expect("solves");
    assert_eq!(o1, CacheOutcome::Solved);
    let (cached, o2) =
        load_or_solve(Some(&dir), &model, &scene.lighting, &lights, &mut |_| {}).expect("reads");
    assert_eq!(o2, CacheOutcome::Hit);
    assert_eq!(cached, solved);
    // Corrupt the entry: it is solved again and rewritten.
    let path = sylva_core::lb::cache::cache_path(&dir, &model, &scene.lighting, &lights);
    let mut bytes = std::fs::read(&path).expect("entry exists");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&path, &bytes).expect("rewrite");
    let (again, o3) = load_or_solve(Some(&dir), &model, &scene.lighting, &lights, &mut |_| {})
        .expect("re-solves");
    assert_eq!(o3, CacheOutcome::Solved);
    assert_eq!(again, solved);
    let (_, o4) =
        load_or_solve(Some(&dir), &model, &scene.lighting, &lights, &mut |_| {}).expect("reads");
    assert_eq!(o4, CacheOutcome::Hit);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cache_entry_holding_another_species_solution_is_solved_again() {
    let scene = scene();
    let maple = sylva_core::species::load(&scene.species[0]).expect("maple");
    let buckeye = sylva_core::species::load(&scene.species[1]).expect("buckeye");
    let lights = SceneLights::from_scene(&scene);
    let dir = std::env::temp_dir().join(format!("sylva-lb-cache-swap-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (buckeye_light, _) =
        load_or_solve(Some(&dir), &buckeye, &scene.lighting, &lights, &mut |_| {})
            .expect("solves the buckeye");
    // Put the buckeye's blob where the maple's entry belongs.
    let maple_path = sylva_core::lb::cache::cache_path(&dir, &maple, &scene.lighting, &lights);
    std::fs::write(&maple_path, buckeye_light.to_bytes()).expect("plant the wrong entry");
    let (maple_light, outcome) =
        load_or_solve(Some(&dir), &maple, &scene.lighting, &lights, &mut |_| {})
            .expect("solves the maple");
    assert_eq!(
        outcome,
        CacheOutcome::Solved,
        "a wrong-key entry is not a hit"
    );
    assert_ne!(maple_light.key(), buckeye_light.key());
    let (_, again) = load_or_solve(Some(&dir), &maple, &scene.lighting, &lights, &mut |_| {})
        .expect("reads the replaced entry");
    assert_eq!(again, CacheOutcome::Hit);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Decodes an EXR file's single part: channel name → samples.
fn exr_channels(bytes: &[u8], label: &str) -> std::collections::HashMap<String, Vec<f32>> {
    let path = std::env::temp_dir().join(format!(
        "sylva-lb-layers-{label}-{}.exr",
        std::process::id()
    ));
    std::fs::write(&path, bytes).expect("temp file");
    let image = exr::prelude::read_all_flat_layers_from_file(&path).expect("decodes");
    std::fs::remove_file(&path).ok();
    image.layer_data[0]
        .channel_data
        .list
        .iter()
        .map(|c| {
            let v = match &c.sample_data {
                exr::prelude::FlatSamples::F32(v) => v.clone(),
                other => panic!("channel {} stored as {other:?}", c.name),
            };
            (c.name.to_string(), v)
        })
        .collect()
}

#[test]
fn the_scene_solve_lights_the_ground_under_the_trees_and_its_light_goes_to_the_lb_layer() {
    let scene = scene();
    let with = PreparedScene::prepare(&scene).expect("prepares with the scene solve");
    let sl = with
        .scene_light
        .as_ref()
        .expect("the scene solve is on by default");
    let without = PreparedScene::prepare(&per_tree_scene()).expect("prepares per tree");
    let (f, g) = (
        render_frame(&with, 16, |_| {}),
        render_frame(&without, 16, |_| {}),
    );
    assert_eq!(f.direct, g.direct, "the sun term is ray-traced either way");
    let (mut lattice_ground, mut outside_ground) = (0, 0);
    let (mut ground_with, mut ground_without) = (0.0f64, 0.0f64);
    for i in 0..f.combined.len() {
        let ground = f.depth[i].is_finite() && f.normal[i] == [0.0, 0.0, 1.0];
        if !ground {
            continue;
        }
        // The ground point seen through the pixel centre.
        let (x, y) = (i as u32 % f.width, i as u32 / f.width);
        let ray = with.camera.ray(x as f32 + 0.5, y as f32 + 0.5);
        let p = ray.origin + ray.dir * (-ray.origin.z / ray.dir.z);
        // Well inside the lattice (a node's spacing from its edge), so that every sample of the
        // pixel lands inside too.
        let u = sl.frame().lattice_coords(p);
        let d = sl.frame().dims;
        let inside = |v: f32, n: usize| (1.0..=n as f32 - 2.0).contains(&v);
        if inside(u.x, d.nx) && inside(u.y, d.ny) {
            assert!(sl.covers_xy(p));
            lattice_ground += 1;
            assert_eq!(
                f.ambient[i], [0.0; 3],
                "pixel {i}: ground in the lattice is LB light"
            );
            ground_with += f64::from(f.indirect[i][1]);
            ground_without += f64::from(g.indirect[i][1]);
        } else if !sl.covers_xy(p) {
            outside_ground += 1;
        }
    }
    assert!(
        lattice_ground > 100,
        "{lattice_ground} ground pixels over the lattice"
    );
    eprintln!("ground over the lattice {lattice_ground} px, beyond it {outside_ground} px");
    // Two trees hide part of the sky from the ground near them: less light than the open sky's.
    assert!(
        ground_with < ground_without && ground_with > 0.0,
        "ground indirect light {ground_with} with the scene solve, {ground_without} without"
    );
}

#[test]
fn exr_lb_layer_holds_only_lattice_light_and_the_ambient_layer_holds_ground_and_sky() {
    let scene = per_tree_scene();
    let lb = PreparedScene::prepare(&scene).expect("prepares with LB");
    let fb = render_frame(&lb, 16, |_| {});
    let ch = exr_channels(
        &fb.encode_exr(lb.indirect.layer_name()).expect("encodes"),
        "lb",
    );
    let rgb = ["R", "G", "B"];
    let layer = |name: &str, c: usize| &ch[&format!("{name}.{}", rgb[c])];
    let sky = scene.sky.radiance;
    let (mut sky_px, mut ambient_px, mut tree_px) = (0, 0, 0);
    let mut tree_lb = 0f64;
    for i in 0..fb.combined.len() {
        // No sample hit a tree: the sky (infinite depth) or the ground (normal +z; a pixel that
        // mixes ground and sky keeps +z as the averaged normal, sky normals being zero).
        let sky_only = fb.depth[i].is_infinite();
        let no_tree = sky_only || fb.normal[i] == [0.0, 0.0, 1.0];
        for c in 0..3 {
            let (l, a) = (layer("lb", c)[i], layer("ambient", c)[i]);
            let (d, all) = (layer("direct", c)[i], layer("combined", c)[i]);
            assert!(
                (d + l + a - all).abs() <= 1e-6 * all.abs().max(1.0),
                "pixel {i} channel {c}: direct {d} + lb {l} + ambient {a} ≠ combined {all}"
            );
            if no_tree {
                assert_eq!(l, 0.0, "pixel {i} channel {c}: lb layer on sky or ground");
                assert_eq!(
                    a, fb.indirect[i][c],
                    "pixel {i}: ambient holds the indirect"
                );
            }
            if sky_only {
                assert_eq!(a, sky[c], "pixel {i}: the sky background is ambient");
            }
            if !no_tree {
                assert!(l >= -1e-6 * all.abs().max(1.0), "pixel {i}: lb {l} < 0");
                tree_lb += f64::from(l);
            }
        }
        if sky_only {
            sky_px += 1;
        } else if no_tree {
            ambient_px += 1;
        } else {
            tree_px += 1;
        }
    }
    assert!(
        sky_px > 20 && ambient_px > 100 && tree_px > 100,
        "sky {sky_px}, ground {ambient_px}, tree {tree_px} pixels"
    );
    assert!(tree_lb > 0.0, "the trees carry lattice light");

    // Under the ambient model all indirect light is ambient and there is no lb layer.
    let mut ambient_scene = scene.clone();
    ambient_scene.lighting.model = LightingModel::Ambient;
    let amb = PreparedScene::prepare(&ambient_scene).expect("prepares with ambient");
    let fa = render_frame(&amb, 16, |_| {});
    let ca = exr_channels(
        &fa.encode_exr(amb.indirect.layer_name()).expect("encodes"),
        "ambient",
    );
    assert!(!ca.keys().any(|k| k.starts_with("lb.")), "{:?}", ca.keys());
    for c in 0..3 {
        let a = &ca[&format!("ambient.{}", rgb[c])];
        assert!(a.iter().zip(&fa.indirect).all(|(v, p)| *v == p[c]));
    }
    assert!(
        fa.encode_exr("indirect").is_err(),
        "unknown model names are refused"
    );
}

#[test]
fn shading_and_the_lb_medium_use_one_leaf_transmission_ratio() {
    // The shading transmits `tex ⊙ T/R`; the medium's texture-derived leaves transmit
    // `R_tex ⊙ T/R` with the same ratio (lb-model §5.1), including a channel with R = 0.
    let mut scene = scene();
    scene.lighting.leaf_reflectance = [0.05, 0.0, 0.2];
    scene.lighting.leaf_transmittance = [0.04, 0.1, 0.05];
    let ps = PreparedScene::prepare_geometry(&scene).expect("prepares");
    let medium = sylva_core::lb::material::transmittance_over_reflectance(&scene.lighting);
    for c in 0..3 {
        assert!(
            (f64::from(ps.leaf_t_over_r[0][c]) - medium[c]).abs() <= 1e-7,
            "channel {c}: shading {} vs medium {}",
            ps.leaf_t_over_r[0][c],
            medium[c]
        );
    }
    assert_eq!(medium[1], 0.0);
    let model = &ps.species[0];
    let optics = sylva_core::lb::SpeciesMaterial::of(model)
        .optics(&scene.lighting)
        .expect("valid optics");
    for c in [0, 2] {
        let ratio = optics.leaf_transmittance[c] / optics.leaf_reflectance[c];
        assert!((ratio - medium[c]).abs() <= 1e-12, "channel {c}: {ratio}");
    }
    assert_eq!(optics.leaf_transmittance[1], 0.0);
}
