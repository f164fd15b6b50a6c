//! Flags, their hard caps, and turning them into a run.

use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, ValueEnum};

use crate::client::Target;
use crate::run::{RampConfig, RunOptions};

/// Hard caps: the generator refuses anything larger, so a typo cannot flood a server.
pub const MAX_RATE: f64 = 5_000.0;
pub const MAX_DURATION_S: f64 = 3_600.0;
pub const MAX_REQUESTS: u64 = 1_000_000;
pub const MAX_CONCURRENCY: usize = 1_024;
pub const MAX_OUTSTANDING: usize = 4_096;
pub const MAX_RAMP_STEPS: usize = 50;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    /// Fixed timetable at --rate; latency from each request's scheduled time.
    Open,
    /// --concurrency workers, each waiting for its answer before sending again.
    Closed,
}

/// Load generator for `sensloc serve` (coordinated-omission free in open-loop mode).
#[derive(Debug, Clone, Parser)]
#[command(name = "sensloc-loadtest", version)]
pub struct Args {
    /// http://HOST:PORT[/path] (multipart POST, default path /v1/localize; e.g. /v1/maps/lund/localize) or grpc://HOST:PORT (Localize).
    #[arg(long)]
    pub target: Option<String>,
    /// queries.jsonl (images + request metadata), e.g. maps/lund/queries/queries.jsonl.
    #[arg(long)]
    pub queries: PathBuf,
    /// Use only the first N queries (N = 1 sends one body, like oha).
    #[arg(long)]
    pub limit_queries: Option<usize>,
    #[arg(long, value_enum, default_value_t = Mode::Open)]
    pub mode: Mode,
    /// Open loop: requests per second.
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// Duration of a run (per step with --ramp): seconds (`20`, `2.5`) or a humantime span
    /// (`20s`, `1m`, `1m30s`, `500ms`), as oha, wrk and hey take it.
    #[arg(long, default_value = "10", value_parser = parse_seconds)]
    pub duration: f64,
    /// Closed loop: requests outstanding.
    #[arg(long, default_value_t = 4)]
    pub concurrency: usize,
    /// Closed loop: retry a 429 at once instead of waiting the Retry-After it advises.
    #[arg(long)]
    pub ignore_retry_after: bool,
    /// Step the open-loop rate from --ramp-start by --ramp-step until p99 > --slo-ms or errors > --max-error-pct (a failing step is repeated once).
    #[arg(long)]
    pub ramp: bool,
    #[arg(long, default_value_t = 2.0)]
    pub ramp_start: f64,
    #[arg(long, default_value_t = 2.0)]
    pub ramp_step: f64,
    #[arg(long, default_value_t = 100.0)]
    pub ramp_max: f64,
    #[arg(long, default_value_t = 400.0)]
    pub slo_ms: f64,
    #[arg(long, default_value_t = 1.0)]
    pub max_error_pct: f64,
    /// Per-request timeout, counted from the scheduled send time (ms).
    #[arg(long, default_value_t = 10_000)]
    pub timeout_ms: u64,
    /// Open loop: requests waiting at once; one due past it is not sent and counts as a timeout.
    #[arg(long, default_value_t = 256)]
    pub max_outstanding: usize,
    /// Requests per run at most.
    #[arg(long, default_value_t = 100_000)]
    pub max_requests: u64,
    /// Allow a target that is not loopback.
    #[arg(long)]
    pub allow_remote: bool,
    /// Also write the figures as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the multipart body of the first query to FILE (for other tools, e.g. oha -D FILE), print its content type, and exit.
    #[arg(long)]
    pub write_body: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ArgError {
    #[error("--{name} {value} is not allowed (allowed: {allowed})")]
    OutOfRange { name: &'static str, value: String, allowed: String },
    #[error("--target is required (http://HOST:PORT or grpc://HOST:PORT)")]
    NoTarget,
}

/// Bare seconds, or a humantime duration.
fn parse_seconds(s: &str) -> Result<f64, String> {
    let s = s.trim();
    if let Ok(v) = s.parse::<f64>() {
        return Ok(v);
    }
    humantime::parse_duration(s)
        .map(|d| d.as_secs_f64())
        .map_err(|e| format!("{s:?} is not a duration ({e}); allowed: seconds (20, 2.5) or a span such as 20s, 1m, 1m30s, 500ms"))
}

fn range(name: &'static str, v: f64, lo_exclusive: f64, hi: f64) -> Result<f64, ArgError> {
    if v.is_finite() && v > lo_exclusive && v <= hi {
        Ok(v)
    } else {
        Err(ArgError::OutOfRange { name, value: v.to_string(), allowed: format!("({lo_exclusive}, {hi}]") })
    }
}

fn count<T: PartialOrd + std::fmt::Display + From<u8> + Copy>(name: &'static str, v: T, hi: T) -> Result<T, ArgError> {
    if v >= T::from(1) && v <= hi {
        Ok(v)
    } else {
        Err(ArgError::OutOfRange { name, value: v.to_string(), allowed: format!("[1, {hi}]") })
    }
}

/// A checked run plan.
#[derive(Debug, Clone)]
pub struct Plan {
    pub target: Target,
    pub options: RunOptions,
    pub duration: Duration,
    pub ramp: Option<RampConfig>,
}

impl Args {
    pub fn plan(&self) -> anyhow::Result<Plan> {
        let target = Target::parse(self.target.as_deref().ok_or(ArgError::NoTarget)?)?;
        target.check_loopback(self.allow_remote)?;
        range("rate", self.rate, 0.0, MAX_RATE)?;
        let duration = range("duration", self.duration, 0.0, MAX_DURATION_S)?;
        count("concurrency", self.concurrency, MAX_CONCURRENCY)?;
        count("max-outstanding", self.max_outstanding, MAX_OUTSTANDING)?;
        count("max-requests", self.max_requests, MAX_REQUESTS)?;
        range("timeout-ms", self.timeout_ms as f64, 0.0, MAX_DURATION_S * 1e3)?;
        let ramp = if self.ramp {
            let max_rate = range("ramp-max", self.ramp_max, 0.0, MAX_RATE)?;
            let cfg = RampConfig {
                start: range("ramp-start", self.ramp_start, 0.0, MAX_RATE)?,
                step: range("ramp-step", self.ramp_step, 0.0, MAX_RATE)?,
                max_rate,
                step_duration: Duration::from_secs_f64(duration),
                slo_ms: range("slo-ms", self.slo_ms, 0.0, MAX_DURATION_S * 1e3)?,
                max_error_rate: range("max-error-pct", self.max_error_pct, -f64::MIN_POSITIVE, 100.0)? / 100.0,
                max_steps: MAX_RAMP_STEPS,
                confirm_failures: true,
            };
            let steps = crate::schedule::ramp_rates(cfg.start, cfg.step, cfg.max_rate, MAX_RAMP_STEPS).len();
            if steps as f64 * duration > MAX_DURATION_S {
                return Err(ArgError::OutOfRange {
                    name: "duration",
                    value: format!("{duration} s × {steps} ramp steps"),
                    allowed: format!("at most {MAX_DURATION_S} s in all"),
                }
                .into());
            }
            Some(cfg)
        } else {
            None
        };
        Ok(Plan {
            target,
            options: RunOptions {
                timeout: Duration::from_millis(self.timeout_ms),
                max_outstanding: self.max_outstanding,
                max_requests: self.max_requests,
                grace: Duration::from_secs(1),
                honor_retry_after: !self.ignore_retry_after,
            },
            duration: Duration::from_secs_f64(duration),
            ramp,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(extra: &[&str]) -> Args {
        let mut v = vec!["sensloc-loadtest", "--queries", "q.jsonl", "--target", "http://127.0.0.1:8080"];
        v.extend_from_slice(extra);
        Args::try_parse_from(v).unwrap()
    }

    #[test]
    fn duration_takes_seconds_and_humantime() {
        for (given, secs) in [("20", 20.0), ("2.5", 2.5), ("20s", 20.0), ("1m", 60.0), ("1m30s", 90.0), ("500ms", 0.5)] {
            assert_eq!(args(&["--duration", given]).duration, secs, "{given}");
        }
        let mut v = vec!["sensloc-loadtest", "--queries", "q", "--target", "http://127.0.0.1:1", "--duration", "soon"];
        let e = Args::try_parse_from(v.drain(..)).err().unwrap().to_string();
        assert!(e.contains("allowed: seconds"), "{e}");
    }

    #[test]
    fn caps_are_enforced() {
        assert!(args(&[]).plan().is_ok());
        for bad in [&["--rate", "0"][..], &["--rate", "1e9"], &["--duration", "7200"], &["--concurrency", "0"], &["--max-requests", "2000000"]] {
            let e = args(bad).plan().unwrap_err();
            assert!(e.to_string().contains(&bad[0][2..]), "{bad:?}: {e}");
        }
        // 50 steps of 100 s exceed the hour.
        let e = args(&["--ramp", "--ramp-step", "0.1", "--duration", "100"]).plan().unwrap_err();
        assert!(e.to_string().contains("ramp steps"), "{e}");
    }

    #[test]
    fn remote_targets_need_allow_remote() {
        let mut a = args(&[]);
        a.target = Some("http://192.0.2.1:80".into());
        assert!(a.plan().unwrap_err().to_string().contains("--allow-remote"));
        a.allow_remote = true;
        assert!(a.plan().is_ok());
    }
}
