// One lattice-Boltzmann step on a D3Q19 lattice (LB-SPEC §1–2, §4), "pull" form: the buffers
// hold post-collision populations; each site gathers f_i(r) = post_i(r - e_i) (or the boundary
// inflow of direction i when r - e_i lies outside a non-periodic face), collides
//   post_i = f_i + d(r) * (Σ_j Ω_ij f_j),  Ω_ij = -σ_t δ_ij + σ_s K_ij (+ w_i re-emission of f_0)
// and writes post(r). K_ij = w_i p̂_ij(g) is the normalised scattering kernel of the site's class.
// On check steps it also writes φ = Σ_{i≥1} f_i and one (Σ|Δφ|, Σφ) partial per workgroup.
//
// The lines between the @generated markers are replaced by `sylva_shaders::lb::step_source`
// with unrolled code: buffer bindings for the direction planes, the gather and the collision.
// Unrolling keeps the 19 populations in registers instead of a dynamically indexed array.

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
    // Boundary inflow per direction (index m in component m % 4 of inflow[m / 4]).
    inflow: array<vec4<f32>, 5>,
    // Per class (x: green, y: brown): absorption and scattering probability at d = 1.
    sigma_a: vec4<f32>,
    sigma_s: vec4<f32>,
}

struct LbScatterKernels {
    // K[class][i-1][j-1] for i, j = 1..18, row-major, 324 entries per class (green, brown).
    k: array<vec4<f32>, 162>,
}

@group(0) @binding(0) var<uniform> params: LbStepParams;
@group(0) @binding(1) var<uniform> kernels: LbScatterKernels;
// site_count f32 densities (as bits), then a bitset of brown sites (bit i % 32 of word i / 32).
@group(0) @binding(2) var<storage, read> geometry: array<u32>;
@group(0) @binding(3) var<storage, read_write> phi_ref: array<f32>;
@group(0) @binding(4) var<storage, read_write> partials: array<vec2<f32>>;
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

fn kernel_entry(index: u32) -> f32 {
    return kernels.k[index / 4u][index % 4u];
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
        let d = bitcast<f32>(geometry[idx]);
        let brown = (geometry[n + idx / 32u] >> (idx % 32u)) & 1u;
        // @generated gather begin
        // @generated gather end
        phi = f1 + f2 + f3 + f4 + f5 + f6 + f7 + f8 + f9 + f10 + f11 + f12 + f13 + f14 + f15 + f16 + f17 + f18;
        if d > 0.0 {
            let sa = select(params.sigma_a.x, params.sigma_a.y, brown == 1u);
            let ss = select(params.sigma_s.x, params.sigma_s.y, brown == 1u);
            let st = sa + ss;
            let kb = brown * 324u;
            let e0 = select(0.0, f0, params.reemit != 0u);
            f0 = f0 + d * (sa * phi - f0);
            // @generated collide begin
            // @generated collide end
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
