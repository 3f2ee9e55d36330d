//! The outlier stage of non-rigid markers: a sample whose distance to what it is connected
//! to is off is removed (an LED jump), then gaps up to `distance.max_spline_gap_s` are
//! bridged by a natural cubic spline of the marker's own trajectory.
//!
//! Robust rule (the default): each connection (a connecting body's centroid, each of the two
//! neighbours) has its distance learned from the data, median and robust spread; only stable
//! connections (spread at most `distance.stable_ratio` of the distance: a shoulder to the
//! torso, a knee to the ankle) flag, when a sample lies outside the range the distance kept
//! on all but `distance.envelope_share` of its samples at each end by more than
//! `distance.robust_k` spreads and `distance.floor_mm` (a posture held for a while, as a
//! raised arm moves a shoulder marker towards the elbow, stays inside that range). A connection that follows the
//! posture (an elbow to the torso's centroid grows by half when the arm is raised) never
//! flags. Reference rule (`distance.rule = "reference"`): farther from a body's centroid than
//! `distance.outlier_factor` (1.5) times the median distance.

use crate::engine::bodies::{BodyPoses, centroid};
use crate::engine::interp::{Interpolant, TemporalOptions, fill_gaps};
use crate::engine::nonrigid::{NonRigidStages, per_marker};
use crate::engine::position;
use crate::engine::stage::{BlockContext, BlockStage, Report, Run, Stage, StageError};
use crate::model::marker_model::DistanceRule;
use crate::model::marker_model::{DistanceParams, NonRigidMarker};
use crate::model::stats::{Envelope, median};
use crate::model::{FillMethod, MarkerIndex, Provenance, Recording};
use rayon::prelude::*;

pub static STAGE: Stage = Stage {
    name: "outlier",
    title: "non-rigid markers: samples too far from a connecting body removed, short gaps bridged by spline",
    help: "A non-rigid marker's sample whose distance to a stable connection (a connecting body's centroid, a neighbour) lies outside the range that distance keeps by more than distance.robust_k robust standard deviations and distance.floor_mm is removed (distance.rule reference: farther from a body's centroid than distance.outlier_factor x the median); gaps up to distance.max_spline_gap_s are then bridged by a natural cubic spline of the marker's own trajectory.",
    writes: &[FillMethod::DistanceOutlier, FillMethod::Spline],
    params: &["distance"],
    report_key: "nonrigid",
    keeps_rigid: true,
    keeps_measured: false,
    run: Run::Block(&Outlier),
};

struct Outlier;

/// The distance between two markers per frame (None where either has no value).
pub fn marker_distance(rec: &Recording, a: MarkerIndex, b: MarkerIndex) -> Vec<Option<f64>> {
    (0..rec.frames())
        .into_par_iter()
        .map(|f| Some((position(rec, f, a)? - position(rec, f, b)?).norm()))
        .collect()
}

/// The median distance of a marker to a body's centroid, and the per-frame distances.
pub fn body_distance(
    rec: &Recording,
    poses: &BodyPoses,
    m: MarkerIndex,
) -> (Vec<Option<f64>>, Option<f64>) {
    let c = centroid(&poses.template);
    let d: Vec<Option<f64>> = (0..rec.frames())
        .into_par_iter()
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

/// The robust rule's learned distance of a connection; None when it has no values or is not
/// stable (a connection that follows the posture, an elbow to the torso, never flags). A
/// sample flags when `env.outside(x, dp.robust_k, dp.floor_mm)`.
pub fn stable_envelope(values: &[f64], dp: &DistanceParams) -> Option<Envelope> {
    Envelope::learn(values, dp.envelope_share).filter(|e| e.is_stable(dp.stable_ratio))
}

/// The samples of a non-rigid marker whose distances say they are wrong (see the module
/// notes for the two rules).
pub fn distance_outliers(
    rec: &Recording,
    poses: &[BodyPoses],
    nr: &NonRigidMarker,
    dp: &DistanceParams,
) -> Vec<bool> {
    let m = nr.marker;
    let mut bad = vec![false; rec.frames()];
    // The connections: each connecting body's centroid, and (robust rule) the two neighbours.
    let mut series: Vec<Vec<Option<f64>>> = nr
        .bodies
        .iter()
        .map(|&b| body_distance(rec, &poses[b], m).0)
        .collect();
    if dp.rule == DistanceRule::Robust {
        series.extend(nr.neighbours.iter().map(|&q| marker_distance(rec, m, q)));
    }
    for d in &series {
        let mut values: Vec<f64> = d.iter().flatten().copied().collect();
        let off: Box<dyn Fn(f64) -> bool> = match dp.rule {
            DistanceRule::Reference => {
                let Some(med) = median(&mut values) else {
                    continue;
                };
                let tol = dp.outlier_factor * med;
                Box::new(move |x| x > tol)
            }
            DistanceRule::Robust => {
                let Some(env) = stable_envelope(&values, dp) else {
                    continue;
                };
                let (k, floor) = (dp.robust_k, dp.floor_mm);
                Box::new(move |x| env.outside(x, k, floor))
            }
        };
        for (f, x) in d.iter().enumerate() {
            bad[f] |= x.is_some_and(&off);
        }
    }
    bad
}

impl BlockStage for Outlier {
    fn run(&self, rec: &mut Recording, cx: &BlockContext) -> Result<Box<dyn Report>, StageError> {
        let ran = NonRigidStages {
            outlier: true,
            ..Default::default()
        };
        let dp = &cx.model.params.distance;
        per_marker(
            rec,
            cx,
            ran,
            |_, _, _| Some(()),
            |rec, poses, _, nr, r| {
                let m = nr.marker;
                let bad = distance_outliers(rec, poses, nr, dp);
                for (f, _) in bad.iter().enumerate().filter(|(_, b)| **b) {
                    rec.set(
                        f,
                        m,
                        [f32::NAN; 3],
                        Provenance::removed(FillMethod::DistanceOutlier),
                    );
                    r.distance_outliers += 1;
                }
                let series: Vec<Option<[f64; 3]>> = (0..rec.frames())
                    .map(|f| position(rec, f, m).map(|p| [p.x, p.y, p.z]))
                    .collect();
                let opts = TemporalOptions {
                    interpolant: Interpolant::Spline,
                    max_gap_s: dp.max_spline_gap_s,
                    lowpass_hz: 0.0,
                    ..Default::default()
                };
                let (fills, _) = fill_gaps(&series, rec.rate_hz(), &opts);
                for (f, p) in fills {
                    rec.set(
                        f,
                        m,
                        [p[0] as f32, p[1] as f32, p[2] as f32],
                        Provenance::filled(FillMethod::Spline),
                    );
                    r.spline_filled += 1;
                }
            },
        )
    }
}
