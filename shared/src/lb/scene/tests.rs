//! Tests of the scene-level solve: the open sky and the sun's exclusion on open ground, the shade
//! of a closed canopy, a lone tree's ratio, determinism.

#![allow(clippy::unwrap_used)]

use std::f32::consts::PI;

use glam::{Vec2, Vec3};

use super::*;
use crate::lb::settings::LightingSettings;
use crate::lb::species::SceneLights;
use crate::mesh::{Mesh, Surface};
use crate::scene::{Camera, InstanceDef, Scene, SpeciesDef};
use crate::species::SpeciesModel;
use crate::texture::Texture;

fn quad(mesh: &mut Mesh, corner: Vec3, u: Vec3, v: Vec3, surface: Surface) {
    let n = u.cross(v).normalize();
    let i = [corner, corner + u, corner + u + v, corner + v]
        .map(|p| mesh.push_vertex(p, n, Vec2::ZERO));
    mesh.push_triangle([i[0], i[1], i[2]], surface);
    mesh.push_triangle([i[0], i[2], i[3]], surface);
}

/// A box-shaped "tree": four opaque 4 m × 4 m horizontal leaf layers at 3, 4, 5 and 6 m over a
/// 0.3 m bark trunk.
fn crown() -> SpeciesModel {
    let mut mesh = Mesh::default();
    for k in 0..4 {
        quad(
            &mut mesh,
            Vec3::new(-2.0, -2.0, 3.0 + k as f32),
            Vec3::new(4.0, 0.0, 0.0),
            Vec3::new(0.0, 4.0, 0.0),
            Surface::Leaf,
        );
    }
    quad(
        &mut mesh,
        Vec3::new(-0.15, 0.0, 0.0),
        Vec3::new(0.3, 0.0, 0.0),
        Vec3::new(0.0, 0.0, 3.0),
        Surface::Bark,
    );
    SpeciesModel {
        name: "crown".into(),
        mesh,
        bark_texture: Texture::solid([110, 90, 70, 255]),
        leaf_texture: Texture::solid([60, 140, 40, 255]),
        leaf_t_over_r: None,
    }
}

fn scene(positions: &[[f32; 2]], sun_irradiance: f32) -> Scene {
    Scene {
        species: vec![SpeciesDef {
            name: "crown".into(),
            procedural: None,
            mesh: Some("unused.obj".into()),
            gltf: None,
        }],
        instances: positions
            .iter()
            .map(|p| InstanceDef {
                species: "crown".into(),
                position: [p[0], p[1], 0.0],
                rotation_deg: 0.0,
                scale: 1.0,
            })
            .collect(),
        sun: crate::scene::Sun {
            irradiance: [sun_irradiance; 3],
            ..Default::default()
        },
        sky: Default::default(),
        ground: Default::default(),
        camera: Camera {
            position: [0.0, -20.0, 2.0],
            look_at: [0.0, 0.0, 2.0],
            vertical_fov_deg: 60.0,
            width: 8,
            height: 8,
        },
        render: Default::default(),
        lighting: LightingSettings {
            lattice_size: 16,
            scene_lattice_size: 32,
            ..LightingSettings::default()
        },
        sequence: None,
    }
}

fn solve(scene: &Scene) -> SceneLight {
    SceneLight::solve(
        scene,
        &[crown()],
        &scene.lighting,
        &SceneLights::from_scene(scene),
    )
    .unwrap()
    .0
}

#[test]
fn open_ground_far_from_the_trees_sees_the_whole_sky_and_the_ground_reflects_it() {
    // Two crowns 60 m apart: at the midpoint, 28 m from either, they hide well under 1 % of the
    // sky. Sky only (no sun), so the exact answers are πL down and a_g·πL up.
    let s = scene(&[[0.0, 0.0], [60.0, 0.0]], 0.0);
    let light = solve(&s);
    let l = Vec3::from(s.sky.radiance);
    let a = Vec3::from(s.ground.albedo);
    let p = Vec3::new(30.0, 0.0, 0.0);
    assert!(light.covers_xy(p));
    let down = light.irradiance(p, Vec3::Z);
    let up = light.irradiance(p, -Vec3::Z);
    for c in 0..3 {
        let open = PI * l[c];
        assert!(
            (down[c] / open - 1.0).abs() < 0.02,
            "channel {c}: irradiance on the ground {} against the open sky's {open}",
            down[c]
        );
        assert!(
            (up[c] / (a[c] * open) - 1.0).abs() < 0.03,
            "channel {c}: irradiance from the ground {} against a_g·πL = {}",
            up[c],
            a[c] * open
        );
    }
    // A vertical surface sees half the sky: πL/2 from the sky alone.
    let side = light.irradiance(p + Vec3::new(0.0, 0.0, 2.0), Vec3::X);
    assert!(side.x > 0.45 * PI * l.x, "side face {side}");
}

#[test]
fn the_direct_sun_is_not_counted_in_the_scene_field() {
    // No sky, a black ground, two crowns far apart: on the open ground between them nothing but
    // the direct beam arrives from above, and the direct beam is ray-traced, not stored.
    let mut s = scene(&[[0.0, 0.0], [60.0, 0.0]], 3.0);
    s.sky.radiance = [0.0; 3];
    s.ground.albedo = [0.0; 3];
    let light = solve(&s);
    let down = light.irradiance(Vec3::new(30.0, 0.0, 0.0), Vec3::Z);
    let e = s.sun.irradiance[0];
    assert!(
        down.max_element() < 0.01 * e,
        "open ground's stored irradiance {down} with a sun of {e}"
    );
    // The crowns still scatter the sun: their neighbourhood holds light.
    let near = light.fluence(Vec3::new(0.0, 0.0, 2.0));
    assert!(
        near.max_element() > 0.0,
        "scattered sun under a crown {near}"
    );
}

#[test]
fn a_closed_canopy_shades_the_ground_and_the_trees_beneath_and_within_it() {
    // 7 × 7 crowns 4 m apart: a roof of four leaf layers, 28 m across. The medium takes leaves
    // as randomly oriented (projection 0.5), so each layer passes part of the light that opaque
    // horizontal cards would stop, and green light scatters through best.
    let grid: Vec<[f32; 2]> = (0..49)
        .map(|i| [4.0 * (i % 7) as f32 - 12.0, 4.0 * (i / 7) as f32 - 12.0])
        .collect();
    let s = scene(&grid, 3.0);
    let light = solve(&s);
    let l = Vec3::from(s.sky.radiance);
    let under = light.irradiance(Vec3::new(0.0, 0.0, 0.0), Vec3::Z);
    for c in 0..3 {
        assert!(
            under[c] < 0.5 * PI * l[c],
            "channel {c}: ground under the canopy receives {} of the open sky's {}",
            under[c],
            PI * l[c]
        );
    }
    // The middle tree's light is darkened by its neighbours, compared with it standing alone.
    let alone = light.alone()[0].as_ref().unwrap().instance(0.0);
    let inside = Vec3::new(0.0, 1.0, 4.5);
    let ratio = light.ratio(inside, Vec3::from(alone.sample(inside)));
    assert!(
        ratio.max_element() < 0.8,
        "ratio {ratio} inside the middle crown of a closed canopy"
    );
}

#[test]
fn a_tree_standing_alone_keeps_its_own_light() {
    let s = scene(&[[0.0, 0.0]], 3.0);
    let light = solve(&s);
    let alone = light.alone()[0].as_ref().unwrap().instance(0.0);
    for p in [
        Vec3::new(0.0, 0.0, 4.5),
        Vec3::new(1.5, 0.5, 6.0),
        Vec3::new(-1.5, 1.0, 3.5),
        Vec3::new(0.0, 0.0, 1.5),
    ] {
        let ratio = light.ratio(p, Vec3::from(alone.sample(p)));
        for c in 0..3 {
            assert!(
                (ratio[c] - 1.0).abs() < 0.15,
                "ratio {ratio} at {p}: a lone tree's scene field should match its alone field"
            );
        }
    }
}

#[test]
fn the_scene_solve_is_deterministic() {
    let s = scene(&[[0.0, 0.0], [3.0, 1.0]], 3.0);
    assert_eq!(solve(&s).node_values(), solve(&s).node_values());
}

#[test]
fn a_scene_lattice_beyond_the_site_limit_is_refused_naming_the_setting() {
    // A 10 km tall, 1 m wide scene: its margins make it 10 km across, and 512 nodes across give
    // about 512 × 512 × 513 sites.
    let e = SceneFrame::covering(Vec3::ZERO, Vec3::new(1.0, 1.0, 10_000.0), 512, 0.0)
        .expect_err("too many sites")
        .to_string();
    assert!(
        e.contains("scene_lattice_size") && e.contains("exceeds"),
        "{e}"
    );
    let e = SceneFrame::covering(Vec3::ONE, Vec3::ZERO, 32, 0.0)
        .expect_err("not a box")
        .to_string();
    assert!(e.contains("not a box"), "{e}");
}

#[test]
fn a_scene_lattice_size_outside_its_range_is_refused_naming_the_field() {
    for n in [0, 15, 513] {
        let e = LightingSettings {
            scene_lattice_size: n,
            ..LightingSettings::default()
        }
        .validate()
        .expect_err("out of range");
        assert_eq!(e.field, "scene_lattice_size", "{e}");
    }
}

#[test]
fn the_scene_settings_do_not_change_a_species_key() {
    let s = scene(&[[0.0, 0.0]], 3.0);
    let lights = SceneLights::from_scene(&s);
    let key =
        |settings: &LightingSettings| crate::lb::species::species_key(&crown(), settings, &lights);
    let other = LightingSettings {
        scene_solve: false,
        scene_lattice_size: 200,
        ..s.lighting.clone()
    };
    assert_eq!(key(&s.lighting), key(&other));
    let finer = LightingSettings {
        lattice_size: 20,
        ..s.lighting.clone()
    };
    assert_ne!(key(&s.lighting), key(&finer));
}
