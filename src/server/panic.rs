//! Panic safety. The localizer runs on tokio's blocking pool, so a panic inside one request's
//! pipeline ends that task only: `Core::localize` sees the `JoinError`, answers 500 / INTERNAL
//! for that request, counts it in `sensloc_panics_total`, and the server goes on serving.
//!
//! A panic elsewhere in a handler (parsing, listing maps, serialising) is caught by
//! [`catch_layer`] on both listeners: 500 with the usual error body over HTTP, a trailers-only
//! INTERNAL over gRPC, counted the same way.
//!
//! [`inject_faults`] is the test-only fault hook: an engine wrapper whose next `n` localizations
//! panic. Nothing in the production path (the `serve` loader, the config file, flags, env vars,
//! request headers or metadata) constructs it, so it cannot be triggered in a deployment; a test
//! wraps its engine in it through `server::start`'s loader.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::IntoResponse as _;
use prometheus::{IntCounter, Registry};
use tower_http::catch_panic::{CatchPanicLayer, ResponseForPanic};

use super::{Engine, MapInfo, MapLoadFailure};
use crate::localizer::{LocalizeError, LocalizeResult};
use crate::sensor::RequestMetadata;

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

/// Arms the fault hook of an engine made by [`inject_faults`].
#[doc(hidden)]
#[derive(Clone, Default)]
pub struct FaultSwitch {
    panics_left: Arc<AtomicUsize>,
    listing_panics_left: Arc<AtomicUsize>,
}

impl FaultSwitch {
    /// The next `n` localizations panic inside the pipeline.
    pub fn panic_next(&self, n: usize) {
        self.panics_left.store(n, Ordering::SeqCst);
    }

    /// The next `n` map listings (`GET /v1/maps`, `ListMaps`) panic inside the async handler.
    pub fn panic_next_listing(&self, n: usize) {
        self.listing_panics_left.store(n, Ordering::SeqCst);
    }

    fn take(counter: &AtomicUsize) -> bool {
        counter.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1)).is_ok()
    }
}

#[doc(hidden)]
pub struct FaultyEngine {
    inner: Arc<dyn Engine>,
    switch: FaultSwitch,
}

/// Test-only: wraps `engine` so that the switch can make localizations panic.
#[doc(hidden)]
pub fn inject_faults(engine: Arc<dyn Engine>) -> (Arc<dyn Engine>, FaultSwitch) {
    let switch = FaultSwitch::default();
    (Arc::new(FaultyEngine { inner: engine, switch: switch.clone() }), switch)
}

impl Engine for FaultyEngine {
    fn localize(&self, image: &[u8], meta: &RequestMetadata) -> Result<LocalizeResult, LocalizeError> {
        if FaultSwitch::take(&self.switch.panics_left) {
            panic!("injected fault: this request's pipeline panics (server::panic::inject_faults)");
        }
        self.inner.localize(image, meta)
    }
    fn maps(&self) -> Vec<MapInfo> {
        if FaultSwitch::take(&self.switch.listing_panics_left) {
            panic!("injected fault: this map listing panics (server::panic::inject_faults)");
        }
        self.inner.maps()
    }
    fn coverage(&self, latitude: f64, longitude: f64, radius_m: f64) -> Vec<String> {
        self.inner.coverage(latitude, longitude, radius_m)
    }
    fn warm_up(&self) -> Result<(), LocalizeError> {
        self.inner.warm_up()
    }
    fn queue_depth(&self) -> Option<usize> {
        self.inner.queue_depth()
    }
    fn batch_size_counts(&self) -> Option<Vec<u64>> {
        self.inner.batch_size_counts()
    }
    fn map_failures(&self) -> Vec<MapLoadFailure> {
        self.inner.map_failures()
    }
    fn reload(&self) -> Option<anyhow::Result<Arc<dyn Engine>>> {
        let switch = self.switch.clone();
        self.inner.reload().map(|r| r.map(|inner| Arc::new(FaultyEngine { inner, switch }) as Arc<dyn Engine>))
    }
}
