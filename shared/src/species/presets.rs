//! The built-in species: Weber–Penn parameters, leaf and bark styles and triangle targets for
//! the five broadleaf trees of the seed's beech forest and one conifer. The triangle targets
//! are the seed's per-species counts; the shapes follow the species' habits (sizes in metres).

use super::textures::{BarkStyle, LeafShape};
use super::tree::{CrownShape, LeafParams, LevelParams, TreeParams};

/// A preset: generator parameters plus its looks.
#[derive(Clone, Debug)]
pub(crate) struct Preset {
    /// Name as used in scene files.
    pub name: &'static str,
    /// Generator parameters.
    pub tree: TreeParams,
    /// Leaf silhouette.
    pub leaf_shape: LeafShape,
    /// Base leaf colour, sRGB.
    pub leaf_rgb: [u8; 3],
    /// Bark pattern.
    pub bark_style: BarkStyle,
}

#[allow(clippy::too_many_arguments)]
fn level(
    branches: f32,
    length: f32,
    length_v: f32,
    down_deg: f32,
    down_top_deg: f32,
    down_v_deg: f32,
    curve_res: u32,
    curve_deg: f32,
    curve_v_deg: f32,
    sides: u32,
) -> LevelParams {
    LevelParams {
        branches,
        length,
        length_v,
        down_deg,
        down_top_deg,
        down_v_deg,
        rotate_deg: 140.0,
        rotate_v_deg: 30.0,
        curve_res,
        curve_deg,
        curve_v_deg,
        sides,
    }
}

/// The preset called `name`, if there is one.
pub(crate) fn preset(name: &str) -> Option<Preset> {
    let p = match name {
        // Acer rubrum: ~15 m, oval crown of ascending branches, 3–5-lobed leaves ~10 cm.
        "red_maple" => Preset {
            name: "red_maple",
            tree: TreeParams {
                shape: CrownShape::TendFlame,
                height_m: 12.0,
                height_v_m: 0.8,
                base_size: 0.22,
                ratio: 0.020,
                ratio_power: 1.3,
                flare: 0.5,
                tip_radius_fraction: 0.06,
                attraction_up: 0.4,
                whorl_size: 0,
                levels: vec![
                    level(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 8, 0.0, 12.0, 14),
                    level(24.0, 0.52, 0.08, 55.0, 32.0, 10.0, 5, 10.0, 30.0, 7),
                    level(14.0, 0.42, 0.10, 45.0, 40.0, 15.0, 3, 0.0, 30.0, 4),
                    level(9.0, 0.38, 0.10, 45.0, 45.0, 15.0, 2, 0.0, 20.0, 3),
                ],
                leaves: LeafParams {
                    per_node: 2,
                    length_m: 0.13,
                    width_m: 0.13,
                    size_v: 0.2,
                    down_deg: 50.0,
                    down_v_deg: 15.0,
                    petiole_m: 0.05,
                    twist_v_deg: 30.0,
                    face_up: 0.7,
                    upper_level_density: 0.5,
                },
                bark_tile_m: 0.5,
                target_triangles: 115_529,
            },
            leaf_shape: LeafShape::MapleLobed,
            leaf_rgb: [92, 124, 42],
            bark_style: BarkStyle::Maple,
        },
        // Aesculus glabra: ~10 m, short trunk, broad rounded dense crown, palmate leaves ~25 cm.
        "ohio_buckeye" => Preset {
            name: "ohio_buckeye",
            tree: TreeParams {
                shape: CrownShape::Hemispherical,
                height_m: 9.0,
                height_v_m: 0.6,
                base_size: 0.18,
                ratio: 0.028,
                ratio_power: 1.25,
                flare: 0.4,
                tip_radius_fraction: 0.06,
                attraction_up: 0.2,
                whorl_size: 0,
                levels: vec![
                    level(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 6, 0.0, 15.0, 12),
                    level(22.0, 0.58, 0.10, 62.0, 40.0, 10.0, 6, 18.0, 30.0, 8),
                    level(16.0, 0.45, 0.10, 50.0, 45.0, 15.0, 4, 0.0, 35.0, 5),
                    level(8.0, 0.40, 0.10, 45.0, 45.0, 15.0, 3, 0.0, 25.0, 4),
                ],
                leaves: LeafParams {
                    per_node: 2,
                    length_m: 0.18,
                    width_m: 0.18,
                    size_v: 0.2,
                    down_deg: 55.0,
                    down_v_deg: 15.0,
                    petiole_m: 0.08,
                    twist_v_deg: 25.0,
                    face_up: 0.8,
                    upper_level_density: 0.3,
                },
                bark_tile_m: 0.5,
                target_triangles: 168_520,
            },
            leaf_shape: LeafShape::BuckeyePalmate,
            leaf_rgb: [78, 118, 40],
            bark_style: BarkStyle::Buckeye,
        },
        // Betula papyrifera: ~18 m, slender white trunk, narrow open crown, fine drooping twigs,
        // ovate leaves ~7 cm.
        "paper_birch" => Preset {
            name: "paper_birch",
            tree: TreeParams {
                shape: CrownShape::TendFlame,
                height_m: 15.5,
                height_v_m: 1.0,
                base_size: 0.30,
                ratio: 0.012,
                ratio_power: 1.4,
                flare: 0.3,
                tip_radius_fraction: 0.06,
                attraction_up: -0.35,
                whorl_size: 0,
                levels: vec![
                    level(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 10, 0.0, 10.0, 12),
                    level(34.0, 0.30, 0.06, 45.0, 30.0, 10.0, 5, 5.0, 25.0, 6),
                    level(18.0, 0.48, 0.10, 40.0, 40.0, 15.0, 4, -10.0, 25.0, 4),
                    level(12.0, 0.45, 0.10, 35.0, 35.0, 15.0, 3, -10.0, 20.0, 3),
                ],
                leaves: LeafParams {
                    per_node: 1,
                    length_m: 0.08,
                    width_m: 0.07,
                    size_v: 0.2,
                    down_deg: 45.0,
                    down_v_deg: 15.0,
                    petiole_m: 0.02,
                    twist_v_deg: 40.0,
                    face_up: 0.5,
                    upper_level_density: 0.3,
                },
                bark_tile_m: 0.4,
                target_triangles: 372_896,
            },
            leaf_shape: LeafShape::BirchOvate,
            leaf_rgb: [98, 134, 46],
            bark_style: BarkStyle::Birch,
        },
        // Catalpa bignonioides: ~12 m, short crooked trunk, broad irregular open crown, few
        // thick branches, big heart-shaped leaves ~25 cm in whorls of three.
        "southern_catalpa" => Preset {
            name: "southern_catalpa",
            tree: TreeParams {
                shape: CrownShape::Spherical,
                height_m: 6.8,
                height_v_m: 0.8,
                base_size: 0.25,
                ratio: 0.032,
                ratio_power: 1.1,
                flare: 0.5,
                tip_radius_fraction: 0.06,
                attraction_up: 0.15,
                whorl_size: 0,
                levels: vec![
                    level(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 8, 0.0, 30.0, 12),
                    level(12.0, 0.90, 0.20, 68.0, 48.0, 22.0, 8, 20.0, 70.0, 10),
                    level(12.0, 0.45, 0.12, 50.0, 50.0, 20.0, 5, 0.0, 50.0, 5),
                    level(7.0, 0.35, 0.10, 45.0, 45.0, 15.0, 3, 0.0, 30.0, 4),
                ],
                leaves: LeafParams {
                    per_node: 3,
                    length_m: 0.19,
                    width_m: 0.19,
                    size_v: 0.25,
                    down_deg: 60.0,
                    down_v_deg: 15.0,
                    petiole_m: 0.10,
                    twist_v_deg: 25.0,
                    face_up: 0.85,
                    upper_level_density: 0.3,
                },
                bark_tile_m: 0.5,
                target_triangles: 155_342,
            },
            leaf_shape: LeafShape::CatalpaHeart,
            leaf_rgb: [104, 142, 56],
            bark_style: BarkStyle::Catalpa,
        },
        // Fagus grandifolia: ~22 m, stout smooth grey trunk, broad dense rounded crown of long
        // spreading branches, elliptic leaves ~9 cm in flat sprays.
        "american_beech" => Preset {
            name: "american_beech",
            tree: TreeParams {
                shape: CrownShape::Hemispherical,
                height_m: 21.0,
                height_v_m: 1.0,
                base_size: 0.20,
                ratio: 0.022,
                ratio_power: 1.5,
                flare: 0.6,
                tip_radius_fraction: 0.06,
                attraction_up: 0.1,
                whorl_size: 0,
                levels: vec![
                    level(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 10, 0.0, 10.0, 16),
                    level(30.0, 0.50, 0.08, 65.0, 40.0, 10.0, 6, 15.0, 25.0, 8),
                    level(20.0, 0.45, 0.10, 55.0, 50.0, 15.0, 4, 0.0, 30.0, 5),
                    level(12.0, 0.45, 0.10, 50.0, 50.0, 15.0, 2, 0.0, 20.0, 3),
                ],
                leaves: LeafParams {
                    per_node: 1,
                    length_m: 0.17,
                    width_m: 0.12,
                    size_v: 0.2,
                    down_deg: 55.0,
                    down_v_deg: 10.0,
                    petiole_m: 0.01,
                    twist_v_deg: 15.0,
                    face_up: 0.9,
                    upper_level_density: 0.7,
                },
                bark_tile_m: 0.6,
                target_triangles: 496_719,
            },
            leaf_shape: LeafShape::BeechElliptic,
            leaf_rgb: [64, 108, 36],
            bark_style: BarkStyle::Beech,
        },
        // Pinus strobus: ~25 m, straight trunk, whorls of near-horizontal branches with upturned
        // tips, conical crown; needles in sprays along the twigs.
        "eastern_white_pine" => Preset {
            name: "eastern_white_pine",
            tree: TreeParams {
                shape: CrownShape::Conical,
                height_m: 24.0,
                height_v_m: 1.2,
                base_size: 0.25,
                ratio: 0.018,
                ratio_power: 1.2,
                flare: 0.4,
                tip_radius_fraction: 0.06,
                attraction_up: 0.0,
                whorl_size: 5,
                levels: vec![
                    level(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 12, 0.0, 4.0, 12),
                    level(100.0, 0.30, 0.05, 84.0, 70.0, 6.0, 5, 22.0, 12.0, 6),
                    level(26.0, 0.30, 0.08, 60.0, 60.0, 15.0, 2, 0.0, 15.0, 3),
                ],
                leaves: LeafParams {
                    per_node: 1,
                    length_m: 0.34,
                    width_m: 0.30,
                    size_v: 0.15,
                    down_deg: 15.0,
                    down_v_deg: 10.0,
                    petiole_m: 0.0,
                    twist_v_deg: 35.0,
                    face_up: 0.8,
                    upper_level_density: 0.0,
                },
                bark_tile_m: 0.6,
                target_triangles: 240_000,
            },
            leaf_shape: LeafShape::PineNeedles,
            leaf_rgb: [46, 88, 52],
            bark_style: BarkStyle::Pine,
        },
        _ => return None,
    };
    Some(p)
}
