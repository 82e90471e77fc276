//! `gala-train model ...`.

/// Subcommands of `gala-train model`.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Placeholder until this group is built.
    Todo,
}

/// Runs `gala-train model ...`.
pub fn run(_cmd: Command) -> crate::Result<()> {
    Err(crate::Error::invalid("`model` is not built yet"))
}
