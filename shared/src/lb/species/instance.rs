//! The renderer's lookups: a species' lighting as seen by one instance rotation.

use glam::Vec3;

use super::LbSpeciesLight;
use crate::lb::sun;

/// A species' lighting as seen by one instance rotation: precomputed basis weights.
#[derive(Clone, Debug)]
pub struct InstanceLight<'a> {
    light: &'a LbSpeciesLight,
    /// Per basis field: RGB weight (E_sun ⊙ a_k).
    weights: Vec<(usize, [f32; 3])>,
}

impl InstanceLight<'_> {
    /// The weight of the sky field in [`Self::sample`]: the sky radiance per channel.
    pub fn sky_weight(&self) -> [f32; 3] {
        self.light.lights.sky_radiance
    }

    /// The sun basis terms of [`Self::sample`], in the order it adds them: (index into
    /// [`LbSpeciesLight::fields`]'s basis fields, RGB weight E_sun ⊙ a_k). For GPU shading.
    pub fn weights(&self) -> &[(usize, [f32; 3])] {
        &self.weights
    }

    /// φ per channel at a species-frame position, metres (trilinear, clamped to the lattice).
    pub fn sample(&self, local_pos_m: Vec3) -> [f32; 3] {
        let u = self.light.frame.lattice_coords(local_pos_m);
        let sky = self.light.sky.sample_lattice(u);
        let l = self.light.lights.sky_radiance;
        let mut out = [sky[0] * l[0], sky[1] * l[1], sky[2] * l[2]];
        for &(b, w) in &self.weights {
            let v = self.light.sun_basis[b].field.sample_lattice(u);
            for c in 0..3 {
                out[c] += w[c] * v[c];
            }
        }
        out
    }
}

impl LbSpeciesLight {
    /// Precomputes the basis weights for an instance rotated by `instance_rotation_rad` about z.
    pub fn instance(&self, instance_rotation_rad: f32) -> InstanceLight<'_> {
        let t = self.lights.travel();
        let (s, c) = (-f64::from(instance_rotation_rad)).sin_cos();
        let local = [c * t[0] - s * t[1], s * t[0] + c * t[1], t[2]];
        let mut weights = Vec::new();
        let fluxes = sun::beam_fluxes(self.sun_form, local, 1.0);
        let covered: f64 = fluxes
            .iter()
            .filter(|(m, _)| self.basis_index(*m).is_some())
            .map(|(_, a)| a)
            .sum();
        let total: f64 = fluxes.iter().map(|(_, a)| a).sum();
        let renorm = if covered > 0.0 { total / covered } else { 0.0 };
        for (m, a) in fluxes {
            if let Some(b) = self.basis_index(m) {
                let e = self.lights.sun_irradiance;
                let w = (a * renorm) as f32;
                weights.push((b, [e[0] * w, e[1] * w, e[2] * w]));
            }
        }
        InstanceLight {
            light: self,
            weights,
        }
    }

    fn basis_index(&self, m: usize) -> Option<usize> {
        self.sun_basis.iter().position(|b| b.direction == m)
    }

    /// φ per channel (sky, ground and scattered sun light; no direct sun) at a species-frame
    /// position, metres, for an instance rotated by `instance_rotation_rad` about z. For many
    /// lookups per instance use [`Self::instance`].
    pub fn sample(&self, local_pos_m: Vec3, instance_rotation_rad: f32) -> [f32; 3] {
        self.instance(instance_rotation_rad).sample(local_pos_m)
    }
}
