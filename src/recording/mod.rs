//! Recording a run into MCAP:
//! - [`mcap`]: the writer ([`Recorder`], with the 3D scene channels), run metadata;
//! - [`sink`]: [`Sink`], where messages go (the file, the live view, both);
//! - [`schema`]: the recorded message types and their JSON Schemas;
//! - [`sim`]: the recorder of `incline sim`'s control steps;
//! - [`tap`]: the passive shared-memory tap of `incline up` and its writer thread.

pub mod mcap;
pub mod schema;
pub mod sim;
pub mod sink;
pub mod tap;

pub use self::mcap::{run_metadata, scene_geometry, RecordError, Recorder, METADATA_NAME};
pub use self::schema::{Recordable, ReferenceSample};
pub use self::sim::SimRecorder;
pub use self::sink::Sink;
