//! Measuring a lighting model against a reference render of the same scene, per surface class:
//! which pixels show leaves, trunks (bark), the ground under the canopy, open ground or sky
//! ([`classify`]), and, per class, the relative error of the mean radiance of small pixel blocks
//! and the ratio of the class's total radiance ([`compare`]). `sylva bench fidelity` uses it to
//! put the lattice-Boltzmann model beside the path-traced reference.
//!
//! Radiance is compared as luminance (Rec. 709 weights) of the linear `combined` AOV. A block
//! counts for a class when at least [`Comparison::min_pixels`] of its pixels show that class; its
//! value is the mean over those pixels only, so that a block on a crown's edge compares leaves
//! with leaves.

use glam::Vec3;

use crate::render::PreparedScene;
use crate::trace::{self, Ray, RAY_EPSILON_M};

/// What a pixel's centre ray sees first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum SurfaceClass {
    /// A leaf.
    Leaf,
    /// Bark: trunks and branches.
    Trunk,
    /// The ground where a ray straight up from it meets a tree.
    GroundUnderCanopy,
    /// The ground open to the zenith.
    OpenGround,
    /// Nothing: the sky.
    Sky,
}

impl SurfaceClass {
    /// Every class, in report order.
    pub const ALL: [SurfaceClass; 5] = [
        SurfaceClass::Leaf,
        SurfaceClass::Trunk,
        SurfaceClass::GroundUnderCanopy,
        SurfaceClass::OpenGround,
        SurfaceClass::Sky,
    ];

    /// A short name for tables.
    pub fn name(self) -> &'static str {
        match self {
            SurfaceClass::Leaf => "leaves",
            SurfaceClass::Trunk => "trunks",
            SurfaceClass::GroundUnderCanopy => "ground under canopy",
            SurfaceClass::OpenGround => "open ground",
            SurfaceClass::Sky => "sky",
        }
    }
}

/// The class of every pixel of `ps`'s camera (row-major), from the ray through its centre.
pub fn classify(ps: &PreparedScene) -> Vec<SurfaceClass> {
    let (w, h) = (ps.camera.width, ps.camera.height);
    let mut out = Vec::with_capacity(w as usize * h as usize);
    for y in 0..h {
        for x in 0..w {
            let ray = ps.camera.ray(x as f32 + 0.5, y as f32 + 0.5);
            out.push(classify_ray(ps, ray));
        }
    }
    out
}

fn classify_ray(ps: &PreparedScene, ray: Ray) -> SurfaceClass {
    let ground_t = trace::ground_hit(ray).unwrap_or(f32::INFINITY);
    match trace::closest_hit(&ps.accel, ray, RAY_EPSILON_M, ground_t) {
        Some(hit) if ps.accel.triangles[hit.triangle as usize].is_leaf != 0 => SurfaceClass::Leaf,
        Some(_) => SurfaceClass::Trunk,
        None if ground_t.is_finite() => {
            let p = ray.origin + ray.dir * ground_t;
            let up = Ray {
                origin: p + Vec3::Z * RAY_EPSILON_M * (1.0 + ground_t),
                dir: Vec3::Z,
            };
            if trace::occluded(&ps.accel, up, 0.0, f32::INFINITY) {
                SurfaceClass::GroundUnderCanopy
            } else {
                SurfaceClass::OpenGround
            }
        }
        None => SurfaceClass::Sky,
    }
}

/// Luminance of linear RGB (Rec. 709).
pub fn luminance(rgb: [f32; 3]) -> f64 {
    0.2126 * f64::from(rgb[0]) + 0.7152 * f64::from(rgb[1]) + 0.0722 * f64::from(rgb[2])
}

/// How two renders are compared.
#[derive(Clone, Copy, Debug)]
pub struct Comparison {
    /// Block edge in pixels. Default 8.
    pub block_px: u32,
    /// A block counts for a class when at least this many of its pixels show it. Default 16.
    pub min_pixels: usize,
}

impl Default for Comparison {
    fn default() -> Self {
        Self {
            block_px: 8,
            min_pixels: 16,
        }
    }
}

/// The errors of one class.
#[derive(Clone, Debug, PartialEq)]
pub struct ClassError {
    /// The class.
    pub class: SurfaceClass,
    /// Pixels of the class.
    pub pixels: usize,
    /// Blocks that count for it.
    pub blocks: usize,
    /// Median over those blocks of |test − reference| / reference of the block mean (NaN without
    /// blocks).
    pub median_rel: f64,
    /// 90th percentile of the same.
    pub p90_rel: f64,
    /// Median of the signed block ratio test / reference (above 1: the test is too bright).
    pub median_ratio: f64,
    /// Σ test / Σ reference over the class's pixels.
    pub total_ratio: f64,
}

/// Compares `test` with `reference` (linear RGB per pixel, row-major, `width` × `height`) per
/// class of `classes`; returns one entry per class that has pixels, in [`SurfaceClass::ALL`]
/// order.
pub fn compare(
    classes: &[SurfaceClass],
    width: u32,
    height: u32,
    test: &[[f32; 3]],
    reference: &[[f32; 3]],
    how: Comparison,
) -> Vec<ClassError> {
    let n = width as usize * height as usize;
    assert_eq!(classes.len(), n, "one class per pixel");
    assert!(
        test.len() == n && reference.len() == n,
        "one value per pixel"
    );
    let block = how.block_px.max(1);
    SurfaceClass::ALL
        .iter()
        .filter_map(|&class| {
            let pixels = classes.iter().filter(|&&c| c == class).count();
            if pixels == 0 {
                return None;
            }
            let (mut total_test, mut total_ref) = (0.0, 0.0);
            let mut rel = Vec::new();
            let mut ratio = Vec::new();
            for by in (0..height).step_by(block as usize) {
                for bx in (0..width).step_by(block as usize) {
                    let (mut t, mut r, mut count) = (0.0, 0.0, 0usize);
                    for y in by..(by + block).min(height) {
                        for x in bx..(bx + block).min(width) {
                            let i = (y * width + x) as usize;
                            if classes[i] == class {
                                t += luminance(test[i]);
                                r += luminance(reference[i]);
                                count += 1;
                            }
                        }
                    }
                    total_test += t;
                    total_ref += r;
                    if count >= how.min_pixels && r > 0.0 {
                        rel.push((t - r).abs() / r);
                        ratio.push(t / r);
                    }
                }
            }
            Some(ClassError {
                class,
                pixels,
                blocks: rel.len(),
                median_rel: quantile(&mut rel, 0.5),
                p90_rel: quantile(&mut rel, 0.9),
                median_ratio: quantile(&mut ratio, 0.5),
                total_ratio: if total_ref > 0.0 {
                    total_test / total_ref
                } else {
                    f64::NAN
                },
            })
        })
        .collect()
}

/// The `q` quantile (nearest rank) of `values`; NaN when empty.
fn quantile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let rank = (q * values.len() as f64).ceil() as usize;
    values[rank.clamp(1, values.len()) - 1]
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::mesh::{Mesh, Surface};
    use crate::scene::{Camera, InstanceDef, Scene, SpeciesDef};
    use crate::species::SpeciesModel;
    use crate::texture::Texture;
    use glam::Vec2;

    /// A 10 m × 10 m opaque leaf card at 3 m over the ground (y from 0 to 10 m), seen from
    /// (0, −5, 1) looking level along +y.
    fn canopy_scene() -> PreparedScene {
        let mut mesh = Mesh::default();
        let n = Vec3::Z;
        let corners = [
            Vec3::new(-5.0, 0.0, 3.0),
            Vec3::new(5.0, 0.0, 3.0),
            Vec3::new(5.0, 10.0, 3.0),
            Vec3::new(-5.0, 10.0, 3.0),
        ];
        let v: Vec<u32> = corners
            .iter()
            .map(|&c| mesh.push_vertex(c, n, Vec2::ZERO))
            .collect();
        mesh.push_triangle([v[0], v[1], v[2]], Surface::Leaf);
        mesh.push_triangle([v[0], v[2], v[3]], Surface::Leaf);
        let model = SpeciesModel {
            name: "card".into(),
            mesh,
            bark_texture: Texture::solid([100, 80, 60, 255]),
            leaf_texture: Texture::solid([60, 140, 40, 255]),
            leaf_t_over_r: None,
        };
        let scene = Scene {
            species: vec![SpeciesDef {
                name: "card".into(),
                procedural: None,
                mesh: Some("unused.obj".into()),
                gltf: None,
            }],
            instances: vec![InstanceDef {
                species: "card".into(),
                position: [0.0; 3],
                rotation_deg: 0.0,
                scale: 1.0,
            }],
            sun: Default::default(),
            sky: Default::default(),
            ground: Default::default(),
            camera: Camera {
                position: [0.0, -5.0, 1.0],
                look_at: [0.0, 5.0, 1.0],
                vertical_fov_deg: 60.0,
                width: 9,
                height: 41,
            },
            render: Default::default(),
            lighting: Default::default(),
            sequence: None,
        };
        PreparedScene::from_models(&scene, vec![model]).unwrap()
    }

    #[test]
    fn pixels_are_classed_by_what_their_centre_ray_meets_and_what_is_above_the_ground() {
        let ps = canopy_scene();
        let classes = classify(&ps);
        // The centre column, from the top row down: sky above the card's near edge, the card's
        // underside, sky beneath its far edge, then (below the horizon) the open ground beyond
        // the card, the ground beneath it, and the open ground in front of it.
        let column: Vec<SurfaceClass> = (0..41).map(|y| classes[y * 9 + 4]).collect();
        let order: Vec<SurfaceClass> = column.iter().fold(Vec::new(), |mut runs, &c| {
            if runs.last() != Some(&c) {
                runs.push(c);
            }
            runs
        });
        assert_eq!(
            order,
            vec![
                SurfaceClass::Sky,
                SurfaceClass::Leaf,
                SurfaceClass::Sky,
                SurfaceClass::OpenGround,
                SurfaceClass::GroundUnderCanopy,
                SurfaceClass::OpenGround
            ],
            "{column:?}"
        );
        // The ray through row y meets the ground at y = −5 + 1 / tan(angle below the horizon):
        // under the card exactly when that is in [0, 10] m.
        for (y, &c) in column.iter().enumerate() {
            let ray = ps.camera.ray(4.5, y as f32 + 0.5);
            if ray.dir.z < 0.0 {
                let ground_y = -5.0 + ray.dir.y * (1.0 / -ray.dir.z);
                let want = if (0.0..=10.0).contains(&ground_y) {
                    SurfaceClass::GroundUnderCanopy
                } else {
                    SurfaceClass::OpenGround
                };
                if ground_y.abs() > 0.05 && (ground_y - 10.0).abs() > 0.05 {
                    assert_eq!(c, want, "row {y}: ground at y = {ground_y}");
                }
            }
        }
    }

    #[test]
    fn quantiles_are_nearest_rank() {
        let mut v = vec![5.0, 1.0, 4.0, 2.0, 3.0];
        assert_eq!(quantile(&mut v, 0.5), 3.0);
        assert_eq!(quantile(&mut v, 0.9), 5.0);
        assert!(quantile(&mut [], 0.5).is_nan());
    }

    #[test]
    fn block_errors_compare_only_the_pixels_of_each_class() {
        // 16×8: the left 8×8 block is leaves, the right block half trunk (top) and half sky.
        let (w, h) = (16u32, 8u32);
        let mut classes = vec![SurfaceClass::Leaf; 128];
        let mut reference = vec![[1.0f32; 3]; 128];
        let mut test = vec![[1.0f32; 3]; 128];
        for y in 0..8 {
            for x in 8..16 {
                let i = y * 16 + x;
                classes[i] = if y < 4 {
                    SurfaceClass::Trunk
                } else {
                    SurfaceClass::Sky
                };
                reference[i] = [2.0; 3];
                // Trunks twice too bright; sky right.
                test[i] = if y < 4 { [4.0; 3] } else { [2.0; 3] };
            }
        }
        // Leaves 10 % too dark.
        for y in 0..8 {
            for x in 0..8 {
                test[y * 16 + x] = [0.9; 3];
            }
        }
        let report = compare(&classes, w, h, &test, &reference, Comparison::default());
        let get = |c| report.iter().find(|e| e.class == c).unwrap().clone();
        let leaves = get(SurfaceClass::Leaf);
        assert_eq!((leaves.pixels, leaves.blocks), (64, 1));
        assert!((leaves.median_rel - 0.1).abs() < 1e-6, "{leaves:?}");
        assert!((leaves.total_ratio - 0.9).abs() < 1e-6);
        let trunks = get(SurfaceClass::Trunk);
        assert_eq!((trunks.pixels, trunks.blocks), (32, 1));
        assert!((trunks.median_rel - 1.0).abs() < 1e-9 && (trunks.median_ratio - 2.0).abs() < 1e-9);
        let sky = get(SurfaceClass::Sky);
        assert!(sky.median_rel.abs() < 1e-12);
        assert!(report.iter().all(|e| e.class != SurfaceClass::OpenGround));
        // A block with too few pixels of a class does not count for it.
        let sparse = compare(
            &classes,
            w,
            h,
            &test,
            &reference,
            Comparison {
                block_px: 8,
                min_pixels: 33,
            },
        );
        assert_eq!(
            sparse
                .iter()
                .find(|e| e.class == SurfaceClass::Trunk)
                .unwrap()
                .blocks,
            0
        );
    }
}
