//! The `gala-train` subcommands (DESIGN §5). Each module parses its flags and calls the library.

use clap::{Parser, Subcommand};

pub mod bench;
pub mod demo;
pub mod eval;
pub mod fit;
pub mod model;
pub mod render;
pub mod scene;
pub mod synth;
pub mod text;

/// GALA: open-vocabulary Gaussian splatting — train, export, query, evaluate.
#[derive(Parser, Debug)]
#[command(name = "gala-train", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Top-level subcommands.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// Write a synthetic scene with ground truth.
    Synth(synth::Args),
    /// Inspect a scene directory.
    #[command(subcommand)]
    Scene(scene::Command),
    /// Train a scene: stage 1 (Scaffold-GS + instance field) into a run directory.
    Fit(fit::Args),
    /// Render a 3DGS PLY (or a trained run) for a set of cameras.
    Render(render::Args),
    /// Model files: info, import, quantize, eval, export-weights, bench.
    #[command(subcommand)]
    Model(model::Command),
    /// Score results with a published protocol.
    #[command(subcommand)]
    Eval(eval::Command),
    /// Benchmarks measured against a reference in the same run.
    #[command(subcommand)]
    Bench(bench::Command),
    /// The embedded default job, end to end on the CPU.
    Demo(demo::Args),
    /// The native OpenCLIP text encoder: tokenize, embed.
    #[command(subcommand)]
    Text(text::Command),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> crate::Result<()> {
    match cli.command {
        Command::Synth(a) => synth::run(a),
        Command::Scene(c) => scene::run(c),
        Command::Fit(a) => fit::run(a),
        Command::Render(a) => render::run(a),
        Command::Model(c) => model::run(c),
        Command::Eval(c) => eval::run(c),
        Command::Bench(c) => bench::run(c),
        Command::Demo(a) => demo::run(a),
        Command::Text(c) => text::run(c),
    }
}
