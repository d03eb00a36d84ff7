//! The tree generator: a recursive branching model after Weber and Penn (1995), "Creation and
//! Rendering of Realistic Trees". A trunk is grown as a curved, tapered stem; each stem spawns
//! child stems along its length (spiral phyllotaxy or whorls) whose length follows the crown's
//! shape ratio, whose radius follows the parent's by a power law and whose direction leaves the
//! parent at a down angle; the deepest stems carry leaves. Stems become tapered generalised
//! cylinders (rings parallel-transported along the stem) and leaves become one textured quad
//! each.
//!
//! The skeleton is grown first, then the leaf count is chosen so that bark plus leaves hit the
//! preset's triangle target exactly, whatever the seed: randomness changes the shape, never the
//! budget.

use glam::{Quat, Vec2, Vec3};

use super::rng::SplitMix64;
use crate::mesh::{Mesh, Surface};

/// Weber and Penn's crown shapes: how the length of first-level branches varies with their
/// height in the crown.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum CrownShape {
    /// Longest at the bottom: spruce, pine.
    Conical,
    /// Longest in the middle.
    Spherical,
    /// Long at the bottom, rounded top.
    Hemispherical,
    /// Long in the lower two thirds, short at the top.
    TendFlame,
}

impl CrownShape {
    /// Weber and Penn's `ShapeRatio`, for `ratio` = 1 at the crown's base and 0 at the top.
    fn ratio(self, ratio: f32) -> f32 {
        let r = ratio.clamp(0.0, 1.0);
        match self {
            CrownShape::Conical => 0.2 + 0.8 * r,
            CrownShape::Spherical => 0.2 + 0.8 * (std::f32::consts::PI * r).sin(),
            CrownShape::Hemispherical => 0.2 + 0.8 * (0.5 * std::f32::consts::PI * r).sin(),
            CrownShape::TendFlame => {
                if r <= 0.7 {
                    0.5 + 0.5 * r / 0.7
                } else {
                    0.5 + 0.5 * (1.0 - r) / 0.3
                }
            }
        }
    }
}

/// Parameters of the stems of one recursion level (0 = trunk).
#[derive(Clone, Debug)]
pub(crate) struct LevelParams {
    /// Nominal number of stems of this level per parent stem (unused for the trunk).
    pub branches: f32,
    /// Length as a fraction of the parent's length (the trunk's length is the tree's height).
    pub length: f32,
    /// ± variation of `length`.
    pub length_v: f32,
    /// Angle between the parent's direction and this stem's, degrees, at the parent's base.
    pub down_deg: f32,
    /// The same at the parent's tip (linear in between).
    pub down_top_deg: f32,
    /// ± variation of the down angle, degrees.
    pub down_v_deg: f32,
    /// Azimuth step between successive children around the parent, degrees.
    pub rotate_deg: f32,
    /// ± variation of the azimuth step, degrees.
    pub rotate_v_deg: f32,
    /// Segments along the stem.
    pub curve_res: u32,
    /// Total bend over the stem, degrees; positive bends back towards the parent's direction
    /// (upwards for a branch off an upright trunk), negative away from it.
    pub curve_deg: f32,
    /// ± random bend per stem, degrees, spread over its segments.
    pub curve_v_deg: f32,
    /// Vertices around the stem.
    pub sides: u32,
}

/// Leaf placement and size.
#[derive(Clone, Debug)]
pub(crate) struct LeafParams {
    /// Leaves at one node: 1 alternate, 2 opposite, 3 whorled.
    pub per_node: u32,
    /// Length of the leaf quad, metres.
    pub length_m: f32,
    /// Width of the leaf quad, metres.
    pub width_m: f32,
    /// ± relative variation of the leaf size.
    pub size_v: f32,
    /// Angle between the twig and the leaf, degrees.
    pub down_deg: f32,
    /// ± variation of that angle, degrees.
    pub down_v_deg: f32,
    /// Gap between the twig and the quad's base, metres.
    pub petiole_m: f32,
    /// ± random twist of the leaf blade about its own axis, degrees.
    pub twist_v_deg: f32,
    /// How far the blades turn to face the sky, 0 (not at all) to 1 (horizontal).
    pub face_up: f32,
    /// Leaves per metre on the stems one level above the deepest, relative to the deepest
    /// (0: leaves only on the deepest stems, as in Weber and Penn).
    pub upper_level_density: f32,
}

/// A whole preset: the recursion levels, the trunk and crown, and the leaves.
#[derive(Clone, Debug)]
pub(crate) struct TreeParams {
    /// Crown shape of the first-level branches.
    pub shape: CrownShape,
    /// Trunk length, metres.
    pub height_m: f32,
    /// ± variation of the trunk length, metres.
    pub height_v_m: f32,
    /// Fraction of the trunk without branches.
    pub base_size: f32,
    /// Trunk base radius over trunk length.
    pub ratio: f32,
    /// Exponent of the child radius law `r_child = r_parent (l_child / l_parent)^ratio_power`.
    pub ratio_power: f32,
    /// Widening of the trunk near the ground (0 = none).
    pub flare: f32,
    /// Radius at a stem's tip as a fraction of its base radius.
    pub tip_radius_fraction: f32,
    /// Upward (positive) or downward (negative) bending of stems of level 2 and deeper.
    pub attraction_up: f32,
    /// First-level branches grow in whorls of this many (0 = spiral phyllotaxy).
    pub whorl_size: u32,
    /// Stems per level, trunk first.
    pub levels: Vec<LevelParams>,
    /// Leaves on the deepest level.
    pub leaves: LeafParams,
    /// Metres of stem per repeat of the bark texture along and around the stem.
    pub bark_tile_m: f32,
    /// Triangles of bark plus leaves.
    pub target_triangles: usize,
}

/// One grown stem: a polyline with radii and a parallel-transported frame.
struct Stem {
    level: usize,
    points: Vec<Vec3>,
    radii: Vec<f32>,
    /// Unit tangent per point.
    tangents: Vec<Vec3>,
    /// Unit normal per point, perpendicular to the tangent, transported without twist.
    normals: Vec<Vec3>,
    length_m: f32,
}

impl Stem {
    /// Position, tangent, normal and radius at `offset_m` from the base.
    fn sample(&self, offset_m: f32) -> (Vec3, Vec3, Vec3, f32) {
        let segments = self.points.len() - 1;
        let s = (offset_m / self.length_m).clamp(0.0, 1.0) * segments as f32;
        let i = (s.floor() as usize).min(segments - 1);
        let f = s - i as f32;
        let p = self.points[i].lerp(self.points[i + 1], f);
        let t = self.tangents[i]
            .lerp(self.tangents[i + 1], f)
            .normalize_or(self.tangents[i]);
        let n0 = self.normals[i].lerp(self.normals[i + 1], f);
        let n = (n0 - t * n0.dot(t)).normalize_or(self.normals[i]);
        let r = self.radii[i] + (self.radii[i + 1] - self.radii[i]) * f;
        (p, t, n, r)
    }
}

/// A leaf: where it hangs and how it is turned.
struct Leaf {
    base: Vec3,
    /// Unit direction from base to tip.
    along: Vec3,
    /// Unit direction across the blade.
    across: Vec3,
    length_m: f32,
    width_m: f32,
}

/// Grows the tree of `params` from `seed` and meshes it.
pub(crate) fn grow(params: &TreeParams, seed: u64) -> Result<Mesh, String> {
    let mut rng = SplitMix64::stream(seed, 0x7EE);
    let stems = grow_skeleton(params, &mut rng);
    let sides_of = |s: &Stem| params.levels[s.level].sides.max(3) as usize;
    let tube_triangles: usize = stems
        .iter()
        .map(|s| (s.points.len() - 1) * sides_of(s) * 2)
        .sum();
    // Tubes have an even number of triangles and leaves two each. When that leaves the target
    // odd, the tip of one stem with an odd number of sides (a twig, preferably) is closed by a
    // fan of `sides - 2` triangles, an odd number, so the count comes out exact.
    let odd = params.target_triangles.saturating_sub(tube_triangles) % 2 == 1;
    let capped = if odd {
        stems.iter().rposition(|s| sides_of(s) % 2 == 1)
    } else {
        None
    };
    let bark_triangles = tube_triangles + capped.map_or(0, |i| sides_of(&stems[i]) - 2);
    if bark_triangles + 2 > params.target_triangles {
        return Err(format!(
            "the branches alone need {bark_triangles} triangles, more than the target of {}",
            params.target_triangles
        ));
    }
    let leaf_count = (params.target_triangles - bark_triangles) / 2;
    let leaves = place_leaves(params, &stems, leaf_count, &mut rng);
    let mut mesh = Mesh::default();
    mesh.positions.reserve(leaf_count * 4 + bark_triangles);
    for (i, stem) in stems.iter().enumerate() {
        mesh_stem(&mut mesh, stem, params, capped == Some(i));
    }
    for leaf in &leaves {
        mesh_leaf(&mut mesh, leaf);
    }
    Ok(mesh)
}

fn grow_skeleton(params: &TreeParams, rng: &mut SplitMix64) -> Vec<Stem> {
    let trunk_length = rng
        .vary(params.height_m, params.height_v_m)
        .max(0.1 * params.height_m);
    let trunk_radius = trunk_length * params.ratio;
    // The trunk leans a little, in a random direction.
    let lean = Quat::from_axis_angle(
        Vec3::new(rng.signed(), rng.signed(), 0.0).normalize_or(Vec3::X),
        0.03,
    );
    let mut stems = vec![grow_stem(
        params,
        0,
        Vec3::ZERO,
        lean * Vec3::Z,
        lean * Vec3::X,
        trunk_length,
        trunk_radius,
        rng,
    )];
    let mut next = 0;
    while next < stems.len() {
        let level = stems[next].level;
        if level + 1 < params.levels.len() {
            let children = grow_children(params, &stems[next], trunk_length, rng);
            stems.extend(children);
        }
        next += 1;
    }
    stems
}

/// Grows one stem from `start` in `direction`; `bend_axis` is perpendicular to `direction`
/// and positive curvature turns about it.
#[allow(clippy::too_many_arguments)]
fn grow_stem(
    params: &TreeParams,
    level: usize,
    start: Vec3,
    direction: Vec3,
    bend_axis: Vec3,
    length_m: f32,
    radius_m: f32,
    rng: &mut SplitMix64,
) -> Stem {
    let lp = &params.levels[level];
    let segments = lp.curve_res.max(1) as usize;
    let segment_m = length_m / segments as f32;
    let random_bend = (lp.curve_v_deg * rng.signed()).to_radians() / segments as f32;
    let random_twist = (lp.curve_v_deg * rng.signed()).to_radians() / segments as f32;
    let bend = lp.curve_deg.to_radians() / segments as f32;
    let mut points = Vec::with_capacity(segments + 1);
    let mut directions = Vec::with_capacity(segments);
    let mut p = start;
    let mut d = direction.normalize();
    let mut axis = (bend_axis - d * bend_axis.dot(d)).normalize_or(d.any_orthonormal_vector());
    points.push(p);
    for _ in 0..segments {
        directions.push(d);
        p += d * segment_m;
        points.push(p);
        // Bend in the stem's plane, then a little out of it, then towards or away from the sky.
        let side = d.cross(axis);
        let wobble = 0.35 * lp.curve_v_deg.to_radians() / segments as f32 * rng.signed();
        let q = Quat::from_axis_angle(axis, bend + random_bend + wobble)
            * Quat::from_axis_angle(side.normalize_or(Vec3::Z), random_twist);
        d = (q * d).normalize();
        if level >= 2 && params.attraction_up != 0.0 {
            let up_axis = d.cross(Vec3::Z);
            if up_axis.length() > 1e-4 {
                let declination = d.z.clamp(-1.0, 1.0).acos();
                let angle = if params.attraction_up > 0.0 {
                    params.attraction_up * declination / segments as f32
                } else {
                    params.attraction_up * (std::f32::consts::PI - declination) / segments as f32
                };
                d = (Quat::from_axis_angle(up_axis.normalize(), angle) * d).normalize();
            }
        }
        axis = (axis - d * axis.dot(d)).normalize_or(d.any_orthonormal_vector());
    }
    // Tangents: average of the neighbouring segment directions; normals transported along.
    let mut tangents = Vec::with_capacity(segments + 1);
    for i in 0..=segments {
        let t = match i {
            0 => directions[0],
            i if i == segments => directions[segments - 1],
            i => (directions[i - 1] + directions[i]).normalize_or(directions[i]),
        };
        tangents.push(t);
    }
    let mut normals = Vec::with_capacity(segments + 1);
    let first = (bend_axis - tangents[0] * bend_axis.dot(tangents[0]))
        .normalize_or(tangents[0].any_orthonormal_vector());
    normals.push(first);
    for i in 1..=segments {
        let prev = normals[i - 1];
        let n = (prev - tangents[i] * prev.dot(tangents[i]))
            .normalize_or(tangents[i].any_orthonormal_vector());
        normals.push(n);
    }
    let radii = (0..=segments)
        .map(|i| {
            let t = i as f32 / segments as f32;
            let mut r = radius_m * (1.0 - (1.0 - params.tip_radius_fraction) * t);
            if level == 0 && params.flare > 0.0 {
                let y = (1.0 - 8.0 * t).max(0.0);
                r *= 1.0 + params.flare * (100f32.powf(y) - 1.0) / 100.0;
            }
            r
        })
        .collect();
    Stem {
        level,
        points,
        radii,
        tangents,
        normals,
        length_m,
    }
}

fn grow_children(
    params: &TreeParams,
    parent: &Stem,
    trunk_length: f32,
    rng: &mut SplitMix64,
) -> Vec<Stem> {
    let level = parent.level + 1;
    let cp = &params.levels[level];
    let parent_params = &params.levels[parent.level];
    let (start_m, count) = if parent.level == 0 {
        (params.base_size * parent.length_m, cp.branches)
    } else {
        let max_length = (parent_params.length + parent_params.length_v).max(1e-3);
        let relative = parent.length_m / (trunk_length * max_length.powi(parent.level as i32));
        (
            0.08 * parent.length_m,
            cp.branches * (0.2 + 0.8 * relative.min(1.0)),
        )
    };
    let count = count.floor() as usize + usize::from(rng.unit() < count.fract());
    let span_m = parent.length_m - start_m;
    let parent_radius = parent.radii[0];
    let mut azimuth = rng.range(0.0, std::f32::consts::TAU);
    let whorl = if parent.level == 0 {
        params.whorl_size as usize
    } else {
        0
    };
    let mut children = Vec::with_capacity(count);
    for i in 0..count {
        let slot = i.checked_div(whorl).unwrap_or(i);
        let slots = if whorl > 0 {
            count.div_ceil(whorl)
        } else {
            count
        };
        let jitter = if whorl > 0 { 0.15 } else { 0.4 };
        let offset_m = start_m
            + span_m * ((slot as f32 + 0.5 + jitter * rng.signed()) / slots as f32).clamp(0.0, 1.0);
        if whorl > 0 {
            if i % whorl == 0 {
                azimuth += rng.range(0.0, std::f32::consts::TAU);
            }
            azimuth += std::f32::consts::TAU / whorl as f32 + 0.15 * rng.signed();
        } else {
            azimuth += rng.vary(cp.rotate_deg, cp.rotate_v_deg).to_radians();
        }
        let length_m = if parent.level == 0 {
            let crown_ratio = (parent.length_m - offset_m) / span_m.max(1e-3);
            parent.length_m * rng.vary(cp.length, cp.length_v) * params.shape.ratio(crown_ratio)
        } else {
            rng.vary(cp.length, cp.length_v) * (parent.length_m - 0.6 * offset_m)
        };
        if length_m <= 0.01 {
            continue;
        }
        let (at, tangent, normal, radius_here) = parent.sample(offset_m);
        let radius_m = (parent_radius * (length_m / parent.length_m).powf(params.ratio_power))
            .min(0.9 * radius_here);
        let position = offset_m / parent.length_m;
        let down_deg =
            cp.down_deg + (cp.down_top_deg - cp.down_deg) * position + cp.down_v_deg * rng.signed();
        let out = Quat::from_axis_angle(tangent, azimuth) * normal;
        let tilt_axis = tangent.cross(out).normalize_or(normal);
        let direction = Quat::from_axis_angle(tilt_axis, down_deg.to_radians()) * tangent;
        // Positive curvature turns back towards the parent's direction.
        let bend_axis = -tilt_axis;
        children.push(grow_stem(
            params,
            level,
            at,
            direction,
            bend_axis,
            length_m,
            radius_m.max(0.002),
            rng,
        ));
    }
    children
}

/// Spreads exactly `leaf_count` leaves over the deepest stems, in proportion to their length.
fn place_leaves(
    params: &TreeParams,
    stems: &[Stem],
    leaf_count: usize,
    rng: &mut SplitMix64,
) -> Vec<Leaf> {
    let deepest = params.levels.len() - 1;
    // Leaves per metre of stem: 1 on the deepest level, `upper_level_density` one level up.
    let density = |s: &Stem| {
        if s.level == deepest || deepest == 0 {
            1.0
        } else if s.level + 1 == deepest {
            params.leaves.upper_level_density
        } else {
            0.0
        }
    };
    let bearers: Vec<&Stem> = stems.iter().filter(|s| density(s) > 0.0).collect();
    let total_length: f32 = bearers.iter().map(|s| s.length_m * density(s)).sum();
    let lp = &params.leaves;
    let mut leaves = Vec::with_capacity(leaf_count);
    let mut cumulative = 0.0f64;
    let mut placed = 0usize;
    for (k, stem) in bearers.iter().enumerate() {
        cumulative += f64::from(stem.length_m * density(stem)) / f64::from(total_length.max(1e-6))
            * leaf_count as f64;
        let upto = if k + 1 == bearers.len() {
            leaf_count
        } else {
            (cumulative.round() as usize).min(leaf_count)
        };
        let here = upto.saturating_sub(placed);
        placed += here;
        let per_node = lp.per_node.max(1) as usize;
        let nodes = here.div_ceil(per_node);
        let mut azimuth = rng.range(0.0, std::f32::consts::TAU);
        let mut made = 0;
        for node in 0..nodes {
            let offset_m = stem.length_m
                * (0.12 + 0.88 * (node as f32 + 0.5 + 0.3 * rng.signed()) / nodes as f32);
            let (at, tangent, normal, _) = stem.sample(offset_m);
            azimuth += if per_node == 1 {
                std::f32::consts::PI + 0.35 * rng.signed()
            } else {
                std::f32::consts::FRAC_PI_2
            };
            for j in 0..per_node {
                if made == here {
                    break;
                }
                made += 1;
                let around = azimuth + std::f32::consts::TAU * j as f32 / per_node as f32;
                leaves.push(make_leaf(lp, at, tangent, normal, around, rng));
            }
        }
    }
    debug_assert_eq!(leaves.len(), leaf_count);
    leaves
}

fn make_leaf(
    lp: &LeafParams,
    at: Vec3,
    tangent: Vec3,
    normal: Vec3,
    azimuth: f32,
    rng: &mut SplitMix64,
) -> Leaf {
    let out = Quat::from_axis_angle(tangent, azimuth) * normal;
    let tilt_axis = tangent.cross(out).normalize_or(normal);
    let down = rng.vary(lp.down_deg, lp.down_v_deg).to_radians();
    let along = (Quat::from_axis_angle(tilt_axis, down) * tangent).normalize();
    // The blade's own "across" direction: start from the tilt plane, turn it towards the
    // horizontal by `face_up`, then twist at random.
    let horizontal = along.cross(Vec3::Z).normalize_or(tilt_axis);
    let aligned = if horizontal.dot(tilt_axis) < 0.0 {
        -horizontal
    } else {
        horizontal
    };
    let mut across = tilt_axis.lerp(aligned, lp.face_up);
    across = (across - along * across.dot(along)).normalize_or(tilt_axis);
    across = Quat::from_axis_angle(along, (lp.twist_v_deg * rng.signed()).to_radians()) * across;
    let size = rng.vary(1.0, lp.size_v).max(0.3);
    Leaf {
        base: at + along * lp.petiole_m * size,
        along,
        across: across.normalize(),
        length_m: lp.length_m * size,
        width_m: lp.width_m * size,
    }
}

/// Appends a stem as a tapered tube: rings of `sides + 1` vertices (the seam duplicated so `u`
/// runs continuously from 0 to a whole number of texture repeats), `v` growing with the
/// distance along the stem. With `cap_tip`, the last ring is closed by a triangle fan.
fn mesh_stem(mesh: &mut Mesh, stem: &Stem, params: &TreeParams, cap_tip: bool) {
    let sides = params.levels[stem.level].sides.max(3);
    let circumference_m = std::f32::consts::TAU * stem.radii[0];
    let repeats_around = (circumference_m / params.bark_tile_m).round().max(1.0);
    let first =
        u32::try_from(mesh.positions.len()).expect("a species mesh has fewer than 2^32 vertices");
    let mut distance_m = 0.0;
    for (i, &p) in stem.points.iter().enumerate() {
        if i > 0 {
            distance_m += p.distance(stem.points[i - 1]);
        }
        let t = stem.tangents[i];
        let n = stem.normals[i];
        let b = t.cross(n);
        for k in 0..=sides {
            let phi = std::f32::consts::TAU * k as f32 / sides as f32;
            let radial = (n * phi.cos() + b * phi.sin()).normalize();
            let uv = Vec2::new(
                repeats_around * k as f32 / sides as f32,
                distance_m / params.bark_tile_m,
            );
            mesh.push_vertex(p + radial * stem.radii[i], radial, uv);
        }
    }
    let ring = sides + 1;
    for i in 0..(stem.points.len() as u32 - 1) {
        for k in 0..sides {
            let a = first + i * ring + k;
            let b = a + 1;
            let c = a + ring;
            let d = c + 1;
            // Counter-clockwise seen from outside.
            mesh.push_triangle([a, b, d], Surface::Bark);
            mesh.push_triangle([a, d, c], Surface::Bark);
        }
    }
    if cap_tip {
        // A fan over the last ring, counter-clockwise seen from beyond the tip.
        let last = first + (stem.points.len() as u32 - 1) * ring;
        for k in 1..sides - 1 {
            mesh.push_triangle([last, last + k, last + k + 1], Surface::Bark);
        }
    }
}

/// Appends a leaf as one quad (two triangles), `v = 1` at the base and `v = 0` at the tip.
fn mesh_leaf(mesh: &mut Mesh, leaf: &Leaf) {
    let half = leaf.across * (0.5 * leaf.width_m);
    let tip = leaf.base + leaf.along * leaf.length_m;
    let normal = leaf.across.cross(leaf.along).normalize();
    let a = mesh.push_vertex(leaf.base - half, normal, Vec2::new(0.0, 1.0));
    let b = mesh.push_vertex(leaf.base + half, normal, Vec2::new(1.0, 1.0));
    let c = mesh.push_vertex(tip + half, normal, Vec2::new(1.0, 0.0));
    let d = mesh.push_vertex(tip - half, normal, Vec2::new(0.0, 0.0));
    mesh.push_triangle([a, b, c], Surface::Leaf);
    mesh.push_triangle([a, c, d], Surface::Leaf);
}
