//! The scene model: what a user writes in `scene.toml`, its defaults, and its validation.
//!
//! Owns the serde types for species, instances, sun, sky, ground, camera and render settings,
//! the documented limits, and [`Scene::from_toml_str`] / [`Scene::load`], which return a
//! [`SceneError`] naming the file, the field and (where the TOML parser or our span lookup can
//! tell) the line of whatever is wrong. Coordinates are metres, **z is up**, azimuth is measured
//! from +x towards +y. Where geography matters (the sun of a date and a place, [`Sun`]), +x is
//! east and +y north. The effective sun irradiance and sky radiance, which the optional
//! clear-sky model scales ([`crate::clear_sky`]), come from [`Scene::sun_irradiance`] and
//! [`Scene::sky_radiance`].

use std::fmt;
use std::path::{Path, PathBuf};

use glam::Vec3;
use serde::{Deserialize, Serialize};

/// Largest accepted image width or height, in pixels.
pub const MAX_RESOLUTION_PX: u32 = 16_384;
/// Largest accepted number of samples per pixel.
pub const MAX_SAMPLES_PER_PIXEL: u32 = 4_096;
/// Largest accepted tile edge, in pixels.
pub const MAX_TILE_SIZE_PX: u32 = 4_096;
/// Largest accepted number of instances in one scene.
pub const MAX_INSTANCES: usize = 1_000_000;
/// Largest accepted number of species in one scene.
pub const MAX_SPECIES: usize = 1_024;
/// Largest accepted `render.max_bounces` of the path integrator.
pub const MAX_BOUNCES: u32 = 1_024;

/// Which of a species' geometry sources are given, by their key (`procedural`, `mesh`,
/// `gltf`), in that order; shared by scenes and inventory species maps.
pub fn geometry_sources(procedural: bool, mesh: bool, gltf: bool) -> Vec<&'static str> {
    [("procedural", procedural), ("mesh", mesh), ("gltf", gltf)]
        .into_iter()
        .filter(|g| g.1)
        .map(|g| g.0)
        .collect()
}

/// The error for a species given more than one geometry source (`given`, from
/// [`geometry_sources`]).
pub fn several_sources(given: &[&str]) -> String {
    format!(
        "give one of `procedural`, `mesh` or `gltf`, not {}",
        given
            .iter()
            .map(|g| format!("`{g}`"))
            .collect::<Vec<_>>()
            .join(" and ")
    )
}

/// A whole scene: the top level of `scene.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Tree species, referenced by name from `instances`. At least one.
    pub species: Vec<SpeciesDef>,
    /// Placed trees. May be empty (a bare ground plane).
    #[serde(default)]
    pub instances: Vec<InstanceDef>,
    /// The sun. Default: see [`Sun`].
    #[serde(default)]
    pub sun: Sun,
    /// The sky. Default: see [`Sky`].
    #[serde(default)]
    pub sky: Sky,
    /// The ground plane at z = 0. Default: see [`Ground`].
    #[serde(default)]
    pub ground: Ground,
    /// The camera (required).
    pub camera: Camera,
    /// Sampling, tiling and output settings. Default: see [`RenderSettings`].
    #[serde(default)]
    pub render: RenderSettings,
    /// Indirect lighting (lattice-Boltzmann) settings. Default: see
    /// [`crate::lb::settings::LightingSettings`].
    #[serde(default)]
    pub lighting: crate::lb::settings::LightingSettings,
    /// Many frames of this scene: a camera path and/or sun times. Default none (one frame).
    /// See [`crate::sequence`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sequence: Option<crate::sequence::Sequence>,
}

/// One species: a name and where its geometry comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpeciesDef {
    /// Unique name, used by instances.
    pub name: String,
    /// Exactly one of `procedural`, `mesh` or `gltf`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub procedural: Option<ProceduralRecipe>,
    /// A Wavefront OBJ file (path relative to the scene file). Faces with material name
    /// containing `leaf` are leaves (alpha-tested with the procedural leaf texture), others bark.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mesh: Option<PathBuf>,
    /// A glTF 2.0 file, `.glb` or `.gltf` (path relative to the scene file), read by
    /// [`crate::species::gltf`]: alpha-masked and blended materials are leaves, opaque ones
    /// bark, with the file's own textures.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gltf: Option<PathBuf>,
}

impl SpeciesDef {
    /// The species' geometry file, OBJ (`mesh`) or glTF (`gltf`), whichever is given; `None`
    /// for a procedural species. The farm ships this file as the species' one asset.
    pub fn file(&self) -> Option<&PathBuf> {
        self.mesh.as_ref().or(self.gltf.as_ref())
    }

    /// The geometry file, mutable (to resolve it against a folder or point it at a cached copy).
    pub fn file_mut(&mut self) -> Option<&mut PathBuf> {
        match self.mesh {
            Some(ref mut mesh) => Some(mesh),
            None => self.gltf.as_mut(),
        }
    }
}

/// A procedural tree: a built-in preset and a seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProceduralRecipe {
    /// The preset's name, e.g. `american_beech`; `sylva scene species` lists them.
    pub preset: String,
    /// Seed of the generator: the same seed gives the same tree, bit for bit. Default 1.
    #[serde(default = "default_seed")]
    pub seed: u64,
}

/// One placed tree.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InstanceDef {
    /// Name of a species in `species`.
    pub species: String,
    /// Position of the tree's base, metres.
    pub position: [f32; 3],
    /// Rotation about the up (z) axis, degrees. Default 0.
    #[serde(default)]
    pub rotation_deg: f32,
    /// Uniform scale factor, > 0. Default 1.
    #[serde(default = "one_f32")]
    pub scale: f32,
}

/// The sun: a direction and a collimated irradiance.
///
/// The direction is given either as `elevation_deg` and `azimuth_deg`, or as the sun of a
/// date and a place: `time` (RFC 3339 with its UTC offset), `latitude_deg` and `longitude_deg`,
/// from which [`crate::solar`] derives the elevation and azimuth when the scene is read
/// (NOAA's solar calculator equations; +x is east and +y north). Giving both forms is an
/// error, and so is a time when the sun is below the horizon. Written back as TOML, a sun of a
/// date and a place keeps its time and place, not the derived angles.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SunToml", into = "SunToml")]
pub struct Sun {
    /// Angle above the horizon, degrees, in (0, 90]. Default 40; derived from `place` when
    /// there is one.
    pub elevation_deg: f32,
    /// Angle from +x towards +y of the direction *to* the sun, degrees. Default 135; derived
    /// from `place` when there is one (in [0, 360)).
    pub azimuth_deg: f32,
    /// Irradiance on a plane normal to the beam, linear RGB, W/m² per channel (relative units).
    /// With `clear_sky`, the irradiance of a clear sky's sun at the zenith, which the model
    /// scales down for the sun's elevation ([`Scene::sun_irradiance`]). Default [3.0, 2.85, 2.6].
    pub irradiance: [f32; 3],
    /// The date and place the direction was derived from (`time`, `latitude_deg`,
    /// `longitude_deg` in `scene.toml`), or `None` when elevation and azimuth were given.
    pub place: Option<SunPlace>,
    /// Whether the clear-sky model ([`crate::clear_sky`]) scales `irradiance` and
    /// `sky.radiance` for the sun's elevation. Default false (both used as given).
    pub clear_sky: bool,
}

/// The time and place a sun's direction comes from.
#[derive(Clone, Debug, PartialEq)]
pub struct SunPlace {
    /// The time as written, RFC 3339 with a UTC offset, e.g. `2026-06-21T15:00:00+02:00`.
    pub time: String,
    /// Latitude, degrees north (negative south), in [−90, 90].
    pub latitude_deg: f64,
    /// Longitude, degrees east (negative west), in [−180, 180].
    pub longitude_deg: f64,
    /// The sun's compass azimuth there and then, clockwise from north, degrees (what a
    /// solar calculator prints; `azimuth_deg` is its scene-frame form).
    pub azimuth_from_north_deg: f64,
}

/// `[sun]` as written in `scene.toml`: either direction form, checked and resolved into a
/// [`Sun`] by `TryFrom`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SunToml {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    elevation_deg: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    azimuth_deg: Option<f32>,
    #[serde(default = "default_sun_irradiance")]
    irradiance: [f32; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    time: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    latitude_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    longitude_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "is_default")]
    clear_sky: bool,
}

impl TryFrom<SunToml> for Sun {
    type Error = String;

    fn try_from(t: SunToml) -> Result<Self, String> {
        let angles: Vec<&str> = [
            t.elevation_deg.map(|_| "elevation_deg"),
            t.azimuth_deg.map(|_| "azimuth_deg"),
        ]
        .into_iter()
        .flatten()
        .collect();
        let place_keys: Vec<&str> = [
            t.time.as_ref().map(|_| "time"),
            t.latitude_deg.map(|_| "latitude_deg"),
            t.longitude_deg.map(|_| "longitude_deg"),
        ]
        .into_iter()
        .flatten()
        .collect();
        if !angles.is_empty() && !place_keys.is_empty() {
            return Err(format!(
                "sun: give the sun's direction either as elevation_deg and azimuth_deg or as \
                 time, latitude_deg and longitude_deg, not both (found {} and {})",
                angles.join(", "),
                place_keys.join(", ")
            ));
        }
        let mut sun = Sun {
            elevation_deg: t.elevation_deg.unwrap_or_else(default_sun_elevation),
            azimuth_deg: t.azimuth_deg.unwrap_or_else(default_sun_azimuth),
            irradiance: t.irradiance,
            place: None,
            clear_sky: t.clear_sky,
        };
        if place_keys.is_empty() {
            return Ok(sun);
        }
        let (Some(time), Some(latitude_deg), Some(longitude_deg)) =
            (t.time, t.latitude_deg, t.longitude_deg)
        else {
            let missing: Vec<&str> = ["time", "latitude_deg", "longitude_deg"]
                .into_iter()
                .filter(|k| !place_keys.contains(k))
                .collect();
            return Err(format!(
                "sun: the sun of a date and a place needs time, latitude_deg and longitude_deg; \
                 missing {}",
                missing.join(", ")
            ));
        };
        if !(latitude_deg.is_finite() && (-90.0..=90.0).contains(&latitude_deg)) {
            return Err(format!(
                "sun.latitude_deg: {latitude_deg} is not a latitude in [-90, 90] degrees"
            ));
        }
        if !(longitude_deg.is_finite() && (-180.0..=180.0).contains(&longitude_deg)) {
            return Err(format!(
                "sun.longitude_deg: {longitude_deg} is not a longitude in [-180, 180] degrees"
            ));
        }
        let instant =
            crate::solar::Rfc3339Time::parse(&time).map_err(|e| format!("sun.time: {e}"))?;
        let p = crate::solar::solar_position(&instant, latitude_deg, longitude_deg);
        if p.elevation_deg <= 0.0 {
            return Err(format!(
                "sun.time: the sun is below the horizon at {time} at latitude {latitude_deg}°, \
                 longitude {longitude_deg}° (elevation {:.2}°); choose a time between sunrise \
                 and sunset",
                p.elevation_deg
            ));
        }
        sun.elevation_deg = p.elevation_deg as f32;
        sun.azimuth_deg = crate::solar::scene_azimuth_deg(p.azimuth_from_north_deg) as f32;
        sun.place = Some(SunPlace {
            time,
            latitude_deg,
            longitude_deg,
            azimuth_from_north_deg: p.azimuth_from_north_deg,
        });
        Ok(sun)
    }
}

impl From<Sun> for SunToml {
    fn from(sun: Sun) -> Self {
        let (angles, place) = match sun.place {
            Some(p) => (None, Some(p)),
            None => (Some((sun.elevation_deg, sun.azimuth_deg)), None),
        };
        SunToml {
            elevation_deg: angles.map(|a| a.0),
            azimuth_deg: angles.map(|a| a.1),
            irradiance: sun.irradiance,
            latitude_deg: place.as_ref().map(|p| p.latitude_deg),
            longitude_deg: place.as_ref().map(|p| p.longitude_deg),
            time: place.map(|p| p.time),
            clear_sky: sun.clear_sky,
        }
    }
}

/// A uniform sky.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sky {
    /// Uniform radiance, linear RGB. With `sun.clear_sky`, the radiance of a clear sky with the
    /// sun at the zenith, which the model scales for the sun's elevation
    /// ([`Scene::sky_radiance`]). Default [0.35, 0.45, 0.65].
    #[serde(default = "default_sky_radiance")]
    pub radiance: [f32; 3],
}

/// The ground plane at z = 0.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ground {
    /// Lambertian albedo, linear RGB, each in [0, 1]. Default [0.16, 0.13, 0.08].
    #[serde(default = "default_ground_albedo")]
    pub albedo: [f32; 3],
}

/// A pinhole camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Eye position, metres.
    pub position: [f32; 3],
    /// The point the camera looks at, metres; must differ from `position`.
    pub look_at: [f32; 3],
    /// Vertical field of view, degrees, in (0, 180). Default 50.
    #[serde(default = "default_fov")]
    pub vertical_fov_deg: f32,
    /// Image width, pixels, 1..=16384. Default 896.
    #[serde(default = "default_width")]
    pub width: u32,
    /// Image height, pixels, 1..=16384. Default 448.
    #[serde(default = "default_height")]
    pub height: u32,
}

/// How linear radiance becomes display values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ToneMapper {
    /// The ACES filmic fit of Narkowicz (2015): `x(2.51x+0.03)/(x(2.43x+0.59)+0.14)`.
    Aces,
    /// Reinhard's global operator `x/(1+x)`, per channel.
    Reinhard,
    /// Clamp to [0, 1].
    Clamp,
}

/// How a tile's pixels are lit ([`crate::render`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Integrator {
    /// The lighting model of the seed (default): the sun's local illumination with a shadow ray
    /// plus the indirect term of `lighting.model` (lattice-Boltzmann or ambient).
    #[default]
    Shade,
    /// The reference: unbiased Monte Carlo path tracing on the same geometry and materials
    /// (docs/path-tracer.md). Needs no lattice-Boltzmann solve; CPU backend only.
    Path,
}

impl Integrator {
    /// The name used in `scene.toml` and on the command line: `shade` or `path`.
    pub fn as_str(self) -> &'static str {
        match self {
            Integrator::Shade => "shade",
            Integrator::Path => "path",
        }
    }
}

impl fmt::Display for Integrator {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Integrator {
    type Err = String;

    /// Parses `shade` or `path` (what `--integrator` takes).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "shade" => Ok(Integrator::Shade),
            "path" => Ok(Integrator::Path),
            other => Err(format!(
                "unknown integrator {other:?}; expected \"shade\" or \"path\""
            )),
        }
    }
}

/// Sampling, tiling and output settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderSettings {
    /// Samples per pixel, 1..=4096, stratified over the pixel and box-filtered. Default 1.
    #[serde(default = "one_u32")]
    pub samples_per_pixel: u32,
    /// Tile edge in pixels, 1..=4096. Default 64. Does not change the image.
    #[serde(default = "default_tile")]
    pub tile_size: u32,
    /// Seed of every sample's random numbers. Default 1.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Exposure in stops (the linear image is multiplied by 2^exposure before tone mapping). Default 0.
    #[serde(default)]
    pub exposure_ev: f32,
    /// Tone mapper: `aces` (default), `reinhard` or `clamp`.
    #[serde(default = "default_tone_mapper")]
    pub tone_mapper: ToneMapper,
    /// `shade` (default: the sun plus the `lighting.model` indirect term) or `path` (the
    /// path-traced reference, which needs no lattice-Boltzmann solve). Omitted from written TOML
    /// when it is the default, so scenes written before it existed keep their digest.
    #[serde(default, skip_serializing_if = "is_default")]
    pub integrator: Integrator,
    /// Path integrator only: the most times a path scatters before it ends, 0..=1024; light
    /// reaching the camera has then been scattered at most `max_bounces + 1` times (0: the sun
    /// at the first hit and the sky seen directly). Russian roulette ends most paths long
    /// before (docs/path-tracer.md). Default 64. Omitted from written TOML when it is the
    /// default.
    #[serde(
        default = "default_max_bounces",
        skip_serializing_if = "is_default_max_bounces"
    )]
    pub max_bounces: u32,
}

fn default_seed() -> u64 {
    1
}
fn one_f32() -> f32 {
    1.0
}
fn one_u32() -> u32 {
    1
}
fn default_sun_elevation() -> f32 {
    40.0
}
fn default_sun_azimuth() -> f32 {
    135.0
}
fn default_sun_irradiance() -> [f32; 3] {
    [3.0, 2.85, 2.6]
}
fn default_sky_radiance() -> [f32; 3] {
    [0.35, 0.45, 0.65]
}
fn default_ground_albedo() -> [f32; 3] {
    [0.16, 0.13, 0.08]
}
fn default_fov() -> f32 {
    50.0
}
fn default_width() -> u32 {
    896
}
fn default_height() -> u32 {
    448
}
fn default_tile() -> u32 {
    64
}
fn default_tone_mapper() -> ToneMapper {
    ToneMapper::Aces
}
fn default_max_bounces() -> u32 {
    64
}
fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}
fn is_default_max_bounces(v: &u32) -> bool {
    *v == default_max_bounces()
}

impl Default for Sun {
    fn default() -> Self {
        Self {
            elevation_deg: default_sun_elevation(),
            azimuth_deg: default_sun_azimuth(),
            irradiance: default_sun_irradiance(),
            place: None,
            clear_sky: false,
        }
    }
}
impl Default for Sky {
    fn default() -> Self {
        Self {
            radiance: default_sky_radiance(),
        }
    }
}
impl Default for Ground {
    fn default() -> Self {
        Self {
            albedo: default_ground_albedo(),
        }
    }
}
impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            samples_per_pixel: 1,
            tile_size: default_tile(),
            seed: default_seed(),
            exposure_ev: 0.0,
            tone_mapper: default_tone_mapper(),
            integrator: Integrator::Shade,
            max_bounces: default_max_bounces(),
        }
    }
}

impl Sun {
    /// Unit vector from the scene towards the sun.
    pub fn direction_to_sun(&self) -> Vec3 {
        let el = self.elevation_deg.to_radians();
        let az = self.azimuth_deg.to_radians();
        Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()).normalize()
    }

    /// One line for people: the direction, where it came from, and the clear-sky model when on,
    /// e.g. `elevation 57.79°, azimuth 220.76° from +x towards +y (compass 229.24° from north),
    /// the sun of 2026-06-21T15:00:00+02:00 at latitude 48.137°, longitude 11.575°`.
    pub fn describe(&self) -> String {
        let mut out = format!(
            "elevation {:.2}°, azimuth {:.2}° from +x towards +y",
            self.elevation_deg, self.azimuth_deg
        );
        if let Some(p) = &self.place {
            out.push_str(&format!(
                " (compass {:.2}° from north), the sun of {} at latitude {}°, longitude {}°",
                p.azimuth_from_north_deg, p.time, p.latitude_deg, p.longitude_deg
            ));
        }
        if self.clear_sky {
            out.push_str(", clear-sky model on");
        }
        out
    }
}

/// What is wrong with a scene, with enough context to fix it.
#[derive(Debug)]
pub struct SceneError {
    /// The scene file, when the scene came from one.
    pub file: Option<PathBuf>,
    /// The 1-based line, when known.
    pub line: Option<usize>,
    /// The field path, e.g. `instances[3].scale`, when known.
    pub field: Option<String>,
    /// What is wrong.
    pub message: String,
}

/// Writes where an error is, `FILE:LINE: `, `FILE: `, `line LINE: ` or nothing, as errors of
/// scenes and of stands start.
pub(crate) fn write_place(
    f: &mut fmt::Formatter<'_>,
    file: Option<&Path>,
    line: Option<usize>,
) -> fmt::Result {
    match (file, line) {
        (Some(file), Some(line)) => write!(f, "{}:{line}: ", file.display()),
        (Some(file), None) => write!(f, "{}: ", file.display()),
        (None, Some(line)) => write!(f, "line {line}: "),
        (None, None) => Ok(()),
    }
}

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write_place(f, self.file.as_deref(), self.line)?;
        if let Some(field) = &self.field {
            write!(f, "{field}: ")?;
        }
        f.write_str(&self.message)
    }
}

impl std::error::Error for SceneError {}

impl SceneError {
    pub(crate) fn field(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            file: None,
            line: None,
            field: Some(field.into()),
            message: message.into(),
        }
    }
}

impl Scene {
    /// Reads and validates a scene file. Relative mesh and glTF paths are resolved against its
    /// folder.
    pub fn load(path: &Path) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|e| SceneError {
            file: Some(path.to_path_buf()),
            line: None,
            field: None,
            message: format!("cannot read scene file: {e}"),
        })?;
        let mut scene = Self::from_toml_str(&text).map_err(|mut e| {
            e.file = Some(path.to_path_buf());
            e
        })?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        for species in &mut scene.species {
            if let Some(file) = species.file_mut() {
                if file.is_relative() {
                    *file = base.join(&*file);
                }
            }
        }
        Ok(scene)
    }

    /// Parses and validates a scene from TOML text.
    pub fn from_toml_str(text: &str) -> Result<Scene, SceneError> {
        let scene: Scene = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|span| line_of_offset(text, span.start));
            let source = line
                .and_then(|l| text.lines().nth(l - 1))
                .map(str::trim)
                .unwrap_or("");
            let message = if source.is_empty() {
                e.message().trim().to_string()
            } else {
                format!("{} (in `{source}`)", e.message().trim())
            };
            SceneError {
                file: None,
                line,
                field: None,
                message,
            }
        })?;
        scene.validate().map_err(|mut e| {
            if let Some(field) = &e.field {
                e.line = locate_field(text, field);
            }
            e
        })?;
        Ok(scene)
    }

    /// Serialises the scene as TOML.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a validated scene has only TOML-representable values")
    }

    /// Checks every documented constraint; the error names the first offending field.
    pub fn validate(&self) -> Result<(), SceneError> {
        if self.species.is_empty() {
            return Err(SceneError::field(
                "species",
                "a scene needs at least one species",
            ));
        }
        if self.species.len() > MAX_SPECIES {
            return Err(SceneError::field(
                "species",
                format!(
                    "{} species is above the limit of {MAX_SPECIES}",
                    self.species.len()
                ),
            ));
        }
        if self.instances.len() > MAX_INSTANCES {
            return Err(SceneError::field(
                "instances",
                format!(
                    "{} instances is above the limit of {MAX_INSTANCES}",
                    self.instances.len()
                ),
            ));
        }
        for (i, s) in self.species.iter().enumerate() {
            let f = |name: &str| format!("species[{i}].{name}");
            if s.name.trim().is_empty() {
                return Err(SceneError::field(f("name"), "must not be empty"));
            }
            if self.species[..i].iter().any(|o| o.name == s.name) {
                return Err(SceneError::field(
                    f("name"),
                    format!("duplicate species name {:?}", s.name),
                ));
            }
            let given =
                geometry_sources(s.procedural.is_some(), s.mesh.is_some(), s.gltf.is_some());
            match given.as_slice() {
                [] => {
                    return Err(SceneError::field(
                        f("procedural"),
                        "give one of `procedural`, `mesh` or `gltf`",
                    ))
                }
                [_] => {}
                [.., last] => return Err(SceneError::field(f(last), several_sources(&given))),
            }
            if let Some(p) = &s.procedural {
                if !crate::species::preset_names().contains(&p.preset.as_str()) {
                    return Err(SceneError::field(
                        f("procedural.preset"),
                        format!(
                            "unknown preset {:?}; known presets: {}",
                            p.preset,
                            crate::species::preset_names().join(", ")
                        ),
                    ));
                }
            }
        }
        for (i, inst) in self.instances.iter().enumerate() {
            let f = |name: &str| format!("instances[{i}].{name}");
            if !self.species.iter().any(|s| s.name == inst.species) {
                return Err(SceneError::field(
                    f("species"),
                    format!("species {:?} is not defined in [[species]]", inst.species),
                ));
            }
            finite3(&f("position"), inst.position)?;
            finite(&f("rotation_deg"), inst.rotation_deg)?;
            positive(&f("scale"), inst.scale)?;
        }
        finite("sun.elevation_deg", self.sun.elevation_deg)?;
        if !(self.sun.elevation_deg > 0.0 && self.sun.elevation_deg <= 90.0) {
            return Err(SceneError::field(
                "sun.elevation_deg",
                "must be in (0, 90] degrees",
            ));
        }
        finite("sun.azimuth_deg", self.sun.azimuth_deg)?;
        non_negative3("sun.irradiance", self.sun.irradiance)?;
        non_negative3("sky.radiance", self.sky.radiance)?;
        non_negative3("ground.albedo", self.ground.albedo)?;
        if self.ground.albedo.iter().any(|&a| a > 1.0) {
            return Err(SceneError::field(
                "ground.albedo",
                "each channel must be at most 1",
            ));
        }
        self.camera.check("camera")?;
        let r = &self.render;
        in_range(
            "render.samples_per_pixel",
            r.samples_per_pixel,
            1,
            MAX_SAMPLES_PER_PIXEL,
        )?;
        in_range("render.tile_size", r.tile_size, 1, MAX_TILE_SIZE_PX)?;
        finite("render.exposure_ev", r.exposure_ev)?;
        if r.exposure_ev.abs() > 32.0 {
            return Err(SceneError::field(
                "render.exposure_ev",
                "must be within ±32 stops",
            ));
        }
        in_range("render.max_bounces", r.max_bounces, 0, MAX_BOUNCES)?;
        self.lighting
            .validate()
            .map_err(|e| SceneError::field(format!("lighting.{}", e.field), e.message))?;
        if let Some(sequence) = &self.sequence {
            sequence.validate(self)?;
        }
        Ok(())
    }

    /// Whether rendering this scene needs the species' lattice-Boltzmann lighting solved first:
    /// the `shade` integrator with `lighting.model = "lb"`. The path integrator computes all
    /// light itself, and the ambient model needs none, so neither schedules a solve.
    pub fn wants_lb(&self) -> bool {
        self.render.integrator == Integrator::Shade
            && self.lighting.model == crate::lb::settings::LightingModel::Lb
    }

    /// The sun's irradiance the renderer and the lighting use: `sun.irradiance`, scaled for the
    /// sun's elevation by the clear-sky model when `sun.clear_sky` is on.
    pub fn sun_irradiance(&self) -> [f32; 3] {
        if self.sun.clear_sky {
            let scale =
                crate::clear_sky::ClearSkyScale::at_elevation(f64::from(self.sun.elevation_deg));
            std::array::from_fn(|c| self.sun.irradiance[c] * scale.sun[c])
        } else {
            self.sun.irradiance
        }
    }

    /// The sky's radiance the renderer and the lighting use: `sky.radiance`, scaled for the
    /// sun's elevation by the clear-sky model when `sun.clear_sky` is on.
    pub fn sky_radiance(&self) -> [f32; 3] {
        if self.sun.clear_sky {
            let scale =
                crate::clear_sky::ClearSkyScale::at_elevation(f64::from(self.sun.elevation_deg));
            std::array::from_fn(|c| self.sky.radiance[c] * scale.sky[c])
        } else {
            self.sky.radiance
        }
    }

    /// Looks a species up by name.
    pub fn species_index(&self, name: &str) -> Option<usize> {
        self.species.iter().position(|s| s.name == name)
    }
}

// --- Frame sequences: the per-frame checks and suns that `crate::sequence` uses. ---

impl Camera {
    /// Checks the camera's constraints; errors name fields under `prefix` (e.g. `camera` or
    /// `sequence.cameras[2]`).
    pub(crate) fn check(&self, prefix: &str) -> Result<(), SceneError> {
        let f = |name: &str| format!("{prefix}.{name}");
        finite3(&f("position"), self.position)?;
        finite3(&f("look_at"), self.look_at)?;
        if Vec3::from(self.position).distance(Vec3::from(self.look_at)) < 1e-6 {
            return Err(SceneError::field(
                f("look_at"),
                format!("must differ from {prefix}.position"),
            ));
        }
        let forward = (Vec3::from(self.look_at) - Vec3::from(self.position)).normalize();
        if !forward.is_finite() {
            return Err(SceneError::field(
                f("look_at"),
                format!("is too far from {prefix}.position for a finite view direction"),
            ));
        }
        if forward.cross(Vec3::Z).length() < 1e-6 {
            return Err(SceneError::field(
                f("look_at"),
                "the camera must not look straight up or down",
            ));
        }
        finite(&f("vertical_fov_deg"), self.vertical_fov_deg)?;
        if !(self.vertical_fov_deg > 0.0 && self.vertical_fov_deg < 180.0) {
            return Err(SceneError::field(
                f("vertical_fov_deg"),
                "must be in (0, 180) degrees",
            ));
        }
        in_range(&f("width"), self.width, 1, MAX_RESOLUTION_PX)?;
        in_range(&f("height"), self.height, 1, MAX_RESOLUTION_PX)?;
        Ok(())
    }
}

impl Sun {
    /// This sun of a date and a place at another `time` (RFC 3339) at the same place, with its
    /// direction derived again; the error (as for `[sun]`) names the time when it is malformed
    /// or the sun is below the horizon then. A sun without a place has no other time.
    pub(crate) fn at_time(&self, time: &str) -> Result<Sun, String> {
        if self.place.is_none() {
            return Err(
                "the sun has no place (latitude_deg, longitude_deg) to move in time".into(),
            );
        }
        let mut toml = SunToml::from(self.clone());
        toml.time = Some(time.to_string());
        Sun::try_from(toml)
    }
}

fn finite(field: &str, v: f32) -> Result<(), SceneError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(SceneError::field(
            field,
            format!("must be a finite number, got {v}"),
        ))
    }
}

fn finite3(field: &str, v: [f32; 3]) -> Result<(), SceneError> {
    v.iter().try_for_each(|&x| finite(field, x))
}

fn positive(field: &str, v: f32) -> Result<(), SceneError> {
    finite(field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(SceneError::field(
            field,
            format!("must be greater than 0, got {v}"),
        ))
    }
}

fn non_negative3(field: &str, v: [f32; 3]) -> Result<(), SceneError> {
    finite3(field, v)?;
    if v.iter().all(|&x| x >= 0.0) {
        Ok(())
    } else {
        Err(SceneError::field(
            field,
            format!("every channel must be at least 0, got {v:?}"),
        ))
    }
}

fn in_range(field: &str, v: u32, lo: u32, hi: u32) -> Result<(), SceneError> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(SceneError::field(
            field,
            format!("{v} is outside the allowed range {lo}..={hi}"),
        ))
    }
}

fn line_of_offset(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

/// Finds the line of a field path such as `instances[3].scale` or `camera.width` in TOML text,
/// using the parser's spans. Returns `None` when the field is absent (it took its default).
fn locate_field(text: &str, field: &str) -> Option<usize> {
    use toml::de::{DeTable, DeValue};
    let root = DeTable::parse(text).ok()?;
    let mut table: &DeTable<'_> = root.get_ref();
    let mut span = root.span();
    for part in field.split('.') {
        let (key, index) = match part.split_once('[') {
            Some((k, rest)) => (k, rest.trim_end_matches(']').parse::<usize>().ok()),
            None => (part, None),
        };
        let (_, entry) = table.iter().find(|(k, _)| k.get_ref().as_ref() == key)?;
        span = entry.span();
        let mut value = entry.get_ref();
        if let (Some(i), DeValue::Array(items)) = (index, value) {
            let item = items.get(i)?;
            span = item.span();
            value = item.get_ref();
        }
        match value {
            DeValue::Table(t) => table = t,
            _ => break,
        }
    }
    Some(line_of_offset(text, span.start))
}

#[cfg(test)]
mod sun_tests {
    use super::*;

    fn scene_with_sun(sun: &str) -> Result<Scene, SceneError> {
        Scene::from_toml_str(&format!(
            "[[species]]\nname = \"m\"\nprocedural = {{ preset = \"red_maple\" }}\n\n\
             [camera]\nposition = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n\n[sun]\n{sun}\n"
        ))
    }

    #[test]
    fn a_sun_of_a_date_and_a_place_derives_elevation_and_scene_azimuth() {
        // The NREL SPA example (Reda and Andreas 2004): zenith 50.11162°, compass azimuth
        // 194.34024°, i.e. elevation 39.88838° and scene azimuth 90° − 194.34024° + 360°.
        let s = scene_with_sun(
            "time = \"2003-10-17T12:30:30-07:00\"\nlatitude_deg = 39.742476\nlongitude_deg = -105.1786",
        )
        .expect("valid sun");
        assert!((s.sun.elevation_deg - 39.88838).abs() < 0.01, "{:?}", s.sun);
        assert!((s.sun.azimuth_deg - 255.65976).abs() < 0.01, "{:?}", s.sun);
        let place = s.sun.place.as_ref().expect("place kept");
        assert_eq!(place.time, "2003-10-17T12:30:30-07:00");
        assert!((place.azimuth_from_north_deg - 194.34024).abs() < 0.01);
        let line = s.sun.describe();
        assert!(
            line.contains("elevation 39.8") && line.contains("2003-10-17T12:30:30-07:00"),
            "{line}"
        );
        // Written back, the scene keeps its time and place and reads back the same.
        let text = s.to_toml_string();
        assert!(
            text.contains("time = \"2003-10-17T12:30:30-07:00\""),
            "{text}"
        );
        assert!(!text.contains("elevation_deg"), "{text}");
        assert_eq!(Scene::from_toml_str(&text).expect("round trip"), s);
    }

    #[test]
    fn giving_both_direction_forms_is_an_error_naming_the_keys() {
        let e = scene_with_sun(
            "elevation_deg = 30.0\ntime = \"2026-06-21T15:00:00+02:00\"\nlatitude_deg = 48.1\nlongitude_deg = 11.6",
        )
        .expect_err("both forms");
        let message = e.to_string();
        for key in [
            "elevation_deg",
            "time",
            "latitude_deg",
            "longitude_deg",
            "not both",
        ] {
            assert!(message.contains(key), "{message}");
        }
        assert!(e.line.is_some(), "{e:?}");
    }

    #[test]
    fn an_incomplete_place_names_the_missing_keys() {
        let e = scene_with_sun("time = \"2026-06-21T15:00:00+02:00\"\nlatitude_deg = 48.1")
            .expect_err("no longitude");
        assert!(e.to_string().contains("missing longitude_deg"), "{e}");
        let e = scene_with_sun(
            "time = \"2026-06-21T15:00:00+02:00\"\nlatitude_deg = 91.0\nlongitude_deg = 0.0",
        )
        .expect_err("bad latitude");
        assert!(e.to_string().contains("sun.latitude_deg: 91"), "{e}");
        let e = scene_with_sun(
            "time = \"2026-06-21T15:00:00+02:00\"\nlatitude_deg = 48.0\nlongitude_deg = 200.0",
        )
        .expect_err("bad longitude");
        assert!(e.to_string().contains("sun.longitude_deg: 200"), "{e}");
    }

    #[test]
    fn a_malformed_time_is_an_error_naming_the_key_and_the_problem() {
        let e = scene_with_sun(
            "time = \"2026-06-21T15:00:00\"\nlatitude_deg = 48.1\nlongitude_deg = 11.6",
        )
        .expect_err("no offset");
        let message = e.to_string();
        assert!(
            message.contains("sun.time") && message.contains("UTC offset is missing"),
            "{message}"
        );
        assert!(e.line.is_some(), "{e:?}");
    }

    #[test]
    fn a_sun_below_the_horizon_is_an_error_naming_the_time_place_and_elevation() {
        // Munich at 23:00 CEST on the solstice: the sun is about 12° below the horizon.
        let e = scene_with_sun(
            "time = \"2026-06-21T23:00:00+02:00\"\nlatitude_deg = 48.137\nlongitude_deg = 11.575",
        )
        .expect_err("night");
        let message = e.to_string();
        for part in [
            "below the horizon",
            "2026-06-21T23:00:00+02:00",
            "latitude 48.137",
            "longitude 11.575",
            "elevation -",
        ] {
            assert!(message.contains(part), "{part}: {message}");
        }
    }

    #[test]
    fn the_clear_sky_model_scales_sun_and_sky_only_when_asked() {
        let plain = scene_with_sun("elevation_deg = 10.0").expect("valid");
        assert_eq!(plain.sun_irradiance(), plain.sun.irradiance);
        assert_eq!(plain.sky_radiance(), plain.sky.radiance);
        assert!(!plain.to_toml_string().contains("clear_sky"));
        let clear = scene_with_sun("elevation_deg = 10.0\nclear_sky = true").expect("valid");
        let scale = crate::clear_sky::ClearSkyScale::at_elevation(10.0);
        for c in 0..3 {
            assert_eq!(
                clear.sun_irradiance()[c],
                clear.sun.irradiance[c] * scale.sun[c]
            );
            assert_eq!(
                clear.sky_radiance()[c],
                clear.sky.radiance[c] * scale.sky[c]
            );
        }
        assert!(clear.sun_irradiance()[2] < clear.sun.irradiance[2] * 0.5);
        assert!(clear.sun.describe().contains("clear-sky model on"));
        let text = clear.to_toml_string();
        assert!(text.contains("clear_sky = true"), "{text}");
        assert_eq!(Scene::from_toml_str(&text).expect("round trip"), clear);
    }

    #[test]
    fn scenes_without_the_new_keys_serialise_as_before() {
        let s = scene_with_sun("elevation_deg = 40.0").expect("valid");
        let text = s.to_toml_string();
        assert!(
            text.contains(
                "[sun]\nelevation_deg = 40.0\nazimuth_deg = 135.0\nirradiance = [3.0, 2.85, 2.6]\n"
            ),
            "{text}"
        );
    }
}

#[cfg(test)]
mod species_source_tests {
    use super::*;

    fn scene_with_species(source: &str) -> Result<Scene, SceneError> {
        Scene::from_toml_str(&format!(
            "[[species]]\nname = \"oak\"\n{source}\n\n[[instances]]\nspecies = \"oak\"\n\
             position = [0.0, 0.0, 0.0]\n\n\
             [camera]\nposition = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n"
        ))
    }

    #[test]
    fn a_gltf_species_round_trips_through_toml_and_resolves_against_the_scene_folder() {
        let scene = scene_with_species("gltf = \"models/oak.glb\"").expect("valid scene");
        assert_eq!(scene.species[0].gltf, Some(PathBuf::from("models/oak.glb")));
        assert_eq!(
            scene.species[0].file(),
            Some(&PathBuf::from("models/oak.glb"))
        );
        let again = Scene::from_toml_str(&scene.to_toml_string()).expect("reads back");
        assert_eq!(again.species, scene.species);
        let dir = std::env::temp_dir().join(format!("sylva-scene-gltf-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("forest.toml");
        std::fs::write(&path, scene.to_toml_string()).expect("write scene");
        let loaded = Scene::load(&path).expect("loads");
        assert_eq!(loaded.species[0].gltf, Some(dir.join("models/oak.glb")));
        std::fs::remove_dir_all(&dir).expect("clean up");
    }

    #[test]
    fn a_species_needs_exactly_one_of_procedural_mesh_and_gltf() {
        let e = scene_with_species("mesh = \"oak.obj\"\ngltf = \"oak.glb\"").expect_err("two");
        let text = e.to_string();
        assert!(text.contains("species[0].gltf"), "{text}");
        assert!(text.contains("not `mesh` and `gltf`"), "{text}");
        let e = scene_with_species("").expect_err("none");
        assert!(
            e.to_string()
                .contains("give one of `procedural`, `mesh` or `gltf`"),
            "{e}"
        );
    }
}
