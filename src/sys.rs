//! What the process costs, for the reports: its peak resident memory, overall and per stage.
//!
//! On Linux the kernel keeps the peak resident set size (`VmHWM` in `/proc/self/status`) and
//! resets it to the current size when `5` is written to `/proc/self/clear_refs` (Linux 4.0 and
//! later), so the peak of each stage can be told from that of the stages before it. Elsewhere
//! (or where `/proc` is not readable) every value is `None` and the reports say "not
//! measured"; nothing depends on it.
//!
//! Written here rather than taken from a crate: the crates that report memory (`sysinfo`,
//! `memory-stats`) give the current size, not the peak, and cannot reset it; a counting global
//! allocator (`peak_alloc`) would see the heap only, not what the user's machine runs out of,
//! and cost every allocation. These are a dozen lines over two kernel files.

/// The process's peak resident memory since it started or since the last
/// [`reset_peak_rss`], in bytes (None where the platform does not tell).
pub fn peak_rss_bytes() -> Option<u64> {
    status_kib("VmHWM:").map(|kib| kib * 1024)
}

/// The process's current resident memory, in bytes (None where the platform does not tell).
pub fn rss_bytes() -> Option<u64> {
    status_kib("VmRSS:").map(|kib| kib * 1024)
}

/// Resets the peak to the current resident memory, so the next [`peak_rss_bytes`] is the peak
/// of what runs in between. Returns whether the platform allowed it (if not, the next peak is
/// still a true peak, only over a longer time).
pub fn reset_peak_rss() -> bool {
    cfg!(target_os = "linux") && std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Bytes as MB (10^6), the unit of the reports' `peak_rss_mb`.
pub fn mb(bytes: u64) -> f64 {
    bytes as f64 / 1e6
}

/// The peak over a span of work in which others may reset it (a stage resets it when it
/// starts, to tell its own peak): sampled before each such reset and folded together.
#[derive(Clone, Copy, Debug, Default)]
pub struct PeakRss(Option<u64>);

impl PeakRss {
    /// Starts a span: the peak is reset to the current size and that is the first sample.
    pub fn start() -> PeakRss {
        reset_peak_rss();
        PeakRss(peak_rss_bytes())
    }

    /// Folds in the peak so far (call before anything that resets it, and at the end).
    pub fn sample(&mut self) {
        self.fold(peak_rss_bytes());
    }

    /// Folds in a peak measured elsewhere (a nested stage's).
    pub fn fold(&mut self, bytes: Option<u64>) {
        self.0 = match (self.0, bytes) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
    }

    /// The peak of the span, bytes.
    pub fn bytes(&self) -> Option<u64> {
        self.0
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
    fn the_peak_sees_memory_that_was_touched_and_freed_and_a_reset_starts_it_again() {
        // The kernel's counters lag by a few pages per thread, and each read allocates: the
        // comparisons allow 16 MB.
        let slack = 16 << 20;
        let before = peak_rss_bytes().expect("Linux reports VmHWM");
        let current = rss_bytes().expect("Linux reports VmRSS");
        assert!(
            before + slack >= current,
            "peak {before} below current {current}"
        );
        // 256 MB touched page by page, then freed: the peak keeps it, the current size does
        // not. Other tests run beside this one, so only what this test itself holds is sure.
        let size = 256 << 20;
        let mut block = vec![0u8; size];
        for i in (0..size).step_by(4096) {
            block[i] = 1;
        }
        let touched: usize = block.iter().step_by(4096).map(|&b| b as usize).sum();
        let held = rss_bytes().expect("VmRSS");
        drop(block);
        let peak = peak_rss_bytes().expect("VmHWM");
        assert_eq!(touched, size / 4096);
        assert!(held >= size as u64, "resident {held} while holding {size}");
        assert!(
            peak + slack >= held,
            "peak {peak} below the resident {held} seen before it"
        );
        // The reset brings the peak down to (about) the current size.
        if reset_peak_rss() {
            let now = rss_bytes().expect("VmRSS");
            let reset = peak_rss_bytes().expect("VmHWM");
            assert!(reset < peak, "reset peak {reset} not below {peak}");
            assert!(
                reset + slack >= now,
                "reset peak {reset} below current {now}"
            );
        }
    }

    #[test]
    fn a_span_keeps_the_largest_peak_folded_into_it() {
        let mut p = PeakRss::default();
        assert_eq!(p.bytes(), None);
        p.fold(Some(5));
        p.fold(None);
        p.fold(Some(3));
        assert_eq!(p.bytes(), Some(5));
        p.fold(Some(9));
        assert_eq!(p.bytes(), Some(9));
    }

    #[test]
    fn megabytes_are_millions_of_bytes() {
        assert_eq!(mb(2_500_000), 2.5);
    }
}
