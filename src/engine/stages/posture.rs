//! The same-posture stage of non-rigid markers: samples whose distance to their two
//! connecting markers is off are removed (robust rule: far outside that distance's own
//! spread, when it is stable; reference rule: z-score above `posture.z_bad`), and every
//! missing run is filled from the frames where the body was in the same posture.
//!
//! Same posture, as the reference pipeline describes it, made fast: the posture of a frame is
//! a compact feature (for each posture body but the reference, its centroid and a point 100 mm
//! along its first axis, in reference-body coordinates: 6 numbers per body), good frames go
//! into a k-d tree (kiddo) decimated to at most 60 per second, and only the frames that need
//! repair query it, for a fixed number of donors outside the query's own neighbourhood in time
//! (rayon over queries). The reference took donors within the 1st percentile of posture
//! distance, whose number grows with the recording (hence 24 hours per subject); a fixed k of
//! 50 at 60 donor frames per second is the 1st percentile of about 80 s of recording.
//! `posture.percentile_rule = true` restores the percentile rule.

use crate::engine::bodies::{BodyPoses, centroid};
use crate::engine::nonrigid::{NonRigidStages, fill_run, fill_runs, per_marker};
use crate::engine::position;
use crate::engine::stage::{BlockContext, BlockStage, Report, Run, Stage, StageError};
use crate::model::marker_model::{DistanceParams, DistanceRule, NonRigidMarker, PostureParams};
use crate::model::{FillMethod, MarkerIndex, MarkerModel, Provenance, Recording};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Point3, Vector3};
use std::num::NonZero;

pub static STAGE: Stage = Stage {
    name: "posture",
    title: "non-rigid markers: bad samples removed, gaps filled from the same posture",
    help: "A non-rigid marker's sample whose geometric-mean distance to its two neighbours is off is removed (distance.rule robust: outside the range that distance keeps by more than distance.robust_k robust standard deviations and distance.floor_mm, when it is stable; reference: a z-score above posture.z_bad); every missing run is then filled with the marker's position, in the reference body's frame, in the frames where the body was in the nearest posture (posture.max_neighbours donors outside posture.exclude_window_s), low-passed at posture.smooth_hz and blended onto the measured ends.",
    writes: &[FillMethod::SamePosture],
    params: &["posture", "distance"],
    report_key: "nonrigid",
    keeps_rigid: true,
    keeps_measured: false,
    run: Run::Block(&Posture),
};

struct Posture;

/// Donor frames per second kept in the posture tree at most.
pub const DONOR_RATE_HZ: f64 = 60.0;

/// The posture feature of frame `f` (see the module notes), or None when a body has no pose.
fn posture_feature(
    poses: &[BodyPoses],
    reference: usize,
    bodies: &[usize],
    f: usize,
) -> Option<Vec<f64>> {
    let ref_from_world = poses[reference].world_from_body[f]?.inverse();
    let mut out = Vec::with_capacity(6 * bodies.len());
    for &b in bodies.iter().filter(|&&b| b != reference) {
        let pose = poses[b].world_from_body[f]?;
        let c = centroid(&poses[b].template)?;
        let axis = c + Vector3::new(100.0, 0.0, 0.0);
        for q in [c, axis] {
            let r = ref_from_world * (pose * q);
            out.extend_from_slice(&[r.x, r.y, r.z]);
        }
    }
    Some(out)
}

/// A marker's position in the reference body's frame at `f`.
fn relative(
    rec: &Recording,
    poses: &[BodyPoses],
    reference: usize,
    m: MarkerIndex,
    f: usize,
) -> Option<Point3<f64>> {
    let pose = poses[reference].world_from_body[f]?;
    Some(pose.inverse() * position(rec, f, m)?)
}

/// The geometric mean of a marker's distances to its two connecting markers, per frame.
pub fn neighbour_distance(rec: &Recording, nr: &NonRigidMarker) -> Vec<Option<f64>> {
    let dist = |f: usize, n: MarkerIndex| -> Option<f64> {
        let (a, b) = (rec.position_mm(f, nr.marker)?, rec.position_mm(f, n)?);
        Some(
            (0..3)
                .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                .sum::<f64>()
                .sqrt(),
        )
    };
    (0..rec.frames())
        .map(|f| Some((dist(f, nr.neighbours[0])? * dist(f, nr.neighbours[1])?).sqrt()))
        .collect()
}

/// Which frames of a non-rigid marker are bad and which good (measured, below the
/// `good_percentile` of the geometric-mean distance to its two neighbours). Bad: with the
/// robust rule (`distance.rule`), that distance outside the range it kept (see
/// [`Envelope`](crate::model::stats::Envelope)) by more than `distance.robust_k` robust standard deviations and
/// `distance.floor_mm`, when the connection is stable (`distance.stable_ratio`); with the reference rule, its z-score
/// above `posture.z_bad`.
pub fn classify(
    rec: &Recording,
    nr: &NonRigidMarker,
    dp: &DistanceParams,
    pp: &PostureParams,
) -> (Vec<bool>, Vec<bool>) {
    let (z_bad, good_percentile) = (pp.z_bad, pp.good_percentile);
    let g = neighbour_distance(rec, nr);
    let values: Vec<f64> = g.iter().flatten().copied().collect();
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    let robust = super::outlier::stable_envelope(&values, dp);
    let mut sorted = values.clone();
    sorted.sort_by(f64::total_cmp);
    let limit = sorted
        .get(((sorted.len().saturating_sub(1)) as f64 * good_percentile / 100.0).round() as usize)
        .copied()
        .unwrap_or(f64::INFINITY);
    let bad = g
        .iter()
        .map(|v| {
            v.is_some_and(|v| match (dp.rule, robust) {
                (DistanceRule::Reference, _) => sd > 0.0 && (v - mean) / sd > z_bad,
                (DistanceRule::Robust, Some(env)) => env.outside(v, dp.robust_k, dp.floor_mm),
                (DistanceRule::Robust, None) => false,
            })
        })
        .collect();
    let good = g
        .iter()
        .enumerate()
        .map(|(f, v)| v.is_some_and(|v| v <= limit) && rec.provenance(f, nr.marker).is_measured())
        .collect();
    (bad, good)
}

/// The same-posture donors of one non-rigid marker: good frames, their posture features in
/// a k-d tree, and the marker's position in the reference frame there.
pub struct PostureIndex {
    reference: usize,
    bodies: Vec<usize>,
    /// Frame of each tree item.
    frames: Vec<usize>,
    relative_mm: Vec<Point3<f64>>,
    tree: Tree,
    /// Prefix count of donor frames, to know how many lie in a time window.
    donors_before: Vec<u32>,
    pub k: usize,
}

enum Tree {
    D6(ImmutableKdTree<f64, 6>),
    D12(ImmutableKdTree<f64, 12>),
    D18(ImmutableKdTree<f64, 18>),
}

fn build<const D: usize>(features: &[Vec<f64>]) -> Option<ImmutableKdTree<f64, D>> {
    let pts: Vec<[f64; D]> = features
        .iter()
        .map(|v| {
            let mut a = [0.0; D];
            a.copy_from_slice(&v[..D]);
            a
        })
        .collect();
    ImmutableKdTree::new_from_slice(&pts).ok()
}

fn query<const D: usize>(tree: &ImmutableKdTree<f64, D>, q: &[f64], n: usize) -> Vec<(usize, f64)> {
    let mut a = [0.0; D];
    a.copy_from_slice(&q[..D]);
    let Some(n) = NonZero::new(n) else {
        return Vec::new();
    };
    tree.query(&a)
        .nearest_n::<SquaredEuclidean<f64>>(n)
        .execute()
        .into_iter()
        .map(|r| (r.item as usize, r.distance))
        .collect()
}

impl PostureIndex {
    /// Builds the donors of `nr` from its good frames (those `exclude` does not rule out).
    pub fn new(
        rec: &Recording,
        model: &MarkerModel,
        poses: &[BodyPoses],
        nr: &NonRigidMarker,
        good: &[bool],
    ) -> Option<PostureIndex> {
        let reference = *nr.bodies.first()?;
        let bodies: Vec<usize> = nr
            .posture_bodies
            .iter()
            .copied()
            .filter(|&b| b != reference)
            .collect();
        if bodies.is_empty() || bodies.len() > 3 {
            return None;
        }
        let step = (rec.rate_hz() / DONOR_RATE_HZ).ceil().max(1.0) as usize;
        let mut frames = Vec::new();
        let mut features = Vec::new();
        let mut relative_mm = Vec::new();
        let mut donors_before = Vec::with_capacity(rec.frames() + 1);
        donors_before.push(0u32);
        for (f, &is_good) in good.iter().enumerate().take(rec.frames()) {
            if f % step == 0
                && is_good
                && let (Some(feat), Some(rel)) = (
                    posture_feature(poses, reference, &bodies, f),
                    relative(rec, poses, reference, nr.marker, f),
                )
            {
                frames.push(f);
                features.push(feat);
                relative_mm.push(rel);
            }
            donors_before.push(frames.len() as u32);
        }
        if frames.is_empty() {
            return None;
        }
        let tree = match 6 * bodies.len() {
            6 => Tree::D6(build(&features)?),
            12 => Tree::D12(build(&features)?),
            _ => Tree::D18(build(&features)?),
        };
        let pp = &model.params.posture;
        let k = if pp.percentile_rule {
            ((frames.len() as f64 * pp.neighbour_percentile / 100.0).round() as usize).max(1)
        } else {
            pp.max_neighbours
        };
        Some(PostureIndex {
            reference,
            bodies,
            frames,
            relative_mm,
            tree,
            donors_before,
            k,
        })
    }

    /// Donors in frames `lo..hi`.
    fn donors_in(&self, lo: usize, hi: usize) -> usize {
        let hi = hi.min(self.donors_before.len() - 1);
        let lo = lo.min(hi);
        (self.donors_before[hi] - self.donors_before[lo]) as usize
    }

    /// The marker's estimated world position at frame `f`: the distance-weighted mean of its
    /// reference-frame position over the `k` donors nearest in posture, none of them in
    /// `excluded` (a frame range), mapped back through the reference body's pose at `f`.
    pub fn estimate(
        &self,
        poses: &[BodyPoses],
        f: usize,
        excluded: (usize, usize),
    ) -> Option<Point3<f64>> {
        let feat = posture_feature(poses, self.reference, &self.bodies, f)?;
        let n = (self.k + self.donors_in(excluded.0, excluded.1)).min(self.frames.len());
        let found = match &self.tree {
            Tree::D6(t) => query(t, &feat, n),
            Tree::D12(t) => query(t, &feat, n),
            Tree::D18(t) => query(t, &feat, n),
        };
        let (mut sum, mut wsum) = (Vector3::zeros(), 0.0);
        for (item, d2) in found
            .into_iter()
            .filter(|(i, _)| !(excluded.0..excluded.1).contains(&self.frames[*i]))
            .take(self.k)
        {
            let w = 1.0 / (d2.sqrt() + 1.0);
            sum += self.relative_mm[item].coords * w;
            wsum += w;
        }
        (wsum > 0.0).then(|| {
            poses[self.reference].world_from_body[f].map(|p| p * Point3::from(sum / wsum))
        })?
    }
}

/// The same-posture fill of one missing run `a..b` of marker `m`: each frame from the donors
/// nearest in posture outside the stage's own window around it (`exclude_window_s`) and
/// outside `exclude` (validation hides a gap and keeps its neighbourhood out of the donors),
/// then [`fill_run`]'s smoothing and blending. The estimator the stage applies to each gap.
pub fn fill_gap(
    rec: &Recording,
    poses: &[BodyPoses],
    index: &PostureIndex,
    m: MarkerIndex,
    run: (usize, usize),
    exclude: Option<(usize, usize)>,
    pp: &PostureParams,
) -> Vec<Option<Point3<f64>>> {
    let w = (pp.exclude_window_s * rec.rate_hz()).ceil() as usize;
    let estimate = |f: usize| {
        let own = (f.saturating_sub(w), f + w + 1);
        let ex = match exclude {
            Some((a, b)) => (a.min(own.0), b.max(own.1)),
            None => own,
        };
        index.estimate(poses, f, ex)
    };
    fill_run(rec, m, run, &estimate, pp.smooth_hz)
}

/// The donors of every non-rigid marker of the model, on the recording as it is (good frames
/// by [`classify`]); None where a marker has none.
pub fn indexes(
    rec: &Recording,
    model: &MarkerModel,
    poses: &[BodyPoses],
) -> Vec<Option<PostureIndex>> {
    let pp = &model.params.posture;
    model
        .non_rigid
        .iter()
        .map(|nr| {
            let (_, good) = classify(rec, nr, &model.params.distance, pp);
            PostureIndex::new(rec, model, poses, nr, &good)
        })
        .collect()
}

impl BlockStage for Posture {
    fn run(&self, rec: &mut Recording, cx: &BlockContext) -> Result<Box<dyn Report>, StageError> {
        let ran = NonRigidStages {
            posture: true,
            ..Default::default()
        };
        let model = cx.model;
        let pp = &model.params.posture;
        per_marker(
            rec,
            cx,
            ran,
            |_, _, _| Some(()),
            |rec, poses, _, nr, r| {
                let m = nr.marker;
                let (bad, good) = classify(rec, nr, &model.params.distance, pp);
                for (f, _) in bad.iter().enumerate().filter(|(_, b)| **b) {
                    rec.set(
                        f,
                        m,
                        [f32::NAN; 3],
                        Provenance::removed(FillMethod::SamePosture),
                    );
                    r.posture_bad += 1;
                }
                if let Some(index) = PostureIndex::new(rec, model, poses, nr, &good) {
                    r.posture_k = Some(index.k);
                    r.posture_filled += fill_runs(
                        rec,
                        m,
                        &|r, run| fill_gap(r, poses, &index, m, run, None, pp),
                        Provenance::filled(FillMethod::SamePosture),
                    );
                }
            },
        )
    }
}
