//! `incline-sim`: one real-time process of `incline up` (see `incline::nodes::sim`).

use clap::Parser;
use incline::nodes::{exit_code, sim, NodeArgs};

fn main() -> std::process::ExitCode {
    exit_code(sim::main(NodeArgs::parse()))
}
