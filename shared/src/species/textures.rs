//! Procedural textures of the species: leaf cut-outs (a silhouette per species, green with
//! slight variation, alpha 0 outside the leaf) and tileable bark (periodic value noise shaped
//! into furrows, plates, lenticels or smooth mottling). Everything is a function of the style
//! and a seed; nothing is read from disk.

use glam::Vec2;

use super::rng::{hash2, SplitMix64};
use crate::texture::Texture;

/// Edge of the square leaf textures, texels.
pub const LEAF_TEXTURE_PX: u32 = 128;
/// Edge of the square, tileable bark textures, texels.
pub const BARK_TEXTURE_PX: u32 = 128;

/// The silhouette drawn into a leaf texture. In texture space the leaf's base (where the
/// petiole or twig attaches) is at the bottom row (`v = 1`) and its tip at the top (`v = 0`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LeafShape {
    /// Red maple: three to five pointed, toothed lobes from one point.
    MapleLobed,
    /// Ohio buckeye: five leaflets spreading like fingers from the petiole (palmately compound).
    BuckeyePalmate,
    /// Paper birch: ovate, widest below the middle, doubly serrate, with a drawn-out tip.
    BirchOvate,
    /// Southern catalpa: large and heart-shaped, with a notch at the base and a short tip.
    CatalpaHeart,
    /// American beech: elliptic, widest at the middle, with straight parallel side veins.
    BeechElliptic,
    /// Eastern white pine: a twig with slender needles in bundles on both sides.
    PineNeedles,
    /// A plain obovate leaf for species loaded from mesh files.
    Generic,
}

/// The pattern of a bark texture. `u` runs around the stem, `v` along it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BarkStyle {
    /// Grey-brown with shallow vertical ridges.
    Maple,
    /// Grey with irregular scaly plates and dark cracks.
    Buckeye,
    /// Chalk white with dark horizontal lenticels and a few dark scars.
    Birch,
    /// Light grey-brown with thin scaly ridges.
    Catalpa,
    /// Smooth blue-grey with faint mottling.
    Beech,
    /// Dark brown with deep vertical furrows between broad plates.
    Pine,
    /// Plain brown noise, for species loaded from mesh files.
    Generic,
}

/// Draws the leaf texture of `shape`: `base_rgb` (sRGB) varied slightly per texel and by a
/// lighter midrib and veins; alpha 255 inside the silhouette and 0 outside.
pub fn leaf_texture(shape: LeafShape, base_rgb: [u8; 3], seed: u64) -> Texture {
    let size = LEAF_TEXTURE_PX;
    let needles = if shape == LeafShape::PineNeedles {
        pine_needles(seed)
    } else {
        Vec::new()
    };
    let mut texels = Vec::with_capacity((size * size) as usize);
    for py in 0..size {
        for px in 0..size {
            let u = (px as f32 + 0.5) / size as f32;
            let v = (py as f32 + 0.5) / size as f32;
            // Leaf coordinates: x across in [-1, 1], y from base (-1) to tip (+1).
            let p = Vec2::new(u * 2.0 - 1.0, 1.0 - v * 2.0);
            let texel = match silhouette(shape, p, &needles) {
                Some(vein) => {
                    let speckle = hash2(seed, px, py) - 0.5;
                    let patch = periodic_noise(seed ^ 0x5EED, u, v, 4, 4) - 0.5;
                    let tone = 1.0 + 0.10 * speckle + 0.18 * patch + 0.22 * vein;
                    let warm = 1.0 + 0.08 * patch;
                    [
                        scale_channel(base_rgb[0], tone * warm),
                        scale_channel(base_rgb[1], tone),
                        scale_channel(base_rgb[2], tone / warm),
                        255,
                    ]
                }
                None => [base_rgb[0], base_rgb[1], base_rgb[2], 0],
            };
            texels.push(texel);
        }
    }
    Texture {
        width: size,
        height: size,
        texels,
    }
}

/// Draws the tileable bark texture of `style`.
pub fn bark_texture(style: BarkStyle, seed: u64) -> Texture {
    let size = BARK_TEXTURE_PX;
    let lenticels = if style == BarkStyle::Birch {
        birch_lenticels(seed)
    } else {
        Vec::new()
    };
    let mut texels = Vec::with_capacity((size * size) as usize);
    for py in 0..size {
        for px in 0..size {
            let u = (px as f32 + 0.5) / size as f32;
            let v = (py as f32 + 0.5) / size as f32;
            let fine = hash2(seed, px, py) - 0.5;
            let rgb: [f32; 3] = match style {
                BarkStyle::Maple => {
                    let ridges = fbm(seed, u, v, 12, 3, 3);
                    let t = 0.70 + 0.45 * ridges + 0.06 * fine;
                    [112.0 * t, 104.0 * t, 96.0 * t]
                }
                BarkStyle::Buckeye => {
                    let plates = fbm(seed, u, v, 6, 6, 3);
                    let crack = if (plates - 0.5).abs() < 0.035 {
                        0.45
                    } else {
                        1.0
                    };
                    let t = (0.78 + 0.35 * plates + 0.08 * fine) * crack;
                    [122.0 * t, 117.0 * t, 106.0 * t]
                }
                BarkStyle::Birch => {
                    let mottle = fbm(seed, u, v, 4, 4, 3);
                    let t = 0.93 + 0.10 * mottle + 0.03 * fine;
                    let scar = periodic_noise(seed ^ 0xB1, u, v, 3, 5) > 0.9;
                    if scar || on_lenticel(&lenticels, u, v) {
                        [
                            52.0 + 20.0 * mottle,
                            46.0 + 18.0 * mottle,
                            42.0 + 16.0 * mottle,
                        ]
                    } else {
                        [232.0 * t, 228.0 * t, 216.0 * t]
                    }
                }
                BarkStyle::Catalpa => {
                    let ridges = fbm(seed, u, v, 14, 6, 3);
                    let t = 0.72 + 0.42 * ridges + 0.07 * fine;
                    [138.0 * t, 124.0 * t, 104.0 * t]
                }
                BarkStyle::Beech => {
                    let mottle = fbm(seed, u, v, 3, 3, 4);
                    let t = 0.90 + 0.16 * mottle + 0.02 * fine;
                    [150.0 * t, 152.0 * t, 150.0 * t]
                }
                BarkStyle::Pine => {
                    let plates = fbm(seed, u, v, 10, 2, 3);
                    let furrow = if plates < 0.42 { 0.45 } else { 1.0 };
                    let t = (0.75 + 0.40 * plates + 0.08 * fine) * furrow;
                    [92.0 * t, 72.0 * t, 58.0 * t]
                }
                BarkStyle::Generic => {
                    let n = fbm(seed, u, v, 8, 4, 3);
                    let t = 0.75 + 0.40 * n + 0.06 * fine;
                    [104.0 * t, 84.0 * t, 64.0 * t]
                }
            };
            texels.push([
                rgb[0].clamp(0.0, 255.0) as u8,
                rgb[1].clamp(0.0, 255.0) as u8,
                rgb[2].clamp(0.0, 255.0) as u8,
                255,
            ]);
        }
    }
    Texture {
        width: size,
        height: size,
        texels,
    }
}

/// Whether `p` (leaf coordinates: x across in [-1, 1], y base -1 to tip +1) lies inside the
/// leaf; `Some(vein)` with `vein` in [0, 1] (1 on the midrib) when it does.
fn silhouette(shape: LeafShape, p: Vec2, needles: &[(Vec2, Vec2)]) -> Option<f32> {
    match shape {
        LeafShape::MapleLobed => {
            let origin = Vec2::new(0.0, -0.72);
            // (angle from the leaf axis in radians, lobe length)
            let lobes = [
                (0.0, 1.60),
                (0.92, 1.18),
                (-0.92, 1.18),
                (1.85, 0.70),
                (-1.85, 0.70),
            ];
            radial_lobes(p, origin, &lobes, 0.30, 2.6, 26.0, 0.07)
        }
        LeafShape::BuckeyePalmate => {
            let origin = Vec2::new(0.0, -0.80);
            let leaflets: [(f32, f32); 5] = [
                (0.0, 1.68),
                (0.62, 1.45),
                (-0.62, 1.45),
                (1.25, 1.02),
                (-1.25, 1.02),
            ];
            let petiole = (p.x.abs() < 0.035 && p.y < origin.y + 0.05).then_some(0.8);
            leaflets
                .iter()
                .filter_map(|&(angle, length)| {
                    let axis = Vec2::new(angle.sin(), angle.cos());
                    let d = p - origin;
                    let along = d.dot(axis);
                    let across = axis.perp_dot(d).abs();
                    let start = 0.16;
                    if along < start || along > length {
                        return None;
                    }
                    let t = (along - start) / (length - start);
                    let half_width =
                        0.14 * length * (std::f32::consts::PI * t.powf(0.7)).sin().powf(0.9);
                    (across < half_width).then(|| vein_strength(across, half_width, along * 9.0))
                })
                .fold(petiole, |best, v| Some(best.map_or(v, |b: f32| b.max(v))))
        }
        LeafShape::BirchOvate => {
            let t = (p.y + 0.84) / 1.80;
            if p.y < -0.84 {
                return (p.x.abs() < 0.035 && p.y > -1.0).then_some(0.8);
            }
            if t > 1.0 {
                return None;
            }
            let body = 0.80 * (std::f32::consts::PI * t.powf(0.72)).sin().powf(0.9);
            let teeth = 1.0 - 0.07 * saw(t * 15.0) - 0.035 * saw(t * 30.0);
            let half_width = body * teeth;
            (p.x.abs() < half_width).then(|| vein_strength(p.x.abs(), half_width, t * 9.0))
        }
        LeafShape::CatalpaHeart => {
            let origin = Vec2::new(0.0, -0.52);
            let d = p - origin;
            let r = d.length();
            let theta = d.x.atan2(d.y).abs();
            let body =
                0.93 * (theta * 0.5).cos().max(0.0).powf(0.6) * (1.0 + 0.1 * theta.sin().powi(2));
            let tip = 0.46 * theta.cos().max(0.0).powi(8);
            let edge = body + tip;
            let petiole = (p.x.abs() < 0.03 && p.y < origin.y).then_some(0.8);
            // Palmate veins from the base: a midrib and two pairs of side veins.
            let leaf = (r < edge).then(|| {
                let nearest = [0.0f32, 0.75, 1.5]
                    .iter()
                    .map(|a| (theta - a).abs() * r)
                    .fold(f32::MAX, f32::min);
                vein_strength(nearest, 0.5, 0.0)
            });
            leaf.or(petiole)
        }
        LeafShape::BeechElliptic => {
            if p.y < -0.86 {
                return (p.x.abs() < 0.03 && p.y > -1.0).then_some(0.8);
            }
            let t = (p.y + 0.86) / 1.82;
            if t > 1.0 {
                return None;
            }
            let body = 0.60 * (std::f32::consts::PI * t).sin().powf(0.75);
            let teeth = 1.0 - 0.05 * saw(t * 11.0);
            let half_width = body * teeth;
            if p.x.abs() >= half_width {
                return None;
            }
            // Straight side veins, running out and forward from the midrib.
            let side = (t * 11.0 - p.x.abs() * 3.0).fract();
            let side_vein = if side < 0.12 { 0.45 } else { 0.0 };
            Some(vein_strength(p.x.abs(), half_width, 0.0).max(side_vein))
        }
        LeafShape::PineNeedles => {
            if p.x.abs() < 0.03 {
                return Some(0.4);
            }
            needles
                .iter()
                .any(|&(a, b)| distance_to_segment(p, a, b) < 0.024)
                .then_some(0.0)
        }
        LeafShape::Generic => {
            let t = (p.y + 0.9) / 1.8;
            if !(0.0..=1.0).contains(&t) {
                return None;
            }
            // Obovate: widest two thirds of the way to the tip.
            let half_width = 0.80 * (std::f32::consts::PI * t.powf(1.6)).sin();
            (p.x.abs() < half_width).then(|| vein_strength(p.x.abs(), half_width, 0.0))
        }
    }
}

/// A leaf made of pointed lobes radiating from `origin`: `lobes` lists (angle from the leaf axis,
/// radians; reach), `body` is the reach between lobes, `sharpness` narrows the lobes, `teeth`
/// and `tooth_depth` cut the margin.
fn radial_lobes(
    p: Vec2,
    origin: Vec2,
    lobes: &[(f32, f32)],
    body: f32,
    sharpness: f32,
    teeth: f32,
    tooth_depth: f32,
) -> Option<f32> {
    let d = p - origin;
    let r = d.length();
    let theta = d.x.atan2(d.y);
    if theta.abs() > 2.5 {
        return None;
    }
    let mut reach = body;
    let mut nearest_axis = f32::MAX;
    for &(angle, length) in lobes {
        let delta = (theta - angle).abs();
        let lobe = (delta * sharpness).cos().max(0.0).powf(2.2);
        reach = reach.max(body + (length - body) * lobe);
        nearest_axis = nearest_axis.min(delta * r);
    }
    reach *= 1.0 - tooth_depth * saw(theta * teeth);
    (r < reach).then(|| vein_strength(nearest_axis, 0.5, 0.0))
}

/// Lighter along a vein: 1 within a narrow band of `across = 0`, then small, plus faint
/// secondary veins every unit of `phase`.
fn vein_strength(across: f32, half_width: f32, phase: f32) -> f32 {
    let midrib = 1.0 - (across / (0.06 * half_width.max(0.05) + 0.02)).min(1.0);
    let secondary = if phase > 0.0 && (phase - across * 2.5).fract() < 0.08 {
        0.35
    } else {
        0.0
    };
    midrib.max(secondary)
}

/// The needles of a pine spray, as segments in leaf coordinates: bundles along the twig, each
/// needle leaving the twig at 25–55° towards the tip, alternately left and right.
fn pine_needles(seed: u64) -> Vec<(Vec2, Vec2)> {
    let mut rng = SplitMix64::stream(seed, 0xA11E);
    let mut needles = Vec::new();
    let bundles = 22;
    for i in 0..bundles {
        let y = -0.95 + 1.15 * (i as f32 + rng.range(0.2, 0.8)) / bundles as f32;
        for side in [-1.0f32, 1.0] {
            for _ in 0..2 {
                let angle = rng.range(25.0, 55.0).to_radians();
                let length = rng.range(0.55, 0.80);
                let start = Vec2::new(0.0, y);
                let end = start + length * Vec2::new(side * angle.sin(), angle.cos());
                needles.push((start, end.clamp(Vec2::splat(-0.98), Vec2::splat(0.98))));
            }
        }
    }
    needles
}

/// Birch lenticels: short horizontal dashes (along `u`, around the stem), as
/// (u centre, v centre, half length, half thickness) in texture units.
fn birch_lenticels(seed: u64) -> Vec<[f32; 4]> {
    let mut rng = SplitMix64::stream(seed, 0x1E47);
    (0..110)
        .map(|_| {
            [
                rng.unit(),
                rng.unit(),
                rng.range(0.03, 0.11),
                rng.range(0.003, 0.007),
            ]
        })
        .collect()
}

fn on_lenticel(lenticels: &[[f32; 4]], u: f32, v: f32) -> bool {
    lenticels.iter().any(|&[cu, cv, half_len, half_thick]| {
        let du = wrapped_distance(u, cu);
        let dv = wrapped_distance(v, cv);
        // Lens-shaped: thickest in the middle.
        du < half_len && dv < half_thick * (1.0 - (du / half_len).powi(2)).sqrt().max(0.3)
    })
}

fn wrapped_distance(a: f32, b: f32) -> f32 {
    let d = (a - b).abs();
    d.min(1.0 - d)
}

/// Tileable value noise in [0, 1] on a `cells_u × cells_v` lattice that wraps at u, v = 1.
fn periodic_noise(seed: u64, u: f32, v: f32, cells_u: u32, cells_v: u32) -> f32 {
    let x = u * cells_u as f32;
    let y = v * cells_v as f32;
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (smooth(x - x0), smooth(y - y0));
    let (ix, iy) = (x0 as u32 % cells_u, y0 as u32 % cells_v);
    let (jx, jy) = ((ix + 1) % cells_u, (iy + 1) % cells_v);
    let a = hash2(seed, ix, iy);
    let b = hash2(seed, jx, iy);
    let c = hash2(seed, ix, jy);
    let d = hash2(seed, jx, jy);
    let top = a + (b - a) * fx;
    let bottom = c + (d - c) * fx;
    top + (bottom - top) * fy
}

/// Sum of `octaves` tileable noises, each twice as fine, normalised to [0, 1].
fn fbm(seed: u64, u: f32, v: f32, cells_u: u32, cells_v: u32, octaves: u32) -> f32 {
    let mut total = 0.0;
    let mut weight = 1.0;
    let mut norm = 0.0;
    for octave in 0..octaves {
        let k = 1 << octave;
        total += weight
            * periodic_noise(
                seed.wrapping_add(octave as u64),
                u,
                v,
                cells_u * k,
                cells_v * k,
            );
        norm += weight;
        weight *= 0.5;
    }
    total / norm
}

fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// A saw tooth in [0, 1): the fractional part, for leaf-margin teeth.
fn saw(x: f32) -> f32 {
    x - x.floor()
}

fn distance_to_segment(p: Vec2, a: Vec2, b: Vec2) -> f32 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    p.distance(a + ab * t)
}

fn scale_channel(c: u8, factor: f32) -> u8 {
    (c as f32 * factor).clamp(0.0, 255.0) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPES: [LeafShape; 7] = [
        LeafShape::MapleLobed,
        LeafShape::BuckeyePalmate,
        LeafShape::BirchOvate,
        LeafShape::CatalpaHeart,
        LeafShape::BeechElliptic,
        LeafShape::PineNeedles,
        LeafShape::Generic,
    ];

    fn opaque_fraction(t: &Texture) -> f32 {
        t.texels
            .iter()
            .filter(|x| x[3] >= crate::texture::ALPHA_CUTOFF)
            .count() as f32
            / t.texels.len() as f32
    }

    #[test]
    fn every_leaf_texture_has_transparent_and_opaque_texels_and_a_transparent_border() {
        for shape in SHAPES {
            let t = leaf_texture(shape, [80, 120, 40], 1);
            let f = opaque_fraction(&t);
            assert!((0.08..0.8).contains(&f), "{shape:?}: opaque fraction {f}");
            let corner = t.texel(Vec2::new(0.01, 0.01));
            assert_eq!(corner[3], 0, "{shape:?}: top-left corner must be a hole");
        }
    }

    #[test]
    fn leaf_silhouettes_differ_between_species() {
        let textures: Vec<Vec<bool>> = SHAPES
            .iter()
            .map(|&s| {
                leaf_texture(s, [80, 120, 40], 1)
                    .texels
                    .iter()
                    .map(|x| x[3] >= 128)
                    .collect()
            })
            .collect();
        for i in 0..textures.len() {
            for j in i + 1..textures.len() {
                let differing = textures[i]
                    .iter()
                    .zip(&textures[j])
                    .filter(|(a, b)| a != b)
                    .count();
                assert!(
                    differing > textures[i].len() / 20,
                    "{:?} and {:?} differ in only {differing} texels",
                    SHAPES[i],
                    SHAPES[j]
                );
            }
        }
    }

    #[test]
    fn leaf_colour_varies_but_stays_green() {
        let t = leaf_texture(LeafShape::BeechElliptic, [60, 105, 35], 3);
        let inside: Vec<[u8; 4]> = t.texels.iter().copied().filter(|x| x[3] == 255).collect();
        assert!(
            inside.iter().all(|x| x[1] > x[0] && x[1] > x[2]),
            "every leaf texel is green"
        );
        let min_g = inside
            .iter()
            .map(|x| x[1])
            .min()
            .expect("the leaf has texels");
        let max_g = inside
            .iter()
            .map(|x| x[1])
            .max()
            .expect("the leaf has texels");
        assert!(max_g - min_g >= 10, "green varies: {min_g}..{max_g}");
    }

    #[test]
    fn bark_textures_are_opaque_tileable_and_birch_is_white_with_dark_marks() {
        let birch = bark_texture(BarkStyle::Birch, 1);
        assert!(birch.texels.iter().all(|x| x[3] == 255));
        let bright = birch.texels.iter().filter(|x| x[0] > 190).count();
        let dark = birch.texels.iter().filter(|x| x[0] < 90).count();
        assert!(bright > birch.texels.len() / 2, "birch is mostly white");
        assert!(dark > 20, "birch has dark lenticels: {dark}");
        let pine = bark_texture(BarkStyle::Pine, 1);
        let mean =
            |t: &Texture| t.texels.iter().map(|x| x[0] as f32).sum::<f32>() / t.texels.len() as f32;
        assert!(mean(&pine) < mean(&birch) - 80.0);
        // Tileable: the noise at u = 0 and u = 1 is the same lattice value.
        for v in [0.1, 0.5, 0.9] {
            let a = periodic_noise(5, 0.0, v, 6, 4);
            let b = periodic_noise(5, 1.0, v, 6, 4);
            assert!((a - b).abs() < 1e-5);
        }
    }
}
