//! Tests of the species solve, its key, its blob and its lookups.

use super::*;
use crate::lb::material::{LeafOptics, SpeciesMaterial};
use crate::lb::settings::LightingSettings;
use crate::lb::solver::{ChannelOptics, Dims, Medium, SolveReport, SolverConfig, Sources};
use crate::lb::sun;
use crate::mesh::{Mesh, Surface};
use crate::species::SpeciesModel;
use crate::texture::Texture;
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

/// Leaf colour of the toy species, sRGB: linear (0.054, 0.114, 0.042), close to the stand-in
/// reflectance of lb-model §7, so that with the scene's T/R the texture-derived leaf optics are
/// close to the stand-in's.
const TOY_LEAF_SRGB: [u8; 3] = [66, 95, 58];
/// Bark colour of the toy species, sRGB: linear (0.147, 0.102, 0.061).
const TOY_BARK_SRGB: [u8; 3] = [107, 90, 70];

/// The toy tree with plain, opaque textures (its UVs are all 0, so a cut-out texture would hide
/// every leaf).
pub(crate) fn toy_species() -> SpeciesModel {
    species_of(toy_tree())
}

/// `mesh` with the toy species' plain textures.
fn species_of(mesh: Mesh) -> SpeciesModel {
    let [r, g, b] = TOY_LEAF_SRGB;
    let [br, bg, bb] = TOY_BARK_SRGB;
    SpeciesModel {
        name: "toy".into(),
        mesh,
        bark_texture: Texture::solid([br, bg, bb, 255]),
        leaf_texture: Texture::solid([r, g, b, 255]),
        leaf_t_over_r: None,
    }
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
        LbSpeciesLight::solve(&toy_species(), &settings(), &lights(az), &mut |_| {
            calls += 1
        })
        .expect("solves");
    assert_eq!(calls, stats.solves.len() + 1);
    for s in &stats.solves {
        assert!(s.report.converged, "{s:?}");
    }
    light
}

#[test]
fn species_light_is_darker_inside_the_crown_than_above_it() {
    let light = solved(135.0);
    let frame = *light.frame();
    let top = frame.node_position_m(10, 10, 19);
    let inside = Vec3::new(0.0, 0.0, 2.2);
    let (a, b) = (light.sample(top, 0.0), light.sample(inside, 0.0));
    for c in 0..3 {
        assert!(a[c].is_finite() && b[c].is_finite() && b[c] >= 0.0);
        assert!(b[c] < a[c], "channel {c}: inside {} vs top {}", b[c], a[c]);
    }
}

#[test]
fn instance_rotation_equals_relighting_with_the_sun_azimuth_turned_back() {
    // The relighting API and the instance rotation agree: an instance rotated by θ sees the sun
    // of azimuth α as an unrotated one relit with α − θ (the same solve; whether that is the
    // right light for a turned tree is checked against solves of turned meshes below).
    let light = solved(135.0);
    let inside = Vec3::new(0.0, 0.0, 2.2);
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
    let (species, s, l) = (toy_species(), settings(), lights(135.0));
    let recording = Recording(Default::default());
    let (light, stats) =
        LbSpeciesLight::solve_with_solver(&species, &s, &l, &mut |_| {}, &recording)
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
    let err = LbSpeciesLight::solve_with_solver(&species, &s, &l, &mut |_| {}, &Failing)
        .expect_err("a failing channel solver fails the species solve");
    assert_eq!(err.to_string(), "test device channel solve: lost");
}

#[test]
fn key_follows_geometry_optics_and_elevation_but_not_azimuth() {
    let species = toy_species();
    let s = settings();
    let k = species_key(&species, &s, &lights(10.0));
    assert_eq!(k, species_key(&species, &s, &lights(200.0)));
    let s2 = LightingSettings {
        leaf_reflectance: [0.06, 0.114, 0.042],
        ..s.clone()
    };
    assert_ne!(k, species_key(&species, &s2, &lights(10.0)));
    let scene_optics = LightingSettings {
        leaf_optics: LeafOptics::Scene,
        ..s.clone()
    };
    assert_ne!(k, species_key(&species, &scene_optics, &lights(10.0)));
    let mut high = lights(10.0);
    high.direction_to_sun = [0.0, 0.1, 0.995];
    assert_ne!(k, species_key(&species, &s, &high));
    let mut moved = species.clone();
    moved.mesh.positions[3].x += 0.01;
    assert_ne!(k, species_key(&moved, &s, &lights(10.0)));
    assert_eq!(k.to_string().len(), 64);
}

#[test]
fn key_changes_with_the_leaf_texture_the_bark_texture_and_the_uvs() {
    // The textures decide the medium's optics and the leaves' alpha coverage (lb-model §5.1), so
    // a species whose textures or texture coordinates change needs a new solve.
    let species = toy_species();
    let (s, l) = (settings(), lights(10.0));
    let k = species_key(&species, &s, &l);
    let mut one_texel = species.clone();
    one_texel.leaf_texture.texels[0][1] ^= 1;
    assert_ne!(k, species_key(&one_texel, &s, &l), "leaf colour");
    let mut cut_out = species.clone();
    cut_out.leaf_texture.texels[0][3] = 0;
    assert_ne!(k, species_key(&cut_out, &s, &l), "leaf alpha");
    let mut resized = species.clone();
    resized.leaf_texture = Texture {
        width: 2,
        height: 1,
        texels: vec![species.leaf_texture.texels[0]; 2],
    };
    assert_ne!(k, species_key(&resized, &s, &l), "leaf texture size");
    let mut bark = species.clone();
    bark.bark_texture.texels[0][0] ^= 1;
    assert_ne!(k, species_key(&bark, &s, &l), "bark colour");
    let mut uvs = species.clone();
    uvs.mesh.uvs[40].x += 0.25;
    assert_ne!(k, species_key(&uvs, &s, &l), "texture coordinates");
    let mut own = species.clone();
    own.leaf_t_over_r = Some([0.5, 0.6, 0.7]);
    let own_key = species_key(&own, &s, &l);
    assert_ne!(k, own_key, "the species' own leaf T/R");
    own.leaf_t_over_r = Some([0.5, 0.6, 0.75]);
    assert_ne!(own_key, species_key(&own, &s, &l), "another own leaf T/R");
    // The same textures in a fresh model give the same key.
    assert_eq!(k, species_key(&toy_species(), &s, &l));
}

#[test]
fn species_solve_hands_the_solver_the_texture_optics_and_the_cut_out_leaf_area() {
    // What reaches the channel solver (the CPU reference here, the GPU solver in the worker) is
    // the texture-derived optics of `SpeciesMaterial::optics`, and the medium of the cut-out
    // leaves: a leaf texture with holes (the same colour) puts less leaf density on the lattice.
    struct Capture(std::cell::RefCell<Vec<(ChannelOptics, f64)>>);
    impl ChannelSolver for Capture {
        fn solve_channel(
            &self,
            medium: &Medium,
            optics: &ChannelOptics,
            sources: &Sources,
            config: &SolverConfig,
            subtract_uncollided: bool,
        ) -> Result<(Vec<f64>, SolveReport), LbError> {
            let green: f64 = medium.green.iter().map(|&g| f64::from(g)).sum();
            self.0.borrow_mut().push((*optics, green));
            CpuChannelSolver.solve_channel(medium, optics, sources, config, subtract_uncollided)
        }
    }
    let (s, l) = (settings(), lights(135.0));
    let mut species = toy_species();
    // Leaf texture coordinates spanning the texture, and a leaf texture whose left half is a hole.
    for (i, uv) in species.mesh.uvs.iter_mut().enumerate() {
        *uv = [Vec2::ZERO, Vec2::X, Vec2::ONE, Vec2::Y][i % 4];
    }
    let [r, g, b] = TOY_LEAF_SRGB;
    let holed = Texture {
        width: 2,
        height: 1,
        texels: vec![[r, g, b, 0], [r, g, b, 255]],
    };
    let mut cut = species.clone();
    cut.leaf_texture = holed;
    let mut green_sums = Vec::new();
    for model in [&species, &cut] {
        let capture = Capture(Default::default());
        LbSpeciesLight::solve_with_solver(model, &s, &l, &mut |_| {}, &capture).expect("solves");
        let calls = capture.0.into_inner();
        let want = SpeciesMaterial::of(model)
            .optics(&s)
            .expect("valid optics")
            .channels;
        for (k, (optics, _)) in calls.iter().enumerate() {
            assert_eq!(*optics, want[k % 3], "solve {k}");
        }
        green_sums.push(calls[0].1);
    }
    // Same opaque colour, so the same optics; half the leaf area.
    assert_eq!(
        SpeciesMaterial::of(&species).optics(&s).expect("valid"),
        SpeciesMaterial::of(&cut).optics(&s).expect("valid")
    );
    assert!(
        green_sums[1] < 0.7 * green_sums[0],
        "cut-out leaves: Σ d_green {} vs whole cards {}",
        green_sums[1],
        green_sums[0]
    );
    // And the leaf optics follow the texture colour: a brighter leaf scatters more.
    let mut bright = species.clone();
    bright.leaf_texture = Texture::solid([r + 40, g + 40, b + 40, 255]);
    let (dim, lit) = (
        SpeciesMaterial::of(&species).optics(&s).expect("valid"),
        SpeciesMaterial::of(&bright).optics(&s).expect("valid"),
    );
    for c in 0..3 {
        assert!(lit.channels[c].green.sigma_s > dim.channels[c].green.sigma_s);
    }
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
    let optics = SpeciesMaterial::of(&toy_species())
        .optics(&settings())
        .expect("valid optics")
        .channels;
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
    // σ_s = 0 for leaves (black leaf texture, so R = T = 0, k = 1) and bark (black bark
    // texture), sink mode, a black ground: nothing scatters, so the sun basis holds no light once
    // the uncollided beam is subtracted, in every channel, at every node, for both sun forms.
    let mut l = lights(135.0);
    l.ground_albedo = [0.0; 3];
    l.sky_radiance = [0.0; 3];
    let black = LightingSettings {
        absorptance_scale: 1.0,
        bark_albedo: None,
        ..settings()
    };
    let mut black_tree = toy_species();
    black_tree.leaf_texture = Texture::solid([0, 0, 0, 255]);
    black_tree.bark_texture = Texture::solid([0, 0, 0, 255]);
    for form in [SunForm::Nearest, SunForm::Split] {
        let s = LightingSettings {
            sun_form: form,
            ..black.clone()
        };
        let (light, stats) =
            LbSpeciesLight::solve(&black_tree, &s, &l, &mut |_| {}).expect("solves");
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
        LbSpeciesLight::solve(&toy_species(), &settings(), &l, &mut |_| {}).expect("solves");
    let most = light
        .fields()
        .1
        .iter()
        .map(|b| field_max(&b.field))
        .fold(0f32, f32::max);
    assert!(most > 1e-3, "scattering crown: φ up to {most}");
}

/// The mesh turned by `theta_rad` about the z axis (vertices and normals); a quarter turn is
/// done exactly, (x, y) → (−y, x), so that the rotated lattice frame is the rotated frame.
fn rotated_about_z(mesh: &Mesh, theta_rad: f32) -> Mesh {
    let quarter = (theta_rad - std::f32::consts::FRAC_PI_2).abs() < 1e-7;
    let (s, c) = theta_rad.sin_cos();
    let turn = |v: Vec3| {
        if quarter {
            Vec3::new(-v.y, v.x, v.z)
        } else {
            Vec3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z)
        }
    };
    let mut out = mesh.clone();
    out.positions.iter_mut().for_each(|p| *p = turn(*p));
    out.normals.iter_mut().for_each(|n| *n = turn(*n));
    out
}

/// World points in and around the toy crown and trunk: a 7 × 7 × 6 grid.
fn crown_points() -> Vec<Vec3> {
    let mut out = Vec::new();
    for i in 0..7 {
        for j in 0..7 {
            for k in 0..6 {
                out.push(Vec3::new(
                    -0.9 + 0.3 * i as f32,
                    -0.9 + 0.3 * j as f32,
                    0.4 + 0.5 * k as f32,
                ));
            }
        }
    }
    out
}

/// World position → the species frame of an instance turned by `theta_rad` about z (the inverse
/// turn); a quarter turn exactly, (x, y) → (y, −x).
fn world_to_instance(p: Vec3, theta_rad: f32) -> Vec3 {
    if (theta_rad - std::f32::consts::FRAC_PI_2).abs() < 1e-7 {
        return Vec3::new(p.y, -p.x, p.z);
    }
    let (s, c) = (-theta_rad).sin_cos();
    Vec3::new(c * p.x - s * p.y, s * p.x + c * p.y, p.z)
}

#[test]
fn quarter_turned_instance_matches_a_solve_of_the_quarter_turned_mesh() {
    // A quarter turn about z maps the D3Q19 lattice onto itself, and the turned mesh (exact
    // coordinate swaps) voxelises into the same densities permuted: the solve of the turned mesh
    // is the turned solve. So an instance of the original turned by 90° must see, at every world
    // point, what the turned mesh sees unturned, up to the f32 summation order of the solver
    // (measured ≤ 3e-7 relative; bound 1e-5). Sun azimuth 100° keeps the nearest direction away
    // from ties in both frames. The fields are stored in f32 so that f16 rounding does not enter.
    let tree = toy_species();
    let theta = std::f32::consts::FRAC_PI_2;
    let turned = species_of(rotated_about_z(&tree.mesh, theta));
    let l = lights(100.0);
    for form in [SunForm::Nearest, SunForm::Split] {
        let s = LightingSettings {
            sun_form: form,
            precision: crate::lb::field::Precision::F32,
            ..settings()
        };
        let (a, _) = LbSpeciesLight::solve(&tree, &s, &l, &mut |_| {}).expect("solves");
        let (b, _) = LbSpeciesLight::solve(&turned, &s, &l, &mut |_| {}).expect("solves");
        let (mut worst, mut wrong_way) = (0f32, 0f32);
        let rel = |x: f32, y: f32| (x - y).abs() / x.abs().max(y.abs()).max(1e-3);
        for p in crown_points() {
            let local = world_to_instance(p, theta);
            let (x, y) = (a.sample(local, theta), b.sample(p, 0.0));
            let w = a.sample(local, -theta);
            for c in 0..3 {
                assert!(
                    rel(x[c], y[c]) <= 1e-5,
                    "{form:?} at world {p}, channel {c}: turned instance {} vs turned mesh {}",
                    x[c],
                    y[c]
                );
                worst = worst.max(rel(x[c], y[c]));
                wrong_way = wrong_way.max(rel(w[c], y[c]));
            }
        }
        // Turning the sun the wrong way is caught by far (measured ≥ 0.29).
        assert!(
            wrong_way > 1e-2,
            "{form:?}: a wrong turning direction differs by only {wrong_way} (worst {worst})"
        );
    }
}

#[test]
fn thirty_degree_turned_instance_matches_a_solve_of_the_turned_mesh_per_sector() {
    // 30° is not a lattice symmetry: the turned mesh voxelises into other sites (λ ≈ 0.17 m here)
    // and the split sun form interpolates the sun between basis directions in each frame, so
    // point values differ by up to ~20 %. Compared instead: the mean scattered sun light (no sky,
    // which does not depend on azimuth) over eight 45° sectors of the crown around the trunk, at
    // a low sun (elevation 20°) where the sunlit side is clearly brighter. Measured agreement
    // 2.5 %; bound 5 %. Turning the sun the wrong way misses by about 10 %, which the bound
    // catches. (The nearest form snaps the sun to a lattice direction of each frame, up to 22.5°
    // of azimuth apart, and is not expected to match at such an angle.)
    let tree = toy_species();
    let theta = 30f32.to_radians();
    let (el, az) = (20f32.to_radians(), 100f32.to_radians());
    let l = SceneLights {
        direction_to_sun: [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()],
        sun_irradiance: [3.0, 2.85, 2.6],
        sky_radiance: [0.0; 3],
        ground_albedo: [0.16, 0.13, 0.08],
    };
    let s = LightingSettings {
        sun_form: SunForm::Split,
        precision: crate::lb::field::Precision::F32,
        ..settings()
    };
    let (a, _) = LbSpeciesLight::solve(&tree, &s, &l, &mut |_| {}).expect("solves");
    let (b, _) = LbSpeciesLight::solve(
        &species_of(rotated_about_z(&tree.mesh, theta)),
        &s,
        &l,
        &mut |_| {},
    )
    .expect("solves");
    // Per sector and channel: (turned instance, turned mesh, instance turned the wrong way).
    let mut sums = [[[0f64; 3]; 3]; 8];
    for i in 0..25 {
        for j in 0..25 {
            for k in 0..6 {
                let p = Vec3::new(
                    -1.2 + 0.1 * i as f32,
                    -1.2 + 0.1 * j as f32,
                    1.6 + 0.25 * k as f32,
                );
                let r = p.x.hypot(p.y);
                if !(0.3..=1.1).contains(&r) {
                    continue;
                }
                let azimuth = p.y.atan2(p.x).rem_euclid(std::f32::consts::TAU);
                let sector = ((azimuth / std::f32::consts::FRAC_PI_4) as usize).min(7);
                let local = world_to_instance(p, theta);
                let values = [
                    a.sample(local, theta),
                    b.sample(p, 0.0),
                    a.sample(local, -theta),
                ];
                for (sum, v) in sums[sector].iter_mut().zip(values) {
                    for c in 0..3 {
                        sum[c] += f64::from(v[c]);
                    }
                }
            }
        }
    }
    let mut wrong_way = 0f64;
    for (k, [turned_instance, turned_mesh, wrong]) in sums.iter().enumerate() {
        for c in 0..3 {
            assert!(
                turned_mesh[c] > 0.0,
                "sector {k} channel {c} holds no light"
            );
            let ratio = turned_instance[c] / turned_mesh[c];
            assert!(
                (ratio - 1.0).abs() <= 0.05,
                "sector {k} ({}°–{}°) channel {c}: turned instance / turned mesh = {ratio}",
                45 * k,
                45 * (k + 1)
            );
            wrong_way = wrong_way.max((wrong[c] / turned_mesh[c] - 1.0).abs());
        }
    }
    assert!(
        wrong_way > 0.05,
        "a wrong turning direction differs by only {wrong_way} per sector"
    );
}

#[test]
fn a_species_solve_that_reaches_its_step_cap_is_an_error_that_says_so() {
    // The reemit form converges diffusively (no transport-sweep warm start shortcuts it):
    // twenty steps are far from steady state.
    let capped = LightingSettings {
        max_steps: Some(20),
        absorption: crate::lb::optics::AbsorptionMode::Reemit,
        ..settings()
    };
    let err = LbSpeciesLight::solve(&toy_species(), &capped, &lights(135.0), &mut |_| {})
        .expect_err("twenty steps cannot reach steady state");
    match &err {
        LbError::NotConverged {
            relative_change,
            tolerance,
            ..
        } => assert!(relative_change > tolerance, "{err:?}"),
        other => panic!("expected NotConverged, got {other:?}"),
    }
    let message = err.to_string();
    assert!(
        message.contains("did not converge") && message.contains("lighting.max_steps"),
        "{message}"
    );
}

#[test]
fn a_reemit_species_solve_converges_within_its_default_step_budget() {
    let reemit = LightingSettings {
        lattice_size: 16,
        absorption: crate::lb::optics::AbsorptionMode::Reemit,
        ..LightingSettings::default()
    };
    assert!(reemit.max_steps.is_none());
    assert!(
        reemit.step_budget() > crate::lb::settings::SINK_STEP_BUDGET,
        "reemit gets a larger budget than sink"
    );
    let (_, stats) = LbSpeciesLight::solve(&toy_species(), &reemit, &lights(135.0), &mut |_| {})
        .expect("a reemit solve converges within its default budget");
    let most = stats
        .solves
        .iter()
        .map(|s| s.report.steps)
        .max()
        .unwrap_or(0);
    assert!(
        stats.solves.iter().all(|s| s.report.converged),
        "{:?}",
        stats.solves
    );
    assert!(
        most <= reemit.step_budget(),
        "{most} steps within the budget of {}",
        reemit.step_budget()
    );
}
