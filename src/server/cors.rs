//! CORS for browser clients: off by default (no CORS headers at all, so browsers keep other
//! sites' pages from reading responses); `cors_allowed_origins` enables it for exactly the
//! listed origins. Only the HTTP listener has it; gRPC is not for browsers.

use axum::http::{header, HeaderName, HeaderValue, Method};
use tower_http::cors::{AllowOrigin, CorsLayer};

use super::deadline::HTTP_TIMEOUT_HEADER;
use super::request_id;

/// How long a browser may cache a preflight answer.
pub const PREFLIGHT_MAX_AGE_S: u64 = 600;

/// Checks one configured origin: `scheme://host[:port]`, as browsers send it (no path, no
/// trailing slash, no wildcard).
pub fn parse_origin(s: &str) -> Result<HeaderValue, String> {
    let rest = s
        .strip_prefix("https://")
        .or_else(|| s.strip_prefix("http://"))
        .ok_or_else(|| format!("{s:?} does not start with https:// or http://"))?;
    if rest.is_empty() || rest.contains('/') || rest.contains('*') || rest.contains(char::is_whitespace) {
        return Err(format!("{s:?} is not an origin (scheme://host[:port], no path, no wildcard)"));
    }
    HeaderValue::from_str(s).map_err(|_| format!("{s:?} is not a valid header value"))
}

/// The layer for the configured origins; `None` when the list is empty (CORS off).
pub fn layer(origins: &[HeaderValue]) -> Option<CorsLayer> {
    if origins.is_empty() {
        return None;
    }
    Some(
        CorsLayer::new()
            .allow_origin(AllowOrigin::list(origins.iter().cloned()))
            .allow_methods([Method::GET, Method::POST])
            .allow_headers([
                header::AUTHORIZATION,
                header::CONTENT_TYPE,
                HeaderName::from_static("x-api-key"),
                HeaderName::from_static(request_id::HEADER),
                HeaderName::from_static(HTTP_TIMEOUT_HEADER),
            ])
            .expose_headers([
                header::RETRY_AFTER,
                HeaderName::from_static(super::error::RETRY_AFTER_MS_HEADER),
                HeaderName::from_static(request_id::HEADER),
            ])
            .max_age(std::time::Duration::from_secs(PREFLIGHT_MAX_AGE_S)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origins_are_checked() {
        assert!(parse_origin("https://app.example.com").is_ok());
        assert!(parse_origin("http://localhost:3000").is_ok());
        for bad in ["app.example.com", "https://app.example.com/", "https://*.example.com", "*", "https://", "ftp://x"] {
            assert!(parse_origin(bad).is_err(), "{bad}");
        }
        assert!(layer(&[]).is_none());
    }
}
