// Lagged products of a stacked, standardised signal, summed per block of time.
//
// z is time-major interleaved: z[t * c + i]. Each block is (first sample,
// length) inside the uploaded window; the window holds max_lag samples of
// history before every block. One workgroup per block (x, looping when there
// are more blocks than groups) and per group of 256 output slots (y). A slot
// is one channel pair (i, j) and LG = 8 consecutive lags d0 .. d0 + 7: the
// thread keeps z_j(t - d0 - k), k < 8, in a shift register (two vec4), so
// each step costs two shared loads for eight multiply-adds. Sums run per tile (short) and
// then per block, to keep f32 rounding small; blocks are summed in f64 on the
// CPU. The CPU twin (src/gpu/gram/twin.rs) follows this order.

struct Params {
    channels: u32,
    max_lag: u32,
    pairs: u32,      // channels * channels
    slots: u32,      // pairs * lag groups
    tile_len: u32,   // tile_len + max_lag rows fit in `tile`
    blocks: u32,
    per_block: u32,  // (max_lag + 1) * pairs partial sums per block
    pad: u32,
}

const WG: u32 = 256u;
const LG: u32 = 8u;
const TILE_FLOATS: u32 = 4096u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> z: array<f32>;
@group(0) @binding(2) var<storage, read> blocks: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read_write> partials: array<f32>;

var<workgroup> tile: array<f32, TILE_FLOATS>;

// Channel j of tile row `r`, row 0 for r < 0.
fn row(r: i32, j: u32) -> f32 {
    return tile[u32(max(r, 0)) * p.channels + j];
}

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c = p.channels;
    let lag = p.max_lag;
    let slot = wg.y * WG + lid;
    let live = slot < p.slots;
    let pair = slot % p.pairs;
    let d0 = (slot / p.pairs) * LG;
    let i = pair / c;
    let j = pair % c;

    for (var b = wg.x; b < p.blocks; b += nwg.x) {
        let blk = blocks[b];
        var acc_lo = vec4<f32>();
        var acc_hi = vec4<f32>();
        for (var t0 = 0u; t0 < blk.y; t0 += p.tile_len) {
            let tl = min(p.tile_len, blk.y - t0);
            // Rows: samples blk.x + t0 - lag .. blk.x + t0 + tl - 1.
            let base = (blk.x + t0 - lag) * c;
            let count = (tl + lag) * c;
            workgroupBarrier();
            for (var k = lid; k < count; k += WG) {
                tile[k] = z[base + k];
            }
            workgroupBarrier();
            if (live) {
                // w = (w_lo, w_hi) holds z_j(tau - d0 - k), k < LG, at step
                // tau; before the first step it holds tau = -1 (rows below 0
                // feed lags > max_lag, which are never written).
                let r = i32(lag) - 1 - i32(d0);
                var w_lo = vec4<f32>(row(r, j), row(r - 1, j), row(r - 2, j), row(r - 3, j));
                var w_hi = vec4<f32>(row(r - 4, j), row(r - 5, j), row(r - 6, j), 0.0);
                var t_lo = vec4<f32>();
                var t_hi = vec4<f32>();
                for (var tau = 0u; tau < tl; tau++) {
                    w_hi = vec4<f32>(w_lo.w, w_hi.xyz);
                    w_lo = vec4<f32>(tile[(tau + lag - d0) * c + j], w_lo.xyz);
                    let zi = tile[(tau + lag) * c + i];
                    t_lo += zi * w_lo;
                    t_hi += zi * w_hi;
                }
                acc_lo += t_lo;
                acc_hi += t_hi;
            }
        }
        if (live) {
            for (var k = 0u; k < LG; k++) {
                let d = d0 + k;
                if (d <= lag) {
                    let v = select(acc_hi[k % 4u], acc_lo[k % 4u], k < 4u);
                    partials[b * p.per_block + d * p.pairs + pair] = v;
                }
            }
        }
    }
}
