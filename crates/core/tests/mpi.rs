//! The distributed checks on MPI: run under `mpirun -n K` (`.ci/mpi` runs K = 2 and 3). Every
//! rank runs every case; rank 0 prints one line per case and the process exits non-zero if any
//! case differs from one process holding every particle.

use aniso_particles::dist::{Comm, MpiComm};

#[path = "shared/distributed.rs"]
mod shared;

fn main() {
    let comm = MpiComm::initialize().expect("MPI");
    let mut failed = 0;
    for (name, r) in shared::cases(&comm) {
        let line = match &r {
            Ok(c)
                if c.diff == 0.0
                    && c.estimate_diff.unwrap_or(0.0) == 0.0
                    && c.ghost_fraction <= shared::most_ghosts(name, comm.size()) =>
            {
                format!(
                    "ok    {name}: bitwise equal to one process{}, ghosts {:.3} of owned, {} build(s)",
                    if c.estimate_diff.is_some() { " (estimated errors too)" } else { "" },
                    c.ghost_fraction,
                    c.rounds
                )
            }
            Ok(c) => {
                failed += 1;
                format!(
                    "FAIL  {name}: relative difference {:e}, estimates {:?}, ghosts {:.3} of owned",
                    c.diff, c.estimate_diff, c.ghost_fraction
                )
            }
            Err(e) => {
                failed += 1;
                format!("FAIL  {name}: {e}")
            }
        };
        if comm.rank() == 0 {
            println!("[{} ranks] {line}", comm.size());
        }
    }
    for (name, r) in shared::energy_cases(&comm) {
        let line = match &r {
            Ok(e) if e.ok() => format!(
                "ok    {name}: pair energy as one process (value {:.1e}, gradient {:.1e}, after 8 L-BFGS steps {:.1e})",
                e.value, e.gradient, e.positions
            ),
            Ok(e) => {
                failed += 1;
                format!("FAIL  {name}: pair energy {e:?}")
            }
            Err(e) => {
                failed += 1;
                format!("FAIL  {name}: {e}")
            }
        };
        if comm.rank() == 0 {
            println!("[{} ranks] {line}", comm.size());
        }
    }
    for (name, r) in shared::relax_cases(&comm) {
        let line = match &r {
            Ok((dx, de, sd, ss)) if *dx < 1e-10 && *de < 1e-12 && sd == ss => {
                format!("ok    {name}: {sd} steps as one process (positions {dx:.1e}, reference energy {de:.1e})")
            }
            Ok(v) => {
                failed += 1;
                format!("FAIL  {name}: {v:?}")
            }
            Err(e) => {
                failed += 1;
                format!("FAIL  {name}: {e}")
            }
        };
        if comm.rank() == 0 {
            println!("[{} ranks] {line}", comm.size());
        }
    }
    for (name, r) in shared::organize_cases(&comm) {
        let line = match &r {
            Ok(o) if o.ok() => format!(
                "ok    {name}: mean count {:.0} (one process {:.0}, its spread over the seeds {:.1} %), gradient error \
                 {:.2e} ({:.2e}), carried field {:.2e} ({:.2e}), no close pair",
                o.n.1,
                o.n.0,
                100.0 * o.spread,
                o.gradient_error.1,
                o.gradient_error.0,
                o.field_error.1,
                o.field_error.0
            ),
            Ok(o) => {
                failed += 1;
                format!("FAIL  {name}: {o:?}")
            }
            Err(e) => {
                failed += 1;
                format!("FAIL  {name}: {e}")
            }
        };
        if comm.rank() == 0 {
            println!("[{} ranks] {line}", comm.size());
        }
    }
    drop(comm);
    if failed > 0 {
        std::process::exit(1);
    }
}
