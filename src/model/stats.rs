//! Summary statistics of a recording: missing fractions, gaps, dead markers.

use super::index::MarkerIndex;
use super::recording::Recording;
use serde::Serialize;

/// Missing-data figures of one marker.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MarkerStats {
    pub missing_frames: usize,
    pub missing_fraction: f64,
    /// Number of runs of missing frames.
    pub gaps: usize,
    /// Length of the longest run of missing frames.
    pub longest_gap_frames: usize,
}

/// Runs of missing samples of one marker, as `(first_frame, length)`.
pub fn gaps(rec: &Recording, marker: MarkerIndex) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for f in 0..rec.frames() {
        match (rec.is_valid(f, marker), start) {
            (false, None) => start = Some(f),
            (true, Some(s)) => {
                out.push((s, f - s));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, rec.frames() - s));
    }
    out
}

pub fn marker_stats(rec: &Recording, marker: MarkerIndex) -> MarkerStats {
    let g = gaps(rec, marker);
    let missing: usize = g.iter().map(|(_, l)| l).sum();
    MarkerStats {
        missing_frames: missing,
        missing_fraction: if rec.frames() == 0 {
            0.0
        } else {
            missing as f64 / rec.frames() as f64
        },
        gaps: g.len(),
        longest_gap_frames: g.iter().map(|(_, l)| *l).max().unwrap_or(0),
    }
}

/// Fraction of all samples of the given markers that are missing.
pub fn missing_fraction(rec: &Recording, markers: &[MarkerIndex]) -> f64 {
    let total = rec.frames() * markers.len();
    if total == 0 {
        return 0.0;
    }
    let missing: usize = (0..rec.frames())
        .map(|f| markers.iter().filter(|&&m| !rec.is_valid(f, m)).count())
        .sum();
    missing as f64 / total as f64
}

/// Number of samples without a value, over all markers and frames.
pub fn missing_samples(rec: &Recording) -> usize {
    rec.provenance_all()
        .iter()
        .filter(|p| !p.has_value())
        .count()
}

/// Share of the frames in which a marker is measured (0 for a recording without frames).
pub fn measured_fraction(rec: &Recording, m: MarkerIndex) -> f64 {
    share(rec, |f| rec.provenance(f, m).is_measured())
}

/// Share of the frames in which a marker has a value: measured, filled or replaced.
pub fn valid_fraction(rec: &Recording, m: MarkerIndex) -> f64 {
    share(rec, |f| rec.is_valid(f, m))
}

fn share(rec: &Recording, pick: impl Fn(usize) -> bool) -> f64 {
    if rec.frames() == 0 {
        return 0.0;
    }
    (0..rec.frames()).filter(|&f| pick(f)).count() as f64 / rec.frames() as f64
}

/// The one definition of a dead marker: measured in less than `dead_fraction` of a block's
/// frames (the model's `rigid.dead_fraction`, 10 % by default). Too few observations to
/// learn where it sits, so the stages over several blocks take its place from elsewhere.
pub fn is_dead(rec: &Recording, m: MarkerIndex, dead_fraction: f64) -> bool {
    measured_fraction(rec, m) < dead_fraction
}

/// Markers dead in a recording ([`is_dead`]).
pub fn dead_markers(rec: &Recording, dead_fraction: f64) -> Vec<MarkerIndex> {
    (0..rec.markers())
        .map(MarkerIndex)
        .filter(|&m| is_dead(rec, m, dead_fraction))
        .collect()
}

/// Share of the frames in which every one of `markers` has a value (a complete body).
pub fn complete_share(rec: &Recording, markers: &[MarkerIndex]) -> f64 {
    share(rec, |f| markers.iter().all(|&m| rec.is_valid(f, m)))
}

/// Half the frames: a marker seen (or holding a value) in at least this share of a
/// recording is one to learn from or score against (the PCA's markers, the learned stage's
/// donors and targets, the truth of validation); one missing in more is one to recover.
pub const HALF: f64 = 0.5;

/// Median over frames of the largest per-axis extent of the valid points, in the slice's
/// own unit. Used to guess a file's length unit before conversion.
pub fn median_frame_extent(positions: &[[f32; 3]], markers: usize) -> f64 {
    if markers == 0 {
        return f64::NAN;
    }
    let frames = positions.len() / markers;
    let step = frames.div_ceil(2000).max(1);
    let mut ext: Vec<f64> = (0..frames)
        .step_by(step)
        .filter_map(|f| {
            let pts = positions[f * markers..(f + 1) * markers]
                .iter()
                .filter(|p| p.iter().all(|v| v.is_finite()) && *p != &[0.0; 3]);
            let mut lo = [f64::INFINITY; 3];
            let mut hi = [f64::NEG_INFINITY; 3];
            let mut n = 0;
            for p in pts {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k] as f64);
                    hi[k] = hi[k].max(p[k] as f64);
                }
                n += 1;
            }
            (n >= 2).then(|| (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max))
        })
        .collect();
    median(&mut ext).unwrap_or(f64::NAN)
}

/// The value at quantile `q` (0..1, nearest rank) of values sorted ascending; `None` when
/// empty.
pub fn quantile_sorted<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    (!sorted.is_empty()).then(|| sorted[((sorted.len() - 1) as f64 * q).round() as usize])
}

/// The median (the upper one for an even count), reordering `values`; `None` when empty.
pub fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    Some(values[mid])
}

/// A robust centre and spread of `values`: the median and 1.4826 x the median absolute
/// deviation (the standard deviation, for normal data, that outliers do not move). None
/// when empty.
pub fn robust_spread(values: &[f64]) -> Option<(f64, f64)> {
    robust_spread_of(values.to_vec())
}

/// [`robust_spread`] of values the caller no longer needs, in their own buffer (no copies
/// of a long series).
pub fn robust_spread_of(mut v: Vec<f64>) -> Option<(f64, f64)> {
    let med = median(&mut v)?;
    for x in v.iter_mut() {
        *x = (*x - med).abs();
    }
    Some((med, 1.4826 * median(&mut v)?))
}

/// A distance learned from the data: its robust centre and spread (see [`robust_spread`])
/// and the range it kept on all but `share` of the samples at each end. A posture that
/// holds for a while (an arm raised for a fifth of the recording) lies inside the range; an
/// LED jump, a few samples far outside it, does not.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Envelope {
    pub median: f64,
    pub spread: f64,
    pub lo: f64,
    pub hi: f64,
}

impl Envelope {
    /// None when `values` is empty.
    pub fn learn(values: &[f64], share: f64) -> Option<Envelope> {
        let (median, spread) = robust_spread(values)?;
        // The two order statistics by selection, not a sort of the whole series (an hour's
        // distances are 1.7 million: the outlier stage on an hour 7.3-7.9 -> 5.7-6.3 s).
        let mut v = values.to_vec();
        let last = v.len() - 1;
        let mut at = |q: f64| {
            let i = ((q * last as f64).round() as usize).min(last);
            *v.select_nth_unstable_by(i, f64::total_cmp).1
        };
        let (lo, hi) = (at(share), at(1.0 - share));
        Some(Envelope {
            median,
            spread,
            lo,
            hi,
        })
    }

    /// Whether the spread is at most `ratio` of the distance (a shoulder to the torso: yes;
    /// an elbow to the torso's centroid, which follows the posture: no).
    pub fn is_stable(&self, ratio: f64) -> bool {
        self.spread <= ratio * self.median
    }

    /// Whether `x` lies outside the range by more than `k` spreads and `floor`.
    pub fn outside(&self, x: f64, k: f64, floor: f64) -> bool {
        let tol = (k * self.spread).max(floor);
        x < self.lo - tol || x > self.hi + tol
    }
}

/// The state of a marker over a span of frames, worst first: what the coverage strip shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
#[repr(u8)]
pub enum Coverage {
    Measured = 0,
    Filled = 1,
    /// Removed as an outlier (and not filled again).
    Outlier = 2,
    Missing = 3,
}

/// Coverage reduced to `columns` spans of frames per marker (row-major, marker by marker):
/// each cell is the worst state of any sample in its span, so a one-frame gap in an hour
/// still shows. One pass over the provenance array.
pub fn coverage(rec: &Recording, columns: usize) -> Vec<Coverage> {
    use super::ProvenanceKind;
    let (frames, markers) = (rec.frames(), rec.markers());
    let columns = columns.max(1);
    let mut out = vec![Coverage::Measured; markers * columns];
    if frames == 0 {
        return out;
    }
    for f in 0..frames {
        let c = (f * columns / frames).min(columns - 1);
        for (m, p) in rec.frame_provenance(f).iter().enumerate() {
            let state = match p.kind() {
                ProvenanceKind::Measured => Coverage::Measured,
                ProvenanceKind::Filled(_) | ProvenanceKind::Replaced(_) => Coverage::Filled,
                ProvenanceKind::Removed(_) => Coverage::Outlier,
                ProvenanceKind::Missing => Coverage::Missing,
            };
            let cell = &mut out[m * columns + c];
            if state > *cell {
                *cell = state;
            }
        }
    }
    out
}

/// A marker's coordinate `axis` (0-2, mm) over `frames`, reduced for drawing to at most two
/// points (the minimum and the maximum, in time order) per bucket of `buckets`; None ends a
/// run of valid samples (a gap). Plots of an hour stay a few thousand points.
pub fn envelope(
    rec: &Recording,
    marker: MarkerIndex,
    axis: usize,
    frames: std::ops::Range<usize>,
    buckets: usize,
) -> Vec<Option<(usize, f32)>> {
    let (lo, hi) = (frames.start.min(rec.frames()), frames.end.min(rec.frames()));
    let mut out = Vec::new();
    if lo >= hi || axis > 2 {
        return out;
    }
    let per = (hi - lo).div_ceil(buckets.max(1)).max(1);
    let mut gap = true;
    for start in (lo..hi).step_by(per) {
        let end = (start + per).min(hi);
        let mut min: Option<(usize, f32)> = None;
        let mut max: Option<(usize, f32)> = None;
        for f in start..end {
            if let Some(p) = rec.position_mm(f, marker) {
                let v = p[axis];
                if min.is_none_or(|(_, m)| v < m) {
                    min = Some((f, v));
                }
                if max.is_none_or(|(_, m)| v > m) {
                    max = Some((f, v));
                }
            }
        }
        match (min, max) {
            (Some(a), Some(b)) => {
                let (first, second) = if a.0 <= b.0 { (a, b) } else { (b, a) };
                out.push(Some(first));
                if second.0 != first.0 {
                    out.push(Some(second));
                }
                gap = false;
            }
            _ => {
                if !gap {
                    out.push(None);
                    gap = true;
                }
            }
        }
    }
    out
}

/// A marker's speed (mm/s, between consecutive measured or filled samples) over `frames`,
/// the maximum per bucket of `buckets`; None ends a run (a bucket without two consecutive
/// samples). Peaks survive the reduction: an LED jump shows as a spike at any zoom.
pub fn speed_envelope(
    rec: &Recording,
    marker: MarkerIndex,
    frames: std::ops::Range<usize>,
    buckets: usize,
) -> Vec<Option<(usize, f32)>> {
    let (lo, hi) = (frames.start.min(rec.frames()), frames.end.min(rec.frames()));
    let mut out = Vec::new();
    if lo + 1 >= hi {
        return out;
    }
    let rate = rec.rate_hz() as f32;
    let per = (hi - lo).div_ceil(buckets.max(1)).max(1);
    let mut gap = true;
    for start in (lo..hi - 1).step_by(per) {
        let end = (start + per).min(hi - 1);
        let mut best: Option<(usize, f32)> = None;
        for f in start..end {
            if let (Some(a), Some(b)) = (rec.position_mm(f, marker), rec.position_mm(f + 1, marker))
            {
                let d =
                    ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
                let v = d * rate;
                if best.is_none_or(|(_, m)| v > m) {
                    best = Some((f, v));
                }
            }
        }
        match best {
            Some(b) => {
                out.push(Some(b));
                gap = false;
            }
            None if !gap => {
                out.push(None);
                gap = true;
            }
            None => {}
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{LengthUnit, SourceInfo};

    #[test]
    fn gaps_and_dead() {
        let n = f32::NAN;
        // 2 markers x 6 frames; marker 0 has gaps [1,2] and [5]; marker 1 is dead.
        let xs = [1.0, n, n, 1.0, 1.0, n];
        let pos = xs
            .iter()
            .flat_map(|&x| [[x, 0.0, 0.0], [n, n, n]])
            .collect();
        let rec = Recording::from_positions_mm(
            10.0,
            vec!["a".into(), "b".into()],
            pos,
            SourceInfo::new("t", LengthUnit::Millimetres),
        )
        .unwrap();
        assert_eq!(gaps(&rec, MarkerIndex(0)), vec![(1, 2), (5, 1)]);
        let s = marker_stats(&rec, MarkerIndex(0));
        assert_eq!(s.longest_gap_frames, 2);
        assert_eq!(s.gaps, 2);
        assert!((s.missing_fraction - 0.5).abs() < 1e-12);
        assert_eq!(dead_markers(&rec, 0.1), vec![MarkerIndex(1)]);
        // Dead: measured in less than the given share of frames.
        assert_eq!(measured_fraction(&rec, MarkerIndex(0)), 0.5);
        assert!(!is_dead(&rec, MarkerIndex(0), 0.5) && is_dead(&rec, MarkerIndex(0), 0.51));
        assert_eq!(valid_fraction(&rec, MarkerIndex(1)), 0.0);
        assert_eq!(complete_share(&rec, &[MarkerIndex(0)]), 0.5);
        assert!((missing_fraction(&rec, &[MarkerIndex(0), MarkerIndex(1)]) - 0.75).abs() < 1e-12);
    }

    #[test]
    fn extent() {
        let pos = vec![[0.0, 0.0, 0.1], [0.3, 0.2, 1.8], [0.0, 0.0, 0.0]];
        assert!((median_frame_extent(&pos, 3) - 1.7).abs() < 1e-6);
    }

    #[test]
    fn coverage_keeps_the_worst_state_and_envelope_the_extremes_and_gaps() {
        use crate::model::{FillMethod, Provenance};
        let n = f32::NAN;
        let xs = [1.0, 5.0, n, 2.0, 9.0, 3.0, 4.0, 0.0];
        let pos = xs.iter().map(|&x| [x, 0.0, 0.0]).collect();
        let mut rec = Recording::for_test(100.0, vec!["a".into()], pos);
        rec.set(
            5,
            MarkerIndex(0),
            [3.0, 0.0, 0.0],
            Provenance::filled(FillMethod::SamePosture),
        );
        // Two columns of four frames: a missing sample in the first, a filled in the second.
        assert_eq!(coverage(&rec, 2), vec![Coverage::Missing, Coverage::Filled]);
        assert_eq!(coverage(&rec, 8)[0], Coverage::Measured);
        // Buckets of four: min and max in time order.
        let e = envelope(&rec, MarkerIndex(0), 0, 0..8, 2);
        assert_eq!(
            e,
            vec![
                Some((0, 1.0)),
                Some((1, 5.0)),
                Some((4, 9.0)),
                Some((7, 0.0))
            ]
        );
        // One sample per bucket: the gap breaks the line.
        let e = envelope(&rec, MarkerIndex(0), 0, 0..4, 100);
        assert_eq!(
            e,
            vec![Some((0, 1.0)), Some((1, 5.0)), None, Some((3, 2.0))]
        );
    }

    #[test]
    fn speed_keeps_the_peak_of_each_bucket() {
        let xs = [0.0, 1.0, 2.0, 12.0, 13.0, 14.0];
        let pos = xs.iter().map(|&x| [x, 0.0, 0.0]).collect();
        let rec = Recording::for_test(100.0, vec!["a".into()], pos);
        // Steps of 1 mm at 100 Hz are 100 mm/s; the 10 mm jump is 1000 mm/s.
        let v = speed_envelope(&rec, MarkerIndex(0), 0..6, 1);
        assert_eq!(v, vec![Some((2, 1000.0))]);
        let v = speed_envelope(&rec, MarkerIndex(0), 0..6, 10);
        assert_eq!(v.len(), 5);
        assert_eq!(v[0], Some((0, 100.0)));
    }
}
