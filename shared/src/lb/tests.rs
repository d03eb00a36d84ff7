//! Validation tests of LB-SPEC §10, each named after its section and number (`spec_10_<n>_…`).
//! Slab tests are periodic in x and y (a 1 × 1 × N column stands for an infinite slab), open in
//! z, with the beam entering at z = 0; they run in f64 so that the spec's 6-digit numbers apply.

use super::lattice::{self, E, OPPOSITE, Q, W};
use super::optics::{self, AbsorptionMode, ScatterParams};
use super::solver::*;

fn params(sigma_a: f64, sigma_s: f64, g: f64) -> ScatterParams {
    ScatterParams {
        sigma_a,
        sigma_s,
        g,
    }
}

/// Reflectance, transmittance and absorptance of a slab of `n` full-density sites for a beam
/// entering at z = 0 along direction `m`.
struct Slab {
    r: f64,
    t: f64,
    a: f64,
    inflow: f64,
    report: SolveReport,
}

fn slab(n: usize, p: ScatterParams, mode: AbsorptionMode, m: usize, max_steps: u32) -> Slab {
    slab_with(n, p, mode, m, max_steps, Extinction::PerStep, 1.0)
}

fn slab_with(
    n: usize,
    p: ScatterParams,
    mode: AbsorptionMode,
    m: usize,
    max_steps: u32,
    ext: Extinction,
    d: f32,
) -> Slab {
    let dims = Dims {
        nx: 1,
        ny: 1,
        nz: n,
    };
    let medium = Medium::uniform(dims, d);
    let mut sources = Sources::default();
    sources.inflow[m] = 1.0;
    let config = SolverConfig {
        mode,
        extinction: ext,
        periodic: [true, true, false],
        max_steps,
        tolerance: 1e-13,
        energy_tolerance: 1e-11,
        check_interval: 16,
        warm_start: false,
    };
    let mut solver = Solver::<f64>::new(&medium, &ChannelOptics::single(p), &sources, &config)
        .expect("valid slab");
    let report = solver.run();
    let e = report.energy;
    Slab {
        r: e.outflow_faces[4] / e.inflow,
        t: e.outflow_faces[5] / e.inflow,
        a: e.absorbed / e.inflow,
        inflow: e.inflow,
        report,
    }
}

fn close(got: f64, want: f64, tol: f64, what: &str) {
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got}, want {want} ± {tol}"
    );
}

// ---- §10 T1 ---------------------------------------------------------------------------------

#[test]
fn spec_10_1_lattice_identities_hold() {
    let sw: f64 = W[1..].iter().sum();
    close(sw, 1.0, 1e-15, "Σw");
    for k in 0..3 {
        let first: f64 = (1..Q).map(|m| W[m] * f64::from(E[m][k])).sum();
        close(first, 0.0, 1e-15, "Σ w e");
        for l in 0..3 {
            let second: f64 = (1..Q).map(|m| W[m] * f64::from(E[m][k] * E[m][l])).sum();
            close(second, if k == l { 0.5 } else { 0.0 }, 1e-15, "Σ w e eᵀ");
        }
    }
    for m in 0..Q {
        assert_eq!(OPPOSITE[OPPOSITE[m]], m, "opposite is an involution");
        let (e, o) = (E[m], E[OPPOSITE[m]]);
        assert_eq!([e[0] + o[0], e[1] + o[1], e[2] + o[2]], [0, 0, 0]);
    }
    assert_eq!(
        E.iter()
            .filter(|e| e.iter().map(|v| v.abs()).sum::<i32>() == 1)
            .count(),
        6
    );
    assert_eq!(
        E.iter()
            .filter(|e| e.iter().map(|v| v.abs()).sum::<i32>() == 2)
            .count(),
        12
    );
}

// ---- §10 T2 ---------------------------------------------------------------------------------

#[test]
fn spec_10_2_reemit_columns_of_omega_sum_to_zero() {
    for &(sa, ss) in &[(0.0, 1.0), (0.3, 0.6), (0.9, 0.1), (0.05, 0.2), (0.5, 0.5)] {
        for &g in &[-1.0, -0.9, -0.5, -0.2, 0.0, 0.2, 0.5, 0.9, 1.0] {
            let omega = optics::collision_matrix(&params(sa, ss, g), AbsorptionMode::Reemit);
            for j in 0..Q {
                let s: f64 = (0..Q).map(|i| omega[i][j]).sum();
                assert!(
                    s.abs() <= 1e-15,
                    "column {j} of Ω({sa}, {ss}, {g}) sums to {s}"
                );
            }
        }
    }
}

#[test]
fn spec_10_2_sink_site_operator_loses_exactly_d_sigma_a() {
    // A = I + dΩ on a single site, applied by the solver: moving mass becomes (1 − dσ_a) Σ f.
    for &(sa, ss, g, d) in &[
        (0.3, 0.7, 0.0, 1.0f32),
        (0.1, 0.9, 0.5, 0.6),
        (0.2, 0.5, -1.0, 0.8),
        (0.4, 0.3, 0.9, 0.3),
    ] {
        let dims = Dims {
            nx: 1,
            ny: 1,
            nz: 1,
        };
        let config = SolverConfig {
            periodic: [true; 3],
            warm_start: false,
            ..SolverConfig::default()
        };
        let mut s = Solver::<f64>::new(
            &Medium::uniform(dims, d),
            &ChannelOptics::single(params(sa, ss, g)),
            &Sources::default(),
            &config,
        )
        .expect("valid");
        let mut total = 0.0;
        for m in 1..Q {
            let v = 0.1 + 0.37 * ((m * 7919) % 13) as f64;
            s.set_population(0, 0, 0, m, v);
            total += v;
        }
        s.step();
        let moving: f64 = (1..Q).map(|m| s.population(0, 0, 0, m)).sum();
        close(
            moving,
            (1.0 - f64::from(d) * sa) * total,
            1e-12 * total,
            "Sink moving mass",
        );
    }
}

// ---- §10 T3 ---------------------------------------------------------------------------------

#[test]
fn spec_10_3_hg_normalisation_constants_and_symmetry() {
    for &g in &[-0.9, -0.5, -0.2, 0.0, 0.2, 0.5, 0.9] {
        let p = optics::phase_matrix(g);
        for j in 1..Q {
            let s: f64 = (1..Q).map(|i| W[i] * p[i][j]).sum();
            assert!(
                (s - 1.0).abs() <= 1e-14,
                "Σ_i w_i p̂_ij = {s} for g = {g}, j = {j}"
            );
        }
    }
    let p0 = optics::phase_matrix(0.0);
    for i in 1..Q {
        for j in 1..Q {
            close(p0[i][j], 1.0, 1e-15, "p̂(g = 0)");
        }
    }
    close(
        optics::hg_normalisation(0.5, 1),
        1.14499,
        5e-6,
        "N_axis(0.5)",
    );
    close(
        optics::hg_normalisation(0.5, 7),
        0.99801,
        5e-6,
        "N_diag(0.5)",
    );
    close(
        optics::hg_normalisation(0.2, 1),
        1.00314,
        5e-6,
        "N_axis(0.2)",
    );
    close(
        optics::hg_normalisation(0.2, 7),
        0.99928,
        5e-6,
        "N_diag(0.2)",
    );
    close(
        optics::hg_normalisation(0.9, 1),
        15.96093,
        5e-5,
        "N_axis(0.9)",
    );
    close(
        optics::hg_normalisation(0.9, 7),
        8.06718,
        5e-5,
        "N_diag(0.9)",
    );
    for &g in &[0.2, 0.5, 0.9] {
        for j in [1, 7] {
            close(
                optics::hg_normalisation(g, j),
                optics::hg_normalisation(-g, j),
                1e-12,
                "N(g) = N(−g)",
            );
        }
    }
    // p̂ depends only on n̂_i·n̂_j and the class of j.
    let p = optics::phase_matrix(0.5);
    for i in 1..Q {
        for j in 1..Q {
            for k in 1..Q {
                for l in 1..Q {
                    let same_class = lattice::class(j) == lattice::class(l);
                    let ci = lattice::dot(lattice::unit(i), lattice::unit(j));
                    let ck = lattice::dot(lattice::unit(k), lattice::unit(l));
                    if same_class && (ci - ck).abs() < 1e-12 {
                        close(p[i][j], p[k][l], 1e-13, "p̂ by cosine and class");
                    }
                }
            }
        }
    }
}

// ---- §10 T4 ---------------------------------------------------------------------------------

#[test]
fn spec_10_4_momentum_relaxes_at_sigma_t_isotropic_and_kappa_for_hg() {
    for &(sa, ss) in &[(0.3, 0.6), (0.0, 1.0), (0.5, 0.2)] {
        let (ka, kd) = optics::momentum_relaxation(&params(sa, ss, 0.0));
        close(ka, -(sa + ss), 1e-14, "κ_axis isotropic");
        close(kd, -(sa + ss), 1e-14, "κ_diag isotropic");
    }
    let (ka, kd) = optics::momentum_relaxation(&params(0.3, 0.7, 0.5));
    close(ka, -0.542510, 1e-6, "κ_axis");
    close(kd, -0.689012, 1e-6, "κ_diag");
    // Σ_i Ω_ij e_i is parallel to e_j.
    let omega = optics::collision_matrix(&params(0.3, 0.7, 0.5), AbsorptionMode::Reemit);
    for j in 1..Q {
        let mut s = [0.0; 3];
        for i in 1..Q {
            for k in 0..3 {
                s[k] += omega[i][j] * f64::from(E[i][k]);
            }
        }
        let ej = lattice::e_f64(j);
        let kappa = lattice::dot(s, ej) / lattice::dot(ej, ej);
        for k in 0..3 {
            close(s[k], kappa * ej[k], 1e-13, "parallel current");
        }
    }
}

#[test]
fn spec_10_2_sample_isotropic_matrix_entries_match() {
    let o = optics::collision_matrix(&params(0.3, 0.6, 0.0), AbsorptionMode::Reemit);
    let want = [
        (0, 0, -1.0),
        (0, 1, 0.3),
        (1, 0, 1.0 / 12.0),
        (7, 0, 1.0 / 24.0),
        (1, 1, -0.85),
        (1, 2, 0.05),
        (1, 7, 0.05),
        (7, 7, -0.875),
        (7, 1, 0.025),
    ];
    for (i, j, v) in want {
        close(o[i][j], v, 1e-12, &format!("Ω_{i}{j}"));
    }
}

// ---- §10 T8 ---------------------------------------------------------------------------------

#[test]
fn spec_10_8_beer_lambert_axis_and_diagonal_beams() {
    let s = slab(40, params(0.1, 0.0, 0.0), AbsorptionMode::Sink, 5, 2000);
    close(s.t, 0.014781, 5e-7, "T axis N = 40");
    close(0.9f64.powi(40), 0.014781, 5e-7, "(1 − σ_a)^N");
    let s = slab(20, params(0.1, 0.0, 0.0), AbsorptionMode::Sink, 15, 2000);
    close(s.t, 0.121577, 5e-7, "T diagonal (0,1,1) N = 20");
    // Per-direction extinction: both follow exp(−κ · length) with κ = −ln(1 − σ_t) per λ.
    let kappa = -(0.9f64).ln();
    let s = slab_with(
        20,
        params(0.1, 0.0, 0.0),
        AbsorptionMode::Sink,
        15,
        2000,
        Extinction::PerDirection,
        1.0,
    );
    close(
        s.t,
        (-kappa * 20.0 * std::f64::consts::SQRT_2).exp(),
        1e-9,
        "diagonal, per-direction extinction",
    );
    let s = slab_with(
        40,
        params(0.1, 0.0, 0.0),
        AbsorptionMode::Sink,
        5,
        2000,
        Extinction::PerDirection,
        1.0,
    );
    close(
        s.t,
        (-kappa * 40.0).exp(),
        1e-9,
        "axis, per-direction extinction",
    );
}

#[test]
fn spec_10_8_beam_population_decays_by_one_minus_d_sigma_a_per_site() {
    let dims = Dims {
        nx: 1,
        ny: 1,
        nz: 30,
    };
    let d = 0.6f32;
    let config = SolverConfig {
        periodic: [true, true, false],
        warm_start: false,
        tolerance: 1e-14,
        energy_tolerance: 1e-12,
        ..SolverConfig::default()
    };
    let mut sources = Sources::default();
    sources.inflow[5] = 2.0;
    let mut s = Solver::<f64>::new(
        &Medium::uniform(dims, d),
        &ChannelOptics::single(params(0.25, 0.0, 0.0)),
        &sources,
        &config,
    )
    .expect("valid");
    s.run();
    for z in 0..30 {
        let want = 2.0 * (1.0 - f64::from(d) * 0.25).powi(z as i32 + 1);
        close(
            s.population(0, 0, z, 5),
            want,
            1e-12,
            "beam population after site z",
        );
    }
}

// ---- §10 T9 ---------------------------------------------------------------------------------

#[test]
fn spec_10_9_reemit_loses_nothing() {
    let s = slab(
        40,
        params(0.1, 0.0, 0.0),
        AbsorptionMode::Reemit,
        5,
        200_000,
    );
    assert!(s.report.converged, "{:?}", s.report);
    close(s.r, 0.677966, 2e-6, "R");
    close(s.t, 0.322034, 2e-6, "T");
    close(s.r + s.t, 1.0, 1e-9, "R + T");
}

// ---- §10 T10 --------------------------------------------------------------------------------

#[test]
fn spec_10_10_gamblers_ruin_normal_and_diagonal_incidence() {
    for &(n, want) in &[(16usize, 0.058824), (64, 0.015385)] {
        for m in [5usize, 11, 15] {
            let s = slab(n, params(0.0, 1.0, 0.0), AbsorptionMode::Sink, m, 400_000);
            assert!(s.report.converged, "N = {n}, m = {m}: {:?}", s.report);
            close(s.t, want, 1e-6, &format!("T, N = {n}, direction {m}"));
            close(s.t, 1.0 / (n as f64 + 1.0), 1e-9, "T = 1/(N+1)");
            close(s.r, n as f64 / (n as f64 + 1.0), 1e-9, "R = N/(N+1)");
        }
    }
    // Any σ_a split at σ_t = 1 in Reemit gives the same answer.
    let s = slab(
        16,
        params(0.4, 0.6, 0.0),
        AbsorptionMode::Reemit,
        5,
        400_000,
    );
    close(s.t, 1.0 / 17.0, 1e-9, "Reemit σ_a = 0.4");
}

// ---- §10 T11 --------------------------------------------------------------------------------

#[test]
fn spec_10_11_energy_balance_slab_64() {
    let rows = [
        (
            0.0,
            1.0,
            0.5,
            AbsorptionMode::Reemit,
            0.945746,
            0.054254,
            0.0,
        ),
        (
            0.3,
            0.7,
            0.5,
            AbsorptionMode::Reemit,
            0.964532,
            0.035468,
            0.0,
        ),
        (
            0.0,
            0.2,
            0.0,
            AbsorptionMode::Reemit,
            0.876712,
            0.123288,
            0.0,
        ),
        (0.3, 0.7, 0.0, AbsorptionMode::Sink, 0.292221, 0.0, 0.707779),
        (0.1, 0.9, 0.5, AbsorptionMode::Sink, 0.275254, 0.0, 0.724746),
    ];
    for (sa, ss, g, mode, r, t, a) in rows {
        let s = slab(64, params(sa, ss, g), mode, 5, 400_000);
        assert!(s.report.converged, "{sa} {ss} {g} {mode:?}: {:?}", s.report);
        close(s.r, r, 2e-6, &format!("R ({sa}, {ss}, {g}, {mode:?})"));
        close(s.t, t, 2e-6, &format!("T ({sa}, {ss}, {g}, {mode:?})"));
        close(s.a, a, 2e-6, &format!("A ({sa}, {ss}, {g}, {mode:?})"));
        close(s.r + s.t + s.a, 1.0, 1e-8, "In = R + T + A");
        assert!(s.inflow > 0.0);
    }
}

// ---- §10 T12 --------------------------------------------------------------------------------

#[test]
fn spec_10_12_brown_wall_reflects_one_minus_sigma_a() {
    for &sa in &[0.3, 0.0, 0.75] {
        let s = slab(8, params(sa, 1.0 - sa, -1.0), AbsorptionMode::Sink, 5, 1000);
        close(s.r, 1.0 - sa, 1e-12, "R");
        close(s.t, 0.0, 1e-15, "T");
    }
}

// ---- §10 T13 --------------------------------------------------------------------------------

#[test]
fn spec_10_13_empty_lattice_passes_inflow_unchanged_after_n_steps() {
    let n = 12;
    let dims = Dims::cube(n);
    let mut sources = Sources::default();
    for m in 1..Q {
        sources.inflow[m] = 0.5 + m as f64 * 0.01;
    }
    let config = SolverConfig {
        warm_start: false,
        ..SolverConfig::default()
    };
    let mut s = Solver::<f64>::new(
        &Medium::empty(dims),
        &ChannelOptics::single(params(0.3, 0.6, 0.4)),
        &sources,
        &config,
    )
    .expect("valid");
    for step in 1..=n {
        s.step();
        // After `step` steps, direction 5 (+z) has filled exactly z < step.
        for z in 0..n {
            let want = if z < step { sources.inflow[5] } else { 0.0 };
            assert_eq!(s.population(3, 4, z, 5), want, "step {step}, z {z}");
        }
    }
    for x in 0..n {
        for y in 0..n {
            for z in 0..n {
                for m in 1..Q {
                    assert_eq!(
                        s.population(x, y, z, m),
                        sources.inflow[m],
                        "f_{m} at ({x},{y},{z})"
                    );
                }
            }
        }
    }
    let e = s.step();
    close(e.residual(), 0.0, 1e-15, "energy balance of free streaming");
}

// ---- §10 T14 --------------------------------------------------------------------------------

#[test]
fn spec_10_14_reemit_steady_state_does_not_depend_on_sigma_a() {
    for &sa in &[0.0, 0.3] {
        let s = slab(
            64,
            params(sa, 1.0 - sa, 0.0),
            AbsorptionMode::Reemit,
            5,
            400_000,
        );
        assert!(s.report.converged);
        close(s.r, 0.984615, 1e-6, "R");
        close(s.t, 0.015385, 1e-6, "T");
    }
}

// ---- §10 T19 --------------------------------------------------------------------------------

#[test]
fn spec_10_19_parameter_mapping() {
    let p = ScatterParams::from_leaf(0.1, 0.1, 1.0).expect("valid");
    close(p.g, 0.0, 1e-15, "T = R → g = 0");
    close(p.sigma_a + p.sigma_s, 1.0, 1e-15, "σ_a + σ_s = 1");
    for &(r, t) in &[(0.055, 0.038), (0.114, 0.107), (0.042, 0.004)] {
        let p = ScatterParams::from_leaf(r, t, 1.0).expect("valid");
        let (fs, bs) = (2.0 * t / (t + r), 2.0 * r / (t + r));
        close(fs + bs, 2.0, 1e-15, "fs + bs = 2");
        close(p.g, (fs - bs) / 2.0, 1e-15, "g = (fs − bs)/2");
        close(p.sigma_a + p.sigma_s, 1.0, 1e-15, "σ_t = 1 at d = 1");
        close(p.sigma_a, 1.0 - r - t, 1e-15, "σ_a = A");
    }
    // The §7 table, rounded as printed.
    let g = |r: f64, t: f64| ScatterParams::from_leaf(r, t, 1.0).expect("valid").g;
    close(g(0.055, 0.038), -0.183, 1e-3, "g_R");
    close(g(0.114, 0.107), -0.032, 1e-3, "g_G");
    close(g(0.042, 0.004), -0.826, 1e-3, "g_B");
    // Brown → exact bounce-back.
    let b = ScatterParams::brown(0.2);
    assert!(matches!(
        optics::ScatterKernel::new(&b),
        optics::ScatterKernel::BounceBack
    ));
    let o = optics::collision_matrix(&b, AbsorptionMode::Sink);
    for j in 1..Q {
        close(o[OPPOSITE[j]][j], 0.2, 1e-15, "Ω_j̄j = σ_s");
    }
}
