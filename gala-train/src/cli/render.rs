//! `gala-train render`.

/// Flags of `gala-train render`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `gala-train render`.
pub fn run(_args: Args) -> crate::Result<()> {
    Err(crate::Error::invalid("`render` is not built yet"))
}
