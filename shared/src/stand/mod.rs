//! Stands: scenes of many trees, built from a tree inventory or planted inside a polygon.
//!
//! Owns the species map ([`SpeciesMap`], `species.toml`: which model each inventory species
//! name stands for), [`build_scene`] (one instance per tree: the model scaled from its height
//! to the tree's, turned by the tree's rotation or a seeded random angle, framed by a camera
//! unless a template scene gives one) and [`StandError`], which names the file, the line and
//! the column of whatever is wrong. The CSV reader is [`inventory`], the planting tool
//! [`planting`].
//!
//! `species.toml` has one table per inventory species name, holding what a scene's
//! `[[species]]` holds for its geometry, plus optional sizes:
//!
//! ```toml
//! [species.beech]
//! procedural = { preset = "american_beech", seed = 1 }
//!
//! [species."Betula pendula"]
//! mesh = "birch.obj"        # relative to species.toml
//! height_m = 21.0           # the model's height, when it should not be measured
//! crown_diameter_m = 8.0    # the model's crown width, likewise
//!
//! [species."Quercus robur"]
//! gltf = "oak.glb"          # glTF 2.0, .glb or .gltf, relative to species.toml
//! ```
//!
//! An inventory name that is itself a preset's name (`paper_birch`) needs no entry.

pub mod inventory;
pub mod planting;

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::scene::{Camera, InstanceDef, ProceduralRecipe, Scene, SpeciesDef, MAX_INSTANCES};
use crate::species::rng::SplitMix64;
pub use inventory::{Column, Inventory, TreeRecord};

/// Farthest a tree may stand from the origin, metres: beyond it single-precision positions
/// lose centimetres (at 100 km an f32 steps by 8 mm).
pub const MAX_DISTANCE_FROM_ORIGIN_M: f64 = 100_000.0;

/// What is wrong with an inventory, a species map or a planting, with where it is.
#[derive(Clone, Debug, PartialEq)]
pub struct StandError {
    /// The file (inventory CSV or species map), when known.
    pub file: Option<PathBuf>,
    /// The 1-based line, when known.
    pub line: Option<usize>,
    /// The CSV column, when a field is wrong.
    pub column: Option<Column>,
    /// What is wrong.
    pub message: String,
}

impl StandError {
    /// An error on `line` of a file not yet named.
    pub(crate) fn at_line(line: usize, message: impl Into<String>) -> Self {
        Self {
            file: None,
            line: Some(line),
            column: None,
            message: message.into(),
        }
    }

    /// An error with no place.
    fn message(message: impl Into<String>) -> Self {
        Self {
            file: None,
            line: None,
            column: None,
            message: message.into(),
        }
    }

    /// Names `path` as the file, unless one is already named.
    pub(crate) fn in_file(mut self, path: &Path) -> Self {
        if self.file.is_none() {
            self.file = Some(path.to_path_buf());
        }
        self
    }
}

impl fmt::Display for StandError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        crate::scene::write_place(f, self.file.as_deref(), self.line)?;
        if let Some(c) = &self.column {
            write!(f, "column {} ({}): ", c.number, c.name)?;
        }
        f.write_str(&self.message)
    }
}

impl std::error::Error for StandError {}

/// How a tree's measured size sets its instance's (uniform) scale.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ScaleFit {
    /// The tree's height over the model's (default).
    #[default]
    Height,
    /// The tree's crown diameter over the model's crown width, where the inventory gives one;
    /// else the height.
    Crown,
    /// The geometric mean of the two ratios, where the inventory gives a crown; else the height.
    Mean,
}

impl std::str::FromStr for ScaleFit {
    type Err = String;

    /// Parses `height`, `crown` or `mean`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "height" => Ok(ScaleFit::Height),
            "crown" => Ok(ScaleFit::Crown),
            "mean" => Ok(ScaleFit::Mean),
            other => Err(format!(
                "unknown fit {other:?}; expected \"height\", \"crown\" or \"mean\""
            )),
        }
    }
}

/// One table of `species.toml`: a model and, optionally, its sizes.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelEntry {
    /// A procedural preset and seed, as a scene's `[[species]] procedural`.
    #[serde(default)]
    pub procedural: Option<ProceduralRecipe>,
    /// A Wavefront OBJ file (relative to `species.toml`), as a scene's `[[species]] mesh`.
    #[serde(default)]
    pub mesh: Option<PathBuf>,
    /// A glTF 2.0 file, `.glb` or `.gltf` (relative to `species.toml`), as a scene's
    /// `[[species]] gltf`.
    #[serde(default)]
    pub gltf: Option<PathBuf>,
    /// The model's height, metres; measured from the model (its highest point) when absent.
    #[serde(default)]
    pub height_m: Option<f32>,
    /// The model's crown width, metres; measured (its larger horizontal extent) when absent.
    #[serde(default)]
    pub crown_diameter_m: Option<f32>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SpeciesFile {
    #[serde(default)]
    species: BTreeMap<String, ModelEntry>,
}

/// The sizes of a species' model, metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelSize {
    /// Height of its highest point above its base.
    pub height_m: f32,
    /// Its crown width.
    pub crown_diameter_m: f32,
}

/// Which model each inventory species name stands for (`species.toml`, module docs).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SpeciesMap {
    /// The file it came from, for error messages.
    pub file: Option<PathBuf>,
    entries: BTreeMap<String, ModelEntry>,
    lines: BTreeMap<String, usize>,
}

/// The 1-based line of `[species.NAME]` (or its inline entry) in `species.toml` text.
fn entry_line(text: &str, name: &str) -> Option<usize> {
    use toml::de::{DeTable, DeValue};
    let root = DeTable::parse(text).ok()?;
    let (_, species) = root
        .get_ref()
        .iter()
        .find(|(k, _)| k.get_ref().as_ref() == "species")?;
    let DeValue::Table(table) = species.get_ref() else {
        return None;
    };
    let (key, _) = table.iter().find(|(k, _)| k.get_ref().as_ref() == name)?;
    let offset = key.span().start.min(text.len());
    Some(text[..offset].bytes().filter(|&b| b == b'\n').count() + 1)
}

impl SpeciesMap {
    /// Reads `species.toml`; mesh and glTF paths are resolved against its folder.
    pub fn load(path: &Path) -> Result<Self, StandError> {
        let text = std::fs::read_to_string(path).map_err(|e| StandError {
            file: Some(path.to_path_buf()),
            line: None,
            column: None,
            message: format!("cannot read the species map: {e}"),
        })?;
        let mut map = Self::parse(&text).map_err(|e| e.in_file(path))?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        for entry in map.entries.values_mut() {
            for file in [&mut entry.mesh, &mut entry.gltf].into_iter().flatten() {
                if file.is_relative() {
                    *file = base.join(&*file);
                }
            }
        }
        map.file = Some(path.to_path_buf());
        Ok(map)
    }

    /// Parses and checks `species.toml` text: every entry names exactly one model, a known
    /// preset, and sizes above 0.
    pub fn parse(text: &str) -> Result<Self, StandError> {
        let file: SpeciesFile = toml::from_str(text).map_err(|e| StandError {
            file: None,
            line: e
                .span()
                .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1),
            column: None,
            message: e.message().trim().to_string(),
        })?;
        let lines: BTreeMap<String, usize> = file
            .species
            .keys()
            .filter_map(|name| entry_line(text, name).map(|l| (name.clone(), l)))
            .collect();
        for (name, entry) in &file.species {
            let fail = |message: String| StandError {
                file: None,
                line: lines.get(name).copied(),
                column: None,
                message: format!("species.{name:?}: {message}"),
            };
            let given = crate::scene::geometry_sources(
                entry.procedural.is_some(),
                entry.mesh.is_some(),
                entry.gltf.is_some(),
            );
            if given.len() > 1 {
                return Err(fail(crate::scene::several_sources(&given)));
            }
            if given.is_empty() {
                return Err(fail(
                    "give a model: `procedural = { preset = \"...\" }`, `mesh = \"tree.obj\"` or \
                     `gltf = \"tree.glb\"`"
                        .into(),
                ));
            }
            if let Some(p) = &entry.procedural {
                if !crate::species::preset_names().contains(&p.preset.as_str()) {
                    return Err(fail(format!(
                        "unknown preset {:?}; known presets: {}",
                        p.preset,
                        crate::species::preset_names().join(", ")
                    )));
                }
            }
            for (key, v) in [
                ("height_m", entry.height_m),
                ("crown_diameter_m", entry.crown_diameter_m),
            ] {
                if let Some(v) = v {
                    if !(v.is_finite() && v > 0.0) {
                        return Err(fail(format!("{key} must be greater than 0, got {v}")));
                    }
                }
            }
        }
        Ok(Self {
            file: None,
            entries: file.species,
            lines,
        })
    }

    /// The inventory names with an entry, sorted.
    pub fn names(&self) -> Vec<&str> {
        self.entries.keys().map(String::as_str).collect()
    }

    /// The scene species an inventory name stands for: its entry, else the preset of that
    /// name (seed 1), else `None`.
    pub fn species_def(&self, name: &str) -> Option<SpeciesDef> {
        match self.entries.get(name) {
            Some(entry) => Some(SpeciesDef {
                name: name.to_string(),
                procedural: entry.procedural.clone(),
                mesh: entry.mesh.clone(),
                gltf: entry.gltf.clone(),
            }),
            None if crate::species::preset_names().contains(&name) => Some(SpeciesDef {
                name: name.to_string(),
                procedural: Some(ProceduralRecipe {
                    preset: name.to_string(),
                    seed: 1,
                }),
                mesh: None,
                gltf: None,
            }),
            None => None,
        }
    }

    /// The sizes of `def`'s model: as `species.toml` states them, else measured from the model
    /// (generated or read for the purpose).
    fn model_size(&self, def: &SpeciesDef) -> Result<ModelSize, StandError> {
        let entry = self.entries.get(&def.name);
        let stated = (
            entry.and_then(|e| e.height_m),
            entry.and_then(|e| e.crown_diameter_m),
        );
        let fail = |message: String| StandError {
            file: self.file.clone().filter(|_| entry.is_some()),
            line: self.lines.get(&def.name).copied(),
            column: None,
            message: format!("species {:?}: {message}", def.name),
        };
        let (height_m, crown_diameter_m) = match stated {
            (Some(h), Some(c)) => (h, c),
            _ => {
                let model = crate::species::load(def)
                    .map_err(|e| fail(format!("cannot load its model to measure it: {e}")))?;
                let (h, c) = crate::species::height_and_width_m(&model.mesh);
                (stated.0.unwrap_or(h), stated.1.unwrap_or(c))
            }
        };
        if !(height_m.is_finite() && height_m > 0.0) {
            return Err(fail(format!(
                "its model has no height ({height_m} m); give height_m in the species map"
            )));
        }
        Ok(ModelSize {
            height_m,
            crown_diameter_m,
        })
    }
}

/// How a stand becomes a scene.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StandSettings {
    /// Seed of the random rotations of trees without one.
    pub seed: u64,
    /// How sizes set scales.
    pub fit: ScaleFit,
    /// Subtracted from every tree's x and y, metres (the scene's origin in the inventory's
    /// coordinates, e.g. a corner of the stand in UTM).
    pub origin_m: [f64; 2],
}

/// A built stand: its scene and the model sizes its scales came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Stand {
    /// The scene, validated.
    pub scene: Scene,
    /// Each species' model sizes.
    pub model_sizes: BTreeMap<String, ModelSize>,
}

/// The seeded random rotation of the `index`-th tree, degrees in [0, 360), to 0.1°.
pub fn random_rotation_deg(seed: u64, index: usize) -> f32 {
    let mut rng = SplitMix64::stream(seed, index as u64);
    let deg = (f64::from(rng.unit()) * 3600.0).floor() / 10.0;
    deg as f32
}

/// A camera south of the stand (−y), looking north over it: far enough back for the stand's
/// width to fill the default 896×448 frame's horizontal field of view.
fn frame_camera(instances: &[InstanceDef], heights_m: &[f32]) -> Camera {
    let mut lo = [f32::INFINITY; 2];
    let mut hi = [f32::NEG_INFINITY; 2];
    for i in instances {
        for a in 0..2 {
            lo[a] = lo[a].min(i.position[a]);
            hi[a] = hi[a].max(i.position[a]);
        }
    }
    let tallest_m = heights_m.iter().copied().fold(1.0f32, f32::max);
    let width_m = (hi[0] - lo[0]).max(1.0);
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let (width_px, height_px, vertical_fov_deg) = (896u32, 448u32, 50.0f32);
    let half_h = (vertical_fov_deg.to_radians() / 2.0).tan() * width_px as f32 / height_px as f32;
    let back_m = (width_m / 2.0 / half_h).max(tallest_m) * 1.1 + 5.0;
    Camera {
        position: [centre[0], lo[1] - back_m, (tallest_m * 0.5).max(1.7)],
        look_at: [centre[0], centre[1], tallest_m * 0.4],
        vertical_fov_deg,
        width: width_px,
        height: height_px,
    }
}

/// Builds the scene of a stand: one species per model used (in order of first use), one
/// instance per tree, at z = 0. Camera, sun, sky, ground, render and lighting settings come
/// from `template` when given, else the scene defaults and a camera that frames the stand.
pub fn build_scene(
    inventory: &Inventory,
    species: &SpeciesMap,
    settings: &StandSettings,
    template: Option<&Scene>,
) -> Result<Stand, StandError> {
    if inventory.trees.is_empty() {
        return Err(StandError {
            file: inventory.file.clone(),
            ..StandError::message("the inventory has no trees")
        });
    }
    if inventory.trees.len() > MAX_INSTANCES {
        return Err(StandError {
            file: inventory.file.clone(),
            ..StandError::message(format!(
                "{} trees is above the scene limit of {MAX_INSTANCES} instances",
                inventory.trees.len()
            ))
        });
    }
    let tree_error = |tree: &TreeRecord, column: Option<Column>, message: String| StandError {
        file: inventory.file.clone(),
        line: tree.line,
        column,
        message,
    };
    let columns = inventory.columns.as_ref();
    // The species used, in order of first use, with their model sizes.
    let mut defs: Vec<SpeciesDef> = Vec::new();
    let mut sizes: BTreeMap<String, ModelSize> = BTreeMap::new();
    for tree in &inventory.trees {
        if sizes.contains_key(&tree.species) {
            continue;
        }
        let def = species.species_def(&tree.species).ok_or_else(|| {
            let map = species
                .file
                .as_ref()
                .map_or("the species map".to_string(), |f| f.display().to_string());
            let known = species.names();
            tree_error(
                tree,
                columns.map(|c| c.species.clone()),
                format!(
                    "species {:?} is neither in {map} ({}) nor a preset ({})",
                    tree.species,
                    if known.is_empty() {
                        "no entries".to_string()
                    } else {
                        format!("has {}", known.join(", "))
                    },
                    crate::species::preset_names().join(", ")
                ),
            )
        })?;
        sizes.insert(tree.species.clone(), species.model_size(&def)?);
        defs.push(def);
    }
    let mut instances = Vec::with_capacity(inventory.trees.len());
    let mut heights_m = Vec::with_capacity(inventory.trees.len());
    for (index, tree) in inventory.trees.iter().enumerate() {
        let size = sizes[&tree.species];
        let height_ratio = tree.height_m.map(|h| h / f64::from(size.height_m));
        let crown_ratio = tree
            .crown_diameter_m
            .filter(|_| size.crown_diameter_m > 0.0)
            .map(|c| c / f64::from(size.crown_diameter_m));
        let scale = match (settings.fit, height_ratio, crown_ratio) {
            (ScaleFit::Crown, _, Some(c)) => c,
            (ScaleFit::Mean, Some(h), Some(c)) => (h * c).sqrt(),
            (_, Some(h), _) => h,
            (_, None, Some(c)) if settings.fit != ScaleFit::Height => c,
            (_, None, _) => 1.0,
        };
        let mut position = [0.0f32; 3];
        for (a, (value, origin)) in [
            (tree.x_m, settings.origin_m[0]),
            (tree.y_m, settings.origin_m[1]),
        ]
        .into_iter()
        .enumerate()
        {
            let local = value - origin;
            if local.abs() > MAX_DISTANCE_FROM_ORIGIN_M {
                let (axis, column) = if a == 0 {
                    ("x", columns.map(|c| c.x.clone()))
                } else {
                    ("y", columns.map(|c| c.y.clone()))
                };
                return Err(tree_error(
                    tree,
                    column,
                    format!(
                        "{axis} = {value} m is {:.0} km from the origin ({origin} m), more than \
                         {:.0} km: give the stand's origin (--origin-m X,Y, e.g. a corner of \
                         the stand) so positions keep their precision",
                        local.abs() / 1000.0,
                        MAX_DISTANCE_FROM_ORIGIN_M / 1000.0
                    ),
                ));
            }
            position[a] = local as f32;
        }
        let rotation_deg = match tree.rotation_deg {
            Some(r) => r as f32,
            None => random_rotation_deg(settings.seed, index),
        };
        heights_m.push(size.height_m * scale as f32);
        instances.push(InstanceDef {
            species: tree.species.clone(),
            position,
            rotation_deg,
            scale: scale as f32,
        });
    }
    let base = match template {
        Some(t) => t.clone(),
        None => Scene {
            species: Vec::new(),
            instances: Vec::new(),
            sun: Default::default(),
            sky: Default::default(),
            ground: Default::default(),
            camera: frame_camera(&instances, &heights_m),
            render: Default::default(),
            lighting: Default::default(),
            sequence: None,
        },
    };
    let scene = Scene {
        species: defs,
        instances,
        ..base
    };
    scene.validate().map_err(|e| StandError {
        file: inventory.file.clone(),
        ..StandError::message(format!("the scene built from the stand is invalid: {e}"))
    })?;
    Ok(Stand {
        scene,
        model_sizes: sizes,
    })
}

#[cfg(test)]
mod tests;
