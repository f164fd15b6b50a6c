//! The three load shapes. Open loop: each request is spawned at its due time and its latency
//! runs from that time, whatever earlier responses did; at most `max_outstanding` wait at once
//! (so memory stays bounded) and a request due while the bound is reached is not sent and
//! counts as a timeout. Closed loop: `concurrency` workers, each sending its next request when
//! the previous one answered. Ramp: open-loop steps of rising rate until the SLO breaks.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{watch, Semaphore};
use tokio::task::JoinSet;
use tokio::time::Instant;

use crate::client::{Outcome, Sender, StatusClass};
use crate::report::{RampReport, Report};
use crate::schedule::{ramp_rates, Schedule};
use crate::stats::Recorder;

#[derive(Debug, Clone)]
pub struct RunOptions {
    /// A request not answered this long after its due time is a timeout.
    pub timeout: Duration,
    /// Open loop: requests waiting at once.
    pub max_outstanding: usize,
    /// Hard cap on requests per run.
    pub max_requests: u64,
    /// After an interrupt, how long outstanding requests may still answer.
    pub grace: Duration,
    /// Closed loop: after a 429 that says when to retry, a worker waits that long before its
    /// next request, as a well-behaved client does (else it retries at once).
    pub honor_retry_after: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            timeout: Duration::from_secs(10),
            max_outstanding: 256,
            max_requests: 100_000,
            grace: Duration::from_secs(1),
            honor_retry_after: true,
        }
    }
}

/// The ramp's steps and stopping rule.
#[derive(Debug, Clone)]
pub struct RampConfig {
    pub start: f64,
    pub step: f64,
    pub max_rate: f64,
    pub step_duration: Duration,
    pub slo_ms: f64,
    /// Stop when the share of non-2xx requests exceeds this.
    pub max_error_rate: f64,
    pub max_steps: usize,
    /// Repeat a failing step once before stopping.
    pub confirm_failures: bool,
}

/// Why a step fails the SLO, if it does.
pub fn step_verdict(r: &Report, slo_ms: f64, max_error_rate: f64) -> Option<String> {
    if r.error_rate > max_error_rate {
        return Some(format!("errors {:.1} % > {:.1} % at {:.1} q/s", r.error_rate * 100.0, max_error_rate * 100.0, r.offered_rate.unwrap_or(0.0)));
    }
    match r.latency_ms.p99 {
        None => Some("no 2xx answers".into()),
        Some(p) if p > slo_ms => Some(format!("p99 {p:.0} ms > {slo_ms} ms at {:.1} q/s", r.offered_rate.unwrap_or(0.0))),
        _ => None,
    }
}

/// A load generator over one sender.
pub struct Generator {
    sender: Arc<dyn Sender>,
    target: String,
}

fn stopped(stop: &watch::Receiver<bool>) -> bool {
    *stop.borrow()
}

/// Completes when a stop is requested; never if the sender is gone without one.
async fn until_stop(mut stop: watch::Receiver<bool>) {
    if stop.wait_for(|s| *s).await.is_err() {
        std::future::pending::<()>().await;
    }
}

/// After an interrupt: gives the outstanding requests `grace`, then records the rest as cancelled.
async fn drain(tasks: &mut JoinSet<()>, rec: &Arc<Mutex<Recorder>>, grace: Duration) {
    let _ = tokio::time::timeout(grace, async { while tasks.join_next().await.is_some() {} }).await;
    let left = tasks.len();
    tasks.abort_all();
    let mut r = rec.lock().unwrap_or_else(|p| p.into_inner());
    for _ in 0..left {
        r.record(&Outcome::of(StatusClass::Cancelled), Duration::ZERO);
    }
}

/// Waits for every spawned request unless interrupted (before or during the wait); returns
/// whether the run was interrupted.
async fn finish(tasks: &mut JoinSet<()>, rec: &Arc<Mutex<Recorder>>, interrupted: bool, stop: &watch::Receiver<bool>, grace: Duration) -> bool {
    let mut interrupted = interrupted;
    if !interrupted {
        let all_done = tokio::select! {
            _ = async { while tasks.join_next().await.is_some() {} } => true,
            _ = until_stop(stop.clone()) => false,
        };
        interrupted = !all_done;
    }
    if interrupted {
        drain(tasks, rec, grace).await;
    }
    interrupted
}

/// Sends one request with the timeout counted from `due`, records it, and returns its
/// retry advice if it was rejected with one.
async fn one(sender: &dyn Sender, i: u64, due: Instant, timeout: Duration, rec: &Mutex<Recorder>) -> Option<Duration> {
    let outcome = match tokio::time::timeout_at(due + timeout, sender.send(i)).await {
        Ok(o) => o,
        Err(_) => Outcome::of(StatusClass::Timeout),
    };
    let latency = Instant::now().saturating_duration_since(due);
    rec.lock().unwrap_or_else(|p| p.into_inner()).record(&outcome, latency);
    outcome.retry_after
}

impl Generator {
    pub fn new(sender: Arc<dyn Sender>, target: impl Into<String>) -> Self {
        Self { sender, target: target.into() }
    }

    /// Open loop at `rate` for `duration`.
    pub async fn open(&self, rate: f64, duration: Duration, opts: &RunOptions, stop: &watch::Receiver<bool>) -> anyhow::Result<Report> {
        Ok(self.open_recorded(rate, duration, opts, stop).await?.0)
    }

    /// `open`, also returning the raw histograms.
    pub async fn open_recorded(&self, rate: f64, duration: Duration, opts: &RunOptions, stop: &watch::Receiver<bool>) -> anyhow::Result<(Report, Recorder)> {
        // A short lead so that the first due time is not already past when the loop starts.
        let sched = Schedule::new(Instant::now() + Duration::from_millis(5), rate)?;
        let n = sched.count_within(duration).min(opts.max_requests);
        let rec = Arc::new(Mutex::new(Recorder::default()));
        let outstanding = Arc::new(Semaphore::new(opts.max_outstanding.max(1)));
        let mut tasks = JoinSet::new();
        let mut max_lag = Duration::ZERO;
        let mut interrupted = stopped(stop);
        for i in 0..n {
            if interrupted {
                break;
            }
            let due = sched.at(i);
            tokio::select! {
                _ = tokio::time::sleep_until(due) => {}
                _ = until_stop(stop.clone()) => { interrupted = true; break; }
            }
            max_lag = max_lag.max(Instant::now().saturating_duration_since(due));
            while tasks.try_join_next().is_some() {}
            match outstanding.clone().try_acquire_owned() {
                Ok(permit) => {
                    let (sender, rec, timeout) = (self.sender.clone(), rec.clone(), opts.timeout);
                    tasks.spawn(async move {
                        let _permit = permit;
                        one(sender.as_ref(), i, due, timeout, &rec).await;
                    });
                }
                Err(_) => rec.lock().unwrap_or_else(|p| p.into_inner()).record(&Outcome::of(StatusClass::NotSent), Duration::ZERO),
            }
        }
        let interrupted_drain = finish(&mut tasks, &rec, interrupted, stop, opts.grace).await;
        let elapsed = Instant::now().saturating_duration_since(sched.start()).as_secs_f64();
        let rec = rec.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let report = Report::from_recorder("open", &self.target, Some(rate), None, &rec, elapsed, max_lag.as_secs_f64() * 1e3, interrupted_drain);
        Ok((report, rec))
    }

    /// Closed loop: `concurrency` workers for `duration` (or `max_requests` in all).
    pub async fn closed(&self, concurrency: usize, duration: Duration, opts: &RunOptions, stop: &watch::Receiver<bool>) -> anyhow::Result<Report> {
        anyhow::ensure!(concurrency >= 1, "concurrency must be at least 1");
        let start = Instant::now();
        let end = start + duration;
        let rec = Arc::new(Mutex::new(Recorder::default()));
        let next = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let mut tasks = JoinSet::new();
        for _ in 0..concurrency {
            let (sender, rec, next, mut stop, timeout, max) = (self.sender.clone(), rec.clone(), next.clone(), stop.clone(), opts.timeout, opts.max_requests);
            let honor = opts.honor_retry_after;
            tasks.spawn(async move {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= max || Instant::now() >= end || stopped(&stop) {
                        return;
                    }
                    match one(sender.as_ref(), i, Instant::now(), timeout, &rec).await {
                        Some(wait) if honor => {
                            let until = (Instant::now() + wait).min(end);
                            tokio::select! {
                                _ = tokio::time::sleep_until(until) => {}
                                _ = stop.wait_for(|s| *s) => return,
                            }
                        }
                        _ => {}
                    }
                }
            });
        }
        let interrupted = finish(&mut tasks, &rec, false, stop, opts.grace).await;
        let elapsed = start.elapsed().as_secs_f64();
        let rec = rec.lock().unwrap_or_else(|p| p.into_inner());
        Ok(Report::from_recorder("closed", &self.target, None, Some(concurrency), &rec, elapsed, 0.0, interrupted))
    }

    /// Open-loop steps of rising rate until p99 > SLO or errors > budget; the capacity is the
    /// last step that passed.
    pub async fn ramp(&self, cfg: &RampConfig, opts: &RunOptions, stop: &watch::Receiver<bool>, mut on_step: impl FnMut(&Report)) -> anyhow::Result<RampReport> {
        let rates = ramp_rates(cfg.start, cfg.step, cfg.max_rate, cfg.max_steps);
        anyhow::ensure!(!rates.is_empty(), "the ramp has no steps (start {}, step {}, max {})", cfg.start, cfg.step, cfg.max_rate);
        let mut steps: Vec<Report> = Vec::new();
        let mut capacity: Option<usize> = None;
        let mut stop_reason = format!("every step up to {:.1} q/s passed", rates[rates.len() - 1]);
        'rates: for rate in rates {
            // A failing step is run once more: on a shared machine one scheduling spike is the
            // p99 of a short step; two failures in a row end the ramp.
            for attempt in 0..2 {
                let r = self.open(rate, cfg.step_duration, opts, stop).await?;
                on_step(&r);
                let verdict = step_verdict(&r, cfg.slo_ms, cfg.max_error_rate);
                let interrupted = r.interrupted;
                steps.push(r);
                if interrupted {
                    stop_reason = "interrupted".into();
                    break 'rates;
                }
                match verdict {
                    None => {
                        capacity = Some(steps.len() - 1);
                        continue 'rates;
                    }
                    Some(why) if attempt == 1 || !cfg.confirm_failures => {
                        stop_reason = why;
                        break 'rates;
                    }
                    Some(_) => {}
                }
            }
        }
        let at = steps[capacity.unwrap_or(0)].clone();
        Ok(RampReport {
            slo_ms: cfg.slo_ms,
            max_error_rate: cfg.max_error_rate,
            capacity_rate: capacity.and_then(|i| steps[i].offered_rate),
            stop_reason,
            at_capacity: at,
            steps,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use futures_util::future::BoxFuture;

    /// A server that answers every request after a fixed service time, `parallel` at a time
    /// (a queue in front of `parallel` workers), or 429 at once when `queue` are already waiting.
    struct Queueing {
        service: Duration,
        workers: Arc<Semaphore>,
        admitted: Arc<Semaphore>,
    }

    impl Queueing {
        fn new(service_ms: u64, parallel: usize, queue: usize) -> Arc<Self> {
            Arc::new(Self { service: Duration::from_millis(service_ms), workers: Arc::new(Semaphore::new(parallel)), admitted: Arc::new(Semaphore::new(queue)) })
        }
    }

    impl Sender for Queueing {
        fn send(&self, _i: u64) -> BoxFuture<'static, Outcome> {
            let (service, workers, admitted) = (self.service, self.workers.clone(), self.admitted.clone());
            Box::pin(async move {
                let Ok(_a) = admitted.try_acquire_owned() else { return Outcome::rejected(Some(Duration::from_millis(100))) };
                let _w = workers.acquire_owned().await.expect("open semaphore");
                tokio::time::sleep(service).await;
                Outcome::of(StatusClass::Ok)
            })
        }
    }

    fn no_stop() -> watch::Receiver<bool> {
        watch::channel(false).1
    }

    #[tokio::test(start_paused = true)]
    async fn open_loop_sends_on_time_while_responses_are_slow() {
        // 1 s service time, unlimited parallelism: a closed loop of one would send 2 requests in
        // 2 s; the timetable sends all 20 and each waits exactly its service time.
        let g = Generator::new(Queueing::new(1000, 1000, 1000), "fake");
        let r = g.open(10.0, Duration::from_secs(2), &RunOptions::default(), &no_stop()).await.unwrap();
        assert_eq!(r.counts.ok, 20);
        let p = r.latency_ms;
        assert!((p.p50.unwrap() - 1000.0).abs() < 2.0 && (p.max.unwrap() - 1000.0).abs() < 2.0, "{p:?}");
        assert!(r.max_send_lag_ms < 1.0, "{}", r.max_send_lag_ms);
    }

    #[tokio::test(start_paused = true)]
    async fn queueing_delay_counts_from_the_due_time() {
        // One worker, 100 ms per request, offered 20 q/s for 1 s (twice its capacity): request i
        // waits behind i earlier ones, so the last of 20 answers 20 × 100 ms after the first due
        // time, i.e. ~1.05 s after its own due time. A generator measuring from its (late)
        // actual send, or waiting for answers, would report ~100 ms.
        let g = Generator::new(Queueing::new(100, 1, 1000), "fake");
        let r = g.open(20.0, Duration::from_secs(1), &RunOptions::default(), &no_stop()).await.unwrap();
        assert_eq!(r.counts.ok, 20);
        let max = r.latency_ms.max.unwrap();
        assert!((max - 1050.0).abs() < 5.0, "max {max}");
        assert!(r.latency_ms.p50.unwrap() > 400.0, "{:?}", r.latency_ms);
        // The generator itself kept the timetable.
        assert!(r.max_send_lag_ms < 1.0);
    }

    #[tokio::test(start_paused = true)]
    async fn the_outstanding_bound_drops_and_counts_requests() {
        let g = Generator::new(Queueing::new(10_000, 1000, 1000), "fake");
        let opts = RunOptions { max_outstanding: 5, timeout: Duration::from_secs(30), ..Default::default() };
        let r = g.open(10.0, Duration::from_secs(2), &opts, &no_stop()).await.unwrap();
        assert_eq!((r.counts.ok, r.counts.not_sent, r.counts.timeout), (5, 15, 15));
        assert!((r.error_rate - 0.75).abs() < 1e-9);
    }

    #[tokio::test(start_paused = true)]
    async fn timeouts_are_counted_from_the_due_time() {
        let g = Generator::new(Queueing::new(500, 1, 1000), "fake");
        let opts = RunOptions { timeout: Duration::from_millis(1200), ..Default::default() };
        // Due every 250 ms, served every 500 ms: request i answers at 500 (i+1) ms, i.e.
        // 250 i + 500 ms after it was due; i ≥ 3 are past 1200 ms.
        let r = g.open(4.0, Duration::from_secs(2), &opts, &no_stop()).await.unwrap();
        assert_eq!(r.counts.ok + r.counts.timeout, 8);
        assert_eq!(r.counts.ok, 3, "{:?}", r.counts);
    }

    #[tokio::test(start_paused = true)]
    async fn rejections_are_timed_apart() {
        let g = Generator::new(Queueing::new(100, 1, 2), "fake");
        let r = g.open(40.0, Duration::from_secs(1), &RunOptions::default(), &no_stop()).await.unwrap();
        assert!(r.counts.rejected > 20 && r.counts.ok >= 9, "{:?}", r.counts);
        assert!(r.rejected_latency_ms.max.unwrap() < 1.0);
        assert!(r.latency_ms.max.unwrap() <= 201.0, "{:?}", r.latency_ms);
    }

    #[tokio::test(start_paused = true)]
    async fn closed_loop_waits_for_each_answer() {
        let g = Generator::new(Queueing::new(100, 1000, 1000), "fake");
        let r = g.closed(2, Duration::from_secs(1), &RunOptions::default(), &no_stop()).await.unwrap();
        assert_eq!(r.counts.ok, 20);
        assert!((r.achieved_rate - 20.0).abs() < 0.5, "{}", r.achieved_rate);
    }

    #[tokio::test(start_paused = true)]
    async fn a_closed_loop_waits_out_retry_after() {
        // One worker at 50 ms, one admitted at a time, 4 workers: the other 3 are refused and
        // each waits the advised 100 ms, so at most 3 refusals per 100 ms (a loop that ignored
        // the advice would never let the paused clock advance).
        let g = Generator::new(Queueing::new(50, 1, 1), "fake");
        let r = g.closed(4, Duration::from_secs(1), &RunOptions::default(), &no_stop()).await.unwrap();
        assert!(r.counts.ok >= 15, "{:?}", r.counts);
        assert!(r.counts.rejected > 0 && r.counts.rejected <= 33, "{:?}", r.counts);
        assert_eq!(r.counts.rejected_with_retry_after, r.counts.rejected);
    }

    #[tokio::test(start_paused = true)]
    async fn ramp_finds_the_capacity_of_a_queue() {
        // One worker at 100 ms: 10 q/s. With 2-second steps and SLO 400 ms, 2..8 q/s pass
        // (latency 100 ms) and 12 q/s builds a queue past the SLO.
        let g = Generator::new(Queueing::new(100, 1, 1000), "fake");
        let cfg = RampConfig { start: 2.0, step: 2.0, max_rate: 20.0, step_duration: Duration::from_secs(2), slo_ms: 400.0, max_error_rate: 0.01, max_steps: 50, confirm_failures: true };
        let r = g.ramp(&cfg, &RunOptions::default(), &no_stop(), |_| {}).await.unwrap();
        let cap = r.capacity_rate.unwrap();
        assert!((8.0..=10.0).contains(&cap), "capacity {cap}; {}", r.stop_reason);
        assert!(r.stop_reason.contains("p99"), "{}", r.stop_reason);
        assert_eq!(r.at_capacity.offered_rate, Some(cap));
        // 2, 4, 6, 8, 10 pass; 12 fails twice.
        let rates: Vec<f64> = r.steps.iter().filter_map(|s| s.offered_rate).collect();
        assert_eq!(rates, vec![2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 12.0]);
    }

    #[tokio::test(start_paused = true)]
    async fn an_interrupt_still_reports() {
        let (tx, rx) = watch::channel(false);
        let g = Generator::new(Queueing::new(5000, 1000, 1000), "fake");
        let h = tokio::spawn(async move { g.open(10.0, Duration::from_secs(60), &RunOptions::default(), &rx).await.unwrap() });
        tokio::time::sleep(Duration::from_millis(1000)).await;
        tx.send(true).unwrap();
        let r = h.await.unwrap();
        assert!(r.interrupted);
        assert_eq!(r.counts.cancelled, 10, "{:?}", r.counts);
        assert!(r.duration_s < 3.0);
    }
}
