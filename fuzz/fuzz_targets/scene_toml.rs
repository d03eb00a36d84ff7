//! Fuzz target: the scene TOML parser and validator (`Scene::from_toml_str`).
//! It runs the checks the stable property tests run too (`sylva_core::hostile::check_scene_toml`): a
//! broken promise is a panic, as is a panic in the reader.

#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Err(violation) = sylva_core::hostile::check_scene_toml(data) {
        panic!("{violation}");
    }
});
