//! `aniso-particles`: the library as a file-in, file-out command-line tool (derive, organize,
//! burgers). `aniso-particles --help` and `aniso-particles CMD --help` print the usage. Every
//! failure prints a message naming its cause and exits with code 2; nothing of a failed run is
//! left on disk and no input is ever overwritten ([`output`]).

mod args;
mod budget;
mod burgers;
mod derive;
mod input;
mod organize;
mod output;

use std::process::ExitCode;

use clap::Parser;

use crate::args::{Cli, Command};
use crate::budget::Budget;

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            // Help and version go to standard output with status 0; usage errors exit 2.
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    let budget = Budget::new(cli.max_memory);
    let result = std::panic::catch_unwind(|| match &cli.command {
        Command::Derive(a) => derive::run(a, &budget),
        Command::Organize(a) => organize::run(a, &budget),
        Command::Burgers(a) => burgers::run(a, &budget),
    });
    match result {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(msg)) => {
            eprintln!("aniso-particles: {msg}");
            ExitCode::from(2)
        }
        Err(_) => {
            eprintln!("aniso-particles: internal error (please report it with the input that caused it)");
            ExitCode::from(2)
        }
    }
}
