//! `incline-sim`: one real-time process of `incline up` (see `incline::proc::sim`).

use clap::Parser;
use incline::proc::{exit_code, sim, ProcArgs};

fn main() -> std::process::ExitCode {
    exit_code(sim::main(ProcArgs::parse()))
}
