//! The body stage: rigid-body markers still missing after the rigid stages (a whole body
//! occluded for longer than the within stage bridges, or at the start or end of a recording)
//! are filled from the rest of the person.
//!
//! In each frame, a principal-component model of all markers (Federolf 2013; Gløersen &
//! Federolf 2016, as the PCA stage builds it) in the frame of another rigid body seen there
//! (the largest first) estimates the missing markers from every marker present, the occluded
//! body's own one or two seen markers included; the body's template is then fitted to its
//! markers (seen ones as measured, the others as estimated), so that the fill keeps the
//! body's shape exactly. The fills are low-passed at `posture.smooth_hz` and blended onto the
//! measured ends as the non-rigid stages' are. Where no other body is seen, nothing is
//! filled, and the report says how many samples that left.

use super::pca::{PcaModel, PcaSums};
use crate::engine::bodies::BodyPoses;
use crate::engine::nonrigid::{fill_run, fill_runs};
use crate::engine::position;
use crate::engine::rigid::fit_rigid;
use crate::engine::stage::{
    BlockAt, BlockContext, BlockStage, Report, Run, Section, Stage, StageError, Table, check, same,
};
use crate::model::{FillMethod, MarkerIndex, MarkerModel, Provenance, Recording};
use nalgebra::{Isometry3, Point3};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::HashMap;

pub static STAGE: Stage = Stage {
    name: "body",
    title: "rigid bodies still missing: poses from the rest of the person (PCA), then their templates",
    help: "Rigid-body markers still missing after the rigid stages (long occlusions of a whole body, the start or end of a recording) are estimated in each frame by a PCA of all markers in the frame of another body seen there, from every marker present; the body's template is then fitted to them. The estimator is chosen per body by hiding body.trials stretches where it was seen, as long as its gaps (leak-free); a body whose better estimator erred more than body.max_trial_mm there is left missing. Low-passed at posture.smooth_hz and blended onto the measured ends. Frames where no other body is seen stay missing.",
    writes: &[FillMethod::Body],
    params: &["body", "posture"],
    report_key: "body",
    keeps_rigid: false,
    keeps_measured: true,
    run: Run::Block(&BodyStage),
};

struct BodyStage;

/// What the body stage did for one rigid body.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct BodyFillReport {
    pub body: String,
    /// Samples of its markers missing when the stage began.
    pub missing: usize,
    pub filled: usize,
    /// The reference body each filled frame was estimated in, by name, and how many frames.
    pub references: Vec<(String, usize)>,
    /// The estimator chosen, by how both did on stretches where the body was seen.
    pub estimator: Option<BodyEstimator>,
    pub trial: Option<BodyTrial>,
    /// Left missing: the better estimator's trial error was above `body.max_trial_mm`.
    pub refused: bool,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct BodyReport {
    pub bodies: Vec<BodyFillReport>,
    /// Principal components of the models used (one per reference body).
    pub components: Vec<(String, usize)>,
}

impl Report for BodyReport {
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    fn sections(&self, _: BlockAt) -> Vec<Section> {
        let found: Vec<&BodyFillReport> = self.bodies.iter().filter(|b| b.missing > 0).collect();
        if found.is_empty() {
            return vec![Section::Line(
                "body: no rigid-body sample was missing".into(),
            )];
        }
        let mut t = Table::new(&[
            "body from the others",
            "missing",
            "filled",
            "left",
            "estimator",
            "tried mm (pca / relative pose)",
            "in the frame of",
        ]);
        for b in found {
            let refs: Vec<String> = b
                .references
                .iter()
                .map(|(n, c)| format!("{n} {c}"))
                .collect();
            t.row(
                vec![
                    b.body.clone(),
                    b.missing.to_string(),
                    b.filled.to_string(),
                    (b.missing - b.filled.min(b.missing)).to_string(),
                    match b.estimator {
                        _ if b.refused => "none: tried above body.max_trial_mm".into(),
                        Some(BodyEstimator::Pca) => "pca".into(),
                        Some(BodyEstimator::RelativePose) => "relative pose".into(),
                        None => "-".into(),
                    },
                    b.trial.as_ref().map_or("-".into(), |t| {
                        let mm = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1}"));
                        format!("{} / {}", mm(t.pca_mm), mm(t.relative_pose_mm))
                    }),
                    refs.join(", "),
                ],
                None,
            );
        }
        vec![Section::Table(t)]
    }

    fn merge(&mut self, later: &dyn Report) -> bool {
        same::<BodyReport>(later).is_some_and(|l| {
            self.bodies.extend(l.bodies.iter().cloned());
            true
        })
    }
}

/// The PCA models the stage estimates with: one per rigid body that can be a reference (its
/// pose known in enough complete frames), largest body first.
pub struct BodyModels {
    /// (reference body, its model).
    pub models: Vec<(usize, PcaModel)>,
}

impl BodyModels {
    /// The models of `sums`, with the frames `lo..hi` left out of them (none: `0..0`).
    pub fn from_sums(
        rec: &Recording,
        poses: &[BodyPoses],
        sums: &[(usize, PcaSums)],
        (lo, hi): (usize, usize),
    ) -> BodyModels {
        let models = sums
            .iter()
            .filter_map(|(r, s)| {
                let m = if lo < hi {
                    s.without(rec, poses, lo, hi).model()
                } else {
                    s.model()
                };
                Some((*r, m?))
            })
            .collect();
        BodyModels { models }
    }
}

/// The PCA sums of every rigid body that can be a reference, largest body first.
pub fn body_sums(
    rec: &Recording,
    model: &MarkerModel,
    poses: &[BodyPoses],
) -> Vec<(usize, PcaSums)> {
    let mut order: Vec<usize> = (0..model.rigid_bodies.len()).collect();
    order.sort_by_key(|&b| std::cmp::Reverse(model.rigid_bodies[b].markers.len()));
    order
        .into_par_iter()
        .filter_map(|r| Some((r, PcaSums::with_reference(rec, poses, r)?)))
        .filter(|(_, s)| s.markers.len() <= 64)
        .collect()
}

/// How a body's pose is estimated in the frames where it cannot be fitted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BodyEstimator {
    /// A PCA of all markers in the frame of another body seen there.
    Pca,
    /// The body's pose relative to another body seen throughout, interpolated between the
    /// gap's ends (translation linearly, rotation by slerp; held at a recording's end).
    RelativePose,
}

/// The pose of body `b` at frame `f` from the rest of the person by the PCA: the first
/// reference body (not `b`) seen at `f` estimates the missing markers, and `b`'s template is
/// fitted to its markers (measured where valid, estimated elsewhere; the markers in `hide`
/// are estimated even where seen, as the stage's trials need). With the reference used.
#[allow(clippy::too_many_arguments)]
pub fn pca_pose(
    rec: &Recording,
    model: &MarkerModel,
    poses: &[BodyPoses],
    models: &BodyModels,
    b: usize,
    order: &[usize],
    f: usize,
    hide: &[MarkerIndex],
) -> Option<(Isometry3<f64>, usize)> {
    let ms = &model.rigid_bodies[b].markers;
    let template = &poses[b].template;
    let (r, pca) = order
        .iter()
        .filter(|&&r| poses[r].world_from_body[f].is_some())
        .find_map(|&r| models.models.iter().find(|(x, _)| *x == r))?;
    let missing: Vec<bool> = pca
        .markers
        .iter()
        .map(|&m| !rec.is_valid(f, m) || hide.contains(&m))
        .collect();
    let estimated = pca.reconstruct(rec, poses, f, &missing)?;
    let (body, world): (Vec<Point3<f64>>, Vec<Point3<f64>>) = ms
        .iter()
        .enumerate()
        .filter_map(|(k, &m)| {
            let in_body = template.markers_in_body.get(k).copied().flatten()?;
            let seen = position(rec, f, m).filter(|_| !hide.contains(&m));
            let world = seen.or_else(|| {
                let j = pca.markers.iter().position(|&x| x == m)?;
                estimated[j]
            })?;
            Some((in_body, world))
        })
        .unzip();
    if body.len() < 3 {
        return None;
    }
    Some((fit_rigid(&body, &world)?.world_from_body, *r))
}

/// The other bodies in the order they are trusted as references for body `b`: the one
/// whose pose relative to `b` varies least first (the torso for the head; a hand, which
/// moves on its own, last). Spread: the robust spread of `b`'s origin in the other body's
/// frame, summed over the axes, from every tenth frame where both are seen.
pub fn reference_order(poses: &[BodyPoses], b: usize) -> Vec<usize> {
    let mut scored: Vec<(f64, usize)> = (0..poses.len())
        .filter(|&r| r != b)
        .map(|r| {
            let mut c: [Vec<f64>; 3] = Default::default();
            for f in (0..poses[b].world_from_body.len()).step_by(10) {
                if let (Some(wr), Some(wb)) =
                    (poses[r].world_from_body[f], poses[b].world_from_body[f])
                {
                    let t = (wr.inverse() * wb).translation.vector;
                    for k in 0..3 {
                        c[k].push(t[k]);
                    }
                }
            }
            let spread: Option<f64> = c
                .iter()
                .map(|v| crate::model::stats::robust_spread(v).map(|(_, s)| s))
                .sum();
            (spread.unwrap_or(f64::INFINITY), r)
        })
        .collect();
    scored.sort_by(|x, y| x.0.total_cmp(&y.0));
    scored.into_iter().map(|(_, r)| r).collect()
}

/// The poses of body `b` over its gap `a..z` (frames where it has no pose) relative to
/// another body, interpolated between the gap's ends (held where the gap reaches a
/// recording's end): in each frame, relative to the first body in `order` seen there and at
/// the gap's ends.
pub fn relative_poses(
    poses: &[BodyPoses],
    b: usize,
    order: &[usize],
    (a, z): (usize, usize),
) -> Vec<Option<(Isometry3<f64>, usize)>> {
    let n = poses[b].world_from_body.len();
    let before = a
        .checked_sub(1)
        .and_then(|f| Some((f, poses[b].world_from_body[f]?)));
    let after = (z < n)
        .then(|| Some((z, poses[b].world_from_body[z]?)))
        .flatten();
    // Per candidate reference: the relative poses at the two ends.
    let ends: Vec<(usize, Isometry3<f64>, Isometry3<f64>)> = order
        .iter()
        .filter_map(|&r| {
            let rel = |(f, world_from_b): (usize, Isometry3<f64>)| -> Option<Isometry3<f64>> {
                Some(poses[r].world_from_body[f]?.inverse() * world_from_b)
            };
            let (r0, r1) = match (before.and_then(rel), after.and_then(rel)) {
                (Some(x), Some(y)) => (x, y),
                (Some(x), None) if after.is_none() => (x, x),
                (None, Some(y)) if before.is_none() => (y, y),
                _ => return None,
            };
            Some((r, r0, r1))
        })
        .collect();
    let span = (z - a + 1) as f64;
    (a..z)
        .map(|f| {
            let t = (f + 1 - a) as f64 / span;
            ends.iter().find_map(|(r, r0, r1)| {
                Some((poses[*r].world_from_body[f]? * r0.lerp_slerp(r1, t), *r))
            })
        })
        .collect()
}

/// The runs of frames where body `b` has no pose.
pub fn body_gaps(poses: &[BodyPoses], b: usize) -> Vec<(usize, usize)> {
    crate::engine::interp::missing_runs(&poses[b].world_from_body)
}

/// Poses of body `b` over its gap `a..z` by `estimator` (None where it has none), with the
/// reference body of each frame; `hide(f)`: the markers the PCA takes as missing at frame `f`
/// even where seen (the stage's trials).
#[allow(clippy::too_many_arguments)]
pub fn gap_poses(
    rec: &Recording,
    model: &MarkerModel,
    poses: &[BodyPoses],
    models: &BodyModels,
    b: usize,
    gap: (usize, usize),
    estimator: BodyEstimator,
    hide: &(dyn Fn(usize) -> Vec<MarkerIndex> + Sync),
) -> Vec<Option<(Isometry3<f64>, usize)>> {
    let (a, z) = gap;
    let order = reference_order(poses, b);
    match estimator {
        // The PCA in the frame of the model's reference body (the torso) where it is seen: in
        // a limb's frame the rest of the body turns with the limb, which no linear model
        // follows.
        BodyEstimator::Pca => {
            let first = super::pca::reference_body(model);
            let mut pca_order: Vec<usize> = first.into_iter().filter(|&r| r != b).collect();
            pca_order.extend(order.iter().copied().filter(|&r| Some(r) != first));
            (a..z)
                .into_par_iter()
                .map(|f| pca_pose(rec, model, poses, models, b, &pca_order, f, &hide(f)))
                .collect()
        }
        BodyEstimator::RelativePose => relative_poses(poses, b, &order, gap),
    }
}

/// How well each estimator did on body `b` when stretches of frames where it was seen were
/// hidden, as long as its own gaps (at most `trials`, spread over the recording, leak-free:
/// the PCA models leave the stretch out): the median marker error, mm.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct BodyTrial {
    pub pca_mm: Option<f64>,
    pub relative_pose_mm: Option<f64>,
    pub trials: usize,
}

impl BodyTrial {
    /// The trial error of `estimator`, mm (None where it could not be tried).
    pub fn error_mm(&self, estimator: BodyEstimator) -> Option<f64> {
        match estimator {
            BodyEstimator::Pca => self.pca_mm,
            BodyEstimator::RelativePose => self.relative_pose_mm,
        }
    }

    /// The estimator with the smaller error (the PCA when neither could be tried).
    pub fn choice(&self) -> BodyEstimator {
        match (self.pca_mm, self.relative_pose_mm) {
            (Some(p), Some(r)) if r < p => BodyEstimator::RelativePose,
            (None, Some(_)) => BodyEstimator::RelativePose,
            _ => BodyEstimator::Pca,
        }
    }
}

/// Tries both estimators on stretches of body `b`'s seen frames (see [`BodyTrial`]). Each
/// trial hides its stretch of `poses[b]` and puts it back before the next (the poses come
/// out as they went in: copying every body's poses per trial held 0.55 GB more at an hour).
pub fn try_estimators(
    rec: &Recording,
    model: &MarkerModel,
    poses: &mut [BodyPoses],
    sums: &[(usize, PcaSums)],
    b: usize,
    gaps: &[(usize, usize)],
    trials: usize,
) -> BodyTrial {
    let n = rec.frames();
    let ms = &model.rigid_bodies[b].markers;
    let template = poses[b].template.clone();
    let seen_frames: Vec<bool> = poses[b]
        .world_from_body
        .iter()
        .map(Option::is_some)
        .collect();
    let seen = |f: usize| seen_frames[f];
    // Each trial copies a real gap: its length and, frame by frame, which markers were
    // missing there, the body's (two of three hand markers seen is not the whole hand
    // hidden) and the others' (a hand hidden with its wrist is harder than one hidden alone:
    // on the demo, with the body's markers only, the trials said 17 mm where the hand's
    // occlusions of 2.6 s, the wrist hidden for half of them, erred 24-38 mm median).
    let markers = rec.markers().min(model.marker_count);
    // (length, first frame) of each real gap; the pattern at its frame `g` is read off `rec`.
    let mut lens: Vec<(usize, usize)> = gaps.iter().map(|&(a, z)| (z - a, a)).collect();
    lens.sort();
    let missing_at = |g: usize| -> Vec<MarkerIndex> {
        (0..markers)
            .map(MarkerIndex)
            .filter(|&m| !rec.is_valid(g, m))
            .collect()
    };
    let mut errs: [Vec<f64>; 2] = Default::default();
    let mut done = 0;
    for i in 0..trials {
        if lens.is_empty() {
            break;
        }
        let (len, from) = lens[i * lens.len() / trials];
        // A stretch of seen frames (ends included), spread over the recording.
        let start = (i * n / trials..n.saturating_sub(len + 1))
            .find(|&s| s > 0 && (s - 1..s + len + 1).all(seen));
        let Some(a) = start else {
            continue;
        };
        let z = a + len;
        // The PCA models without the stretch; the body's pose hidden there.
        let models = BodyModels::from_sums(rec, poses, sums, (a, z));
        let kept: Vec<_> = poses[b].world_from_body[a..z]
            .iter_mut()
            .map(Option::take)
            .collect();
        let hidden = &*poses;
        for (k, est) in [BodyEstimator::Pca, BodyEstimator::RelativePose]
            .into_iter()
            .enumerate()
        {
            let hide = |f: usize| missing_at(from + (f - a));
            let got = gap_poses(rec, model, hidden, &models, b, (a, z), est, &hide);
            for (f, p) in (a..z).zip(got) {
                let Some((pose, _)) = p else { continue };
                let here = hide(f);
                for (j, &m) in ms.iter().enumerate().filter(|(_, m)| here.contains(m)) {
                    let (Some(in_body), Some(truth)) = (
                        template.markers_in_body.get(j).copied().flatten(),
                        position(rec, f, m),
                    ) else {
                        continue;
                    };
                    errs[k].push((pose * in_body - truth).norm());
                }
            }
        }
        poses[b].world_from_body[a..z].copy_from_slice(&kept);
        done += 1;
    }
    let [p, r] = &mut errs;
    BodyTrial {
        pca_mm: crate::model::stats::median(p),
        relative_pose_mm: crate::model::stats::median(r),
        trials: done,
    }
}

/// Every missing run of body `b`'s markers filled by `estimator` (the estimator the stage
/// applies). Returns the samples written and the frames per reference body.
#[allow(clippy::too_many_arguments)]
pub fn fill_body(
    rec: &mut Recording,
    model: &MarkerModel,
    poses: &[BodyPoses],
    models: &BodyModels,
    b: usize,
    estimator: BodyEstimator,
    smooth_hz: f64,
) -> (usize, HashMap<usize, usize>, HashMap<usize, Isometry3<f64>>) {
    let ms = model.rigid_bodies[b].markers.clone();
    let r: &Recording = rec;
    let mut estimates: HashMap<usize, (Isometry3<f64>, usize)> = HashMap::new();
    for gap in body_gaps(poses, b) {
        for (f, p) in (gap.0..gap.1).zip(gap_poses(
            r,
            model,
            poses,
            models,
            b,
            gap,
            estimator,
            &|_| Vec::new(),
        )) {
            if let Some(p) = p {
                estimates.insert(f, p);
            }
        }
    }
    let mut used: HashMap<usize, usize> = HashMap::new();
    for (_, r) in estimates.values() {
        *used.entry(*r).or_default() += 1;
    }
    let mut filled = 0;
    for (k, &m) in ms.iter().enumerate() {
        let Some(in_body) = poses[b].template.markers_in_body.get(k).copied().flatten() else {
            continue;
        };
        // The body's own pose where it has one (a run's measured ends), else the estimate.
        let estimate = |f: usize| {
            poses[b].world_from_body[f]
                .or_else(|| estimates.get(&f).map(|(p, _)| *p))
                .map(|p| p * in_body)
        };
        filled += fill_runs(
            rec,
            m,
            &|rec, run| fill_run(rec, m, run, &estimate, smooth_hz),
            Provenance::filled(FillMethod::Body),
        );
    }
    let estimated = estimates.into_iter().map(|(f, (p, _))| (f, p)).collect();
    (filled, used, estimated)
}

impl BlockStage for BodyStage {
    fn run(&self, rec: &mut Recording, cx: &BlockContext) -> Result<Box<dyn Report>, StageError> {
        let model = cx.model;
        let smooth_hz = model.params.posture.smooth_hz;
        let bp = &model.params.body;
        let mut report = BodyReport::default();
        if !bp.enabled {
            return Ok(Box::new(report));
        }
        let missing: Vec<usize> = model
            .rigid_bodies
            .iter()
            .map(|body| {
                body.markers
                    .iter()
                    .map(|&m| (0..rec.frames()).filter(|&f| !rec.is_valid(f, m)).count())
                    .sum()
            })
            .collect();
        if missing.iter().all(|&n| n == 0) {
            report.bodies = model
                .rigid_bodies
                .iter()
                .map(|b| BodyFillReport {
                    body: b.name.clone(),
                    ..Default::default()
                })
                .collect();
            return Ok(Box::new(report));
        }
        check(cx.control)?;
        cx.control.progress(0.0, "models of the body plan");
        // The stage fills the poses as it fills the bodies, and the cache is forgotten after
        // it (the body stage does not keep the rigid bodies as they were): taken, not copied.
        let mut poses = cx.poses.take(rec, model);
        let sums = body_sums(rec, model, &poses);
        let models = BodyModels::from_sums(rec, &poses, &sums, (0, 0));
        report.components = models
            .models
            .iter()
            .map(|(r, m)| (model.rigid_bodies[*r].name.clone(), m.components()))
            .collect();
        let n = model.rigid_bodies.len();
        // The least hidden body first: once filled, it can be the reference of the others.
        let mut by_missing: Vec<usize> = (0..n).collect();
        by_missing.sort_by_key(|&b| missing[b]);
        let mut reports: Vec<Option<BodyFillReport>> = vec![None; n];
        for (i, &b) in by_missing.iter().enumerate() {
            check(cx.control)?;
            cx.control.progress(
                i as f64 / n as f64,
                &format!("body {}", model.rigid_bodies[b].name),
            );
            let mut r = BodyFillReport {
                body: model.rigid_bodies[b].name.clone(),
                missing: missing[b],
                ..Default::default()
            };
            if missing[b] > 0 {
                let gaps = body_gaps(&poses, b);
                let trial = try_estimators(rec, model, &mut poses, &sums, b, &gaps, bp.trials);
                let estimator = trial.choice();
                let tried_mm = trial.error_mm(estimator);
                // A body that neither estimator recovers well on its own seen stretches is
                // left missing rather than filled far off.
                if tried_mm.is_none_or(|mm| mm > bp.max_trial_mm) {
                    r.trial = Some(trial);
                    r.refused = true;
                    reports[b] = Some(r);
                    continue;
                }
                let (filled, used, estimated) =
                    fill_body(rec, model, &poses, &models, b, estimator, smooth_hz);
                for (f, p) in estimated {
                    poses[b].world_from_body[f] = Some(p);
                }
                r.filled = filled;
                r.references = used
                    .into_iter()
                    .map(|(r, c)| (model.rigid_bodies[r].name.clone(), c))
                    .collect();
                r.references.sort();
                r.estimator = Some(estimator);
                r.trial = Some(trial);
            }
            reports[b] = Some(r);
        }
        // Each body's trial error, the stage's own measure of how hard its gaps are, which
        // the expected-error pass scales to an expected error.
        let mut given: Vec<(usize, MarkerIndex, f32)> = Vec::new();
        for (b, r) in reports.iter().enumerate() {
            let Some(r) = r.as_ref().filter(|r| r.filled > 0) else {
                continue;
            };
            let Some(mm) = r
                .trial
                .as_ref()
                .zip(r.estimator)
                .and_then(|(t, e)| t.error_mm(e))
            else {
                continue;
            };
            for &m in &model.rigid_bodies[b].markers {
                given.extend(
                    (0..rec.frames())
                        .filter(|&f| rec.provenance(f, m) == Provenance::filled(FillMethod::Body))
                        .map(|f| (f, m, mm as f32)),
                );
            }
        }
        rec.give_expected_errors_mm(given);
        report.bodies = reports.into_iter().flatten().collect();
        Ok(Box::new(report))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::stage::Unattended;
    use crate::engine::stages::within;
    use crate::model::stats::median;

    #[test]
    fn the_trials_hide_what_the_real_gap_hid_beside_the_body() {
        // The hand hidden for 2 s, once alone and once with the wrist and elbow markers that
        // connect it: the trials copy each gap's pattern, so the second says the hand is
        // harder to put back (the PCA loses its nearest predictors).
        let model = MarkerModel::audiomaze32();
        let truth = crate::demo::truth(30.0, 3);
        let rate = truth.rate_hz();
        let hand = model
            .rigid_bodies
            .iter()
            .position(|b| b.name == "Hand")
            .unwrap();
        let gap = ((10.0 * rate) as usize, (12.0 * rate) as usize);
        let connecting: Vec<MarkerIndex> = [13, 14, 15]
            .iter()
            .map(|&k| MarkerIndex::from_one_based(k).unwrap())
            .collect();
        let trial = |with_arm: bool| {
            let mut rec = truth.clone();
            for f in gap.0..gap.1 {
                for &m in &model.rigid_bodies[hand].markers {
                    rec.set_missing(f, m);
                }
                if with_arm {
                    for &m in &connecting {
                        rec.set_missing(f, m);
                    }
                }
            }
            let mut poses = crate::engine::bodies::all_body_poses(&rec, &model);
            let before: Vec<_> = poses.iter().map(|p| p.world_from_body.clone()).collect();
            let sums = body_sums(&rec, &model, &poses);
            let gaps = body_gaps(&poses, hand);
            let trial = try_estimators(&rec, &model, &mut poses, &sums, hand, &gaps, 5);
            // Each trial hid a stretch of the hand's poses and put it back.
            let after: Vec<_> = poses.iter().map(|p| p.world_from_body.clone()).collect();
            assert!(before == after, "the poses come out as they went in");
            trial
        };
        let (alone, with_arm) = (trial(false), trial(true));
        let (Some(a), Some(w)) = (alone.pca_mm, with_arm.pca_mm) else {
            panic!("both tried: {alone:?} {with_arm:?}");
        };
        assert!(w > 1.2 * a, "hand alone {a:.1} mm, with its arm {w:.1} mm");
    }

    /// A whole body hidden for 4 s (longer than any gap the within stage bridges) is filled
    /// from the other bodies, close to the truth; frames where every body is hidden stay
    /// missing; a foot, which neither estimator recovers from an LED suit's other markers
    /// (one knee marker per leg), is left missing with a 50 mm limit and filled without one.
    #[test]
    fn a_head_hidden_for_four_seconds_is_filled_from_the_rest_of_the_body() {
        let model = MarkerModel::audiomaze32();
        let truth = crate::demo::truth(30.0, 3);
        let rate = truth.rate_hz();
        let foot = model
            .rigid_bodies
            .iter()
            .position(|b| b.name == "Head")
            .unwrap();
        let hidden = ((10.0 * rate) as usize, (14.0 * rate) as usize);
        let all_hidden = ((20.0 * rate) as usize, (23.0 * rate) as usize);
        let mut rec = truth.clone();
        for f in hidden.0..hidden.1 {
            for &m in &model.rigid_bodies[foot].markers {
                rec.set(f, m, [f32::NAN; 3], Provenance::MISSING);
            }
        }
        for f in all_hidden.0..all_hidden.1 {
            for m in 0..rec.markers() {
                rec.set(f, MarkerIndex(m), [f32::NAN; 3], Provenance::MISSING);
            }
        }
        let mut study = vec![vec![rec]];
        let r = crate::engine::run::run(&mut study, &model, &[&within::STAGE, &STAGE], &Unattended)
            .unwrap();
        eprintln!("{}", r.to_json()["body"]);
        let out = &study[0][0];
        let mut err = Vec::new();
        for f in hidden.0..hidden.1 {
            for &m in &model.rigid_bodies[foot].markers {
                assert_eq!(
                    out.provenance(f, m),
                    Provenance::filled(FillMethod::Body),
                    "frame {f}, marker {}",
                    m.one_based()
                );
                let (a, t) = (
                    out.position_mm(f, m).unwrap(),
                    truth.position_mm(f, m).unwrap(),
                );
                err.push(((0..3).map(|i| (a[i] - t[i]).powi(2)).sum::<f32>() as f64).sqrt());
            }
        }
        let med = median(&mut err).unwrap();
        assert!(med < 30.0, "median error {med:.1} mm");
        let mid = (all_hidden.0 + all_hidden.1) / 2;
        assert!(!out.is_valid(mid, MarkerIndex(0)));
        let body = r
            .get::<BodyReport>("body", crate::engine::stage::BlockAt::default())
            .unwrap();
        let head = body.bodies.iter().find(|b| b.body == "Head").unwrap();
        assert_eq!(
            head.estimator,
            Some(BodyEstimator::RelativePose),
            "{head:?}"
        );
        assert!(!head.refused);
        // Every fill carries the chosen estimator's trial error, the stage's own measure of
        // its gaps' difficulty, for the expected-error pass to scale; measured samples none.
        let tried = head
            .trial
            .as_ref()
            .and_then(|t| t.relative_pose_mm)
            .unwrap() as f32;
        for f in hidden.0..hidden.1 {
            for &m in &model.rigid_bodies[foot].markers {
                assert_eq!(out.expected_error_mm(f, m), Some(tried));
            }
        }
        assert_eq!(out.expected_error_mm(hidden.0 - 1, MarkerIndex(0)), None);

        // The right foot hidden for 4 s: refused at the default limit, filled without one.
        let feet = model
            .rigid_bodies
            .iter()
            .position(|b| b.name == "FootR")
            .unwrap();
        let mut rec = truth.clone();
        for f in hidden.0..hidden.1 {
            for &m in &model.rigid_bodies[feet].markers {
                rec.set(f, m, [f32::NAN; 3], Provenance::MISSING);
            }
        }
        let m0 = model.rigid_bodies[feet].markers[0];
        let mid = (hidden.0 + hidden.1) / 2;
        for (limit, filled) in [
            (model.params.body.max_trial_mm, false),
            (f64::INFINITY, true),
        ] {
            let mut model = model.clone();
            model.params.body.max_trial_mm = limit;
            let mut study = vec![vec![rec.clone()]];
            let r =
                crate::engine::run::run(&mut study, &model, &[&within::STAGE, &STAGE], &Unattended)
                    .unwrap();
            let body = r
                .get::<BodyReport>("body", crate::engine::stage::BlockAt::default())
                .unwrap();
            let foot = body.bodies.iter().find(|b| b.body == "FootR").unwrap();
            assert_eq!(foot.refused, !filled, "{foot:?}");
            assert_eq!(study[0][0].is_valid(mid, m0), filled);
        }
    }
}
