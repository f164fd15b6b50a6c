//! Latency recording: HdrHistograms in microseconds (3 significant digits, 1 µs to 1 h), one for
//! the accepted (2xx) answers and one for the 429 rejections, plus counts by status class and
//! the mean of each localizer stage over the accepted answers.

use std::collections::BTreeMap;
use std::time::Duration;

use hdrhistogram::Histogram;
use serde::Serialize;

use crate::client::{Outcome, StatusClass};

const MAX_US: u64 = 3_600_000_000;

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_US, 3).expect("static histogram bounds are valid")
}

/// Counts by status class; the serialised keys are part of the stable JSON.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Counts {
    #[serde(rename = "2xx")]
    pub ok: u64,
    #[serde(rename = "429")]
    pub rejected: u64,
    /// Of `429`: those that said when to retry (`Retry-After`, `retry-after-ms`, `grpc-retry-pushback-ms`).
    #[serde(rename = "429_with_retry_after")]
    pub rejected_with_retry_after: u64,
    #[serde(rename = "4xx")]
    pub client_error: u64,
    #[serde(rename = "5xx")]
    pub server_error: u64,
    /// Includes `not_sent` and `cancelled` (requests that got no answer).
    pub timeout: u64,
    /// Connection failures before any status.
    pub error: u64,
    /// Of `timeout`: never sent because `max_outstanding` requests were waiting.
    pub not_sent: u64,
    /// Of `timeout`: still waiting when the run was interrupted.
    pub cancelled: u64,
}

impl Counts {
    pub fn total(&self) -> u64 {
        self.ok + self.rejected + self.client_error + self.server_error + self.timeout + self.error
    }

    /// Answers that came back (any status).
    pub fn answered(&self) -> u64 {
        self.ok + self.rejected + self.client_error + self.server_error
    }

    /// Share of requests that were not 2xx.
    pub fn error_rate(&self) -> f64 {
        let n = self.total();
        if n == 0 {
            0.0
        } else {
            (n - self.ok) as f64 / n as f64
        }
    }
}

/// Latency quantiles in milliseconds (null in JSON when nothing was recorded).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Percentiles {
    pub p50: Option<f64>,
    pub p90: Option<f64>,
    pub p99: Option<f64>,
    pub p999: Option<f64>,
    pub max: Option<f64>,
}

impl Percentiles {
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self { p50: None, p90: None, p99: None, p999: None, max: None };
        }
        let ms = |us: u64| Some(us as f64 / 1e3);
        Self {
            p50: ms(h.value_at_quantile(0.5)),
            p90: ms(h.value_at_quantile(0.9)),
            p99: ms(h.value_at_quantile(0.99)),
            p999: ms(h.value_at_quantile(0.999)),
            max: ms(h.max()),
        }
    }
}

/// Everything one run records.
#[derive(Debug, Clone)]
pub struct Recorder {
    pub accepted: Histogram<u64>,
    pub rejected: Histogram<u64>,
    pub counts: Counts,
    stage_sums: BTreeMap<String, (f64, u64)>,
}

impl Default for Recorder {
    fn default() -> Self {
        Self { accepted: histogram(), rejected: histogram(), counts: Counts::default(), stage_sums: BTreeMap::new() }
    }
}

impl Recorder {
    /// One answered (or timed-out) request, `latency` from its scheduled send time.
    pub fn record(&mut self, outcome: &Outcome, latency: Duration) {
        let us = (latency.as_micros().min(u128::from(MAX_US)) as u64).max(1);
        let c = &mut self.counts;
        match outcome.class {
            StatusClass::Ok => {
                c.ok += 1;
                self.accepted.saturating_record(us);
                for (k, v) in &outcome.stages_ms {
                    if v.is_finite() {
                        let e = self.stage_sums.entry(k.clone()).or_insert((0.0, 0));
                        e.0 += v;
                        e.1 += 1;
                    }
                }
            }
            StatusClass::Rejected => {
                c.rejected += 1;
                c.rejected_with_retry_after += u64::from(outcome.retry_after.is_some());
                self.rejected.saturating_record(us);
            }
            StatusClass::ClientError => c.client_error += 1,
            StatusClass::ServerError => c.server_error += 1,
            StatusClass::Timeout => c.timeout += 1,
            StatusClass::Transport => c.error += 1,
            StatusClass::NotSent => {
                c.timeout += 1;
                c.not_sent += 1;
            }
            StatusClass::Cancelled => {
                c.timeout += 1;
                c.cancelled += 1;
            }
        }
    }

    /// Share of the rejections answered within `limit`.
    pub fn rejected_share_within(&self, limit: Duration) -> Option<f64> {
        let n = self.rejected.len();
        if n == 0 {
            return None;
        }
        let us = limit.as_micros().min(u128::from(MAX_US)) as u64;
        let within: u64 = self.rejected.iter_recorded().filter(|v| v.value_iterated_to() <= us).map(|v| v.count_at_value()).sum();
        Some(within as f64 / n as f64)
    }

    /// Mean per stage over the accepted answers.
    pub fn stage_means(&self) -> BTreeMap<String, f64> {
        self.stage_sums.iter().map(|(k, (s, n))| (k.clone(), s / *n as f64)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_counts() {
        let mut r = Recorder::default();
        for ms in 1..=100u64 {
            r.record(&Outcome::of(StatusClass::Ok), Duration::from_millis(ms));
        }
        r.record(&Outcome::of(StatusClass::Rejected), Duration::from_micros(1500));
        r.record(&Outcome::of(StatusClass::NotSent), Duration::ZERO);
        r.record(&Outcome::of(StatusClass::ServerError), Duration::from_millis(3));
        let p = Percentiles::of(&r.accepted);
        // 3 significant digits: within 0.1 %.
        let near = |a: Option<f64>, b: f64| (a.unwrap() - b).abs() <= b * 1e-3;
        assert!(near(p.p50, 50.0) && near(p.p90, 90.0) && near(p.p99, 99.0) && near(p.max, 100.0), "{p:?}");
        assert!(near(Percentiles::of(&r.rejected).max, 1.5));
        r.record(&Outcome::of(StatusClass::Rejected), Duration::from_millis(30));
        assert_eq!(r.rejected_share_within(Duration::from_millis(10)), Some(0.5));
        r.counts.rejected -= 1;
        assert_eq!((r.counts.ok, r.counts.rejected, r.counts.timeout, r.counts.not_sent, r.counts.server_error), (100, 1, 1, 1, 1));
        assert_eq!(r.counts.total(), 103);
        assert!((r.counts.error_rate() - 3.0 / 103.0).abs() < 1e-12);
    }

    #[test]
    fn empty_histograms_give_nulls() {
        let r = Recorder::default();
        let p = Percentiles::of(&r.rejected);
        assert_eq!(p.p99, None);
        assert_eq!(serde_json::to_value(p).unwrap()["p99"], serde_json::Value::Null);
    }

    #[test]
    fn stage_means_over_accepted_only() {
        let mut r = Recorder::default();
        let mut o = Outcome::of(StatusClass::Ok);
        o.stages_ms.insert("inference".into(), 40.0);
        r.record(&o, Duration::from_millis(50));
        o.stages_ms.insert("inference".into(), 60.0);
        r.record(&o, Duration::from_millis(70));
        let mut bad = Outcome::of(StatusClass::Rejected);
        bad.stages_ms.insert("inference".into(), 1000.0);
        r.record(&bad, Duration::from_millis(1));
        assert_eq!(r.stage_means()["inference"], 50.0);
    }
}
