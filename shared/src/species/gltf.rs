//! glTF 2.0 species import: reads a `.glb` or `.gltf` file as one species.
//!
//! Owns flattening the default scene's node hierarchy into one z-up [`Mesh`], turning glTF
//! materials into bark and leaf triangles and baking their base colour into sylva's one bark
//! and one leaf [`Texture`] (an atlas when several materials of one kind differ), the import's
//! limits and errors, and [`embed_external_files`], which makes a `.gltf` with external buffers
//! and images self-contained so that the farm ships it as one asset.
//!
//! - **Geometry.** Every node of the default scene (else the first) with a mesh contributes its
//!   primitives under the node's full transform (matrix or translation·rotation·scale, parent
//!   before child). glTF is y-up, sylva z-up: a glTF point (x, y, z) becomes (x, -z, y), which
//!   exactly undoes the root node of sylva's own export ([`crate::gltf`]). Normals go through
//!   the inverse transpose; a transform with negative determinant flips the winding. Primitives
//!   must be triangles (`TRIANGLES`, `TRIANGLE_STRIP`, `TRIANGLE_FAN`; strips and fans are
//!   converted); `POSITION` is required, missing `NORMAL`s are computed (area-weighted per
//!   vertex), missing texture coordinates become (0.5, 0.5).
//! - **Materials.** `alphaMode: MASK` and `BLEND` make leaves, `OPAQUE` (and the default
//!   material) bark. The base-colour texture times the base-colour factor is baked into the
//!   texels (colour multiplied in linear light, then encoded back to sRGB; alpha times the
//!   factor's alpha). For `MASK` the alpha is thresholded at the material's cutoff (default
//!   0.5): 255 where `alpha · factor ≥ cutoff`, else 0, so sylva's fixed cut-out
//!   ([`crate::texture::ALPHA_CUTOFF`]) reproduces the cutoff exactly. `BLEND` keeps its alpha,
//!   which sylva cuts out at 128/255. Bark alpha is set to 255. A material without a texture is
//!   a solid texture of its factor.
//! - **Atlas.** When the leaf (or bark) materials bake to more than one distinct texture, they
//!   are stacked vertically into one atlas and the texture coordinates remapped. An atlas
//!   region cannot repeat, so each triangle's coordinates must lie within one repeat cell
//!   (`[k, k + 1]` in u and v, shifted to the region); otherwise the import fails naming the
//!   file, mesh, primitive and material. With one texture per kind, coordinates repeat as in
//!   the file.
//! - **Leaf transmission.** A leaf material's `KHR_materials_diffuse_transmission` (else its
//!   `KHR_materials_transmission`) gives the species its own leaf transmittance over reflectance
//!   ([`GltfSpecies::leaf_transmission`], which becomes [`super::SpeciesModel::leaf_t_over_r`]);
//!   without either on any leaf material the species keeps the scene's `[lighting]` optics. The
//!   extensions split the diffuse lobe (the diffuse-transmission spec's "Implementation"
//!   section): a leaf with transmission strength t reflects (1 − t) · baseColor and transmits
//!   t · diffuseTransmissionColor (diffuse transmission) or t · baseColor (`transmission`,
//!   specular in glTF, made diffuse here: sylva's leaves are Lambertian on both sides). So the
//!   baked leaf texels are the base colour times (1 − t), and T/R per channel is t · c / R̄ with
//!   R̄ the mean linear albedo of the material's baked opaque texels (t / (1 − t) for
//!   `transmission`): the transmitted light is then t · c on average, as the spec says.
//!   Strength and colour textures are reduced to their mean over all texels (strength from the
//!   alpha channel for diffuse transmission, the red channel for `transmission`; colour in
//!   linear light). t must lie in [0, 1): a leaf that reflects nothing cannot transmit in
//!   sylva's model (T = R · T/R). Several leaf materials with transmission: the leaf-area
//!   (m², after the node transforms) weighted mean of their T/R; leaf materials without an
//!   extension do not count. The extensions are read from the raw JSON when `extensionsUsed`
//!   lists them (glTF requires every extension used to be listed).
//! - **Not read.** Samplers (sylva's lookup is nearest and repeating), texture transforms,
//!   other textures than base colour (but the transmission strength and colour), cameras,
//!   lights, animations and skins. A file whose `extensionsRequired` lists any extension but
//!   the two transmission extensions ([`READ_EXTENSIONS`]) is refused. Images must be PNG.
//!
//! Errors name the file, and where it matters the mesh (name and index), the primitive and
//! what is wrong. Limits: [`MAX_GLTF_BYTES`] per file and for all its files together,
//! [`MAX_GLTF_TRIANGLES`], [`MAX_TEXTURE_EDGE_PX`], [`MAX_ATLAS_EDGE_PX`].

use std::collections::HashMap;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use base64::Engine;
use glam::{Mat3, Mat4, Vec2, Vec3};
use gltf::mesh::Mode;
use gltf::Semantic;
use serde_json::Value;

use super::SpeciesError;
use crate::mesh::{Mesh, Surface};
use crate::texture::{linear_to_srgb8, srgb_to_linear, Texture, ALPHA_CUTOFF};

/// Largest accepted glTF file, and largest total of it and its external files, bytes (1 GiB).
pub const MAX_GLTF_BYTES: u64 = 1 << 30;
/// Largest accepted number of triangles (as for OBJ files).
pub const MAX_GLTF_TRIANGLES: usize = super::obj::MAX_OBJ_TRIANGLES;
/// Largest accepted width or height of one image, texels.
pub const MAX_TEXTURE_EDGE_PX: u32 = 8192;
/// Largest accepted height of a stacked atlas, texels.
pub const MAX_ATLAS_EDGE_PX: u32 = 16384;
/// Deepest accepted node hierarchy (guards against cycles, which glTF forbids).
pub const MAX_NODE_DEPTH: usize = 256;
/// Largest accepted number of vertices after every node's primitives are placed (three per
/// triangle of a closed mesh, as many as [`MAX_GLTF_TRIANGLES`]): a small file whose nodes reuse one large mesh many
/// times is refused before it is expanded.
pub const MAX_GLTF_VERTICES: usize = MAX_GLTF_TRIANGLES;
/// Largest accepted number of texels decoded and baked in all, over every image and every
/// distinct baked material texture (2^27 = 128 Mi texels, 512 MiB as RGBA8): a small file of
/// highly compressible images used by many materials is refused before it is expanded.
pub const MAX_GLTF_TEXELS: u64 = 1 << 27;
/// The glTF extension for thin diffuse transmission, read on leaf materials.
pub const DIFFUSE_TRANSMISSION: &str = "KHR_materials_diffuse_transmission";
/// The glTF extension for (specular) transmission, read on leaf materials without
/// [`DIFFUSE_TRANSMISSION`].
pub const TRANSMISSION: &str = "KHR_materials_transmission";
/// The extensions sylva reads, so a file may list them in `extensionsRequired`.
pub const READ_EXTENSIONS: [&str; 2] = [DIFFUSE_TRANSMISSION, TRANSMISSION];

/// Reads an external file a `.gltf` names, by its relative path (URI already decoded and
/// checked by [`relative_uri_path`]); returns its bytes or why not.
pub type Resolver<'a> = &'a dyn Fn(&Path) -> Result<Vec<u8>, String>;

/// What one glTF material became (for `sylva scene species --gltf`).
#[derive(Clone, Debug, PartialEq)]
pub struct MaterialSummary {
    /// The material's name, else `material N`, or `default material` for primitives without.
    pub name: String,
    /// Bark or leaf.
    pub surface: Surface,
    /// `OPAQUE`, `MASK` or `BLEND`.
    pub alpha_mode: &'static str,
    /// The cutoff of a `MASK` material.
    pub alpha_cutoff: Option<f32>,
    /// Width and height of its base-colour image, texels; `None` for a solid factor colour.
    pub texture_size_px: Option<[u32; 2]>,
    /// Share of its baked texels that are solid (alpha ≥ 128), 0 to 1.
    pub opaque_fraction: f64,
    /// Triangles of this material in the model.
    pub triangles: usize,
    /// The leaf transmission the material states (leaf materials with a transmission
    /// extension only).
    pub transmission: Option<MaterialTransmission>,
}

/// What one leaf material's transmission extension says, and the T/R sylva makes of it (module
/// docs, "Leaf transmission").
#[derive(Clone, Debug, PartialEq)]
pub struct MaterialTransmission {
    /// [`DIFFUSE_TRANSMISSION`] or [`TRANSMISSION`].
    pub extension: &'static str,
    /// Transmission strength t in [0, 1): the factor times its texture's mean.
    pub strength: f32,
    /// Linear RGB colour of the transmitted light: `diffuseTransmissionColorFactor` times its
    /// texture's mean; for [`TRANSMISSION`], the material's mean base colour.
    pub colour: [f32; 3],
    /// Leaf transmittance over reflectance per channel (unitless).
    pub t_over_r: [f32; 3],
}

/// A model's leaf transmission: the leaf-area weighted mean T/R of its leaf materials with a
/// transmission extension.
#[derive(Clone, Debug, PartialEq)]
pub struct LeafTransmission {
    /// Leaf transmittance over reflectance per channel (unitless).
    pub t_over_r: [f32; 3],
    /// Names of the leaf materials it comes from.
    pub materials: Vec<String>,
}

/// An imported glTF model: what [`super::SpeciesModel`] takes, plus what each material became.
#[derive(Clone, Debug)]
pub struct GltfSpecies {
    /// All triangles in sylva's frame (z up), metres.
    pub mesh: Mesh,
    /// The bark texture (or atlas).
    pub bark_texture: Texture,
    /// The leaf texture (or atlas).
    pub leaf_texture: Texture,
    /// One entry per material used, in order of first use.
    pub materials: Vec<MaterialSummary>,
    /// The species' own leaf transmission; `None` when no leaf material has a transmission
    /// extension (the species keeps the scene's optics).
    pub leaf_transmission: Option<LeafTransmission>,
}

fn parse_error(path: &Path, message: String) -> SpeciesError {
    SpeciesError::Parse {
        path: path.to_path_buf(),
        line: None,
        message,
    }
}

/// Reads a `.glb` or `.gltf` file (told apart by content); external buffers and images are
/// read relative to its folder.
pub fn read_gltf_file(path: &Path) -> Result<GltfSpecies, SpeciesError> {
    let bytes = read_limited(path)?;
    let base = path.parent().unwrap_or_else(|| Path::new("."));
    let resolve = |rel: &Path| -> Result<Vec<u8>, String> {
        let file = base.join(rel);
        read_limited(&file).map_err(|e| match e {
            SpeciesError::Io { source, .. } => format!("cannot read {}: {source}", file.display()),
            other => other.to_string(),
        })
    };
    read_gltf(&bytes, path, Some(&resolve))
}

fn read_limited(path: &Path) -> Result<Vec<u8>, SpeciesError> {
    let io = |source| SpeciesError::Io {
        path: path.to_path_buf(),
        source,
    };
    let size_bytes = std::fs::metadata(path).map_err(io)?.len();
    if size_bytes > MAX_GLTF_BYTES {
        return Err(parse_error(
            path,
            format!("{size_bytes} bytes is above the limit of {MAX_GLTF_BYTES} bytes"),
        ));
    }
    std::fs::read(path).map_err(io)
}

/// Parses glTF bytes (binary `.glb` or JSON `.gltf`); `path` is used in errors. External
/// files are read with `resolver`; without one, only embedded data (`data:` URIs and the
/// `.glb` binary chunk) is accepted.
pub fn read_gltf(
    bytes: &[u8],
    path: &Path,
    resolver: Option<Resolver<'_>>,
) -> Result<GltfSpecies, SpeciesError> {
    let err = |message: String| parse_error(path, message);
    if bytes.len() as u64 > MAX_GLTF_BYTES {
        return Err(err(format!(
            "{} bytes is above the limit of {MAX_GLTF_BYTES} bytes",
            bytes.len()
        )));
    }
    let invalid = |e: gltf::Error| err(format!("not valid glTF: {e}"));
    let raw_materials = raw_materials(bytes).map_err(|m| err(format!("not valid glTF: {m}")))?;
    let gltf::Gltf { document, blob } =
        gltf::Gltf::from_slice_without_validation(bytes).map_err(invalid)?;
    // The glTF crate's validation indexes the accessors with POSITION unchecked; check first.
    let root = document.as_json();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            for (semantic, index) in &primitive.attributes {
                if index.value() >= root.accessors.len() {
                    return Err(err(format!(
                        "mesh {m}, primitive {p}: attribute {semantic:?} names accessor {}, but                          there are {}",
                        index.value(),
                        root.accessors.len()
                    )));
                }
            }
        }
    }
    // The `gltf` crate refuses required extensions it is not built for; those sylva reads
    // itself are taken off its list (and remembered) before it validates.
    let mut json = document.into_json();
    let required_read = json
        .extensions_required
        .iter()
        .any(|ext| READ_EXTENSIONS.contains(&ext.as_str()));
    json.extensions_required
        .retain(|ext| !READ_EXTENSIONS.contains(&ext.as_str()));
    let document = gltf::Document::from_json(json).map_err(invalid)?;
    let gltf = gltf::Gltf { document, blob };
    if let Some(ext) = gltf
        .document
        .extensions_required()
        .find(|ext| !READ_EXTENSIONS.contains(ext))
    {
        return Err(err(format!(
            "requires extension {ext}, which sylva does not read (it reads only {})",
            READ_EXTENSIONS.join(" and ")
        )));
    }
    let lists_transmission = required_read
        || gltf
            .document
            .extensions_used()
            .any(|ext| READ_EXTENSIONS.contains(&ext));
    let raw_materials = if lists_transmission {
        raw_materials
    } else {
        Vec::new()
    };
    let mut sources = Sources::new(path, resolver);
    let buffers = gltf
        .document
        .buffers()
        .map(|buffer| {
            let data = match buffer.source() {
                // glTF 2.0 (GLB-stored buffer): only the first buffer may be the binary chunk,
                // so it is copied once, however many buffers name it.
                gltf::buffer::Source::Bin if buffer.index() != 0 => {
                    return Err(err(format!(
                        "buffer {} has no uri, but only buffer 0 may be the binary chunk",
                        buffer.index()
                    )))
                }
                gltf::buffer::Source::Bin => gltf.blob.clone().ok_or_else(|| {
                    err(format!(
                        "buffer {} is the binary chunk, but the file has none",
                        buffer.index()
                    ))
                })?,
                gltf::buffer::Source::Uri(uri) => sources
                    .fetch(uri)
                    .map_err(|m| err(format!("buffer {}: {m}", buffer.index())))?,
            };
            if data.len() < buffer.length() {
                return Err(err(format!(
                    "buffer {} has {} bytes, fewer than its byteLength {}",
                    buffer.index(),
                    data.len(),
                    buffer.length()
                )));
            }
            Ok(data)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let scene = gltf
        .document
        .default_scene()
        .or_else(|| gltf.document.scenes().next())
        .ok_or_else(|| err("the file has no scene".into()))?;
    let mut builder = Builder {
        path,
        document: &gltf.document,
        buffers: &buffers,
        sources,
        blob: gltf.blob.as_deref(),
        mesh: Mesh::default(),
        triangle_slot: Vec::new(),
        primitive_labels: Vec::new(),
        slots: Vec::new(),
        material_slot: HashMap::new(),
        images: HashMap::new(),
        baked: HashMap::new(),
        visited: vec![false; gltf.document.nodes().len()],
        texels: 0,
        raw_materials,
    };
    // y-up to z-up: (x, y, z) → (x, -z, y).
    let y_up_to_z_up = Mat4::from_cols(
        glam::Vec4::new(1.0, 0.0, 0.0, 0.0),
        glam::Vec4::new(0.0, 0.0, 1.0, 0.0),
        glam::Vec4::new(0.0, -1.0, 0.0, 0.0),
        glam::Vec4::W,
    );
    for node in scene.nodes() {
        builder.visit(&node, y_up_to_z_up, 0)?;
    }
    builder.finish()
}

/// Reads the `data:` URIs and external files a glTF names, within one byte budget.
struct Sources<'a> {
    path: &'a Path,
    resolver: Option<Resolver<'a>>,
    total_bytes: u64,
}

impl<'a> Sources<'a> {
    fn new(path: &'a Path, resolver: Option<Resolver<'a>>) -> Self {
        Self {
            path,
            resolver,
            total_bytes: 0,
        }
    }

    fn fetch(&mut self, uri: &str) -> Result<Vec<u8>, String> {
        let data = if let Some(rest) = uri.strip_prefix("data:") {
            decode_data_uri(rest)?
        } else {
            let rel = relative_uri_path(uri)?;
            let resolver = self.resolver.ok_or_else(|| {
                format!(
                    "names the external file {uri:?}, but only embedded data can be read here \
                     (the farm embeds external files when a scene is submitted)"
                )
            })?;
            resolver(&rel)?
        };
        self.total_bytes += data.len() as u64;
        if self.total_bytes > MAX_GLTF_BYTES {
            return Err(format!(
                "{} and its files hold more than the limit of {MAX_GLTF_BYTES} bytes",
                self.path.display()
            ));
        }
        Ok(data)
    }
}

/// Decodes the part of a `data:` URI after `data:`; only base64 data is accepted.
fn decode_data_uri(rest: &str) -> Result<Vec<u8>, String> {
    let (_, payload) = rest
        .split_once(";base64,")
        .ok_or_else(|| "a data: URI must be base64 (`data:...;base64,...`)".to_string())?;
    base64::engine::general_purpose::STANDARD
        .decode(payload.trim())
        .map_err(|e| format!("a data: URI is not valid base64: {e}"))
}

/// The relative path a URI reference names, percent-decoded. Refused: URIs with a scheme
/// (`http:`, `file:`), absolute paths, `..` and backslashes, so a model reads only files in
/// and below its own folder.
pub fn relative_uri_path(uri: &str) -> Result<PathBuf, String> {
    let scheme_end = uri.find(':');
    let has_scheme = scheme_end.is_some_and(|end| {
        let scheme = &uri[..end];
        scheme.starts_with(|c: char| c.is_ascii_alphabetic())
            && scheme
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '+' | '-' | '.'))
    });
    if has_scheme {
        return Err(format!(
            "URI {uri:?} has a scheme; only relative paths and data: URIs are read"
        ));
    }
    let decoded = percent_decode(uri).ok_or_else(|| format!("URI {uri:?} is badly escaped"))?;
    if decoded.is_empty() || decoded.contains('\\') || decoded.contains('\0') {
        return Err(format!("URI {uri:?} is not a relative file path"));
    }
    let path = PathBuf::from(&decoded);
    if path
        .components()
        .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(format!(
            "URI {uri:?} is absolute or leaves the model's folder (..); only relative paths \
             below the .gltf file's folder are read"
        ));
    }
    Ok(path)
}

fn percent_decode(text: &str) -> Option<String> {
    let bytes = text.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = text.get(i + 1..i + 3)?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// One material as it is baked, and the triangles that use it.
struct Slot {
    summary: MaterialSummary,
    texture: Arc<Texture>,
    /// Area of its triangles in sylva's frame, m².
    area_m2: f64,
}

/// Where a triangle came from: its material slot and its primitive (for atlas errors).
#[derive(Clone, Copy)]
struct TriangleSource {
    slot: usize,
    primitive: usize,
}

struct Builder<'a> {
    path: &'a Path,
    document: &'a gltf::Document,
    buffers: &'a [Vec<u8>],
    sources: Sources<'a>,
    blob: Option<&'a [u8]>,
    mesh: Mesh,
    triangle_slot: Vec<TriangleSource>,
    /// `mesh "name" (index), primitive k` of every primitive instance read.
    primitive_labels: Vec<String>,
    slots: Vec<Slot>,
    material_slot: HashMap<Option<usize>, usize>,
    images: HashMap<usize, Arc<Texture>>,
    /// Baked textures by (image, base-colour factor bits, surface, cutoff bits): materials that
    /// bake the same texture share it.
    baked: HashMap<BakeKey, Arc<Texture>>,
    /// Nodes already placed: a glTF node has at most one parent, and a file whose nodes share a
    /// child (which would be placed once per path to it) is refused.
    visited: Vec<bool>,
    /// Texels decoded and baked so far, against [`MAX_GLTF_TEXELS`].
    texels: u64,
    /// The raw JSON of every material when the file lists a transmission extension (else
    /// empty): the `gltf` crate is built without its extension features.
    raw_materials: Vec<Value>,
}

/// The raw JSON `materials` array of glTF bytes (`.glb` JSON chunk or `.gltf` text), empty when
/// there is none.
fn raw_materials(bytes: &[u8]) -> Result<Vec<Value>, String> {
    let glb;
    let json: &[u8] = if bytes.starts_with(b"glTF") {
        glb = gltf::Glb::from_slice(bytes).map_err(|e| e.to_string())?;
        &glb.json
    } else {
        bytes
    };
    /// Only the materials are kept; the rest of the file is skipped unparsed.
    #[derive(serde::Deserialize)]
    struct Root {
        #[serde(default)]
        materials: Vec<Value>,
    }
    let root: Root = serde_json::from_slice(json).map_err(|e| e.to_string())?;
    Ok(root.materials)
}

/// What a baked texture is made from (`f32`s as bits, so the key can hash).
type BakeKey = (Option<usize>, [u32; 4], Surface, Option<u32>);

fn mesh_label(mesh: &gltf::Mesh<'_>) -> String {
    match mesh.name() {
        Some(name) => format!("mesh {name:?} ({})", mesh.index()),
        None => format!("mesh {}", mesh.index()),
    }
}

impl Builder<'_> {
    fn err(&self, message: String) -> SpeciesError {
        parse_error(self.path, message)
    }

    fn visit(
        &mut self,
        node: &gltf::Node<'_>,
        parent: Mat4,
        depth: usize,
    ) -> Result<(), SpeciesError> {
        if depth > MAX_NODE_DEPTH {
            return Err(self.err(format!(
                "node {} is deeper than {MAX_NODE_DEPTH} levels (or the hierarchy has a cycle)",
                node.index()
            )));
        }
        match self.visited.get_mut(node.index()) {
            Some(seen) if !*seen => *seen = true,
            _ => {
                return Err(self.err(format!(
                    "node {} is reached twice: it is the child of two nodes, listed twice, or                      also a root of the scene, but a glTF node has at most one parent",
                    node.index()
                )))
            }
        }
        let local = Mat4::from_cols_array_2d(&node.transform().matrix());
        let world = snap_near_integers(parent * local);
        if !world.is_finite() {
            return Err(self.err(format!("node {} has a non-finite transform", node.index())));
        }
        if let Some(mesh) = node.mesh() {
            for primitive in mesh.primitives() {
                self.primitive(&mesh, &primitive, world)
                    .map_err(|message| {
                        self.err(format!(
                            "{}, primitive {}: {message}",
                            mesh_label(&mesh),
                            primitive.index()
                        ))
                    })?;
            }
        }
        for child in node.children() {
            self.visit(&child, world, depth + 1)?;
        }
        Ok(())
    }

    fn primitive(
        &mut self,
        mesh: &gltf::Mesh<'_>,
        primitive: &gltf::Primitive<'_>,
        world: Mat4,
    ) -> Result<(), String> {
        let position_accessor = primitive
            .get(&Semantic::Positions)
            .ok_or("has no POSITION attribute")?;
        let positions: Vec<[f32; 3]> = read_floats(&position_accessor, self.buffers, false)
            .map_err(|e| format!("POSITION: {e}"))?;
        if let Some(i) = positions
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(format!("POSITION {i} is not finite: {:?}", positions[i]));
        }
        let count = positions.len();
        let normals: Option<Vec<[f32; 3]>> = match primitive.get(&Semantic::Normals) {
            Some(a) => {
                Some(read_floats(&a, self.buffers, true).map_err(|e| format!("NORMAL: {e}"))?)
            }
            None => None,
        };
        let slot = self.material(primitive)?;
        let uv_set = primitive
            .material()
            .pbr_metallic_roughness()
            .base_color_texture()
            .map_or(0, |info| info.tex_coord());
        let uvs: Option<Vec<[f32; 2]>> = match primitive.get(&Semantic::TexCoords(uv_set)) {
            Some(a) => Some(
                read_floats(&a, self.buffers, true)
                    .map_err(|e| format!("TEXCOORD_{uv_set}: {e}"))?,
            ),
            None => None,
        };
        for (what, n) in [
            ("NORMAL", normals.as_ref().map(Vec::len)),
            ("TEXCOORD", uvs.as_ref().map(Vec::len)),
        ] {
            if let Some(n) = n.filter(|&n| n != count) {
                return Err(format!("{what} has {n} entries but POSITION {count}"));
            }
        }
        let indices: Vec<u32> = match primitive.indices() {
            Some(a) => read_indices(&a, self.buffers).map_err(|e| format!("indices: {e}"))?,
            None => (0..u32::try_from(count).map_err(|_| "too many vertices")?).collect(),
        };
        if let Some((k, &i)) = indices
            .iter()
            .enumerate()
            .find(|(_, &i)| i as usize >= count)
        {
            return Err(format!(
                "index {i} (entry {k}) is out of range for {count} vertices"
            ));
        }
        let corners: Vec<[u32; 3]> = match primitive.mode() {
            Mode::Triangles => {
                if !indices.len().is_multiple_of(3) {
                    return Err(format!(
                        "TRIANGLES with {} indices, not a multiple of 3",
                        indices.len()
                    ));
                }
                indices
                    .chunks_exact(3)
                    .map(|c| [c[0], c[1], c[2]])
                    .collect()
            }
            Mode::TriangleStrip => (0..indices.len().saturating_sub(2))
                .map(|k| {
                    if k % 2 == 0 {
                        [indices[k], indices[k + 1], indices[k + 2]]
                    } else {
                        [indices[k + 1], indices[k], indices[k + 2]]
                    }
                })
                .collect(),
            Mode::TriangleFan => (1..indices.len().saturating_sub(1))
                .map(|k| [indices[0], indices[k], indices[k + 1]])
                .collect(),
            other => {
                return Err(format!(
                    "mode {} is not supported; only triangles (TRIANGLES, TRIANGLE_STRIP, \
                     TRIANGLE_FAN) make surfaces",
                    mode_name(other)
                ))
            }
        };
        if self.mesh.triangle_count() + corners.len() > MAX_GLTF_TRIANGLES {
            return Err(format!(
                "the model has more than {MAX_GLTF_TRIANGLES} triangles"
            ));
        }
        if self.mesh.positions.len() + count > MAX_GLTF_VERTICES {
            return Err(format!(
                "the model has more than {MAX_GLTF_VERTICES} vertices once every node's                  primitives are placed"
            ));
        }
        let linear = Mat3::from_mat4(world);
        let determinant = linear.determinant();
        if determinant == 0.0 || !determinant.is_finite() {
            return Err("its node transform is singular (determinant 0)".into());
        }
        let normal_matrix = linear.inverse().transpose();
        let flip = determinant < 0.0;
        let base = self.mesh.positions.len() as u32;
        for v in 0..count {
            let p = world.transform_point3(Vec3::from(positions[v]));
            if !p.is_finite() {
                return Err(format!(
                    "POSITION {v} is not finite after the node transforms"
                ));
            }
            let n = normals.as_ref().map_or(Vec3::Z, |n| {
                let n = normal_matrix * Vec3::from(n[v]);
                let length = n.length();
                if (length - 1.0).abs() <= 1e-6 {
                    n
                } else {
                    n.normalize_or(Vec3::Z)
                }
            });
            let uv = uvs.as_ref().map_or(Vec2::splat(0.5), |t| Vec2::from(t[v]));
            self.mesh.push_vertex(p, n, uv);
        }
        let surface = self.slots[slot].summary.surface;
        let first_triangle = self.mesh.triangle_count();
        self.primitive_labels.push(format!(
            "{}, primitive {}",
            mesh_label(mesh),
            primitive.index()
        ));
        let label = self.primitive_labels.len() - 1;
        for c in corners {
            let c = if flip { [c[0], c[2], c[1]] } else { c };
            self.mesh.push_triangle(c.map(|i| base + i), surface);
            self.triangle_slot.push(TriangleSource {
                slot,
                primitive: label,
            });
        }
        self.slots[slot].summary.triangles += self.mesh.triangle_count() - first_triangle;
        self.slots[slot].area_m2 += (first_triangle..self.mesh.triangle_count())
            .map(|t| {
                let [a, b, c] = self.mesh.triangle_positions(t);
                f64::from(0.5 * (b - a).cross(c - a).length())
            })
            .sum::<f64>();
        if normals.is_none() {
            compute_normals(&mut self.mesh, base as usize, first_triangle);
        }
        Ok(())
    }

    /// The slot of a primitive's material, baking it on first use.
    fn material(&mut self, primitive: &gltf::Primitive<'_>) -> Result<usize, String> {
        let material = primitive.material();
        if let Some(&slot) = self.material_slot.get(&material.index()) {
            return Ok(slot);
        }
        let name = match (material.name(), material.index()) {
            (Some(name), _) => name.to_string(),
            (None, Some(i)) => format!("material {i}"),
            (None, None) => "default material".to_string(),
        };
        let context = |m: String| format!("material {name:?}: {m}");
        let (surface, alpha_mode, alpha_cutoff) = match material.alpha_mode() {
            gltf::material::AlphaMode::Opaque => (Surface::Bark, "OPAQUE", None),
            gltf::material::AlphaMode::Mask => (
                Surface::Leaf,
                "MASK",
                Some(material.alpha_cutoff().unwrap_or(0.5)),
            ),
            gltf::material::AlphaMode::Blend => (Surface::Leaf, "BLEND", None),
        };
        let pbr = material.pbr_metallic_roughness();
        let factor = pbr.base_color_factor();
        if !factor.iter().all(|f| f.is_finite()) {
            return Err(context(format!("baseColorFactor {factor:?} is not finite")));
        }
        let image = match pbr.base_color_texture() {
            Some(info) => {
                let source = info.texture().source();
                Some((
                    source.index(),
                    self.image(&source).map_err(|m| context(m.clone()))?,
                ))
            }
            None => None,
        };
        let texture_size_px = image.as_ref().map(|(_, t)| [t.width, t.height]);
        let stated = match (surface, material.index()) {
            (Surface::Leaf, Some(index)) => self.stated_transmission(index).map_err(context)?,
            _ => None,
        };
        // The diffuse lobe keeps 1 − t of the base colour (module docs).
        let kept = stated.as_ref().map_or(1.0, |s| 1.0 - s.strength);
        let baked_factor = [
            factor[0] * kept,
            factor[1] * kept,
            factor[2] * kept,
            factor[3],
        ];
        let key: BakeKey = (
            image.as_ref().map(|(i, _)| *i),
            baked_factor.map(f32::to_bits),
            surface,
            alpha_cutoff.map(f32::to_bits),
        );
        let texture = match self.baked.get(&key) {
            Some(t) => Arc::clone(t),
            None => {
                let solid = Texture::solid([255; 4]);
                let source = image.as_ref().map_or(&solid, |(_, t)| t.as_ref());
                self.spend_texels(u64::from(source.width) * u64::from(source.height))
                    .map_err(context)?;
                let t = Arc::new(bake(source, baked_factor, surface, alpha_cutoff));
                self.baked.insert(key, Arc::clone(&t));
                t
            }
        };
        let (opaque, linear_sum) = texture.texels.iter().filter(|t| t[3] >= ALPHA_CUTOFF).fold(
            (0usize, [0.0f64; 3]),
            |(n, s), t| {
                (
                    n + 1,
                    std::array::from_fn(|c| s[c] + f64::from(srgb_to_linear(t[c]))),
                )
            },
        );
        let transmission = stated.map(|s| {
            let reflectance = linear_sum.map(|v| v / opaque.max(1) as f64);
            let t_over_r = match s.kind {
                StatedKind::Diffuse { colour } => std::array::from_fn(|c| {
                    if reflectance[c] > 0.0 {
                        (f64::from(s.strength * colour[c]) / reflectance[c]) as f32
                    } else {
                        0.0
                    }
                }),
                StatedKind::Specular => [s.strength / (1.0 - s.strength); 3],
            };
            MaterialTransmission {
                extension: s.extension,
                strength: s.strength,
                colour: match s.kind {
                    StatedKind::Diffuse { colour } => colour,
                    // What is transmitted: t · baseColor, the unscaled reflectance.
                    StatedKind::Specular => reflectance.map(|r| {
                        if kept > 0.0 {
                            (r / f64::from(kept)) as f32
                        } else {
                            0.0
                        }
                    }),
                },
                t_over_r,
            }
        });
        let summary = MaterialSummary {
            name,
            surface,
            alpha_mode,
            alpha_cutoff,
            texture_size_px,
            opaque_fraction: opaque as f64 / texture.texels.len() as f64,
            triangles: 0,
            transmission,
        };
        self.slots.push(Slot {
            summary,
            texture,
            area_m2: 0.0,
        });
        let slot = self.slots.len() - 1;
        self.material_slot.insert(material.index(), slot);
        Ok(slot)
    }

    /// Counts `texels` more decoded or baked texels against [`MAX_GLTF_TEXELS`].
    fn spend_texels(&mut self, texels: u64) -> Result<(), String> {
        self.texels += texels;
        if self.texels > MAX_GLTF_TEXELS {
            return Err(format!(
                "the model's images and baked textures need more than {MAX_GLTF_TEXELS} texels"
            ));
        }
        Ok(())
    }

    /// The transmission a leaf material's raw JSON states: its `KHR_materials_diffuse_transmission`,
    /// else its `KHR_materials_transmission`, else `None`. Strength and colour textures are
    /// reduced to their means; the strength must lie in [0, 1).
    fn stated_transmission(&mut self, index: usize) -> Result<Option<Stated>, String> {
        let Some(extensions) = self
            .raw_materials
            .get(index)
            .and_then(|m| m.get("extensions"))
            .cloned()
        else {
            return Ok(None);
        };
        let (extension, object) = match (
            extensions.get(DIFFUSE_TRANSMISSION),
            extensions.get(TRANSMISSION),
        ) {
            (Some(o), _) => (DIFFUSE_TRANSMISSION, o),
            (None, Some(o)) => (TRANSMISSION, o),
            (None, None) => return Ok(None),
        };
        let context = |m: String| format!("{extension}: {m}");
        if !object.is_object() {
            return Err(context("is not a JSON object".into()));
        }
        let (factor_name, texture_name, channel) = match extension {
            DIFFUSE_TRANSMISSION => ("diffuseTransmissionFactor", "diffuseTransmissionTexture", 3),
            _ => ("transmissionFactor", "transmissionTexture", 0),
        };
        let factor = number(object, factor_name, 0.0).map_err(context)?;
        let strength_mean = match self.texture_mean(object, texture_name).map_err(context)? {
            Some(mean) => mean[channel],
            None => 1.0,
        };
        let strength = factor * strength_mean;
        if !(0.0..1.0).contains(&strength) {
            return Err(context(format!(
                "transmission strength {strength} ({factor_name} {factor} times its texture's                  mean {strength_mean}) must lie in [0, 1): sylva's leaves transmit in proportion                  to what they reflect (T = R · T/R), and a leaf with strength 1 reflects nothing"
            )));
        }
        let kind = if extension == DIFFUSE_TRANSMISSION {
            let mut colour = [1.0f32; 3];
            if let Some(value) = object.get("diffuseTransmissionColorFactor") {
                let list = value.as_array().filter(|l| l.len() == 3).ok_or_else(|| {
                    context("diffuseTransmissionColorFactor is not 3 numbers".into())
                })?;
                for (c, v) in list.iter().enumerate() {
                    colour[c] = v
                        .as_f64()
                        .map(|v| v as f32)
                        .filter(|v| (0.0..=1.0).contains(v))
                        .ok_or_else(|| {
                            context(format!(
                                "diffuseTransmissionColorFactor {value} must be 3 numbers in [0, 1]"
                            ))
                        })?;
                }
            }
            if let Some(mean) = self
                .texture_mean(object, "diffuseTransmissionColorTexture")
                .map_err(context)?
            {
                for c in 0..3 {
                    colour[c] *= mean[c];
                }
            }
            StatedKind::Diffuse { colour }
        } else {
            StatedKind::Specular
        };
        Ok(Some(Stated {
            extension,
            strength,
            kind,
        }))
    }

    /// The mean over all texels of the texture a `textureInfo` field names: RGB in linear light
    /// (decoded from sRGB) and alpha; `None` without the field.
    fn texture_mean(&mut self, object: &Value, field: &str) -> Result<Option<[f32; 4]>, String> {
        let Some(info) = object.get(field) else {
            return Ok(None);
        };
        let index = info
            .get("index")
            .and_then(Value::as_u64)
            .ok_or_else(|| format!("{field} has no texture index"))?;
        let texture = self
            .document
            .textures()
            .nth(index as usize)
            .ok_or_else(|| format!("{field} names texture {index}, which does not exist"))?;
        let image = self
            .image(&texture.source())
            .map_err(|m| format!("{field}: {m}"))?;
        let n = image.texels.len().max(1) as f64;
        let sum = image.texels.iter().fold([0.0f64; 4], |s, t| {
            [
                s[0] + f64::from(srgb_to_linear(t[0])),
                s[1] + f64::from(srgb_to_linear(t[1])),
                s[2] + f64::from(srgb_to_linear(t[2])),
                s[3] + f64::from(t[3]) / 255.0,
            ]
        });
        Ok(Some(sum.map(|v| (v / n) as f32)))
    }

    /// The decoded RGBA8 image, cached by image index.
    fn image(&mut self, image: &gltf::Image<'_>) -> Result<Arc<Texture>, String> {
        if let Some(t) = self.images.get(&image.index()) {
            return Ok(Arc::clone(t));
        }
        let what = format!("image {}", image.index());
        // Read from the JSON: `Image::source` panics on an image without a MIME type or source.
        let json = self
            .document
            .as_json()
            .images
            .get(image.index())
            .ok_or_else(|| format!("{what} does not exist"))?;
        let bytes: Vec<u8> = match (&json.buffer_view, &json.uri) {
            (Some(view), _) => {
                let view = self
                    .document
                    .views()
                    .nth(view.value())
                    .ok_or_else(|| format!("{what}: its buffer view does not exist"))?;
                let data = self
                    .buffers
                    .get(view.buffer().index())
                    .map(Vec::as_slice)
                    .or(self.blob)
                    .ok_or_else(|| format!("{what}: its buffer is missing"))?;
                let end = view.offset().checked_add(view.length());
                end.and_then(|end| data.get(view.offset()..end))
                    .ok_or_else(|| {
                        format!(
                            "{what}: buffer view {} reaches past the end of its buffer",
                            view.index()
                        )
                    })?
                    .to_vec()
            }
            (None, Some(uri)) => self
                .sources
                .fetch(uri)
                .map_err(|m| format!("{what}: {m}"))?,
            (None, None) => return Err(format!("{what} has neither a bufferView nor a uri")),
        };
        let (width, height) = png_dimensions(&bytes).map_err(|m| format!("{what}: {m}"))?;
        self.spend_texels(u64::from(width) * u64::from(height))
            .map_err(|m| format!("{what}: {m}"))?;
        let texture = Arc::new(decode_png(&bytes).map_err(|m| format!("{what}: {m}"))?);
        self.images.insert(image.index(), Arc::clone(&texture));
        Ok(texture)
    }

    /// Packs the textures, remaps texture coordinates for atlases, and checks the result.
    fn finish(mut self) -> Result<GltfSpecies, SpeciesError> {
        if self.mesh.triangles.is_empty() {
            return Err(self.err("the default scene has no triangles".into()));
        }
        let bark_texture = self.pack(Surface::Bark)?;
        let leaf_texture = self.pack(Surface::Leaf)?;
        self.mesh
            .check()
            .map_err(|m| self.err(format!("the imported mesh is inconsistent: {m}")))?;
        let leaf_transmission = leaf_transmission(&self.slots);
        Ok(GltfSpecies {
            mesh: self.mesh,
            bark_texture,
            leaf_texture,
            materials: self.slots.into_iter().map(|s| s.summary).collect(),
            leaf_transmission,
        })
    }

    /// The one texture of a surface kind: the single distinct texture as it is, or an atlas of
    /// all of them stacked vertically (each at its own rows, left-aligned) with the triangles'
    /// texture coordinates moved into their region.
    fn pack(&mut self, surface: Surface) -> Result<Texture, SpeciesError> {
        // Distinct baked textures of this kind, and each slot's region among them.
        let mut regions: Vec<usize> = Vec::new();
        let mut region_of_slot: HashMap<usize, usize> = HashMap::new();
        for (s, slot) in self.slots.iter().enumerate() {
            if slot.summary.surface != surface || slot.summary.triangles == 0 {
                continue;
            }
            let region = match regions.iter().position(|&r| {
                Arc::ptr_eq(&self.slots[r].texture, &slot.texture)
                    || self.slots[r].texture == slot.texture
            }) {
                Some(r) => r,
                None => {
                    regions.push(s);
                    regions.len() - 1
                }
            };
            region_of_slot.insert(s, region);
        }
        match regions.as_slice() {
            [] => return Ok(Texture::solid([128, 128, 128, 255])),
            [only] => return Ok(self.slots[*only].texture.as_ref().clone()),
            _ => {}
        }
        let width_px = regions
            .iter()
            .map(|&r| self.slots[r].texture.width)
            .max()
            .unwrap_or(1);
        let height_px: u64 = regions
            .iter()
            .map(|&r| u64::from(self.slots[r].texture.height))
            .sum();
        if height_px > u64::from(MAX_ATLAS_EDGE_PX) {
            return Err(self.err(format!(
                "the {} materials' textures stack to an atlas {height_px} texels high, above the \
                 limit of {MAX_ATLAS_EDGE_PX}",
                surface_name(surface)
            )));
        }
        let height_px = height_px as u32;
        let mut atlas = Texture {
            width: width_px,
            height: height_px,
            texels: vec![[0, 0, 0, 0]; (width_px * height_px) as usize],
        };
        // (x scale, y offset, y scale, region width, region height) per region, in atlas
        // coordinates and texels.
        let mut placement = Vec::with_capacity(regions.len());
        let mut row = 0u32;
        for &r in &regions {
            let t = &self.slots[r].texture;
            for y in 0..t.height {
                let to = ((row + y) * width_px) as usize;
                let from = (y * t.width) as usize;
                atlas.texels[to..to + t.width as usize]
                    .copy_from_slice(&t.texels[from..from + t.width as usize]);
            }
            placement.push((
                t.width as f32 / width_px as f32,
                row as f32 / height_px as f32,
                t.height as f32 / height_px as f32,
                t.width as f32,
                t.height as f32,
            ));
            row += t.height;
        }
        // Each vertex is remapped for one cell; a vertex shared by triangles in other cells is
        // duplicated. Cells and remapped coordinates come from the file's coordinates
        // (`original`, which copies join), never from a vertex another triangle already moved.
        let mut original: Vec<Vec2> = self.mesh.uvs.clone();
        let mut vertex_cell: HashMap<u32, (i64, i64, u32)> = HashMap::new();
        for t in 0..self.mesh.triangles.len() {
            if self.mesh.surfaces[t] != surface {
                continue;
            }
            let source = self.triangle_slot[t];
            let region = region_of_slot[&source.slot];
            let uvs = self.mesh.triangles[t].map(|v| original[v as usize]);
            let lo = uvs[0].min(uvs[1]).min(uvs[2]);
            let hi = uvs[0].max(uvs[1]).max(uvs[2]);
            let cell = lo.floor();
            if hi.x - cell.x > 1.0 || hi.y - cell.y > 1.0 || !cell.is_finite() {
                return Err(self.err(format!(
                    "{}, material {:?}: triangle with texture coordinates {uvs:?} crosses a \
                     repeat cell, but the {} materials' textures share an atlas, which cannot \
                     repeat; keep each triangle within one unit square",
                    self.primitive_labels[source.primitive],
                    self.slots[source.slot].summary.name,
                    surface_name(surface)
                )));
            }
            let key = (cell.x as i64, cell.y as i64, region as u32);
            for corner in 0..3 {
                let v = self.mesh.triangles[t][corner];
                let v = match vertex_cell.get(&v) {
                    None => {
                        vertex_cell.insert(v, key);
                        v
                    }
                    Some(&k) if k == key => continue,
                    Some(_) => {
                        let i = v as usize;
                        let copy = self.mesh.push_vertex(
                            self.mesh.positions[i],
                            self.mesh.normals[i],
                            original[i],
                        );
                        original.push(original[i]);
                        vertex_cell.insert(copy, key);
                        self.mesh.triangles[t][corner] = copy;
                        copy
                    }
                };
                let (sx, oy, sy, w_px, h_px) = placement[region];
                // Inset by half a texel, so that a coordinate on the cell's edge (u = 1) and
                // float rounding stay in this region's texels, never the next region's or the
                // padding beside a narrower one.
                let uv = original[v as usize] - cell;
                let u = uv.x.clamp(0.5 / w_px, 1.0 - 0.5 / w_px);
                let w = uv.y.clamp(0.5 / h_px, 1.0 - 0.5 / h_px);
                self.mesh.uvs[v as usize] = Vec2::new(u * sx, oy + w * sy);
            }
        }
        Ok(atlas)
    }
}

/// A leaf material's transmission as its extension states it, before baking.
struct Stated {
    extension: &'static str,
    /// t in [0, 1).
    strength: f32,
    kind: StatedKind,
}

enum StatedKind {
    /// `KHR_materials_diffuse_transmission`: transmits t times this linear colour.
    Diffuse { colour: [f32; 3] },
    /// `KHR_materials_transmission`: transmits t times the base colour.
    Specular,
}

/// A number field of an extension object, `default` when absent; it must be finite.
fn number(object: &Value, field: &str, default: f32) -> Result<f32, String> {
    match object.get(field) {
        None => Ok(default),
        Some(v) => v
            .as_f64()
            .map(|v| v as f32)
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{field} {v} is not a finite number")),
    }
}

/// The leaf-area weighted mean T/R of the leaf materials that state a transmission (module
/// docs); `None` when none does. Materials without leaf area weigh equally.
fn leaf_transmission(slots: &[Slot]) -> Option<LeafTransmission> {
    let stating: Vec<(&Slot, &MaterialTransmission)> = slots
        .iter()
        .filter(|s| s.summary.surface == Surface::Leaf && s.summary.triangles > 0)
        .filter_map(|s| s.summary.transmission.as_ref().map(|t| (s, t)))
        .collect();
    if stating.is_empty() {
        return None;
    }
    let total_m2: f64 = stating.iter().map(|(s, _)| s.area_m2).sum();
    let weight = |s: &Slot| {
        if total_m2 > 0.0 {
            s.area_m2 / total_m2
        } else {
            1.0 / stating.len() as f64
        }
    };
    let t_over_r = std::array::from_fn(|c| {
        stating
            .iter()
            .map(|(s, t)| weight(s) * f64::from(t.t_over_r[c]))
            .sum::<f64>() as f32
    });
    Some(LeafTransmission {
        t_over_r,
        materials: stating
            .iter()
            .map(|(s, _)| s.summary.name.clone())
            .collect(),
    })
}

fn surface_name(surface: Surface) -> &'static str {
    match surface {
        Surface::Bark => "bark",
        Surface::Leaf => "leaf",
    }
}

fn mode_name(mode: Mode) -> &'static str {
    match mode {
        Mode::Points => "POINTS",
        Mode::Lines => "LINES",
        Mode::LineLoop => "LINE_LOOP",
        Mode::LineStrip => "LINE_STRIP",
        Mode::Triangles => "TRIANGLES",
        Mode::TriangleStrip => "TRIANGLE_STRIP",
        Mode::TriangleFan => "TRIANGLE_FAN",
    }
}

/// Rounds matrix entries within 1e-6 of an integer to it, so that quarter turns written as
/// float quaternions (components √½) compose to exact axis permutations and sylva's own export
/// reads back bit for bit.
fn snap_near_integers(m: Mat4) -> Mat4 {
    let mut cols = m.to_cols_array();
    for c in &mut cols {
        let r = c.round();
        if (*c - r).abs() <= 1e-6 {
            *c = r;
        }
    }
    Mat4::from_cols_array(&cols)
}

/// Bakes the base-colour factor into an image (module docs).
fn bake(image: &Texture, factor: [f32; 4], surface: Surface, cutoff: Option<f32>) -> Texture {
    let colour_is_one = factor[..3] == [1.0, 1.0, 1.0];
    let texels = image
        .texels
        .iter()
        .map(|t| {
            let mut out = *t;
            if !colour_is_one {
                for c in 0..3 {
                    out[c] = linear_to_srgb8(srgb_to_linear(t[c]) * factor[c]);
                }
            }
            let alpha = f32::from(t[3]) / 255.0 * factor[3];
            out[3] = match (surface, cutoff) {
                (Surface::Bark, _) => 255,
                (Surface::Leaf, Some(cutoff)) => {
                    if alpha >= cutoff {
                        255
                    } else {
                        0
                    }
                }
                (Surface::Leaf, None) => (alpha.clamp(0.0, 1.0) * 255.0).round() as u8,
            };
            out
        })
        .collect();
    Texture {
        width: image.width,
        height: image.height,
        texels,
    }
}

/// The size of a PNG image from its header, `(width, height)` texels, refusing other formats
/// and images above the edge limit; nothing is decoded.
fn png_dimensions(bytes: &[u8]) -> Result<(u32, u32), String> {
    if !bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        let kind = if bytes.starts_with(&[0xFF, 0xD8]) {
            "JPEG"
        } else {
            "not PNG"
        };
        return Err(format!(
            "the image is {kind}; sylva reads PNG base-colour images only"
        ));
    }
    let dimensions =
        image::ImageReader::with_format(std::io::Cursor::new(bytes), image::ImageFormat::Png)
            .into_dimensions()
            .map_err(|e| format!("cannot read the PNG: {e}"))?;
    let (width, height) = dimensions;
    if width > MAX_TEXTURE_EDGE_PX || height > MAX_TEXTURE_EDGE_PX || width == 0 || height == 0 {
        return Err(format!(
            "the image is {width}×{height} texels; each edge must be 1 to {MAX_TEXTURE_EDGE_PX}"
        ));
    }
    Ok((width, height))
}

/// Decodes a PNG image to RGBA8, refusing other formats and images above the edge limit.
fn decode_png(bytes: &[u8]) -> Result<Texture, String> {
    let (width, height) = png_dimensions(bytes)?;
    let rgba = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| format!("cannot decode the PNG: {e}"))?
        .to_rgba8();
    Ok(Texture {
        width,
        height,
        texels: rgba.pixels().map(|p| p.0).collect(),
    })
}

/// Gives the vertices from `first_vertex` on the area-weighted normal of the triangles from
/// `first_triangle` on that use them.
fn compute_normals(mesh: &mut Mesh, first_vertex: usize, first_triangle: usize) {
    let mut sum = vec![Vec3::ZERO; mesh.positions.len() - first_vertex];
    for t in first_triangle..mesh.triangles.len() {
        let [a, b, c] = mesh.triangle_positions(t);
        let area_normal = (b - a).cross(c - a);
        for &v in &mesh.triangles[t] {
            sum[v as usize - first_vertex] += area_normal;
        }
    }
    for (k, s) in sum.into_iter().enumerate() {
        mesh.normals[first_vertex + k] = s.normalize_or(Vec3::Z);
    }
}

/// The bytes of an accessor's elements: `(data, stride, element size)`, bounds checked.
fn accessor_bytes<'b>(
    accessor: &gltf::Accessor<'_>,
    buffers: &'b [Vec<u8>],
    components: usize,
) -> Result<(&'b [u8], usize), String> {
    if accessor.sparse().is_some() {
        return Err("sparse accessors are not supported".into());
    }
    let dims = match accessor.dimensions() {
        gltf::accessor::Dimensions::Scalar => 1,
        gltf::accessor::Dimensions::Vec2 => 2,
        gltf::accessor::Dimensions::Vec3 => 3,
        gltf::accessor::Dimensions::Vec4 => 4,
        _ => 0,
    };
    if dims != components {
        return Err(format!(
            "accessor {} has {:?} elements, expected {components} components",
            accessor.index(),
            accessor.dimensions()
        ));
    }
    let view = accessor
        .view()
        .ok_or_else(|| format!("accessor {} has no buffer view", accessor.index()))?;
    let buffer = &buffers[view.buffer().index()];
    let view_end = view
        .offset()
        .checked_add(view.length())
        .filter(|&end| end <= buffer.len())
        .ok_or_else(|| {
            format!(
                "buffer view {} (bytes {}..+{}) reaches past the end of buffer {} ({} bytes)",
                view.index(),
                view.offset(),
                view.length(),
                view.buffer().index(),
                buffer.len()
            )
        })?;
    let data = &buffer[view.offset()..view_end];
    let element = accessor.size();
    let stride = view.stride().unwrap_or(element);
    if stride < element {
        return Err(format!(
            "buffer view {} has byteStride {stride}, below the element size {element}",
            view.index()
        ));
    }
    let count = accessor.count();
    let needed = match count {
        0 => Some(0),
        n => (n - 1)
            .checked_mul(stride)
            .and_then(|b| b.checked_add(element))
            .and_then(|b| b.checked_add(accessor.offset())),
    };
    let data = needed
        .and_then(|end| data.get(accessor.offset()..end))
        .ok_or_else(|| {
            format!(
                "accessor {} ({count} elements from byte {}) reaches past the end of buffer view \
                 {} ({} bytes)",
                accessor.index(),
                accessor.offset(),
                view.index(),
                data.len()
            )
        })?;
    Ok((data, stride))
}

/// Reads a float attribute with `N` components: `FLOAT`, or normalized 8/16-bit integers when
/// `normalized_ok` (texture coordinates and the like).
fn read_floats<const N: usize>(
    accessor: &gltf::Accessor<'_>,
    buffers: &[Vec<u8>],
    normalized_ok: bool,
) -> Result<Vec<[f32; N]>, String> {
    use gltf::accessor::DataType;
    let (data, stride) = accessor_bytes(accessor, buffers, N)?;
    let kind = accessor.data_type();
    let decode: fn(&[u8]) -> f32 = match (kind, accessor.normalized()) {
        (DataType::F32, _) => |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        (DataType::U8, true) if normalized_ok => |b| f32::from(b[0]) / 255.0,
        (DataType::U16, true) if normalized_ok => {
            |b| f32::from(u16::from_le_bytes([b[0], b[1]])) / 65535.0
        }
        (DataType::I8, true) if normalized_ok => |b| (f32::from(b[0] as i8) / 127.0).max(-1.0),
        (DataType::I16, true) if normalized_ok => {
            |b| (f32::from(i16::from_le_bytes([b[0], b[1]])) / 32767.0).max(-1.0)
        }
        (kind, normalized) => {
            return Err(format!(
                "component type {kind:?}{} is not supported here",
                if normalized { " (normalized)" } else { "" }
            ))
        }
    };
    let size = kind.size();
    Ok((0..accessor.count())
        .map(|i| {
            let at = i * stride;
            std::array::from_fn(|c| decode(&data[at + c * size..]))
        })
        .collect())
}

/// Reads an index accessor: unsigned 8, 16 or 32-bit scalars.
fn read_indices(accessor: &gltf::Accessor<'_>, buffers: &[Vec<u8>]) -> Result<Vec<u32>, String> {
    use gltf::accessor::DataType;
    let (data, stride) = accessor_bytes(accessor, buffers, 1)?;
    let decode: fn(&[u8]) -> u32 = match accessor.data_type() {
        DataType::U8 => |b| u32::from(b[0]),
        DataType::U16 => |b| u32::from(u16::from_le_bytes([b[0], b[1]])),
        DataType::U32 => |b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        other => return Err(format!("component type {other:?} is not an index type")),
    };
    Ok((0..accessor.count())
        .map(|i| decode(&data[i * stride..]))
        .collect())
}

/// Returns glTF bytes with every external buffer and image (relative URI) embedded as a
/// base64 `data:` URI, read relative to `path`'s folder, so that the model is one
/// self-contained file; bytes without external files come back unchanged. A `.glb` stays a
/// `.glb` (its JSON chunk rewritten, binary chunk kept). What the client ships to the farm.
pub fn embed_external_files(bytes: &[u8], path: &Path) -> Result<Vec<u8>, SpeciesError> {
    let err = |message: String| parse_error(path, message);
    let base = path.parent().unwrap_or_else(|| Path::new("."));
    let (glb, mut json) = json_of(bytes).map_err(err)?;
    let mut total_bytes = bytes.len() as u64;
    let mut changed = false;
    for (list, default_mime) in [
        ("buffers", "application/octet-stream"),
        ("images", "image/png"),
    ] {
        let Some(items) = json.get_mut(list).and_then(Value::as_array_mut) else {
            continue;
        };
        for (i, item) in items.iter_mut().enumerate() {
            let Some(uri) = item.get("uri").and_then(Value::as_str) else {
                continue;
            };
            if uri.starts_with("data:") {
                continue;
            }
            let rel = relative_uri_path(uri).map_err(|m| err(format!("{list}[{i}]: {m}")))?;
            let file = base.join(&rel);
            let data = read_limited(&file)?;
            total_bytes += data.len() as u64;
            if total_bytes > MAX_GLTF_BYTES {
                return Err(err(format!(
                    "the model and its files hold more than the limit of {MAX_GLTF_BYTES} bytes"
                )));
            }
            let mime = item
                .get("mimeType")
                .and_then(Value::as_str)
                .unwrap_or(default_mime)
                .to_string();
            let encoded = base64::engine::general_purpose::STANDARD.encode(&data);
            item["uri"] = Value::String(format!("data:{mime};base64,{encoded}"));
            changed = true;
        }
    }
    if !changed {
        return Ok(bytes.to_vec());
    }
    let new_json = serde_json::to_vec(&json).map_err(|e| err(format!("cannot write JSON: {e}")))?;
    let bin_bytes = glb
        .as_ref()
        .and_then(|g| g.bin.as_ref())
        .map_or(0, |b| b.len() as u64);
    let embedded_bytes = new_json.len() as u64 + bin_bytes;
    if embedded_bytes > MAX_GLTF_BYTES {
        return Err(err(format!(
            "with its files embedded (base64) the model is {embedded_bytes} bytes, above the \
             limit of {MAX_GLTF_BYTES} bytes"
        )));
    }
    match glb {
        None => Ok(new_json),
        Some(glb) => {
            let out = gltf::Glb {
                header: glb.header,
                json: std::borrow::Cow::Owned(new_json),
                bin: glb.bin,
            };
            out.to_vec()
                .map_err(|e| err(format!("cannot write the .glb: {e}")))
        }
    }
}

/// The `.glb` container (if `bytes` is one) and the glTF JSON.
fn json_of(bytes: &[u8]) -> Result<(Option<gltf::Glb<'_>>, Value), String> {
    let glb = if bytes.starts_with(b"glTF") {
        Some(gltf::Glb::from_slice(bytes).map_err(|e| format!("not a valid .glb: {e}"))?)
    } else {
        None
    };
    let json_bytes: &[u8] = match &glb {
        Some(glb) => &glb.json,
        None => bytes,
    };
    let json =
        serde_json::from_slice(json_bytes).map_err(|e| format!("not valid glTF JSON: {e}"))?;
    Ok((glb, json))
}

/// The external files (relative URIs, as written) that a glTF's buffers and images name; empty
/// for a self-contained model. A farm worker reads glTF species only from their one embedded
/// blob and refuses a model that names other files (a client that did not embed them, or a
/// file naming the worker's own cached blobs).
pub fn external_uris(bytes: &[u8]) -> Result<Vec<String>, String> {
    let (_, json) = json_of(bytes)?;
    let mut uris = Vec::new();
    for list in ["buffers", "images"] {
        for item in json
            .get(list)
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            if let Some(uri) = item.get("uri").and_then(Value::as_str) {
                if !uri.starts_with("data:") {
                    uris.push(uri.to_string());
                }
            }
        }
    }
    Ok(uris)
}

#[cfg(test)]
mod tests;
