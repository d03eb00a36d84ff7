//! A reader for Wavefront OBJ meshes used as species: `v`, `vt`, `vn` and `f` (polygons are
//! fan-triangulated, indices may be negative, i.e. relative), with `usemtl` deciding the surface:
//! a material whose name contains `leaf` (any case) makes leaves, anything else bark. Missing
//! normals are computed (area-weighted, smooth over shared positions); missing texture
//! coordinates become (0.5, 0.5), the centre of the texture, which is solid in the generic leaf.
//! Coordinates are taken as they are: metres, z up, trunk base at the origin.
//!
//! Errors name the file and the line. Files above [`MAX_OBJ_BYTES`] or meshes above
//! [`MAX_OBJ_TRIANGLES`] are refused.

use std::collections::HashMap;
use std::path::Path;

use glam::{Vec2, Vec3};

use super::SpeciesError;
use crate::mesh::{Mesh, Surface};

/// Largest accepted OBJ file, bytes (1 GiB).
pub const MAX_OBJ_BYTES: u64 = 1 << 30;
/// Largest accepted number of triangles after triangulation.
pub const MAX_OBJ_TRIANGLES: usize = 50_000_000;
/// Most corners accepted in one polygon.
pub const MAX_POLYGON_CORNERS: usize = 256;

/// Reads and parses an OBJ file.
pub fn read_obj_file(path: &Path) -> Result<Mesh, SpeciesError> {
    let io = |source| SpeciesError::Io {
        path: path.to_path_buf(),
        source,
    };
    let size_bytes = std::fs::metadata(path).map_err(io)?.len();
    if size_bytes > MAX_OBJ_BYTES {
        return Err(SpeciesError::Parse {
            path: path.to_path_buf(),
            line: None,
            message: format!("{size_bytes} bytes is above the limit of {MAX_OBJ_BYTES} bytes"),
        });
    }
    let text = std::fs::read_to_string(path).map_err(io)?;
    parse_obj(&text, path)
}

/// Parses OBJ text; `path` is used in errors only.
pub fn parse_obj(text: &str, path: &Path) -> Result<Mesh, SpeciesError> {
    let mut positions: Vec<Vec3> = Vec::new();
    let mut texcoords: Vec<Vec2> = Vec::new();
    let mut normals: Vec<Vec3> = Vec::new();
    let mut surface = Surface::Bark;
    let mut mesh = Mesh::default();
    // (position, texcoord, normal) indices, 0-based, to the output vertex.
    let mut vertex_of: HashMap<(usize, Option<usize>, Option<usize>), u32> = HashMap::new();
    // Output vertex to its position index and whether the file gave its normal.
    let mut source_position: Vec<usize> = Vec::new();
    let mut has_normal: Vec<bool> = Vec::new();
    for (line_index, raw) in text.lines().enumerate() {
        let line_no = line_index + 1;
        let err = |message: String| SpeciesError::Parse {
            path: path.to_path_buf(),
            line: Some(line_no),
            message,
        };
        let content = raw.split('#').next().unwrap_or_default().trim();
        let mut words = content.split_whitespace();
        let Some(keyword) = words.next() else {
            continue;
        };
        match keyword {
            "v" => positions.push(Vec3::from(parse_floats::<3>(&mut words, "v").map_err(err)?)),
            "vt" => {
                let [u, v] = parse_floats::<2>(&mut words, "vt").map_err(err)?;
                // OBJ puts v = 0 at the bottom of the image; sylva at the top.
                texcoords.push(Vec2::new(u, 1.0 - v));
            }
            "vn" => {
                let n = Vec3::from(parse_floats::<3>(&mut words, "vn").map_err(err)?);
                normals.push(n.normalize_or(Vec3::Z));
            }
            "f" => {
                let corners: Vec<&str> = words.collect();
                if corners.len() < 3 {
                    return Err(err(format!(
                        "a face needs at least 3 corners, got {}",
                        corners.len()
                    )));
                }
                if corners.len() > MAX_POLYGON_CORNERS {
                    return Err(err(format!(
                        "a face has {} corners, above the limit of {MAX_POLYGON_CORNERS}",
                        corners.len()
                    )));
                }
                let mut face = Vec::with_capacity(corners.len());
                for corner in corners {
                    let key = parse_corner(corner, positions.len(), texcoords.len(), normals.len())
                        .map_err(err)?;
                    let index = match vertex_of.get(&key) {
                        Some(&i) => i,
                        None => {
                            let (p, t, n) = key;
                            let uv = t.map_or(Vec2::splat(0.5), |t| texcoords[t]);
                            let normal = n.map_or(Vec3::Z, |n| normals[n]);
                            let i = mesh.push_vertex(positions[p], normal, uv);
                            source_position.push(p);
                            has_normal.push(n.is_some());
                            vertex_of.insert(key, i);
                            i
                        }
                    };
                    face.push(index);
                }
                if mesh.triangles.len() + face.len() - 2 > MAX_OBJ_TRIANGLES {
                    return Err(err(format!("more than {MAX_OBJ_TRIANGLES} triangles")));
                }
                for k in 1..face.len() - 1 {
                    mesh.push_triangle([face[0], face[k], face[k + 1]], surface);
                }
            }
            "usemtl" => {
                let name = content["usemtl".len()..].trim();
                surface = if name.to_ascii_lowercase().contains("leaf") {
                    Surface::Leaf
                } else {
                    Surface::Bark
                };
            }
            // Names, groups, smoothing groups, material libraries, lines and points carry no
            // surface geometry.
            "o" | "g" | "s" | "mtllib" | "l" | "p" => {}
            other => return Err(err(format!("unsupported OBJ statement {other:?}"))),
        }
    }
    if mesh.triangles.is_empty() {
        return Err(SpeciesError::Parse {
            path: path.to_path_buf(),
            line: None,
            message: "no faces".into(),
        });
    }
    compute_missing_normals(&mut mesh, &source_position, &has_normal);
    Ok(mesh)
}

fn parse_floats<const N: usize>(
    words: &mut std::str::SplitWhitespace<'_>,
    keyword: &str,
) -> Result<[f32; N], String> {
    let mut out = [0.0f32; N];
    for (i, slot) in out.iter_mut().enumerate() {
        let word = words
            .next()
            .ok_or_else(|| format!("`{keyword}` needs {N} numbers, got {i}"))?;
        let value: f32 = word
            .parse()
            .map_err(|_| format!("`{keyword}`: {word:?} is not a number"))?;
        if !value.is_finite() {
            return Err(format!("`{keyword}`: {word:?} is not a finite number"));
        }
        *slot = value;
    }
    Ok(out)
}

/// Parses `p`, `p/t`, `p//n` or `p/t/n` into 0-based indices, resolving negative ones.
fn parse_corner(
    corner: &str,
    positions: usize,
    texcoords: usize,
    normals: usize,
) -> Result<(usize, Option<usize>, Option<usize>), String> {
    let mut parts = corner.split('/');
    let p = resolve(parts.next().unwrap_or_default(), positions, "vertex")?
        .ok_or_else(|| format!("face corner {corner:?} has no vertex index"))?;
    let t = resolve(
        parts.next().unwrap_or_default(),
        texcoords,
        "texture coordinate",
    )?;
    let n = resolve(parts.next().unwrap_or_default(), normals, "normal")?;
    if parts.next().is_some() {
        return Err(format!("face corner {corner:?} has more than 3 indices"));
    }
    Ok((p, t, n))
}

fn resolve(word: &str, count: usize, what: &str) -> Result<Option<usize>, String> {
    if word.is_empty() {
        return Ok(None);
    }
    let i: i64 = word
        .parse()
        .map_err(|_| format!("{what} index {word:?} is not an integer"))?;
    let resolved = if i > 0 { i - 1 } else { count as i64 + i };
    if i == 0 || resolved < 0 || resolved >= count as i64 {
        return Err(format!(
            "{what} index {i} is out of range (1..={count} so far)"
        ));
    }
    Ok(Some(resolved as usize))
}

/// Gives every vertex without a normal from the file the area-weighted average of the face
/// normals around its position.
fn compute_missing_normals(mesh: &mut Mesh, source_position: &[usize], has_normal: &[bool]) {
    if has_normal.iter().all(|&h| h) {
        return;
    }
    let mut accumulated: HashMap<usize, Vec3> = HashMap::new();
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.triangle_positions(t);
        let area_normal = (b - a).cross(c - a);
        for &v in &mesh.triangles[t] {
            *accumulated
                .entry(source_position[v as usize])
                .or_insert(Vec3::ZERO) += area_normal;
        }
    }
    for (v, normal) in mesh.normals.iter_mut().enumerate() {
        if !has_normal[v] {
            let sum = accumulated
                .get(&source_position[v])
                .copied()
                .unwrap_or(Vec3::Z);
            *normal = sum.normalize_or(Vec3::Z);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Mesh, SpeciesError> {
        parse_obj(text, Path::new("tree.obj"))
    }

    #[test]
    fn a_small_obj_with_bark_and_leaf_materials_loads_with_fan_triangulation() {
        let text = "\
# a quad of bark and a leaf triangle
mtllib tree.mtl
v 0 0 0
v 1 0 0
v 1 0 1
v 0 0 1
vt 0 0
vt 1 0
vt 1 1
vn 0 -1 0
usemtl Bark
f 1/1/1 2/2/1 3/3/1 4/1/1
usemtl LeafMaterial
f -4/1 -3/2 -2/3
";
        let mesh = parse(text).expect("valid file");
        assert_eq!(mesh.triangle_count(), 3);
        assert_eq!(
            mesh.surfaces,
            vec![Surface::Bark, Surface::Bark, Surface::Leaf]
        );
        mesh.check().expect("consistent mesh");
        // The file's normal is kept; the leaf corners have none, so they get the face's.
        assert!((mesh.normals[0] - Vec3::NEG_Y).length() < 1e-6);
        for n in &mesh.normals {
            assert!((n.length() - 1.0).abs() < 1e-5);
        }
        // OBJ's v = 0 is the image's bottom row, v = 1 at the top in sylva.
        assert_eq!(mesh.uvs[0], Vec2::new(0.0, 1.0));
    }

    #[test]
    fn obj_faces_without_normals_get_computed_unit_normals() {
        let mesh = parse("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").expect("valid file");
        assert!((mesh.normals[0] - Vec3::Z).length() < 1e-6);
        assert_eq!(mesh.uvs[0], Vec2::splat(0.5));
    }

    #[test]
    fn obj_out_of_range_index_is_an_error_naming_file_and_line() {
        let e =
            parse("v 0 0 0\nv 1 0 0\nv 0 1 0\n\nf 1 2 7\n").expect_err("index 7 does not exist");
        let text = e.to_string();
        assert!(text.starts_with("tree.obj:5:"), "{text}");
        assert!(text.contains("index 7"), "{text}");
    }

    #[test]
    fn obj_bad_number_is_an_error_naming_the_line() {
        let e = parse("v 0 0 0\nv 1 zero 0\n").expect_err("not a number");
        let text = e.to_string();
        assert!(text.starts_with("tree.obj:2:"), "{text}");
        assert!(text.contains("\"zero\""), "{text}");
        let e = parse("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n").expect_err("two corners");
        assert!(e.to_string().starts_with("tree.obj:4:"), "{e}");
    }

    #[test]
    fn obj_unsupported_statements_and_empty_files_are_errors() {
        let e = parse("v 0 0 0\ncurv 0 1 1 2\n").expect_err("free-form curves are not supported");
        assert!(e.to_string().starts_with("tree.obj:2:"), "{e}");
        let e = parse("# nothing\n").expect_err("no faces");
        assert!(e.to_string().contains("no faces"), "{e}");
    }

    #[test]
    fn obj_reader_never_panics_on_scrambled_input() {
        // Deterministic garbage: lines assembled from OBJ keywords and hostile tokens.
        let words = [
            "v",
            "vt",
            "vn",
            "f",
            "usemtl",
            "g",
            "1",
            "-1",
            "0",
            "2/3",
            "1//1",
            "//",
            "/",
            "1/2/3/4",
            "nan",
            "inf",
            "-0",
            "1e40",
            "99999999999999999999",
            "leaf",
            "#",
            "0.5",
            "-2/-1/-1",
            "\t",
        ];
        let mut rng = crate::species::rng::SplitMix64::new(11);
        for _ in 0..2_000 {
            let mut text = String::from("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n");
            for _ in 0..rng.below(6) + 1 {
                for _ in 0..rng.below(6) + 1 {
                    text.push_str(words[rng.below(words.len())]);
                    text.push(' ');
                }
                text.push('\n');
            }
            if let Ok(mesh) = parse(&text) {
                mesh.check()
                    .expect("a mesh the reader accepts is consistent");
            }
        }
    }

    #[test]
    fn missing_obj_file_is_an_io_error_naming_the_file() {
        let e = read_obj_file(Path::new("no/such/tree.obj")).expect_err("the file does not exist");
        assert!(matches!(e, SpeciesError::Io { .. }));
        assert!(e.to_string().contains("no/such/tree.obj"), "{e}");
    }
}
