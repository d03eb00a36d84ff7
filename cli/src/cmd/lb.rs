//! `sylva lb`: solve lattice-Boltzmann lighting on its own, either on a density volume (`--density`,
//! for comparison with a volumetric path tracer) or on a species (`--species`), and optionally
//! write a picture of the field (`--visualize`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use sylva_core::lb::boundary::SkyMode;
use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
use sylva_core::lb::volume::{self, VolumeProblem};
use sylva_core::lb::{visualize, AbsorptionMode, Extinction, SunForm};

const CHANNEL_NAMES: [&str; 3] = ["R", "G", "B"];

const CONVENTIONS: &str = "\
Density-volume conventions (--density):
  * the medium fills the unit cube; d.npy is float32 or float64, shape (nx, ny, nz) with
    nx = ny = nz, indexed d[ix, iy, iz], values in [0, 1], sampled at cell centres; z is up;
  * extinction is sigma-t-max * d per unit of cube edge; --albedo is the single-scattering
    albedo per R,G,B channel; --g the Henyey-Greenstein asymmetry;
  * --sun-dir is the direction in which sunlight travels (0,0,-1 is the sun at the zenith);
    --sun-irradiance is measured on a plane normal to the beam; --sky is a uniform radiance
    from the whole sphere or the upper hemisphere;
  * output: the total scalar fluence phi = integral of L over directions (direct sun
    included, in the units of the irradiance) at the cell centres, float32, shape
    (nx, ny, nz, 3), plus <output>.json with iterations, residual, wall time and the energy
    balance (in, out, absorbed; power in irradiance x unit-face-area units).
  * mapping: each cell has the LB site density 1 - exp(-kappa/n) with sigma_t = 1,
    sigma_s = albedo (exact Beer-Lambert per axis step; per diagonal step too with the default
    per-direction extinction). See docs/lb.md.";

/// Arguments of `sylva lb`.
#[derive(Args)]
#[command(after_long_help = CONVENTIONS)]
pub struct LbArgs {
    /// Density volume (.npy, float32/float64, shape (n, n, n), values in [0, 1]).
    #[arg(long, conflicts_with = "species")]
    pub density: Option<PathBuf>,
    /// A species: a built-in preset name (e.g. american_beech), or a species name of --scene.
    #[arg(long)]
    pub species: Option<String>,
    /// Scene file for --species (lights and [lighting]); default: built-in defaults.
    #[arg(long, requires = "species")]
    pub scene: Option<PathBuf>,
    /// Seed of a procedural --species preset.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Lattice size N for --species (overrides the scene's lighting.lattice_size).
    #[arg(long)]
    pub lattice_size: Option<u32>,
    /// Extinction at d = 1 per unit of cube edge.
    #[arg(long, default_value_t = 1.0)]
    pub sigma_t_max: f64,
    /// Single-scattering albedo per channel, R,G,B.
    #[arg(long, value_delimiter = ',', default_values_t = [0.5, 0.5, 0.5])]
    pub albedo: Vec<f64>,
    /// Henyey–Greenstein asymmetry in [-1, 1].
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub g: f64,
    /// Direction in which sunlight travels, X,Y,Z (0,0,-1: sun at the zenith).
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 0.0, -1.0], allow_negative_numbers = true)]
    pub sun_dir: Vec<f64>,
    /// Sun irradiance on a plane normal to the beam.
    #[arg(long, default_value_t = 1.0)]
    pub sun_irradiance: f64,
    /// Uniform sky radiance.
    #[arg(long, default_value_t = 0.0)]
    pub sky: f64,
    /// Sky extent.
    #[arg(long, value_enum, default_value_t = SkyModeArg::Sphere)]
    pub sky_mode: SkyModeArg,
    /// Absorption mode.
    #[arg(long, value_enum, default_value_t = ModeArg::Sink)]
    pub mode: ModeArg,
    /// How the sun enters the lattice.
    #[arg(long, value_enum, default_value_t = SunFormArg::FirstCollision)]
    pub sun_form: SunFormArg,
    /// Extinction per step (faithful) or per unit length (default for volumes).
    #[arg(long, value_enum, default_value_t = ExtinctionArg::PerDirection)]
    pub extinction: ExtinctionArg,
    /// Step cap per channel.
    #[arg(long, default_value_t = 20_000)]
    pub max_steps: u32,
    /// Steady-state tolerance (relative change of phi per step).
    #[arg(long, default_value_t = 1e-6)]
    pub tolerance: f64,
    /// Output: phi.npy for --density, an LB blob for --species.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Write a PNG picture of the field (maximum projection along y and the central slice).
    #[arg(long)]
    pub visualize: Option<PathBuf>,
}

/// `--sky-mode`.
#[derive(Clone, Copy, ValueEnum)]
pub enum SkyModeArg {
    /// Whole sphere.
    Sphere,
    /// Upper hemisphere.
    Hemisphere,
}

/// `--mode`.
#[derive(Clone, Copy, ValueEnum)]
pub enum ModeArg {
    /// Absorbed light leaves (physical).
    Sink,
    /// Absorbed light is re-emitted isotropically (faithful to the seed).
    Reemit,
}

/// `--sun-form`.
#[derive(Clone, Copy, ValueEnum)]
pub enum SunFormArg {
    /// Whole beam on the nearest lattice direction.
    Nearest,
    /// Split over the lattice directions spanning the sun direction.
    Split,
    /// Exact uncollided beam, lattice carries scattered light.
    FirstCollision,
}

/// `--extinction`.
#[derive(Clone, Copy, ValueEnum)]
pub enum ExtinctionArg {
    /// Same probability per step on axes and diagonals.
    PerStep,
    /// Per unit length.
    PerDirection,
}

/// Runs `sylva lb`.
pub fn run(args: LbArgs) -> anyhow::Result<()> {
    match (&args.density, &args.species) {
        (Some(path), None) => run_density(&args, path.clone()),
        (None, Some(name)) => run_species(&args, name.clone()),
        _ => bail!("give --density FILE.npy or --species NAME"),
    }
}

fn run_density(args: &LbArgs, path: PathBuf) -> anyhow::Result<()> {
    let array = sylva_core::npy::read_file(&path)
        .with_context(|| format!("reading --density {}", path.display()))?;
    if array.shape.len() != 3 {
        bail!(
            "--density {}: rank {} array of shape {:?}; need rank 3 (nx, ny, nz)",
            path.display(),
            array.shape.len(),
            array.shape
        );
    }
    let (nx, ny, nz) = (array.shape[0], array.shape[1], array.shape[2]);
    if nx != ny || ny != nz || nx == 0 {
        bail!(
            "--density {}: shape {:?}; the lattice needs cubic cells, nx = ny = nz > 0",
            path.display(),
            array.shape
        );
    }
    let n = nx;
    if args.albedo.len() != 3 {
        bail!(
            "--albedo: give three comma-separated values R,G,B, got {:?}",
            args.albedo
        );
    }
    if args.sun_dir.len() != 3 {
        bail!(
            "--sun-dir: give three comma-separated values X,Y,Z, got {:?}",
            args.sun_dir
        );
    }
    if let Some(k) = array
        .data
        .iter()
        .position(|v| !v.is_finite() || !(0.0..=1.0).contains(v))
    {
        let (ix, iy, iz) = (k / (n * n), (k / n) % n, k % n);
        bail!(
            "--density {}: d[{ix}, {iy}, {iz}] = {} is not a number in [0, 1]",
            path.display(),
            array.data[k]
        );
    }
    // d[ix, iy, iz] in C order → lattice order ix + n(iy + n iz).
    let mut density = vec![0.0; n * n * n];
    for ix in 0..n {
        for iy in 0..n {
            for iz in 0..n {
                density[ix + n * (iy + n * iz)] = array.data[(ix * n + iy) * n + iz];
            }
        }
    }
    let problem = VolumeProblem {
        n,
        density,
        sigma_t_max: args.sigma_t_max,
        albedo: [args.albedo[0], args.albedo[1], args.albedo[2]],
        g: args.g,
        sun_dir: [args.sun_dir[0], args.sun_dir[1], args.sun_dir[2]],
        sun_irradiance: args.sun_irradiance,
        sky_radiance: args.sky,
        sky_mode: match args.sky_mode {
            SkyModeArg::Sphere => SkyMode::Sphere,
            SkyModeArg::Hemisphere => SkyMode::Hemisphere,
        },
        mode: match args.mode {
            ModeArg::Sink => AbsorptionMode::Sink,
            ModeArg::Reemit => AbsorptionMode::Reemit,
        },
        sun_form: match args.sun_form {
            SunFormArg::Nearest => SunForm::Nearest,
            SunFormArg::Split => SunForm::Split,
            SunFormArg::FirstCollision => SunForm::FirstCollision,
        },
        extinction: match args.extinction {
            ExtinctionArg::PerStep => Extinction::PerStep,
            ExtinctionArg::PerDirection => Extinction::PerDirection,
        },
        max_steps: args.max_steps,
        tolerance: args.tolerance,
    };
    problem.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    if args.output.is_none() && args.visualize.is_none() {
        bail!("give -o phi.npy and/or --visualize picture.png");
    }
    let solution = volume::solve_volume(&problem).map_err(|e| anyhow::anyhow!("{e}"))?;
    for (c, ch) in solution.channels.iter().enumerate() {
        eprintln!(
            "channel {}: {} steps, converged {}, change {:.2e}/step, energy residual {:.2e}, {:.2} s",
            ["R", "G", "B"][c],
            ch.report.steps,
            ch.report.converged,
            ch.report.relative_change,
            ch.energy.residual(),
            ch.wall_s
        );
    }
    if let Some(out) = &args.output {
        let mut data = vec![0.0f32; n * n * n * 3];
        for ix in 0..n {
            for iy in 0..n {
                for iz in 0..n {
                    for c in 0..3 {
                        data[((ix * n + iy) * n + iz) * 3 + c] =
                            solution.phi[c][ix + n * (iy + n * iz)] as f32;
                    }
                }
            }
        }
        sylva_core::npy::write_file_f32(out, &[n, n, n, 3], &data)?;
        let sidecar = serde_json::json!({
            "input": path.display().to_string(),
            "shape": [n, n, n, 3],
            "quantity": "scalar fluence phi = integral of L over directions, direct sun included",
            "lattice_spacing": 1.0 / n as f64,
            "sun_form": format!("{:?}", problem.sun_form),
            "extinction": format!("{:?}", problem.extinction),
            "mode": format!("{:?}", problem.mode),
            "wall_s": solution.wall_s,
            "sun_power_in": solution.sun_power_in,
            "sun_first_collision_power": solution.sun_first_collision_power,
            "channels": solution.channels.iter().enumerate().map(|(c, ch)| serde_json::json!({
                "channel": CHANNEL_NAMES[c],
                "iterations": ch.report.steps,
                "converged": ch.report.converged,
                "residual": ch.report.relative_change,
                "energy_residual": ch.energy.residual(),
                "wall_s": ch.wall_s,
                "energy": {
                    "in": ch.energy.inflow,
                    "out": ch.energy.outflow(),
                    "out_faces_xm_xp_ym_yp_zm_zp": ch.energy.outflow_faces,
                    "absorbed": ch.energy.absorbed,
                },
            })).collect::<Vec<_>>(),
        });
        let json_path = PathBuf::from(format!("{}.json", out.display()));
        std::fs::write(&json_path, serde_json::to_string_pretty(&sidecar)?)
            .with_context(|| format!("writing {}", json_path.display()))?;
        eprintln!("wrote {} and {}", out.display(), json_path.display());
    }
    if let Some(png) = &args.visualize {
        let img = visualize::projection_and_slice(n, (512 / n as u32).max(1), |x, y, z| {
            let i = x + n * (y + n * z);
            [
                solution.phi[0][i] as f32,
                solution.phi[1][i] as f32,
                solution.phi[2][i] as f32,
            ]
        });
        img.save(png)
            .with_context(|| format!("writing {}", png.display()))?;
        eprintln!("wrote {}", png.display());
    }
    Ok(())
}

fn run_species(args: &LbArgs, name: String) -> anyhow::Result<()> {
    use sylva_core::scene::{ProceduralRecipe, Scene, SpeciesDef};
    let (def, lights, mut settings) = match &args.scene {
        Some(path) => {
            let scene = Scene::load(path).context("invalid scene")?;
            let def = scene
                .species
                .iter()
                .find(|s| s.name == name)
                .cloned()
                .with_context(|| format!("scene {} has no species {name:?}", path.display()))?;
            (def, SceneLights::from_scene(&scene), scene.lighting.clone())
        }
        None => {
            let scene = sylva_core::demo::beech();
            let def = SpeciesDef {
                name: name.clone(),
                procedural: Some(ProceduralRecipe {
                    preset: name.clone(),
                    seed: args.seed,
                }),
                mesh: None,
                gltf: None,
            };
            (
                def,
                SceneLights::from_scene(&scene),
                LightingSettings::default(),
            )
        }
    };
    if let Some(n) = args.lattice_size {
        settings.lattice_size = n;
    }
    settings
        .validate()
        .map_err(|e| anyhow::anyhow!("lighting.{}: {}", e.field, e.message))?;
    let t0 = Instant::now();
    let model =
        sylva_core::species::load(&def).map_err(|e| anyhow::anyhow!("species {name:?}: {e}"))?;
    eprintln!(
        "species {name}: {} triangles, generated in {:.2} s",
        model.mesh.triangle_count(),
        t0.elapsed().as_secs_f64()
    );
    let mut bar: Option<crate::progress::Progress> = None;
    let (light, stats) = LbSpeciesLight::solve(&model, &settings, &lights, &mut |p| {
        bar.get_or_insert_with(|| {
            crate::progress::Progress::new(p.total as u64, "LB channel solves")
        })
        .set(p.done as u64);
    })
    .map_err(|e| anyhow::anyhow!("species {name:?}: {e}"))?;
    if let Some(bar) = &bar {
        bar.finish();
    }
    eprintln!("key {}", light.key());
    eprintln!(
        "voxelised in {:.3} s; {} channel solves in {:.2} s",
        stats.voxelize_s,
        stats.solves.len(),
        stats.total_s
    );
    for s in &stats.solves {
        eprintln!(
            "  {:<8} {}: {:>5} steps, converged {}, change {:.1e}/step, energy residual {:.1e}, {:.2} s",
            s.source,
            ["R", "G", "B"][s.channel],
            s.report.steps,
            s.report.converged,
            s.report.relative_change,
            s.report.energy.residual(),
            s.wall_s
        );
    }
    if let Some(out) = &args.output {
        std::fs::write(out, light.to_bytes())
            .with_context(|| format!("writing {}", out.display()))?;
        eprintln!("wrote {}", out.display());
    }
    if let Some(png) = &args.visualize {
        let frame = *light.frame();
        let n = frame.n as usize;
        let view = light.instance(0.0);
        let img = visualize::projection_and_slice(n, (512 / frame.n).max(1), |x, y, z| {
            view.sample(frame.node_position_m(x as u32, y as u32, z as u32))
        });
        img.save(png)
            .with_context(|| format!("writing {}", png.display()))?;
        eprintln!("wrote {}", png.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        lb: LbArgs,
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("sylva-lb-cli-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        dir.join(name)
    }

    fn run_with(density: &std::path::Path, extra: &[&str]) -> anyhow::Result<()> {
        let out = scratch("phi.npy");
        let mut argv = vec![
            "sylva-lb".to_string(),
            "--density".into(),
            density.display().to_string(),
        ];
        argv.extend(extra.iter().map(|s| s.to_string()));
        argv.extend(["-o".to_string(), out.display().to_string()]);
        run(Cli::try_parse_from(argv)?.lb)
    }

    fn cube(name: &str, n: usize, edit: impl Fn(&mut Vec<f32>)) -> PathBuf {
        let mut d = vec![0.25f32; n * n * n];
        edit(&mut d);
        let path = scratch(name);
        std::fs::write(&path, sylva_core::npy::write_f32(&[n, n, n], &d)).expect("write");
        path
    }

    #[test]
    fn density_solve_writes_phi_and_sidecar() {
        let d = cube("ok.npy", 6, |_| {});
        run_with(
            &d,
            &[
                "--sigma-t-max",
                "2",
                "--albedo",
                "0.9,0.5,0.1",
                "--g",
                "-0.3",
                "--sun-dir",
                "0.2,0.1,-1",
                "--sky",
                "0.1",
            ],
        )
        .expect("solves");
        let phi = sylva_core::npy::read_file(&scratch("phi.npy")).expect("phi.npy");
        assert_eq!(phi.shape, vec![6, 6, 6, 3]);
        assert!(phi.data.iter().all(|v| v.is_finite() && *v > 0.0));
        let json: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(scratch("phi.npy.json")).expect("sidecar"),
        )
        .expect("json");
        assert_eq!(json["channels"].as_array().map(Vec::len), Some(3));
        assert!(json["channels"][0]["iterations"]
            .as_u64()
            .is_some_and(|n| n > 0));
        assert!(json["channels"][0]["energy"]["in"]
            .as_f64()
            .is_some_and(|e| e > 0.0));
    }

    #[test]
    fn bad_density_inputs_give_clear_errors() {
        let rank2 = scratch("rank2.npy");
        std::fs::write(&rank2, sylva_core::npy::write_f32(&[4, 16], &[0.5; 64])).expect("write");
        let e = run_with(&rank2, &[]).expect_err("rank 2");
        assert!(e.to_string().contains("rank 2"), "{e}");
        let flat = scratch("flat.npy");
        std::fs::write(&flat, sylva_core::npy::write_f32(&[4, 4, 2], &[0.5; 32])).expect("write");
        assert!(run_with(&flat, &[])
            .expect_err("non-cubic")
            .to_string()
            .contains("nx = ny = nz"));
        let nan = cube("nan.npy", 4, |d| d[9] = f32::NAN);
        assert!(run_with(&nan, &[])
            .expect_err("NaN")
            .to_string()
            .contains("d[0, 2, 1] = NaN"));
        let big = cube("big.npy", 4, |d| d[1] = 1.5);
        assert!(run_with(&big, &[])
            .expect_err("> 1")
            .to_string()
            .contains("not a number in [0, 1]"));
        let ok = cube("fine.npy", 4, |_| {});
        let e = run_with(&ok, &["--sun-dir", "0,0,0"]).expect_err("zero sun");
        assert!(format!("{e:#}").contains("--sun-dir"), "{e:#}");
        let e = run_with(&ok, &["--albedo", "0.5,1.2,0.5"]).expect_err("albedo");
        assert!(format!("{e:#}").contains("--albedo"), "{e:#}");
        let mut int = std::fs::read(&ok).expect("read");
        let at = int.windows(3).position(|w| w == b"<f4").expect("descr");
        int[at + 1] = b'i';
        let bad_dtype = scratch("int.npy");
        std::fs::write(&bad_dtype, int).expect("write");
        let e = run_with(&bad_dtype, &[]).expect_err("dtype");
        assert!(format!("{e:#}").contains("unsupported dtype"), "{e:#}");
    }
}
