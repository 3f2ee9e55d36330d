//! The `mocapfix` binary: the command line, or the desktop app when no command is given.

mod cli;

use clap::Parser;

fn main() {
    let cli = cli::Cli::parse();
    if let Err(e) = cli::run(cli) {
        // One line: the chain of causes, outermost first, each naming its file.
        eprintln!("mocapfix: error: {e:#}");
        std::process::exit(1);
    }
}
