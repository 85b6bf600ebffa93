// Fused attention (see backend::AttnSpec) for the normal rows; identity rows are written by the
// backend (a row copy or attn_identity in elementwise.wgsl).
//
// A workgroup owns up to QT query *slots* that share one K/V head of one sequence: slot u of the
// sequence is query row u / group, head kvh·group + u % group (so under MQA/GQA the heads of a row
// share the K/V reads, and under MHA consecutive rows do). Keys (the cached part, then the own
// part) are taken in tiles of WG:
//   1. thread t scores key t of the tile against every slot's query (held in workgroup memory),
//      reading its K row once for all QT slots; masked keys get the marker NEG;
//   2. LANES threads per slot fold the tile into that slot's running max and denominator (online
//      softmax: what was accumulated is rescaled by exp(m_old − m_new));
//   3. thread (slot group sg, dim ed) adds p · V for its ACC_Q slots × ACC_E dims, reading each V
//      value once for all of its slots (consecutive threads read consecutive dims).
// So K and V are read once per QT slots whatever kv_len is, with fixed workgroup memory
// (QT·HD·4 + QT·WG·4 + 2·WG·4 + QT·4 bytes, checked ≤ 16 KiB in kernels.rs). A slot with no
// unmasked key gets zeros.
//
// Injected: WG, QT, HD (largest head_dim of this variant), VW (1 or 4) with `alias KV` (f32 or
// vec4<f32>) and `kdot`, DT (threads along the head dims in step 3), LANES (WG / QT), and
// `struct Params` (params::AttentionParams). Q, K and own K are read as KV (the vec4 variant needs
// head_dim and their row strides divisible by 4), V and the masks as f32.

const HDV: u32 = HD / VW;
const ST: u32 = WG / DT;
const ACC_E: u32 = HD / DT;
const ACC_Q: u32 = QT / ST;
// Score of a masked key (or of a slot past the end); finite, so no inf arithmetic anywhere.
const NEG: f32 = -3.0e38;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<KV>;
@group(0) @binding(2) var<storage, read> k: array<KV>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> own_k: array<KV>;
@group(0) @binding(5) var<storage, read> own_v: array<f32>;
@group(0) @binding(6) var<storage, read> key_mask: array<f32>;
@group(0) @binding(7) var<storage, read> own_mask: array<f32>;
@group(0) @binding(8) var<storage, read_write> o: array<f32>;

var<workgroup> qs: array<KV, QT * HDV>;
// The tile's scores, then its probabilities: [slot][key].
var<workgroup> ps: array<f32, QT * WG>;
var<workgroup> red: array<f32, WG>;
var<workgroup> alpha_s: array<f32, QT>;
// Whether any slot attends key t of the tile (step 3 skips the others' V rows).
var<workgroup> live: array<u32, WG>;

@compute @workgroup_size(WG)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let j = p.seq0 + wid.z;
    let kvh = wid.y;
    let slot0 = wid.x * p.slots_per_wg;
    let n_slots = min(p.slots_per_wg, p.rows * p.group - slot0);
    let kv_seq = j % p.n_kv_seq;
    let hdv = p.head_dim / VW;
    let seq_row0 = p.q_row0 + j * p.q_len;

    for (var c = lid; c < QT * HDV; c += WG) {
        let sl = c / HDV;
        let e = c % HDV;
        var val = KV(0.0);
        if sl < n_slots && e < hdv {
            let u = slot0 + sl;
            let h = kvh * p.group + u % p.group;
            val = q[((seq_row0 + u / p.group) * p.q_stride + h * p.head_dim) / VW + e];
        }
        qs[c] = val;
    }

    // Step 2's role: lane `ln` of slot `ms`, with that slot's running max and partial denominator.
    let ms = lid / LANES;
    let ln = lid % LANES;
    var m = NEG;
    var l = 0.0;
    // Step 3's role: dims ed, ed + DT, … of slots sg, sg + ST, ….
    let ed = lid % DT;
    let sg = lid / DT;
    var acc: array<f32, ACC_Q * ACC_E>;

    let n_keys = p.kv_len + p.own_len;
    for (var t0 = 0u; t0 < n_keys; t0 += WG) {
        let cnt = min(WG, n_keys - t0);
        // Publishes qs (first tile); the previous tile's step 3 is done with ps and alpha_s.
        workgroupBarrier();

        // 1. Scores of key t0 + lid.
        let t = t0 + lid;
        var sc: array<f32, QT>;
        var any = false;
        if lid < cnt {
            let cached = t < p.kv_len;
            var key_ok = true;
            if cached {
                key_ok = p.has_key_mask == 0u || key_mask[kv_seq * p.kv_len + t] != 0.0;
            }
            if key_ok && cached {
                let kb = ((kv_seq * p.kv_len + t) * p.k_stride + kvh * p.head_dim) / VW;
                for (var e = 0u; e < hdv; e++) {
                    let kv = k[kb + e];
                    for (var s = 0u; s < QT; s++) {
                        sc[s] += kdot(qs[s * HDV + e], kv);
                    }
                }
            } else if !cached {
                let kb = ((seq_row0 + t - p.kv_len) * p.own_k_stride + kvh * p.head_dim) / VW;
                for (var e = 0u; e < hdv; e++) {
                    let kv = own_k[kb + e];
                    for (var s = 0u; s < QT; s++) {
                        sc[s] += kdot(qs[s * HDV + e], kv);
                    }
                }
            }
            for (var s = 0u; s < QT; s++) {
                var ok = key_ok && s < n_slots;
                if ok && !cached && p.has_own_mask != 0u {
                    let i = (slot0 + s) / p.group;
                    ok = own_mask[i * p.q_len + t - p.kv_len] != 0.0;
                }
                ps[s * WG + lid] = select(NEG, sc[s] * p.scale, ok);
                any = any || ok;
            }
        }
        live[lid] = select(0u, 1u, any);
        workgroupBarrier();

        // 2. Online softmax of slot ms over the tile.
        var lmax = NEG;
        for (var r = ln; r < cnt; r += LANES) {
            lmax = max(lmax, ps[ms * WG + r]);
        }
        red[lid] = lmax;
        workgroupBarrier();
        var tmax = NEG;
        for (var r = 0u; r < LANES; r++) {
            tmax = max(tmax, red[ms * LANES + r]);
        }
        let m_new = max(m, tmax);
        // 1 while nothing was attended (m = m_new = NEG), 0 when the first real score arrives.
        let alpha = exp(m - m_new);
        var lsum = 0.0;
        for (var r = ln; r < cnt; r += LANES) {
            let sv = ps[ms * WG + r];
            var e = 0.0;
            if sv > NEG {
                e = exp(sv - m_new);
            }
            ps[ms * WG + r] = e;
            lsum += e;
        }
        l = l * alpha + lsum;
        m = m_new;
        if ln == 0u {
            alpha_s[ms] = alpha;
        }
        workgroupBarrier();

        // 3. acc = acc · alpha + Σ_t p_t · V_t.
        for (var a = 0u; a < ACC_Q; a++) {
            let al = alpha_s[sg + a * ST];
            for (var b = 0u; b < ACC_E; b++) {
                acc[a * ACC_E + b] *= al;
            }
        }
        for (var tt = 0u; tt < cnt; tt++) {
            if live[tt] != 0u {
                let kt = t0 + tt;
                let cached = kt < p.kv_len;
                var vb = 0u;
                if cached {
                    vb = (kv_seq * p.kv_len + kt) * p.v_stride + kvh * p.head_dim;
                } else {
                    vb = (seq_row0 + kt - p.kv_len) * p.own_v_stride + kvh * p.head_dim;
                }
                for (var b = 0u; b < ACC_E; b++) {
                    let e = ed + b * DT;
                    if e < p.head_dim {
                        var val = 0.0;
                        if cached {
                            val = v[vb + e];
                        } else {
                            val = own_v[vb + e];
                        }
                        for (var a = 0u; a < ACC_Q; a++) {
                            acc[a * ACC_E + b] += ps[(sg + a * ST) * WG + tt] * val;
                        }
                    }
                }
            }
        }
    }

    // The slot's denominator is the sum of its lanes' partial sums.
    workgroupBarrier();
    red[lid] = l;
    workgroupBarrier();
    for (var a = 0u; a < ACC_Q; a++) {
        let sl = sg + a * ST;
        if sl < n_slots {
            var total = 0.0;
            for (var r = 0u; r < LANES; r++) {
                total += red[sl * LANES + r];
            }
            let inv = select(0.0, 1.0 / total, total > 0.0);
            let u = slot0 + sl;
            let h = kvh * p.group + u % p.group;
            let ob = (seq_row0 + u / p.group) * p.o_stride + h * p.head_dim;
            for (var b = 0u; b < ACC_E; b++) {
                let e = ed + b * DT;
                if e < p.head_dim {
                    o[ob + e] = acc[a * ACC_E + b] * inv;
                }
            }
        }
    }
}
