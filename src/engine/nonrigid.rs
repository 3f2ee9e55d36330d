//! What the three non-rigid stages (`stages::outlier`, `stages::posture`, `stages::pca`) share:
//! their report (one row per non-rigid marker, each stage filling its columns), and the way a
//! run of missing samples is filled from per-frame estimates (estimated over the run and at
//! its two ends, low-passed together, blended onto the values at the ends), which the
//! validation harness calls too.
//!
//! Everything is done in the frame of a reference rigid body (the first body a non-rigid
//! marker names, the torso in both presets), where a joint marker's position depends on the
//! posture only, not on where the person walks.

use super::bodies::BodyPoses;
use super::position;
use super::stage::{BlockAt, BlockContext, Report, Section, StageError, Table, check, same};
use crate::model::marker_model::NonRigidMarker;
use crate::model::{MarkerIndex, Provenance, Recording};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::Serialize;

/// Which non-rigid stages a report covers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NonRigidStages {
    pub outlier: bool,
    pub posture: bool,
    pub pca: bool,
}

/// What the non-rigid stages did to one marker.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct NonRigidMarkerReport {
    /// 1-based marker number.
    pub marker: usize,
    pub label: String,
    pub missing_before: usize,
    /// Samples removed as too far from a connecting body (factor x median distance).
    pub distance_outliers: usize,
    /// Short gaps bridged by spline (outlier stage).
    pub spline_filled: usize,
    /// Samples removed by the same-posture check (z-score of the neighbour distance).
    pub posture_bad: usize,
    pub posture_filled: usize,
    pub pca_filled: usize,
    pub missing_after: usize,
    /// Same-posture donors per repaired frame.
    pub posture_k: Option<usize>,
}

/// The non-rigid stages' report of one block (JSON key `nonrigid`): a row per non-rigid
/// marker of the model, in model order. The stages run one after another merge their rows.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct NonRigidReport {
    pub markers: Vec<NonRigidMarkerReport>,
    /// Principal components kept by the PCA stage, if it ran.
    pub pca_components: Option<usize>,
    #[serde(skip)]
    pub ran: NonRigidStages,
}

impl NonRigidReport {
    /// Rows for `markers` (1-based numbers and labels) with their missing samples now.
    pub fn start(rec: &Recording, markers: &[(MarkerIndex, String)], ran: NonRigidStages) -> Self {
        NonRigidReport {
            markers: markers
                .iter()
                .map(|(m, label)| NonRigidMarkerReport {
                    marker: m.one_based(),
                    label: label.clone(),
                    missing_before: missing_count(rec, *m),
                    ..Default::default()
                })
                .collect(),
            pca_components: None,
            ran,
        }
    }

    /// Records the missing samples left.
    pub fn finish(mut self, rec: &Recording, markers: &[(MarkerIndex, String)]) -> Self {
        for (r, (m, _)) in self.markers.iter_mut().zip(markers) {
            r.missing_after = missing_count(rec, *m);
        }
        self
    }
}

/// Runs a non-rigid stage over a block: its report started (a row per non-rigid marker),
/// `setup` once with the block's body poses (None: nothing to do), then `each` for every
/// non-rigid marker with progress and a cancel check, the report finished.
pub(crate) fn per_marker<S>(
    rec: &mut Recording,
    cx: &BlockContext,
    ran: NonRigidStages,
    setup: impl FnOnce(&Recording, &[BodyPoses], &mut NonRigidReport) -> Option<S>,
    mut each: impl FnMut(&mut Recording, &[BodyPoses], &S, &NonRigidMarker, &mut NonRigidMarkerReport),
) -> Result<Box<dyn Report>, StageError> {
    let model = cx.model;
    if model.non_rigid.is_empty() || rec.frames() == 0 {
        return Ok(Box::new(NonRigidReport {
            ran,
            ..Default::default()
        }));
    }
    let markers = model.non_rigid_labels();
    let mut report = NonRigidReport::start(rec, &markers, ran);
    let poses = cx.poses.get(rec, model);
    let poses = &poses[..];
    if let Some(state) = setup(rec, poses, &mut report) {
        for (i, nr) in model.non_rigid.iter().enumerate() {
            check(cx.control)?;
            cx.control
                .progress(i as f64 / model.non_rigid.len() as f64, &markers[i].1);
            each(rec, poses, &state, nr, &mut report.markers[i]);
        }
    }
    Ok(Box::new(report.finish(rec, &markers)))
}

impl Report for NonRigidReport {
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    fn sections(&self, _: BlockAt) -> Vec<Section> {
        let mut header = vec!["non-rigid", "missing"];
        if self.ran.outlier {
            header.extend(["outliers", "spline"]);
        }
        if self.ran.posture {
            header.extend(["bad pose", "posture"]);
        }
        if self.ran.pca {
            header.push("pca");
        }
        let mut t = Table::new(&header);
        for m in &self.markers {
            let mut cells = vec![
                format!("{} {}", m.marker, m.label),
                format!("{} -> {}", m.missing_before, m.missing_after),
            ];
            if self.ran.outlier {
                cells.extend([m.distance_outliers.to_string(), m.spline_filled.to_string()]);
            }
            if self.ran.posture {
                cells.extend([m.posture_bad.to_string(), m.posture_filled.to_string()]);
            }
            if self.ran.pca {
                cells.push(m.pca_filled.to_string());
            }
            t.row(cells, None);
        }
        vec![Section::Table(t)]
    }

    /// A later stage's rows on the same block: its counts added, its missing samples left.
    fn merge(&mut self, later: &dyn Report) -> bool {
        let Some(later) = same::<NonRigidReport>(later) else {
            return false;
        };
        if later.markers.len() != self.markers.len() {
            return false;
        }
        for (a, b) in self.markers.iter_mut().zip(&later.markers) {
            a.distance_outliers += b.distance_outliers;
            a.spline_filled += b.spline_filled;
            a.posture_bad += b.posture_bad;
            a.posture_filled += b.posture_filled;
            a.pca_filled += b.pca_filled;
            a.missing_after = b.missing_after;
            a.posture_k = b.posture_k.or(a.posture_k);
        }
        self.pca_components = later.pca_components.or(self.pca_components);
        self.ran.outlier |= later.ran.outlier;
        self.ran.posture |= later.ran.posture;
        self.ran.pca |= later.ran.pca;
        true
    }
}

pub(crate) fn missing_count(rec: &Recording, m: MarkerIndex) -> usize {
    (0..rec.frames()).filter(|&f| !rec.is_valid(f, m)).count()
}

/// A run's estimates `est[j]` (frame `a + j`) blended onto the values at `a - 1` and `b`: the
/// offsets value - estimate there (`left`, `right` are the estimates at those frames),
/// interpolated linearly across the run. Without both offsets, the estimates as they are.
pub(crate) fn blend_run(
    rec: &Recording,
    m: MarkerIndex,
    (a, b): (usize, usize),
    (est, left, right): &RunEstimate,
) -> Vec<Option<Point3<f64>>> {
    let off = |f: Option<usize>, e: Option<Point3<f64>>| -> Option<Vector3<f64>> {
        Some(position(rec, f?, m)? - e?)
    };
    let ends = off(a.checked_sub(1), *left).zip(off((b < rec.frames()).then_some(b), *right));
    est.iter()
        .enumerate()
        .map(|(j, e)| {
            let p = (*e)?;
            Some(match ends {
                Some((l, r)) => p + l + (r - l) * ((j + 1) as f64 / (b - a + 1) as f64),
                None => p,
            })
        })
        .collect()
}

/// Low-passes a run's estimates together with those at its two end frames, over each stretch
/// of consecutive estimates (zero phase, at `cutoff_hz`; 0 leaves them): posture donors and
/// PCA projectors change from frame to frame, and unsmoothed a fill steps by several mm
/// between samples (a speed trace shows it as spikes).
pub(crate) fn smooth_run(run: &mut RunEstimate, rate_hz: f64, cutoff_hz: f64) {
    if cutoff_hz <= 0.0 {
        return;
    }
    let (est, left, right) = run;
    let mut seq: Vec<Option<Point3<f64>>> = Vec::with_capacity(est.len() + 2);
    seq.push(*left);
    seq.extend(est.iter().copied());
    seq.push(*right);
    let mut i = 0;
    while i < seq.len() {
        if seq[i].is_none() {
            i += 1;
            continue;
        }
        let start = i;
        while i < seq.len() && seq[i].is_some() {
            i += 1;
        }
        let stretch = &mut seq[start..i];
        // Shorter than a period of the cutoff: too short to filter meaningfully.
        if (stretch.len() as f64) < rate_hz / cutoff_hz {
            continue;
        }
        for k in 0..3 {
            let mut y: Vec<f64> = stretch.iter().flatten().map(|p| p[k]).collect();
            super::interp::lowpass_zero_phase(&mut y, rate_hz, cutoff_hz);
            for (p, v) in stretch.iter_mut().flatten().zip(y) {
                p[k] = v;
            }
        }
    }
    *left = seq[0];
    *right = seq[seq.len() - 1];
    let n = est.len();
    est.copy_from_slice(&seq[1..=n]);
}

/// Missing runs of a marker, as half-open frame ranges.
pub(crate) fn runs_of(rec: &Recording, m: MarkerIndex) -> Vec<(usize, usize)> {
    let series: Vec<Option<()>> = (0..rec.frames())
        .map(|f| rec.is_valid(f, m).then_some(()))
        .collect();
    super::interp::missing_runs(&series)
}

/// Estimates over a run, and at the frames just before and after it.
pub(crate) type RunEstimate = (
    Vec<Option<Point3<f64>>>,
    Option<Point3<f64>>,
    Option<Point3<f64>>,
);

/// The fill of the missing run `a..b` of marker `m` from per-frame estimates
/// (`estimate(frame)`): estimated over the run and at its two end frames, low-passed together
/// at `smooth_hz` ([`smooth_run`]), and blended onto the values at the ends ([`blend_run`]).
/// What the posture and PCA stages apply to a gap, and what validation scores.
pub fn fill_run(
    rec: &Recording,
    m: MarkerIndex,
    (a, b): (usize, usize),
    estimate: &(dyn Fn(usize) -> Option<Point3<f64>> + Sync),
    smooth_hz: f64,
) -> Vec<Option<Point3<f64>>> {
    let mut run: RunEstimate = (
        (a..b).into_par_iter().map(estimate).collect(),
        a.checked_sub(1).and_then(estimate),
        (b < rec.frames()).then(|| estimate(b)).flatten(),
    );
    smooth_run(&mut run, rec.rate_hz(), smooth_hz);
    blend_run(rec, m, (a, b), &run)
}

/// A gap's fill from the recording and the gap (`a..b`): an estimate per frame.
pub type GapFill<'a> = dyn Fn(&Recording, (usize, usize)) -> Vec<Option<Point3<f64>>> + Sync + 'a;

/// Fills every missing run of marker `m` with `fill_gap(rec, run)` (runs in parallel, each
/// on the recording as it was before any of them was written). Returns the samples written.
pub fn fill_runs(
    rec: &mut Recording,
    m: MarkerIndex,
    fill_gap: &GapFill,
    provenance: Provenance,
) -> usize {
    let runs = runs_of(rec, m);
    let fills: Vec<Vec<Option<Point3<f64>>>> = {
        let r: &Recording = rec;
        runs.par_iter().map(|&run| fill_gap(r, run)).collect()
    };
    let mut n = 0;
    for (&(a, _), fill) in runs.iter().zip(fills) {
        for (j, p) in fill.into_iter().enumerate() {
            if let Some(p) = p {
                rec.set(a + j, m, [p.x as f32, p.y as f32, p.z as f32], provenance);
                n += 1;
            }
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};
    use crate::engine::stage::{BlockAt, Unattended};
    use crate::engine::stages::within::correct_within;
    use crate::engine::stages::{outlier, pca, posture, spike};
    use crate::model::stats::median;
    use crate::model::{FillMethod, MarkerModel};

    /// The three non-rigid stages over one block, with their merged report.
    fn correct_nonrigid(rec: &Recording, model: &MarkerModel) -> (Recording, NonRigidReport) {
        let mut study = vec![vec![rec.clone()]];
        let r = crate::engine::run::run(
            &mut study,
            model,
            &[&outlier::STAGE, &posture::STAGE, &pca::STAGE],
            &Unattended,
        )
        .unwrap();
        let report = r
            .get::<NonRigidReport>("nonrigid", BlockAt::default())
            .unwrap()
            .clone();
        (study.remove(0).remove(0), report)
    }

    fn error_mm(a: [f32; 3], b: [f32; 3]) -> f64 {
        (0..3)
            .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn filled_trajectories_do_not_step_more_than_the_truth() {
        let demo = generate(&DemoConfig {
            seconds: 30.0,
            seed: 9,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let (rigid, _) = correct_within(&demo.recording, &model);
        // Steps of more than 10 mm between consecutive samples (4.8 m/s at 480 Hz).
        let steps = |r: &Recording, m: MarkerIndex| {
            (1..r.frames())
                .filter(|&f| match (r.position_mm(f - 1, m), r.position_mm(f, m)) {
                    (Some(a), Some(b)) => error_mm(a, b) > 10.0,
                    _ => false,
                })
                .count()
        };
        let run = |smooth_hz: f64| {
            let mut model = model.clone();
            model.params.posture.smooth_hz = smooth_hz;
            correct_nonrigid(&rigid, &model).0
        };
        let (smoothed, raw) = (run(10.0), run(0.0));
        let knee = MarkerIndex(27);
        let (t, s, r) = (
            steps(&demo.truth, knee),
            steps(&smoothed, knee),
            steps(&raw, knee),
        );
        eprintln!("left knee steps > 10 mm: truth {t}, smoothed {s}, unsmoothed {r}");
        assert!(
            s <= t + 5,
            "smoothed fills step: {s} against {t} in the truth"
        );
        assert!(s <= r, "smoothing added steps: {s} > {r}");
    }

    #[test]
    fn the_stages_repair_non_rigid_markers_close_to_the_truth() {
        let demo = generate(&DemoConfig {
            seconds: 60.0,
            seed: 8,
            jumps_per_minute: 20.0,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        // As correct runs them: LED jumps found by their steps first, then the rigid bodies.
        let mut spiked = vec![vec![demo.recording.clone()]];
        crate::engine::run::run(&mut spiked, &model, &[&spike::STAGE], &Unattended).unwrap();
        let (rigid, _) = correct_within(&spiked[0][0], &model);
        let (out, report) = correct_nonrigid(&rigid, &model);
        let mut by_stage: Vec<(FillMethod, Vec<f64>)> =
            [FillMethod::Spline, FillMethod::SamePosture, FillMethod::Pca]
                .into_iter()
                .map(|s| (s, Vec::new()))
                .collect();
        let mut flagged_measured = Vec::new();
        for nr in &model.non_rigid {
            let m = nr.marker;
            for f in 0..out.frames() {
                let Some(t) = demo.truth.position_mm(f, m) else {
                    continue;
                };
                let p = out.provenance(f, m);
                for (s, e) in &mut by_stage {
                    if p == Provenance::filled(*s) {
                        e.push(error_mm(out.position_mm(f, m).unwrap(), t));
                    }
                }
                // Measured samples the stages replaced: how far the measurement was.
                if !p.is_measured() && rigid.provenance(f, m).is_measured() {
                    flagged_measured.push(error_mm(rigid.position_mm(f, m).unwrap(), t));
                }
            }
        }
        for (s, e) in &mut by_stage {
            let med = median(e).unwrap_or(f64::NAN);
            eprintln!(
                "{}: {} samples, median error {med:.1} mm",
                s.name(),
                e.len()
            );
        }
        let posture = &mut by_stage[1].1;
        assert!(posture.len() > 1000, "{} posture fills", posture.len());
        let med = median(posture).unwrap();
        assert!(med < 15.0, "same-posture fills: median {med:.1} mm");
        // Every LED jump on a non-rigid marker that the demo made is caught by one check
        // (the spike stage or a distance).
        let input = &demo.recording;
        let jump_samples: Vec<(usize, MarkerIndex)> = (0..input.frames())
            .flat_map(|f| model.non_rigid.iter().map(move |nr| (f, nr.marker)))
            .filter(|&(f, m)| {
                input.provenance(f, m).is_measured()
                    && error_mm(
                        input.position_mm(f, m).unwrap(),
                        demo.truth.position_mm(f, m).unwrap(),
                    ) > 50.0
            })
            .collect();
        let jumps = jump_samples.len();
        let jumps_caught = jump_samples
            .iter()
            .filter(|&&(f, m)| !out.provenance(f, m).is_measured())
            .count();
        eprintln!(
            "LED jumps on non-rigid markers: {jumps} samples, {jumps_caught} caught; {} measured samples replaced after the spike and within stages",
            flagged_measured.len()
        );
        assert!(
            jumps > 0 && jumps_caught == jumps,
            "{jumps_caught} of {jumps} jumps caught"
        );
        // The dead right knee has nothing to learn from here (the learned stage's job).
        let knee = report.markers.iter().find(|r| r.label == "RKnee").unwrap();
        assert_eq!(knee.missing_after, out.frames());
        for r in report.markers.iter().filter(|r| r.label != "RKnee") {
            assert!(r.missing_after < r.missing_before / 10 + 10, "{r:?}");
        }
    }
}
