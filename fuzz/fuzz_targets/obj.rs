//! Fuzz target: the Wavefront OBJ reader (`parse_obj`).
//! It runs the checks the stable property tests run too (`sylva_core::hostile::check_obj`): a
//! broken promise is a panic, as is a panic in the reader.

#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Err(violation) = sylva_core::hostile::check_obj(data) {
        panic!("{violation}");
    }
});
