//! Recording a run into MCAP:
//! - [`mcap`]: the writer ([`Recorder`]), run metadata;
//! - [`schema`]: the recorded message types and their JSON Schemas;
//! - [`sim`]: the recorder of `incline sim`'s control steps;
//! - [`tap`]: the passive shared-memory tap of `incline up` and its writer thread.

pub mod mcap;
pub mod schema;
pub mod sim;
pub mod tap;

pub use self::mcap::{run_metadata, RecordError, Recorder, METADATA_NAME};
pub use self::schema::{Recordable, ReferenceSample};
pub use self::sim::SimRecorder;
