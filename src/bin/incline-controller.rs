//! `incline-controller`: one real-time process of `incline up` (see `incline::nodes::controller`).

use clap::Parser;
use incline::nodes::{controller, exit_code, NodeArgs};

fn main() -> std::process::ExitCode {
    exit_code(controller::main(NodeArgs::parse()))
}
