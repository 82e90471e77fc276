//! `gala-train export`: a run's head as a deployable model file.

use std::path::PathBuf;

use crate::Result;

/// Flags of `gala-train export`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run directory holding model.gala.
    #[arg(long)]
    pub run: PathBuf,
    /// Model file to write (atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Storage precision of the bulk tensors: f32, f16 or int8.
    #[arg(long, default_value = "f32", value_parser = ["f32", "f16", "int8"])]
    pub precision: String,
    /// Replace the stored query vocabulary (and negatives) with this embeddings table.
    #[arg(long)]
    pub embeddings: Option<PathBuf>,
    /// Print the "wrote …" line even when stderr is not a terminal.
    #[arg(long, short)]
    pub verbose: bool,
}

/// Runs `gala-train export`.
pub fn run(a: Args) -> Result<()> {
    let precision = crate::model::parse_precision(&a.precision)?;
    // A RUN must be a run (its config.json readable), as for query and eval --run, even
    // though only model.gala is exported.
    crate::fit::read_run_config(&a.run)?;
    let bytes = crate::query::run::export_model(&a.run, precision, a.embeddings.as_deref())?;
    crate::error::write_atomic(&a.out, &bytes)?;
    if crate::cli::status_wanted(a.verbose) {
        eprintln!(
            "wrote {} ({} bytes, {})",
            a.out.display(),
            bytes.len(),
            a.precision
        );
    }
    Ok(())
}
