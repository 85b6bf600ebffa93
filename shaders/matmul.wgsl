// y[row_out(v)] (=|+=) act(x[row_x(v)] · W[n]ᵀ + b[n]) for the M virtual rows v of up to MAX_GROUPS row
// groups sharing one weight matrix.
//
// The DiT multiplies 17-34 rows by each weight matrix, so the product is bound by weight bandwidth:
// each workgroup owns COLS output columns and walks all M rows itself (in register tiles of ROWS
// rows), so every weight element is read from memory once per call however many rows there are.
// LANES threads split K per column and reduce through workgroup memory at the end of each tile.
//
// Weights are stored K-quad-major, w[kq · N + n] = W[n, 4kq..4kq+4] (scalar path: w[k · N + n]), and
// the column is the fastest-varying invocation index: a warp holds COLS consecutive columns at
// 32 / COLS K positions, so its weight loads are COLS-vec4 (128-byte) contiguous runs and its
// activation loads hit only 32 / COLS distinct addresses per row (broadcast), instead of 32.
//
// Injected (src/gpu/kernels.rs): XV (activation vector type, vec4<f32> or f32), WV (weight vector
// type: vec4<f32>, vec4<f16>, f32 or f16), `dotv`, ROWS, COLS (output columns per workgroup, see
// kernels::MATMUL_COLS), LANES (threads along K per column, 256 / COLS), RED (rows reduced per round
// through workgroup memory; the (LANES + 1) stride avoids bank conflicts), MAX_GROUPS, and
// `struct Params` (params::MatmulParams: k_vec, n, m, n_groups, act, accumulate, bias_off, tile_rows,
// groups = (x_row, out_row, rows, first virtual row) per group).

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<XV>;
@group(0) @binding(2) var<storage, read> w: array<WV>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

// COLS × RED × (LANES + 1) floats: 8.4 KiB at COLS = 8.
var<workgroup> part: array<f32, COLS * RED * (LANES + 1u)>;
// Element offsets of the tile's x rows, shared rather than held in every thread's registers.
var<workgroup> xoff: array<u32, ROWS>;

// (x_row, out_row) of virtual row v.
fn row_of(v: u32) -> vec2<u32> {
    var g = 0u;
    loop {
        let gr = p.groups[g];
        if v < gr.w + gr.z || g + 1u >= p.n_groups {
            return vec2<u32>(gr.x + v - gr.w, gr.y + v - gr.w);
        }
        g += 1u;
    }
    return vec2<u32>(0u, 0u);
}

@compute @workgroup_size(COLS, LANES)
fn main(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let c = lid.x;
    let lane = lid.y;
    let n = wid.x * COLS + c;
    let live = n < p.n;
    // Columns past N load column N-1 (in bounds) and never store.
    let col = min(n, p.n - 1u);
    for (var r0 = 0u; r0 < p.m; r0 += p.tile_rows) {
        let nr = min(p.tile_rows, p.m - r0);
        let t = lane * COLS + c;
        if t < ROWS {
            // Rows past the tile repeat its last row: fixed trip counts keep `acc` in registers.
            xoff[t] = row_of(r0 + min(t, nr - 1u)).x * p.k_vec;
        }
        workgroupBarrier();
        var acc: array<f32, ROWS>;
        for (var kv = lane; kv < p.k_vec; kv += LANES) {
            let wv = XV(w[kv * p.n + col]);
            for (var r = 0u; r < ROWS; r++) {
                acc[r] += dotv(wv, x[xoff[r] + kv]);
            }
        }
        for (var rc = 0u; rc < ROWS; rc += RED) {
            for (var i = 0u; i < RED; i++) {
                part[(c * RED + i) * (LANES + 1u) + lane] = acc[rc + i];
            }
            workgroupBarrier();
            let r = rc + lane;
            if lane < RED && live && r < nr {
                var s = 0.0;
                for (var l = 0u; l < LANES; l++) {
                    s += part[(c * RED + lane) * (LANES + 1u) + l];
                }
                let o = row_of(r0 + r).y * p.n + n;
                let v = activate(s + bias[p.bias_off + n], p.act);
                if p.accumulate != 0u {
                    y[o] += v;
                } else {
                    y[o] = v;
                }
            }
            workgroupBarrier();
        }
    }
}
