//! Validation tests of lb-model §10, each named after its section and number (`spec_10_<n>_…`).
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
        max_sweeps: 0,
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

// ---- kernel against the dense reference -----------------------------------------------------

#[test]
fn solver_collision_equals_one_plus_d_omega_for_every_kernel_and_mode() {
    for &(sa, ss, g) in &[
        (0.3, 0.6, 0.0),
        (0.1, 0.9, 0.5),
        (0.2, 0.7, -0.4),
        (0.3, 0.5, -1.0),
        (0.2, 0.3, 1.0),
        (0.4, 0.0, 0.0),
    ] {
        for mode in [AbsorptionMode::Reemit, AbsorptionMode::Sink] {
            let d = 0.7f32;
            let p = params(sa, ss, g);
            let dims = Dims {
                nx: 1,
                ny: 1,
                nz: 1,
            };
            let config = SolverConfig {
                mode,
                periodic: [true; 3],
                warm_start: false,
                ..SolverConfig::default()
            };
            let mut s = Solver::<f64>::new(
                &Medium::uniform(dims, d),
                &ChannelOptics::single(p),
                &Sources::default(),
                &config,
            )
            .expect("valid");
            let f: Vec<f64> = (0..Q).map(|m| 0.2 + ((m * 37) % 11) as f64 * 0.1).collect();
            for (m, &v) in f.iter().enumerate() {
                s.set_population(0, 0, 0, m, v);
            }
            s.step();
            let omega = optics::collision_matrix(&p, mode);
            for i in 1..Q {
                let want = f[i] + f64::from(d) * (0..Q).map(|j| omega[i][j] * f[j]).sum::<f64>();
                close(
                    s.population(0, 0, 0, i),
                    want,
                    1e-13,
                    &format!("post_{i} ({sa},{ss},{g},{mode:?})"),
                );
            }
            if mode == AbsorptionMode::Reemit {
                let want = f[0] + f64::from(d) * (0..Q).map(|j| omega[0][j] * f[j]).sum::<f64>();
                close(s.population(0, 0, 0, 0), want, 1e-13, "post_0");
            }
        }
    }
}

// ---- §10 T5, T6: exact moment recursion on an infinite lattice ------------------------------

/// Zeroth, first and second spatial moments per direction of a pulse on an infinite homogeneous
/// lattice, advanced exactly: collide (moments transform with A = I + Ω), then stream.
struct Moments {
    a: [[f64; Q]; Q],
    m: [f64; Q],
    x: [[f64; 3]; Q],
    s: [[[f64; 3]; 3]; Q],
}

impl Moments {
    fn new(p: ScatterParams, mode: AbsorptionMode) -> Self {
        let omega = optics::collision_matrix(&p, mode);
        let mut a = omega;
        for (i, row) in a.iter_mut().enumerate() {
            row[i] += 1.0;
        }
        let mut m = [0.0; Q];
        m[0] = p.sigma_a / (1.0 + p.sigma_a);
        for k in 1..Q {
            m[k] = W[k] / (1.0 + p.sigma_a);
        }
        if mode == AbsorptionMode::Sink {
            m[0] = 0.0;
        }
        Self {
            a,
            m,
            x: [[0.0; 3]; Q],
            s: [[[0.0; 3]; 3]; Q],
        }
    }

    fn step(&mut self) {
        let mut m = [0.0; Q];
        let mut x = [[0.0; 3]; Q];
        let mut s = [[[0.0; 3]; 3]; Q];
        for i in 0..Q {
            for j in 0..Q {
                let aij = self.a[i][j];
                if aij == 0.0 {
                    continue;
                }
                m[i] += aij * self.m[j];
                for k in 0..3 {
                    x[i][k] += aij * self.x[j][k];
                    for l in 0..3 {
                        s[i][k][l] += aij * self.s[j][k][l];
                    }
                }
            }
        }
        for i in 1..Q {
            let e = lattice::e_f64(i);
            for k in 0..3 {
                for l in 0..3 {
                    s[i][k][l] += e[k] * x[i][l] + x[i][k] * e[l] + e[k] * e[l] * m[i];
                }
            }
            for k in 0..3 {
                x[i][k] += e[k] * m[i];
            }
        }
        self.m = m;
        self.x = x;
        self.s = s;
    }

    /// Normalised second moment tensor ⟨r_k r_l⟩ over the counted directions.
    fn second(&self, include_rest: bool) -> [[f64; 3]; 3] {
        let start = if include_rest { 0 } else { 1 };
        let mass: f64 = self.m[start..].iter().sum();
        let mut out = [[0.0; 3]; 3];
        for i in start..Q {
            for k in 0..3 {
                for l in 0..3 {
                    out[k][l] += self.s[i][k][l] / mass;
                }
            }
        }
        out
    }

    fn msd(&self, include_rest: bool) -> f64 {
        let s = self.second(include_rest);
        s[0][0] + s[1][1] + s[2][2]
    }
}

fn diffusion_coefficient(p: ScatterParams, mode: AbsorptionMode) -> f64 {
    let mut mo = Moments::new(p, mode);
    let include_rest = mode == AbsorptionMode::Reemit;
    for _ in 0..600 {
        mo.step();
    }
    let before = mo.msd(include_rest);
    mo.step();
    (mo.msd(include_rest) - before) / 6.0
}

#[test]
fn spec_10_5_diffusion_coefficient_matches_the_slide_formula() {
    let table = [
        (0.0, 1.0, 0.250000),
        (0.0, 0.5, 0.750000),
        (0.1, 0.5, 0.530303),
        (0.3, 0.7, 0.192308),
        (0.5, 0.5, 0.166667),
        (0.9, 0.1, 0.131579),
        (0.05, 0.2, 1.666667),
    ];
    for (sa, ss, want) in table {
        let d = diffusion_coefficient(params(sa, ss, 0.0), AbsorptionMode::Reemit);
        let st: f64 = sa + ss;
        let formula = (2.0 / st - 1.0) / (4.0 * (1.0 + sa));
        close(d, want, 1e-6, &format!("D({sa}, {ss})"));
        close(d, formula, 1e-9, "slide formula");
    }
}

#[test]
fn spec_10_5_sink_diffusion_coefficient_matches_d_s() {
    for (sa, ss, want) in [
        (0.1, 0.5, 0.65),
        (0.05, 0.2, 2.125),
        (0.0, 1.0, 0.25),
        (0.3, 0.7, 0.25),
    ] {
        let d = diffusion_coefficient(params(sa, ss, 0.0), AbsorptionMode::Sink);
        let formula = (2.0 * (1.0 - sa) - ss) / (4.0 * ss);
        close(d, want, 1e-9, &format!("D_s({sa}, {ss})"));
        close(d, formula, 1e-9, "D_s formula");
    }
}

#[test]
fn spec_10_5_anisotropic_diffusion_coefficients() {
    let table = [
        (0.1, 0.9, 0.3, 0.393961),
        (0.1, 0.9, 0.6, 0.886474),
        (0.1, 0.9, -0.3, 0.131937),
        (0.1, 0.9, -1.0, 0.011962),
        (0.6, 0.4, 0.4, 0.215726),
    ];
    for (sa, ss, g, want) in table {
        let d = diffusion_coefficient(params(sa, ss, g), AbsorptionMode::Reemit);
        close(d, want, 1e-6, &format!("D({sa}, {ss}, {g})"));
    }
}

#[test]
fn spec_10_6_spread_is_isotropic() {
    for p in [
        params(0.0, 1.0, 0.0),
        params(0.1, 0.5, 0.0),
        params(0.1, 0.9, 0.6),
        params(0.3, 0.7, -0.5),
    ] {
        let mut mo = Moments::new(p, AbsorptionMode::Reemit);
        for t in 0..200 {
            mo.step();
            let s = mo.second(true);
            let tr = s[0][0] + s[1][1] + s[2][2];
            for k in 0..3 {
                close(
                    s[k][k],
                    tr / 3.0,
                    1e-10 * tr.max(1.0),
                    &format!("⟨x_k²⟩ at t = {t}"),
                );
                for l in 0..3 {
                    if k != l {
                        close(s[k][l], 0.0, 1e-10 * tr.max(1.0), "⟨x y⟩");
                    }
                }
            }
        }
    }
}

#[test]
fn spec_10_5_lattice_pulse_msd_equals_the_exact_recursion() {
    // The solver's own kernel on a periodic 41³ lattice, before the pulse can wrap.
    let p = params(0.1, 0.5, 0.5);
    let n = 41;
    let c = 20;
    let dims = Dims::cube(n);
    let config = SolverConfig {
        mode: AbsorptionMode::Reemit,
        periodic: [true; 3],
        warm_start: false,
        ..SolverConfig::default()
    };
    let mut s = Solver::<f64>::new(
        &Medium::uniform(dims, 1.0),
        &ChannelOptics::single(p),
        &Sources::default(),
        &config,
    )
    .expect("valid");
    let mut mo = Moments::new(p, AbsorptionMode::Reemit);
    for m in 0..Q {
        s.set_population(c, c, c, m, mo.m[m]);
    }
    // The solver's state is post-collision: its first step only streams the pulse. Give the
    // recursion an identity collision for that first step, then the real one. Collision keeps the
    // mass of every site in reemit mode, so site masses give the same MSD before and after it.
    let a_full = mo.a;
    mo.a = [[0.0; Q]; Q];
    for (i, row) in mo.a.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    mo.step();
    mo.a = a_full;
    s.step();
    for t in 1..18 {
        let (mut mass, mut sum) = (0.0, 0.0);
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let r2 = [x, y, z]
                        .iter()
                        .map(|&v| (v as f64 - c as f64).powi(2))
                        .sum::<f64>();
                    let rho = s.site_mass(x, y, z);
                    mass += rho;
                    sum += rho * r2;
                }
            }
        }
        let want = mo.msd(true);
        close(
            sum / mass,
            want,
            1e-9 * want.max(1.0),
            &format!("MSD at t = {t}"),
        );
        mo.step();
        s.step();
    }
}

// ---- §10 T7 ---------------------------------------------------------------------------------

/// Steady state of an open 40³ box of uniform full density with one photon per step injected
/// isotropically at the centre; returns ρ along a lattice ray from the centre.
fn greens_function(
    p: ScatterParams,
    ray: [usize; 3],
    ks: std::ops::RangeInclusive<usize>,
) -> Vec<(f64, f64)> {
    let n = 40;
    let c = 20;
    let dims = Dims::cube(n);
    let mut weights = [0.0; Q];
    weights[1..].copy_from_slice(&W[1..]);
    let sources = Sources {
        volume: vec![VolumeSource {
            sites: vec![(dims.index(c, c, c), 1.0)],
            weights,
        }],
        ..Sources::default()
    };
    let config = SolverConfig {
        mode: AbsorptionMode::Reemit,
        tolerance: 1e-7,
        energy_tolerance: 1e-5,
        warm_start: false,
        max_steps: 20_000,
        ..SolverConfig::default()
    };
    let mut s = Solver::<f32>::new(
        &Medium::uniform(dims, 1.0),
        &ChannelOptics::single(p),
        &sources,
        &config,
    )
    .expect("valid");
    let report = s.run();
    assert!(report.converged, "{report:?}");
    let len = (ray.iter().map(|&v| (v * v) as f64).sum::<f64>()).sqrt();
    ks.map(|k| {
        let r = k as f64 * len;
        (
            r,
            s.site_mass(c + k * ray[0], c + k * ray[1], c + k * ray[2]),
        )
    })
    .collect()
}

/// Least-squares fit of ρ = a/r + b; returns a.
fn fit_a(samples: &[(f64, f64)]) -> f64 {
    let n = samples.len() as f64;
    let (mut su, mut sv, mut suu, mut suv) = (0.0, 0.0, 0.0, 0.0);
    for &(r, rho) in samples {
        let u = 1.0 / r;
        su += u;
        sv += rho;
        suu += u * u;
        suv += u * rho;
    }
    (n * suv - su * sv) / (n * suu - su * su)
}

#[test]
#[allow(clippy::approx_constant)] // 0.3180 is the spec's fitted value, not 1/π
fn spec_10_7_point_source_greens_function_matches_one_over_4_pi_d() {
    let p = params(0.0, 1.0, 0.0);
    let want = 1.0 / (4.0 * std::f64::consts::PI * 0.25);
    let axis = fit_a(&greens_function(p, [1, 0, 0], 4..=10));
    let face = fit_a(&greens_function(p, [1, 1, 0], 3..=7));
    // Along the body diagonal the spec's "r = 3..7" counts lattice steps k (r = k√3).
    let body = fit_a(&greens_function(p, [1, 1, 1], 3..=7));
    close(axis, 0.3194, 2e-4, "a along the axis");
    close(face, 0.3193, 2e-4, "a along a face diagonal");
    close(body, 0.3180, 5e-4, "a along the body diagonal");
    for a in [axis, face, body] {
        assert!(
            (a / want - 1.0).abs() < 0.004,
            "within 0.4 % of 1/(4πD): {a}"
        );
    }
}

#[test]
fn spec_10_7_greens_function_off_lattice_directions_for_sigma_t_below_one() {
    for (sa, ss, want_fit, want_theory) in [(0.0, 0.5, 0.1008, 0.1061), (0.2, 0.6, 0.2507, 0.2546)]
    {
        let a = fit_a(&greens_function(params(sa, ss, 0.0), [1, 1, 1], 3..=7));
        let st: f64 = sa + ss;
        let d = (2.0 / st - 1.0) / (4.0 * (1.0 + sa));
        close(
            1.0 / (4.0 * std::f64::consts::PI * d),
            want_theory,
            1e-4,
            "1/(4πD)",
        );
        close(
            a,
            want_fit,
            3e-4,
            &format!("a along (1,1,1) for ({sa}, {ss})"),
        );
    }
}

// ---- §10 T15 --------------------------------------------------------------------------------

/// A lumpy, asymmetric 12³ medium with some brown sites.
fn lumpy_medium(n: usize) -> Medium {
    let dims = Dims::cube(n);
    let mut m = Medium::empty(dims);
    m.brown = vec![0.0; dims.sites()];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let h = (x * 73 + y * 151 + z * 283 + x * y * 7) % 17;
                let i = dims.index(x, y, z);
                if h < 6 {
                    m.green[i] = 0.15 * h as f32;
                } else if h == 9 {
                    m.brown[i] = 0.5;
                    m.green[i] = 0.2;
                }
            }
        }
    }
    m
}

fn run_steps(
    medium: &Medium,
    optics: &ChannelOptics,
    sources: &Sources,
    config: &SolverConfig,
    steps: usize,
) -> Vec<f64> {
    let mut s = Solver::<f64>::new(medium, optics, sources, config).expect("valid");
    for _ in 0..steps {
        s.step();
    }
    s.phi().to_vec()
}

fn scaled(inflow: [f64; Q], k: f64) -> [f64; Q] {
    inflow.map(|v| v * k)
}

#[test]
fn spec_10_15_solution_is_linear_in_the_inflow() {
    use super::boundary::{self, SkyMode};
    use super::sun::SunForm;
    let medium = lumpy_medium(12);
    let optics = ChannelOptics {
        green: params(0.3, 0.6, 0.4),
        brown: ScatterParams::brown(0.2),
    };
    let config = SolverConfig {
        warm_start: false,
        ..SolverConfig::default()
    };
    let travel = [0.3, -0.2, -(1.0f64 - 0.13).sqrt()];
    let sun = boundary::sun_inflow(SunForm::Split, travel, 2.0);
    let sky = boundary::sky_inflow(0.4, SkyMode::Hemisphere);
    let with = |inflow: [f64; Q]| Sources {
        inflow,
        ground_albedo: 0.3,
        volume: Vec::new(),
    };
    let steps = 60;
    let both = run_steps(
        &medium,
        &optics,
        &with(boundary::add(sun, sky)),
        &config,
        steps,
    );
    let only_sun = run_steps(&medium, &optics, &with(sun), &config, steps);
    let only_sky = run_steps(&medium, &optics, &with(sky), &config, steps);
    let tripled = run_steps(
        &medium,
        &optics,
        &with(scaled(boundary::add(sun, sky), 2.5)),
        &config,
        steps,
    );
    for i in 0..both.len() {
        close(
            both[i],
            only_sun[i] + only_sky[i],
            1e-12 * both[i].max(1.0),
            "superposition",
        );
        close(
            tripled[i],
            2.5 * both[i],
            1e-12 * both[i].max(1.0),
            "scaling",
        );
    }
    assert!(both.iter().any(|&v| v > 0.0));
}

// ---- §10 T16 --------------------------------------------------------------------------------

#[test]
fn spec_10_16_rotating_or_mirroring_medium_and_sun_permutes_the_solution() {
    use super::boundary;
    use super::lattice::LatticeSymmetry;
    use super::sun::SunForm;
    let n = 12;
    let medium = lumpy_medium(n);
    let dims = medium.dims;
    let optics = ChannelOptics {
        green: params(0.2, 0.7, 0.5),
        brown: ScatterParams::brown(0.3),
    };
    let travel = [0.5f64, 0.3, -0.81];
    let len = lattice::dot(travel, travel).sqrt();
    let travel = travel.map(|v| v / len);
    let map = |sym: &LatticeSymmetry, x: usize, y: usize, z: usize| {
        let v = [
            2 * x as i32 - (n as i32 - 1),
            2 * y as i32 - (n as i32 - 1),
            2 * z as i32 - (n as i32 - 1),
        ];
        let w = sym.apply(v);
        let back = |c: i32| ((c + n as i32 - 1) / 2) as usize;
        (back(w[0]), back(w[1]), back(w[2]))
    };
    for (sym, ground) in [
        (LatticeSymmetry::ROT_Z_90, 0.25),
        (LatticeSymmetry::ROT_X_90, 0.0),
        (LatticeSymmetry::MIRROR_X, 0.25),
    ] {
        let mut rotated = Medium::empty(dims);
        rotated.brown = vec![0.0; dims.sites()];
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let (a, b, c) = map(&sym, x, y, z);
                    rotated.green[dims.index(a, b, c)] = medium.green[dims.index(x, y, z)];
                    rotated.brown[dims.index(a, b, c)] = medium.brown[dims.index(x, y, z)];
                }
            }
        }
        let inflow = boundary::add(
            boundary::sun_inflow(SunForm::Split, travel, 1.5),
            boundary::sky_inflow(0.3, super::boundary::SkyMode::Sphere),
        );
        let rotated_inflow = boundary::add(
            boundary::sun_inflow(SunForm::Split, sym.apply_f64(travel), 1.5),
            boundary::sky_inflow(0.3, super::boundary::SkyMode::Sphere),
        );
        let config = SolverConfig {
            warm_start: false,
            ..SolverConfig::default()
        };
        let a = run_steps(
            &medium,
            &optics,
            &Sources {
                inflow,
                ground_albedo: ground,
                volume: Vec::new(),
            },
            &config,
            50,
        );
        let b = run_steps(
            &rotated,
            &optics,
            &Sources {
                inflow: rotated_inflow,
                ground_albedo: ground,
                volume: Vec::new(),
            },
            &config,
            50,
        );
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let (p, q, r) = map(&sym, x, y, z);
                    let (u, v) = (a[dims.index(x, y, z)], b[dims.index(p, q, r)]);
                    close(
                        v,
                        u,
                        1e-12 * u.max(1.0),
                        &format!("{sym:?} at ({x},{y},{z})"),
                    );
                }
            }
        }
    }
}

#[test]
fn split_sun_carries_the_exact_flux_vector() {
    use super::sun::{beam_fluxes, SunForm};
    for d in [
        [0.3f64, -0.5, -0.8],
        [0.0, 0.0, -1.0],
        [0.7, 0.7, -0.1],
        [-0.2, 0.9, -0.4],
    ] {
        let l = lattice::dot(d, d).sqrt();
        let d = d.map(|v| v / l);
        let mut j = [0.0; 3];
        for (m, f) in beam_fluxes(SunForm::Split, d, 1.7) {
            let u = lattice::unit(m);
            for k in 0..3 {
                j[k] += f * u[k];
            }
            assert!(f > 0.0);
        }
        for k in 0..3 {
            close(j[k], 1.7 * d[k], 1e-12, "flux vector");
        }
    }
}

#[test]
fn lambertian_ground_reflects_albedo_times_the_downward_flux() {
    use super::boundary::{sky_inflow, SkyMode};
    let dims = Dims {
        nx: 1,
        ny: 1,
        nz: 8,
    };
    let sources = Sources {
        inflow: sky_inflow(0.7, SkyMode::Hemisphere),
        ground_albedo: 0.3,
        volume: Vec::new(),
    };
    let config = SolverConfig {
        periodic: [true, true, false],
        warm_start: false,
        tolerance: 1e-13,
        energy_tolerance: 1e-12,
        ..SolverConfig::default()
    };
    let mut s = Solver::<f64>::new(
        &Medium::empty(dims),
        &ChannelOptics::single(params(0.2, 0.5, 0.0)),
        &sources,
        &config,
    )
    .expect("valid");
    let r = s.run();
    assert!(r.converged);
    let down = r.energy.outflow_faces[4];
    let up = r.energy.outflow_faces[5];
    close(up / down, 0.3, 1e-12, "reflected / incident flux");
    // In a periodic column only the downward sky directions enter; every upward direction
    // carries the reflected light with the Lambertian lattice weights w_m/|e_m|, normalised so
    // that the upward flux is a·E_down.
    let e_down: f64 = (1..Q)
        .filter(|&m| E[m][2] < 0)
        .map(|m| sources.inflow[m] * f64::from(-E[m][2]))
        .sum();
    let phi_sky: f64 = (1..Q)
        .filter(|&m| E[m][2] < 0)
        .map(|m| lattice::length(m) * sources.inflow[m])
        .sum();
    let phi = s.phi()[0];
    let want = phi_sky
        + 0.3 * e_down * (1..Q).filter(|&m| E[m][2] > 0).map(|m| W[m]).sum::<f64>()
            / (1..Q)
                .filter(|&m| E[m][2] > 0)
                .map(|m| W[m] * f64::from(E[m][2]) / lattice::length(m))
                .sum::<f64>();
    close(phi, want, 1e-9, "φ with ground");
}

// ---- Transport sweeps: the warm start of §4.5 as a better iteration (§11) --------------------

/// A crown-like open box (not a cube, large enough for the parallel paths): lumpy green density
/// with brown sites, empty margins, sky plus a split sun, a ground, and a small volume source.
fn crown_problem() -> (Medium, Sources) {
    use super::boundary::{self, SkyMode};
    use super::sun::SunForm;
    let dims = Dims {
        nx: 30,
        ny: 24,
        nz: 26,
    };
    let mut m = Medium::empty(dims);
    m.brown = vec![0.0; dims.sites()];
    for z in 2..dims.nz - 3 {
        for y in 3..dims.ny - 2 {
            for x in 2..dims.nx - 4 {
                let h = (x * 73 + y * 151 + z * 283 + x * y * 7) % 17;
                let i = dims.index(x, y, z);
                if h < 6 {
                    m.green[i] = 0.16 * h as f32;
                } else if h == 9 {
                    m.brown[i] = 0.6;
                    m.green[i] = 0.3;
                }
            }
        }
    }
    let travel = [0.35, -0.25, -(1.0f64 - 0.185).sqrt()];
    let sources = Sources {
        inflow: boundary::add(
            boundary::sun_inflow(SunForm::Split, travel, 2.0),
            boundary::sky_inflow(0.4, SkyMode::Hemisphere),
        ),
        ground_albedo: 0.25,
        volume: vec![VolumeSource {
            sites: vec![(dims.index(15, 12, 13), 0.5), (dims.index(3, 20, 1), 0.2)],
            weights: W,
        }],
    };
    (m, sources)
}

/// The materials the sweeps must handle: each in-scatter kernel, per-step and per-direction
/// extinction.
fn sweep_cases() -> Vec<(&'static str, ChannelOptics, Extinction)> {
    let leaf = |g: f64| ChannelOptics {
        green: params(0.75, 0.25, g),
        brown: ScatterParams::brown(0.2),
    };
    vec![
        (
            "HG leaves, bounce-back bark",
            leaf(-0.4),
            Extinction::PerStep,
        ),
        ("isotropic leaves", leaf(0.0), Extinction::PerStep),
        (
            "forward leaves, per direction",
            leaf(1.0),
            Extinction::PerDirection,
        ),
        (
            "absorbing only",
            ChannelOptics::single(params(0.6, 0.0, 0.0)),
            Extinction::PerStep,
        ),
        (
            "HG leaves, per direction",
            leaf(0.5),
            Extinction::PerDirection,
        ),
    ]
}

fn solve_crown<T: Real>(optics: &ChannelOptics, config: &SolverConfig) -> (Vec<f64>, SolveReport) {
    let (medium, sources) = crown_problem();
    let mut s = Solver::<T>::new(&medium, optics, &sources, config).expect("valid crown");
    let report = s.run();
    (s.phi().to_vec(), report)
}

fn relative_l1(a: &[f64], b: &[f64]) -> f64 {
    let diff: f64 = a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum();
    diff / b.iter().map(|v| v.abs()).sum::<f64>()
}

#[test]
fn sweep_start_is_already_a_steady_state_of_the_step() {
    // If the sweeps solved anything but the step's own fixed point (edge inflow, ground, the
    // self-scatter split, sources), the step would need the box-crossing time to settle again.
    for (label, optics, extinction) in sweep_cases() {
        let config = SolverConfig {
            extinction,
            tolerance: 1e-12,
            energy_tolerance: 1e-10,
            ..SolverConfig::default()
        };
        let (_, r) = solve_crown::<f64>(&optics, &config);
        assert!(r.converged, "{label}: {r:?}");
        assert!(r.sweeps > 1, "{label}: {} sweeps", r.sweeps);
        assert_eq!(r.steps, config.check_interval, "{label}: {r:?}");
    }
}

#[test]
fn sweep_start_gives_the_cold_start_steady_state_in_fewer_steps() {
    for (label, optics, extinction) in sweep_cases() {
        let exact_config = SolverConfig {
            extinction,
            warm_start: false,
            tolerance: 1e-13,
            energy_tolerance: 1e-12,
            ..SolverConfig::default()
        };
        let (exact, cold) = solve_crown::<f64>(&optics, &exact_config);
        assert!(cold.converged && cold.sweeps == 0, "{label}: {cold:?}");
        // Production settings: f32, default tolerances; the sweeps against the uncollided start.
        let swept_config = SolverConfig {
            extinction,
            ..SolverConfig::default()
        };
        let uncollided_config = SolverConfig {
            max_sweeps: 0,
            ..swept_config.clone()
        };
        let (swept, rs) = solve_crown::<f32>(&optics, &swept_config);
        let (stepped, ru) = solve_crown::<f32>(&optics, &uncollided_config);
        assert!(rs.converged && ru.converged, "{label}: {rs:?} {ru:?}");
        assert_eq!(ru.sweeps, 0, "{label}");
        let (es, eu) = (relative_l1(&swept, &exact), relative_l1(&stepped, &exact));
        eprintln!(
            "{label}: cold {} steps; swept {} sweeps + {} steps, error {es:.2e}; uncollided start {} steps, error {eu:.2e}",
            cold.steps, rs.sweeps, rs.steps, ru.steps
        );
        assert!(es <= 1e-5, "{label}: swept error {es}");
        assert!(
            es <= eu.max(2e-7),
            "{label}: swept {es} vs uncollided start {eu}"
        );
        assert!(rs.steps < ru.steps, "{label}: {rs:?} vs {ru:?}");
    }
}

#[test]
fn sweeps_are_skipped_in_reemit_mode_with_periodic_axes_or_when_disabled() {
    let optics = ChannelOptics::single(params(0.3, 0.6, 0.0));
    for config in [
        SolverConfig {
            mode: AbsorptionMode::Reemit,
            max_steps: 50,
            ..SolverConfig::default()
        },
        SolverConfig {
            periodic: [true, false, false],
            max_steps: 50,
            ..SolverConfig::default()
        },
        SolverConfig {
            max_sweeps: 0,
            max_steps: 50,
            ..SolverConfig::default()
        },
        SolverConfig {
            warm_start: false,
            max_steps: 50,
            ..SolverConfig::default()
        },
    ] {
        let (_, r) = solve_crown::<f32>(&optics, &config);
        assert_eq!(r.sweeps, 0, "{config:?}");
    }
    let (_, r) = solve_crown::<f32>(&optics, &SolverConfig::default());
    assert!(r.sweeps > 0);
}
