//! incline: takeoff and landing on slopes by inclined hovering on a passive tether
//! (Tognon, Testa, Rossi, Franchi, IROS 2016). The top of the stack:
//! - [`config`]: the TOML configuration with `--set` overrides;
//! - [`world`]: one run's true plant, believed models, initial state, time budget;
//! - [`closed_loop`]: `incline sim`, the whole stack on a simulated clock;
//! - [`referee`]: judges a run from the true plant (both `sim` and `up`);
//! - [`report`]: the run report of `incline sim`;
//! - [`nodes`]: the process bodies of `incline up` and their shared lifecycle;
//! - [`launch`]: `incline up`, the launcher and supervisor;
//! - [`recording`]: MCAP writer, the sim recorder, the shared-memory tap;
//! - [`live`]: `--live`, the Foxglove WebSocket view of a run;
//! - [`tools`]: `plot`, `montecarlo`, `bench`.

pub mod closed_loop;
pub mod config;
pub mod launch;
pub mod live;
pub mod nodes;
pub mod recording;
pub mod referee;
pub mod report;
pub mod scenario;
pub mod tools;
pub mod world;
