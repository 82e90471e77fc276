//! `gala-train model ...`: inspect, import, quantize, evaluate, export and benchmark model
//! files. Parsing only; the work is in `crate::model`.

use crate::data::embeddings::Embeddings;
use crate::error::write_atomic;
use crate::model::{self, bench, eval, info, safetensors_io, ModelSpec};
use crate::{Error, Result};
use clap::{Args as ClapArgs, Subcommand, ValueEnum};
use gala_infer::{Mode, Simd};
use std::path::PathBuf;

/// `gala-train model …`: a subcommand and the status-line switch shared by all of them.
#[derive(ClapArgs, Debug)]
pub struct Args {
    /// What to do with model files.
    #[command(subcommand)]
    pub command: Command,
    /// Print status lines ("wrote …", progress) on stderr even when it is not a terminal.
    #[arg(long, short, global = true)]
    pub verbose: bool,
}

/// Subcommands of `gala-train model`.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print dims, precision, sizes, CRC status and vocabulary of a model file.
    Info {
        /// The model file.
        model: PathBuf,
    },
    /// Build a model file from PyTorch-named safetensors weights.
    Import(ImportArgs),
    /// Re-encode a model at another precision.
    Quantize {
        /// Input model.
        #[arg(long)]
        model: PathBuf,
        /// f32, f16 or int8.
        #[arg(long)]
        precision: String,
        /// Output model.
        #[arg(long)]
        out: PathBuf,
    },
    /// Run the head over a feature file and write lang/probs/codes(/relevancy).npy.
    Eval(EvalArgs),
    /// Write the weights back as f32 safetensors (inverse of import).
    ExportWeights {
        /// Input model.
        #[arg(long)]
        model: PathBuf,
        /// Output safetensors.
        #[arg(long)]
        out: PathBuf,
    },
    /// Single-thread pixels/s of exact and codebook mode for f32/f16/int8.
    Bench(BenchArgs),
}

/// `model import`.
#[derive(ClapArgs, Debug)]
pub struct ImportArgs {
    /// Safetensors with the head's tensors.
    #[arg(long)]
    pub weights: PathBuf,
    /// Embeddings JSON: stores its negatives and phrases in the model.
    #[arg(long)]
    pub embeddings: Option<PathBuf>,
    /// Output model file.
    #[arg(long)]
    pub out: PathBuf,
    /// Precision of the bulk tensors.
    #[arg(long, default_value = "f32")]
    pub precision: String,
    /// Scene name stored in the metadata.
    #[arg(long, default_value = "")]
    pub scene: String,
}

/// Evaluation mode on the command line.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum ModeArg {
    /// Full attention + MLP per item.
    Exact,
    /// Per-code table lookup.
    Codebook,
}

/// `model eval`.
#[derive(ClapArgs, Debug)]
pub struct EvalArgs {
    /// The model file.
    #[arg(long)]
    pub model: PathBuf,
    /// `[N, d]` (f32/f16) or `[H, W, d]` (f16) features.
    #[arg(long)]
    pub features: PathBuf,
    /// exact or codebook.
    #[arg(long, value_enum, default_value = "exact")]
    pub mode: ModeArg,
    /// Embeddings JSON for --text (else the model's vocabulary is used).
    #[arg(long)]
    pub embeddings: Option<PathBuf>,
    /// Phrase to score (writes relevancy.npy).
    #[arg(long)]
    pub text: Option<String>,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Use the portable kernels even where SIMD ones exist.
    #[arg(long)]
    pub portable: bool,
    /// Refuse features with NaN or infinite values instead of marking those items
    /// (code -1 in codes.npy, NaN rows in probs/lang/relevancy).
    #[arg(long)]
    pub strict: bool,
}

/// `model bench`.
#[derive(ClapArgs, Debug)]
pub struct BenchArgs {
    /// Model to benchmark (default: a synthetic 16→128→256→512 head with 64 codes).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Map width.
    #[arg(long, default_value_t = 320)]
    pub width: usize,
    /// Map height.
    #[arg(long, default_value_t = 240)]
    pub height: usize,
    /// Timed runs per case (best reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn load_spec(path: &std::path::Path) -> Result<ModelSpec> {
    let bytes = model::read_model_bytes(path)?;
    let m = model::decode(&bytes, path)?;
    Ok(ModelSpec::from_model(&m))
}

/// Runs `gala-train model ...`. Results (`info`, the `bench` table) go to stdout; status
/// lines go to stderr only on a terminal or with `--verbose` (issue 11's rule), so a
/// failure's error is its only line.
pub fn run(args: Args) -> Result<()> {
    let status = super::status_wanted(args.verbose);
    let say = |line: String| {
        if status {
            eprintln!("{line}");
        }
    };
    match args.command {
        Command::Info { model: path } => {
            let bytes = model::read_model_bytes(&path)?;
            let m = model::decode(&bytes, &path)?;
            print!("{}", info::describe(&bytes, &m));
            Ok(())
        }
        Command::Import(a) => {
            let precision = model::parse_precision(&a.precision)?;
            let bytes =
                crate::data::safe_io::read_capped(&a.weights, crate::data::safe_io::Cap::Bulk)?;
            let head = safetensors_io::import(&bytes, &a.weights)?;
            let (mut negatives, mut vocab) = (None, None);
            if let Some(p) = &a.embeddings {
                let e = Embeddings::load(p)?;
                if e.dim != head.d_lang {
                    return Err(Error::format(
                        p,
                        format!(
                            "dim {} differs from the head's d_lang {}",
                            e.dim, head.d_lang
                        ),
                    ));
                }
                negatives = e.negative_vectors();
                vocab = e.vocabulary();
            }
            let spec = ModelSpec {
                head,
                negatives,
                vocab,
                scene: a.scene,
                source: format!("gala-train model import {}", a.weights.display()),
            };
            let out = spec.encode(precision)?;
            write_atomic(&a.out, &out)?;
            say(format!(
                "wrote {} ({} bytes, {})",
                a.out.display(),
                out.len(),
                precision
            ));
            Ok(())
        }
        Command::Quantize {
            model: path,
            precision,
            out,
        } => {
            let precision = model::parse_precision(&precision)?;
            let spec = load_spec(&path)?;
            let bytes = spec.encode(precision)?;
            write_atomic(&out, &bytes)?;
            let before = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            say(format!(
                "wrote {} ({} bytes, {:.3}x of {} bytes, {})",
                out.display(),
                bytes.len(),
                bytes.len() as f64 / before.max(1) as f64,
                before,
                precision
            ));
            Ok(())
        }
        Command::ExportWeights { model: path, out } => {
            let spec = load_spec(&path)?;
            write_atomic(&out, &safetensors_io::export(&spec.head)?)?;
            say(format!("wrote {}", out.display()));
            Ok(())
        }
        Command::Eval(a) => run_eval(a, status),
        Command::Bench(a) => {
            let spec = match &a.model {
                Some(p) => load_spec(p)?,
                None => ModelSpec {
                    head: model::synthetic::random_head(
                        7,
                        16,
                        64,
                        &model::synthetic::DEFAULT_WIDTHS,
                    ),
                    negatives: None,
                    vocab: None,
                    scene: "synthetic".into(),
                    source: "gala-train model bench".into(),
                },
            };
            let opts = bench::BenchOptions {
                width: a.width,
                height: a.height,
                repeats: a.repeats,
                ..Default::default()
            };
            let report = bench::run(&spec, &opts, |s| say(format!("bench: {s}")))?;
            print!("{}", bench::format(&report));
            if let Some(p) = &a.json {
                let json = serde_json::to_vec_pretty(&report)
                    .map_err(|e| Error::invalid(e.to_string()))?;
                write_atomic(p, &json)?;
            }
            Ok(())
        }
    }
}

fn run_eval(a: EvalArgs, status: bool) -> Result<()> {
    let bytes = model::read_model_bytes(&a.model)?;
    let m = model::decode(&bytes, &a.model)?;
    let feats = crate::data::npy::read_npy(&a.features)?;
    let emb = a.embeddings.as_ref().map(Embeddings::load).transpose()?;
    let mut text_buf = vec![0f32; m.d_lang as usize];
    let text: Option<&[f32]> = match (&a.text, &emb) {
        (None, _) => None,
        (Some(t), Some(e)) => Some(e.require(t)?),
        (Some(t), None) => {
            let v = m.vocab.ok_or_else(|| {
                Error::invalid("--text needs --embeddings (the model has no vocabulary)")
            })?;
            let i = v.find(t).ok_or_else(|| {
                let known: Vec<&str> = v.names().take(8).collect();
                Error::invalid(format!(
                    "{t:?} is not in the model's vocabulary (known: {})",
                    known.join(", ")
                ))
            })?;
            v.vectors.row_into(i, &mut text_buf);
            let n = text_buf.iter().map(|x| x * x).sum::<f32>().sqrt();
            text_buf
                .iter_mut()
                .for_each(|x| *x /= n.max(f32::MIN_POSITIVE));
            Some(&text_buf)
        }
    };
    let negs = emb
        .as_ref()
        .and_then(|e| e.negative_vectors())
        .map(|n| n.vectors);
    let opts = eval::EvalOptions {
        mode: match a.mode {
            ModeArg::Exact => Mode::Exact,
            ModeArg::Codebook => Mode::Codebook,
        },
        text,
        negatives: negs.as_deref(),
        simd: if a.portable {
            Simd::portable()
        } else {
            Simd::detect()
        },
    };
    let r = eval::evaluate(&m, &feats, &a.features, &opts)?;
    let invalid = r
        .codes
        .iter()
        .filter(|&&c| c == gala_infer::INVALID_CODE)
        .count();
    if invalid > 0 && a.strict {
        return Err(Error::format(
            &a.features,
            format!("{invalid} items have non-finite features (--strict)"),
        ));
    }
    // The outputs are a set: a failure leaves an earlier set in --out untouched.
    let set = crate::output_set::OutputSet::begin(&a.out)?;
    eval::write_outputs(set.dir(), &r)?;
    set.commit()?;
    if invalid > 0 {
        eprintln!(
            "warning: {invalid} items have non-finite features: code -1 and NaN rows for them"
        );
    }
    if status {
        eprintln!(
            "evaluated {} items ({:?}) → {}",
            r.codes.len(),
            r.lead,
            a.out.display()
        );
    }
    Ok(())
}
