//! Knock-out validation: hide real measured samples, run a method, and measure its error
//! against what was hidden. Every method is the estimator of the stage that runs it
//! ([`methods`]), so a number in a table is the number of the code that corrects.
//!
//! Scenarios ([`Scenario`]): one rigid-body marker hidden while at least 3 others of its body
//! stay measured (`rigid`, and the baselines `spline` and `pchip`); a whole body hidden
//! (`pose`, `body-spline`, `body-pchip`: the within stage's ways of bridging frames without a
//! fit); a non-rigid marker hidden (`posture`, `pca`); a mirror map's target hidden in the
//! whole recording (the learned methods, [`learned`]).
//!
//! No leakage: templates, posture donors and PCA models are built without the gap and the
//! `exclude_s` (1 s) on either side of it; the methods see the hidden samples as missing.
//! [`trials`] places the gaps, [`aggregate`] turns errors into rows. [`pipeline`] measures
//! the whole correction instead: a complete recording hidden with another's real occlusions
//! and given LED jumps, corrected by a plan of stages, scored against the truth.

mod aggregate;
mod learned;
mod methods;
pub mod pipeline;
mod trials;

pub use learned::validate_learned_donors;

use crate::model::{MarkerIndex, MarkerModel, Recording, stats};
use aggregate::{MarkerErrors, Tally, distance_mm};
use methods::NonRigidState;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use trials::{Target, margin_frames, place};

/// A gap-filling method under test.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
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

    /// True for the methods that fill a whole hidden body.
    pub fn hides_body(self) -> bool {
        matches!(self, Method::Pose | Method::BodySpline | Method::BodyPchip)
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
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
#[derive(Clone, Copy, Debug, Serialize, PartialEq, Eq, PartialOrd, Ord)]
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
    pub method: Method,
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
    /// For the learned methods, the expected error the learned stage gives such fills (the
    /// network's median error on its validation blocks; mean over folds), mm.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expected_mm: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Validation {
    pub rows: Vec<Row>,
    /// What was asked for but could not be measured, and why.
    pub skipped: Vec<String>,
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
    let nonrigid = (!nonrigid_methods.is_empty() && !model.non_rigid.is_empty())
        .then(|| NonRigidState::new(rec, model));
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
    for (lengths, mask, requested_s) in specs {
        let lengths: Vec<usize> = lengths.into_iter().filter(|&g| fits(g)).collect();
        if lengths.is_empty() {
            continue;
        }
        let mut placed_lengths: Vec<f64> = Vec::new();
        let mut tally = Tally::default();
        for &target in &targets {
            let methods: &[Method] = match target {
                Target::Marker { .. } => &marker_methods,
                Target::Body(_) => &body_methods,
                Target::NonRigid(_) => &nonrigid_methods,
            };
            let (ms, hidden, label, group) = target.parts(model);
            let mut per: Vec<(Vec<f64>, usize, usize)> = vec![(Vec::new(), 0, 0); methods.len()];
            for _ in 0..opts.trials {
                let Some(trial) = place(
                    rec, model, &mut rng, target, &ms, &hidden, &lengths, exclude,
                ) else {
                    continue;
                };
                placed_lengths.push(trial.gap as f64 / rate);
                for (mi, &method) in methods.iter().enumerate() {
                    let estimates = methods::estimate(
                        method,
                        target,
                        &trial,
                        rec,
                        model,
                        &ms,
                        &hidden,
                        nonrigid.as_ref(),
                    );
                    let entry = &mut per[mi];
                    entry.2 += 1;
                    for (k, &m) in hidden.iter().enumerate() {
                        for (j, est) in estimates[k].iter().enumerate() {
                            match (*est, rec.position_mm(trial.s + j, m)) {
                                (Some(e), Some(t)) => entry.0.push(distance_mm(t, e)),
                                _ => entry.1 += 1,
                            }
                        }
                    }
                }
            }
            for (mi, &method) in methods.iter().enumerate() {
                let (errors, unfilled, trials) = std::mem::take(&mut per[mi]);
                tally.push(
                    target.scenario(),
                    method,
                    MarkerErrors {
                        label: label.clone(),
                        body: group.clone(),
                        errors,
                        unfilled,
                        trials,
                    },
                );
            }
        }
        let gap_s = if mask.is_some() {
            stats::median(&mut placed_lengths).unwrap_or(0.0)
        } else {
            requested_s
        };
        out.rows.extend(tally.rows(gap_s, mask));
    }
    let learned = wanted(&|m| {
        matches!(
            m,
            Method::LearnedSame | Method::LearnedMirror | Method::LearnedMirrorCal
        )
    });
    if !learned.is_empty() {
        let rows = learned::validate_learned(rec, model, &learned, opts.seed, &mut out.skipped);
        out.rows.extend(rows);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};
    use crate::engine::bodies::body_template_from;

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
                    r.method.name() == method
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
                .filter(|r| r.method == Method::Rigid && r.gap_s == 1.0)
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
