//! The localizer: request → sensor prior → retrieval → matching → pose → `LocalizeResult`.

pub mod error;
pub mod result;

pub use error::LocalizeError;
pub use result::{Accuracy, GeoPose, InlierStats, LocalizeResult, Reason, RetrievalInfo, Rigid, Status};
