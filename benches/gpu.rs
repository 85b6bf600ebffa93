//! GPU kernel throughput: the DiT's linears at N1-2B size (weight bandwidth is the bound, so
//! criterion reports weight bytes per second), its attention, and a whole tiny chunk. Prints a
//! notice and measures nothing without an adapter.

use std::time::Duration;

use acg::backend::{AttnSpec, Backend, Epilogue, OwnKv, RowGroup, WeightLayout};
use acg::gpu::{GpuBackend, GpuOptions, Precision};
use acg::synthetic::{random_observation, random_weights};
use acg::{Guidance, HeadConfig, Noise, Policy, SampleOptions};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

/// Calls recorded per measured submission, so launch and read-back overheads amortise.
const CALLS: usize = 32;

fn gpu(precision: Precision) -> Option<GpuBackend> {
    match GpuBackend::new(&GpuOptions { precision, ..Default::default() }) {
        Ok(g) => Some(g),
        Err(e) => {
            eprintln!("SKIPPED: no GPU adapter or no {precision} support ({e})");
            None
        }
    }
}

fn linears(c: &mut Criterion) {
    for precision in [Precision::F32, Precision::F16] {
        let Some(mut be) = gpu(precision) else { continue };
        eprintln!("adapter: {}", be.adapter_summary());
        let mut group = c.benchmark_group(format!("linear_{precision}"));
        group
            .measurement_time(Duration::from_secs(2))
            .warm_up_time(Duration::from_millis(500))
            .sample_size(10);
        // (rows, in, out): one and two streams of 17 tokens through the attention and FF projections.
        for (m, k, n) in
            [(17, 1536, 1536), (34, 1536, 1536), (34, 1536, 6144), (34, 6144, 1536), (200, 1536, 1536)]
        {
            let w = be
                .upload_linear(vec![0.01; k * n], vec![0.0; n], WeightLayout::OutIn, 1, k, n)
                .expect("upload");
            let x = be.tensor(m, k).unwrap();
            let y = be.tensor(m, n).unwrap();
            let bytes = (k * n * if precision == Precision::F16 { 2 } else { 4 }) as u64;
            group.throughput(Throughput::Bytes(bytes * CALLS as u64));
            group.bench_function(format!("{m}x{k}x{n}"), |b| {
                b.iter(|| {
                    for _ in 0..CALLS {
                        be.linear(x, &w, &RowGroup::all(m), Epilogue::NONE, y);
                    }
                    be.read(y, 1).unwrap()
                })
            });
        }
        group.finish();
    }
}

fn attention(c: &mut Criterion) {
    let Some(mut be) = gpu(Precision::F32) else { return };
    let mut group = c.benchmark_group("attention");
    group.measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(500)).sample_size(10);
    // Cross-attention of two streams × batch 1 over 100 VL tokens, and self-attention over 17.
    for (name, n_seq, kv_len) in [("cross_s100", 2, 100), ("self_l17", 2, 17)] {
        let spec = AttnSpec::new(n_seq, 17, n_seq, kv_len, 32, 48);
        let q = be.tensor(n_seq * 17, 1536).unwrap();
        let kv = be.tensor(n_seq * kv_len.max(17), 1536).unwrap();
        let o = be.tensor(n_seq * 17, 1536).unwrap();
        group.bench_function(name, |b| {
            b.iter(|| {
                for _ in 0..CALLS {
                    be.attention(q, kv, kv, o, &spec);
                }
                be.read(o, 1).unwrap()
            })
        });
    }
    // π0's joint attention: two streams (ACG) × batch 1, 51 suffix rows (state + 50 actions), 8 query
    // heads over 1 K/V head of 256 dims, an 800-token prefix cache and the block-causal own part.
    let (n_seq, q_len, kv_len, heads, hd) = (2, 51, 800, 8, 256);
    let q = be.tensor(n_seq * q_len, heads * hd).unwrap();
    let kv = be.tensor(kv_len, hd).unwrap();
    let own = be.tensor(n_seq * q_len, hd).unwrap();
    let mask = be.tensor(q_len, q_len).unwrap();
    let ones = vec![1.0; q_len * q_len];
    be.write(mask, &ones).unwrap();
    let o = be.tensor(n_seq * q_len, heads * hd).unwrap();
    let spec = AttnSpec {
        kv_heads: 1,
        own: Some(OwnKv { k: own, v: own, mask: Some(mask) }),
        ..AttnSpec::new(n_seq, q_len, 1, kv_len, heads, hd)
    };
    group.bench_function("pi0_prefix800_mqa_hd256", |b| {
        b.iter(|| {
            for _ in 0..CALLS {
                be.attention(q, kv, kv, o, &spec);
            }
            be.read(o, 1).unwrap()
        })
    });
    group.finish();
}

fn tiny_chunk(c: &mut Criterion) {
    let Some(be) = gpu(Precision::F32) else { return };
    let cfg = HeadConfig::tiny();
    let mut p = Policy::new(be, random_weights(&cfg, 2, 0)).unwrap();
    let obs = random_observation(&cfg, 2, 1, 100, 1);
    let opts =
        SampleOptions { steps: Some(16), guidance: Guidance::acg(3.0, vec![7, 9, 11]), ..Default::default() };
    let mut group = c.benchmark_group("chunk");
    group.measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(500)).sample_size(10);
    group.bench_function("tiny_acg_16_steps", |b| b.iter(|| p.sample(&obs, &Noise::Seed(0), &opts).unwrap()));
    group.finish();
}

criterion_group!(benches, linears, attention, tiny_chunk);
criterion_main!(benches);
