//! `sylva bench lb`: figures for the LB section of `BENCHMARKS.md` (never pass/fail): lattice
//! updates per second (MLUPS) of the isotropic and the anisotropic collision at several lattice
//! sizes, and steps and wall time to steady state per species at 128³ with all three channels.

use std::time::Instant;

use clap::Args;
use sylva_core::lb::optics::ScatterParams;
use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::solver::{ChannelOptics, Dims, Medium, Solver, SolverConfig, Sources};
use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
use sylva_core::lb::{boundary, SunForm};

/// Arguments of `sylva bench lb`.
#[derive(Args)]
pub struct LbBenchArgs {
    /// Lattice sizes for the MLUPS figures.
    #[arg(long, value_delimiter = ',', default_values_t = [64u32, 128])]
    pub sizes: Vec<u32>,
    /// Steps per MLUPS measurement.
    #[arg(long, default_value_t = 20)]
    pub steps: u32,
    /// Species presets to solve to steady state (default: the five beech-forest species).
    #[arg(long, value_delimiter = ',')]
    pub species: Vec<String>,
    /// Lattice size of the species solves.
    #[arg(long, default_value_t = 128)]
    pub species_lattice: u32,
    /// Sun form of the species solves.
    #[arg(long, default_value = "nearest")]
    pub sun_form: String,
    /// Skip the MLUPS figures.
    #[arg(long)]
    pub no_mlups: bool,
    /// Skip the species solves.
    #[arg(long)]
    pub no_species: bool,
    /// Solve only one RGB lattice per species (the sky), not the whole sun basis.
    #[arg(long)]
    pub sky_only: bool,
}

/// Runs the LB benchmarks and prints their figures.
pub fn run_lb_bench(args: LbBenchArgs) -> anyhow::Result<()> {
    println!("threads: {}", rayon::current_num_threads());
    convergence_budget();
    if !args.no_mlups {
        for &n in &args.sizes {
            for (label, g, fill) in [
                ("empty (streaming only)", 0.0, 0.0),
                ("isotropic g=0", 0.0, 1.0),
                ("anisotropic g=0.5", 0.5, 1.0),
            ] {
                let mlups = mlups(n as usize, g, fill, args.steps)?;
                println!(
                    "MLUPS {n}^3 {label}: {mlups:.1} (f32, sink, {} steps)",
                    args.steps
                );
            }
        }
    }
    if args.no_species {
        return Ok(());
    }
    let scene = sylva_core::demo::beech();
    let lights = SceneLights::from_scene(&scene);
    let sun_form = match args.sun_form.as_str() {
        "nearest" => SunForm::Nearest,
        "split" => SunForm::Split,
        other => anyhow::bail!("--sun-form {other:?}: use nearest or split"),
    };
    let settings = LightingSettings {
        lattice_size: args.species_lattice,
        sun_form,
        ..LightingSettings::default()
    };
    let defs: Vec<_> = if args.species.is_empty() {
        scene.species.clone()
    } else {
        args.species
            .iter()
            .map(|name| sylva_core::scene::SpeciesDef {
                name: name.clone(),
                procedural: Some(sylva_core::scene::ProceduralRecipe {
                    preset: name.clone(),
                    seed: 1,
                }),
                mesh: None,
                gltf: None,
            })
            .collect()
    };
    let mut all_s = 0.0;
    let mut sky_s = 0.0;
    let mut cpu_total_s = 0.0;
    for def in &defs {
        let model = sylva_core::species::load(def)
            .map_err(|e| anyhow::anyhow!("species {}: {e}", def.name))?;
        let start = Instant::now();
        let cpu_before = super::bench_dispatch::process_cpu_s();
        let (_, stats) = if args.sky_only {
            LbSpeciesLight::solve_sky_only(&model, &settings, &lights)
        } else {
            LbSpeciesLight::solve(&model, &settings, &lights, &mut |_| {})
        }
        .map_err(|e| anyhow::anyhow!("species {}: {e}", def.name))?;
        let wall = start.elapsed().as_secs_f64();
        let cpu_s = super::bench_dispatch::process_cpu_s()
            .zip(cpu_before)
            .map(|(after, before)| after - before);
        all_s += wall;
        cpu_total_s += cpu_s.unwrap_or(0.0);
        let sky: Vec<_> = stats.solves.iter().filter(|s| s.source == "sky").collect();
        let sky_wall: f64 = sky.iter().map(|s| s.wall_s).sum();
        sky_s += sky_wall + stats.voxelize_s;
        let steps: Vec<String> = stats
            .solves
            .iter()
            .map(|s| format!("{}:{}+{}", s.source, s.report.sweeps, s.report.steps))
            .collect();
        println!(
            "species {} ({} triangles) {}^3: voxelise {:.3} s; one RGB lattice (sky) {:.2} s, sweeps {:?} + steps {:?}; full basis ({} RGB lattices) {:.2} s, CPU {:.2} s; sweeps+steps {}; all converged {}",
            def.name,
            model.mesh.triangle_count(),
            args.species_lattice,
            stats.voxelize_s,
            sky_wall,
            sky.iter().map(|s| s.report.sweeps).collect::<Vec<_>>(),
            sky.iter().map(|s| s.report.steps).collect::<Vec<_>>(),
            stats.solves.len() / 3,
            wall,
            cpu_s.unwrap_or(f64::NAN),
            steps.join(" "),
            stats.solves.iter().all(|s| s.report.converged)
        );
    }
    println!(
        "all species: one RGB lattice each {sky_s:.2} s; full sun basis {all_s:.2} s (CPU {cpu_total_s:.2} s)"
    );
    if let Some(peak) = super::bench::peak_rss_bytes() {
        println!("peak RSS: {:.0} MiB", peak as f64 / (1024.0 * 1024.0));
    }
    Ok(())
}

/// lb-model §10 T17, the convergence budget: steps of a 64-site slab (periodic 1 × 1 × 64, f64)
/// until the relative change of φ per step is below 1e-10.
fn convergence_budget() {
    use sylva_core::lb::AbsorptionMode;
    for (label, mode, sigma_a, sigma_s) in [
        ("sink (0.3, 0.7, g=0)", AbsorptionMode::Sink, 0.3, 0.7),
        ("sink (0, 1, g=0)", AbsorptionMode::Sink, 0.0, 1.0),
        (
            "reemit sigma_t=1 (0.3, 0.7, g=0)",
            AbsorptionMode::Reemit,
            0.3,
            0.7,
        ),
    ] {
        let dims = Dims {
            nx: 1,
            ny: 1,
            nz: 64,
        };
        let mut sources = Sources::default();
        sources.inflow[5] = 1.0;
        let config = SolverConfig {
            mode,
            periodic: [true, true, false],
            max_steps: 200_000,
            tolerance: 1e-10,
            energy_tolerance: 1e-8,
            check_interval: 1,
            warm_start: false,
            ..SolverConfig::default()
        };
        let params = ScatterParams {
            sigma_a,
            sigma_s,
            g: 0.0,
        };
        let start = Instant::now();
        match Solver::<f64>::new(
            &Medium::uniform(dims, 1.0),
            &ChannelOptics::single(params),
            &sources,
            &config,
        ) {
            Ok(mut solver) => {
                let r = solver.run();
                println!(
                    "T17 slab 64 {label}: {} steps to 1e-10 per step (converged {}), {:.3} s",
                    r.steps,
                    r.converged,
                    start.elapsed().as_secs_f64()
                );
            }
            Err(e) => println!("T17 slab 64 {label}: {e}"),
        }
    }
}

/// Million lattice updates per second of `steps` steps on an n³ lattice.
fn mlups(n: usize, g: f64, fill: f32, steps: u32) -> anyhow::Result<f64> {
    let dims = Dims::cube(n);
    let mut medium = Medium::empty(dims);
    for (i, d) in medium.green.iter_mut().enumerate() {
        *d = fill * ((i * 2_654_435_761) % 1000) as f32 / 1000.0;
    }
    let params = ScatterParams {
        sigma_a: 0.3,
        sigma_s: 0.7,
        g,
    };
    let sources = Sources {
        inflow: boundary::sky_inflow(1.0, boundary::SkyMode::Sphere),
        ..Sources::default()
    };
    let config = SolverConfig {
        warm_start: false,
        ..SolverConfig::default()
    };
    let mut solver =
        Solver::<f32>::new(&medium, &ChannelOptics::single(params), &sources, &config)?;
    solver.step();
    let start = Instant::now();
    solver.advance(steps);
    Ok(dims.sites() as f64 * f64::from(steps) / start.elapsed().as_secs_f64() / 1e6)
}
