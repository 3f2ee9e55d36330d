//! The clamp stage: every fill held within the distances the recording shows to be stable
//! (after Tits et al. 2018, who clamp their averaged estimate to the confidence intervals of
//! the distances to neighbouring markers).
//!
//! For every pair of markers, the robust spread (1.4826 x MAD) of their distance over the
//! frames where both were measured. A pair is a bound where that spread is at most
//! `clamp.max_spread_mm` (segment lengths, a cluster's markers; not a distance that follows
//! posture): each marker lies within `clamp.quantile` of the pair's measured distances plus
//! `clamp.margin_mm` of the other. A filled or replaced sample is moved onto the intersection
//! of the balls around the partners measured in its frame, by cyclic projection, and left as
//! it was where they have no common point (a partner's undetected jump). Only the upper bound
//! is used: balls are convex, so each projection can only bring the sample nearer any point
//! inside them, the truth included wherever it keeps its distances, and a fill is never moved
//! away from such a truth. (The lower bound would make the set non-convex, and a quantile
//! of the spread alone cut off the rare postures: HDM05's forearm at full reach lay 30-55 mm
//! beyond the 99.9 % distance to the torso and feet, pairs whose spread is large.)
//!
//! The expected-error pass holds its PCA candidate to the same bounds (`clamp_point`), so
//! that what it compares is what it would write.

use crate::engine::measured_position;
use crate::engine::stage::{
    BlockAt, BlockContext, BlockStage, Report, Run, Section, Stage, StageError, Table, check, same,
};
use crate::model::marker_model::ClampParams;
use crate::model::stats::{median, quantile_sorted, robust_spread};
use crate::model::{MarkerIndex, Recording};
use nalgebra::Point3;
use rayon::prelude::*;
use serde::Serialize;

pub static STAGE: Stage = Stage {
    name: "clamp",
    title: "every fill held within the distances the recording shows to be stable",
    help: "Pairs of markers whose distance varies by at most clamp.max_spread_mm (robust spread over the measured frames: segment lengths, a cluster's markers) bound each other: within the clamp.quantile of their measured distances plus clamp.margin_mm. Every filled or replaced sample is moved onto the balls around its partners measured in that frame (never away from a true position that keeps the bounds); fills whose partners have no common point stay.",
    writes: &[],
    params: &["clamp"],
    report_key: "clamp",
    keeps_rigid: false,
    keeps_measured: true,
    run: Run::Block(&Clamp),
};

struct Clamp;

/// At most this many frames, evenly spread, estimate the distances (an hour at 480 Hz has
/// 1.7 million; a quantile of 0.999 needs a few thousand).
const FRAMES: usize = 4000;
/// A pair's distance needs this many frames where both were measured.
const MIN_FRAMES: usize = 100;
/// The cyclic projection stops after this many sweeps, or when no ball is left by more than
/// [`TOLERANCE_MM`]; a sample still outside one then (the balls have no common point) stays.
const SWEEPS: usize = 30;
const TOLERANCE_MM: f64 = 0.01;

/// One marker's bound to another: within `radius_mm` of it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bound {
    pub partner: MarkerIndex,
    pub radius_mm: f64,
}

/// The bounds of the first `n` markers (index: marker), from the measured frames of `rec`.
pub fn stable_bounds(rec: &Recording, n: usize, p: &ClampParams) -> Vec<Vec<Bound>> {
    let step = rec.frames().div_ceil(FRAMES).max(1);
    let frames: Vec<usize> = (0..rec.frames()).step_by(step).collect();
    let pairs: Vec<Vec<(usize, f64)>> = (0..n)
        .into_par_iter()
        .map(|i| {
            (i + 1..n)
                .filter_map(|j| {
                    let mut d: Vec<f64> = frames
                        .iter()
                        .filter_map(|&f| {
                            let a = measured_position(rec, f, MarkerIndex(i))?;
                            let b = measured_position(rec, f, MarkerIndex(j))?;
                            Some((a - b).norm())
                        })
                        .collect();
                    if d.len() < MIN_FRAMES {
                        return None;
                    }
                    let (_, spread) = robust_spread(&d)?;
                    if spread > p.max_spread_mm {
                        return None;
                    }
                    d.sort_by(f64::total_cmp);
                    let q = quantile_sorted(&d, p.quantile)?;
                    q.is_finite().then_some((j, q + p.margin_mm))
                })
                .collect()
        })
        .collect();
    let mut out = vec![Vec::new(); n];
    for (i, row) in pairs.into_iter().enumerate() {
        for (j, radius_mm) in row {
            out[i].push(Bound {
                partner: MarkerIndex(j),
                radius_mm,
            });
            out[j].push(Bound {
                partner: MarkerIndex(i),
                radius_mm,
            });
        }
    }
    out
}

/// `x` (a value for a marker with `bounds` at frame `f` of `rec`) moved onto the balls of
/// the partners measured there; None where it keeps them already, no partner is measured,
/// or the balls have no common point.
pub fn clamp_point(rec: &Recording, f: usize, bounds: &[Bound], x: [f32; 3]) -> Option<[f32; 3]> {
    let balls: Vec<(Point3<f64>, f64)> = bounds
        .iter()
        .filter_map(|b| Some((measured_position(rec, f, b.partner)?, b.radius_mm)))
        .collect();
    let start = Point3::new(x[0] as f64, x[1] as f64, x[2] as f64);
    let mut y = start;
    for _ in 0..SWEEPS {
        let mut worst = 0.0f64;
        for (c, r) in &balls {
            let v = y - c;
            let d = v.norm();
            if d > *r {
                worst = worst.max(d - r);
                y = c + v * (r / d);
            }
        }
        if worst <= TOLERANCE_MM {
            return ((y - start).norm() > TOLERANCE_MM)
                .then(|| [y.x as f32, y.y as f32, y.z as f32]);
        }
    }
    None
}

/// Every filled or replaced sample of `rec` (first `bounds.len()` markers) that
/// [`clamp_point`] moves: (frame, marker, new value, distance moved mm).
pub fn clamps(rec: &Recording, bounds: &[Vec<Bound>]) -> Vec<(usize, MarkerIndex, [f32; 3], f32)> {
    (0..rec.frames())
        .into_par_iter()
        .flat_map_iter(|f| {
            bounds.iter().enumerate().filter_map(move |(m, bs)| {
                let mi = MarkerIndex(m);
                let p = rec.provenance(f, mi);
                if bs.is_empty() || p.is_measured() || !p.has_value() {
                    return None;
                }
                let x = rec.position_mm(f, mi)?;
                let y = clamp_point(rec, f, bs, x)?;
                let moved = (0..3).map(|k| (y[k] - x[k]).powi(2)).sum::<f32>().sqrt();
                Some((f, mi, y, moved))
            })
        })
        .collect()
}

/// What the clamp stage did to one marker.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct ClampMarkerReport {
    /// 1-based.
    pub marker: usize,
    pub label: String,
    /// The markers bounding it, 1-based.
    pub bounded_by: Vec<usize>,
    /// Fills (and replacements) moved, and by how much (median, largest), mm.
    pub moved: usize,
    pub median_moved_mm: Option<f64>,
    pub max_moved_mm: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct ClampReport {
    pub markers: Vec<ClampMarkerReport>,
}

impl Report for ClampReport {
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    fn sections(&self, _: BlockAt) -> Vec<Section> {
        let moved: Vec<&ClampMarkerReport> = self.markers.iter().filter(|m| m.moved > 0).collect();
        if moved.is_empty() {
            return vec![Section::Line(
                "clamp: every fill within its stable distances".into(),
            )];
        }
        let mut t = Table::new(&["clamped", "fills moved", "median mm", "largest mm"]);
        let mm = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1}"));
        for m in moved {
            t.row(
                vec![
                    format!("{} {}", m.marker, m.label),
                    m.moved.to_string(),
                    mm(m.median_moved_mm),
                    mm(m.max_moved_mm),
                ],
                None,
            );
        }
        vec![Section::Table(t)]
    }

    fn merge(&mut self, later: &dyn Report) -> bool {
        same::<ClampReport>(later).is_some_and(|l| {
            self.markers.extend(l.markers.iter().cloned());
            true
        })
    }
}

impl BlockStage for Clamp {
    fn run(&self, rec: &mut Recording, cx: &BlockContext) -> Result<Box<dyn Report>, StageError> {
        let p = &cx.model.params.clamp;
        if !p.enabled {
            return Ok(Box::new(ClampReport::default()));
        }
        check(cx.control)?;
        cx.control.progress(0.0, "clamp: stable distances");
        let n = cx.model.marker_count.min(rec.markers());
        let bounds = stable_bounds(rec, n, p);
        check(cx.control)?;
        let moves = clamps(rec, &bounds);
        let mut per: Vec<Vec<f64>> = vec![Vec::new(); n];
        let mut kept = Vec::new();
        for &(f, m, y, moved) in &moves {
            // A stage's own estimate of the fill (self-tested stages) stays with it: the
            // clamp brings a fill no farther from the truth.
            if let Some(e) = rec.expected_error_mm(f, m) {
                kept.push((f, m, e));
            }
            let pr = rec.provenance(f, m);
            rec.set(f, m, y, pr);
            per[m.0].push(moved as f64);
        }
        rec.give_expected_errors_mm(kept);
        let markers = per
            .into_iter()
            .enumerate()
            .map(|(m, mut v)| ClampMarkerReport {
                marker: m + 1,
                label: cx.model.label(MarkerIndex(m)),
                bounded_by: bounds[m].iter().map(|b| b.partner.one_based()).collect(),
                moved: v.len(),
                median_moved_mm: median(&mut v),
                max_moved_mm: v.iter().copied().reduce(f64::max),
            })
            .collect();
        Ok(Box::new(ClampReport { markers }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{FillMethod, MarkerModel, Provenance};

    fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
        (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f32>().sqrt()
    }

    #[test]
    fn a_fill_off_its_segment_comes_back_and_none_moves_away_from_the_truth() {
        let truth = crate::demo::truth(20.0, 3);
        let p = ClampParams::default();
        let bounds = stable_bounds(&truth, 32, &p);
        // The left elbow (12, non-rigid) is bounded by its hand, not by every marker.
        let elbow = MarkerIndex(11);
        assert!(!bounds[elbow.0].is_empty());
        assert!(bounds[elbow.0].len() < 31, "{:?}", bounds[elbow.0]);
        // Fills of the elbow pushed off by 80 mm in various directions over many frames.
        let mut rec = truth.clone();
        let dirs = [
            [1.0f32, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.6, -0.8, 0.0],
        ];
        let frames: Vec<usize> = (1000..9000).step_by(97).collect();
        for (i, &f) in frames.iter().enumerate() {
            let t = truth.position_mm(f, elbow).unwrap();
            let d = dirs[i % dirs.len()];
            let x = [t[0] + 80.0 * d[0], t[1] + 80.0 * d[1], t[2] + 80.0 * d[2]];
            rec.set(f, elbow, x, Provenance::filled(FillMethod::GlobalPca));
        }
        let moves = clamps(&rec, &bounds);
        assert!(
            moves.len() * 2 > frames.len(),
            "{} of {} moved",
            moves.len(),
            frames.len()
        );
        for &(f, m, y, _) in &moves {
            assert_eq!(m, elbow);
            let t = truth.position_mm(f, m).unwrap();
            let before = distance(rec.position_mm(f, m).unwrap(), t);
            assert!(
                distance(y, t) <= before + 1e-3,
                "frame {f}: moved away from the truth"
            );
        }
        let mut after: Vec<f32> = moves
            .iter()
            .map(|&(f, m, y, _)| distance(y, truth.position_mm(f, m).unwrap()))
            .collect();
        after.sort_by(f32::total_cmp);
        assert!(
            after[after.len() / 2] < 60.0,
            "median {} mm",
            after[after.len() / 2]
        );
        // Measured samples and the truth's own fills-free frames are left alone.
        assert!(clamps(&truth, &bounds).is_empty());
    }

    #[test]
    fn balls_without_a_common_point_leave_the_fill_and_the_stage_can_be_off() {
        let truth = crate::demo::truth(10.0, 3);
        let p = ClampParams::default();
        let bounds = stable_bounds(&truth, 32, &p);
        let m = MarkerIndex(0); // a head marker: its head partners bound it
        let b = &bounds[m.0];
        assert!(b.len() >= 2);
        // Two partners moved far apart: no point is within both balls.
        let mut rec = truth.clone();
        let f = 2000;
        let (j, k) = (b[0].partner, b[1].partner);
        let pj = rec.position_mm(f, j).unwrap();
        rec.set(f, j, [pj[0] + 3000.0, pj[1], pj[2]], Provenance::MEASURED);
        let pk = rec.position_mm(f, k).unwrap();
        rec.set(f, k, [pk[0] - 3000.0, pk[1], pk[2]], Provenance::MEASURED);
        let x = rec.position_mm(f, m).unwrap();
        assert_eq!(clamp_point(&rec, f, b, [x[0] + 50.0, x[1], x[2]]), None);
        // Off: nothing moves.
        let mut model = MarkerModel::audiomaze32();
        model.params.clamp.enabled = false;
        let mut rec = truth.clone();
        let t = rec.position_mm(f, m).unwrap();
        rec.set(
            f,
            m,
            [t[0] + 90.0, t[1], t[2]],
            Provenance::filled(FillMethod::Spline),
        );
        let before = rec.clone();
        let mut study = vec![vec![rec]];
        crate::engine::run::run(
            &mut study,
            &model,
            &[&STAGE],
            &crate::engine::stage::Unattended,
        )
        .unwrap();
        assert_eq!(study[0][0].position_mm(f, m), before.position_mm(f, m));
    }
}
