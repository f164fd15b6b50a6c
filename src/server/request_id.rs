//! Per-request plumbing shared by both listeners: the request id (the client's `x-request-id`
//! when it is sane, else a new one; echoed in the response), a tracing span carrying it, the
//! deadline, the access log line and, for HTTP, the request metrics. Headers are never logged,
//! so API keys cannot reach the logs.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

use axum::extract::{MatchedPath, Request, State};
use axum::http::HeaderValue;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use tracing::Instrument as _;

use super::deadline::Deadline;
use super::error::ApiError;
use super::Core;

pub const HEADER: &str = "x-request-id";

/// The request id, in the request's extensions (and a tonic request's extensions).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RequestId(pub String);

/// `<process prefix>-<counter>`: unique within a process and, through the random prefix,
/// across restarts, without a UUID dependency.
pub fn new_id() -> String {
    static PREFIX: OnceLock<u32> = OnceLock::new();
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let prefix = *PREFIX.get_or_init(rand::random::<u32>);
    format!("{prefix:08x}-{:06x}", COUNTER.fetch_add(1, Ordering::Relaxed))
}

/// Accepts a client id of 1–128 characters from `[A-Za-z0-9._:-]`, so that logs stay clean.
fn sane(v: &HeaderValue) -> Option<String> {
    let b = v.as_bytes();
    let ok = !b.is_empty()
        && b.len() <= 128
        && b.iter().all(|c| c.is_ascii_alphanumeric() || matches!(c, b'.' | b'_' | b':' | b'-'));
    ok.then(|| String::from_utf8_lossy(b).into_owned())
}

fn assign(req: &mut Request) -> String {
    let id = req.headers().get(HEADER).and_then(sane).unwrap_or_else(new_id);
    if let Ok(v) = HeaderValue::from_str(&id) {
        req.headers_mut().insert(HEADER, v);
    }
    req.extensions_mut().insert(RequestId(id.clone()));
    id
}

fn echo(resp: &mut Response, id: &str) {
    if let Ok(v) = HeaderValue::from_str(id) {
        resp.headers_mut().insert(HEADER, v);
    }
}

fn log_done(status: u16, ms: f64, err: Option<&ApiError>) {
    match err {
        Some(e) if status >= 500 => tracing::error!(status, ms, kind = e.kind.name(), error = %e.message, "request failed"),
        Some(e) => tracing::info!(status, ms, kind = e.kind.name(), error = %e.message, "request rejected"),
        None => tracing::info!(status, ms, "request done"),
    }
}

/// Runs the request with its deadline attached, or answers a bad deadline header with `refuse`.
async fn with_deadline(core: &Core, mut req: Request, next: Next, refuse: impl FnOnce(ApiError) -> Response) -> Response {
    match Deadline::from_headers(req.headers(), &core.limits) {
        Ok(d) => {
            req.extensions_mut().insert(d);
            next.run(req).await
        }
        Err(e) => refuse(e),
    }
}

/// HTTP: id, span, deadline, access log, `sensloc_requests_total{protocol="http"}`.
pub async fn http_layer(State(core): State<Arc<Core>>, mut req: Request, next: Next) -> Response {
    let id = assign(&mut req);
    let route = req.extensions().get::<MatchedPath>().map_or("unmatched", |m| m.as_str()).to_string();
    let span = tracing::info_span!("http", request_id = %id, method = %req.method(), route = %route);
    async move {
        let t0 = std::time::Instant::now();
        let mut resp = with_deadline(&core, req, next, |e| e.into_response()).await;
        let secs = t0.elapsed().as_secs_f64();
        let status = resp.status().as_u16();
        core.metrics.observe_request("http", &route, status.to_string().as_str(), secs);
        log_done(status, secs * 1e3, resp.extensions().get::<ApiError>());
        echo(&mut resp, &id);
        resp
    }
    .instrument(span)
    .await
}

/// gRPC: id, span, deadline (from `grpc-timeout`, which tonic does not enforce here, so that an
/// expiry is DEADLINE_EXCEEDED rather than CANCELLED). Metrics are recorded by the handlers,
/// which know the gRPC status code.
pub async fn grpc_layer(State(core): State<Arc<Core>>, mut req: Request, next: Next) -> Response {
    let id = assign(&mut req);
    let span = tracing::info_span!("grpc", request_id = %id, method = %req.uri().path());
    async move {
        let t0 = std::time::Instant::now();
        let mut resp = with_deadline(&core, req, next, |e| e.to_grpc().into_http()).await;
        tracing::debug!(ms = t0.elapsed().as_secs_f64() * 1e3, "call done");
        echo(&mut resp, &id);
        resp
    }
    .instrument(span)
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_unique_and_sane() {
        let a = new_id();
        let b = new_id();
        assert_ne!(a, b);
        assert!(sane(&HeaderValue::from_str(&a).unwrap()).is_some());
    }

    #[test]
    fn client_ids_are_filtered() {
        assert_eq!(sane(&HeaderValue::from_static("abc-123_x.y:z")).as_deref(), Some("abc-123_x.y:z"));
        assert!(sane(&HeaderValue::from_static("has space")).is_none());
        assert!(sane(&HeaderValue::from_static("")).is_none());
        assert!(sane(&HeaderValue::from_str(&"a".repeat(129)).unwrap()).is_none());
    }
}
