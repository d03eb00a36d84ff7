//! Tests of the species solve, its key, its blob and its lookups.

use super::*;
use crate::lb::settings::LightingSettings;
use crate::lb::solver::{ChannelOptics, Dims, Medium, SolveReport, SolverConfig, Sources};
use crate::lb::sun;
use crate::mesh::{Mesh, Surface};
use glam::{Vec2, Vec3};
use sha2::{Digest, Sha256};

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
        LbSpeciesLight::solve_with_solver(&mesh, &s, &l, &mut |_| {}, &recording).expect("solves");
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

/// The largest value of any channel at any node of a field.
fn field_max(field: &crate::lb::field::LbField) -> f32 {
    field.max().into_iter().fold(0f32, f32::max)
}

#[test]
fn sun_basis_solve_of_an_empty_medium_is_zero_for_every_direction() {
    // A unit beam flux along any lattice direction through vacuum is all uncollided light:
    // after the subtraction nothing may be left (the direct sun is added by the renderer).
    let dims = Dims {
        nx: 9,
        ny: 7,
        nz: 8,
    };
    let medium = Medium::empty(dims);
    let optics = settings().channel_optics().expect("valid optics");
    for extinction in [
        crate::lb::solver::Extinction::PerStep,
        crate::lb::solver::Extinction::PerDirection,
    ] {
        let config = SolverConfig {
            extinction,
            ..SolverConfig::default()
        };
        for m in 1..crate::lb::lattice::Q {
            let mut inflow = [0.0; crate::lb::lattice::Q];
            inflow[m] = 1.0 / crate::lb::lattice::length(m);
            let sources = Sources {
                inflow,
                ground_albedo: 0.0,
                volume: Vec::new(),
            };
            for (c, o) in optics.iter().enumerate() {
                let (phi, report) = CpuChannelSolver
                    .solve_channel(&medium, o, &sources, &config, true)
                    .expect("solves");
                assert!(report.converged, "e{m} channel {c}: {report:?}");
                let worst = phi.iter().copied().fold(0.0, f64::max);
                assert!(
                    worst <= 1e-6,
                    "{extinction:?} e{m} channel {c}: φ up to {worst} of a unit beam"
                );
            }
        }
    }
}

#[test]
fn sun_basis_fields_of_a_purely_absorbing_crown_are_zero() {
    // σ_s = 0 for leaves (R = T = 0, k = 1) and bark (bark absorbs like leaves), sink mode, a
    // black ground: nothing scatters, so the sun basis holds no light once the uncollided beam
    // is subtracted, in every channel, at every node, for both sun forms.
    let mut l = lights(135.0);
    l.ground_albedo = [0.0; 3];
    l.sky_radiance = [0.0; 3];
    let black = LightingSettings {
        leaf_reflectance: [0.0; 3],
        leaf_transmittance: [0.0; 3],
        absorptance_scale: 1.0,
        bark_albedo: None,
        ..settings()
    };
    for form in [SunForm::Nearest, SunForm::Split] {
        let s = LightingSettings {
            sun_form: form,
            ..black.clone()
        };
        let (light, stats) =
            LbSpeciesLight::solve(&toy_tree(), &s, &l, &mut |_| {}).expect("solves");
        assert!(stats.solves.iter().all(|s| s.report.converged));
        let (_, basis) = light.fields();
        assert!(!basis.is_empty());
        for b in basis {
            let worst = field_max(&b.field);
            assert!(
                worst <= 1e-6,
                "{form:?} e{}: φ up to {worst} of a unit beam",
                b.direction
            );
        }
        // What the renderer reads: no sky, so only the sun basis, weighted by E_sun.
        for p in [
            Vec3::new(0.0, 0.0, 2.2),
            Vec3::new(0.5, -0.3, 2.0),
            Vec3::new(0.0, 0.0, 0.5),
        ] {
            for theta in [0f32, 70f32.to_radians()] {
                let v = light.sample(p, theta);
                for c in 0..3 {
                    assert!(
                        v[c].abs() <= 1e-6 * l.sun_irradiance[c],
                        "{form:?} at {p} θ {theta}: {v:?}"
                    );
                }
            }
        }
    }
    // The same crown with the default, scattering leaves does hold scattered sun light: the
    // bound above separates the cases.
    let (light, _) =
        LbSpeciesLight::solve(&toy_tree(), &settings(), &l, &mut |_| {}).expect("solves");
    let most = light
        .fields()
        .1
        .iter()
        .map(|b| field_max(&b.field))
        .fold(0f32, f32::max);
    assert!(most > 1e-3, "scattering crown: φ up to {most}");
}
