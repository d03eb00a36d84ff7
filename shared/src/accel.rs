//! Acceleration structures: one BVH per species (bottom level, built with obvhs) and a top level
//! over instance bounds, flattened into `#[repr(C)]` Pod arrays that the CPU tracer walks and the
//! GPU kernels upload as they are.
//!
//! Layout, shared by every backend:
//! - [`BvhNode`]: 32 bytes. `prim_count == 0` marks an inner node whose children are
//!   `first_index` and `first_index + 1`; otherwise a leaf over `prim_count` consecutive
//!   primitives starting at `first_index`. All species' bottom-level nodes live in one array
//!   (`blas_nodes`) with absolute indices; each species' root is `SpeciesInfo::root_node`.
//! - [`TriangleGeom`]: a vertex and two edges for Möller–Trumbore, reordered so that leaves index
//!   them directly, plus the texture id; [`TriangleShading`] has normals and UVs in the same order.
//! - [`InstanceData`]: both affine transforms (`world_from_object`, `object_from_world`) and the
//!   species' root node. The top-level leaves index `instances` directly; the top level is built
//!   with one instance per leaf (`prim_count == 1`), but traversal must not rely on it.
//!
//! No layout changed when the top level went to one instance per leaf: only the shape of the
//! tree did, so kernels that loop over `prim_count` keep working unchanged.

use std::time::{Duration, Instant};

use bytemuck::{Pod, Zeroable};
use glam::{Affine3A, Mat3, Vec3, Vec3A};
use obvhs::{aabb::Aabb, bvh2::builder::build_bvh2, BvhBuildParams};

use crate::mesh::{Mesh, Surface};
use crate::species::SpeciesModel;
use crate::texture::Texture;

/// A flattened BVH2 node (see the module docs for the encoding).
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct BvhNode {
    /// Bounds minimum.
    pub min: [f32; 3],
    /// 0 for an inner node, else the number of primitives in this leaf.
    pub prim_count: u32,
    /// Bounds maximum.
    pub max: [f32; 3],
    /// First child (inner) or first primitive (leaf).
    pub first_index: u32,
}
const _: () = assert!(std::mem::size_of::<BvhNode>() == 32);

/// Intersection data of one triangle: `v0` and the edges `e1 = v1 − v0`, `e2 = v2 − v0`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct TriangleGeom {
    /// First vertex, species frame, metres.
    pub v0: [f32; 3],
    /// Index into [`SceneAccel::textures`] of the triangle's texture.
    pub texture: u32,
    /// `v1 − v0`.
    pub e1: [f32; 3],
    /// 1 for a leaf (alpha-tested, two-sided, translucent), 0 for bark.
    pub is_leaf: u32,
    /// `v2 − v0`.
    pub e2: [f32; 3],
    /// Index of the species the triangle belongs to.
    pub species: u32,
}
const _: () = assert!(std::mem::size_of::<TriangleGeom>() == 48);

/// Shading attributes of one triangle, in the same order as the [`TriangleGeom`]s.
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct TriangleShading {
    /// Vertex normals (species frame), one per corner.
    pub normals: [[f32; 3]; 3],
    /// Texture coordinates, one per corner.
    pub uvs: [[f32; 2]; 3],
    /// Padding to 64 bytes.
    pub _pad: [f32; 1],
}
const _: () = assert!(std::mem::size_of::<TriangleShading>() == 64);

/// One placed tree in GPU-ready form.
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct InstanceData {
    /// Species frame → world, as a 3×4 column-major affine (columns x, y, z, translation).
    pub world_from_object: [[f32; 3]; 4],
    /// World → species frame.
    pub object_from_world: [[f32; 3]; 4],
    /// Root node of the species' bottom-level BVH in [`SceneAccel::blas_nodes`].
    pub root_node: u32,
    /// Index of the species.
    pub species: u32,
    /// Rotation of the instance about z, radians (the LB lookup needs it).
    pub rotation_rad: f32,
    /// Index of this instance in the scene's `instances` list.
    pub scene_index: u32,
}
const _: () = assert!(std::mem::size_of::<InstanceData>() == 112);

/// Where a texture's texels sit in [`SceneAccel::texels`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
#[repr(C)]
pub struct TextureInfo {
    /// First texel.
    pub offset: u32,
    /// Width in texels.
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// Padding.
    pub _pad: u32,
}

/// Per-species facts the tracer and the LB lookup need.
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
#[repr(C)]
pub struct SpeciesInfo {
    /// Root of its BVH in `blas_nodes`.
    pub root_node: u32,
    /// Number of triangles.
    pub triangle_count: u32,
    /// Number of BVH nodes.
    pub node_count: u32,
    /// Padding.
    pub _pad: u32,
    /// Species-frame bounds minimum.
    pub bounds_min: [f32; 3],
    /// Padding.
    pub _pad1: u32,
    /// Species-frame bounds maximum.
    pub bounds_max: [f32; 3],
    /// Padding.
    pub _pad2: u32,
}

/// Everything the tracer walks, for one scene.
#[derive(Clone, Debug, Default)]
pub struct SceneAccel {
    /// Top-level nodes over instance bounds; leaves index `instances`.
    pub tlas_nodes: Vec<BvhNode>,
    /// Instances in top-level leaf order.
    pub instances: Vec<InstanceData>,
    /// `instances[i].object_from_world` unpacked for the CPU tracer (same values, no per-visit
    /// rebuild).
    pub object_from_world: Vec<Affine3A>,
    /// All species' bottom-level nodes, absolute indices.
    pub blas_nodes: Vec<BvhNode>,
    /// All species' triangles in leaf order.
    pub triangles: Vec<TriangleGeom>,
    /// Shading attributes, same order as `triangles`.
    pub shading: Vec<TriangleShading>,
    /// Per species.
    pub species: Vec<SpeciesInfo>,
    /// Texture directory: species `s` has bark texture `2s` and leaf texture `2s + 1`.
    pub textures: Vec<TextureInfo>,
    /// All texels, RGBA8 packed little-endian (r in the low byte).
    pub texels: Vec<u32>,
    /// One bit per texel of `texels`, set where the texel stops a ray (alpha at or above
    /// [`crate::texture::ALPHA_CUTOFF`]): bit `i % 64` of word `i / 64` for texel `i`. The
    /// traversal's alpha test reads this (1/32 of the texels' memory) instead of the texel.
    pub solid_bits: Vec<u64>,
    /// Wall time spent building bottom-level BVHs.
    pub blas_build_time: Duration,
    /// Wall time spent building the top level.
    pub tlas_build_time: Duration,
}

/// A placement of a species: the input to [`SceneAccel::build`].
#[derive(Clone, Copy, Debug)]
pub struct Placement {
    /// Index of the species.
    pub species: u32,
    /// Species frame → world.
    pub world_from_object: Affine3A,
    /// Rotation about z, radians.
    pub rotation_rad: f32,
    /// Index in the scene's instance list.
    pub scene_index: u32,
}

fn affine_to_cols(a: &Affine3A) -> [[f32; 3]; 4] {
    let m = a.matrix3;
    [
        m.x_axis.into(),
        m.y_axis.into(),
        m.z_axis.into(),
        a.translation.into(),
    ]
}

/// Rebuilds an [`Affine3A`] from the 3×4 column layout of [`InstanceData`].
pub fn cols_to_affine(c: &[[f32; 3]; 4]) -> Affine3A {
    Affine3A::from_mat3_translation(
        Mat3::from_cols(Vec3::from(c[0]), Vec3::from(c[1]), Vec3::from(c[2])),
        Vec3::from(c[3]),
    )
}

fn pack_rgba(t: [u8; 4]) -> u32 {
    u32::from_le_bytes(t)
}

/// Flattens an obvhs BVH2 into [`BvhNode`]s with indices offset by `node_base`, and returns the
/// node list and the primitive order (original indices in leaf order).
fn flatten(bvh: &obvhs::bvh2::Bvh2, node_base: u32, prim_base: u32) -> (Vec<BvhNode>, Vec<u32>) {
    let nodes = bvh
        .nodes
        .iter()
        .map(|n| BvhNode {
            min: n.aabb.min.into(),
            max: n.aabb.max.into(),
            prim_count: n.prim_count,
            first_index: if n.prim_count == 0 {
                n.first_index + node_base
            } else {
                n.first_index + prim_base
            },
        })
        .collect();
    (nodes, bvh.primitive_indices.clone())
}

/// Build parameters of each species' bottom level.
fn build_params() -> BvhBuildParams {
    let mut p = BvhBuildParams::medium_build();
    // Leaves of up to 4 triangles keep the alpha-tested leaf quads cheap to visit.
    p.max_prims_per_leaf = 4;
    p
}

/// Build parameters of the top level. It has only one box per instance (962 for the beech
/// demo), so the most thorough search and reinsertion settings cost milliseconds. Leaves hold a
/// single instance: entering an instance costs a ray transform and a bottom-level root visit,
/// far more than the one world-space box test that a one-instance leaf adds (on the beech view
/// this halves the instances a primary ray enters, 28.9 → 13.4, and shadow rays 9.8 → 3.8).
fn tlas_build_params() -> BvhBuildParams {
    let mut p = BvhBuildParams::medium_build();
    p.ploc_search_distance = obvhs::ploc::PlocSearchDistance::VeryHigh;
    p.search_depth_threshold = 1;
    p.reinsertion_batch_ratio = 2.0;
    p.post_collapse_reinsertion_batch_ratio_multiplier = 1.0;
    p.max_prims_per_leaf = 1;
    p.collapse_traversal_cost = 1.0;
    p
}

/// Builds the bottom level of one mesh; `None` for an empty mesh.
fn build_blas(mesh: &Mesh) -> Option<obvhs::bvh2::Bvh2> {
    if mesh.triangles.is_empty() {
        return None;
    }
    let aabbs: Vec<Aabb> = (0..mesh.triangle_count())
        .map(|t| {
            let [a, b, c] = mesh.triangle_positions(t);
            let mut bb = Aabb::from_point(Vec3A::from(a));
            bb.extend(Vec3A::from(b));
            bb.extend(Vec3A::from(c));
            bb
        })
        .collect();
    Some(build_bvh2(&aabbs, build_params(), &mut Duration::default()))
}

/// Levels from `root` to the deepest leaf of a flattened BVH (a lone leaf is 1). Traversal keeps
/// at most one deferred sibling per level, so a tree of depth `d` needs a stack of `d − 1`.
pub fn bvh_depth(nodes: &[BvhNode], root: u32) -> usize {
    let mut deepest = 0;
    let mut pending = vec![(root, 1usize)];
    while let Some((id, depth)) = pending.pop() {
        let Some(node) = nodes.get(id as usize) else {
            continue;
        };
        if node.prim_count > 0 {
            deepest = deepest.max(depth);
        } else {
            pending.push((node.first_index, depth + 1));
            pending.push((node.first_index + 1, depth + 1));
        }
    }
    deepest
}

impl SceneAccel {
    /// The depth of every species' bottom-level BVH, in species order.
    pub fn blas_depths(&self) -> Vec<usize> {
        self.species
            .iter()
            .map(|s| bvh_depth(&self.blas_nodes, s.root_node))
            .collect()
    }

    /// The depth of the top-level BVH (0 for a scene without instances).
    pub fn tlas_depth(&self) -> usize {
        if self.tlas_nodes.is_empty() {
            0
        } else {
            bvh_depth(&self.tlas_nodes, 0)
        }
    }

    /// Builds both levels for `species` placed by `placements`.
    pub fn build(species: &[SpeciesModel], placements: &[Placement]) -> SceneAccel {
        let mut accel = SceneAccel::default();
        let start = Instant::now();
        for (s, model) in species.iter().enumerate() {
            for (tex, _) in [
                (&model.bark_texture, Surface::Bark),
                (&model.leaf_texture, Surface::Leaf),
            ] {
                accel.push_texture(tex);
            }
            let node_base = accel.blas_nodes.len() as u32;
            let prim_base = accel.triangles.len() as u32;
            let (bounds_min, bounds_max) = model.mesh.bounds().unwrap_or((Vec3::ZERO, Vec3::ZERO));
            let mut info = SpeciesInfo {
                root_node: node_base,
                bounds_min: bounds_min.into(),
                bounds_max: bounds_max.into(),
                ..SpeciesInfo::default()
            };
            match build_blas(&model.mesh) {
                Some(bvh) => {
                    let (nodes, order) = flatten(&bvh, node_base, prim_base);
                    info.node_count = nodes.len() as u32;
                    info.triangle_count = order.len() as u32;
                    accel.blas_nodes.extend(nodes);
                    for &t in &order {
                        accel.push_triangle(&model.mesh, t as usize, s as u32);
                    }
                }
                None => {
                    // An empty species: one leaf with no triangles that every ray misses.
                    accel.blas_nodes.push(BvhNode {
                        min: [f32::INFINITY; 3],
                        max: [f32::NEG_INFINITY; 3],
                        prim_count: 1,
                        first_index: prim_base,
                    });
                    accel.triangles.push(TriangleGeom::default());
                    accel.shading.push(TriangleShading::default());
                    info.node_count = 1;
                }
            }
            accel.species.push(info);
        }
        accel.blas_build_time = start.elapsed();

        let start = Instant::now();
        let boxes: Vec<Aabb> = placements
            .iter()
            .map(|p| {
                let info = &accel.species[p.species as usize];
                world_bounds(
                    &p.world_from_object,
                    info.bounds_min.into(),
                    info.bounds_max.into(),
                )
            })
            .collect();
        // An empty scene keeps an empty top level; the tracer checks for it.
        if !boxes.is_empty() {
            let bvh = build_bvh2(&boxes, tlas_build_params(), &mut Duration::default());
            let (nodes, order) = flatten(&bvh, 0, 0);
            accel.tlas_nodes = nodes;
            accel.instances = order
                .iter()
                .map(|&i| {
                    let p = &placements[i as usize];
                    InstanceData {
                        world_from_object: affine_to_cols(&p.world_from_object),
                        object_from_world: affine_to_cols(&p.world_from_object.inverse()),
                        root_node: accel.species[p.species as usize].root_node,
                        species: p.species,
                        rotation_rad: p.rotation_rad,
                        scene_index: p.scene_index,
                    }
                })
                .collect();
            accel.object_from_world = accel
                .instances
                .iter()
                .map(|i| cols_to_affine(&i.object_from_world))
                .collect();
        }
        accel.tlas_build_time = start.elapsed();
        accel
    }

    fn push_texture(&mut self, tex: &Texture) {
        self.textures.push(TextureInfo {
            offset: self.texels.len() as u32,
            width: tex.width,
            height: tex.height,
            _pad: 0,
        });
        let first = self.texels.len();
        self.texels
            .extend(tex.texels.iter().copied().map(pack_rgba));
        self.solid_bits.resize(self.texels.len().div_ceil(64), 0);
        for (k, t) in tex.texels.iter().enumerate() {
            if t[3] >= crate::texture::ALPHA_CUTOFF {
                let i = first + k;
                self.solid_bits[i / 64] |= 1 << (i % 64);
            }
        }
    }

    fn push_triangle(&mut self, mesh: &Mesh, t: usize, species: u32) {
        let [a, b, c] = mesh.triangles[t];
        let [pa, pb, pc] = mesh.triangle_positions(t);
        let is_leaf = mesh.surfaces[t] == Surface::Leaf;
        self.triangles.push(TriangleGeom {
            v0: pa.into(),
            e1: (pb - pa).into(),
            e2: (pc - pa).into(),
            texture: species * 2 + u32::from(is_leaf),
            is_leaf: u32::from(is_leaf),
            species,
        });
        let n = |i: u32| -> [f32; 3] { mesh.normals[i as usize].into() };
        let uv = |i: u32| -> [f32; 2] { mesh.uvs[i as usize].into() };
        self.shading.push(TriangleShading {
            normals: [n(a), n(b), n(c)],
            uvs: [uv(a), uv(b), uv(c)],
            _pad: [0.0],
        });
    }

    /// Bytes held by the arrays (the figure a GPU upload would need).
    pub fn size_bytes(&self) -> usize {
        std::mem::size_of_val(self.tlas_nodes.as_slice())
            + std::mem::size_of_val(self.instances.as_slice())
            + std::mem::size_of_val(self.blas_nodes.as_slice())
            + std::mem::size_of_val(self.triangles.as_slice())
            + std::mem::size_of_val(self.shading.as_slice())
            + std::mem::size_of_val(self.texels.as_slice())
    }

    /// The RGBA8 texel of texture `texture` under `uv` (nearest, repeating), as the GPU reads it.
    #[inline]
    pub fn texel(&self, texture: u32, uv: [f32; 2]) -> [u8; 4] {
        self.texels[self.texel_index(texture, uv)].to_le_bytes()
    }

    /// Whether the texel of texture `texture` under `uv` stops a ray (alpha at or above
    /// [`crate::texture::ALPHA_CUTOFF`]): the same texel as [`Self::texel`], read from
    /// [`Self::solid_bits`].
    #[inline]
    pub fn texel_is_solid(&self, texture: u32, uv: [f32; 2]) -> bool {
        let i = self.texel_index(texture, uv);
        self.solid_bits[i / 64] & (1 << (i % 64)) != 0
    }

    /// Where the texel of `texture` under `uv` (nearest, repeating) is in [`Self::texels`].
    #[inline]
    fn texel_index(&self, texture: u32, uv: [f32; 2]) -> usize {
        let info = &self.textures[texture as usize];
        let fx = uv[0] - uv[0].floor();
        let fy = uv[1] - uv[1].floor();
        let x = ((fx * info.width as f32) as u32).min(info.width - 1);
        let y = ((fy * info.height as f32) as u32).min(info.height - 1);
        (info.offset + y * info.width + x) as usize
    }
}

/// World-space bounds of an object-space box under an affine transform.
fn world_bounds(world_from_object: &Affine3A, lo: Vec3, hi: Vec3) -> Aabb {
    let mut bb = Aabb::empty();
    for i in 0..8 {
        let corner = Vec3::new(
            if i & 1 == 0 { lo.x } else { hi.x },
            if i & 2 == 0 { lo.y } else { hi.y },
            if i & 4 == 0 { lo.z } else { hi.z },
        );
        bb.extend(Vec3A::from(world_from_object.transform_point3(corner)));
    }
    bb
}
