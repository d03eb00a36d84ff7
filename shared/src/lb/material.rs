//! One material model (lb-model §5.1): what the lattice-Boltzmann medium of a species takes from
//! the same data the shading uses, its leaf and bark textures.
//!
//! Owns three things:
//!
//! - [`SpeciesMaterial`]: the texture statistics, i.e. the mean linear albedo of the leaf texture
//!   over its opaque texels (alpha at or above [`ALPHA_CUTOFF`], the tracer's cut-out), the share
//!   of opaque texels, and the mean linear albedo of the bark texture.
//! - [`SpeciesMaterial::optics`]: the per-channel optics a species solve uses
//!   ([`SpeciesOptics`]). With `lighting.leaf_optics = "texture"` (the default) the leaf
//!   reflectance is the texture's mean opaque albedo R_c, which is what the shading reflects, and
//!   the transmittance is T_c = R_c (T/R)_c with the species' ratio
//!   ([`species_transmittance_over_reflectance`]: its own, from a glTF transmission extension,
//!   else the scene's `leaf_transmittance` over `leaf_reflectance`), which is what the shading
//!   transmits. With `"scene"` every species takes the scene's R and T as given, its own ratio
//!   included (the measured-optics reading). Bark sites back-scatter
//!   (g = −1) with the bark texture's mean albedo unless `lighting.bark_albedo` overrides it.
//! - [`opaque_coverage`]: the share of a leaf triangle's UV footprint that lies over opaque
//!   texels, which the voxelisation multiplies into the leaf area (lb-model §5).

use glam::Vec2;
use serde::{Deserialize, Serialize};

use super::optics::ScatterParams;
use super::settings::{LightingSettings, SettingsError};
use super::solver::ChannelOptics;
use crate::species::SpeciesModel;
use crate::texture::{srgb_to_linear, Texture, ALPHA_CUTOFF};

/// Where the leaf optics of the LB medium come from (`lighting.leaf_optics`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LeafOptics {
    /// From the species' leaf texture, as the shading sees it: R_c = mean linear albedo of the
    /// opaque texels, T_c = R_c (T/R)_c with the scene's ratio (lb-model §5.1). The default.
    #[default]
    Texture,
    /// The scene's `leaf_reflectance` and `leaf_transmittance` as they are, for every species
    /// (the seed's measured-optics reading; the light field then no longer matches the texture
    /// that the renderer modulates it with).
    Scene,
}

/// Texture statistics of one species that the LB medium uses.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SpeciesMaterial {
    /// Share of the leaf texture's texels that pass the alpha cut-out, in [0, 1].
    pub leaf_opaque_fraction: f64,
    /// Mean linear RGB of the opaque leaf texels; `None` when no texel is opaque.
    pub leaf_albedo: Option<[f64; 3]>,
    /// Mean linear RGB of every bark texel (bark is never cut out).
    pub bark_albedo: [f64; 3],
    /// The species' own leaf T/R per channel ([`SpeciesModel::leaf_t_over_r`]); `None` takes
    /// the scene's.
    pub leaf_t_over_r: Option<[f64; 3]>,
}

impl SpeciesMaterial {
    /// The statistics of a leaf and a bark texture.
    pub fn from_textures(leaf: &Texture, bark: &Texture) -> Self {
        let (opaque, leaf_sum) = linear_sum(leaf, |t| t[3] >= ALPHA_CUTOFF);
        let (all, bark_sum) = linear_sum(bark, |_| true);
        let leaf_texels = leaf.texels.len().max(1) as f64;
        Self {
            leaf_opaque_fraction: opaque as f64 / leaf_texels,
            leaf_albedo: (opaque > 0).then(|| leaf_sum.map(|s| s / opaque as f64)),
            bark_albedo: bark_sum.map(|s| s / all.max(1) as f64),
            leaf_t_over_r: None,
        }
    }

    /// The statistics of a species' textures, with its own leaf T/R if it has one.
    pub fn of(species: &SpeciesModel) -> Self {
        Self {
            leaf_t_over_r: species.leaf_t_over_r.map(|r| r.map(f64::from)),
            ..Self::from_textures(&species.leaf_texture, &species.bark_texture)
        }
    }

    /// The optics a species solve uses under `settings` (lb-model §2.5, §5.1): leaves from the
    /// texture or the scene (`leaf_optics`), bark from `bark_albedo` or the bark texture.
    /// Errors name the setting to change: a texture whose opaque albedo, with the scene's T/R,
    /// would scatter more than it receives (R + T > 1), or a leaf texture with no opaque texel.
    pub fn optics(&self, settings: &LightingSettings) -> Result<SpeciesOptics, SettingsError> {
        let scene_r = settings.leaf_reflectance.map(f64::from);
        let scene_t = settings.leaf_transmittance.map(f64::from);
        let (leaf_r, leaf_t) = match settings.leaf_optics {
            LeafOptics::Scene => (scene_r, scene_t),
            LeafOptics::Texture => {
                let albedo = self.leaf_albedo.ok_or_else(|| SettingsError {
                    field: "leaf_optics",
                    message: format!(
                        "the leaf texture has no texel with alpha ≥ {ALPHA_CUTOFF}, so its leaves \
                         are invisible and have no optics; fix the texture or set \
                         leaf_optics = \"scene\""
                    ),
                })?;
                let ratio = self
                    .leaf_t_over_r
                    .unwrap_or_else(|| transmittance_over_reflectance(settings));
                let t = std::array::from_fn(|c| albedo[c] * ratio[c]);
                (albedo, t)
            }
        };
        let bark = match settings.bark_albedo {
            Some(b) => b.map(f64::from),
            None => self.bark_albedo,
        };
        let mut channels = [ChannelOptics::single(ScatterParams::brown(0.0)); 3];
        for (c, o) in channels.iter_mut().enumerate() {
            let (r, t) = (leaf_r[c], leaf_t[c]);
            if settings.leaf_optics == LeafOptics::Texture && r + t > 1.0 {
                let source = if self.leaf_t_over_r.is_some() {
                    "species' own T/R (from its glTF leaf materials' KHR_materials_diffuse_\
                     transmission or KHR_materials_transmission)"
                } else {
                    "scene's T/R (leaf_transmittance / leaf_reflectance)"
                };
                return Err(SettingsError {
                    field: "leaf_optics",
                    message: format!(
                        "channel {c}: the leaf texture's mean opaque albedo R = {r:.4} with the \
                         {source} = {:.4} gives R + T = {:.4} > 1; darken the leaf texture, \
                         lower the ratio, or set leaf_optics = \"scene\"",
                        t / r,
                        r + t
                    ),
                });
            }
            let green = ScatterParams::from_leaf(r, t, f64::from(settings.absorptance_scale))
                .map_err(|e| SettingsError {
                    field: match settings.leaf_optics {
                        LeafOptics::Texture => "leaf_optics",
                        LeafOptics::Scene => "leaf_transmittance",
                    },
                    message: format!("channel {c}: {e}"),
                })?;
            *o = ChannelOptics {
                green,
                brown: ScatterParams::brown(bark[c]),
            };
        }
        Ok(SpeciesOptics {
            leaf_reflectance: leaf_r,
            leaf_transmittance: leaf_t,
            bark_albedo: bark,
            channels,
        })
    }
}

/// A species' leaf transmittance over reflectance per channel: its own
/// ([`SpeciesModel::leaf_t_over_r`], from a glTF transmission extension), else the scene's
/// ([`transmittance_over_reflectance`]). The one place the choice is made: the shading, the path
/// integrator, the GPU backend and the LB medium (`leaf_optics = "texture"`) all take it.
pub fn species_transmittance_over_reflectance(
    species: &SpeciesModel,
    settings: &LightingSettings,
) -> [f64; 3] {
    match species.leaf_t_over_r {
        Some(own) => own.map(f64::from),
        None => transmittance_over_reflectance(settings),
    }
}

/// The scene's leaf transmittance over reflectance per channel, 0 where R = 0: the factor the
/// shading applies to the texture colour for light passing through a leaf.
pub fn transmittance_over_reflectance(settings: &LightingSettings) -> [f64; 3] {
    std::array::from_fn(|c| {
        let (r, t) = (settings.leaf_reflectance[c], settings.leaf_transmittance[c]);
        if r > 0.0 {
            f64::from(t) / f64::from(r)
        } else {
            0.0
        }
    })
}

/// The optics of one species' solve, per channel (R, G, B), and what they were made from.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SpeciesOptics {
    /// Leaf reflectance R per channel that the medium uses.
    pub leaf_reflectance: [f64; 3],
    /// Leaf transmittance T per channel that the medium uses.
    pub leaf_transmittance: [f64; 3],
    /// Scattering albedo of brown (bark) sites per channel.
    pub bark_albedo: [f64; 3],
    /// Green and brown scattering parameters per channel.
    pub channels: [ChannelOptics; 3],
}

/// Counts the texels that `keep` accepts and sums their linear RGB.
fn linear_sum(texture: &Texture, keep: impl Fn(&[u8; 4]) -> bool) -> (usize, [f64; 3]) {
    texture
        .texels
        .iter()
        .filter(|t| keep(t))
        .fold((0, [0.0; 3]), |(n, s), t| {
            (
                n + 1,
                std::array::from_fn(|c| s[c] + f64::from(srgb_to_linear(t[c]))),
            )
        })
}

/// Footprints covering more texel cells than this are sampled ([`SAMPLED_GRID`]) instead of
/// clipped exactly: 2²² cells is 256 repeats of a 128² texture.
const MAX_EXACT_CELLS: f64 = (1u64 << 22) as f64;
/// Sub-triangles per edge of the sampled estimate: 2²⁰ sample points.
const SAMPLED_GRID: u32 = 1024;
/// Twice the UV area, in texel², below which a triangle counts as degenerate (a point or a line
/// in texture space) and takes the cut-out of the texel under its centroid.
const DEGENERATE_AREA2_TEXEL2: f64 = 1e-12;

/// The share of the triangle `uv` (texture coordinates, repeating as the tracer samples them)
/// that lies over texels passing the alpha cut-out, in [0, 1]: the opaque part of a leaf
/// triangle, since texture coordinates are affine over the triangle.
///
/// Exact for footprints up to 2²² texel cells: the triangle is clipped against every opaque
/// texel square it overlaps (cells wholly inside it count whole). Larger footprints (hundreds of
/// texture repeats) are estimated from the centroids of a 1024 × 1024 barycentric grid of
/// sub-triangles. A degenerate footprint (all corners on one point or line in texture space)
/// takes the cut-out of the texel under its centroid, 0 or 1.
pub fn opaque_coverage(texture: &Texture, uv: [Vec2; 3]) -> f64 {
    let (w, h) = (f64::from(texture.width), f64::from(texture.height));
    let p = uv.map(|q| [f64::from(q.x) * w, f64::from(q.y) * h]);
    let area2 = cross(sub(p[1], p[0]), sub(p[2], p[0]));
    // NaN coordinates count as degenerate too.
    if area2.is_nan() || area2.abs() <= DEGENERATE_AREA2_TEXEL2 {
        return f64::from(u8::from(texture.is_opaque((uv[0] + uv[1] + uv[2]) / 3.0)));
    }
    let lo = [0, 1].map(|a| p[0][a].min(p[1][a]).min(p[2][a]).floor());
    let hi = [0, 1].map(|a| p[0][a].max(p[1][a]).max(p[2][a]).ceil());
    let cells = (hi[0] - lo[0]) * (hi[1] - lo[1]);
    // Infinite or NaN extents (non-finite coordinates) are sampled too.
    if cells.is_nan() || cells > MAX_EXACT_CELLS {
        return sampled_coverage(texture, uv);
    }
    // Counter-clockwise corners, so that "inside" is the left of every edge.
    let tri = if area2 > 0.0 { p } else { [p[0], p[2], p[1]] };
    let edges: [([f64; 2], [f64; 2]); 3] = std::array::from_fn(|e| (tri[e], tri[(e + 1) % 3]));
    let inside = |q: [f64; 2]| {
        edges
            .iter()
            .all(|&(a, b)| cross(sub(b, a), sub(q, a)) >= 0.0)
    };
    let (tw, th) = (i64::from(texture.width), i64::from(texture.height));
    let mut opaque_area = 0.0;
    for y in lo[1] as i64..hi[1] as i64 {
        let ty = y.rem_euclid(th);
        for x in lo[0] as i64..hi[0] as i64 {
            let tx = x.rem_euclid(tw);
            if texture.texels[(ty * tw + tx) as usize][3] < ALPHA_CUTOFF {
                continue;
            }
            let (x0, y0) = (x as f64, y as f64);
            let corners = [
                [x0, y0],
                [x0 + 1.0, y0],
                [x0 + 1.0, y0 + 1.0],
                [x0, y0 + 1.0],
            ];
            opaque_area += if corners.iter().all(|&c| inside(c)) {
                1.0
            } else {
                clipped_area(&tri, x0, y0)
            };
        }
    }
    (opaque_area / (0.5 * area2.abs())).clamp(0.0, 1.0)
}

/// The estimate of [`opaque_coverage`] for huge footprints: the share of the centroids of a
/// [`SAMPLED_GRID`]² barycentric grid of equal sub-triangles that fall on opaque texels.
fn sampled_coverage(texture: &Texture, uv: [Vec2; 3]) -> f64 {
    let k = SAMPLED_GRID;
    let (du, dv) = ((uv[1] - uv[0]) / k as f32, (uv[2] - uv[0]) / k as f32);
    let mut opaque = 0u64;
    for i in 0..k {
        for j in 0..k - i {
            let base = uv[0] + du * i as f32 + dv * j as f32;
            opaque += u64::from(texture.is_opaque(base + (du + dv) / 3.0));
            if i + j + 1 < k {
                opaque += u64::from(texture.is_opaque(base + (du + dv) * (2.0 / 3.0)));
            }
        }
    }
    opaque as f64 / (u64::from(k) * u64::from(k)) as f64
}

/// Area of the counter-clockwise triangle `tri` inside the unit square at (x0, y0)
/// (Sutherland–Hodgman against the square's four sides, then the shoelace formula).
fn clipped_area(tri: &[[f64; 2]; 3], x0: f64, y0: f64) -> f64 {
    let mut poly: Vec<[f64; 2]> = tri.to_vec();
    // Each side as (axis, bound, keep where coordinate ≥ bound when `lower`).
    let sides = [
        (0, x0, true),
        (0, x0 + 1.0, false),
        (1, y0, true),
        (1, y0 + 1.0, false),
    ];
    for (axis, bound, lower) in sides {
        if poly.is_empty() {
            return 0.0;
        }
        let keep = |q: &[f64; 2]| {
            if lower {
                q[axis] >= bound
            } else {
                q[axis] <= bound
            }
        };
        let mut out = Vec::with_capacity(poly.len() + 1);
        for i in 0..poly.len() {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            let (ka, kb) = (keep(&a), keep(&b));
            if ka {
                out.push(a);
            }
            if ka != kb {
                let t = (bound - a[axis]) / (b[axis] - a[axis]);
                out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]);
            }
        }
        poly = out;
    }
    let n = poly.len();
    0.5 * (0..n)
        .map(|i| cross(poly[i], poly[(i + 1) % n]))
        .sum::<f64>()
        .max(0.0)
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

#[cfg(test)]
mod tests;
