//! Scene validation: every bad input named in the scene model's contract gives an error that
//! names the field (and the line where the parser or the span lookup can tell).

use sylva_core::scene::{Integrator, Scene, MAX_BOUNCES, MAX_RESOLUTION_PX, MAX_SAMPLES_PER_PIXEL};

const GOOD: &str = r#"
[[species]]
name = "beech"
procedural = { preset = "american_beech", seed = 3 }

[[instances]]
species = "beech"
position = [0.0, 0.0, 0.0]

[[instances]]
species = "beech"
position = [5.0, 1.0, 0.0]
rotation_deg = 30.0
scale = 1.1

[camera]
position = [0.0, -20.0, 2.0]
look_at = [0.0, 0.0, 5.0]
"#;

fn error_for(text: &str) -> String {
    match Scene::from_toml_str(text) {
        Ok(_) => panic!("scene should be rejected:\n{text}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_good_scene_parses_with_documented_defaults() {
    let s = Scene::from_toml_str(GOOD).expect("valid");
    assert_eq!(s.instances.len(), 2);
    assert_eq!(s.instances[0].scale, 1.0);
    assert_eq!((s.camera.width, s.camera.height), (896, 448));
    assert_eq!(s.render.samples_per_pixel, 1);
    assert_eq!(s.render.tile_size, 64);
    let round_trip = Scene::from_toml_str(&s.to_toml_string()).expect("round trip");
    assert_eq!(round_trip, s);
}

#[test]
fn unknown_field_is_rejected_with_its_line() {
    let text = GOOD.replace("rotation_deg = 30.0", "rotation_deg = 30.0\nrotaton = 1");
    let e = error_for(&text);
    assert!(e.contains("rotaton") && e.contains("line 14"), "{e}");
}

#[test]
fn nan_and_infinite_numbers_are_rejected_naming_the_field_and_line() {
    let e = error_for(&GOOD.replace("scale = 1.1", "scale = nan"));
    assert!(
        e.contains("instances[1].scale") && e.contains("line 14"),
        "{e}"
    );
    let e = error_for(&GOOD.replace("position = [5.0, 1.0, 0.0]", "position = [5.0, inf, 0.0]"));
    assert!(
        e.contains("instances[1].position") && e.contains("finite"),
        "{e}"
    );
}

#[test]
fn zero_or_negative_sizes_are_rejected() {
    let e = error_for(&GOOD.replace("scale = 1.1", "scale = 0.0"));
    assert!(
        e.contains("instances[1].scale") && e.contains("greater than 0"),
        "{e}"
    );
    let e = error_for(&GOOD.replace("scale = 1.1", "scale = -2.0"));
    assert!(e.contains("instances[1].scale"), "{e}");
    let e = error_for(&format!("{GOOD}width = 0\n"));
    assert!(e.contains("camera.width"), "{e}");
    let e = error_for(&format!("{GOOD}vertical_fov_deg = 0\n"));
    assert!(e.contains("camera.vertical_fov_deg"), "{e}");
}

#[test]
fn resolution_and_sample_count_above_limits_are_rejected() {
    let e = error_for(&format!("{GOOD}width = {}\n", MAX_RESOLUTION_PX + 1));
    assert!(e.contains("camera.width") && e.contains("16384"), "{e}");
    let e = error_for(&format!(
        "{GOOD}\n[render]\nsamples_per_pixel = {}\n",
        MAX_SAMPLES_PER_PIXEL + 1
    ));
    assert!(e.contains("render.samples_per_pixel"), "{e}");
    let e = error_for(&format!("{GOOD}height = -5\n"));
    assert!(e.contains("height = -5") && e.contains("line 19"), "{e}");
}

#[test]
fn integrator_defaults_to_shade_and_is_written_only_when_it_is_path() {
    let s = Scene::from_toml_str(GOOD).expect("valid");
    assert_eq!(s.render.integrator, Integrator::Shade);
    assert_eq!(s.render.max_bounces, 64);
    assert!(s.wants_lb(), "the default scene is lit by the LB model");
    // Scenes written before the integrator existed keep their TOML, hence their digest.
    let text = s.to_toml_string();
    assert!(
        !text.contains("integrator") && !text.contains("max_bounces"),
        "{text}"
    );

    let path = Scene::from_toml_str(&format!(
        "{GOOD}\n[render]\nintegrator = \"path\"\nmax_bounces = 8\n"
    ))
    .expect("valid");
    assert_eq!(path.render.integrator, Integrator::Path);
    assert_eq!(path.render.max_bounces, 8);
    assert!(!path.wants_lb(), "the path integrator needs no LB solve");
    let round_trip = Scene::from_toml_str(&path.to_toml_string()).expect("round trip");
    assert_eq!(round_trip, path);
    assert_eq!("path".parse::<Integrator>(), Ok(Integrator::Path));
    assert_eq!(Integrator::Shade.to_string(), "shade");
    assert!("lb".parse::<Integrator>().is_err());
}

#[test]
fn unknown_integrator_and_max_bounces_above_the_limit_are_rejected() {
    let e = error_for(&format!("{GOOD}\n[render]\nintegrator = \"photon\"\n"));
    assert!(e.contains("photon") && e.contains("line 21"), "{e}");
    let e = error_for(&format!(
        "{GOOD}\n[render]\nintegrator = \"path\"\nmax_bounces = {}\n",
        MAX_BOUNCES + 1
    ));
    assert!(
        e.contains("render.max_bounces") && e.contains("0..=1024") && e.contains("line 22"),
        "{e}"
    );
}

#[test]
fn an_instance_of_an_undefined_species_is_rejected() {
    let e = error_for(&GOOD.replacen(
        "species = \"beech\"\nposition = [5.0",
        "species = \"oak\"\nposition = [5.0",
        1,
    ));
    assert!(
        e.contains("instances[1].species") && e.contains("\"oak\"") && e.contains("line 11"),
        "{e}"
    );
}

#[test]
fn unknown_preset_and_ambiguous_species_sources_are_rejected() {
    let e = error_for(&GOOD.replace("american_beech", "baobab"));
    assert!(
        e.contains("species[0].procedural.preset") && e.contains("baobab"),
        "{e}"
    );
    let e = error_for(&GOOD.replace("seed = 3 }", "seed = 3 }\nmesh = \"tree.obj\""));
    assert!(e.contains("species[0].mesh"), "{e}");
}

#[test]
fn camera_looking_straight_down_or_at_itself_is_rejected() {
    let e = error_for(&GOOD.replace("look_at = [0.0, 0.0, 5.0]", "look_at = [0.0, -20.0, 2.0]"));
    assert!(e.contains("camera.look_at"), "{e}");
    let e = error_for(&GOOD.replace("look_at = [0.0, 0.0, 5.0]", "look_at = [0.0, -20.0, -3.0]"));
    assert!(e.contains("camera.look_at"), "{e}");
}

#[test]
fn unreadable_file_error_names_the_file() {
    let path = std::path::Path::new("definitely/not/here/scene.toml");
    let e = Scene::load(path).expect_err("missing file").to_string();
    assert!(
        e.contains("definitely/not/here/scene.toml") && e.contains("cannot read"),
        "{e}"
    );
}

#[test]
fn malformed_toml_reports_its_line() {
    let e = error_for(&GOOD.replace("[camera]", "[camera"));
    assert!(e.contains("line 16"), "{e}");
}
