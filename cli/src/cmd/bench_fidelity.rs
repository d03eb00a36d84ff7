//! `sylva bench fidelity`: the lattice-Boltzmann model (and the seed's local-plus-ambient model)
//! against the path-traced reference, on a patch of the beech demo and on one tree alone. Prints,
//! per surface class (leaves, trunks, ground under the canopy, open ground), the median and 90th
//! percentile relative error of 8×8-block mean radiance, the median block ratio, the ratio of
//! totals, and the wall time of each render (lighting solves included). Optionally writes the
//! three pictures of each scene side by side.
//!
//! The patch: the beech demo's trees whose trunks stand in |x| ≤ 25 m, −85 m ≤ y ≤ −30 m (the
//! part of the stand the demo camera looks into), seen by the demo camera at a quarter of its
//! resolution by default. The single tree: an American beech seen from 25 m.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use clap::Args;
use sylva_core::fidelity::{classify, compare, ClassError, Comparison, SurfaceClass};
use sylva_core::lb::settings::LightingModel;
use sylva_core::output::Framebuffer;
use sylva_core::render::{render_frame, PreparedScene};
use sylva_core::scene::{Camera, InstanceDef, Integrator, Scene};
use sylva_core::species::SpeciesModel;

/// Arguments of `sylva bench fidelity`.
#[derive(Args)]
pub struct FidelityBenchArgs {
    /// Samples per pixel of the path-traced reference.
    #[arg(long, default_value_t = 64)]
    pub reference_spp: u32,
    /// Samples per pixel of the LB and ambient renders.
    #[arg(long, default_value_t = 4)]
    pub spp: u32,
    /// Divide the demo camera's 896×448 by this.
    #[arg(long, default_value_t = 4)]
    pub downscale: u32,
    /// Lattice nodes per axis of the species solves (default: the demo's).
    #[arg(long)]
    pub lattice_size: Option<u32>,
    /// Nodes of the scene lattice along the scene's longer side (default: the scene's,
    /// `lighting.scene_lattice_size`).
    #[arg(long)]
    pub scene_lattice_size: Option<u32>,
    /// Write `<case>_{lb,reference,ambient}.png` and a side-by-side `<case>.png` here.
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// Which cases to run, comma-separated: `forest_patch`, `single_tree` (the default pair)
    /// and `demo` (the whole beech demo at the same downscale).
    #[arg(long, value_delimiter = ',', default_values_t = [String::from("forest_patch"), String::from("single_tree")])]
    pub cases: Vec<String>,
    /// Keep each reference frame here (`<case>_reference_<digest>.npy`, named by a digest of
    /// the scene and its sample count) and reuse it when the same reference is asked for again.
    #[arg(long)]
    pub reference_cache: Option<PathBuf>,
}

/// One American beech at the origin, seen from 25 m.
pub fn single_beech(downscale: u32) -> Scene {
    let mut scene = sylva_core::demo::beech();
    scene.species.retain(|s| s.name == "american_beech");
    scene.instances = vec![InstanceDef {
        species: "american_beech".into(),
        position: [0.0, 0.0, 0.0],
        rotation_deg: 0.0,
        scale: 1.0,
    }];
    let d = downscale.max(1);
    scene.camera = Camera {
        position: [0.0, -25.0, 4.0],
        look_at: [0.0, 0.0, 7.0],
        vertical_fov_deg: 50.0,
        width: (640 / d).max(8),
        height: (480 / d).max(8),
    };
    scene
}

/// One render of a case: its frame and wall time (preparation after geometry, i.e. lighting
/// solves, plus tracing).
struct Run {
    frame: Framebuffer,
    wall_s: f64,
}

fn run_with(scene: &Scene, models: &[SpeciesModel]) -> anyhow::Result<(PreparedScene, Run)> {
    let started = Instant::now();
    let mut ps = PreparedScene::from_models(scene, models.to_vec())?;
    ps.light_species(None, &|_, _| {})?;
    let frame = render_frame(&ps, 32, |_| {});
    let wall_s = started.elapsed().as_secs_f64();
    Ok((ps, Run { frame, wall_s }))
}

/// The path-traced reference of a case: rendered, or read from `--reference-cache` when a frame
/// of the same scene and sample count is there (its wall time is then NaN).
fn reference_run(
    case: &str,
    scene: &Scene,
    models: &[SpeciesModel],
    args: &FidelityBenchArgs,
) -> anyhow::Result<Run> {
    use sha2::Digest as _;
    let Some(dir) = &args.reference_cache else {
        return Ok(run_with(scene, models)?.1);
    };
    // Named by what the path tracer reads: not the lattice sizes nor the scene solve.
    let mut named = scene.clone();
    let defaults = sylva_core::lb::settings::LightingSettings::default();
    named.lighting.lattice_size = defaults.lattice_size;
    named.lighting.scene_solve = defaults.scene_solve;
    named.lighting.scene_lattice_size = defaults.scene_lattice_size;
    let digest = sha2::Sha256::digest(serde_json::to_vec(&named)?);
    let path = dir.join(format!(
        "{case}_reference_{}.npy",
        hex::encode(&digest[..8])
    ));
    let (w, h) = (scene.camera.width, scene.camera.height);
    if let Ok(cached) = sylva_core::npy::read_file(&path) {
        if cached.shape == [h as usize, w as usize, 3] {
            let mut frame = Framebuffer::new(w, h);
            for (px, v) in frame.combined.iter_mut().zip(cached.data.chunks_exact(3)) {
                *px = [v[0] as f32, v[1] as f32, v[2] as f32];
            }
            return Ok(Run {
                frame,
                wall_s: f64::NAN,
            });
        }
    }
    let run = run_with(scene, models)?.1;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let flat: Vec<f32> = run.frame.combined.iter().flatten().copied().collect();
    sylva_core::npy::write_file_f32(&path, &[h as usize, w as usize, 3], &flat)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(run)
}

/// Runs the benchmark.
pub fn run(args: FidelityBenchArgs) -> anyhow::Result<()> {
    println!(
        "sylva bench fidelity: reference = path tracer at {} spp; LB and ambient at {} spp; \
         {} threads",
        args.reference_spp,
        args.spp,
        rayon::current_num_threads()
    );
    for case in &args.cases {
        let scene = match case.as_str() {
            "forest_patch" => sylva_core::demo::beech_patch(args.downscale),
            "single_tree" => single_beech(args.downscale),
            "demo" => {
                let mut scene = sylva_core::demo::beech();
                let d = args.downscale.max(1);
                scene.camera.width = (scene.camera.width / d).max(8);
                scene.camera.height = (scene.camera.height / d).max(8);
                scene
            }
            other => anyhow::bail!(
                "unknown case {other:?}: the cases are forest_patch, single_tree and demo"
            ),
        };
        run_case(case, scene, &args)?;
    }
    Ok(())
}

fn run_case(case: &str, mut scene: Scene, args: &FidelityBenchArgs) -> anyhow::Result<()> {
    if let Some(n) = args.lattice_size {
        scene.lighting.lattice_size = n;
    }
    if let Some(n) = args.scene_lattice_size {
        scene.lighting.scene_lattice_size = n;
    }
    let t0 = Instant::now();
    let models = scene
        .species
        .iter()
        .map(sylva_core::species::load)
        .collect::<Result<Vec<_>, _>>()?;
    let geometry_s = t0.elapsed().as_secs_f64();

    let variant = |model: LightingModel, integrator: Integrator, spp: u32| {
        let mut s = scene.clone();
        s.lighting.model = model;
        s.render.integrator = integrator;
        s.render.samples_per_pixel = spp;
        s
    };
    let reference_scene = variant(LightingModel::Ambient, Integrator::Path, args.reference_spp);
    let ps_ref = PreparedScene::from_models(&reference_scene, models.clone())?;
    let reference = reference_run(case, &reference_scene, &models, args)?;
    let (_, lb) = run_with(
        &variant(LightingModel::Lb, Integrator::Shade, args.spp),
        &models,
    )?;
    let mut per_tree_scene = variant(LightingModel::Lb, Integrator::Shade, args.spp);
    per_tree_scene.lighting.scene_solve = false;
    let (_, per_tree) = run_with(&per_tree_scene, &models)?;
    let (_, ambient) = run_with(
        &variant(LightingModel::Ambient, Integrator::Shade, args.spp),
        &models,
    )?;
    let classes = classify(&ps_ref);
    let (w, h) = (scene.camera.width, scene.camera.height);
    println!(
        "\n{case}: {} trees of {} species, {w}×{h} px, lattice {}³, scene lattice {} across \
         (species generated in {geometry_s:.1} s)",
        scene.instances.len(),
        scene.species.len(),
        scene.lighting.lattice_size,
        scene.lighting.scene_lattice_size
    );
    println!(
        "  wall time: reference {}, LB {:.1} s (solves included), LB per tree {:.1} s, ambient \
         {:.1} s",
        if reference.wall_s.is_nan() {
            "(cached)".to_string()
        } else {
            format!("{:.1} s", reference.wall_s)
        },
        lb.wall_s,
        per_tree.wall_s,
        ambient.wall_s
    );
    for (label, run) in [
        ("LB", &lb),
        ("LB per tree (no scene solve)", &per_tree),
        ("ambient", &ambient),
    ] {
        let report = compare(
            &classes,
            w,
            h,
            &run.frame.combined,
            &reference.frame.combined,
            Comparison::default(),
        );
        println!("  {label} vs reference, per class (8×8 blocks of ≥ 16 px of the class):");
        println!(
            "    {:<20} {:>7} {:>6} {:>10} {:>10} {:>12} {:>12}",
            "class", "pixels", "blocks", "median err", "p90 err", "median ratio", "total ratio"
        );
        for e in report.iter().filter(|e| e.class != SurfaceClass::Sky) {
            print_row(e);
        }
    }
    if let Some(dir) = &args.images {
        write_images(
            dir,
            case,
            &scene,
            [&lb.frame, &reference.frame, &ambient.frame],
        )?;
    }
    Ok(())
}

fn print_row(e: &ClassError) {
    println!(
        "    {:<20} {:>7} {:>6} {:>9.1}% {:>9.1}% {:>12.3} {:>12.3}",
        e.class.name(),
        e.pixels,
        e.blocks,
        100.0 * e.median_rel,
        100.0 * e.p90_rel,
        e.median_ratio,
        e.total_ratio
    );
}

/// Writes each frame tone-mapped, and the three side by side (LB, reference, ambient).
fn write_images(
    dir: &std::path::Path,
    case: &str,
    scene: &Scene,
    frames: [&Framebuffer; 3],
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (w, h) = (scene.camera.width as usize, scene.camera.height as usize);
    let (ev, mapper) = (scene.render.exposure_ev, scene.render.tone_mapper);
    let mut side = Framebuffer::new(3 * w as u32, h as u32);
    for (k, (frame, name)) in frames
        .iter()
        .zip(["lb", "reference", "ambient"])
        .enumerate()
    {
        let png = frame.encode_png(ev, mapper)?;
        let path = dir.join(format!("{case}_{name}.png"));
        std::fs::write(&path, png).with_context(|| format!("writing {}", path.display()))?;
        for y in 0..h {
            let at = y * 3 * w + k * w;
            side.combined[at..at + w].copy_from_slice(&frame.combined[y * w..(y + 1) * w]);
        }
    }
    let png = side.encode_png(ev, mapper)?;
    let path = dir.join(format!("{case}.png"));
    std::fs::write(&path, png).with_context(|| format!("writing {}", path.display()))?;
    println!("  pictures in {}", dir.display());
    Ok(())
}
