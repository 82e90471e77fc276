//! `gala-train fit`: train a scene into a run directory (see `crate::fit`).

use crate::fit::{fit, FitConfig, Observer, Stages};
use crate::train::stage1::trainer::StepReport;
use crate::Result;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

/// Flags of `gala-train fit`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The configuration (every field is a flag; `--config` replaces the defaults).
    #[command(flatten)]
    pub cfg: FitConfig,
    /// A JSON configuration (a `RUN/config.json`) to start from; `--scene` and `--out` from
    /// the command line still apply.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Continue the run in `--out` from its last checkpoint with its saved configuration.
    #[arg(long)]
    pub resume: bool,
    /// Train stage 1 only (no `model.gala`).
    #[arg(long, conflicts_with = "stage2_only")]
    pub stage1_only: bool,
    /// Retrain stage 2 (the head) of the finished run in `--out`, with the stage-2 flags
    /// given now (the rest of the configuration is the run's).
    #[arg(long)]
    pub stage2_only: bool,
}

struct Bar {
    bar: ProgressBar,
    l1: f32,
    psnr: Option<f64>,
    stage2: bool,
}

/// Set by SIGINT: the run checkpoints and stops at the end of the step.
static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    STOP.store(true, std::sync::atomic::Ordering::SeqCst);
}

impl Observer for Bar {
    fn step(&mut self, r: &StepReport, total: u32) {
        if self.bar.length() != Some(total as u64) {
            self.bar.set_length(total as u64);
        }
        self.l1 = if r.step == 0 {
            r.l1
        } else {
            0.95 * self.l1 + 0.05 * r.l1
        };
        // PSNR of the running L1 would mislead; show the photometric terms and the size.
        let psnr = self.psnr.map_or("–".into(), |p| format!("{p:.2}"));
        self.bar.set_message(format!(
            "L1 {:.4}  PSNR {psnr} dB (held out)  ins {:.3}  {} Gaussians",
            self.l1, r.instance, r.gaussians
        ));
        self.bar.set_position(r.step as u64 + 1);
    }
    fn note(&mut self, line: &str) {
        // Warnings always; progress notes only where someone watches (issue 11's rule).
        if line.starts_with("warning") || super::status_wanted(false) {
            self.bar.suspend(|| eprintln!("{line}"));
        }
    }
    fn psnr(&mut self, db: f64) {
        self.psnr = Some(db);
    }
    fn stage2_step(&mut self, step: u32, total: u32, loss: f64) {
        if !self.stage2 {
            self.stage2 = true;
            self.bar.reset();
            self.bar.set_length(total as u64);
            self.bar.set_style(
                ProgressStyle::with_template("stage 2 {bar:30} {pos}/{len} {per_sec} {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
        }
        self.bar.set_message(format!("loss {loss:.4}"));
        self.bar.set_position(step as u64 + 1);
    }
    fn should_stop(&mut self) -> bool {
        STOP.load(std::sync::atomic::Ordering::SeqCst)
    }
}

/// Runs `gala-train fit`.
pub fn run(args: Args) -> Result<()> {
    let mut cfg = args.cfg;
    let stages = if args.stage2_only {
        Stages::Stage2Only
    } else if args.stage1_only {
        Stages::Stage1Only
    } else {
        Stages::Both
    };
    if args.stage2_only {
        let mut saved = crate::fit::read_run_config(&cfg.out)?;
        saved.out = cfg.out.clone();
        saved.stage2 = cfg.stage2.clone();
        cfg = saved;
    } else if args.resume {
        let mut saved = crate::fit::read_run_config(&cfg.out)?;
        saved.out = cfg.out.clone();
        cfg = saved;
    } else if let Some(path) = &args.config {
        let mut from = crate::fit::read_config(path)?;
        from.scene = cfg.scene.clone();
        from.out = cfg.out.clone();
        cfg = from;
    }
    let ctx = crate::gpu::Context::new()?;
    let bar = ProgressBar::new(cfg.stage1.iterations as u64);
    bar.set_style(
        ProgressStyle::with_template("stage 1 {bar:30} {pos}/{len} {per_sec} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut obs = Bar {
        bar,
        l1: 0.0,
        psnr: None,
        stage2: false,
    };
    // Ctrl-C checkpoints the run and stops it cleanly (`--resume` continues).
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t);
    }
    let m = fit(&cfg, args.resume || args.stage2_only, stages, ctx, &mut obs)?;
    obs.bar.finish_and_clear();
    println!(
        "{} ({} views): PSNR {:.2} dB, SSIM {:.4}; {} anchors; {:.0} s; run in {}",
        m.protocol,
        m.views.len(),
        m.psnr,
        m.ssim,
        m.anchors,
        m.train_seconds,
        cfg.out.display()
    );
    if let Some(s2) = &m.stage2 {
        println!(
            "stage 2: {} steps, loss {:.4} → {:.4}, {:.1} ms/step; model in {}",
            s2.steps,
            s2.loss.0,
            s2.loss.1,
            s2.ms_per_step,
            cfg.out.join("model.gala").display()
        );
    }
    Ok(())
}
