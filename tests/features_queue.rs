//! The batching queue with the real model on real lund images.
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use sensloc::features::{decode_image, preprocess, BatchInfo, FeatureError, FeatureQueue, ImageLimits, NetInput, QueueConfig, QueueObserver, RuntimeConfig, XFeat};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn input(i: usize, long_side: u32) -> NetInput {
    let p = root().join(format!("data/lund/images/{i:02}.jpg"));
    preprocess(&decode_image(&std::fs::read(p).unwrap(), &ImageLimits::default()).unwrap(), long_side)
}

fn model() -> XFeat {
    XFeat::load(root().join("models/xfeat/xfeat_dynamic.onnx"), &RuntimeConfig::default()).unwrap()
}

#[derive(Default)]
struct Recorder {
    batches: Mutex<Vec<BatchInfo>>,
    cancelled: Mutex<Vec<u64>>,
    max_depth: Mutex<usize>,
}

impl QueueObserver for Recorder {
    fn queue_depth(&self, d: usize) {
        let mut m = self.max_depth.lock().unwrap();
        *m = (*m).max(d);
    }
    fn batch(&self, info: &BatchInfo) {
        self.batches.lock().unwrap().push(info.clone());
    }
    fn cancelled(&self, id: u64) {
        self.cancelled.lock().unwrap().push(id);
    }
}

#[test]
fn overloaded_when_full_then_recovers() {
    let q = FeatureQueue::start(model(), QueueConfig { max_batch: 1, capacity: 2, ..Default::default() }).unwrap();
    let x = input(1, 640);
    let t0 = Instant::now();
    let a = q.submit(x.clone()).unwrap();
    let b = q.submit(x.clone()).unwrap();
    let submit_ms = t0.elapsed().as_secs_f64() * 1e3;
    let e = q.submit(x.clone()).err().expect("third request must be refused");
    assert!(matches!(e, FeatureError::Overloaded { capacity: 2 }), "{e}");
    let (ra, rb) = (a.wait().unwrap(), b.wait().unwrap());
    let wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    // queue_ms runs from submission to the start of the request's own session run. With
    // max_batch 1, b's run starts after a's has ended, so b waited at least a's wait and run,
    // less the time between the two submissions; and neither waited longer than the whole
    // exchange less its own run. Both bounds follow from the clocks alone, however slow the machine.
    assert_eq!((ra.batch_size, rb.batch_size), (1, 1));
    assert!(
        rb.queue_ms >= ra.queue_ms + ra.inference_ms - submit_ms - 1e-3,
        "the second request's queue_ms {:.2} is less than the first's wait {:.2} + run {:.2} ms - {submit_ms:.2} ms between the submissions",
        rb.queue_ms,
        ra.queue_ms,
        ra.inference_ms
    );
    for (what, r) in [("first", &ra), ("second", &rb)] {
        assert!(r.queue_ms >= 0.0 && r.queue_ms + r.inference_ms <= wall_ms + 1e-3, "{what} request: queue {:.2} + run {:.2} ms > {wall_ms:.2} ms from submission to answer", r.queue_ms, r.inference_ms);
    }
    // Permits are released once results are delivered.
    for _ in 0..100 {
        if q.in_flight() == 0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let t1 = Instant::now();
    let r = q.extract(x).unwrap();
    let wall_ms = t1.elapsed().as_secs_f64() * 1e3;
    assert_eq!(r.batch_size, 1);
    assert!(r.inference_ms > 0.0 && r.queue_ms + r.inference_ms <= wall_ms + 1e-3, "lone request: queue {:.2} + run {:.2} ms > {wall_ms:.2} ms", r.queue_ms, r.inference_ms);
    // Bad input is refused before admission.
    let mut bad = input(2, 320);
    bad.chw.pop();
    assert!(matches!(q.submit(bad), Err(FeatureError::BadInput(_))));
}

#[test]
fn cancelled_requests_never_run() {
    let rec = Arc::new(Recorder::default());
    let q = FeatureQueue::start_with_observer(model(), QueueConfig::default(), rec.clone()).unwrap();
    // Eight big requests keep the inference thread busy (one batch of 8 at 1024x768).
    let big = input(3, 1024);
    let busy: Vec<_> = (0..8).map(|_| q.submit(big.clone()).unwrap()).collect();
    let doomed = q.submit(input(4, 640)).unwrap();
    let doomed_id = doomed.id();
    drop(doomed);
    let after = q.submit(input(5, 640)).unwrap();
    for t in busy {
        t.wait().unwrap();
    }
    let r = after.wait().unwrap();
    assert_eq!((r.features.cells_w, r.features.cells_h), (80, 60));
    let ran: Vec<u64> = rec.batches.lock().unwrap().iter().flat_map(|b| b.request_ids.clone()).collect();
    assert!(!ran.contains(&doomed_id), "cancelled request {doomed_id} ran: {ran:?}");
    assert!(rec.cancelled.lock().unwrap().contains(&doomed_id));
    assert_eq!(ran.len(), 9);
}

#[test]
fn fifo_within_size_group_and_batches_form() {
    let rec = Arc::new(Recorder::default());
    let q = FeatureQueue::start_with_observer(model(), QueueConfig { max_batch: 2, max_wait: Duration::from_millis(2), capacity: 32 }, rec.clone()).unwrap();
    let small = input(6, 320); // 320x256
    let tiny = input(7, 256); // 256x192
    let mut tickets = Vec::new();
    for k in 0..9 {
        let x = if k % 3 == 2 { tiny.clone() } else { small.clone() };
        tickets.push(q.submit(x).unwrap());
    }
    let direct = model().run(&[&small]).unwrap().remove(0);
    let mut batch_sizes = Vec::new();
    for (k, t) in tickets.into_iter().enumerate() {
        let r = t.wait().unwrap();
        let want = if k % 3 == 2 { (32, 24) } else { (40, 32) };
        assert_eq!((r.features.cells_w, r.features.cells_h), want, "request {k} got another request's result");
        if k % 3 != 2 {
            let d = r.features.descriptors.iter().zip(&direct.descriptors).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(d <= 1e-4, "queued result differs from a direct run by {d}");
        }
        batch_sizes.push(r.batch_size);
    }
    let batches = rec.batches.lock().unwrap().clone();
    for size in [(320u32, 256u32), (256, 192)] {
        let ids: Vec<u64> = batches.iter().filter(|b| (b.width, b.height) == size).flat_map(|b| b.request_ids.clone()).collect();
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "not FIFO for {size:?}: {ids:?}");
    }
    assert!(batches.iter().all(|b| b.request_ids.len() <= 2));
    assert!(batch_sizes.contains(&2), "no batch formed: {batch_sizes:?}");
    assert!(*rec.max_depth.lock().unwrap() >= 2);
}

/// Minimal executor: the ticket is a plain `Future`, usable from any async runtime.
fn block_on<F: std::future::Future>(f: F) -> F::Output {
    struct Unpark(std::thread::Thread);
    impl std::task::Wake for Unpark {
        fn wake(self: Arc<Self>) {
            self.0.unpark();
        }
    }
    let waker = std::task::Waker::from(Arc::new(Unpark(std::thread::current())));
    let mut cx = std::task::Context::from_waker(&waker);
    let mut f = std::pin::pin!(f);
    loop {
        if let std::task::Poll::Ready(v) = f.as_mut().poll(&mut cx) {
            return v;
        }
        std::thread::park_timeout(Duration::from_millis(50));
    }
}

#[test]
fn async_ticket_and_shutdown() {
    let q = FeatureQueue::start(model(), QueueConfig::default()).unwrap();
    let r = block_on(q.submit(input(8, 320)).unwrap()).unwrap();
    assert_eq!(r.features.cells_w, 40);
    // A lone request waits max_wait for batch-mates before its run starts, and queue_ms counts that wait.
    let max_wait_ms = QueueConfig::default().max_wait.as_secs_f64() * 1e3;
    assert!(r.queue_ms >= max_wait_ms - 1e-3, "a lone request's queue_ms {:.3} is under max_wait {max_wait_ms} ms", r.queue_ms);
    // Dropping the last handle lets admitted work finish.
    let t = q.submit(input(9, 320)).unwrap();
    drop(q);
    assert!(t.wait().is_ok());
    assert!(FeatureQueue::start(model(), QueueConfig { max_batch: 0, ..Default::default() }).is_err());
}
