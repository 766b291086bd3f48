//! `incline-controller`: one real-time process of `incline up` (see `incline::proc::controller`).

use clap::Parser;
use incline::proc::{controller, exit_code, ProcArgs};

fn main() -> std::process::ExitCode {
    exit_code(controller::main(ProcArgs::parse()))
}
