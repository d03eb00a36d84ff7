//! `sylva scene`: validate scene files (more verbs land with the species and export work).

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;

/// Scene verbs.
#[derive(Subcommand)]
pub enum SceneCommand {
    /// Parse and validate a scene file; prints a summary or the first error with its line.
    Check {
        /// The scene file (TOML).
        scene: PathBuf,
    },
}

/// Runs a scene verb.
pub fn run(command: SceneCommand) -> anyhow::Result<()> {
    match command {
        SceneCommand::Check { scene } => {
            let s = sylva_core::scene::Scene::load(&scene).context("invalid scene")?;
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
    }
}
