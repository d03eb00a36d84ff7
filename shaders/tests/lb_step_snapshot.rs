//! The generated LB step for one variant, checked in as
//! `shaders/tests/snapshots/lb_step_hg_leaves_bark_bounce_back_2_buffers.wgsl`, so that a reader
//! can see the kernel that runs and a change to the generator shows up in review as a change to
//! that file. The variant: leaves with a general Henyey–Greenstein kernel (`Dense`), bark that
//! bounces back, and the 19 direction planes over 2 buffers (10 + 9 planes).
//!
//! After an intended change to `sylva_shaders::lb::step`, regenerate the snapshot with
//! `SYLVA_UPDATE_SNAPSHOTS=1 cargo test -p sylva-shaders --test lb_step_snapshot` and commit it.

use std::path::Path;

use sylva_core::lb::optics::ScatterKernel;
use sylva_shaders::lb::{step_source, PlaneSplit, StepVariant};

const SNAPSHOT: &str = "tests/snapshots/lb_step_hg_leaves_bark_bounce_back_2_buffers.wgsl";

fn variant() -> StepVariant {
    StepVariant {
        split: PlaneSplit {
            planes_per_buffer: 10,
        },
        green: ScatterKernel::Dense,
        brown: Some(ScatterKernel::BounceBack),
    }
}

#[test]
fn generated_lb_step_equals_the_checked_in_snapshot_and_validates() {
    let variant = variant();
    assert_eq!(variant.split.buffer_count(), 2);
    let source = step_source(variant);
    let module = naga::front::wgsl::parse_str(&source)
        .unwrap_or_else(|e| panic!("snapshot variant: {}", e.emit_to_string(&source)));
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("snapshot variant: {}", e.emit_to_string(&source)));

    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(SNAPSHOT);
    if std::env::var("SYLVA_UPDATE_SNAPSHOTS").as_deref() == Ok("1") {
        std::fs::write(&path, &source).expect("writes the snapshot");
        return;
    }
    let checked_in = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; see this test's module docs to generate it",
            path.display()
        )
    });
    if checked_in != source {
        let line = checked_in
            .lines()
            .zip(source.lines())
            .position(|(a, b)| a != b)
            .unwrap_or_else(|| checked_in.lines().count().min(source.lines().count()));
        panic!(
            "{SNAPSHOT} differs from the generated step from line {} on (checked in: {} bytes, \
             generated: {} bytes); if the change is intended, regenerate it as the module docs \
             say",
            line + 1,
            checked_in.len(),
            source.len()
        );
    }
}
