//! `gala-train scene ...`.

/// Subcommands of `gala-train scene`.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Placeholder until this group is built.
    Todo,
}

/// Runs `gala-train scene ...`.
pub fn run(_cmd: Command) -> crate::Result<()> {
    Err(crate::Error::invalid("`scene` is not built yet"))
}
