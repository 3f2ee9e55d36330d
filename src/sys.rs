//! What the process costs, for the reports: its peak resident memory, overall and per stage.
//!
//! On Linux the kernel keeps the process's peak resident set size (`VmHWM` in
//! `/proc/self/status`): that is the overall peak, the number GNU time and the batch systems
//! report too. A stage's own peak is sampled: a thread reads the current size (`VmRSS`) every
//! [`SAMPLE_EVERY`] while the stage runs and keeps the largest, so a spike shorter than that
//! may be missed. (The kernel's peak can be reset between stages, through
//! `/proc/self/clear_refs`, but that also resets what GNU time reads at exit: an outside
//! measurement of mocapfix would then be wrong.) Elsewhere, or where `/proc` is not readable,
//! every value is `None` and the reports leave it out; nothing else depends on it.
//!
//! Written here rather than taken from a crate: the crates that report memory (`sysinfo`,
//! `memory-stats`) give the current size, not the peak; a counting global allocator
//! (`peak_alloc`) would see the heap only, not what the user's machine runs out of, and cost
//! every allocation. This is a few lines over one kernel file.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

/// How often a [`PeakSampler`] reads the resident size.
pub const SAMPLE_EVERY: Duration = Duration::from_millis(20);

/// The largest current size [`rss_bytes`] has read: the kernel updates `VmHWM` from its
/// per-thread counters a little later than `VmRSS`, so a stage's sampled peak could exceed
/// the process's by a fraction of a MB (seen in a test: 45.58 against 45.35 MB).
static SEEN_RSS: AtomicU64 = AtomicU64::new(0);

/// The process's peak resident memory since it started, in bytes (None where the platform
/// does not tell): the kernel's, or the largest size read since, if that is more.
pub fn peak_rss_bytes() -> Option<u64> {
    status_kib("VmHWM:").map(|kib| (kib * 1024).max(SEEN_RSS.load(Ordering::Relaxed)))
}

/// The process's current resident memory, in bytes (None where the platform does not tell).
pub fn rss_bytes() -> Option<u64> {
    let b = status_kib("VmRSS:")? * 1024;
    SEEN_RSS.fetch_max(b, Ordering::Relaxed);
    Some(b)
}

/// Bytes as MB (10^6), the unit of the reports' `peak_rss_mb`.
pub fn mb(bytes: u64) -> f64 {
    bytes as f64 / 1e6
}

/// The largest resident size seen while a piece of work runs (see the module's text).
pub struct PeakSampler {
    stop: Arc<AtomicBool>,
    max: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl PeakSampler {
    /// Starts sampling (nothing where the platform does not tell the size).
    pub fn start() -> PeakSampler {
        let stop = Arc::new(AtomicBool::new(false));
        let max = Arc::new(AtomicU64::new(rss_bytes().unwrap_or(0)));
        let thread = rss_bytes().and_then(|_| {
            let (stop, max) = (stop.clone(), max.clone());
            std::thread::Builder::new()
                .name("mocapfix-memory".into())
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        if let Some(b) = rss_bytes() {
                            max.fetch_max(b, Ordering::Relaxed);
                        }
                        std::thread::park_timeout(SAMPLE_EVERY);
                    }
                })
                .ok()
        });
        PeakSampler { stop, max, thread }
    }

    /// Stops sampling; the peak seen, bytes (None where the platform does not tell).
    pub fn finish(mut self) -> Option<u64> {
        self.stop()?;
        let last = rss_bytes().unwrap_or(0);
        Some(self.max.load(Ordering::Relaxed).max(last))
    }

    /// Stops the sampling thread, if it runs (None if there was none).
    fn stop(&mut self) -> Option<()> {
        let thread = self.thread.take()?;
        self.stop.store(true, Ordering::Relaxed);
        thread.thread().unpark();
        let _ = thread.join();
        Some(())
    }
}

impl Drop for PeakSampler {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Hands the memory the allocator keeps free back to the system (glibc's `malloc_trim`;
/// nothing elsewhere). Between stages: glibc keeps what freed blocks below its mmap threshold
/// leave in its arenas, one per thread, and a stage's peak then adds to the next one's.
/// `MOCAPFIX_NO_TRIM` set turns it off, to measure what it saves.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MOCAPFIX_NO_TRIM").is_none() {
        // SAFETY: malloc_trim only walks the allocator's own free lists.
        unsafe {
            libc::malloc_trim(0);
        }
    }
}

fn status_kib(key: &str) -> Option<u64> {
    if !cfg!(target_os = "linux") {
        return None;
    }
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    // "VmHWM:     123456 kB"
    line[key.len()..]
        .trim()
        .strip_suffix("kB")?
        .trim()
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_os = "linux")]
    #[test]
    fn the_peak_sees_memory_that_was_touched_and_freed() {
        // The kernel's counters lag by a few pages per thread, and each read allocates: the
        // comparisons allow 16 MB. Other tests run beside this one, so only what this test
        // itself holds is sure.
        let slack = 16 << 20;
        let before = peak_rss_bytes().expect("Linux reports VmHWM");
        let current = rss_bytes().expect("Linux reports VmRSS");
        assert!(
            before + slack >= current,
            "peak {before} below current {current}"
        );
        let sampler = PeakSampler::start();
        // 256 MB touched page by page, held for a few samples, then freed.
        let size = 256 << 20;
        let mut block = vec![0u8; size];
        for i in (0..size).step_by(4096) {
            block[i] = 1;
        }
        let held = rss_bytes().expect("VmRSS");
        std::thread::sleep(SAMPLE_EVERY * 5);
        let touched: usize = block.iter().step_by(4096).map(|&b| b as usize).sum();
        drop(block);
        let sampled = sampler.finish().expect("sampled");
        let peak = peak_rss_bytes().expect("VmHWM");
        assert_eq!(touched, size / 4096);
        assert!(held >= size as u64, "resident {held} while holding {size}");
        assert!(
            sampled + slack >= held,
            "sampled {sampled} below the resident {held}"
        );
        assert!(
            peak + slack >= sampled,
            "peak {peak} below the sampled {sampled}"
        );
    }

    #[test]
    fn megabytes_are_millions_of_bytes() {
        assert_eq!(mb(2_500_000), 2.5);
    }
}
