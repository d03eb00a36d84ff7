//! Lighting of one species: voxelise its mesh, solve the lattice for the sky and for a linear
//! basis of sun directions, and answer the renderer's lookups for any instance rotation; plus the
//! key digest that names a solution and its versioned binary blob.
//!
//! Instance rotation (LB-SPEC §4.7, §9 #17): the model is linear in the inflow, so the species is
//! solved once for the uniform sky (with the ground) at unit radiance, and once per lattice
//! direction k that the sun can occupy at the scene's sun elevation, for a unit beam flux along
//! k. An instance rotated by θ about z sees the sun travelling along d_local = R_z(−θ) d_world;
//! its field is
//!
//! ```text
//! φ(p) = L_sky ⊙ φ_sky(p) + E_sun ⊙ Σ_k a_k(d_local) φ_k(p)
//! ```
//!
//! with a_k the beam fluxes of the configured sun form (one-hot for `nearest`, the facet split
//! for `split`). The basis covers every azimuth, so any rotation (and any sun azimuth, sun
//! irradiance or sky radiance) is served without a new solve; only the sun elevation and the
//! ground albedo change the key. Direct sun is not counted twice: each basis field has its
//! uncollided beam (a σ_s = 0 march along k) subtracted, so φ holds sky, ground and scattered sun
//! light, and the renderer adds the direct sun with shadow rays (LB-SPEC §6).
//!
//! Each solve runs on the [`ActiveBox`], the sites holding density plus one empty layer: the
//! rest of the cube only streams light and has no surfaces to light.
//!
//! The per-channel solves are pluggable ([`ChannelSolver`]): [`LbSpeciesLight::solve`] uses the
//! CPU reference ([`CpuChannelSolver`], `Solver::<f32>`); [`LbSpeciesLight::solve_with_solver`]
//! takes any other, e.g. the worker's GPU solver.

use std::time::Instant;

use glam::Vec3;
use sha2::{Digest, Sha256};

use super::boundary::{self, SkyMode};
use super::field::{LbField, Precision};
use super::lattice::{self, Q};
use super::settings::LightingSettings;
use super::solver::{
    ChannelOptics, Dims, Medium, SolveReport, Solver, SolverConfig, SolverError, Sources,
};
use super::sun::{self, SunForm};
use super::voxel::{self, LatticeFrame, VoxelError};
use crate::mesh::Mesh;

/// Version of the solver and of its output; part of every key. `/2`: sink-mode solves start from
/// transport sweeps and so stop closer to the steady state than the stepped warm start of `/1`.
pub const SOLVER_VERSION: &str = "sylva-lb-cpu/2";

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
            sun_irradiance: scene.sun.irradiance,
            sky_radiance: scene.sky.radiance,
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
/// triangles, surface kinds), the lighting settings (optics, lattice size, modes, tolerances),
/// the ground albedo and the sun basis directions (which the sun elevation decides).
pub fn species_key(mesh: &Mesh, settings: &LightingSettings, lights: &SceneLights) -> LbKey {
    let basis = basis_directions(settings.sun_form, lights.travel()[2]);
    let mut h = Sha256::new();
    h.update(SOLVER_VERSION.as_bytes());
    h.update((mesh.positions.len() as u64).to_le_bytes());
    for p in &mesh.positions {
        for v in p.to_array() {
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
    h.update(serde_json::to_vec(settings).expect("lighting settings serialise to JSON"));
    for v in lights.ground_albedo {
        h.update(v.to_le_bytes());
    }
    h.update(basis.iter().map(|&m| m as u8).collect::<Vec<u8>>());
    LbKey(h.finalize().into())
}

/// Errors of a species solve.
#[derive(Debug, thiserror::Error)]
pub enum LbError {
    /// The mesh could not be voxelised.
    #[error(transparent)]
    Voxel(#[from] VoxelError),
    /// The solver rejected its inputs.
    #[error(transparent)]
    Solver(#[from] SolverError),
    /// A [`ChannelSolver`] other than the CPU reference failed.
    #[error("{solver} channel solve: {message}")]
    Channel {
        /// Which solver, e.g. the GPU adapter's name.
        solver: String,
        /// What failed.
        message: String,
    },
    /// Invalid lighting settings.
    #[error("lighting.{field}: {message}")]
    Settings {
        /// The field.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A solve returned the lighting of another species or other settings.
    #[error("the solve returned lighting with key {actual}, expected {expected}")]
    KeyMismatch {
        /// The key of the requested mesh and settings.
        expected: String,
        /// The key of what came back.
        actual: String,
    },
}

/// Solves one colour channel of one source to steady state: what a species solve runs
/// 3 × (1 + basis) times. Implementations must step the same model as [`Solver`] (LB-SPEC §2,
/// §4) and return φ = Σ_{m≥1} |e_m| f_m per site ([`Dims::index`] order).
pub trait ChannelSolver {
    /// φ and the solve's report for `medium` lit by `sources`. With `subtract_uncollided` the
    /// uncollided fluence of the boundary inflow ([`Solver::uncollided_fluence`]) is subtracted
    /// and the result clamped at 0 (the sun basis: the renderer adds the direct beam itself).
    fn solve_channel(
        &self,
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
        subtract_uncollided: bool,
    ) -> Result<(Vec<f64>, SolveReport), LbError>;
}

/// The CPU reference: [`Solver`] in f32, run to steady state (relative change and energy
/// balance, LB-SPEC §4.6).
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuChannelSolver;

impl ChannelSolver for CpuChannelSolver {
    fn solve_channel(
        &self,
        medium: &Medium,
        optics: &ChannelOptics,
        sources: &Sources,
        config: &SolverConfig,
        subtract_uncollided: bool,
    ) -> Result<(Vec<f64>, SolveReport), LbError> {
        let mut solver = Solver::<f32>::new(medium, optics, sources, config)?;
        let report = solver.run();
        let mut phi = solver.phi().to_vec();
        if subtract_uncollided {
            subtract_clamped(&mut phi, &solver.uncollided_fluence());
        }
        Ok((phi, report))
    }
}

/// `phi ← max(phi − uncollided, 0)` per site.
pub fn subtract_clamped(phi: &mut [f64], uncollided: &[f64]) {
    debug_assert_eq!(phi.len(), uncollided.len());
    for (p, u) in phi.iter_mut().zip(uncollided) {
        *p = (*p - u).max(0.0);
    }
}

/// One channel solve of a species.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ChannelSolve {
    /// `sky` or `sun e<m>`.
    pub source: String,
    /// 0, 1, 2 for R, G, B.
    pub channel: usize,
    /// Steps, residuals, energy.
    pub report: SolveReport,
    /// Wall time, seconds.
    pub wall_s: f64,
}

/// Statistics of a species solve.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SpeciesSolveStats {
    /// Voxelisation time, seconds.
    pub voxelize_s: f64,
    /// Every channel solve.
    pub solves: Vec<ChannelSolve>,
    /// Total wall time, seconds.
    pub total_s: f64,
}

/// Progress of a species solve: `done` of `total` channel solves.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    /// Channel solves finished.
    pub done: usize,
    /// Channel solves in all.
    pub total: usize,
}

/// One basis field: the scattered light of a unit beam flux along lattice direction `direction`.
#[derive(Clone, Debug, PartialEq)]
pub struct SunBasisField {
    /// Lattice direction index m.
    pub direction: usize,
    /// φ per channel.
    pub field: LbField,
}

/// The solved lighting of one species.
#[derive(Clone, Debug, PartialEq)]
pub struct LbSpeciesLight {
    key: LbKey,
    frame: LatticeFrame,
    sun_form: SunForm,
    sky: LbField,
    sun_basis: Vec<SunBasisField>,
    lights: SceneLights,
}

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
    /// Voxelises and solves a species: 3 channels × (1 sky + one per sun basis direction).
    pub fn solve(
        mesh: &Mesh,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(Self, SpeciesSolveStats), LbError> {
        Self::solve_with(mesh, settings, lights, progress, true, &CpuChannelSolver)
    }

    /// [`Self::solve`] with every channel solve done by `solver` (e.g. on a GPU). The
    /// voxelisation, active box, basis, key and field assembly are the same.
    pub fn solve_with_solver(
        mesh: &Mesh,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut dyn FnMut(Progress),
        solver: &dyn ChannelSolver,
    ) -> Result<(Self, SpeciesSolveStats), LbError> {
        Self::solve_with(mesh, settings, lights, progress, true, solver)
    }

    /// Like [`Self::solve`] but without the sun basis (one RGB lattice): for benchmarks and for
    /// sky-only lighting.
    pub fn solve_sky_only(
        mesh: &Mesh,
        settings: &LightingSettings,
        lights: &SceneLights,
    ) -> Result<(Self, SpeciesSolveStats), LbError> {
        Self::solve_with(
            mesh,
            settings,
            lights,
            &mut |_| {},
            false,
            &CpuChannelSolver,
        )
    }

    fn solve_with(
        mesh: &Mesh,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut dyn FnMut(Progress),
        with_sun: bool,
        channel_solver: &dyn ChannelSolver,
    ) -> Result<(Self, SpeciesSolveStats), LbError> {
        settings.validate().map_err(|e| LbError::Settings {
            field: e.field,
            message: e.message,
        })?;
        let start = Instant::now();
        let key = if with_sun {
            species_key(mesh, settings, lights)
        } else {
            let full = species_key(mesh, settings, lights);
            LbKey(Sha256::digest([&full.0[..], b"sky-only"].concat()).into())
        };
        let vox = voxel::voxelize(mesh, &settings.voxel_settings())?;
        let mut stats = SpeciesSolveStats {
            voxelize_s: start.elapsed().as_secs_f64(),
            ..Default::default()
        };
        let optics = settings.channel_optics().map_err(SolverError::from)?;
        let basis = if with_sun {
            basis_directions(settings.sun_form, lights.travel()[2])
        } else {
            Vec::new()
        };
        let config = SolverConfig {
            mode: settings.absorption,
            extinction: settings.extinction,
            periodic: [false; 3],
            max_steps: settings.max_steps,
            tolerance: settings.tolerance,
            energy_tolerance: settings.energy_tolerance,
            check_interval: 10,
            warm_start: true,
            ..SolverConfig::default()
        };
        let total = 3 * (1 + basis.len());
        let mut done = 0;
        progress(Progress { done, total });
        let n = vox.medium.dims.sites();
        let active = ActiveBox::of(&vox.medium);
        let sub_medium = active.crop(&vox.medium);
        let mut solve_set = |inflow: [f64; Q],
                             label: String,
                             subtract_uncollided: bool|
         -> Result<LbField, LbError> {
            // Outside the active box nothing scatters: sky light there is the free-space field,
            // scattered sun light is not needed (no surfaces) and left at zero.
            let outside = if subtract_uncollided {
                0.0
            } else {
                (1..Q).map(|m| lattice::length(m) * inflow[m]).sum::<f64>()
            };
            let mut channels: [Vec<f64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
            for (c, ch) in channels.iter_mut().enumerate() {
                let t0 = Instant::now();
                let sources = Sources {
                    inflow,
                    ground_albedo: f64::from(lights.ground_albedo[c]),
                    volume: Vec::new(),
                };
                let (phi, report) = channel_solver.solve_channel(
                    &sub_medium,
                    &optics[c],
                    &sources,
                    &config,
                    subtract_uncollided,
                )?;
                let phi = active.embed(&phi, vox.medium.dims, outside);
                debug_assert_eq!(phi.len(), n);
                *ch = phi;
                stats.solves.push(ChannelSolve {
                    source: label.clone(),
                    channel: c,
                    report,
                    wall_s: t0.elapsed().as_secs_f64(),
                });
                done += 1;
                progress(Progress { done, total });
            }
            Ok(LbField::from_channels(
                vox.frame,
                [&channels[0], &channels[1], &channels[2]],
                settings.precision,
            ))
        };
        let sky = solve_set(
            boundary::sky_inflow(1.0, SkyMode::Hemisphere),
            "sky".into(),
            false,
        )?;
        let mut sun_basis = Vec::with_capacity(basis.len());
        for &m in &basis {
            let mut inflow = [0.0; Q];
            inflow[m] = 1.0 / lattice::length(m);
            let field = solve_set(inflow, format!("sun e{m}"), true)?;
            sun_basis.push(SunBasisField {
                direction: m,
                field,
            });
        }
        stats.total_s = start.elapsed().as_secs_f64();
        Ok((
            Self {
                key,
                frame: vox.frame,
                sun_form: settings.sun_form,
                sky,
                sun_basis,
                lights: *lights,
            },
            stats,
        ))
    }

    /// The key digest of this solution.
    pub fn key(&self) -> LbKey {
        self.key
    }

    /// The lattice frame in the species frame.
    pub fn frame(&self) -> &LatticeFrame {
        &self.frame
    }

    /// The sky field (unit radiance) and the sun basis fields.
    pub fn fields(&self) -> (&LbField, &[SunBasisField]) {
        (&self.sky, &self.sun_basis)
    }

    /// The lights used by [`Self::sample`].
    pub fn lights(&self) -> &SceneLights {
        &self.lights
    }

    /// Changes sun direction, irradiance and sky radiance without a new solve (relighting). The
    /// ground albedo and the sun elevation are part of the key: a change there needs a new solve
    /// for exact results (the basis is reused where it still covers the new sun).
    pub fn set_lights(&mut self, lights: SceneLights) {
        self.lights = lights;
    }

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

    /// Serialises to the versioned blob format (see [`Self::from_bytes`]).
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = BlobHeader {
            solver_version: SOLVER_VERSION.to_string(),
            key: self.key.to_string(),
            frame: self.frame,
            sun_form: self.sun_form,
            precision: self.sky.precision(),
            basis: self.sun_basis.iter().map(|b| b.direction).collect(),
            lights: self.lights,
        };
        let json = serde_json::to_vec(&header).expect("blob header serialises to JSON");
        let mut out = Vec::new();
        out.extend_from_slice(BLOB_MAGIC);
        out.extend_from_slice(&BLOB_FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        out.extend_from_slice(&self.sky.raw_bytes());
        for b in &self.sun_basis {
            out.extend_from_slice(&b.field.raw_bytes());
        }
        let digest: [u8; 32] = Sha256::digest(&out).into();
        out.extend_from_slice(&digest);
        out
    }

    /// Reads a blob: magic `SYLVA-LB`, format version (u32 LE), header length (u32 LE), JSON
    /// header, (1 + basis) fields of N³ × 3 values (f16 or f32, LE), sha256 of everything before.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, BlobError> {
        let fixed = BLOB_MAGIC.len() + 8;
        if bytes.len() < fixed + 32 {
            return Err(BlobError::Truncated {
                len: bytes.len(),
                need: fixed + 32,
            });
        }
        if &bytes[..BLOB_MAGIC.len()] != BLOB_MAGIC {
            return Err(BlobError::Magic);
        }
        let word = |at: usize| {
            u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
        };
        let version = word(BLOB_MAGIC.len());
        if version != BLOB_FORMAT_VERSION {
            return Err(BlobError::Version {
                found: version,
                supported: BLOB_FORMAT_VERSION,
            });
        }
        let (body, digest) = bytes.split_at(bytes.len() - 32);
        let actual: [u8; 32] = Sha256::digest(body).into();
        if actual != digest {
            return Err(BlobError::Checksum);
        }
        let json_len = word(BLOB_MAGIC.len() + 4) as usize;
        let json_end = fixed
            .checked_add(json_len)
            .filter(|&e| e <= body.len())
            .ok_or(BlobError::Truncated {
                len: bytes.len(),
                need: fixed + json_len + 32,
            })?;
        let header: BlobHeader = serde_json::from_slice(&body[fixed..json_end])
            .map_err(|e| BlobError::Header(e.to_string()))?;
        if header.solver_version != SOLVER_VERSION {
            return Err(BlobError::Header(format!(
                "solver version {:?}, this build reads {SOLVER_VERSION:?}",
                header.solver_version
            )));
        }
        let n = header.frame.n as usize;
        let spacing_ok = header.frame.spacing_m.is_finite() && header.frame.spacing_m > 0.0;
        if !(2..=1024).contains(&n) || !spacing_ok {
            return Err(BlobError::Header(format!(
                "implausible lattice: n = {n}, spacing {} m",
                header.frame.spacing_m
            )));
        }
        if header.basis.iter().any(|&m| m == 0 || m >= Q) {
            return Err(BlobError::Header(format!(
                "basis directions {:?} out of range",
                header.basis
            )));
        }
        let key_bytes =
            hex::decode(&header.key).map_err(|e| BlobError::Header(format!("key: {e}")))?;
        let key: [u8; 32] = key_bytes
            .try_into()
            .map_err(|_| BlobError::Header("key is not 32 bytes".into()))?;
        let value_bytes = match header.precision {
            Precision::F16 => 2,
            Precision::F32 => 4,
        };
        let field_bytes = n * n * n * 3 * value_bytes;
        let payload = &body[json_end..];
        let need = field_bytes * (1 + header.basis.len());
        if payload.len() != need {
            return Err(BlobError::Truncated {
                len: payload.len(),
                need,
            });
        }
        let read_field = |k: usize| -> LbField {
            let raw = &payload[k * field_bytes..(k + 1) * field_bytes];
            match header.precision {
                Precision::F16 => LbField::from_raw_f16(
                    header.frame,
                    raw.chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]]))
                        .collect(),
                ),
                Precision::F32 => LbField::from_raw_f32(
                    header.frame,
                    raw.chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect(),
                ),
            }
        };
        let sky = read_field(0);
        let sun_basis = header
            .basis
            .iter()
            .enumerate()
            .map(|(k, &m)| SunBasisField {
                direction: m,
                field: read_field(k + 1),
            })
            .collect();
        Ok(Self {
            key: LbKey(key),
            frame: header.frame,
            sun_form: header.sun_form,
            sky,
            sun_basis,
            lights: header.lights,
        })
    }
}

/// The box of lattice sites that holds all density, grown by one empty site on every side
/// (clamped to the lattice). The solve runs on this box only: outside it light only streams, so
/// its boundary inflow is the uniform sky and sun inflow of the whole lattice, and the ground
/// sits under the box's bottom face, which is the base of the trunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActiveBox {
    /// First site per axis.
    pub lo: [usize; 3],
    /// Sites per axis.
    pub dims: Dims,
}

impl ActiveBox {
    /// The active box of a medium (the whole lattice if it is empty).
    pub fn of(medium: &Medium) -> Self {
        let d = medium.dims;
        let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
        for z in 0..d.nz {
            for y in 0..d.ny {
                for x in 0..d.nx {
                    let i = d.index(x, y, z);
                    if medium.green[i] > 0.0 || medium.brown.get(i).is_some_and(|&b| b > 0.0) {
                        for (a, v) in [x, y, z].into_iter().enumerate() {
                            lo[a] = lo[a].min(v);
                            hi[a] = hi[a].max(v);
                        }
                    }
                }
            }
        }
        if lo[0] == usize::MAX {
            return Self {
                lo: [0; 3],
                dims: d,
            };
        }
        let n = [d.nx, d.ny, d.nz];
        let lo = [0, 1, 2].map(|a| lo[a].saturating_sub(1));
        let hi = [0, 1, 2].map(|a| (hi[a] + 1).min(n[a] - 1));
        Self {
            lo,
            dims: Dims {
                nx: hi[0] - lo[0] + 1,
                ny: hi[1] - lo[1] + 1,
                nz: hi[2] - lo[2] + 1,
            },
        }
    }

    /// The medium restricted to the box.
    pub fn crop(&self, medium: &Medium) -> Medium {
        let d = medium.dims;
        let b = self.dims;
        let mut out = Medium::empty(b);
        let has_brown = !medium.brown.is_empty();
        if has_brown {
            out.brown = vec![0.0; b.sites()];
        }
        for z in 0..b.nz {
            for y in 0..b.ny {
                for x in 0..b.nx {
                    let src = d.index(x + self.lo[0], y + self.lo[1], z + self.lo[2]);
                    let dst = b.index(x, y, z);
                    out.green[dst] = medium.green[src];
                    if has_brown {
                        out.brown[dst] = medium.brown[src];
                    }
                }
            }
        }
        out
    }

    /// A box field placed into the full lattice, `outside` elsewhere.
    pub fn embed(&self, values: &[f64], full: Dims, outside: f64) -> Vec<f64> {
        let mut out = vec![outside; full.sites()];
        let b = self.dims;
        for z in 0..b.nz {
            for y in 0..b.ny {
                let src = b.index(0, y, z);
                let dst = full.index(self.lo[0], y + self.lo[1], z + self.lo[2]);
                out[dst..dst + b.nx].copy_from_slice(&values[src..src + b.nx]);
            }
        }
        out
    }
}

const BLOB_MAGIC: &[u8; 8] = b"SYLVA-LB";
const BLOB_FORMAT_VERSION: u32 = 1;

#[derive(serde::Serialize, serde::Deserialize)]
struct BlobHeader {
    solver_version: String,
    key: String,
    frame: LatticeFrame,
    sun_form: SunForm,
    precision: Precision,
    basis: Vec<usize>,
    lights: SceneLights,
}

/// Why a blob cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    /// Shorter (or longer) than its header says.
    #[error("LB blob truncated: {len} bytes where {need} are needed")]
    Truncated {
        /// Bytes present.
        len: usize,
        /// Bytes needed.
        need: usize,
    },
    /// Not an LB blob.
    #[error("not an LB blob (bad magic)")]
    Magic,
    /// Written by another format version.
    #[error("LB blob format version {found}; this build reads version {supported}")]
    Version {
        /// Version in the blob.
        found: u32,
        /// Version this build reads.
        supported: u32,
    },
    /// Content does not match its checksum.
    #[error("LB blob is corrupt (sha256 mismatch)")]
    Checksum,
    /// The header is malformed.
    #[error("LB blob header: {0}")]
    Header(String),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Surface;
    use glam::Vec2;

    /// A small stand-in tree: a bark trunk and a cloud of leaf quads, deterministic.
    pub(crate) fn toy_tree() -> Mesh {
        let mut mesh = Mesh::default();
        let mut quad = |c: Vec3, u: Vec3, v: Vec3, s: Surface| {
            let n = u.cross(v).normalize();
            let i = [c, c + u, c + u + v, c + v].map(|p| mesh.push_vertex(p, n, Vec2::ZERO));
            mesh.push_triangle([i[0], i[1], i[2]], s);
            mesh.push_triangle([i[0], i[2], i[3]], s);
        };
        for k in 0..4 {
            let a = k as f32 * std::f32::consts::FRAC_PI_2;
            let (s, c) = a.sin_cos();
            quad(
                Vec3::new(0.1 * c, 0.1 * s, 0.0),
                Vec3::new(-0.1 * s, 0.1 * c, 0.0),
                Vec3::new(0.0, 0.0, 2.0),
                Surface::Bark,
            );
        }
        let mut h: u32 = 12345;
        let mut rnd = || {
            h = h.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (h >> 8) as f32 / (1u32 << 24) as f32
        };
        for _ in 0..600 {
            let p = Vec3::new(rnd() * 2.0 - 1.0, rnd() * 2.0 - 1.0, 1.5 + rnd() * 1.5);
            let u = Vec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5).normalize() * 0.12;
            let v = u.cross(Vec3::new(rnd(), rnd(), rnd()) - 0.5).normalize() * 0.08;
            quad(p, u, v, Surface::Leaf);
        }
        mesh
    }

    fn lights(azimuth_deg: f32) -> SceneLights {
        let (el, az) = (50f32.to_radians(), azimuth_deg.to_radians());
        SceneLights {
            direction_to_sun: [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()],
            sun_irradiance: [3.0, 2.85, 2.6],
            sky_radiance: [0.35, 0.45, 0.65],
            ground_albedo: [0.16, 0.13, 0.08],
        }
    }

    fn settings() -> LightingSettings {
        LightingSettings {
            lattice_size: 20,
            ..LightingSettings::default()
        }
    }

    fn solved(az: f32) -> LbSpeciesLight {
        let mut calls = 0;
        let (light, stats) =
            LbSpeciesLight::solve(&toy_tree(), &settings(), &lights(az), &mut |_| calls += 1)
                .expect("solves");
        assert_eq!(calls, stats.solves.len() + 1);
        for s in &stats.solves {
            assert!(s.report.converged, "{s:?}");
        }
        light
    }

    #[test]
    fn species_light_is_darker_inside_the_crown_and_rotation_matches_a_rotated_sun() {
        let light = solved(135.0);
        let frame = *light.frame();
        let top = frame.node_position_m(10, 10, 19);
        let inside = Vec3::new(0.0, 0.0, 2.2);
        let (a, b) = (light.sample(top, 0.0), light.sample(inside, 0.0));
        for c in 0..3 {
            assert!(a[c].is_finite() && b[c].is_finite() && b[c] >= 0.0);
            assert!(b[c] < a[c], "channel {c}: inside {} vs top {}", b[c], a[c]);
        }
        // An instance rotated by θ sees the sun of azimuth α as an unrotated one sees α − θ.
        let mut other = light.clone();
        other.set_lights(lights(135.0 - 70.0));
        for p in [inside, Vec3::new(0.5, -0.3, 2.0), Vec3::new(-0.8, 0.6, 1.6)] {
            let (x, y) = (light.sample(p, 70f32.to_radians()), other.sample(p, 0.0));
            for c in 0..3 {
                assert!(
                    (x[c] - y[c]).abs() <= 1e-5 * x[c].abs().max(1.0),
                    "{x:?} vs {y:?}"
                );
            }
        }
    }

    /// Forwards to the CPU reference and records the `subtract_uncollided` flag of each call.
    struct Recording(std::cell::RefCell<Vec<bool>>);

    impl ChannelSolver for Recording {
        fn solve_channel(
            &self,
            medium: &Medium,
            optics: &ChannelOptics,
            sources: &Sources,
            config: &SolverConfig,
            subtract_uncollided: bool,
        ) -> Result<(Vec<f64>, SolveReport), LbError> {
            self.0.borrow_mut().push(subtract_uncollided);
            CpuChannelSolver.solve_channel(medium, optics, sources, config, subtract_uncollided)
        }
    }

    struct Failing;

    impl ChannelSolver for Failing {
        fn solve_channel(
            &self,
            _: &Medium,
            _: &ChannelOptics,
            _: &Sources,
            _: &SolverConfig,
            _: bool,
        ) -> Result<(Vec<f64>, SolveReport), LbError> {
            Err(LbError::Channel {
                solver: "test device".into(),
                message: "lost".into(),
            })
        }
    }

    #[test]
    fn solve_with_solver_runs_every_channel_through_the_given_solver() {
        let (mesh, s, l) = (toy_tree(), settings(), lights(135.0));
        let recording = Recording(Default::default());
        let (light, stats) =
            LbSpeciesLight::solve_with_solver(&mesh, &s, &l, &mut |_| {}, &recording)
                .expect("solves");
        let calls = recording.0.into_inner();
        let basis = light.fields().1.len();
        assert!(basis > 0);
        assert_eq!(calls.len(), 3 * (1 + basis));
        assert_eq!(stats.solves.len(), calls.len());
        // The sky keeps its uncollided light; every sun basis solve subtracts it.
        assert_eq!(calls[..3], [false; 3]);
        assert!(calls[3..].iter().all(|&subtract| subtract));
        assert_eq!(light, solved(135.0));
        let err = LbSpeciesLight::solve_with_solver(&mesh, &s, &l, &mut |_| {}, &Failing)
            .expect_err("a failing channel solver fails the species solve");
        assert_eq!(err.to_string(), "test device channel solve: lost");
    }

    #[test]
    fn key_follows_geometry_optics_and_elevation_but_not_azimuth() {
        let mesh = toy_tree();
        let s = settings();
        let k = species_key(&mesh, &s, &lights(10.0));
        assert_eq!(k, species_key(&mesh, &s, &lights(200.0)));
        let s2 = LightingSettings {
            leaf_reflectance: [0.06, 0.114, 0.042],
            ..s.clone()
        };
        assert_ne!(k, species_key(&mesh, &s2, &lights(10.0)));
        let mut high = lights(10.0);
        high.direction_to_sun = [0.0, 0.1, 0.995];
        assert_ne!(k, species_key(&mesh, &s, &high));
        let mut moved = mesh.clone();
        moved.positions[3].x += 0.01;
        assert_ne!(k, species_key(&moved, &s, &lights(10.0)));
        assert_eq!(k.to_string().len(), 64);
    }

    #[test]
    fn blob_round_trips_and_rejects_corruption() {
        let light = solved(30.0);
        let bytes = light.to_bytes();
        let back = LbSpeciesLight::from_bytes(&bytes).expect("round trip");
        assert_eq!(back, light);
        let mut flipped = bytes.clone();
        let mid = flipped.len() / 2;
        flipped[mid] ^= 0x40;
        assert!(matches!(
            LbSpeciesLight::from_bytes(&flipped),
            Err(BlobError::Checksum)
        ));
        assert!(matches!(
            LbSpeciesLight::from_bytes(&bytes[..20]),
            Err(BlobError::Truncated { .. })
        ));
        assert!(matches!(
            LbSpeciesLight::from_bytes(&bytes[..bytes.len() - 1]),
            Err(BlobError::Checksum)
        ));
        let mut magic = bytes.clone();
        magic[0] = b'X';
        assert!(matches!(
            LbSpeciesLight::from_bytes(&magic),
            Err(BlobError::Magic)
        ));
        let mut version = bytes[..bytes.len() - 32].to_vec();
        version[8] = 99;
        let digest: [u8; 32] = Sha256::digest(&version).into();
        version.extend_from_slice(&digest);
        assert!(matches!(
            LbSpeciesLight::from_bytes(&version),
            Err(BlobError::Version { found: 99, .. })
        ));
    }

    #[test]
    fn active_box_crops_and_embeds_around_the_density() {
        let dims = Dims::cube(10);
        let mut m = Medium::empty(dims);
        m.green[dims.index(3, 4, 5)] = 0.5;
        m.green[dims.index(6, 4, 2)] = 0.5;
        let b = ActiveBox::of(&m);
        assert_eq!(b.lo, [2, 3, 1]);
        assert_eq!(
            b.dims,
            Dims {
                nx: 6,
                ny: 3,
                nz: 6
            }
        );
        let c = b.crop(&m);
        assert_eq!(c.green[b.dims.index(1, 1, 4)], 0.5);
        let values: Vec<f64> = (0..b.dims.sites()).map(|i| i as f64).collect();
        let full = b.embed(&values, dims, -1.0);
        assert_eq!(full[dims.index(3, 4, 5)], values[b.dims.index(1, 1, 4)]);
        assert_eq!(full[dims.index(0, 0, 0)], -1.0);
        assert_eq!(ActiveBox::of(&Medium::empty(dims)).dims, dims);
    }

    #[test]
    fn basis_covers_every_azimuth() {
        for form in [SunForm::Nearest, SunForm::Split] {
            for el in [10f64, 40.0, 50.0, 80.0] {
                let tz = -el.to_radians().sin();
                let basis = basis_directions(form, tz);
                for az in 0..360 {
                    let a = f64::from(az).to_radians();
                    let h = (1.0 - tz * tz).sqrt();
                    for (m, _) in sun::beam_fluxes(form, [h * a.cos(), h * a.sin(), tz], 1.0) {
                        assert!(
                            basis.contains(&m),
                            "{form:?} el {el} az {az}: e{m} not in {basis:?}"
                        );
                    }
                }
            }
        }
        assert_eq!(
            basis_directions(SunForm::Nearest, -(80f64.to_radians().sin())),
            vec![6]
        );
    }
}
