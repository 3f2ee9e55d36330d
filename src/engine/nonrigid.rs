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

use super::rigid::Template;
use super::within::{FrameFit, SpreadTable, body_template, fit_frame};
use crate::model::marker_model::{NonRigidMarker, RigidParams};
use crate::model::stats::median;
use crate::model::{MarkerIndex, MarkerModel, Recording};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{DMatrix, DVector, Isometry3, Point3, Vector3};
use rayon::prelude::*;
use std::num::NonZero;

/// Donor frames per second kept in the posture tree at most.
pub const DONOR_RATE_HZ: f64 = 60.0;

/// A rigid body's pose in every frame (from its valid samples, filled ones included).
#[derive(Clone, Debug)]
pub struct BodyPoses {
    pub template: Template,
    pub world_from_body: Vec<Option<Isometry3<f64>>>,
}

fn valid_points(rec: &Recording, ms: &[MarkerIndex], f: usize) -> Vec<Option<Point3<f64>>> {
    ms.iter()
        .map(|&m| {
            rec.position_mm(f, m)
                .map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        })
        .collect()
}

/// Fits every frame of a body on its valid samples.
pub fn body_poses(rec: &Recording, ms: &[MarkerIndex], p: &RigidParams) -> BodyPoses {
    let template = body_template(rec, ms, p, &|_| false);
    let spreads = SpreadTable::new(&template);
    let world_from_body = (0..rec.frames())
        .into_par_iter()
        .map(
            |f| match fit_frame(&valid_points(rec, ms, f), &template, &spreads, p) {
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
    let p = rec.position_mm(f, m)?;
    let pose = poses[reference].world_from_body[f]?;
    Some(pose.inverse() * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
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
        match rec.position_mm(f, m) {
            Some(p) => {
                let r = ref_from_world * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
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
