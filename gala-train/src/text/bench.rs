//! `gala-train bench text`: ms per phrase at a tower's real shape with random weights, one
//! thread and all threads, against the naive forward and the FLOP bound in the same run.

use super::model::{forward_naive, RawWeights, Scratch, TextConfig, TextTower};
use super::tokenizer::{EOT, SOT};
use crate::{Error, Result};
use std::time::Instant;

/// One measured case.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TextBenchRow {
    /// Tokens per phrase (SOT and EOT included).
    pub tokens: usize,
    /// Phrases per forward call.
    pub batch: usize,
    /// Rayon threads.
    pub threads: usize,
    /// Best ms per phrase, blocked kernel.
    pub ms_per_phrase: f64,
    /// ms per phrase of the naive forward (one thread; measured once per length).
    pub naive_ms_per_phrase: Option<f64>,
    /// FLOP-bound ms per phrase at the measured peak × threads.
    pub flop_bound_ms: f64,
    /// Weight bytes ÷ the one-core read bandwidth of the same kernel (ms per call).
    pub memory_bound_ms: f64,
    /// Achieved GFLOP/s.
    pub gflops: f64,
}

/// Weights a forward reads once per call (matrix entries of all blocks and the projection).
fn flops_weights(cfg: &TextConfig) -> f64 {
    let (w, m) = (cfg.width as f64, cfg.mlp as f64);
    cfg.layers as f64 * (4.0 * w * w + 2.0 * w * m) + w * cfg.embed_dim as f64
}

/// Floating-point operations of one forward over `n` tokens as run (matrix products,
/// attention; the last block past attention on the pooled row only).
pub fn flops(cfg: &TextConfig, n: usize) -> f64 {
    let (w, m, l) = (cfg.width as f64, cfg.mlp as f64, cfg.layers as f64);
    let n = n as f64;
    let attn = 2.0 * n * (n + 1.0) * w;
    let full = 2.0 * n * (4.0 * w * w + 2.0 * w * m) + attn;
    // The last block finishes (out_proj, MLP) on the pooled row only.
    let last = 2.0 * n * 3.0 * w * w + attn + 2.0 * (w * w + 2.0 * w * m);
    (l - 1.0) * full + last + 2.0 * w * cfg.embed_dim as f64
}

fn best_ms(iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let mut best = f64::INFINITY;
    f()?; // warm-up
    for _ in 0..iters.max(1) {
        let t = Instant::now();
        f()?;
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(best)
}

/// Runs the benchmark and prints a table.
pub fn run(
    lengths: &[usize],
    batch: usize,
    iters: usize,
    naive: bool,
) -> Result<Vec<TextBenchRow>> {
    let cfg = TextConfig::vit_b_16();
    let raw = RawWeights::random(&cfg, 7);
    let tower = TextTower::new(&raw);
    let simd = gala_infer::Simd::detect();
    let mut peak1 = 0f64;
    for _ in 0..5 {
        let t = Instant::now();
        let (ops, _) = std::hint::black_box(simd.peak_probe(20_000_000));
        peak1 = peak1.max(ops as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    let all = rayon::current_num_threads();
    let weight_bytes = 4.0 * flops_weights(&cfg);
    let gbs = super::gemm::read_bandwidth(tower.kernel(), weight_bytes as usize, 8);
    println!(
        "weights streamed per call: {:.0} MB; one-core read bandwidth {gbs:.1} GB/s",
        weight_bytes / 1e6
    );
    println!(
        "text tower ViT-B-16 shape (W {}, {} layers, MLP {}), random weights; kernel {}; \
         one-core FMA peak {peak1:.1} GFLOP/s; {all} threads available",
        cfg.width,
        cfg.layers,
        cfg.mlp,
        tower.kernel().name(),
    );
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| Error::invalid(format!("thread pool: {e}")))?;
    let mut rng = crate::rng::Rng::new(3);
    let mut rows = Vec::new();
    println!("tokens batch threads  ms/phrase  naive ms  FLOP-bound ms  memory-bound ms  GFLOP/s");
    for &n in lengths {
        if !(2..=cfg.context).contains(&n) {
            return Err(Error::invalid(format!(
                "--tokens: {n} outside 2..={}",
                cfg.context
            )));
        }
        let seq: Vec<Vec<u32>> = (0..batch.max(1))
            .map(|_| {
                let mut s = vec![SOT];
                s.extend((0..n - 2).map(|_| rng.below(SOT as usize) as u32));
                s.push(EOT);
                s
            })
            .collect();
        let seqs: Vec<&[u32]> = seq.iter().map(Vec::as_slice).collect();
        let e = cfg.embed_dim;
        let mut out = vec![0f32; seqs.len() * e];
        let naive_ms = if naive {
            let t = Instant::now();
            let v = forward_naive(&raw, seqs[0]);
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let mut s = Scratch::default();
            tower.forward_batch(&seqs, &mut s, &mut out)?;
            let diff = v
                .iter()
                .zip(&out[..e])
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            if diff > 1e-4 {
                return Err(Error::invalid(format!(
                    "blocked and naive forwards differ by {diff}"
                )));
            }
            Some(ms)
        } else {
            None
        };
        for threads in [1, all] {
            let mut s = Scratch::default();
            let mut go = || tower.forward_batch(&seqs, &mut s, &mut out);
            let ms = if threads == 1 {
                one.install(|| best_ms(iters, &mut go))?
            } else {
                best_ms(iters, &mut go)?
            } / seqs.len() as f64;
            let f = flops(&cfg, n);
            let row = TextBenchRow {
                tokens: n,
                batch: seqs.len(),
                threads,
                ms_per_phrase: ms,
                naive_ms_per_phrase: naive_ms,
                flop_bound_ms: f / (peak1 * 1e9 * threads as f64) * 1e3,
                memory_bound_ms: weight_bytes / (gbs * 1e9) * 1e3 / seqs.len() as f64,
                gflops: f / (ms * 1e-3) / 1e9,
            };
            println!(
                "{:>6} {:>5} {:>7} {:>10.2} {:>9} {:>14.2} {:>16.2} {:>8.1}",
                row.tokens,
                row.batch,
                row.threads,
                row.ms_per_phrase,
                row.naive_ms_per_phrase
                    .map_or("-".into(), |v| format!("{v:.1}")),
                row.flop_bound_ms,
                row.memory_bound_ms,
                row.gflops
            );
            rows.push(row);
            if all == 1 {
                break;
            }
        }
    }
    Ok(rows)
}
