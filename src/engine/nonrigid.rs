//! Non-rigid markers (between two rigid bodies: shoulder, elbow, wrist, knee): distance
//! outliers, same-posture interpolation and PCA reconstruction.
//!
//! Everything is done in the frame of a reference rigid body (the first body a non-rigid
//! marker names, the torso in both presets), where a joint marker's position depends on the
//! posture only, not on where the person walks.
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

use super::interp::{Interpolant, TemporalOptions, fill_gaps};
use super::rigid::Template;
use super::within::{FrameFit, SpreadTable, body_template, fit_frame};
use super::{position, positions};
use crate::model::marker_model::{NonRigidMarker, RigidParams};
use crate::model::stats::median;
use crate::model::{MarkerIndex, MarkerModel, Provenance, Recording, Stage};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{DMatrix, DVector, Isometry3, Point3, Vector3};
use rayon::prelude::*;
use serde::Serialize;
use std::num::NonZero;

/// Donor frames per second kept in the posture tree at most.
pub const DONOR_RATE_HZ: f64 = 60.0;

/// A rigid body's pose in every frame (from its valid samples, filled ones included).
#[derive(Clone, Debug)]
pub struct BodyPoses {
    pub template: Template,
    pub world_from_body: Vec<Option<Isometry3<f64>>>,
}

/// Fits every frame of a body on its valid samples.
pub fn body_poses(rec: &Recording, ms: &[MarkerIndex], p: &RigidParams) -> BodyPoses {
    let template = body_template(rec, ms, p, &|_| false);
    let spreads = SpreadTable::new(&template);
    let world_from_body = (0..rec.frames())
        .into_par_iter()
        .map(
            |f| match fit_frame(&positions(rec, ms, f), &template, &spreads, p) {
                FrameFit::Fitted {
                    world_from_body, ..
                } => Some(world_from_body),
                _ => None,
            },
        )
        .collect();
    BodyPoses {
        template,
        world_from_body,
    }
}

/// Poses of every rigid body of the model.
pub fn all_body_poses(rec: &Recording, model: &MarkerModel) -> Vec<BodyPoses> {
    model
        .rigid_bodies
        .iter()
        .map(|b| body_poses(rec, &b.markers, &model.params.rigid))
        .collect()
}

fn centroid(t: &Template) -> Option<Point3<f64>> {
    let pts: Vec<&Point3<f64>> = t.markers_in_body.iter().flatten().collect();
    (!pts.is_empty()).then(|| {
        Point3::from(pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / pts.len() as f64)
    })
}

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

/// Which frames of a non-rigid marker are bad (z-score of the geometric-mean distance above
/// `z_bad`) and which good (measured, below the `good_percentile` of that distance).
pub fn classify(
    rec: &Recording,
    nr: &NonRigidMarker,
    z_bad: f64,
    good_percentile: f64,
) -> (Vec<bool>, Vec<bool>) {
    let g = neighbour_distance(rec, nr);
    let values: Vec<f64> = g.iter().flatten().copied().collect();
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    let mut sorted = values.clone();
    sorted.sort_by(f64::total_cmp);
    let limit = sorted
        .get(((sorted.len().saturating_sub(1)) as f64 * good_percentile / 100.0).round() as usize)
        .copied()
        .unwrap_or(f64::INFINITY);
    let bad = g
        .iter()
        .map(|v| v.is_some_and(|v| sd > 0.0 && (v - mean) / sd > z_bad))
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

/// A PCA model of all markers' positions in the reference body's frame (Federolf 2013;
/// Gløersen & Federolf 2016): mean, principal axes and the columns (markers) it covers.
pub struct PcaModel {
    pub markers: Vec<MarkerIndex>,
    reference: usize,
    mean: DVector<f64>,
    /// Principal axes kept, as columns.
    axes: DMatrix<f64>,
}

/// Sums over frames from which a mean and covariance follow (so that a window of frames can
/// be taken out exactly, for validation without leakage).
#[derive(Clone)]
pub struct PcaSums {
    pub markers: Vec<MarkerIndex>,
    reference: usize,
    n: f64,
    sum: DVector<f64>,
    outer: DMatrix<f64>,
    /// Frames whose rows entered the sums.
    pub rows: Vec<usize>,
}

/// Frames used for the PCA sums at most (evenly spaced complete frames).
const PCA_FRAMES: usize = 50_000;
/// Share of the variance the kept components explain.
const PCA_VARIANCE: f64 = 0.995;

fn pca_row(
    rec: &Recording,
    poses: &[BodyPoses],
    reference: usize,
    markers: &[MarkerIndex],
    f: usize,
) -> Option<Vec<Option<f64>>> {
    let ref_from_world = poses[reference].world_from_body[f]?.inverse();
    let mut row = Vec::with_capacity(3 * markers.len());
    for &m in markers {
        match position(rec, f, m) {
            Some(p) => {
                let r = ref_from_world * p;
                row.extend([Some(r.x), Some(r.y), Some(r.z)]);
            }
            None => row.extend([None, None, None]),
        }
    }
    Some(row)
}

impl PcaSums {
    /// Sums over the complete frames (every covered marker valid). Markers valid in less than
    /// half the frames are not covered (a dead marker has nothing to learn from).
    pub fn new(rec: &Recording, model: &MarkerModel, poses: &[BodyPoses]) -> Option<PcaSums> {
        let reference = model
            .non_rigid
            .first()
            .and_then(|n| n.bodies.first().copied())
            .unwrap_or(0);
        if poses.len() <= reference || rec.frames() == 0 {
            return None;
        }
        let markers: Vec<MarkerIndex> = (0..rec.markers())
            .map(MarkerIndex)
            .filter(|&m| {
                (0..rec.frames()).filter(|&f| rec.is_valid(f, m)).count() * 2 >= rec.frames()
            })
            .collect();
        let d = 3 * markers.len();
        if d == 0 {
            return None;
        }
        let complete: Vec<usize> = (0..rec.frames())
            .filter(|&f| {
                markers.iter().all(|&m| rec.is_valid(f, m))
                    && poses[reference].world_from_body[f].is_some()
            })
            .collect();
        let step = complete.len().div_ceil(PCA_FRAMES).max(1);
        let rows: Vec<usize> = complete.into_iter().step_by(step).collect();
        let mut s = PcaSums {
            markers,
            reference,
            n: 0.0,
            sum: DVector::zeros(d),
            outer: DMatrix::zeros(d, d),
            rows: Vec::new(),
        };
        for &f in &rows {
            s.add(rec, poses, f, 1.0);
        }
        s.rows = rows;
        Some(s)
    }

    fn add(&mut self, rec: &Recording, poses: &[BodyPoses], f: usize, sign: f64) {
        if let Some(row) = pca_row(rec, poses, self.reference, &self.markers, f) {
            let x = DVector::from_iterator(row.len(), row.into_iter().map(|v| v.unwrap_or(0.0)));
            self.n += sign;
            self.sum += &x * sign;
            self.outer.ger(sign, &x, &x, 1.0);
        }
    }

    /// The sums without the rows in `lo..hi`.
    pub fn without(&self, rec: &Recording, poses: &[BodyPoses], lo: usize, hi: usize) -> PcaSums {
        let mut s = self.clone();
        for &f in self.rows.iter().filter(|&&f| (lo..hi).contains(&f)) {
            s.add(rec, poses, f, -1.0);
        }
        s
    }

    /// The PCA model, or None with too few rows.
    pub fn model(&self) -> Option<PcaModel> {
        let d = self.sum.len();
        if self.n < (d as f64).max(10.0) {
            return None;
        }
        let mean = &self.sum / self.n;
        let mut cov = &self.outer / self.n - &mean * mean.transpose();
        cov = (&cov + cov.transpose()) * 0.5;
        let eig = cov.symmetric_eigen();
        let mut order: Vec<usize> = (0..d).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let total: f64 = eig.eigenvalues.iter().map(|v| v.max(0.0)).sum();
        let mut kept = Vec::new();
        let mut acc = 0.0;
        for &i in &order {
            kept.push(i);
            acc += eig.eigenvalues[i].max(0.0);
            if total <= 0.0 || acc / total >= PCA_VARIANCE {
                break;
            }
        }
        let axes = DMatrix::from_fn(d, kept.len(), |r, c| eig.eigenvectors[(r, kept[c])]);
        Some(PcaModel {
            markers: self.markers.clone(),
            reference: self.reference,
            mean,
            axes,
        })
    }
}

impl PcaModel {
    /// Principal components kept.
    pub fn components(&self) -> usize {
        self.axes.ncols()
    }

    /// The linear map from the observed coordinates (markers whose bit is set in `observed`,
    /// by position in `markers`; at most 64 markers) to marker `target`'s three coordinates,
    /// both centred on the mean: `x_target - mean = P (x_observed - mean)`.
    pub fn projector(&self, observed: u64, target: usize) -> Option<DMatrix<f64>> {
        let rows: Vec<usize> = (0..self.markers.len())
            .filter(|&j| j != target && observed & (1 << j) != 0)
            .flat_map(|j| [3 * j, 3 * j + 1, 3 * j + 2])
            .collect();
        let k = self.axes.ncols().min(rows.len().saturating_sub(1));
        if k == 0 {
            return None;
        }
        let a = DMatrix::from_fn(rows.len(), k, |r, c| self.axes[(rows[r], c)]);
        let ata = a.transpose() * &a + DMatrix::identity(k, k) * 1e-6;
        let scores_from_obs = ata.cholesky()?.solve(&a.transpose());
        let vt = DMatrix::from_fn(3, k, |r, c| self.axes[(3 * target + r, c)]);
        Some(vt * scores_from_obs)
    }

    /// Applies a [`PcaModel::projector`] at frame `f`.
    pub fn apply(
        &self,
        rec: &Recording,
        poses: &[BodyPoses],
        f: usize,
        observed: u64,
        target: usize,
        projector: &DMatrix<f64>,
    ) -> Option<Point3<f64>> {
        let row = pca_row(rec, poses, self.reference, &self.markers, f)?;
        let y: Vec<f64> = (0..self.markers.len())
            .filter(|&j| j != target && observed & (1 << j) != 0)
            .flat_map(|j| [3 * j, 3 * j + 1, 3 * j + 2])
            .map(|i| row[i].unwrap_or(0.0) - self.mean[i])
            .collect();
        if y.len() != projector.ncols() {
            return None;
        }
        let d = projector * DVector::from_vec(y);
        let p = Point3::new(
            self.mean[3 * target] + d[0],
            self.mean[3 * target + 1] + d[1],
            self.mean[3 * target + 2] + d[2],
        );
        Some(poses[self.reference].world_from_body[f]? * p)
    }

    /// Which of the covered markers are valid at `f`, as bits.
    pub fn observed_mask(&self, rec: &Recording, f: usize) -> u64 {
        self.markers
            .iter()
            .enumerate()
            .filter(|(_, m)| rec.is_valid(f, **m))
            .fold(0, |acc, (j, _)| acc | (1 << j))
    }

    /// Reconstructs frame `f`: the world positions of the covered markers that `missing`
    /// selects (by position in `markers`), from the others present there.
    pub fn reconstruct(
        &self,
        rec: &Recording,
        poses: &[BodyPoses],
        f: usize,
        missing: &[bool],
    ) -> Option<Vec<Option<Point3<f64>>>> {
        let row = pca_row(rec, poses, self.reference, &self.markers, f)?;
        let observed: Vec<usize> = (0..row.len())
            .filter(|&i| row[i].is_some() && !missing[i / 3])
            .collect();
        let k = self.axes.ncols().min(observed.len().saturating_sub(1));
        if k == 0 {
            return None;
        }
        let a = DMatrix::from_fn(observed.len(), k, |r, c| self.axes[(observed[r], c)]);
        let y = DVector::from_iterator(
            observed.len(),
            observed
                .iter()
                .map(|&i| row[i].unwrap_or(0.0) - self.mean[i]),
        );
        // Ridge-regularised least squares for the component scores.
        let ata = a.transpose() * &a + DMatrix::identity(k, k) * 1e-6;
        let c = ata.cholesky()?.solve(&(a.transpose() * y));
        let world_from_ref = poses[self.reference].world_from_body[f]?;
        Some(
            (0..self.markers.len())
                .map(|j| {
                    missing[j].then(|| {
                        let v: Vec<f64> = (0..3)
                            .map(|x| {
                                let i = 3 * j + x;
                                self.mean[i] + (0..k).map(|q| self.axes[(i, q)] * c[q]).sum::<f64>()
                            })
                            .collect();
                        world_from_ref * Point3::new(v[0], v[1], v[2])
                    })
                })
                .collect(),
        )
    }
}

/// The median distance of a marker to a body's centroid, and the per-frame distances.
pub fn body_distance(
    rec: &Recording,
    poses: &BodyPoses,
    m: MarkerIndex,
) -> (Vec<Option<f64>>, Option<f64>) {
    let c = centroid(&poses.template);
    let d: Vec<Option<f64>> = (0..rec.frames())
        .map(|f| {
            let p = rec.position_mm(f, m)?;
            let q = poses.world_from_body[f]? * c?;
            Some(
                ((p[0] as f64 - q.x).powi(2)
                    + (p[1] as f64 - q.y).powi(2)
                    + (p[2] as f64 - q.z).powi(2))
                .sqrt(),
            )
        })
        .collect();
    let mut v: Vec<f64> = d.iter().flatten().copied().collect();
    let med = median(&mut v);
    (d, med)
}

// ---------------------------------------------------------------------------------------------
// The stages over a recording

/// Which non-rigid methods to run (in this order).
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

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct NonRigidReport {
    pub markers: Vec<NonRigidMarkerReport>,
    /// Principal components kept by the PCA stage, if it ran.
    pub pca_components: Option<usize>,
}

fn missing_count(rec: &Recording, m: MarkerIndex) -> usize {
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

/// Writes a run's estimates blended onto its ends ([`blend_run`]). Returns the samples
/// written.
fn write_blended(
    rec: &mut Recording,
    m: MarkerIndex,
    run: (usize, usize),
    estimate: &RunEstimate,
    provenance: Provenance,
) -> usize {
    let mut n = 0;
    for (j, p) in blend_run(rec, m, run, estimate).into_iter().enumerate() {
        if let Some(p) = p {
            rec.set(
                run.0 + j,
                m,
                [p.x as f32, p.y as f32, p.z as f32],
                provenance,
            );
            n += 1;
        }
    }
    n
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
fn runs_of(rec: &Recording, m: MarkerIndex) -> Vec<(usize, usize)> {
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

/// Estimates over each run and at its two end frames, by `estimate(frame)`, in parallel.
fn estimate_runs(
    runs: &[(usize, usize)],
    frames: usize,
    estimate: &(dyn Fn(usize) -> Option<Point3<f64>> + Sync),
) -> Vec<RunEstimate> {
    runs.par_iter()
        .map(|&(a, b)| {
            let est = (a..b).into_par_iter().map(estimate).collect();
            let left = a.checked_sub(1).and_then(estimate);
            let right = (b < frames).then(|| estimate(b)).flatten();
            (est, left, right)
        })
        .collect()
}

/// Runs the non-rigid stages on a recording in model order (after the rigid stages).
pub fn correct_nonrigid(
    rec: &Recording,
    model: &MarkerModel,
    stages: NonRigidStages,
) -> (Recording, NonRigidReport) {
    let mut out = rec.clone();
    let mut report = NonRigidReport::default();
    if model.non_rigid.is_empty() || rec.frames() == 0 {
        return (out, report);
    }
    let poses = all_body_poses(rec, model);
    let rate = rec.rate_hz();
    for nr in &model.non_rigid {
        let m = nr.marker;
        let mut r = NonRigidMarkerReport {
            marker: m.one_based(),
            label: model.label(m),
            missing_before: missing_count(&out, m),
            ..Default::default()
        };
        if stages.outlier {
            let dp = &model.params.distance;
            let mut bad = vec![false; rec.frames()];
            for &b in &nr.bodies {
                let (d, med) = body_distance(&out, &poses[b], m);
                if let Some(med) = med {
                    for (f, d) in d.iter().enumerate() {
                        if d.is_some_and(|d| d > dp.outlier_factor * med) {
                            bad[f] = true;
                        }
                    }
                }
            }
            for (f, _) in bad.iter().enumerate().filter(|(_, b)| **b) {
                out.set(
                    f,
                    m,
                    [f32::NAN; 3],
                    Provenance::removed(Stage::DistanceOutlier),
                );
                r.distance_outliers += 1;
            }
            let series: Vec<Option<[f64; 3]>> = (0..out.frames())
                .map(|f| position(&out, f, m).map(|p| [p.x, p.y, p.z]))
                .collect();
            let opts = TemporalOptions {
                interpolant: Interpolant::Spline,
                max_gap_s: dp.max_spline_gap_s,
                lowpass_hz: 0.0,
                ..Default::default()
            };
            let (fills, _) = fill_gaps(&series, rate, &opts);
            for (f, p) in fills {
                out.set(
                    f,
                    m,
                    [p[0] as f32, p[1] as f32, p[2] as f32],
                    Provenance::filled(Stage::Spline),
                );
                r.spline_filled += 1;
            }
        }
        if stages.posture {
            let pp = &model.params.posture;
            let (bad, good) = classify(&out, nr, pp.z_bad, pp.good_percentile);
            for (f, _) in bad.iter().enumerate().filter(|(_, b)| **b) {
                out.set(f, m, [f32::NAN; 3], Provenance::removed(Stage::SamePosture));
                r.posture_bad += 1;
            }
            if let Some(index) = PostureIndex::new(&out, model, &poses, nr, &good) {
                r.posture_k = Some(index.k);
                let w = (pp.exclude_window_s * rate).ceil() as usize;
                let runs = runs_of(&out, m);
                let mut estimates = estimate_runs(&runs, out.frames(), &|f| {
                    index.estimate(&poses, f, (f.saturating_sub(w), f + w + 1))
                });
                for e in &mut estimates {
                    smooth_run(e, rate, pp.smooth_hz);
                }
                for (&run, e) in runs.iter().zip(&estimates) {
                    r.posture_filled +=
                        write_blended(&mut out, m, run, e, Provenance::filled(Stage::SamePosture));
                }
            }
        }
        report.markers.push(r);
    }
    if stages.pca
        && let Some(pca) = PcaSums::new(&out, model, &poses)
            .and_then(|s| s.model())
            .filter(|p| p.markers.len() <= 64)
    {
        report.pca_components = Some(pca.components());
        for (i, nr) in model.non_rigid.iter().enumerate() {
            let m = nr.marker;
            let Some(j) = pca.markers.iter().position(|&x| x == m) else {
                continue;
            };
            let runs = runs_of(&out, m);
            // One projector per pattern of present markers (patterns repeat over frames).
            let frames: Vec<usize> = runs
                .iter()
                .flat_map(|&(a, b)| a.saturating_sub(1)..(b + 1).min(out.frames()))
                .collect();
            let mut patterns: Vec<u64> = frames
                .iter()
                .map(|&f| pca.observed_mask(&out, f) & !(1 << j))
                .collect();
            patterns.sort_unstable();
            patterns.dedup();
            let projectors: std::collections::HashMap<u64, DMatrix<f64>> = patterns
                .par_iter()
                .filter_map(|&mask| Some((mask, pca.projector(mask, j)?)))
                .collect();
            let mut estimates = estimate_runs(&runs, out.frames(), &|f| {
                let mask = pca.observed_mask(&out, f) & !(1 << j);
                pca.apply(&out, &poses, f, mask, j, projectors.get(&mask)?)
            });
            for e in &mut estimates {
                smooth_run(e, rate, model.params.posture.smooth_hz);
            }
            for (&run, e) in runs.iter().zip(&estimates) {
                report.markers[i].pca_filled +=
                    write_blended(&mut out, m, run, e, Provenance::filled(Stage::Pca));
            }
        }
    }
    for (i, nr) in model.non_rigid.iter().enumerate() {
        report.markers[i].missing_after = missing_count(&out, nr.marker);
    }
    (out, report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};
    use crate::engine::within::correct_within;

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
        let stages = NonRigidStages {
            outlier: true,
            posture: true,
            pca: true,
        };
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
            correct_nonrigid(&rigid, &model, stages).0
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
        let (rigid, _) = correct_within(&demo.recording, &model);
        let all = NonRigidStages {
            outlier: true,
            posture: true,
            pca: true,
        };
        let (out, report) = correct_nonrigid(&rigid, &model, all);
        let mut by_stage: Vec<(Stage, Vec<f64>)> = [Stage::Spline, Stage::SamePosture, Stage::Pca]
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
        // Every LED jump on a non-rigid marker that the demo made is caught by one check.
        let jumps_caught = flagged_measured.iter().filter(|&&e| e > 50.0).count();
        let jumps = (0..rigid.frames())
            .flat_map(|f| model.non_rigid.iter().map(move |nr| (f, nr.marker)))
            .filter(|&(f, m)| {
                rigid.provenance(f, m).is_measured()
                    && error_mm(
                        rigid.position_mm(f, m).unwrap(),
                        demo.truth.position_mm(f, m).unwrap(),
                    ) > 50.0
            })
            .count();
        eprintln!(
            "LED jumps on non-rigid markers: {jumps} samples, {jumps_caught} caught; {} measured samples replaced in all",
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
