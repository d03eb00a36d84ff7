//! Tests of building stands: scaling, rotations, the species map and its errors.

use super::planting::{parse_mix, plant, PlantingRequest, Polygon};
use super::*;

/// A species map whose models' sizes are stated, so nothing is generated.
const SPECIES: &str = "\
[species.beech]
procedural = { preset = \"american_beech\", seed = 3 }
height_m = 20.0
crown_diameter_m = 10.0

[species.\"Betula pendula\"]
procedural = { preset = \"paper_birch\" }
height_m = 16.0
crown_diameter_m = 4.0
";

const TREES: &str = "\
species,x,y,height,crown_diameter,rotation
beech,0,0,10,,
Betula pendula,5,2,24,6,30
beech,-4,7,30,20,
";

fn stand(trees: &str, settings: &StandSettings) -> Result<Stand, StandError> {
    let inventory = Inventory::parse(trees)?;
    let map = SpeciesMap::parse(SPECIES)?;
    build_scene(&inventory, &map, settings, None)
}

#[test]
fn each_instance_is_scaled_from_its_height_to_the_models() {
    let s = stand(TREES, &StandSettings::default()).expect("valid stand");
    let scene = &s.scene;
    let names: Vec<&str> = scene.species.iter().map(|d| d.name.as_str()).collect();
    assert_eq!(
        names,
        ["beech", "Betula pendula"],
        "species in order of first use"
    );
    assert_eq!(
        scene.species[0].procedural,
        Some(ProceduralRecipe {
            preset: "american_beech".into(),
            seed: 3
        })
    );
    let scales: Vec<f32> = scene.instances.iter().map(|i| i.scale).collect();
    assert_eq!(scales, [0.5, 1.5, 1.5]);
    assert_eq!(scene.instances[1].position, [5.0, 2.0, 0.0]);
    assert_eq!(
        scene.instances[1].rotation_deg, 30.0,
        "a given rotation is kept"
    );
    assert_eq!(s.model_sizes["beech"].height_m, 20.0);
    // The written scene is valid and reads back to the same scene.
    let again = Scene::from_toml_str(&scene.to_toml_string()).expect("written scene is valid");
    assert_eq!(&again, scene);
}

#[test]
fn crown_and_mean_fits_use_the_crown_diameter_where_given() {
    let crown = stand(
        TREES,
        &StandSettings {
            fit: ScaleFit::Crown,
            ..Default::default()
        },
    )
    .expect("valid");
    let scales: Vec<f32> = crown.scene.instances.iter().map(|i| i.scale).collect();
    // Row 1 has no crown: its height decides; rows 2 and 3: 6/4 and 20/10.
    assert_eq!(scales, [0.5, 1.5, 2.0]);
    let mean = stand(
        TREES,
        &StandSettings {
            fit: ScaleFit::Mean,
            ..Default::default()
        },
    )
    .expect("valid");
    let scales: Vec<f32> = mean.scene.instances.iter().map(|i| i.scale).collect();
    assert_eq!(scales[0], 0.5);
    assert!(
        (scales[2] - (1.5f32 * 2.0).sqrt()).abs() < 1e-6,
        "{scales:?}"
    );
}

#[test]
fn missing_rotations_are_seeded_random_angles_the_same_on_every_run() {
    let a = stand(
        TREES,
        &StandSettings {
            seed: 7,
            ..Default::default()
        },
    )
    .expect("valid");
    let b = stand(
        TREES,
        &StandSettings {
            seed: 7,
            ..Default::default()
        },
    )
    .expect("valid");
    let c = stand(
        TREES,
        &StandSettings {
            seed: 8,
            ..Default::default()
        },
    )
    .expect("valid");
    assert_eq!(a, b, "same seed, same scene");
    let rot =
        |s: &Stand| -> Vec<f32> { s.scene.instances.iter().map(|i| i.rotation_deg).collect() };
    assert_eq!(rot(&a)[0], random_rotation_deg(7, 0));
    assert_eq!(rot(&a)[2], random_rotation_deg(7, 2));
    assert_ne!(
        rot(&a)[0],
        rot(&c)[0],
        "another seed turns the trees otherwise"
    );
    assert_eq!(
        rot(&a)[1],
        rot(&c)[1],
        "a given rotation does not depend on the seed"
    );
    for r in rot(&a) {
        assert!((0.0..360.0).contains(&r), "{r}");
    }
    // Rotations are drawn per tree: spread over the circle, not one angle.
    let angles: Vec<f32> = (0..64).map(|i| random_rotation_deg(7, i)).collect();
    assert!(angles.iter().any(|&r| r < 90.0) && angles.iter().any(|&r| r > 270.0));
}

#[test]
fn an_unknown_species_names_its_line_and_column() {
    let e = stand(
        "id,species,x,y,height\n1,beech,0,0,10\n2,Quercus rubra,3,3,12\n",
        &StandSettings::default(),
    )
    .expect_err("unknown species");
    assert_eq!(e.line, Some(3));
    let message = e.to_string();
    assert!(
        message.starts_with("line 3: column 2 (species): species \"Quercus rubra\" is neither in the species map (has Betula pendula, beech)"),
        "{message}"
    );
}

#[test]
fn a_preset_name_needs_no_species_map_entry() {
    let inventory = Inventory::parse("species,x,y,height\npaper_birch,0,0,8\n").expect("csv");
    let map = SpeciesMap::default();
    let def = map.species_def("paper_birch").expect("a preset");
    assert_eq!(def.procedural.expect("procedural").preset, "paper_birch");
    assert!(map.species_def("birch").is_none());
    // Building it measures the generated model; skip that here and check the error path of
    // an empty inventory instead, which must not need a model.
    let empty = Inventory {
        trees: Vec::new(),
        ..inventory
    };
    let e = build_scene(&empty, &map, &StandSettings::default(), None).expect_err("no trees");
    assert!(e.to_string().contains("no trees"), "{e}");
}

#[test]
fn far_coordinates_ask_for_an_origin_and_the_origin_fixes_them() {
    let utm = "species,x,y,height\nbeech,691000.5,5334000.25,20\nbeech,691010,5334012,20\n";
    let e = stand(utm, &StandSettings::default()).expect_err("UTM coordinates");
    let message = e.to_string();
    assert!(
        message.starts_with("line 2: column 2 (x): x = 691000.5 m is 691 km"),
        "{message}"
    );
    assert!(message.contains("--origin-m"), "{message}");
    let s = stand(
        utm,
        &StandSettings {
            origin_m: [691_000.0, 5_334_000.0],
            ..Default::default()
        },
    )
    .expect("with an origin");
    assert_eq!(s.scene.instances[0].position, [0.5, 0.25, 0.0]);
    assert_eq!(s.scene.instances[1].position, [10.0, 12.0, 0.0]);
}

#[test]
fn a_template_gives_camera_sun_and_settings_but_not_trees() {
    let mut template = crate::demo::pine();
    template.camera.width = 64;
    template.camera.height = 32;
    template.sun.elevation_deg = 25.0;
    let inventory = Inventory::parse(TREES).expect("csv");
    let map = SpeciesMap::parse(SPECIES).expect("map");
    let s =
        build_scene(&inventory, &map, &StandSettings::default(), Some(&template)).expect("valid");
    assert_eq!(s.scene.camera, template.camera);
    assert_eq!(s.scene.sun, template.sun);
    assert_eq!(s.scene.lighting, template.lighting);
    assert_eq!(s.scene.instances.len(), 3);
    assert_eq!(s.scene.species.len(), 2);
}

#[test]
fn the_framing_camera_sees_the_stand_from_the_south() {
    let s = stand(TREES, &StandSettings::default()).expect("valid");
    let c = &s.scene.camera;
    assert!(c.position[1] < -4.0, "south of every tree: {c:?}");
    assert!(c.look_at[1] > c.position[1]);
    assert!((-4.0..=5.0).contains(&c.look_at[0]));
}

#[test]
fn species_map_errors_name_the_entry_and_its_line() {
    let both = "[species.beech]\nprocedural = { preset = \"american_beech\" }\nmesh = \"a.obj\"\n";
    let e = SpeciesMap::parse(both).expect_err("both");
    assert_eq!(e.line, Some(1));
    assert!(
        e.to_string().contains("species.\"beech\": give one of"),
        "{e}"
    );
    let unknown = "[species.a]\nprocedural = { preset = \"american_beech\" }\n\n[species.oak]\nprocedural = { preset = \"quercus\" }\n";
    let e = SpeciesMap::parse(unknown).expect_err("unknown preset");
    assert_eq!(e.line, Some(4));
    assert!(e.to_string().contains("unknown preset \"quercus\""), "{e}");
    let e = SpeciesMap::parse("[species.a]\nmesh = \"a.obj\"\nheight_m = -1.0\n")
        .expect_err("negative");
    assert!(
        e.to_string().contains("height_m must be greater than 0"),
        "{e}"
    );
    let e =
        SpeciesMap::parse("[species.a]\nmesh = \"a.obj\"\ncolour = 1\n").expect_err("unknown key");
    assert_eq!(e.line, Some(3));
    assert!(e.to_string().contains("colour"), "{e}");
    let e = SpeciesMap::parse("[species.a]\n").expect_err("no model");
    assert!(e.to_string().contains("give a model"), "{e}");
}

#[test]
fn mesh_species_are_measured_and_resolved_beside_the_species_map() {
    let dir = tempdir();
    // A 6 m tall, 2 m wide triangle.
    std::fs::write(
        dir.join("stick.obj"),
        "v -1 0 0\nv 1 0 0\nv 0 0 6\nf 1 2 3\n",
    )
    .expect("obj");
    std::fs::write(
        dir.join("species.toml"),
        "[species.stick]\nmesh = \"stick.obj\"\n",
    )
    .expect("map");
    std::fs::write(
        dir.join("trees.csv"),
        "species,x,y,height\nstick,0,0,3\nstick,2,2,12\n",
    )
    .expect("csv");
    let map = SpeciesMap::load(&dir.join("species.toml")).expect("map");
    let inventory = Inventory::load(&dir.join("trees.csv")).expect("csv");
    let s = build_scene(&inventory, &map, &StandSettings::default(), None).expect("valid");
    assert_eq!(
        s.model_sizes["stick"],
        ModelSize {
            height_m: 6.0,
            crown_diameter_m: 2.0
        }
    );
    assert_eq!(s.scene.species[0].mesh, Some(dir.join("stick.obj")));
    let scales: Vec<f32> = s.scene.instances.iter().map(|i| i.scale).collect();
    assert_eq!(scales, [0.5, 2.0]);
    // A missing mesh names the species map's entry.
    std::fs::write(
        dir.join("species.toml"),
        "[species.stick]\nmesh = \"gone.obj\"\n",
    )
    .expect("map");
    let map = SpeciesMap::load(&dir.join("species.toml")).expect("map");
    let e = build_scene(&inventory, &map, &StandSettings::default(), None).expect_err("no mesh");
    let message = e.to_string();
    assert!(
        message.contains("species.toml:1:") && message.contains("gone.obj"),
        "{message}"
    );
    std::fs::remove_dir_all(&dir).expect("clean up");
}

#[test]
fn a_planted_stand_builds_a_valid_scene() {
    let polygon = Polygon::parse("0,0 60,0 60,40 0,40").expect("polygon");
    let mix = parse_mix("beech=0.6,Betula pendula=0.4").expect("mix");
    let trees = plant(&PlantingRequest {
        polygon: &polygon,
        count: 30,
        mix: &mix,
        min_spacing_m: 4.0,
        height_m: Some((15.0, 25.0)),
        seed: 7,
    })
    .expect("30 fit");
    let inventory = Inventory {
        file: None,
        trees,
        columns: None,
        ignored_columns: Vec::new(),
    };
    let map = SpeciesMap::parse(SPECIES).expect("map");
    let s = build_scene(&inventory, &map, &StandSettings::default(), None).expect("valid");
    assert_eq!(s.scene.instances.len(), 30);
    for (i, t) in s.scene.instances.iter().zip(&inventory.trees) {
        let model = s.model_sizes[&t.species].height_m;
        let height = t.height_m.expect("drawn");
        assert!((i.scale * model - height as f32).abs() < 1e-3);
    }
    // Written as CSV and read back, the stand builds the same scene.
    let csv = inventory::inventory_csv(&inventory.trees, |name| {
        f64::from(s.model_sizes[name].height_m)
    });
    let again = stand(&csv, &StandSettings::default()).expect("csv stand");
    assert_eq!(again.scene.instances.len(), 30);
    for (a, b) in again.scene.instances.iter().zip(&s.scene.instances) {
        assert_eq!(
            (a.species.as_str(), a.position),
            (b.species.as_str(), b.position)
        );
        assert!((a.scale - b.scale).abs() < 1e-6 && a.rotation_deg == b.rotation_deg);
    }
}

fn tempdir() -> PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join(format!(
        "sylva-stand-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

#[test]
fn a_gltf_entry_in_the_species_map_becomes_a_gltf_species_and_cannot_be_combined() {
    let map = SpeciesMap::parse("[species.oak]\ngltf = \"oak.glb\"\n").expect("valid map");
    let def = map.species_def("oak").expect("an entry");
    assert_eq!(def.gltf, Some(PathBuf::from("oak.glb")));
    assert_eq!((def.mesh, def.procedural), (None, None));
    let e = SpeciesMap::parse("[species.oak]\nmesh = \"oak.obj\"\ngltf = \"oak.glb\"\n")
        .expect_err("two sources");
    assert!(e.to_string().contains("not `mesh` and `gltf`"), "{e}");
}
