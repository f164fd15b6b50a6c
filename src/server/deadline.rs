//! Request deadlines: gRPC's `grpc-timeout` header, or `x-request-timeout-ms` on HTTP, else the
//! configured default (10 s); capped by the configured maximum. An expired deadline gives
//! 504 / DEADLINE_EXCEEDED.

use std::time::Duration;

use http::HeaderMap;
use tokio::time::Instant;

use super::config::Limits;
use super::error::ApiError;

/// The HTTP header carrying a client deadline in milliseconds.
pub const HTTP_TIMEOUT_HEADER: &str = "x-request-timeout-ms";

/// Parses a gRPC `TimeoutValue TimeoutUnit`: at most 8 ASCII digits and one of H M S m u n.
pub fn parse_grpc_timeout(v: &str) -> Result<Duration, ApiError> {
    let bad = || {
        ApiError::malformed(
            "grpc-timeout",
            format!("{v:?} is not a gRPC timeout"),
            "1 to 8 digits followed by one unit of H, M, S, m, u, n (e.g. 500m)",
        )
    };
    if v.len() < 2 {
        return Err(bad());
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return Err(bad());
    }
    let n: u64 = digits.parse().map_err(|_| bad())?;
    Ok(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return Err(bad()),
    })
}

/// `x-request-timeout-ms`: decimal digits (surrounding blanks allowed). Any such integer is a
/// valid request, however large: past `u64::MAX` it saturates, and the maximum deadline caps it
/// anyway.
fn parse_timeout_ms(s: &str) -> Option<u64> {
    let s = s.trim();
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some(s.parse().unwrap_or(u64::MAX))
}

/// The client-requested timeout, if any, from either header.
pub fn requested_timeout(headers: &HeaderMap) -> Result<Option<Duration>, ApiError> {
    if let Some(v) = headers.get("grpc-timeout") {
        let s = v.to_str().map_err(|_| ApiError::malformed("grpc-timeout", "not ASCII", "e.g. 500m"))?;
        return parse_grpc_timeout(s).map(Some);
    }
    if let Some(v) = headers.get(HTTP_TIMEOUT_HEADER) {
        let ms = v
            .to_str()
            .ok()
            .and_then(parse_timeout_ms)
            .ok_or_else(|| ApiError::malformed(HTTP_TIMEOUT_HEADER, "not an integer", "milliseconds as a decimal integer"))?;
        return Ok(Some(Duration::from_millis(ms)));
    }
    Ok(None)
}

/// When a request must be answered by.
#[derive(Debug, Clone, Copy)]
pub struct Deadline {
    pub start: Instant,
    pub at: Instant,
    /// The client asked for it (a timeout header), rather than the configured default. A stream
    /// is bounded only by a requested one: the default is per frame, not per session.
    pub requested: bool,
}

impl Deadline {
    pub fn from_headers(headers: &HeaderMap, limits: &Limits) -> Result<Self, ApiError> {
        let requested = requested_timeout(headers)?;
        let timeout = requested.unwrap_or(limits.default_deadline).min(limits.max_deadline);
        Ok(Self { requested: requested.is_some(), ..Self::after(timeout) })
    }

    pub fn after(timeout: Duration) -> Self {
        let start = Instant::now();
        Self { start, at: start + timeout, requested: false }
    }

    pub fn elapsed_ms(&self) -> f64 {
        self.start.elapsed().as_secs_f64() * 1e3
    }

    pub fn expired(&self) -> bool {
        Instant::now() >= self.at
    }

    /// `DeadlineExceeded` if it has passed.
    pub fn check(&self) -> Result<(), ApiError> {
        if self.expired() {
            Err(ApiError::deadline(self.elapsed_ms()))
        } else {
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_units() {
        assert_eq!(parse_grpc_timeout("1H").unwrap(), Duration::from_secs(3600));
        assert_eq!(parse_grpc_timeout("2M").unwrap(), Duration::from_secs(120));
        assert_eq!(parse_grpc_timeout("10S").unwrap(), Duration::from_secs(10));
        assert_eq!(parse_grpc_timeout("500m").unwrap(), Duration::from_millis(500));
        assert_eq!(parse_grpc_timeout("7u").unwrap(), Duration::from_micros(7));
        assert_eq!(parse_grpc_timeout("99999999n").unwrap(), Duration::from_nanos(99_999_999));
    }

    #[test]
    fn grpc_timeout_rejects_garbage() {
        for bad in ["", "m", "5", "123456789m", "5x", "-5m", "5.0S", " 5m"] {
            let e = parse_grpc_timeout(bad).unwrap_err();
            assert!(e.message.contains("grpc-timeout"), "{bad}: {}", e.message);
        }
    }

    #[test]
    fn http_timeout_is_any_decimal_integer() {
        assert_eq!(parse_timeout_ms(" 250 "), Some(250));
        assert_eq!(parse_timeout_ms("99999999999999999999999"), Some(u64::MAX));
        for bad in ["", " ", "-1", "+1", "1.5", "1e3", "abc", "0x10"] {
            assert_eq!(parse_timeout_ms(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn default_and_cap() {
        let limits = Limits::default();
        let d = Deadline::from_headers(&HeaderMap::new(), &limits).unwrap();
        assert_eq!(d.at - d.start, Duration::from_secs(10));
        assert!(!d.requested, "the default is not the client's");
        let mut h = HeaderMap::new();
        h.insert("grpc-timeout", "5H".parse().unwrap());
        let d = Deadline::from_headers(&h, &limits).unwrap();
        assert_eq!(d.at - d.start, limits.max_deadline);
        let mut h = HeaderMap::new();
        h.insert(HTTP_TIMEOUT_HEADER, "250".parse().unwrap());
        let d = Deadline::from_headers(&h, &limits).unwrap();
        assert_eq!(d.at - d.start, Duration::from_millis(250));
        assert!(d.requested);
    }

    #[test]
    fn zero_timeout_is_already_expired() {
        let d = Deadline::after(Duration::ZERO);
        assert!(d.check().is_err());
        assert_eq!(d.check().unwrap_err().kind, crate::server::error::ErrorKind::DeadlineExceeded);
    }
}
