//! The open loop's fixed timetable: request i is due at `start + i / rate`, computed from the
//! start each time (no accumulated drift) and never moved by how long earlier responses took.

use std::time::Duration;

use tokio::time::Instant;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ScheduleError {
    #[error("rate {0} q/s is not allowed: it must be finite and in (0, {max}] q/s", max = crate::cli::MAX_RATE)]
    Rate(f64),
}

/// Send times at a constant rate.
#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    start: Instant,
    rate: f64,
}

impl Schedule {
    pub fn new(start: Instant, rate: f64) -> Result<Self, ScheduleError> {
        if !(rate.is_finite() && rate > 0.0 && rate <= crate::cli::MAX_RATE) {
            return Err(ScheduleError::Rate(rate));
        }
        Ok(Self { start, rate })
    }

    pub fn rate(&self) -> f64 {
        self.rate
    }

    pub fn start(&self) -> Instant {
        self.start
    }

    /// When request `i` (0-based) is due.
    pub fn at(&self, i: u64) -> Instant {
        self.start + Duration::from_secs_f64(i as f64 / self.rate)
    }

    /// Requests due in `[start, start + duration)`.
    pub fn count_within(&self, duration: Duration) -> u64 {
        let n = duration.as_secs_f64() * self.rate;
        // Due times are i / rate; the ones strictly before the end.
        let whole = n.ceil();
        if whole <= 0.0 {
            0
        } else {
            whole as u64
        }
    }
}

/// The ramp's offered rates: `start, start + step, ...` up to `max` inclusive (at most `max_steps`).
pub fn ramp_rates(start: f64, step: f64, max: f64, max_steps: usize) -> Vec<f64> {
    let mut out = Vec::new();
    if !(start.is_finite() && step.is_finite() && max.is_finite() && start > 0.0 && step > 0.0) {
        return out;
    }
    let mut i = 0usize;
    loop {
        let r = start + step * i as f64;
        // A tolerance so that 0.1-sized steps reach `max` despite rounding.
        if r > max * (1.0 + 1e-9) || out.len() >= max_steps {
            return out;
        }
        out.push(r);
        i += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn due_times_do_not_drift() {
        let t0 = Instant::now();
        let s = Schedule::new(t0, 3.0).unwrap();
        assert_eq!(s.at(0), t0);
        // 3000 requests at 3/s: exactly 1000 s later, not 3000 × a rounded 333 ms.
        let d = s.at(3000) - t0;
        assert!((d.as_secs_f64() - 1000.0).abs() < 1e-6, "{d:?}");
        let d = s.at(1) - t0;
        assert!((d.as_secs_f64() - 1.0 / 3.0).abs() < 1e-9, "{d:?}");
    }

    #[test]
    fn counts_the_sends_inside_the_window() {
        let s = Schedule::new(Instant::now(), 10.0).unwrap();
        assert_eq!(s.count_within(Duration::from_secs(2)), 20);
        assert_eq!(s.count_within(Duration::from_millis(2050)), 21);
        assert_eq!(s.count_within(Duration::ZERO), 0);
        let s = Schedule::new(Instant::now(), 0.5).unwrap();
        assert_eq!(s.count_within(Duration::from_secs(3)), 2); // at 0 s and 2 s
    }

    #[test]
    fn bad_rates_are_refused() {
        for r in [0.0, -1.0, f64::NAN, f64::INFINITY, crate::cli::MAX_RATE * 2.0] {
            assert!(Schedule::new(Instant::now(), r).is_err(), "{r}");
        }
    }

    #[test]
    fn ramp_steps_reach_the_maximum() {
        assert_eq!(ramp_rates(2.0, 2.0, 8.0, 50), vec![2.0, 4.0, 6.0, 8.0]);
        assert_eq!(ramp_rates(0.1, 0.1, 0.3, 50).len(), 3);
        assert_eq!(ramp_rates(1.0, 1.0, 100.0, 5).len(), 5);
        assert!(ramp_rates(1.0, 0.0, 10.0, 5).is_empty());
    }
}
