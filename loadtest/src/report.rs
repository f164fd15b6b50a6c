//! The run's figures: a serialisable summary (`--json`, stable keys `achieved_rate`,
//! `latency_ms.{p50,p90,p99,p999,max}`, `counts.{2xx,429,4xx,5xx,timeout}`) and Markdown tables.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::stats::{Counts, Percentiles, Recorder};

/// One open- or closed-loop run.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// `open` or `closed`.
    pub mode: String,
    pub target: String,
    /// Open loop: the timetable's rate (q/s).
    pub offered_rate: Option<f64>,
    /// Closed loop: requests kept outstanding.
    pub concurrency: Option<usize>,
    /// From the first due time to the last answer (s).
    pub duration_s: f64,
    /// Answers of any status per second.
    pub achieved_rate: f64,
    /// 2xx answers per second.
    pub goodput: f64,
    /// Accepted (2xx) requests, from the scheduled send time to the last byte.
    pub latency_ms: Percentiles,
    /// 429 / RESOURCE_EXHAUSTED answers, the same way.
    pub rejected_latency_ms: Percentiles,
    /// Share of the 429 answers that came within 10 ms (null without any).
    pub rejected_within_10ms: Option<f64>,
    pub counts: Counts,
    /// Share of requests that were not 2xx.
    pub error_rate: f64,
    /// Largest delay between a request's due time and its actual send (the generator's own lag).
    pub max_send_lag_ms: f64,
    /// The localizer's mean `timing_ms` per stage over the accepted answers.
    pub stages_ms: BTreeMap<String, f64>,
    /// Stopped early by Ctrl-C.
    pub interrupted: bool,
}

impl Report {
    pub fn from_recorder(
        mode: &str,
        target: &str,
        offered_rate: Option<f64>,
        concurrency: Option<usize>,
        rec: &Recorder,
        duration_s: f64,
        max_send_lag_ms: f64,
        interrupted: bool,
    ) -> Self {
        let per_s = |n: u64| if duration_s > 0.0 { n as f64 / duration_s } else { 0.0 };
        Self {
            mode: mode.into(),
            target: target.into(),
            offered_rate,
            concurrency,
            duration_s,
            achieved_rate: per_s(rec.counts.answered()),
            goodput: per_s(rec.counts.ok),
            latency_ms: Percentiles::of(&rec.accepted),
            rejected_latency_ms: Percentiles::of(&rec.rejected),
            rejected_within_10ms: rec.rejected_share_within(std::time::Duration::from_millis(10)),
            counts: rec.counts.clone(),
            error_rate: rec.counts.error_rate(),
            max_send_lag_ms,
            stages_ms: rec.stage_means(),
            interrupted,
        }
    }

    pub fn load(&self) -> String {
        match (self.offered_rate, self.concurrency) {
            (Some(r), _) => format!("open {r:.1} q/s"),
            (None, Some(c)) => format!("closed ×{c}"),
            _ => self.mode.clone(),
        }
    }

    /// One-line summary (also printed on Ctrl-C).
    pub fn summary_line(&self) -> String {
        let c = &self.counts;
        format!(
            "{}{} → {}: {:.2} q/s achieved, p50 {} p99 {} ms, 2xx {} 429 {} 4xx {} 5xx {} timeout {} error {}",
            if self.interrupted { "[interrupted] " } else { "" },
            self.load(),
            self.target,
            self.achieved_rate,
            ms(self.latency_ms.p50),
            ms(self.latency_ms.p99),
            c.ok,
            c.rejected,
            c.client_error,
            c.server_error,
            c.timeout,
            c.error
        ) + &if c.rejected > 0 { format!(" ({} of the 429s with Retry-After)", c.rejected_with_retry_after) } else { String::new() }
    }
}

fn ms(v: Option<f64>) -> String {
    match v {
        Some(x) if x >= 100.0 => format!("{x:.0}"),
        Some(x) => format!("{x:.1}"),
        None => "–".into(),
    }
}

pub const TABLE_HEADER: &str = "| load | achieved q/s | 2xx q/s | p50 ms | p90 ms | p99 ms | p99.9 ms | max ms | 2xx | 429 | 4xx | 5xx | timeout | error | 429 p50 ms | 429 p99 ms | 429 max ms |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|";

pub fn table_row(r: &Report) -> String {
    let (l, j, c) = (&r.latency_ms, &r.rejected_latency_ms, &r.counts);
    format!(
        "| {} | {:.2} | {:.2} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
        r.load(),
        r.achieved_rate,
        r.goodput,
        ms(l.p50),
        ms(l.p90),
        ms(l.p99),
        ms(l.p999),
        ms(l.max),
        c.ok,
        c.rejected,
        c.client_error,
        c.server_error,
        c.timeout,
        c.error,
        ms(j.p50),
        ms(j.p99),
        ms(j.max)
    )
}

fn stages_line(r: &Report) -> String {
    if r.stages_ms.is_empty() {
        return String::new();
    }
    let parts: Vec<String> = r.stages_ms.iter().map(|(k, v)| format!("{k} {v:.1}")).collect();
    format!("\nLocalizer stages, mean ms over the 2xx answers: {}.\n", parts.join(", "))
}

/// Markdown for one run.
pub fn markdown(r: &Report) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "## sensloc-loadtest: {} → {} ({:.1} s)\n", r.load(), r.target, r.duration_s);
    let _ = writeln!(s, "{TABLE_HEADER}\n{}", table_row(r));
    s.push_str(&stages_line(r));
    let _ = writeln!(
        s,
        "\nLatency from the scheduled send time (coordinated-omission free); timeout includes {} never sent (generator at its outstanding bound) and {} cancelled; generator max send lag {:.1} ms.{}",
        r.counts.not_sent,
        r.counts.cancelled,
        r.max_send_lag_ms,
        if r.interrupted { " Interrupted by Ctrl-C." } else { "" }
    );
    s
}

/// A ramp: one open-loop step per rate until the SLO or the error budget breaks.
#[derive(Debug, Clone, Serialize)]
pub struct RampReport {
    pub slo_ms: f64,
    pub max_error_rate: f64,
    /// The highest offered rate whose p99 ≤ SLO and error rate ≤ budget; null if none passed.
    pub capacity_rate: Option<f64>,
    pub stop_reason: String,
    /// The capacity step's figures (the first step's if none passed), at the top level so the
    /// stable keys mean the same as for a single run.
    #[serde(flatten)]
    pub at_capacity: Report,
    pub steps: Vec<Report>,
}

pub fn ramp_markdown(r: &RampReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "## sensloc-loadtest ramp → {} (SLO p99 ≤ {} ms, errors ≤ {:.1} %)\n",
        r.at_capacity.target,
        r.slo_ms,
        r.max_error_rate * 100.0
    );
    let _ = writeln!(s, "{TABLE_HEADER}");
    for step in &r.steps {
        let _ = writeln!(s, "{}", table_row(step));
    }
    let _ = writeln!(
        s,
        "\n**Capacity: {}** ({}).",
        r.capacity_rate.map_or_else(|| "none of the steps met the SLO".into(), |c| format!("{c:.1} q/s at p99 ≤ {} ms", r.slo_ms)),
        r.stop_reason
    );
    s.push_str(&stages_line(&r.at_capacity));
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::client::{Outcome, StatusClass};
    use std::time::Duration;

    #[test]
    fn json_keys_are_stable() {
        let mut rec = Recorder::default();
        rec.record(&Outcome::of(StatusClass::Ok), Duration::from_millis(80));
        rec.record(&Outcome::of(StatusClass::Rejected), Duration::from_millis(2));
        let r = Report::from_recorder("open", "http://127.0.0.1:1/v1/localize", Some(2.0), None, &rec, 1.0, 0.5, false);
        let v = serde_json::to_value(&r).unwrap();
        assert_eq!(v["achieved_rate"], 2.0);
        for k in ["p50", "p90", "p99", "p999", "max"] {
            assert!(v["latency_ms"][k].is_number(), "latency_ms.{k}: {v}");
        }
        for k in ["2xx", "429", "4xx", "5xx", "timeout"] {
            assert!(v["counts"][k].is_number(), "counts.{k}: {v}");
        }
        assert_eq!(v["counts"]["429"], 1);
        assert_eq!(v["rejected_within_10ms"], 1.0);
        assert_eq!(v["goodput"], 1.0);
        let ramp = RampReport {
            slo_ms: 400.0,
            max_error_rate: 0.01,
            capacity_rate: Some(2.0),
            stop_reason: "x".into(),
            at_capacity: r.clone(),
            steps: vec![r],
        };
        let v = serde_json::to_value(&ramp).unwrap();
        assert_eq!(v["capacity_rate"], 2.0);
        assert!(v["latency_ms"]["p99"].is_number() && v["counts"]["2xx"] == 1, "{v}");
    }

    #[test]
    fn markdown_has_one_row_per_run() {
        let rec = Recorder::default();
        let r = Report::from_recorder("closed", "grpc://127.0.0.1:1", None, Some(4), &rec, 0.0, 0.0, true);
        let md = markdown(&r);
        assert!(md.contains("closed ×4") && md.contains("Interrupted"), "{md}");
        assert_eq!(md.lines().filter(|l| l.starts_with("| closed")).count(), 1);
        assert!(r.summary_line().starts_with("[interrupted]"));
    }
}
