// Sums one step's downward post-collision flux over the bottom-face columns (written by
// step.wgsl) into the total that the next step spreads over the side faces' upward inflow
// (the CPU solver's `ground_mean`). One workgroup.

struct LbGroundParams {
    column_count: u32,
    offset: u32,
    total_index: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> params: LbGroundParams;
@group(0) @binding(1) var<storage, read_write> ground: array<f32>;

var<workgroup> sums: array<f32, 256>;

@compute @workgroup_size(256, 1, 1)
fn lb_ground_main(@builtin(local_invocation_index) lane: u32) {
    var acc = 0.0;
    for (var i = lane; i < params.column_count; i += 256u) {
        acc += ground[params.offset + i];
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
        ground[params.total_index] = sums[0];
    }
}
