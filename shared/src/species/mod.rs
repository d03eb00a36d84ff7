//! Species: the geometry and textures of one kind of tree, either generated procedurally from a
//! built-in preset and a seed, or loaded from a mesh file (Wavefront OBJ or glTF 2.0).
//!
//! Owns the public entry points [`generate`] and [`load`] and their error, [`SpeciesError`].
//! The submodules hold the recursive branching generator (`tree`, after Weber and Penn 1995),
//! the presets (`presets`), the procedural leaf and bark textures ([`textures`]), the Wavefront
//! OBJ reader ([`obj`]), the glTF reader ([`gltf`]) and the generator's random numbers (`rng`).

pub mod gltf;
pub mod obj;
mod presets;
pub(crate) mod rng;
pub mod textures;
mod tree;

use std::fmt;
use std::path::PathBuf;

use crate::mesh::Mesh;
use crate::scene::{ProceduralRecipe, SpeciesDef};
use crate::texture::Texture;

/// One species, ready to be turned into a bottom-level BVH.
#[derive(Clone, Debug)]
pub struct SpeciesModel {
    /// The species' name in the scene.
    pub name: String,
    /// Bark and leaf triangles in the species frame (z up, trunk base at the origin), metres.
    pub mesh: Mesh,
    /// Colour of bark triangles.
    pub bark_texture: Texture,
    /// Colour and cut-out alpha of leaf triangles.
    pub leaf_texture: Texture,
    /// The species' own leaf transmittance over reflectance per channel (T/R, unitless), which
    /// replaces the scene's `leaf_transmittance / leaf_reflectance` for this species in the
    /// shading, the path integrator, the GPU backend and the LB medium; `None` (procedural and
    /// OBJ species, and glTF files without a transmission extension) keeps the scene's. Resolved
    /// in one place, [`crate::lb::material::species_transmittance_over_reflectance`].
    pub leaf_t_over_r: Option<[f32; 3]>,
}

/// Names of the built-in procedural presets.
pub fn preset_names() -> &'static [&'static str] {
    &[
        "red_maple",
        "ohio_buckeye",
        "paper_birch",
        "southern_catalpa",
        "american_beech",
        "eastern_white_pine",
    ]
}

/// Why a species could not be generated or loaded.
#[derive(Debug)]
pub enum SpeciesError {
    /// The recipe names a preset that does not exist.
    UnknownPreset {
        /// The name asked for.
        preset: String,
    },
    /// The generator could not meet the preset's constraints for this seed.
    Generation {
        /// The preset.
        preset: String,
        /// The seed.
        seed: u64,
        /// What went wrong.
        message: String,
    },
    /// A species definition without exactly one of `procedural`, `mesh` and `gltf`.
    Definition {
        /// The species' name.
        species: String,
        /// What is wrong.
        message: String,
    },
    /// A mesh file could not be read.
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// A mesh file is malformed or too large.
    Parse {
        /// The file.
        path: PathBuf,
        /// The 1-based line, when the problem is on one.
        line: Option<usize>,
        /// What is wrong.
        message: String,
    },
}

impl fmt::Display for SpeciesError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SpeciesError::UnknownPreset { preset } => {
                write!(
                    f,
                    "unknown species preset {preset:?}; known presets: {}",
                    preset_names().join(", ")
                )
            }
            SpeciesError::Generation {
                preset,
                seed,
                message,
            } => {
                write!(
                    f,
                    "cannot generate preset {preset} with seed {seed}: {message}"
                )
            }
            SpeciesError::Definition { species, message } => {
                write!(f, "species {species:?}: {message}")
            }
            SpeciesError::Io { path, source } => {
                write!(f, "{}: cannot read mesh file: {source}", path.display())
            }
            SpeciesError::Parse {
                path,
                line: Some(line),
                message,
            } => {
                write!(f, "{}:{line}: {message}", path.display())
            }
            SpeciesError::Parse {
                path,
                line: None,
                message,
            } => write!(f, "{}: {message}", path.display()),
        }
    }
}

impl std::error::Error for SpeciesError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            SpeciesError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Generates the tree of a built-in preset. The same recipe gives the same mesh and textures,
/// bit for bit; the triangle count is the preset's target for every seed.
pub fn generate(recipe: &ProceduralRecipe) -> Result<SpeciesModel, SpeciesError> {
    let preset = presets::preset(&recipe.preset).ok_or_else(|| SpeciesError::UnknownPreset {
        preset: recipe.preset.clone(),
    })?;
    let mesh =
        tree::grow(&preset.tree, recipe.seed).map_err(|message| SpeciesError::Generation {
            preset: recipe.preset.clone(),
            seed: recipe.seed,
            message,
        })?;
    Ok(SpeciesModel {
        name: preset.name.to_string(),
        mesh,
        bark_texture: textures::bark_texture(preset.bark_style, recipe.seed),
        leaf_texture: textures::leaf_texture(preset.leaf_shape, preset.leaf_rgb, recipe.seed),
        leaf_t_over_r: None,
    })
}

/// The triangle count a preset is generated with (bark plus leaves), or `None` for an unknown
/// name.
pub fn preset_triangle_target(preset: &str) -> Option<usize> {
    presets::preset(preset).map(|p| p.tree.target_triangles)
}

/// Loads the species of a scene: generated from its recipe, or read from its OBJ or glTF file
/// (path as given, so resolve it first; [`crate::scene::Scene::load`] does). OBJ species get the
/// generic procedural bark and leaf textures, glTF species their file's own. The model takes
/// the definition's name.
pub fn load(def: &SpeciesDef) -> Result<SpeciesModel, SpeciesError> {
    let definition = |message: &str| SpeciesError::Definition {
        species: def.name.clone(),
        message: message.into(),
    };
    let mut model = match (&def.procedural, &def.mesh, &def.gltf) {
        (Some(recipe), None, None) => generate(recipe)?,
        (None, Some(path), None) => SpeciesModel {
            name: def.name.clone(),
            mesh: obj::read_obj_file(path)?,
            bark_texture: textures::bark_texture(textures::BarkStyle::Generic, 1),
            leaf_texture: textures::leaf_texture(textures::LeafShape::Generic, [80, 120, 44], 1),
            leaf_t_over_r: None,
        },
        (None, None, Some(path)) => {
            let imported = gltf::read_gltf_file(path)?;
            SpeciesModel {
                name: def.name.clone(),
                mesh: imported.mesh,
                bark_texture: imported.bark_texture,
                leaf_texture: imported.leaf_texture,
                leaf_t_over_r: imported.leaf_transmission.map(|t| t.t_over_r),
            }
        }
        (None, None, None) => return Err(definition("give one of `procedural`, `mesh` or `gltf`")),
        _ => {
            return Err(definition(
                "give one of `procedural`, `mesh` or `gltf`, not several",
            ))
        }
    };
    model.name = def.name.clone();
    Ok(model)
}

/// Tree height and crown width of a mesh, metres: `(max z, larger horizontal extent)`.
pub fn height_and_width_m(mesh: &Mesh) -> (f32, f32) {
    match mesh.bounds() {
        Some((lo, hi)) => (hi.z, (hi.x - lo.x).max(hi.y - lo.y)),
        None => (0.0, 0.0),
    }
}

#[cfg(test)]
mod tests;
