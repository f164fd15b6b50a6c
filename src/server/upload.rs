//! Request bodies: read whole within a deadline, into memory held against one server-wide
//! budget, before admission.
//!
//! A body is buffered whole before it is parsed (so that a parse error never leaves unread bytes
//! behind), which would let slow or stalled uploads hold unbounded memory outside admission
//! control. So every byte being received is counted against `max_upload_bytes`: a body that
//! announces more than is left (by `Content-Length`), or whose arriving bytes would pass it,
//! gets 429 at once; and a body must be complete within `body_read_timeout` of its headers, or
//! it gets 408 and its connection is closed. Nothing is allocated ahead of the bytes that
//! arrived, so an announced 19 MiB that never comes costs nothing.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::body::{Body, Bytes};
use futures_util::StreamExt as _;
use tokio::sync::watch;

use super::error::{ApiError, ErrorKind};

pub struct UploadBudget {
    cap: usize,
    used: AtomicUsize,
}

/// Bytes held for one body; given back when dropped.
pub struct Held {
    budget: Arc<UploadBudget>,
    bytes: usize,
}

impl Drop for Held {
    fn drop(&mut self) {
        self.budget.used.fetch_sub(self.bytes, Ordering::AcqRel);
    }
}

impl UploadBudget {
    pub fn new(cap: usize) -> Arc<Self> {
        Arc::new(Self { cap, used: AtomicUsize::new(0) })
    }

    /// Bytes held by bodies being received now.
    pub fn used(&self) -> usize {
        self.used.load(Ordering::Acquire)
    }

    fn take(&self, n: usize) -> bool {
        self.used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |u| u.checked_add(n).filter(|&t| t <= self.cap))
            .is_ok()
    }

    fn hold(self: &Arc<Self>, n: usize) -> Option<Held> {
        self.take(n).then(|| Held { budget: self.clone(), bytes: n })
    }

    fn refused(&self, wanted: usize) -> ApiError {
        ApiError::overloaded(format!(
            "uploads in progress hold {} of the {} bytes allowed at once (max_upload_bytes); this body needs {wanted} more; retry later",
            self.used(),
            self.cap
        ))
        .with_retry_after(Duration::from_secs(1))
    }
}

impl Held {
    fn grow(&mut self, n: usize) -> bool {
        let ok = self.budget.take(n);
        if ok {
            self.bytes += n;
        }
        ok
    }
}

/// What bounds one body.
pub struct BodyLimits<'a> {
    pub max_bytes: usize,
    pub timeout: Duration,
    pub budget: &'a Arc<UploadBudget>,
    pub shutdown: watch::Receiver<bool>,
}

/// The whole body, with the budget it holds (keep it while the bytes are in use), or the
/// 413 / 408 / 429 / 503 that says why not. `announced` is the `Content-Length`, if any (a body
/// over `max_bytes` was refused before this).
pub async fn collect(body: Body, announced: Option<usize>, limits: BodyLimits<'_>) -> Result<(Bytes, Held), ApiError> {
    let budget = limits.budget;
    // Announced bodies reserve their length up front: a refusal then comes before any byte.
    let reserve = announced.unwrap_or(0);
    let mut held = budget.hold(reserve).ok_or_else(|| budget.refused(reserve))?;
    let mut buf: Vec<u8> = Vec::new();
    let mut stream = body.into_data_stream();
    let mut shutdown = limits.shutdown;
    let read = async {
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(|e| ApiError::malformed("body", format!("reading the body failed: {e}"), "a complete body"))?;
            let total = buf.len() + chunk.len();
            if total > limits.max_bytes {
                return Err(ApiError::too_large("body", total, limits.max_bytes));
            }
            if total > held.bytes && !held.grow(total - held.bytes) {
                return Err(budget.refused(total - held.bytes));
            }
            buf.extend_from_slice(&chunk);
        }
        Ok(())
    };
    tokio::select! {
        r = tokio::time::timeout(limits.timeout, read) => match r {
            Ok(r) => r?,
            Err(_) => {
                return Err(ApiError::new(
                    ErrorKind::RequestTimeout,
                    format!("the body did not arrive whole within {:.0} s of the headers", limits.timeout.as_secs_f64()),
                )
                .with_field("body", format!("a complete body within body_read_timeout_s = {}", limits.timeout.as_secs_f64())))
            }
        },
        _ = shutdown.wait_for(|s| *s) => return Err(ApiError::unavailable("the server is shutting down; send the request again (to another replica)")),
    }
    Ok((Bytes::from(buf), held))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits(budget: &Arc<UploadBudget>, max: usize, timeout_ms: u64) -> BodyLimits<'_> {
        let (tx, rx) = watch::channel(false);
        std::mem::forget(tx);
        BodyLimits { max_bytes: max, timeout: Duration::from_millis(timeout_ms), budget, shutdown: rx }
    }

    fn chunks(parts: Vec<&'static [u8]>) -> Body {
        Body::from_stream(futures_util::stream::iter(parts.into_iter().map(|p| Ok::<_, std::io::Error>(Bytes::from_static(p)))))
    }

    #[tokio::test]
    async fn bytes_are_held_while_in_use_and_given_back() {
        let b = UploadBudget::new(10);
        let (bytes, held) = collect(chunks(vec![b"abc", b"de"]), None, limits(&b, 100, 1000)).await.unwrap();
        assert_eq!(&bytes[..], b"abcde");
        assert_eq!(b.used(), 5);
        drop(held);
        assert_eq!(b.used(), 0);
    }

    #[tokio::test]
    async fn an_announced_body_over_what_is_left_is_refused_before_reading() {
        let b = UploadBudget::new(10);
        let (_, held) = collect(chunks(vec![b"123456"]), Some(6), limits(&b, 100, 1000)).await.unwrap();
        let e = collect(chunks(vec![b"12345"]), Some(5), limits(&b, 100, 1000)).await.err().unwrap();
        assert_eq!(e.kind, ErrorKind::Overloaded, "{}", e.message);
        assert!(e.message.contains("max_upload_bytes"), "{}", e.message);
        drop(held);
        assert_eq!(b.used(), 0, "a refusal holds nothing");
        // Unannounced (chunked): refused as the bytes pass the budget.
        let e = collect(chunks(vec![b"123456", b"123456"]), None, limits(&b, 100, 1000)).await.err().unwrap();
        assert_eq!(e.kind, ErrorKind::Overloaded);
        assert_eq!(b.used(), 0);
    }

    #[tokio::test]
    async fn a_body_over_the_size_limit_is_413() {
        let b = UploadBudget::new(100);
        let e = collect(chunks(vec![b"123456", b"123456"]), None, limits(&b, 8, 1000)).await.err().unwrap();
        assert_eq!(e.kind, ErrorKind::PayloadTooLarge);
    }

    #[tokio::test(start_paused = true)]
    async fn a_stalled_body_is_408_at_the_deadline() {
        let b = UploadBudget::new(100);
        let stalled = Body::from_stream(
            futures_util::stream::iter([Ok::<_, std::io::Error>(Bytes::from_static(b"ab"))]).chain(futures_util::stream::pending()),
        );
        let t = tokio::time::Instant::now();
        let e = collect(stalled, Some(50), limits(&b, 100, 2000)).await.err().unwrap();
        assert_eq!(e.kind, ErrorKind::RequestTimeout);
        assert_eq!(t.elapsed(), Duration::from_secs(2));
        assert_eq!(b.used(), 0);
    }
}
