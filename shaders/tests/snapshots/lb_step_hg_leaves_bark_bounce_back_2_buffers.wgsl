// One lattice-Boltzmann step on a D3Q19 lattice (lb-model §1–2, §4), the same fused
// pull-stream-collide step as the CPU reference `sylva_core::lb::Solver`: the buffers hold
// post-collision populations; each site gathers the arrivals f_m(r) = post_m(r − e_m) (or the
// boundary inflow of direction m where r − e_m lies outside an open face) and collides them:
//   b^c_j = s^c_j f_j,  post_i = f_i + Σ_c ( −σ_t^c b^c_i + in^c_i(b^c) )   (+ rest slot, §2.6)
// for the classes c = green, brown, with s^c_j the site density d_c (or the per-direction
// extinction scale on diagonal j) and in^c the class's in-scatter kernel (isotropic, bounce-back,
// forward or a dense 18×18 K_ij = σ_s w_i p̂_ij). On check steps it writes φ = Σ_{m≥1} |e_m| f_m
// and one (Σ|Δφ|, Σφ) partial per workgroup for the steady-state test (§4.6).
//
// The lines between the @generated markers are filled by `sylva_shaders::lb::step_source` with
// unrolled code (bindings of the direction planes, gather, collision, stores) specialised to the
// two classes' kernels: the 19 populations stay in registers, never in an indexed array.

struct LbStepParams {
    nx: u32,
    ny: u32,
    nz: u32,
    site_count: u32,
    // bit 0: x periodic, bit 1: y, bit 2: z.
    periodic_mask: u32,
    // 1: AbsorptionMode::Reemit (f_0 re-emitted isotropically), 0: Sink.
    reemit: u32,
    // 1: write φ and the residual partials this step.
    check: u32,
    // Workgroups along x of the 2-D dispatch grid.
    grid_x_workgroups: u32,
    // 1: Extinction::PerDirection (diagonal scale (1 − (1 − dσ_t)^√2)/σ_t), 0: per step.
    per_direction: u32,
    // Lambertian ground albedo under the z = 0 face of this channel (0: vacuum).
    ground_albedo: f32,
    // Offsets in `ground` of the previous step's downward flux per bottom column (read) and of
    // this step's (written); the total of the read region sits at 2·nx·ny.
    ground_in_offset: u32,
    ground_out_offset: u32,
    // Boundary inflow per direction (index m in component m % 4 of inflow[m / 4]).
    inflow: array<vec4<f32>, 5>,
    // Per class (x: green, y: brown): absorption and scattering probability at d = 1.
    sigma_a: vec4<f32>,
    sigma_s: vec4<f32>,
    // W_m / |e_m| / c_up per direction: spreads a reflected ground flux over upward directions.
    ground_weight: array<vec4<f32>, 5>,
}

struct LbScatterKernels {
    // K[class][i-1][j-1] for i, j = 1..18, row-major, 324 entries per class (green, brown).
    k: array<vec4<f32>, 162>,
}

@group(0) @binding(0) var<uniform> params: LbStepParams;
@group(0) @binding(1) var<uniform> kernels: LbScatterKernels;
// Green density per site, then (when the medium has bark) brown density per site.
@group(0) @binding(2) var<storage, read> density: array<f32>;
@group(0) @binding(3) var<storage, read_write> phi_ref: array<f32>;
@group(0) @binding(4) var<storage, read_write> partials: array<vec2<f32>>;
// Downward post-collision flux per bottom column, two regions (ping-pong), then each region's
// total.
@group(0) @binding(5) var<storage, read_write> ground: array<f32>;
// @generated bindings begin
@group(0) @binding(6) var<storage, read> f_in_0: array<f32>;
@group(0) @binding(7) var<storage, read> f_in_1: array<f32>;
@group(0) @binding(8) var<storage, read_write> f_out_0: array<f32>;
@group(0) @binding(9) var<storage, read_write> f_out_1: array<f32>;
// @generated bindings end

const WORKGROUP_SIZE: u32 = 128u;
var<workgroup> partial_delta: array<f32, 128>;
var<workgroup> partial_phi: array<f32, 128>;

// Linear index of r - e, or -1 when it lies outside a non-periodic face.
fn source_index(x: i32, y: i32, z: i32, e: vec3<i32>) -> i32 {
    let n = vec3<i32>(i32(params.nx), i32(params.ny), i32(params.nz));
    var s = vec3<i32>(x, y, z) - e;
    let periodic = vec3<bool>((params.periodic_mask & 1u) != 0u, (params.periodic_mask & 2u) != 0u, (params.periodic_mask & 4u) != 0u);
    let low = s < vec3<i32>(0);
    let high = s >= n;
    if any((low | high) & !periodic) {
        return -1;
    }
    s = select(s, s + n, low);
    s = select(s, s - n, high);
    return s.x + n.x * (s.y + n.y * s.z);
}

// The reflected ground flux entering through r − e (upward e): the column below for sites on the
// bottom face (clamped to the lattice, as the CPU does), the face mean through the side faces.
// `offset` names the downward-flux region (0 or nx·ny); its total sits at 2·nx·ny + offset/(nx·ny).
fn ground_inflow_at(x: i32, y: i32, z: i32, e: vec3<i32>, m: u32, offset: u32) -> f32 {
    let w = params.ground_weight[m / 4u][m % 4u] * params.ground_albedo;
    if z - e.z < 0 {
        let cx = u32(clamp(x - e.x, 0, i32(params.nx) - 1));
        let cy = u32(clamp(y - e.y, 0, i32(params.ny) - 1));
        return w * ground[offset + cx + params.nx * cy];
    }
    let columns = params.nx * params.ny;
    return w * ground[2u * columns + offset / columns] / f32(columns);
}

// The ground inflow a step reads: the previous step's downward flux.
fn ground_inflow(x: i32, y: i32, z: i32, e: vec3<i32>, m: u32) -> f32 {
    return ground_inflow_at(x, y, z, e, m, params.ground_in_offset);
}

fn kernel_entry(index: u32) -> f32 {
    return kernels.k[index / 4u][index % 4u];
}

// Scale of diagonal-incoming columns: d, or (1 − (1 − dσ_t)^√2)/σ_t per unit length.
fn diagonal_scale(d: f32, st: f32) -> f32 {
    if params.per_direction == 0u || st == 0.0 || d == 0.0 {
        return d;
    }
    return (1.0 - pow(max(1.0 - d * st, 0.0), 1.4142135)) / st;
}

@compute @workgroup_size(128, 1, 1)
fn lb_step_main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let workgroup_index = wg.x + wg.y * params.grid_x_workgroups;
    let idx = workgroup_index * WORKGROUP_SIZE + lane;
    let n = params.site_count;
    var delta = 0.0;
    var phi = 0.0;
    if idx < n {
        let x = i32(idx % params.nx);
        let y = i32((idx / params.nx) % params.ny);
        let z = i32(idx / (params.nx * params.ny));
        // @generated gather begin
        var f0 = f_in_0[0u * n + idx];
        var f1 = params.inflow[0][1];
        let s1 = source_index(x, y, z, vec3<i32>(1, 0, 0));
        if s1 >= 0 { f1 = f_in_0[1u * n + u32(s1)]; }
        var f2 = params.inflow[0][2];
        let s2 = source_index(x, y, z, vec3<i32>(-1, 0, 0));
        if s2 >= 0 { f2 = f_in_0[2u * n + u32(s2)]; }
        var f3 = params.inflow[0][3];
        let s3 = source_index(x, y, z, vec3<i32>(0, 1, 0));
        if s3 >= 0 { f3 = f_in_0[3u * n + u32(s3)]; }
        var f4 = params.inflow[1][0];
        let s4 = source_index(x, y, z, vec3<i32>(0, -1, 0));
        if s4 >= 0 { f4 = f_in_0[4u * n + u32(s4)]; }
        var f5 = params.inflow[1][1];
        let s5 = source_index(x, y, z, vec3<i32>(0, 0, 1));
        if s5 >= 0 { f5 = f_in_0[5u * n + u32(s5)]; } else if params.ground_albedo > 0.0 { f5 += ground_inflow(x, y, z, vec3<i32>(0, 0, 1), 5u); }
        var f6 = params.inflow[1][2];
        let s6 = source_index(x, y, z, vec3<i32>(0, 0, -1));
        if s6 >= 0 { f6 = f_in_0[6u * n + u32(s6)]; }
        var f7 = params.inflow[1][3];
        let s7 = source_index(x, y, z, vec3<i32>(1, 1, 0));
        if s7 >= 0 { f7 = f_in_0[7u * n + u32(s7)]; }
        var f8 = params.inflow[2][0];
        let s8 = source_index(x, y, z, vec3<i32>(-1, -1, 0));
        if s8 >= 0 { f8 = f_in_0[8u * n + u32(s8)]; }
        var f9 = params.inflow[2][1];
        let s9 = source_index(x, y, z, vec3<i32>(1, -1, 0));
        if s9 >= 0 { f9 = f_in_0[9u * n + u32(s9)]; }
        var f10 = params.inflow[2][2];
        let s10 = source_index(x, y, z, vec3<i32>(-1, 1, 0));
        if s10 >= 0 { f10 = f_in_1[0u * n + u32(s10)]; }
        var f11 = params.inflow[2][3];
        let s11 = source_index(x, y, z, vec3<i32>(1, 0, 1));
        if s11 >= 0 { f11 = f_in_1[1u * n + u32(s11)]; } else if params.ground_albedo > 0.0 { f11 += ground_inflow(x, y, z, vec3<i32>(1, 0, 1), 11u); }
        var f12 = params.inflow[3][0];
        let s12 = source_index(x, y, z, vec3<i32>(-1, 0, -1));
        if s12 >= 0 { f12 = f_in_1[2u * n + u32(s12)]; }
        var f13 = params.inflow[3][1];
        let s13 = source_index(x, y, z, vec3<i32>(1, 0, -1));
        if s13 >= 0 { f13 = f_in_1[3u * n + u32(s13)]; }
        var f14 = params.inflow[3][2];
        let s14 = source_index(x, y, z, vec3<i32>(-1, 0, 1));
        if s14 >= 0 { f14 = f_in_1[4u * n + u32(s14)]; } else if params.ground_albedo > 0.0 { f14 += ground_inflow(x, y, z, vec3<i32>(-1, 0, 1), 14u); }
        var f15 = params.inflow[3][3];
        let s15 = source_index(x, y, z, vec3<i32>(0, 1, 1));
        if s15 >= 0 { f15 = f_in_1[5u * n + u32(s15)]; } else if params.ground_albedo > 0.0 { f15 += ground_inflow(x, y, z, vec3<i32>(0, 1, 1), 15u); }
        var f16 = params.inflow[4][0];
        let s16 = source_index(x, y, z, vec3<i32>(0, -1, -1));
        if s16 >= 0 { f16 = f_in_1[6u * n + u32(s16)]; }
        var f17 = params.inflow[4][1];
        let s17 = source_index(x, y, z, vec3<i32>(0, 1, -1));
        if s17 >= 0 { f17 = f_in_1[7u * n + u32(s17)]; }
        var f18 = params.inflow[4][2];
        let s18 = source_index(x, y, z, vec3<i32>(0, -1, 1));
        if s18 >= 0 { f18 = f_in_1[8u * n + u32(s18)]; } else if params.ground_albedo > 0.0 { f18 += ground_inflow(x, y, z, vec3<i32>(0, -1, 1), 18u); }
// @generated gather end
        phi = (f1 + f2 + f3 + f4 + f5 + f6) + 1.4142135 * (f7 + f8 + f9 + f10 + f11 + f12 + f13 + f14 + f15 + f16 + f17 + f18);
        var absorbed = 0.0;
        var rest_scale = 0.0;
        // @generated collide begin
        var o1 = f1;
        var o2 = f2;
        var o3 = f3;
        var o4 = f4;
        var o5 = f5;
        var o6 = f6;
        var o7 = f7;
        var o8 = f8;
        var o9 = f9;
        var o10 = f10;
        var o11 = f11;
        var o12 = f12;
        var o13 = f13;
        var o14 = f14;
        var o15 = f15;
        var o16 = f16;
        var o17 = f17;
        var o18 = f18;
        // green material
        {
            let dc = density[idx];
            let sa = params.sigma_a.x;
            let ss = params.sigma_s.x;
            let st = sa + ss;
            rest_scale += dc;
            if dc > 0.0 && st > 0.0 {
                let sd = diagonal_scale(dc, st);
                let b1 = dc * f1;
                let b2 = dc * f2;
                let b3 = dc * f3;
                let b4 = dc * f4;
                let b5 = dc * f5;
                let b6 = dc * f6;
                let b7 = sd * f7;
                let b8 = sd * f8;
                let b9 = sd * f9;
                let b10 = sd * f10;
                let b11 = sd * f11;
                let b12 = sd * f12;
                let b13 = sd * f13;
                let b14 = sd * f14;
                let b15 = sd * f15;
                let b16 = sd * f16;
                let b17 = sd * f17;
                let b18 = sd * f18;
                let sb = b1 + b2 + b3 + b4 + b5 + b6 + b7 + b8 + b9 + b10 + b11 + b12 + b13 + b14 + b15 + b16 + b17 + b18;
                absorbed += sa * sb;
                o1 += -st * b1 + (kernel_entry(0u) * b1 + kernel_entry(1u) * b2 + kernel_entry(2u) * b3 + kernel_entry(3u) * b4 + kernel_entry(4u) * b5 + kernel_entry(5u) * b6 + kernel_entry(6u) * b7 + kernel_entry(7u) * b8 + kernel_entry(8u) * b9 + kernel_entry(9u) * b10 + kernel_entry(10u) * b11 + kernel_entry(11u) * b12 + kernel_entry(12u) * b13 + kernel_entry(13u) * b14 + kernel_entry(14u) * b15 + kernel_entry(15u) * b16 + kernel_entry(16u) * b17 + kernel_entry(17u) * b18);
                o2 += -st * b2 + (kernel_entry(18u) * b1 + kernel_entry(19u) * b2 + kernel_entry(20u) * b3 + kernel_entry(21u) * b4 + kernel_entry(22u) * b5 + kernel_entry(23u) * b6 + kernel_entry(24u) * b7 + kernel_entry(25u) * b8 + kernel_entry(26u) * b9 + kernel_entry(27u) * b10 + kernel_entry(28u) * b11 + kernel_entry(29u) * b12 + kernel_entry(30u) * b13 + kernel_entry(31u) * b14 + kernel_entry(32u) * b15 + kernel_entry(33u) * b16 + kernel_entry(34u) * b17 + kernel_entry(35u) * b18);
                o3 += -st * b3 + (kernel_entry(36u) * b1 + kernel_entry(37u) * b2 + kernel_entry(38u) * b3 + kernel_entry(39u) * b4 + kernel_entry(40u) * b5 + kernel_entry(41u) * b6 + kernel_entry(42u) * b7 + kernel_entry(43u) * b8 + kernel_entry(44u) * b9 + kernel_entry(45u) * b10 + kernel_entry(46u) * b11 + kernel_entry(47u) * b12 + kernel_entry(48u) * b13 + kernel_entry(49u) * b14 + kernel_entry(50u) * b15 + kernel_entry(51u) * b16 + kernel_entry(52u) * b17 + kernel_entry(53u) * b18);
                o4 += -st * b4 + (kernel_entry(54u) * b1 + kernel_entry(55u) * b2 + kernel_entry(56u) * b3 + kernel_entry(57u) * b4 + kernel_entry(58u) * b5 + kernel_entry(59u) * b6 + kernel_entry(60u) * b7 + kernel_entry(61u) * b8 + kernel_entry(62u) * b9 + kernel_entry(63u) * b10 + kernel_entry(64u) * b11 + kernel_entry(65u) * b12 + kernel_entry(66u) * b13 + kernel_entry(67u) * b14 + kernel_entry(68u) * b15 + kernel_entry(69u) * b16 + kernel_entry(70u) * b17 + kernel_entry(71u) * b18);
                o5 += -st * b5 + (kernel_entry(72u) * b1 + kernel_entry(73u) * b2 + kernel_entry(74u) * b3 + kernel_entry(75u) * b4 + kernel_entry(76u) * b5 + kernel_entry(77u) * b6 + kernel_entry(78u) * b7 + kernel_entry(79u) * b8 + kernel_entry(80u) * b9 + kernel_entry(81u) * b10 + kernel_entry(82u) * b11 + kernel_entry(83u) * b12 + kernel_entry(84u) * b13 + kernel_entry(85u) * b14 + kernel_entry(86u) * b15 + kernel_entry(87u) * b16 + kernel_entry(88u) * b17 + kernel_entry(89u) * b18);
                o6 += -st * b6 + (kernel_entry(90u) * b1 + kernel_entry(91u) * b2 + kernel_entry(92u) * b3 + kernel_entry(93u) * b4 + kernel_entry(94u) * b5 + kernel_entry(95u) * b6 + kernel_entry(96u) * b7 + kernel_entry(97u) * b8 + kernel_entry(98u) * b9 + kernel_entry(99u) * b10 + kernel_entry(100u) * b11 + kernel_entry(101u) * b12 + kernel_entry(102u) * b13 + kernel_entry(103u) * b14 + kernel_entry(104u) * b15 + kernel_entry(105u) * b16 + kernel_entry(106u) * b17 + kernel_entry(107u) * b18);
                o7 += -st * b7 + (kernel_entry(108u) * b1 + kernel_entry(109u) * b2 + kernel_entry(110u) * b3 + kernel_entry(111u) * b4 + kernel_entry(112u) * b5 + kernel_entry(113u) * b6 + kernel_entry(114u) * b7 + kernel_entry(115u) * b8 + kernel_entry(116u) * b9 + kernel_entry(117u) * b10 + kernel_entry(118u) * b11 + kernel_entry(119u) * b12 + kernel_entry(120u) * b13 + kernel_entry(121u) * b14 + kernel_entry(122u) * b15 + kernel_entry(123u) * b16 + kernel_entry(124u) * b17 + kernel_entry(125u) * b18);
                o8 += -st * b8 + (kernel_entry(126u) * b1 + kernel_entry(127u) * b2 + kernel_entry(128u) * b3 + kernel_entry(129u) * b4 + kernel_entry(130u) * b5 + kernel_entry(131u) * b6 + kernel_entry(132u) * b7 + kernel_entry(133u) * b8 + kernel_entry(134u) * b9 + kernel_entry(135u) * b10 + kernel_entry(136u) * b11 + kernel_entry(137u) * b12 + kernel_entry(138u) * b13 + kernel_entry(139u) * b14 + kernel_entry(140u) * b15 + kernel_entry(141u) * b16 + kernel_entry(142u) * b17 + kernel_entry(143u) * b18);
                o9 += -st * b9 + (kernel_entry(144u) * b1 + kernel_entry(145u) * b2 + kernel_entry(146u) * b3 + kernel_entry(147u) * b4 + kernel_entry(148u) * b5 + kernel_entry(149u) * b6 + kernel_entry(150u) * b7 + kernel_entry(151u) * b8 + kernel_entry(152u) * b9 + kernel_entry(153u) * b10 + kernel_entry(154u) * b11 + kernel_entry(155u) * b12 + kernel_entry(156u) * b13 + kernel_entry(157u) * b14 + kernel_entry(158u) * b15 + kernel_entry(159u) * b16 + kernel_entry(160u) * b17 + kernel_entry(161u) * b18);
                o10 += -st * b10 + (kernel_entry(162u) * b1 + kernel_entry(163u) * b2 + kernel_entry(164u) * b3 + kernel_entry(165u) * b4 + kernel_entry(166u) * b5 + kernel_entry(167u) * b6 + kernel_entry(168u) * b7 + kernel_entry(169u) * b8 + kernel_entry(170u) * b9 + kernel_entry(171u) * b10 + kernel_entry(172u) * b11 + kernel_entry(173u) * b12 + kernel_entry(174u) * b13 + kernel_entry(175u) * b14 + kernel_entry(176u) * b15 + kernel_entry(177u) * b16 + kernel_entry(178u) * b17 + kernel_entry(179u) * b18);
                o11 += -st * b11 + (kernel_entry(180u) * b1 + kernel_entry(181u) * b2 + kernel_entry(182u) * b3 + kernel_entry(183u) * b4 + kernel_entry(184u) * b5 + kernel_entry(185u) * b6 + kernel_entry(186u) * b7 + kernel_entry(187u) * b8 + kernel_entry(188u) * b9 + kernel_entry(189u) * b10 + kernel_entry(190u) * b11 + kernel_entry(191u) * b12 + kernel_entry(192u) * b13 + kernel_entry(193u) * b14 + kernel_entry(194u) * b15 + kernel_entry(195u) * b16 + kernel_entry(196u) * b17 + kernel_entry(197u) * b18);
                o12 += -st * b12 + (kernel_entry(198u) * b1 + kernel_entry(199u) * b2 + kernel_entry(200u) * b3 + kernel_entry(201u) * b4 + kernel_entry(202u) * b5 + kernel_entry(203u) * b6 + kernel_entry(204u) * b7 + kernel_entry(205u) * b8 + kernel_entry(206u) * b9 + kernel_entry(207u) * b10 + kernel_entry(208u) * b11 + kernel_entry(209u) * b12 + kernel_entry(210u) * b13 + kernel_entry(211u) * b14 + kernel_entry(212u) * b15 + kernel_entry(213u) * b16 + kernel_entry(214u) * b17 + kernel_entry(215u) * b18);
                o13 += -st * b13 + (kernel_entry(216u) * b1 + kernel_entry(217u) * b2 + kernel_entry(218u) * b3 + kernel_entry(219u) * b4 + kernel_entry(220u) * b5 + kernel_entry(221u) * b6 + kernel_entry(222u) * b7 + kernel_entry(223u) * b8 + kernel_entry(224u) * b9 + kernel_entry(225u) * b10 + kernel_entry(226u) * b11 + kernel_entry(227u) * b12 + kernel_entry(228u) * b13 + kernel_entry(229u) * b14 + kernel_entry(230u) * b15 + kernel_entry(231u) * b16 + kernel_entry(232u) * b17 + kernel_entry(233u) * b18);
                o14 += -st * b14 + (kernel_entry(234u) * b1 + kernel_entry(235u) * b2 + kernel_entry(236u) * b3 + kernel_entry(237u) * b4 + kernel_entry(238u) * b5 + kernel_entry(239u) * b6 + kernel_entry(240u) * b7 + kernel_entry(241u) * b8 + kernel_entry(242u) * b9 + kernel_entry(243u) * b10 + kernel_entry(244u) * b11 + kernel_entry(245u) * b12 + kernel_entry(246u) * b13 + kernel_entry(247u) * b14 + kernel_entry(248u) * b15 + kernel_entry(249u) * b16 + kernel_entry(250u) * b17 + kernel_entry(251u) * b18);
                o15 += -st * b15 + (kernel_entry(252u) * b1 + kernel_entry(253u) * b2 + kernel_entry(254u) * b3 + kernel_entry(255u) * b4 + kernel_entry(256u) * b5 + kernel_entry(257u) * b6 + kernel_entry(258u) * b7 + kernel_entry(259u) * b8 + kernel_entry(260u) * b9 + kernel_entry(261u) * b10 + kernel_entry(262u) * b11 + kernel_entry(263u) * b12 + kernel_entry(264u) * b13 + kernel_entry(265u) * b14 + kernel_entry(266u) * b15 + kernel_entry(267u) * b16 + kernel_entry(268u) * b17 + kernel_entry(269u) * b18);
                o16 += -st * b16 + (kernel_entry(270u) * b1 + kernel_entry(271u) * b2 + kernel_entry(272u) * b3 + kernel_entry(273u) * b4 + kernel_entry(274u) * b5 + kernel_entry(275u) * b6 + kernel_entry(276u) * b7 + kernel_entry(277u) * b8 + kernel_entry(278u) * b9 + kernel_entry(279u) * b10 + kernel_entry(280u) * b11 + kernel_entry(281u) * b12 + kernel_entry(282u) * b13 + kernel_entry(283u) * b14 + kernel_entry(284u) * b15 + kernel_entry(285u) * b16 + kernel_entry(286u) * b17 + kernel_entry(287u) * b18);
                o17 += -st * b17 + (kernel_entry(288u) * b1 + kernel_entry(289u) * b2 + kernel_entry(290u) * b3 + kernel_entry(291u) * b4 + kernel_entry(292u) * b5 + kernel_entry(293u) * b6 + kernel_entry(294u) * b7 + kernel_entry(295u) * b8 + kernel_entry(296u) * b9 + kernel_entry(297u) * b10 + kernel_entry(298u) * b11 + kernel_entry(299u) * b12 + kernel_entry(300u) * b13 + kernel_entry(301u) * b14 + kernel_entry(302u) * b15 + kernel_entry(303u) * b16 + kernel_entry(304u) * b17 + kernel_entry(305u) * b18);
                o18 += -st * b18 + (kernel_entry(306u) * b1 + kernel_entry(307u) * b2 + kernel_entry(308u) * b3 + kernel_entry(309u) * b4 + kernel_entry(310u) * b5 + kernel_entry(311u) * b6 + kernel_entry(312u) * b7 + kernel_entry(313u) * b8 + kernel_entry(314u) * b9 + kernel_entry(315u) * b10 + kernel_entry(316u) * b11 + kernel_entry(317u) * b12 + kernel_entry(318u) * b13 + kernel_entry(319u) * b14 + kernel_entry(320u) * b15 + kernel_entry(321u) * b16 + kernel_entry(322u) * b17 + kernel_entry(323u) * b18);
            }
        }
        // brown material
        {
            let dc = density[n + idx];
            let sa = params.sigma_a.y;
            let ss = params.sigma_s.y;
            let st = sa + ss;
            rest_scale += dc;
            if dc > 0.0 && st > 0.0 {
                let sd = diagonal_scale(dc, st);
                let b1 = dc * f1;
                let b2 = dc * f2;
                let b3 = dc * f3;
                let b4 = dc * f4;
                let b5 = dc * f5;
                let b6 = dc * f6;
                let b7 = sd * f7;
                let b8 = sd * f8;
                let b9 = sd * f9;
                let b10 = sd * f10;
                let b11 = sd * f11;
                let b12 = sd * f12;
                let b13 = sd * f13;
                let b14 = sd * f14;
                let b15 = sd * f15;
                let b16 = sd * f16;
                let b17 = sd * f17;
                let b18 = sd * f18;
                let sb = b1 + b2 + b3 + b4 + b5 + b6 + b7 + b8 + b9 + b10 + b11 + b12 + b13 + b14 + b15 + b16 + b17 + b18;
                absorbed += sa * sb;
                o1 += -st * b1 + ss * b2;
                o2 += -st * b2 + ss * b1;
                o3 += -st * b3 + ss * b4;
                o4 += -st * b4 + ss * b3;
                o5 += -st * b5 + ss * b6;
                o6 += -st * b6 + ss * b5;
                o7 += -st * b7 + ss * b8;
                o8 += -st * b8 + ss * b7;
                o9 += -st * b9 + ss * b10;
                o10 += -st * b10 + ss * b9;
                o11 += -st * b11 + ss * b12;
                o12 += -st * b12 + ss * b11;
                o13 += -st * b13 + ss * b14;
                o14 += -st * b14 + ss * b13;
                o15 += -st * b15 + ss * b16;
                o16 += -st * b16 + ss * b15;
                o17 += -st * b17 + ss * b18;
                o18 += -st * b18 + ss * b17;
            }
        }
        if params.reemit != 0u {
            o1 += 0.083333336 * rest_scale * f0;
            o2 += 0.083333336 * rest_scale * f0;
            o3 += 0.083333336 * rest_scale * f0;
            o4 += 0.083333336 * rest_scale * f0;
            o5 += 0.083333336 * rest_scale * f0;
            o6 += 0.083333336 * rest_scale * f0;
            o7 += 0.041666668 * rest_scale * f0;
            o8 += 0.041666668 * rest_scale * f0;
            o9 += 0.041666668 * rest_scale * f0;
            o10 += 0.041666668 * rest_scale * f0;
            o11 += 0.041666668 * rest_scale * f0;
            o12 += 0.041666668 * rest_scale * f0;
            o13 += 0.041666668 * rest_scale * f0;
            o14 += 0.041666668 * rest_scale * f0;
            o15 += 0.041666668 * rest_scale * f0;
            o16 += 0.041666668 * rest_scale * f0;
            o17 += 0.041666668 * rest_scale * f0;
            o18 += 0.041666668 * rest_scale * f0;
        }
// @generated collide end
        if params.reemit != 0u {
            f0 = f0 - rest_scale * f0 + absorbed;
        } else {
            f0 = absorbed;
        }
        if params.ground_albedo > 0.0 && z == 0 {
            ground[params.ground_out_offset + idx] = o6 + o12 + o13 + o16 + o17;
        }
        // @generated store begin
        f_out_0[0u * n + idx] = f0;
        f_out_0[1u * n + idx] = o1;
        f_out_0[2u * n + idx] = o2;
        f_out_0[3u * n + idx] = o3;
        f_out_0[4u * n + idx] = o4;
        f_out_0[5u * n + idx] = o5;
        f_out_0[6u * n + idx] = o6;
        f_out_0[7u * n + idx] = o7;
        f_out_0[8u * n + idx] = o8;
        f_out_0[9u * n + idx] = o9;
        f_out_1[0u * n + idx] = o10;
        f_out_1[1u * n + idx] = o11;
        f_out_1[2u * n + idx] = o12;
        f_out_1[3u * n + idx] = o13;
        f_out_1[4u * n + idx] = o14;
        f_out_1[5u * n + idx] = o15;
        f_out_1[6u * n + idx] = o16;
        f_out_1[7u * n + idx] = o17;
        f_out_1[8u * n + idx] = o18;
// @generated store end
        if params.check != 0u {
            delta = abs(phi - phi_ref[idx]);
            phi_ref[idx] = phi;
        }
    }
    if params.check != 0u {
        partial_delta[lane] = delta;
        partial_phi[lane] = phi;
        workgroupBarrier();
        for (var stride = WORKGROUP_SIZE / 2u; stride > 0u; stride = stride / 2u) {
            if lane < stride {
                partial_delta[lane] += partial_delta[lane + stride];
                partial_phi[lane] += partial_phi[lane + stride];
            }
            workgroupBarrier();
        }
        if lane == 0u {
            partials[workgroup_index] = vec2<f32>(partial_delta[0], partial_phi[0]);
        }
    }
}

// The uncollided boundary field (lb-model §4.5), the CPU solver's warm start: for every moving
// direction m with inflow, march from where the lattice line through r enters the lattice to r,
// keeping the arrival times the survival 1 − Σ_c s^c σ_t^c of each site (the post-collision
// population of m at r). Writes every plane of the output copy; f_0 and unlit directions are 0.
@compute @workgroup_size(128, 1, 1)
fn lb_warm_main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let idx = (wg.x + wg.y * params.grid_x_workgroups) * WORKGROUP_SIZE + lane;
    let n = params.site_count;
    if idx >= n {
        return;
    }
    let r = vec3<i32>(i32(idx % params.nx), i32((idx / params.nx) % params.ny), i32(idx / (params.nx * params.ny)));
    let dims = vec3<i32>(i32(params.nx), i32(params.ny), i32(params.nz));
    // @generated warm begin
    f_out_0[0u * n + idx] = 0.0;
    {
        var v = params.inflow[0][1];
        if v > 0.0 {
            let e = vec3<i32>(1, 0, 0);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += dc * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += dc * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_0[1u * n + idx] = v;
    }
    {
        var v = params.inflow[0][2];
        if v > 0.0 {
            let e = vec3<i32>(-1, 0, 0);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += dc * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += dc * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_0[2u * n + idx] = v;
    }
    {
        var v = params.inflow[0][3];
        if v > 0.0 {
            let e = vec3<i32>(0, 1, 0);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += dc * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += dc * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_0[3u * n + idx] = v;
    }
    {
        var v = params.inflow[1][0];
        if v > 0.0 {
            let e = vec3<i32>(0, -1, 0);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += dc * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += dc * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_0[4u * n + idx] = v;
    }
    {
        var v = params.inflow[1][1];
        if v > 0.0 {
            let e = vec3<i32>(0, 0, 1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += dc * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += dc * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_0[5u * n + idx] = v;
    }
    {
        var v = params.inflow[1][2];
        if v > 0.0 {
            let e = vec3<i32>(0, 0, -1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += dc * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += dc * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_0[6u * n + idx] = v;
    }
    {
        var v = params.inflow[1][3];
        if v > 0.0 {
            let e = vec3<i32>(1, 1, 0);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_0[7u * n + idx] = v;
    }
    {
        var v = params.inflow[2][0];
        if v > 0.0 {
            let e = vec3<i32>(-1, -1, 0);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_0[8u * n + idx] = v;
    }
    {
        var v = params.inflow[2][1];
        if v > 0.0 {
            let e = vec3<i32>(1, -1, 0);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_0[9u * n + idx] = v;
    }
    {
        var v = params.inflow[2][2];
        if v > 0.0 {
            let e = vec3<i32>(-1, 1, 0);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_1[0u * n + idx] = v;
    }
    {
        var v = params.inflow[2][3];
        if v > 0.0 {
            let e = vec3<i32>(1, 0, 1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_1[1u * n + idx] = v;
    }
    {
        var v = params.inflow[3][0];
        if v > 0.0 {
            let e = vec3<i32>(-1, 0, -1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_1[2u * n + idx] = v;
    }
    {
        var v = params.inflow[3][1];
        if v > 0.0 {
            let e = vec3<i32>(1, 0, -1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_1[3u * n + idx] = v;
    }
    {
        var v = params.inflow[3][2];
        if v > 0.0 {
            let e = vec3<i32>(-1, 0, 1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_1[4u * n + idx] = v;
    }
    {
        var v = params.inflow[3][3];
        if v > 0.0 {
            let e = vec3<i32>(0, 1, 1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_1[5u * n + idx] = v;
    }
    {
        var v = params.inflow[4][0];
        if v > 0.0 {
            let e = vec3<i32>(0, -1, -1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_1[6u * n + idx] = v;
    }
    {
        var v = params.inflow[4][1];
        if v > 0.0 {
            let e = vec3<i32>(0, 1, -1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_1[7u * n + idx] = v;
    }
    {
        var v = params.inflow[4][2];
        if v > 0.0 {
            let e = vec3<i32>(0, -1, 1);
            var p = r;
            var k = 0;
            loop {
                let q = p - e;
                if any(q < vec3<i32>(0)) || any(q >= dims) { break; }
                p = q;
                k += 1;
            }
            for (var j = 0; j <= k; j++) {
                let i = u32(p.x + dims.x * (p.y + dims.y * p.z));
                var loss = 0.0;
                {
                    let dc = density[i];
                    let st = params.sigma_a.x + params.sigma_s.x;
                    loss += diagonal_scale(dc, st) * st;
                }
                {
                    let dc = density[n + i];
                    let st = params.sigma_a.y + params.sigma_s.y;
                    loss += diagonal_scale(dc, st) * st;
                }
                v = v - v * loss;
                p += e;
            }
        }
        f_out_1[8u * n + idx] = v;
    }
// @generated warm end
}

// Transport sweeps (the CPU solver's `sweep_start`, sink mode with open faces): after a step has
// turned the state A (f_in) into B = C(S(A)) (f_out), each moving direction m is marched along
// its lattice lines in the order of e_m, so that every site reads a source site already done:
//   f'_m(r) = B'_m(r − e_m)   (the inflow where r − e_m is outside)
//   B'_m(r) = B_m(r) + a_m(r) (f'_m(r) − f_m(r)),   f_m(r) = A_m(r − e_m) (or the old inflow)
// with a_m = 1 + Σ_c s^c_m (K^c_mm − σ_t^c) the part of the collision that keeps a population in
// its own direction. B_m − a_m f_m is the in-scatter from the other directions, so this is the
// source iteration f' = S(a f' + q(f)) of discrete-ordinates transport with the step's own
// operator; its fixed point is the step's. The downward and horizontal directions (e_z ≤ 0) go
// first; `lb_bottom_main` then stores their new flux through the bottom face, which the upward
// march reflects (the entry inflow of an upward line differs between f and f' by the ground).
// The two entry points, `lb_march_down_main` and `lb_march_up_main`, are generated below.
// One invocation per lattice line of each direction of the phase; the lines of a direction
// start on its entry faces (the sites whose r − e_m lies outside).

// Lines per direction, an upper bound: the three face areas.
fn lines_per_direction() -> u32 {
    return params.nx * params.ny + params.ny * params.nz + params.nx * params.nz;
}

// @generated march begin
@compute @workgroup_size(128, 1, 1)
fn lb_march_down_main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let idx = (wg.x + wg.y * params.grid_x_workgroups) * WORKGROUP_SIZE + lane;
    let n = params.site_count;
    if idx >= n {
        return;
    }
    let dims = vec3<i32>(i32(params.nx), i32(params.ny), i32(params.nz));
    let lines = lines_per_direction();
    for (var t = idx; t < 13u * lines; t += n) {
        let l = t % lines;
        switch t / lines {
            case 0u: {
                let e = vec3<i32>(1, 0, 0);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(0, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                }
                if ok {
                    var f_new = params.inflow[0][1];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (kernel_entry(0u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (0.0 - st);
                            }
                        }
                        let post = f_out_0[1u * n + i] + a * (f_new - f_old);
                        f_out_0[1u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_0[1u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 1u: {
                let e = vec3<i32>(-1, 0, 0);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(dims.x - 1, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                }
                if ok {
                    var f_new = params.inflow[0][2];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (kernel_entry(19u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (0.0 - st);
                            }
                        }
                        let post = f_out_0[2u * n + i] + a * (f_new - f_old);
                        f_out_0[2u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_0[2u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 2u: {
                let e = vec3<i32>(0, 1, 0);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.x * dims.z {
                    r = vec3<i32>(q % dims.x, 0, q / dims.x);
                    ok = true;
                } else {
                    q -= dims.x * dims.z;
                }
                if ok {
                    var f_new = params.inflow[0][3];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (kernel_entry(38u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (0.0 - st);
                            }
                        }
                        let post = f_out_0[3u * n + i] + a * (f_new - f_old);
                        f_out_0[3u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_0[3u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 3u: {
                let e = vec3<i32>(0, -1, 0);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.x * dims.z {
                    r = vec3<i32>(q % dims.x, dims.y - 1, q / dims.x);
                    ok = true;
                } else {
                    q -= dims.x * dims.z;
                }
                if ok {
                    var f_new = params.inflow[1][0];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (kernel_entry(57u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (0.0 - st);
                            }
                        }
                        let post = f_out_0[4u * n + i] + a * (f_new - f_old);
                        f_out_0[4u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_0[4u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 4u: {
                let e = vec3<i32>(0, 0, -1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.x * dims.y {
                    r = vec3<i32>(q % dims.x, q / dims.x, dims.z - 1);
                    ok = true;
                } else {
                    q -= dims.x * dims.y;
                }
                if ok {
                    var f_new = params.inflow[1][2];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (kernel_entry(95u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (0.0 - st);
                            }
                        }
                        let post = f_out_0[6u * n + i] + a * (f_new - f_old);
                        f_out_0[6u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_0[6u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 5u: {
                let e = vec3<i32>(1, 1, 0);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(0, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                    if q < (dims.x - 1) * dims.z {
                        r = vec3<i32>(q % (dims.x - 1) + 1, 0, q / (dims.x - 1));
                        ok = true;
                    } else {
                        q -= (dims.x - 1) * dims.z;
                    }
                }
                if ok {
                    var f_new = params.inflow[1][3];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(114u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_0[7u * n + i] + a * (f_new - f_old);
                        f_out_0[7u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_0[7u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 6u: {
                let e = vec3<i32>(-1, -1, 0);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(dims.x - 1, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                    if q < (dims.x - 1) * dims.z {
                        r = vec3<i32>(q % (dims.x - 1), dims.y - 1, q / (dims.x - 1));
                        ok = true;
                    } else {
                        q -= (dims.x - 1) * dims.z;
                    }
                }
                if ok {
                    var f_new = params.inflow[2][0];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(133u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_0[8u * n + i] + a * (f_new - f_old);
                        f_out_0[8u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_0[8u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 7u: {
                let e = vec3<i32>(1, -1, 0);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(0, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                    if q < (dims.x - 1) * dims.z {
                        r = vec3<i32>(q % (dims.x - 1) + 1, dims.y - 1, q / (dims.x - 1));
                        ok = true;
                    } else {
                        q -= (dims.x - 1) * dims.z;
                    }
                }
                if ok {
                    var f_new = params.inflow[2][1];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(152u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_0[9u * n + i] + a * (f_new - f_old);
                        f_out_0[9u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_0[9u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 8u: {
                let e = vec3<i32>(-1, 1, 0);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(dims.x - 1, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                    if q < (dims.x - 1) * dims.z {
                        r = vec3<i32>(q % (dims.x - 1), 0, q / (dims.x - 1));
                        ok = true;
                    } else {
                        q -= (dims.x - 1) * dims.z;
                    }
                }
                if ok {
                    var f_new = params.inflow[2][2];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(171u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_1[0u * n + i] + a * (f_new - f_old);
                        f_out_1[0u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_1[0u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 9u: {
                let e = vec3<i32>(-1, 0, -1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(dims.x - 1, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                    if q < (dims.x - 1) * dims.y {
                        r = vec3<i32>(q % (dims.x - 1), q / (dims.x - 1), dims.z - 1);
                        ok = true;
                    } else {
                        q -= (dims.x - 1) * dims.y;
                    }
                }
                if ok {
                    var f_new = params.inflow[3][0];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(209u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_1[2u * n + i] + a * (f_new - f_old);
                        f_out_1[2u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_1[2u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 10u: {
                let e = vec3<i32>(1, 0, -1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(0, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                    if q < (dims.x - 1) * dims.y {
                        r = vec3<i32>(q % (dims.x - 1) + 1, q / (dims.x - 1), dims.z - 1);
                        ok = true;
                    } else {
                        q -= (dims.x - 1) * dims.y;
                    }
                }
                if ok {
                    var f_new = params.inflow[3][1];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(228u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_1[3u * n + i] + a * (f_new - f_old);
                        f_out_1[3u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_1[3u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 11u: {
                let e = vec3<i32>(0, -1, -1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.x * dims.z {
                    r = vec3<i32>(q % dims.x, dims.y - 1, q / dims.x);
                    ok = true;
                } else {
                    q -= dims.x * dims.z;
                    if q < dims.x * (dims.y - 1) {
                        r = vec3<i32>(q % dims.x, q / dims.x, dims.z - 1);
                        ok = true;
                    } else {
                        q -= dims.x * (dims.y - 1);
                    }
                }
                if ok {
                    var f_new = params.inflow[4][0];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(285u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_1[6u * n + i] + a * (f_new - f_old);
                        f_out_1[6u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_1[6u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 12u: {
                let e = vec3<i32>(0, 1, -1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.x * dims.z {
                    r = vec3<i32>(q % dims.x, 0, q / dims.x);
                    ok = true;
                } else {
                    q -= dims.x * dims.z;
                    if q < dims.x * (dims.y - 1) {
                        r = vec3<i32>(q % dims.x, q / dims.x + 1, dims.z - 1);
                        ok = true;
                    } else {
                        q -= dims.x * (dims.y - 1);
                    }
                }
                if ok {
                    var f_new = params.inflow[4][1];
                    var f_old = f_new;
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(304u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_1[7u * n + i] + a * (f_new - f_old);
                        f_out_1[7u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_1[7u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            default: {}
        }
    }
}

@compute @workgroup_size(128, 1, 1)
fn lb_march_up_main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let idx = (wg.x + wg.y * params.grid_x_workgroups) * WORKGROUP_SIZE + lane;
    let n = params.site_count;
    if idx >= n {
        return;
    }
    let dims = vec3<i32>(i32(params.nx), i32(params.ny), i32(params.nz));
    let lines = lines_per_direction();
    for (var t = idx; t < 5u * lines; t += n) {
        let l = t % lines;
        switch t / lines {
            case 0u: {
                let e = vec3<i32>(0, 0, 1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.x * dims.y {
                    r = vec3<i32>(q % dims.x, q / dims.x, 0);
                    ok = true;
                } else {
                    q -= dims.x * dims.y;
                }
                if ok {
                    var f_new = params.inflow[1][1];
                    var f_old = f_new;
                    if params.ground_albedo > 0.0 {
                        f_new += ground_inflow_at(r.x, r.y, r.z, e, 5u, params.ground_out_offset);
                        f_old += ground_inflow_at(r.x, r.y, r.z, e, 5u, params.ground_in_offset);
                    }
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (kernel_entry(76u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += dc * (0.0 - st);
                            }
                        }
                        let post = f_out_0[5u * n + i] + a * (f_new - f_old);
                        f_out_0[5u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_0[5u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 1u: {
                let e = vec3<i32>(1, 0, 1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(0, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                    if q < (dims.x - 1) * dims.y {
                        r = vec3<i32>(q % (dims.x - 1) + 1, q / (dims.x - 1), 0);
                        ok = true;
                    } else {
                        q -= (dims.x - 1) * dims.y;
                    }
                }
                if ok {
                    var f_new = params.inflow[2][3];
                    var f_old = f_new;
                    if params.ground_albedo > 0.0 {
                        f_new += ground_inflow_at(r.x, r.y, r.z, e, 11u, params.ground_out_offset);
                        f_old += ground_inflow_at(r.x, r.y, r.z, e, 11u, params.ground_in_offset);
                    }
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(190u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_1[1u * n + i] + a * (f_new - f_old);
                        f_out_1[1u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_1[1u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 2u: {
                let e = vec3<i32>(-1, 0, 1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.y * dims.z {
                    r = vec3<i32>(dims.x - 1, q % dims.y, q / dims.y);
                    ok = true;
                } else {
                    q -= dims.y * dims.z;
                    if q < (dims.x - 1) * dims.y {
                        r = vec3<i32>(q % (dims.x - 1), q / (dims.x - 1), 0);
                        ok = true;
                    } else {
                        q -= (dims.x - 1) * dims.y;
                    }
                }
                if ok {
                    var f_new = params.inflow[3][2];
                    var f_old = f_new;
                    if params.ground_albedo > 0.0 {
                        f_new += ground_inflow_at(r.x, r.y, r.z, e, 14u, params.ground_out_offset);
                        f_old += ground_inflow_at(r.x, r.y, r.z, e, 14u, params.ground_in_offset);
                    }
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(247u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_1[4u * n + i] + a * (f_new - f_old);
                        f_out_1[4u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_1[4u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 3u: {
                let e = vec3<i32>(0, 1, 1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.x * dims.z {
                    r = vec3<i32>(q % dims.x, 0, q / dims.x);
                    ok = true;
                } else {
                    q -= dims.x * dims.z;
                    if q < dims.x * (dims.y - 1) {
                        r = vec3<i32>(q % dims.x, q / dims.x + 1, 0);
                        ok = true;
                    } else {
                        q -= dims.x * (dims.y - 1);
                    }
                }
                if ok {
                    var f_new = params.inflow[3][3];
                    var f_old = f_new;
                    if params.ground_albedo > 0.0 {
                        f_new += ground_inflow_at(r.x, r.y, r.z, e, 15u, params.ground_out_offset);
                        f_old += ground_inflow_at(r.x, r.y, r.z, e, 15u, params.ground_in_offset);
                    }
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(266u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_1[5u * n + i] + a * (f_new - f_old);
                        f_out_1[5u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_1[5u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            case 4u: {
                let e = vec3<i32>(0, -1, 1);
                var q = i32(l);
                var ok = false;
                var r = vec3<i32>(0);
                if q < dims.x * dims.z {
                    r = vec3<i32>(q % dims.x, dims.y - 1, q / dims.x);
                    ok = true;
                } else {
                    q -= dims.x * dims.z;
                    if q < dims.x * (dims.y - 1) {
                        r = vec3<i32>(q % dims.x, q / dims.x, 0);
                        ok = true;
                    } else {
                        q -= dims.x * (dims.y - 1);
                    }
                }
                if ok {
                    var f_new = params.inflow[4][2];
                    var f_old = f_new;
                    if params.ground_albedo > 0.0 {
                        f_new += ground_inflow_at(r.x, r.y, r.z, e, 18u, params.ground_out_offset);
                        f_old += ground_inflow_at(r.x, r.y, r.z, e, 18u, params.ground_in_offset);
                    }
                    loop {
                        let i = u32(r.x + dims.x * (r.y + dims.y * r.z));
                        var a = 1.0;
                        {
                            let dc = density[i];
                            let st = params.sigma_a.x + params.sigma_s.x;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (kernel_entry(323u) - st);
                            }
                        }
                        {
                            let dc = density[n + i];
                            let st = params.sigma_a.y + params.sigma_s.y;
                            if dc > 0.0 && st > 0.0 {
                                a += diagonal_scale(dc, st) * (0.0 - st);
                            }
                        }
                        let post = f_out_1[8u * n + i] + a * (f_new - f_old);
                        f_out_1[8u * n + i] = post;
                        let next = r + e;
                        if any(next < vec3<i32>(0)) || any(next >= dims) { break; }
                        f_old = f_in_1[8u * n + i];
                        f_new = post;
                        r = next;
                    }
                }
            }
            default: {}
        }
    }
}

// @generated march end

// The downward flux of f_out through the bottom face per column, into the region the next step
// reads (what the step writes for its own output).
@compute @workgroup_size(128, 1, 1)
fn lb_bottom_main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let idx = (wg.x + wg.y * params.grid_x_workgroups) * WORKGROUP_SIZE + lane;
    let n = params.site_count;
    if idx >= params.nx * params.ny {
        return;
    }
    // @generated bottom begin
    ground[params.ground_out_offset + idx] = f_out_0[6u * n + idx] + f_out_1[2u * n + idx] + f_out_1[3u * n + idx] + f_out_1[6u * n + idx] + f_out_1[7u * n + idx];
// @generated bottom end
}
