//! `incline-estimator`: one real-time process of `incline up` (see `incline::nodes::estimator`).

use clap::Parser;
use incline::nodes::{estimator, exit_code, NodeArgs};

fn main() -> std::process::ExitCode {
    exit_code(estimator::main(NodeArgs::parse()))
}
