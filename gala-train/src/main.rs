//! The `gala-train` command line. All work lives in the library; this maps errors to exit codes.

use clap::Parser;

fn main() {
    let cli = gala_train::cli::Cli::parse();
    if let Err(e) = gala_train::cli::run(cli) {
        // One line, no backtrace: the user's input was wrong or the machine lacks something.
        eprintln!("error: {}", e.to_string().replace('\n', " "));
        std::process::exit(2);
    }
}
