//! The small version of `sylva bench fidelity` (issue 11 item 4): the beech demo's forest patch
//! at an eighth of the demo camera's resolution, lit by the lattice-Boltzmann model with and
//! without the scene-level solve, against the path-traced reference.
//!
//! Tolerances. The reference is noisy at the sample count a test can afford, so the test first
//! measures that noise: two references with different seeds, compared with each other per class,
//! give the median block error that noise alone makes (`noise`). Each bound below is the error
//! the full-size bench measures for the class (BENCHMARKS.md, "Lighting fidelity") plus a margin
//! for the lower resolution, plus twice the measured noise.

use sylva_core::fidelity::{classify, compare, ClassError, Comparison, SurfaceClass};
use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
use sylva_core::render::{render_frame, PreparedScene};
use sylva_core::scene::{Integrator, Scene};
use sylva_core::species::SpeciesModel;

fn errors(
    classes: &[SurfaceClass],
    scene: &Scene,
    test: &[[f32; 3]],
    reference: &[[f32; 3]],
) -> Vec<ClassError> {
    compare(
        classes,
        scene.camera.width,
        scene.camera.height,
        test,
        reference,
        Comparison::default(),
    )
}

fn median(report: &[ClassError], class: SurfaceClass) -> f64 {
    report
        .iter()
        .find(|e| e.class == class)
        .map(|e| e.median_rel)
        .unwrap_or_else(|| panic!("no {} blocks", class.name()))
}

#[test]
fn the_scene_solve_brings_the_forest_patch_close_to_the_path_traced_reference() {
    let scene = sylva_core::demo::beech_patch(8);
    let models: Vec<SpeciesModel> = scene
        .species
        .iter()
        .map(|d| sylva_core::species::load(d).expect("demo species"))
        .collect();
    let reference = |seed: u64| {
        let mut s = scene.clone();
        s.render.integrator = Integrator::Path;
        s.render.samples_per_pixel = 16;
        s.render.seed = seed;
        let ps = PreparedScene::from_models(&s, models.clone()).expect("prepares");
        (render_frame(&ps, 32, |_| {}), ps)
    };
    let (ref_a, ps_ref) = reference(1);
    let (ref_b, _) = reference(2);
    let classes = classify(&ps_ref);

    // The species are solved once and attached to both LB variants (the scene solve's settings
    // are not part of a species' key).
    let lights = SceneLights::from_scene(&scene);
    let solved: Vec<LbSpeciesLight> = models
        .iter()
        .map(|m| {
            LbSpeciesLight::solve(m, &scene.lighting, &lights, &mut |_| {})
                .expect("species solve")
                .0
        })
        .collect();
    let lb = |scene_solve: bool| {
        let mut s = scene.clone();
        s.render.samples_per_pixel = 4;
        s.lighting.scene_solve = scene_solve;
        let mut ps = PreparedScene::from_models(&s, models.clone()).expect("prepares");
        ps.attach_lb(solved.clone()).expect("attaches");
        assert_eq!(ps.scene_light.is_some(), scene_solve);
        render_frame(&ps, 32, |_| {})
    };
    let with_scene = errors(&classes, &scene, &lb(true).combined, &ref_a.combined);
    let per_tree = errors(&classes, &scene, &lb(false).combined, &ref_a.combined);
    let noise = errors(&classes, &scene, &ref_b.combined, &ref_a.combined);

    // (class, full-size bench error with the scene solve, margin for the lower resolution).
    let bounds = [
        (SurfaceClass::Leaf, 0.28, 0.07),
        (SurfaceClass::Trunk, 0.19, 0.08),
        (SurfaceClass::GroundUnderCanopy, 0.09, 0.05),
        (SurfaceClass::OpenGround, 0.04, 0.05),
    ];
    for (class, bench, margin) in bounds {
        let (got, before, n) = (
            median(&with_scene, class),
            median(&per_tree, class),
            median(&noise, class),
        );
        eprintln!(
            "{}: median block error {:.1} % with the scene solve, {:.1} % per tree, reference \
             noise {:.1} %",
            class.name(),
            100.0 * got,
            100.0 * before,
            100.0 * n
        );
        let bound = bench + margin + 2.0 * n;
        assert!(
            got <= bound,
            "{}: median block error {got:.3} above {bound:.3}",
            class.name()
        );
        assert!(
            got < before,
            "{}: the scene solve ({got:.3}) is no better than per-tree light ({before:.3})",
            class.name()
        );
    }
}
