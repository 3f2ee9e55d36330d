//! The `mocapfix` binary: the command line, or the desktop app when no command is given.

mod cli;

use clap::Parser;

fn main() {
    let cli = cli::Cli::parse();
    let gui = cli.command.is_none() || matches!(cli.command, Some(cli::Command::Open { .. }));
    if !gui {
        cli::catch_interrupt();
    }
    if let Err(e) = cli::run(cli) {
        if cli::interrupted() {
            eprintln!(
                "mocapfix: interrupted: stopped; every file is either as it was or completely written"
            );
            std::process::exit(130);
        }
        // One line: the chain of causes, outermost first, each naming its file.
        eprintln!("mocapfix: error: {e:#}");
        std::process::exit(1);
    }
}
