//! The data model: recordings, marker models, provenance. No I/O, no UI.
//!
//! Everything here is plain data plus the computations that only look at that data
//! (validation of a marker model, up-axis detection, summary statistics).

pub mod axes;
pub mod index;
pub mod marker_model;
pub mod network;
pub mod provenance;
pub mod recording;
pub mod stats;
pub mod units;

pub use axes::{Axis, SignedAxis, UpAxisEstimate, UpAxisMethod};
pub use index::MarkerIndex;
pub use marker_model::{
    ExpectedParams, GapMethod, MarkerModel, ModelError, ParamOverrides, Params,
};
pub use provenance::{FillMethod, Provenance, ProvenanceKind};
pub use recording::{Recording, RecordingError, SourceInfo};
pub use units::LengthUnit;
