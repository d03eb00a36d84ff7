// Sums the per-workgroup (Σ|Δφ|, Σφ) partials of step.wgsl into one pair, in one workgroup.

struct LbReduceParams {
    partial_count: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: LbReduceParams;
@group(0) @binding(1) var<storage, read> partials: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read_write> total: array<vec2<f32>>;

var<workgroup> sums: array<vec2<f32>, 256>;

@compute @workgroup_size(256, 1, 1)
fn lb_reduce_main(@builtin(local_invocation_index) lane: u32) {
    var acc = vec2<f32>(0.0);
    for (var i = lane; i < params.partial_count; i += 256u) {
        acc += partials[i];
    }
    sums[lane] = acc;
    workgroupBarrier();
    for (var stride = 128u; stride > 0u; stride = stride / 2u) {
        if lane < stride {
            sums[lane] += sums[lane + stride];
        }
        workgroupBarrier();
    }
    if lane == 0u {
        total[0] = sums[0];
    }
}
