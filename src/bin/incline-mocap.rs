//! `incline-mocap`: the motion-capture client process of `incline fly` (see
//! `incline::nodes::mocap`).

use clap::Parser;
use incline::nodes::{exit_code, mocap, NodeArgs};

fn main() -> std::process::ExitCode {
    exit_code(mocap::main(NodeArgs::parse()))
}
