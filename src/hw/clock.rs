//! The host's monotonic clock in microseconds: the clock V4L2 stamps buffers with
//! (`V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`), so frame timestamps and host events compare directly.

/// CLOCK_MONOTONIC now, µs.
pub fn monotonic_us() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer; CLOCK_MONOTONIC always
    // exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000 + ts.tv_nsec as u64 / 1000
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_clock_moves_forward_at_real_speed() {
        let a = super::monotonic_us();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let b = super::monotonic_us();
        assert!(b >= a + 19_000 && b < a + 5_000_000, "{a} → {b}");
    }
}
