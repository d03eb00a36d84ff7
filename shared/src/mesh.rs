//! Triangle meshes in a species' own frame: positions, shading normals, texture coordinates and
//! a per-triangle surface kind (bark or leaf). A species is one `Mesh`; instances share it.

use glam::{Vec2, Vec3};

/// What a triangle is made of; decides its texture, its alpha test and its optics.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Surface {
    /// Trunk and branches: opaque, one texture, brown in the lattice-Boltzmann labels.
    Bark = 0,
    /// Leaves and needles: two-sided, cut out by the leaf texture's alpha.
    Leaf = 1,
}

/// An indexed triangle mesh. All per-vertex arrays have the same length.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions, metres, in the species frame (z up, base of the trunk at the origin).
    pub positions: Vec<Vec3>,
    /// Unit shading normals per vertex.
    pub normals: Vec<Vec3>,
    /// Texture coordinates per vertex; textures repeat outside [0, 1].
    pub uvs: Vec<Vec2>,
    /// Vertex indices, counter-clockwise seen from the normal's side.
    pub triangles: Vec<[u32; 3]>,
    /// Surface kind per triangle (same length as `triangles`).
    pub surfaces: Vec<Surface>,
}

impl Mesh {
    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// Appends a vertex and returns its index.
    pub fn push_vertex(&mut self, position: Vec3, normal: Vec3, uv: Vec2) -> u32 {
        let index = u32::try_from(self.positions.len())
            .expect("a species mesh has fewer than 2^32 vertices");
        self.positions.push(position);
        self.normals.push(normal);
        self.uvs.push(uv);
        index
    }

    /// Appends a triangle of the given surface kind.
    pub fn push_triangle(&mut self, indices: [u32; 3], surface: Surface) {
        debug_assert!(indices.iter().all(|&i| (i as usize) < self.positions.len()));
        self.triangles.push(indices);
        self.surfaces.push(surface);
    }

    /// Appends all of `other`, re-indexing its triangles.
    pub fn append(&mut self, other: &Mesh) {
        let base = u32::try_from(self.positions.len())
            .expect("a species mesh has fewer than 2^32 vertices");
        self.positions.extend_from_slice(&other.positions);
        self.normals.extend_from_slice(&other.normals);
        self.uvs.extend_from_slice(&other.uvs);
        self.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| [t[0] + base, t[1] + base, t[2] + base]),
        );
        self.surfaces.extend_from_slice(&other.surfaces);
    }

    /// The three corner positions of triangle `t`.
    pub fn triangle_positions(&self, t: usize) -> [Vec3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.positions[a as usize],
            self.positions[b as usize],
            self.positions[c as usize],
        ]
    }

    /// Axis-aligned bounds `(min, max)`; `None` for an empty mesh.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        let first = *self.positions.first()?;
        Some(
            self.positions
                .iter()
                .fold((first, first), |(lo, hi), &p| (lo.min(p), hi.max(p))),
        )
    }

    /// Checks the invariants a renderer relies on: matching array lengths, indices in range,
    /// finite positions. Returns what is wrong.
    pub fn check(&self) -> Result<(), String> {
        let n = self.positions.len();
        if self.normals.len() != n || self.uvs.len() != n {
            return Err(format!(
                "{} positions but {} normals and {} uvs",
                n,
                self.normals.len(),
                self.uvs.len()
            ));
        }
        if self.surfaces.len() != self.triangles.len() {
            return Err(format!(
                "{} triangles but {} surface labels",
                self.triangles.len(),
                self.surfaces.len()
            ));
        }
        if let Some((t, tri)) = self
            .triangles
            .iter()
            .enumerate()
            .find(|(_, t)| t.iter().any(|&i| i as usize >= n))
        {
            return Err(format!(
                "triangle {t} has index {tri:?} out of range for {n} vertices"
            ));
        }
        if let Some(i) = self.positions.iter().position(|p| !p.is_finite()) {
            return Err(format!("vertex {i} has a non-finite position"));
        }
        Ok(())
    }
}
