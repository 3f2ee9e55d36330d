//! Rigid-body correction within one block: per body, a template from the block itself; in every
//! frame with enough markers, the rigid fit fills the missing markers and replaces present ones
//! that sit far from the fitted template (LED jumps). Runs of frames with too few markers (or
//! a fit gated for near-collinear markers) up to the model's maximum gap are bridged over time
//! (the body pose interpolated, or each marker then a fit); longer runs stay missing and are
//! counted.

use crate::engine::bodies::{FrameFit, SpreadTable, body_template, fit_frame, observed};
use crate::engine::interp::{
    Interpolant, TemporalOptions, bridge_gap, context_frames, missing_runs, stretches_beside,
};
use crate::engine::position;
use crate::engine::rigid::{Template, fit_rigid};
use crate::engine::stage::{
    BlockAt, BlockContext, BlockStage, Control, Report, Run, Section, Stage, StageError, Table,
    Unattended, check,
};
use crate::model::marker_model::RigidParams;
use crate::model::stats::{complete_share, median};
use crate::model::{
    FillMethod, GapMethod, MarkerIndex, MarkerModel, Provenance, ProvenanceKind, Recording,
};
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::Serialize;
use std::ops::Range;

pub static STAGE: Stage = Stage {
    name: "within",
    title: "rigid bodies within each block: fills and LED-jump repairs by rigid fit, short gaps bridged",
    help: "Per rigid body a template from the block's own frames; every frame with rigid.fit_min_markers markers is fitted (Kabsch), filling the missing markers and replacing present ones farther than rigid.outlier_residual_mm from the fit (LED jumps); runs of frames without a fit up to rigid.max_gap_s are bridged over time by rigid.gap_method.",
    writes: &[
        FillMethod::RigidWithin,
        FillMethod::PoseInterpolation,
        FillMethod::Spline,
    ],
    params: &["rigid"],
    report_key: "within",
    keeps_rigid: false,
    keeps_measured: false,
    run: Run::Block(&Within),
};

struct Within;

impl BlockStage for Within {
    fn run(&self, rec: &mut Recording, cx: &BlockContext) -> Result<Box<dyn Report>, StageError> {
        Ok(Box::new(correct_within_in_place(
            rec, cx.model, cx.control,
        )?))
    }
}

impl Report for WithinReport {
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    fn sections(&self, _: BlockAt) -> Vec<Section> {
        let mut t = Table::new(&[
            "body",
            "complete",
            "filled",
            "replaced",
            "bridged",
            "gaps left",
            "gated",
            "spread mm",
        ]);
        for (i, b) in self.bodies.iter().enumerate() {
            let spreads: Vec<f64> = b.template_spread_mm.iter().flatten().copied().collect();
            t.row(
                vec![
                    b.name.clone(),
                    format!(
                        "{:.1} -> {:.1} %",
                        100.0 * b.complete_before,
                        100.0 * b.complete_after
                    ),
                    b.filled.to_string(),
                    b.replaced.to_string(),
                    b.bridged_samples.to_string(),
                    format!("{} ({} frames)", b.gaps_left, b.gap_frames_left),
                    b.gated_frames.to_string(),
                    if spreads.is_empty() {
                        "-".into()
                    } else {
                        format!("{:.1}", spreads.iter().sum::<f64>() / spreads.len() as f64)
                    },
                ],
                Some(i),
            );
        }
        vec![Section::Table(t)]
    }

    fn merge(&mut self, _: &dyn Report) -> bool {
        false
    }
}

/// What the stage did to one rigid body.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct BodyReport {
    pub name: String,
    /// The body's markers, 1-based as in the model file.
    pub markers: Vec<usize>,
    /// Per marker (model order within the body), the template's spread in mm.
    pub template_spread_mm: Vec<Option<f64>>,
    pub template_frames: usize,
    /// Share of frames with every marker of the body present, before and after.
    pub complete_before: f64,
    pub complete_after: f64,
    /// Samples filled by the rigid fit, and present samples replaced (LED jumps).
    pub filled: usize,
    pub replaced: usize,
    /// Per marker (in the order of `markers`): samples filled by any means, and replaced.
    pub filled_per_marker: Vec<usize>,
    pub replaced_per_marker: Vec<usize>,
    /// Frames fitted (enough markers present and not gated).
    pub fitted_frames: usize,
    /// Frames whose present markers were too close to collinear to fit.
    pub gated_frames: usize,
    /// Frames with fewer markers present than a fit needs.
    pub too_few_frames: usize,
    /// Median RMS residual of the fits, mm.
    pub median_fit_rms_mm: Option<f64>,
    /// How frames without a fit were bridged ("pose", "spline", "pchip").
    pub gap_method: String,
    /// Frames without a fit bridged over time, and the samples filled there.
    pub bridged_frames: usize,
    pub bridged_samples: usize,
    /// Runs of frames without a fit left as they are (longer than the limit, or at the start
    /// or end of the recording), and their frames.
    pub gaps_left: usize,
    pub gap_frames_left: usize,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct WithinReport {
    pub bodies: Vec<BodyReport>,
}

/// One change to one sample of a body (marker body-local).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Edit {
    pub frame: usize,
    pub local: usize,
    pub position_mm: [f64; 3],
    pub provenance: Provenance,
    /// The stage's own measure of the fill's difficulty, mm, where it has one (the pose
    /// bridge's test error).
    pub expected_mm: Option<f32>,
}

/// What correcting one body over a range of frames produced.
#[derive(Clone, Debug, Default)]
pub struct BodyCorrection {
    pub edits: Vec<Edit>,
    pub fitted_frames: usize,
    pub gated_frames: usize,
    pub too_few_frames: usize,
    pub fit_rms_mm: Vec<f64>,
    pub bridged_frames: usize,
    pub gaps_left: usize,
    pub gap_frames_left: usize,
}

fn to_array(p: Point3<f64>) -> [f64; 3] {
    [p.x, p.y, p.z]
}

/// Corrects one body over `frames`: rigid fits fill and replace; runs of frames without a fit
/// that lie inside the range, between fitted frames, and are no longer than the limit are
/// bridged over time by the model's gap method. The range's first and last frames anchor
/// nothing beyond it: callers pass margins.
pub fn correct_body(
    rec: &Recording,
    ms: &[MarkerIndex],
    template: &Template,
    p: &RigidParams,
    frames: Range<usize>,
) -> BodyCorrection {
    let start = frames.start;
    let spreads = SpreadTable::new(template);
    let mut fits: Vec<FrameFit> = frames
        .clone()
        .into_par_iter()
        .map(|f| fit_frame(&observed(rec, ms, f), template, &spreads, p))
        .collect();
    keep_abrupt_outliers(rec, ms, template, &mut fits, start, p.outlier_residual_mm);
    let mut c = BodyCorrection::default();
    // Rigid fills and replacements.
    for (j, fit) in fits.iter().enumerate() {
        let f = start + j;
        match *fit {
            FrameFit::Fitted {
                world_from_body,
                rms_mm,
                outliers,
            } => {
                c.fitted_frames += 1;
                c.fit_rms_mm.push(rms_mm);
                for (i, &m) in ms.iter().enumerate() {
                    let Some(t) = template.markers_in_body[i] else {
                        continue;
                    };
                    let provenance = if outliers & (1 << i) != 0 {
                        Provenance::replaced(FillMethod::RigidWithin)
                    } else if !rec.is_valid(f, m) {
                        Provenance::filled(FillMethod::RigidWithin)
                    } else {
                        continue;
                    };
                    c.edits.push(Edit {
                        frame: f,
                        local: i,
                        position_mm: to_array(world_from_body * t),
                        provenance,
                        expected_mm: None,
                    });
                }
            }
            FrameFit::Gated => c.gated_frames += 1,
            FrameFit::TooFew => c.too_few_frames += 1,
        }
    }
    // Runs without a fit, bridged over time.
    let fitted: Vec<Option<Isometry3<f64>>> = fits
        .iter()
        .map(|f| match f {
            FrameFit::Fitted {
                world_from_body, ..
            } => Some(*world_from_body),
            _ => None,
        })
        .collect();
    let max_frames = (p.max_gap_s * rec.rate_hz()).floor() as usize;
    let opts = TemporalOptions {
        interpolant: match p.gap_method {
            GapMethod::Pchip => Interpolant::Pchip,
            _ => Interpolant::Spline,
        },
        max_gap_s: p.max_gap_s,
        lowpass_hz: p.lowpass_hz,
        ..Default::default()
    };
    for (a, b) in missing_runs(&fitted) {
        let anchored = a > 0 && b < fitted.len();
        if !anchored || b - a > max_frames {
            c.gaps_left += 1;
            c.gap_frames_left += b - a;
            continue;
        }
        let before = c.edits.len();
        let ok = match p.gap_method {
            GapMethod::Pose => bridge_pose(rec, ms, template, &fitted, start, a, b, &opts, &mut c),
            GapMethod::Spline | GapMethod::Pchip => {
                bridge_markers(rec, ms, template, &fits, start, a, b, &opts, &mut c)
            }
        };
        if ok {
            c.bridged_frames += b - a;
        } else {
            c.edits.truncate(before);
            c.gaps_left += 1;
            c.gap_frames_left += b - a;
        }
    }
    if p.blend_ends {
        c.edits.sort_by_key(|e| (e.frame, e.local));
        blend_fill_ends(rec, ms, template, &fits, start, &mut c.edits);
    }
    c
}

/// The body's pose fitted to the markers of `obs` outside `excluded` (a bit per marker), if
/// at least three of them are seen: where the others put a marker left out.
fn fit_without(
    template: &Template,
    obs: &[Option<Point3<f64>>],
    excluded: u64,
) -> Option<Isometry3<f64>> {
    let (b, w): (Vec<Point3<f64>>, Vec<Point3<f64>>) = (0..obs.len().min(64))
        .filter(|&k| excluded & (1 << k) == 0)
        .filter_map(|k| Some((template.markers_in_body[k]?, obs[k]?)))
        .unzip();
    if b.len() < 3 {
        return None;
    }
    Some(fit_rigid(&b, &w)?.world_from_body)
}

/// A run of outlier frames must step in or out by at least this share of
/// `rigid.outlier_residual_mm` to count as an LED jump.
const ABRUPT_SHARE: f64 = 0.5;

/// Keeps an outlier only where its marker stepped away from the fit: a run of frames in which
/// a present marker was left out of the fit counts as a jump if its residual (measured minus
/// fitted) changed by at least [`ABRUPT_SHARE`] x `limit_mm` between the run's first frame and
/// the fitted frame before it, or its last frame and the one after; where neither neighbour
/// has a residual (a gap, the range's end), it counts too. A residual that crosses the limit
/// gradually is the cluster deforming (skin markers: CMU's back marker drifted 36 mm from its
/// torso over 68 frames of smooth motion and was replaced), not an error: its measurements
/// stay.
fn keep_abrupt_outliers(
    rec: &Recording,
    ms: &[MarkerIndex],
    template: &Template,
    fits: &mut [FrameFit],
    start: usize,
    limit_mm: f64,
) {
    // Marker i's offset from where the body's other markers put it at frame j (a fit
    // without it: a fit with it would be pulled towards it, and its residual would step when
    // it is left out, whatever the marker did).
    let residual = |j: usize, i: usize| -> Option<Vector3<f64>> {
        if j >= fits.len() {
            return None;
        }
        let f = start + j;
        let obs = observed(rec, ms, f);
        let x = obs[i]?;
        let t = template.markers_in_body[i]?;
        let pose = fit_without(template, &obs, 1 << i)?;
        Some(x.coords - (pose * t).coords)
    };
    let is_outlier = |fit: &FrameFit, i: usize| match fit {
        FrameFit::Fitted { outliers, .. } => outliers & (1 << i) != 0,
        _ => false,
    };
    let mut deforming: Vec<(usize, usize)> = Vec::new();
    for i in 0..ms.len().min(64) {
        let mut j = 0;
        while j < fits.len() {
            if !is_outlier(&fits[j], i) {
                j += 1;
                continue;
            }
            let a = j;
            while j < fits.len() && is_outlier(&fits[j], i) {
                j += 1;
            }
            let b = j;
            let step = |inner: usize, outer: Option<usize>| -> Option<f64> {
                let outer = outer.filter(|&o| o < fits.len() && !is_outlier(&fits[o], i))?;
                Some((residual(inner, i)? - residual(outer, i)?).norm())
            };
            let steps: Vec<f64> = [step(a, a.checked_sub(1)), step(b - 1, Some(b))]
                .into_iter()
                .flatten()
                .collect();
            let abrupt = steps.is_empty() || steps.iter().any(|&d| d >= ABRUPT_SHARE * limit_mm);
            if !abrupt {
                deforming.extend((a..b).map(|k| (k, i)));
            }
        }
    }
    for (j, i) in deforming {
        if let FrameFit::Fitted { outliers, .. } = &mut fits[j] {
            *outliers &= !(1u64 << i);
        }
    }
}

/// Makes the fills and replacements of each run (rigid, and bridged over time) meet the
/// measured samples on either side: the marker's offset from where the body's other markers
/// put it (a fit without it, as in the run, where the body has three others; else the fit
/// with it), in the body's frame, at the frame before the run and at the frame after it, is
/// blended linearly across the run and turned with the body. A cluster that deforms (skin
/// markers) then has no step at the run's ends, and short runs follow the measured motion: a
/// CMU back marker filled for two frames between measured ones had been 24 mm off, the
/// template's shape, not the frame's. A run with a measured end on one side only keeps that
/// side's offset. Runs with neither keep the plain fill. `edits` must be sorted by frame.
fn blend_fill_ends(
    rec: &Recording,
    ms: &[MarkerIndex],
    template: &Template,
    fits: &[FrameFit],
    start: usize,
    edits: &mut [Edit],
) {
    let fitted = |j: usize| match fits.get(j) {
        Some(FrameFit::Fitted {
            world_from_body,
            outliers,
            ..
        }) => Some((*world_from_body, *outliers)),
        _ => None,
    };
    // The offset measured - fitted at a frame (index into `fits`) in the body's frame, and the
    // body's rotation there, if the marker is measured and not an outlier.
    let offset = |j: usize, i: usize| -> Option<(Vector3<f64>, UnitQuaternion<f64>)> {
        let (pose, outliers) = fitted(j)?;
        if outliers & (1 << i) != 0 {
            return None;
        }
        let f = start + j;
        let m = ms[i];
        if !rec.provenance(f, m).is_measured() {
            return None;
        }
        let x = position(rec, f, m)?;
        let t = template.markers_in_body[i]?;
        let obs = observed(rec, ms, f);
        let pose = fit_without(template, &obs, outliers | 1 << i).unwrap_or(pose);
        Some((pose.rotation.inverse() * (x - pose * t), pose.rotation))
    };
    for i in 0..ms.len().min(64) {
        // Runs of consecutive edited frames of marker i (edits are sorted by frame).
        let mine: Vec<usize> = (0..edits.len()).filter(|&e| edits[e].local == i).collect();
        let mut r = 0;
        while r < mine.len() {
            let mut s = r + 1;
            while s < mine.len() && edits[mine[s]].frame == edits[mine[s - 1]].frame + 1 {
                s += 1;
            }
            let (fa, fb) = (edits[mine[r]].frame, edits[mine[s - 1]].frame + 1);
            let (a, b) = (fa - start, fb - start);
            let left = a.checked_sub(1).and_then(|j| offset(j, i));
            let right = offset(b, i);
            let run = &mine[r..s];
            r = s;
            let (left, right) = match (left, right) {
                (Some(l), Some(r)) => (l, r),
                (Some(l), None) => (l, l),
                (None, Some(r)) => (r, r),
                _ => continue,
            };
            for &e in run {
                let e = &mut edits[e];
                let j = e.frame - start;
                let s = (j + 1 - a) as f64 / (b - a + 1) as f64;
                let d = left.0 + (right.0 - left.0) * s;
                let rotation = match fitted(j) {
                    Some((pose, _)) => pose.rotation,
                    None => left.1.slerp(&right.1, s),
                };
                let d = rotation * d;
                for k in 0..3 {
                    e.position_mm[k] += d[k];
                }
            }
        }
    }
}

/// The body's poses over frames `a..b` of `fitted` (taken as unknown there), interpolated
/// from the fitted poses on either side (translation and sign-continuous quaternion by
/// `opts`).
fn interpolate_poses(
    fitted: &[Option<Isometry3<f64>>],
    a: usize,
    b: usize,
    rate_hz: f64,
    opts: &TemporalOptions,
) -> Option<Vec<Isometry3<f64>>> {
    let ctx = context_frames(b - a, rate_hz, opts);
    let lo = a.saturating_sub(ctx + 1);
    let hi = (b + ctx + 1).min(fitted.len());
    let window: Vec<Option<Isometry3<f64>>> = (lo..hi)
        .map(|j| if (a..b).contains(&j) { None } else { fitted[j] })
        .collect();
    let translations: Vec<Option<[f64; 3]>> = window
        .iter()
        .map(|p| p.map(|p| to_array(Point3::from(p.translation.vector))))
        .collect();
    // Quaternions made sign-continuous along the window.
    let mut last: Option<UnitQuaternion<f64>> = None;
    let rotations: Vec<Option<[f64; 4]>> = window
        .iter()
        .map(|p| {
            p.map(|p| {
                let mut q = p.rotation;
                if last.is_some_and(|l| l.coords.dot(&q.coords) < 0.0) {
                    q = UnitQuaternion::new_unchecked(-q.into_inner());
                }
                last = Some(q);
                let v = q.coords;
                [v.x, v.y, v.z, v.w]
            })
        })
        .collect();
    let ts = bridge_gap(&translations, a - lo, b - lo, rate_hz, opts)?;
    let qs = bridge_gap(&rotations, a - lo, b - lo, rate_hz, opts)?;
    Some(
        ts.iter()
            .zip(&qs)
            .map(|(t, q)| {
                let rotation =
                    UnitQuaternion::new_normalize(Quaternion::new(q[3], q[0], q[1], q[2]));
                Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), rotation)
            })
            .collect(),
    )
}

/// A body turns onto two seen markers only if every marker's template spread is at most
/// this, mm ...
const HINGE_MAX_SPREAD_MM: f64 = 3.0;
/// ... and the two keep their template distance to within this, mm.
const HINGE_MAX_STRETCH_MM: f64 = 5.0;

/// The interpolated `pose` turned onto the two markers of `obs` seen (the smallest rotation
/// that brings the line between them onto the measured one, about their midpoint), where
/// exactly two are seen and the body holds its shape ([`HINGE_MAX_SPREAD_MM`],
/// [`HINGE_MAX_STRETCH_MM`]): only the turn about that line is left to the interpolation.
fn hinge(
    template: &Template,
    obs: &[Option<Point3<f64>>],
    pose: &Isometry3<f64>,
) -> Option<Isometry3<f64>> {
    let seen: Vec<(Point3<f64>, Point3<f64>)> = (0..obs.len())
        .filter_map(|i| Some((template.markers_in_body[i]?, obs[i]?)))
        .collect();
    let [(ba, wa), (bb, wb)] = seen[..] else {
        return None;
    };
    if template
        .spread_mm
        .iter()
        .any(|s| s.is_none_or(|s| s > HINGE_MAX_SPREAD_MM))
    {
        return None;
    }
    let (pa, pb) = (pose * ba, pose * bb);
    if ((wb - wa).norm() - (bb - ba).norm()).abs() > HINGE_MAX_STRETCH_MM {
        return None;
    }
    let turn = UnitQuaternion::rotation_between(&(pb - pa), &(wb - wa))?;
    let (from, to) = (nalgebra::center(&pa, &pb), nalgebra::center(&wa, &wb));
    let world_from_world = Translation3::from(to.coords)
        * Isometry3::from_parts(Translation3::identity(), turn)
        * Translation3::from(-from.coords);
    Some(world_from_world * pose)
}

/// The interpolated `pose` of a frame placed on the markers of `obs` seen there: turned onto
/// them where two are seen and the body holds its shape ([`hinge`]), else shifted by their
/// mean offset.
fn pin_pose(
    template: &Template,
    obs: &[Option<Point3<f64>>],
    pose: Isometry3<f64>,
) -> Isometry3<f64> {
    if let Some(turned) = hinge(template, obs, &pose) {
        return turned;
    }
    let shifts: Vec<Vector3<f64>> = (0..obs.len())
        .filter_map(|i| Some(obs[i]? - pose * template.markers_in_body[i]?))
        .collect();
    let mut pose = pose;
    if !shifts.is_empty() {
        pose.translation.vector += shifts.iter().sum::<Vector3<f64>>() / shifts.len() as f64;
    }
    pose
}

/// The body's poses over frames `a..b` of `fitted` (taken as unknown there), each pinned on
/// the markers `seen(j)` says are seen in frame `j` (an index into `fitted`): the poses are
/// interpolated from the fitted ones on either side, then, where two markers are seen and the
/// body holds its shape, turned onto them ([`hinge`]); those frames are then knots of a second
/// interpolation of the frames between them, so that a foot seen by its heel and toe in the
/// middle of a long gap turns the frames around them too (HDM05 mm, a foot kicking through a
/// 0.8 s run without a fit: the toe of the poses interpolated from the run's ends only erred up
/// to 195 mm, 1.6 mm where heel and fifth metatarsal were seen). The others are pinned by
/// [`pin_pose`].
#[allow(clippy::too_many_arguments)]
fn bridge_poses(
    template: &Template,
    fitted: &[Option<Isometry3<f64>>],
    a: usize,
    b: usize,
    rate_hz: f64,
    opts: &TemporalOptions,
    seen: &dyn Fn(usize) -> Vec<Option<Point3<f64>>>,
) -> Option<Vec<Isometry3<f64>>> {
    let first = interpolate_poses(fitted, a, b, rate_hz, opts)?;
    let seen: Vec<Vec<Option<Point3<f64>>>> = (a..b).map(seen).collect();
    let knots: Vec<Option<Isometry3<f64>>> = first
        .iter()
        .zip(&seen)
        .map(|(pose, obs)| hinge(template, obs, pose))
        .collect();
    let mut poses = first;
    if knots.iter().any(Option::is_some) {
        // The window the gap's interpolation reads (a shorter run reads less of it).
        let ctx = context_frames(b - a, rate_hz, opts);
        let lo = a.saturating_sub(ctx + 1);
        let hi = (b + ctx + 1).min(fitted.len());
        let mut with_knots = fitted[lo..hi].to_vec();
        for (j, k) in knots.iter().enumerate() {
            with_knots[a - lo + j] = *k;
        }
        for (ra, rb) in missing_runs(&knots) {
            let (ra, rb) = (a - lo + ra, a - lo + rb);
            let Some(between) = interpolate_poses(&with_knots, ra, rb, rate_hz, opts) else {
                continue;
            };
            poses[ra + lo - a..rb + lo - a].copy_from_slice(&between);
        }
    }
    Some(
        poses
            .into_iter()
            .zip(&seen)
            .map(|(pose, obs)| pin_pose(template, obs, pose))
            .collect(),
    )
}

/// The pose bridge's own measure of a gap's difficulty: the same bridge over stretches of
/// the gap's length where the body was fitted (and at their ends), the nearest on either
/// side of the gap ([`stretches_beside`]), with the gap's pattern of seen markers copied frame
/// by frame; the mean distance by which it misses the markers the pattern hides, over both
/// stretches, mm (None where no such stretch is found). A bridge's error is the body's motion
/// it cannot see, and the motion beside a gap is seen: on the demo, feet hidden for 0.4-0.9 s
/// erred 8-43 mm where the pools of the feet's bridges said 7.5-19 mm per marker, whatever the
/// gap.
#[allow(clippy::too_many_arguments)]
fn pose_bridge_test_mm(
    rec: &Recording,
    ms: &[MarkerIndex],
    template: &Template,
    fitted: &[Option<Isometry3<f64>>],
    start: usize,
    a: usize,
    b: usize,
    opts: &TemporalOptions,
) -> Option<f32> {
    let len = b - a;
    let stretch_ok = |s: usize| {
        s >= 1 && s + len < fitted.len() && fitted[s - 1..=s + len].iter().all(Option::is_some)
    };
    // The gap's pattern of seen markers, frame by frame.
    let pattern: Vec<Vec<Option<Point3<f64>>>> =
        (a..b).map(|j| observed(rec, ms, start + j)).collect();
    let mut tests = Vec::new();
    for s in stretches_beside(a, b, stretch_ok).into_iter().flatten() {
        let here: Vec<Vec<Option<Point3<f64>>>> =
            (s..s + len).map(|j| observed(rec, ms, start + j)).collect();
        // Frame `j` of the stretch sees the markers frame `j` of the gap saw.
        let seen = |j: usize| -> Vec<Option<Point3<f64>>> {
            let (pattern, here) = (&pattern[j - s], &here[j - s]);
            (0..ms.len()).map(|i| pattern[i].and(here[i])).collect()
        };
        let Some(poses) = bridge_poses(template, fitted, s, s + len, rec.rate_hz(), opts, &seen)
        else {
            continue;
        };
        let (mut sum, mut n) = (0.0, 0usize);
        for (j, pose) in poses.into_iter().enumerate() {
            for i in (0..ms.len()).filter(|&i| pattern[j][i].is_none()) {
                if let (Some(x), Some(t)) = (here[j][i], template.markers_in_body[i]) {
                    sum += (pose * t - x).norm();
                    n += 1;
                }
            }
        }
        if n > 0 {
            tests.push(sum / n as f64);
        }
    }
    (!tests.is_empty()).then(|| (tests.iter().sum::<f64>() / tests.len() as f64) as f32)
}

/// Bridges frames `a..b` (indices into `fitted`, which starts at frame `start`) by
/// interpolating the body pose and pinning it on any markers still measured there
/// ([`bridge_poses`]). Each fill carries the bridge's test error ([`pose_bridge_test_mm`]).
#[allow(clippy::too_many_arguments)]
fn bridge_pose(
    rec: &Recording,
    ms: &[MarkerIndex],
    template: &Template,
    fitted: &[Option<Isometry3<f64>>],
    start: usize,
    a: usize,
    b: usize,
    opts: &TemporalOptions,
    c: &mut BodyCorrection,
) -> bool {
    let seen = |j: usize| observed(rec, ms, start + j);
    let Some(poses) = bridge_poses(template, fitted, a, b, rec.rate_hz(), opts, &seen) else {
        return false;
    };
    let test_mm = pose_bridge_test_mm(rec, ms, template, fitted, start, a, b, opts);
    for (j, pose) in poses.into_iter().enumerate() {
        let f = start + a + j;
        for (i, &m) in ms.iter().enumerate() {
            if let Some(tb) = template.markers_in_body[i]
                && !rec.is_valid(f, m)
            {
                c.edits.push(Edit {
                    frame: f,
                    local: i,
                    position_mm: to_array(pose * tb),
                    provenance: Provenance::filled(FillMethod::PoseInterpolation),
                    expected_mm: test_mm,
                });
            }
        }
    }
    true
}

/// Bridges frames `a..b` by interpolating each marker over time (the rigid fills count as
/// knots), then fitting the body to the measured and interpolated markers of each frame.
#[allow(clippy::too_many_arguments)]
fn bridge_markers(
    rec: &Recording,
    ms: &[MarkerIndex],
    template: &Template,
    fits: &[FrameFit],
    start: usize,
    a: usize,
    b: usize,
    opts: &TemporalOptions,
    c: &mut BodyCorrection,
) -> bool {
    let ctx = context_frames(b - a, rec.rate_hz(), opts);
    let lo = a.saturating_sub(ctx + 1);
    let hi = (b + ctx + 1).min(fits.len());
    let k = ms.len();
    // Per marker, its value over the window: measured (not an outlier) or fitted.
    let mut interpolated: Vec<Vec<Option<[f64; 3]>>> = Vec::with_capacity(k);
    for (i, &m) in ms.iter().enumerate() {
        let series: Vec<Option<[f64; 3]>> = (lo..hi)
            .map(|j| {
                let f = start + j;
                let fit = fits[j];
                let outlier =
                    matches!(fit, FrameFit::Fitted { outliers, .. } if outliers & (1 << i) != 0);
                if rec.provenance(f, m).is_measured() && !outlier {
                    return position(rec, f, m).map(to_array);
                }
                match (fit, template.markers_in_body[i]) {
                    (
                        FrameFit::Fitted {
                            world_from_body, ..
                        },
                        Some(t),
                    ) => Some(to_array(world_from_body * t)),
                    _ => None,
                }
            })
            .collect();
        let mut full = series.clone();
        for (ra, rb) in missing_runs(&series[a - lo..b - lo]) {
            let (ra, rb) = (ra + a - lo, rb + a - lo);
            let Some(v) = bridge_gap(&series, ra, rb, rec.rate_hz(), opts) else {
                return false;
            };
            for (x, p) in v.into_iter().enumerate() {
                full[ra + x] = Some(p);
            }
        }
        interpolated.push(full);
    }
    for j in a..b {
        let f = start + j;
        let (body, world): (Vec<Point3<f64>>, Vec<Point3<f64>>) = (0..k)
            .filter_map(|i| {
                let w = interpolated[i][j - lo]?;
                Some((template.markers_in_body[i]?, Point3::new(w[0], w[1], w[2])))
            })
            .unzip();
        let fit = fit_rigid(&body, &world);
        for (i, &m) in ms.iter().enumerate() {
            if rec.is_valid(f, m) {
                continue;
            }
            let value = match (&fit, template.markers_in_body[i]) {
                (Some(fit), Some(t)) => Some(to_array(fit.world_from_body * t)),
                _ => interpolated[i][j - lo],
            };
            if let Some(position_mm) = value {
                c.edits.push(Edit {
                    frame: f,
                    local: i,
                    position_mm,
                    provenance: Provenance::filled(FillMethod::Spline),
                    expected_mm: None,
                });
            }
        }
    }
    true
}

/// Applies a body's edits to a recording, with the expected errors they carry.
pub fn apply_edits(out: &mut Recording, ms: &[MarkerIndex], edits: &[Edit]) {
    for e in edits {
        let p = e.position_mm;
        out.set(
            e.frame,
            ms[e.local],
            [p[0] as f32, p[1] as f32, p[2] as f32],
            e.provenance,
        );
    }
    out.give_expected_errors_mm(
        edits
            .iter()
            .filter_map(|e| Some((e.frame, ms[e.local], e.expected_mm?))),
    );
}

/// Runs the within-block rigid stage. `rec` must be in model order (see `io::bind`).
pub fn correct_within(rec: &Recording, model: &MarkerModel) -> (Recording, WithinReport) {
    match correct_within_with(rec, model, &Unattended) {
        Ok(done) => done,
        // Unattended work is never cancelled.
        Err(_) => (rec.clone(), WithinReport::default()),
    }
}

/// [`correct_within`] with progress per body, stopping at a cancel.
pub fn correct_within_with(
    rec: &Recording,
    model: &MarkerModel,
    control: &dyn Control,
) -> Result<(Recording, WithinReport), StageError> {
    let mut out = rec.clone();
    let report = correct_within_in_place(&mut out, model, control)?;
    Ok((out, report))
}

/// [`correct_within_with`] on `rec` itself, without a copy (an hour's is 0.7 GB). The same
/// result: a body reads and writes only its own markers, and no marker is in two bodies
/// (the model says so), so what one body changed is never seen by another. Stopped by
/// `control`, `rec` keeps the bodies done so far.
pub fn correct_within_in_place(
    rec: &mut Recording,
    model: &MarkerModel,
    control: &dyn Control,
) -> Result<WithinReport, StageError> {
    let p = &model.params.rigid;
    let mut report = WithinReport::default();
    for (bi, body) in model.rigid_bodies.iter().enumerate() {
        check(control)?;
        control.progress(bi as f64 / model.rigid_bodies.len() as f64, &body.name);
        let ms = &body.markers;
        let template = body_template(rec, ms, p, &|_| false);
        let complete_before = complete_share(rec, ms);
        let mut c = correct_body(rec, ms, &template, p, 0..rec.frames());
        apply_edits(rec, ms, &c.edits);
        let out = &*rec;
        let count = |pick: &dyn Fn(Provenance) -> bool| {
            let mut per = vec![0usize; ms.len()];
            for e in c.edits.iter().filter(|e| pick(e.provenance)) {
                per[e.local] += 1;
            }
            per
        };
        let rigid_filled = Provenance::filled(FillMethod::RigidWithin);
        report.bodies.push(BodyReport {
            name: body.name.clone(),
            markers: ms.iter().map(|m| m.one_based()).collect(),
            template_spread_mm: template.spread_mm.clone(),
            template_frames: template.frames_used,
            complete_before,
            complete_after: complete_share(out, ms),
            filled: c
                .edits
                .iter()
                .filter(|e| e.provenance == rigid_filled)
                .count(),
            replaced: c
                .edits
                .iter()
                .filter(|e| matches!(e.provenance.kind(), ProvenanceKind::Replaced(_)))
                .count(),
            filled_per_marker: count(&|p| matches!(p.kind(), ProvenanceKind::Filled(_))),
            replaced_per_marker: count(&|p| matches!(p.kind(), ProvenanceKind::Replaced(_))),
            fitted_frames: c.fitted_frames,
            gated_frames: c.gated_frames,
            too_few_frames: c.too_few_frames,
            median_fit_rms_mm: median(&mut c.fit_rms_mm),
            gap_method: p.gap_method.name().to_owned(),
            bridged_frames: c.bridged_frames,
            bridged_samples: c
                .edits
                .iter()
                .filter(|e| e.provenance != rigid_filled)
                .filter(|e| matches!(e.provenance.kind(), ProvenanceKind::Filled(_)))
                .count(),
            gaps_left: c.gaps_left,
            gap_frames_left: c.gap_frames_left,
        });
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};

    fn errors_mm(
        out: &Recording,
        truth: &Recording,
        pick: impl Fn(Provenance) -> bool,
    ) -> Vec<f64> {
        let mut e = Vec::new();
        for f in 0..out.frames() {
            for m in 0..out.markers() {
                let mi = MarkerIndex(m);
                if pick(out.provenance(f, mi)) {
                    let (a, b) = (
                        out.position_mm(f, mi).unwrap(),
                        truth.position_mm(f, mi).unwrap(),
                    );
                    e.push(
                        (0..3)
                            .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                            .sum::<f64>()
                            .sqrt(),
                    );
                }
            }
        }
        e.sort_by(|a, b| a.total_cmp(b));
        e
    }

    #[test]
    fn a_marker_that_drifts_off_its_body_stays_and_one_that_jumps_is_replaced() {
        let demo = generate(&DemoConfig {
            seconds: 10.0,
            seed: 2,
            ..Default::default()
        });
        let mut rec = demo.truth.clone();
        let (drifting, jumping) = (MarkerIndex(0), MarkerIndex(1));
        // Head marker 1 slides 60 mm off its place over 2 s (skin, a loose headband), stays,
        // and slides back; head marker 2 jumps 40 mm for 100 frames.
        for f in 1000..3400 {
            let off = if f < 1960 {
                (f - 1000) as f32 / 960.0 * 60.0
            } else if f < 2440 {
                60.0
            } else {
                (3400 - f) as f32 / 960.0 * 60.0
            };
            let p = rec.position_mm(f, drifting).unwrap();
            rec.set(f, drifting, [p[0] + off, p[1], p[2]], Provenance::MEASURED);
        }
        for f in 3000..3100 {
            let p = rec.position_mm(f, jumping).unwrap();
            rec.set(f, jumping, [p[0], p[1] + 40.0, p[2]], Provenance::MEASURED);
        }
        let (out, _) = correct_within(&rec, &MarkerModel::audiomaze32());
        assert!(
            (1000..3400).all(|f| out.provenance(f, drifting).is_measured()),
            "the drifting marker was replaced"
        );
        assert!(
            (3000..3100).all(
                |f| out.provenance(f, jumping) == Provenance::replaced(FillMethod::RigidWithin)
            ),
            "the jump was kept"
        );
        let (a, b) = (
            out.position_mm(3050, jumping).unwrap(),
            demo.truth.position_mm(3050, jumping).unwrap(),
        );
        let back = (0..3)
            .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(back < 5.0, "the jump's replacement is {back} mm off");
    }

    #[test]
    fn a_fill_between_measured_frames_keeps_the_shape_the_body_has_there() {
        let demo = generate(&DemoConfig {
            seconds: 10.0,
            seed: 2,
            ..Default::default()
        });
        let mut seen = demo.truth.clone();
        let m = MarkerIndex(0);
        // Head marker 1 slides 60 mm off its template place over 2 s (a loose headband),
        // stays, and slides back; it is hidden for 2 frames while off and for 10 frames as it
        // slides back.
        for f in 1000..4400 {
            let off = if f < 1960 {
                (f - 1000) as f32 / 960.0 * 60.0
            } else if f < 3400 {
                60.0
            } else {
                (4400 - f) as f32 / 1000.0 * 60.0
            };
            let p = seen.position_mm(f, m).unwrap();
            seen.set(f, m, [p[0], p[1] + off, p[2]], Provenance::MEASURED);
        }
        let mut rec = seen.clone();
        let hidden: Vec<usize> = (2200..2202).chain(3800..3810).collect();
        for &f in &hidden {
            rec.set_missing(f, m);
        }
        let (out, _) = correct_within(&rec, &MarkerModel::audiomaze32());
        for &f in &hidden {
            assert_eq!(
                out.provenance(f, m),
                Provenance::filled(FillMethod::RigidWithin)
            );
            let (a, b) = (
                out.position_mm(f, m).unwrap(),
                seen.position_mm(f, m).unwrap(),
            );
            let e = (0..3)
                .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            // Offsets at the ends taken from the fit with the marker (pulled towards it) left
            // the sliding stretch's fills 1.4 mm off; from the fit without it, as in the gap,
            // and turned with the body, 0.03 mm.
            assert!(e < 0.5, "frame {f}: {e} mm off");
        }
    }

    #[test]
    fn fills_the_demo_close_to_the_truth_and_catches_jumps() {
        let demo = generate(&DemoConfig {
            seconds: 40.0,
            jumps_per_minute: 30.0,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let (out, report) = correct_within(&demo.recording, &model);
        let filled = errors_mm(&out, &demo.truth, |p| {
            p == Provenance::filled(FillMethod::RigidWithin)
        });
        assert!(filled.len() > 1000, "{} filled", filled.len());
        let median = filled[filled.len() / 2];
        let p90 = filled[filled.len() * 9 / 10];
        eprintln!(
            "rigid fill on the demo: {} samples, median {median:.2} mm, p90 {p90:.2} mm",
            filled.len()
        );
        assert!(
            median < 1.5 && p90 < 5.0,
            "filled: median {median:.2} mm, p90 {p90:.2} mm"
        );
        let replaced = errors_mm(&out, &demo.truth, |p| {
            p == Provenance::replaced(FillMethod::RigidWithin)
        });
        assert!(!replaced.is_empty());
        assert!(
            replaced[replaced.len() / 2] < 5.0,
            "replaced median {:.1} mm",
            replaced[replaced.len() / 2]
        );
        for b in &report.bodies {
            assert!(b.complete_after >= b.complete_before, "{}", b.name);
            assert!(
                b.template_spread_mm
                    .iter()
                    .all(|s| s.is_some_and(|s| s < 2.0)),
                "{}: {:?}",
                b.name,
                b.template_spread_mm
            );
        }
        let hand = report.bodies.iter().find(|b| b.name == "Hand").unwrap();
        assert!(
            hand.complete_after > hand.complete_before + 0.03,
            "{hand:?}"
        );
        // Nothing else changed: measured samples that were not replaced keep their values.
        for f in (0..out.frames()).step_by(13) {
            for m in 0..32 {
                let mi = MarkerIndex(m);
                if out.provenance(f, mi).is_measured() {
                    assert_eq!(out.position_mm(f, mi), demo.recording.position_mm(f, mi));
                }
            }
        }
        // Non-rigid markers are not touched by this stage.
        assert_eq!(
            crate::model::stats::dead_markers(&out, 0.1),
            vec![MarkerIndex(21)],
            "the knee stays dead here"
        );
    }

    #[test]
    fn bridges_frames_without_a_fit_and_leaves_long_gaps() {
        let demo = generate(&DemoConfig {
            seconds: 60.0,
            seed: 5,
            ..Default::default()
        });
        for method in [GapMethod::Pose, GapMethod::Spline, GapMethod::Pchip] {
            let mut model = MarkerModel::audiomaze32();
            model.params.rigid.gap_method = method;
            let (out, report) = correct_within(&demo.recording, &model);
            let stage = match method {
                GapMethod::Pose => FillMethod::PoseInterpolation,
                _ => FillMethod::Spline,
            };
            let e = errors_mm(&out, &demo.truth, |p| p == Provenance::filled(stage));
            let bridged: usize = report.bodies.iter().map(|b| b.bridged_samples).sum();
            assert_eq!(e.len(), bridged);
            assert!(e.len() > 100, "{method:?}: {} bridged", e.len());
            let (median, p90) = (e[e.len() / 2], e[e.len() * 9 / 10]);
            eprintln!(
                "{method:?}: {} samples bridged, median {median:.1} mm, p90 {p90:.1} mm; left {} runs",
                e.len(),
                report.bodies.iter().map(|b| b.gaps_left).sum::<usize>()
            );
            assert!(median < 30.0, "{method:?}: median {median:.1} mm");
        }
    }

    #[test]
    fn a_short_whole_body_gap_is_bridged_and_a_long_one_left() {
        let demo = generate(&DemoConfig {
            seconds: 20.0,
            seed: 9,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let head = &model.rigid_bodies[0];
        let mut rec = demo.truth.clone();
        let (short, long) = (2400..2496, 6000..6960); // 0.2 s and 2 s at 480 Hz
        for f in short.clone().chain(long.clone()) {
            for &m in &head.markers {
                rec.set_missing(f, m);
            }
        }
        let (out, report) = correct_within(&rec, &model);
        let hr = &report.bodies[0];
        assert_eq!(hr.name, "Head");
        assert_eq!((hr.gaps_left, hr.gap_frames_left), (1, long.len()));
        assert_eq!(hr.bridged_frames, short.len());
        assert_eq!(hr.bridged_samples, short.len() * head.markers.len());
        for f in long {
            assert!(head.markers.iter().all(|&m| !out.is_valid(f, m)));
        }
        let mut worst = 0.0f64;
        for f in short {
            for &m in &head.markers {
                assert_eq!(
                    out.provenance(f, m),
                    Provenance::filled(FillMethod::PoseInterpolation)
                );
                let (a, b) = (
                    out.position_mm(f, m).unwrap(),
                    demo.truth.position_mm(f, m).unwrap(),
                );
                let d = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f32>().sqrt();
                worst = worst.max(d as f64);
            }
        }
        assert!(worst < 30.0, "worst bridged head error {worst:.1} mm");
    }
}

#[cfg(test)]
mod pose_test_tests {
    use super::*;

    /// Four markers of a rigid plate, 100 Hz, translated along x by `x_mm(t)`.
    fn plate(x_mm: impl Fn(f64) -> f64) -> Recording {
        plate_posed(|t| Isometry3::translation(x_mm(t), 0.0, 1000.0))
    }

    /// The plate posed by `world_from_body(t)`.
    fn plate_posed(world_from_body: impl Fn(f64) -> Isometry3<f64>) -> Recording {
        let offsets = [
            [0.0, 0.0, 0.0],
            [80.0, 0.0, 0.0],
            [0.0, 60.0, 0.0],
            [30.0, 20.0, 50.0],
        ];
        let frames = 1000;
        let mut pos = Vec::with_capacity(frames * 4);
        for f in 0..frames {
            let pose = world_from_body(f as f64 / 100.0);
            for o in offsets {
                let p = pose * Point3::new(o[0], o[1], o[2]);
                pos.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
        let labels = (1..=4).map(|k| format!("P{k}")).collect();
        Recording::for_test(100.0, labels, pos)
    }

    /// The plate as `seen`, hidden over `gap`, corrected: the bridge's fills, their expected errors and
    /// their actual errors (mean, mm).
    fn bridged(truth: &Recording, seen: &Recording, gap: Range<usize>) -> (Vec<Edit>, f64) {
        let ms: Vec<MarkerIndex> = (0..4).map(MarkerIndex).collect();
        let mut rec = seen.clone();
        for f in gap.clone() {
            for &m in &ms {
                rec.set_missing(f, m);
            }
        }
        let p = RigidParams::default();
        let template = body_template(&rec, &ms, &p, &|_| false);
        let c = correct_body(&rec, &ms, &template, &p, 0..rec.frames());
        let fills: Vec<Edit> = c
            .edits
            .into_iter()
            .filter(|e| gap.contains(&e.frame))
            .collect();
        assert!(
            fills
                .iter()
                .all(|e| e.provenance == Provenance::filled(FillMethod::PoseInterpolation))
        );
        assert_eq!(fills.len(), gap.len() * 4);
        let actual = fills
            .iter()
            .map(|e| {
                let t = truth.position_mm(e.frame, ms[e.local]).unwrap();
                (0..3)
                    .map(|k| (e.position_mm[k] - t[k] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .sum::<f64>()
            / fills.len() as f64;
        (fills, actual)
    }

    #[test]
    fn a_pose_bridge_carries_its_test_beside_the_gap_as_expected_error() {
        // Steady walking: the bridge is exact and tests so.
        let steady = plate(|t| 1200.0 * t);
        let (fills, actual) = bridged(&steady, &steady, 500..560);
        let e = fills[0].expected_mm.expect("a test error");
        assert!(fills.iter().all(|f| f.expected_mm == Some(e)));
        assert!(e < 0.5 && actual < 0.5, "test {e} mm, actual {actual} mm");
        // A sway that a 0.6 s gap hides: the bridge errs, and the same bridge beside the
        // gap, where the sway goes on, says how much. The stretches tried are 61 frames
        // before and after the gap; with a period of 61 frames they see the sway as the gap
        // hid it (at other phases they see more or less of it: the reruns' ratio and pools
        // take the average).
        let sway = |t: f64| 1200.0 * t + 60.0 * (std::f64::consts::TAU * t * 100.0 / 61.0).sin();
        let swaying = plate(sway);
        let (fills, actual) = bridged(&swaying, &swaying, 500..560);
        let e = fills[0].expected_mm.expect("a test error") as f64;
        assert!(actual > 5.0, "the sway is not seen: {actual} mm");
        assert!(
            e > actual / 1.2 && e < actual * 1.2,
            "test {e} mm, actual {actual} mm"
        );
        // At another phase the test is still of the sway's size, not of steady walking's.
        let (fills, actual) = bridged(&swaying, &swaying, 520..580);
        let e = fills[0].expected_mm.expect("a test error") as f64;
        assert!(
            e > actual / 4.0 && e < actual * 4.0,
            "test {e} mm, actual {actual} mm"
        );
        // Where no stretch beside the gap is fitted throughout (two of the four markers
        // missing every 40 frames), there is no test.
        let mut holed = steady.clone();
        for f in (0..1000).filter(|f| f % 40 == 0) {
            holed.set_missing(f, MarkerIndex(0));
            holed.set_missing(f, MarkerIndex(1));
        }
        let (fills, _) = bridged(&steady, &holed, 500..560);
        assert!(fills.iter().all(|f| f.expected_mm.is_none()));
    }

    #[test]
    fn two_markers_seen_inside_a_long_gap_turn_the_frames_around_them() {
        // The plate turns to and fro about the vertical (0.8 rad at 1 Hz) while it walks; it
        // is unfitted over 0.6 s, and its first two markers are seen for 5 frames in the
        // middle.
        let truth = plate_posed(|t| {
            Isometry3::new(
                Vector3::new(1200.0 * t, 0.0, 1000.0),
                Vector3::z() * 0.8 * (std::f64::consts::TAU * t).sin(),
            )
        });
        let ms: Vec<MarkerIndex> = (0..4).map(MarkerIndex).collect();
        let gap = 500..560;
        let knots = 528..533;
        let mut rec = truth.clone();
        for f in gap.clone() {
            for &m in &ms[if knots.contains(&f) { 2 } else { 0 }..] {
                rec.set_missing(f, m);
            }
        }
        let p = RigidParams::default();
        let template = body_template(&rec, &ms, &p, &|_| false);
        let c = correct_body(&rec, &ms, &template, &p, 0..rec.frames());
        let error = |f: usize, i: usize, x: Point3<f64>| {
            let t = truth.position_mm(f, ms[i]).unwrap();
            (x - Point3::new(t[0] as f64, t[1] as f64, t[2] as f64)).norm()
        };
        let fills: Vec<(usize, usize, f64)> = c
            .edits
            .iter()
            .filter(|e| gap.contains(&e.frame))
            .map(|e| {
                let x = Point3::from(Vector3::from(e.position_mm));
                (e.frame, e.local, error(e.frame, e.local, x))
            })
            .collect();
        assert_eq!(fills.len(), gap.len() * 4 - knots.len() * 2);
        // Where the two are seen, the others are where they are.
        assert!(
            fills
                .iter()
                .filter(|(f, _, _)| knots.contains(f))
                .all(|(_, _, e)| *e < 1.0)
        );
        // Over the gap, half the error or less of poses interpolated from its ends alone.
        let mean = fills.iter().map(|(_, _, e)| e).sum::<f64>() / fills.len() as f64;
        let opts = TemporalOptions {
            max_gap_s: p.max_gap_s,
            lowpass_hz: p.lowpass_hz,
            ..Default::default()
        };
        let fitted: Vec<Option<Isometry3<f64>>> = (0..rec.frames())
            .map(|f| fit_without(&template, &observed(&rec, &ms, f), 0))
            .collect();
        let ends_only = interpolate_poses(&fitted, gap.start, gap.end, 100.0, &opts).unwrap();
        let plain: Vec<f64> = fills
            .iter()
            .map(|&(f, i, _)| {
                let pose = ends_only[f - gap.start];
                error(f, i, pose * template.markers_in_body[i].unwrap())
            })
            .collect();
        let plain_mean = plain.iter().sum::<f64>() / plain.len() as f64;
        assert!(plain_mean > 5.0, "the turn is not seen: {plain_mean} mm");
        assert!(
            mean < plain_mean / 2.0,
            "{mean} mm against {plain_mean} mm from the ends"
        );
    }
}

#[cfg(test)]
mod hinge_tests {
    use super::*;

    fn triangle(spread_mm: f64) -> Template {
        Template {
            markers_in_body: vec![
                Some(Point3::new(0.0, 0.0, 0.0)),
                Some(Point3::new(100.0, 0.0, 0.0)),
                Some(Point3::new(30.0, 60.0, 0.0)),
            ],
            spread_mm: vec![Some(spread_mm); 3],
            frames_used: 100,
        }
    }

    #[test]
    fn two_seen_markers_turn_the_interpolated_pose_onto_them_only_where_the_body_holds() {
        // The truth: the body turned 20 degrees about z and moved; the interpolation missed
        // the turn and the move.
        let truth = Isometry3::from_parts(
            Translation3::new(5.0, -3.0, 2.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 20f64.to_radians()),
        );
        let interpolated = Isometry3::identity();
        let t = triangle(1.0);
        let seen = |k: usize| Some(truth * t.markers_in_body[k].unwrap_or(Point3::origin()));
        let obs = vec![seen(0), seen(1), None];
        let turned = hinge(&t, &obs, &interpolated);
        let Some(turned) = turned else {
            panic!("two seen markers of a body that holds its shape turn it");
        };
        // The turn is about z, across the seen line: the hidden marker is restored exactly,
        // where a shift onto the seen markers' mean (the bridge without the hinge) misses it.
        let hidden = t.markers_in_body[2].unwrap_or(Point3::origin());
        let err = (turned * hidden - truth * hidden).norm();
        let mean_shift: Vector3<f64> = [0, 1]
            .iter()
            .map(|&k| {
                let b = t.markers_in_body[k].unwrap_or(Point3::origin());
                truth * b - interpolated * b
            })
            .sum::<Vector3<f64>>()
            / 2.0;
        let shifted = interpolated * hidden + mean_shift;
        let err_shift = (shifted - truth * hidden).norm();
        assert!(err < 1e-6, "hinged hidden marker {err} mm off");
        assert!(err_shift > 10.0, "the shift alone was {err_shift} mm off");
        // The seen markers land on their measurements.
        for k in 0..2 {
            let b = t.markers_in_body[k].unwrap_or(Point3::origin());
            assert!((turned * b - truth * b).norm() < 1e-6);
        }
        // A body whose template is loose, a pair that stretched, one or three seen: no turn.
        assert!(hinge(&triangle(HINGE_MAX_SPREAD_MM + 1.0), &obs, &interpolated).is_none());
        let mut stretched = obs.clone();
        stretched[1] = stretched[1].map(|p| p + Vector3::new(HINGE_MAX_STRETCH_MM + 1.0, 0.0, 0.0));
        assert!(hinge(&t, &stretched, &interpolated).is_none());
        assert!(hinge(&t, &[seen(0), None, None], &interpolated).is_none());
        assert!(hinge(&t, &[seen(0), seen(1), seen(2)], &interpolated).is_none());
    }
}
