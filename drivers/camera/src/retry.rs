//! Bounded reconnect with exponential backoff after a camera disappears (unplug, cable, GMSL link
//! loss). Pure: the caller sleeps for the delays it returns.

use std::time::Duration;

/// How often and how patiently to try to reopen a device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RetryPolicy {
    /// Reopen attempts before giving up.
    pub max_attempts: u32,
    /// Delay before the first attempt.
    pub initial_delay: Duration,
    /// Cap on any one delay.
    pub max_delay: Duration,
    /// Delay growth per attempt (×).
    pub multiplier: u32,
}

impl Default for RetryPolicy {
    /// 8 attempts, 100 ms doubling to at most 2 s: 9.1 s in all, long enough for a USB
    /// re-enumeration (1–3 s) and short enough that a dead camera is reported promptly.
    fn default() -> Self {
        Self {
            max_attempts: 8,
            initial_delay: Duration::from_millis(100),
            max_delay: Duration::from_secs(2),
            multiplier: 2,
        }
    }
}

impl RetryPolicy {
    /// The delay before attempt `attempt` (0-based), or `None` when the attempts are used up.
    pub fn delay_before(&self, attempt: u32) -> Option<Duration> {
        if attempt >= self.max_attempts {
            return None;
        }
        let factor = self
            .multiplier
            .max(1)
            .checked_pow(attempt)
            .unwrap_or(u32::MAX);
        Some(
            self.initial_delay
                .checked_mul(factor)
                .unwrap_or(self.max_delay)
                .min(self.max_delay),
        )
    }

    /// The total time spent waiting if every attempt fails.
    pub fn total_delay(&self) -> Duration {
        (0..self.max_attempts)
            .filter_map(|a| self.delay_before(a))
            .sum()
    }
}

/// Runs `attempt` until it succeeds or the policy's attempts are used up, calling `sleep` with
/// each delay first. Returns the value and the attempt count, or the number of attempts and the
/// last error. `sleep` is a parameter so tests run the loop without waiting.
pub fn retry_with<T, E>(
    policy: &RetryPolicy,
    mut sleep: impl FnMut(Duration),
    mut attempt: impl FnMut(u32) -> Result<T, E>,
) -> Result<(T, u32), (u32, Option<E>)> {
    let mut last = None;
    let mut n = 0;
    while let Some(delay) = policy.delay_before(n) {
        sleep(delay);
        n += 1;
        match attempt(n) {
            Ok(v) => return Ok((v, n)),
            Err(e) => last = Some(e),
        }
    }
    Err((n, last))
}

/// Whether an I/O error from a capture ioctl means the device went away (reconnect) rather than
/// a bug or a configuration problem (report).
pub fn is_disconnect(err: &std::io::Error) -> bool {
    matches!(
        err.raw_os_error(),
        Some(libc::ENODEV) | Some(libc::EIO) | Some(libc::ENXIO) | Some(libc::ESHUTDOWN)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_backoff_doubles_and_caps() {
        let p = RetryPolicy::default();
        let delays: Vec<u64> = (0..10)
            .map_while(|a| p.delay_before(a))
            .map(|d| d.as_millis() as u64)
            .collect();
        assert_eq!(delays, [100, 200, 400, 800, 1600, 2000, 2000, 2000]);
        assert_eq!(p.total_delay(), Duration::from_millis(9100));
    }

    #[test]
    fn zero_attempts_and_huge_exponents() {
        let none = RetryPolicy {
            max_attempts: 0,
            ..RetryPolicy::default()
        };
        assert_eq!(none.delay_before(0), None);
        let many = RetryPolicy {
            max_attempts: 200,
            multiplier: 10,
            ..RetryPolicy::default()
        };
        assert_eq!(many.delay_before(150), Some(many.max_delay));
        let flat = RetryPolicy {
            multiplier: 0,
            ..RetryPolicy::default()
        };
        assert_eq!(flat.delay_before(5), Some(flat.initial_delay));
    }

    #[test]
    fn retry_loop_stops_at_first_success_or_after_the_policy() {
        let p = RetryPolicy::default();
        for succeed_at in 1..=p.max_attempts {
            let mut slept = Vec::new();
            let r = retry_with(
                &p,
                |d| slept.push(d),
                |n| if n == succeed_at { Ok(n * 10) } else { Err(n) },
            );
            assert_eq!(r, Ok((succeed_at * 10, succeed_at)));
            let expect: Vec<Duration> = (0..succeed_at).filter_map(|a| p.delay_before(a)).collect();
            assert_eq!(slept, expect);
        }
        // The camera never comes back: every attempt made, the total wait bounded, last error kept.
        let mut waited = Duration::ZERO;
        let r: Result<((), u32), _> = retry_with(&p, |d| waited += d, Err::<(), u32>);
        assert_eq!(r, Err((p.max_attempts, Some(p.max_attempts))));
        assert_eq!(waited, p.total_delay());
        let none = RetryPolicy {
            max_attempts: 0,
            ..p
        };
        assert_eq!(
            retry_with(&none, |_| {}, |_| Ok::<_, ()>(1)),
            Err((0, None))
        );
    }

    #[test]
    fn disconnect_errors() {
        for code in [libc::ENODEV, libc::EIO, libc::ENXIO] {
            assert!(is_disconnect(&std::io::Error::from_raw_os_error(code)));
        }
        for code in [libc::EBUSY, libc::EINVAL, libc::EACCES, libc::ENOENT] {
            assert!(!is_disconnect(&std::io::Error::from_raw_os_error(code)));
        }
    }
}
