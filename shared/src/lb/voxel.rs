//! Voxelisation of a species mesh into the species' lattice (lb-model §1.4, §5, §9 #11, #12, #19):
//! the lattice frame (a cube enclosing the mesh bounds with empty padding sites), the one-sided
//! leaf and bark area per site, and the green/brown densities derived from them.
//!
//! Each triangle is cut into k² equal sub-triangles on a barycentric grid, k chosen so that a
//! sub-triangle edge is at most half a lattice spacing, and each sub-triangle's area goes to the
//! site nearest its centroid. A leaf sub-triangle contributes only its opaque part: its area
//! times the share of its UV footprint over leaf texels that pass the alpha cut-out
//! ([`opaque_coverage`], exact clipping against the texel squares), the same cut-out the tracer
//! applies (lb-model §5.1). Triangles are processed in parallel in fixed chunks whose
//! contributions are summed in chunk order, so the result is bit-identical whatever the thread
//! count.

use std::collections::HashMap;

use glam::{Vec2, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::material::opaque_coverage;
use super::solver::{Dims, Medium};
use crate::mesh::{Mesh, Surface};
use crate::texture::Texture;

/// Where lattice node (0, 0, 0) is and how far apart nodes are, in the species frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatticeFrame {
    /// Nodes per axis (the lattice is N³).
    pub n: u32,
    /// Position of node (0, 0, 0), metres, species frame.
    pub origin_m: [f32; 3],
    /// Node spacing λ, metres.
    pub spacing_m: f32,
}

impl LatticeFrame {
    /// The cube enclosing `lo..hi`, centred on it, with `padding` empty nodes on every side:
    /// λ = extent/(N − 1 − 2·padding).
    pub fn enclosing(lo: Vec3, hi: Vec3, n: u32, padding: u32) -> Result<Self, VoxelError> {
        if n < 2 * padding + 2 {
            return Err(VoxelError(format!(
                "lattice size {n} leaves no room inside {padding} padding sites"
            )));
        }
        let extent = (hi - lo).max_element().max(1e-3);
        let spacing_m = extent / (n - 1 - 2 * padding) as f32;
        let centre = (lo + hi) * 0.5;
        let half = spacing_m * (n - 1) as f32 * 0.5;
        Ok(Self {
            n,
            origin_m: (centre - Vec3::splat(half)).to_array(),
            spacing_m,
        })
    }

    /// Position of node (i, j, k), metres.
    pub fn node_position_m(&self, i: u32, j: u32, k: u32) -> Vec3 {
        Vec3::from(self.origin_m) + Vec3::new(i as f32, j as f32, k as f32) * self.spacing_m
    }

    /// Continuous lattice coordinates u = (p − o)/λ of a species-frame position (not clamped).
    pub fn lattice_coords(&self, pos_m: Vec3) -> Vec3 {
        (pos_m - Vec3::from(self.origin_m)) / self.spacing_m
    }

    /// Lattice extent.
    pub fn dims(&self) -> Dims {
        Dims::cube(self.n as usize)
    }
}

/// How site density follows from the area inside a site (lb-model §5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DensityModel {
    /// d = 1 − exp(−G a/λ²): the probability that a photon crossing the site hits a surface.
    #[default]
    LeafArea,
    /// Area per site over its maximum over the lattice, clamped to [0, 1].
    NormalisedArea,
}

/// How bark and leaves share a site (lb-model §5, §9 #12).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BarkModel {
    /// A = I + d_leaf Ω_green + d_bark Ω_brown, split by each surface's share of the interaction.
    #[default]
    Mixture,
    /// The whole site is brown if its bark area is at least its leaf area, else green.
    Label,
}

/// Voxelisation settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VoxelSettings {
    /// Lattice nodes per axis. Default 128.
    pub n: u32,
    /// Empty nodes on every side. Default 2.
    pub padding: u32,
    /// Density model. Default leaf-area.
    pub density: DensityModel,
    /// Bark/leaf sharing. Default mixture.
    pub bark: BarkModel,
    /// Projection factor G of one-sided leaf area (spherical leaf angles). Default 0.5.
    pub leaf_projection: f32,
    /// Projection factor of bark area (closed convex surfaces project a quarter of their area).
    /// Default 0.25.
    pub bark_projection: f32,
}

impl Default for VoxelSettings {
    fn default() -> Self {
        Self {
            n: 128,
            padding: 2,
            density: DensityModel::LeafArea,
            bark: BarkModel::Mixture,
            leaf_projection: 0.5,
            bark_projection: 0.25,
        }
    }
}

/// A voxelised species.
#[derive(Clone, Debug, PartialEq)]
pub struct Voxelized {
    /// The lattice frame in the species frame.
    pub frame: LatticeFrame,
    /// Green and brown densities.
    pub medium: Medium,
    /// One-sided opaque leaf area per site, m²: each leaf triangle's area times its alpha
    /// coverage.
    pub leaf_area_m2: Vec<f32>,
    /// Bark area per site, m².
    pub bark_area_m2: Vec<f32>,
}

/// Why a mesh cannot be voxelised.
#[derive(Debug, thiserror::Error)]
#[error("voxelisation: {0}")]
pub struct VoxelError(pub String);

const CHUNK_TRIANGLES: usize = 4096;
const MAX_SUBDIVISION: usize = 256;

/// Voxelises a species mesh whose leaf triangles are cut out by `leaf_texture` (the species'
/// leaf texture, sampled at the mesh's UVs as the tracer samples it).
pub fn voxelize(
    mesh: &Mesh,
    leaf_texture: &Texture,
    settings: &VoxelSettings,
) -> Result<Voxelized, VoxelError> {
    mesh.check()
        .map_err(|e| VoxelError(format!("invalid mesh: {e}")))?;
    let (lo, hi) = mesh
        .bounds()
        .ok_or_else(|| VoxelError("the mesh is empty".into()))?;
    if mesh.triangles.is_empty() {
        return Err(VoxelError("the mesh has no triangles".into()));
    }
    let frame = LatticeFrame::enclosing(lo, hi, settings.n, settings.padding)?;
    let n = settings.n as usize;
    let dims = frame.dims();
    let origin = Vec3::from(frame.origin_m);
    let inv = 1.0 / frame.spacing_m;
    let half_spacing = 0.5 * frame.spacing_m;
    let site_of = |p: Vec3| -> u32 {
        let u = ((p - origin) * inv).round();
        let c = |v: f32| (v.max(0.0) as usize).min(n - 1);
        dims.index(c(u.x), c(u.y), c(u.z)) as u32
    };
    let chunks: Vec<Vec<(u32, f32, bool)>> = mesh
        .triangles
        .par_chunks(CHUNK_TRIANGLES)
        .enumerate()
        .map(|(c, tris)| {
            let mut out = Vec::with_capacity(tris.len());
            // Leaf cards repeat the same texture coordinates, so most (sub-)triangles of a chunk
            // share a handful of UV footprints; the coverage depends on nothing else.
            let mut coverage_cache: HashMap<[u32; 6], f32> = HashMap::new();
            let mut coverage = |uv: [Vec2; 3]| -> f32 {
                let key = [uv[0].x, uv[0].y, uv[1].x, uv[1].y, uv[2].x, uv[2].y].map(f32::to_bits);
                *coverage_cache
                    .entry(key)
                    .or_insert_with(|| opaque_coverage(leaf_texture, uv) as f32)
            };
            for (k, tri) in tris.iter().enumerate() {
                let t = c * CHUNK_TRIANGLES + k;
                let [a, b, cc] = mesh.triangle_positions(t);
                let bark = mesh.surfaces[t] == Surface::Bark;
                let area = 0.5 * (b - a).cross(cc - a).length();
                if area.is_nan() || area <= 0.0 {
                    continue;
                }
                let [ua, ub, uc] = tri.map(|i| mesh.uvs[i as usize]);
                let longest = (b - a)
                    .length()
                    .max((cc - b).length())
                    .max((a - cc).length());
                let k = ((longest / half_spacing).ceil() as usize).clamp(1, MAX_SUBDIVISION);
                let mut push = |centroid: Vec3, area: f32, uv: [Vec2; 3]| {
                    let area = if bark { area } else { area * coverage(uv) };
                    if area > 0.0 {
                        out.push((site_of(centroid), area, bark));
                    }
                };
                if k == 1 {
                    push((a + b + cc) / 3.0, area, [ua, ub, uc]);
                    continue;
                }
                let sub = area / (k * k) as f32;
                let (eu, ev) = ((b - a) / k as f32, (cc - a) / k as f32);
                let (du, dv) = ((ub - ua) / k as f32, (uc - ua) / k as f32);
                for i in 0..k {
                    for j in 0..k - i {
                        let base = a + eu * i as f32 + ev * j as f32;
                        let uv = ua + du * i as f32 + dv * j as f32;
                        push(base + (eu + ev) / 3.0, sub, [uv, uv + du, uv + dv]);
                        if i + j + 1 < k {
                            push(
                                base + (eu + ev) * (2.0 / 3.0),
                                sub,
                                [uv + du, uv + du + dv, uv + dv],
                            );
                        }
                    }
                }
            }
            out
        })
        .collect();
    let sites = dims.sites();
    let mut leaf = vec![0.0f64; sites];
    let mut bark = vec![0.0f64; sites];
    for chunk in &chunks {
        for &(site, area, is_bark) in chunk {
            if is_bark {
                bark[site as usize] += f64::from(area);
            } else {
                leaf[site as usize] += f64::from(area);
            }
        }
    }
    let (green, brown) = densities_from_areas(&leaf, &bark, frame.spacing_m, settings);
    Ok(Voxelized {
        frame,
        medium: Medium { dims, green, brown },
        leaf_area_m2: leaf.iter().map(|&v| v as f32).collect(),
        bark_area_m2: bark.iter().map(|&v| v as f32).collect(),
    })
}

/// Green and brown densities of sites holding one-sided opaque leaf area `leaf_m2` and bark area
/// `bark_m2` (m², per site, same indexing) on a lattice of spacing `spacing_m`, under the density
/// and bark models of `settings` (lb-model §5). Shared by the species voxelisation and the scene
/// lattice ([`super::scene`]), so that both turn area into density alike.
pub fn densities_from_areas(
    leaf_m2: &[f64],
    bark_m2: &[f64],
    spacing_m: f32,
    settings: &VoxelSettings,
) -> (Vec<f32>, Vec<f32>) {
    debug_assert_eq!(leaf_m2.len(), bark_m2.len());
    let sites = leaf_m2.len();
    let (leaf, bark) = (leaf_m2, bark_m2);
    let lambda2 = f64::from(spacing_m).powi(2);
    let max_total = leaf
        .iter()
        .zip(bark.iter())
        .map(|(l, b)| l + b)
        .fold(0.0f64, f64::max);
    let mut green = vec![0.0f32; sites];
    let mut brown = vec![0.0f32; sites];
    for i in 0..sites {
        let tl = f64::from(settings.leaf_projection) * leaf[i] / lambda2;
        let tb = f64::from(settings.bark_projection) * bark[i] / lambda2;
        if tl + tb <= 0.0 {
            continue;
        }
        let d = match settings.density {
            DensityModel::LeafArea => 1.0 - (-(tl + tb)).exp(),
            DensityModel::NormalisedArea => ((leaf[i] + bark[i]) / max_total).min(1.0),
        };
        let (g, b) = match settings.bark {
            BarkModel::Mixture => (d * tl / (tl + tb), d * tb / (tl + tb)),
            BarkModel::Label if bark[i] >= leaf[i] => (0.0, d),
            BarkModel::Label => (d, 0.0),
        };
        green[i] = g as f32;
        brown[i] = (b as f32).min(1.0 - green[i]);
    }
    (green, brown)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A leaf texture with no holes: every leaf triangle counts whole.
    fn opaque() -> Texture {
        Texture::solid([60, 110, 40, 255])
    }

    fn quad(mesh: &mut Mesh, corner: Vec3, u: Vec3, v: Vec3, surface: Surface) {
        let n = u.cross(v).normalize();
        let i = [corner, corner + u, corner + u + v, corner + v]
            .map(|p| mesh.push_vertex(p, n, Vec2::ZERO));
        mesh.push_triangle([i[0], i[1], i[2]], surface);
        mesh.push_triangle([i[0], i[2], i[3]], surface);
    }

    #[test]
    fn voxelisation_conserves_area_and_keeps_padding_empty() {
        let mut mesh = Mesh::default();
        quad(
            &mut mesh,
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(4.0, 0.0, 0.0),
            Vec3::new(0.0, 3.0, 2.0),
            Surface::Leaf,
        );
        quad(
            &mut mesh,
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.1, 0.0, 0.0),
            Vec3::new(0.0, 0.0, 2.0),
            Surface::Bark,
        );
        let settings = VoxelSettings {
            n: 32,
            ..VoxelSettings::default()
        };
        let v = voxelize(&mesh, &opaque(), &settings).expect("valid mesh");
        let leaf: f64 = v.leaf_area_m2.iter().map(|&a| f64::from(a)).sum();
        let bark: f64 = v.bark_area_m2.iter().map(|&a| f64::from(a)).sum();
        assert!((leaf - 4.0 * 13f64.sqrt()).abs() < 1e-3, "leaf area {leaf}");
        assert!((bark - 0.2).abs() < 1e-4, "bark area {bark}");
        let d = v.frame.dims();
        for z in 0..32 {
            for y in 0..32 {
                for x in 0..32 {
                    let edge = [x, y, z].iter().any(|c| !(2..=29).contains(c));
                    let i = d.index(x, y, z);
                    if edge {
                        assert_eq!(
                            v.medium.green[i] + v.medium.brown[i],
                            0.0,
                            "padding site ({x},{y},{z})"
                        );
                    }
                    assert!(v.medium.green[i] + v.medium.brown[i] <= 1.0);
                }
            }
        }
        // The largest extent (4 m along x) spans nodes 2..=29.
        assert!((v.frame.spacing_m - 4.0 / 27.0).abs() < 1e-6);
    }

    #[test]
    fn density_is_one_minus_exp_of_projected_area() {
        // One leaf triangle inside a single site.
        let mut mesh = Mesh::default();
        let s = 0.01;
        let p = [Vec3::ZERO, Vec3::new(s, 0.0, 0.0), Vec3::new(0.0, s, 0.0)];
        let i = p.map(|q| mesh.push_vertex(q, Vec3::Z, Vec2::ZERO));
        mesh.push_triangle(i, Surface::Leaf);
        let far = [
            Vec3::new(1.0, 1.0, 1.0),
            Vec3::new(1.0 + 1e-4, 1.0, 1.0),
            Vec3::new(1.0, 1.0 + 1e-4, 1.0),
        ];
        let j = far.map(|q| mesh.push_vertex(q, Vec3::Z, Vec2::ZERO));
        mesh.push_triangle(j, Surface::Leaf);
        let v = voxelize(
            &mesh,
            &opaque(),
            &VoxelSettings {
                n: 16,
                ..VoxelSettings::default()
            },
        )
        .expect("valid");
        let (site, &area) = v
            .leaf_area_m2
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .expect("sites");
        let lambda2 = v.frame.spacing_m * v.frame.spacing_m;
        let want = 1.0 - (-0.5 * area / lambda2).exp();
        assert!((v.medium.green[site] - want).abs() < 1e-6);
        assert!((area - 0.5 * s * s).abs() < 1e-9);
    }

    #[test]
    fn label_mode_makes_bark_majority_sites_brown_and_is_deterministic() {
        let mut mesh = Mesh::default();
        quad(
            &mut mesh,
            Vec3::ZERO,
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Surface::Bark,
        );
        quad(
            &mut mesh,
            Vec3::new(0.0, 0.0, 0.5),
            Vec3::new(0.5, 0.0, 0.0),
            Vec3::new(0.0, 0.5, 0.0),
            Surface::Leaf,
        );
        quad(
            &mut mesh,
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Surface::Leaf,
        );
        let settings = VoxelSettings {
            n: 12,
            bark: BarkModel::Label,
            ..VoxelSettings::default()
        };
        let a = voxelize(&mesh, &opaque(), &settings).expect("valid");
        let b = voxelize(&mesh, &opaque(), &settings).expect("valid");
        assert_eq!(a, b);
        for i in 0..a.leaf_area_m2.len() {
            if a.bark_area_m2[i] > a.leaf_area_m2[i] {
                assert_eq!(a.medium.green[i], 0.0);
                assert!(a.medium.brown[i] > 0.0);
            } else if a.leaf_area_m2[i] > 0.0 {
                assert_eq!(a.medium.brown[i], 0.0);
            }
        }
        assert!(a.medium.brown.iter().any(|&v| v > 0.0) && a.medium.green.iter().any(|&v| v > 0.0));
    }

    /// A leaf card as the tree generator builds it: corners (0, 1), (1, 1), (1, 0), (0, 0) in
    /// texture space, scaled by `uv_scale` (more than 1 repeats the texture).
    fn card(mesh: &mut Mesh, corner: Vec3, u: Vec3, v: Vec3, uv_scale: Vec2, surface: Surface) {
        let n = u.cross(v).normalize();
        let corners = [
            (corner, Vec2::new(0.0, 1.0)),
            (corner + u, Vec2::new(1.0, 1.0)),
            (corner + u + v, Vec2::new(1.0, 0.0)),
            (corner + v, Vec2::new(0.0, 0.0)),
        ];
        let i = corners.map(|(p, uv)| mesh.push_vertex(p, n, uv * uv_scale));
        mesh.push_triangle([i[0], i[1], i[2]], surface);
        mesh.push_triangle([i[0], i[2], i[3]], surface);
    }

    /// A 16 × 10 texture with exactly 64 of its 160 texels (40 %) opaque, scattered irregularly
    /// (a fixed shuffle), the rest fully transparent.
    fn forty_percent_texture() -> Texture {
        let mut order: Vec<usize> = (0..160).collect();
        let mut h: u64 = 0x9E37_79B9_7F4A_7C15;
        for i in (1..order.len()).rev() {
            h ^= h << 13;
            h ^= h >> 7;
            h ^= h << 17;
            order.swap(i, (h % (i as u64 + 1)) as usize);
        }
        let mut texels = vec![[90, 130, 50, 0]; 160];
        for &i in &order[..64] {
            texels[i][3] = 255;
        }
        Texture {
            width: 16,
            height: 10,
            texels,
        }
    }

    fn total(area_m2: &[f32]) -> f64 {
        area_m2.iter().map(|&a| f64::from(a)).sum()
    }

    #[test]
    fn leaf_card_with_a_forty_percent_opaque_texture_deposits_forty_percent_of_its_area() {
        // The two triangles of a card cover the texture square exactly once (or twice, with the
        // texture repeated twice along u), so their opaque parts add up to exactly 40 % of the
        // card in exact arithmetic: opaque_coverage clips each (sub-)triangle against the texel
        // squares. What is left is f32 rounding of the sub-triangles' corners and areas and of
        // the per-site sums, ~1e-6 relative (measured: 3e-8 for the large cards, 2e-6 for the
        // small one); the bound is 1e-4. A whole-card count would give 100 %, 150 % too much.
        let texture = forty_percent_texture();
        for uv_scale in [Vec2::ONE, Vec2::new(2.0, 1.0)] {
            // A 2 m × 1.5 m card: on 16³ nodes λ ≈ 0.18 m, so each triangle is cut into
            // hundreds of sub-triangles with their own UV footprints.
            let mut mesh = Mesh::default();
            card(
                &mut mesh,
                Vec3::ZERO,
                Vec3::new(2.0, 0.0, 0.0),
                Vec3::new(0.0, 0.9, 1.2),
                uv_scale,
                Surface::Leaf,
            );
            // Bark is never cut out: the same card as bark keeps all its area.
            card(
                &mut mesh,
                Vec3::new(0.0, 0.5, 0.0),
                Vec3::new(2.0, 0.0, 0.0),
                Vec3::new(0.0, 0.0, 1.5),
                uv_scale,
                Surface::Bark,
            );
            let settings = VoxelSettings {
                n: 16,
                ..VoxelSettings::default()
            };
            let v = voxelize(&mesh, &texture, &settings).expect("valid mesh");
            let (leaf, bark) = (total(&v.leaf_area_m2), total(&v.bark_area_m2));
            assert!(
                (leaf / 3.0 - 0.4).abs() <= 0.4e-4,
                "uv scale {uv_scale}: opaque share {}",
                leaf / 3.0
            );
            assert!(
                (bark / 3.0 - 1.0).abs() <= 1e-4,
                "bark share {}",
                bark / 3.0
            );
        }
        // A card far smaller than a site (one sub-triangle per triangle) does the same.
        let mut mesh = Mesh::default();
        card(
            &mut mesh,
            Vec3::new(1.0, 1.0, 1.0),
            Vec3::new(0.01, 0.0, 0.0),
            Vec3::new(0.0, 0.01, 0.0),
            Vec2::ONE,
            Surface::Leaf,
        );
        card(
            &mut mesh,
            Vec3::ZERO,
            Vec3::new(0.01, 0.0, 0.0),
            Vec3::new(0.0, 0.0, 3.0),
            Vec2::ONE,
            Surface::Bark,
        );
        let v = voxelize(
            &mesh,
            &texture,
            &VoxelSettings {
                n: 16,
                ..VoxelSettings::default()
            },
        )
        .expect("valid mesh");
        let leaf = total(&v.leaf_area_m2);
        assert!(
            (leaf / 1e-4 - 0.4).abs() <= 0.4e-4,
            "small card: opaque share {}",
            leaf / 1e-4
        );
        // The densities follow the opaque area, not the card area.
        let (site, &area) = v
            .leaf_area_m2
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .expect("sites");
        let lambda2 = v.frame.spacing_m * v.frame.spacing_m;
        let want = 1.0 - (-0.5 * area / lambda2).exp();
        assert!((v.medium.green[site] - want).abs() < 1e-6);
    }

    #[test]
    fn leaf_cards_over_transparent_texels_deposit_nothing() {
        let mut mesh = Mesh::default();
        card(
            &mut mesh,
            Vec3::ZERO,
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Vec2::ONE,
            Surface::Leaf,
        );
        card(
            &mut mesh,
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(0.1, 0.0, 0.0),
            Vec3::new(0.0, 0.1, 0.0),
            Vec2::ONE,
            Surface::Bark,
        );
        let hole = Texture::solid([90, 130, 50, ALPHA_JUST_BELOW_CUTOFF]);
        let settings = VoxelSettings {
            n: 16,
            ..VoxelSettings::default()
        };
        let v = voxelize(&mesh, &hole, &settings).expect("valid mesh");
        assert_eq!(total(&v.leaf_area_m2), 0.0);
        assert!(v.medium.green.iter().all(|&g| g == 0.0));
        assert!((total(&v.bark_area_m2) - 0.01).abs() < 1e-6);
        // One step up, at the cut-out, the same leaf counts whole.
        let solid = Texture::solid([90, 130, 50, crate::texture::ALPHA_CUTOFF]);
        let v = voxelize(&mesh, &solid, &settings).expect("valid mesh");
        assert!((total(&v.leaf_area_m2) - 1.0).abs() < 1e-5);
    }

    /// The largest alpha that the cut-out treats as a hole.
    const ALPHA_JUST_BELOW_CUTOFF: u8 = crate::texture::ALPHA_CUTOFF - 1;

    #[test]
    fn empty_mesh_is_an_error() {
        assert!(voxelize(&Mesh::default(), &opaque(), &VoxelSettings::default()).is_err());
    }
}
