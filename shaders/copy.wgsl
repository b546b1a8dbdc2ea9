// Plain buffer copy, for the bandwidth probe in benchmark reports.

struct Params {
    n: u32,  // vec4 elements
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;

@compute @workgroup_size(256)
fn main(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    for (var i = gid.x; i < p.n; i += nwg.x * 256u) {
        dst[i] = src[i];
    }
}
