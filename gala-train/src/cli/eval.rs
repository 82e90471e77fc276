//! `gala-train eval ...`.

/// Subcommands of `gala-train eval`.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Placeholder until this group is built.
    Todo,
}

/// Runs `gala-train eval ...`.
pub fn run(_cmd: Command) -> crate::Result<()> {
    Err(crate::Error::invalid("`eval` is not built yet"))
}
