//! Per-client rate limits: one token bucket per API key name (authentication on), or per client
//! address (authentication off and a rate set explicitly), shared by both transports.
//!
//! A bucket holds at most `burst` tokens and refills at `per_s` tokens a second; each API call
//! (each frame of a stream) takes one. An empty bucket gives 429 / RESOURCE_EXHAUSTED with
//! `Retry-After` = the time until the next token. The table is bounded (`max_clients`): when it
//! is full, buckets that have refilled completely are dropped first (a full bucket is the same
//! as a new one, so nothing is lost), then the least recently used one.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::auth::Caller;
use super::error::{ApiError, ErrorKind};

/// Defaults: 20 requests/s with a burst of 40 per key. A localization costs ~0.1 s of CPU, so
/// one key cannot take more than a few cores' worth on its own, while a phone streaming at
/// 10 fps never notices.
pub const DEFAULT_RATE_PER_S: f64 = 20.0;
pub const DEFAULT_BURST: u32 = 40;
/// Distinct clients tracked at once (per-address limiting); ~100 bytes each.
pub const DEFAULT_MAX_CLIENTS: usize = 10_000;

#[derive(Debug, Clone, PartialEq)]
pub struct RateLimitConfig {
    /// Tokens per second; 0 turns rate limiting off.
    pub per_s: f64,
    pub burst: u32,
    pub max_clients: usize,
    /// Limit anonymous callers by address (only when authentication is off).
    pub per_address: bool,
}

impl RateLimitConfig {
    pub fn off() -> Self {
        Self { per_s: 0.0, burst: DEFAULT_BURST, max_clients: DEFAULT_MAX_CLIENTS, per_address: false }
    }
    pub fn is_on(&self) -> bool {
        self.per_s > 0.0
    }
}

/// Who a bucket belongs to. IPv6 clients are grouped by /64, the block one host usually holds,
/// so that rotating through its addresses does not multiply its rate.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum BucketKey {
    Key(String),
    Addr(IpAddr),
}

fn address_key(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V4(_) => ip,
        IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => IpAddr::V4(v4),
            None => {
                let s = v6.segments();
                IpAddr::V6(std::net::Ipv6Addr::new(s[0], s[1], s[2], s[3], 0, 0, 0, 0))
            }
        },
    }
}

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    last: Instant,
}

pub struct RateLimiter {
    cfg: RateLimitConfig,
    buckets: Mutex<HashMap<BucketKey, Bucket>>,
}

impl RateLimiter {
    pub fn new(cfg: RateLimitConfig) -> Self {
        Self { cfg, buckets: Mutex::new(HashMap::new()) }
    }

    pub fn config(&self) -> &RateLimitConfig {
        &self.cfg
    }

    /// Buckets currently tracked.
    pub fn tracked(&self) -> usize {
        self.buckets.lock().map(|b| b.len()).unwrap_or_else(|p| p.into_inner().len())
    }

    /// Takes one token for `caller` (from `peer` when anonymous). `Err` carries the label for
    /// the metric (the key's name, never the key; `anonymous` for addresses) and the error.
    pub fn check(&self, caller: &Caller, peer: Option<IpAddr>) -> Result<(), (String, ApiError)> {
        if !self.cfg.is_on() {
            return Ok(());
        }
        let (key, label, who) = match (caller, peer) {
            (Caller::Key(name), _) => (BucketKey::Key(name.clone()), name.clone(), format!("API key '{name}'")),
            (Caller::Anonymous, Some(ip)) if self.cfg.per_address => {
                let k = address_key(ip);
                (BucketKey::Addr(k), "anonymous".to_string(), format!("client address {k}"))
            }
            _ => return Ok(()),
        };
        match self.take_at(key, Instant::now()) {
            Ok(()) => Ok(()),
            Err(wait) => {
                let retry_s = wait.as_secs_f64().ceil().max(1.0) as u64;
                let e = ApiError::new(
                    ErrorKind::RateLimited,
                    format!(
                        "rate limit exceeded for {who}: at most {} requests/s with a burst of {}; retry in {retry_s} s",
                        self.cfg.per_s, self.cfg.burst
                    ),
                )
                .with_field("rate_limit", format!("<= {} requests/s, burst {}", self.cfg.per_s, self.cfg.burst))
                .with_retry_after(wait);
                Err((label, e))
            }
        }
    }

    /// One token from `key`'s bucket at time `now`, or how long until one is there.
    fn take_at(&self, key: BucketKey, now: Instant) -> Result<(), Duration> {
        let burst = f64::from(self.cfg.burst.max(1));
        let rate = self.cfg.per_s;
        let mut table = self.buckets.lock().unwrap_or_else(|p| p.into_inner());
        if !table.contains_key(&key) && table.len() >= self.cfg.max_clients.max(1) {
            evict(&mut table, now, rate, burst);
        }
        let b = table.entry(key).or_insert(Bucket { tokens: burst, last: now });
        let dt = now.saturating_duration_since(b.last).as_secs_f64();
        b.tokens = (b.tokens + dt * rate).min(burst);
        b.last = now;
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Ok(())
        } else {
            Err(Duration::from_secs_f64((1.0 - b.tokens) / rate))
        }
    }
}

/// Makes room for one bucket: every bucket that has refilled to `burst` goes (it is equal to a
/// fresh one); if none has, the least recently used goes.
fn evict(table: &mut HashMap<BucketKey, Bucket>, now: Instant, rate: f64, burst: f64) {
    let before = table.len();
    table.retain(|_, b| b.tokens + now.saturating_duration_since(b.last).as_secs_f64() * rate < burst);
    if table.len() < before {
        return;
    }
    if let Some(oldest) = table.iter().min_by_key(|(_, b)| b.last).map(|(k, _)| k.clone()) {
        table.remove(&oldest);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limiter(per_s: f64, burst: u32, max_clients: usize) -> RateLimiter {
        RateLimiter::new(RateLimitConfig { per_s, burst, max_clients, per_address: true })
    }

    fn key(n: &str) -> BucketKey {
        BucketKey::Key(n.into())
    }

    #[test]
    fn burst_then_refill() {
        let l = limiter(2.0, 3, 10);
        let t0 = Instant::now();
        for _ in 0..3 {
            l.take_at(key("a"), t0).unwrap();
        }
        let wait = l.take_at(key("a"), t0).unwrap_err();
        assert!((wait.as_secs_f64() - 0.5).abs() < 1e-6, "{wait:?}");
        // Another key is unaffected.
        l.take_at(key("b"), t0).unwrap();
        // Half a second later one token is back, and only one.
        let t1 = t0 + Duration::from_millis(500);
        l.take_at(key("a"), t1).unwrap();
        assert!(l.take_at(key("a"), t1).is_err());
        // Idle for long: never more than the burst.
        let t2 = t1 + Duration::from_secs(60);
        for _ in 0..3 {
            l.take_at(key("a"), t2).unwrap();
        }
        assert!(l.take_at(key("a"), t2).is_err());
    }

    #[test]
    fn table_is_bounded_and_evicts_refilled_buckets_first() {
        let l = limiter(1.0, 2, 3);
        let t0 = Instant::now();
        for n in ["a", "b", "c"] {
            l.take_at(key(n), t0).unwrap();
        }
        // "a" is drained; b and c have one token left each.
        l.take_at(key("a"), t0).unwrap();
        // Full and nobody refilled: the least recently used (b) goes.
        l.take_at(key("d"), t0 + Duration::from_millis(1)).unwrap();
        assert_eq!(l.tracked(), 3);
        // Much later all have refilled: the sweep drops them all, a drained key included.
        let later = t0 + Duration::from_secs(10);
        l.take_at(key("e"), later).unwrap();
        assert_eq!(l.tracked(), 1);
        for i in 0..100 {
            let _ = l.take_at(key(&format!("k{i}")), later);
        }
        assert!(l.tracked() <= 3);
    }

    #[test]
    fn messages_name_the_limit_and_the_key_not_the_secret() {
        let l = limiter(1.0, 1, 10);
        let alice = Caller::Key("alice".into());
        l.check(&alice, None).unwrap();
        let (label, e) = l.check(&alice, None).unwrap_err();
        assert_eq!(label, "alice");
        assert_eq!(e.kind, ErrorKind::RateLimited);
        assert!(e.message.contains("alice") && e.message.contains("1 requests/s") && e.message.contains("burst of 1"), "{}", e.message);
        assert!(e.retry_after.is_some_and(|d| d > Duration::ZERO && d <= Duration::from_secs(1)), "{:?}", e.retry_after);
    }

    #[test]
    fn anonymous_callers_by_address_and_ipv6_by_prefix() {
        let l = limiter(1.0, 1, 10);
        let a: IpAddr = "2001:db8:1:2:aaaa::1".parse().unwrap();
        let b: IpAddr = "2001:db8:1:2:bbbb::9".parse().unwrap();
        let other: IpAddr = "2001:db8:1:3::1".parse().unwrap();
        l.check(&Caller::Anonymous, Some(a)).unwrap();
        assert_eq!(l.check(&Caller::Anonymous, Some(b)).unwrap_err().0, "anonymous");
        l.check(&Caller::Anonymous, Some(other)).unwrap();
        // Not per address: anonymous callers are not limited.
        let l = RateLimiter::new(RateLimitConfig { per_s: 1.0, burst: 1, max_clients: 10, per_address: false });
        for _ in 0..5 {
            l.check(&Caller::Anonymous, Some(a)).unwrap();
        }
        // Off.
        let l = RateLimiter::new(RateLimitConfig::off());
        for _ in 0..5 {
            l.check(&Caller::Key("x".into()), None).unwrap();
        }
    }
}
