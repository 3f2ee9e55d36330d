//! Marker models: which markers form rigid bodies, which are non-rigid, which mirror which,
//! and every threshold of every correction stage. Loaded from TOML (format in README.md).
//!
//! In the TOML a marker is named by its 1-based index (`22`), its label (`"RKNE"`) or, in a
//! list, a 1-based range (`"1-7"`). Inside, every reference is resolved once to a 0-based
//! [`MarkerIndex`] and every rule is checked, so the engine never sees an inconsistent model.

use super::axes::{UpAxisEstimate, detect_up_from_bodies};
use super::index::MarkerIndex;
use super::recording::{Recording, strip_subject_prefix};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};

/// A marker model problem, naming the entry at fault.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ModelError {
    #[error("not a valid marker model: {0}")]
    Toml(String),
    #[error("the model declares no markers: give `markers = N` or a `labels` list")]
    NoMarkers,
    #[error("`markers = {count}` but `labels` has {labels} entries")]
    LabelCount { count: usize, labels: usize },
    #[error("label \"{0}\" is given twice in `labels`")]
    DuplicateLabel(String),
    #[error("{entry}: marker {number} is out of range 1..={count}")]
    OutOfRange {
        entry: String,
        number: i64,
        count: usize,
    },
    #[error("{entry}: no marker is labelled \"{label}\"")]
    UnknownLabel { entry: String, label: String },
    #[error("{entry}: bad range \"{text}\"")]
    BadRange { entry: String, text: String },
    #[error("{entry}: names marker {marker} twice")]
    DuplicateInEntry { entry: String, marker: MarkerIndex },
    #[error("marker {marker} is in both {first} and {second}")]
    MarkerInTwoEntries {
        marker: MarkerIndex,
        first: String,
        second: String,
    },
    #[error("rigid body \"{name}\" has {count} markers; a rigid body needs at least 3")]
    TooFewMarkers { name: String, count: usize },
    #[error("rigid body name \"{0}\" is used twice")]
    DuplicateBody(String),
    #[error("{entry}: no rigid body is named \"{name}\"")]
    UnknownBody { entry: String, name: String },
    #[error("{entry}: {problem}")]
    Invalid { entry: String, problem: String },
    #[error("no preset model named \"{0}\" (presets: audiomaze32, cmu41)")]
    UnknownPreset(String),
    #[error(
        "the recording has no marker labelled {missing} (the model expects labels; the file has {file_labels})"
    )]
    LabelsNotInRecording {
        missing: String,
        file_labels: String,
    },
    #[error(
        "the model has {model} markers but the recording has only {recording} and no matching labels"
    )]
    TooFewRecordingMarkers { model: usize, recording: usize },
}

/// A marker reference as written in TOML.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum MarkerRef {
    Number(i64),
    Name(String),
}

// ---------------------------------------------------------------------------------------------
// Parameters

/// Rigid-body stages (within a block, between blocks, across subjects).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigidParams {
    /// Frames used for a body's template need at least this many of its markers.
    pub template_min_markers: usize,
    /// A frame is fitted when at least this many of the body's markers are present.
    pub fit_min_markers: usize,
    /// A present marker farther than this from the fitted template is an outlier (LED jump).
    pub outlier_residual_mm: f64,
    /// Fits whose present markers spread less than this across their second principal
    /// axis (near-collinear triples) are gated out.
    pub min_spread_mm: f64,
    /// Longest gap bridged by interpolating over time, in seconds.
    pub max_gap_s: f64,
    /// How frames with too few markers for a fit are bridged: "pose" interpolates the body's
    /// pose (position and rotation) between the fitted frames around the gap; "spline" and
    /// "pchip" interpolate each marker over time and then fit the body.
    pub gap_method: GapMethod,
    /// Low-pass cutoff applied to the samples on either side of a gap before interpolating
    /// (0: none), in Hz.
    pub lowpass_hz: f64,
    /// Blend each gap's rigid fill onto the measured samples at its ends (the offsets between
    /// measurement and fit before and after the gap, interpolated linearly across it).
    pub blend_ends: bool,
    /// A marker present in less than this fraction of a block's frames is dead in that block
    /// (between-block and across-subject stages).
    pub dead_fraction: f64,
}

impl Default for RigidParams {
    fn default() -> Self {
        RigidParams {
            template_min_markers: 3,
            fit_min_markers: 3,
            outlier_residual_mm: 20.0,
            min_spread_mm: 10.0,
            max_gap_s: 1.0,
            gap_method: GapMethod::Pose,
            lowpass_hz: 10.0,
            blend_ends: true,
            dead_fraction: 0.1,
        }
    }
}

/// The most markers a rigid body may have (the engine keeps per-frame marker sets as bits).
pub const MAX_BODY_MARKERS: usize = 64;

/// How the rigid stages bridge frames with too few markers for a fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum GapMethod {
    /// Interpolate the body pose: translation by natural cubic spline, rotation by a
    /// natural cubic spline of the (sign-continuous) quaternion, renormalised.
    #[default]
    Pose,
    /// Natural cubic spline of each marker, then a rigid fit.
    Spline,
    /// PCHIP of each marker, then a rigid fit.
    Pchip,
}

impl GapMethod {
    pub fn name(self) -> &'static str {
        match self {
            GapMethod::Pose => "pose",
            GapMethod::Spline => "spline",
            GapMethod::Pchip => "pchip",
        }
    }
}

/// Distance checks of non-rigid markers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistanceParams {
    /// How non-rigid samples are judged by their distances (the outlier stage, and the
    /// posture stage's bad samples): `robust` learns each connection's distance from the
    /// data and flags only on stable ones; `reference` is the reference pipeline's fixed
    /// ratios (`outlier_factor` x the median distance to a body's centroid; a z-score of the
    /// neighbour distance above `posture.z_bad`), kept as a named preset.
    pub rule: DistanceRule,
    /// Robust rule: a sample is bad when a stable connection's distance is farther from its
    /// median than this many robust standard deviations (1.4826 x MAD) ...
    pub robust_k: f64,
    /// ... and than this, mm.
    pub floor_mm: f64,
    /// Robust rule: a connection is stable when its robust standard deviation is at most
    /// this share of its median distance (a shoulder to the torso: yes; an elbow to the
    /// torso, which follows the posture: no).
    pub stable_ratio: f64,
    /// Robust rule: the range a connection's distance keeps is learned on all but this
    /// share of its samples at each end; a sample is judged by how far it lies outside.
    pub envelope_share: f64,
    /// Reference rule: a sample farther than this many times the median distance is bad.
    pub outlier_factor: f64,
    /// Bad samples in runs up to this long are spline-interpolated, in seconds.
    pub max_spline_gap_s: f64,
}

/// How non-rigid samples are judged by their distances (see [`DistanceParams::rule`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DistanceRule {
    #[default]
    Robust,
    Reference,
}

impl Default for DistanceParams {
    fn default() -> Self {
        DistanceParams {
            rule: DistanceRule::Robust,
            robust_k: 8.0,
            floor_mm: 20.0,
            stable_ratio: 0.05,
            envelope_share: 0.001,
            outlier_factor: 1.5,
            max_spline_gap_s: 0.25,
        }
    }
}

/// Same-posture interpolation of non-rigid markers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PostureParams {
    /// z-score of the geometric-mean distance above which a sample is bad.
    pub z_bad: f64,
    /// Samples below this percentile of the geometric-mean distance are good donors.
    pub good_percentile: f64,
    /// Donor frames are those within this percentile of posture distance (reference rule).
    pub neighbour_percentile: f64,
    /// Cap on the number of donor frames per query.
    pub max_neighbours: usize,
    /// Donors closer in time than this to the repaired frame are excluded, in seconds.
    pub exclude_window_s: f64,
    /// Take the donors within `neighbour_percentile` of all good frames (the reference rule:
    /// their number grows with the recording) instead of `max_neighbours`.
    pub percentile_rule: bool,
    /// Same-posture and PCA fills are low-passed at this cutoff over each gap before they
    /// are blended in (0: not at all), in Hz: their donors change from frame to frame, and
    /// unsmoothed the filled trajectory steps by several mm between samples.
    pub smooth_hz: f64,
}

impl Default for PostureParams {
    fn default() -> Self {
        PostureParams {
            z_bad: 1.5,
            good_percentile: 90.0,
            neighbour_percentile: 1.0,
            max_neighbours: 50,
            exclude_window_s: 0.5,
            percentile_rule: false,
            smooth_hz: 10.0,
        }
    }
}

/// The spike stage: LED jumps found by steps against the markers around a marker.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpikeParams {
    pub enabled: bool,
    /// A step counts beyond the median plus this many robust standard deviations (1.4826 x
    /// MAD) of the marker's relative second differences.
    pub k: f64,
    /// ... and never below this, mm. 15: every jump of 20 mm or more still counts, and the
    /// 10-15 mm step pairs a real recording has where no LED jumped (CMU 135_02's pelvis
    /// markers, a skin cluster) do not: at 5 mm they were removed and filled, moving 1.2 % of
    /// one marker's good samples by more than a millimetre (0.0 % at 15, with 1.7 points fewer
    /// of the added jumps repaired).
    pub floor_mm: f64,
    /// Longest jump removed; a longer excursion is taken for a false step and left, s.
    pub max_jump_s: f64,
    /// A step with no return (the marker hidden before it came back) counts only if it is
    /// this many times the threshold: it has half the evidence of a step and its return, and
    /// real recordings have single steps of a centimetre or two (CMU 135_02 with the
    /// OptiTrack walk's occlusions: at 1x, 0.14 % of good samples moved; at 3x, 0.08 %, the
    /// same jumps repaired).
    pub unpaired_share: f64,
}

impl Default for SpikeParams {
    fn default() -> Self {
        SpikeParams {
            enabled: true,
            k: 20.0,
            floor_mm: 15.0,
            max_jump_s: 0.5,
            unpaired_share: 3.0,
        }
    }
}

/// The local stage: gaps filled from the markers whose distance to the marker is stable.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalParams {
    pub enabled: bool,
    /// The most neighbours fitted per gap (the most stable ones measured throughout it).
    pub neighbours: usize,
    /// A neighbour's distance to the marker may vary by at most this robust spread (1.4826 x
    /// MAD over the block), mm.
    pub max_spread_mm: f64,
    /// The neighbours' shape must be at least this thick across its second principal axis
    /// (near-collinear neighbours cannot say how the marker turns about their line), mm.
    pub min_thickness_mm: f64,
    /// Longest gap filled, s.
    pub max_gap_s: f64,
    /// A gap is filled only if the same fit reproduces the marker within this mean distance
    /// on the measured stretches of the gap's length nearest it, mm.
    pub max_test_error_mm: f64,
    /// The same limit for a marker of a rigid body that does not hold its shape (a skin
    /// cluster: some pair of its markers keeps its distance less well than
    /// `stages::local::SOFT_BODY_SPREAD_MM`), mm. There the within stage's bridge can only
    /// interpolate the body's pose across frames it cannot fit, which on CMU's three-marker
    /// hands erred 5-30 mm in fast punches, so a local fit that tests worse than
    /// `max_test_error_mm` is still the better fill.
    pub soft_body_max_test_error_mm: f64,
}

impl Default for LocalParams {
    fn default() -> Self {
        LocalParams {
            enabled: true,
            neighbours: 6,
            max_spread_mm: 15.0,
            min_thickness_mm: 10.0,
            max_gap_s: 2.0,
            max_test_error_mm: 10.0,
            soft_body_max_test_error_mm: 25.0,
        }
    }
}

/// The clamp stage: fills held within the distances the recording shows to be stable.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClampParams {
    pub enabled: bool,
    /// A pair of markers bounds each other where the robust spread (1.4826 x MAD) of their
    /// distance over the measured frames is at most this, mm: segment lengths (elbow to
    /// wrist, knee to ankle), a cluster's markers; not a distance that follows posture.
    pub max_spread_mm: f64,
    /// The bound: this quantile of the pair's measured distances ...
    pub quantile: f64,
    /// ... plus this, mm.
    pub margin_mm: f64,
}

impl Default for ClampParams {
    fn default() -> Self {
        ClampParams {
            enabled: true,
            max_spread_mm: 10.0,
            quantile: 0.999,
            margin_mm: 5.0,
        }
    }
}

/// The body stage: rigid bodies still missing, from the rest of the person.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BodyParams {
    pub enabled: bool,
    /// Stretches where a body was seen hidden to choose its estimator.
    pub trials: usize,
    /// A body whose better estimator erred more than this on those stretches (median, mm) is
    /// left missing.
    pub max_trial_mm: f64,
}

impl Default for BodyParams {
    fn default() -> Self {
        BodyParams {
            enabled: true,
            trials: 8,
            max_trial_mm: 50.0,
        }
    }
}

/// The expected error of every fill: the plan run once more on the recording with its own
/// occlusion pattern laid over it again (shifted in time), so measured samples are hidden as
/// the real gaps hid others, and the fills scored against what was measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExpectedParams {
    pub enabled: bool,
    /// Reruns with the pattern shifted differently (each costs one more run of the plan), at
    /// least. On the pipeline scenario 1 / 2 / 3 reruns put 83 / 92 / 94 % of the demo's
    /// marker x gap-length classes within a factor of 1.5 of the actual error
    /// (docs/validation.md).
    pub reruns: usize,
    /// A block gets more reruns, up to `max_reruns`, until they cover this many seconds of it
    /// together: a short recording has few occlusions to learn from per rerun (on CMU 135_02,
    /// 43 s, with three markers hidden for 3 s, two reruns gave each pool two occlusions),
    /// and its reruns are cheap. 0: `reruns` for every block.
    pub rerun_cover_s: f64,
    /// The most reruns `rerun_cover_s` asks for (a block never gets fewer than `reruns`).
    pub max_reruns: usize,
    /// LED jumps added per minute of recording in a rerun, to measure replacements.
    pub jumps_per_minute: f64,
    /// Seed of the shifts and jumps.
    pub seed: u64,
    /// A replacement of a measured sample is kept only if it moved the sample farther than
    /// this many times its expected error (else the measurement could not be told wrong).
    pub replace_ratio: f64,
    /// Fills expected to err more than this stay missing (and replacements revert to the
    /// measurement), mm; none when absent.
    pub max_mm: Option<f64>,
    /// When the plan has the pca stage, also try a PCA over all markers, local in time
    /// (after Gløersen & Federolf 2016), on every gap of 0.1 s or more, and take it where the
    /// reruns say it errs less than the stage's fill (or where no stage filled).
    pub pca_candidate: bool,
    /// Its model learns from this much before and after a gap, s.
    pub pca_window_s: f64,
    /// In each rerun the candidate is scored on at most this many gaps of one marker and gap
    /// length class, spread evenly over the recording (0: on all). Its cost grows with the
    /// gaps, so a long recording's reruns would otherwise cost most of the run (an hour of the
    /// demo: 1050 of 1430 s) for pools that a few dozen occlusions already fill.
    pub rerun_candidate_gaps: usize,
    /// A rerun of a recording longer than this runs on an excerpt this long (a different,
    /// seeded one in each rerun), s; 0: on the whole recording. The reruns of an hour cost two
    /// more runs of the plan over the hour and held a third copy of it, for pools that ten
    /// minutes fill (a 10-minute recording is estimated from two 10-minute reruns).
    pub rerun_max_s: f64,
}

impl Default for ExpectedParams {
    fn default() -> Self {
        ExpectedParams {
            enabled: true,
            reruns: 2,
            rerun_cover_s: 240.0,
            max_reruns: 4,
            jumps_per_minute: 20.0,
            seed: 1,
            replace_ratio: 1.0,
            max_mm: None,
            pca_candidate: true,
            pca_window_s: 60.0,
            rerun_candidate_gaps: 20,
            rerun_max_s: 600.0,
        }
    }
}

/// Learned recovery of a dead marker.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnedParams {
    /// Training samples keep those whose input-to-origin distance is within this percentile.
    pub keep_percentile: f64,
    /// A subject whose target marker is dead in every block learns it from the other
    /// subjects' intact target side (scaled to its size) instead of mirroring its own other
    /// side. Off by default: across labs and people it measured worse (README).
    pub from_other_subjects: bool,
    /// Networks trained from different seeds whose predictions are averaged (1-16): on the
    /// real trials one network's median error varied by up to a factor of two with its seed.
    pub ensemble: usize,
}

impl Default for LearnedParams {
    fn default() -> Self {
        LearnedParams {
            keep_percentile: 90.0,
            from_other_subjects: false,
            ensemble: 3,
        }
    }
}

/// Parameters given on the command line over the model's (`--no-expected-error`,
/// `--max-expected-error-mm`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ParamOverrides {
    pub expected_enabled: Option<bool>,
    pub max_expected_error_mm: Option<f64>,
}

impl ParamOverrides {
    /// Sets them in `model`'s parameters, checked like a model file's.
    pub fn apply(&self, model: &mut MarkerModel) -> Result<(), ModelError> {
        if let Some(on) = self.expected_enabled {
            model.params.expected.enabled = on;
        }
        if let Some(x) = self.max_expected_error_mm {
            model.params.expected.max_mm = Some(x);
            model.params.expected.enabled = true;
        }
        model.params.validate()
    }
}

/// Every threshold of every stage. Defaults are those of the reference pipeline.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    pub spike: SpikeParams,
    pub local: LocalParams,
    pub rigid: RigidParams,
    pub distance: DistanceParams,
    pub body: BodyParams,
    pub posture: PostureParams,
    pub learned: LearnedParams,
    pub clamp: ClampParams,
    pub expected: ExpectedParams,
}

impl Params {
    /// The parameters as TOML (the `[params]` tables of a model file, without the prefix).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    fn validate(&self) -> Result<(), ModelError> {
        let bad = |entry: &str, problem: String| {
            Err(ModelError::Invalid {
                entry: format!("params.{entry}"),
                problem,
            })
        };
        let positive = |entry: &str, v: f64| -> Result<(), ModelError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                bad(entry, format!("must be a positive number, got {v}"))
            }
        };
        let percentile = |entry: &str, v: f64| -> Result<(), ModelError> {
            if v.is_finite() && v > 0.0 && v <= 100.0 {
                Ok(())
            } else {
                bad(entry, format!("must be a percentile in (0, 100], got {v}"))
            }
        };
        // `note` says what 0 means, where it means something.
        let non_negative = |entry: &str, v: f64, note: &str| -> Result<(), ModelError> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                bad(entry, format!("must be >= 0{note}, got {v}"))
            }
        };
        let r = &self.rigid;
        if r.template_min_markers < 3 || r.fit_min_markers < 3 {
            return bad(
                "rigid",
                "a rigid fit needs at least 3 markers (template_min_markers, fit_min_markers)"
                    .into(),
            );
        }
        positive("rigid.outlier_residual_mm", r.outlier_residual_mm)?;
        non_negative("rigid.min_spread_mm", r.min_spread_mm, "")?;
        positive("rigid.max_gap_s", r.max_gap_s)?;
        non_negative("rigid.lowpass_hz", r.lowpass_hz, " (0: no low-pass)")?;
        if !(0.0..=1.0).contains(&r.dead_fraction) {
            return bad(
                "rigid.dead_fraction",
                format!("must be in [0, 1], got {}", r.dead_fraction),
            );
        }
        positive("distance.outlier_factor", self.distance.outlier_factor)?;
        positive("distance.robust_k", self.distance.robust_k)?;
        non_negative("distance.floor_mm", self.distance.floor_mm, "")?;
        positive("distance.stable_ratio", self.distance.stable_ratio)?;
        if !(0.0..0.5).contains(&self.distance.envelope_share) {
            return bad("distance.envelope_share", "must be in [0, 0.5)".into());
        }
        positive("distance.max_spline_gap_s", self.distance.max_spline_gap_s)?;
        positive("posture.z_bad", self.posture.z_bad)?;
        percentile("posture.good_percentile", self.posture.good_percentile)?;
        percentile(
            "posture.neighbour_percentile",
            self.posture.neighbour_percentile,
        )?;
        if self.posture.max_neighbours == 0 {
            return bad("posture.max_neighbours", "must be at least 1".into());
        }
        non_negative(
            "posture.exclude_window_s",
            self.posture.exclude_window_s,
            "",
        )?;
        non_negative(
            "posture.smooth_hz",
            self.posture.smooth_hz,
            " (0: no smoothing)",
        )?;
        positive("spike.k", self.spike.k)?;
        non_negative("spike.floor_mm", self.spike.floor_mm, "")?;
        positive("spike.max_jump_s", self.spike.max_jump_s)?;
        if self.local.neighbours < 3 {
            return bad(
                "local.neighbours",
                format!("a rigid fit needs >= 3, got {}", self.local.neighbours),
            );
        }
        positive("local.max_spread_mm", self.local.max_spread_mm)?;
        positive("clamp.max_spread_mm", self.clamp.max_spread_mm)?;
        if !(self.clamp.quantile > 0.5 && self.clamp.quantile <= 1.0) {
            return bad(
                "clamp.quantile",
                format!("must be in (0.5, 1], got {}", self.clamp.quantile),
            );
        }
        non_negative("clamp.margin_mm", self.clamp.margin_mm, "")?;
        positive("local.max_gap_s", self.local.max_gap_s)?;
        positive("local.max_test_error_mm", self.local.max_test_error_mm)?;
        positive(
            "local.soft_body_max_test_error_mm",
            self.local.soft_body_max_test_error_mm,
        )?;
        non_negative("local.min_thickness_mm", self.local.min_thickness_mm, "")?;
        positive("spike.unpaired_share", self.spike.unpaired_share)?;
        if !(1..=100).contains(&self.body.trials) {
            return bad("body.trials", "must be 1 to 100".into());
        }
        positive("body.max_trial_mm", self.body.max_trial_mm)?;
        if !(1..=10).contains(&self.expected.reruns) {
            return bad("expected.reruns", "must be 1 to 10".into());
        }
        if !(1..=10).contains(&self.expected.max_reruns) {
            return bad("expected.max_reruns", "must be 1 to 10".into());
        }
        non_negative(
            "expected.rerun_cover_s",
            self.expected.rerun_cover_s,
            " (0: expected.reruns for every block)",
        )?;
        non_negative(
            "expected.jumps_per_minute",
            self.expected.jumps_per_minute,
            "",
        )?;
        non_negative("expected.replace_ratio", self.expected.replace_ratio, "")?;
        if let Some(x) = self.expected.max_mm {
            positive("expected.max_mm", x)?;
        }
        positive("expected.pca_window_s", self.expected.pca_window_s)?;
        non_negative(
            "expected.rerun_max_s",
            self.expected.rerun_max_s,
            " (0: the whole recording)",
        )?;
        percentile("learned.keep_percentile", self.learned.keep_percentile)?;
        if !(1..=16).contains(&self.learned.ensemble) {
            return bad("learned.ensemble", "must be 1 to 16 networks".into());
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The TOML file as written

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFile {
    name: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    description: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    markers: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    labels: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    up: Option<UpFile>,
    #[serde(default, rename = "rigid_body")]
    rigid_bodies: Vec<RigidBodyFile>,
    #[serde(default, rename = "non_rigid")]
    non_rigid: Vec<NonRigidFile>,
    #[serde(default, rename = "mirror")]
    mirrors: Vec<MirrorFile>,
    #[serde(default)]
    params: Params,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct UpFile {
    top: Vec<String>,
    bottom: Vec<String>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RigidBodyFile {
    name: String,
    markers: Vec<MarkerRef>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct NonRigidFile {
    marker: MarkerRef,
    neighbours: Vec<MarkerRef>,
    bodies: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    posture_bodies: Option<Vec<String>>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MirrorFile {
    name: String,
    frame_body: String,
    origin: [MarkerRef; 2],
    target: [MarkerRef; 2],
    inputs: Vec<[MarkerRef; 2]>,
}

// ---------------------------------------------------------------------------------------------
// The resolved model

#[derive(Clone, Debug, PartialEq)]
pub struct RigidBody {
    pub name: String,
    pub markers: Vec<MarkerIndex>,
}

/// A marker between two rigid bodies.
#[derive(Clone, Debug, PartialEq)]
pub struct NonRigidMarker {
    pub marker: MarkerIndex,
    /// The two connecting markers of the geometric-mean distance check.
    pub neighbours: [MarkerIndex; 2],
    /// The rigid bodies it connects (indices into `MarkerModel::rigid_bodies`).
    pub bodies: Vec<usize>,
    /// The rigid bodies that define the posture for same-posture interpolation.
    pub posture_bodies: Vec<usize>,
}

/// Source side -> target side, for the learned stage.
#[derive(Clone, Debug, PartialEq)]
pub struct MirrorMap {
    pub name: String,
    /// The body whose frame the mirroring happens in (its sagittal plane).
    pub frame_body: usize,
    /// `(source, target)` origin (waist) markers.
    pub origin: (MarkerIndex, MarkerIndex),
    /// `(source, target)` predicted (knee) markers.
    pub target: (MarkerIndex, MarkerIndex),
    /// `(source, target)` input (foot) markers.
    pub inputs: Vec<(MarkerIndex, MarkerIndex)>,
}

/// Markers that are above (top) and below (bottom) in a standing person, for up detection.
#[derive(Clone, Debug, PartialEq)]
pub struct UpHint {
    pub top: Vec<MarkerIndex>,
    pub bottom: Vec<MarkerIndex>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct MarkerModel {
    pub name: String,
    pub description: String,
    pub marker_count: usize,
    pub labels: Option<Vec<String>>,
    pub rigid_bodies: Vec<RigidBody>,
    pub non_rigid: Vec<NonRigidMarker>,
    pub mirrors: Vec<MirrorMap>,
    pub up: Option<UpHint>,
    pub params: Params,
}

/// How a model's markers map onto a recording's columns.
#[derive(Clone, Debug, PartialEq)]
pub struct Binding {
    /// For each model marker, the recording column it reads.
    pub columns: Vec<MarkerIndex>,
    pub by_label: bool,
}

pub const PRESETS: [(&str, &str); 2] = [
    (
        "audiomaze32",
        include_str!("../../assets/models/audiomaze32.toml"),
    ),
    ("cmu41", include_str!("../../assets/models/cmu41.toml")),
];

struct Resolver<'a> {
    count: usize,
    labels: HashMap<String, MarkerIndex>,
    bodies: &'a [RigidBody],
}

impl Resolver<'_> {
    fn one(&self, entry: &str, r: &MarkerRef) -> Result<MarkerIndex, ModelError> {
        match r {
            MarkerRef::Number(n) => {
                if *n >= 1 && (*n as u64) <= self.count as u64 {
                    MarkerIndex::from_one_based(*n as usize).ok_or(ModelError::OutOfRange {
                        entry: entry.into(),
                        number: *n,
                        count: self.count,
                    })
                } else {
                    Err(ModelError::OutOfRange {
                        entry: entry.into(),
                        number: *n,
                        count: self.count,
                    })
                }
            }
            MarkerRef::Name(s) => {
                if let Some(&m) = self.labels.get(&s.to_ascii_lowercase()) {
                    return Ok(m);
                }
                if let Ok(n) = s.trim().parse::<i64>() {
                    return self.one(entry, &MarkerRef::Number(n));
                }
                Err(ModelError::UnknownLabel {
                    entry: entry.into(),
                    label: s.clone(),
                })
            }
        }
    }

    /// A list, where strings like `"1-7"` expand to 1-based ranges.
    fn list(&self, entry: &str, refs: &[MarkerRef]) -> Result<Vec<MarkerIndex>, ModelError> {
        let mut out = Vec::new();
        for r in refs {
            match r {
                MarkerRef::Name(s)
                    if !self.labels.contains_key(&s.to_ascii_lowercase()) && s.contains('-') =>
                {
                    let bad = || ModelError::BadRange {
                        entry: entry.into(),
                        text: s.clone(),
                    };
                    let (a, b) = s.split_once('-').ok_or_else(bad)?;
                    let a: i64 = a.trim().parse().map_err(|_| bad())?;
                    let b: i64 = b.trim().parse().map_err(|_| bad())?;
                    if a > b {
                        return Err(bad());
                    }
                    for n in a..=b {
                        out.push(self.one(entry, &MarkerRef::Number(n))?);
                    }
                }
                _ => out.push(self.one(entry, r)?),
            }
        }
        let mut seen = std::collections::HashSet::new();
        for &m in &out {
            if !seen.insert(m) {
                return Err(ModelError::DuplicateInEntry {
                    entry: entry.into(),
                    marker: m,
                });
            }
        }
        Ok(out)
    }

    fn body(&self, entry: &str, name: &str) -> Result<usize, ModelError> {
        self.bodies
            .iter()
            .position(|b| b.name.eq_ignore_ascii_case(name))
            .ok_or_else(|| ModelError::UnknownBody {
                entry: entry.into(),
                name: name.into(),
            })
    }
}

impl MarkerModel {
    /// Parses and checks a model.
    pub fn from_toml(text: &str) -> Result<Self, ModelError> {
        let file: ModelFile = toml::from_str(text).map_err(|e| ModelError::Toml(e.to_string()))?;
        Self::from_file(file)
    }

    /// A built-in model by name (`audiomaze32`, `cmu41`).
    pub fn preset(name: &str) -> Result<Self, ModelError> {
        PRESETS
            .iter()
            .find(|(n, _)| n.eq_ignore_ascii_case(name))
            .ok_or_else(|| ModelError::UnknownPreset(name.into()))
            .and_then(|(_, text)| Self::from_toml(text))
    }

    /// The default model: the AudioMaze 32-LED PhaseSpace suit.
    pub fn audiomaze32() -> Self {
        // The preset is compiled in and covered by tests, so this cannot fail at run time.
        // The built-in preset is checked by a test; it cannot fail.
        #[allow(clippy::expect_used)]
        Self::preset("audiomaze32").expect("the built-in audiomaze32 preset is valid")
    }

    fn from_file(file: ModelFile) -> Result<Self, ModelError> {
        let count = match (&file.markers, &file.labels) {
            (Some(c), Some(l)) if *c != l.len() => {
                return Err(ModelError::LabelCount {
                    count: *c,
                    labels: l.len(),
                });
            }
            (Some(c), _) => *c,
            (None, Some(l)) => l.len(),
            (None, None) => 0,
        };
        if count == 0 {
            return Err(ModelError::NoMarkers);
        }
        let mut labels = HashMap::new();
        if let Some(ls) = &file.labels {
            for (i, l) in ls.iter().enumerate() {
                if labels
                    .insert(l.to_ascii_lowercase(), MarkerIndex(i))
                    .is_some()
                {
                    return Err(ModelError::DuplicateLabel(l.clone()));
                }
            }
        }
        let mut res = Resolver {
            count,
            labels,
            bodies: &[],
        };

        // Which entry claimed each marker first, to report a marker named twice.
        let mut owner: BTreeMap<MarkerIndex, String> = BTreeMap::new();
        let mut claim = |m: MarkerIndex, entry: &str| match owner.get(&m) {
            Some(first) => Err(ModelError::MarkerInTwoEntries {
                marker: m,
                first: first.clone(),
                second: entry.to_owned(),
            }),
            None => {
                owner.insert(m, entry.to_owned());
                Ok(())
            }
        };

        let mut bodies: Vec<RigidBody> = Vec::new();
        for b in &file.rigid_bodies {
            let entry = format!("rigid body \"{}\"", b.name);
            if bodies.iter().any(|x| x.name.eq_ignore_ascii_case(&b.name)) {
                return Err(ModelError::DuplicateBody(b.name.clone()));
            }
            let markers = res.list(&entry, &b.markers)?;
            if markers.len() < 3 {
                return Err(ModelError::TooFewMarkers {
                    name: b.name.clone(),
                    count: markers.len(),
                });
            }
            if markers.len() > MAX_BODY_MARKERS {
                return Err(ModelError::Invalid {
                    entry,
                    problem: format!(
                        "has {} markers; a rigid body has at most {MAX_BODY_MARKERS}",
                        markers.len()
                    ),
                });
            }
            for &m in &markers {
                claim(m, &entry)?;
            }
            bodies.push(RigidBody {
                name: b.name.clone(),
                markers,
            });
        }
        res.bodies = &bodies;

        let mut non_rigid = Vec::new();
        for n in &file.non_rigid {
            let marker = res.one("non-rigid marker", &n.marker)?;
            let entry = format!("non-rigid marker {marker}");
            claim(marker, &entry)?;
            let neighbours = res.list(&entry, &n.neighbours)?;
            let neighbours: [MarkerIndex; 2] =
                neighbours
                    .try_into()
                    .map_err(|v: Vec<MarkerIndex>| ModelError::Invalid {
                        entry: entry.clone(),
                        problem: format!("needs exactly 2 neighbours, has {}", v.len()),
                    })?;
            if neighbours.contains(&marker) {
                return Err(ModelError::Invalid {
                    entry,
                    problem: "lists itself as a neighbour".into(),
                });
            }
            if n.bodies.is_empty() {
                return Err(ModelError::Invalid {
                    entry,
                    problem: "names no connecting rigid body".into(),
                });
            }
            let body_list = |names: &[String]| -> Result<Vec<usize>, ModelError> {
                names.iter().map(|b| res.body(&entry, b)).collect()
            };
            let bodies_i = body_list(&n.bodies)?;
            let posture = match &n.posture_bodies {
                Some(p) if p.is_empty() => {
                    return Err(ModelError::Invalid {
                        entry,
                        problem: "posture_bodies is empty".into(),
                    });
                }
                Some(p) => body_list(p)?,
                None => bodies_i.clone(),
            };
            non_rigid.push(NonRigidMarker {
                marker,
                neighbours,
                bodies: bodies_i,
                posture_bodies: posture,
            });
        }

        let mut mirrors = Vec::new();
        for m in &file.mirrors {
            let entry = format!("mirror \"{}\"", m.name);
            let pair = |p: &[MarkerRef; 2]| -> Result<(MarkerIndex, MarkerIndex), ModelError> {
                let a = res.one(&entry, &p[0])?;
                let b = res.one(&entry, &p[1])?;
                if a == b {
                    return Err(ModelError::Invalid {
                        entry: entry.clone(),
                        problem: format!("maps marker {a} onto itself"),
                    });
                }
                Ok((a, b))
            };
            let origin = pair(&m.origin)?;
            let target = pair(&m.target)?;
            let inputs = m.inputs.iter().map(&pair).collect::<Result<Vec<_>, _>>()?;
            if inputs.is_empty() {
                return Err(ModelError::Invalid {
                    entry,
                    problem: "has no input pairs".into(),
                });
            }
            let mut seen = std::collections::HashSet::new();
            for (a, b) in std::iter::once(origin)
                .chain(std::iter::once(target))
                .chain(inputs.iter().copied())
            {
                for x in [a, b] {
                    if !seen.insert(x) {
                        return Err(ModelError::DuplicateInEntry {
                            entry: entry.clone(),
                            marker: x,
                        });
                    }
                }
            }
            mirrors.push(MirrorMap {
                name: m.name.clone(),
                frame_body: res.body(&entry, &m.frame_body)?,
                origin,
                target,
                inputs,
            });
        }

        let up = match &file.up {
            None => None,
            Some(u) => {
                let group =
                    |names: &[String], what: &str| -> Result<Vec<MarkerIndex>, ModelError> {
                        let entry = format!("up.{what}");
                        if names.is_empty() {
                            return Err(ModelError::Invalid {
                                entry,
                                problem: "names no rigid body".into(),
                            });
                        }
                        let mut out = Vec::new();
                        for n in names {
                            out.extend(&bodies[res.body(&entry, n)?].markers);
                        }
                        Ok(out)
                    };
                Some(UpHint {
                    top: group(&u.top, "top")?,
                    bottom: group(&u.bottom, "bottom")?,
                })
            }
        };

        file.params.validate()?;

        Ok(MarkerModel {
            name: file.name,
            description: file.description,
            marker_count: count,
            labels: file.labels,
            rigid_bodies: bodies,
            non_rigid,
            mirrors,
            up,
            params: file.params,
        })
    }

    /// Writes the model back as TOML (1-based indices; labels where the model has them).
    pub fn to_toml(&self) -> String {
        let r = |m: MarkerIndex| match &self.labels {
            Some(l) => MarkerRef::Name(l[m.0].clone()),
            None => MarkerRef::Number(m.one_based() as i64),
        };
        let body_names = |b: &[usize]| -> Vec<String> {
            b.iter()
                .map(|&i| self.rigid_bodies[i].name.clone())
                .collect()
        };
        let body_of = |markers: &[MarkerIndex]| -> Vec<String> {
            self.rigid_bodies
                .iter()
                .filter(|b| b.markers.iter().any(|m| markers.contains(m)))
                .map(|b| b.name.clone())
                .collect()
        };
        let file = ModelFile {
            name: self.name.clone(),
            description: self.description.clone(),
            markers: Some(self.marker_count),
            labels: self.labels.clone(),
            up: self.up.as_ref().map(|u| UpFile {
                top: body_of(&u.top),
                bottom: body_of(&u.bottom),
            }),
            rigid_bodies: self
                .rigid_bodies
                .iter()
                .map(|b| RigidBodyFile {
                    name: b.name.clone(),
                    markers: b.markers.iter().map(|&m| r(m)).collect(),
                })
                .collect(),
            non_rigid: self
                .non_rigid
                .iter()
                .map(|n| NonRigidFile {
                    marker: r(n.marker),
                    neighbours: n.neighbours.iter().map(|&m| r(m)).collect(),
                    bodies: body_names(&n.bodies),
                    posture_bodies: (n.posture_bodies != n.bodies)
                        .then(|| body_names(&n.posture_bodies)),
                })
                .collect(),
            mirrors: self
                .mirrors
                .iter()
                .map(|m| MirrorFile {
                    name: m.name.clone(),
                    frame_body: self.rigid_bodies[m.frame_body].name.clone(),
                    origin: [r(m.origin.0), r(m.origin.1)],
                    target: [r(m.target.0), r(m.target.1)],
                    inputs: m.inputs.iter().map(|&(a, b)| [r(a), r(b)]).collect(),
                })
                .collect(),
            params: self.params.clone(),
        };
        // Serialising plain structs of strings and numbers cannot fail.
        toml::to_string_pretty(&file).unwrap_or_default()
    }

    /// The label of a model marker: the model's own, else its 1-based number.
    pub fn label(&self, m: MarkerIndex) -> String {
        match &self.labels {
            Some(l) => l[m.0].clone(),
            None => m.one_based().to_string(),
        }
    }

    /// The non-rigid markers with their labels, in model order.
    pub fn non_rigid_labels(&self) -> Vec<(MarkerIndex, String)> {
        self.non_rigid
            .iter()
            .map(|n| (n.marker, self.label(n.marker)))
            .collect()
    }

    /// The rigid body a marker belongs to, if any.
    pub fn body_of(&self, m: MarkerIndex) -> Option<usize> {
        self.rigid_bodies
            .iter()
            .position(|b| b.markers.contains(&m))
    }

    /// Maps the model's markers onto a recording's columns: by label where the model has
    /// labels and the recording carries any of them, otherwise by position.
    pub fn bind(&self, rec: &Recording) -> Result<Binding, ModelError> {
        if let Some(labels) = &self.labels {
            let found: Vec<Option<MarkerIndex>> =
                labels.iter().map(|l| rec.find_label(l)).collect();
            if found.iter().any(Option::is_some) {
                let missing: Vec<&str> = labels
                    .iter()
                    .zip(&found)
                    .filter(|(_, f)| f.is_none())
                    .map(|(l, _)| l.as_str())
                    .collect();
                if !missing.is_empty() {
                    return Err(ModelError::LabelsNotInRecording {
                        missing: list_some(&missing),
                        file_labels: list_some(
                            &rec.labels()
                                .iter()
                                .map(|l| strip_subject_prefix(l))
                                .collect::<Vec<_>>(),
                        ),
                    });
                }
                return Ok(Binding {
                    columns: found.into_iter().flatten().collect(),
                    by_label: true,
                });
            }
        }
        if rec.markers() < self.marker_count {
            return Err(ModelError::TooFewRecordingMarkers {
                model: self.marker_count,
                recording: rec.markers(),
            });
        }
        Ok(Binding {
            columns: (0..self.marker_count).map(MarkerIndex).collect(),
            by_label: false,
        })
    }

    /// Detects the recording's up axis from the model's top and bottom bodies. The recording
    /// must already be in model order (see [`Binding`]).
    pub fn detect_up(&self, rec_in_model_order: &Recording) -> Option<UpAxisEstimate> {
        let u = self.up.as_ref()?;
        detect_up_from_bodies(rec_in_model_order, &u.top, &u.bottom)
    }
}

fn list_some(items: &[&str]) -> String {
    const MAX: usize = 6;
    let mut s = items
        .iter()
        .take(MAX)
        .map(|x| format!("\"{x}\""))
        .collect::<Vec<_>>()
        .join(", ");
    if items.len() > MAX {
        s.push_str(&format!(" and {} more", items.len() - MAX));
    }
    if s.is_empty() {
        s.push_str("no labels");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_load() {
        let m = MarkerModel::audiomaze32();
        assert_eq!(m.marker_count, 32);
        let names: Vec<&str> = m.rigid_bodies.iter().map(|b| b.name.as_str()).collect();
        assert_eq!(names, ["Head", "Torso", "Hand", "FootR", "FootL"]);
        let one_based = |b: &RigidBody| b.markers.iter().map(|m| m.one_based()).collect::<Vec<_>>();
        assert_eq!(one_based(&m.rigid_bodies[0]), [1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(one_based(&m.rigid_bodies[1]), [8, 9, 10, 11, 21, 27]);
        assert_eq!(one_based(&m.rigid_bodies[2]), [16, 17, 18, 19, 20]);
        assert_eq!(one_based(&m.rigid_bodies[3]), [23, 24, 25, 26]);
        assert_eq!(one_based(&m.rigid_bodies[4]), [29, 30, 31, 32]);
        let nr: Vec<usize> = m.non_rigid.iter().map(|n| n.marker.one_based()).collect();
        assert_eq!(nr, [12, 13, 14, 15, 22, 28]);
        let knee = m
            .non_rigid
            .iter()
            .find(|n| n.marker.one_based() == 22)
            .unwrap();
        assert_eq!(knee.neighbours[0].one_based(), 21);
        assert_eq!(m.mirrors.len(), 1);
        let mir = &m.mirrors[0];
        assert_eq!(
            (mir.origin.0.one_based(), mir.origin.1.one_based()),
            (27, 21)
        );
        assert_eq!(
            (mir.target.0.one_based(), mir.target.1.one_based()),
            (28, 22)
        );
        assert_eq!(m.params, Params::default());

        let c = MarkerModel::preset("cmu41").unwrap();
        assert_eq!(c.marker_count, 41);
        assert!(c.rigid_bodies.iter().all(|b| b.markers.len() >= 3));
        assert!(!c.mirrors.is_empty());
    }

    #[test]
    fn reference_defaults() {
        let p = Params::default();
        assert_eq!(p.rigid.template_min_markers, 3);
        assert_eq!(p.distance.outlier_factor, 1.5);
        assert_eq!(p.posture.z_bad, 1.5);
        assert_eq!(p.posture.good_percentile, 90.0);
        assert_eq!(p.posture.neighbour_percentile, 1.0);
    }

    #[test]
    fn every_marker_is_in_at_most_one_entry() {
        for (name, _) in PRESETS {
            let m = MarkerModel::preset(name).unwrap();
            let mut all: Vec<MarkerIndex> = m
                .rigid_bodies
                .iter()
                .flat_map(|b| b.markers.clone())
                .collect();
            all.extend(m.non_rigid.iter().map(|n| n.marker));
            let n = all.len();
            all.sort();
            all.dedup();
            assert_eq!(all.len(), n, "{name}");
        }
    }

    #[test]
    fn to_toml_round_trips() {
        for (name, _) in PRESETS {
            let m = MarkerModel::preset(name).unwrap();
            let back = MarkerModel::from_toml(&m.to_toml()).unwrap();
            assert_eq!(back, m, "{name}");
        }
    }

    fn err(text: &str) -> String {
        MarkerModel::from_toml(text).unwrap_err().to_string()
    }

    #[test]
    fn errors_name_the_entry() {
        let e = err("name='x'\nmarkers=10\n[[rigid_body]]\nname='A'\nmarkers=[1,2,2]\n");
        assert_eq!(e, "rigid body \"A\": names marker 2 twice");
        let e = err("name='x'\nmarkers=10\n[[rigid_body]]\nname='A'\nmarkers=[1,2,11]\n");
        assert_eq!(e, "rigid body \"A\": marker 11 is out of range 1..=10");
        let e = err("name='x'\nmarkers=10\n[[rigid_body]]\nname='A'\nmarkers=[1,2]\n");
        assert_eq!(
            e,
            "rigid body \"A\" has 2 markers; a rigid body needs at least 3"
        );
        let e = err(
            "name='x'\nmarkers=10\n[[rigid_body]]\nname='A'\nmarkers=['1-3']\n[[rigid_body]]\nname='B'\nmarkers=[3,4,5]\n",
        );
        assert_eq!(
            e,
            "marker 3 is in both rigid body \"A\" and rigid body \"B\""
        );
        let e = err(
            "name='x'\nlabels=['a','b','c']\n[[rigid_body]]\nname='A'\nmarkers=['a','b','d']\n",
        );
        assert_eq!(e, "rigid body \"A\": no marker is labelled \"d\"");
        let e = err(
            "name='x'\nmarkers=5\n[[rigid_body]]\nname='A'\nmarkers=[1,2,3]\n[[non_rigid]]\nmarker=4\nneighbours=[3,5]\nbodies=['B']\n",
        );
        assert_eq!(e, "non-rigid marker 4: no rigid body is named \"B\"");
        let e = err(
            "name='x'\nmarkers=5\n[[rigid_body]]\nname='A'\nmarkers=[1,2,3]\n[[non_rigid]]\nmarker=3\nneighbours=[4,5]\nbodies=['A']\n",
        );
        assert_eq!(
            e,
            "marker 3 is in both rigid body \"A\" and non-rigid marker 3"
        );
        let e = err("name='x'\nmarkers=5\n[params.distance]\noutlier_factor=-1\n");
        assert!(
            e.starts_with("params.distance.outlier_factor: must be a positive"),
            "{e}"
        );
        // Every entry that may be 0 but not less names itself and the value.
        for (section, key) in [
            ("rigid", "min_spread_mm"),
            ("rigid", "lowpass_hz"),
            ("distance", "floor_mm"),
            ("posture", "exclude_window_s"),
            ("posture", "smooth_hz"),
            ("spike", "floor_mm"),
            ("clamp", "margin_mm"),
            ("local", "min_thickness_mm"),
            ("expected", "jumps_per_minute"),
            ("expected", "replace_ratio"),
            ("expected", "rerun_max_s"),
            ("expected", "rerun_cover_s"),
        ] {
            let e = err(&format!(
                "name='x'\nmarkers=5\n[params.{section}]\n{key}=-0.5\n"
            ));
            assert!(
                e.starts_with(&format!("params.{section}.{key}: must be >= 0"))
                    && e.ends_with("got -0.5"),
                "{e}"
            );
            assert!(
                MarkerModel::from_toml(&format!(
                    "name='x'\nmarkers=5\n[params.{section}]\n{key}=0.0\n"
                ))
                .is_ok()
            );
        }
        let e = err("name='x'\nmarkers=5\n[params.expected]\nmax_reruns=11\n");
        assert_eq!(e, "params.expected.max_reruns: must be 1 to 10");
        // A model that asks for more reruns than `max_reruns` (as models written before it
        // existed may) stays valid: it gets what it asks for.
        assert!(
            MarkerModel::from_toml("name='x'\nmarkers=5\n[params.expected]\nreruns=6\n").is_ok()
        );
        let e = err("name='x'\nmarkers=5\n[params.rigid]\nbogus=1\n");
        assert!(e.contains("bogus"), "{e}");
        assert_eq!(err("name='x'\n"), ModelError::NoMarkers.to_string());
    }

    #[test]
    fn ranges_and_labels_resolve() {
        let m = MarkerModel::from_toml(
            "name='x'\nlabels=['a','b','c','d']\n[[rigid_body]]\nname='A'\nmarkers=['2-3', 'a']\n",
        )
        .unwrap();
        let got: Vec<usize> = m.rigid_bodies[0].markers.iter().map(|m| m.0).collect();
        assert_eq!(got, [1, 2, 0]);
    }
}
