//! `gala-train demo`.

/// Flags of `gala-train demo`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `gala-train demo`.
pub fn run(_args: Args) -> crate::Result<()> {
    Err(crate::Error::invalid("`demo` is not built yet"))
}
