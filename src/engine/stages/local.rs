//! The local stage: a gap of a marker filled from the markers whose distance to it the
//! recording itself shows to be stable, by a rigid fit of those neighbours between each end of
//! the gap and every frame inside it.
//!
//! A model's rigid bodies are a fixed choice, and on skin they are only nearly rigid: CMU's
//! hand "body" (two wrist markers and a finger marker) bends at the wrist, so a wrist marker
//! filled from it erred 20-30 mm when the hand moved, while the other wrist marker and the
//! forearm, whose distances to it hardly change, were seen throughout. Here every marker's
//! neighbours are ranked by the robust spread (1.4826 x MAD) of their distance to it over the
//! block's measured frames, whatever body they belong to; a gap is filled where at least
//! three neighbours with a spread up to `local.max_spread_mm` are measured on every frame of
//! it and at its ends (and not nearly collinear): the neighbours' shape at the frame before
//! the gap is fitted (Kabsch) to their positions in each frame of the gap and carries the
//! marker's measured position there along; the same from the frame after; the two are
//! blended linearly across the gap, so a cluster that deforms slowly has no step at either
//! end. A gap at the start or end of the block has one end. Gaps longer than
//! `local.max_gap_s`, or without such neighbours, are left to the stages after.
//!
//! Only where the same fit reproduces the marker within `local.max_test_error_mm` on measured
//! stretches of the gap's length beside it (that test error is also each fill's measure of
//! difficulty for the expected-error pass), and on a rigid body only in frames where the body
//! cannot be fitted (its template from the whole block is the better shape there).
//!
//! Measured on the pipeline scenario (docs/validation.md, "The local stage"): jumps repaired
//! on HDM05 bd / mm 89.4 / 88.7 -> 91.2 / 91.4 %, rigid-body markers' median fill error on CMU
//! 135_02 / bd / mm 4.07 / 0.12 / 0.81 -> 3.84 / 0.10 / 0.76 mm, the demo's error per
//! coordinate 3.19 -> 3.15 mm.
//!
//! Written here rather than taken from a crate: it is a few lines over the crate's own Kabsch
//! (`engine::rigid`) and robust statistics (`model::stats`).

use crate::engine::interp::stretches_beside;
use crate::engine::measured_position as measured;
use crate::engine::nonrigid::runs_of;
use crate::engine::rigid::{fit_rigid_weighted, spread_mm};
use crate::engine::stage::{
    BlockAt, BlockContext, BlockStage, Report, Run, Section, Stage, StageError, Table, check, same,
};
use crate::model::marker_model::LocalParams;
use crate::model::stats::robust_spread;
use crate::model::{FillMethod, MarkerIndex, MarkerModel, Provenance, Recording};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::Serialize;

pub static STAGE: Stage = Stage {
    name: "local",
    title: "gaps filled from the markers whose distances to the marker stay constant, fitted at both ends",
    help: "Per marker, its neighbours ranked by the robust spread of their distance to it over the block (any body). A gap up to local.max_gap_s with at least three neighbours of spread <= local.max_spread_mm measured throughout and at its ends is filled: their shape at each end fitted to every frame of the gap carries the marker along; the two ends blended linearly.",
    writes: &[FillMethod::LocalFit],
    params: &["local"],
    report_key: "local",
    keeps_rigid: false,
    keeps_measured: true,
    run: Run::Block(&Local),
};

struct Local;

impl BlockStage for Local {
    fn run(&self, rec: &mut Recording, cx: &BlockContext) -> Result<Box<dyn Report>, StageError> {
        let p = &cx.model.params.local;
        if !p.enabled {
            return Ok(Box::new(LocalReport::default()));
        }
        check(cx.control)?;
        cx.control.progress(0.0, "local: distance spreads");
        let (fills, report) = local_fills(rec, cx.model, p);
        check(cx.control)?;
        for &(f, m, v, _) in &fills {
            rec.set(f, m, v, Provenance::filled(FillMethod::LocalFit));
        }
        // Each fill's test error, the stage's own measure of its gap's difficulty, which the
        // expected-error pass scales to an expected error.
        rec.give_expected_errors_mm(fills.iter().map(|&(f, m, _, e)| (f, m, e)));
        Ok(Box::new(report))
    }
}

/// What the local stage did to one marker.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LocalMarkerReport {
    /// 1-based.
    pub marker: usize,
    pub label: String,
    /// Gaps filled, and their samples.
    pub gaps: usize,
    pub filled: usize,
    /// The neighbours with a spread up to the limit, best first, 1-based.
    pub neighbours: Vec<usize>,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LocalReport {
    pub markers: Vec<LocalMarkerReport>,
}

impl Report for LocalReport {
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    fn sections(&self, _: BlockAt) -> Vec<Section> {
        let done: Vec<&LocalMarkerReport> = self.markers.iter().filter(|m| m.gaps > 0).collect();
        if done.is_empty() {
            return vec![Section::Line(
                "local: no gap with enough stable neighbours".into(),
            )];
        }
        let mut t = Table::new(&["local fit", "gaps", "samples filled", "stable neighbours"]);
        for m in done {
            let ns: Vec<String> = m.neighbours.iter().map(usize::to_string).collect();
            t.row(
                vec![
                    format!("{} {}", m.marker, m.label),
                    m.gaps.to_string(),
                    m.filled.to_string(),
                    ns.join(" "),
                ],
                None,
            );
        }
        vec![Section::Table(t)]
    }

    fn merge(&mut self, later: &dyn Report) -> bool {
        same::<LocalReport>(later).is_some_and(|l| {
            self.markers.extend(l.markers.iter().cloned());
            true
        })
    }
}

/// At most this many frames, evenly spread, estimate the distance spreads (an hour at 480 Hz
/// has 1.7 million; the spreads need a few thousand).
const SPREAD_FRAMES: usize = 4000;
/// A neighbour's weight in the fit is 1 / (spread^2 + this^2): the neighbours that hold best
/// dominate (a rigid body's others, sub-millimetre), the others still say how it turns; below
/// this, spreads are measurement noise, mm.
const SPREAD_FLOOR_MM: f64 = 1.0;
/// A rigid body holds its shape if every pair of its markers keeps its distance to within this
/// robust spread, mm (the within stage's hinge asks the same of its template: 3 mm); else its
/// markers' fills may test up to `local.soft_body_max_test_error_mm`. With 25 mm there (10
/// elsewhere) the pipeline scenario's jumps repaired on CMU 135_02 went 89.6 -> 91.4 % and its
/// calibration 77 -> 79 %, every MAE and the demo unchanged (HDM05 bd calibration 89 -> 88 %); the same limit for every
/// marker had made the demo's MAE 2.29 -> 2.46 mm (its five-marker bodies hold, and their
/// bridge is the better fill); 40 mm was no better than 25.
pub const SOFT_BODY_SPREAD_MM: f64 = 3.0;
/// A pair's spread needs this many frames where both were measured.
const SPREAD_MIN_FRAMES: usize = 100;

/// The robust spread of the distance between every pair of the first `n` markers over the
/// measured frames, mm (infinite where too few frames had both, and on the diagonal),
/// row-major n x n. Each pair is computed once and mirrored.
pub fn distance_spreads(rec: &Recording, n: usize) -> Vec<f64> {
    let step = rec.frames().div_ceil(SPREAD_FRAMES).max(1);
    let frames: Vec<usize> = (0..rec.frames()).step_by(step).collect();
    let upper: Vec<Vec<f64>> = (0..n)
        .into_par_iter()
        .map(|i| {
            (i + 1..n)
                .map(|j| {
                    let d: Vec<f64> = frames
                        .iter()
                        .filter_map(|&f| {
                            let (a, b) = (
                                measured(rec, f, MarkerIndex(i))?,
                                measured(rec, f, MarkerIndex(j))?,
                            );
                            Some((a - b).norm())
                        })
                        .collect();
                    if d.len() < SPREAD_MIN_FRAMES {
                        return f64::INFINITY;
                    }
                    robust_spread(&d).map_or(f64::INFINITY, |(_, s)| s)
                })
                .collect()
        })
        .collect();
    let mut all = vec![f64::INFINITY; n * n];
    for (i, row) in upper.iter().enumerate() {
        for (k, &s) in row.iter().enumerate() {
            let j = i + 1 + k;
            all[i * n + j] = s;
            all[j * n + i] = s;
        }
    }
    all
}

/// One fill: frame, marker, position, and the test error of its gap (mm).
pub type LocalFill = (usize, MarkerIndex, [f32; 3], f32);

/// The fills of every gap the stage can fill, and the report.
pub fn local_fills(
    rec: &Recording,
    model: &MarkerModel,
    p: &LocalParams,
) -> (Vec<LocalFill>, LocalReport) {
    let n = model.marker_count.min(rec.markers());
    let spreads = distance_spreads(rec, n);
    let max_frames = (p.max_gap_s * rec.rate_hz()).floor() as usize;
    let per_marker: Vec<(Vec<LocalFill>, LocalMarkerReport)> = (0..n)
        .into_par_iter()
        .map(|m| {
            let mi = MarkerIndex(m);
            let mut ranked: Vec<usize> = (0..n)
                .filter(|&j| spreads[m * n + j] <= p.max_spread_mm)
                .collect();
            ranked.sort_by(|&x, &y| spreads[m * n + x].total_cmp(&spreads[m * n + y]));
            let mut row = LocalMarkerReport {
                marker: mi.one_based(),
                label: model.label(mi),
                neighbours: ranked.iter().map(|&j| MarkerIndex(j).one_based()).collect(),
                ..Default::default()
            };
            let body = model.body_of(mi).map(|b| &model.rigid_bodies[b].markers);
            // On a body that does not hold its shape, the fit may test worse.
            let soft = body.is_some_and(|ms| {
                ms.iter().any(|x| {
                    ms.iter().any(|y| {
                        x.0 < n && y.0 < n && x != y && spreads[x.0 * n + y.0] > SOFT_BODY_SPREAD_MM
                    })
                })
            });
            let limit_mm = if soft {
                p.soft_body_max_test_error_mm
            } else {
                p.max_test_error_mm
            };
            let body_fitted = |f: usize| {
                body.is_some_and(|ms| {
                    ms.iter()
                        .filter(|&&k| measured(rec, f, k).is_some())
                        .count()
                        >= model.params.rigid.fit_min_markers
                })
            };
            let mut out = Vec::new();
            if ranked.len() < 3 {
                return (out, row);
            }
            let weights: Vec<f64> = ranked
                .iter()
                .map(|&j| 1.0 / (spreads[m * n + j].powi(2) + SPREAD_FLOOR_MM.powi(2)))
                .collect();
            for (a, b) in runs_of(rec, mi) {
                if b - a > max_frames || b - a == rec.frames() {
                    continue;
                }
                if let Some((fill, test_mm)) =
                    fill_gap(rec, mi, &ranked, &weights, a, b, p, limit_mm)
                {
                    // A rigid body's marker only where its body cannot be fitted: where it
                    // can, the body's template (from the whole block) is the better shape.
                    let before = out.len();
                    out.extend(
                        fill.into_iter()
                            .enumerate()
                            .map(|(i, v)| (a + i, mi, v, test_mm as f32))
                            .filter(|&(f, ..)| !body_fitted(f)),
                    );
                    if out.len() > before {
                        row.gaps += 1;
                        row.filled += out.len() - before;
                    }
                }
            }
            (out, row)
        })
        .collect();
    let mut fills = Vec::new();
    let mut report = LocalReport::default();
    for (f, r) in per_marker {
        fills.extend(f);
        report.markers.push(r);
    }
    (fills, report)
}

/// The fill of frames `a..b` of marker `m` from the first `p.neighbours` of `ranked` measured
/// throughout and at the gap's measured ends, if the same fit reproduces the marker within
/// `limit_mm` on the measured stretches of the same length nearest the gap (None: no measured
/// end, fewer than three such neighbours, a shape too thin to fit at an end, no stretch to
/// test on, or a test over the limit).
#[allow(clippy::too_many_arguments)]
fn fill_gap(
    rec: &Recording,
    m: MarkerIndex,
    ranked: &[usize],
    weights: &[f64],
    a: usize,
    b: usize,
    p: &LocalParams,
    limit_mm: f64,
) -> Option<(Vec<[f32; 3]>, f64)> {
    let ends: Vec<usize> = [a.checked_sub(1), (b < rec.frames()).then_some(b)]
        .into_iter()
        .flatten()
        .filter(|&r| measured(rec, r, m).is_some())
        .collect();
    if ends.is_empty() {
        return None;
    }
    let span = ends[0].min(a)..=ends[ends.len() - 1].max(b - 1);
    let (chosen, w): (Vec<MarkerIndex>, Vec<f64>) = ranked
        .iter()
        .zip(weights)
        .map(|(&j, &w)| (MarkerIndex(j), w))
        .filter(|&(j, _)| span.clone().all(|f| measured(rec, f, j).is_some()))
        .take(p.neighbours)
        .unzip();
    if chosen.len() < 3 {
        return None;
    }
    let fit = Fit {
        rec,
        m,
        chosen: &chosen,
        weights: &w,
        min_thickness_mm: p.min_thickness_mm,
    };
    // The test: the same fit over stretches of the same length where the marker was measured
    // (and its ends, and the neighbours), the nearest on either side of the gap.
    let len = b - a;
    let stretch_ok = |s: usize| {
        s >= 1
            && s + len < rec.frames()
            && (s - 1..=s + len).all(|f| {
                measured(rec, f, m).is_some()
                    && chosen.iter().all(|&j| measured(rec, f, j).is_some())
            })
    };
    let mut tests = Vec::new();
    for s in stretches_beside(a, b, stretch_ok).into_iter().flatten() {
        let got = fit.predict(&[s - 1, s + len], s, s + len)?;
        let e = got
            .iter()
            .enumerate()
            .filter_map(|(i, v)| {
                let x = measured(rec, s + i, m)?;
                Some((Point3::new(v[0] as f64, v[1] as f64, v[2] as f64) - x).norm())
            })
            .sum::<f64>()
            / len as f64;
        if e > limit_mm {
            return None;
        }
        tests.push(e);
    }
    if tests.is_empty() {
        return None;
    }
    let test_mm = tests.iter().sum::<f64>() / tests.len() as f64;
    Some((fit.predict(&ends, a, b)?, test_mm))
}

/// A marker carried by the rigid fit of its chosen neighbours.
struct Fit<'a> {
    rec: &'a Recording,
    m: MarkerIndex,
    chosen: &'a [MarkerIndex],
    weights: &'a [f64],
    min_thickness_mm: f64,
}

impl Fit<'_> {
    /// The marker over frames `a..b` from its measured positions at `ends` (one or two
    /// frames, where it and the neighbours were measured), blended linearly between two.
    fn predict(&self, ends: &[usize], a: usize, b: usize) -> Option<Vec<[f32; 3]>> {
        let rec = self.rec;
        let shape = |f: usize| -> Option<Vec<Point3<f64>>> {
            self.chosen.iter().map(|&j| measured(rec, f, j)).collect()
        };
        let anchors: Vec<(Vec<Point3<f64>>, Point3<f64>)> = ends
            .iter()
            .map(|&r| Some((shape(r)?, measured(rec, r, self.m)?)))
            .collect::<Option<_>>()?;
        if anchors
            .iter()
            .any(|(s, _)| spread_mm(s) < self.min_thickness_mm)
        {
            return None;
        }
        let mut fill = Vec::with_capacity(b - a);
        for f in a..b {
            let now = shape(f)?;
            let mut at: Vec<Vector3<f64>> = Vec::with_capacity(2);
            for (s, x) in &anchors {
                let fit = fit_rigid_weighted(s, &now, self.weights)?;
                at.push((fit.world_from_body * x).coords);
            }
            let v = match at.as_slice() {
                [x, y] => {
                    let s = (f + 1 - a) as f64 / (b - a + 1) as f64;
                    x * (1.0 - s) + y * s
                }
                [x] => *x,
                _ => return None,
            };
            fill.push([v.x as f32, v.y as f32, v.z as f32]);
        }
        Some(fill)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::marker_model::LocalParams;

    /// Four markers on a rigid plate that turns and moves, a fifth on a rod hinged to it
    /// (its distance to the plate changes), at 100 Hz.
    fn plate(frames: usize) -> Recording {
        let local = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(100.0, 0.0, 0.0),
            Vector3::new(0.0, 80.0, 0.0),
            Vector3::new(60.0, 50.0, 30.0),
        ];
        let mut pos = Vec::new();
        for f in 0..frames {
            let t = f as f64 / 100.0;
            let rot = nalgebra::Rotation3::from_euler_angles(0.3 * t, 0.8 * t.sin(), 1.1 * t);
            let origin = Vector3::new(500.0 * t, 200.0 * (2.0 * t).sin(), 900.0);
            let hinge = local[1] + Vector3::new(0.0, 0.0, 150.0 + 60.0 * (3.0 * t).sin());
            for l in local.iter().chain([&hinge]) {
                let x = rot * l + origin;
                pos.push([x.x as f32, x.y as f32, x.z as f32]);
            }
        }
        Recording::from_positions_mm(
            100.0,
            ["A", "B", "C", "D", "E"].map(String::from).to_vec(),
            pos,
            crate::model::SourceInfo::new("t", crate::model::LengthUnit::Millimetres),
        )
        .expect("a recording")
    }

    fn model() -> MarkerModel {
        MarkerModel::from_toml("name = \"plate\"\nlabels = [\"A\", \"B\", \"C\", \"D\", \"E\"]\n")
            .expect("five labels")
    }

    #[test]
    fn a_gap_is_filled_from_the_stable_neighbours_and_not_from_a_moving_one() {
        let truth = plate(600);
        let mut rec = truth.clone();
        for f in 200..260 {
            rec.set_missing(f, MarkerIndex(3));
        }
        let (fills, report) = local_fills(&rec, &model(), &LocalParams::default());
        assert_eq!(fills.len(), 60);
        let d = &report.markers[3];
        assert_eq!(d.gaps, 1);
        // The hinged marker's distance to D changes by tens of mm: never a neighbour.
        let mut ns = d.neighbours.clone();
        ns.sort();
        assert_eq!(ns, [1, 2, 3]);
        for (f, m, v, _) in &fills {
            assert_eq!(*m, MarkerIndex(3));
            let t = truth.position_mm(*f, *m).expect("truth");
            let e = (0..3).map(|k| (v[k] - t[k]).powi(2)).sum::<f32>().sqrt();
            assert!(e < 0.01, "frame {f}: {e} mm");
        }
        // The hinged marker has no stable neighbour: its gap is left to the stages after.
        let mut rec = truth.clone();
        for f in 200..260 {
            rec.set_missing(f, MarkerIndex(4));
        }
        let (fills, report) = local_fills(&rec, &model(), &LocalParams::default());
        assert!(fills.is_empty());
        assert!(report.markers[4].neighbours.is_empty());
    }

    #[test]
    fn the_stage_fills_with_its_provenance_and_gives_each_fill_its_test_error() {
        let truth = plate(600);
        let mut rec = truth.clone();
        for f in 300..340 {
            rec.set_missing(f, MarkerIndex(2));
        }
        let mut study = vec![vec![rec]];
        let model = model();
        crate::engine::run::run(
            &mut study,
            &model,
            &[&STAGE],
            &crate::engine::stage::Unattended,
        )
        .expect("the stage runs");
        let out = &study[0][0];
        for f in 300..340 {
            assert_eq!(
                out.provenance(f, MarkerIndex(2)),
                Provenance::filled(FillMethod::LocalFit)
            );
            // A rigid plate: the fit reproduces the marker beside the gap to float precision.
            let e = out
                .expected_error_mm(f, MarkerIndex(2))
                .expect("a test error");
            assert!((0.0..0.01).contains(&e), "{e}");
        }
        assert_eq!(out.expected_error_mm(299, MarkerIndex(2)), None);
        assert_eq!(out.provenance(299, MarkerIndex(2)), Provenance::MEASURED);
        // Off: nothing filled.
        let mut off = model.clone();
        off.params.local.enabled = false;
        let mut study = vec![vec![truth.clone()]];
        study[0][0].set_missing(310, MarkerIndex(2));
        crate::engine::run::run(
            &mut study,
            &off,
            &[&STAGE],
            &crate::engine::stage::Unattended,
        )
        .expect("the stage runs");
        assert!(!study[0][0].is_valid(310, MarkerIndex(2)));
    }

    /// [`plate`] with a sixth marker G on the plate, and D wobbling 1 mm off it (so that its
    /// fit from the plate tests a little off, while its distances stay within 3 mm).
    fn wobbly_plate(frames: usize) -> Recording {
        let truth = plate(frames);
        let mut pos = Vec::new();
        for f in 0..frames {
            let at = |m: usize| {
                let p = truth.position_mm(f, MarkerIndex(m)).expect("full");
                Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
            };
            let (a, b, c) = (at(0), at(1), at(2));
            let g = a + (b - a) * 0.5 + (c - a) * 0.7;
            let wobble = (c - a).normalize() * (1.0 * (f as f64 * 0.9).sin());
            for x in [a, b, c, at(3) + wobble, at(4), g] {
                pos.push([x.x as f32, x.y as f32, x.z as f32]);
            }
        }
        Recording::from_positions_mm(
            100.0,
            ["A", "B", "C", "D", "E", "G"].map(String::from).to_vec(),
            pos,
            crate::model::SourceInfo::new("t", crate::model::LengthUnit::Millimetres),
        )
        .expect("a recording")
    }

    #[test]
    fn a_marker_of_a_body_that_does_not_hold_its_shape_is_filled_on_a_looser_test() {
        let truth = wobbly_plate(600);
        let mut rec = truth.clone();
        for f in 200..230 {
            rec.set_missing(f, MarkerIndex(3));
        }
        // D's fill tests this far off with any limit.
        let open = LocalParams {
            max_test_error_mm: 1e6,
            soft_body_max_test_error_mm: 1e6,
            ..LocalParams::default()
        };
        let model = |bodies: &str| {
            MarkerModel::from_toml(&format!(
                "name = \"plate\"\nlabels = [\"A\", \"B\", \"C\", \"D\", \"E\", \"G\"]\n{bodies}"
            ))
            .expect("a model")
        };
        let none = model("");
        let (fills, _) = local_fills(&rec, &none, &open);
        assert_eq!(fills.len(), 30);
        let test_mm = fills[0].3 as f64;
        assert!(test_mm > 0.01, "D tests off its plate: {test_mm}");
        // Between the two limits: filled only where D's body does not hold its shape (C, D
        // and the hinged E: E's distances change by tens of mm); on a body that holds (C, D,
        // G: D's wobble is within SOFT_BODY_SPREAD_MM) and on none, the plain limit stands.
        // With D hidden, neither body can be fitted, so the local fill is the one asked for.
        let p = LocalParams {
            max_test_error_mm: test_mm / 2.0,
            soft_body_max_test_error_mm: test_mm * 2.0,
            ..LocalParams::default()
        };
        let soft = model("[[rigid_body]]\nname = \"soft\"\nmarkers = [\"C\", \"D\", \"E\"]\n");
        let holds = model("[[rigid_body]]\nname = \"holds\"\nmarkers = [\"C\", \"D\", \"G\"]\n");
        let spreads = distance_spreads(&rec, 6);
        assert!(spreads[3 * 6 + 4] > SOFT_BODY_SPREAD_MM);
        assert!(
            spreads[3 * 6 + 2] <= SOFT_BODY_SPREAD_MM && spreads[3 * 6 + 5] <= SOFT_BODY_SPREAD_MM
        );
        let (fills, report) = local_fills(&rec, &soft, &p);
        assert_eq!(fills.len(), 30, "{report:?}");
        assert!(fills.iter().all(|x| x.1 == MarkerIndex(3)));
        assert!(local_fills(&rec, &holds, &p).0.is_empty());
        assert!(local_fills(&rec, &none, &p).0.is_empty());
        // Over the looser limit too: left open on the soft body as well.
        let tight = LocalParams {
            soft_body_max_test_error_mm: test_mm / 2.0,
            ..p
        };
        assert!(local_fills(&rec, &soft, &tight).0.is_empty());
    }

    #[test]
    fn gaps_without_seen_neighbours_or_over_the_limit_stay_open() {
        let truth = plate(600);
        let p = LocalParams::default();
        // A neighbour hidden in the middle of the gap leaves two: no fill.
        let mut rec = truth.clone();
        for f in 200..260 {
            rec.set_missing(f, MarkerIndex(3));
        }
        rec.set_missing(230, MarkerIndex(0));
        assert!(local_fills(&rec, &model(), &p).0.is_empty());
        // Longer than the limit.
        let mut rec = truth.clone();
        let long = (p.max_gap_s * 100.0) as usize + 1;
        for f in 100..100 + long {
            rec.set_missing(f, MarkerIndex(3));
        }
        assert!(local_fills(&rec, &model(), &p).0.is_empty());
        // A gap at the start has one end and is filled from it.
        let mut rec = truth.clone();
        for f in 0..30 {
            rec.set_missing(f, MarkerIndex(3));
        }
        let (fills, _) = local_fills(&rec, &model(), &p);
        assert_eq!(fills.len(), 30);
        // Collinear neighbours cannot carry a marker off their line.
        assert!(
            spread_mm(&[
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(1.0, 1.0, 1.0),
                Point3::new(5.0, 5.0, 5.0)
            ]) < 1e-6
        );
    }
}
