//! Tests of the glTF species reader: hand-written files built here (JSON plus a buffer and PNG
//! images made in the test), sylva's own export read back, and the refusals.

use super::*;
use image::ImageEncoder;
use serde_json::json;

/// A glTF under construction: JSON and one binary buffer.
struct Doc {
    json: Value,
    bin: Vec<u8>,
}

impl Doc {
    fn new() -> Self {
        Self {
            json: json!({
                "asset": { "version": "2.0" },
                "scene": 0,
                "scenes": [{ "nodes": [] }],
                "nodes": [], "meshes": [], "materials": [], "accessors": [], "bufferViews": [],
            }),
            bin: Vec::new(),
        }
    }

    fn push(&mut self, list: &str, item: Value) -> usize {
        let items = self.json[list].as_array_mut().expect("a list");
        items.push(item);
        items.len() - 1
    }

    fn view(&mut self, bytes: &[u8]) -> usize {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let view = json!({ "buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len() });
        self.bin.extend_from_slice(bytes);
        self.push("bufferViews", view)
    }

    fn floats(&mut self, values: &[f32], kind: &str, count: usize) -> usize {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = self.view(&bytes);
        self.push(
            "accessors",
            json!({ "bufferView": view, "componentType": 5126, "count": count, "type": kind }),
        )
    }

    fn vec3s(&mut self, values: &[[f32; 3]]) -> usize {
        let flat: Vec<f32> = values.iter().flatten().copied().collect();
        let index = self.floats(&flat, "VEC3", values.len());
        let lo = values.iter().fold([f32::MAX; 3], |a, v| {
            std::array::from_fn(|c| a[c].min(v[c]))
        });
        let hi = values.iter().fold([f32::MIN; 3], |a, v| {
            std::array::from_fn(|c| a[c].max(v[c]))
        });
        self.json["accessors"][index]["min"] = json!(lo);
        self.json["accessors"][index]["max"] = json!(hi);
        index
    }

    fn vec2s(&mut self, values: &[[f32; 2]]) -> usize {
        let flat: Vec<f32> = values.iter().flatten().copied().collect();
        self.floats(&flat, "VEC2", values.len())
    }

    fn u16_indices(&mut self, values: &[u16]) -> usize {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = self.view(&bytes);
        self.push(
            "accessors",
            json!({ "bufferView": view, "componentType": 5123, "count": values.len(), "type": "SCALAR" }),
        )
    }

    /// Adds a PNG image held in the buffer and a texture of it; returns the texture index.
    fn png_texture(&mut self, width: u32, height: u32, texels: &[[u8; 4]]) -> usize {
        let png = png_bytes(width, height, texels);
        let view = self.view(&png);
        if self.json.get("images").is_none() {
            self.json["images"] = json!([]);
            self.json["textures"] = json!([]);
        }
        let image = self.push(
            "images",
            json!({ "bufferView": view, "mimeType": "image/png" }),
        );
        self.push("textures", json!({ "source": image }))
    }

    /// The document as a `.glb`.
    fn glb(&self) -> Vec<u8> {
        let mut json = self.json.clone();
        json["buffers"] = json!([{ "byteLength": self.bin.len() }]);
        let mut bin = self.bin.clone();
        while !bin.len().is_multiple_of(4) {
            bin.push(0);
        }
        gltf::Glb {
            header: gltf::binary::Header {
                magic: *b"glTF",
                version: 2,
                length: 0,
            },
            json: std::borrow::Cow::Owned(serde_json::to_vec(&json).expect("JSON")),
            bin: Some(std::borrow::Cow::Owned(bin)),
        }
        .to_vec()
        .expect("a glb")
    }

    /// The document as `.gltf` JSON with its buffer inline as a data URI.
    fn embedded_gltf(&self) -> Vec<u8> {
        let mut json = self.json.clone();
        let encoded = base64::engine::general_purpose::STANDARD.encode(&self.bin);
        json["buffers"] = json!([{
            "byteLength": self.bin.len(),
            "uri": format!("data:application/octet-stream;base64,{encoded}"),
        }]);
        serde_json::to_vec(&json).expect("JSON")
    }
}

fn png_bytes(width: u32, height: u32, texels: &[[u8; 4]]) -> Vec<u8> {
    let mut png = Vec::new();
    let bytes: Vec<u8> = texels.iter().flatten().copied().collect();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&bytes, width, height, image::ExtendedColorType::Rgba8)
        .expect("PNG encodes");
    png
}

/// The leaf texture's texels: alpha 255, 120 and 90.
const LEAF_TEXELS: [[u8; 4]; 3] = [[200, 100, 50, 255], [200, 100, 50, 120], [200, 100, 50, 90]];

/// The test model: a leaf quad (MASK, cutoff 0.3, factor (0.5, 1, 1, 0.8), a 3×1 PNG) under a
/// parent node translated by (1, 2, 3) and turned 90° about y, in a child node scaled by 2; and
/// a bark triangle (OPAQUE, no texture, factor (0.2, 0.4, 0.6)) without normals or texture
/// coordinates, not indexed, in a node whose matrix translates by (0, 0, 5).
fn test_doc() -> Doc {
    let mut doc = Doc::new();
    let quad = doc.vec3s(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
    ]);
    let quad_normals = doc.vec3s(&[[0.0, 0.0, 1.0]; 4]);
    let quad_uvs = doc.vec2s(&[[0.1, 0.5], [0.5, 0.5], [0.5, 0.9], [0.9, 0.9]]);
    let quad_indices = doc.u16_indices(&[0, 1, 2, 0, 2, 3]);
    let leaf_texture = doc.png_texture(3, 1, &LEAF_TEXELS);
    let leaf = doc.push(
        "materials",
        json!({
            "name": "leaf",
            "alphaMode": "MASK",
            "alphaCutoff": 0.3,
            "doubleSided": true,
            "pbrMetallicRoughness": {
                "baseColorFactor": [0.5, 1.0, 1.0, 0.8],
                "baseColorTexture": { "index": leaf_texture },
            },
        }),
    );
    let bark = doc.push(
        "materials",
        json!({ "name": "bark", "pbrMetallicRoughness": { "baseColorFactor": [0.2, 0.4, 0.6, 1.0] } }),
    );
    let triangle = doc.vec3s(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    let leaf_mesh = doc.push(
        "meshes",
        json!({ "name": "leaves", "primitives": [{
            "attributes": { "POSITION": quad, "NORMAL": quad_normals, "TEXCOORD_0": quad_uvs },
            "indices": quad_indices,
            "material": leaf,
        }]}),
    );
    let bark_mesh = doc.push(
        "meshes",
        json!({ "name": "trunk", "primitives": [{ "attributes": { "POSITION": triangle }, "material": bark }] }),
    );
    let half = std::f32::consts::FRAC_PI_4;
    let child = doc.push(
        "nodes",
        json!({ "mesh": leaf_mesh, "scale": [2.0, 2.0, 2.0] }),
    );
    let parent = doc.push(
        "nodes",
        json!({
            "translation": [1.0, 2.0, 3.0],
            "rotation": [0.0, half.sin(), 0.0, half.cos()],
            "children": [child],
        }),
    );
    let trunk = doc.push(
        "nodes",
        json!({ "mesh": bark_mesh, "matrix": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,5,1] }),
    );
    doc.json["scenes"][0]["nodes"] = json!([parent, trunk]);
    doc
}

/// Where a glTF point of the leaf quad lands in sylva: scaled by 2, turned 90° about y
/// ((x, y, z) → (z, y, -x)), moved by (1, 2, 3), then y-up to z-up ((x, y, z) → (x, -z, y)).
fn expected_leaf_position(p: [f32; 3]) -> Vec3 {
    let s = [2.0 * p[0], 2.0 * p[1], 2.0 * p[2]];
    let r = [s[2], s[1], -s[0]];
    let t = [r[0] + 1.0, r[1] + 2.0, r[2] + 3.0];
    Vec3::new(t[0], -t[2], t[1])
}

fn check_test_model(model: &GltfSpecies) {
    let mesh = &model.mesh;
    mesh.check().expect("consistent mesh");
    assert_eq!(mesh.triangle_count(), 3);
    assert_eq!(
        mesh.surfaces,
        vec![Surface::Leaf, Surface::Leaf, Surface::Bark]
    );
    let quad = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
    ];
    for (v, p) in quad.iter().enumerate() {
        let got = mesh.positions[v];
        let want = expected_leaf_position(*p);
        assert!(
            (got - want).length() < 1e-5,
            "leaf vertex {v}: {got} != {want}"
        );
        // The file's +z normal, turned about y, points along glTF +x, which is sylva's +x.
        assert!(
            (mesh.normals[v] - Vec3::X).length() < 1e-5,
            "{}",
            mesh.normals[v]
        );
    }
    assert_eq!(mesh.uvs[1], Vec2::new(0.5, 0.5));
    // The bark triangle: glTF (x, y, z + 5) → sylva (x, -(z + 5), y), normal computed.
    let bark = mesh.triangle_positions(2);
    assert_eq!(
        bark,
        [
            Vec3::new(0.0, -5.0, 0.0),
            Vec3::new(1.0, -5.0, 0.0),
            Vec3::new(0.0, -5.0, 1.0)
        ]
    );
    for &v in &mesh.triangles[2] {
        assert!((mesh.normals[v as usize] - Vec3::NEG_Y).length() < 1e-6);
        assert_eq!(mesh.uvs[v as usize], Vec2::splat(0.5));
    }
    // Leaf texels: red × 0.5 in linear light; alpha × 0.8 thresholded at 0.3 to 255 or 0 —
    // 120/255 · 0.8 = 0.38 stays solid although 120 is below sylva's 128, 90/255 · 0.8 = 0.28
    // becomes a hole.
    let red = linear_to_srgb8(srgb_to_linear(200) * 0.5);
    assert_ne!(red, 200);
    assert_eq!(
        model.leaf_texture.texels,
        vec![[red, 100, 50, 255], [red, 100, 50, 255], [red, 100, 50, 0]]
    );
    // Bark: a solid texture of its factor, in sRGB.
    assert_eq!(
        model.bark_texture,
        Texture::solid([
            linear_to_srgb8(0.2),
            linear_to_srgb8(0.4),
            linear_to_srgb8(0.6),
            255
        ])
    );
    assert_eq!(model.materials.len(), 2);
    assert_eq!(model.materials[0].name, "leaf");
    assert_eq!(model.materials[0].alpha_mode, "MASK");
    assert_eq!(model.materials[0].alpha_cutoff, Some(0.3));
    assert_eq!(model.materials[0].texture_size_px, Some([3, 1]));
    assert_eq!(model.materials[0].triangles, 2);
    assert_eq!(model.materials[1].surface, Surface::Bark);
    assert_eq!(model.materials[1].texture_size_px, None);
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sylva-gltf-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

#[test]
fn glb_with_node_hierarchy_mask_and_factors_reads_to_z_up_mesh_and_baked_textures() {
    let bytes = test_doc().glb();
    let model = read_gltf(&bytes, Path::new("tree.glb"), None).expect("valid glb");
    check_test_model(&model);
}

#[test]
fn gltf_with_external_bin_and_png_reads_the_same_and_embeds_to_one_self_contained_file() {
    let mut doc = test_doc();
    // Move the image out of the buffer into its own file, the buffer into a .bin.
    let dir = temp_dir("external");
    std::fs::create_dir_all(dir.join("tex")).expect("dir");
    std::fs::write(
        dir.join("tex/leaf image.png"),
        png_bytes(3, 1, &LEAF_TEXELS),
    )
    .expect("png");
    doc.json["images"][0] = json!({ "uri": "tex/leaf%20image.png" });
    std::fs::write(dir.join("tree.bin"), &doc.bin).expect("bin");
    doc.json["buffers"] = json!([{ "byteLength": doc.bin.len(), "uri": "tree.bin" }]);
    let path = dir.join("tree.gltf");
    let text = serde_json::to_vec(&doc.json).expect("JSON");
    std::fs::write(&path, &text).expect("gltf");
    let model = read_gltf_file(&path).expect("external files resolve next to the .gltf");
    check_test_model(&model);
    // Without a resolver (as on a worker), external files are refused, naming the URI.
    let e = read_gltf(&text, &path, None).expect_err("no resolver");
    assert!(e.to_string().contains("\"tree.bin\""), "{e}");
    // Embedded, the file reads alone.
    let embedded = embed_external_files(&text, &path).expect("embeds");
    assert!(!String::from_utf8_lossy(&embedded).contains("tree.bin"));
    let again = read_gltf(&embedded, Path::new("elsewhere"), None).expect("self-contained");
    check_test_model(&again);
    assert_eq!(again.mesh, model.mesh);
    // A .glb without external files is shipped as it is.
    let glb = test_doc().glb();
    assert_eq!(
        embed_external_files(&glb, &path).expect("nothing to embed"),
        glb
    );
    std::fs::remove_dir_all(&dir).expect("clean up");
}

#[test]
fn uris_outside_the_model_folder_or_with_a_scheme_are_refused() {
    for uri in [
        "../tree.bin",
        "/etc/tree.bin",
        "http://example.com/t.bin",
        "file:///t.bin",
        "a\\b",
    ] {
        let e = relative_uri_path(uri).expect_err(uri);
        assert!(
            e.contains(uri) || e.contains(&uri.replace('\\', "\\\\")),
            "{e}"
        );
    }
    assert_eq!(
        relative_uri_path("a/b%20c.bin").expect("relative"),
        Path::new("a/b c.bin")
    );
    let mut doc = test_doc();
    doc.json["buffers"] = json!([{ "byteLength": doc.bin.len(), "uri": "../tree.bin" }]);
    let text = serde_json::to_vec(&doc.json).expect("JSON");
    let e = embed_external_files(&text, Path::new("m/tree.gltf")).expect_err("escapes");
    assert!(e.to_string().contains("leaves the model's folder"), "{e}");
}

#[test]
fn embedded_data_uri_gltf_reads_like_the_glb() {
    let doc = test_doc();
    let a = read_gltf(&doc.embedded_gltf(), Path::new("t.gltf"), None).expect("valid");
    let b = read_gltf(&doc.glb(), Path::new("t.glb"), None).expect("valid");
    assert_eq!(a.mesh, b.mesh);
    assert_eq!(a.leaf_texture, b.leaf_texture);
}

#[test]
fn a_negative_scale_flips_the_winding_so_the_normal_side_stays_counter_clockwise() {
    let mut doc = test_doc();
    doc.json["nodes"][2]["matrix"] = json!([-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 5, 1]);
    let model = read_gltf(&doc.glb(), Path::new("t.glb"), None).expect("valid");
    let [a, b, c] = model.mesh.triangle_positions(2);
    let face = (b - a).cross(c - a);
    // Mirrored in x, the triangle's file winding would face +y; flipped it faces -y, like
    // its computed normals.
    assert!(face.y < 0.0, "{face}");
    for &v in &model.mesh.triangles[2] {
        assert!(model.mesh.normals[v as usize].dot(face) > 0.0);
    }
}

/// Two leaf materials, one textured (MASK), one a solid red factor (BLEND), on a triangle whose
/// texture coordinates start in the repeat cell u ∈ [2, 3] and reach `uv_far` in u.
fn two_leaf_materials(uv_far: f32) -> Doc {
    let mut doc = Doc::new();
    let p = doc.vec3s(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    let uv = doc.vec2s(&[[2.2, 0.2], [uv_far, 0.2], [2.2, 0.6]]);
    let texture = doc.png_texture(
        2,
        2,
        &[
            [10, 200, 10, 255],
            [10, 200, 10, 0],
            [10, 200, 10, 255],
            [10, 200, 10, 255],
        ],
    );
    let a = doc.push(
        "materials",
        json!({ "name": "needles", "alphaMode": "MASK",
        "pbrMetallicRoughness": { "baseColorTexture": { "index": texture } } }),
    );
    let b = doc.push(
        "materials",
        json!({ "name": "petals", "alphaMode": "BLEND",
        "pbrMetallicRoughness": { "baseColorFactor": [1.0, 0.0, 0.0, 1.0] } }),
    );
    let mesh = doc.push(
        "meshes",
        json!({ "primitives": [
            { "attributes": { "POSITION": p, "TEXCOORD_0": uv }, "material": a },
            { "attributes": { "POSITION": p, "TEXCOORD_0": uv }, "material": b },
        ]}),
    );
    let node = doc.push("nodes", json!({ "mesh": mesh }));
    doc.json["scenes"][0]["nodes"] = json!([node]);
    doc
}

#[test]
fn several_leaf_materials_share_an_atlas_and_each_triangle_samples_its_own_region() {
    // Corners at u = 2.2 and 2.9 in one cell: shifted by the cell, they sample the same texels.
    let doc = two_leaf_materials(2.9);
    let model = read_gltf(&doc.glb(), Path::new("t.glb"), None).expect("valid");
    let atlas = &model.leaf_texture;
    assert_eq!((atlas.width, atlas.height), (2, 3));
    for t in 0..2 {
        for (k, &v) in model.mesh.triangles[t].iter().enumerate() {
            let uv = model.mesh.uvs[v as usize];
            let want = match (t, k) {
                // needles (2.2, 0.2) is texel (0, 0), (2.9, 0.2) texel (1, 0): a hole.
                (0, 1) => [10, 200, 10, 0],
                (0, _) => [10, 200, 10, 255],
                _ => [255, 0, 0, 255],
            };
            assert_eq!(atlas.texel(uv), want, "triangle {t} corner {k} at {uv}");
        }
    }
}

#[test]
fn atlas_triangles_crossing_a_repeat_cell_are_refused_naming_mesh_primitive_and_material() {
    let e = read_gltf(&two_leaf_materials(3.7).glb(), Path::new("t.glb"), None)
        .expect_err("u from 2.2 to 3.7 repeats");
    let text = e.to_string();
    for part in ["t.glb", "mesh 0, primitive 0", "\"needles\"", "atlas"] {
        assert!(text.contains(part), "{part}: {text}");
    }
    // With one leaf material, repeating is fine.
    let mut doc = two_leaf_materials(3.7);
    doc.json["meshes"][0]["primitives"]
        .as_array_mut()
        .expect("list")
        .pop();
    read_gltf(&doc.glb(), Path::new("t.glb"), None).expect("one material repeats");
}

/// A quad (two triangles sharing two vertices) of two leaf materials whose texture coordinates
/// fill the repeat cell u ∈ [2, 3], v ∈ [0, 1] to its edges.
fn shared_vertex_quad_of_two_materials() -> Doc {
    let mut doc = two_leaf_materials(2.9);
    let p = doc.vec3s(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
    ]);
    let uv = doc.vec2s(&[[2.0, 0.0], [3.0, 0.0], [2.0, 1.0], [3.0, 1.0]]);
    let indices = doc.u16_indices(&[0, 1, 2, 2, 1, 3]);
    for primitive in doc.json["meshes"][0]["primitives"]
        .as_array_mut()
        .expect("list")
    {
        primitive["attributes"] = json!({ "POSITION": p, "TEXCOORD_0": uv });
        primitive["indices"] = json!(indices);
    }
    doc
}

#[test]
fn atlas_coordinates_of_shared_vertices_and_cell_edges_stay_in_their_own_region() {
    let model = read_gltf(
        &shared_vertex_quad_of_two_materials().glb(),
        Path::new("t.glb"),
        None,
    )
    .expect("each triangle lies in one cell");
    let atlas = &model.leaf_texture;
    assert_eq!(
        (atlas.width, atlas.height),
        (2, 3),
        "2×2 texture over 1×1 red"
    );
    // The quad's corners in the file: (2,0) (3,0) (2,1) (3,1), i.e. texels (0,0) (1,0) (0,1)
    // (1,1) of the needles texture, whose texel (1, 0) is a hole.
    let texel_of_corner = |uv_file: Vec2| -> [u8; 4] {
        match (uv_file.x > 2.5, uv_file.y > 0.5) {
            (true, false) => [10, 200, 10, 0],
            _ => [10, 200, 10, 255],
        }
    };
    let file_uvs = [
        Vec2::new(2.0, 0.0),
        Vec2::new(3.0, 0.0),
        Vec2::new(2.0, 1.0),
        Vec2::new(3.0, 1.0),
    ];
    let file_corners = [[0usize, 1, 2], [2, 1, 3]];
    for t in 0..4 {
        let material = t / 2; // needles' two triangles, then petals' two
        let corners = model.mesh.triangles[t];
        let mut centre = Vec2::ZERO;
        for (k, &v) in corners.iter().enumerate() {
            let uv = model.mesh.uvs[v as usize];
            centre += uv / 3.0;
            let want = if material == 0 {
                texel_of_corner(file_uvs[file_corners[t % 2][k]])
            } else {
                [255, 0, 0, 255]
            };
            assert_eq!(atlas.texel(uv), want, "triangle {t} corner {k} at {uv}");
        }
        let region_rows = if material == 0 {
            0.0..2.0 / 3.0
        } else {
            2.0 / 3.0..1.0
        };
        assert!(
            region_rows.contains(&centre.y) && centre.x < 1.0,
            "triangle {t} samples inside its own region, not a neighbour's: centre {centre}"
        );
    }
}

#[test]
fn a_node_reached_twice_is_refused_instead_of_placed_once_per_path() {
    // Node 1 is a child of node 0 twice: placed per path, 2^depth copies of a chain would grow
    // from a few bytes of JSON.
    let mut doc = two_leaf_materials(2.9);
    doc.json["nodes"] = json!([{ "children": [1, 1] }, { "mesh": 0 }]);
    doc.json["scenes"][0]["nodes"] = json!([0]);
    let text = refusal(&doc);
    assert!(text.contains("node 1 is reached twice"), "{text}");
    // And a root listed twice.
    let mut doc = two_leaf_materials(2.9);
    doc.json["scenes"][0]["nodes"] = json!([0, 0]);
    let text = refusal(&doc);
    assert!(text.contains("node 0 is reached twice"), "{text}");
}

#[test]
fn only_buffer_0_may_be_the_binary_chunk_and_workers_see_a_models_external_files() {
    let doc = two_leaf_materials(2.9);
    let mut json = doc.json.clone();
    json["buffers"] = json!([{ "byteLength": doc.bin.len() }, { "byteLength": 1 }]);
    let glb = gltf::Glb {
        header: gltf::binary::Header {
            magic: *b"glTF",
            version: 2,
            length: 0,
        },
        json: std::borrow::Cow::Owned(serde_json::to_vec(&json).expect("JSON")),
        bin: Some(std::borrow::Cow::Owned(doc.bin.clone())),
    }
    .to_vec()
    .expect("a glb");
    let text = read_gltf(&glb, Path::new("two.glb"), None)
        .expect_err("buffer 1 without uri")
        .to_string();
    assert!(
        text.contains("only buffer 0 may be the binary chunk"),
        "{text}"
    );
    // What a worker checks before it reads a glTF asset.
    assert_eq!(
        external_uris(&doc.glb()).expect("valid"),
        Vec::<String>::new()
    );
    assert_eq!(
        external_uris(&doc.embedded_gltf()).expect("valid"),
        Vec::<String>::new()
    );
    let mut external = doc.json.clone();
    external["buffers"] = json!([{ "byteLength": doc.bin.len(), "uri": "lb/cached.blob" }]);
    let external = serde_json::to_vec(&external).expect("JSON");
    assert_eq!(
        external_uris(&external).expect("valid"),
        vec!["lb/cached.blob".to_string()]
    );
}

fn refusal(doc: &Doc) -> String {
    read_gltf(&doc.glb(), Path::new("bad.glb"), None)
        .expect_err("refused")
        .to_string()
}

#[test]
fn unsupported_or_broken_files_are_refused_naming_file_mesh_and_primitive() {
    let mut lines = test_doc();
    lines.json["meshes"][0]["primitives"][0]["mode"] = json!(1);
    let e = refusal(&lines);
    assert!(
        e.starts_with("bad.glb: mesh \"leaves\" (0), primitive 0: mode LINES"),
        "{e}"
    );

    let mut required = test_doc();
    required.json["extensionsUsed"] = json!(["KHR_draco_mesh_compression"]);
    required.json["extensionsRequired"] = json!(["KHR_draco_mesh_compression"]);
    let e = refusal(&required);
    assert!(
        e.contains("bad.glb") && e.contains("KHR_draco_mesh_compression"),
        "{e}"
    );

    let mut out_of_range = test_doc();
    let bad = out_of_range.u16_indices(&[0, 1, 9]);
    out_of_range.json["meshes"][0]["primitives"][0]["indices"] = json!(bad);
    let e = refusal(&out_of_range);
    assert!(
        e.contains("mesh \"leaves\" (0), primitive 0: index 9"),
        "{e}"
    );
    assert!(e.contains("out of range for 4 vertices"), "{e}");

    let mut no_position = test_doc();
    let attributes = &mut no_position.json["meshes"][1]["primitives"][0]["attributes"];
    attributes["NORMAL"] = attributes["POSITION"].clone();
    attributes.as_object_mut().expect("map").remove("POSITION");
    // The glTF crate's validation finds this one; its path names mesh and primitive.
    let e = refusal(&no_position);
    assert!(e.starts_with("bad.glb: "), "{e}");
    assert!(
        e.contains("meshes[1].primitives[0]") && e.contains("POSITION"),
        "{e}"
    );

    let mut oversize = test_doc();
    let edge = MAX_TEXTURE_EDGE_PX + 1;
    let texels = vec![[0u8, 0, 0, 255]; edge as usize];
    let texture = oversize.png_texture(edge, 1, &texels);
    oversize.json["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"]["index"] =
        json!(texture);
    let e = refusal(&oversize);
    assert!(
        e.contains("mesh \"leaves\" (0), primitive 0: material \"leaf\": image 1"),
        "{e}"
    );
    assert!(e.contains(&format!("{edge}×1")), "{e}");

    let mut past_end = test_doc();
    past_end.json["accessors"][0]["count"] = json!(4000);
    let e = refusal(&past_end);
    assert!(
        e.contains("primitive 0: POSITION: accessor 0") && e.contains("past the end"),
        "{e}"
    );

    let mut not_finite = test_doc();
    let nan = not_finite.vec3s(&[[0.0, f32::NAN, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    not_finite.json["meshes"][1]["primitives"][0]["attributes"]["POSITION"] = json!(nan);
    let e = refusal(&not_finite);
    assert!(
        e.contains("mesh \"trunk\" (1), primitive 0: POSITION 0 is not finite"),
        "{e}"
    );

    let mut jpeg = test_doc();
    let view = jpeg.view(&[0xFF, 0xD8, 0xFF, 0xE0, 0, 0]);
    jpeg.json["images"][0] = json!({ "bufferView": view, "mimeType": "image/jpeg" });
    assert!(refusal(&jpeg).contains("JPEG"));

    let mut empty = test_doc();
    empty.json["scenes"][0]["nodes"] = json!([]);
    assert!(refusal(&empty).contains("no triangles"));

    let e = read_gltf(b"{ not json", Path::new("bad.gltf"), None).expect_err("not JSON");
    assert!(e.to_string().starts_with("bad.gltf: not valid glTF"), "{e}");
}

#[test]
fn gltf_reader_never_panics_on_corrupted_bytes() {
    let good = test_doc().glb();
    let mut rng = crate::species::rng::SplitMix64::new(5);
    for _ in 0..2_000 {
        let mut bytes = good.clone();
        for _ in 0..rng.below(8) + 1 {
            let at = rng.below(bytes.len());
            bytes[at] = rng.below(256) as u8;
        }
        if let Ok(model) = read_gltf(&bytes, Path::new("x.glb"), None) {
            model.mesh.check().expect("an accepted model is consistent");
        }
    }
}

/// A one-species scene at the origin, for the round trip.
fn one_tree_scene(def: crate::scene::SpeciesDef) -> crate::scene::Scene {
    let mut scene = crate::demo::beech();
    scene.species = vec![def];
    scene.instances = vec![crate::scene::InstanceDef {
        species: scene.species[0].name.clone(),
        position: [0.0, 0.0, 0.0],
        rotation_deg: 0.0,
        scale: 1.0,
    }];
    scene.camera.position = [0.0, -14.0, 5.0];
    scene.camera.look_at = [0.0, 0.0, 5.0];
    scene.camera.width = 64;
    scene.camera.height = 48;
    scene.render.samples_per_pixel = 2;
    scene
}

#[test]
fn sylva_export_of_one_species_imports_to_the_same_triangles_and_renders_the_same_pixels() {
    let def = crate::scene::SpeciesDef {
        name: "maple".into(),
        procedural: Some(crate::scene::ProceduralRecipe {
            preset: "red_maple".into(),
            seed: 2,
        }),
        mesh: None,
        gltf: None,
    };
    let scene = one_tree_scene(def.clone());
    let original = crate::species::load(&def).expect("preset generates");
    let mut glb = Vec::new();
    crate::gltf::write_glb(&scene, std::slice::from_ref(&original), &mut glb).expect("exports");
    let imported = read_gltf(&glb, Path::new("maple.glb"), None).expect("own export reads back");
    // The export writes bark triangles, then leaf triangles, each with its own vertices.
    let corners = |mesh: &Mesh, surface: Surface| -> Vec<[(Vec3, Vec3, Vec2); 3]> {
        (0..mesh.triangle_count())
            .filter(|&t| mesh.surfaces[t] == surface)
            .map(|t| {
                mesh.triangles[t].map(|v| {
                    let v = v as usize;
                    (mesh.positions[v], mesh.normals[v], mesh.uvs[v])
                })
            })
            .collect()
    };
    for surface in [Surface::Bark, Surface::Leaf] {
        let (want, got) = (
            corners(&original.mesh, surface),
            corners(&imported.mesh, surface),
        );
        assert_eq!(want.len(), got.len());
        assert!(
            want == got,
            "{surface:?} triangles differ after the round trip"
        );
    }
    assert_eq!(imported.bark_texture, original.bark_texture);
    // Leaf colour is kept; alpha becomes 0 or 255 with the same cut-out.
    let leaf = &original.leaf_texture;
    assert_eq!(
        (imported.leaf_texture.width, imported.leaf_texture.height),
        (leaf.width, leaf.height)
    );
    for (a, b) in leaf.texels.iter().zip(&imported.leaf_texture.texels) {
        assert_eq!(a[..3], b[..3]);
        assert_eq!(a[3] >= ALPHA_CUTOFF, b[3] >= ALPHA_CUTOFF);
    }
    let render = |model: crate::species::SpeciesModel| {
        let ps = crate::render::PreparedScene::from_models(&scene, vec![model]).expect("prepares");
        crate::render::render_frame(&ps, 16, |_| {})
    };
    let imported_model = crate::species::SpeciesModel {
        name: "maple".into(),
        mesh: imported.mesh,
        bark_texture: imported.bark_texture,
        leaf_texture: imported.leaf_texture,
        leaf_t_over_r: None,
    };
    let (a, b) = (render(original), render(imported_model));
    assert!(a.combined.iter().any(|p| p != &[0.0; 3]));
    assert!(
        a.combined == b.combined,
        "the imported tree renders other pixels"
    );
}

/// A leaf quad (MASK, solid base colour (0.4, 0.6, 0.2), 2 m²) and a bark triangle; the leaf
/// material takes `extensions` as given.
fn transmission_doc(extensions: Value) -> Doc {
    let mut doc = Doc::new();
    let quad = doc.vec3s(&[
        [0.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [2.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
    ]);
    let indices = doc.u16_indices(&[0, 1, 2, 0, 2, 3]);
    let triangle = doc.vec3s(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    let mut leaf = json!({
        "name": "leaf", "alphaMode": "MASK",
        "pbrMetallicRoughness": { "baseColorFactor": [0.4, 0.6, 0.2, 1.0] },
    });
    if !extensions.is_null() {
        let names: Vec<String> = extensions
            .as_object()
            .expect("an object")
            .keys()
            .cloned()
            .collect();
        doc.json["extensionsUsed"] = json!(names);
        leaf["extensions"] = extensions;
    }
    let leaf = doc.push("materials", leaf);
    let bark = doc.push("materials", json!({ "name": "bark" }));
    let mesh = doc.push(
        "meshes",
        json!({ "primitives": [
            { "attributes": { "POSITION": quad }, "indices": indices, "material": leaf },
            { "attributes": { "POSITION": triangle }, "material": bark },
        ]}),
    );
    let node = doc.push("nodes", json!({ "mesh": mesh }));
    doc.json["scenes"][0]["nodes"] = json!([node]);
    doc
}

/// The linear value sylva bakes for a base colour scaled by `kept`, and reads back.
fn baked_linear(base: f32, kept: f32) -> f32 {
    srgb_to_linear(linear_to_srgb8(base * kept))
}

#[test]
fn leaf_transmission_is_read_from_either_extension_and_absent_without_one() {
    let base = [0.4f32, 0.6, 0.2];
    // No extension: the scene's optics, the texture as before.
    let plain = read_gltf(
        &transmission_doc(Value::Null).glb(),
        Path::new("t.glb"),
        None,
    )
    .expect("valid");
    assert_eq!(plain.leaf_transmission, None);
    assert_eq!(plain.materials[0].transmission, None);
    assert_eq!(
        plain.leaf_texture,
        Texture::solid([
            linear_to_srgb8(0.4),
            linear_to_srgb8(0.6),
            linear_to_srgb8(0.2),
            255
        ])
    );

    // Diffuse transmission t = 0.25, colour (1, 0.9, 0.85): reflects 0.75 · base, transmits
    // 0.25 · colour, so T/R = 0.25 · colour / (baked 0.75 · base).
    let mut doc = transmission_doc(json!({ DIFFUSE_TRANSMISSION: {
        "diffuseTransmissionFactor": 0.25,
        "diffuseTransmissionColorFactor": [1.0, 0.9, 0.85],
    }}));
    doc.json["extensionsRequired"] = json!([DIFFUSE_TRANSMISSION]);
    let model = read_gltf(&doc.glb(), Path::new("t.glb"), None).expect("required but read");
    let colour = [1.0f32, 0.9, 0.85];
    let own = model.leaf_transmission.as_ref().expect("stated");
    assert_eq!(own.materials, vec!["leaf".to_string()]);
    for c in 0..3 {
        let reflected = baked_linear(base[c], 0.75);
        let want = 0.25 * colour[c] / reflected;
        assert!(
            (own.t_over_r[c] - want).abs() < 1e-5,
            "channel {c}: {:?} vs {want}",
            own.t_over_r
        );
        // Up to the 8-bit texels: T/R ≈ t c / ((1 − t) base).
        let ideal = 0.25 * colour[c] / (0.75 * base[c]);
        assert!((own.t_over_r[c] / ideal - 1.0).abs() < 0.03, "channel {c}");
        assert_eq!(
            model.leaf_texture.texels[0][c],
            linear_to_srgb8(base[c] * 0.75),
            "the reflected lobe keeps 1 − t of the base colour"
        );
    }
    let stated = model.materials[0].transmission.as_ref().expect("leaf");
    assert_eq!(stated.extension, DIFFUSE_TRANSMISSION);
    assert_eq!(stated.strength, 0.25);
    assert_eq!(model.materials[1].transmission, None, "bark");

    // Specular transmission t = 0.2, mapped to diffuse: T/R = t / (1 − t) in every channel.
    let doc = transmission_doc(json!({ TRANSMISSION: { "transmissionFactor": 0.2 } }));
    let model = read_gltf(&doc.glb(), Path::new("t.glb"), None).expect("valid");
    let own = model.leaf_transmission.expect("stated");
    for c in 0..3 {
        assert!((own.t_over_r[c] - 0.25).abs() < 1e-6, "{:?}", own.t_over_r);
    }
    assert_eq!(
        model.materials[0]
            .transmission
            .as_ref()
            .map(|t| t.extension),
        Some(TRANSMISSION)
    );

    // Both: diffuse transmission wins. A factor of 1 is refused, naming the material.
    let both = transmission_doc(json!({
        DIFFUSE_TRANSMISSION: { "diffuseTransmissionFactor": 0.5 },
        TRANSMISSION: { "transmissionFactor": 0.2 },
    }));
    let model = read_gltf(&both.glb(), Path::new("t.glb"), None).expect("valid");
    assert_eq!(
        model.materials[0]
            .transmission
            .as_ref()
            .map(|t| t.extension),
        Some(DIFFUSE_TRANSMISSION)
    );
    let full =
        transmission_doc(json!({ DIFFUSE_TRANSMISSION: { "diffuseTransmissionFactor": 1.0 } }));
    let text = refusal(&full);
    for part in ["bad.glb", "\"leaf\"", DIFFUSE_TRANSMISSION, "[0, 1)"] {
        assert!(text.contains(part), "{part}: {text}");
    }
    // Other required extensions are still refused.
    let mut other = transmission_doc(Value::Null);
    other.json["extensionsRequired"] = json!(["KHR_materials_volume"]);
    assert!(refusal(&other).contains("KHR_materials_volume"));
}

#[test]
fn several_leaf_materials_give_the_leaf_area_weighted_mean_ratio() {
    // Material a: 3 m² with T/R 1/3 (t = 0.25); material b: 1 m² with T/R 1 (t = 0.5).
    let mut doc = Doc::new();
    let big = doc.vec3s(&[[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 2.0, 0.0]]);
    let small = doc.vec3s(&[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 2.0, 1.0]]);
    let material = |t: f32, name: &str| {
        json!({ "name": name, "alphaMode": "BLEND",
            "extensions": { TRANSMISSION: { "transmissionFactor": t } } })
    };
    let a = doc.push("materials", material(0.25, "a"));
    let b = doc.push("materials", material(0.5, "b"));
    let plain = doc.push("materials", json!({ "name": "plain", "alphaMode": "MASK" }));
    doc.json["extensionsUsed"] = json!([TRANSMISSION]);
    let mesh = doc.push(
        "meshes",
        json!({ "primitives": [
            { "attributes": { "POSITION": big }, "material": a },
            { "attributes": { "POSITION": small }, "material": b },
            { "attributes": { "POSITION": small }, "material": plain },
        ]}),
    );
    let node = doc.push("nodes", json!({ "mesh": mesh }));
    doc.json["scenes"][0]["nodes"] = json!([node]);
    let model = read_gltf(&doc.glb(), Path::new("t.glb"), None).expect("valid");
    let own = model.leaf_transmission.expect("stated");
    assert_eq!(own.materials, vec!["a".to_string(), "b".to_string()]);
    let want = (3.0 * (0.25 / 0.75) + 1.0 * 1.0) / 4.0;
    for c in 0..3 {
        assert!(
            (own.t_over_r[c] - want).abs() < 1e-6,
            "{:?} vs {want}",
            own.t_over_r
        );
    }
    // The model's species takes it.
    let path = temp_dir("weighted").join("t.glb");
    std::fs::write(&path, doc.glb()).expect("write");
    let def = crate::scene::SpeciesDef {
        name: "weighted".into(),
        procedural: None,
        mesh: None,
        gltf: Some(path),
    };
    let species = crate::species::load(&def).expect("loads");
    assert_eq!(species.leaf_t_over_r, Some(own.t_over_r));
}
