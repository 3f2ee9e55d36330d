//! The PCA stage of non-rigid markers: every missing run of a non-rigid marker is filled by a
//! principal-component model of all markers in the reference body's frame (Federolf 2013;
//! Gløersen & Federolf 2016), from the markers present in each frame.

use crate::engine::bodies::BodyPoses;
use crate::engine::nonrigid::{NonRigidStages, fill_run, fill_runs, per_marker, runs_of};
use crate::engine::position;
use crate::engine::stage::{BlockContext, BlockStage, Report, Run, Stage, StageError};
use crate::model::stats::{HALF, valid_fraction};
use crate::model::{FillMethod, MarkerIndex, MarkerModel, Provenance, Recording};
use nalgebra::{DMatrix, DVector, Point3};
use rayon::prelude::*;
use std::collections::HashMap;

pub static STAGE: Stage = Stage {
    name: "pca",
    title: "non-rigid markers: gaps filled by a PCA of all markers",
    help: "Every missing run of a non-rigid marker is filled by a principal-component model of all markers (those with a value in at least half the frames) in the reference body's frame, from the markers present in each frame; low-passed at posture.smooth_hz and blended onto the measured ends. With the expected-error pass on (params.expected), every gap of 0.1 s or more of any marker is also offered a PCA over all markers, local in time, which the pass takes where its reruns say it errs less than the fill there (or where nothing filled).",
    writes: &[FillMethod::Pca, FillMethod::GlobalPca],
    params: &["posture", "expected"],
    report_key: "nonrigid",
    keeps_rigid: true,
    keeps_measured: true,
    run: Run::Block(&Pca),
};

struct Pca;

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

/// The body the PCA works in: the first non-rigid marker's first connecting body (the
/// torso).
pub fn reference_body(model: &MarkerModel) -> Option<usize> {
    model
        .non_rigid
        .first()
        .and_then(|n| n.bodies.first().copied())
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
        Self::with_reference(rec, poses, reference_body(model).unwrap_or(0))
    }

    /// [`PcaSums::new`] in the frame of rigid body `reference`.
    pub fn with_reference(
        rec: &Recording,
        poses: &[BodyPoses],
        reference: usize,
    ) -> Option<PcaSums> {
        if poses.len() <= reference || rec.frames() == 0 {
            return None;
        }
        let markers: Vec<MarkerIndex> = (0..rec.markers())
            .map(MarkerIndex)
            .filter(|&m| valid_fraction(rec, m) >= HALF)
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
        self.model_keeping(PCA_VARIANCE)
    }

    /// [`PcaSums::model`] keeping the components that explain `variance` (a share).
    pub fn model_keeping(&self, variance: f64) -> Option<PcaModel> {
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
            if total <= 0.0 || acc / total >= variance {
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

/// The PCA fill of one missing run `a..b` of marker `m` (column `j` of `pca`): each frame
/// from the covered markers present there (one projector per pattern of present markers, as
/// `projectors` holds them), then [`fill_run`]'s smoothing and blending. The estimator the
/// stage applies to each gap; validation hands it a model without the hidden gap's frames.
#[allow(clippy::too_many_arguments)]
pub fn fill_gap(
    rec: &Recording,
    poses: &[BodyPoses],
    pca: &PcaModel,
    projectors: &HashMap<u64, DMatrix<f64>>,
    m: MarkerIndex,
    j: usize,
    run: (usize, usize),
    smooth_hz: f64,
) -> Vec<Option<Point3<f64>>> {
    let estimate = |f: usize| {
        let mask = pca.observed_mask(rec, f) & !(1 << j);
        pca.apply(rec, poses, f, mask, j, projectors.get(&mask)?)
    };
    fill_run(rec, m, run, &estimate, smooth_hz)
}

/// The projectors [`fill_gap`] needs for the runs `runs` of column `j`: one per pattern of
/// present markers in the runs and at their ends.
pub fn projectors(
    rec: &Recording,
    pca: &PcaModel,
    j: usize,
    runs: &[(usize, usize)],
) -> HashMap<u64, DMatrix<f64>> {
    let mut patterns: Vec<u64> = runs
        .iter()
        .flat_map(|&(a, b)| a.saturating_sub(1)..(b + 1).min(rec.frames()))
        .map(|f| pca.observed_mask(rec, f) & !(1 << j))
        .collect();
    patterns.sort_unstable();
    patterns.dedup();
    patterns
        .par_iter()
        .filter_map(|&mask| Some((mask, pca.projector(mask, j)?)))
        .collect()
}

impl BlockStage for Pca {
    fn run(&self, rec: &mut Recording, cx: &BlockContext) -> Result<Box<dyn Report>, StageError> {
        let ran = NonRigidStages {
            pca: true,
            ..Default::default()
        };
        let model = cx.model;
        let smooth_hz = model.params.posture.smooth_hz;
        per_marker(
            rec,
            cx,
            ran,
            |rec, poses, report| {
                let pca = PcaSums::new(rec, model, poses)
                    .and_then(|s| s.model())
                    .filter(|p| p.markers.len() <= 64)?;
                report.pca_components = Some(pca.components());
                Some(pca)
            },
            |rec, poses, pca, nr, r| {
                let m = nr.marker;
                let Some(j) = pca.markers.iter().position(|&x| x == m) else {
                    return;
                };
                let projectors = projectors(rec, pca, j, &runs_of(rec, m));
                r.pca_filled += fill_runs(
                    rec,
                    m,
                    &|r, run| fill_gap(r, poses, pca, &projectors, m, j, run, smooth_hz),
                    Provenance::filled(FillMethod::Pca),
                );
            },
        )
    }
}
