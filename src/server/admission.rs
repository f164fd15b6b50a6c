//! Admission by predicted wait: a bounded FIFO queue in front of `workers` localizations.
//!
//! A request that finds a worker free runs at once. Otherwise it may wait, but only while its
//! expected wait, `(queued + 1) × service time / workers` (Little's law, with the service time
//! an exponential average of measured runs), is under the bound, or under what is left of the
//! request's deadline if that is shorter. Past the bound, or past the hard cap on queued
//! requests that bounds memory, it is refused at once, with the predicted wait as its
//! `Retry-After`. So a client that sends its next frame while its last one is in flight waits
//! instead of getting a 429, and a flood is still refused within microseconds.
//!
//! The bound is a configured time, or by default `ADAPTIVE_QUANTA` service quanta
//! (`service time / workers`, the mean time between two completions): it then scales with the
//! machine. A fixed time cannot serve both ends: 250 ms lets the accepted p99 at 2× capacity
//! reach service + 250 ms, over twice the at-capacity p99 on a fast machine, and on one three
//! times slower it is about one quantum, so the closed loop of workers + 1 got 4 % 429s
//! (docs/capacity.md).

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Instant;

/// The service-time estimate before any localization has been measured.
pub const INITIAL_SERVICE: Duration = Duration::from_millis(200);
/// Weight of the newest run in the service-time average (about the last ten runs count).
const EWMA_WEIGHT: f64 = 0.1;
/// The default bound in service quanta: a request may wait for about two completions, so the
/// next one in line is admitted with a margin of 2 over its predicted wait, and an accepted
/// request at 2× capacity waits about two quanta on top of its own service.
pub const ADAPTIVE_QUANTA: f64 = 2.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdmissionConfig {
    /// Localizations running at once.
    pub workers: usize,
    /// Longest predicted wait a request is admitted with; None: `ADAPTIVE_QUANTA` service quanta.
    pub max_wait: Option<Duration>,
    /// Most requests waiting at once, whatever the prediction (their bodies are held in memory).
    pub max_queued: usize,
}

/// Why a request was not admitted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    /// The predicted wait was over the bound; retry after about `predicted`.
    Busy { predicted: Duration, bound: Duration, queued: usize },
    /// Admitted, but no worker came free before the deadline.
    Deadline,
}

pub struct Admission {
    cfg: AdmissionConfig,
    workers: Arc<Semaphore>,
    queued: AtomicUsize,
    service_us: AtomicU64,
}

/// A worker slot; the time it is held is measured into the service-time average.
pub struct Permit {
    admission: Arc<Admission>,
    started: Instant,
    _slot: OwnedSemaphorePermit,
}

impl Drop for Permit {
    fn drop(&mut self) {
        self.admission.observe(self.started.elapsed());
    }
}

/// Counts a waiting request out of the queue however its wait ends (a dropped future included).
struct Queued<'a>(&'a AtomicUsize);
impl Drop for Queued<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Admission {
    pub fn new(cfg: AdmissionConfig) -> Arc<Self> {
        Arc::new(Self {
            workers: Arc::new(Semaphore::new(cfg.workers.max(1))),
            queued: AtomicUsize::new(0),
            service_us: AtomicU64::new(INITIAL_SERVICE.as_micros() as u64),
            cfg,
        })
    }

    pub fn config(&self) -> &AdmissionConfig {
        &self.cfg
    }

    /// Requests waiting for a worker now.
    pub fn queued(&self) -> usize {
        self.queued.load(Ordering::Acquire)
    }

    /// The current estimate of one localization's wall time on a worker.
    pub fn service_time(&self) -> Duration {
        Duration::from_micros(self.service_us.load(Ordering::Relaxed))
    }

    /// Expected wait of a request that would be `position`-th in the queue (1 = next).
    pub fn predicted_wait(&self, position: usize) -> Duration {
        self.quantum().mul_f64(position as f64)
    }

    /// The mean time between two completions when every worker is busy.
    fn quantum(&self) -> Duration {
        self.service_time().div_f64(self.cfg.workers.max(1) as f64)
    }

    /// The longest predicted wait admitted now (before the request's own deadline).
    pub fn max_wait(&self) -> Duration {
        self.cfg.max_wait.unwrap_or_else(|| self.quantum().mul_f64(ADAPTIVE_QUANTA))
    }

    fn observe(&self, took: Duration) {
        let x = took.as_micros() as f64;
        // A lost update between two finishing runs only drops one sample.
        let old = self.service_us.load(Ordering::Relaxed) as f64;
        self.service_us.store((old + EWMA_WEIGHT * (x - old)).round().max(1.0) as u64, Ordering::Relaxed);
    }

    /// A worker now, or none: for work that must not queue (deep health checks).
    pub fn try_now(self: &Arc<Self>) -> Option<Permit> {
        let slot = self.workers.clone().try_acquire_owned().ok()?;
        Some(Permit { admission: self.clone(), started: Instant::now(), _slot: slot })
    }

    /// A worker at once, or after a wait predicted under the bound, or a refusal (at once when
    /// the prediction is over it; at the deadline if the wait ran longer than predicted).
    pub async fn admit(self: &Arc<Self>, deadline: Instant) -> Result<Permit, Refusal> {
        if let Some(p) = self.try_now() {
            return Ok(p);
        }
        let position = self.queued.fetch_add(1, Ordering::AcqRel) + 1;
        let queued = Queued(&self.queued);
        let predicted = self.predicted_wait(position);
        let bound = self.max_wait().min(deadline.saturating_duration_since(Instant::now()));
        if predicted > bound || position > self.cfg.max_queued {
            return Err(Refusal::Busy { predicted, bound, queued: position - 1 });
        }
        let slot = match tokio::time::timeout_at(deadline, self.workers.clone().acquire_owned()).await {
            Ok(Ok(slot)) => slot,
            // The semaphore is never closed; treat it like a missed deadline all the same.
            Ok(Err(_)) | Err(_) => return Err(Refusal::Deadline),
        };
        drop(queued);
        Ok(Permit { admission: self.clone(), started: Instant::now(), _slot: slot })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn admission(workers: usize, max_wait_ms: u64, max_queued: usize) -> Arc<Admission> {
        Admission::new(AdmissionConfig { workers, max_wait: Some(Duration::from_millis(max_wait_ms)), max_queued })
    }

    #[tokio::test(start_paused = true)]
    async fn the_default_bound_is_two_service_quanta_whatever_the_speed() {
        for service_ms in [50u64, 200, 1000] {
            let a = Admission::new(AdmissionConfig { workers: 2, max_wait: None, max_queued: 64 });
            a.service_us.store(service_ms * 1000, Ordering::Relaxed);
            let running: Vec<Permit> = vec![a.admit(far()).await.unwrap(), a.admit(far()).await.unwrap()];
            // Positions 1 and 2 (one and two quanta) are admitted, position 3 is not.
            let waiting: Vec<_> = (0..2)
                .map(|_| {
                    let a = a.clone();
                    tokio::spawn(async move { a.admit(far()).await.map(|_| ()) })
                })
                .collect();
            tokio::task::yield_now().await;
            assert_eq!(a.queued(), 2, "service {service_ms} ms");
            assert!(matches!(a.admit(far()).await, Err(Refusal::Busy { .. })), "service {service_ms} ms");
            drop(running);
            for w in waiting {
                w.await.unwrap().unwrap();
            }
        }
    }

    fn far() -> Instant {
        Instant::now() + Duration::from_secs(60)
    }

    #[tokio::test(start_paused = true)]
    async fn free_workers_admit_at_once_then_the_queue_fills_to_the_predicted_bound() {
        // 2 workers, 200 ms service: each queued request adds 100 ms of expected wait.
        let a = admission(2, 250, 64);
        let running: Vec<Permit> = vec![a.admit(far()).await.unwrap(), a.admit(far()).await.unwrap()];
        let (a1, a2) = (a.clone(), a.clone());
        let w1 = tokio::spawn(async move { a1.admit(far()).await.map(|_| ()) });
        let w2 = tokio::spawn(async move { a2.admit(far()).await.map(|_| ()) });
        tokio::task::yield_now().await;
        assert_eq!(a.queued(), 2);
        // Third in the queue: 300 ms predicted > 250 ms.
        match a.admit(far()).await {
            Err(Refusal::Busy { predicted, queued, .. }) => {
                assert_eq!(predicted, Duration::from_millis(300));
                assert_eq!(queued, 2);
            }
            other => panic!("expected a refusal, got {:?}", other.map(|_| ())),
        }
        drop(running);
        w1.await.unwrap().unwrap();
        w2.await.unwrap().unwrap();
        assert_eq!(a.queued(), 0);
    }

    #[tokio::test(start_paused = true)]
    async fn a_short_deadline_lowers_the_bound_and_a_long_wait_ends_at_the_deadline() {
        let a = admission(1, 250, 64);
        let _running = a.admit(far()).await.unwrap();
        // 200 ms predicted, but only 100 ms left.
        let soon = Instant::now() + Duration::from_millis(100);
        assert!(matches!(a.admit(soon).await, Err(Refusal::Busy { .. })));
        // 200 ms predicted with 220 ms left: admitted to the queue, but the worker never frees.
        let t = Instant::now();
        let r = a.admit(Instant::now() + Duration::from_millis(220)).await;
        assert!(matches!(r, Err(Refusal::Deadline)));
        assert_eq!(t.elapsed(), Duration::from_millis(220));
        assert_eq!(a.queued(), 0, "a timed-out wait leaves the queue");
    }

    #[tokio::test(start_paused = true)]
    async fn the_hard_cap_refuses_however_fast_the_service() {
        let a = admission(1, 250, 1);
        a.service_us.store(1, Ordering::Relaxed);
        let _running = a.admit(far()).await.unwrap();
        let a1 = a.clone();
        let _w = tokio::spawn(async move { a1.admit(far()).await.map(|_| ()) });
        tokio::task::yield_now().await;
        assert!(matches!(a.admit(far()).await, Err(Refusal::Busy { queued: 1, .. })));
    }

    #[tokio::test(start_paused = true)]
    async fn service_time_follows_measured_runs() {
        let a = admission(1, 250, 64);
        for _ in 0..60 {
            let p = a.admit(far()).await.unwrap();
            tokio::time::advance(Duration::from_millis(50)).await;
            drop(p);
        }
        let s = a.service_time().as_secs_f64() * 1e3;
        assert!((s - 50.0).abs() < 1.0, "service time {s} ms after 60 runs of 50 ms");
        assert_eq!(a.predicted_wait(2), Duration::from_micros(2 * a.service_us.load(Ordering::Relaxed)));
    }

    #[tokio::test(start_paused = true)]
    async fn waiters_are_served_first_in_first_out() {
        let a = admission(1, 10_000, 64);
        let running = a.admit(far()).await.unwrap();
        let order = Arc::new(std::sync::Mutex::new(Vec::new()));
        let mut tasks = Vec::new();
        for i in 0..5 {
            let (a, order) = (a.clone(), order.clone());
            tasks.push(tokio::spawn(async move {
                let p = a.admit(far()).await.unwrap();
                order.lock().unwrap().push(i);
                tokio::time::sleep(Duration::from_millis(10)).await;
                drop(p);
            }));
            tokio::task::yield_now().await;
        }
        drop(running);
        for t in tasks {
            t.await.unwrap();
        }
        assert_eq!(*order.lock().unwrap(), vec![0, 1, 2, 3, 4]);
    }
}
