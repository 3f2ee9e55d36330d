//! The `mocapfix` binary: the command line, or the desktop app when no command is given.

mod cli;

use clap::Parser;

fn main() {
    // candle asks for its thread count on every matrix product, and without this variable
    // it reads /proc/cpuinfo each time (num_cpus::get_physical): 19 093 reads in a 10 s
    // demo's correction, 0.66 s of system time in the learned stage on 60 s. Set to rayon's
    // own default, so rayon's pool is as it was (candle then uses as many threads as rayon
    // where the two counts differ, on SMT machines). A count the user set is kept.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: the first statement of main, before any thread is started, so no other
        // thread reads or writes the environment meanwhile.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", n.to_string()) };
    }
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
