//! Golden image: a small render of three procedural trees compared with a committed PNG.
//!
//! Tolerance: mean absolute difference at most 1/255 per channel and at most 1% of the channel
//! values differing by more than 8/255, which allows floating-point differences between
//! compilers and CPUs but catches any change to geometry, sampling, shading or tone mapping.
//!
//! To regenerate after an intended change, run
//! `SYLVA_UPDATE_GOLDEN=1 cargo test -p sylva-core --test golden` and commit
//! `shared/tests/golden/three_trees.png` after looking at it.

use std::path::Path;

use sylva_core::render::{render_frame, PreparedScene};
use sylva_core::scene::Scene;

#[test]
fn three_tree_render_matches_the_golden_image() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden");
    let scene = Scene::load(&dir.join("three_trees.toml")).expect("golden scene is valid");
    let ps = PreparedScene::prepare(&scene).expect("prepares");
    let fb = render_frame(&ps, scene.render.tile_size, |_| {});
    let pixels = fb.to_srgb8(scene.render.exposure_ev, scene.render.tone_mapper);
    let golden_path = dir.join("three_trees.png");
    if std::env::var_os("SYLVA_UPDATE_GOLDEN").is_some() {
        let png = fb
            .encode_png(scene.render.exposure_ev, scene.render.tone_mapper)
            .expect("encodes");
        std::fs::write(&golden_path, png).expect("writes the golden image");
        return;
    }
    let golden = image::open(&golden_path)
        .expect("golden image exists; see the module docs to regenerate")
        .to_rgb8();
    assert_eq!(golden.dimensions(), (fb.width, fb.height));
    let golden = golden.into_raw();
    let diffs: Vec<u32> = pixels
        .iter()
        .zip(&golden)
        .map(|(&a, &b)| a.abs_diff(b) as u32)
        .collect();
    let mean = diffs.iter().sum::<u32>() as f64 / diffs.len() as f64;
    let large = diffs.iter().filter(|&&d| d > 8).count() as f64 / diffs.len() as f64;
    assert!(
        mean <= 1.0,
        "mean absolute difference {mean:.3}/255 exceeds 1/255"
    );
    assert!(
        large <= 0.01,
        "{:.2}% of channels differ by more than 8/255",
        large * 100.0
    );
    // The image is a forest, not a blank frame: sky, ground and foliage colours all occur.
    let greenish = pixels
        .chunks(3)
        .filter(|p| p[1] > p[0] && p[1] > p[2])
        .count();
    assert!(greenish > 50, "only {greenish} green pixels");
}
