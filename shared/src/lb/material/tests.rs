//! Tests of the one material model: texture statistics, the optics they give, and alpha coverage.

use super::*;

// Linear values of sRGB bytes by IEC 61966-2-1, ((v/255 + 0.055)/1.055)^2.4, worked out
// independently of `srgb_to_linear` (to 9 digits).
const LIN_128: f64 = 0.215_860_500;
const LIN_64: f64 = 0.051_269_458;
const LIN_32: f64 = 0.014_443_844;
const LIN_200: f64 = 0.577_580_440;
const LIN_150: f64 = 0.304_987_314;
const LIN_100: f64 = 0.127_437_680;

/// 3 × 2 texels: four pass the cut-out (alpha 255, 255, exactly 128, 200), two do not (127, 0).
fn tiny_leaf() -> Texture {
    Texture {
        width: 3,
        height: 2,
        texels: vec![
            [255, 0, 0, 255],
            [0, 255, 0, 255],
            [128, 64, 32, ALPHA_CUTOFF],
            [200, 200, 200, ALPHA_CUTOFF - 1],
            [10, 20, 30, 0],
            [0, 0, 255, 200],
        ],
    }
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn leaf_optics_from_a_texture_are_the_mean_linear_albedo_of_its_opaque_texels_times_the_scene_ratio(
) {
    let bark = Texture::solid([200, 150, 100, 255]);
    let material = SpeciesMaterial::from_textures(&tiny_leaf(), &bark);
    assert!(close(material.leaf_opaque_fraction, 4.0 / 6.0, 1e-15));
    // Mean over the four opaque texels only; the bright hole at alpha 127 does not count.
    let mean = [
        (1.0 + 0.0 + LIN_128 + 0.0) / 4.0,
        (0.0 + 1.0 + LIN_64 + 0.0) / 4.0,
        (0.0 + 0.0 + LIN_32 + 1.0) / 4.0,
    ];
    let albedo = material.leaf_albedo.expect("the texture has opaque texels");
    for c in 0..3 {
        assert!(close(albedo[c], mean[c], 1e-7), "channel {c}: {albedo:?}");
    }
    let settings = LightingSettings::default();
    assert_eq!(settings.leaf_optics, LeafOptics::Texture, "the default");
    let optics = material.optics(&settings).expect("valid optics");
    // The shading's transmission factor, T/R of the scene's stand-in optics.
    let ratio = [0.038 / 0.055, 0.107 / 0.114, 0.004 / 0.042];
    for c in 0..3 {
        let (r, t) = (mean[c], mean[c] * ratio[c]);
        assert!(close(optics.leaf_reflectance[c], r, 1e-7));
        assert!(close(optics.leaf_transmittance[c], t, 1e-6));
        let green = optics.channels[c].green;
        assert!(
            close(green.sigma_a, 1.0 - r - t, 1e-6),
            "channel {c}: {green:?}"
        );
        assert!(close(green.sigma_s, r + t, 1e-6));
        // g depends on T/R only, so it is the scene's g.
        assert!(close(green.g, (ratio[c] - 1.0) / (ratio[c] + 1.0), 1e-6));
    }
    // The absorptance scale still applies to leaves: σ_a = k(1 − R − T).
    let scaled = material
        .optics(&LightingSettings {
            absorptance_scale: 0.5,
            ..LightingSettings::default()
        })
        .expect("valid optics");
    let (r, t) = (mean[1], mean[1] * ratio[1]);
    assert!(close(
        scaled.channels[1].green.sigma_a,
        0.5 * (1.0 - r - t),
        1e-6
    ));
}

#[test]
fn bark_sites_back_scatter_the_mean_albedo_of_a_uniform_bark_texture() {
    let bark = Texture::solid([200, 150, 100, 255]);
    let material = SpeciesMaterial::from_textures(&tiny_leaf(), &bark);
    let want = [LIN_200, LIN_150, LIN_100];
    for c in 0..3 {
        assert!(close(material.bark_albedo[c], want[c], 1e-7));
    }
    for leaf_optics in [LeafOptics::Texture, LeafOptics::Scene] {
        let settings = LightingSettings {
            leaf_optics,
            ..LightingSettings::default()
        };
        let optics = material.optics(&settings).expect("valid optics");
        for c in 0..3 {
            let brown = optics.channels[c].brown;
            assert_eq!(brown.g, -1.0, "brown sites bounce back");
            assert!(
                close(brown.sigma_s, want[c], 1e-7),
                "{leaf_optics:?}: {brown:?}"
            );
            assert!(close(brown.sigma_a, 1.0 - want[c], 1e-7));
            // Not the leaves' albedo (the rule before the one material model).
            assert!((brown.sigma_s - optics.channels[c].green.sigma_s).abs() > 0.05);
        }
        assert_eq!(optics.bark_albedo, material.bark_albedo);
    }
    // Two texels average: half black, half white is 0.5 in linear terms.
    let half = Texture {
        width: 2,
        height: 1,
        texels: vec![[0, 0, 0, 255], [255, 255, 255, 255]],
    };
    let m = SpeciesMaterial::from_textures(&tiny_leaf(), &half);
    assert_eq!(m.bark_albedo, [0.5; 3]);
    // An explicit `bark_albedo` overrides the texture.
    let overridden = material
        .optics(&LightingSettings {
            bark_albedo: Some([0.3, 0.2, 0.1]),
            ..LightingSettings::default()
        })
        .expect("valid optics");
    for (c, want) in [0.3f32, 0.2, 0.1].into_iter().enumerate() {
        assert!(close(
            overridden.channels[c].brown.sigma_s,
            f64::from(want),
            1e-12
        ));
    }
}

#[test]
fn scene_leaf_optics_use_the_scene_values_whatever_the_texture() {
    let settings = LightingSettings {
        leaf_optics: LeafOptics::Scene,
        ..LightingSettings::default()
    };
    let bark = Texture::solid([200, 150, 100, 255]);
    let a = SpeciesMaterial::from_textures(&tiny_leaf(), &bark)
        .optics(&settings)
        .expect("valid optics");
    let b = SpeciesMaterial::from_textures(&Texture::solid([30, 200, 10, 255]), &bark)
        .optics(&settings)
        .expect("valid optics");
    assert_eq!(a, b);
    for c in 0..3 {
        assert!(close(
            a.leaf_reflectance[c],
            f64::from(settings.leaf_reflectance[c]),
            0.0
        ));
        assert!(close(
            a.leaf_transmittance[c],
            f64::from(settings.leaf_transmittance[c]),
            0.0
        ));
    }
    assert!(close(a.channels[1].green.sigma_a, 0.779, 1e-6));
}

#[test]
fn leaf_textures_that_cannot_give_optics_are_refused_naming_leaf_optics() {
    let bark = Texture::solid([200, 150, 100, 255]);
    // White leaves reflect 1 and, with T/R > 0, would scatter more than they receive.
    let white = SpeciesMaterial::from_textures(&Texture::solid([255, 255, 255, 255]), &bark);
    let e = white
        .optics(&LightingSettings::default())
        .expect_err("R + T > 1");
    assert_eq!(e.field, "leaf_optics");
    assert!(
        e.message.contains("R + T") && e.message.contains("scene"),
        "{e}"
    );
    assert!(e.to_string().starts_with("lighting.leaf_optics: "), "{e}");
    // ... unless the scene's T/R is 0 there.
    let no_transmission = LightingSettings {
        leaf_transmittance: [0.0; 3],
        ..LightingSettings::default()
    };
    let optics = white
        .optics(&no_transmission)
        .expect("R = 1, T = 0 is valid");
    assert_eq!(optics.channels[0].green.sigma_s, 1.0);
    // A texture with no opaque texel has no leaves to average.
    let holes = SpeciesMaterial::from_textures(&Texture::solid([90, 130, 50, 0]), &bark);
    assert_eq!(holes.leaf_albedo, None);
    assert_eq!(holes.leaf_opaque_fraction, 0.0);
    let e = holes
        .optics(&LightingSettings::default())
        .expect_err("no opaque texel");
    assert_eq!(e.field, "leaf_optics");
    assert!(e.message.contains("no texel"), "{e}");
    let scene = LightingSettings {
        leaf_optics: LeafOptics::Scene,
        ..LightingSettings::default()
    };
    assert!(
        holes.optics(&scene).is_ok(),
        "the scene's optics need no texel"
    );
}

/// 2 × 2 texels; `opaque` lists which (x, y) pass the cut-out. Texel (x, y) covers
/// u ∈ [x/2, (x+1)/2), v ∈ [y/2, (y+1)/2).
fn quadrants(opaque: &[(usize, usize)]) -> Texture {
    let mut texels = vec![[50, 90, 30, 0]; 4];
    for &(x, y) in opaque {
        texels[y * 2 + x][3] = 255;
    }
    Texture {
        width: 2,
        height: 2,
        texels,
    }
}

fn uv(points: [(f32, f32); 3]) -> [Vec2; 3] {
    points.map(|(u, v)| Vec2::new(u, v))
}

#[test]
fn opaque_coverage_equals_the_hand_computed_area_share() {
    // The triangle u + v ≤ 1 (area 1/2): the quadrant [0, ½)² lies wholly inside it (area 1/4,
    // share 1/2); the quadrants at u ≥ ½ or v ≥ ½ hold a corner triangle of area 1/8 (share
    // 1/4); the quadrant at u, v ≥ ½ touches it in one point (share 0).
    let t = uv([(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)]);
    let cases = [
        (vec![(0, 0)], 0.5),
        (vec![(1, 0)], 0.25),
        (vec![(0, 1)], 0.25),
        (vec![(1, 1)], 0.0),
        (vec![(0, 0), (1, 0), (0, 1), (1, 1)], 1.0),
        (vec![], 0.0),
    ];
    for (opaque, want) in cases {
        let got = opaque_coverage(&quadrants(&opaque), t);
        assert!(close(got, want, 1e-12), "{opaque:?}: {got} vs {want}");
        // Winding and whole texture repeats do not matter.
        let reversed = opaque_coverage(&quadrants(&opaque), [t[0], t[2], t[1]]);
        let shifted = opaque_coverage(&quadrants(&opaque), t.map(|p| p + Vec2::new(3.0, -2.0)));
        assert!(close(reversed, want, 1e-12) && close(shifted, want, 1e-12));
    }
    // A triangle straddling all four quadrants at odd angles, against a brute-force count of
    // 4·10⁶ grid points (an independent estimate; its boundary error is of the order of the grid
    // spacing over the triangle's size, ~1e-3; measured agreement 3e-8).
    let texture = quadrants(&[(0, 0), (1, 1)]);
    let t = uv([(0.1, 0.15), (0.93, 0.35), (0.38, 0.82)]);
    let (mut inside, mut opaque) = (0u64, 0u64);
    let n = 2000;
    for i in 0..n {
        for j in 0..n {
            let p = Vec2::new((i as f32 + 0.5) / n as f32, (j as f32 + 0.5) / n as f32);
            let d = |a: Vec2, b: Vec2| (b - a).perp_dot(p - a);
            let (d0, d1, d2) = (d(t[0], t[1]), d(t[1], t[2]), d(t[2], t[0]));
            if (d0 >= 0.0 && d1 >= 0.0 && d2 >= 0.0) || (d0 <= 0.0 && d1 <= 0.0 && d2 <= 0.0) {
                inside += 1;
                opaque += u64::from(texture.is_opaque(p));
            }
        }
    }
    let brute = opaque as f64 / inside as f64;
    let exact = opaque_coverage(&texture, t);
    assert!(
        close(exact, brute, 1e-3),
        "exact {exact} vs brute force {brute}"
    );
    assert!(exact > 0.3 && exact < 0.7, "{exact}");
}

#[test]
fn degenerate_and_huge_uv_footprints_have_defined_coverage() {
    let texture = quadrants(&[(0, 0)]);
    // All corners on one point: the cut-out of that texel.
    assert_eq!(opaque_coverage(&texture, uv([(0.2, 0.2); 3])), 1.0);
    assert_eq!(opaque_coverage(&texture, uv([(0.7, 0.2); 3])), 0.0);
    // A line in texture space: the texel under its centroid.
    assert_eq!(
        opaque_coverage(&texture, uv([(0.1, 0.1), (0.2, 0.2), (0.3, 0.3)])),
        1.0
    );
    // Non-finite coordinates do not panic and stay in [0, 1].
    let nan = opaque_coverage(&texture, uv([(f32::NAN, 0.0), (1.0, 0.0), (0.0, 1.0)]));
    assert!((0.0..=1.0).contains(&nan));
    // Thousands of repeats (beyond the exact clipping's cell budget, so sampled): about the
    // texture's opaque share, 1/4 (measured 0.2495).
    let huge = opaque_coverage(&texture, uv([(0.0, 0.0), (1500.0, 0.0), (0.0, 1500.0)]));
    assert!(close(huge, 0.25, 0.02), "{huge}");
}

#[test]
fn a_species_own_leaf_ratio_replaces_the_scene_ratio_in_texture_optics_and_is_checked() {
    let bark = Texture::solid([200, 150, 100, 255]);
    let leaf = Texture::solid([128, 150, 100, 255]);
    let model = SpeciesModel {
        name: "oak".into(),
        mesh: crate::mesh::Mesh::default(),
        bark_texture: bark.clone(),
        leaf_texture: leaf.clone(),
        leaf_t_over_r: Some([0.5, 1.25, 2.0]),
    };
    let settings = LightingSettings::default();
    let own = SpeciesMaterial::of(&model)
        .optics(&settings)
        .expect("valid optics");
    let albedo = [LIN_128, LIN_150, LIN_100];
    for (c, ratio) in [0.5, 1.25, 2.0].into_iter().enumerate() {
        assert!(close(own.leaf_reflectance[c], albedo[c], 1e-7));
        assert!(
            close(own.leaf_transmittance[c], albedo[c] * ratio, 1e-6),
            "channel {c}: T = R · the species' T/R, {:?}",
            own.leaf_transmittance
        );
    }
    assert_eq!(
        species_transmittance_over_reflectance(&model, &settings),
        [0.5, 1.25, 2.0]
    );
    // Without its own ratio the species takes the scene's.
    let plain = SpeciesModel {
        leaf_t_over_r: None,
        ..model.clone()
    };
    let scene = SpeciesMaterial::of(&plain)
        .optics(&settings)
        .expect("valid");
    assert_ne!(scene.leaf_transmittance, own.leaf_transmittance);
    assert_eq!(
        species_transmittance_over_reflectance(&plain, &settings),
        transmittance_over_reflectance(&settings)
    );
    // `leaf_optics = "scene"` keeps the scene's R and T for every species.
    let measured = LightingSettings {
        leaf_optics: LeafOptics::Scene,
        ..LightingSettings::default()
    };
    let m = SpeciesMaterial::of(&model)
        .optics(&measured)
        .expect("valid");
    assert_eq!(
        m.leaf_transmittance,
        measured.leaf_transmittance.map(f64::from)
    );
    // R + T > 1 with the species' own ratio is refused, naming where the ratio came from.
    let bright = SpeciesModel {
        leaf_t_over_r: Some([4.0, 0.1, 0.1]),
        ..model
    };
    let e = SpeciesMaterial::of(&bright)
        .optics(&settings)
        .expect_err("R + T = 1.08 > 1 in red");
    assert!(
        e.message.contains("species' own T/R") && e.message.contains("glTF"),
        "{}",
        e.message
    );
}
