//! `aniso-particles`: the library as a file-in, file-out command-line tool (derive, organize,
//! burgers). `aniso-particles --help` and `aniso-particles CMD --help` print the usage. Every
//! failure prints a message naming its cause and exits with code 2; nothing of a failed run is
//! left on disk and no input is ever overwritten ([`output`]).

// The doc comments of `args` are clap's help text, printed as written (`d[2,1]`, `[0,1]²`), not
// rustdoc links.
#![allow(rustdoc::broken_intra_doc_links)]

mod args;
mod budget;
mod burgers;
mod derive;
mod input;
mod organize;
mod output;
mod ranks;

use std::process::ExitCode;

#[cfg(feature = "mpi")]
use aniso_particles::dist::Comm;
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
    #[cfg(feature = "mpi")]
    let ranks = match aniso_particles::dist::MpiComm::initialize() {
        Ok(c) if c.size() > 1 => ranks::Ranks::Mpi(c),
        Ok(_) => ranks::Ranks::One,
        Err(e) => {
            eprintln!("aniso-particles: {e}");
            return ExitCode::from(2);
        }
    };
    #[cfg(not(feature = "mpi"))]
    let ranks = ranks::Ranks::One;
    let result = std::panic::catch_unwind(|| match &cli.command {
        Command::Derive(a) => derive::run(a, &budget, &ranks),
        Command::Organize(a) => organize::run(a, &budget, &ranks),
        Command::Burgers(a) => burgers::run(a, &budget, &ranks),
    });
    match result {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(msg)) => {
            // In an MPI run every rank has the error (the stages agree on failures): the rank
            // whose particles caused it says it, rank 0 an error that every rank met alike.
            if let Some(m) = ranks::printed(&msg, ranks.rank()) {
                eprintln!("aniso-particles: {m}");
            }
            ExitCode::from(2)
        }
        Err(_) => {
            eprintln!("aniso-particles: internal error (please report it with the input that caused it)");
            ExitCode::from(2)
        }
    }
}
