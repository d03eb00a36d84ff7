//! Species: the geometry and textures of one kind of tree, either generated procedurally from a
//! built-in preset and a seed, or loaded from a mesh file.

use crate::mesh::Mesh;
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
