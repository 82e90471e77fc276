//! `gala-train text ...`: the native OpenCLIP text encoder.

use std::path::PathBuf;

use crate::text::{tokenizer::Tokenizer, TextEncoder};
use crate::Result;

/// Subcommands of `gala-train text`.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Print the CLIP token ids of each text as a JSON list of lists (SOT..EOT, no padding).
    Tokenize(TokenizeArgs),
    /// Embed phrases with an OpenCLIP text tower; write DESIGN §3's table with the negatives.
    Embed(EmbedArgs),
}

/// Flags of `gala-train text tokenize`.
#[derive(clap::Args, Debug)]
pub struct TokenizeArgs {
    /// Texts to tokenize.
    #[arg(long, num_args = 1.., required = true)]
    pub text: Vec<String>,
    /// Context length (longer inputs are cut with EOT last).
    #[arg(long, default_value_t = crate::text::tokenizer::CONTEXT)]
    pub context: usize,
}

/// Flags of `gala-train text embed`.
#[derive(clap::Args, Debug)]
pub struct EmbedArgs {
    /// `open_clip_model.safetensors`, or the directory holding it and `open_clip_config.json`.
    #[arg(long)]
    pub clip: PathBuf,
    /// Phrases to embed (the four LangSplat negatives are added).
    #[arg(long, num_args = 1.., required_unless_present = "vocab")]
    pub text: Vec<String>,
    /// A vocabulary file: one phrase per line (blank lines and `#` comments skipped). The
    /// table then goes into a `.gala` with `model import --embeddings`.
    #[arg(long)]
    pub vocab: Option<PathBuf>,
    /// Output JSON table.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `gala-train text ...`.
pub fn run(cmd: Command) -> Result<()> {
    match cmd {
        Command::Tokenize(a) => {
            let t = Tokenizer::new()?;
            let ids: Vec<Vec<u32>> = a.text.iter().map(|s| t.tokenize(s, a.context)).collect();
            println!("{}", serde_json::to_string(&ids).expect("plain data"));
            Ok(())
        }
        Command::Embed(a) => {
            let mut phrases: Vec<String> = a.text.clone();
            if let Some(p) = &a.vocab {
                let s = crate::data::safe_io::read_text_capped(p, crate::data::safe_io::Cap::Json)?;
                phrases.extend(
                    s.lines()
                        .map(str::trim)
                        .filter(|l| !l.is_empty() && !l.starts_with('#'))
                        .map(String::from),
                );
            }
            let enc = TextEncoder::load(&a.clip)?;
            let phrases: Vec<&str> = phrases.iter().map(String::as_str).collect();
            let json = enc.table_json(&phrases)?;
            crate::error::write_atomic(&a.out, json.as_bytes())
        }
    }
}
