//! The queue in front of LighterGlue, with the feature queue's discipline: a bounded number of
//! queries in flight (past it `Overloaded` at once, which the server turns into 429), FIFO, and
//! one inference thread that owns the session at the same lowered priority as XFeat's. A job is
//! one query against its k references; the export has a fixed batch of one pair, so the k pairs
//! run back to back on that thread.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{Receiver, Sender};

use super::model::{GlueMatch, KeypointSet, LighterGlue};
use crate::features::FeatureError;

/// One query against its references.
pub struct GlueJob {
    pub query: KeypointSet,
    pub references: Vec<KeypointSet>,
    pub min_score: f32,
}

/// Matches per reference (same order as the job's), with where the time went.
#[derive(Debug, Clone)]
pub struct GlueOutcome {
    pub matches: Vec<Vec<GlueMatch>>,
    pub queue_ms: f64,
    pub inference_ms: f64,
}

struct Request {
    job: GlueJob,
    enqueued: Instant,
    reply: Sender<Result<GlueOutcome, FeatureError>>,
    _permit: Permit,
}

/// Frees the admission slot when the request is done (answered or dropped).
struct Permit(Arc<AtomicUsize>);

impl Drop for Permit {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Handle to the queue; cheap to clone. The thread stops when the last handle is dropped.
#[derive(Clone)]
pub struct GlueQueue {
    tx: Sender<Request>,
    in_flight: Arc<AtomicUsize>,
    capacity: usize,
}

impl GlueQueue {
    /// Starts the inference thread; the model is loaded on it after its priority was lowered by
    /// `nice`, so ONNX Runtime's pool threads inherit that priority.
    pub fn start_loading(load: impl FnOnce() -> Result<LighterGlue, FeatureError> + Send + 'static, capacity: usize, nice: i32) -> Result<Self, FeatureError> {
        if capacity == 0 {
            return Err(FeatureError::Config("the LighterGlue queue's capacity must be at least 1".into()));
        }
        let (tx, rx) = crossbeam_channel::unbounded::<Request>();
        let (loaded_tx, loaded_rx) = crossbeam_channel::bounded::<Result<(), FeatureError>>(1);
        std::thread::Builder::new()
            .name("lighterglue".into())
            .spawn(move || {
                crate::features::queue::lower_thread_priority(nice);
                match load() {
                    Ok(model) => {
                        let _ = loaded_tx.send(Ok(()));
                        inference_loop(model, rx);
                    }
                    Err(e) => drop(loaded_tx.send(Err(e))),
                }
            })
            .map_err(|e| FeatureError::Config(format!("cannot start the LighterGlue thread: {e}")))?;
        loaded_rx.recv().map_err(|_| FeatureError::Config("the LighterGlue thread ended while loading the model".into()))??;
        Ok(Self { tx, in_flight: Arc::new(AtomicUsize::new(0)), capacity })
    }

    /// Admits the job or fails at once with `Overloaded`; then waits for its matches.
    pub fn run(&self, job: GlueJob) -> Result<GlueOutcome, FeatureError> {
        let admitted = self.in_flight.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < self.capacity).then_some(n + 1));
        if admitted.is_err() {
            return Err(FeatureError::Overloaded { capacity: self.capacity });
        }
        let permit = Permit(self.in_flight.clone());
        let (reply, answer) = crossbeam_channel::bounded(1);
        self.tx.send(Request { job, enqueued: Instant::now(), reply, _permit: permit }).map_err(|_| FeatureError::QueueClosed)?;
        answer.recv().map_err(|_| FeatureError::QueueClosed)?
    }

    pub fn in_flight(&self) -> usize {
        self.in_flight.load(Ordering::Acquire)
    }
}

fn inference_loop(mut model: LighterGlue, rx: Receiver<Request>) {
    for r in rx {
        let start = Instant::now();
        let queue_ms = start.saturating_duration_since(r.enqueued).as_secs_f64() * 1e3;
        let job = &r.job;
        let matches: Result<Vec<_>, _> = job.references.iter().map(|reference| model.match_pair(&job.query, reference, job.min_score)).collect();
        let outcome = matches.map(|matches| GlueOutcome { matches, queue_ms, inference_ms: start.elapsed().as_secs_f64() * 1e3 });
        // The caller may have gone; nothing else to do then.
        let _ = r.reply.send(outcome);
    }
}
