//! Draws every built-in species side by side (orthographic, seen from -y, z-buffered, leaf
//! alpha cut out) and prints each one's triangle counts, size and generation time, to check
//! the presets by eye:
//! `cargo run -p sylva-core --example species_preview -- preview.png [seed] [name,name,...] [panel metres]`.

use std::time::Instant;

use glam::{Vec2, Vec3};
use sylva_core::mesh::Surface;
use sylva_core::scene::ProceduralRecipe;
use sylva_core::species::{self, SpeciesModel};
use sylva_core::texture::Texture;

const PANEL_PX: u32 = 400;
/// Metres shown across one panel, unless the fourth argument says otherwise.
const PANEL_M: f32 = 30.0;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "species_preview.png".into());
    let seed: u64 = std::env::args()
        .nth(2)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(1);
    let only = std::env::args().nth(3);
    let names: Vec<&str> = species::preset_names()
        .iter()
        .copied()
        .filter(|n| {
            only.as_deref()
                .is_none_or(|o| o.split(',').any(|x| x == *n))
        })
        .collect();
    let panel_m: f32 = std::env::args()
        .nth(4)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(PANEL_M);
    let width = PANEL_PX * names.len() as u32;
    let mut image = image::RgbImage::from_pixel(width, PANEL_PX, image::Rgb([200, 215, 235]));
    let mut textures = Vec::new();
    let mut depth = vec![f32::INFINITY; (width * PANEL_PX) as usize];
    for (panel, name) in names.iter().enumerate() {
        let start = Instant::now();
        let model = species::generate(&ProceduralRecipe {
            preset: (*name).to_string(),
            seed,
        })?;
        let elapsed_ms = start.elapsed().as_secs_f64() * 1e3;
        let leaves = model
            .mesh
            .surfaces
            .iter()
            .filter(|&&s| s == Surface::Leaf)
            .count();
        let (height_m, width_m) = species::height_and_width_m(&model.mesh);
        let leaf_area_m2: f32 = (0..model.mesh.triangle_count())
            .filter(|&t| model.mesh.surfaces[t] == Surface::Leaf)
            .map(|t| {
                let [a, b, c] = model.mesh.triangle_positions(t);
                0.5 * (b - a).cross(c - a).length()
            })
            .sum();
        println!(
            "{name:>20}: {:>7} triangles ({:>6} bark, {:>6} leaf), height {height_m:5.1} m, crown {width_m:5.1} m, \
             leaf quads {:>6.0} m², {elapsed_ms:6.0} ms",
            model.mesh.triangle_count(),
            model.mesh.triangle_count() - leaves,
            leaves,
            leaf_area_m2
        );
        textures.push((model.leaf_texture.clone(), model.bark_texture.clone()));
        draw(&model, panel as u32, &mut image, &mut depth, width, panel_m);
    }
    image.save(&out)?;
    println!("wrote {out}");
    let sheet = texture_sheet(&textures);
    let sheet_path = format!("{}.textures.png", out.trim_end_matches(".png"));
    sheet.save(&sheet_path)?;
    println!("wrote {sheet_path} (leaf textures above, bark below, over a grey checkerboard)");
    Ok(())
}

fn draw(
    model: &SpeciesModel,
    panel: u32,
    image: &mut image::RgbImage,
    depth: &mut [f32],
    width: u32,
    panel_m: f32,
) {
    let px_per_m = PANEL_PX as f32 / panel_m;
    let x0 = (panel * PANEL_PX) as f32 + PANEL_PX as f32 / 2.0;
    let light = Vec3::new(-0.4, -0.6, 0.7).normalize();
    let mesh = &model.mesh;
    for t in 0..mesh.triangle_count() {
        let idx = mesh.triangles[t];
        let p: Vec<Vec3> = idx.iter().map(|&i| mesh.positions[i as usize]).collect();
        let s: Vec<Vec2> = p
            .iter()
            .map(|q| Vec2::new(x0 + q.x * px_per_m, PANEL_PX as f32 - 4.0 - q.z * px_per_m))
            .collect();
        let lo = s[0]
            .min(s[1])
            .min(s[2])
            .floor()
            .max(Vec2::new((panel * PANEL_PX) as f32, 0.0));
        let hi = s[0].max(s[1]).max(s[2]).ceil().min(Vec2::new(
            ((panel + 1) * PANEL_PX - 1) as f32,
            (PANEL_PX - 1) as f32,
        ));
        let area = (s[1] - s[0]).perp_dot(s[2] - s[0]);
        if area.abs() < 1e-9 {
            continue;
        }
        for y in lo.y as u32..=hi.y as u32 {
            for x in lo.x as u32..=hi.x as u32 {
                let q = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
                let w0 = (s[2] - s[1]).perp_dot(q - s[1]) / area;
                let w1 = (s[0] - s[2]).perp_dot(q - s[2]) / area;
                let w2 = 1.0 - w0 - w1;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let d = w0 * p[0].y + w1 * p[1].y + w2 * p[2].y;
                let k = (y * width + x) as usize;
                if d >= depth[k] {
                    continue;
                }
                let uv = w0 * mesh.uvs[idx[0] as usize]
                    + w1 * mesh.uvs[idx[1] as usize]
                    + w2 * mesh.uvs[idx[2] as usize];
                let texture = if mesh.surfaces[t] == Surface::Leaf {
                    &model.leaf_texture
                } else {
                    &model.bark_texture
                };
                if !texture.is_opaque(uv) {
                    continue;
                }
                let n = (w0 * mesh.normals[idx[0] as usize]
                    + w1 * mesh.normals[idx[1] as usize]
                    + w2 * mesh.normals[idx[2] as usize])
                    .normalize_or(Vec3::Z);
                let lambert = if mesh.surfaces[t] == Surface::Leaf {
                    n.dot(light).abs()
                } else {
                    n.dot(light).max(0.0)
                };
                let c = texture.texel(uv);
                let f = 0.35 + 0.65 * lambert;
                depth[k] = d;
                image.put_pixel(
                    x,
                    y,
                    image::Rgb([
                        (c[0] as f32 * f) as u8,
                        (c[1] as f32 * f) as u8,
                        (c[2] as f32 * f) as u8,
                    ]),
                );
            }
        }
    }
}

/// Leaf textures in the top row (over a checkerboard, so holes show), bark textures below.
fn texture_sheet(textures: &[(Texture, Texture)]) -> image::RgbImage {
    let px = textures.first().map_or(1, |t| t.0.width.max(t.1.width));
    let mut sheet = image::RgbImage::new(px * textures.len() as u32, 2 * px);
    for (i, (leaf, bark)) in textures.iter().enumerate() {
        for (row, texture) in [leaf, bark].into_iter().enumerate() {
            for y in 0..px {
                for x in 0..px {
                    let uv = Vec2::new((x as f32 + 0.5) / px as f32, (y as f32 + 0.5) / px as f32);
                    let t = texture.texel(uv);
                    let check = if (x / 8 + y / 8) % 2 == 0 {
                        170.0
                    } else {
                        120.0
                    };
                    let a = t[3] as f32 / 255.0;
                    let mix = |c: u8| (c as f32 * a + check * (1.0 - a)) as u8;
                    sheet.put_pixel(
                        i as u32 * px + x,
                        row as u32 * px + y,
                        image::Rgb([mix(t[0]), mix(t[1]), mix(t[2])]),
                    );
                }
            }
        }
    }
    sheet
}
