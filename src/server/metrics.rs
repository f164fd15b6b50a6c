//! Prometheus metrics, served at `GET /metrics`. Latencies use geometric buckets (×2 from
//! 0.25 ms to ~8 s) so that both the 1 ms stages and the 100 ms totals are resolved.

use prometheus::{
    exponential_buckets, Encoder, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, Opts, Registry, TextEncoder,
};

use crate::localizer::{LocalizeResult, Status};

pub struct Metrics {
    registry: Registry,
    /// By protocol (http, grpc), route (matched path or gRPC method) and code (HTTP status or gRPC code).
    pub requests: IntCounterVec,
    pub request_seconds: HistogramVec,
    /// Per pipeline stage, from each result's `timing_ms`.
    pub stage_seconds: HistogramVec,
    /// Request wall time minus the localizer's own total: decode, routing, queue hand-off, serialisation.
    pub overhead_seconds: HistogramVec,
    /// Localizations by status and reason (`none` when localized).
    pub results: IntCounterVec,
    /// Localizations admitted and not yet finished (running or waiting in the localizer's queue).
    pub in_flight: IntGauge,
    /// The localizer's own feature-queue depth, when it reports one.
    pub queue_depth: IntGauge,
    pub admission_queued: IntGauge,
    pub admission_service_seconds: prometheus::Gauge,
    pub batch_size: HistogramVec,
    /// Cumulative batch counts already observed (see `observe_batch_counts`).
    batch_counts_seen: std::sync::Mutex<Vec<u64>>,
    pub ready: IntGauge,
    pub maps_loaded: IntGauge,
    /// Requests refused by the per-client rate limit, by key name (`anonymous` for addresses).
    pub rate_limited: IntCounterVec,
}

fn latency_buckets() -> Vec<f64> {
    // 0.25 ms × 2^k, k = 0..15 → 0.25 ms … 8.2 s.
    exponential_buckets(0.000_25, 2.0, 16).unwrap_or_default()
}

impl Metrics {
    pub fn new() -> Result<Self, prometheus::Error> {
        let registry = Registry::new_custom(Some("sensloc".into()), None)?;
        let requests = IntCounterVec::new(
            Opts::new("requests_total", "Requests by protocol, route and status code"),
            &["protocol", "route", "code"],
        )?;
        let request_seconds = HistogramVec::new(
            HistogramOpts::new("request_duration_seconds", "Request wall time in the server").buckets(latency_buckets()),
            &["protocol", "route"],
        )?;
        let stage_seconds = HistogramVec::new(
            HistogramOpts::new("stage_duration_seconds", "Localizer time per pipeline stage").buckets(latency_buckets()),
            &["stage"],
        )?;
        let overhead_seconds = HistogramVec::new(
            HistogramOpts::new("server_overhead_seconds", "Request wall time beyond the localizer's own total")
                .buckets(latency_buckets()),
            &["protocol"],
        )?;
        let results = IntCounterVec::new(
            Opts::new("localize_results_total", "Localizations by status and not-localized reason"),
            &["status", "reason"],
        )?;
        let in_flight = IntGauge::new("in_flight_localizations", "Localizations admitted and not yet finished")?;
        let queue_depth = IntGauge::new("queue_depth", "Requests waiting in the localizer's feature queue")?;
        let admission_queued = IntGauge::new("admission_queued", "Requests waiting for a localization worker")?;
        let admission_service_seconds = prometheus::Gauge::new(
            "admission_service_seconds",
            "Admission's estimate of one localization's wall time (moving average), which prices the queue",
        )?;
        let batch_size = HistogramVec::new(
            HistogramOpts::new("batch_size", "Frames per feature-network batch")
                .buckets(vec![1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0]),
            &["stage"],
        )?;
        let ready = IntGauge::new("ready", "1 when maps are loaded and warm-up is done")?;
        let maps_loaded = IntGauge::new("maps_loaded", "Number of loaded maps")?;
        let rate_limited = IntCounterVec::new(
            Opts::new("rate_limited_total", "Requests refused by the per-client rate limit, by API key name"),
            &["key"],
        )?;
        for c in [
            Box::new(requests.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(request_seconds.clone()),
            Box::new(stage_seconds.clone()),
            Box::new(overhead_seconds.clone()),
            Box::new(results.clone()),
            Box::new(in_flight.clone()),
            Box::new(queue_depth.clone()),
            Box::new(admission_queued.clone()),
            Box::new(admission_service_seconds.clone()),
            Box::new(batch_size.clone()),
            Box::new(ready.clone()),
            Box::new(maps_loaded.clone()),
            Box::new(rate_limited.clone()),
        ] {
            registry.register(c)?;
        }
        Ok(Self {
            registry,
            requests,
            request_seconds,
            stage_seconds,
            overhead_seconds,
            results,
            in_flight,
            queue_depth,
            admission_queued,
            admission_service_seconds,
            batch_size,
            batch_counts_seen: Default::default(),
            ready,
            maps_loaded,
            rate_limited,
        })
    }

    pub fn observe_request(&self, protocol: &str, route: &str, code: &str, seconds: f64) {
        self.requests.with_label_values(&[protocol, route, code]).inc();
        self.request_seconds.with_label_values(&[protocol, route]).observe(seconds);
    }

    /// Feeds the batch-size histogram from cumulative counts (element i: runs of i frames),
    /// observing only what is new since the previous call.
    pub fn observe_batch_counts(&self, stage: &str, counts: &[u64]) {
        let mut seen = self.batch_counts_seen.lock().unwrap_or_else(|p| p.into_inner());
        let len = counts.len().max(seen.len());
        seen.resize(len, 0);
        let h = self.batch_size.with_label_values(&[stage]);
        for (size, (&now, before)) in counts.iter().zip(seen.iter_mut()).enumerate() {
            for _ in *before..now {
                h.observe(size as f64);
            }
            *before = now.max(*before);
        }
    }

    /// Records one finished localization; `wall_s` is the server-side wall time of the request.
    pub fn observe_result(&self, protocol: &str, r: &LocalizeResult, wall_s: f64) {
        let status = match r.status {
            Status::Localized => "LOCALIZED",
            Status::NotLocalized => "NOT_LOCALIZED",
        };
        let reason = r
            .reason
            .and_then(|x| serde_json::to_value(x).ok())
            .and_then(|v| v.as_str().map(str::to_owned))
            .unwrap_or_else(|| "none".into());
        self.results.with_label_values(&[status, &reason]).inc();
        for (stage, ms) in &r.timing_ms {
            if ms.is_finite() && *ms >= 0.0 {
                // Batch sizes travel in timing_ms as `batch_size.<stage>` when the localizer batches.
                if let Some(s) = stage.strip_prefix("batch_size.") {
                    self.batch_size.with_label_values(&[s]).observe(*ms);
                } else {
                    self.stage_seconds.with_label_values(&[stage]).observe(ms / 1e3);
                }
            }
        }
        if let Some(total) = r.timing_ms.get("total").filter(|t| t.is_finite()) {
            self.overhead_seconds.with_label_values(&[protocol]).observe((wall_s - total / 1e3).max(0.0));
        }
    }

    /// The Prometheus text exposition.
    /// The registry, for collectors defined next to their feature (map status, panics).
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        // Encoding into a Vec cannot fail for well-formed metric families.
        let _ = TextEncoder::new().encode(&self.registry.gather(), &mut buf);
        String::from_utf8(buf).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localizer::Reason;

    fn result(status: Status, reason: Option<Reason>) -> LocalizeResult {
        let mut r = LocalizeResult::not_localized(Reason::NoCandidates, "lund", "abc");
        (r.status, r.reason) = (status, reason);
        r.timing_ms = [("features".to_string(), 40.0), ("total".to_string(), 90.0)].into_iter().collect();
        r
    }

    #[test]
    fn series_appear_after_traffic() {
        let m = Metrics::new().unwrap();
        m.observe_request("http", "/v1/localize", "200", 0.1);
        m.observe_result("http", &result(Status::NotLocalized, Some(Reason::NoMapCoverage)), 0.092);
        m.in_flight.set(3);
        let text = m.render();
        for needle in [
            "sensloc_requests_total{code=\"200\",protocol=\"http\",route=\"/v1/localize\"} 1",
            "sensloc_localize_results_total{reason=\"NO_MAP_COVERAGE\",status=\"NOT_LOCALIZED\"} 1",
            "sensloc_stage_duration_seconds_bucket{stage=\"features\",le=\"0.064\"} 1",
            "sensloc_server_overhead_seconds_count{protocol=\"http\"} 1",
            "sensloc_in_flight_localizations 3",
        ] {
            assert!(text.contains(needle), "missing {needle} in\n{text}");
        }
    }
}
