//! `sensor`: the request-metadata schema, its validation, and the sensor prior (SensLoc §3.1).

pub mod prior;
pub mod request;
pub mod validate;

pub use prior::{GeoOrientation, PriorConfig, SensorPrior};
pub use request::{MetadataParseError, RequestMetadata, DEFAULT_MAX_METADATA_BYTES};
pub use validate::{check_camera_size, validate, ValidatedRequest, ValidationError};

/// Parse errors and validation errors, for callers that take raw JSON.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MetadataError {
    #[error(transparent)]
    Parse(#[from] MetadataParseError),
    #[error(transparent)]
    Invalid(#[from] ValidationError),
}

/// Parse + validate in one call.
pub fn parse_and_validate(bytes: &[u8], max_bytes: usize) -> Result<ValidatedRequest, MetadataError> {
    Ok(validate(&RequestMetadata::from_json_bytes(bytes, max_bytes)?)?)
}

#[cfg(test)]
mod tests;
