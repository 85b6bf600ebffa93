// LayerNorm or RMSNorm of one row per workgroup, then an optional weight (w or 1 + w), bias and
// AdaLN/adaRMS modulation y · (1 + T[scale..]) + T[shift..]; see backend::Norm. LayerNorm takes two
// passes (mean, then the mean of squared deviations: a one-pass E[x²] - E[x]² loses digits when
// |mean| ≫ std).
//
// Injected: WG, `struct Params` (params::NormParams). The IN_PLACE variant normalises `dst` itself
// and has no source binding (a buffer cannot be bound read-only and read-write at once).

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> table: array<f32>;
//#if IN_PLACE
fn src_at(i: u32) -> f32 { return dst[i]; }
//#else
@group(0) @binding(5) var<storage, read> src: array<f32>;
fn src_at(i: u32) -> f32 { return src[i]; }
//#endif

const KIND_LAYER: u32 = 0u;
const SCALE_WEIGHT: u32 = 1u;
const SCALE_ONE_PLUS: u32 = 2u;

var<workgroup> red: array<f32, WG>;

fn block_sum(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            red[lid] += red[lid + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(WG)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = wid.y * nwg.x + wid.x;
    if row >= p.rows {
        return;
    }
    let base = row * p.cols;
    let n = f32(p.cols);
    var mean = 0.0;
    var inv = 0.0;
    if p.kind == KIND_LAYER {
        var s = 0.0;
        for (var j = lid; j < p.cols; j += WG) {
            s += src_at(base + j);
        }
        mean = block_sum(s, lid) / n;
        var q = 0.0;
        for (var j = lid; j < p.cols; j += WG) {
            let d = src_at(base + j) - mean;
            q += d * d;
        }
        inv = 1.0 / sqrt(block_sum(q, lid) / n + p.eps);
    } else {
        var q = 0.0;
        for (var j = lid; j < p.cols; j += WG) {
            let x = src_at(base + j);
            q += x * x;
        }
        inv = 1.0 / sqrt(block_sum(q, lid) / n + p.eps);
    }
    for (var j = lid; j < p.cols; j += WG) {
        var v = (src_at(base + j) - mean) * inv;
        if p.scale_mode == SCALE_WEIGHT {
            v = v * weight[p.w_off + j];
        } else if p.scale_mode == SCALE_ONE_PLUS {
            v = v * (1.0 + weight[p.w_off + j]);
        }
        if p.has_bias != 0u {
            v = v + bias[p.b_off + j];
        }
        if p.has_mod != 0u {
            v = v * (1.0 + table[p.scale_off + j]) + table[p.shift_off + j];
        }
        dst[base + j] = v;
    }
}
