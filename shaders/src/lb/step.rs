//! The D3Q19 step pass: `step.wgsl`, completed by [`step_source`] with unrolled code per
//! [`StepVariant`] (with the uncollided warm start, the transport-sweep marches and the bottom
//! flux in the same module), its entry points and its parameter blocks.
//!
//! Populations are stored direction-major ("planes" of `site_count` f32s, site index
//! `x + nx·(y + ny·z)`), with the 19 planes spread over as many storage buffers as the device's
//! binding limit requires (lavapipe allows 128 MiB per binding; a 128³ lattice needs 152 MiB).
//! The directions, weights and opposites are `sylva_core::lb::lattice`'s; the in-scatter kernels
//! are `sylva_core::lb::optics::ScatterKernel`'s.

use bytemuck::{Pod, Zeroable};
use sylva_core::lb::lattice::{E, OPPOSITE, W};
use sylva_core::lb::optics::ScatterKernel;

/// Template of the step pass; [`step_source`] fills its generated sections.
pub const STEP_TEMPLATE: &str = include_str!("step.wgsl");
/// Step entry point.
pub const STEP_ENTRY_POINT: &str = "lb_step_main";
/// Warm-start entry point (same module and bindings as the step; writes the output copy).
pub const WARM_ENTRY_POINT: &str = "lb_warm_main";
/// Transport-sweep march of the directions with e_z ≤ 0 (same module and bindings as the step).
pub const MARCH_DOWN_ENTRY_POINT: &str = "lb_march_down_main";
/// Transport-sweep march of the directions with e_z > 0, which reflect the ground.
pub const MARCH_UP_ENTRY_POINT: &str = "lb_march_up_main";
/// Stores the output copy's downward flux through the bottom face (between the two marches).
pub const BOTTOM_ENTRY_POINT: &str = "lb_bottom_main";
/// Sites per workgroup of the step pass (also the number of sites per residual partial).
pub const STEP_WORKGROUP_SIZE: u32 = 128;

/// Binding of the first population buffer read by the step; the `buffer_count` input buffers
/// follow, then the `buffer_count` output buffers.
pub const FIRST_POPULATION_BINDING: u32 = 6;
/// Uniform parameters of the step; mirrored by `struct LbStepParams` in WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct LbStepParams {
    /// Lattice sites along x.
    pub nx: u32,
    /// Lattice sites along y.
    pub ny: u32,
    /// Lattice sites along z.
    pub nz: u32,
    /// `nx·ny·nz`.
    pub site_count: u32,
    /// Bit 0/1/2: the x/y/z faces wrap around instead of taking inflow.
    pub periodic_mask: u32,
    /// 1 for `Reemit` (absorbed density re-emitted next step), 0 for `Sink`.
    pub reemit: u32,
    /// 1 on steps that write φ and the residual partials.
    pub check: u32,
    /// Workgroups along x of the dispatch grid (the kernel rebuilds the linear index).
    pub grid_x_workgroups: u32,
    /// 1 for per-direction extinction (diagonal columns scaled per unit length), 0 per step.
    pub per_direction: u32,
    /// Lambertian ground albedo under the z = 0 face (0: vacuum, and always 0 with periodic z).
    pub ground_albedo: f32,
    /// Offset in the ground buffer of the downward flux read this step (previous step's).
    pub ground_in_offset: u32,
    /// Offset in the ground buffer of the downward flux written this step.
    pub ground_out_offset: u32,
    /// Inflow f_m written into the inflow set B_m of each direction (m = 0..18, one pad).
    pub inflow: [f32; 20],
    /// σ_a per class: [green, brown, pad, pad].
    pub sigma_a: [f32; 4],
    /// σ_s per class: [green, brown, pad, pad].
    pub sigma_s: [f32; 4],
    /// `W_m / |e_m| / c_up` for upward m (0 elsewhere): the ground re-emission distribution.
    pub ground_weight: [f32; 20],
}
const _: () = assert!(size_of::<LbStepParams>() == 240);

/// Dense in-scatter kernels K_ij = σ_s w_i p̂_ij for i, j = 1..18 (row i, column j), green then
/// brown (read only by classes whose [`ScatterKernel`] is `Dense`);
/// mirrored by `struct LbScatterKernels` in WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct LbScatterKernels {
    /// `k[class·324 + (i−1)·18 + (j−1)]`.
    pub k: [f32; 648],
}
const _: () = assert!(size_of::<LbScatterKernels>() == 2592);

/// How the 19 direction planes are spread over storage buffers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PlaneSplit {
    /// Direction planes per buffer (the last buffer may hold fewer).
    pub planes_per_buffer: u32,
}

impl PlaneSplit {
    /// Number of storage buffers for one copy of the populations.
    pub fn buffer_count(self) -> u32 {
        19u32.div_ceil(self.planes_per_buffer)
    }

    /// Planes held by buffer `b`.
    pub fn planes_in(self, b: u32) -> u32 {
        (19 - b * self.planes_per_buffer).min(self.planes_per_buffer)
    }

    /// (buffer, plane within it) of direction `m`.
    pub fn locate(self, m: u32) -> (u32, u32) {
        (m / self.planes_per_buffer, m % self.planes_per_buffer)
    }
}

fn replace_section(source: &mut String, name: &str, body: &str) {
    let begin = format!("// @generated {name} begin\n");
    let end = format!("// @generated {name} end\n");
    let start = source.find(&begin).map(|i| i + begin.len());
    let stop = source.find(&end);
    match (start, stop) {
        (Some(a), Some(b)) if a <= b => source.replace_range(a..b, body),
        _ => panic!("step.wgsl lacks the @generated {name} markers"),
    }
}

fn indent(lines: &[String], spaces: usize) -> String {
    let pad = " ".repeat(spaces);
    lines.iter().map(|l| format!("{pad}{l}\n")).collect()
}

/// What the generated step is specialised to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct StepVariant {
    /// Spread of the direction planes over buffers.
    pub split: PlaneSplit,
    /// In-scatter of the leaf material.
    pub green: ScatterKernel,
    /// In-scatter of the bark material, or `None` when the medium has no brown density.
    pub brown: Option<ScatterKernel>,
}

fn class_block(class: usize, kind: ScatterKernel, out: &mut Vec<String>) {
    let (name, density) = match class {
        0 => ("green", "density[idx]"),
        _ => ("brown", "density[n + idx]"),
    };
    let c = ["x", "y"][class];
    out.push(format!("// {name} material"));
    out.push("{".into());
    out.push(format!("    let dc = {density};"));
    out.push(format!("    let sa = params.sigma_a.{c};"));
    out.push(format!("    let ss = params.sigma_s.{c};"));
    out.push("    let st = sa + ss;".into());
    out.push("    rest_scale += dc;".into());
    out.push("    if dc > 0.0 && st > 0.0 {".into());
    out.push("        let sd = diagonal_scale(dc, st);".into());
    for j in 1..19 {
        let s = if j <= 6 { "dc" } else { "sd" };
        out.push(format!("        let b{j} = {s} * f{j};"));
    }
    let all: Vec<String> = (1..19).map(|j| format!("b{j}")).collect();
    out.push(format!("        let sb = {};", all.join(" + ")));
    out.push("        absorbed += sa * sb;".into());
    for i in 1..19usize {
        let inscatter = match kind {
            ScatterKernel::None => String::new(),
            ScatterKernel::Isotropic => format!(" + ss * {:?} * sb", W[i] as f32),
            ScatterKernel::BounceBack => format!(" + ss * b{}", OPPOSITE[i]),
            ScatterKernel::Forward => format!(" + ss * b{i}"),
            ScatterKernel::Dense => {
                let terms: Vec<String> = (1..19usize)
                    .map(|j| {
                        let k = class * 324 + (i - 1) * 18 + (j - 1);
                        format!("kernel_entry({k}u) * b{j}")
                    })
                    .collect();
                format!(" + ({})", terms.join(" + "))
            }
        };
        out.push(format!("        o{i} += -st * b{i}{inscatter};"));
    }
    out.push("    }".into());
    out.push("}".into());
}

/// The warm start's per-direction marches (see `lb_warm_main`).
fn warm_start(variant: StepVariant) -> Vec<String> {
    let mut out = Vec::new();
    for (m, e) in E.iter().enumerate() {
        let (b, p) = variant.split.locate(m as u32);
        if m == 0 {
            out.push(format!("f_out_{b}[{p}u * n + idx] = 0.0;"));
            continue;
        }
        let diagonal = m > 6;
        out.push("{".into());
        out.push(format!("    var v = params.inflow[{}][{}];", m / 4, m % 4));
        out.push("    if v > 0.0 {".into());
        out.push(format!(
            "        let e = vec3<i32>({}, {}, {});",
            e[0], e[1], e[2]
        ));
        out.push("        var p = r;".into());
        out.push("        var k = 0;".into());
        out.push("        loop {".into());
        out.push("            let q = p - e;".into());
        out.push("            if any(q < vec3<i32>(0)) || any(q >= dims) { break; }".into());
        out.push("            p = q;".into());
        out.push("            k += 1;".into());
        out.push("        }".into());
        out.push("        for (var j = 0; j <= k; j++) {".into());
        out.push("            let i = u32(p.x + dims.x * (p.y + dims.y * p.z));".into());
        out.push("            var loss = 0.0;".into());
        let mut classes = vec![("density[i]", "x")];
        if variant.brown.is_some() {
            classes.push(("density[n + i]", "y"));
        }
        for (density, c) in classes {
            out.push("            {".into());
            out.push(format!("                let dc = {density};"));
            out.push(format!(
                "                let st = params.sigma_a.{c} + params.sigma_s.{c};"
            ));
            let scale = if diagonal {
                "diagonal_scale(dc, st)"
            } else {
                "dc"
            };
            out.push(format!("                loss += {scale} * st;"));
            out.push("            }".into());
        }
        out.push("            v = v - v * loss;".into());
        out.push("            p += e;".into());
        out.push("        }".into());
        out.push("    }".into());
        out.push(format!("    f_out_{b}[{p}u * n + idx] = v;"));
        out.push("}".into());
    }
    out
}

/// The part of the collision that keeps direction m's population in m at site `i`:
/// `a = 1 + Σ_c s^c_m (K^c_mm − σ_t^c)`, as WGSL lines that update a `var a`.
fn self_factor(variant: StepVariant, m: usize) -> Vec<String> {
    let mut out = Vec::new();
    let mut classes = vec![(0usize, variant.green)];
    if let Some(kind) = variant.brown {
        classes.push((1, kind));
    }
    for (class, kind) in classes {
        let c = ["x", "y"][class];
        let density = ["density[i]", "density[n + i]"][class];
        let kmm = match kind {
            ScatterKernel::None | ScatterKernel::BounceBack => "0.0".to_string(),
            ScatterKernel::Isotropic => format!("params.sigma_s.{c} * {:?}", W[m] as f32),
            ScatterKernel::Forward => format!("params.sigma_s.{c}"),
            ScatterKernel::Dense => {
                format!("kernel_entry({}u)", class * 324 + (m - 1) * 18 + (m - 1))
            }
        };
        let scale = if m > 6 {
            "diagonal_scale(dc, st)"
        } else {
            "dc"
        };
        out.push("{".into());
        out.push(format!("    let dc = {density};"));
        out.push(format!(
            "    let st = params.sigma_a.{c} + params.sigma_s.{c};"
        ));
        out.push("    if dc > 0.0 && st > 0.0 {".into());
        out.push(format!("        a += {scale} * ({kmm} - st);"));
        out.push("    }".into());
        out.push("}".into());
    }
    out
}

/// WGSL lines that set `var r` to the entry site of lattice line `l` along `e` and `var ok` to
/// whether there is such a line: the sites whose r − e lies outside are the entry face of each
/// moving axis (x, then y, then z; a site on several faces counted on the first), enumerated
/// lower axis fastest with the constants of `e` folded in (no dynamically indexed arrays, which software adapters run
/// slowly).
fn line_start(e: [i32; 3]) -> Vec<String> {
    let axis = ["x", "y", "z"];
    let mut out = vec![
        "var q = i32(l);".to_string(),
        "var ok = false;".into(),
        "var r = vec3<i32>(0);".into(),
    ];
    let mut covered = [false; 3];
    let mut closing = 0;
    for k in (0..3).filter(|&k| e[k] != 0) {
        // The other two axes, lower first: neighbouring invocations then start at neighbouring x
        // wherever x is not the marching axis, so their loads along the lines coalesce.
        let (a, b) = match k {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        let size = |j: usize| {
            if covered[j] {
                format!("(dims.{} - 1)", axis[j])
            } else {
                format!("dims.{}", axis[j])
            }
        };
        // A covered axis skips its entry value: 0 when e > 0 (shift by one); n − 1 needs none.
        let shift = |j: usize| if covered[j] && e[j] > 0 { " + 1" } else { "" };
        let mut comp = [String::new(), String::new(), String::new()];
        comp[k] = if e[k] > 0 {
            "0".into()
        } else {
            format!("dims.{} - 1", axis[k])
        };
        comp[a] = format!("q % {}{}", size(a), shift(a));
        comp[b] = format!("q / {}{}", size(a), shift(b));
        let count = format!("{} * {}", size(a), size(b));
        let pad = "    ".repeat(closing);
        out.push(format!("{pad}if q < {count} {{"));
        out.push(format!(
            "{pad}    r = vec3<i32>({}, {}, {});",
            comp[0], comp[1], comp[2]
        ));
        out.push(format!("{pad}    ok = true;"));
        out.push(format!("{pad}}} else {{"));
        out.push(format!("{pad}    q -= {count};"));
        closing += 1;
        covered[k] = true;
    }
    for c in (0..closing).rev() {
        out.push(format!("{}}}", "    ".repeat(c)));
    }
    out
}

/// The two transport-sweep entry points: [`MARCH_DOWN_ENTRY_POINT`] and [`MARCH_UP_ENTRY_POINT`].
fn marches(variant: StepVariant) -> Vec<String> {
    let mut out = Vec::new();
    for (name, up) in [
        (MARCH_DOWN_ENTRY_POINT, false),
        (MARCH_UP_ENTRY_POINT, true),
    ] {
        out.extend([
            "@compute @workgroup_size(128, 1, 1)".to_string(),
            format!("fn {name}("),
            "    @builtin(workgroup_id) wg: vec3<u32>,".into(),
            "    @builtin(local_invocation_index) lane: u32,".into(),
            ") {".into(),
            "    let idx = (wg.x + wg.y * params.grid_x_workgroups) * WORKGROUP_SIZE + lane;"
                .into(),
            "    let n = params.site_count;".into(),
            "    if idx >= n {".into(),
            "        return;".into(),
            "    }".into(),
            "    let dims = vec3<i32>(i32(params.nx), i32(params.ny), i32(params.nz));".into(),
            "    let lines = lines_per_direction();".into(),
        ]);
        out.extend(march(variant, up).into_iter().map(|l| format!("    {l}")));
        out.push("}".into());
        out.push(String::new());
    }
    out
}

/// The body of the transport-sweep march of the upward (`up`) or the other directions: one
/// invocation per (direction, lattice line), each marching its line (see the template).
fn march(variant: StepVariant, up: bool) -> Vec<String> {
    let directions: Vec<usize> = (1..19).filter(|&m| (E[m][2] > 0) == up).collect();
    let mut out = vec![
        format!(
            "for (var t = idx; t < {}u * lines; t += n) {{",
            directions.len()
        ),
        "    let l = t % lines;".into(),
        "    switch t / lines {".into(),
    ];
    for (k, &m) in directions.iter().enumerate() {
        let e = E[m];
        let (b, p) = variant.split.locate(m as u32);
        let mut body = vec![format!("let e = vec3<i32>({}, {}, {});", e[0], e[1], e[2])];
        body.extend(line_start(e));
        body.extend([
            "if ok {".to_string(),
            format!("    var f_new = params.inflow[{}][{}];", m / 4, m % 4),
            "    var f_old = f_new;".into(),
        ]);
        if up {
            body.push("    if params.ground_albedo > 0.0 {".into());
            body.push(format!(
                "        f_new += ground_inflow_at(r.x, r.y, r.z, e, {m}u, params.ground_out_offset);"
            ));
            body.push(format!(
                "        f_old += ground_inflow_at(r.x, r.y, r.z, e, {m}u, params.ground_in_offset);"
            ));
            body.push("    }".into());
        }
        body.push("    loop {".into());
        body.push("        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));".into());
        body.push("        var a = 1.0;".into());
        for line in self_factor(variant, m) {
            body.push(format!("        {line}"));
        }
        body.push(format!(
            "        let post = f_out_{b}[{p}u * n + i] + a * (f_new - f_old);"
        ));
        body.push(format!("        f_out_{b}[{p}u * n + i] = post;"));
        body.push("        let next = r + e;".into());
        body.push("        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }".into());
        body.push(format!("        f_old = f_in_{b}[{p}u * n + i];"));
        body.push("        f_new = post;".into());
        body.push("        r = next;".into());
        body.push("    }".into());
        body.push("}".into());
        out.push(format!("        case {k}u: {{"));
        for line in body {
            out.push(format!("            {line}"));
        }
        out.push("        }".into());
    }
    out.push("        default: {}".into());
    out.push("    }".into());
    out.push("}".into());
    out
}

/// `lb_bottom_main`'s sum of the output copy's downward populations at the bottom site `idx`.
fn bottom(variant: StepVariant) -> Vec<String> {
    let terms: Vec<String> = (1..19)
        .filter(|&m| E[m][2] < 0)
        .map(|m| {
            let (b, p) = variant.split.locate(m as u32);
            format!("f_out_{b}[{p}u * n + idx]")
        })
        .collect();
    vec![format!(
        "ground[params.ground_out_offset + idx] = {};",
        terms.join(" + ")
    )]
}

/// The complete step pass for `variant`: bindings, an unrolled gather of the 19 populations, the
/// collision of each material class, and the stores.
pub fn step_source(variant: StepVariant) -> String {
    let split = variant.split;
    assert!(
        (1..=19).contains(&split.planes_per_buffer),
        "1..=19 planes per buffer"
    );
    let buffers = split.buffer_count();
    let mut bindings = Vec::new();
    for b in 0..buffers {
        let binding = FIRST_POPULATION_BINDING + b;
        bindings.push(format!(
            "@group(0) @binding({binding}) var<storage, read> f_in_{b}: array<f32>;"
        ));
    }
    for b in 0..buffers {
        let binding = FIRST_POPULATION_BINDING + buffers + b;
        bindings.push(format!(
            "@group(0) @binding({binding}) var<storage, read_write> f_out_{b}: array<f32>;"
        ));
    }

    let mut gather = Vec::new();
    for (m, e) in E.iter().enumerate() {
        let (b, p) = split.locate(m as u32);
        if m == 0 {
            gather.push(format!("var f0 = f_in_{b}[{p}u * n + idx];"));
            continue;
        }
        gather.push(format!("var f{m} = params.inflow[{}][{}];", m / 4, m % 4));
        gather.push(format!(
            "let s{m} = source_index(x, y, z, vec3<i32>({}, {}, {}));",
            e[0], e[1], e[2]
        ));
        let read = format!("if s{m} >= 0 {{ f{m} = f_in_{b}[{p}u * n + u32(s{m})]; }}");
        if e[2] > 0 {
            gather.push(format!(
                "{read} else if params.ground_albedo > 0.0 {{ f{m} += ground_inflow(x, y, z, \
                 vec3<i32>({}, {}, {}), {m}u); }}",
                e[0], e[1], e[2]
            ));
        } else {
            gather.push(read);
        }
    }

    let mut collide = Vec::new();
    for i in 1..19 {
        collide.push(format!("var o{i} = f{i};"));
    }
    class_block(0, variant.green, &mut collide);
    if let Some(kind) = variant.brown {
        class_block(1, kind, &mut collide);
    }
    collide.push("if params.reemit != 0u {".into());
    for i in 1..19usize {
        collide.push(format!("    o{i} += {:?} * rest_scale * f0;", W[i] as f32));
    }
    collide.push("}".into());

    let mut store = Vec::new();
    for m in 0..19u32 {
        let (b, p) = split.locate(m);
        let value = if m == 0 {
            "f0".to_string()
        } else {
            format!("o{m}")
        };
        store.push(format!("f_out_{b}[{p}u * n + idx] = {value};"));
    }

    let mut source = STEP_TEMPLATE.to_string();
    replace_section(&mut source, "bindings", &indent(&bindings, 0));
    replace_section(&mut source, "gather", &indent(&gather, 8));
    replace_section(&mut source, "collide", &indent(&collide, 8));
    replace_section(&mut source, "store", &indent(&store, 8));
    replace_section(&mut source, "warm", &indent(&warm_start(variant), 4));
    replace_section(&mut source, "march", &indent(&marches(variant), 0));
    replace_section(&mut source, "bottom", &indent(&bottom(variant), 4));
    source
}
