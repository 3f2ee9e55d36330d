//! The pipeline scenario: the whole correction measured, not one method. A complete
//! recording (the truth) is hidden with the occlusion pattern of another recording (every
//! marker's missing frames as they occurred there, so simultaneous occlusions stay
//! simultaneous), given LED jumps, and corrected by the plan of stages as `correct` runs it
//! (`engine::run::run`). The result is scored against the truth: how much of what was
//! hidden came back and how well, how many jumps were repaired, how many good samples the
//! correction moved or deleted.

use super::aggregate::distance_mm;
use crate::engine::stage::{Stage, StageError, Unattended};
use crate::model::{FillMethod, MarkerIndex, MarkerModel, ProvenanceKind, Recording};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// An occlusion pattern: which samples of another recording were missing.
#[derive(Clone, Debug)]
pub struct OcclusionMask {
    /// Shown in the result (for example the file's name).
    pub source: String,
    pub frames: usize,
    pub markers: usize,
    pub labels: Vec<String>,
    /// `missing[f * markers + m]`.
    pub missing: Vec<bool>,
}

impl OcclusionMask {
    /// The pattern of `rec`: every sample without a value.
    pub fn of(rec: &Recording, source: &str) -> OcclusionMask {
        let markers = rec.markers();
        OcclusionMask {
            source: source.to_owned(),
            frames: rec.frames(),
            markers,
            labels: rec.labels().to_vec(),
            missing: (0..rec.frames())
                .flat_map(|f| (0..markers).map(move |m| (f, m)))
                .map(|(f, m)| !rec.is_valid(f, MarkerIndex(m)))
                .collect(),
        }
    }

    /// The mask's marker for each marker of `rec`: the one with the same label (a subject
    /// prefix such as `Bastian:` ignored), else by number, wrapping round when the mask has
    /// fewer markers.
    fn columns(&self, rec: &Recording) -> Vec<usize> {
        let strip = |l: &str| {
            crate::model::recording::strip_subject_prefix(l)
                .trim()
                .to_lowercase()
        };
        let mine: Vec<String> = self.labels.iter().map(|l| strip(l)).collect();
        (0..rec.markers())
            .map(|m| {
                let l = strip(rec.label(MarkerIndex(m)));
                mine.iter()
                    .position(|x| !l.is_empty() && *x == l)
                    .unwrap_or(m % self.markers.max(1))
            })
            .collect()
    }
}

/// How a pipeline trial is made.
#[derive(Clone, Debug)]
pub struct PipelineOptions {
    /// LED jumps added (each a marker displaced for 1 to 30 frames).
    pub jumps: usize,
    /// Smallest and largest displacement of a jump, mm.
    pub jump_mm: (f64, f64),
    pub seed: u64,
    /// A good sample moved farther than this by the correction counts as moved, mm.
    pub moved_mm: f64,
    /// A jump sample the correction brings within this of the truth counts as repaired, mm.
    pub repaired_mm: f64,
    /// The mask's frame laid on the recording's first frame (None: drawn from `seed`).
    pub mask_start: Option<usize>,
}

impl Default for PipelineOptions {
    fn default() -> Self {
        PipelineOptions {
            jumps: 100,
            jump_mm: (20.0, 400.0),
            seed: 1,
            moved_mm: 1.0,
            repaired_mm: 10.0,
            mask_start: None,
        }
    }
}

/// Median, p90 and count of errors, mm.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct ErrorSummary {
    pub n: usize,
    pub median_mm: Option<f64>,
    pub p90_mm: Option<f64>,
}

impl ErrorSummary {
    fn of(mut e: Vec<f64>) -> ErrorSummary {
        e.sort_by(f64::total_cmp);
        let pick = |q: f64| crate::model::stats::quantile_sorted(&e, q);
        ErrorSummary {
            n: e.len(),
            median_mm: pick(0.5),
            p90_mm: pick(0.9),
        }
    }
}

/// What the correction did to one marker in the trial.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct MarkerScore {
    /// 1-based.
    pub marker: usize,
    pub label: String,
    pub rigid: bool,
    pub hidden: usize,
    pub filled: usize,
    pub good: usize,
    pub good_moved: usize,
    pub jump_samples: usize,
    pub jumps_repaired: usize,
    /// Jump samples the correction changed at all (detected), repaired or not.
    pub jumps_changed: usize,
    pub measured_ended_missing: usize,
}

/// The pipeline's scores in one trial.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct PipelineScore {
    pub mask: String,
    pub stages: Vec<String>,
    pub frames: usize,
    /// Samples measured in the truth and hidden by the mask.
    pub hidden: usize,
    /// Of those, with a value after the correction.
    pub filled: usize,
    pub filled_share: f64,
    /// Hidden samples in frames where another rigid body of the person has at least three
    /// markers seen (the data supports a fill), and how many of them were filled.
    pub supported: usize,
    pub supported_filled: usize,
    /// Errors of the filled samples against the truth: markers of rigid bodies, non-rigid.
    pub fill_rigid: ErrorSummary,
    pub fill_nonrigid: ErrorSummary,
    /// The mean absolute error per coordinate of every filled hidden sample (x, y and z
    /// counted apart), mm: the LWPCA benchmark's measure (Kieu et al. 2022).
    pub fill_mae_per_coordinate_mm: Option<f64>,
    /// Samples displaced by the added jumps (by at least the smallest jump, and seen).
    pub jump_samples: usize,
    /// Of those, within `repaired_mm` of the truth after the correction.
    pub jumps_repaired: usize,
    /// Of those, changed at all by the correction (found), repaired or not: the rest were
    /// kept as measured.
    pub jumps_changed: usize,
    /// Of those, left missing.
    pub jumps_removed: usize,
    /// Seen and not jumped: good samples.
    pub good: usize,
    /// Good samples the correction moved farther than `moved_mm` (or removed).
    pub good_moved: usize,
    pub good_moved_share: f64,
    /// The largest share of good samples moved on one marker, and that marker (1-based).
    pub worst_marker_moved_share: f64,
    pub worst_marker: Option<usize>,
    /// Samples seen (good or jumped) that are missing after the correction.
    pub measured_ended_missing: usize,
    pub per_marker: Vec<MarkerScore>,
    /// Every added jump as the scorer sees it (a run of jumped samples of one marker).
    pub jumps: Vec<JumpScore>,
    /// Filled hidden samples that carry an expected error.
    pub filled_with_expected: usize,
    /// Expected against actual error, per marker and gap length class.
    pub calibration: Vec<CalibrationRow>,
    /// Of the calibration rows with fills from at least [`CALIBRATION_MIN_GAPS`] gaps, the
    /// share whose median expected error is within a factor of 1.5 of the median actual.
    pub calibrated_share: Option<f64>,
    /// How many rows that share is of.
    pub calibration_rows_judged: usize,
    /// Expected against actual error gap by gap: per fill method, of the runs of hidden
    /// samples filled by it (consecutive, one method), how many have a median expected error
    /// within a factor of 1.5 of their median actual error. A class's median can be right
    /// while every gap in it is wrong; this says how well each fill's own number holds.
    pub gap_calibration: Vec<GapCalibration>,
    /// Of all those runs, the share within a factor of 1.5.
    pub gap_calibrated_share: Option<f64>,
    /// The same for the jumps the correction changed whole ([`JumpScore::expected_mm`]
    /// against [`JumpScore::after_mm`]): a replaced measurement's fill says how sure it is
    /// as a gap's fill does, and the hidden samples alone would not show it.
    pub jumps_judged: usize,
    pub jump_calibrated_share: Option<f64>,
}

/// How well the expected error held gap by gap for one fill method (see
/// [`PipelineScore::gap_calibration`]).
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct GapCalibration {
    pub method: Option<crate::model::FillMethod>,
    pub runs: usize,
    /// Runs whose median expected error is within a factor of 1.5 of the median actual.
    pub within: usize,
}

/// One added LED jump (a run of consecutive jump samples of one marker, overlapping jumps
/// merged) and what the correction made of it.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct JumpScore {
    /// 1-based.
    pub marker: usize,
    pub label: String,
    pub rigid: bool,
    pub start_s: f64,
    pub frames: usize,
    /// The median displacement from the truth as observed, mm.
    pub size_mm: f64,
    /// Samples the correction changed (by more than `moved_mm`) and brought within
    /// `repaired_mm` of the truth.
    pub changed: usize,
    pub repaired: usize,
    /// The median distance from the truth after the correction, mm (None: all removed).
    pub after_mm: Option<f64>,
    /// The median expected error the correction gave the samples it changed, mm (None: it
    /// changed none, or gave them none).
    pub expected_mm: Option<f64>,
    /// The method that gave most of the samples it changed their value (None: it changed
    /// none, or removed them).
    pub method: Option<crate::model::FillMethod>,
}

/// A calibration row counts with fills from this many gaps.
pub const CALIBRATION_MIN_GAPS: usize = 3;
/// Errors below this count as this in the calibration's ratio, mm: under a millimetre a
/// factor of 1.5 is measurement noise, not a prediction.
pub const CALIBRATION_FLOOR_MM: f64 = 1.0;

/// Expected against actual error of the filled hidden samples of one marker in one gap
/// length class.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct CalibrationRow {
    /// 1-based.
    pub marker: usize,
    pub label: String,
    pub class: &'static str,
    /// The method that filled most of the samples.
    pub method: Option<crate::model::FillMethod>,
    pub gaps: usize,
    pub samples: usize,
    pub expected_median_mm: f64,
    pub actual_median_mm: f64,
    /// Expected over actual.
    pub ratio: f64,
}

/// The observation of a trial: `truth` hidden by `mask` (from `opts.mask_start` or a random
/// start, wrapping round a shorter mask) and displaced by `opts.jumps` LED jumps. Returns it
/// with, per sample, whether a jump displaced it.
pub fn observe(
    truth: &Recording,
    mask: &OcclusionMask,
    opts: &PipelineOptions,
) -> (Recording, Vec<bool>) {
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut obs = truth.clone();
    let drawn = if mask.frames > 0 {
        rng.random_range(0..mask.frames)
    } else {
        0
    };
    // Drawn either way, so the jumps of a seed are the same with and without a start.
    let start = opts.mask_start.map_or(drawn, |s| s % mask.frames.max(1));
    hide(&mut obs, mask, start);
    let jumped = add_jumps(&mut obs, opts.jumps, opts.jump_mm, &mut rng);
    (obs, jumped)
}

/// Hides every sample of `rec` that `mask` has missing, frame `f` taking the mask's frame
/// `(start + f) mod mask.frames`.
pub fn hide(rec: &mut Recording, mask: &OcclusionMask, start: usize) {
    if mask.frames == 0 || mask.markers == 0 {
        return;
    }
    let columns = mask.columns(rec);
    for f in 0..rec.frames() {
        let mf = (start + f) % mask.frames;
        for (m, &c) in columns.iter().enumerate() {
            if mask.missing[mf * mask.markers + c] {
                rec.set_missing(f, MarkerIndex(m));
            }
        }
    }
}

/// Displaces `jumps` random stretches of 1 to 30 frames of random markers by a random
/// vector of `jump_mm.0..jump_mm.1` (log-uniform). Returns, per sample, whether a jump
/// displaced it.
pub fn add_jumps(
    rec: &mut Recording,
    jumps: usize,
    jump_mm: (f64, f64),
    rng: &mut ChaCha8Rng,
) -> Vec<bool> {
    let (frames, markers) = (rec.frames(), rec.markers());
    let mut jumped = vec![false; frames * markers];
    for _ in 0..jumps {
        if frames < 2 || markers == 0 {
            break;
        }
        let m = MarkerIndex(rng.random_range(0..markers));
        let len = rng.random_range(1..=30usize).min(frames);
        let a = rng.random_range(0..frames - len + 1);
        let (lo, hi) = jump_mm;
        let size = lo * (hi / lo).powf(rng.random::<f64>());
        let dir = loop {
            let v = [
                rng.random::<f64>() * 2.0 - 1.0,
                rng.random::<f64>() * 2.0 - 1.0,
                rng.random::<f64>() * 2.0 - 1.0,
            ];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            if n > 0.1 && n <= 1.0 {
                break v.map(|x| x / n);
            }
        };
        for f in a..a + len {
            if let Some(p) = rec.position_mm(f, m) {
                let q = [0, 1, 2].map(|k| p[k] + (dir[k] * size) as f32);
                let pr = rec.provenance(f, m);
                rec.set(f, m, q, pr);
                jumped[f * markers + m.0] = true;
            }
        }
    }
    jumped
}

/// Runs one pipeline trial: observe, correct with `plan`, score.
pub fn pipeline_trial(
    truth: &Recording,
    model: &MarkerModel,
    mask: &OcclusionMask,
    plan: &[&'static Stage],
    opts: &PipelineOptions,
) -> Result<PipelineScore, StageError> {
    let (obs, jumped) = observe(truth, mask, opts);
    let mut study = vec![vec![obs.clone()]];
    crate::engine::expected::run_estimated(&mut study, model, plan, &Unattended)?;
    let corrected = study.remove(0).remove(0);
    let mut s = score(truth, &obs, &corrected, &jumped, model, opts);
    s.mask = mask.source.clone();
    s.stages = plan.iter().map(|st| st.name.to_owned()).collect();
    Ok(s)
}

/// Scores a correction of `obs` (the truth hidden and jumped) against `truth`.
pub fn score(
    truth: &Recording,
    obs: &Recording,
    corrected: &Recording,
    jumped: &[bool],
    model: &MarkerModel,
    opts: &PipelineOptions,
) -> PipelineScore {
    let (frames, markers) = (truth.frames(), truth.markers());
    let mut s = PipelineScore {
        frames,
        ..Default::default()
    };
    let (mut fill_rigid, mut fill_nonrigid) = (Vec::new(), Vec::new());
    let (mut abs_sum, mut abs_n) = (0.0f64, 0usize);
    let body_seen = |f: usize, except: Option<usize>| {
        model.rigid_bodies.iter().enumerate().any(|(b, body)| {
            Some(b) != except && body.markers.iter().filter(|&&m| obs.is_valid(f, m)).count() >= 3
        })
    };
    for m in 0..markers {
        let mi = MarkerIndex(m);
        let body = model.body_of(mi);
        let mut ms = MarkerScore {
            marker: mi.one_based(),
            label: model.label(mi),
            rigid: body.is_some(),
            ..Default::default()
        };
        for f in 0..frames {
            let Some(t) = truth.position_mm(f, mi) else {
                continue;
            };
            let t64 = [t[0] as f64, t[1] as f64, t[2] as f64];
            let out = corrected.position_mm(f, mi);
            if !obs.is_valid(f, mi) {
                ms.hidden += 1;
                let supported = body_seen(f, body);
                s.supported += supported as usize;
                if let Some(p) = out {
                    ms.filled += 1;
                    s.supported_filled += supported as usize;
                    let e = distance_mm(p, t64);
                    abs_sum += (0..3).map(|k| (p[k] as f64 - t64[k]).abs()).sum::<f64>();
                    abs_n += 3;
                    if body.is_some() {
                        fill_rigid.push(e);
                    } else {
                        fill_nonrigid.push(e);
                    }
                }
                continue;
            }
            if out.is_none() {
                ms.measured_ended_missing += 1;
            }
            if jumped[f * markers + m] {
                let seen = obs.position_mm(f, mi).map_or(0.0, |p| distance_mm(p, t64));
                if seen >= opts.jump_mm.0 {
                    ms.jump_samples += 1;
                    let changed = match (out, obs.position_mm(f, mi)) {
                        (Some(p), Some(o)) => {
                            distance_mm(p, [o[0] as f64, o[1] as f64, o[2] as f64]) > opts.moved_mm
                        }
                        _ => true,
                    };
                    ms.jumps_changed += changed as usize;
                    match out {
                        Some(p) if distance_mm(p, t64) < opts.repaired_mm => ms.jumps_repaired += 1,
                        None => s.jumps_removed += 1,
                        _ => {}
                    }
                }
                continue;
            }
            ms.good += 1;
            let moved = match (out, obs.position_mm(f, mi)) {
                (Some(p), Some(o)) => {
                    distance_mm(p, [o[0] as f64, o[1] as f64, o[2] as f64]) > opts.moved_mm
                }
                _ => true,
            };
            ms.good_moved += moved as usize;
        }
        s.hidden += ms.hidden;
        s.filled += ms.filled;
        s.good += ms.good;
        s.good_moved += ms.good_moved;
        s.jump_samples += ms.jump_samples;
        s.jumps_repaired += ms.jumps_repaired;
        s.jumps_changed += ms.jumps_changed;
        s.measured_ended_missing += ms.measured_ended_missing;
        if ms.good > 0 {
            let share = ms.good_moved as f64 / ms.good as f64;
            if share > s.worst_marker_moved_share {
                s.worst_marker_moved_share = share;
                s.worst_marker = Some(ms.marker);
            }
        }
        s.per_marker.push(ms);
    }
    s.filled_share = s.filled as f64 / s.hidden.max(1) as f64;
    s.good_moved_share = s.good_moved as f64 / s.good.max(1) as f64;
    s.fill_rigid = ErrorSummary::of(fill_rigid);
    s.fill_nonrigid = ErrorSummary::of(fill_nonrigid);
    s.fill_mae_per_coordinate_mm = (abs_n > 0).then(|| abs_sum / abs_n as f64);
    s.jumps = jump_scores(truth, obs, corrected, jumped, model, opts);
    (s.jumps_judged, s.jump_calibrated_share) = calibrate_jumps(&s.jumps);
    calibrate(&mut s, truth, obs, corrected, model);
    s
}

/// The added jumps, one per run of jump samples (displaced by at least the smallest jump).
fn jump_scores(
    truth: &Recording,
    obs: &Recording,
    corrected: &Recording,
    jumped: &[bool],
    model: &MarkerModel,
    opts: &PipelineOptions,
) -> Vec<JumpScore> {
    let (frames, markers) = (truth.frames(), truth.markers());
    let as64 = |p: [f32; 3]| [p[0] as f64, p[1] as f64, p[2] as f64];
    let mut out = Vec::new();
    for m in 0..markers {
        let mi = MarkerIndex(m);
        // The sample's displacement as observed and after the correction, if it is a jump,
        // whether the correction changed it, and the expected error it gave it.
        #[allow(clippy::type_complexity)]
        let sample =
            |f: usize| -> Option<(f64, Option<f64>, bool, Option<f32>, Option<FillMethod>)> {
                if !jumped[f * markers + m] {
                    return None;
                }
                let t = as64(truth.position_mm(f, mi)?);
                let o = obs.position_mm(f, mi)?;
                let seen = distance_mm(o, t);
                if seen < opts.jump_mm.0 {
                    return None;
                }
                let p = corrected.position_mm(f, mi);
                let changed = p.is_none_or(|p| distance_mm(p, as64(o)) > opts.moved_mm);
                let expected = corrected.expected_error_mm(f, mi).filter(|_| changed);
                let method = match corrected.provenance(f, mi).kind() {
                    ProvenanceKind::Filled(x) | ProvenanceKind::Replaced(x) if changed => Some(x),
                    _ => None,
                };
                Some((
                    seen,
                    p.map(|p| distance_mm(p, t)),
                    changed,
                    expected,
                    method,
                ))
            };
        let mut f = 0;
        while f < frames {
            let Some(first) = sample(f) else {
                f += 1;
                continue;
            };
            let start = f;
            let mut run = vec![first];
            f += 1;
            while let Some(x) = (f < frames).then(|| sample(f)).flatten() {
                run.push(x);
                f += 1;
            }
            let mut sizes: Vec<f64> = run.iter().map(|x| x.0).collect();
            let mut after: Vec<f64> = run.iter().filter_map(|x| x.1).collect();
            let mut expected: Vec<f64> = run.iter().filter_map(|x| x.3.map(f64::from)).collect();
            out.push(JumpScore {
                marker: mi.one_based(),
                label: model.label(mi),
                rigid: model.body_of(mi).is_some(),
                start_s: start as f64 / truth.rate_hz(),
                frames: run.len(),
                size_mm: crate::model::stats::median(&mut sizes).unwrap_or(f64::NAN),
                changed: run.iter().filter(|x| x.2).count(),
                repaired: run
                    .iter()
                    .filter(|x| x.1.is_some_and(|e| e < opts.repaired_mm))
                    .count(),
                after_mm: crate::model::stats::median(&mut after),
                expected_mm: crate::model::stats::median(&mut expected),
                method: most_common(run.iter().filter_map(|x| x.4)),
            });
        }
    }
    out
}

/// The method that occurs most often in `methods` (the first of those tied; None if empty).
fn most_common(methods: impl Iterator<Item = FillMethod>) -> Option<FillMethod> {
    let mut counts: Vec<(FillMethod, usize)> = Vec::new();
    for m in methods {
        match counts.iter_mut().find(|(x, _)| *x == m) {
            Some((_, n)) => *n += 1,
            None => counts.push((m, 1)),
        }
    }
    counts.iter().rev().max_by_key(|(_, n)| *n).map(|(m, _)| *m)
}

/// Of the jumps the correction changed whole and gave an expected error, how many, and the
/// share whose median expected error is within a factor of 1.5 of their median actual error
/// ([`PipelineScore::jump_calibrated_share`]).
fn calibrate_jumps(jumps: &[JumpScore]) -> (usize, Option<f64>) {
    let judged: Vec<(f64, f64)> = jumps
        .iter()
        .filter(|j| j.changed == j.frames)
        .filter_map(|j| Some((j.expected_mm?, j.after_mm?)))
        .collect();
    let within = judged
        .iter()
        .filter(|(e, a)| within_calibration(*e, *a))
        .count();
    (
        judged.len(),
        (!judged.is_empty()).then(|| within as f64 / judged.len() as f64),
    )
}

/// Compares the expected errors the correction gave its fills of hidden samples with their
/// actual errors, per marker and gap length class.
fn calibrate(
    s: &mut PipelineScore,
    truth: &Recording,
    obs: &Recording,
    corrected: &Recording,
    model: &MarkerModel,
) {
    use crate::engine::expected::{CLASS_NAMES, class_of, gaps};
    if corrected.expected_errors_mm().is_none() {
        return;
    }
    for m in 0..truth.markers() {
        let mi = MarkerIndex(m);
        // [class] -> (gaps, expected, actual)
        let mut by_class: Vec<(usize, Vec<f64>, Vec<f64>)> =
            vec![(0, Vec::new(), Vec::new()); CLASS_NAMES.len()];
        let mut methods: Vec<std::collections::BTreeMap<u8, usize>> =
            vec![Default::default(); CLASS_NAMES.len()];
        for (a, len) in gaps(corrected, mi) {
            let c = class_of(len, corrected.rate_hz());
            let before = by_class[c].1.len();
            for f in a..a + len {
                let (Some(t), Some(p), Some(e)) = (
                    truth.position_mm(f, mi),
                    corrected.position_mm(f, mi),
                    corrected.expected_error_mm(f, mi),
                ) else {
                    continue;
                };
                if obs.is_valid(f, mi) {
                    continue;
                }
                s.filled_with_expected += 1;
                if let crate::model::ProvenanceKind::Filled(x)
                | crate::model::ProvenanceKind::Replaced(x) = corrected.provenance(f, mi).kind()
                {
                    *methods[c].entry(x as u8).or_default() += 1;
                }
                by_class[c].1.push(e as f64);
                by_class[c]
                    .2
                    .push(distance_mm(p, [t[0] as f64, t[1] as f64, t[2] as f64]));
            }
            if by_class[c].1.len() > before {
                by_class[c].0 += 1;
            }
        }
        for (c, (n_gaps, mut expected, mut actual)) in by_class.into_iter().enumerate() {
            if expected.is_empty() {
                continue;
            }
            let median = |v: &mut [f64]| crate::model::stats::median(v).unwrap_or(f64::NAN);
            let (e, a) = (median(&mut expected), median(&mut actual));
            s.calibration.push(CalibrationRow {
                marker: mi.one_based(),
                label: model.label(mi),
                class: CLASS_NAMES[c],
                method: methods[c]
                    .iter()
                    .max_by_key(|(_, n)| **n)
                    .and_then(|(x, _)| crate::model::FillMethod::from_number(*x)),
                gaps: n_gaps,
                samples: expected.len(),
                expected_median_mm: e,
                actual_median_mm: a,
                ratio: e.max(CALIBRATION_FLOOR_MM) / a.max(CALIBRATION_FLOOR_MM),
            });
        }
    }
    calibrate_gaps(s, truth, obs, corrected);
    let judged: Vec<&CalibrationRow> = s
        .calibration
        .iter()
        .filter(|r| r.gaps >= CALIBRATION_MIN_GAPS)
        .collect();
    s.calibration_rows_judged = judged.len();
    s.calibrated_share = (!judged.is_empty()).then(|| {
        judged
            .iter()
            .filter(|r| r.ratio <= 1.5 && r.ratio >= 1.0 / 1.5)
            .count() as f64
            / judged.len() as f64
    });
}

/// Whether an expected error is within a factor of 1.5 of an actual one (both floored at
/// [`CALIBRATION_FLOOR_MM`]).
fn within_calibration(expected_mm: f64, actual_mm: f64) -> bool {
    let r = expected_mm.max(CALIBRATION_FLOOR_MM) / actual_mm.max(CALIBRATION_FLOOR_MM);
    (1.0 / 1.5..=1.5).contains(&r)
}

/// The gap-by-gap calibration ([`PipelineScore::gap_calibration`]).
fn calibrate_gaps(
    s: &mut PipelineScore,
    truth: &Recording,
    obs: &Recording,
    corrected: &Recording,
) {
    use crate::model::ProvenanceKind;
    let median = |v: &mut [f64]| crate::model::stats::median(v).unwrap_or(f64::NAN);
    let mut by: std::collections::BTreeMap<u8, GapCalibration> = Default::default();
    for m in 0..truth.markers().min(corrected.markers()) {
        let mi = MarkerIndex(m);
        let mut f = 0;
        while f < truth.frames() {
            if obs.is_valid(f, mi) {
                f += 1;
                continue;
            }
            let p = corrected.provenance(f, mi);
            let (mut expected, mut actual) = (Vec::new(), Vec::new());
            while f < truth.frames() && !obs.is_valid(f, mi) && corrected.provenance(f, mi) == p {
                if let (Some(t), Some(x), Some(e)) = (
                    truth.position_mm(f, mi),
                    corrected.position_mm(f, mi),
                    corrected.expected_error_mm(f, mi),
                ) {
                    expected.push(e as f64);
                    actual.push(distance_mm(x, [t[0] as f64, t[1] as f64, t[2] as f64]));
                }
                f += 1;
            }
            if expected.is_empty() {
                continue;
            }
            let method = match p.kind() {
                ProvenanceKind::Filled(x) | ProvenanceKind::Replaced(x) => Some(x),
                _ => None,
            };
            let row = by
                .entry(method.map_or(u8::MAX, |x| x as u8))
                .or_insert(GapCalibration {
                    method,
                    ..Default::default()
                });
            row.runs += 1;
            if within_calibration(median(&mut expected), median(&mut actual)) {
                row.within += 1;
            }
        }
    }
    s.gap_calibration = by.into_values().collect();
    let (runs, within) = s
        .gap_calibration
        .iter()
        .fold((0, 0), |(r, w), g| (r + g.runs, w + g.within));
    s.gap_calibrated_share = (runs > 0).then(|| within as f64 / runs as f64);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};
    use crate::engine::stages;

    #[test]
    fn each_gap_is_judged_on_its_own_expected_error() {
        use crate::model::{FillMethod, Provenance};
        // One marker, 100 frames at rest; two gaps filled 4 mm off, by one method each, the
        // first expected to err 4.5 mm (within 1.5x), the second 20 mm (not).
        let truth = Recording::for_test(100.0, vec!["A".into()], vec![[0.0; 3]; 100]);
        let mut obs = truth.clone();
        let mut corrected = truth.clone();
        let m = MarkerIndex(0);
        let mut expected = Vec::new();
        for (gap, method, e) in [
            (10..20, FillMethod::Spline, 4.5),
            (50..60, FillMethod::GlobalPca, 20.0),
        ] {
            for f in gap {
                obs.set_missing(f, m);
                corrected.set(f, m, [4.0, 0.0, 0.0], Provenance::filled(method));
                expected.push((f, m, e));
            }
        }
        corrected.give_expected_errors_mm(expected);
        let mut s = PipelineScore::default();
        calibrate_gaps(&mut s, &truth, &obs, &corrected);
        let row = |x| {
            s.gap_calibration
                .iter()
                .find(|g| g.method == Some(x))
                .cloned()
        };
        assert_eq!(
            row(FillMethod::Spline).map(|g| (g.runs, g.within)),
            Some((1, 1))
        );
        assert_eq!(
            row(FillMethod::GlobalPca).map(|g| (g.runs, g.within)),
            Some((1, 0))
        );
        assert_eq!(s.gap_calibrated_share, Some(0.5));
        // Two methods in one gap are two runs, each judged on its own.
        corrected.set(15, m, [4.0, 0.0, 0.0], Provenance::filled(FillMethod::Body));
        corrected.give_expected_errors_mm([(15, m, 4.0)]);
        let mut s = PipelineScore::default();
        calibrate_gaps(&mut s, &truth, &obs, &corrected);
        assert_eq!(s.gap_calibration.iter().map(|g| g.runs).sum::<usize>(), 4);
        assert_eq!(s.gap_calibrated_share, Some(0.75));
    }

    #[test]
    fn a_mask_laid_from_frame_zero_hides_its_own_samples() {
        let truth = crate::demo::truth(4.0, 3);
        let mask_rec = generate(&DemoConfig {
            seconds: 4.0,
            seed: 4,
            ..Default::default()
        })
        .recording;
        let mask = OcclusionMask::of(&mask_rec, "demo seed 4");
        let at = |start| PipelineOptions {
            jumps: 0,
            mask_start: Some(start),
            ..Default::default()
        };
        let (obs, _) = observe(&truth, &mask, &at(0));
        let same = |obs: &Recording| {
            (0..obs.frames()).all(|f| {
                (0..32).all(|m| {
                    obs.is_valid(f, MarkerIndex(m)) == mask_rec.is_valid(f, MarkerIndex(m))
                })
            })
        };
        assert!(same(&obs));
        // Another start lays it elsewhere.
        let (moved, _) = observe(&truth, &mask, &at(mask.frames / 2));
        assert!(!same(&moved));
    }

    #[test]
    fn the_observation_follows_the_mask_and_the_scores_count_what_the_stages_did() {
        let truth = crate::demo::truth(8.0, 3);
        let mask_rec = generate(&DemoConfig {
            seconds: 5.0,
            seed: 4,
            ..Default::default()
        })
        .recording;
        let mask = OcclusionMask::of(&mask_rec, "demo seed 4");
        let opts = PipelineOptions {
            jumps: 20,
            ..Default::default()
        };
        let (obs, jumped) = observe(&truth, &mask, &opts);
        // Same labels: every marker takes its own column; the dead knee stays dead.
        assert!((0..obs.frames()).all(|f| !obs.is_valid(f, MarkerIndex(21))));
        let hidden = (0..obs.frames() * 32)
            .filter(|&i| !obs.is_valid(i / 32, MarkerIndex(i % 32)))
            .count();
        let in_mask =
            mask.missing.iter().filter(|&&x| x).count() as f64 / mask.missing.len() as f64;
        let share = hidden as f64 / (obs.frames() * 32) as f64;
        assert!((share - in_mask).abs() < 0.05, "{share} vs {in_mask}");
        assert!(jumped.iter().filter(|&&j| j).count() > 20);
        // Nothing run: nothing filled, every good sample kept, no jump repaired.
        let none = score(
            &truth,
            &obs,
            &obs,
            &jumped,
            &MarkerModel::audiomaze32(),
            &opts,
        );
        assert_eq!(
            (none.filled, none.good_moved, none.jumps_repaired),
            (0, 0, 0)
        );
        assert_eq!(none.hidden, hidden);
        assert!(none.jump_samples > 0);
        assert_eq!(none.fill_mae_per_coordinate_mm, None);
        // Every jump sample belongs to one listed jump; none was changed or repaired, and
        // each is still as far off as it was seen.
        let listed: usize = none.jumps.iter().map(|j| j.frames).sum();
        assert_eq!(listed, none.jump_samples);
        assert!(none.jumps.len() <= opts.jumps && !none.jumps.is_empty());
        assert!(none.jumps.iter().all(|j| j.changed == 0 && j.repaired == 0));
        assert!(
            none.jumps
                .iter()
                .all(|j| j.size_mm >= opts.jump_mm.0 && j.after_mm == Some(j.size_mm))
        );
        // The within stage fills most of the rigid markers' gaps (and none of the non-rigid
        // ones) and repairs jumps on them.
        let model = MarkerModel::audiomaze32();
        let s = pipeline_trial(&truth, &model, &mask, &[&stages::within::STAGE], &opts).unwrap();
        let (h, f) = s
            .per_marker
            .iter()
            .filter(|m| m.rigid)
            .fold((0, 0), |(h, f), m| (h + m.hidden, f + m.filled));
        assert!(f * 10 > h * 8, "{f} of {h}");
        assert!(
            s.per_marker
                .iter()
                .filter(|m| !m.rigid)
                .all(|m| m.filled == 0)
        );
        assert_eq!(s.fill_nonrigid.n, 0);
        assert!(s.fill_rigid.median_mm.unwrap() < 5.0, "{:?}", s.fill_rigid);
        // Per coordinate, the error is at most the 3D error (and above nothing).
        let mae = s.fill_mae_per_coordinate_mm.unwrap();
        assert!(mae > 0.0 && mae < s.fill_rigid.p90_mm.unwrap(), "{mae}");
        assert!(s.jumps_repaired > 0);
        let listed: usize = s.jumps.iter().map(|j| j.repaired).sum();
        assert_eq!(listed, s.jumps_repaired);
        let changed: usize = s.jumps.iter().map(|j| j.changed).sum();
        assert_eq!(changed, s.jumps_changed);
        assert!(s.jumps_changed >= s.jumps_repaired && s.jumps_changed <= s.jump_samples);
        assert_eq!(s.stages, ["within"]);
    }

    #[test]
    fn a_jumps_fill_is_judged_on_its_expected_error_and_a_jump_kept_is_not() {
        use crate::model::{FillMethod, Provenance};
        // 32 markers at rest; marker 1 jumps 50 mm three times. The first two are replaced
        // 4 mm off, expected to err 4.5 mm (within 1.5x) and 0.5 mm (not: floored at 1 mm,
        // still 4x too sure); the third is kept as measured.
        let (frames, markers) = (100, 32);
        let labels = (1..=markers).map(|i| format!("M{i}")).collect();
        let truth = Recording::for_test(100.0, labels, vec![[0.0; 3]; frames * markers]);
        let (mut obs, mut corrected) = (truth.clone(), truth.clone());
        let mut jumped = vec![false; frames * markers];
        let m = MarkerIndex(0);
        let mut expected = Vec::new();
        for (run, e) in [(10..20, Some(4.5)), (40..45, Some(0.5)), (70..80, None)] {
            for f in run {
                obs.set(f, m, [50.0, 0.0, 0.0], Provenance::MEASURED);
                jumped[f * markers] = true;
                match e {
                    Some(e) => {
                        let p = Provenance::replaced(FillMethod::RigidWithin);
                        corrected.set(f, m, [4.0, 0.0, 0.0], p);
                        expected.push((f, m, e));
                    }
                    None => corrected.set(f, m, [50.0, 0.0, 0.0], Provenance::MEASURED),
                }
            }
        }
        corrected.give_expected_errors_mm(expected);
        let model = MarkerModel::audiomaze32();
        let s = score(
            &truth,
            &obs,
            &corrected,
            &jumped,
            &model,
            &PipelineOptions::default(),
        );
        let got: Vec<(usize, Option<f64>)> =
            s.jumps.iter().map(|j| (j.frames, j.expected_mm)).collect();
        assert_eq!(got, vec![(10, Some(4.5)), (5, Some(0.5)), (10, None)]);
        assert_eq!(s.jumps_judged, 2);
        assert_eq!(s.jump_calibrated_share, Some(0.5));
    }
}
