//! A glTF species through the farm: a `.gltf` whose buffer and leaf image are external files is
//! submitted over gRPC, shipped as one asset with those files embedded, and rendered by a worker
//! that has only the blob, byte for byte as the local render of the same scene.

use std::path::Path;

use sylva_coordinator::client;
use sylva_coordinator::CoordinatorConfig;
use sylva_core::scene::Scene;
use sylva_tests::{reference_render, tiny_tree_scene, within, Farm};

/// Writes `dir/tree.gltf` with `tree.bin` and `leaf.png` beside it: sylva's export of the tiny
/// test tree (one instance at the origin), its binary chunk and leaf image moved out to files.
fn write_external_gltf(dir: &Path) {
    let obj_scene = Scene::load(&tiny_tree_scene(dir, 8, 8, 8, 1).expect("scene")).expect("loads");
    let model = sylva_core::species::load(&obj_scene.species[0]).expect("tiny tree loads");
    let mut one = obj_scene.clone();
    one.instances.truncate(1);
    one.instances[0].position = [0.0, 0.0, 0.0];
    one.instances[0].rotation_deg = 0.0;
    one.instances[0].scale = 1.0;
    let mut glb = Vec::new();
    sylva_core::gltf::write_glb(&one, &[model], &mut glb).expect("exports");
    let word =
        |at: usize| u32::from_le_bytes(glb[at..at + 4].try_into().expect("4 bytes")) as usize;
    let json_len = word(12);
    let mut json: serde_json::Value =
        serde_json::from_slice(&glb[20..20 + json_len]).expect("JSON chunk");
    let bin = &glb[20 + json_len + 8..];
    // The leaf image (the second; bark comes first) becomes a file; the rest stays in the .bin.
    let leaf_view = json["images"][1]["bufferView"].as_u64().expect("view") as usize;
    let view = &json["bufferViews"][leaf_view];
    let (at, len) = (
        view["byteOffset"].as_u64().expect("offset") as usize,
        view["byteLength"].as_u64().expect("length") as usize,
    );
    std::fs::write(dir.join("leaf.png"), &bin[at..at + len]).expect("png");
    json["images"][1] = serde_json::json!({ "uri": "leaf.png" });
    std::fs::write(dir.join("tree.bin"), bin).expect("bin");
    json["buffers"][0]["uri"] = serde_json::json!("tree.bin");
    std::fs::write(
        dir.join("tree.gltf"),
        serde_json::to_vec(&json).expect("JSON"),
    )
    .expect("gltf");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_gltf_species_with_external_files_renders_on_the_farm_as_locally() {
    let dir = tempfile::tempdir().expect("temp dir");
    write_external_gltf(dir.path());
    let scene_path = tiny_tree_scene(dir.path(), 48, 32, 16, 1).expect("scene");
    let text = std::fs::read_to_string(&scene_path).expect("scene text");
    let text = text.replace("mesh = \"tiny_tree.obj\"", "gltf = \"tree.gltf\"");
    assert!(text.contains("gltf = \"tree.gltf\""), "{text}");
    std::fs::write(&scene_path, text).expect("rewrite scene");
    // Remove the OBJ, so nothing can fall back to it.
    std::fs::remove_file(dir.path().join("tiny_tree.obj")).expect("remove obj");

    // The species ships as one asset, with its external files embedded.
    let blobs = client::read_scene_blobs(&scene_path).expect("blobs");
    assert_eq!(blobs.assets.len(), 1);
    assert_eq!(blobs.assets[0].0, "tree.gltf");
    assert_eq!(blobs.blobs.len(), 2, "scene and glTF");
    let shipped = String::from_utf8_lossy(&blobs.blobs[1].1).into_owned();
    assert!(!shipped.contains("tree.bin") && !shipped.contains("leaf.png"));
    assert!(shipped.contains("data:image/png;base64,"));

    let (ref_exr, ref_png) = reference_render(&scene_path).expect("local render");
    let mut farm = Farm::start(CoordinatorConfig::default())
        .await
        .expect("farm");
    farm.add_cpu_worker(1).await.expect("worker");
    let (status, exr, png) = within(farm.render(&scene_path)).await.expect("renders");
    assert_eq!(
        status
            .progress
            .as_ref()
            .map(|p| (p.tiles_done, p.tiles_total)),
        Some((6, 6)),
        "{}",
        status.error
    );
    assert!(
        exr == ref_exr,
        "the farm's EXR differs from the local render"
    );
    assert!(
        png == ref_png,
        "the farm's PNG differs from the local render"
    );
    farm.shutdown().await.expect("shutdown");
}
