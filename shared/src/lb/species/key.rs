//! The key digest that names a species' solved lighting, and the sun basis a solve needs.

use sha2::{Digest, Sha256};

use super::SOLVER_VERSION;
use crate::lb::lattice::{self, Q};
use crate::lb::settings::LightingSettings;
use crate::lb::sun::{self, SunForm};
use crate::species::SpeciesModel;
use crate::texture::Texture;

/// The sun, sky and ground a species is lit by (world frame, z up).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SceneLights {
    /// Unit vector from the scene towards the sun.
    pub direction_to_sun: [f32; 3],
    /// Sun irradiance on a plane normal to the beam, per channel.
    pub sun_irradiance: [f32; 3],
    /// Uniform sky radiance of the upper hemisphere, per channel.
    pub sky_radiance: [f32; 3],
    /// Lambertian ground albedo under the lattice, per channel.
    pub ground_albedo: [f32; 3],
}

impl SceneLights {
    /// The lights of a scene.
    pub fn from_scene(scene: &crate::scene::Scene) -> Self {
        Self {
            direction_to_sun: scene.sun.direction_to_sun().to_array(),
            sun_irradiance: scene.sun_irradiance(),
            sky_radiance: scene.sky_radiance(),
            ground_albedo: scene.ground.albedo,
        }
    }

    /// Unit vector in which sunlight travels (the negated direction to the sun), f64.
    pub fn travel(&self) -> [f64; 3] {
        let d = self.direction_to_sun.map(|v| -f64::from(v));
        let len = lattice::dot(d, d).sqrt();
        d.map(|v| v / len)
    }
}

/// The sha256 naming one species solution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct LbKey(pub [u8; 32]);

impl std::fmt::Display for LbKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&hex::encode(self.0))
    }
}

/// The lattice directions the sun can occupy, for every azimuth at the given travel elevation.
pub fn basis_directions(form: SunForm, travel_z: f64) -> Vec<usize> {
    let mut used = [false; Q];
    let horizontal = (1.0 - travel_z * travel_z).max(0.0).sqrt();
    let samples = 2880;
    for s in 0..samples {
        let az = std::f64::consts::TAU * (s as f64 + 0.5) / samples as f64;
        let d = [horizontal * az.cos(), horizontal * az.sin(), travel_z];
        for (m, _) in sun::beam_fluxes(form, d, 1.0) {
            used[m] = true;
        }
    }
    (1..Q).filter(|&m| used[m]).collect()
}

/// Everything that decides a species solution, hashed: solver version, geometry (positions,
/// texture coordinates, triangles, surface kinds), the leaf and bark textures (which give the
/// medium its optics and the leaves their alpha coverage, lb-model §5.1), the species' own leaf
/// T/R when it has one (`SpeciesModel::leaf_t_over_r`), the lighting settings
/// (optics, lattice size, modes, tolerances), the ground albedo and the sun basis directions
/// (which the sun elevation decides).
pub fn species_key(
    species: &SpeciesModel,
    settings: &LightingSettings,
    lights: &SceneLights,
) -> LbKey {
    let basis = basis_directions(settings.sun_form, lights.travel()[2]);
    let mesh = &species.mesh;
    let mut h = Sha256::new();
    h.update(SOLVER_VERSION.as_bytes());
    h.update((mesh.positions.len() as u64).to_le_bytes());
    for p in &mesh.positions {
        for v in p.to_array() {
            h.update(v.to_le_bytes());
        }
    }
    h.update((mesh.uvs.len() as u64).to_le_bytes());
    for uv in &mesh.uvs {
        for v in uv.to_array() {
            h.update(v.to_le_bytes());
        }
    }
    h.update((mesh.triangles.len() as u64).to_le_bytes());
    for t in &mesh.triangles {
        for v in t {
            h.update(v.to_le_bytes());
        }
    }
    h.update(mesh.surfaces.iter().map(|s| *s as u8).collect::<Vec<u8>>());
    hash_texture(&mut h, &species.leaf_texture);
    hash_texture(&mut h, &species.bark_texture);
    // Only a species' own leaf T/R is hashed, so the keys of species without one stay as they
    // were (the scene's ratio is in the settings below).
    if let Some(own) = species.leaf_t_over_r {
        h.update(b"leaf_t_over_r");
        for v in own {
            h.update(v.to_le_bytes());
        }
    }
    // The scene solve's settings do not change a species' own solve.
    let own = LightingSettings {
        scene_solve: true,
        scene_lattice_size: LightingSettings::default().scene_lattice_size,
        ..settings.clone()
    };
    h.update(serde_json::to_vec(&own).expect("lighting settings serialise to JSON"));
    for v in lights.ground_albedo {
        h.update(v.to_le_bytes());
    }
    h.update(basis.iter().map(|&m| m as u8).collect::<Vec<u8>>());
    LbKey(h.finalize().into())
}

/// Feeds a texture's size and every texel (RGBA) to the hash.
fn hash_texture(h: &mut Sha256, texture: &Texture) {
    h.update(texture.width.to_le_bytes());
    h.update(texture.height.to_le_bytes());
    h.update((texture.texels.len() as u64).to_le_bytes());
    h.update(texture.texels.concat());
}
