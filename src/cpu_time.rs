//! The calling thread's CPU time, for the benchmarks. On a shared machine a computation longer
//! than a scheduler slice also waits for other processes, so its wall time overstates its cost;
//! the thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`) does not, and unlike `/proc`'s schedstat it
//! is exact between scheduler events.

/// This thread's CPU time, ns; `None` where the clock is unavailable.
pub fn thread_cpu_ns() -> Option<u64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the call's duration.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (rc == 0).then(|| {
        u64::try_from(ts.tv_sec).unwrap_or(0) * 1_000_000_000
            + u64::try_from(ts.tv_nsec).unwrap_or(0)
    })
}

/// This thread's CPU time, seconds; 0 where the clock is unavailable (so that the difference of
/// two readings is 0, not an error, in a benchmark's table).
pub fn thread_cpu_s() -> f64 {
    thread_cpu_ns().map_or(0.0, |ns| ns as f64 * 1e-9)
}

#[cfg(test)]
mod tests {
    /// The clock advances with work done on this thread, and by about what a busy loop took.
    #[test]
    fn thread_cpu_time_advances_with_work() {
        let t0 = super::thread_cpu_s();
        let wall = std::time::Instant::now();
        let mut x = 0u64;
        while wall.elapsed() < std::time::Duration::from_millis(50) {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        let used = super::thread_cpu_s() - t0;
        assert!(super::thread_cpu_ns().is_some());
        // Busy for 50 ms of wall time: at most that much CPU, and some of it even on a loaded
        // machine.
        assert!(
            used > 0.001 && used <= wall.elapsed().as_secs_f64() + 0.005,
            "{used} s"
        );
    }
}
