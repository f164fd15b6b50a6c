//! Panic safety. The localizer runs on tokio's blocking pool, so a panic inside one request's
//! pipeline ends that task only: `Core::localize` sees the `JoinError`, answers 500 / INTERNAL
//! for that request, counts it in `sensloc_panics_total`, and the server goes on serving.
//!
//! A panic elsewhere in a handler (parsing, listing maps, serialising) is caught by
//! [`catch_layer`] on both listeners: 500 with the usual error body over HTTP, a trailers-only
//! INTERNAL over gRPC, counted the same way.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::IntoResponse as _;
use prometheus::{IntCounter, Registry};
use tower_http::catch_panic::{CatchPanicLayer, ResponseForPanic};


/// `sensloc_panics_total`: panics caught in request pipelines (and reload tasks).
pub fn panics_counter(registry: &Registry) -> Result<IntCounter, prometheus::Error> {
    let c = IntCounter::new("panics_total", "Panics caught inside a request's pipeline; each became a 500 / INTERNAL")?;
    registry.register(Box::new(c.clone()))?;
    Ok(c)
}

/// A panic payload as text, for the log.
pub fn payload_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a non-text panic payload".into())
}

/// The response to a handler panic: the HTTP error body, or a gRPC trailers-only INTERNAL.
#[derive(Clone)]
pub struct PanicResponse {
    grpc: bool,
    panics: IntCounter,
}

impl ResponseForPanic for PanicResponse {
    type ResponseBody = axum::body::Body;

    fn response_for_panic(&mut self, err: Box<dyn std::any::Any + Send + 'static>) -> http::Response<axum::body::Body> {
        self.panics.inc();
        let e = super::ApiError::internal(format!("a request handler panicked: {}", payload_text(err.as_ref())));
        tracing::error!(error = %e.message, "internal error");
        if !self.grpc {
            return e.into_response();
        }
        let mut resp = http::Response::new(axum::body::Body::empty());
        *resp.status_mut() = StatusCode::OK;
        let h = resp.headers_mut();
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/grpc"));
        h.insert("grpc-status", HeaderValue::from(tonic::Code::Internal as i32));
        if let Ok(v) = HeaderValue::from_str(&e.client_message()) {
            h.insert("grpc-message", v);
        }
        resp
    }
}

/// Catches handler panics on one listener (`grpc`: answer in gRPC's framing).
pub fn catch_layer(panics: IntCounter, grpc: bool) -> CatchPanicLayer<PanicResponse> {
    CatchPanicLayer::custom(PanicResponse { grpc, panics })
}
