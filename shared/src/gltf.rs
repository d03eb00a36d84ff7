//! glTF 2.0 export: writes a scene's geometry as one binary `.glb` file that other tools
//! (Blender, other ray tracers) load as exactly the triangles sylva renders.
//!
//! Layout: one glTF mesh per species, written once, with up to two primitives: bark (opaque,
//! one-sided) and leaves (`alphaMode: MASK`, `alphaCutoff: 0.5`, `doubleSided: true`), each
//! with positions, normals, texture coordinates and `u32` indices, and its texture embedded as
//! PNG in a buffer view. Each instance is a node that references its species' mesh, with
//! translation, a rotation quaternion about z and a uniform scale. The scene's camera is a
//! perspective camera node. Samplers are nearest and repeating, as in sylva's texel lookup.
//!
//! **Up axis.** sylva is z-up, glTF is y-up. Coordinates are written unchanged (z-up) and all
//! instance nodes hang under one root node, `sylva_z_up_to_y_up`, that rotates by -90° about x
//! (quaternion `[-√½, 0, 0, √½]`), which maps sylva's +z to glTF's +y and +y to -z.

use std::io::{self, Write};

use glam::{Vec2, Vec3};
use image::ImageEncoder;
use serde_json::{json, Value};

use crate::mesh::{Mesh, Surface};
use crate::scene::Scene;
use crate::species::SpeciesModel;
use crate::texture::Texture;

const GLB_MAGIC: u32 = 0x4654_6C67;
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;
const NEAREST: u32 = 9728;
const REPEAT: u32 = 10497;

/// Writes `scene` as binary glTF. `species` must hold a model for every species of the scene
/// (matched by name, e.g. from [`crate::species::load`]); the error says which is missing.
pub fn write_glb(scene: &Scene, species: &[SpeciesModel], out: &mut impl Write) -> io::Result<()> {
    let (json, bin) = build(scene, species)?;
    let mut json_bytes = serde_json::to_vec(&json).map_err(io::Error::other)?;
    while json_bytes.len() % 4 != 0 {
        json_bytes.push(b' ');
    }
    let total = 12 + 8 + json_bytes.len() + 8 + bin.len();
    let total = u32::try_from(total).map_err(|_| {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("{total} bytes is above glb's 4 GiB limit"),
        )
    })?;
    out.write_all(&GLB_MAGIC.to_le_bytes())?;
    out.write_all(&2u32.to_le_bytes())?;
    out.write_all(&total.to_le_bytes())?;
    out.write_all(&(json_bytes.len() as u32).to_le_bytes())?;
    out.write_all(&CHUNK_JSON.to_le_bytes())?;
    out.write_all(&json_bytes)?;
    out.write_all(&(bin.len() as u32).to_le_bytes())?;
    out.write_all(&CHUNK_BIN.to_le_bytes())?;
    out.write_all(&bin)?;
    Ok(())
}

/// The binary chunk under construction, with its buffer views and accessors.
#[derive(Default)]
struct Buffers {
    bin: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

impl Buffers {
    fn view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let mut view =
            json!({ "buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len() });
        if let Some(target) = target {
            view["target"] = json!(target);
        }
        self.bin.extend_from_slice(bytes);
        self.views.push(view);
        self.views.len() - 1
    }

    fn accessor(
        &mut self,
        bytes: &[u8],
        target: u32,
        component: u32,
        count: usize,
        kind: &str,
    ) -> usize {
        let view = self.view(bytes, Some(target));
        self.accessors.push(
            json!({ "bufferView": view, "componentType": component, "count": count, "type": kind }),
        );
        self.accessors.len() - 1
    }

    fn vec3s(&mut self, values: &[Vec3], with_bounds: bool) -> usize {
        let bytes: Vec<u8> = values
            .iter()
            .flat_map(|v| v.to_array())
            .flat_map(f32::to_le_bytes)
            .collect();
        let index = self.accessor(&bytes, ARRAY_BUFFER, FLOAT, values.len(), "VEC3");
        if with_bounds {
            let lo = values
                .iter()
                .fold(Vec3::splat(f32::INFINITY), |a, &v| a.min(v));
            let hi = values
                .iter()
                .fold(Vec3::splat(f32::NEG_INFINITY), |a, &v| a.max(v));
            self.accessors[index]["min"] = json!(lo.to_array());
            self.accessors[index]["max"] = json!(hi.to_array());
        }
        index
    }

    fn vec2s(&mut self, values: &[Vec2]) -> usize {
        let bytes: Vec<u8> = values
            .iter()
            .flat_map(|v| v.to_array())
            .flat_map(f32::to_le_bytes)
            .collect();
        self.accessor(&bytes, ARRAY_BUFFER, FLOAT, values.len(), "VEC2")
    }

    fn indices(&mut self, triangles: &[[u32; 3]]) -> usize {
        let bytes: Vec<u8> = triangles
            .iter()
            .flatten()
            .flat_map(|i| i.to_le_bytes())
            .collect();
        self.accessor(
            &bytes,
            ELEMENT_ARRAY_BUFFER,
            UNSIGNED_INT,
            triangles.len() * 3,
            "SCALAR",
        )
    }
}

fn build(scene: &Scene, species: &[SpeciesModel]) -> io::Result<(Value, Vec<u8>)> {
    let mut buffers = Buffers::default();
    let mut meshes = Vec::new();
    let mut materials = Vec::new();
    let mut textures = Vec::new();
    let mut images = Vec::new();
    for def in &scene.species {
        let model = species.iter().find(|m| m.name == def.name).ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("no model given for species {:?}", def.name),
            )
        })?;
        let mut primitives = Vec::new();
        for surface in [Surface::Bark, Surface::Leaf] {
            let part = split_surface(&model.mesh, surface);
            if part.triangles.is_empty() {
                continue;
            }
            let texture = if surface == Surface::Leaf {
                &model.leaf_texture
            } else {
                &model.bark_texture
            };
            let png = encode_png(texture)?;
            let view = buffers.view(&png, None);
            images.push(json!({ "bufferView": view, "mimeType": "image/png" }));
            textures.push(json!({ "source": images.len() - 1, "sampler": 0 }));
            let mut material = json!({
                "name": format!("{}_{}", def.name, if surface == Surface::Leaf { "leaf" } else { "bark" }),
                "pbrMetallicRoughness": {
                    "baseColorTexture": { "index": textures.len() - 1 },
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.9,
                },
            });
            if surface == Surface::Leaf {
                material["alphaMode"] = json!("MASK");
                material["alphaCutoff"] = json!(0.5);
                material["doubleSided"] = json!(true);
            }
            materials.push(material);
            let position = buffers.vec3s(&part.positions, true);
            let normal = buffers.vec3s(&part.normals, false);
            let texcoord = buffers.vec2s(&part.uvs);
            let indices = buffers.indices(&part.triangles);
            primitives.push(json!({
                "attributes": { "POSITION": position, "NORMAL": normal, "TEXCOORD_0": texcoord },
                "indices": indices,
                "material": materials.len() - 1,
                "mode": 4,
            }));
        }
        if primitives.is_empty() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("species {:?} has no triangles", def.name),
            ));
        }
        meshes.push(json!({ "name": def.name, "primitives": primitives }));
    }
    let mut nodes = vec![json!({
        "name": "sylva_z_up_to_y_up",
        "rotation": [-std::f32::consts::FRAC_1_SQRT_2, 0.0, 0.0, std::f32::consts::FRAC_1_SQRT_2],
        "children": (1..=scene.instances.len() + 1).collect::<Vec<_>>(),
    })];
    for (i, inst) in scene.instances.iter().enumerate() {
        let mesh = scene.species_index(&inst.species).ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("instance {i} names unknown species {:?}", inst.species),
            )
        })?;
        let half_angle = 0.5 * inst.rotation_deg.to_radians();
        nodes.push(json!({
            "name": format!("{}_{i}", inst.species),
            "mesh": mesh,
            "translation": inst.position,
            "rotation": [0.0, 0.0, half_angle.sin(), half_angle.cos()],
            "scale": [inst.scale, inst.scale, inst.scale],
        }));
    }
    nodes.push(camera_node(scene));
    let Buffers {
        bin,
        views,
        accessors,
    } = buffers;
    let mut json = json!({
        "asset": { "version": "2.0", "generator": concat!("sylva ", env!("CARGO_PKG_VERSION")) },
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": nodes,
        "cameras": [camera_json(scene)],
        "meshes": meshes,
        "materials": materials,
        "textures": textures,
        "images": images,
        "samplers": [{ "magFilter": NEAREST, "minFilter": NEAREST, "wrapS": REPEAT, "wrapT": REPEAT }],
        "accessors": accessors,
        "bufferViews": views,
    });
    if !bin.is_empty() {
        json["buffers"] = json!([{ "byteLength": bin.len() }]);
    }
    let mut bin = bin;
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    Ok((json, bin))
}

/// The scene's pinhole camera as a glTF perspective camera.
fn camera_json(scene: &Scene) -> Value {
    let c = &scene.camera;
    json!({
        "name": "sylva_camera",
        "type": "perspective",
        "perspective": {
            "yfov": c.vertical_fov_deg.to_radians(),
            "aspectRatio": c.width as f32 / c.height as f32,
            "znear": 0.05,
        },
    })
}

/// The node that places the camera (in sylva's z-up frame, under the root): glTF cameras look
/// down their local -z with +y up, so the local axes map to (right, up, -forward).
fn camera_node(scene: &Scene) -> Value {
    let eye = Vec3::from(scene.camera.position);
    let forward = (Vec3::from(scene.camera.look_at) - eye).normalize_or(Vec3::Y);
    let right = forward.cross(Vec3::Z).normalize_or(Vec3::X);
    let up = right.cross(forward);
    let rotation = glam::Quat::from_mat3(&glam::Mat3::from_cols(right, up, -forward)).normalize();
    json!({
        "name": "sylva_camera",
        "camera": 0,
        "translation": eye.to_array(),
        "rotation": rotation.to_array(),
    })
}

/// The triangles of one surface kind with only the vertices they use, re-indexed.
fn split_surface(mesh: &Mesh, surface: Surface) -> Mesh {
    let mut remap = vec![u32::MAX; mesh.positions.len()];
    let mut part = Mesh::default();
    for (tri, &s) in mesh.triangles.iter().zip(&mesh.surfaces) {
        if s != surface {
            continue;
        }
        let corners = tri.map(|v| {
            let v = v as usize;
            if remap[v] == u32::MAX {
                remap[v] = part.push_vertex(mesh.positions[v], mesh.normals[v], mesh.uvs[v]);
            }
            remap[v]
        });
        part.push_triangle(corners, surface);
    }
    part
}

fn encode_png(texture: &Texture) -> io::Result<Vec<u8>> {
    let mut png = Vec::new();
    let bytes: Vec<u8> = texture.texels.iter().flatten().copied().collect();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(
            &bytes,
            texture.width,
            texture.height,
            image::ExtendedColorType::Rgba8,
        )
        .map_err(io::Error::other)?;
    Ok(png)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Camera, InstanceDef, ProceduralRecipe, SpeciesDef};

    /// Splits a glb into its JSON and binary chunks, checking the header on the way.
    fn parse_glb(bytes: &[u8]) -> (Value, &[u8]) {
        let word = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
        assert_eq!(word(0), GLB_MAGIC);
        assert_eq!(word(4), 2);
        assert_eq!(word(8) as usize, bytes.len());
        let json_len = word(12) as usize;
        assert_eq!(word(16), CHUNK_JSON);
        assert_eq!(json_len % 4, 0);
        let json: Value =
            serde_json::from_slice(&bytes[20..20 + json_len]).expect("valid JSON chunk");
        let bin_at = 20 + json_len;
        let bin_len = word(bin_at) as usize;
        assert_eq!(word(bin_at + 4), CHUNK_BIN);
        assert_eq!(bin_at + 8 + bin_len, bytes.len());
        (json, &bytes[bin_at + 8..])
    }

    fn two_species_scene() -> (Scene, Vec<SpeciesModel>) {
        let maple = crate::species::generate(&ProceduralRecipe {
            preset: "red_maple".into(),
            seed: 1,
        })
        .expect("preset generates");
        let mut stick = maple.clone();
        stick.name = "stick".into();
        stick.mesh = Mesh::default();
        let a = stick.mesh.push_vertex(Vec3::ZERO, Vec3::Y, Vec2::ZERO);
        let b = stick.mesh.push_vertex(Vec3::X, Vec3::Y, Vec2::X);
        let c = stick.mesh.push_vertex(Vec3::Z, Vec3::Y, Vec2::Y);
        stick.mesh.push_triangle([a, b, c], Surface::Bark);
        let def = |name: &str| SpeciesDef {
            name: name.into(),
            procedural: Some(ProceduralRecipe {
                preset: "red_maple".into(),
                seed: 1,
            }),
            mesh: None,
            gltf: None,
        };
        let inst = |species: &str, x: f32, rotation_deg: f32| InstanceDef {
            species: species.into(),
            position: [x, 2.0, 0.0],
            rotation_deg,
            scale: 1.1,
        };
        let scene = Scene {
            species: vec![def("red_maple"), def("stick")],
            instances: vec![
                inst("red_maple", 0.0, 0.0),
                inst("stick", 5.0, 90.0),
                inst("red_maple", -5.0, 30.0),
            ],
            sun: Default::default(),
            sky: Default::default(),
            ground: Default::default(),
            lighting: Default::default(),
            sequence: None,
            camera: Camera {
                position: [0.0, -10.0, 2.0],
                look_at: [0.0, 0.0, 5.0],
                vertical_fov_deg: 50.0,
                width: 64,
                height: 32,
            },
            render: Default::default(),
        };
        (scene, vec![stick, maple])
    }

    #[test]
    fn glb_holds_one_mesh_per_species_one_node_per_instance_and_consistent_accessors() {
        let (scene, models) = two_species_scene();
        let mut bytes = Vec::new();
        write_glb(&scene, &models, &mut bytes).expect("export succeeds");
        let (json, bin) = parse_glb(&bytes);
        let nodes = json["nodes"].as_array().expect("nodes");
        assert_eq!(
            nodes.len(),
            scene.instances.len() + 2,
            "a root, one node per instance and the camera"
        );
        assert_eq!(
            nodes[0]["children"].as_array().map(Vec::len),
            Some(scene.instances.len() + 1)
        );
        let instance_nodes = nodes.iter().filter(|n| n.get("mesh").is_some()).count();
        assert_eq!(instance_nodes, scene.instances.len());
        // The camera node looks from the eye towards look_at: its local -z, rotated.
        let camera = nodes.last().expect("camera node");
        assert_eq!(camera["camera"], 0);
        let q: Vec<f32> = camera["rotation"]
            .as_array()
            .expect("rotation")
            .iter()
            .filter_map(Value::as_f64)
            .map(|x| x as f32)
            .collect();
        let view = glam::Quat::from_xyzw(q[0], q[1], q[2], q[3]) * Vec3::NEG_Z;
        let expected =
            (Vec3::from(scene.camera.look_at) - Vec3::from(scene.camera.position)).normalize();
        assert!(
            view.distance(expected) < 1e-4,
            "camera looks along {view}, expected {expected}"
        );
        let meshes = json["meshes"].as_array().expect("meshes");
        assert_eq!(meshes.len(), scene.species.len());
        assert_eq!(
            json["buffers"][0]["byteLength"].as_u64(),
            Some(bin.len() as u64)
        );

        // Every buffer view lies inside the buffer.
        for view in json["bufferViews"].as_array().expect("views") {
            let end = view["byteOffset"].as_u64().expect("offset")
                + view["byteLength"].as_u64().expect("length");
            assert!(end as usize <= bin.len());
        }
        // Every accessor fills its (tightly packed) buffer view exactly.
        let accessors = json["accessors"].as_array().expect("accessors");
        for accessor in accessors {
            let view =
                &json["bufferViews"][accessor["bufferView"].as_u64().expect("view") as usize];
            let components = match accessor["type"].as_str().expect("type") {
                "SCALAR" => 1,
                "VEC2" => 2,
                "VEC3" => 3,
                other => panic!("unexpected accessor type {other}"),
            };
            let count = accessor["count"].as_u64().expect("count");
            assert_eq!(view["byteLength"].as_u64(), Some(count * components * 4));
        }
        // Accessor counts match the species' vertex and index counts, surface by surface.
        for (mesh_json, def) in meshes.iter().zip(&scene.species) {
            let model = models.iter().find(|m| m.name == def.name).expect("model");
            let primitives = mesh_json["primitives"].as_array().expect("primitives");
            let mut triangles = 0;
            for primitive in primitives {
                let count = |a: &Value| {
                    accessors[a.as_u64().expect("index") as usize]["count"]
                        .as_u64()
                        .expect("count")
                };
                let vertices = count(&primitive["attributes"]["POSITION"]);
                assert_eq!(count(&primitive["attributes"]["NORMAL"]), vertices);
                assert_eq!(count(&primitive["attributes"]["TEXCOORD_0"]), vertices);
                let indices = count(&primitive["indices"]);
                assert_eq!(indices % 3, 0);
                triangles += indices / 3;
                let position = &accessors
                    [primitive["attributes"]["POSITION"].as_u64().expect("index") as usize];
                assert!(position["min"].is_array() && position["max"].is_array());
            }
            assert_eq!(
                triangles as usize,
                model.mesh.triangle_count(),
                "{}",
                def.name
            );
        }
        let maple = &meshes[0]["primitives"];
        assert_eq!(
            maple.as_array().map(Vec::len),
            Some(2),
            "bark and leaf primitives"
        );
        let vertices: u64 = maple
            .as_array()
            .expect("primitives")
            .iter()
            .map(|p| {
                accessors[p["attributes"]["POSITION"].as_u64().expect("index") as usize]["count"]
                    .as_u64()
                    .expect("count")
            })
            .sum();
        assert_eq!(vertices as usize, models[1].mesh.positions.len());
    }

    #[test]
    fn glb_passes_the_gltf_crates_validation_and_reads_back_every_triangle() {
        let (scene, models) = two_species_scene();
        let mut bytes = Vec::new();
        write_glb(&scene, &models, &mut bytes).expect("export succeeds");
        // An independent, maintained reader: it parses the container and validates the document
        // (indices in range, accessor types, required fields) before it hands anything out.
        let glb = gltf::Gltf::from_slice(&bytes)
            .unwrap_or_else(|e| panic!("the gltf crate rejects the export: {e}"));
        let bin = glb.blob.as_deref().expect("a binary chunk");
        assert_eq!(glb.document.meshes().count(), models.len());
        for mesh in glb.document.meshes() {
            let model = models
                .iter()
                .find(|m| Some(m.name.as_str()) == mesh.name())
                .unwrap_or_else(|| panic!("mesh {:?} names no species", mesh.name()));
            let mut triangles = 0;
            for primitive in mesh.primitives() {
                assert_eq!(primitive.mode(), gltf::mesh::Mode::Triangles);
                let reader = primitive.reader(|b| (b.index() == 0).then_some(bin));
                let positions: Vec<[f32; 3]> =
                    reader.read_positions().expect("positions").collect();
                let indices: Vec<u32> =
                    reader.read_indices().expect("indices").into_u32().collect();
                assert!(indices.iter().all(|&i| (i as usize) < positions.len()));
                assert_eq!(
                    reader.read_normals().expect("normals").count(),
                    positions.len()
                );
                let uvs = reader.read_tex_coords(0).expect("texture coordinates");
                assert_eq!(uvs.into_f32().count(), positions.len());
                assert_eq!(indices.len() % 3, 0);
                triangles += indices.len() / 3;
            }
            assert_eq!(
                triangles,
                model.mesh.triangles.len(),
                "species {}",
                model.name
            );
        }
        let instances = glb.document.nodes().filter(|n| n.mesh().is_some()).count();
        assert_eq!(instances, scene.instances.len());
        assert_eq!(glb.document.cameras().count(), 1);
    }

    #[test]
    fn glb_leaf_material_is_masked_and_two_sided_and_textures_are_embedded_pngs() {
        let (scene, models) = two_species_scene();
        let mut bytes = Vec::new();
        write_glb(&scene, &models, &mut bytes).expect("export succeeds");
        let (json, bin) = parse_glb(&bytes);
        let leaf = json["materials"]
            .as_array()
            .expect("materials")
            .iter()
            .find(|m| m["name"] == "red_maple_leaf")
            .expect("a leaf material");
        assert_eq!(leaf["alphaMode"], "MASK");
        assert_eq!(leaf["alphaCutoff"], 0.5);
        assert_eq!(leaf["doubleSided"], true);
        for image_json in json["images"].as_array().expect("images") {
            let view =
                &json["bufferViews"][image_json["bufferView"].as_u64().expect("view") as usize];
            let at = view["byteOffset"].as_u64().expect("offset") as usize;
            let len = view["byteLength"].as_u64().expect("length") as usize;
            let decoded = image::load_from_memory(&bin[at..at + len]).expect("a PNG");
            assert_eq!(decoded.width(), crate::species::textures::LEAF_TEXTURE_PX);
        }
        // Instance 1: rotated 90° about z, scaled, translated; all under the z-up root.
        let node = &json["nodes"][2];
        assert_eq!(node["mesh"], 1);
        let q: Vec<f64> = node["rotation"]
            .as_array()
            .expect("rotation")
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        assert!(
            (q[2] - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-6
                && (q[3] - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-6
        );
        assert_eq!(node["translation"][0], 5.0);
        assert!(
            (json["nodes"][0]["rotation"][0].as_f64().expect("x")
                + std::f64::consts::FRAC_1_SQRT_2)
                .abs()
                < 1e-6
        );
    }

    #[test]
    fn glb_export_names_a_species_without_a_model() {
        let (scene, mut models) = two_species_scene();
        models.retain(|m| m.name != "stick");
        let e = write_glb(&scene, &models, &mut Vec::new()).expect_err("stick has no model");
        assert!(e.to_string().contains("\"stick\""), "{e}");
    }
}
