//! `sylva scene from-inventory` and `sylva scene plant` as a user runs them: the binary writes a
//! scene from an inventory CSV (or a planted polygon), `sylva scene check` accepts it and
//! `sylva render` renders it; a bad row fails naming the CSV line and column; the same seed
//! plants the same stand; an impossible count says how many trees fit.

use std::path::Path;

mod support;

use support::{run as sylva, s as path, text};

/// A small stand's files: a 6 m tall OBJ "tree" and a species map with two names for it.
fn stand_files(dir: &Path) {
    std::fs::write(
        dir.join("stick.obj"),
        "v -1 0 0\nv 1 0 0\nv 0 0 6\nv 0 -1 0\nv 0 1 0\nf 1 2 3\nf 4 5 3\n",
    )
    .expect("write obj");
    std::fs::write(
        dir.join("species.toml"),
        "[species.stick]\nmesh = \"stick.obj\"\n\n[species.\"Twig tree\"]\nmesh = \"stick.obj\"\n",
    )
    .expect("write species map");
}

#[test]
fn from_inventory_writes_a_scene_that_checks_and_renders() {
    let dir = tempfile::tempdir().expect("scratch dir");
    stand_files(dir.path());
    let csv = dir.path().join("trees.csv");
    std::fs::write(
        &csv,
        "id,species,x_m,y_m,height_m,rotation_deg\n\
         1,stick,0,0,3,\n\
         2,Twig tree,4,1,9,45\n\
         3,stick,-3,5,6,\n",
    )
    .expect("write csv");
    let scene = dir.path().join("stand.toml");
    let species = dir.path().join("species.toml");
    let out = sylva(&[
        "scene",
        "from-inventory",
        path(&csv),
        "--species",
        path(&species),
        "--seed",
        "3",
        "-o",
        path(&scene),
    ]);
    let log = text(&out.stderr);
    assert!(out.status.success(), "from-inventory failed: {log}");
    assert!(log.contains("3 trees of 2 species"), "{log}");
    assert!(log.contains("ignoring column(s) id"), "{log}");
    let written = std::fs::read_to_string(&scene).expect("scene written");
    assert!(written.contains("mesh = \"stick.obj\""), "{written}");
    assert!(
        written.contains("scale = 1.5"),
        "9 m over the 6 m model: {written}"
    );

    let check = sylva(&["scene", "check", path(&scene)]);
    let stdout = text(&check.stdout);
    assert!(
        check.status.success(),
        "check failed: {}",
        text(&check.stderr)
    );
    assert!(stdout.contains("2 species, 3 instances"), "{stdout}");
    assert!(stdout.contains("sun: elevation 40.00°"), "{stdout}");

    let png = dir.path().join("stand.png");
    let render = sylva(&[
        "render",
        path(&scene),
        "-o",
        path(&png),
        "--ambient",
        "--width",
        "32",
        "--height",
        "16",
        "--workers",
        "1",
        "--no-lb-cache",
    ]);
    assert!(
        render.status.success(),
        "render failed: {}",
        text(&render.stderr)
    );
    let image = image::open(&png).expect("a PNG").to_rgb8();
    assert_eq!(image.dimensions(), (32, 16));
}

#[test]
fn from_inventory_names_the_line_and_column_of_a_bad_row() {
    let dir = tempfile::tempdir().expect("scratch dir");
    stand_files(dir.path());
    let species = dir.path().join("species.toml");
    let scene = dir.path().join("stand.toml");
    let cases = [
        (
            "species,x,y,height\nstick,0,0,3\nstick,1,1,-2\n",
            "trees.csv:3: column 4 (height): -2 m is not a height",
        ),
        (
            "species,x,y,height\nstick,NaN,0,3\n",
            "trees.csv:2: column 2 (x): NaN is not a finite number",
        ),
        (
            "species,x,y,height\nstick,0,0,3\noak,1,1,4\n",
            "trees.csv:3: column 1 (species): species \"oak\" is neither in",
        ),
        (
            "species,x,y,height\nstick,0,0\n",
            "trees.csv:2: 3 fields, but the header (line 1) has 4",
        ),
    ];
    for (csv, expected) in cases {
        let file = dir.path().join("trees.csv");
        std::fs::write(&file, csv).expect("write csv");
        let out = sylva(&[
            "scene",
            "from-inventory",
            path(&file),
            "--species",
            path(&species),
            "-o",
            path(&scene),
        ]);
        let log = text(&out.stderr);
        assert!(!out.status.success(), "accepted {csv:?}");
        assert!(log.contains(expected), "{csv:?}: {log}");
        assert!(!scene.exists(), "no scene is written for a bad inventory");
    }
}

#[test]
fn plant_is_seeded_round_trips_through_its_inventory_and_refuses_an_impossible_count() {
    let dir = tempfile::tempdir().expect("scratch dir");
    stand_files(dir.path());
    let species = dir.path().join("species.toml");
    let plant = |out: &Path, csv: Option<&Path>, count: &str| {
        let mut args = vec![
            "scene",
            "plant",
            "--polygon",
            "0,0 30,0 30,20 15,30 0,20",
            "--count",
            count,
            "--mix",
            "stick=0.75,Twig tree=0.25",
            "--min-spacing-m",
            "3",
            "--height-m",
            "2..4",
            "--seed",
            "7",
            "--species",
            path(&species),
            "-o",
            path(out),
        ];
        if let Some(csv) = csv {
            args.extend(["--inventory-out", path(csv)]);
        }
        sylva(&args)
    };
    let (a, b) = (dir.path().join("a.toml"), dir.path().join("b.toml"));
    let csv = dir.path().join("planted.csv");
    let first = plant(&a, Some(&csv), "20");
    assert!(
        first.status.success(),
        "plant failed: {}",
        text(&first.stderr)
    );
    assert!(text(&first.stderr).contains("20 trees of 2 species (Twig tree 5, stick 15)"));
    assert!(plant(&b, None, "20").status.success());
    let scene_a = std::fs::read_to_string(&a).expect("a written");
    assert_eq!(
        scene_a,
        std::fs::read_to_string(&b).expect("b written"),
        "same seed, same scene"
    );

    let check = sylva(&["scene", "check", path(&a)]);
    assert!(
        check.status.success(),
        "check failed: {}",
        text(&check.stderr)
    );
    assert!(text(&check.stdout).contains("20 instances"));

    // The planted inventory, read back with the same seed, builds the same scene.
    let c = dir.path().join("c.toml");
    let again = sylva(&[
        "scene",
        "from-inventory",
        path(&csv),
        "--species",
        path(&species),
        "--seed",
        "7",
        "-o",
        path(&c),
    ]);
    assert!(again.status.success(), "{}", text(&again.stderr));
    assert_eq!(std::fs::read_to_string(&c).expect("c written"), scene_a);

    let too_many = plant(&dir.path().join("d.toml"), None, "500");
    let log = text(&too_many.stderr);
    assert!(!too_many.status.success());
    assert!(log.contains("of 500 trees fit 3 m apart"), "{log}");
    assert!(log.contains("error: only "), "{log}");
}
