//! The one error type of a localization request. Transports map it with one table
//! (`server::error`); "not localized" is not an error but a `LocalizeResult` status.

/// What went wrong with one request, by who must act on it.
#[derive(Debug, thiserror::Error)]
pub enum LocalizeError {
    /// The request is malformed: `field` names the offending input, `allowed` what is accepted.
    #[error("invalid {field}: {problem} (allowed: {allowed})")]
    Validation { field: String, problem: String, allowed: String },
    /// The requested map id is not loaded.
    #[error("unknown map '{id}' (loaded maps: {available})")]
    UnknownMap { id: String, available: String },
    /// The feature queue is full; retry later.
    #[error("overloaded: {0}")]
    Overloaded(String),
    /// The request's deadline passed before it finished.
    #[error("deadline exceeded after {0:.0} ms")]
    DeadlineExceeded(f64),
    /// A bug or a broken model/map; logged with the request id, never the caller's fault.
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<crate::sensor::ValidationError> for LocalizeError {
    fn from(e: crate::sensor::ValidationError) -> Self {
        Self::Validation { field: e.field, problem: e.problem, allowed: e.allowed }
    }
}

impl LocalizeError {
    pub fn validation(field: impl Into<String>, problem: impl Into<String>, allowed: impl Into<String>) -> Self {
        Self::Validation { field: field.into(), problem: problem.into(), allowed: allowed.into() }
    }
}
