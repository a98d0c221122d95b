//! How the process keeps freed heap memory between scans.
//!
//! A scan allocates ~180 MB of working buffers above its frames (phase maps, point grids,
//! normals, the cloud, the print's rasters) and frees them when its folder is committed. With
//! glibc's defaults most of these blocks are mapped fresh for each scan and unmapped after it
//! (blocks above the dynamic mmap threshold, and the heap top trimmed once more than twice that
//! threshold is free), so every scan pays the kernel for zeroed pages again: ~0.5 ms per MB on
//! the development VM, and the zeroing evicts the caches the stages are about to use.
//! [`retain_freed_memory`] sets the threshold to glibc's maximum (32 MiB) and turns trimming
//! off, so freed blocks stay mapped and the next scan reuses them. It also keeps every thread
//! on one arena: with an arena per thread (glibc's default, up to 8 per core) each rayon
//! worker's arena holds its own freed blocks, which the other threads cannot reuse, and the
//! retained memory would grow with the thread count; small allocations still come from each
//! thread's cache without the arena's lock. The resident set then stays at its peak between
//! scans instead of falling back, and the peak is lower than with glibc's defaults
//! (docs/benchmarks.md has the page-fault counts and peaks). `ROLLSCAN_MALLOC=default` in the
//! environment keeps glibc's defaults (to compare).

/// glibc's largest accepted mmap threshold (`HEAP_MAX_SIZE / 2` on 64-bit hosts): blocks up to
/// this size come from the heap, larger ones (none in a default scan) are still mapped alone.
pub const MMAP_THRESHOLD_BYTES: i32 = 32 << 20;

/// Asks the C allocator to keep freed memory mapped for reuse; returns whether it took effect
/// (false off glibc, or with `ROLLSCAN_MALLOC=default`).
pub fn retain_freed_memory() -> bool {
    if std::env::var("ROLLSCAN_MALLOC").is_ok_and(|v| v == "default") {
        return false;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes the allocator's parameters, under the allocator's own
        // lock (glibc), so it is sound at any time; the binary calls it first thing in `main`,
        // so that every block of the run is placed under the new settings.
        let mmap = unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) };
        // A negative trim threshold is read as SIZE_MAX: the heap top is never given back.
        let trim = unsafe { libc::mallopt(libc::M_TRIM_THRESHOLD, -1) };
        let arenas = unsafe { libc::mallopt(libc::M_ARENA_MAX, 1) };
        mmap == 1 && trim == 1 && arenas == 1
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;

    /// Minor page faults taken by the calling thread so far.
    fn thread_faults() -> i64 {
        // SAFETY: `rusage` is plain data that getrusage fills.
        let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
        assert_eq!(unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut ru) }, 0);
        ru.ru_minflt
    }

    #[test]
    fn a_freed_buffer_is_reused_without_page_faults() {
        assert!(retain_freed_memory(), "glibc accepts the three settings");
        // A buffer the size of one camera's normals (1280 × 1024 × 16 bytes), written whole.
        let n = 1280 * 1024 * 16;
        let pages = (n / 4096) as i64;
        let touch = |v: Vec<u8>| {
            std::hint::black_box(v)
                .iter()
                .map(|&b| b as u64)
                .sum::<u64>()
        };
        let first = thread_faults();
        assert_eq!(touch(vec![1u8; n]), n as u64);
        let second = thread_faults();
        assert_eq!(touch(vec![1u8; n]), n as u64);
        let third = thread_faults();
        // The first is fresh memory, a fault a page (unless an earlier test freed as much);
        // the second reuses it. With glibc's defaults the first is mapped alone and unmapped
        // when freed, and the second is fresh again (a fault a page).
        assert!(
            third - second < pages / 8,
            "second buffer: {} faults for {pages} pages (first: {})",
            third - second,
            second - first
        );
    }
}
