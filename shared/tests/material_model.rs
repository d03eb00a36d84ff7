//! The figures of lb-model §5.1 ("one material model"): per preset species, the opaque share of
//! its leaf texture, the leaf optics and bark albedo derived from its textures, the opaque share
//! of its voxelised leaf area, and the mean fluence inside its crown before and after the model,
//! one change at a time. A measurement, not a regression test: it takes minutes, so it is
//! ignored by default. Run it with
//!
//! ```text
//! cargo test -p sylva-core --test material_model -- --ignored --nocapture
//! ```
//!
//! It still checks what must hold whatever the numbers: valid optics, converged solves, a voxelised
//! opaque share equal to the texture's (the cards map the whole texture once), and a fluence
//! that changes.

use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbSpeciesLight, SceneLights};
use sylva_core::lb::voxel;
use sylva_core::lb::{LeafOptics, SpeciesMaterial};
use sylva_core::scene::{ProceduralRecipe, SpeciesDef};
use sylva_core::species::{self, SpeciesModel};

/// The leaf texture with every texel opaque: the whole card counts, as before the model.
fn whole_cards(model: &SpeciesModel) -> SpeciesModel {
    let mut out = model.clone();
    for t in &mut out.leaf_texture.texels {
        t[3] = 255;
    }
    out
}

/// Mean φ per channel over the given species-frame positions, each with its weight.
fn mean_fluence(light: &LbSpeciesLight, points: &[(glam::Vec3, f64)]) -> [f64; 3] {
    let mut sum = [0.0f64; 3];
    let mut total = 0.0;
    for &(p, w) in points {
        let v = light.sample(p, 0.0);
        for c in 0..3 {
            sum[c] += w * f64::from(v[c]);
        }
        total += w;
    }
    sum.map(|s| s / total)
}

fn fmt3(v: [f64; 3]) -> String {
    format!("{:.3} / {:.3} / {:.3}", v[0], v[1], v[2])
}

#[test]
#[ignore = "measurement for docs/lb-model.md §5.1; minutes of CPU; run with --ignored --nocapture"]
fn material_model_figures_per_preset() {
    // The beech demo's lights and lattice (64³); every preset with seed 1, as the demos use.
    let demo = sylva_core::demo::beech();
    let lights = SceneLights::from_scene(&demo);
    let base = demo.lighting.clone();
    let scene_albedo: [f32; 3] =
        std::array::from_fn(|c| base.leaf_reflectance[c] + base.leaf_transmittance[c]);
    println!(
        "lattice {}³, sun elevation {:.1}°, sky {:?}, ground {:?}",
        base.lattice_size, demo.sun.elevation_deg, lights.sky_radiance, lights.ground_albedo
    );
    for &preset in species::preset_names() {
        let def = SpeciesDef {
            name: preset.to_string(),
            procedural: Some(ProceduralRecipe {
                preset: preset.to_string(),
                seed: 1,
            }),
            mesh: None,
            gltf: None,
        };
        let model = species::load(&def).expect("preset loads");
        let material = SpeciesMaterial::of(&model);
        let optics = material.optics(&base).expect("texture optics are valid");
        // Leaf area: whole cards against their opaque parts.
        let vs = base.voxel_settings();
        let before_vox =
            voxel::voxelize(&model.mesh, &whole_cards(&model).leaf_texture, &vs).expect("voxel");
        let after_vox = voxel::voxelize(&model.mesh, &model.leaf_texture, &vs).expect("voxel");
        let card: f64 = before_vox.leaf_area_m2.iter().map(|&a| f64::from(a)).sum();
        let opaque: f64 = after_vox.leaf_area_m2.iter().map(|&a| f64::from(a)).sum();
        let share = opaque / card;
        assert!(
            (share - material.leaf_opaque_fraction).abs() < 0.01,
            "{preset}: voxelised opaque share {share} vs texture {}",
            material.leaf_opaque_fraction
        );
        println!(
            "{preset}: leaf texels opaque {:.3}, voxelised leaf area {:.1} of {:.1} m² ({share:.3}); \
             leaf R {}, T {}, R+T {}; bark albedo {}",
            material.leaf_opaque_fraction,
            opaque,
            card,
            fmt3(optics.leaf_reflectance),
            fmt3(optics.leaf_transmittance),
            fmt3(std::array::from_fn(|c| {
                optics.leaf_reflectance[c] + optics.leaf_transmittance[c]
            })),
            fmt3(optics.bark_albedo),
        );
        // The crown: every node that holds leaves with whole cards, counted once (`nodes`) and
        // weighted by the opaque leaf area there (`leaves`: φ averaged over the rendered leaves,
        // visibility aside).
        let frame = before_vox.frame;
        let dims = frame.dims();
        let (mut nodes, mut leaves) = (Vec::new(), Vec::new());
        for z in 0..dims.nz {
            for y in 0..dims.ny {
                for x in 0..dims.nx {
                    let i = dims.index(x, y, z);
                    let p = frame.node_position_m(x as u32, y as u32, z as u32);
                    if before_vox.medium.green[i] > 0.0 {
                        nodes.push((p, 1.0));
                    }
                    if after_vox.leaf_area_m2[i] > 0.0 {
                        leaves.push((p, f64::from(after_vox.leaf_area_m2[i])));
                    }
                }
            }
        }
        // One change at a time, from the model before (whole cards, the scene's R and T for
        // leaves, bark scattering like leaves) to the one material model (the defaults).
        let old_bark = LightingSettings {
            leaf_optics: LeafOptics::Scene,
            bark_albedo: Some(scene_albedo),
            ..base.clone()
        };
        let variants: [(&str, SpeciesModel, LightingSettings); 4] = [
            ("before", whole_cards(&model), old_bark.clone()),
            ("+ alpha coverage", model.clone(), old_bark.clone()),
            (
                "+ texture leaf optics",
                model.clone(),
                LightingSettings {
                    leaf_optics: LeafOptics::Texture,
                    ..old_bark.clone()
                },
            ),
            ("+ texture bark albedo (after)", model.clone(), base.clone()),
        ];
        let mut first: Option<([f64; 3], [f64; 3])> = None;
        let mut last = [0.0; 3];
        for (label, species_model, settings) in variants {
            let (light, stats) =
                LbSpeciesLight::solve(&species_model, &settings, &lights, &mut |_| {})
                    .expect("solves");
            assert!(
                stats.solves.iter().all(|s| s.report.converged),
                "{preset} {label}"
            );
            let (phi_nodes, phi_leaves) =
                (mean_fluence(&light, &nodes), mean_fluence(&light, &leaves));
            let (f_nodes, f_leaves) = *first.get_or_insert((phi_nodes, phi_leaves));
            let ratio =
                |a: [f64; 3], b: [f64; 3]| -> [f64; 3] { std::array::from_fn(|c| a[c] / b[c]) };
            println!(
                "  {label:<30} mean φ per leaf node {} (×{}), per opaque leaf area {} (×{}); \
                 voxelised in {:.2} s",
                fmt3(phi_nodes),
                fmt3(ratio(phi_nodes, f_nodes)),
                fmt3(phi_leaves),
                fmt3(ratio(phi_leaves, f_leaves)),
                stats.voxelize_s
            );
            assert!(phi_nodes
                .iter()
                .chain(&phi_leaves)
                .all(|v| v.is_finite() && *v > 0.0));
            last = phi_leaves;
        }
        let (_, before) = first.expect("four variants ran");
        assert!(
            (0..3).all(|c| (last[c] / before[c] - 1.0).abs() > 0.01),
            "{preset}: the model leaves the crown's light unchanged ({last:?} vs {before:?})"
        );
    }
}
