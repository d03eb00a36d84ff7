//! The scene lattice and its medium: a world-aligned coarse lattice over every instance
//! ([`SceneFrame`]) and the leaf and bark area of every instance splatted into it
//! ([`SceneMedium::build`], lb-model §12.1).

use glam::{Quat, Vec3};

use super::SceneLightError;
use crate::lb::material::SpeciesMaterial;
use crate::lb::optics::ScatterParams;
use crate::lb::settings::LightingSettings;
use crate::lb::solver::{ChannelOptics, Dims, Medium};
use crate::lb::species::LbError;
use crate::lb::voxel::{self, VoxelSettings};
use crate::scene::Scene;
use crate::species::SpeciesModel;

/// The most sites a scene lattice may have (2²⁴: 2.5 GB of double-buffered f32 populations for
/// the one channel solved at a time).
pub const MAX_SCENE_SITES: usize = 1 << 24;

/// The world-aligned scene lattice: node (x, y, z) sits at `origin_m + spacing_m · (x, y, z)`;
/// the bottom layer is half a spacing above the ground plane z = 0, so the lattice's bottom face
/// is the ground.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneFrame {
    /// Nodes per axis.
    pub dims: Dims,
    /// World position of node (0, 0, 0), metres.
    pub origin_m: [f32; 3],
    /// Node spacing Λ, metres.
    pub spacing_m: f32,
}

impl SceneFrame {
    /// The lattice over the world box `lo..hi` (the trees' bounds): x and y widened by a margin of
    /// half the box's top height on each side, z from the ground to one empty layer above the
    /// top, and `nodes_across` nodes along the longer horizontal side, but never a spacing below
    /// `min_spacing_m` (a scene lattice finer than twice the species lattices' spacing would
    /// only repeat what they resolve, at a higher cost).
    pub fn covering(
        lo: Vec3,
        hi: Vec3,
        nodes_across: u32,
        min_spacing_m: f32,
    ) -> Result<Self, SceneLightError> {
        if !(lo.is_finite() && hi.is_finite()) || hi.cmplt(lo).any() {
            return Err(SceneLightError::Scene(format!(
                "the trees' bounds {lo}..{hi} are not a box"
            )));
        }
        if nodes_across < 2 {
            return Err(SceneLightError::Scene(format!(
                "lighting.scene_lattice_size {nodes_across} must be at least 2"
            )));
        }
        let top_m = hi.z.max(1e-3);
        let margin_m = 0.5 * top_m;
        let (x0, y0) = (lo.x - margin_m, lo.y - margin_m);
        let (w, h) = (hi.x - lo.x + 2.0 * margin_m, hi.y - lo.y + 2.0 * margin_m);
        let spacing_m = (w.max(h).max(1e-3) / (nodes_across - 1) as f32).max(min_spacing_m);
        let along = |len: f32| (len / spacing_m).ceil() as usize + 1;
        let dims = Dims {
            nx: along(w).max(2),
            ny: along(h).max(2),
            nz: (top_m / spacing_m).ceil() as usize + 3,
        };
        if dims.sites() > MAX_SCENE_SITES {
            return Err(SceneLightError::Scene(format!(
                "a scene lattice of {}×{}×{} sites exceeds the limit of {MAX_SCENE_SITES}; lower \
                 lighting.scene_lattice_size",
                dims.nx, dims.ny, dims.nz
            )));
        }
        Ok(Self {
            dims,
            origin_m: [x0, y0, 0.5 * spacing_m],
            spacing_m,
        })
    }

    /// Continuous lattice coordinates of a world position (not clamped).
    pub fn lattice_coords(&self, p_world: Vec3) -> Vec3 {
        (p_world - Vec3::from(self.origin_m)) / self.spacing_m
    }

    /// World position of node (x, y, z), metres.
    pub fn node_position_m(&self, x: usize, y: usize, z: usize) -> Vec3 {
        Vec3::from(self.origin_m) + Vec3::new(x as f32, y as f32, z as f32) * self.spacing_m
    }
}

/// The nodes N of a species lattice (padding `padding` nodes) whose spacing is at most
/// `spacing_m` over a mesh of largest extent `extent_m`, within the species lattice's 8..=512.
pub fn lattice_size_for_spacing(extent_m: f32, spacing_m: f32, padding: u32) -> u32 {
    let inner = (extent_m.max(1e-3) / spacing_m).ceil();
    let n = if inner.is_finite() {
        inner.min(1e6) as u32
    } else {
        512
    };
    (n + 1 + 2 * padding).clamp(8, 512)
}

/// What the scene solve is given: the lattice, the splatted medium and the scene's one pair of
/// materials.
#[derive(Clone, Debug)]
pub struct SceneMedium {
    /// The lattice.
    pub frame: SceneFrame,
    /// Green and brown densities per site.
    pub medium: Medium,
    /// Per channel: the species' leaf and bark optics averaged by area.
    pub optics: [ChannelOptics; 3],
    /// One-sided opaque leaf area splatted, m² (all instances).
    pub leaf_area_m2: f64,
    /// Bark area splatted, m².
    pub bark_area_m2: f64,
    /// Per species in scene order: the mean scale of its instances (0 when it has none).
    pub mean_scale: Vec<f32>,
}

impl SceneMedium {
    /// Builds the scene lattice over every instance of `scene` (with `species`, its models in
    /// scene order) and splats their leaf and bark area into it.
    pub fn build(
        scene: &Scene,
        species: &[SpeciesModel],
        settings: &LightingSettings,
    ) -> Result<Self, SceneLightError> {
        if scene.instances.is_empty() {
            return Err(SceneLightError::Scene("the scene has no trees".into()));
        }
        let placements: Vec<(usize, Vec3, Quat, f32)> = scene
            .instances
            .iter()
            .map(|inst| {
                let s = scene
                    .species_index(&inst.species)
                    .expect("validated: instances name species");
                (
                    s,
                    Vec3::from(inst.position),
                    Quat::from_rotation_z(inst.rotation_deg.to_radians()),
                    inst.scale,
                )
            })
            .collect();
        let mut mean_scale = vec![0.0f32; species.len()];
        let mut count = vec![0usize; species.len()];
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        for &(s, pos, rot, scale) in &placements {
            mean_scale[s] += scale;
            count[s] += 1;
            let (mlo, mhi) = species[s].mesh.bounds().ok_or_else(|| {
                SceneLightError::Scene(format!("species {:?} has an empty mesh", species[s].name))
            })?;
            for k in 0..8 {
                let c = Vec3::new(
                    if k & 1 == 0 { mlo.x } else { mhi.x },
                    if k & 2 == 0 { mlo.y } else { mhi.y },
                    if k & 4 == 0 { mlo.z } else { mhi.z },
                );
                let w = pos + rot * (c * scale);
                lo = lo.min(w);
                hi = hi.max(w);
            }
        }
        for (m, &c) in mean_scale.iter_mut().zip(&count) {
            if c > 0 {
                *m /= c as f32;
            }
        }
        // Twice the largest species-lattice spacing in world metres (lb-model §1.4: the cube of
        // the largest extent over N − 1 − 2p intervals).
        let padding = settings.voxel_settings().padding;
        let fine_intervals = settings.lattice_size.saturating_sub(1 + 2 * padding).max(1) as f32;
        let min_spacing_m = species
            .iter()
            .zip(&mean_scale)
            .filter(|(_, &scale)| scale > 0.0)
            .filter_map(|(m, &scale)| {
                let (a, b) = m.mesh.bounds()?;
                Some(2.0 * scale * (b - a).max_element() / fine_intervals)
            })
            .fold(0.0f32, f32::max);
        let frame = SceneFrame::covering(lo, hi, settings.scene_lattice_size, min_spacing_m)?;
        let dims = frame.dims;
        let base = settings.voxel_settings();
        // Each species' area at half the coarse spacing in its own frame, as (position, leaf,
        // bark) points.
        let mut points: Vec<Vec<(Vec3, f64, f64)>> = vec![Vec::new(); species.len()];
        for (s, model) in species.iter().enumerate() {
            if count[s] == 0 {
                continue;
            }
            let (mlo, mhi) = model.mesh.bounds().expect("checked above");
            let n = lattice_size_for_spacing(
                (mhi - mlo).max_element(),
                0.5 * frame.spacing_m / mean_scale[s],
                base.padding,
            );
            let vox = voxel::voxelize(
                &model.mesh,
                &model.leaf_texture,
                &VoxelSettings { n, ..base },
            )
            .map_err(LbError::from)?;
            let vd = vox.frame.dims();
            for z in 0..vd.nz {
                for y in 0..vd.ny {
                    for x in 0..vd.nx {
                        let i = vd.index(x, y, z);
                        let (l, b) = (vox.leaf_area_m2[i], vox.bark_area_m2[i]);
                        if l > 0.0 || b > 0.0 {
                            let p = vox.frame.node_position_m(x as u32, y as u32, z as u32);
                            points[s].push((p, f64::from(l), f64::from(b)));
                        }
                    }
                }
            }
        }
        let mut leaf = vec![0.0f64; dims.sites()];
        let mut bark = vec![0.0f64; dims.sites()];
        let mut leaf_by_species = vec![0.0f64; species.len()];
        let mut bark_by_species = vec![0.0f64; species.len()];
        let clamp = |v: f32, n: usize| (v.round().max(0.0) as usize).min(n - 1);
        for &(s, pos, rot, scale) in &placements {
            let area_scale = f64::from(scale) * f64::from(scale);
            for &(p, l, b) in &points[s] {
                let u = frame.lattice_coords(pos + rot * (p * scale));
                let i = dims.index(
                    clamp(u.x, dims.nx),
                    clamp(u.y, dims.ny),
                    clamp(u.z, dims.nz),
                );
                leaf[i] += l * area_scale;
                bark[i] += b * area_scale;
                leaf_by_species[s] += l * area_scale;
                bark_by_species[s] += b * area_scale;
            }
        }
        let (green, brown) = voxel::densities_from_areas(&leaf, &bark, frame.spacing_m, &base);
        let optics = average_optics(species, settings, &leaf_by_species, &bark_by_species)?;
        Ok(Self {
            frame,
            medium: Medium { dims, green, brown },
            optics,
            leaf_area_m2: leaf_by_species.iter().sum(),
            bark_area_m2: bark_by_species.iter().sum(),
            mean_scale,
        })
    }
}

/// The scene's one leaf and one bark material per channel: each species' optics (lb-model §5.1)
/// weighted by its share of the scene's leaf area (green) and bark area (brown).
fn average_optics(
    species: &[SpeciesModel],
    settings: &LightingSettings,
    leaf_weight: &[f64],
    bark_weight: &[f64],
) -> Result<[ChannelOptics; 3], SceneLightError> {
    let mut sum = [[[0.0f64; 3]; 2]; 3];
    let (mut wl, mut wb) = (0.0, 0.0);
    let mut first: Option<[ChannelOptics; 3]> = None;
    for (s, model) in species.iter().enumerate() {
        let (l, b) = (leaf_weight[s], bark_weight[s]);
        if l <= 0.0 && b <= 0.0 {
            continue;
        }
        let optics = SpeciesMaterial::of(model)
            .optics(settings)
            .map_err(LbError::from)?
            .channels;
        first.get_or_insert(optics);
        for c in 0..3 {
            for (k, (p, w)) in [(optics[c].green, l), (optics[c].brown, b)]
                .into_iter()
                .enumerate()
            {
                sum[c][k][0] += w * p.sigma_a;
                sum[c][k][1] += w * p.sigma_s;
                sum[c][k][2] += w * p.g;
            }
        }
        wl += l;
        wb += b;
    }
    let first = first.ok_or_else(|| {
        SceneLightError::Scene("the trees have no leaf or bark area to splat".into())
    })?;
    Ok(std::array::from_fn(|c| {
        let mean = |k: usize, w: f64, fallback: ScatterParams| -> ScatterParams {
            if w <= 0.0 {
                return fallback;
            }
            let sigma_a = (sum[c][k][0] / w).clamp(0.0, 1.0);
            ScatterParams {
                sigma_a,
                sigma_s: (sum[c][k][1] / w).clamp(0.0, 1.0 - sigma_a),
                g: (sum[c][k][2] / w).clamp(-1.0, 1.0),
            }
        };
        ChannelOptics {
            green: mean(0, wl, first[c].green),
            brown: mean(1, wb, first[c].brown),
        }
    }))
}
