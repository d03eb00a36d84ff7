//! `sylva scene species --gltf` as a user runs it: a model exported by `sylva scene export` is
//! described (materials as bark or leaf with alpha mode, texture size and triangles; size after
//! the z-up conversion; leaf alpha coverage; leaf optics), and a file sylva cannot read fails
//! naming the file and the problem.

mod support;

use support::{run as sylva, s as path, text};

#[test]
fn scene_species_gltf_describes_an_exported_tree() {
    let dir = tempfile::tempdir().expect("temp dir");
    // A 6 m stick: one bark triangle and one leaf triangle, crown 2 m wide.
    std::fs::write(
        dir.path().join("stick.obj"),
        "v -1 0 0\nv 1 0 0\nv 0 0 6\nv 0 -1 0\nv 0 1 0\nf 1 2 3\nusemtl leaf\nf 4 5 3\n",
    )
    .expect("write obj");
    let scene = dir.path().join("stick.toml");
    std::fs::write(
        &scene,
        "[[species]]\nname = \"stick\"\nmesh = \"stick.obj\"\n\n[[instances]]\n\
         species = \"stick\"\nposition = [0.0, 0.0, 0.0]\n\n[camera]\n\
         position = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n",
    )
    .expect("write scene");
    let glb = dir.path().join("stick.glb");
    let out = sylva(&["scene", "export", path(&scene), "-o", path(&glb)]);
    assert!(out.status.success(), "{}", text(&out.stderr));

    let out = sylva(&["scene", "species", "--gltf", path(&glb)]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    assert!(
        stdout.contains("2 triangles (1 bark, 1 leaf), 2 materials"),
        "{stdout}"
    );
    let leaf_line = stdout
        .lines()
        .find(|l| l.starts_with("\"stick_leaf\""))
        .unwrap_or_else(|| panic!("no leaf material line: {stdout}"));
    assert!(
        leaf_line.contains(" leaf ") && leaf_line.contains("MASK 0.50"),
        "{leaf_line}"
    );
    assert!(
        leaf_line.trim_end().ends_with(" 1"),
        "one triangle: {leaf_line}"
    );
    let bark_line = stdout
        .lines()
        .find(|l| l.starts_with("\"stick_bark\""))
        .unwrap_or_else(|| panic!("no bark material line: {stdout}"));
    assert!(
        bark_line.contains(" bark ") && bark_line.contains("OPAQUE"),
        "{bark_line}"
    );
    assert!(
        stdout.contains("height 6.00 m, crown width 2.00 m"),
        "the export's y-up file reads back z-up: {stdout}"
    );
    assert!(
        stdout.contains("leaf alpha coverage (solid texels): \"stick_leaf\" "),
        "{stdout}"
    );
    assert!(stdout.contains("default optics"), "{stdout}");

    let broken = dir.path().join("empty.gltf");
    std::fs::write(&broken, "{\"asset\": {\"version\": \"2.0\"}}").expect("write gltf");
    let out = sylva(&["scene", "species", "--gltf", path(&broken)]);
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("empty.gltf") && stderr.contains("no scene"),
        "{stderr}"
    );
}
