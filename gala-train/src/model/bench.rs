//! `model bench`: single-thread throughput of gala-infer on a rasterized fp16 map, in
//! exact and codebook mode, for f32/f16/int8 files, against the plain reference loop in
//! the same run and against this core's measured FMA peak.

use super::reference::Reference;
use super::synthetic::clustered_features;
use super::ModelSpec;
use crate::{Error, Result};
use gala_formats::Precision;
use gala_infer::{f16, Features, Head, Mode, Outputs, Simd};
use std::time::Instant;

/// Benchmark settings.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Map width in pixels.
    pub width: usize,
    /// Map height in pixels.
    pub height: usize,
    /// Timed runs per case (the best is reported).
    pub repeats: usize,
    /// Items the (slow) reference loop evaluates.
    pub reference_items: usize,
    /// Noise of the synthetic clustered features around the code centres.
    pub noise: f32,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            width: 320,
            height: 240,
            repeats: 3,
            reference_items: 2048,
            noise: 0.3,
        }
    }
}

/// One measured case.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchRow {
    /// File precision (`f32`, `f16`, `int8`) or `reference`.
    pub precision: String,
    /// `exact` or `codebook`.
    pub mode: String,
    /// Kernels (`avx2+fma`, `portable`, `reference`).
    pub kernels: String,
    /// Items (pixels) per second, one thread.
    pub items_per_s: f64,
    /// Milliseconds for the whole map.
    pub ms_per_map: f64,
    /// Useful GFLOP/s (2 per multiply-add of the exact head; exact mode only).
    pub gflops: Option<f64>,
    /// Fraction of the single-core FMA peak measured just before this case (exact only).
    pub of_peak: Option<f64>,
    /// Speed relative to the reference loop of the same mode.
    pub vs_reference: f64,
}

/// The whole report.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchReport {
    /// Map size `[H, W]`.
    pub map: [usize; 2],
    /// Head dims `[d_ins, N_c, d_lang]` and multiply-adds per exact item.
    pub dims: [usize; 3],
    /// Multiply-adds per exact evaluation.
    pub macs_per_item: u64,
    /// Highest single-core peak measured in the run, GFLOP/s, of the detected kernels'
    /// FMA instructions.
    pub peak_gflops: f64,
    /// Kernels detected.
    pub kernels: String,
    /// Model file sizes in bytes: f32, f16, int8.
    pub file_bytes: [usize; 3],
    /// The measured cases.
    pub rows: Vec<BenchRow>,
    /// How well codebook mode agrees with exact mode (f32): mean over the map of
    /// cosine(codebook lang, exact lang).
    pub codebook_mean_cosine: f64,
}

fn best_of(repeats: usize, mut f: impl FnMut()) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64());
    }
    best
}

/// Measures the peak of `simd`'s multiply-add in GFLOP/s on this thread.
pub fn measure_peak(simd: Simd) -> f64 {
    let _ = simd.peak_probe(1_000_000);
    let mut best = 0.0f64;
    for _ in 0..3 {
        let t = Instant::now();
        let (flops, check) = simd.peak_probe(20_000_000);
        let s = t.elapsed().as_secs_f64();
        std::hint::black_box(check);
        best = best.max(flops as f64 / s / 1e9);
    }
    best
}

/// Runs the benchmark on `spec` (quantized in memory to each precision).
pub fn run(
    spec: &ModelSpec,
    opts: &BenchOptions,
    mut progress: impl FnMut(&str),
) -> Result<BenchReport> {
    let h = &spec.head;
    let n = opts.width * opts.height;
    if n == 0 {
        return Err(Error::invalid("empty map"));
    }
    let feats = clustered_features(1, h, n, opts.noise);
    let map: Vec<f16> = feats.iter().map(|&v| f16::from_f32(v)).collect();
    let map_f32: Vec<f32> = map.iter().map(|v| v.to_f32()).collect();
    let simd = Simd::detect();
    progress("measuring the FMA peak");
    let peak = measure_peak(simd);
    let mut peak_max = peak;

    // The plain reference loop, same features (already rounded to f16).
    progress("reference loop");
    let mut reference = Reference::new(h);
    let m_ref = opts.reference_items.min(n);
    let mut lang = vec![0f32; h.d_lang];
    let mut probs = vec![0f32; h.n_codes];
    let t_ref_exact = best_of(1, || {
        for i in 0..m_ref {
            reference.eval(&map_f32[i * h.d_ins..][..h.d_ins], &mut lang, &mut probs);
        }
    }) / m_ref as f64;
    let t_ref_code = best_of(1, || {
        for i in 0..m_ref {
            std::hint::black_box(reference.attend(&map_f32[i * h.d_ins..][..h.d_ins], &mut probs));
        }
    }) / m_ref as f64;

    let mut rows = vec![
        row(
            "reference",
            Mode::Exact,
            "reference",
            t_ref_exact * n as f64,
            n,
            Some((macs_of(h), peak)),
            t_ref_exact,
        ),
        row(
            "reference",
            Mode::Codebook,
            "reference",
            t_ref_code * n as f64,
            n,
            None,
            t_ref_code,
        ),
    ];
    let mut file_bytes = [0usize; 3];
    let mut macs = 0u64;
    let mut out_lang = vec![0f32; n * h.d_lang];
    let mut codes = vec![0u16; n];
    let mut exact_f32: Vec<f32> = Vec::new();
    let mut cosine = 0.0;
    for (pi, p) in [Precision::F32, Precision::F16, Precision::I8]
        .into_iter()
        .enumerate()
    {
        let bytes = spec.encode(p)?;
        file_bytes[pi] = bytes.len();
        let model =
            gala_formats::Model::decode(&bytes).map_err(|e| Error::invalid(e.to_string()))?;
        macs = model.macs_per_item();
        let sizes = Head::sizes(&model);
        let kernels: &[Simd] = if p == Precision::F32 && simd != Simd::portable() {
            &[simd, Simd::portable()]
        } else {
            &[simd]
        };
        for &k in kernels {
            let mut ws = vec![0f32; sizes.workspace];
            let mut scratch = vec![0f32; sizes.scratch];
            let head = Head::new(&model, &mut ws, &mut scratch, k)
                .map_err(|e| Error::invalid(e.to_string()))?;
            progress(&format!("{} exact ({})", p.name(), k.name()));
            // The machine may be shared: the peak is re-measured next to each case.
            let local_peak = measure_peak(simd);
            peak_max = peak_max.max(local_peak);
            let t = best_of(opts.repeats, || {
                let out = Outputs {
                    lang: Some(&mut out_lang),
                    probs: None,
                    codes: Some(&mut codes),
                };
                head.eval(Mode::Exact, Features::F16(&map), &mut scratch, out)
                    .unwrap_or(());
            });
            let mut r = row(
                p.name(),
                Mode::Exact,
                k.name(),
                t,
                n,
                Some((macs, local_peak)),
                t_ref_exact,
            );
            r.vs_reference = t_ref_exact * n as f64 / t;
            rows.push(r);
            if p == Precision::F32 && k == simd {
                exact_f32 = out_lang.clone();
            }
            progress(&format!("{} codebook ({})", p.name(), k.name()));
            let t = best_of(opts.repeats.max(5), || {
                let out = Outputs {
                    lang: None,
                    probs: None,
                    codes: Some(&mut codes),
                };
                head.eval(Mode::Codebook, Features::F16(&map), &mut scratch, out)
                    .unwrap_or(());
            });
            let mut r = row(p.name(), Mode::Codebook, k.name(), t, n, None, t_ref_code);
            r.vs_reference = t_ref_code * n as f64 / t;
            rows.push(r);
            if p == Precision::F32 && k == simd {
                let dl = h.d_lang;
                let mut sum = 0.0f64;
                for i in 0..n {
                    let c = head.code_lang(codes[i] as usize);
                    let e = &exact_f32[i * dl..][..dl];
                    sum += c.iter().zip(e).map(|(a, b)| (a * b) as f64).sum::<f64>();
                }
                cosine = sum / n as f64;
            }
        }
    }
    Ok(BenchReport {
        map: [opts.height, opts.width],
        dims: [h.d_ins, h.n_codes, h.d_lang],
        macs_per_item: macs,
        peak_gflops: peak_max,
        kernels: simd.name().into(),
        file_bytes,
        rows,
        codebook_mean_cosine: cosine,
    })
}

fn macs_of(h: &super::HeadWeights) -> u64 {
    let (d, n) = (h.d_ins as u64, h.n_codes as u64);
    d * d
        + 2 * n * d
        + h.lift
            .iter()
            .map(|l| (l.out_dim * l.in_dim) as u64)
            .sum::<u64>()
}

fn row(
    precision: &str,
    mode: Mode,
    kernels: &str,
    seconds: f64,
    n: usize,
    flops: Option<(u64, f64)>,
    t_ref_item: f64,
) -> BenchRow {
    let items_per_s = n as f64 / seconds;
    let gflops = flops.map(|(macs, _)| 2.0 * macs as f64 * items_per_s / 1e9);
    BenchRow {
        precision: precision.into(),
        mode: match mode {
            Mode::Exact => "exact".into(),
            Mode::Codebook => "codebook".into(),
        },
        kernels: kernels.into(),
        items_per_s,
        ms_per_map: seconds * 1e3,
        gflops,
        of_peak: flops.and_then(|(_, peak)| gflops.map(|g| g / peak)),
        vs_reference: t_ref_item * n as f64 / seconds,
    }
}

/// The report as a text table.
pub fn format(r: &BenchReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "map {}x{} (fp16), head d_ins {} N_c {} d_lang {}, {} multiply-adds per exact item; one thread",
        r.map[1], r.map[0], r.dims[0], r.dims[1], r.dims[2], r.macs_per_item
    );
    let _ = writeln!(
        s,
        "measured single-core peak ({}): {:.1} GFLOP/s; file sizes f32 {} B, f16 {} B ({:.3}x), int8 {} B ({:.3}x)",
        r.kernels,
        r.peak_gflops,
        r.file_bytes[0],
        r.file_bytes[1],
        r.file_bytes[1] as f64 / r.file_bytes[0] as f64,
        r.file_bytes[2],
        r.file_bytes[2] as f64 / r.file_bytes[0] as f64
    );
    let _ = writeln!(
        s,
        "{:<10} {:<9} {:<10} {:>14} {:>11} {:>8} {:>8} {:>9}",
        "precision", "mode", "kernels", "pixels/s", "ms/map", "GFLOP/s", "of peak", "vs ref"
    );
    for row in &r.rows {
        let _ = writeln!(
            s,
            "{:<10} {:<9} {:<10} {:>14.0} {:>11.2} {:>8} {:>8} {:>8.1}x",
            row.precision,
            row.mode,
            row.kernels,
            row.items_per_s,
            row.ms_per_map,
            row.gflops.map_or("-".into(), |g| format!("{g:.1}")),
            row.of_peak
                .map_or("-".into(), |p| format!("{:.0}%", p * 100.0)),
            row.vs_reference
        );
    }
    let _ = writeln!(
        s,
        "codebook vs exact (f32): mean cosine of the language vectors {:.4}",
        r.codebook_mean_cosine
    );
    s
}
