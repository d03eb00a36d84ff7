//! `sylva scene`: validate scene files, write the built-in demo scenes, export a scene's
//! geometry as glTF, and list the procedural species presets.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Subcommand;
use sylva_core::scene::{ProceduralRecipe, Scene};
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
    /// List the procedural species presets with their triangle counts and sizes.
    Species {
        /// Seed to generate each preset with.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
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
            Ok(())
        }
        SceneCommand::Demo { preset, output } => write_demo(&preset, &output),
        SceneCommand::Export { scene, output } => export(&scene, &output),
        SceneCommand::Species { seed } => list_species(seed),
    }
}

/// Writes the demo scene `preset` as TOML to `output` (`-` is standard output).
fn write_demo(preset: &str, output: &Path) -> anyhow::Result<()> {
    let scene = demo::by_name(preset).with_context(|| {
        format!(
            "unknown demo scene {preset:?}; known demo scenes: {}",
            demo::names().join(", ")
        )
    })?;
    let text = scene.to_toml_string();
    if output == Path::new("-") {
        std::io::stdout()
            .write_all(text.as_bytes())
            .context("cannot write to standard output")?;
    } else {
        std::fs::write(output, text)
            .with_context(|| format!("cannot write {}", output.display()))?;
        eprintln!(
            "wrote {}: demo {preset}, {} species, {} instances",
            output.display(),
            scene.species.len(),
            scene.instances.len()
        );
    }
    Ok(())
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
