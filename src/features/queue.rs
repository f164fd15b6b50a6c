//! The batching queue in front of XFeat, after text-embeddings-inference's `core/src/queue.rs`:
//! an admission semaphore (a bounded number of requests in flight; past it callers get
//! `Overloaded` at once), a batcher thread that groups requests by input size into batches of
//! up to `max_batch`, waiting at most `max_wait` after the oldest request arrived, and a
//! dedicated inference thread that owns the session, fed through a one-slot (rendezvous)
//! pipeline so the next batch forms while the current one runs. Requests whose caller has gone
//! (ticket dropped) are skipped; order is FIFO within a size group.
use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::task::{Context, Poll, Waker};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};

use super::dense::DenseFeatures;
use super::error::FeatureError;
use super::preprocess::NetInput;
use super::xfeat::XFeat;

#[derive(Clone, Debug)]
pub struct QueueConfig {
    /// Largest batch per session run.
    pub max_batch: usize,
    /// Longest a request waits for batch-mates after it arrived.
    pub max_wait: Duration,
    /// Requests admitted at once (queued + running); more get `Overloaded`.
    pub capacity: usize,
}

impl Default for QueueConfig {
    fn default() -> Self {
        QueueConfig { max_batch: 8, max_wait: Duration::from_millis(2), capacity: 64 }
    }
}

/// One session run, reported to the observer.
#[derive(Clone, Debug)]
pub struct BatchInfo {
    pub request_ids: Vec<u64>,
    pub width: u32,
    pub height: u32,
    pub inference_ms: f64,
}

/// Metric hooks (called on the queue's threads and in `submit`; keep them cheap).
pub trait QueueObserver: Send + Sync {
    /// Requests in flight (queued + running) after a change.
    fn queue_depth(&self, _depth: usize) {}
    /// After each session run.
    fn batch(&self, _info: &BatchInfo) {}
    /// A request was dropped because its caller went away.
    fn cancelled(&self, _request_id: u64) {}
}

struct NoObserver;
impl QueueObserver for NoObserver {}

/// The result of one request.
#[derive(Clone, Debug)]
pub struct Extracted {
    pub features: DenseFeatures,
    /// From submission to the start of its session run.
    pub queue_ms: f64,
    /// The session run (whole batch) + output decoding.
    pub inference_ms: f64,
    pub batch_size: usize,
    pub request_id: u64,
}

type Outcome = Result<Extracted, FeatureError>;

#[derive(Default)]
struct SlotState {
    outcome: Option<Outcome>,
    answered: bool,
    waker: Option<Waker>,
}

/// Where the inference thread leaves one request's outcome.
#[derive(Default)]
struct Slot {
    state: Mutex<SlotState>,
    ready: Condvar,
    cancelled: AtomicBool,
}

impl Slot {
    fn fulfil(&self, o: Outcome) {
        let waker = {
            let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
            if s.answered {
                return;
            }
            s.answered = true;
            s.outcome = Some(o);
            s.waker.take()
        };
        self.ready.notify_all();
        if let Some(w) = waker {
            w.wake();
        }
    }
}

/// A pending request. Wait on it (`wait`, `wait_timeout`) or `.await` it; dropping it cancels
/// the request if it has not run yet.
pub struct Ticket {
    id: u64,
    slot: Arc<Slot>,
    finished: bool,
}

impl Ticket {
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Blocks until the result is ready.
    pub fn wait(mut self) -> Outcome {
        let mut s = self.slot.state.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some(o) = s.outcome.take() {
                self.finished = true;
                return o;
            }
            s = self.slot.ready.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Blocks up to `timeout`; `None` if not ready (the ticket stays valid).
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<Outcome> {
        let deadline = Instant::now() + timeout;
        let mut s = self.slot.state.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some(o) = s.outcome.take() {
                self.finished = true;
                return Some(o);
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            s = self.slot.ready.wait_timeout(s, deadline - now).unwrap_or_else(|p| p.into_inner()).0;
        }
    }
}

impl Future for Ticket {
    type Output = Outcome;
    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Outcome> {
        let slot = self.slot.clone();
        let mut s = slot.state.lock().unwrap_or_else(|p| p.into_inner());
        match s.outcome.take() {
            Some(o) => {
                drop(s);
                self.finished = true;
                Poll::Ready(o)
            }
            None => {
                s.waker = Some(cx.waker().clone());
                Poll::Pending
            }
        }
    }
}

impl Drop for Ticket {
    fn drop(&mut self) {
        if !self.finished {
            self.slot.cancelled.store(true, Ordering::Release);
        }
    }
}

/// One admission permit; released (and the depth reported) when the request is done.
struct Permit {
    in_flight: Arc<AtomicUsize>,
    observer: Arc<dyn QueueObserver>,
}

impl Drop for Permit {
    fn drop(&mut self) {
        let n = self.in_flight.fetch_sub(1, Ordering::AcqRel) - 1;
        self.observer.queue_depth(n);
    }
}

struct Request {
    id: u64,
    input: NetInput,
    enqueued: Instant,
    slot: Arc<Slot>,
    _permit: Permit,
}

impl Request {
    fn size(&self) -> (u32, u32) {
        (self.input.width, self.input.height)
    }
    fn cancelled(&self) -> bool {
        self.slot.cancelled.load(Ordering::Acquire)
    }
}

impl Drop for Request {
    /// A request never leaves its caller hanging: unanswered at drop means the queue stopped.
    fn drop(&mut self) {
        self.slot.fulfil(Err(FeatureError::QueueClosed));
    }
}

struct Shared {
    tx: Sender<Request>,
    in_flight: Arc<AtomicUsize>,
    capacity: usize,
    next_id: AtomicU64,
    observer: Arc<dyn QueueObserver>,
}

/// Handle to the queue; cheap to clone, shareable across threads. The threads stop when the
/// last handle is dropped (after finishing what was admitted).
#[derive(Clone)]
pub struct FeatureQueue {
    shared: Arc<Shared>,
}

impl FeatureQueue {
    pub fn start(model: XFeat, cfg: QueueConfig) -> Result<Self, FeatureError> {
        Self::start_with_observer(model, cfg, Arc::new(NoObserver))
    }

    pub fn start_with_observer(model: XFeat, cfg: QueueConfig, observer: Arc<dyn QueueObserver>) -> Result<Self, FeatureError> {
        Self::start_loading(move || Ok(model), cfg, observer, 0)
    }

    /// Starts the queue with a model loaded ON the inference thread after that thread's nice
    /// value was raised by `nice` (Linux; 0 = unchanged). ONNX Runtime creates its intra-op pool
    /// when the session is made, and threads inherit their creator's priority, so the whole
    /// network then yields to the threads that parse, admit and reject requests: on a saturated
    /// CPU a 429 stays a few milliseconds instead of waiting behind a convolution.
    pub fn start_loading(
        load: impl FnOnce() -> Result<XFeat, FeatureError> + Send + 'static,
        cfg: QueueConfig,
        observer: Arc<dyn QueueObserver>,
        nice: i32,
    ) -> Result<Self, FeatureError> {
        if cfg.max_batch == 0 || cfg.capacity == 0 {
            return Err(FeatureError::Config(format!("queue max_batch ({}) and capacity ({}) must be at least 1", cfg.max_batch, cfg.capacity)));
        }
        let (tx, rx) = crossbeam_channel::unbounded::<Request>();
        // Rendezvous: the batcher holds at most one formed batch while the session runs.
        let (btx, brx) = crossbeam_channel::bounded::<Vec<Request>>(0);
        let spawn_err = |e: std::io::Error| FeatureError::Config(format!("cannot start queue thread: {e}"));
        let obs = observer.clone();
        let (loaded_tx, loaded_rx) = crossbeam_channel::bounded::<Result<(), FeatureError>>(1);
        std::thread::Builder::new()
            .name("xfeat-infer".into())
            .spawn(move || {
                lower_thread_priority(nice);
                match load() {
                    Ok(model) => {
                        let _ = loaded_tx.send(Ok(()));
                        inference_loop(model, brx, obs)
                    }
                    Err(e) => drop(loaded_tx.send(Err(e))),
                }
            })
            .map_err(spawn_err)?;
        loaded_rx.recv().map_err(|_| FeatureError::Config("the inference thread ended while loading the model".into()))??;
        let capacity = cfg.capacity;
        let obs = observer.clone();
        std::thread::Builder::new().name("xfeat-batcher".into()).spawn(move || batcher_loop(rx, btx, cfg, obs)).map_err(spawn_err)?;
        Ok(FeatureQueue { shared: Arc::new(Shared { tx, in_flight: Arc::new(AtomicUsize::new(0)), capacity, next_id: AtomicU64::new(0), observer }) })
    }

    /// Admits a request or fails at once with `Overloaded` / `BadInput` / `QueueClosed`.
    pub fn submit(&self, input: NetInput) -> Result<Ticket, FeatureError> {
        input.validate()?;
        let s = &self.shared;
        let admitted = s.in_flight.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < s.capacity).then_some(n + 1));
        let depth = match admitted {
            Ok(prev) => prev + 1,
            Err(_) => return Err(FeatureError::Overloaded { capacity: s.capacity }),
        };
        s.observer.queue_depth(depth);
        let permit = Permit { in_flight: s.in_flight.clone(), observer: s.observer.clone() };
        let id = s.next_id.fetch_add(1, Ordering::Relaxed);
        let slot = Arc::new(Slot::default());
        let req = Request { id, input, enqueued: Instant::now(), slot: slot.clone(), _permit: permit };
        s.tx.send(req).map_err(|_| FeatureError::QueueClosed)?;
        Ok(Ticket { id, slot, finished: false })
    }

    /// Blocking submit + wait.
    pub fn extract(&self, input: NetInput) -> Result<Extracted, FeatureError> {
        self.submit(input)?.wait()
    }

    /// Requests in flight (queued + running).
    pub fn in_flight(&self) -> usize {
        self.shared.in_flight.load(Ordering::Acquire)
    }

    pub fn capacity(&self) -> usize {
        self.shared.capacity
    }
}

fn drop_cancelled(pending: &mut VecDeque<Request>, observer: &dyn QueueObserver) {
    pending.retain(|r| {
        let keep = !r.cancelled();
        if !keep {
            observer.cancelled(r.id);
        }
        keep
    });
}

/// Forms batches: the oldest request picks the size group; up to `max_batch` of that size, in
/// arrival order, once the group is full or the oldest request has waited `max_wait`.
fn batcher_loop(rx: Receiver<Request>, btx: Sender<Vec<Request>>, cfg: QueueConfig, observer: Arc<dyn QueueObserver>) {
    let mut pending: VecDeque<Request> = VecDeque::new();
    let mut open = true;
    loop {
        if pending.is_empty() {
            if !open {
                return;
            }
            match rx.recv() {
                Ok(r) => pending.push_back(r),
                Err(_) => return,
            }
        }
        while let Ok(r) = rx.try_recv() {
            pending.push_back(r);
        }
        drop_cancelled(&mut pending, observer.as_ref());
        let Some(oldest) = pending.front() else { continue };
        let key = oldest.size();
        let deadline = oldest.enqueued + cfg.max_wait;
        let group = pending.iter().filter(|r| r.size() == key).count();
        if group < cfg.max_batch && open {
            let now = Instant::now();
            if now < deadline {
                match rx.recv_timeout(deadline - now) {
                    Ok(r) => {
                        pending.push_back(r);
                        continue;
                    }
                    Err(RecvTimeoutError::Timeout) => {}
                    Err(RecvTimeoutError::Disconnected) => open = false,
                }
            }
        }
        let mut batch = Vec::with_capacity(cfg.max_batch.min(group));
        let mut rest = VecDeque::with_capacity(pending.len());
        for r in pending.drain(..) {
            if batch.len() < cfg.max_batch && r.size() == key {
                batch.push(r);
            } else {
                rest.push_back(r);
            }
        }
        pending = rest;
        if btx.send(batch).is_err() {
            return; // inference thread gone; dropping the requests answers them QueueClosed
        }
    }
}

/// Raises the calling thread's nice value by `nice` (best effort: a failure only logs).
pub(crate) fn lower_thread_priority(nice: i32) {
    if nice == 0 {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain syscalls on the calling thread's own id.
        let rc = unsafe {
            let tid = libc::gettid() as libc::id_t;
            let now = libc::getpriority(libc::PRIO_PROCESS, tid);
            libc::setpriority(libc::PRIO_PROCESS, tid, now + nice)
        };
        if rc != 0 {
            tracing::warn!(nice, "could not lower the inference thread's priority: {}", std::io::Error::last_os_error());
        }
    }
}

/// Owns the session; runs each batch in one session run.
fn inference_loop(mut model: XFeat, brx: Receiver<Vec<Request>>, observer: Arc<dyn QueueObserver>) {
    for batch in brx {
        let batch: Vec<Request> = batch
            .into_iter()
            .filter(|r| {
                let gone = r.cancelled();
                if gone {
                    observer.cancelled(r.id);
                }
                !gone
            })
            .collect();
        let Some(first) = batch.first() else { continue };
        let (width, height) = first.size();
        let start = Instant::now();
        let inputs: Vec<&NetInput> = batch.iter().map(|r| &r.input).collect();
        let result = model.run(&inputs);
        let inference_ms = start.elapsed().as_secs_f64() * 1e3;
        observer.batch(&BatchInfo { request_ids: batch.iter().map(|r| r.id).collect(), width, height, inference_ms });
        match result {
            Ok(features) => {
                let n = batch.len();
                for (r, f) in batch.iter().zip(features) {
                    let queue_ms = start.saturating_duration_since(r.enqueued).as_secs_f64() * 1e3;
                    r.slot.fulfil(Ok(Extracted { features: f, queue_ms, inference_ms, batch_size: n, request_id: r.id }));
                }
            }
            Err(e) => {
                let msg = e.to_string();
                for r in &batch {
                    r.slot.fulfil(Err(FeatureError::Ort(msg.clone())));
                }
            }
        }
    }
}
