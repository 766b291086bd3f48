//! `incline-estimator`: one real-time process of `incline up` (see `incline::proc::estimator`).

use clap::Parser;
use incline::proc::{estimator, exit_code, ProcArgs};

fn main() -> std::process::ExitCode {
    exit_code(estimator::main(ProcArgs::parse()))
}
