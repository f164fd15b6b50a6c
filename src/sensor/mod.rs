//! `sensor`: the request-metadata schema, its validation, and the sensor prior (SensLoc §3.1).

pub mod prior;
pub mod request;
pub mod validate;

pub use prior::{GeoOrientation, PriorConfig, SensorPrior};
pub use request::{MetadataParseError, RequestMetadata, DEFAULT_MAX_METADATA_BYTES};
pub use validate::{check_camera_size, validate, ValidatedRequest, ValidationError};

#[cfg(test)]
mod tests;
