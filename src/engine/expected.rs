//! The expected error of every fill, estimated on the recording itself.
//!
//! A fill's error cannot be measured where it is made (the truth is missing there), but the
//! same plan can be run where the truth is known. The recording's own occlusion pattern
//! (every marker's missing frames, simultaneous occlusions kept together) is laid over it
//! once more, shifted in time, so that measured samples are hidden as the real gaps hid
//! others, and LED jumps are added. The plan runs on that copy as it ran on the recording
//! (the stages' own estimators, nothing else), and every fill or replacement of a hidden or
//! jumped sample is scored against the measurement. The errors are pooled by marker, fill
//! method and gap length class (for a rigid body's marker also by how many of its body's
//! other markers were seen in the frame: `Cell`); a fill of the real run takes the median
//! of the narrowest pool with enough evidence: the marker's own, then its rigid body's (or
//! the non-rigid markers'), then every marker's with that method, first with the same count
//! seen, then with any; then every fill of that gap length. Which of the stage's fill and
//! the PCA candidate is kept is decided on the pools without the count (keyed by it, the
//! choice followed thin pools: MAE on the demo 2.45 -> 2.90 mm).
//!
//! Two decisions follow from it (issue 16). A replacement of a measured sample is kept only
//! if it moved the sample farther than `replace_ratio` times its expected error; otherwise
//! the measurement cannot be told wrong and comes back. With `max_mm`, a fill expected to
//! err more stays missing and a replacement reverts to the measurement.
//!
//! No leakage: a rerun hides only samples that were measured and kept by the real run, and
//! scores against those measurements; the real gaps have no truth to leak. The trial copy
//! has both the real gaps and the shifted ones, so its gaps are somewhat more crowded than
//! the real ones: the estimate leans to the pessimistic side (docs/validation.md measures
//! how far).

use super::gpca::{Candidates, GpcaOptions, candidates_for, offered_gaps};
use super::run::{RunReport, run};
use super::stage::{BlockAt, Control, Section, Share, Stage, StageError, Table, check};
use super::validate::pipeline::{OcclusionMask, add_jumps, hide};
use crate::model::stats::quantile_sorted;
use crate::model::{
    ExpectedParams, FillMethod, MarkerIndex, MarkerModel, Provenance, ProvenanceKind, Recording,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::HashMap;
use std::time::Instant;

/// Upper ends of the gap length classes, s; the last class is open.
pub const CLASS_LIMITS_S: [f64; 4] = [0.1, 0.5, 2.0, 8.0];
/// The classes' names, for reports.
pub const CLASS_NAMES: [&str; 5] = ["< 0.1 s", "0.1-0.5 s", "0.5-2 s", "2-8 s", ">= 8 s"];

/// The class of a gap of `frames` frames at `rate_hz`.
pub fn class_of(frames: usize, rate_hz: f64) -> usize {
    let s = frames as f64 / rate_hz;
    CLASS_LIMITS_S
        .iter()
        .position(|&l| s < l)
        .unwrap_or(CLASS_LIMITS_S.len())
}

/// A pool qualifies with errors from at least this many gaps ...
const MIN_RUNS: usize = 3;
/// ... and this many samples.
const MIN_SAMPLES: usize = 10;
/// Range of displacements of the added jumps, mm (those of the pipeline scenario).
const JUMP_MM: (f64, f64) = (20.0, 400.0);

/// Where a fill's expected error came from: how narrow the pool was.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    /// The marker's own fills by the method, gap length class alike.
    Marker,
    /// Its rigid body's markers (or the non-rigid markers).
    Group,
    /// Every marker's fills by the method.
    Method,
    /// Every fill of that gap length class.
    Class,
    /// No pool had enough evidence: the narrowest with any fill by the method, else the
    /// method's fills of the longest shorter class (which may underestimate).
    Weak,
    /// No rerun had the method (the learned fill of a marker dead all along): the stage's own
    /// estimate (the network's error on its validation blocks).
    Stage,
}

/// A gap length class, and for a rigid body's marker how many of the body's other markers
/// were measured in the frame (up to [`SEEN_MAX`]; None: any, or not on a rigid body). What
/// the others show decides how well a body's marker can be put back: on CMU 135_02 the pose
/// bridge of gaps under 0.1 s erred 46 / 5.7 / 2.6 mm (median) with none / one / two of the
/// three-marker bodies' others seen, and a pool over all of them overestimated a wrist's
/// bridges with one seen 3-16x.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Cell {
    class: usize,
    seen: Option<u8>,
}

impl Cell {
    fn any(class: usize) -> Self {
        Cell { class, seen: None }
    }
}

/// The most of a body's other markers counted as seen: with three a body is fitted.
const SEEN_MAX: u8 = 3;

/// How many of the other markers of `m`'s rigid body are measured at frame `f` of `rec`
/// (None where `m` is on no rigid body).
fn seen_of(rec: &Recording, model: &MarkerModel, m: MarkerIndex, f: usize) -> Option<u8> {
    seen_count(model, m, |j| {
        j.0 < rec.markers() && rec.provenance(f, j).is_measured()
    })
}

/// [`seen_of`] with `measured` telling which markers are measured in the frame.
fn seen_count(
    model: &MarkerModel,
    m: MarkerIndex,
    measured: impl Fn(MarkerIndex) -> bool,
) -> Option<u8> {
    let b = model.body_of(m)?;
    let n = model.rigid_bodies[b]
        .markers
        .iter()
        .filter(|&&j| j != m && measured(j))
        .count();
    Some((n as u8).min(SEEN_MAX))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Key {
    Marker(usize, FillMethod, Cell),
    Group(usize, FillMethod, Cell),
    Method(FillMethod, Cell),
    Class(usize),
}

/// The keys a value of marker `m` by `method` in `cell` counts for, narrowest first: with
/// the seen count, then without (with `with_class`, the class alone last).
fn keys_of(
    model: &MarkerModel,
    m: usize,
    method: FillMethod,
    cell: Cell,
    with_class: bool,
) -> Vec<Key> {
    let group = model.body_of(MarkerIndex(m)).unwrap_or(NON_RIGID);
    let any = Cell::any(cell.class);
    let cells = if cell.seen.is_some() {
        vec![cell, any]
    } else {
        vec![any]
    };
    let mut keys: Vec<Key> = cells
        .into_iter()
        .flat_map(|c| {
            [
                Key::Marker(m, method, c),
                Key::Group(group, method, c),
                Key::Method(method, c),
            ]
        })
        .collect();
    if with_class {
        keys.push(Key::Class(cell.class));
    }
    keys
}

#[derive(Default)]
struct Pool {
    errors_mm: Vec<f32>,
    /// Distinct occlusions that gave errors (rerun, first frame): a whole body hidden at
    /// once is one piece of evidence, not one per marker.
    events: std::collections::HashSet<(usize, usize)>,
}

fn median_of(v: &mut [f32]) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

/// Pools of trial errors and what each qualifying pool predicts.
#[derive(Default)]
struct Pools {
    pools: HashMap<Key, Pool>,
    /// The PCA candidate's error minus the stage's, on the samples both filled, keyed by the
    /// stage's method: the paired comparison that decides between them.
    pairs: Pools2,
    /// Error over a measure of the gap's own difficulty, what scales it to an expected
    /// error: for the PCA candidate its gap's held-out error ([`Candidates::held_out_mm`]),
    /// for a spline how far a spline misses the marker's partners there
    /// ([`spline_proxy_mm`]).
    ratios: Pools2,
    /// Reruns scored so far.
    reruns: usize,
}

const NON_RIGID: usize = usize::MAX;

/// Pools without the class-only level (for the paired differences).
#[derive(Default)]
struct Pools2(HashMap<Key, Pool>);

impl Pools {
    fn add_run(
        &mut self,
        event: (usize, usize),
        m: usize,
        method: FillMethod,
        cell: Cell,
        e: &[f32],
    ) {
        add_to(&mut self.pools, event, m, method, cell, e);
    }

    /// Every pool a value counts for ([`keys_of`]), from the marker pools the reruns added
    /// it to: each broader pool is the union of its markers'. Made once the reruns are done;
    /// while they run a value is held once, not once per pool (an hour's reruns scored tens
    /// of millions of samples into seven pools each).
    fn expand(&mut self, model: &MarkerModel) {
        self.pools = expanded(std::mem::take(&mut self.pools), model, true);
        self.pairs.0 = expanded(std::mem::take(&mut self.pairs.0), model, false);
        self.ratios.0 = expanded(std::mem::take(&mut self.ratios.0), model, false);
    }

    /// What each pool of paired differences says (median, qualifies).
    fn pair_medians(&mut self) -> HashMap<Key, (f32, bool)> {
        medians_of(&mut self.pairs.0)
    }

    /// What each pool of the candidate's error ratios says (median, qualifies).
    fn ratio_medians(&mut self) -> HashMap<Key, (f32, bool)> {
        medians_of(&mut self.ratios.0)
    }

    /// What each pool predicts (the median of its errors, as the calibration judges the
    /// fills: the median over an occlusion's medians measured worse on the real files),
    /// and whether it qualifies.
    fn medians(&mut self) -> HashMap<Key, (f32, bool)> {
        medians_of(&mut self.pools)
    }
}

/// Adds the errors `e` of one occlusion (`event`) of marker `m` by `method` in `cell` to its
/// marker pool (see [`Pools::expand`]).
fn add_to(
    pools: &mut HashMap<Key, Pool>,
    event: (usize, usize),
    m: usize,
    method: FillMethod,
    cell: Cell,
    e: &[f32],
) {
    if e.is_empty() {
        return;
    }
    let p = pools.entry(Key::Marker(m, method, cell)).or_default();
    p.errors_mm.extend_from_slice(e);
    p.events.insert(event);
}

/// The pools of [`keys_of`] from the marker pools `fine` (with `with_class`, the class-only
/// pools too): the same values and events as adding each value to every key of its own.
fn expanded(fine: HashMap<Key, Pool>, model: &MarkerModel, with_class: bool) -> HashMap<Key, Pool> {
    let mut out: HashMap<Key, Pool> = HashMap::new();
    for (k, p) in fine {
        let Key::Marker(m, method, cell) = k else {
            continue;
        };
        for key in keys_of(model, m, method, cell, with_class) {
            let q = out.entry(key).or_default();
            q.errors_mm.extend_from_slice(&p.errors_mm);
            q.events.extend(p.events.iter().copied());
        }
    }
    out
}

fn medians_of(pools: &mut HashMap<Key, Pool>) -> HashMap<Key, (f32, bool)> {
    pools
        .iter_mut()
        .filter(|(_, p)| !p.errors_mm.is_empty())
        .map(|(k, p)| {
            let ok = p.events.len() >= MIN_RUNS && p.errors_mm.len() >= MIN_SAMPLES;
            (*k, (median_of(&mut p.errors_mm), ok))
        })
        .collect()
}

/// Where a stage's fill replaces measured samples, the PCA candidate takes its place only if
/// the paired differences say it errs this much less, mm. Pools of jumps alone are too thin
/// to decide by (HDM05 mm: no rerun jump of the left hand was bridged), and the pools over
/// all gaps call it a tie there (median -0.01 mm for the pose bridge): with the margin,
/// jumps repaired within 10 mm on CMU 135_02 / HDM05 bd / mm 91.3 / 96.3 / 94.5 -> 91.6 /
/// 96.5 / 96.6 %, the fills of gaps unchanged (1.0 mm gave the same); the same margin on
/// every gap made them worse (MAE 4.58 / 1.01 / 1.63 -> 4.92 / 1.04 / 1.75 mm).
const REPLACED_MARGIN_MM: f32 = 0.5;

/// Whether the PCA candidate beats the stage's method `x` on marker `m`'s gaps of `class`
/// by more than `margin_mm`: the paired differences of the narrowest pool with enough
/// evidence, else of the narrowest with any.
fn candidate_wins(
    pairs: &HashMap<Key, (f32, bool)>,
    model: &MarkerModel,
    m: usize,
    x: FillMethod,
    cell: Cell,
    margin_mm: f32,
) -> bool {
    let keys = keys_of(model, m, x, cell, false);
    keys.iter()
        .find_map(|k| pairs.get(k).filter(|(_, ok)| *ok))
        .or_else(|| keys.iter().find_map(|k| pairs.get(k)))
        .is_some_and(|(d, _)| *d < -margin_mm)
}

/// Whether the reruns compared the PCA candidate with the stage's method `x` on marker `m`'s
/// gaps of `class` at all (any pool of [`candidate_wins`]).
fn compared(
    pairs: &HashMap<Key, (f32, bool)>,
    model: &MarkerModel,
    m: usize,
    x: FillMethod,
    cell: Cell,
) -> bool {
    keys_of(model, m, x, cell, false)
        .iter()
        .any(|k| pairs.contains_key(k))
}

fn lookup(
    medians: &HashMap<Key, (f32, bool)>,
    model: &MarkerModel,
    m: usize,
    method: FillMethod,
    cell: Cell,
) -> Option<(f32, Level)> {
    let keys: Vec<(Key, Level)> = keys_of(model, m, method, cell, true)
        .into_iter()
        .map(|k| {
            let level = match k {
                Key::Marker(..) => Level::Marker,
                Key::Group(..) => Level::Group,
                Key::Method(..) => Level::Method,
                Key::Class(_) => Level::Class,
            };
            (k, level)
        })
        .collect();
    let narrow = keys.len() - 1;
    keys.iter()
        .find_map(|(k, l)| medians.get(k).filter(|(_, ok)| *ok).map(|&(e, _)| (e, *l)))
        .or_else(|| {
            keys[..narrow]
                .iter()
                .find_map(|(k, _)| medians.get(k).map(|&(e, _)| (e, Level::Weak)))
        })
        .or_else(|| {
            (0..cell.class).rev().find_map(|c| {
                medians
                    .get(&Key::Method(method, Cell::any(c)))
                    .map(|&(e, _)| (e, Level::Weak))
            })
        })
}

/// Values kept per method and seen count.
type BySeen = Vec<((FillMethod, Option<u8>), Vec<f32>)>;

/// Adds `x` to the values kept for `method`.
fn push_keyed<K: PartialEq>(by: &mut Vec<(K, Vec<f32>)>, method: K, x: f32) {
    match by.iter_mut().find(|(k, _)| *k == method) {
        Some((_, v)) => v.push(x),
        None => by.push((method, vec![x])),
    }
}

/// The method a sample's value came from, if a stage filled or replaced it.
fn method_of(p: Provenance) -> Option<FillMethod> {
    match p.kind() {
        ProvenanceKind::Filled(m) | ProvenanceKind::Replaced(m) => Some(m),
        _ => None,
    }
}

/// Below this a gap's spline difficulty counts as this, mm: partners that stand still say
/// little about a marker's own sub-millimetre motion.
const SPLINE_PROXY_FLOOR_MM: f32 = 0.5;

/// Below this a stage's own test error counts as this, mm (measurement noise).
const SELF_TEST_FLOOR_MM: f32 = 0.2;

/// Stages that test their method on the recording itself and give each fill that test's
/// error (the local stage and the within stage's pose bridge on the measured stretches
/// beside a gap, the body stage on stretches where the body was seen): a measure of the
/// gap's difficulty, scaled by the reruns' ratio of actual to tested error like the
/// spline's proxy.
const SELF_TESTED: [FillMethod; 3] = [
    FillMethod::LocalFit,
    FillMethod::Body,
    FillMethod::PoseInterpolation,
];

/// How hard a spline finds `frames` of marker `m`: the mean distance by which a spline
/// across the same frames misses the markers it moves with (`spike::partners`: its rigid
/// body's others, a non-rigid marker's neighbours and bodies), where `rec` kept them
/// measured throughout, mm (at least [`SPLINE_PROXY_FLOOR_MM`]; None with no such partner).
/// A spline's error is the motion it cannot see, and the partners' motion over the gap is
/// seen: an elbow hidden for a quarter of a second in a punch errs 150 mm by spline, and its
/// wrist, bridged the same way, tells so, where the pool of the marker's spline fills of that
/// gap length (mostly slow ones) says 3 mm.
fn spline_proxy_mm(
    rec: &Recording,
    model: &MarkerModel,
    m: MarkerIndex,
    frames: std::ops::Range<usize>,
) -> Option<f32> {
    use super::interp::{TemporalOptions, bridge_gap, context_frames};
    let opts = TemporalOptions::default();
    let gap = frames.len();
    let rate = rec.rate_hz();
    let ctx = context_frames(gap, rate, &opts);
    let lo = frames.start.checked_sub(ctx)?;
    let hi = (frames.end + ctx).min(rec.frames());
    if frames.end >= hi {
        return None;
    }
    let mut misses = Vec::new();
    for j in super::stages::spike::partners(model, m) {
        let at = |f: usize| {
            rec.provenance(f, j)
                .is_measured()
                .then(|| rec.position_mm(f, j))
                .flatten()
                .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
        };
        let truth: Option<Vec<[f64; 3]>> = frames.clone().map(at).collect();
        let Some(truth) = truth else {
            continue;
        };
        let series: Vec<Option<[f64; 3]>> = (lo..hi)
            .map(|f| if frames.contains(&f) { None } else { at(f) })
            .collect();
        let (a, b) = (frames.start - lo, frames.end - lo);
        let Some(bridged) = bridge_gap(&series, a, b, rate, &opts) else {
            continue;
        };
        let miss: f64 = bridged
            .iter()
            .zip(&truth)
            .map(|(p, t)| {
                ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) + (p[2] - t[2]).powi(2)).sqrt()
            })
            .sum::<f64>()
            / gap.max(1) as f64;
        misses.push(miss);
    }
    (!misses.is_empty()).then(|| {
        ((misses.iter().sum::<f64>() / misses.len() as f64) as f32).max(SPLINE_PROXY_FLOOR_MM)
    })
}

/// Runs of samples of marker `m` that are not measured in `rec`: (first frame, length).
pub(crate) fn gaps(rec: &Recording, m: MarkerIndex) -> Vec<(usize, usize)> {
    let measured: Vec<Option<()>> = (0..rec.frames())
        .map(|f| rec.provenance(f, m).is_measured().then_some(()))
        .collect();
    super::interp::missing_runs(&measured)
        .into_iter()
        .map(|(a, b)| (a, b - a))
        .collect()
}

fn distance_mm(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// What the estimate said and did on one marker of a block.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct MarkerExpected {
    /// 1-based.
    pub marker: usize,
    pub label: String,
    /// Samples this run filled or replaced (after the decisions below).
    pub estimated: usize,
    pub median_mm: Option<f32>,
    pub p90_mm: Option<f32>,
    /// Fills and replacements no pool qualified for (left without an expected error).
    pub no_estimate: usize,
    /// Replacements that moved a sample less than their expected error: reverted.
    pub reverted: usize,
    /// Fills over `max_mm`, left missing (replacements over it are counted as reverted).
    pub over_limit: usize,
    /// Samples filled by the PCA over all markers instead of a stage (or of nothing).
    pub chosen_pca: usize,
}

/// A pool of trial errors, for the report: one per method and gap length class.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct PoolRow {
    pub method: FillMethod,
    pub class: &'static str,
    pub gaps: usize,
    pub samples: usize,
    pub median_mm: f32,
    pub p90_mm: f32,
}

/// The estimate on one block.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct BlockExpected {
    /// The reruns that scored the block ([`reruns_for`]).
    pub reruns: usize,
    /// Samples measured and kept that the reruns hid or jumped.
    pub trial_samples: usize,
    /// Where the block was longer than `rerun_max_s`: how long the excerpt each rerun ran
    /// on was, s (None: the reruns ran on the whole block).
    pub rerun_excerpt_s: Option<f64>,
    pub pools: Vec<PoolRow>,
    pub per_marker: Vec<MarkerExpected>,
    /// How many fills took their estimate from each level of pool.
    pub by_level: Vec<(Level, usize)>,
    pub estimated: usize,
    pub no_estimate: usize,
    pub reverted: usize,
    pub over_limit: usize,
    pub chosen_pca: usize,
}

/// The wall time of the expected-error pass's parts, s.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct ExpectedParts {
    /// Making the reruns' observations (the pattern hidden, jumps added).
    pub observe: f64,
    /// The reruns of the plan.
    pub reruns: f64,
    /// The PCA candidates of the reruns' hidden samples.
    pub rerun_candidates: f64,
    /// Scoring the reruns.
    pub scoring: f64,
    /// The PCA candidates of the real run's gaps where they could be taken.
    pub candidates: f64,
    /// Pooling the reruns' errors, choosing the gaps the candidate could take, estimating
    /// each fill's error and taking the decisions.
    pub assign: f64,
}

/// The estimate on every block of a study, `[s][b]`.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct ExpectedReport {
    pub reruns: usize,
    pub max_mm: Option<f64>,
    pub replace_ratio: f64,
    pub seconds: f64,
    /// Where the pass's time went, s.
    pub parts_s: ExpectedParts,
    /// The process's peak resident memory during the pass (its reruns of the plan and the
    /// PCA candidates), bytes; None where the platform does not tell ([`crate::sys`]).
    pub peak_rss_bytes: Option<u64>,
    pub blocks: Vec<Vec<BlockExpected>>,
}

impl ExpectedReport {
    pub fn at(&self, at: BlockAt) -> Option<&BlockExpected> {
        self.blocks.get(at.subject)?.get(at.block)
    }

    /// What it says about block `at`, as tables and lines.
    pub fn sections(&self, at: BlockAt) -> Vec<Section> {
        let Some(b) = self.at(at) else {
            return Vec::new();
        };
        let mut out = vec![Section::Line(format!(
            "expected error: {} fills and replacements estimated from {} hidden or jumped samples ({} rerun{}{}); {} of them by the PCA over all markers, which the reruns found better there; {} without an estimate; {} replacements reverted (moved less than {} x their expected error){}",
            b.estimated,
            b.trial_samples,
            b.reruns,
            if b.reruns == 1 { "" } else { "s" },
            match b.rerun_excerpt_s {
                Some(x) => format!(", each on an excerpt of {x:.0} s"),
                None => String::new(),
            },
            b.chosen_pca,
            b.no_estimate,
            b.reverted,
            self.replace_ratio,
            match self.max_mm {
                Some(x) => format!("; {} fills over {x} mm left missing", b.over_limit),
                None => String::new(),
            }
        ))];
        let from_stage: usize = b
            .by_level
            .iter()
            .filter(|(l, _)| *l == Level::Stage)
            .map(|(_, n)| n)
            .sum();
        if from_stage > 0 {
            out.push(Section::Line(format!(
                "{from_stage} learned fills take the learned stage's own estimate (its network's median error on held-out frames of the side it learned from; a mirrored fill errs more, 1.1-3x on the real files in docs/validation.md)"
            )));
        }
        let mut t = Table::new(&[
            "marker",
            "estimated",
            "median mm",
            "p90 mm",
            "no estimate",
            "reverted",
            "over limit",
            "pca over all",
        ]);
        let mm = |x: Option<f32>| x.map_or("-".into(), |v| format!("{v:.1}"));
        for m in b
            .per_marker
            .iter()
            .filter(|m| m.estimated + m.reverted + m.over_limit > 0)
        {
            t.row(
                vec![
                    format!("{} {}", m.marker, m.label),
                    m.estimated.to_string(),
                    mm(m.median_mm),
                    mm(m.p90_mm),
                    m.no_estimate.to_string(),
                    m.reverted.to_string(),
                    m.over_limit.to_string(),
                    m.chosen_pca.to_string(),
                ],
                None,
            );
        }
        if !t.rows.is_empty() {
            out.push(Section::Table(t));
        }
        out
    }
}

/// Runs `plan` over `study` as [`run`] does, then, if the model's `params.expected` asks for
/// it, estimates the expected error of every sample the plan filled or replaced (stored in
/// the recordings, [`Recording::expected_error_mm`]) and takes the decisions above. This is
/// what `correct`, `batch`, the app and the pipeline scenario run.
pub fn run_estimated(
    study: &mut [Vec<Recording>],
    model: &MarkerModel,
    plan: &[&'static Stage],
    control: &dyn Control,
) -> Result<RunReport, StageError> {
    if !estimates(model, plan) {
        return run(study, model, plan, control);
    }
    let input: Vec<Vec<Recording>> = study.to_vec();
    let input: Vec<Vec<&Recording>> = input.iter().map(|s| s.iter().collect()).collect();
    run_estimated_from(&input, study, model, plan, control)
}

/// Whether [`run_estimated`] estimates anything (else it is [`run`]).
fn estimates(model: &MarkerModel, plan: &[&'static Stage]) -> bool {
    model.params.expected.enabled && !plan.is_empty()
}

/// [`run_estimated`] where the caller holds the recordings as they were before the plan
/// (`input`, equal to `study` on entry): no copy of them is made here.
pub fn run_estimated_from(
    input: &[Vec<&Recording>],
    study: &mut [Vec<Recording>],
    model: &MarkerModel,
    plan: &[&'static Stage],
    control: &dyn Control,
) -> Result<RunReport, StageError> {
    if !estimates(model, plan) {
        return run(study, model, plan, control);
    }
    let params = &model.params.expected;
    let share = 1.0 / (1.0 + study_reruns(input, params) as f64);
    let mut report = run(
        study,
        model,
        plan,
        &Share {
            outer: control,
            prefix: "",
            lo: 0.0,
            width: share,
        },
    )?;
    let expected = estimate(
        input,
        study,
        model,
        plan,
        params,
        &Share {
            outer: control,
            prefix: "expected error",
            lo: share,
            width: 1.0 - share,
        },
    )?;
    report.expected = Some(expected);
    control.progress(1.0, "done");
    Ok(report)
}

/// The PCA candidate is offered for gaps from this long, s. From 0.1 s (the shortest class's
/// limit) to 0.04 s: pipeline MAE CMU 135_02 / HDM05 bd / mm / demo 4.63 / 1.07 / 2.04 / 2.30 ->
/// 4.57 / 1.01 / 1.92 / 2.29 mm, calibration 71 / 88 / 89 / 92 -> 77 / 89 / 88 / 92 %, `correct`
/// on the 60 s demo 10 % slower; 0.02 s was no better than 0.04.
const CANDIDATE_MIN_GAP_S: f64 = 0.04;

/// Estimates the expected errors of what the plan did to `input` (giving `corrected`), and
/// takes the decisions, on `corrected` in place.
pub fn estimate(
    input: &[Vec<&Recording>],
    corrected: &mut [Vec<Recording>],
    model: &MarkerModel,
    plan: &[&'static Stage],
    params: &ExpectedParams,
    control: &dyn Control,
) -> Result<ExpectedReport, StageError> {
    let t0 = Instant::now();
    let memory = crate::sys::PeakSampler::start();
    let mut parts = ExpectedParts::default();
    let lap = |since: &mut Instant| {
        let now = Instant::now();
        let s = (now - *since).as_secs_f64();
        *since = now;
        s
    };
    let mut pools: Vec<Vec<Pools>> = input
        .iter()
        .map(|s| s.iter().map(|_| Pools::default()).collect())
        .collect();
    let mut trial_samples: Vec<Vec<usize>> = input.iter().map(|s| vec![0; s.len()]).collect();
    let mut excerpt_s: Vec<Vec<Option<f64>>> = input.iter().map(|s| vec![None; s.len()]).collect();
    // The candidate belongs to the plan's PCA stage: `--stages within` fills nothing else.
    let offers_pca = plan
        .iter()
        .any(|st| st.writes.contains(&FillMethod::GlobalPca));
    let bodies = super::gpca::bodies_of(model);
    let gpca = (params.pca_candidate && offers_pca).then_some(GpcaOptions {
        window_s: params.pca_window_s,
        min_gap_s: CANDIDATE_MIN_GAP_S,
        markers: model.marker_count,
        bodies: &bodies,
        local_frames: true,
    });
    // Held to the clamp stage's bounds where the plan clamps its fills: the candidate is
    // compared and written as the stage would leave it.
    let clamped = plan
        .iter()
        .any(|st| st.name == super::stages::clamp::STAGE.name)
        && model.params.clamp.enabled;
    // `scored`: where the candidate is looked at (None: everywhere, the real run; a rerun
    // scores it only at the samples it hid or jumped, so the other gaps are not computed).
    // `out`: the plan's run, whose measured samples alone the candidate sees (it is offered
    // for what the plan replaced or removed too, and is not fitted to a measurement the plan
    // took for an LED jump).
    // `cap`: at most this many gaps per marker and length class ([`thinned`]; 0: all).
    let candidates_of = |out: &mut Recording,
                         wanted: &(dyn Fn(usize, (usize, usize)) -> bool + Sync),
                         cap: usize| {
        gpca.as_ref().map_or_else(Candidates::default, |o| {
            let mut c = out.with_measured_only(|hidden| {
                let gaps = thinned(offered_gaps(hidden, o, wanted), hidden.rate_hz(), cap);
                candidates_for(hidden, o, &gaps)
            });
            if clamped {
                clamp_candidates(&mut c, out, model);
            }
            c
        })
    };
    let content_keys: Vec<Vec<u64>> = input
        .iter()
        .map(|blocks| {
            blocks
                .iter()
                .map(|rec| {
                    let h = rec.content_hash();
                    u64::from_le_bytes([h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7]])
                })
                .collect()
        })
        .collect();
    // Per block how many reruns score it (by its own length, so that a block gets the same
    // result alone as among others); the plan reruns as often as the block that needs most.
    let counts: Vec<Vec<usize>> = input
        .iter()
        .map(|s| s.iter().map(|rec| reruns_for(rec, params)).collect())
        .collect();
    let reruns = study_reruns(input, params);
    for r in 0..reruns {
        check(control)?;
        let mut t = Instant::now();
        let mut jumped: Vec<Vec<Vec<bool>>> = Vec::new();
        let mut trial: Vec<Vec<Recording>> = Vec::new();
        // Per block, the frames the rerun covers (all, or an excerpt of a long recording).
        let mut spans: Vec<Vec<std::ops::Range<usize>>> = Vec::new();
        for (s, blocks) in input.iter().enumerate() {
            let (mut js, mut ts, mut ss) = (Vec::new(), Vec::new(), Vec::new());
            for (b, rec) in blocks.iter().enumerate() {
                // Seeded by the block's own data, not by where it is in this run: a block
                // corrected alone (a batch rerun of what a kill left) gets the bytes it gets
                // among the others.
                let mut rng = ChaCha8Rng::seed_from_u64(
                    params
                        .seed
                        .wrapping_mul(1_000_003)
                        .wrapping_add((r * 7919) as u64)
                        .wrapping_add(content_keys[s][b]),
                );
                let frames = rec.frames();
                // A shift between a quarter and three quarters of the recording, so that the
                // pattern falls on other frames than its own.
                let start = frames / 4 + rng.random_range(0..(frames / 2).max(1));
                let span = rerun_span(frames, rec.rate_hz(), params.rerun_max_s, &mut rng);
                let mut obs = if span.len() == frames {
                    Recording::clone(rec)
                } else {
                    rec.slice_frames(span.clone())
                };
                // The frames of the excerpt get the pattern of the same frames shifted.
                hide(
                    &mut obs,
                    &OcclusionMask::of(rec, "own pattern"),
                    (start + span.start) % frames.max(1),
                );
                let n = (params.jumps_per_minute * obs.duration_s() / 60.0).round() as usize;
                js.push(add_jumps(&mut obs, n, JUMP_MM, &mut rng));
                ts.push(obs);
                if span.len() < frames {
                    excerpt_s[s][b] = Some(span.len() as f64 / rec.rate_hz());
                }
                ss.push(span);
            }
            jumped.push(js);
            trial.push(ts);
            spans.push(ss);
        }
        // What the rerun saw: only which samples were there is needed later (the values it
        // kept measured are in the trial copy, unchanged).
        let observed: Vec<Vec<Vec<bool>>> = trial
            .iter()
            .map(|blocks| blocks.iter().map(valid_mask).collect())
            .collect();
        let part = Share {
            outer: control,
            prefix: "",
            lo: r as f64 / reruns as f64,
            width: 1.0 / reruns as f64,
        };
        parts.observe += lap(&mut t);
        run(&mut trial, model, plan, &part)?;
        parts.reruns += lap(&mut t);
        for (s, blocks) in input.iter().enumerate() {
            for (b, rec) in blocks.iter().enumerate() {
                check(control)?;
                if r >= counts[s][b] {
                    // (Hidden and run as the others, so that the blocks it shares stages
                    // with see it as in every rerun, but not scored.)
                    continue;
                }
                // The input and the real run over the frames the rerun covered.
                let span = spans[s][b].clone();
                let excerpts = (span.len() < rec.frames()).then(|| {
                    (
                        rec.slice_frames(span.clone()),
                        corrected[s][b].slice_frames(span),
                    )
                });
                let (rec, done) = match &excerpts {
                    Some((x, y)) => (x, y),
                    None => (*rec, &corrected[s][b]),
                };
                let scored = scored_samples(rec, done, &observed[s][b], &jumped[s][b]);
                // What the rerun kept measured is in its output, as it saw it.
                let markers = rec.markers();
                parts.scoring += lap(&mut t);
                let offered = candidates_of(
                    &mut trial[s][b],
                    &|m, (a, b)| (a..b).any(|f| scored[f * markers + m]),
                    params.rerun_candidate_gaps,
                );
                parts.rerun_candidates += lap(&mut t);
                trial_samples[s][b] += score_trial(
                    &mut pools[s][b],
                    model,
                    rec,
                    &scored,
                    &trial[s][b],
                    &offered,
                );
                parts.scoring += lap(&mut t);
            }
        }
    }
    let mut blocks = Vec::new();
    let mut t = Instant::now();
    for (s, subject) in input.iter().enumerate() {
        let mut out = Vec::new();
        for (b, rec) in subject.iter().enumerate() {
            pools[s][b].expand(model);
            // Only for the gaps where `assign` could take it (most of an LED suit's rigid
            // fills it does not beat, by the reruns' paired differences): the others' values
            // would never be read.
            let pairs = pools[s][b].pair_medians();
            let done = &corrected[s][b];
            let wanted: Vec<Vec<usize>> = (0..done.markers())
                .map(|m| {
                    gaps(done, MarkerIndex(m))
                        .into_iter()
                        .filter(|&(a, len)| {
                            could_take_candidate(&pairs, model, rec, done, m, (a, a + len))
                        })
                        .map(|(a, _)| a)
                        .collect()
                })
                .collect();
            // The measured samples the plan kept are the input's, unchanged.
            parts.assign += lap(&mut t);
            let offered = candidates_of(
                &mut corrected[s][b],
                &|m, (a, _)| wanted[m].binary_search(&a).is_ok(),
                0,
            );
            parts.candidates += lap(&mut t);
            let mut be = assign(
                &mut pools[s][b],
                model,
                rec,
                &mut corrected[s][b],
                params,
                &offered,
                &pairs,
            );
            be.trial_samples = trial_samples[s][b];
            be.reruns = counts[s][b];
            be.rerun_excerpt_s = excerpt_s[s][b];
            out.push(be);
            parts.assign += lap(&mut t);
        }
        blocks.push(out);
    }
    Ok(ExpectedReport {
        reruns,
        max_mm: params.max_mm,
        replace_ratio: params.replace_ratio,
        seconds: t0.elapsed().as_secs_f64(),
        parts_s: parts,
        peak_rss_bytes: memory.finish(),
        blocks,
    })
}

/// How many reruns score block `rec`: `params.reruns`, or more, up to `params.max_reruns`,
/// until together they cover `params.rerun_cover_s` of it (a rerun covers the whole block, or
/// an excerpt of `params.rerun_max_s` of a longer one).
pub fn reruns_for(rec: &Recording, params: &ExpectedParams) -> usize {
    let mut covered_s = rec.duration_s();
    if params.rerun_max_s > 0.0 {
        covered_s = covered_s.min(params.rerun_max_s);
    }
    let wanted = if params.rerun_cover_s > 0.0 && covered_s > 0.0 {
        // (Saturates for a block of no length.)
        (params.rerun_cover_s / covered_s).ceil() as usize
    } else {
        0
    };
    wanted.clamp(params.reruns, params.max_reruns.max(params.reruns))
}

/// How often the plan reruns over `input`: as often as its block that needs most
/// ([`reruns_for`]).
fn study_reruns(input: &[Vec<&Recording>], params: &ExpectedParams) -> usize {
    input
        .iter()
        .flatten()
        .map(|rec| reruns_for(rec, params))
        .max()
        .unwrap_or(params.reruns)
}

/// The frames a rerun of a recording of `frames` covers: all of them, or for one longer than
/// `max_s` (> 0) an excerpt of `max_s` at a place drawn from `rng` (which is then drawn from
/// once more; a shorter recording's draws are as they were before excerpts).
fn rerun_span(
    frames: usize,
    rate_hz: f64,
    max_s: f64,
    rng: &mut ChaCha8Rng,
) -> std::ops::Range<usize> {
    let len = (max_s * rate_hz).round() as usize;
    if max_s <= 0.0 || len == 0 || len >= frames {
        return 0..frames;
    }
    let start = rng.random_range(0..=frames - len);
    start..start + len
}

/// Per marker, at most `cap` of its `gaps` (frames a..b, in frame order) of each gap length
/// class ([`class_of`]), spread evenly over them, in frame order (`cap` 0: all of them).
fn thinned(gaps: Vec<Vec<(usize, usize)>>, rate_hz: f64, cap: usize) -> Vec<Vec<(usize, usize)>> {
    if cap == 0 {
        return gaps;
    }
    gaps.into_iter()
        .map(|gaps| {
            let mut by_class: Vec<Vec<(usize, usize)>> = vec![Vec::new(); CLASS_NAMES.len()];
            for g in gaps {
                by_class[class_of(g.1 - g.0, rate_hz)].push(g);
            }
            let mut out: Vec<(usize, usize)> = by_class
                .into_iter()
                .flat_map(|c| {
                    let n = c.len();
                    if n <= cap {
                        return c;
                    }
                    // The middle one of each of `cap` equal shares.
                    (0..cap).map(|i| c[(2 * i + 1) * n / (2 * cap)]).collect()
                })
                .collect();
            out.sort_unstable();
            out
        })
        .collect()
}

/// Moves each of `c`'s values onto the clamp stage's bounds for its marker, with the
/// partners measured in `out` (see `stages::clamp`).
fn clamp_candidates(c: &mut Candidates, out: &Recording, model: &MarkerModel) {
    use super::stages::clamp::{clamp_point, stable_bounds};
    let markers = out.markers();
    let n = model.marker_count.min(markers);
    let bounds = stable_bounds(out, n, &model.params.clamp);
    for (f, m, v) in c.values_mut() {
        if m >= n || !v[0].is_finite() {
            continue;
        }
        if let Some(y) = clamp_point(out, f, &bounds[m], *v) {
            *v = y;
        }
    }
}

/// Per sample (frame-major), whether `rec` has a value there.
fn valid_mask(rec: &Recording) -> Vec<bool> {
    let markers = rec.markers();
    (0..rec.frames() * markers)
        .map(|i| rec.is_valid(i / markers, MarkerIndex(i % markers)))
        .collect()
}

/// Per sample (frame-major), whether a rerun scores it: measured in the input and kept by the
/// real run (its truth), and hidden or jumped in the rerun's observation. The one rule
/// [`score_trial`] scores by.
fn scored_samples(
    input: &Recording,
    corrected: &Recording,
    observed: &[bool],
    jumped: &[bool],
) -> Vec<bool> {
    let markers = input.markers();
    (0..input.frames() * markers)
        .map(|i| {
            let (f, mi) = (i / markers, MarkerIndex(i % markers));
            let truth_kept =
                input.provenance(f, mi).is_measured() && corrected.provenance(f, mi).is_measured();
            truth_kept && (!observed[i] || jumped[i])
        })
        .collect()
}

/// Adds the errors of one rerun on one block to `pools` (the plan's fills, and the PCA
/// candidates `offered` for the observation, frame-major, empty for none); returns how many
/// samples it scored.
#[allow(clippy::too_many_arguments)]
fn score_trial(
    pools: &mut Pools,
    model: &MarkerModel,
    input: &Recording,
    scored: &[bool],
    trial: &Recording,
    offered: &Candidates,
) -> usize {
    let markers = input.markers();
    let rerun = pools.reruns;
    pools.reruns += 1;
    let mut n = 0;
    for m in 0..markers.min(model.marker_count) {
        let mi = MarkerIndex(m);
        for (a, len) in gaps(trial, mi) {
            let class = class_of(len, input.rate_hz());
            // Keyed by method and the seen count of the marker's body in the frame.
            let mut by_method: BySeen = Vec::new();
            let mut by_pair: BySeen = Vec::new();
            let mut ratios: Vec<f32> = Vec::new();
            let mut spline_ratios: Vec<f32> = Vec::new();
            let mut self_ratios: Vec<(FillMethod, Vec<f32>)> = Vec::new();
            // The gap's stretches filled by spline and how hard a spline finds each.
            let mut spline_proxy: Vec<Option<f32>> = vec![None; len];
            let mut f = a;
            while f < a + len {
                let mut g = f + 1;
                let spline = method_of(trial.provenance(f, mi)) == Some(FillMethod::Spline);
                while g < a + len
                    && (method_of(trial.provenance(g, mi)) == Some(FillMethod::Spline)) == spline
                {
                    g += 1;
                }
                if spline {
                    let x = spline_proxy_mm(trial, model, mi, f..g);
                    spline_proxy[f - a..g - a].fill(x);
                }
                f = g;
            }
            for f in a..a + len {
                if !scored[f * markers + m] {
                    continue;
                }
                let mut candidate = None;
                if let (Some((c, held)), Some(t)) = (offered.at(f, m), input.position_mm(f, mi)) {
                    let e = distance_mm(c, t);
                    candidate = Some(e);
                    if held > 0.0 {
                        ratios.push(e / held);
                    }
                    push_keyed(&mut by_method, (FillMethod::GlobalPca, None), e);
                }
                let (Some(method), Some(p), Some(t)) = (
                    method_of(trial.provenance(f, mi)),
                    trial.position_mm(f, mi),
                    input.position_mm(f, mi),
                ) else {
                    continue;
                };
                let e = distance_mm(p, t);
                if let Some(x) = spline_proxy[f - a] {
                    spline_ratios.push(e / x);
                }
                // A self-tested stage's own measure of the gap (the local fit's error on
                // measured stretches beside it, the body estimator's trial error).
                if SELF_TESTED.contains(&method)
                    && let Some(x) = trial.expected_error_mm(f, mi).filter(|x| *x > 0.0)
                {
                    push_keyed(&mut self_ratios, method, e / x.max(SELF_TEST_FLOOR_MM));
                }
                let seen = seen_of(trial, model, mi, f);
                push_keyed(&mut by_method, (method, seen), e);
                if let Some(g) = candidate {
                    push_keyed(&mut by_pair, (method, seen), g - e);
                }
            }
            add_to(
                &mut pools.ratios.0,
                (rerun, a),
                m,
                FillMethod::GlobalPca,
                Cell::any(class),
                &ratios,
            );
            add_to(
                &mut pools.ratios.0,
                (rerun, a),
                m,
                FillMethod::Spline,
                Cell::any(class),
                &spline_ratios,
            );
            for (method, r) in self_ratios {
                add_to(
                    &mut pools.ratios.0,
                    (rerun, a),
                    m,
                    method,
                    Cell::any(class),
                    &r,
                );
            }
            for ((method, seen), d) in by_pair {
                add_to(
                    &mut pools.pairs.0,
                    (rerun, a),
                    m,
                    method,
                    Cell { class, seen },
                    &d,
                );
            }
            for ((method, seen), e) in by_method {
                if method != FillMethod::GlobalPca {
                    n += e.len();
                }
                pools.add_run((rerun, a), m, method, Cell { class, seen }, &e);
            }
        }
    }
    n
}

/// Whether the PCA candidate may take a stretch the plan left with provenance `p`: the plan
/// filled or replaced it, or left it missing where the input had nothing either
/// (`input_empty`, over the stretch as the caller reads it).
fn open_to_candidate(p: Provenance, input_empty: impl FnOnce() -> bool) -> bool {
    matches!(
        p.kind(),
        ProvenanceKind::Filled(_) | ProvenanceKind::Replaced(_)
    ) || (!p.has_value() && input_empty())
}

/// Whether [`assign`] could give any of marker `m`'s gap `a..b` (a run of samples `corrected`
/// did not keep measured) the PCA candidate, decided without the candidate's values: false
/// only where it takes it nowhere whatever they are, so the candidate need not be computed
/// there. Looser than `assign` where that is simpler (the stretches split by provenance
/// alone, so a stretch left missing counts if any of it was a real gap; no margin).
fn could_take_candidate(
    pairs: &HashMap<Key, (f32, bool)>,
    model: &MarkerModel,
    input: &Recording,
    corrected: &Recording,
    m: usize,
    (a, b): (usize, usize),
) -> bool {
    if m >= model.marker_count {
        return false;
    }
    let mi = MarkerIndex(m);
    let class = class_of(b - a, corrected.rate_hz());
    let mut f = a;
    while f < b {
        let p = corrected.provenance(f, mi);
        let mut g = f + 1;
        while g < b && corrected.provenance(g, mi) == p {
            g += 1;
        }
        let gap_fill =
            open_to_candidate(p, || (f..g).any(|k| !input.provenance(k, mi).has_value()));
        // Decided gap by gap against the stage's own estimate (a spline, a self-tested
        // stage), or by the paired differences, or taken where the stage left nothing.
        let method = method_of(p);
        let per_gap = method.is_some_and(|x| x == FillMethod::Spline || SELF_TESTED.contains(&x));
        // (Where the reruns never compared the two, the stage's fill may have no estimate
        // at all, and then the candidate takes it: see `assign`.)
        if gap_fill
            && (per_gap
                || method.is_none_or(|x| {
                    candidate_wins(pairs, model, m, x, Cell::any(class), 0.0)
                        || !compared(pairs, model, m, x, Cell::any(class))
                }))
        {
            return true;
        }
        f = g;
    }
    false
}

/// Gives every sample the plan filled or replaced in `corrected` its expected error, and
/// takes the decisions (revert, leave missing).
fn assign(
    pools: &mut Pools,
    model: &MarkerModel,
    input: &Recording,
    corrected: &mut Recording,
    params: &ExpectedParams,
    offered: &Candidates,
    pairs: &HashMap<Key, (f32, bool)>,
) -> BlockExpected {
    let medians = pools.medians();
    let ratios = pools.ratio_medians();
    let mut report = BlockExpected::default();
    let mut rows: Vec<PoolRow> = pools
        .pools
        .iter()
        .filter_map(|(k, p)| match *k {
            Key::Method(method, Cell { class, seen: None }) if !p.errors_mm.is_empty() => {
                let q = |x: f64| quantile_sorted(&p.errors_mm, x).unwrap_or(f32::NAN);
                Some(PoolRow {
                    method,
                    class: CLASS_NAMES[class],
                    gaps: p.events.len(),
                    samples: p.errors_mm.len(),
                    median_mm: q(0.5),
                    p90_mm: q(0.9),
                })
            }
            _ => None,
        })
        .collect();
    rows.sort_by_key(|r| {
        (
            r.method as u8,
            CLASS_NAMES.iter().position(|c| *c == r.class),
        )
    });
    report.pools = rows;
    let (frames, markers) = (corrected.frames(), corrected.markers());
    // The stage's own estimates (the learned stage's), where a stage gave any.
    let stage_given: Option<Vec<f32>> = corrected.expected_errors_mm().map(<[f32]>::to_vec);
    let stage_estimate = |m: MarkerIndex, frames: std::ops::Range<usize>| -> Option<(f32, Level)> {
        let given = stage_given.as_ref()?;
        let mut e: Vec<f32> = frames
            .map(|f| given[f * markers + m.0])
            .filter(|e| e.is_finite())
            .collect();
        (!e.is_empty()).then(|| (median_of(&mut e), Level::Stage))
    };
    let mut judge = Judge {
        input,
        params,
        errors_mm: match input.expected_errors_mm() {
            Some(e) => e.to_vec(),
            None => vec![f32::NAN; frames * markers],
        },
        levels: HashMap::new(),
    };
    // Which samples the plan kept measured, before any decision here changes them: the
    // seen counts a fill is estimated with are those its stage saw.
    let kept: Vec<bool> = corrected
        .provenance_all()
        .iter()
        .map(|p| p.is_measured())
        .collect();
    let seen_at = |f: usize, m: MarkerIndex| {
        seen_count(model, m, |j| j.0 < markers && kept[f * markers + j.0])
    };
    for m in 0..markers {
        let mi = MarkerIndex(m);
        let mut tally = Tally {
            row: MarkerExpected {
                marker: mi.one_based(),
                label: model.label(mi),
                ..Default::default()
            },
            kept_mm: Vec::new(),
        };
        for (a, len) in gaps(corrected, mi) {
            let class = class_of(len, corrected.rate_hz());
            // Consecutive samples by one method, each estimated and judged as a whole.
            let mut f = a;
            while f < a + len {
                let p = corrected.provenance(f, mi);
                let seen = seen_at(f, mi);
                let cell = Cell { class, seen };
                let mut g = f + 1;
                while g < a + len && corrected.provenance(g, mi) == p && seen_at(g, mi) == seen {
                    g += 1;
                }
                // The PCA candidate instead of the stage's fill (or of nothing), where the
                // reruns say it errs less.
                let gap_fill =
                    open_to_candidate(p, || (f..g).all(|k| !input.provenance(k, mi).has_value()));
                let offer_here = gap_fill
                    && m < model.marker_count
                    && (f..g).all(|k| offered.at(k, m).is_some());
                // A spline's expected error: how hard a spline finds the stretch (its
                // partners bridged the same way) times what the reruns say a spline errs
                // per mm of that.
                // A self-tested stage's likewise: its own test error for the gap times the
                // reruns' ratio.
                let own_gap = match method_of(p) {
                    Some(FillMethod::Spline) if m < model.marker_count => {
                        spline_proxy_mm(corrected, model, mi, f..g)
                    }
                    Some(x) if SELF_TESTED.contains(&x) && m < model.marker_count => {
                        stage_estimate(mi, f..g).map(|(x, _)| x.max(SELF_TEST_FLOOR_MM))
                    }
                    _ => None,
                }
                .and_then(|x| {
                    let method = method_of(p)?;
                    let (r, level) = lookup(&ratios, model, m, method, Cell::any(class))?;
                    (r * x).is_finite().then_some((r * x, level))
                });
                // The candidate's: the gap's own difficulty (its model's held-out error)
                // times what the reruns say the candidate errs per mm of it; else the pool's
                // median.
                let candidate = offer_here
                    .then(|| {
                        let plain =
                            lookup(&medians, model, m, FillMethod::GlobalPca, Cell::any(class))?;
                        let held = offered.at(f, m).map_or(f32::NAN, |(_, h)| h);
                        Some(
                            match lookup(&ratios, model, m, FillMethod::GlobalPca, Cell::any(class))
                            {
                                Some((r, level)) if held > 0.0 && (r * held).is_finite() => {
                                    ((r * held, level), true)
                                }
                                _ => (plain, false),
                            },
                        )
                    })
                    .flatten();
                // Against a stage fill with both estimates per gap (a spline, a self-tested
                // stage), the smaller wins; else it
                // is decided on the reruns' samples both filled: the median of the
                // candidate's error minus the stage's.
                // Not the pose bridge's test: it says how hard a gap is for the bridge, not
                // for the candidate, and deciding by it chose worse (pipeline MAE on CMU
                // 135_02 / HDM05 mm / the demo 4.58 / 1.87 / 2.29 -> 5.61 / 2.10 / 2.47 mm).
                let decides = method_of(p).is_some_and(|x| x != FillMethod::PoseInterpolation);
                // Over measurements the plan replaced (a jump), the paired differences come
                // from the reruns' gaps as much as from their jumps: a tie is no reason to
                // swap the stage's fill, anchored on the measured frames either side.
                let replaces_measured = (f..g).all(|k| input.provenance(k, mi).is_measured());
                let margin_mm = if replaces_measured {
                    REPLACED_MARGIN_MM
                } else {
                    0.0
                };
                // The stage's estimate: its own per gap, else the reruns' pools of the
                // method, else the stage's own, else thinner pools.
                let fill_estimate = || {
                    own_gap.or_else(|| {
                        let method = method_of(p)?;
                        let pooled = lookup(&medians, model, m, method, cell);
                        match pooled {
                            Some((_, Level::Marker | Level::Group | Level::Method)) => pooled,
                            _ => stage_estimate(mi, f..g).or(pooled),
                        }
                    })
                };
                // A stage's fill that no rerun compared with the candidate and that no
                // estimate of its own method speaks for (none, or only the pool of every
                // method's fills of the gap length) cannot say how sure it is, and the
                // candidate can: it takes the place (CMU 135_02's elbow, hidden 3 s with its
                // wrist: the PCA stage's fill, which no rerun made, erred 23 mm per
                // coordinate, the candidate 3.4).
                let unknown = |x: FillMethod| {
                    !compared(pairs, model, m, x, Cell::any(class))
                        && fill_estimate().is_none_or(|(_, level)| level == Level::Class)
                };
                let wins = |((eg, _), per_gap): ((f32, Level), bool)| match (own_gap, per_gap) {
                    (Some((es, _)), true) if decides => eg < es,
                    _ => method_of(p).is_none_or(|x| {
                        candidate_wins(pairs, model, m, x, Cell::any(class), margin_mm)
                            || unknown(x)
                    }),
                };
                if let Some(((eg, lg), _)) = candidate.filter(|&c| wins(c)) {
                    // A measurement the plan took for wrong stays a replacement.
                    let pca = if matches!(p.kind(), ProvenanceKind::Replaced(_)) {
                        Provenance::replaced(FillMethod::GlobalPca)
                    } else {
                        Provenance::filled(FillMethod::GlobalPca)
                    };
                    for k in f..g {
                        if let Some((v, _)) = offered.at(k, m) {
                            corrected.set(k, mi, v, pca);
                        }
                    }
                    tally.row.chosen_pca += g - f;
                    let stretch = Stretch {
                        marker: mi,
                        frames: f..g,
                        provenance: pca,
                        estimate: Some((eg, lg)),
                    };
                    judge.judge(corrected, &stretch, &mut tally);
                    f = g;
                    continue;
                }
                let changed = (f..g).any(|k| {
                    input.provenance(k, mi) != p
                        || input.position_mm(k, mi).map(|x| x.map(f32::to_bits))
                            != corrected.position_mm(k, mi).map(|x| x.map(f32::to_bits))
                });
                if method_of(p).is_some() && changed && m < model.marker_count {
                    let stretch = Stretch {
                        marker: mi,
                        frames: f..g,
                        provenance: p,
                        estimate: fill_estimate(),
                    };
                    judge.judge(corrected, &stretch, &mut tally);
                }
                f = g;
            }
        }
        let Tally {
            mut row,
            mut kept_mm,
        } = tally;
        kept_mm.sort_by(f32::total_cmp);
        let q = |x: f64| quantile_sorted(&kept_mm, x);
        row.median_mm = q(0.5);
        row.p90_mm = q(0.9);
        report.estimated += row.estimated;
        report.no_estimate += row.no_estimate;
        report.reverted += row.reverted;
        report.over_limit += row.over_limit;
        report.chosen_pca += row.chosen_pca;
        report.per_marker.push(row);
    }
    let Judge {
        mut errors_mm,
        levels,
        ..
    } = judge;
    let mut by_level: Vec<(Level, usize)> = levels.into_iter().collect();
    by_level.sort();
    report.by_level = by_level;
    // Entries of samples that have no value any more (left missing) are dropped.
    for (i, e) in errors_mm.iter_mut().enumerate() {
        if !corrected.provenance_all()[i].has_value() || corrected.provenance_all()[i].is_measured()
        {
            *e = f32::NAN;
        }
    }
    // The length always matches: `errors` was made for this recording.
    let _ = corrected.set_expected_errors_mm(Some(errors_mm));
    report
}

/// One stretch of a marker's samples, all with one provenance, estimated and judged as a
/// whole.
struct Stretch {
    marker: MarkerIndex,
    frames: std::ops::Range<usize>,
    provenance: Provenance,
    /// The expected error and the pool it came from (None: no pool had the method).
    estimate: Option<(f32, Level)>,
}

/// The decisions of one block: what the judged stretches did to `corrected`, the expected
/// error of every sample (frame-major) and how many samples each pool level estimated.
struct Judge<'a> {
    input: &'a Recording,
    params: &'a ExpectedParams,
    errors_mm: Vec<f32>,
    levels: HashMap<Level, usize>,
}

/// One marker's tally: its report row and the expected errors it kept.
#[derive(Default)]
struct Tally {
    row: MarkerExpected,
    kept_mm: Vec<f32>,
}

impl Judge<'_> {
    /// Reverts a replacement that moved the measurement by no more than its expected error
    /// (or one over `max_mm`), leaves a fill over `max_mm` missing, else records the expected
    /// error of every sample.
    fn judge(&mut self, corrected: &mut Recording, s: &Stretch, tally: &mut Tally) {
        let (input, params) = (self.input, self.params);
        let markers = corrected.markers();
        let mi = s.marker;
        let n = s.frames.len();
        let Some((e, level)) = s.estimate else {
            tally.row.no_estimate += n;
            for f in s.frames.clone() {
                self.errors_mm[f * markers + mi.0] = f32::NAN;
            }
            return;
        };
        // A fill of samples the input had measured (a stage removed them, another filled
        // them) is a replacement too.
        let replaced = matches!(s.provenance.kind(), ProvenanceKind::Replaced(_))
            || s.frames
                .clone()
                .all(|f| input.provenance(f, mi).is_measured() && input.is_valid(f, mi));
        let over = params.max_mm.is_some_and(|x| e as f64 > x);
        let revert = replaced && {
            let mut moved: Vec<f32> = s
                .frames
                .clone()
                .filter_map(|f| {
                    Some(distance_mm(
                        corrected.position_mm(f, mi)?,
                        input.position_mm(f, mi)?,
                    ))
                })
                .collect();
            moved.sort_by(f32::total_cmp);
            over || moved
                .get(moved.len() / 2)
                .is_some_and(|&d| (d as f64) <= params.replace_ratio * e as f64)
        };
        if revert {
            for f in s.frames.clone() {
                if let Some(x) = input.position_mm(f, mi) {
                    corrected.set(f, mi, x, input.provenance(f, mi));
                }
                self.errors_mm[f * markers + mi.0] = f32::NAN;
            }
            tally.row.reverted += n;
            return;
        }
        if over {
            for f in s.frames.clone() {
                corrected.set_missing(f, mi);
                self.errors_mm[f * markers + mi.0] = f32::NAN;
            }
            tally.row.over_limit += n;
            return;
        }
        for f in s.frames.clone() {
            self.errors_mm[f * markers + mi.0] = e;
        }
        tally.row.estimated += n;
        tally.kept_mm.extend(std::iter::repeat_n(e, n));
        *self.levels.entry(level).or_default() += n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};
    use crate::engine::stage::Unattended;
    use crate::engine::stages;
    use crate::model::SourceInfo;

    fn line(frames: usize) -> Recording {
        let pos = (0..frames).map(|f| [f as f32, 0.0, 1000.0]).collect();
        Recording::from_positions_mm(
            100.0,
            vec!["a".into()],
            pos,
            SourceInfo::new("t", crate::model::LengthUnit::Millimetres),
        )
        .unwrap()
    }

    #[test]
    fn a_short_block_gets_more_reruns_up_to_the_most_allowed() {
        let params = ExpectedParams::default();
        // 100 Hz: 43 s (CMU 135_02's length), 100 s, 2 min, an hour (an excerpt of 10 min).
        let count = |s: usize, p: &ExpectedParams| reruns_for(&line(100 * s), p);
        assert_eq!(count(43, &params), 4);
        assert_eq!(count(100, &params), 3);
        assert_eq!(count(120, &params), 2);
        assert_eq!(count(3600, &params), 2);
        let off = ExpectedParams {
            rerun_cover_s: 0.0,
            ..Default::default()
        };
        assert_eq!(count(43, &off), 2);
        let more = ExpectedParams {
            reruns: 3,
            max_reruns: 6,
            ..Default::default()
        };
        assert_eq!((count(43, &more), count(3600, &more)), (6, 3));
        // More reruns asked for than `max_reruns` allows extra: that many for every block.
        let many = ExpectedParams {
            reruns: 6,
            ..Default::default()
        };
        assert_eq!((count(43, &many), count(3600, &many)), (6, 6));
        // The study reruns as often as its shortest block asks.
        let (short, long) = (line(4300), line(12000));
        assert_eq!(study_reruns(&[vec![&long], vec![&short]], &params), 4);
        assert_eq!(study_reruns(&[vec![&long]], &params), 2);
    }

    #[test]
    fn a_long_recordings_reruns_cover_an_excerpt_and_a_short_ones_all_of_it() {
        let demo = generate(&DemoConfig {
            seconds: 24.0,
            seed: 6,
            ..Default::default()
        })
        .recording;
        let plan = [&stages::within::STAGE, &stages::body::STAGE];
        let with_max = |max_s: f64| {
            let mut model = MarkerModel::audiomaze32();
            model.params.expected.rerun_max_s = max_s;
            let mut study = vec![vec![demo.clone()]];
            let report = run_estimated(&mut study, &model, &plan, &Unattended).unwrap();
            let e = report.expected.unwrap();
            let b = e.at(BlockAt::new(0, 0)).unwrap().clone();
            (study.remove(0).remove(0), b)
        };
        let (whole, b_whole) = with_max(0.0);
        // No longer than the limit: the whole recording, as with none.
        let (same, b_same) = with_max(24.0);
        assert_eq!(b_same, b_whole);
        assert_eq!(same.provenance_all(), whole.provenance_all());
        let bits = |r: &Recording| -> Vec<u32> {
            r.expected_errors_mm()
                .map(|e| e.iter().map(|x| x.to_bits()).collect())
                .unwrap_or_default()
        };
        assert!(!bits(&whole).is_empty());
        assert!(bits(&same) == bits(&whole), "the expected errors differ");
        // Longer: each rerun scores an 8 s excerpt, and the fills still get estimates.
        let (cut, b_cut) = with_max(8.0);
        assert!(
            b_cut.trial_samples * 2 < b_whole.trial_samples,
            "{} of {}",
            b_cut.trial_samples,
            b_whole.trial_samples
        );
        assert!(b_cut.trial_samples > 0);
        assert_eq!(b_cut.rerun_excerpt_s, Some(8.0));
        assert_eq!(b_same.rerun_excerpt_s, None);
        assert!(b_cut.estimated * 100 >= (b_cut.estimated + b_cut.no_estimate) * 95);
        // The real run is the same; only its estimates and the decisions on them differ.
        let filled = |r: &Recording| {
            r.provenance_all()
                .iter()
                .filter(|p| !p.is_measured() && p.has_value())
                .count()
        };
        assert!(filled(&cut) > 0);
        assert!(filled(&cut).abs_diff(filled(&whole)) * 20 < filled(&whole));
    }

    #[test]
    fn thinning_keeps_a_few_gaps_per_class_spread_over_the_recording() {
        let rate_hz = 100.0;
        // Marker 0: 50 gaps of 0.2 s (class 1), one every 2 s, and 3 of 1 s (class 2).
        let short: Vec<(usize, usize)> = (0..50).map(|i| (200 * i + 50, 200 * i + 70)).collect();
        let long = vec![(10_050, 10_150), (10_250, 10_350), (10_450, 10_550)];
        let mut m0: Vec<(usize, usize)> = short.iter().chain(&long).copied().collect();
        m0.sort_unstable();
        // Marker 1: two gaps only.
        let m1 = vec![(5, 15), (40, 60)];
        let gaps = vec![m0.clone(), m1.clone()];
        assert_eq!(thinned(gaps.clone(), rate_hz, 0), gaps, "0 keeps every gap");
        let out = thinned(gaps, rate_hz, 10);
        assert_eq!(out[1], m1, "a class under the cap is kept whole");
        let kept_short: Vec<(usize, usize)> = out[0]
            .iter()
            .copied()
            .filter(|g| class_of(g.1 - g.0, rate_hz) == 1)
            .collect();
        let kept_long = out[0].len() - kept_short.len();
        assert_eq!(kept_long, 3);
        assert_eq!(kept_short.len(), 10);
        assert!(out[0].windows(2).all(|w| w[0] < w[1]), "in frame order");
        // Spread: one from each fifth of the short gaps, the middle one of each tenth.
        for (i, g) in kept_short.iter().enumerate() {
            assert_eq!(*g, short[5 * i + 2]);
        }
    }

    #[test]
    fn the_candidate_is_computed_only_where_assign_could_take_it() {
        let model = MarkerModel::audiomaze32();
        let input = crate::demo::truth(2.0, 1);
        let (head, elbow) = (MarkerIndex(0), MarkerIndex(11));
        let mut out = input.clone();
        let fill = |out: &mut Recording, m: MarkerIndex, frames: std::ops::Range<usize>, p| {
            for f in frames {
                let v = out.position_mm(f, m).unwrap();
                out.set(f, m, v, p);
            }
        };
        // A rigid fill of the head (the reruns say the candidate errs 2 mm more there), a
        // posture fill of the elbow (1 mm less), a spline of the head (decided gap by gap).
        fill(
            &mut out,
            head,
            100..150,
            Provenance::filled(FillMethod::RigidWithin),
        );
        fill(
            &mut out,
            elbow,
            100..150,
            Provenance::filled(FillMethod::SamePosture),
        );
        fill(
            &mut out,
            head,
            300..320,
            Provenance::filled(FillMethod::Spline),
        );
        // A real gap left missing, and a measurement removed and left missing.
        let mut real = input.clone();
        for f in 500..540 {
            real.set_missing(f, head);
            out.set_missing(f, head);
        }
        for f in 700..740 {
            out.set_missing(f, elbow);
        }
        let class = class_of(50, input.rate_hz());
        let mut pairs = HashMap::new();
        pairs.insert(
            Key::Method(FillMethod::RigidWithin, Cell::any(class)),
            (2.0, true),
        );
        pairs.insert(
            Key::Method(FillMethod::SamePosture, Cell::any(class)),
            (-1.0, true),
        );
        let could = |input: &Recording, m: MarkerIndex, gap| {
            could_take_candidate(&pairs, &model, input, &out, m.0, gap)
        };
        assert!(!could(&input, head, (100, 150)));
        assert!(could(&input, elbow, (100, 150)));
        assert!(could(&input, head, (300, 320)));
        assert!(could(&real, head, (500, 540)));
        assert!(
            !could(&input, elbow, (700, 740)),
            "a removed measurement left missing"
        );
        // What assign would do agrees: the rigid fill keeps its place against any candidate.
        assert!(!candidate_wins(
            &pairs,
            &model,
            head.0,
            FillMethod::RigidWithin,
            Cell::any(class),
            0.0
        ));
    }

    #[test]
    fn a_spline_is_expected_to_err_where_the_markers_it_moves_with_move_unseen() {
        let model = MarkerModel::audiomaze32();
        // 32 markers gliding in a straight line at 120 Hz; the head's (markers 1-7) bob
        // 80 mm up and down over frames 115..145.
        let frames = 300;
        let mut pos = Vec::new();
        for f in 0..frames {
            for k in 0..32 {
                let bob = if k < 7 && (115..145).contains(&f) {
                    80.0 * (std::f32::consts::PI * (f - 115) as f32 / 30.0).sin()
                } else {
                    0.0
                };
                pos.push([f as f32 * 2.0 + 30.0 * k as f32, 0.0, 1000.0 + bob]);
            }
        }
        let rec = Recording::from_positions_mm(
            120.0,
            (0..32).map(|k| format!("m{k}")).collect(),
            pos,
            SourceInfo::new("t", crate::model::LengthUnit::Millimetres),
        )
        .unwrap();
        let head = MarkerIndex(0);
        // Where the head glides, a spline misses nothing: the floor.
        assert_eq!(
            spline_proxy_mm(&rec, &model, head, 200..240),
            Some(SPLINE_PROXY_FLOOR_MM)
        );
        // Across the bob a spline through its ends misses the other head markers by tens of
        // millimetres, and so the hidden one too.
        let x = spline_proxy_mm(&rec, &model, head, 110..150).unwrap();
        assert!(x > 20.0, "{x}");
        // A hand marker (16) moves with the hand's markers, which glide: the floor.
        assert_eq!(
            spline_proxy_mm(&rec, &model, MarkerIndex(15), 110..150),
            Some(SPLINE_PROXY_FLOOR_MM)
        );
        // With no partner measured throughout there is nothing to go by.
        let mut holed = rec.clone();
        for k in 1..7 {
            holed.set_missing(130, MarkerIndex(k));
        }
        assert_eq!(spline_proxy_mm(&holed, &model, head, 110..150), None);
        // Nor at the recording's start, where a spline has no side to start from.
        assert_eq!(spline_proxy_mm(&rec, &model, head, 0..20), None);
    }

    #[test]
    fn a_body_markers_fill_is_expected_from_fills_with_as_many_of_its_body_seen() {
        let model = MarkerModel::audiomaze32();
        let none_of = || Cell {
            class: 1,
            seen: Some(0),
        };
        let m = 0; // a head marker
        let x = FillMethod::PoseInterpolation;
        let mut pools = Pools::default();
        // Five occlusions with none of the head's others seen, 40 mm off; five with two
        // seen, 2 mm off; one with one seen (too little evidence of its own).
        for g in 0..5 {
            let none = Cell {
                class: 1,
                seen: Some(0),
            };
            pools.add_run((0, g), m, x, none, &[40.0; 4]);
            let two = Cell {
                class: 1,
                seen: Some(2),
            };
            pools.add_run((0, 100 + g), m, x, two, &[2.0; 4]);
        }
        let one = Cell {
            class: 1,
            seen: Some(1),
        };
        pools.add_run((0, 200), m, x, one, &[9.0; 4]);
        // Another head marker's occlusion, at the frame of one of the first marker's: one
        // event for the body, whose pool is the union of its markers'.
        pools.add_run((0, 0), 1, x, none_of(), &[30.0; 4]);
        pools.expand(&model);
        let group = &pools.pools[&Key::Group(0, x, Cell::any(1))];
        assert_eq!((group.errors_mm.len(), group.events.len()), (48, 11));
        assert_eq!(pools.pools[&Key::Class(1)].errors_mm.len(), 48);
        let medians = pools.medians();
        let at = |seen| lookup(&medians, &model, m, x, Cell { class: 1, seen });
        assert_eq!(at(Some(0)), Some((40.0, Level::Marker)));
        assert_eq!(at(Some(2)), Some((2.0, Level::Marker)));
        // The thin pool gives way to the marker's fills with any count seen: their median
        // (20 of 2 mm, 4 of 9 mm, 20 of 40 mm).
        let any = at(Some(1));
        assert_eq!(any, Some((9.0, Level::Marker)));
        assert_eq!(at(None), any);
        // A non-rigid marker has no seen count: its key is the class alone.
        let nr = model.non_rigid[0].marker.0;
        assert_eq!(seen_count(&model, MarkerIndex(nr), |_| true), None);
        assert_eq!(seen_count(&model, MarkerIndex(m), |_| true), Some(SEEN_MAX));
        assert_eq!(seen_count(&model, MarkerIndex(m), |_| false), Some(0));
    }

    #[test]
    fn a_tie_does_not_swap_a_replaced_measurement_for_the_candidate() {
        let model = MarkerModel::audiomaze32();
        let (m, x, cell) = (16, FillMethod::PoseInterpolation, Cell::any(1));
        let pairs_saying = |d: f32| HashMap::from([(Key::Method(x, cell), (d, true))]);
        // The pools over all gaps call it a tie: a gap takes the candidate, a replaced
        // measurement keeps the stage's fill.
        let tie = pairs_saying(-0.01);
        assert!(candidate_wins(&tie, &model, m, x, cell, 0.0));
        assert!(!candidate_wins(
            &tie,
            &model,
            m,
            x,
            cell,
            REPLACED_MARGIN_MM
        ));
        // A clear win swaps both.
        let clear = pairs_saying(-2.0);
        assert!(candidate_wins(
            &clear,
            &model,
            m,
            x,
            cell,
            REPLACED_MARGIN_MM
        ));
        // The narrowest qualifying pool decides: the marker's own says the stage is better.
        let mut own = clear.clone();
        own.insert(Key::Marker(m, x, cell), (0.3, true));
        assert!(!candidate_wins(&own, &model, m, x, cell, 0.0));
    }

    #[test]
    fn a_fill_no_rerun_could_estimate_gives_way_to_a_candidate_that_can_be() {
        let model = MarkerModel::audiomaze32();
        let elbow = MarkerIndex(11);
        let truth = crate::demo::truth(2.0, 1);
        // A real gap of the elbow, filled by the PCA stage 50 mm off.
        let mut input = truth.clone();
        for f in 100..150 {
            input.set_missing(f, elbow);
        }
        let fill = Provenance::filled(FillMethod::Pca);
        let mut corrected = input.clone();
        for f in 100..150 {
            let t = truth.position_mm(f, elbow).unwrap();
            corrected.set(f, elbow, [t[0] + 50.0, t[1], t[2]], fill);
        }
        let values: Vec<[f32; 3]> = (100..150)
            .map(|f| truth.position_mm(f, elbow).unwrap())
            .collect();
        let offered = Candidates::one_gap(elbow.0, 100, values, 2.0);
        let class = class_of(50, truth.rate_hz());
        // The reruns scored the candidate on the elbow's gaps of that length (4 gaps of 5
        // samples erring 3 mm) and no PCA stage fill anywhere.
        let pools_with = |stage_too: bool| {
            let mut pools = Pools::default();
            for g in 0..4 {
                let e = [3.0; 5];
                let cell = Cell::any(class);
                pools.add_run((0, g), elbow.0, FillMethod::GlobalPca, cell, &e);
                if stage_too {
                    pools.add_run((0, g), elbow.0, FillMethod::Pca, cell, &e);
                }
            }
            pools.expand(&model);
            pools
        };
        let run = |mut pools: Pools| {
            let mut out = corrected.clone();
            let pairs = pools.pair_medians();
            assert!(pairs.is_empty(), "no rerun compared the two");
            let could = could_take_candidate(&pairs, &model, &input, &out, elbow.0, (100, 150));
            let report = assign(
                &mut pools,
                &model,
                &input,
                &mut out,
                &ExpectedParams::default(),
                &offered,
                &pairs,
            );
            (out, report, could)
        };
        // The stage's fill has no estimate: the candidate, which has one, takes its place.
        let (out, report, could) = run(pools_with(false));
        assert!(could, "the candidate is computed where it could be taken");
        assert_eq!(report.chosen_pca, 50);
        assert_eq!(report.no_estimate, 0);
        assert_eq!(
            out.provenance(120, elbow),
            Provenance::filled(FillMethod::GlobalPca)
        );
        assert_eq!(out.position_mm(120, elbow), truth.position_mm(120, elbow));
        // With an estimate of its own, and no comparison, the stage's fill stays.
        let (out, report, _) = run(pools_with(true));
        assert_eq!(report.chosen_pca, 0);
        assert_eq!(out.provenance(120, elbow), fill);
        assert_eq!(report.estimated, 50);
    }

    #[test]
    fn classes_split_at_their_limits() {
        assert_eq!(class_of(9, 100.0), 0);
        assert_eq!(class_of(10, 100.0), 1);
        assert_eq!(class_of(199, 100.0), 2);
        assert_eq!(class_of(800, 100.0), 4);
    }

    #[test]
    fn a_replacement_within_its_expected_error_reverts_and_a_fill_over_the_limit_goes() {
        let input = line(100);
        let mut corrected = input.clone();
        let spike = Provenance::replaced(FillMethod::Spike);
        let a = MarkerIndex(0);
        for f in 10..15 {
            corrected.set(f, a, [f as f32 + 0.5, 0.0, 1000.0], spike);
        }
        for f in 50..55 {
            corrected.set(f, a, [f as f32, 40.0, 1000.0], spike);
        }
        let params = ExpectedParams::default();
        let mut judge = Judge {
            input: &input,
            params: &params,
            errors_mm: vec![f32::NAN; 100],
            levels: HashMap::new(),
        };
        let mut tally = Tally::default();
        for frames in [10..15, 50..55] {
            let stretch = Stretch {
                marker: a,
                frames,
                provenance: spike,
                estimate: Some((2.0, Level::Marker)),
            };
            judge.judge(&mut corrected, &stretch, &mut tally);
        }
        // Moved 0.5 mm, expected to err 2 mm: the measurement comes back.
        assert!((10..15).all(|f| corrected.provenance(f, a).is_measured()));
        assert_eq!(corrected.position_mm(12, a), input.position_mm(12, a));
        // Moved 40 mm: kept, with its expected error.
        assert!((50..55).all(|f| corrected.provenance(f, a) == spike));
        assert_eq!((tally.row.reverted, tally.row.estimated), (5, 5));
        assert_eq!(judge.errors_mm[52], 2.0);
        assert!(judge.errors_mm[12].is_nan());
        assert_eq!(judge.levels.get(&Level::Marker), Some(&5));

        // A fill of a real gap expected to err more than max_mm stays missing; a fill of
        // measured samples a stage removed (a replacement in all but name) goes back to the
        // measurement instead, so that no measured sample ends missing.
        let mut holed = input.clone();
        for f in 70..80 {
            holed.set_missing(f, a);
        }
        let mut gap = holed.clone();
        let fill = Provenance::filled(FillMethod::Pca);
        for f in 70..80 {
            gap.set(f, a, [f as f32, 0.0, 1000.0], fill);
        }
        let limited = ExpectedParams {
            max_mm: Some(20.0),
            ..Default::default()
        };
        let mut judge = Judge {
            input: &holed,
            params: &limited,
            ..judge
        };
        let mut tally = Tally::default();
        let stretch = Stretch {
            marker: a,
            frames: 70..80,
            provenance: fill,
            estimate: Some((30.0, Level::Group)),
        };
        judge.judge(&mut gap, &stretch, &mut tally);
        assert_eq!(tally.row.over_limit, 10);
        assert!((70..80).all(|f| !gap.is_valid(f, a)));
        let mut refilled = input.clone();
        for f in 70..80 {
            refilled.set(f, a, [f as f32, 30.0, 1000.0], fill);
        }
        let mut judge = Judge {
            input: &input,
            ..judge
        };
        let mut tally = Tally::default();
        judge.judge(&mut refilled, &stretch, &mut tally);
        assert_eq!((tally.row.over_limit, tally.row.reverted), (0, 10));
        assert!((70..80).all(|f| refilled.provenance(f, a).is_measured()));
        assert_eq!(refilled.position_mm(75, a), input.position_mm(75, a));
        // Without an estimate nothing is decided.
        let mut tally = Tally::default();
        let before = corrected.clone();
        let stretch = Stretch {
            marker: a,
            frames: 50..55,
            provenance: spike,
            estimate: None,
        };
        judge.judge(&mut corrected, &stretch, &mut tally);
        let row = tally.row;
        assert_eq!(row.no_estimate, 5);
        assert_eq!(corrected.positions_mm(), before.positions_mm());
    }

    #[test]
    fn the_pca_candidate_is_held_to_the_clamp_stages_bounds() {
        let truth = crate::demo::truth(10.0, 4);
        let model = MarkerModel::audiomaze32();
        let (markers, elbow) = (truth.markers(), MarkerIndex(11));
        // The elbow hidden for 100 frames, a candidate 90 mm off its truth there (away from
        // the markers that bound it), another 1 mm off.
        let bounds = super::super::stages::clamp::stable_bounds(&truth, 32, &model.params.clamp);
        assert!(!bounds[elbow.0].is_empty());
        let mut out = truth.clone();
        for f in 3000..3100 {
            out.set_missing(f, elbow);
        }
        let values: Vec<[f32; 3]> = (3000..3100)
            .map(|f| {
                let t = truth.position_mm(f, elbow).unwrap();
                let mut away = [0.0f32; 3];
                for b in &bounds[elbow.0] {
                    let p = truth.position_mm(f, b.partner).unwrap();
                    for k in 0..3 {
                        away[k] += t[k] - p[k];
                    }
                }
                let n = away.iter().map(|x| x * x).sum::<f32>().sqrt();
                let off = if f < 3050 { 90.0 } else { 1.0 };
                [0, 1, 2].map(|k| t[k] + off * away[k] / n)
            })
            .collect();
        let mut c = Candidates::one_gap(elbow.0, 3000, values, 5.0);
        let before = c.clone();
        clamp_candidates(&mut c, &out, &model);
        let error = |v: [f32; 3], f: usize| distance_mm(v, truth.position_mm(f, elbow).unwrap());
        let value = |c: &Candidates, f: usize| c.at(f, elbow.0).unwrap().0;
        let far: Vec<f32> = (3000..3050).map(|f| error(value(&c, f), f)).collect();
        assert!(
            far.iter().filter(|&&e| e < 60.0).count() > 40,
            "the far candidates stayed: {far:?}"
        );
        for f in 3000..3100 {
            assert!(
                error(value(&c, f), f) <= error(value(&before, f), f) + 1e-3,
                "frame {f}"
            );
        }
        // Within its bounds, a candidate stays where it was; nothing else is offered.
        assert_eq!(value(&c, 3075), value(&before, 3075));
        let offered = (0..truth.frames())
            .flat_map(|f| (0..markers).map(move |m| (f, m)))
            .filter(|&(f, m)| c.at(f, m).is_some())
            .count();
        assert_eq!(offered, 100);
    }

    #[test]
    fn a_blocks_result_does_not_depend_on_the_other_blocks_of_the_run() {
        // A batch rerun corrects only what a kill left unstored: the block must come out as
        // it does among the others (the reruns were seeded by the block's place in the run).
        let block = |seed: u64| {
            generate(&DemoConfig {
                seconds: 8.0,
                seed,
                ..Default::default()
            })
            .recording
        };
        let mut model = MarkerModel::audiomaze32();
        // The first block asks for more reruns than the second (4 s and 8 s against 24 s to
        // cover): those do not score the second.
        model.params.expected.rerun_cover_s = 24.0;
        let plan = [&stages::within::STAGE];
        let (a, b) = (block(3), block(4));
        let a = a.slice_frames(0..a.frames() / 2);
        assert_eq!(
            (
                reruns_for(&a, &model.params.expected),
                reruns_for(&b, &model.params.expected)
            ),
            (4, 3)
        );
        let mut together = vec![vec![a.clone()], vec![b.clone()]];
        run_estimated(&mut together, &model, &plan, &Unattended).unwrap();
        let mut alone = vec![vec![b.clone()]];
        run_estimated(&mut alone, &model, &plan, &Unattended).unwrap();
        let (x, y) = (&together[1][0], &alone[0][0]);
        assert!(
            x.provenance_all()
                .iter()
                .any(|p| !p.is_measured() && p.has_value())
        );
        assert_eq!(x.provenance_all(), y.provenance_all());
        let bits = |r: &Recording| -> Vec<u32> {
            let n = r.frames() * r.markers();
            (0..n)
                .flat_map(|i| {
                    let (f, m) = (i / r.markers(), MarkerIndex(i % r.markers()));
                    let p = r.position_mm(f, m).unwrap_or([f32::NAN; 3]);
                    let e = r.expected_error_mm(f, m).unwrap_or(f32::NAN);
                    [p[0].to_bits(), p[1].to_bits(), p[2].to_bits(), e.to_bits()]
                })
                .collect()
        };
        assert!(bits(x) == bits(y), "positions or expected errors differ");
    }

    /// The reruns take the values a plan kept measured from its output
    /// (`unmeasured_hidden(trial, trial)`, not of the observation they no longer keep):
    /// every stage, with LED jumps and occlusions to correct, must leave a measured sample's
    /// value as it was given.
    #[test]
    fn a_runs_measured_samples_are_those_it_was_given() {
        let demo = generate(&DemoConfig {
            seconds: 20.0,
            seed: 9,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let mut given = demo.recording.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        add_jumps(&mut given, 40, JUMP_MM, &mut rng);
        let mut study = vec![vec![given.clone()]];
        run(&mut study, &model, stages::CATALOGUE, &Unattended).unwrap();
        let out = &study[0][0];
        let mut measured = 0;
        for f in 0..out.frames() {
            for m in 0..out.markers() {
                let mi = MarkerIndex(m);
                if out.provenance(f, mi).is_measured() {
                    measured += 1;
                    let bits = |r: &Recording| r.position_mm(f, mi).map(|p| p.map(f32::to_bits));
                    assert_eq!(bits(out), bits(&given), "frame {f} marker {}", m + 1);
                }
            }
        }
        assert!(measured > out.frames() * 25, "{measured}");
        // And so the candidates' input, the run's measured samples alone, is the input's
        // restricted to what the run kept measured.
        let mut view = out.clone();
        view.with_measured_only(|v| {
            for i in 0..v.frames() * v.markers() {
                let (f, mi) = (i / 32, MarkerIndex(i % 32));
                let kept = given.is_valid(f, mi) && out.provenance(f, mi).is_measured();
                assert_eq!(v.is_valid(f, mi), kept);
                if kept {
                    assert_eq!(
                        v.position_mm(f, mi).map(|p| p.map(f32::to_bits)),
                        given.position_mm(f, mi).map(|p| p.map(f32::to_bits))
                    );
                }
            }
        });
    }

    #[test]
    fn every_fill_of_the_demo_gets_an_expected_error_and_no_measured_sample_does() {
        let demo = generate(&DemoConfig {
            seconds: 20.0,
            seed: 7,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let plan = [
            &stages::spike::STAGE,
            &stages::within::STAGE,
            &stages::body::STAGE,
            &stages::outlier::STAGE,
            &stages::posture::STAGE,
            &stages::pca::STAGE,
        ];
        let mut study = vec![vec![demo.recording.clone()]];
        let report = run_estimated(&mut study, &model, &plan, &Unattended).unwrap();
        let out = &study[0][0];
        let e = report.expected.as_ref().unwrap();
        let b = e.at(BlockAt::new(0, 0)).unwrap();
        assert!(b.trial_samples > 1000, "{}", b.trial_samples);
        let (mut fills, mut with) = (0, 0);
        for f in 0..out.frames() {
            for m in 0..out.markers() {
                let mi = MarkerIndex(m);
                let p = out.provenance(f, mi);
                let x = out.expected_error_mm(f, mi);
                if p.is_measured() || !p.has_value() {
                    assert_eq!(x, None, "frame {f} marker {m}: {p:?}");
                } else if demo.recording.provenance(f, mi) != p {
                    fills += 1;
                    with += x.is_some() as usize;
                }
            }
        }
        assert_eq!(with + b.no_estimate, fills);
        assert!(with * 100 >= fills * 95, "{with} of {fills}");
        // The expected errors are those of the fills (rigid clusters a few mm, the whole
        // head hidden for seconds tens of mm), not zero and not wild.
        let mut all: Vec<f32> = (0..out.frames() * out.markers())
            .filter_map(|i| out.expected_error_mm(i / 32, MarkerIndex(i % 32)))
            .collect();
        all.sort_by(f32::total_cmp);
        let median = all[all.len() / 2];
        assert!(median > 0.05 && median < 20.0, "median {median}");
        // The decisions are counted per marker and in total.
        let per: usize = b.per_marker.iter().map(|m| m.estimated).sum();
        assert_eq!(per, b.estimated);
        assert!(e.sections(BlockAt::new(0, 0)).len() >= 2);
        let j = serde_json::to_value(e).unwrap();
        assert!(
            j["blocks"][0][0]["pools"]
                .as_array()
                .is_some_and(|p| !p.is_empty())
        );
    }
}
