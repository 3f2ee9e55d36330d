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

/// Markers without a single valid sample.
pub fn dead_markers(rec: &Recording) -> Vec<MarkerIndex> {
    (0..rec.markers())
        .map(MarkerIndex)
        .filter(|&m| (0..rec.frames()).all(|f| !rec.is_valid(f, m)))
        .collect()
}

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

/// The median (the upper one for an even count), reordering `values`; `None` when empty.
pub fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    Some(values[mid])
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
        assert_eq!(dead_markers(&rec), vec![MarkerIndex(1)]);
        assert!((missing_fraction(&rec, &[MarkerIndex(0), MarkerIndex(1)]) - 0.75).abs() < 1e-12);
    }

    #[test]
    fn extent() {
        let pos = vec![[0.0, 0.0, 0.1], [0.3, 0.2, 1.8], [0.0, 0.0, 0.0]];
        assert!((median_frame_extent(&pos, 3) - 1.7).abs() < 1e-6);
    }
}
