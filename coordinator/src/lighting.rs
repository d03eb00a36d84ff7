//! Species lighting as scheduler work: which lattice-Boltzmann solves a job needs, and the solve
//! key under which a finished solve is reused by every later job.
//!
//! The coordinator never generates species geometry, so it cannot compute the solver's own key
//! (`sylva_core::lb::species::species_key`, a hash of the mesh). It names a solve instead by
//! what determines that mesh and its lighting: the solver version, the species definition (a
//! mesh species by its asset's digest), the scene's `[lighting]` settings, the ground albedo and
//! the sun-basis directions that the sun elevation selects. Two species with equal solve keys
//! have equal species keys; the converse need not hold (a renamed species is solved again), which
//! costs a solve but never gives a species the wrong light. Workers check the species key again
//! when they attach the lighting.

use sha2::{Digest as _, Sha256};
use sylva_core::lb::species::{basis_directions, SceneLights, SOLVER_VERSION};
use sylva_core::scene::Scene;

use crate::domain::Asset;

/// The sha256 naming one species solve as the coordinator sees it.
pub type SolveKey = [u8; 32];

/// One species lighting solve of a job.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LightingTask {
    /// Index of the species in the scene's `[[species]]` list.
    pub species: usize,
    /// The species' name, for logs and errors.
    pub species_name: String,
    /// Under which key the result is stored for reuse.
    pub key: SolveKey,
    /// The first frame (0-based) whose lighting this solve is: the assignment names that
    /// frame's scene, whose sun elevation the solve depends on (0 for a single frame).
    pub frame: u32,
}

/// The solve key of every species of `scene`, in species order; `assets` are the job's files,
/// by which a mesh species is identified.
pub fn solve_keys(scene: &Scene, assets: &[Asset]) -> Vec<SolveKey> {
    let lights = SceneLights::from_scene(scene);
    let basis = basis_directions(scene.lighting.sun_form, lights.travel()[2]);
    let lighting =
        serde_json::to_vec(&scene.lighting).expect("lighting settings serialise to JSON");
    scene
        .species
        .iter()
        .map(|def| {
            let mut h = Sha256::new();
            h.update(SOLVER_VERSION.as_bytes());
            h.update(b"\0species\0");
            match &def.procedural {
                Some(recipe) => {
                    h.update(b"procedural\0");
                    h.update(recipe.preset.as_bytes());
                    h.update(b"\0");
                    h.update(recipe.seed.to_le_bytes());
                }
                None => {
                    // The kind of file keeps an OBJ and a glTF species of equal bytes apart.
                    h.update(if def.gltf.is_some() {
                        b"gltf\0".as_slice()
                    } else {
                        b"mesh\0".as_slice()
                    });
                    let written = def
                        .file()
                        .map(|m| m.to_string_lossy().into_owned())
                        .unwrap_or_default();
                    let digest = assets.iter().find(|a| a.path == written).map(|a| a.digest);
                    // Submission checks that every mesh is among the assets.
                    h.update(digest.map(|d| d.hex()).unwrap_or_default().as_bytes());
                }
            }
            h.update(b"\0lighting\0");
            h.update(&lighting);
            for v in lights.ground_albedo {
                h.update(v.to_le_bytes());
            }
            h.update(basis.iter().map(|&m| m as u8).collect::<Vec<u8>>());
            h.finalize().into()
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use sylva_proto::digest::BlobDigest;

    const SCENE: &str = r#"
[[species]]
name = "a"
procedural = { preset = "red_maple", seed = 1 }

[[species]]
name = "b"
procedural = { preset = "red_maple", seed = 2 }

[[species]]
name = "c"
mesh = "c.obj"

[camera]
position = [0.0, -10.0, 2.0]
look_at = [0.0, 0.0, 2.0]
width = 8
height = 8

[lighting]
model = "lb"
lattice_size = 16
"#;

    fn asset(hex_byte: u8) -> Vec<Asset> {
        vec![Asset {
            path: "c.obj".into(),
            digest: BlobDigest::of(&[hex_byte]),
        }]
    }

    #[test]
    fn solve_keys_differ_by_species_and_follow_mesh_assets_lighting_and_sun_elevation() {
        let scene = Scene::from_toml_str(SCENE).unwrap();
        let keys = solve_keys(&scene, &asset(1));
        assert_eq!(keys.len(), 3);
        assert_ne!(keys[0], keys[1], "the seed is part of the key");
        assert_ne!(keys[0], keys[2]);
        assert_eq!(
            keys,
            solve_keys(&scene, &asset(1)),
            "keys are deterministic"
        );

        let other_mesh = solve_keys(&scene, &asset(2));
        assert_eq!(other_mesh[..2], keys[..2]);
        assert_ne!(
            other_mesh[2], keys[2],
            "a mesh species follows its asset's bytes"
        );

        let mut finer = scene.clone();
        finer.lighting.lattice_size = 32;
        assert!(solve_keys(&finer, &asset(1))
            .iter()
            .zip(&keys)
            .all(|(a, b)| a != b));

        let mut brighter = scene.clone();
        brighter.sun.irradiance = [9.0, 9.0, 9.0];
        brighter.sky.radiance = [0.5, 0.5, 0.5];
        assert_eq!(
            solve_keys(&brighter, &asset(1)),
            keys,
            "relighting with other intensities reuses the solves"
        );

        let mut lower = scene.clone();
        lower.sun.elevation_deg = 10.0;
        assert_ne!(
            solve_keys(&lower, &asset(1)),
            keys,
            "another sun elevation selects other basis directions"
        );
    }
}
