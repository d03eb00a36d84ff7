//! Light between trees and on the forest floor: the scene-level lattice-Boltzmann solve
//! (lb-model §12).
//!
//! Each species' fine lattice is solved alone under an open sky, so on its own it never sees the
//! shade or the scattered light of its neighbours, and the ground outside every lattice would see
//! the whole sky. The scene solve adds what the per-tree fields miss:
//!
//! - **One coarse lattice over the forest** ([`SceneFrame`]): world-aligned, z up, its bottom
//!   face on the ground plane z = 0 (the Lambertian ground of lb-model §4.2 with the scene's
//!   ground albedo), hemisphere sky and the sun (the configured sun form along the scene's exact
//!   world direction) on every other face, spanning every instance's bounds plus a margin of
//!   half the forest's height, so that the ground beside the edge trees is in it.
//! - **Every instance splatted into it** ([`splat`]): each species is voxelised once at half the
//!   coarse spacing (in its own frame, leaf area cut out by alpha as in lb-model §5.1), and each
//!   instance adds its transformed, scaled area to the nearest coarse site; the coarse densities
//!   follow from the areas exactly as a species' do ([`crate::lb::voxel::densities_from_areas`]).
//!   One green and one brown material serve the whole scene: the species' optics averaged by
//!   their share of the scene's leaf and bark area.
//! - **What the renderer reads** ([`SceneLight`]): per coarse node and channel the fluence φ and
//!   the irradiance on a surface facing each of the six axis directions, from the arrivals of the
//!   solved state with the uncollided sun beam subtracted (the direct sun stays ray-traced). The
//!   face irradiances are divided by the lattice's quadrature of a uniform field (4 c↑, lb-model
//!   §4.2), so a uniform radiance L gives exactly πL on every face.
//! - **Each species alone on the coarse spacing**: solved like a species (sky and sun basis) on a
//!   lattice whose spacing is the coarse spacing over the species' mean instance scale. The ratio
//!   of the scene field to this field, at the same coarse resolution, is what the neighbours
//!   change; a tree standing alone keeps a ratio near 1 and so its fine-lattice light.
//!
//! Shading (`crate::render`): a tree hit takes its fine field times the ratio
//! `(φ_scene + ε)/(φ_alone + ε)` (ε a hundredth of the free-sky fluence, so that dark corners of
//! both fields do not divide noise; the ratio is capped at [`MAX_RATIO`]); the ground takes the
//! irradiance on its upward face, `albedo · E↑/π`, instead of the open-sky ambient term, and falls
//! back to that term outside the lattice.
//!
//! Where things are: [`splat`] builds the coarse medium; [`solve`] runs the scene and alone
//! solves and assembles [`SceneLight`]; this file holds the result and its lookups.

use glam::Vec3;

use super::solver::Dims;
use super::species::{LbError, LbSpeciesLight};

pub mod solve;
pub mod splat;
#[cfg(test)]
mod tests;

pub use solve::{SceneSolveStats, SCENE_SOLVER_VERSION};
pub use splat::{SceneFrame, SceneMedium};

/// The largest factor by which the neighbours may brighten a tree's fine-lattice light.
pub const MAX_RATIO: f32 = 4.0;

/// The fraction of the free-sky fluence (2π L_sky + E_sun) added to both fields of the ratio.
pub const RATIO_EPSILON: f32 = 0.002;

/// Values stored per coarse node: φ (3 channels), then the irradiance on surfaces facing
/// +x, −x, +y, −y, +z, −z (3 channels each).
pub const NODE_VALUES: usize = 21;

/// Index in a node's values of the first channel of face `axis` (0..3) facing `positive`.
pub fn face_offset(axis: usize, positive: bool) -> usize {
    3 + 3 * (2 * axis + usize::from(!positive))
}

/// Errors of the scene solve.
#[derive(Debug, thiserror::Error)]
pub enum SceneLightError {
    /// The scene has nothing to solve, or its bounds are unusable.
    #[error("scene lighting: {0}")]
    Scene(String),
    /// A species or the scene lattice failed to solve.
    #[error("scene lighting: {0}")]
    Lb(#[from] LbError),
}

/// The solved scene-level lighting: the coarse scene field and each species alone on the coarse
/// spacing.
#[derive(Clone, Debug)]
pub struct SceneLight {
    frame: SceneFrame,
    /// [`NODE_VALUES`] per node, index [`Dims::index`].
    nodes: Vec<f32>,
    /// Per species in scene order: its light alone on the coarse spacing (`None` for a species
    /// without instances).
    alone: Vec<Option<LbSpeciesLight>>,
    /// ε of the ratio per channel.
    epsilon: [f32; 3],
}

impl SceneLight {
    /// Assembles a scene light (the solve's output).
    pub(crate) fn new(
        frame: SceneFrame,
        nodes: Vec<f32>,
        alone: Vec<Option<LbSpeciesLight>>,
        epsilon: [f32; 3],
    ) -> Self {
        debug_assert_eq!(nodes.len(), frame.dims.sites() * NODE_VALUES);
        Self {
            frame,
            nodes,
            alone,
            epsilon,
        }
    }

    /// The coarse lattice.
    pub fn frame(&self) -> &SceneFrame {
        &self.frame
    }

    /// Per species in scene order, its lighting alone on the coarse spacing (`None` for a
    /// species without instances).
    pub fn alone(&self) -> &[Option<LbSpeciesLight>] {
        &self.alone
    }

    /// The raw node values ([`NODE_VALUES`] per node, index [`Dims::index`]), for GPU upload.
    pub fn node_values(&self) -> &[f32] {
        &self.nodes
    }

    /// ε of the ratio per channel: [`RATIO_EPSILON`] of the free-sky fluence.
    pub fn epsilon(&self) -> [f32; 3] {
        self.epsilon
    }

    /// Whether a world position lies over the lattice's ground (inside its x and y extent).
    pub fn covers_xy(&self, p_world: Vec3) -> bool {
        let u = self.frame.lattice_coords(p_world);
        let d = self.frame.dims;
        u.x >= -0.5 && u.y >= -0.5 && u.x <= d.nx as f32 - 0.5 && u.y <= d.ny as f32 - 0.5
    }

    /// Trilinear weights and corner node indices at a world position (clamped to the lattice).
    fn corners(&self, p_world: Vec3) -> [(usize, f32); 8] {
        let d = self.frame.dims;
        let u = self.frame.lattice_coords(p_world);
        let axis = |v: f32, n: usize| -> (usize, usize, f32) {
            let top = (n - 1) as f32;
            let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, top) };
            let i0 = (v.floor() as usize).min(n.saturating_sub(2));
            let i1 = (i0 + 1).min(n - 1);
            (i0, i1, (v - i0 as f32).clamp(0.0, 1.0))
        };
        let (x0, x1, fx) = axis(u.x, d.nx);
        let (y0, y1, fy) = axis(u.y, d.ny);
        let (z0, z1, fz) = axis(u.z, d.nz);
        let mut out = [(0usize, 0.0f32); 8];
        let mut k = 0;
        for (z, wz) in [(z0, 1.0 - fz), (z1, fz)] {
            for (y, wy) in [(y0, 1.0 - fy), (y1, fy)] {
                for (x, wx) in [(x0, 1.0 - fx), (x1, fx)] {
                    out[k] = (d.index(x, y, z), wx * wy * wz);
                    k += 1;
                }
            }
        }
        out
    }

    /// Trilinear interpolation of the three channels at value offset `offset` of each node.
    fn interpolate(&self, corners: &[(usize, f32); 8], offset: usize) -> Vec3 {
        let mut out = Vec3::ZERO;
        for &(i, w) in corners {
            if w != 0.0 {
                let v = &self.nodes[i * NODE_VALUES + offset..i * NODE_VALUES + offset + 3];
                out += w * Vec3::new(v[0], v[1], v[2]);
            }
        }
        out
    }

    /// The scene field's fluence φ (sky, ground and scattered sun; no direct sun) per channel at
    /// a world position.
    pub fn fluence(&self, p_world: Vec3) -> Vec3 {
        self.interpolate(&self.corners(p_world), 0)
    }

    /// The irradiance (sky, ground and scattered sun; no direct sun) per channel on a surface at
    /// `p_world` facing the unit normal `n`: the six face irradiances blended with the squared
    /// normal components (exact for a uniform field and for a surface facing an axis).
    pub fn irradiance(&self, p_world: Vec3, n: Vec3) -> Vec3 {
        let corners = self.corners(p_world);
        let mut out = Vec3::ZERO;
        for (axis, c) in n.to_array().into_iter().enumerate() {
            let w = c * c;
            if w > 0.0 {
                out += w * self.interpolate(&corners, face_offset(axis, c > 0.0));
            }
        }
        out
    }

    /// The factor by which the neighbours change a tree's light at a world position: the scene
    /// fluence over the alone fluence `alone_phi` of the tree's species (both with ε added),
    /// capped at [`MAX_RATIO`].
    pub fn ratio(&self, p_world: Vec3, alone_phi: Vec3) -> Vec3 {
        let eps = Vec3::from(self.epsilon);
        ((self.fluence(p_world) + eps) / (alone_phi.max(Vec3::ZERO) + eps))
            .clamp(Vec3::ZERO, Vec3::splat(MAX_RATIO))
    }
}

/// A node's value index, re-exported for tests: `(node, value)` → offset in
/// [`SceneLight::node_values`].
pub fn value_index(dims: Dims, x: usize, y: usize, z: usize, value: usize) -> usize {
    dims.index(x, y, z) * NODE_VALUES + value
}
