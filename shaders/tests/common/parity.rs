//! Scenes and measures shared by the parity tests of the GPU passes and of the wgpu backend.
//! Each test binary uses a subset of them.
#![allow(dead_code)]

use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
use sylva_core::render::PreparedScene;
use sylva_core::scene::{Scene, ToneMapper};
use sylva_core::species;
use sylva_core::tonemap::to_display_srgb8;

/// A procedural forest patch with alpha-tested leaves: three maples, 96×64 px, 2 spp.
pub const PATCH: &str = r#"
[[species]]
name = "maple"
procedural = { preset = "red_maple", seed = 5 }

[[instances]]
species = "maple"
position = [0.0, 0.0, 0.0]

[[instances]]
species = "maple"
position = [6.0, 4.0, 0.0]
rotation_deg = 40.0
scale = 0.9

[[instances]]
species = "maple"
position = [-5.0, 7.0, 0.0]
rotation_deg = 200.0
scale = 1.15

[camera]
position = [1.0, -9.0, 4.0]
look_at = [0.0, 2.0, 6.0]
vertical_fov_deg = 55.0
width = 96
height = 64

[render]
samples_per_pixel = 2
"#;

/// [`PATCH`] prepared with the ambient indirect term.
pub fn prepared_patch() -> PreparedScene {
    prepared(PATCH)
}

/// A scene prepared from TOML `text`, its species generated.
pub fn prepared(text: &str) -> PreparedScene {
    let scene = Scene::from_toml_str(text).expect("test scene parses");
    let models = scene
        .species
        .iter()
        .map(|d| species::load(d).expect("species"))
        .collect();
    PreparedScene::from_models(&scene, models).expect("prepares")
}

/// The patch lit by lattice-Boltzmann on a 20³ lattice (a quick CPU solve), solved on the CPU.
pub fn prepared_patch_lb() -> PreparedScene {
    let mut ps = prepared(&format!(
        "{PATCH}\n[lighting]\nmodel = \"lb\"\nlattice_size = 20\n"
    ));
    assert!(ps.wants_lb());
    let lights = SceneLights::from_scene(&ps.scene);
    let solved = ps
        .species
        .iter()
        .map(|m| {
            LbSpeciesLight::solve(m, &ps.scene.lighting, &lights, &mut |_| {})
                .expect("LB solve")
                .0
        })
        .collect();
    ps.attach_lb(solved).expect("attach LB");
    ps
}

/// Mean absolute difference of two linear RGB images after ACES tone mapping, in 1/255 steps.
pub fn tone_mapped_mean_abs(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    assert_eq!(a.len(), b.len());
    let sum: u64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| {
            let (x, y) = (
                to_display_srgb8(*x, 0.0, ToneMapper::Aces),
                to_display_srgb8(*y, 0.0, ToneMapper::Aces),
            );
            (0..3)
                .map(|k| (x[k] as i32 - y[k] as i32).unsigned_abs() as u64)
                .sum::<u64>()
        })
        .sum();
    sum as f64 / (3 * a.len()) as f64
}

/// ‖gpu − cpu‖₂ / ‖cpu‖₂.
pub fn relative_l2(gpu: &[f32], cpu: &[f64]) -> f64 {
    let num: f64 = gpu
        .iter()
        .zip(cpu)
        .map(|(g, c)| (*g as f64 - c).powi(2))
        .sum();
    let den: f64 = cpu.iter().map(|c| c * c).sum();
    (num / den).sqrt()
}
