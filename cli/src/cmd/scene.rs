//! `sylva scene`: validate scene files, write the built-in demo scenes, build stands from a
//! tree inventory or by planting a polygon, export a scene's geometry as glTF, and list the
//! procedural species presets.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use sylva_core::scene::{ProceduralRecipe, Scene};
use sylva_core::stand::planting::{self, PlantingRequest, Polygon};
use sylva_core::stand::{self as stands, Inventory, ScaleFit, SpeciesMap, StandSettings};
use sylva_core::{demo, gltf, species};

/// Scene verbs.
#[derive(Subcommand)]
pub enum SceneCommand {
    /// Parse and validate a scene file; prints a summary or the first error with its line.
    Check {
        /// The scene file (TOML).
        scene: PathBuf,
    },
    /// Write a built-in demo scene as TOML, to edit or render.
    Demo {
        /// Which demo: `beech` (the seed's 962-tree beech forest) or `pine` (a white pine stand).
        #[arg(long, default_value = "beech")]
        preset: String,
        /// Output file; `-` for standard output.
        #[arg(short, long, default_value = "scene.toml")]
        output: PathBuf,
    },
    /// Export a scene's geometry as binary glTF 2.0 (.glb): each species mesh once, instances as
    /// nodes, z-up converted to glTF's y-up by a root node.
    Export {
        /// The scene file (TOML).
        scene: PathBuf,
        /// Output file (.glb).
        #[arg(short, long, default_value = "forest.glb")]
        output: PathBuf,
    },
    /// List the procedural species presets with their triangle counts and sizes, or, with
    /// `--gltf`, say what sylva reads from a glTF species file.
    Species {
        /// Seed to generate each preset with.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// A glTF 2.0 file (.glb or .gltf): print its materials (bark or leaf, alpha mode,
        /// texture size, triangles), the model's size after the z-up conversion, the leaf
        /// alpha coverage and the leaf optics used.
        #[arg(long, value_name = "FILE")]
        gltf: Option<PathBuf>,
    },
    /// Build a scene from a tree inventory: a CSV with a header row and one tree a row.
    ///
    /// Columns (by header name, any case): species, x, y, height (metres; also x_m, y_m,
    /// height_m), optionally crown_diameter (crown_diameter_m, crown_m) and rotation
    /// (rotation_deg, degrees); other columns are ignored. The delimiter (comma, semicolon or
    /// tab) is the header's. Each tree becomes an instance of its species' model, scaled from
    /// its height to the model's and turned by its rotation or, where the row has none, a
    /// seeded random angle. Errors name the CSV line and column.
    FromInventory(FromInventoryArgs),
    /// Plant trees of a species mix inside a polygon, no two closer than a minimum spacing
    /// (seeded dart throwing), and write the scene.
    ///
    /// Example: `sylva scene plant --polygon "0,0 80,0 80,60 0,60" --count 120
    /// --mix "american_beech=0.6,paper_birch=0.4" --min-spacing-m 4 --seed 7 -o stand.toml`.
    /// When the count does not fit, the error says how many did.
    Plant(PlantArgs),
}

/// Where a stand's models come from and how its scene is written; shared by `from-inventory`
/// and `plant`.
#[derive(Args)]
pub struct StandOutputArgs {
    /// The species map (TOML): one `[species.NAME]` table per inventory species name, with
    /// `procedural = { preset = "...", seed = N }` or `mesh = "tree.obj"`, optionally
    /// `height_m` and `crown_diameter_m` (else measured from the model). A name that is a
    /// preset (`sylva scene species`) needs no entry.
    #[arg(long)]
    species: Option<PathBuf>,
    /// A scene whose camera, sun, sky, ground, render and lighting settings the stand takes
    /// (its species and instances are dropped). Default: the scene defaults and a camera south
    /// of the stand looking north over it.
    #[arg(long)]
    template: Option<PathBuf>,
    /// Seed of the random rotations of trees without one.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// How a tree's size sets its scale: `height` (tree height over model height), `crown`
    /// (crown diameter over model crown width where given) or `mean` (geometric mean of both).
    #[arg(long, default_value = "height")]
    fit: ScaleFit,
    /// Output scene file (TOML); `-` for standard output.
    #[arg(short, long, default_value = "scene.toml")]
    output: PathBuf,
}

/// `sylva scene from-inventory`.
#[derive(Args)]
pub struct FromInventoryArgs {
    /// The inventory (CSV).
    inventory: PathBuf,
    /// The scene's origin in the inventory's coordinates, metres, `X,Y` (e.g. a corner of the
    /// stand in UTM): subtracted from every position. Trees farther than 100 km from it are
    /// refused, since single-precision positions would lose centimetres.
    #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
    origin_m: Option<[f64; 2]>,
    #[command(flatten)]
    out: StandOutputArgs,
}

/// `sylva scene plant`.
#[derive(Args)]
pub struct PlantArgs {
    /// The polygon to plant, metres: vertices `x,y` in order around it, separated by spaces
    /// (`"0,0 80,0 80,60 0,60"`).
    #[arg(long, allow_hyphen_values = true)]
    polygon: String,
    /// How many trees to plant.
    #[arg(long)]
    count: usize,
    /// Species and their fractions of the count, summing to 1: `beech=0.6,birch=0.4`.
    #[arg(long)]
    mix: String,
    /// No two trunks closer than this, metres.
    #[arg(long)]
    min_spacing_m: f64,
    /// Tree heights, metres: `18`, or `15..25` to draw each uniformly (seeded). Default: each
    /// model's own height.
    #[arg(long)]
    height_m: Option<String>,
    /// Also write the planted trees as an inventory CSV (which `from-inventory` reads).
    #[arg(long)]
    inventory_out: Option<PathBuf>,
    #[command(flatten)]
    out: StandOutputArgs,
}

/// Parses `X,Y` in metres.
fn parse_xy(text: &str) -> Result<[f64; 2], String> {
    let bad = || format!("expected X,Y in metres, got {text:?}");
    let (x, y) = text.split_once(',').ok_or_else(bad)?;
    let x: f64 = x.trim().parse().map_err(|_| bad())?;
    let y: f64 = y.trim().parse().map_err(|_| bad())?;
    if x.is_finite() && y.is_finite() {
        Ok([x, y])
    } else {
        Err(bad())
    }
}

/// Runs a scene verb.
pub fn run(command: SceneCommand) -> anyhow::Result<()> {
    match command {
        SceneCommand::Check { scene } => {
            let s = Scene::load(&scene).context("invalid scene")?;
            println!(
                "{}: {} species, {} instances, {}x{} px, {} spp",
                scene.display(),
                s.species.len(),
                s.instances.len(),
                s.camera.width,
                s.camera.height,
                s.render.samples_per_pixel
            );
            println!("sun: {}", s.sun.describe());
            if s.sun.clear_sky {
                let [sr, sg, sb] = s.sun_irradiance();
                let [kr, kg, kb] = s.sky_radiance();
                println!(
                    "clear sky: sun irradiance [{sr:.3}, {sg:.3}, {sb:.3}], sky radiance [{kr:.3}, {kg:.3}, {kb:.3}]"
                );
            }
            Ok(())
        }
        SceneCommand::Demo { preset, output } => write_demo(&preset, &output),
        SceneCommand::Export { scene, output } => export(&scene, &output),
        SceneCommand::Species {
            gltf: Some(file), ..
        } => describe_gltf(&file),
        SceneCommand::Species { seed, gltf: None } => list_species(seed),
        SceneCommand::FromInventory(args) => from_inventory(&args),
        SceneCommand::Plant(args) => plant(&args),
    }
}

/// The species map named by `--species`, or an empty one (preset names only).
fn species_map(args: &StandOutputArgs) -> anyhow::Result<SpeciesMap> {
    match &args.species {
        Some(path) => Ok(SpeciesMap::load(path)?),
        None => Ok(SpeciesMap::default()),
    }
}

/// The scene named by `--template`, if any.
fn template(args: &StandOutputArgs) -> anyhow::Result<Option<Scene>> {
    args.template
        .as_ref()
        .map(|p| Scene::load(p).context("invalid template scene"))
        .transpose()
}

/// `path` as the scene at `output` should name it: relative to the output's folder when it
/// lies below it, else absolute.
fn path_for_scene(path: &Path, output: &Path) -> PathBuf {
    let absolute = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    let out_dir = output
        .parent()
        .map(|d| {
            if d.as_os_str().is_empty() {
                Path::new(".")
            } else {
                d
            }
        })
        .unwrap_or_else(|| Path::new("."));
    match std::fs::canonicalize(out_dir) {
        Ok(dir) => absolute
            .strip_prefix(&dir)
            .map(Path::to_path_buf)
            .unwrap_or(absolute),
        Err(_) => absolute,
    }
}

/// Writes a stand's scene to `output` (`-`: standard output) with its mesh paths rewritten for
/// the output's folder, and says what was written.
fn write_stand(mut stand: stands::Stand, output: &Path) -> anyhow::Result<()> {
    let to_stdout = output == Path::new("-");
    if !to_stdout {
        for def in &mut stand.scene.species {
            if let Some(mesh) = &mut def.mesh {
                *mesh = path_for_scene(mesh, output);
            }
        }
    }
    let text = stand.scene.to_toml_string();
    let scene = &stand.scene;
    let mut counts: Vec<String> = scene
        .species
        .iter()
        .map(|d| {
            let n = scene
                .instances
                .iter()
                .filter(|i| i.species == d.name)
                .count();
            format!("{} {n}", d.name)
        })
        .collect();
    counts.sort();
    write_scene_text(&text, output, || {
        format!(
            "{} trees of {} species ({}); sun {}",
            scene.instances.len(),
            scene.species.len(),
            counts.join(", "),
            scene.sun.describe()
        )
    })
}

/// Writes scene text to `output` (`-`: standard output); a file written is named on stderr with
/// what `summary` says of it.
fn write_scene_text(
    text: &str,
    output: &Path,
    summary: impl FnOnce() -> String,
) -> anyhow::Result<()> {
    if output == Path::new("-") {
        std::io::stdout()
            .write_all(text.as_bytes())
            .context("cannot write to standard output")?;
    } else {
        std::fs::write(output, text)
            .with_context(|| format!("cannot write {}", output.display()))?;
        eprintln!("wrote {}: {}", output.display(), summary());
    }
    Ok(())
}

/// `sylva scene from-inventory`.
fn from_inventory(args: &FromInventoryArgs) -> anyhow::Result<()> {
    let inventory = Inventory::load(&args.inventory)?;
    if !inventory.ignored_columns.is_empty() {
        eprintln!(
            "{}: ignoring column(s) {}",
            args.inventory.display(),
            inventory.ignored_columns.join(", ")
        );
    }
    let map = species_map(&args.out)?;
    let settings = StandSettings {
        seed: args.out.seed,
        fit: args.out.fit,
        origin_m: args.origin_m.unwrap_or([0.0, 0.0]),
    };
    let stand = stands::build_scene(&inventory, &map, &settings, template(&args.out)?.as_ref())?;
    write_stand(stand, &args.out.output)
}

/// `sylva scene plant`.
fn plant(args: &PlantArgs) -> anyhow::Result<()> {
    let polygon = Polygon::parse(&args.polygon).map_err(|e| anyhow::anyhow!("--polygon: {e}"))?;
    let mix = planting::parse_mix(&args.mix).map_err(|e| anyhow::anyhow!("--mix: {e}"))?;
    let height_m = args
        .height_m
        .as_deref()
        .map(planting::parse_height_range)
        .transpose()
        .map_err(|e| anyhow::anyhow!("--height-m: {e}"))?;
    let trees = planting::plant(&PlantingRequest {
        polygon: &polygon,
        count: args.count,
        mix: &mix,
        min_spacing_m: args.min_spacing_m,
        height_m,
        seed: args.out.seed,
    })
    .map_err(anyhow::Error::msg)?;
    let inventory = Inventory {
        file: None,
        trees,
        columns: None,
        ignored_columns: Vec::new(),
    };
    let map = species_map(&args.out)?;
    let settings = StandSettings {
        seed: args.out.seed,
        fit: args.out.fit,
        origin_m: [0.0, 0.0],
    };
    let stand = stands::build_scene(&inventory, &map, &settings, template(&args.out)?.as_ref())?;
    if let Some(csv_path) = &args.inventory_out {
        let csv = stands::inventory::inventory_csv(&inventory.trees, |name| {
            f64::from(stand.model_sizes[name].height_m)
        });
        std::fs::write(csv_path, csv)
            .with_context(|| format!("cannot write {}", csv_path.display()))?;
        eprintln!(
            "wrote {}: {} trees",
            csv_path.display(),
            inventory.trees.len()
        );
    }
    write_stand(stand, &args.out.output)
}

/// Writes the demo scene `preset` as TOML to `output` (`-` is standard output).
fn write_demo(preset: &str, output: &Path) -> anyhow::Result<()> {
    let scene = demo::by_name(preset).with_context(|| {
        format!(
            "unknown demo scene {preset:?}; known demo scenes: {}",
            demo::names().join(", ")
        )
    })?;
    write_scene_text(&scene.to_toml_string(), output, || {
        format!(
            "demo {preset}, {} species, {} instances",
            scene.species.len(),
            scene.instances.len()
        )
    })
}

/// Loads `scene_path`, generates or reads its species, and writes them as glb to `output`.
fn export(scene_path: &Path, output: &Path) -> anyhow::Result<()> {
    let scene = Scene::load(scene_path).context("invalid scene")?;
    let models = scene
        .species
        .iter()
        .map(|def| {
            species::load(def).with_context(|| format!("cannot load species {:?}", def.name))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let file = std::fs::File::create(output)
        .with_context(|| format!("cannot create {}", output.display()))?;
    let mut writer = std::io::BufWriter::new(file);
    gltf::write_glb(&scene, &models, &mut writer)
        .and_then(|()| writer.flush())
        .with_context(|| format!("cannot write {}", output.display()))?;
    let instanced: usize = scene
        .instances
        .iter()
        .filter_map(|i| models.iter().find(|m| m.name == i.species))
        .map(|m| m.mesh.triangle_count())
        .sum();
    eprintln!(
        "wrote {}: {} species meshes, {} instance nodes, {instanced} instanced triangles",
        output.display(),
        models.len(),
        scene.instances.len()
    );
    Ok(())
}

/// Prints what sylva reads from a glTF species file: one line per material, the model's size,
/// the leaf alpha coverage and the leaf optics.
fn describe_gltf(file: &Path) -> anyhow::Result<()> {
    use sylva_core::mesh::Surface;
    let model = species::gltf::read_gltf_file(file)?;
    let leaf = model
        .mesh
        .surfaces
        .iter()
        .filter(|&&s| s == Surface::Leaf)
        .count();
    println!(
        "{}: {} triangles ({} bark, {leaf} leaf), {} materials",
        file.display(),
        model.mesh.triangle_count(),
        model.mesh.triangle_count() - leaf,
        model.materials.len()
    );
    println!(
        "{:<24} {:<5} {:<11} {:>11} {:>10}",
        "material", "kind", "alpha", "texture_px", "triangles"
    );
    for m in &model.materials {
        let kind = if m.surface == Surface::Leaf {
            "leaf"
        } else {
            "bark"
        };
        let alpha = match m.alpha_cutoff {
            Some(cutoff) => format!("{} {cutoff:.2}", m.alpha_mode),
            None => m.alpha_mode.to_string(),
        };
        let texture = match m.texture_size_px {
            Some([w, h]) => format!("{w}x{h}"),
            None => "solid".to_string(),
        };
        println!(
            "{:<24} {kind:<5} {alpha:<11} {texture:>11} {:>10}",
            format!("{:?}", m.name),
            m.triangles
        );
    }
    let (height_m, crown_m) = species::height_and_width_m(&model.mesh);
    println!("size (z up): height {height_m:.2} m, crown width {crown_m:.2} m");
    let leaves: Vec<_> = model
        .materials
        .iter()
        .filter(|m| m.surface == Surface::Leaf && m.triangles > 0)
        .collect();
    if leaves.is_empty() {
        println!("leaf alpha coverage: no leaf materials");
    } else {
        let parts: Vec<String> = leaves
            .iter()
            .map(|m| format!("{:?} {:.1}%", m.name, 100.0 * m.opaque_fraction))
            .collect();
        println!("leaf alpha coverage (solid texels): {}", parts.join(", "));
    }
    for m in &leaves {
        if let Some(t) = &m.transmission {
            println!(
                "leaf transmission {:?}: {} t = {:.3}, colour ({:.3}, {:.3}, {:.3}), T/R ({:.3}, \
                 {:.3}, {:.3})",
                m.name,
                t.extension,
                t.strength,
                t.colour[0],
                t.colour[1],
                t.colour[2],
                t.t_over_r[0],
                t.t_over_r[1],
                t.t_over_r[2]
            );
        }
    }
    match &model.leaf_transmission {
        Some(own) => println!(
            "leaf transmittance: the species' own T/R ({:.3}, {:.3}, {:.3}) (leaf-area weighted \
             over {}), in place of the scene's [lighting] ratio",
            own.t_over_r[0],
            own.t_over_r[1],
            own.t_over_r[2],
            own.materials.join(", ")
        ),
        None => println!(
            "leaf transmittance: default optics (the scene's [lighting]; no leaf material has \
             KHR_materials_diffuse_transmission or KHR_materials_transmission)"
        ),
    }
    Ok(())
}

/// Prints one line per preset: triangles (bark and leaf), height, crown width, generation time.
fn list_species(seed: u64) -> anyhow::Result<()> {
    println!(
        "{:<20} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8}",
        "preset", "triangles", "bark", "leaf", "height_m", "crown_m", "gen_ms"
    );
    for name in species::preset_names() {
        let start = Instant::now();
        let model = species::generate(&ProceduralRecipe {
            preset: (*name).to_string(),
            seed,
        })?;
        let gen_ms = start.elapsed().as_secs_f64() * 1e3;
        let leaf = model
            .mesh
            .surfaces
            .iter()
            .filter(|&&s| s == sylva_core::mesh::Surface::Leaf)
            .count();
        let (height_m, crown_m) = species::height_and_width_m(&model.mesh);
        println!(
            "{name:<20} {:>9} {:>9} {leaf:>9} {height_m:>8.1} {crown_m:>8.1} {gen_ms:>8.0}",
            model.mesh.triangle_count(),
            model.mesh.triangle_count() - leaf,
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_verb_writes_toml_that_loads_back_to_the_same_scene() {
        let dir = std::env::temp_dir().join(format!("sylva-cli-demo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        for name in demo::names() {
            let path = dir.join(format!("{name}.toml"));
            write_demo(name, &path).expect("demo writes");
            let loaded = Scene::load(&path).expect("written demo loads");
            assert_eq!(Some(loaded), demo::by_name(name));
        }
        let e = write_demo("oak", &dir.join("oak.toml")).expect_err("no such demo");
        assert!(format!("{e:#}").contains("beech"), "{e:#}");
        std::fs::remove_dir_all(&dir).expect("clean up");
    }

    #[test]
    fn export_verb_writes_a_glb_for_a_scene_file() {
        let dir = std::env::temp_dir().join(format!("sylva-cli-export-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let scene_path = dir.join("tiny.toml");
        std::fs::write(
            dir.join("stick.obj"),
            "v 0 0 0\nv 1 0 0\nv 0 0 1\nf 1 2 3\n",
        )
        .expect("write obj");
        std::fs::write(
            &scene_path,
            "[[species]]\nname = \"stick\"\nmesh = \"stick.obj\"\n\n\
             [[instances]]\nspecies = \"stick\"\nposition = [1.0, 2.0, 0.0]\n\n\
             [camera]\nposition = [0.0, -5.0, 1.0]\nlook_at = [0.0, 0.0, 1.0]\n",
        )
        .expect("write scene");
        let glb = dir.join("tiny.glb");
        export(&scene_path, &glb).expect("export succeeds");
        let bytes = std::fs::read(&glb).expect("glb written");
        assert_eq!(&bytes[0..4], b"glTF");
        assert_eq!(
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            bytes.len()
        );
        let e = export(&dir.join("missing.toml"), &glb).expect_err("no scene file");
        assert!(format!("{e:#}").contains("missing.toml"), "{e:#}");
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
