//! `gala-train bench raster`: the GPU rasterizer against the multithreaded CPU twin on the
//! same synthetic scenes, in the same run (DESIGN §6: ratios, never absolute gates).

use std::time::Instant;

use super::depth_bin::BinVariant;
use super::forward::{RasterVariant, STACKED_PIXELS};
use super::pipeline::GpuRasterizer;
use super::reference::{self, CameraModel, GaussianParams, OutputGrads};
use crate::{Camera, Gaussians, Result};

/// What to measure.
#[derive(Clone, Debug)]
pub struct BenchConfig {
    /// Gaussian counts.
    pub sizes: Vec<usize>,
    /// Image sizes `(width, height)`.
    pub resolutions: Vec<(u32, u32)>,
    /// Feature channels D composited beside RGB.
    pub feature_dim: u32,
    /// SH degree of the synthetic scenes (3 = 48 floats per Gaussian; lavapipe's 128 MiB
    /// buffer limit caps degree 3 at about 690k Gaussians).
    pub sh_degree: u32,
    /// Timed repetitions per case (after one warm-up); the median is reported.
    pub iters: usize,
    /// Also run forward+backward.
    pub backward: bool,
    /// Skip the CPU twin (no ratios).
    pub skip_cpu: bool,
    /// Backward with the features detached from the geometry (stage 1's instance pass:
    /// no ∂L/∂α term from the features).
    pub detach_features: bool,
    /// The CPU's FMA peak in GFLOP/s for the roofline column (DESIGN §7: ~94 here).
    pub peak_gflops: f64,
}

/// One measured case.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchRow {
    /// Gaussians.
    pub n: usize,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Tile–Gaussian intersections.
    pub intersections: u32,
    /// Pixel–Gaussian pairs evaluated: Σ over pixels of the splats walked until the
    /// pixel stopped (`n_contrib`).
    pub pairs: u64,
    /// GPU forward, ms (median wall time of project + bin + sort + composite; no readback).
    pub gpu_forward_ms: f64,
    /// GPU forward + backward, ms (when measured; includes uploading ∂L/∂image and
    /// reading the parameter gradients back).
    pub gpu_fwd_bwd_ms: Option<f64>,
    /// GPU stage times of the median forward from timestamps: project+count, bin, sort,
    /// ranges, composite (ms).
    pub gpu_stages_ms: [f64; 5],
    /// CPU twin forward, ms.
    pub cpu_forward_ms: Option<f64>,
    /// CPU twin forward + backward, ms.
    pub cpu_fwd_bwd_ms: Option<f64>,
    /// Compositing-only bound from the CPU's FLOP peak: pairs · (6 + 2·(C+D+1)) / peak, ms.
    pub flop_bound_ms: f64,
    /// Device memory at the peak of a forward, bytes (scene + workspace).
    pub gpu_peak_bytes: u64,
    /// Scene bytes per Gaussian on the device.
    pub gpu_scene_bytes_per_gaussian: f64,
    /// Best bin + sort + ranges time of the forwards, ms, with the device's binning variant.
    pub gpu_bin_sort_best_ms: f64,
    /// The same with the baseline variant ([`BinVariant::RadixAll`]) in the same run.
    pub gpu_bin_sort_baseline_best_ms: f64,
    /// Best GPU forward + backward, ms (NaN unless measured).
    pub gpu_fwd_bwd_best_ms: f64,
    /// Best forward + backward with the baseline binning ([`BinVariant::RadixAll`]) in
    /// the same run, ms.
    pub gpu_fwd_bwd_baseline_best_ms: f64,
    /// Per pair of compositing-kernel variants (the baseline first: [`RasterVariant::PerPixel`]
    /// with [`BinVariant::RadixAll`], the rasterizer as issue 9 found it; then the stacked
    /// variants and the device's default, and last the default without the reach skip),
    /// measured interleaved in the same run (empty unless the backward is measured).
    pub raster_variants: Vec<VariantTiming>,
}

/// Medians of one compositing-kernel variant over interleaved forward + backward rounds.
#[derive(Clone, Debug, serde::Serialize)]
pub struct VariantTiming {
    /// `forward/backward` kernel variants ([`RasterVariant::name`]).
    pub variant: String,
    /// Forward compositing kernel, ms (timestamps).
    pub forward_ms: f64,
    /// Backward compositing kernel, ms (timestamps).
    pub backward_ms: f64,
    /// Projection backward, ms (timestamps; the same kernel for every variant).
    pub project_backward_ms: f64,
    /// Forward + backward wall time (gradient upload included, gradients left on the
    /// device as a trainer keeps them), ms.
    pub fwd_bwd_ms: f64,
    /// Forward + backward process CPU time (all threads, lavapipe's included), ms: on a
    /// CPU device the work itself, steadier than wall time when other jobs share the cores.
    pub fwd_bwd_cpu_ms: f64,
}

/// CPU time of this process (all threads), ms.
pub fn process_cpu_ms() -> f64 {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage fills the struct it is given; RUSAGE_SELF counts every thread.
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) } != 0 {
        return f64::NAN;
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 * 1e3 + t.tv_usec as f64 * 1e-3;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

/// A reproducible synthetic scene: `n` Gaussians in front of the camera, sizes shrinking
/// as `n^(-1/3)` so coverage stays like a trained scene's (tens to hundreds per tile),
/// SH degree 3, `feature_dim` features.
pub fn synthetic_scene(n: usize, feature_dim: u32, seed: u64) -> Gaussians {
    synthetic_scene_sh(n, feature_dim, 3, seed)
}

/// [`synthetic_scene`] with SH degree `sh_degree` (0..=3).
pub fn synthetic_scene_sh(n: usize, feature_dim: u32, sh_degree: u32, seed: u64) -> Gaussians {
    let mut s = seed.max(1);
    let mut f = move || {
        s ^= s >> 12;
        s ^= s << 25;
        s ^= s >> 27;
        ((s.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 40) as f32) / (1u64 << 24) as f32
    };
    let deg = sh_degree.min(3);
    let k = ((deg + 1) * (deg + 1)) as usize;
    let base = (1.2 / (n.max(1) as f32).cbrt()).ln();
    let mut g = Gaussians {
        sh_degree: deg,
        feature_dim,
        ..Default::default()
    };
    g.means.reserve(n);
    for _ in 0..n {
        let z = 2.0 + 6.0 * f();
        g.means
            .push([(f() - 0.5) * 0.9 * z, (f() - 0.5) * 0.7 * z, z]);
        g.rotations
            .push([f() - 0.5, f() - 0.5, f() - 0.5, f() - 0.5]);
        g.log_scales
            .push([base + f() - 0.5, base + f() - 0.5, base + f() - 0.5]);
        g.opacity_logits.push(4.0 * f() - 2.0);
        for c in 0..k * 3 {
            g.sh.push(if c < 3 {
                2.0 * f() - 1.0
            } else {
                0.2 * (f() - 0.5)
            });
        }
        for _ in 0..feature_dim {
            g.features.push(2.0 * f() - 1.0);
        }
    }
    g
}

/// The benchmark camera at `width × height` (about 60° horizontal field of view).
pub fn bench_camera(width: u32, height: u32) -> Camera {
    Camera {
        name: format!("bench_{width}x{height}"),
        width,
        height,
        fx: width as f32 * 0.87,
        fy: width as f32 * 0.87,
        cx: width as f32 * 0.5,
        cy: height as f32 * 0.5,
        world_to_camera: glam::Mat4::IDENTITY,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Runs every case, printing a line per case, and returns the rows.
pub fn run_bench(gpu: Option<&mut GpuRasterizer>, cfg: &BenchConfig) -> Result<Vec<BenchRow>> {
    let mut gpu = gpu;
    let mut rows = vec![];
    let iters = cfg.iters.max(1);
    let bar = indicatif::ProgressBar::new((cfg.sizes.len() * cfg.resolutions.len()) as u64);
    for &n in &cfg.sizes {
        let g = synthetic_scene_sh(n, cfg.feature_dim, cfg.sh_degree, 12345 + n as u64);
        let params = GaussianParams::<f32>::from_gaussians(&g);
        for &(w, h) in &cfg.resolutions {
            bar.set_message(format!("N={n} {w}x{h}"));
            let cam = bench_camera(w, h);
            let cm = CameraModel::<f32>::new(&cam);
            let bg = [0.0f32; 3];
            // CPU twin (also gives the pair count).
            let t = Instant::now();
            let fwd = reference::render(&params, &cm, bg);
            let first_cpu = t.elapsed().as_secs_f64() * 1e3;
            let pairs: u64 = fwd.output.n_contrib.iter().map(|&v| v as u64).sum();
            let (mut cpu_f, mut cpu_fb) = (None, None);
            if !cfg.skip_cpu {
                let mut ts = vec![first_cpu];
                for _ in 1..iters.min(3) {
                    let t = Instant::now();
                    std::hint::black_box(reference::render(&params, &cm, bg));
                    ts.push(t.elapsed().as_secs_f64() * 1e3);
                }
                cpu_f = Some(median(ts));
                if cfg.backward {
                    let dc = vec![1.0f32 / (w * h) as f32; (w * h * 3) as usize];
                    let df = vec![1.0f32 / (w * h) as f32; (w * h * cfg.feature_dim) as usize];
                    let og = OutputGrads {
                        color: &dc,
                        features: &df,
                        depth: &[],
                        alpha: &[],
                    };
                    let mut ts = vec![];
                    for _ in 0..iters.min(3) {
                        let t = Instant::now();
                        let f = reference::render(&params, &cm, bg);
                        std::hint::black_box(reference::render_backward(
                            &params,
                            &cm,
                            bg,
                            &f,
                            &og,
                            cfg.detach_features,
                        ));
                        ts.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                    cpu_fb = Some(median(ts));
                }
            }
            let mut row = BenchRow {
                n,
                width: w,
                height: h,
                intersections: fwd.bins.gaussian_ids.len() as u32,
                pairs,
                gpu_forward_ms: f64::NAN,
                gpu_fwd_bwd_ms: None,
                gpu_stages_ms: [0.0; 5],
                cpu_forward_ms: cpu_f,
                cpu_fwd_bwd_ms: cpu_fb,
                flop_bound_ms: pairs as f64 * (6.0 + 2.0 * (4.0 + cfg.feature_dim as f64))
                    / (cfg.peak_gflops * 1e9)
                    * 1e3,
                gpu_peak_bytes: 0,
                gpu_scene_bytes_per_gaussian: 0.0,
                gpu_bin_sort_best_ms: f64::NAN,
                gpu_bin_sort_baseline_best_ms: f64::NAN,
                gpu_fwd_bwd_best_ms: f64::NAN,
                gpu_fwd_bwd_baseline_best_ms: f64::NAN,
                raster_variants: vec![],
            };
            drop(fwd);
            if let Some(r) = gpu.as_deref_mut() {
                let scene = r.upload(&g)?;
                row.gpu_scene_bytes_per_gaussian = scene.device_bytes() as f64 / n.max(1) as f64;
                r.ctx().reset_memory_peak();
                r.forward(&scene, &cam, bg)?; // warm-up: pipelines, workspace growth
                let mut samples = vec![];
                for _ in 0..iters {
                    let t = Instant::now();
                    let st = r.forward(&scene, &cam, bg)?;
                    samples.push((t.elapsed().as_secs_f64() * 1e3, st));
                }
                if cfg.backward {
                    let px = (w * h) as usize;
                    let dc = vec![1.0f32 / px as f32; px * 3];
                    let df = vec![1.0f32 / px as f32; px * cfg.feature_dim as usize];
                    let og = OutputGrads {
                        color: &dc,
                        features: &df,
                        depth: &[],
                        alpha: &[],
                    };
                    // The default and the baseline binning alternate, so both see the
                    // same load (this host's load moves a block of runs by up to 2×).
                    let variants = [BinVariant::for_device(r.ctx().info()), BinVariant::RadixAll];
                    for v in variants {
                        r.set_bin_variant(v);
                        r.forward(&scene, &cam, bg)?;
                        r.backward(&scene, &og, cfg.detach_features)?; // warm-up
                    }
                    let mut ts = [vec![], vec![]];
                    for _ in 0..iters {
                        for (v, t_v) in variants.iter().zip(ts.iter_mut()) {
                            r.set_bin_variant(*v);
                            let t = Instant::now();
                            r.forward(&scene, &cam, bg)?;
                            std::hint::black_box(r.backward(&scene, &og, cfg.detach_features)?);
                            t_v.push(t.elapsed().as_secs_f64() * 1e3);
                        }
                    }
                    r.set_bin_variant(variants[0]);
                    let best = |t: &[f64]| t.iter().copied().fold(f64::INFINITY, f64::min);
                    row.gpu_fwd_bwd_best_ms = best(&ts[0]);
                    row.gpu_fwd_bwd_baseline_best_ms = best(&ts[1]);
                    row.gpu_fwd_bwd_ms = Some(median(std::mem::take(&mut ts[0])));
                    row.raster_variants =
                        compare_raster_variants(r, &scene, &cam, &og, iters, cfg.detach_features)?;
                }
                row.gpu_peak_bytes = r.ctx().memory_used().1;
                let bin_sort = |st: &super::pipeline::FrameStats| {
                    st.timings.between("start", "ranges").unwrap_or(f64::NAN)
                };
                // The baseline binning in the same run, for the before/after ratio; the two
                // alternate frame by frame, best of `iters` each plus the forward samples.
                let variants = [BinVariant::for_device(r.ctx().info()), BinVariant::RadixAll];
                let mut best = [f64::INFINITY; 2];
                best[0] = samples
                    .iter()
                    .map(|s| bin_sort(&s.1))
                    .fold(f64::INFINITY, f64::min);
                r.set_bin_variant(variants[1]);
                r.forward(&scene, &cam, bg)?; // warm-up
                for _ in 0..iters {
                    for (v, b) in variants.iter().zip(best.iter_mut()) {
                        r.set_bin_variant(*v);
                        *b = b.min(bin_sort(&r.forward(&scene, &cam, bg)?));
                    }
                }
                [row.gpu_bin_sort_best_ms, row.gpu_bin_sort_baseline_best_ms] = best;
                r.set_bin_variant(variants[0]);
                samples.sort_by(|a, b| a.0.total_cmp(&b.0));
                let (ms, st) = &samples[samples.len() / 2];
                if std::env::var_os("GALA_BENCH_MARKS").is_some() {
                    let m = &st.timings.marks;
                    let steps: Vec<String> = m
                        .windows(2)
                        .map(|w| format!("{} {:.2}", w[1].0, w[1].1 - w[0].1))
                        .collect();
                    eprintln!("marks (ms since the previous): {}", steps.join(", "));
                }
                row.gpu_forward_ms = *ms;
                row.intersections = st.intersections;
                let tm = &st.timings;
                let d = |a: &str, b: &str| tm.between(a, b).unwrap_or(0.0);
                row.gpu_stages_ms = [
                    st.project_ms,
                    d("start", "binned"),
                    d("binned", "sorted"),
                    d("sorted", "ranges"),
                    d("ranges", "rasterized"),
                ];
            }
            print_row(&row);
            rows.push(row);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(rows)
}

/// Forward + backward with every compositing-kernel variant, interleaved round by round
/// (the machine is shared: each round sees the same load), after one warm-up each.
fn compare_raster_variants(
    r: &mut GpuRasterizer,
    scene: &super::pipeline::GpuScene,
    cam: &Camera,
    og: &OutputGrads<'_, f32>,
    iters: usize,
    detach: bool,
) -> Result<Vec<VariantTiming>> {
    let mut variants: Vec<(RasterVariant, RasterVariant)> =
        std::iter::once(RasterVariant::PerPixel)
            .chain(STACKED_PIXELS.map(RasterVariant::Stacked))
            .map(|v| (v, v))
            .collect();
    let info = r.ctx().info();
    let flags = if og.features.is_empty() {
        0
    } else {
        super::backward::HAS_FEATURE_GRAD
    };
    let default = (
        RasterVariant::for_device(info).0,
        RasterVariant::backward_for(info, flags),
    );
    if !variants.contains(&default) {
        variants.push(default);
    }
    // The default once more without the reach skip (WALK_ALL_SPLATS), last in the list.
    let n_plain = variants.len();
    variants.push(default);
    let bg = [0.0f32; 3];
    // Per variant: forward, backward, projection backward, wall samples.
    let mut samples = vec![[vec![], vec![], vec![], vec![], vec![]]; variants.len()];
    for round in 0..=iters {
        for (k, (v, out)) in variants.iter().zip(samples.iter_mut()).enumerate() {
            r.set_raster_variants(v.0, v.1);
            let all = if k == n_plain {
                super::forward::WALK_ALL_SPLATS
            } else {
                0
            };
            r.set_compose_flags(all, all)?;
            // The first row is the rasterizer as issue 9 found it: per-pixel compositing
            // and the radix sort of all intersections.
            r.set_bin_variant(if k == 0 {
                BinVariant::RadixAll
            } else {
                BinVariant::for_device(r.ctx().info())
            });
            let (t, cpu) = (Instant::now(), process_cpu_ms());
            // Gradients stay on the device, as a trainer keeps them (the main row's
            // fwd+bwd reads them back for the comparison with the twin).
            let st = r.forward(scene, cam, bg)?;
            r.backward_on_device(scene, og, detach)?;
            let wall = t.elapsed().as_secs_f64() * 1e3;
            let cpu = process_cpu_ms() - cpu;
            if round == 0 {
                continue; // warm-up: pipelines
            }
            let bt = r.backward_timings();
            out[0].push(
                st.timings
                    .between("ranges", "rasterized")
                    .unwrap_or(f64::NAN),
            );
            out[1].push(bt.between("start", "composited").unwrap_or(f64::NAN));
            out[2].push(bt.between("composited", "projected").unwrap_or(f64::NAN));
            out[3].push(wall);
            out[4].push(cpu);
        }
    }
    r.reset_raster_variants();
    r.set_compose_flags(0, 0)?;
    r.set_bin_variant(BinVariant::for_device(r.ctx().info()));
    Ok(variants
        .iter()
        .zip(samples)
        .enumerate()
        .map(|(k, (v, [f, b, p, w, c]))| VariantTiming {
            variant: match k {
                0 => format!("{}/{} radix-all", v.0.name(), v.1.name()),
                k if k == n_plain => format!("{}/{} walk-all", v.0.name(), v.1.name()),
                _ => format!("{}/{}", v.0.name(), v.1.name()),
            },
            forward_ms: median(f),
            backward_ms: median(b),
            project_backward_ms: median(p),
            fwd_bwd_ms: median(w),
            fwd_bwd_cpu_ms: median(c),
        })
        .collect())
}

fn print_row(r: &BenchRow) {
    let ratio = |g: f64, c: Option<f64>| c.map_or(String::from("-"), |c| format!("{:.2}", g / c));
    let opt = |v: Option<f64>| v.map_or(String::from("-"), |v| format!("{v:.1}"));
    println!(
        "N={:>8} {:>4}x{:<4} isect={:>9} pairs={:>6.1}M | gpu fwd {:>8.1} ms ({:>6.1} Mpairs/s; \
         proj {:.1} bin {:.1} sort {:.1} ranges {:.1} raster {:.1}) fwd+bwd {} ms | \
         cpu fwd {} ms fwd+bwd {} ms | gpu/cpu fwd {} fwd+bwd {} | flop bound {:.1} ms | \
         gpu peak {:.1} MiB, {:.0} B/Gaussian | bin+sort best {:.1} ms (baseline {:.1} ms, \
         {:.2}x) | fwd+bwd best {:.1} ms (baseline {:.1} ms, {:.2}x)",
        r.n,
        r.width,
        r.height,
        r.intersections,
        r.pairs as f64 / 1e6,
        r.gpu_forward_ms,
        r.pairs as f64 / r.gpu_forward_ms / 1e3,
        r.gpu_stages_ms[0],
        r.gpu_stages_ms[1],
        r.gpu_stages_ms[2],
        r.gpu_stages_ms[3],
        r.gpu_stages_ms[4],
        opt(r.gpu_fwd_bwd_ms),
        opt(r.cpu_forward_ms),
        opt(r.cpu_fwd_bwd_ms),
        ratio(r.gpu_forward_ms, r.cpu_forward_ms),
        r.gpu_fwd_bwd_ms
            .map_or(String::from("-"), |g| ratio(g, r.cpu_fwd_bwd_ms)),
        r.flop_bound_ms,
        r.gpu_peak_bytes as f64 / (1 << 20) as f64,
        r.gpu_scene_bytes_per_gaussian,
        r.gpu_bin_sort_best_ms,
        r.gpu_bin_sort_baseline_best_ms,
        r.gpu_bin_sort_baseline_best_ms / r.gpu_bin_sort_best_ms,
        r.gpu_fwd_bwd_best_ms,
        r.gpu_fwd_bwd_baseline_best_ms,
        r.gpu_fwd_bwd_baseline_best_ms / r.gpu_fwd_bwd_best_ms,
    );
    let base = r.raster_variants.first();
    for v in &r.raster_variants {
        let b = base.unwrap_or(v);
        println!(
            "  compositing {:>22}: fwd {:>7.1} ms ({:.2}x) bwd {:>7.1} ms ({:.2}x) \
             proj-bwd {:>5.1} ms | fwd+bwd wall {:>7.1} ms ({:.2}x) cpu {:>7.1} ms ({:.2}x) | \
             medians, interleaved",
            v.variant,
            v.forward_ms,
            b.forward_ms / v.forward_ms,
            v.backward_ms,
            b.backward_ms / v.backward_ms,
            v.project_backward_ms,
            v.fwd_bwd_ms,
            b.fwd_bwd_ms / v.fwd_bwd_ms,
            v.fwd_bwd_cpu_ms,
            b.fwd_bwd_cpu_ms / v.fwd_bwd_cpu_ms,
        );
    }
}

/// One row of `gala-train bench sort`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SortBenchRow {
    /// Pairs sorted.
    pub n: usize,
    /// Tile-id bits of the keys' high word.
    pub hi_bits: u32,
    /// Best GPU time of the 4-bit variant, ms (timestamps).
    pub gpu_digit4_ms: f64,
    /// Best GPU time of the 8-bit variant, ms (timestamps).
    pub gpu_digit8_ms: f64,
    /// Best time of the CPU twin (stable `sort_by_key` on one thread), ms.
    pub cpu_ms: f64,
}

/// Sorts `n` rasterizer-like keys (`hi_bits` tile bits, positive f32 depths) with both GPU
/// variants and the CPU twin, `iters` times each interleaved, reporting the best of each
/// (the machine is shared; the minimum is the least disturbed run).
pub fn run_sort_bench(
    ctx: &crate::gpu::Context,
    n: usize,
    hi_bits: u32,
    iters: usize,
) -> Result<SortBenchRow> {
    use super::sort::{self, RadixSort, SortBuffers, SortVariant};
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        s ^= s >> 12;
        s ^= s << 25;
        s ^= s >> 27;
        (s.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 32) as u32
    };
    let mask = if hi_bits >= 32 {
        u32::MAX
    } else {
        (1u32 << hi_bits) - 1
    };
    let hi: Vec<u32> = (0..n).map(|_| next() & mask).collect();
    let lo: Vec<u32> = (0..n)
        .map(|_| (0.01 + (next() >> 8) as f32 * 1e-5).to_bits())
        .collect();
    let vals: Vec<u32> = (0..n as u32).collect();
    let sorts = [
        RadixSort::with_variant(ctx, n as u32, SortVariant::Digit4)?,
        RadixSort::with_variant(ctx, n as u32, SortVariant::Digit8)?,
    ];
    let (bh, bl, bv) = (ctx.upload(&hi)?, ctx.upload(&lo)?, ctx.upload(&vals)?);
    let mut best = [f64::MAX; 3];
    for _ in 0..iters.max(1) {
        for (k, srt) in sorts.iter().enumerate() {
            bh.write(ctx, &hi)?;
            bl.write(ctx, &lo)?;
            bv.write(ctx, &vals)?;
            let mut rec = ctx.record()?;
            rec.timestamp("a");
            let bufs = SortBuffers {
                hi: &bh,
                lo: &bl,
                vals: &bv,
            };
            srt.record(&mut rec, &bufs, n as u32, hi_bits, 32)?;
            rec.timestamp("b");
            best[k] = best[k].min(rec.submit_wait()?.total());
        }
        let t = Instant::now();
        std::hint::black_box(sort::sort_pairs_cpu(&hi, &lo, &vals));
        best[2] = best[2].min(t.elapsed().as_secs_f64() * 1e3);
    }
    let row = SortBenchRow {
        n,
        hi_bits,
        gpu_digit4_ms: best[0],
        gpu_digit8_ms: best[1],
        cpu_ms: best[2],
    };
    println!(
        "sort N={:>9} hi_bits={:>2} | gpu 4-bit {:>8.1} ms  8-bit {:>8.1} ms | cpu stable sort {:>8.1} ms | {:.1} Mkeys/s best gpu",
        row.n,
        row.hi_bits,
        row.gpu_digit4_ms,
        row.gpu_digit8_ms,
        row.cpu_ms,
        n as f64 / row.gpu_digit4_ms.min(row.gpu_digit8_ms) / 1e3
    );
    Ok(row)
}
