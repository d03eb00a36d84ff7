//! The built-in demo scenes, written out by `sylva scene demo` and rendered by `sylva render`
//! when no scene is given:
//!
//! - `beech`: the seed's beech forest (Geist and Steele 2008): 962 trees of five species
//!   (red maple 12, Ohio buckeye 285, paper birch 291, southern catalpa 206, American beech 168),
//!   273,376,528 instanced triangles, seen from inside the stand at 896×448 px.
//! - `pine`: a stand of 300 eastern white pines, seen from a clearing 20 m outside its edge.
//!
//! Trees are placed by dart throwing (a Poisson-disc pattern: no two trunks closer than a
//! minimum distance) on the ground plane, with a clearing around the camera, a random rotation
//! about z and a scale in 0.85–1.15, all from a fixed seed, so the scenes never change.

use glam::Vec2;

use crate::scene::{
    Camera, Ground, InstanceDef, ProceduralRecipe, RenderSettings, Scene, Sky, SpeciesDef, Sun,
};
use crate::species::rng::SplitMix64;

/// Names of the demo scenes.
pub fn names() -> &'static [&'static str] {
    &["beech", "pine"]
}

/// The demo scene called `name`, if there is one.
pub fn by_name(name: &str) -> Option<Scene> {
    match name {
        "beech" => Some(beech()),
        "pine" => Some(pine()),
        _ => None,
    }
}

/// The seed's beech forest: 962 trees on a 200 m × 200 m stand.
pub fn beech() -> Scene {
    let counts = [
        ("red_maple", 12),
        ("ohio_buckeye", 285),
        ("paper_birch", 291),
        ("southern_catalpa", 206),
        ("american_beech", 168),
    ];
    let camera = Camera {
        position: [0.0, -92.0, 1.8],
        look_at: [0.0, -40.0, 7.0],
        vertical_fov_deg: 50.0,
        width: 896,
        height: 448,
    };
    let stand = Stand {
        half_extent_m: 100.0,
        min_spacing_m: 3.0,
        clearing_radius_m: 6.0,
        seed: 0xBEEC,
    };
    let mut scene = forest(
        &counts,
        &stand,
        camera,
        Sun {
            elevation_deg: 42.0,
            azimuth_deg: 235.0,
            ..Sun::default()
        },
    );
    scene.render.exposure_ev = BEECH_EXPOSURE_EV;
    scene
}

/// The part of the beech demo that the fidelity comparison renders (`sylva bench fidelity`,
/// `shared/tests/forest_fidelity.rs`): the trees whose trunks stand in |x| ≤ 25 m,
/// −85 m ≤ y ≤ −30 m (where the demo camera looks into the stand) and only their species, seen by
/// the demo camera at 1/`downscale` of its resolution (at least 8 px a side).
pub fn beech_patch(downscale: u32) -> Scene {
    let mut scene = beech();
    scene.instances.retain(|i| {
        let [x, y, _] = i.position;
        x.abs() <= 25.0 && (-85.0..=-30.0).contains(&y)
    });
    let used: std::collections::BTreeSet<String> =
        scene.instances.iter().map(|i| i.species.clone()).collect();
    scene.species.retain(|s| used.contains(&s.name));
    let d = downscale.max(1);
    scene.camera.width = (scene.camera.width / d).max(8);
    scene.camera.height = (scene.camera.height / d).max(8);
    scene
}

/// The beech demo's exposure, in stops. The camera stands inside a closed stand, where the
/// path-traced reference receives roughly an eighth of the light of open ground
/// (`sylva bench fidelity --cases demo`, BENCHMARKS.md), so the frame is exposed two stops up.
pub const BEECH_EXPOSURE_EV: f32 = 2.0;

/// A white pine stand: 300 trees on a 180 m × 180 m stand.
pub fn pine() -> Scene {
    let camera = Camera {
        position: [0.0, -110.0, 1.8],
        look_at: [0.0, -50.0, 12.0],
        vertical_fov_deg: 50.0,
        width: 896,
        height: 448,
    };
    let stand = Stand {
        half_extent_m: 90.0,
        min_spacing_m: 4.0,
        clearing_radius_m: 7.0,
        seed: 0x9133,
    };
    forest(
        &[("eastern_white_pine", 300)],
        &stand,
        camera,
        Sun {
            elevation_deg: 38.0,
            azimuth_deg: 230.0,
            ..Sun::default()
        },
    )
}

/// Where the trees of a demo stand may go.
struct Stand {
    /// The stand is the square |x|, |y| <= this, metres.
    half_extent_m: f32,
    /// No two trunks closer than this, metres.
    min_spacing_m: f32,
    /// No trunk this close to the camera, metres.
    clearing_radius_m: f32,
    /// Seed of the layout.
    seed: u64,
}

fn forest(counts: &[(&str, usize)], stand: &Stand, camera: Camera, sun: Sun) -> Scene {
    let mut rng = SplitMix64::stream(stand.seed, 1);
    // One label per tree, shuffled (Fisher–Yates) so species mix across the stand.
    let mut labels: Vec<&str> = counts
        .iter()
        .flat_map(|&(name, n)| std::iter::repeat_n(name, n))
        .collect();
    for i in (1..labels.len()).rev() {
        let j = rng.below(i + 1);
        labels.swap(i, j);
    }
    let eye = Vec2::new(camera.position[0], camera.position[1]);
    let positions = poisson_disc(labels.len(), stand, eye, &mut rng);
    let instances = labels
        .iter()
        .zip(positions)
        .map(|(&species, p)| InstanceDef {
            species: species.to_string(),
            position: [round_to(p.x, 100.0), round_to(p.y, 100.0), 0.0],
            rotation_deg: round_to(rng.range(0.0, 360.0), 10.0),
            scale: round_to(rng.range(0.85, 1.15), 1000.0),
        })
        .collect();
    let species = counts
        .iter()
        .map(|&(name, _)| SpeciesDef {
            name: name.to_string(),
            procedural: Some(ProceduralRecipe {
                preset: name.to_string(),
                seed: 1,
            }),
            mesh: None,
            gltf: None,
        })
        .collect();
    Scene {
        species,
        instances,
        sun,
        sky: Sky::default(),
        ground: Ground::default(),
        camera,
        render: RenderSettings::default(),
        lighting: demo_lighting(),
        sequence: None,
    }
}

/// Lattice size of the demo scenes: 64³, the seed's "64³ would make LB sub-second", so that the
/// demo's first render (which solves every species) takes seconds rather than minutes on a
/// small machine. Scenes of their own default to the seed's 128³; `sylva render --lattice-size
/// 128` renders the demo that way.
pub const DEMO_LATTICE_SIZE: u32 = 64;

fn demo_lighting() -> crate::lb::settings::LightingSettings {
    crate::lb::settings::LightingSettings {
        lattice_size: DEMO_LATTICE_SIZE,
        ..Default::default()
    }
}

/// Dart throwing with a background grid: `count` points in the stand, none within
/// `min_spacing_m` of another or within the clearing around `eye`. Should the stand fill up
/// (it cannot at the demo densities), the spacing is relaxed by 10% and throwing goes on, so
/// the function always returns `count` points.
fn poisson_disc(count: usize, stand: &Stand, eye: Vec2, rng: &mut SplitMix64) -> Vec<Vec2> {
    let mut spacing_m = stand.min_spacing_m;
    let mut points: Vec<Vec2> = Vec::with_capacity(count);
    let cell_m = stand.min_spacing_m;
    let cells = ((2.0 * stand.half_extent_m / cell_m).ceil() as usize).max(1);
    let mut grid: Vec<Vec<usize>> = vec![Vec::new(); cells * cells];
    let cell_of = |p: Vec2| {
        let cx = (((p.x + stand.half_extent_m) / cell_m) as usize).min(cells - 1);
        let cy = (((p.y + stand.half_extent_m) / cell_m) as usize).min(cells - 1);
        (cx, cy)
    };
    let mut misses = 0;
    while points.len() < count {
        let p = Vec2::new(
            rng.range(-stand.half_extent_m, stand.half_extent_m),
            rng.range(-stand.half_extent_m, stand.half_extent_m),
        );
        let (cx, cy) = cell_of(p);
        let reach = (spacing_m / cell_m).ceil() as usize;
        let crowded = p.distance(eye) < stand.clearing_radius_m
            || (cy.saturating_sub(reach)..=(cy + reach).min(cells - 1)).any(|y| {
                (cx.saturating_sub(reach)..=(cx + reach).min(cells - 1)).any(|x| {
                    grid[y * cells + x]
                        .iter()
                        .any(|&i| points[i].distance(p) < spacing_m)
                })
            });
        if crowded {
            misses += 1;
            if misses > 100 * count {
                spacing_m *= 0.9;
                misses = 0;
            }
            continue;
        }
        grid[cy * cells + cx].push(points.len());
        points.push(p);
    }
    points
}

/// `value` rounded to `1 / per_unit` (dividing last, so 0.85 stays exactly the literal 0.85).
fn round_to(value: f32, per_unit: f32) -> f32 {
    (value * per_unit).round() / per_unit
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::species;

    fn count_of(scene: &Scene, name: &str) -> usize {
        scene.instances.iter().filter(|i| i.species == name).count()
    }

    #[test]
    fn beech_scene_has_the_seeds_962_trees_per_species() {
        let s = beech();
        s.validate().expect("the demo scene is valid");
        assert_eq!(s.instances.len(), 962);
        for (name, n) in [
            ("red_maple", 12),
            ("ohio_buckeye", 285),
            ("paper_birch", 291),
            ("southern_catalpa", 206),
            ("american_beech", 168),
        ] {
            assert_eq!(count_of(&s, name), n, "{name}");
        }
        assert_eq!((s.camera.width, s.camera.height), (896, 448));
        assert!((1.7..=3.0).contains(&s.camera.position[2]));
        assert!((35.0..=50.0).contains(&s.sun.elevation_deg));
    }

    #[test]
    fn beech_scene_instances_the_seeds_273_376_528_triangles() {
        let s = beech();
        let total: usize = s
            .species
            .iter()
            .map(|def| {
                let triangles = species::load(def)
                    .expect("preset species load")
                    .mesh
                    .triangle_count();
                triangles * count_of(&s, &def.name)
            })
            .sum();
        let seed_total = 273_376_528.0;
        let error = (total as f64 - seed_total).abs() / seed_total;
        assert!(error < 0.05, "{total} instanced triangles");
        // The presets meet the seed's per-species counts exactly, so the total is exact too.
        assert_eq!(total, 273_376_528);
    }

    #[test]
    fn demo_layouts_keep_trunks_apart_inside_the_stand_with_varied_pose() {
        for (scene, spacing_m, half_m) in [(beech(), 3.0, 100.0), (pine(), 4.0, 90.0)] {
            scene.validate().expect("valid");
            let eye = Vec2::new(scene.camera.position[0], scene.camera.position[1]);
            let points: Vec<Vec2> = scene
                .instances
                .iter()
                .map(|i| Vec2::new(i.position[0], i.position[1]))
                .collect();
            for (i, p) in points.iter().enumerate() {
                assert!(p.x.abs() <= half_m + 0.01 && p.y.abs() <= half_m + 0.01);
                assert!(p.distance(eye) > 5.0, "tree {i} stands on the camera");
                for q in &points[..i] {
                    // Rounding to centimetres may bring two trunks 1.5 cm closer.
                    assert!(
                        p.distance(*q) >= spacing_m - 0.015,
                        "trees {p} and {q} too close"
                    );
                }
            }
            for inst in &scene.instances {
                assert!((0.85..=1.15).contains(&inst.scale));
                assert!((0.0..=360.0).contains(&inst.rotation_deg));
            }
            let first = scene.instances[0].rotation_deg;
            assert!(scene
                .instances
                .iter()
                .any(|i| (i.rotation_deg - first).abs() > 10.0));
        }
    }

    #[test]
    fn pine_scene_is_a_stand_of_a_few_hundred_conifers() {
        let s = pine();
        s.validate().expect("valid");
        assert_eq!(s.species.len(), 1);
        assert_eq!(
            s.species[0].procedural.as_ref().map(|p| p.preset.as_str()),
            Some("eastern_white_pine")
        );
        assert!((200..=600).contains(&s.instances.len()));
    }

    #[test]
    fn demo_scenes_are_deterministic_and_found_by_name() {
        assert_eq!(beech(), beech());
        for name in names() {
            assert!(by_name(name).is_some(), "{name}");
        }
        assert!(by_name("oak").is_none());
    }

    #[test]
    fn demo_scenes_survive_a_toml_file_round_trip() {
        let dir = std::env::temp_dir().join(format!("sylva-demo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        for name in names() {
            let scene = by_name(name).expect("known demo");
            let path = dir.join(format!("{name}.toml"));
            std::fs::write(&path, scene.to_toml_string()).expect("write scene");
            let loaded = Scene::load(&path).expect("the written scene loads");
            assert_eq!(loaded, scene, "{name}");
        }
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
