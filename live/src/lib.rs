//! Live view of an incline run in Foxglove (docs/design.md §5: observers never slow a
//! real-time loop).
//!
//! - [`server`]: a Foxglove WebSocket server (the Foxglove SDK's) that callers feed
//!   through bounded lock-free queues: a push never blocks; a full queue displaces
//!   its oldest message and counts it.
//! - [`scene`]: the 3D scene (vehicle pose, tether coloured by tension, slope patch,
//!   landing point, reference trajectory, phase log) in Foxglove's well-known schemas,
//!   from the runtime's wire types and the landing geometry; the same messages go to
//!   the live server and, through [`scene::McapScene`], to an MCAP recording.
//!
//! Recorded topics keep their JSON encoding and JSON Schema: a caller registers each
//! with [`LiveServer::json_channel`] (topic, schema name, schema, encoder) and pushes
//! the wire type; the drain thread encodes it.

pub mod scene;
pub mod server;

pub use scene::{
    McapScene, SceneBuilder, SceneConfig, SceneGeometry, SceneMessage, SceneTopic, VehiclePose,
};
pub use server::{
    parse_addr, BytesTap, ChannelStats, LiveConfig, LiveError, LiveServer, SceneInput, SceneTap,
    Tap, DEFAULT_ADDR,
};
