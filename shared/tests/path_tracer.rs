//! The path-traced reference integrator (`render.integrator = "path"`, docs/path-tracer.md)
//! against closed-form answers: a Lambertian ground under a uniform sky (exact), the same ground
//! under a black card (the cosine law's view factor), a white furnace (every pixel is the sky),
//! a layer of black leaf cards (the sun's gap fraction, Beer–Lambert) and an infinite scattering
//! leaf sheet over the ground (the two-stream solution); then agreement of its `direct` AOV with
//! the `shade` integrator's on a procedural tree, tile-split determinism, and that path scenes
//! schedule no lattice-Boltzmann solve.
//!
//! Statistical tolerances: pixels are independent estimates (their random numbers hash distinct
//! pixel indices), so the standard error of a mean over `n` pixels is the sample standard
//! deviation of the pixel values over `√n`. Each check allows 5 standard errors (a false alarm
//! once in ~1.7 million for a normal mean) plus a stated bias allowance for what the closed form
//! leaves out (float rounding, finite geometry).

use std::f64::consts::PI;

use glam::{Vec2, Vec3};
use sylva_core::mesh::{Mesh, Surface};
use sylva_core::output::Framebuffer;
use sylva_core::render::{indirect_layer_name, render_tile, IndirectLight, PreparedScene};
use sylva_core::scene::{Camera, InstanceDef, Integrator, RenderSettings, Scene, SpeciesDef, Sun};
use sylva_core::species::SpeciesModel;
use sylva_core::texture::{srgb_to_linear, Texture};
use sylva_core::tile::{split_frame, Tile, TileImage};
use sylva_core::trace::{stratified_offset, CameraFrame};

/// Standard errors allowed between an estimate and its expected value.
const SIGMAS: f64 = 5.0;

/// A tiny deterministic generator for test geometry (xorshift64*), in [0, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }
}

/// Appends the quad `corner + (0..1)·edge_u + (0..1)·edge_v` with texture coordinates (0, 0) at
/// `corner`, u along `edge_u` and v along `edge_v`.
fn push_quad(mesh: &mut Mesh, corner: Vec3, edge_u: Vec3, edge_v: Vec3, surface: Surface) {
    let n = edge_u.cross(edge_v).normalize();
    let a = mesh.push_vertex(corner, n, Vec2::new(0.0, 0.0));
    let b = mesh.push_vertex(corner + edge_u, n, Vec2::new(1.0, 0.0));
    let c = mesh.push_vertex(corner + edge_u + edge_v, n, Vec2::new(1.0, 1.0));
    let d = mesh.push_vertex(corner + edge_v, n, Vec2::new(0.0, 1.0));
    mesh.push_triangle([a, b, c], surface);
    mesh.push_triangle([a, c, d], surface);
}

/// A 2 × 2 checker: texels (0, 0) and (1, 1) opaque `rgb`, the other two cut out (alpha 0), so
/// exactly half of a card with texture coordinates over [0, 1]² is solid: the part where
/// `u < ½` and `v < ½` agree.
fn checker(rgb: [u8; 3]) -> Texture {
    let solid = [rgb[0], rgb[1], rgb[2], 255];
    let hole = [0, 0, 0, 0];
    Texture {
        width: 2,
        height: 2,
        texels: vec![solid, hole, hole, solid],
    }
}

fn model(name: &str, mesh: Mesh, bark: Texture, leaf: Texture) -> SpeciesModel {
    SpeciesModel {
        name: name.into(),
        mesh,
        bark_texture: bark,
        leaf_texture: leaf,
        leaf_t_over_r: None,
    }
}

fn camera(position: [f32; 3], look_at: [f32; 3], fov_deg: f32, width: u32, height: u32) -> Camera {
    Camera {
        position,
        look_at,
        vertical_fov_deg: fov_deg,
        width,
        height,
    }
}

/// A path-traced scene of one mesh species `name` (placed once at the origin unless
/// `placed` is false), with the given camera, `spp` samples per pixel and no sun.
fn path_scene(name: &str, placed: bool, camera: Camera, spp: u32) -> Scene {
    Scene {
        species: vec![SpeciesDef {
            name: name.into(),
            procedural: None,
            mesh: Some("unused.obj".into()),
            gltf: None,
        }],
        instances: if placed {
            vec![InstanceDef {
                species: name.into(),
                position: [0.0; 3],
                rotation_deg: 0.0,
                scale: 1.0,
            }]
        } else {
            Vec::new()
        },
        sun: Sun {
            irradiance: [0.0; 3],
            ..Sun::default()
        },
        sky: Default::default(),
        ground: Default::default(),
        camera,
        render: RenderSettings {
            samples_per_pixel: spp,
            integrator: Integrator::Path,
            ..RenderSettings::default()
        },
        lighting: Default::default(),
        sequence: None,
    }
}

/// The whole frame as one tile.
fn render_whole(ps: &PreparedScene) -> TileImage {
    render_tile(
        ps,
        Tile {
            x0: 0,
            y0: 0,
            width: ps.camera.width,
            height: ps.camera.height,
        },
    )
}

/// Mean and standard error of the mean of independent values.
fn mean_and_standard_error(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

fn assert_close(got: f32, want: f64, rel: f64, what: &str) {
    let got = f64::from(got);
    assert!(
        (got - want).abs() <= rel * want.abs().max(1e-12),
        "{what}: {got} instead of {want}"
    );
}

/// The ground seen by the camera ray of sample `s` of pixel (`x`, `y`): where the ray meets
/// z = 0 (computed here in f64, independently of the tracer).
fn ground_point(scene: &Scene, frame: &CameraFrame, x: u32, y: u32, s: u32) -> (f64, f64) {
    let spp = scene.render.samples_per_pixel;
    let pixel = y * frame.width + x;
    let off = stratified_offset(scene.render.seed, pixel, s, spp);
    let ray = frame.ray(x as f32 + off.x, y as f32 + off.y);
    let (o, d) = (ray.origin.as_dvec3(), ray.dir.as_dvec3());
    assert!(d.z < 0.0, "the test camera looks down at the ground");
    let t = -o.z / d.z;
    (o.x + d.x * t, o.y + d.y * t)
}

/// Exactly `albedo · L_sky` (plus the sun's `albedo · E cos θ / π` in `direct`) on a bare
/// Lambertian ground: each path hits the ground, takes the sun by one shadow ray and bounces
/// once into the open sky. The bounce's weight BSDF · cos / pdf = (a/π)·cos / (cos/π) = a for
/// every direction, so the estimator has no variance and the only tolerance is float rounding
/// (1e-5 relative). A wrong pdf, a missing cosine or a second bounce would change the value.
#[test]
fn bare_ground_under_a_uniform_sky_is_exactly_albedo_times_sky_plus_the_sun() {
    let mut scene = path_scene(
        "unused",
        false,
        camera([0.0, 0.0, 2.0], [0.0, 10.0, 1.0], 60.0, 40, 30),
        1,
    );
    scene.ground.albedo = [0.2, 0.5, 0.8];
    scene.sky.radiance = [0.3, 0.4, 0.6];
    scene.sun = Sun {
        elevation_deg: 35.0,
        azimuth_deg: 70.0,
        irradiance: [2.0, 1.5, 1.0],
        ..Sun::default()
    };
    let card = || {
        let mut m = Mesh::default();
        push_quad(&mut m, Vec3::ZERO, Vec3::X, Vec3::Y, Surface::Bark);
        model("unused", m, Texture::solid([255; 4]), checker([255; 3]))
    };
    let ps = PreparedScene::from_models(&scene, vec![card()]).expect("prepares");
    let img = render_whole(&ps);
    let cos_sun = f64::from(scene.sun.direction_to_sun().z);
    let (mut ground, mut sky) = (0u64, 0u64);
    for i in 0..img.combined.len() {
        for c in 0..3 {
            let a = f64::from(scene.ground.albedo[c]);
            let l = f64::from(scene.sky.radiance[c]);
            let e = f64::from(scene.sun.irradiance[c]);
            if img.depth[i].is_finite() {
                assert_close(
                    img.direct[i][c],
                    a * e * cos_sun / PI,
                    1e-5,
                    "ground direct",
                );
                assert_close(img.indirect[i][c], a * l, 1e-5, "ground indirect");
                assert_close(
                    img.combined[i][c],
                    a * (l + e * cos_sun / PI),
                    1e-5,
                    "ground combined",
                );
                assert_eq!(img.ambient[i][c], 0.0, "the ground is not sky background");
            } else {
                assert_eq!(img.direct[i][c], 0.0);
                assert_eq!(img.indirect[i][c], scene.sky.radiance[c]);
                assert_eq!(img.ambient[i][c], scene.sky.radiance[c], "sky background");
            }
        }
        if img.depth[i].is_finite() {
            ground += 1;
            assert_eq!(img.normal[i], [0.0, 0.0, 1.0]);
        } else {
            sky += 1;
        }
    }
    assert!(
        ground > 200 && sky > 200,
        "{ground} ground, {sky} sky pixels"
    );
    // Ground pixels: camera ray, shadow ray, bounce ray; sky pixels: the camera ray.
    assert_eq!(img.rays_cast, 3 * ground + sky);

    // max_bounces = 0: the sun at the first hit and the sky seen directly, nothing more.
    scene.render.max_bounces = 0;
    let ps = PreparedScene::from_models(&scene, vec![card()]).expect("prepares");
    let img0 = render_whole(&ps);
    for i in 0..img0.combined.len() {
        assert_eq!(img0.direct[i], img.direct[i]);
        if img0.depth[i].is_finite() {
            assert_eq!(
                img0.indirect[i], [0.0; 3],
                "no bounce, no sky on the ground"
            );
        } else {
            assert_eq!(img0.indirect[i], scene.sky.radiance);
        }
    }
    assert_eq!(img0.rays_cast, 2 * ground + sky);
}

/// View factor from a horizontal differential area to a parallel `a × b` rectangle at height
/// `c` with one corner straight above it (the standard closed form of radiative transfer).
fn view_factor_corner(a: f64, b: f64, c: f64) -> f64 {
    let (x, y) = (a / c, b / c);
    let (sx, sy) = ((1.0 + x * x).sqrt(), (1.0 + y * y).sqrt());
    (x / sx * (y / sx).atan() + y / sy * (x / sy).atan()) / (2.0 * PI)
}

/// Solid angle of the same corner rectangle, steradians.
fn solid_angle_corner(a: f64, b: f64, c: f64) -> f64 {
    (a * b / (c * (a * a + b * b + c * c).sqrt())).atan()
}

/// A corner-rectangle quantity `f(|x|, |y|)` summed with signs over the rectangle
/// [x0, x1] × [y0, y1] (coordinates relative to the point below): inclusion–exclusion of the
/// four rectangles from the foot point to each corner.
fn over_rectangle(f: impl Fn(f64, f64) -> f64, x0: f64, x1: f64, y0: f64, y1: f64) -> f64 {
    let g = |x: f64, y: f64| x.signum() * y.signum() * f(x.abs(), y.abs());
    g(x1, y1) - g(x0, y1) - g(x1, y0) + g(x0, y0)
}

/// The ground under a black 2 m square card at 1 m height sees the sky only around it: its
/// radiance is `a · L_sky · (1 − F)` with F the view factor to the card, which weights
/// directions by cos θ. Per sample the estimate is `a · L_sky` or 0 (a Bernoulli trial), so the
/// mean residual over pixels is compared with 5 standard errors (plus 1e-5 relative for
/// rounding). The test checks it has the power to see the cosine law: uniform-hemisphere
/// sampling would give `1 − Ω/2π` instead, which must lie more than 10 standard errors away.
#[test]
fn ground_under_a_black_card_sees_the_sky_by_the_cosine_view_factor() {
    let mut scene = path_scene(
        "card",
        true,
        camera([0.0, -0.4, 0.5], [0.0, 0.1, 0.0], 20.0, 24, 24),
        32,
    );
    scene.ground.albedo = [0.6, 0.4, 0.8];
    scene.sky.radiance = [1.0, 0.8, 0.5];
    let (half_m, height_m) = (1.0f32, 1.0f32);
    let mut mesh = Mesh::default();
    push_quad(
        &mut mesh,
        Vec3::new(-half_m, -half_m, height_m),
        Vec3::X * (2.0 * half_m),
        Vec3::Y * (2.0 * half_m),
        Surface::Bark,
    );
    let black = Texture::solid([0, 0, 0, 255]);
    let ps = PreparedScene::from_models(&scene, vec![model("card", mesh, black, checker([0; 3]))])
        .expect("prepares");
    let img = render_whole(&ps);
    let frame = CameraFrame::new(&scene.camera);
    let (h, c) = (f64::from(half_m), f64::from(height_m));
    // Per pixel, the mean over its samples' ground points of F (cosine law) and Ω/2π (uniform).
    let mut f_cos = Vec::new();
    let mut f_uniform = Vec::new();
    let spp = scene.render.samples_per_pixel;
    for y in 0..frame.height {
        for x in 0..frame.width {
            let (mut fc, mut fu) = (0.0, 0.0);
            for s in 0..spp {
                let (qx, qy) = ground_point(&scene, &frame, x, y, s);
                let rect = (-h - qx, h - qx, -h - qy, h - qy);
                fc += over_rectangle(
                    |a, b| view_factor_corner(a, b, c),
                    rect.0,
                    rect.1,
                    rect.2,
                    rect.3,
                );
                fu += over_rectangle(
                    |a, b| solid_angle_corner(a, b, c),
                    rect.0,
                    rect.1,
                    rect.2,
                    rect.3,
                ) / (2.0 * PI);
            }
            f_cos.push(fc / f64::from(spp));
            f_uniform.push(fu / f64::from(spp));
        }
    }
    let f_min = f_cos.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(
        f_min > 0.4,
        "every pixel's ground is well under the card (F ≥ {f_min})"
    );
    for ch in 0..3 {
        let al = f64::from(scene.ground.albedo[ch]) * f64::from(scene.sky.radiance[ch]);
        let residuals: Vec<f64> = (0..img.combined.len())
            .map(|i| f64::from(img.combined[i][ch]) - al * (1.0 - f_cos[i]))
            .collect();
        let (mean, se) = mean_and_standard_error(&residuals);
        assert!(
            mean.abs() <= SIGMAS * se + 1e-5 * al,
            "channel {ch}: mean residual {mean:.5} against the cosine view factor (SE {se:.5})"
        );
        let uniform_mean = (0..img.combined.len())
            .map(|i| al * (1.0 - f_uniform[i]) - al * (1.0 - f_cos[i]))
            .sum::<f64>()
            / img.combined.len() as f64;
        assert!(
            (uniform_mean - mean).abs() > 10.0 * se,
            "channel {ch}: the test cannot tell cosine from uniform sampling"
        );
    }
    assert!(img.direct.iter().all(|d| *d == [0.0; 3]), "no sun");
    assert!(
        img.ambient.iter().all(|d| *d == [0.0; 3]),
        "no sky background"
    );
}

/// `leaves` leaf and `barks` bark cards (side 0.7 m, uniformly random orientations) floating
/// 0.4–2.5 m over the ground within ±2 m of the origin, texture coordinates over [0, 1]².
fn floating_cards(seed: u64, leaves: usize, barks: usize) -> Mesh {
    let mut rng = Rng(seed);
    let mut mesh = Mesh::default();
    for i in 0..leaves + barks {
        let centre = Vec3::new(
            rng.range(-2.0, 2.0) as f32,
            rng.range(-2.0, 2.0) as f32,
            rng.range(0.4, 2.5) as f32,
        );
        // A uniform direction on the sphere as the card's normal.
        let z = rng.range(-1.0, 1.0);
        let phi = rng.range(0.0, 2.0 * PI);
        let r = (1.0 - z * z).sqrt();
        let n = Vec3::new((r * phi.cos()) as f32, (r * phi.sin()) as f32, z as f32);
        let (eu, ev) = n.any_orthonormal_pair();
        let side_m = 0.7;
        push_quad(
            &mut mesh,
            centre - (eu + ev) * (side_m / 2.0),
            eu * side_m,
            ev * side_m,
            if i < leaves {
                Surface::Leaf
            } else {
                Surface::Bark
            },
        );
    }
    mesh
}

/// A white furnace: ground albedo 1, white bark (texel 255 is albedo 1 exactly), leaves whose
/// reflectance and transmittance sum to 1 in every channel (texel albedo a, leaf optics
/// R = a and T = 1 − a, so the renderer's transmittance a·T/R = 1 − a), cut-out holes, no sun,
/// sky L. Nothing absorbs and the sky is the only source, so the radiance is L everywhere: the
/// rendering equation's solution is the constant L, whatever the geometry. Each path's weight
/// stays 1 in expectation through leaf lobe choices and roulette (which keeps at most 95 % of
/// the paths per bounce here), so every pixel's expectation is L.
///
/// Tolerance: 5 standard errors of the mean over the pixels of each group (sky, ground, cards)
/// per channel, plus 1e-5 L for the rounding of R + T (≤ 2 ulp per scattering) and the bounce
/// cap (a path must miss the open sky 64 times in a row to be cut; from the ground that has
/// a probability far below 1e-20 here).
#[test]
fn white_furnace_every_pixel_is_the_sky_radiance() {
    let mut scene = path_scene(
        "cards",
        true,
        camera([0.0, -5.0, 3.0], [0.0, 0.0, 1.0], 55.0, 48, 36),
        8,
    );
    scene.ground.albedo = [1.0; 3];
    scene.sky.radiance = [0.3, 0.5, 0.8];
    let leaf_rgb = [188u8, 140, 220];
    let albedo = leaf_rgb.map(srgb_to_linear);
    let transmittance = albedo.map(|a| {
        let t = 1.0 - a;
        // R + T must not exceed 1 in f32 either (the scene validation checks it).
        if a + t > 1.0 {
            f32::from_bits(t.to_bits() - 1)
        } else {
            t
        }
    });
    scene.lighting.leaf_reflectance = albedo;
    scene.lighting.leaf_transmittance = transmittance;
    let mesh = floating_cards(11, 40, 10);
    let ps = PreparedScene::from_models(
        &scene,
        vec![model(
            "cards",
            mesh,
            Texture::solid([255; 4]),
            checker(leaf_rgb),
        )],
    )
    .expect("prepares");
    let img = render_whole(&ps);
    let mut groups: [(Vec<usize>, &str); 3] = [
        (Vec::new(), "sky"),
        (Vec::new(), "ground"),
        (Vec::new(), "cards"),
    ];
    for i in 0..img.combined.len() {
        let g = if img.depth[i].is_infinite() {
            0
        } else if img.normal[i] == [0.0, 0.0, 1.0] {
            1
        } else {
            2
        };
        groups[g].0.push(i);
    }
    for (pixels, name) in &groups {
        assert!(pixels.len() >= 50, "{} {name} pixels", pixels.len());
        for ch in 0..3 {
            let l = f64::from(scene.sky.radiance[ch]);
            let values: Vec<f64> = pixels
                .iter()
                .map(|&i| f64::from(img.combined[i][ch]))
                .collect();
            let (mean, se) = mean_and_standard_error(&values);
            assert!(
                (mean - l).abs() <= SIGMAS * se + 1e-5 * l,
                "{name} pixels, channel {ch}: mean {mean:.5} instead of {l} (SE {se:.5})"
            );
        }
    }
    // The sky background is L exactly; paths that scatter vary (roulette, lobe choices).
    for &i in &groups[0].0 {
        for ch in 0..3 {
            assert_close(
                img.ambient[i][ch],
                f64::from(scene.sky.radiance[ch]),
                1e-6,
                "sky",
            );
        }
    }
    let spread = groups[2]
        .0
        .iter()
        .filter(|&&i| (img.combined[i][1] - scene.sky.radiance[1]).abs() > 1e-3)
        .count();
    assert!(spread > 10, "card pixels vary from path to path ({spread})");
}

/// Beer–Lambert for the uncollided sun through a layer of black horizontal leaf cards. N square
/// cards of side s, each with the checker cut-out (solid area a = s²/2), have centres uniform
/// over a square of area A and heights uniform in 2–3 m; the ground (albedo 1) is seen from a
/// camera under the layer. A sun ray from a ground point crosses each card's plane at a point
/// the card covers with probability a/A (independently of its height, as long as the crossings
/// stay a card's half-width inside the square, which the geometry ensures), so the gap fraction
/// is P = (1 − a/A)^N → exp(−LAI) with LAI = N·a/A (horizontal leaves: G(θ)/cos θ = 1).
///
/// Two checks:
/// 1. Per pixel, exactly: the `direct` AOV is `E cos θ / π` where an independent geometric
///    count (the sun ray's crossing of every card, the checker's solid texels) finds no card, and
///    0 where it finds one. Pixels whose sun ray passes within 0.5 mm of a card or texel edge,
///    or of the diagonal where a card's two triangles meet (the ray–triangle test is not
///    watertight there), are left undecided: the shadow ray starts up to ~0.5 mm above the
///    ground. About 10 % are; the rest must all agree.
/// 2. The mean gap over the pixels against P, within 5 standard deviations of that mean over
///    random card layouts. Two pixels' gaps are correlated through the cards that could cover
///    both: with d the offset of their ground points, E[g_i g_j] = (1 − (2a − O(d))/A)^N, O(d)
///    the overlap of the solid region with itself shifted by d; the variance of the mean is the
///    sum of these covariances over all pixel pairs, divided by the pixel count squared (here
///    σ ≈ 0.01 against P ≈ 0.47; the test also requires 5σ < 0.05, so that it can fail).
#[test]
fn black_leaf_layer_passes_the_sun_by_its_beer_lambert_gap_fraction() {
    const CARDS: usize = 117_600;
    const SIDE_M: f64 = 0.05;
    const HALF_EXTENT_M: f64 = 7.0;
    let mut scene = path_scene(
        "layer",
        true,
        camera([0.0, -1.2, 1.0], [0.0, 0.0, 0.0], 50.0, 96, 72),
        1,
    );
    scene.ground.albedo = [1.0; 3];
    scene.sun = Sun {
        elevation_deg: 60.0,
        azimuth_deg: 30.0,
        irradiance: [2.0, 1.0, 0.5],
        ..Sun::default()
    };
    let mut rng = Rng(0x1eaf);
    let cards: Vec<[f64; 3]> = (0..CARDS)
        .map(|_| {
            [
                rng.range(-HALF_EXTENT_M, HALF_EXTENT_M),
                rng.range(-HALF_EXTENT_M, HALF_EXTENT_M),
                rng.range(2.0, 3.0),
            ]
        })
        .collect();
    let mut mesh = Mesh::default();
    for c in &cards {
        push_quad(
            &mut mesh,
            Vec3::new(
                (c[0] - SIDE_M / 2.0) as f32,
                (c[1] - SIDE_M / 2.0) as f32,
                c[2] as f32,
            ),
            Vec3::X * SIDE_M as f32,
            Vec3::Y * SIDE_M as f32,
            Surface::Leaf,
        );
    }
    // Black leaves (R = T = 0): only uncollided sunlight reaches the ground.
    let ps = PreparedScene::from_models(
        &scene,
        vec![model(
            "layer",
            mesh,
            Texture::solid([0, 0, 0, 255]),
            checker([0; 3]),
        )],
    )
    .expect("prepares");
    let img = render_whole(&ps);
    let frame = CameraFrame::new(&scene.camera);
    let sun = scene.sun.direction_to_sun().as_dvec3();
    let shift = (sun.x / sun.z, sun.y / sun.z);
    // Cards sorted by x for the brute-force search along each sun ray's crossing segment.
    let mut by_x: Vec<[f64; 3]> = cards.clone();
    by_x.sort_by(|a, b| a[0].total_cmp(&b[0]));
    // What the geometry says about the sun ray from ground point q: `Some(true)` covered,
    // `Some(false)` open, `None` when it passes within EDGE_M of a card's or texel's edge or of
    // the diagonal where the card's two triangles meet, where the shadow ray's start a few
    // 0.1 mm off the ground (RAY_EPSILON_M · (1 + t)) and rounding may decide.
    const EDGE_M: f64 = 5e-4;
    let covers = |qx: f64, qy: f64| -> Option<bool> {
        // The sun ray crosses the layer between heights 2 and 3 m; those crossings must lie a
        // card's width inside the square of centres for the probability a/A to hold.
        for z in [2.0, 3.0] {
            let (x, y) = (qx + shift.0 * z, qy + shift.1 * z);
            assert!(
                x.abs() < HALF_EXTENT_M - SIDE_M && y.abs() < HALF_EXTENT_M - SIDE_M,
                "crossing ({x}, {y}) too near the layer's edge"
            );
        }
        let xs = [qx + shift.0 * 2.0, qx + shift.0 * 3.0];
        let (lo, hi) = (xs[0].min(xs[1]) - SIDE_M, xs[0].max(xs[1]) + SIDE_M);
        let start = by_x.partition_point(|c| c[0] < lo);
        let mut ambiguous = false;
        for c in by_x[start..].iter().take_while(|c| c[0] <= hi) {
            // The crossing in the card's frame, metres from its (u, v) = (0, 0) corner.
            let lx = qx + shift.0 * c[2] - (c[0] - SIDE_M / 2.0);
            let ly = qy + shift.1 * c[2] - (c[1] - SIDE_M / 2.0);
            let near = |l: f64| {
                [0.0, SIDE_M / 2.0, SIDE_M]
                    .iter()
                    .any(|e| (l - e).abs() < EDGE_M)
            };
            let inside = |l: f64| (0.0..=SIDE_M).contains(&l);
            let in_reach = |l: f64| (-EDGE_M..=SIDE_M + EDGE_M).contains(&l);
            if !(in_reach(lx) && in_reach(ly)) {
                continue;
            }
            // The card's two triangles meet on its diagonal lx = ly, where the ray–triangle
            // test is not watertight: a ray within rounding of that edge may slip between them.
            if near(lx) || near(ly) || (lx - ly).abs() < EDGE_M * std::f64::consts::SQRT_2 {
                ambiguous = true;
            } else if inside(lx) && inside(ly) && ((lx < SIDE_M / 2.0) == (ly < SIDE_M / 2.0)) {
                return Some(true);
            }
        }
        (!ambiguous).then_some(false)
    };
    let lit: Vec<f64> = (0..3)
        .map(|ch| f64::from(scene.sun.irradiance[ch]) * sun.z / PI)
        .collect();
    let mut points = Vec::new();
    let mut gaps = Vec::new();
    let (mut mismatches, mut undecided) = (0, 0);
    for y in 0..frame.height {
        for x in 0..frame.width {
            let i = (y * frame.width + x) as usize;
            let (qx, qy) = ground_point(&scene, &frame, x, y, 0);
            let rendered_open = f64::from(img.direct[i][0]) > 0.5 * lit[0];
            match covers(qx, qy) {
                Some(covered) if covered == rendered_open => mismatches += 1,
                Some(_) => {}
                None => undecided += 1,
            }
            if rendered_open {
                for ch in 0..3 {
                    assert_close(img.direct[i][ch], lit[ch], 1e-5, "sunlit ground");
                }
            } else {
                assert_eq!(img.direct[i], [0.0; 3], "shadowed ground");
            }
            points.push((qx, qy));
            gaps.push(if rendered_open { 1.0 } else { 0.0 });
        }
    }
    assert_eq!(
        mismatches, 0,
        "pixels whose sun ray the geometric count decides ({undecided} undecided) disagree"
    );
    assert!(
        undecided * 6 < gaps.len(),
        "{undecided} pixels pass within {EDGE_M} m of an edge"
    );

    let m = gaps.len() as f64;
    let mean_gap = gaps.iter().sum::<f64>() / m;
    let area = (2.0 * HALF_EXTENT_M).powi(2);
    let solid = SIDE_M * SIDE_M / 2.0;
    let n = CARDS as f64;
    let expected = (1.0 - solid / area).powf(n);
    let lai = n * solid / area;
    // Self-overlap of the checker's solid part (two squares of side s/2 on a diagonal) shifted
    // by (dx, dy).
    let h = SIDE_M / 2.0;
    let overlap = |dx: f64, dy: f64| -> f64 {
        let corners = [(0.0, 0.0), (h, h)];
        let mut total = 0.0;
        for &(ax, ay) in &corners {
            for &(bx, by) in &corners {
                let (ox, oy) = (bx - ax + dx, by - ay + dy);
                total += (h - ox.abs()).max(0.0) * (h - oy.abs()).max(0.0);
            }
        }
        total
    };
    let pair = |o: f64| (1.0 - (2.0 * solid - o) / area).powf(n) - expected * expected;
    // Pairs farther apart than a card share no card: one constant covariance; nearer pairs
    // (found by a sweep in x) add their difference from it.
    let far = pair(0.0);
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| points[a].0.total_cmp(&points[b].0));
    let mut cov_sum = m * m * far;
    for (k, &i) in order.iter().enumerate() {
        cov_sum += pair(overlap(0.0, 0.0)) - far;
        for &j in &order[k + 1..] {
            let dx = points[j].0 - points[i].0;
            if dx >= SIDE_M {
                break;
            }
            let dy = points[j].1 - points[i].1;
            if dy.abs() < SIDE_M {
                cov_sum += 2.0 * (pair(overlap(dx, dy)) - far);
            }
        }
    }
    let sigma = (cov_sum / (m * m)).sqrt();
    assert!(
        SIGMAS * sigma < 0.05,
        "the test must resolve the gap fraction (σ = {sigma:.4})"
    );
    assert!(
        (mean_gap - expected).abs() <= SIGMAS * sigma,
        "gap fraction {mean_gap:.4} against (1 − a/A)^N = {expected:.4} (σ {sigma:.4}; \
         Beer–Lambert exp(−LAI) = {:.4} at LAI {lai:.3})",
        (-lai).exp()
    );
    assert!(((-lai).exp() - expected).abs() < 1e-3 * expected);
}

/// An infinite horizontal leaf sheet (texel albedo R, transmittance T = R·T/R of the leaf
/// optics: the species' own T/R seen from under the sheet, the scene's from above) 1 m over a Lambertian ground of albedo ρ, under sky L and sun E at elevation θ: the
/// two-stream problem between two Lambertian planes has the closed form
/// - downward radiance under the sheet `L↓ = T (L + E sin θ / π) / (1 − R ρ)` (the sheet
///   transmits what falls on its top and reflects the ground's `L↑ = ρ L↓` back down);
/// - the ground, seen from under the sheet: `L↑ = ρ L↓`, with no direct sun (the sheet is
///   opaque to the beam);
/// - the sheet's top, seen from above: `R (L + E sin θ / π) + T L↑`, of which the `direct`
///   AOV is exactly `R E sin θ / π`.
///
/// The sheet is 200 m wide, so a ground point near the centre sees past its edge only in a
/// cosine-weighted fraction h²/(h² + W²) ≈ 1e-4 of its hemisphere: the bias allowance is 1e-3
/// relative, plus 5 standard errors of the pixel mean.
#[test]
fn scattering_leaf_sheet_over_ground_matches_the_two_stream_solution() {
    let height_m = 1.0f32;
    let mut mesh = Mesh::default();
    let (tiles, tile_m) = (10, 20.0f32);
    for ix in 0..tiles {
        for iy in 0..tiles {
            let corner = Vec3::new(
                -100.0 + ix as f32 * tile_m,
                -100.0 + iy as f32 * tile_m,
                height_m,
            );
            push_quad(
                &mut mesh,
                corner,
                Vec3::X * tile_m,
                Vec3::Y * tile_m,
                Surface::Leaf,
            );
        }
    }
    let leaf = Texture::solid([150, 160, 200, 255]);
    let views = [
        (
            "under the sheet",
            camera([0.0, -0.5, 0.5], [0.0, 0.0, 0.0], 30.0, 32, 24),
        ),
        (
            "over the sheet",
            camera([0.0, -2.0, 2.0], [0.0, 0.0, 1.0], 30.0, 32, 24),
        ),
    ];
    for (view, cam) in views {
        let mut scene = path_scene("sheet", true, cam, 16);
        scene.ground.albedo = [0.4, 0.6, 0.3];
        scene.sun = Sun {
            elevation_deg: 50.0,
            azimuth_deg: 135.0,
            irradiance: [3.0, 2.85, 2.6],
            ..Sun::default()
        };
        let under = view == "under the sheet";
        // Under the sheet, where all light has passed through it, the species has its own
        // leaf T/R (as a glTF transmission extension gives it); over it, the scene's.
        let own_t_over_r = under.then_some([0.9f32, 0.6, 0.4]);
        let mut sheet = model(
            "sheet",
            mesh.clone(),
            Texture::solid([0, 0, 0, 255]),
            leaf.clone(),
        );
        sheet.leaf_t_over_r = own_t_over_r;
        let ps = PreparedScene::from_models(&scene, vec![sheet]).expect("prepares");
        if let Some(own) = own_t_over_r {
            assert_eq!(
                ps.leaf_t_over_r[0].to_array(),
                own,
                "the species' own ratio"
            );
        }
        let img = render_whole(&ps);
        let sin_el = f64::from(scene.sun.direction_to_sun().z);
        for ch in 0..3 {
            let r = f64::from(srgb_to_linear(leaf.texels[0][ch]));
            let t = r * f64::from(ps.leaf_t_over_r[0][ch]);
            assert!(r + t <= 1.0, "a physical leaf");
            let rho = f64::from(scene.ground.albedo[ch]);
            let down = f64::from(scene.sky.radiance[ch])
                + f64::from(scene.sun.irradiance[ch]) * sin_el / PI;
            let l_down = t * down / (1.0 - r * rho);
            let (expected, direct) = if under {
                (rho * l_down, 0.0)
            } else {
                (
                    r * down + t * rho * l_down,
                    r * f64::from(scene.sun.irradiance[ch]) * sin_el / PI,
                )
            };
            for i in 0..img.direct.len() {
                if under {
                    assert_eq!(img.direct[i][ch], 0.0, "the sheet shades the ground");
                    assert_eq!(img.normal[i], [0.0, 0.0, 1.0], "only ground in view");
                } else {
                    assert_close(img.direct[i][ch], direct, 1e-5, "sunlit sheet");
                }
            }
            let values: Vec<f64> = img.combined.iter().map(|p| f64::from(p[ch])).collect();
            let (mean, se) = mean_and_standard_error(&values);
            assert!(
                (mean - expected).abs() <= SIGMAS * se + 1e-3 * expected,
                "{view}, channel {ch}: {mean:.5} against the two-stream {expected:.5} (SE {se:.5})"
            );
        }
    }
}

/// The `direct` AOV of both integrators is the same sun term with the same shadow ray at the
/// same first hit of the same camera ray, so on a procedural tree the two agree bit for bit, at
/// 1 and at 3 samples per pixel (stratified jitter); depth and normal too.
#[test]
fn path_and_shade_direct_terms_are_identical_on_a_procedural_tree() {
    let toml = r#"
[[species]]
name = "birch"
procedural = { preset = "paper_birch", seed = 2 }

[[instances]]
species = "birch"
position = [0.0, 8.0, 0.0]
rotation_deg = 30.0

[camera]
position = [0.0, 1.0, 2.0]
look_at = [0.0, 8.0, 6.0]
width = 48
height = 36

[lighting]
model = "ambient"
"#;
    let base = Scene::from_toml_str(toml).expect("valid test scene");
    let birch = sylva_core::species::load(&base.species[0]).expect("generates");
    for spp in [1, 3] {
        let mut shade = base.clone();
        shade.render.samples_per_pixel = spp;
        let mut path = shade.clone();
        path.render.integrator = Integrator::Path;
        let ps_shade = PreparedScene::from_models(&shade, vec![birch.clone()]).expect("prepares");
        let ps_path = PreparedScene::from_models(&path, vec![birch.clone()]).expect("prepares");
        let a = render_whole(&ps_shade);
        let b = render_whole(&ps_path);
        let bits =
            |v: &[[f32; 3]]| -> Vec<[u32; 3]> { v.iter().map(|p| p.map(f32::to_bits)).collect() };
        assert_eq!(bits(&a.direct), bits(&b.direct), "direct at {spp} spp");
        assert_eq!(a.depth, b.depth);
        assert_eq!(bits(&a.normal), bits(&b.normal));
        let tree: Vec<usize> = (0..a.depth.len())
            .filter(|&i| a.depth[i].is_finite() && a.normal[i] != [0.0, 0.0, 1.0])
            .collect();
        assert!(
            tree.len() > 300,
            "the tree fills the view ({} px)",
            tree.len()
        );
        assert!(tree.iter().any(|&i| a.direct[i][1] > 0.0), "sunlit foliage");
        assert!(
            tree.iter().any(|&i| a.direct[i][1] == 0.0),
            "shaded foliage"
        );
        // The integrators differ in everything else: path-traced light is not the ambient term.
        assert_ne!(a.indirect, b.indirect);
        assert!(b
            .indirect
            .iter()
            .flatten()
            .all(|&v| v.is_finite() && v >= 0.0));
        // Bounce rays: the path integrator casts more rays than camera plus shadow rays.
        assert!(b.rays_cast > a.rays_cast);
    }
}

/// A frame of path-traced cards with sun, sky and scattering leaves, assembled from tiles.
fn assemble(ps: &PreparedScene, tile_size: u32, shuffle: bool) -> Framebuffer {
    let (w, h) = (ps.camera.width, ps.camera.height);
    let mut tiles = split_frame(w, h, tile_size);
    if shuffle {
        tiles.reverse();
        let third = tiles.len() / 3;
        tiles.rotate_left(third);
    }
    let mut fb = Framebuffer::new(w, h);
    for t in tiles {
        fb.insert(&render_tile(ps, t)).expect("tile fits");
    }
    assert!(fb.is_complete());
    fb
}

#[test]
fn path_traced_frame_is_bit_identical_for_any_tile_split_and_order() {
    let mut scene = path_scene(
        "cards",
        true,
        camera([0.0, -5.0, 3.0], [0.0, 0.0, 1.0], 55.0, 37, 23),
        2,
    );
    scene.sun = Sun::default();
    let ps = PreparedScene::from_models(
        &scene,
        vec![model(
            "cards",
            floating_cards(5, 30, 6),
            Texture::solid([120, 90, 60, 255]),
            checker([60, 150, 40]),
        )],
    )
    .expect("prepares");
    let reference = assemble(&ps, 4096, false);
    for (size, shuffle) in [(16, false), (7, true), (5, true)] {
        assert!(
            assemble(&ps, size, shuffle) == reference,
            "tile size {size}, shuffled {shuffle}: the frame differs"
        );
    }
    // Not a trivial frame: cards, ground and sky, with varied path-traced values.
    let cards = (0..reference.depth.len())
        .filter(|&i| reference.depth[i].is_finite() && reference.normal[i] != [0.0, 0.0, 1.0])
        .count();
    let distinct: std::collections::HashSet<[u32; 3]> = reference
        .combined
        .iter()
        .map(|p| p.map(f32::to_bits))
        .collect();
    assert!(
        cards > 50 && distinct.len() > 100,
        "{cards} card pixels, {} distinct values",
        distinct.len()
    );
}

/// Path-traced scenes need no lattice-Boltzmann lighting: [`Scene::wants_lb`] and
/// [`PreparedScene::wants_lb`] are false even under `lighting.model = "lb"`, preparation solves
/// nothing, and the EXR's indirect layer is named for the path integrator. The same scene under
/// `shade` does solve.
#[test]
fn path_scenes_schedule_no_lattice_boltzmann_solve() {
    let dir = std::env::temp_dir().join(format!("sylva-path-lb-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let obj = dir.join("stump.obj");
    std::fs::write(
        &obj,
        "v -0.5 -0.5 0\nv 0.5 -0.5 0\nv 0.5 0.5 1\nv -0.5 0.5 1\nusemtl bark\nf 1 2 3 4\n",
    )
    .expect("writes the mesh");
    let toml = format!(
        r#"
[[species]]
name = "stump"
mesh = {obj:?}

[[instances]]
species = "stump"
position = [0.0, 3.0, 0.0]

[camera]
position = [0.0, -3.0, 1.0]
look_at = [0.0, 3.0, 0.5]
width = 8
height = 6

[render]
integrator = "path"

[lighting]
model = "lb"
lattice_size = 8
"#
    );
    let path = Scene::from_toml_str(&toml).expect("valid scene");
    assert_eq!(path.render.integrator, Integrator::Path);
    assert!(!path.wants_lb());
    assert_eq!(indirect_layer_name(&path), "path");
    let solves = std::sync::atomic::AtomicUsize::new(0);
    let count = |_: usize, _: usize| {
        solves.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    };
    let ps = PreparedScene::prepare_with_lb_cache(&path, None, &count).expect("prepares");
    assert!(!ps.wants_lb());
    assert!(matches!(ps.indirect, IndirectLight::Ambient));
    assert_eq!(solves.load(std::sync::atomic::Ordering::Relaxed), 0);
    let img = render_whole(&ps);
    assert!(img.combined.iter().flatten().all(|v| v.is_finite()));

    let mut shade = path.clone();
    shade.render.integrator = Integrator::Shade;
    assert!(shade.wants_lb());
    assert_eq!(indirect_layer_name(&shade), "lb");
    let ps = PreparedScene::prepare_with_lb_cache(&shade, None, &count).expect("prepares");
    assert!(ps.wants_lb());
    assert!(matches!(ps.indirect, IndirectLight::Lb(_)));
    assert_eq!(solves.load(std::sync::atomic::Ordering::Relaxed), 1);
    std::fs::remove_dir_all(&dir).ok();
}
