//! The tools around a run:
//! - [`plot`]: `incline plot`, the paper's Fig. 3 panels from an MCAP recording;
//! - [`montecarlo`]: `incline montecarlo`, landings with drawn model errors;
//! - [`bench`]: `incline bench`, the real-time stack's timing against the machine.

pub mod bench;
pub mod montecarlo;
pub mod plot;
