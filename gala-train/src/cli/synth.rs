//! `gala-train synth`.

/// Flags of `gala-train synth`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `gala-train synth`.
pub fn run(_args: Args) -> crate::Result<()> {
    Err(crate::Error::invalid("`synth` is not built yet"))
}
