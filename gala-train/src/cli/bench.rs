//! `gala-train bench ...`.

/// Subcommands of `gala-train bench`.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Placeholder until this group is built.
    Todo,
}

/// Runs `gala-train bench ...`.
pub fn run(_cmd: Command) -> crate::Result<()> {
    Err(crate::Error::invalid("`bench` is not built yet"))
}
