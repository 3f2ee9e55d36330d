//! Knock-out validation: hide real measured samples, run a method, and measure its error
//! against what was hidden.
//!
//! Two scenarios:
//! - marker gaps: one rigid-body marker hidden for the gap while at least 3 other markers of
//!   its body stay measured (methods `rigid`, and the baselines `spline` and `pchip`);
//! - body gaps: every marker of a body hidden (methods `pose`, `body-spline`, `body-pchip`:
//!   the within-block stage's ways of bridging frames without a fit; and the baselines).
//!
//! No leakage: templates are built from the recording without the gap and the
//! `exclude_s` (1 s) on either side of it; the methods see the hidden samples as missing.

use super::interp::{Interpolant, TemporalOptions, bridge_gap};
use super::nonrigid::{BodyPoses, PcaSums, PostureIndex, all_body_poses, classify};
use super::within::{body_template_from, correct_body};
use crate::model::marker_model::RigidParams;
use crate::model::{GapMethod, MarkerIndex, MarkerModel, Recording, stats};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// A gap-filling method under test.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Method {
    /// Within-block rigid fill from the body's other markers.
    Rigid,
    /// Natural cubic spline of the marker over time (the baseline).
    Spline,
    /// PCHIP of the marker over time.
    Pchip,
    /// Whole body hidden: pose interpolation.
    Pose,
    /// Whole body hidden: each marker by natural cubic spline, then a rigid fit.
    BodySpline,
    /// Whole body hidden: each marker by PCHIP, then a rigid fit.
    BodyPchip,
    /// Non-rigid marker: same-posture interpolation.
    Posture,
    /// Non-rigid marker: PCA reconstruction from all other markers.
    Pca,
    /// A mirror map's target hidden in the whole recording: a network trained on the same
    /// side (two folds by halves of the recording), an upper bound.
    LearnedSame,
    /// The same, trained on the other side and mirrored, without calibration.
    LearnedMirror,
    /// Mirrored, calibrated on the first 10 % of the recording (errors over the rest).
    LearnedMirrorCal,
    /// Trained on other recordings' (people's) intact target side, scaled to this person;
    /// needs several files.
    LearnedDonors,
}

impl Method {
    pub const ALL: [Method; 12] = [
        Method::Rigid,
        Method::Spline,
        Method::Pchip,
        Method::Pose,
        Method::BodySpline,
        Method::BodyPchip,
        Method::Posture,
        Method::Pca,
        Method::LearnedSame,
        Method::LearnedMirror,
        Method::LearnedMirrorCal,
        Method::LearnedDonors,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Method::Rigid => "rigid",
            Method::Spline => "spline",
            Method::Pchip => "pchip",
            Method::Pose => "pose",
            Method::BodySpline => "body-spline",
            Method::BodyPchip => "body-pchip",
            Method::Posture => "posture",
            Method::Pca => "pca",
            Method::LearnedSame => "learned-same",
            Method::LearnedMirror => "learned-mirror",
            Method::LearnedMirrorCal => "learned-mirror-cal",
            Method::LearnedDonors => "learned-donors",
        }
    }

    pub fn parse_list(text: &str) -> Result<Vec<Method>, String> {
        let mut out = Vec::new();
        for w in text.split(',').map(str::trim).filter(|w| !w.is_empty()) {
            if w == "all" {
                out.extend(Method::ALL);
                continue;
            }
            out.push(
                Method::ALL
                    .into_iter()
                    .find(|m| m.name() == w)
                    .ok_or_else(|| {
                        format!(
                            "unknown method \"{w}\" ({}, or all)",
                            Method::ALL.map(Method::name).join(", ")
                        )
                    })?,
            );
        }
        out.dedup();
        if out.is_empty() {
            return Err("no method given".into());
        }
        Ok(out)
    }

    /// True for the scenarios that hide a whole body.
    pub fn hides_body(self) -> bool {
        matches!(self, Method::Pose | Method::BodySpline | Method::BodyPchip)
    }
}

/// Real occlusion lengths taken from a recording: every interior run of missing samples of
/// every marker (runs touching the start or end are cut short by the recording, not by an
/// occlusion, and are left out), in seconds.
pub fn occlusion_lengths_s(rec: &Recording) -> Vec<f64> {
    let mut out = Vec::new();
    for m in 0..rec.markers() {
        for (start, len) in stats::gaps(rec, MarkerIndex(m)) {
            if start > 0 && start + len < rec.frames() {
                out.push(len as f64 / rec.rate_hz());
            }
        }
    }
    out
}

/// Real occlusions to validate with: their lengths and where they come from.
#[derive(Clone, Debug, PartialEq)]
pub struct RealMask {
    /// Shown in the rows' `mask` field (for example the file's name).
    pub source: String,
    pub lengths_s: Vec<f64>,
}

#[derive(Clone, Debug)]
pub struct ValidateOptions {
    /// Fixed gap lengths, placed at random.
    pub gaps_s: Vec<f64>,
    /// Real occlusions: each trial draws one of their lengths (so the lengths follow the
    /// real distribution) and places it at random.
    pub real_masks: Vec<RealMask>,
    /// Gaps tried per marker (marker gaps) or per body (body gaps), per gap length.
    pub trials: usize,
    pub seed: u64,
    pub methods: Vec<Method>,
    /// Frames this close to a gap (either side) take no part in templates, in seconds.
    pub exclude_s: f64,
}

impl Default for ValidateOptions {
    fn default() -> Self {
        ValidateOptions {
            gaps_s: vec![0.05, 0.1, 0.5, 1.0, 3.0],
            real_masks: Vec::new(),
            trials: 20,
            seed: 1,
            methods: Method::ALL.to_vec(),
            exclude_s: 1.0,
        }
    }
}

/// What a trial hides.
#[derive(Clone, Copy, Debug, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Scenario {
    /// One marker, while at least 3 others of its body stay measured.
    Marker,
    /// Every marker of a body.
    Body,
    /// A non-rigid marker (between two rigid bodies).
    #[serde(rename = "nonrigid")]
    NonRigid,
    /// A mirror map's target marker, hidden in the whole recording.
    Learned,
}

/// The error of one method on one marker at one gap length.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Row {
    pub method: String,
    pub scenario: Scenario,
    /// The marker's label, or "all" for every marker tried.
    pub marker: String,
    /// The gap length; for real masks, the median length of the gaps placed.
    pub gap_s: f64,
    /// For real masks, where their lengths came from.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mask: Option<String>,
    /// Gaps placed (trials that found a place where the truth is known).
    pub trials: usize,
    /// Hidden samples with an estimate.
    pub n: usize,
    /// Hidden samples the method left missing.
    pub unfilled: usize,
    pub median_mm: Option<f64>,
    pub p90_mm: Option<f64>,
    pub rmse_mm: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Validation {
    pub rows: Vec<Row>,
    /// What was asked for but could not be measured, and why.
    pub skipped: Vec<String>,
}

#[allow(clippy::too_many_arguments)]
fn row(
    method: Method,
    scenario: Scenario,
    marker: String,
    gap_s: f64,
    mask: Option<String>,
    trials: usize,
    mut e: Vec<f64>,
    unfilled: usize,
) -> Row {
    e.sort_by(|a, b| a.total_cmp(b));
    let pick = |q: f64| -> Option<f64> {
        (!e.is_empty()).then(|| e[((e.len() - 1) as f64 * q).round() as usize])
    };
    Row {
        method: method.name().to_owned(),
        scenario,
        marker,
        gap_s,
        mask,
        trials,
        n: e.len(),
        unfilled,
        median_mm: pick(0.5),
        p90_mm: pick(0.9),
        rmse_mm: (!e.is_empty())
            .then(|| (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()),
    }
}

fn measured_run(rec: &Recording, ms: &[MarkerIndex], a: usize, b: usize) -> bool {
    (a..b).all(|f| ms.iter().all(|&m| rec.provenance(f, m).is_measured()))
}

fn distance_mm(a: [f32; 3], b: [f64; 3]) -> f64 {
    (0..3)
        .map(|k| (a[k] as f64 - b[k]).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Frames of context kept on either side of a gap in the windowed copy the methods run on.
fn margin_frames(gap: usize, rate_hz: f64) -> usize {
    // As many as the temporal methods take as knots (up to 1 s), and a little more.
    gap.min(rate_hz.ceil() as usize)
        .max((0.1 * rate_hz).ceil() as usize)
        + 2
}

/// Template frames used per trial at most (the stage itself uses more; the median is stable
/// long before).
const TRIAL_TEMPLATE_FRAMES: usize = 4000;

/// One marker's (or body's) errors, samples left unfilled, and trials placed.
#[derive(Clone, Debug, Default)]
struct MarkerErrors {
    label: String,
    body: String,
    errors: Vec<f64>,
    unfilled: usize,
    trials: usize,
}

/// Hides each mirror map's target in the whole recording (or in the part not used for
/// training or calibration) and recovers it with the learned methods.
fn validate_learned(
    rec: &Recording,
    model: &MarkerModel,
    methods: &[Method],
    seed: u64,
    skipped: &mut Vec<String>,
) -> Vec<Row> {
    use super::learned::{Recovery, recover};
    let mut rows = Vec::new();
    let n = rec.frames();
    for map in &model.mirrors {
        let target = map.target.1;
        let measured: Vec<usize> = (0..n)
            .filter(|&f| rec.provenance(f, target).is_measured())
            .collect();
        if measured.len() < n / 2 {
            skipped.push(format!(
                "{}: {} is measured in {} of {n} frames (less than half): no truth to compare with",
                map.name,
                model.label(target),
                measured.len()
            ));
            continue;
        }
        for &method in methods {
            // (training frames, calibration frames, frames hidden and scored) per fold.
            let folds: Vec<(Vec<usize>, Vec<usize>, Vec<usize>)> = match method {
                Method::LearnedSame => {
                    let (a, b): (Vec<usize>, Vec<usize>) = (0..n).partition(|&f| f < n / 2);
                    vec![(a.clone(), Vec::new(), b.clone()), (b, Vec::new(), a)]
                }
                Method::LearnedMirror => vec![((0..n).collect(), Vec::new(), (0..n).collect())],
                Method::LearnedMirrorCal => {
                    let (a, b): (Vec<usize>, Vec<usize>) = (0..n).partition(|&f| f < n / 10);
                    vec![((0..n).collect(), a, b)]
                }
                _ => continue,
            };
            let recovery = if method == Method::LearnedSame {
                Recovery::SameSide
            } else {
                Recovery::Mirrored
            };
            let (mut e, mut unfilled) = (Vec::new(), 0);
            for (train, calibrate, scored) in folds {
                let mut masked = rec.clone();
                for &f in &scored {
                    masked.set_missing(f, target);
                }
                let poses = all_body_poses(&masked, model);
                match recover(
                    &masked, &poses, map, model, recovery, &train, &calibrate, &scored, seed,
                ) {
                    Ok((est, _, _)) => {
                        for (&f, p) in scored.iter().zip(est) {
                            match (p, rec.position_mm(f, target)) {
                                (Some(p), Some(t)) if rec.provenance(f, target).is_measured() => {
                                    e.push(distance_mm(t, [p.x, p.y, p.z]))
                                }
                                (None, _) => unfilled += 1,
                                _ => {}
                            }
                        }
                    }
                    Err(_) => unfilled += scored.len(),
                }
            }
            rows.push(row(
                method,
                Scenario::Learned,
                model.label(target),
                rec.duration_s(),
                None,
                1,
                e,
                unfilled,
            ));
        }
    }
    rows
}

/// Hides each mirror map's target of `rec` in the whole recording and recovers it from the
/// other recordings' intact target side (other people), scaled to this person
/// (`learned-donors`). One row per map.
pub fn validate_learned_donors(
    rec: &Recording,
    donors: &[&Recording],
    model: &MarkerModel,
    seed: u64,
) -> Vec<Row> {
    use super::learned::{Donors, Part, recover_from_donors};
    let mut rows = Vec::new();
    let n = rec.frames();
    let all: Vec<usize> = (0..n).collect();
    let mut masked = rec.clone();
    let donors = Donors::new(donors.to_vec(), model);
    for map in &model.mirrors {
        let target = map.target.1;
        if (0..n)
            .filter(|&f| rec.provenance(f, target).is_measured())
            .count()
            < n / 2
        {
            continue;
        }
        for f in 0..n {
            masked.set_missing(f, target);
        }
        let poses = all_body_poses(&masked, model);
        let part = Part {
            rec: &masked,
            poses: &poses,
            train: &[],
            calibrate: &[],
            frames: &all,
        };
        let (mut e, mut unfilled) = (Vec::new(), 0);
        match recover_from_donors(&part, &donors, map, model, seed) {
            Ok((est, _)) => {
                for (f, p) in est.into_iter().enumerate() {
                    match (p, rec.position_mm(f, target)) {
                        (Some(p), Some(t)) if rec.provenance(f, target).is_measured() => {
                            e.push(distance_mm(t, [p.x, p.y, p.z]))
                        }
                        (None, _) => unfilled += 1,
                        _ => {}
                    }
                }
            }
            Err(_) => unfilled += n,
        }
        rows.push(row(
            Method::LearnedDonors,
            Scenario::Learned,
            model.label(target),
            rec.duration_s(),
            None,
            1,
            e,
            unfilled,
        ));
        masked = rec.clone();
    }
    rows
}

/// What one trial hides.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Target {
    /// Marker `i` of rigid body `body`.
    Marker { body: usize, i: usize },
    /// Every marker of a rigid body.
    Body(usize),
    /// The non-rigid marker `model.non_rigid[n]`.
    NonRigid(usize),
}

impl Target {
    fn scenario(self) -> Scenario {
        match self {
            Target::Marker { .. } => Scenario::Marker,
            Target::Body(_) => Scenario::Body,
            Target::NonRigid(_) => Scenario::NonRigid,
        }
    }
}

/// What the non-rigid methods need, built once per recording: body poses, each non-rigid
/// marker's posture donors, and the PCA sums.
struct NonRigidState {
    poses: Vec<BodyPoses>,
    posture: Vec<Option<PostureIndex>>,
    pca: Option<PcaSums>,
}

/// Runs the knock-out validation on a recording in model order.
pub fn validate(rec: &Recording, model: &MarkerModel, opts: &ValidateOptions) -> Validation {
    let rate = rec.rate_hz();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut out = Validation::default();
    let wanted = |pick: &dyn Fn(Method) -> bool| -> Vec<Method> {
        opts.methods.iter().copied().filter(|&m| pick(m)).collect()
    };
    // The temporal baselines run in every scenario.
    let baseline = |m: Method| matches!(m, Method::Spline | Method::Pchip);
    let marker_methods = wanted(&|m| m == Method::Rigid || baseline(m));
    let body_methods = wanted(&|m| m.hides_body() || baseline(m));
    let nonrigid_methods = wanted(&|m| matches!(m, Method::Posture | Method::Pca) || baseline(m));
    let mut targets: Vec<Target> = Vec::new();
    for (b, body) in model.rigid_bodies.iter().enumerate() {
        if !marker_methods.is_empty() {
            targets.extend((0..body.markers.len()).map(|i| Target::Marker { body: b, i }));
        }
        if !body_methods.is_empty() {
            targets.push(Target::Body(b));
        }
    }
    if !nonrigid_methods.is_empty() {
        targets.extend((0..model.non_rigid.len()).map(Target::NonRigid));
    }
    let nonrigid = (!nonrigid_methods.is_empty() && !model.non_rigid.is_empty()).then(|| {
        let poses = all_body_poses(rec, model);
        let pp = &model.params.posture;
        let posture = model
            .non_rigid
            .iter()
            .map(|nr| {
                let (_, good) = classify(rec, nr, pp.z_bad, pp.good_percentile);
                PostureIndex::new(rec, model, &poses, nr, &good)
            })
            .collect();
        let pca = PcaSums::new(rec, model, &poses);
        NonRigidState {
            poses,
            posture,
            pca,
        }
    });
    let exclude = (opts.exclude_s * rate).ceil() as usize;
    let fits = |gap: usize| rec.frames() >= gap + 2 * margin_frames(gap, rate);
    let frames_of = |s: f64| ((s * rate).round() as usize).max(1);
    // Each spec: fixed lengths (one), or the real lengths that fit this recording.
    let mut specs: Vec<(Vec<usize>, Option<String>, f64)> = opts
        .gaps_s
        .iter()
        .map(|&g| (vec![frames_of(g)], None, g))
        .collect();
    for mask in &opts.real_masks {
        specs.push((
            mask.lengths_s.iter().map(|&l| frames_of(l)).collect(),
            Some(mask.source.clone()),
            0.0,
        ));
    }
    let scenarios = [Scenario::Marker, Scenario::Body, Scenario::NonRigid];
    for (lengths, mask, requested_s) in specs {
        let lengths: Vec<usize> = lengths.into_iter().filter(|&g| fits(g)).collect();
        if lengths.is_empty() {
            continue;
        }
        let mut placed_lengths: Vec<f64> = Vec::new();
        // Per (scenario, method) slot: errors per marker, and trials.
        let mut errors: Vec<Vec<MarkerErrors>> =
            vec![Vec::new(); scenarios.len() * Method::ALL.len()];
        for &target in &targets {
            let (methods, ms, hidden, label, group): (
                &[Method],
                &[MarkerIndex],
                Vec<MarkerIndex>,
                String,
                String,
            ) = match target {
                Target::Marker { body, i } => {
                    let b = &model.rigid_bodies[body];
                    (
                        &marker_methods,
                        &b.markers,
                        vec![b.markers[i]],
                        model.label(b.markers[i]),
                        b.name.clone(),
                    )
                }
                Target::Body(body) => {
                    let b = &model.rigid_bodies[body];
                    (
                        &body_methods,
                        &b.markers,
                        b.markers.clone(),
                        b.name.clone(),
                        b.name.clone(),
                    )
                }
                Target::NonRigid(n) => {
                    let nr = &model.non_rigid[n];
                    (
                        &nonrigid_methods,
                        &[],
                        vec![nr.marker],
                        model.label(nr.marker),
                        "non-rigid".into(),
                    )
                }
            };
            let mut per: Vec<(Vec<f64>, usize, usize)> = vec![(Vec::new(), 0, 0); methods.len()];
            for _ in 0..opts.trials {
                let gap = lengths[rng.random_range(0..lengths.len())];
                let margin = margin_frames(gap, rate);
                // A start where the hidden samples, and the knots a temporal method needs on
                // either side, are measured; for marker gaps, 3 donors too.
                let ctx = gap.min(rate as usize).max(2);
                let mut placed = None;
                for _ in 0..200 {
                    let s = rng.random_range(margin..rec.frames() - gap - margin + 1);
                    if !measured_run(rec, &hidden, s - ctx.min(s), s + gap + ctx) {
                        continue;
                    }
                    if matches!(target, Target::Marker { .. }) {
                        let donors = ms
                            .iter()
                            .filter(|&&m| m != hidden[0])
                            .filter(|&&m| (s..s + gap).all(|f| rec.provenance(f, m).is_measured()))
                            .count();
                        if donors < 3 {
                            continue;
                        }
                    }
                    placed = Some(s);
                    break;
                }
                let Some(s) = placed else {
                    continue;
                };
                placed_lengths.push(gap as f64 / rate);
                let (lo, hi) = (s - margin, (s + gap + margin).min(rec.frames()));
                let mut window = rec.slice_frames(lo..hi);
                for f in s - lo..s - lo + gap {
                    for &m in &hidden {
                        window.set_missing(f, m);
                    }
                }
                let (ex_a, ex_b) = (s.saturating_sub(exclude), s + gap + exclude);
                let template = (!ms.is_empty()).then(|| {
                    body_template_from(
                        rec,
                        ms,
                        &model.params.rigid,
                        &|f| (ex_a..ex_b).contains(&f),
                        TRIAL_TEMPLATE_FRAMES,
                    )
                });
                for (mi, &method) in methods.iter().enumerate() {
                    let estimates: Vec<Vec<Option<[f64; 3]>>> = match (method, target, &nonrigid) {
                        (Method::Posture, Target::NonRigid(n), Some(st)) => {
                            // Donors come from outside the gap's +-1 s (which covers the
                            // stage's own exclusion window of 0.5 s).
                            let ex = (ex_a, ex_b);
                            let one = |f: usize| {
                                st.posture[n]
                                    .as_ref()?
                                    .estimate(&st.poses, f, ex)
                                    .map(|p| [p.x, p.y, p.z])
                            };
                            vec![blended(
                                rec,
                                hidden[0],
                                s,
                                gap,
                                one,
                                model.params.posture.smooth_hz,
                            )]
                        }
                        (Method::Pca, Target::NonRigid(_), Some(st)) => {
                            let pca = st
                                .pca
                                .as_ref()
                                .and_then(|sums| sums.without(rec, &st.poses, ex_a, ex_b).model());
                            let one = |f: usize| {
                                let pca = pca.as_ref()?;
                                let j = pca.markers.iter().position(|&m| m == hidden[0])?;
                                let mut missing = vec![false; pca.markers.len()];
                                missing[j] = true;
                                let r = pca.reconstruct(rec, &st.poses, f, &missing)?;
                                r[j].map(|p| [p.x, p.y, p.z])
                            };
                            vec![blended(
                                rec,
                                hidden[0],
                                s,
                                gap,
                                one,
                                model.params.posture.smooth_hz,
                            )]
                        }
                        (Method::Posture | Method::Pca, _, _) => {
                            vec![vec![None; gap]; hidden.len()]
                        }
                        _ => estimate(
                            method,
                            &window,
                            ms,
                            &hidden,
                            template.as_ref(),
                            &model.params.rigid,
                            s - lo,
                            gap,
                        ),
                    };
                    let entry = &mut per[mi];
                    entry.2 += 1;
                    for (k, &m) in hidden.iter().enumerate() {
                        for (j, est) in estimates[k].iter().enumerate() {
                            let truth = rec.position_mm(s + j, m);
                            match (*est, truth) {
                                (Some(e), Some(t)) => entry.0.push(distance_mm(t, e)),
                                _ => entry.1 += 1,
                            }
                        }
                    }
                }
            }
            let scenario_index = scenarios
                .iter()
                .position(|&x| x == target.scenario())
                .unwrap_or(0);
            for (mi, &method) in methods.iter().enumerate() {
                let (e, unfilled, trials) = std::mem::take(&mut per[mi]);
                let slot = scenario_index * Method::ALL.len()
                    + Method::ALL.iter().position(|&m| m == method).unwrap_or(0);
                errors[slot].push(MarkerErrors {
                    label: label.clone(),
                    body: group.clone(),
                    errors: e,
                    unfilled,
                    trials,
                });
            }
        }
        let gap_s = if mask.is_some() {
            stats::median(&mut placed_lengths).unwrap_or(0.0)
        } else {
            requested_s
        };
        for (slot, per_marker) in errors.into_iter().enumerate() {
            let method = Method::ALL[slot % Method::ALL.len()];
            let scenario = scenarios[slot / Method::ALL.len()];
            if per_marker.is_empty() {
                continue;
            }
            let mut all = Vec::new();
            let (mut all_unfilled, mut all_trials) = (0, 0);
            // Marker gaps: also one row per body ("body:NAME").
            let mut bodies: Vec<MarkerErrors> = Vec::new();
            for me in per_marker {
                all.extend_from_slice(&me.errors);
                all_unfilled += me.unfilled;
                all_trials += me.trials;
                if scenario == Scenario::Marker {
                    if bodies.last().is_none_or(|b| b.body != me.body) {
                        bodies.push(MarkerErrors {
                            label: format!("body:{}", me.body),
                            body: me.body.clone(),
                            ..Default::default()
                        });
                    }
                    if let Some(b) = bodies.last_mut() {
                        b.errors.extend_from_slice(&me.errors);
                        b.unfilled += me.unfilled;
                        b.trials += me.trials;
                    }
                }
                out.rows.push(row(
                    method,
                    scenario,
                    me.label,
                    gap_s,
                    mask.clone(),
                    me.trials,
                    me.errors,
                    me.unfilled,
                ));
            }
            for b in bodies {
                out.rows.push(row(
                    method,
                    scenario,
                    b.label,
                    gap_s,
                    mask.clone(),
                    b.trials,
                    b.errors,
                    b.unfilled,
                ));
            }
            out.rows.push(row(
                method,
                scenario,
                "all".into(),
                gap_s,
                mask.clone(),
                all_trials,
                all,
                all_unfilled,
            ));
        }
    }
    let learned = wanted(&|m| {
        matches!(
            m,
            Method::LearnedSame | Method::LearnedMirror | Method::LearnedMirrorCal
        )
    });
    if !learned.is_empty() {
        let rows = validate_learned(rec, model, &learned, opts.seed, &mut out.skipped);
        out.rows.extend(rows);
    }
    out
}

/// A method's estimates over the gap `s..s + gap` of marker `m`, blended onto the measured
/// samples at the frames just before and after the gap (as the stages blend their fills):
/// the offsets measured - estimated there, interpolated linearly across the gap.
fn blended(
    rec: &Recording,
    m: MarkerIndex,
    s: usize,
    gap: usize,
    estimate: impl Fn(usize) -> Option<[f64; 3]>,
    smooth_hz: f64,
) -> Vec<Option<[f64; 3]>> {
    // As the stage does it: estimates over the gap and at its two end frames, smoothed
    // together, then the offsets measured - estimate at the ends spread across the gap.
    let at = |f: usize| estimate(f).map(|e| nalgebra::Point3::new(e[0], e[1], e[2]));
    let mut run: super::nonrigid::RunEstimate = (
        (s..s + gap).map(at).collect(),
        s.checked_sub(1).and_then(at),
        at(s + gap),
    );
    super::nonrigid::smooth_run(&mut run, rec.rate_hz(), smooth_hz);
    super::nonrigid::blend_run(rec, m, (s, s + gap), &run)
        .into_iter()
        .map(|p| p.map(|p| [p.x, p.y, p.z]))
        .collect()
}

/// Estimates of the hidden samples (`estimates[k][j]`: hidden marker k, gap frame j) by one
/// method, on the windowed recording in which they are missing.
#[allow(clippy::too_many_arguments)]
fn estimate(
    method: Method,
    window: &Recording,
    ms: &[MarkerIndex],
    hidden: &[MarkerIndex],
    template: Option<&super::rigid::Template>,
    p: &RigidParams,
    gap_start: usize,
    gap: usize,
) -> Vec<Vec<Option<[f64; 3]>>> {
    match method {
        Method::Spline | Method::Pchip => hidden
            .iter()
            .map(|&m| {
                let series: Vec<Option<[f64; 3]>> = (0..window.frames())
                    .map(|f| {
                        window
                            .position_mm(f, m)
                            .filter(|_| window.provenance(f, m).is_measured())
                            .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
                    })
                    .collect();
                let opts = TemporalOptions {
                    interpolant: if method == Method::Pchip {
                        Interpolant::Pchip
                    } else {
                        Interpolant::Spline
                    },
                    max_gap_s: f64::INFINITY,
                    lowpass_hz: 0.0,
                    ..Default::default()
                };
                match bridge_gap(&series, gap_start, gap_start + gap, window.rate_hz(), &opts) {
                    Some(v) => v.into_iter().map(Some).collect(),
                    None => vec![None; gap],
                }
            })
            .collect(),
        // Not temporal or rigid: handled by the caller with the recording-wide state.
        Method::Posture
        | Method::Pca
        | Method::LearnedSame
        | Method::LearnedMirror
        | Method::LearnedMirrorCal
        | Method::LearnedDonors => vec![vec![None; gap]; hidden.len()],
        Method::Rigid | Method::Pose | Method::BodySpline | Method::BodyPchip => {
            let mut p = p.clone();
            p.gap_method = match method {
                Method::BodySpline => GapMethod::Spline,
                Method::BodyPchip => GapMethod::Pchip,
                _ => GapMethod::Pose,
            };
            // The gap must be bridged whatever its length: the table shows how errors grow.
            p.max_gap_s = p.max_gap_s.max((gap + 1) as f64 / window.rate_hz());
            let Some(template) = template else {
                return vec![vec![None; gap]; hidden.len()];
            };
            let c = correct_body(window, ms, template, &p, 0..window.frames());
            let mut est = vec![vec![None; gap]; hidden.len()];
            for e in &c.edits {
                let m = ms[e.local];
                if let Some(k) = hidden.iter().position(|&h| h == m)
                    && (gap_start..gap_start + gap).contains(&e.frame)
                {
                    est[k][e.frame - gap_start] = Some(e.position_mm);
                }
            }
            est
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};

    #[test]
    fn rigid_beats_the_spline_on_long_gaps_and_rows_are_complete() {
        let demo = generate(&DemoConfig {
            seconds: 30.0,
            seed: 4,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let opts = ValidateOptions {
            gaps_s: vec![0.1, 1.0],
            trials: 3,
            ..Default::default()
        };
        let v = validate(&demo.truth, &model, &opts);
        let get = |method: &str, scenario: Scenario, marker: &str, gap: f64| {
            v.rows
                .iter()
                .find(|r| {
                    r.method == method
                        && r.scenario == scenario
                        && r.marker == marker
                        && r.gap_s == gap
                })
                .unwrap_or_else(|| panic!("no row {method} {scenario:?} {marker} {gap}"))
        };
        let rigid = get("rigid", Scenario::Marker, "all", 1.0);
        let spline = get("spline", Scenario::Marker, "all", 1.0);
        assert!(rigid.n > 1000 && spline.n > 1000);
        let (r, s) = (rigid.median_mm.unwrap(), spline.median_mm.unwrap());
        assert!(r < 3.0, "rigid median {r:.2} mm");
        assert!(s > 2.0 * r, "spline {s:.1} mm vs rigid {r:.1} mm");
        assert!(get("pose", Scenario::Body, "Head", 0.1).median_mm.unwrap() < 10.0);
        assert!(get("spline", Scenario::Body, "all", 0.1).n > 0);
        // Non-rigid markers (knees and the arm, all measured in the truth): same posture and
        // PCA beat the spline by far at 1 s.
        let nr_spline = get("spline", Scenario::NonRigid, "all", 1.0)
            .median_mm
            .unwrap();
        let posture = get("posture", Scenario::NonRigid, "all", 1.0)
            .median_mm
            .unwrap();
        let pca = get("pca", Scenario::NonRigid, "all", 1.0)
            .median_mm
            .unwrap();
        assert!(
            posture < nr_spline / 2.0 && pca < nr_spline / 2.0 && posture < 15.0,
            "posture {posture:.1}, pca {pca:.1}, spline {nr_spline:.1} mm"
        );
        // One row per marker of each rigid body, one per body, plus "all".
        let markers: usize = model.rigid_bodies.iter().map(|b| b.markers.len()).sum();
        assert_eq!(
            v.rows
                .iter()
                .filter(|r| r.method == "rigid" && r.gap_s == 1.0)
                .count(),
            markers + model.rigid_bodies.len() + 1
        );
    }

    #[test]
    fn the_hidden_neighbourhood_takes_no_part_in_the_template() {
        // One marker corrupted in 70 % of the frames: a template built with those frames
        // follows the corruption; one that excludes them (as each trial excludes its gap's
        // neighbourhood) does not.
        let demo = generate(&DemoConfig {
            seconds: 10.0,
            seed: 2,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let head = &model.rigid_bodies[0].markers;
        let mut rec = demo.truth.clone();
        let cut = rec.frames() * 7 / 10;
        for f in 0..cut {
            let p = rec.position_mm(f, head[0]).unwrap();
            let pr = rec.provenance(f, head[0]);
            rec.set(f, head[0], [p[0] + 300.0, p[1], p[2]], pr);
        }
        let p = &model.params.rigid;
        let clean = body_template_from(&demo.truth, head, p, &|_| false, 4000);
        let excluded = body_template_from(&rec, head, p, &|f| f < cut, 4000);
        let leaked = body_template_from(&rec, head, p, &|_| false, 4000);
        let moved = (leaked.markers_in_body[0].unwrap() - leaked.markers_in_body[1].unwrap())
            .norm()
            - (clean.markers_in_body[0].unwrap() - clean.markers_in_body[1].unwrap()).norm();
        assert!(
            moved.abs() > 100.0,
            "the corruption must show without exclusion"
        );
        let d = (clean.markers_in_body[0].unwrap() - clean.markers_in_body[1].unwrap()).norm()
            - (excluded.markers_in_body[0].unwrap() - excluded.markers_in_body[1].unwrap()).norm();
        assert!(d.abs() < 1.0, "template moved {d:.2} mm");
    }

    #[test]
    fn real_occlusion_lengths_drive_the_gaps() {
        let demo = generate(&DemoConfig {
            seconds: 30.0,
            seed: 6,
            ..Default::default()
        });
        let lengths = occlusion_lengths_s(&demo.recording);
        // The demo's occlusions, seen as a user's file would show them.
        assert!(lengths.len() > 50, "{} occlusions", lengths.len());
        assert!(lengths.iter().all(|&l| l > 0.0 && l < 30.0));
        let model = MarkerModel::audiomaze32();
        let opts = ValidateOptions {
            gaps_s: Vec::new(),
            real_masks: vec![RealMask {
                source: "demo".into(),
                lengths_s: lengths.clone(),
            }],
            trials: 4,
            methods: vec![Method::Rigid, Method::Spline],
            ..Default::default()
        };
        let v = validate(&demo.truth, &model, &opts);
        let all: Vec<&Row> = v.rows.iter().filter(|r| r.marker == "all").collect();
        // rigid and spline with one marker hidden, spline with a whole body hidden, spline
        // on a non-rigid marker.
        assert_eq!(all.len(), 4);
        for r in &all {
            assert_eq!(r.mask.as_deref(), Some("demo"));
            assert!(r.n > 0 && r.trials > 0);
        }
        // The rows' length is the median of the placed gaps: within the real range.
        let (lo, hi) = lengths
            .iter()
            .fold((f64::MAX, 0.0f64), |(a, b), &l| (a.min(l), b.max(l)));
        assert!((lo..=hi).contains(&all[0].gap_s), "{}", all[0].gap_s);
        // A recording without gaps has no real occlusions.
        assert!(occlusion_lengths_s(&demo.truth).is_empty());
    }

    #[test]
    fn a_fully_hidden_knee_is_recovered_from_the_other_leg() {
        let demo = generate(&DemoConfig {
            seconds: 60.0,
            seed: 12,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let opts = ValidateOptions {
            methods: vec![Method::LearnedMirror, Method::LearnedMirrorCal],
            ..Default::default()
        };
        let v = validate(&demo.truth, &model, &opts);
        assert_eq!(v.rows.len(), 2, "{:?}", v.rows);
        for r in &v.rows {
            assert_eq!(
                (r.scenario, r.marker.as_str()),
                (Scenario::Learned, "RKnee")
            );
            assert!(r.n > demo.truth.frames() * 8 / 10, "{r:?}");
            let med = r.median_mm.unwrap();
            assert!(med < 25.0, "{}: median {med:.1} mm", r.method);
        }
    }
}
