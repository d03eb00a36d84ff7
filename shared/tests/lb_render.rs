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

#[test]
fn lb_lighting_replaces_the_ambient_term_on_trees_only() {
    let scene = scene();
    let lb = PreparedScene::prepare(&scene).expect("prepares with LB");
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
    let (solved, o1) = load_or_solve(
        Some(&dir),
        &model.mesh,
        &scene.lighting,
        &lights,
        &mut |_| {},
    )
    .expect("solves");
    assert_eq!(o1, CacheOutcome::Solved);
    let (cached, o2) = load_or_solve(
        Some(&dir),
        &model.mesh,
        &scene.lighting,
        &lights,
        &mut |_| {},
    )
    .expect("reads");
    assert_eq!(o2, CacheOutcome::Hit);
    assert_eq!(cached, solved);
    // Corrupt the entry: it is solved again and rewritten.
    let path = sylva_core::lb::cache::cache_path(&dir, &model.mesh, &scene.lighting, &lights);
    let mut bytes = std::fs::read(&path).expect("entry exists");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&path, &bytes).expect("rewrite");
    let (again, o3) = load_or_solve(
        Some(&dir),
        &model.mesh,
        &scene.lighting,
        &lights,
        &mut |_| {},
    )
    .expect("re-solves");
    assert_eq!(o3, CacheOutcome::Solved);
    assert_eq!(again, solved);
    let (_, o4) = load_or_solve(
        Some(&dir),
        &model.mesh,
        &scene.lighting,
        &lights,
        &mut |_| {},
    )
    .expect("reads");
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
    let (buckeye_light, _) = load_or_solve(
        Some(&dir),
        &buckeye.mesh,
        &scene.lighting,
        &lights,
        &mut |_| {},
    )
    .expect("solves the buckeye");
    // Put the buckeye's blob where the maple's entry belongs.
    let maple_path = sylva_core::lb::cache::cache_path(&dir, &maple.mesh, &scene.lighting, &lights);
    std::fs::write(&maple_path, buckeye_light.to_bytes()).expect("plant the wrong entry");
    let (maple_light, outcome) = load_or_solve(
        Some(&dir),
        &maple.mesh,
        &scene.lighting,
        &lights,
        &mut |_| {},
    )
    .expect("solves the maple");
    assert_eq!(
        outcome,
        CacheOutcome::Solved,
        "a wrong-key entry is not a hit"
    );
    assert_ne!(maple_light.key(), buckeye_light.key());
    let (_, again) = load_or_solve(
        Some(&dir),
        &maple.mesh,
        &scene.lighting,
        &lights,
        &mut |_| {},
    )
    .expect("reads the replaced entry");
    assert_eq!(again, CacheOutcome::Hit);
    let _ = std::fs::remove_dir_all(&dir);
}
