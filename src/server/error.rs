//! The server's one error type and its one mapping table to HTTP and gRPC.
//!
//! Every failure of a request, from either transport, becomes an `ApiError` with an
//! `ErrorKind`; `ErrorKind::row` alone decides the HTTP status and the gRPC code. "Not localized" is not
//! an error: it is a 200 / OK answer whose `status` is `NOT_LOCALIZED`.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::localizer::LocalizeError;
use crate::sensor::{MetadataParseError, ValidationError};

/// What went wrong, by who must act on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The body cannot be read as the schema: bad JSON, a wrong type, a missing part.
    Malformed,
    /// The body parsed but a value is not allowed (range, NaN, unknown model, zero gravity...).
    Validation,
    /// Body, metadata or image pixels over their limit.
    PayloadTooLarge,
    /// Neither `multipart/form-data` nor `application/json`.
    UnsupportedMediaType,
    Unauthenticated,
    /// A valid key without the right: a user key on an admin route, or the admin API disabled.
    Forbidden,
    UnknownMap,
    /// No such route.
    NotFound,
    /// Admission control: the queue is full; retry after `Retry-After` seconds.
    Overloaded,
    /// The caller's own rate limit (token bucket per API key or address); retry after `Retry-After`.
    RateLimited,
    DeadlineExceeded,
    /// The request body did not arrive whole within `body_read_timeout_s` (HTTP only).
    RequestTimeout,
    /// Not ready yet (maps loading, warm-up) or draining for shutdown.
    Unavailable,
    Internal,
}

impl ErrorKind {
    /// Every kind, for the documented table (docs/server.md; a test keeps the two equal).
    pub const ALL: [ErrorKind; 14] = [
        ErrorKind::Malformed,
        ErrorKind::Validation,
        ErrorKind::PayloadTooLarge,
        ErrorKind::UnsupportedMediaType,
        ErrorKind::Unauthenticated,
        ErrorKind::Forbidden,
        ErrorKind::UnknownMap,
        ErrorKind::NotFound,
        ErrorKind::Overloaded,
        ErrorKind::RateLimited,
        ErrorKind::DeadlineExceeded,
        ErrorKind::RequestTimeout,
        ErrorKind::Unavailable,
        ErrorKind::Internal,
    ];

    /// The one mapping: name, HTTP status and gRPC code. A `match`, so that a new kind does not
    /// compile until it has its row.
    pub fn row(self) -> (&'static str, u16, tonic::Code) {
        use tonic::Code;
        match self {
            ErrorKind::Malformed => ("malformed", 400, Code::InvalidArgument),
            ErrorKind::Validation => ("validation", 422, Code::InvalidArgument),
            ErrorKind::PayloadTooLarge => ("payload_too_large", 413, Code::InvalidArgument),
            ErrorKind::UnsupportedMediaType => ("unsupported_media_type", 415, Code::InvalidArgument),
            ErrorKind::Unauthenticated => ("unauthenticated", 401, Code::Unauthenticated),
            ErrorKind::Forbidden => ("forbidden", 403, Code::PermissionDenied),
            ErrorKind::UnknownMap => ("unknown_map", 404, Code::NotFound),
            ErrorKind::NotFound => ("not_found", 404, Code::NotFound),
            ErrorKind::Overloaded => ("overloaded", 429, Code::ResourceExhausted),
            ErrorKind::RateLimited => ("rate_limited", 429, Code::ResourceExhausted),
            ErrorKind::DeadlineExceeded => ("deadline_exceeded", 504, Code::DeadlineExceeded),
            ErrorKind::RequestTimeout => ("request_timeout", 408, Code::DeadlineExceeded),
            ErrorKind::Unavailable => ("unavailable", 503, Code::Unavailable),
            ErrorKind::Internal => ("internal", 500, Code::Internal),
        }
    }
    pub fn name(self) -> &'static str {
        self.row().0
    }
    pub fn http_status(self) -> StatusCode {
        StatusCode::from_u16(self.row().1).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR)
    }
    pub fn grpc_code(self) -> tonic::Code {
        self.row().2
    }
}

/// How long a client should wait after a 429 that names no time of its own.
pub const DEFAULT_RETRY_AFTER: std::time::Duration = std::time::Duration::from_secs(1);
/// HTTP header with the same advice as `Retry-After` in milliseconds (whole seconds are coarse
/// next to a queue wait of a few hundred ms); gRPC's own is `grpc-retry-pushback-ms`.
pub const RETRY_AFTER_MS_HEADER: &str = "retry-after-ms";

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct ApiError {
    pub kind: ErrorKind,
    pub message: String,
    /// The offending input (`gps.latitude`, `image`, ...), when one is to blame.
    pub field: Option<String>,
    /// What is accepted there.
    pub allowed: Option<String>,
    /// When to retry (429s); `DEFAULT_RETRY_AFTER` when unset.
    pub retry_after: Option<std::time::Duration>,
}

impl ApiError {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self { kind, message: message.into(), field: None, allowed: None, retry_after: None }
    }
    pub fn with_retry_after(mut self, after: std::time::Duration) -> Self {
        self.retry_after = Some(after);
        self
    }
    /// `(Retry-After seconds, milliseconds)` of a 429: whole seconds rounded up and at least 1
    /// (the header takes integers only), milliseconds rounded up and at least 1.
    fn retry_advice(&self) -> Option<(u64, u64)> {
        if !matches!(self.kind, ErrorKind::Overloaded | ErrorKind::RateLimited) {
            return None;
        }
        let d = self.retry_after.unwrap_or(DEFAULT_RETRY_AFTER);
        let ms = (d.as_micros().div_ceil(1000) as u64).max(1);
        Some((ms.div_ceil(1000).max(1), ms))
    }
    pub fn with_field(mut self, field: impl Into<String>, allowed: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self.allowed = Some(allowed.into());
        self
    }
    /// A validation error with the same wording as the library's.
    pub fn invalid(field: &str, problem: impl AsRef<str>, allowed: impl Into<String>) -> Self {
        let allowed = allowed.into();
        Self::new(ErrorKind::Validation, format!("invalid `{field}`: {}; allowed: {allowed}", problem.as_ref()))
            .with_field(field, allowed)
    }
    pub fn malformed(field: &str, problem: impl AsRef<str>, allowed: impl Into<String>) -> Self {
        let allowed = allowed.into();
        Self::new(ErrorKind::Malformed, format!("malformed `{field}`: {}; expected: {allowed}", problem.as_ref()))
            .with_field(field, allowed)
    }
    pub fn too_large(field: &str, size: usize, limit: usize) -> Self {
        Self::new(ErrorKind::PayloadTooLarge, format!("`{field}` is {size} bytes; at most {limit} bytes are allowed"))
            .with_field(field, format!("<= {limit} bytes"))
    }
    pub fn unauthenticated(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Unauthenticated, message)
    }
    pub fn overloaded(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Overloaded, message)
    }
    pub fn deadline(elapsed_ms: f64) -> Self {
        Self::new(ErrorKind::DeadlineExceeded, format!("deadline exceeded after {elapsed_ms:.0} ms"))
    }
    pub fn unavailable(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Unavailable, message)
    }
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Internal, message)
    }

    /// What the client sees: internal details stay in the server log (tied to the request id).
    pub fn client_message(&self) -> String {
        match self.kind {
            ErrorKind::Internal => "internal error; the server log has the details under this request's x-request-id".into(),
            _ => self.message.clone(),
        }
    }

    pub fn to_grpc(&self) -> tonic::Status {
        let mut status = tonic::Status::new(self.kind.grpc_code(), self.client_message());
        if let Some((s, ms)) = self.retry_advice() {
            status.metadata_mut().insert("retry-after", tonic::metadata::MetadataValue::from(s));
            status.metadata_mut().insert("grpc-retry-pushback-ms", tonic::metadata::MetadataValue::from(ms));
        }
        if let Some(f) = self.field.as_deref().and_then(|f| f.parse().ok()) {
            status.metadata_mut().insert("sensloc-field", f);
        }
        status
    }
}

impl From<LocalizeError> for ApiError {
    fn from(e: LocalizeError) -> Self {
        match e {
            LocalizeError::Validation { field, problem, allowed } => ApiError::invalid(&field, problem, allowed),
            LocalizeError::UnknownMap { id, available } => {
                ApiError::new(ErrorKind::UnknownMap, format!("unknown map '{id}' (loaded maps: {available})"))
                    .with_field("map", available)
            }
            LocalizeError::Overloaded(m) => ApiError::overloaded(format!("overloaded: {m}; retry later")),
            LocalizeError::DeadlineExceeded(ms) => ApiError::deadline(ms),
            LocalizeError::Internal(m) => ApiError::internal(m),
        }
    }
}

impl From<ValidationError> for ApiError {
    fn from(e: ValidationError) -> Self {
        ApiError::new(ErrorKind::Validation, e.to_string()).with_field(e.field, e.allowed)
    }
}

impl From<crate::features::ImageError> for ApiError {
    fn from(e: crate::features::ImageError) -> Self {
        use crate::features::{ImageError, ALLOWED_IMAGES};
        match &e {
            ImageError::TooManyPixels { max_pixels, .. } => {
                ApiError::new(ErrorKind::PayloadTooLarge, e.to_string()).with_field("image", format!("<= {max_pixels} pixels"))
            }
            _ => ApiError::invalid("image", e.to_string(), ALLOWED_IMAGES),
        }
    }
}

impl From<MetadataParseError> for ApiError {
    fn from(e: MetadataParseError) -> Self {
        match &e {
            MetadataParseError::TooLarge { size, limit } => ApiError::too_large("metadata", *size, *limit),
            MetadataParseError::Field { path, .. } => {
                ApiError::new(ErrorKind::Malformed, e.to_string()).with_field(path.clone(), "the request metadata schema")
            }
            MetadataParseError::Syntax(_) => {
                ApiError::new(ErrorKind::Malformed, e.to_string()).with_field("metadata", "a JSON object")
            }
        }
    }
}

impl From<ApiError> for tonic::Status {
    fn from(e: ApiError) -> Self {
        e.to_grpc()
    }
}

/// The JSON error body: `{"error": {"code", "kind", "message", "field"?, "allowed"?}}`; `code` is
/// the gRPC code name so that clients can share one handler for both transports.
#[derive(Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct ErrorDetail {
    pub code: String,
    pub kind: String,
    pub message: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub allowed: Option<String>,
}

/// gRPC code names as in the gRPC spec (`Code`'s Debug form is CamelCase).
pub fn grpc_code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                code: grpc_code_name(self.kind.grpc_code()).to_string(),
                kind: self.kind.name().to_string(),
                message: self.client_message(),
                field: self.field.clone(),
                allowed: self.allowed.clone(),
            },
        };
        let mut resp = (self.kind.http_status(), axum::Json(body)).into_response();
        let headers = resp.headers_mut();
        if let Some((s, ms)) = self.retry_advice() {
            headers.insert(header::RETRY_AFTER, HeaderValue::from(s));
            headers.insert(RETRY_AFTER_MS_HEADER, HeaderValue::from(ms));
        }
        if self.kind == ErrorKind::Unauthenticated {
            headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        // Handlers log with the request id; the error kind also goes to the access log via this.
        resp.extensions_mut().insert(self);
        resp
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn retry_advice_rounds_up_in_seconds_and_milliseconds() {
        let e = |d: Option<Duration>| ApiError { retry_after: d, ..ApiError::overloaded("x") }.retry_advice();
        assert_eq!(e(Some(Duration::from_millis(300))), Some((1, 300)));
        assert_eq!(e(Some(Duration::from_micros(1_200_001))), Some((2, 1201)));
        assert_eq!(e(Some(Duration::ZERO)), Some((1, 1)));
        assert_eq!(e(None), Some((1, 1000)));
        assert_eq!(ApiError::internal("x").with_retry_after(Duration::from_secs(3)).retry_advice(), None);
        let r = ApiError::overloaded("x").with_retry_after(Duration::from_millis(420)).into_response();
        assert_eq!(r.headers()[header::RETRY_AFTER], "1");
        assert_eq!(r.headers()[RETRY_AFTER_MS_HEADER], "420");
        let g = ApiError::overloaded("x").with_retry_after(Duration::from_millis(420)).to_grpc();
        assert_eq!(g.metadata().get("grpc-retry-pushback-ms").unwrap(), "420");
        assert_eq!(g.metadata().get("retry-after").unwrap(), "1");
    }

    /// An exhaustive match: a new kind does not compile here until it is also in `ALL`.
    fn ordinal(k: ErrorKind) -> usize {
        use ErrorKind::*;
        match k {
            Malformed => 0,
            Validation => 1,
            PayloadTooLarge => 2,
            UnsupportedMediaType => 3,
            Unauthenticated => 4,
            Forbidden => 5,
            UnknownMap => 6,
            NotFound => 7,
            Overloaded => 8,
            RateLimited => 9,
            DeadlineExceeded => 10,
            RequestTimeout => 11,
            Unavailable => 12,
            Internal => 13,
        }
    }

    #[test]
    fn all_lists_every_kind_once() {
        assert_eq!(ErrorKind::ALL.map(ordinal), std::array::from_fn(|i| i));
    }

    #[test]
    fn kinds_have_distinct_names() {
        let names: std::collections::BTreeSet<_> = ErrorKind::ALL.iter().map(|k| k.name()).collect();
        assert_eq!(names.len(), ErrorKind::ALL.len());
    }

    #[test]
    fn table_rows() {
        assert_eq!(ErrorKind::Unauthenticated.http_status(), 401);
        assert_eq!(ErrorKind::UnknownMap.http_status(), 404);
        assert_eq!(ErrorKind::UnknownMap.grpc_code(), tonic::Code::NotFound);
        assert_eq!(ErrorKind::Overloaded.http_status(), 429);
        assert_eq!(ErrorKind::Overloaded.grpc_code(), tonic::Code::ResourceExhausted);
        assert_eq!(ErrorKind::DeadlineExceeded.http_status(), 504);
        assert_eq!(ErrorKind::DeadlineExceeded.grpc_code(), tonic::Code::DeadlineExceeded);
        assert_eq!(ErrorKind::Internal.http_status(), 500);
        for k in [ErrorKind::Malformed, ErrorKind::Validation] {
            assert!(matches!(k.http_status().as_u16(), 400 | 422));
            assert_eq!(k.grpc_code(), tonic::Code::InvalidArgument);
        }
    }

    #[test]
    fn localize_errors_map_through_the_table() {
        let e: ApiError = LocalizeError::validation("gps.latitude", "91 is out of range", "[-90, 90] degrees").into();
        assert_eq!(e.kind, ErrorKind::Validation);
        assert_eq!(e.field.as_deref(), Some("gps.latitude"));
        assert!(e.message.contains("[-90, 90]"), "{}", e.message);
        let e: ApiError = LocalizeError::Overloaded("queue full".into()).into();
        assert_eq!(e.to_grpc().code(), tonic::Code::ResourceExhausted);
        let resp = e.into_response();
        assert_eq!(resp.status(), 429);
        assert_eq!(resp.headers()[header::RETRY_AFTER], "1");
        let e: ApiError = LocalizeError::UnknownMap { id: "x".into(), available: "lund".into() }.into();
        assert_eq!(e.into_response().status(), 404);
    }

    #[test]
    fn internal_details_stay_in_the_log() {
        let e = ApiError::internal("model file /secret/path is corrupt");
        assert!(!e.client_message().contains("/secret"));
        assert!(!e.to_grpc().message().contains("/secret"));
    }

    /// docs/server.md carries the table for users; it must say what the code does.
    #[test]
    fn documented_table_matches_code() {
        let doc = include_str!("../../docs/server.md");
        for (name, http, grpc) in ErrorKind::ALL.map(ErrorKind::row) {
            let row = format!("| `{name}` | {http} | {} |", grpc_code_name(grpc));
            assert!(doc.contains(&row), "docs/server.md lacks the row {row}");
        }
    }
}
