//! The `[lighting]` table of `scene.toml`: which lighting model the renderer uses and every
//! setting of the lattice-Boltzmann solve, with documented defaults (lb-model §7 for the leaf
//! optics, §5.1 for how they combine with each species' textures) and validation that names the
//! offending field.

use serde::{Deserialize, Serialize};

use super::field::Precision;
use super::material::LeafOptics;
use super::optics::AbsorptionMode;
use super::solver::{Extinction, SolverConfig};
use super::sun::SunForm;
use super::voxel::{BarkModel, DensityModel, VoxelSettings};

/// Which model supplies the indirect light.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LightingModel {
    /// The lattice-Boltzmann solution per species (docs/lb-model.md).
    #[default]
    Lb,
    /// A constant ambient term (the seed's "local plus ambient" comparison).
    Ambient,
}

/// Lighting settings. Every field has a default, so `[lighting]` may be omitted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightingSettings {
    /// `lb` (default) or `ambient`.
    #[serde(default)]
    pub model: LightingModel,
    /// Lattice nodes per axis, N (the lattice is N³), 8..=512. Default 128 (lb-model §1.4).
    #[serde(default = "default_lattice_size")]
    pub lattice_size: u32,
    /// `sink` (default, physical) or `reemit` (the faithful, mass-conserving form), lb-model §2.6.
    #[serde(default)]
    pub absorption: AbsorptionMode,
    /// Where the LB medium's leaf optics come from: `texture` (default: each species' leaf
    /// texture, averaged over its opaque texels, with the T/R of `leaf_transmittance` over
    /// `leaf_reflectance`, as the shading uses them) or `scene` (`leaf_reflectance` and
    /// `leaf_transmittance` as they are, for every species). lb-model §5.1.
    #[serde(default)]
    pub leaf_optics: LeafOptics,
    /// Leaf reflectance R per channel (R, G, B), each in [0, 1]. Default [0.055, 0.114, 0.042],
    /// the PROSPECT-D stand-in of lb-model §7. The shading and, with `leaf_optics = "texture"`,
    /// the LB medium use only the ratio T/R; with `leaf_optics = "scene"` the medium uses R.
    #[serde(default = "default_leaf_reflectance")]
    pub leaf_reflectance: [f32; 3],
    /// Leaf transmittance T per channel, R + T ≤ 1. Default [0.038, 0.107, 0.004] (lb-model §7).
    #[serde(default = "default_leaf_transmittance")]
    pub leaf_transmittance: [f32; 3],
    /// Scale k of leaf absorptance: σ_a = k(1 − R − T), at most 1 (lb-model §9 #6). Default 1.
    #[serde(default = "one")]
    pub absorptance_scale: f32,
    /// Scattering albedo of bark (brown sites, g = −1) per channel, in [0, 1]. Default: absent,
    /// meaning each species' bark texture's mean linear albedo, the colour the shading gives its
    /// bark (lb-model §5.1, §9 #8).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bark_albedo: Option<[f32; 3]>,
    /// How the sun enters the lattice: `nearest` (default, faithful; the fewest basis solves),
    /// or `split` over the lattice directions spanning it (lb-model §4.3). Species lattices use a
    /// linear basis of sun directions either way; `first-collision` is for density volumes only.
    #[serde(default = "default_sun_form")]
    pub sun_form: SunForm,
    /// `per-step` (default, faithful) or `per-direction` extinction (lb-model §2.6).
    #[serde(default)]
    pub extinction: Extinction,
    /// `leaf-area` (default, d = 1 − exp(−G a/λ²)) or `normalised-area` (lb-model §5).
    #[serde(default)]
    pub density: DensityModel,
    /// `mixture` (default) or `label` for bark and leaves sharing a site (lb-model §5).
    #[serde(default)]
    pub bark_model: BarkModel,
    /// Step cap per solve, ≥ 1. Default ([`LightingSettings::step_budget`]): 2000 for `sink`;
    /// for `reemit`, which converges diffusively (about 3·10⁴ steps for a dense 64³ slab,
    /// LB-SPEC §10 T17), 10·N² for an N³ lattice and at least 2000. A solve that reaches the cap
    /// without converging is an error.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_steps: Option<u32>,
    /// Steady state: relative change of φ per step below this, in (0, 1). Default 1e-6
    /// (lb-model §4.6).
    #[serde(default = "default_tolerance")]
    pub tolerance: f64,
    /// Steady state: energy residual |In − Out − Absorbed|/In below this, in (0, 1). Default 1e-4.
    #[serde(default = "default_energy_tolerance")]
    pub energy_tolerance: f64,
    /// Storage of the solved fields: `f16` (default) or `f32`.
    #[serde(default = "default_precision")]
    pub precision: Precision,
    /// Light between trees and on the forest floor (lb-model §12): a coarse lattice over the
    /// whole scene, with every instance splatted into it and the ground as its floor, corrects
    /// each tree's light for the shade and the light of its neighbours and lights the ground.
    /// Default true; false lights each tree alone under an open sky and the ground with the
    /// ambient sky (the model before sylva-lb-scene/1).
    #[serde(default = "yes", skip_serializing_if = "is_true")]
    pub scene_solve: bool,
    /// Nodes of the scene lattice along the scene's longer horizontal side (its spacing follows,
    /// and the other sides take as many nodes as that spacing needs), 16..=512. Default 96.
    #[serde(
        default = "default_scene_lattice_size",
        skip_serializing_if = "is_default_scene_lattice_size"
    )]
    pub scene_lattice_size: u32,
}

fn yes() -> bool {
    true
}
fn is_true(v: &bool) -> bool {
    *v
}
fn default_scene_lattice_size() -> u32 {
    96
}
fn is_default_scene_lattice_size(v: &u32) -> bool {
    *v == default_scene_lattice_size()
}

fn default_lattice_size() -> u32 {
    128
}
fn default_leaf_reflectance() -> [f32; 3] {
    [0.055, 0.114, 0.042]
}
fn default_leaf_transmittance() -> [f32; 3] {
    [0.038, 0.107, 0.004]
}
fn one() -> f32 {
    1.0
}
fn default_sun_form() -> SunForm {
    SunForm::Nearest
}
/// The step cap of a `sink` solve when `max_steps` is not given.
pub const SINK_STEP_BUDGET: u32 = 2000;
fn default_tolerance() -> f64 {
    1e-6
}
fn default_energy_tolerance() -> f64 {
    1e-4
}
fn default_precision() -> Precision {
    Precision::F16
}

impl Default for LightingSettings {
    fn default() -> Self {
        Self {
            model: LightingModel::Lb,
            lattice_size: default_lattice_size(),
            absorption: AbsorptionMode::Sink,
            leaf_optics: LeafOptics::Texture,
            leaf_reflectance: default_leaf_reflectance(),
            leaf_transmittance: default_leaf_transmittance(),
            absorptance_scale: 1.0,
            bark_albedo: None,
            sun_form: default_sun_form(),
            extinction: Extinction::PerStep,
            density: DensityModel::LeafArea,
            bark_model: BarkModel::Mixture,
            max_steps: None,
            tolerance: default_tolerance(),
            energy_tolerance: default_energy_tolerance(),
            precision: default_precision(),
            scene_solve: true,
            scene_lattice_size: default_scene_lattice_size(),
        }
    }
}

/// A settings problem: the field (relative to `lighting.`) and what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("lighting.{field}: {message}")]
pub struct SettingsError {
    /// Field name, e.g. `leaf_transmittance`.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

impl LightingSettings {
    /// The step cap of each solve: `max_steps` when given, else [`SINK_STEP_BUDGET`] for the
    /// `sink` form and, for `reemit`, 10·N² (at least the sink budget), enough for its diffusive
    /// convergence (LB-SPEC §10 T17: about 3·10⁴ steps for a dense 64³ slab).
    pub fn step_budget(&self) -> u32 {
        self.max_steps.unwrap_or(match self.absorption {
            AbsorptionMode::Sink => SINK_STEP_BUDGET,
            AbsorptionMode::Reemit => {
                let n = self.lattice_size.min(512);
                (10 * n * n).max(SINK_STEP_BUDGET)
            }
        })
    }

    /// Checks every documented constraint.
    pub fn validate(&self) -> Result<(), SettingsError> {
        let err = |field: &'static str, message: String| Err(SettingsError { field, message });
        if !(8..=512).contains(&self.lattice_size) {
            return err(
                "lattice_size",
                format!("{} is outside 8..=512", self.lattice_size),
            );
        }
        for c in 0..3 {
            let (r, t) = (self.leaf_reflectance[c], self.leaf_transmittance[c]);
            if !(r.is_finite() && (0.0..=1.0).contains(&r)) {
                return err(
                    "leaf_reflectance",
                    format!("channel {c}: {r} must be in [0, 1]"),
                );
            }
            if !(t.is_finite() && (0.0..=1.0).contains(&t)) {
                return err(
                    "leaf_transmittance",
                    format!("channel {c}: {t} must be in [0, 1]"),
                );
            }
            if r + t > 1.0 {
                return err(
                    "leaf_transmittance",
                    format!("channel {c}: R + T = {} exceeds 1", r + t),
                );
            }
        }
        if !(self.absorptance_scale.is_finite() && self.absorptance_scale >= 0.0) {
            return err(
                "absorptance_scale",
                format!("{} must be a finite number ≥ 0", self.absorptance_scale),
            );
        }
        if let Some(b) = self.bark_albedo {
            if b.iter()
                .any(|v| !(v.is_finite() && (0.0..=1.0).contains(v)))
            {
                return err(
                    "bark_albedo",
                    format!("{b:?}: every channel must be in [0, 1]"),
                );
            }
        }
        if self.sun_form == SunForm::FirstCollision {
            return err("sun_form", "first-collision is only available for density volumes (`sylva lb --density`); use nearest or split".into());
        }
        if !(16..=512).contains(&self.scene_lattice_size) {
            return err(
                "scene_lattice_size",
                format!("{} is outside 16..=512", self.scene_lattice_size),
            );
        }
        if self.max_steps == Some(0) {
            return err("max_steps", "must be at least 1".into());
        }
        if !(self.tolerance.is_finite() && self.tolerance > 0.0 && self.tolerance < 1.0) {
            return err("tolerance", format!("{} must be in (0, 1)", self.tolerance));
        }
        if !(self.energy_tolerance.is_finite()
            && self.energy_tolerance > 0.0
            && self.energy_tolerance < 1.0)
        {
            return err(
                "energy_tolerance",
                format!("{} must be in (0, 1)", self.energy_tolerance),
            );
        }
        Ok(())
    }

    /// The solver settings of every solve these settings ask for (species and scene lattices):
    /// open faces, warm start, the step budget and both tolerances.
    pub fn solver_config(&self) -> SolverConfig {
        SolverConfig {
            mode: self.absorption,
            extinction: self.extinction,
            periodic: [false; 3],
            max_steps: self.step_budget(),
            tolerance: self.tolerance,
            energy_tolerance: self.energy_tolerance,
            check_interval: 10,
            warm_start: true,
            ..SolverConfig::default()
        }
    }

    /// Voxelisation settings implied by these settings.
    pub fn voxel_settings(&self) -> VoxelSettings {
        VoxelSettings {
            n: self.lattice_size,
            density: self.density,
            bark: self.bark_model,
            ..VoxelSettings::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_prospect_stand_in_with_texture_optics_and_validate() {
        let s = LightingSettings::default();
        s.validate().expect("defaults are valid");
        assert_eq!(s.leaf_optics, LeafOptics::Texture);
        assert_eq!(s.bark_albedo, None);
        // With the scene's optics the stand-in's σ and g come out (lb-model §7); the textures
        // only supply the bark albedo then (here a black bark).
        let scene = LightingSettings {
            leaf_optics: LeafOptics::Scene,
            ..s
        };
        let plain = crate::texture::Texture::solid([0, 0, 0, 255]);
        let optics = crate::lb::material::SpeciesMaterial::from_textures(&plain, &plain)
            .optics(&scene)
            .expect("valid optics")
            .channels;
        assert!((optics[0].green.g - (-0.183)).abs() < 1e-3);
        assert!((optics[1].green.sigma_a - 0.779).abs() < 1e-6);
        assert_eq!(optics[2].brown.g, -1.0);
        assert_eq!(optics[2].brown.sigma_s, 0.0);
    }

    #[test]
    fn invalid_settings_name_their_field() {
        let cases: Vec<(LightingSettings, &str)> = vec![
            (
                LightingSettings {
                    lattice_size: 4,
                    ..Default::default()
                },
                "lattice_size",
            ),
            (
                LightingSettings {
                    leaf_reflectance: [0.6, 0.1, 0.1],
                    leaf_transmittance: [0.5, 0.1, 0.1],
                    ..Default::default()
                },
                "leaf_transmittance",
            ),
            (
                LightingSettings {
                    leaf_reflectance: [f32::NAN, 0.1, 0.1],
                    ..Default::default()
                },
                "leaf_reflectance",
            ),
            (
                LightingSettings {
                    bark_albedo: Some([0.2, 1.5, 0.1]),
                    ..Default::default()
                },
                "bark_albedo",
            ),
            (
                LightingSettings {
                    tolerance: 0.0,
                    ..Default::default()
                },
                "tolerance",
            ),
            (
                LightingSettings {
                    max_steps: Some(0),
                    ..Default::default()
                },
                "max_steps",
            ),
            (
                LightingSettings {
                    sun_form: SunForm::FirstCollision,
                    ..Default::default()
                },
                "sun_form",
            ),
        ];
        for (s, field) in cases {
            assert_eq!(s.validate().expect_err("invalid").field, field);
        }
    }

    #[test]
    fn unknown_lighting_fields_are_rejected() {
        let r: Result<LightingSettings, _> = toml::from_str("lattice_size = 64\nbogus = 1\n");
        assert!(r.is_err());
        let s: LightingSettings =
            toml::from_str("lattice_size = 64\nabsorption = \"reemit\"\nsun_form = \"split\"\n")
                .expect("valid");
        assert_eq!(s.lattice_size, 64);
        assert_eq!(s.absorption, AbsorptionMode::Reemit);
        assert_eq!(s.sun_form, SunForm::Split);
        assert_eq!(s.leaf_optics, LeafOptics::Texture);
        let s: LightingSettings = toml::from_str("leaf_optics = \"scene\"\n").expect("valid");
        assert_eq!(s.leaf_optics, LeafOptics::Scene);
        let e = toml::from_str::<LightingSettings>("leaf_optics = \"measured\"\n")
            .expect_err("unknown leaf optics source")
            .to_string();
        assert!(e.contains("texture") && e.contains("scene"), "{e}");
    }

    #[test]
    fn step_budget_is_the_sink_budget_grows_with_the_lattice_for_reemit_and_yields_to_max_steps() {
        let sink = LightingSettings::default();
        assert_eq!(sink.step_budget(), SINK_STEP_BUDGET);
        let reemit = |n| LightingSettings {
            lattice_size: n,
            absorption: AbsorptionMode::Reemit,
            ..LightingSettings::default()
        };
        assert_eq!(
            reemit(64).step_budget(),
            40_960,
            "10 N², above T17's ~3·10⁴ at 64³"
        );
        assert_eq!(reemit(128).step_budget(), 163_840);
        assert_eq!(
            reemit(8).step_budget(),
            SINK_STEP_BUDGET,
            "never below the sink budget"
        );
        let explicit = LightingSettings {
            max_steps: Some(123),
            ..reemit(64)
        };
        assert_eq!(explicit.step_budget(), 123);
    }
}
