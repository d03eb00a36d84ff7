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
        // @generated gather end
        phi = (f1 + f2 + f3 + f4 + f5 + f6) + 1.4142135 * (f7 + f8 + f9 + f10 + f11 + f12 + f13 + f14 + f15 + f16 + f17 + f18);
        var absorbed = 0.0;
        var rest_scale = 0.0;
        // @generated collide begin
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
    // @generated bottom end
}
