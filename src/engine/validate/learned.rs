//! The learned scenarios: a mirror map's target hidden in the whole recording (or in the part
//! not used for training or calibration), recovered by the learned stage's own estimator
//! (`engine::learned::recover`), or from other recordings (people).

use super::aggregate::{distance_mm, row};
use super::{Method, Row, Scenario};
use crate::engine::bodies::all_body_poses;
use crate::engine::learned::{Donors, Part, Recovery, recover, recover_from_donors};
use crate::model::stats::{HALF, measured_fraction};
use crate::model::{MarkerModel, Recording};

/// Hides each mirror map's target in the whole recording (or in the part not used for
/// training or calibration) and recovers it with the learned methods.
pub(super) fn validate_learned(
    rec: &Recording,
    model: &MarkerModel,
    methods: &[Method],
    seed: u64,
    skipped: &mut Vec<String>,
) -> Vec<Row> {
    let mut rows = Vec::new();
    let n = rec.frames();
    for map in &model.mirrors {
        let target = map.target.1;
        if measured_fraction(rec, target) < HALF {
            let measured = (0..n)
                .filter(|&f| rec.provenance(f, target).is_measured())
                .count();
            skipped.push(format!(
                "{}: {} is measured in {measured} of {n} frames (less than half): no truth to compare with",
                map.name,
                model.label(target),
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
            let mut expected = Vec::new();
            for (train, calibrate, scored) in folds {
                let mut masked = rec.clone();
                for &f in &scored {
                    masked.set_missing(f, target);
                }
                let poses = all_body_poses(&masked, model);
                match recover(
                    &masked, &poses, map, model, recovery, &train, &calibrate, &scored, seed,
                ) {
                    Ok((est, report, _)) => {
                        expected.extend(report.validation_median_mm);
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
            let mut r = row(
                method,
                Scenario::Learned,
                model.label(target),
                rec.duration_s(),
                None,
                1,
                e,
                unfilled,
            );
            r.expected_mm = (!expected.is_empty())
                .then(|| expected.iter().sum::<f64>() / expected.len() as f64);
            rows.push(r);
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
    let mut rows = Vec::new();
    let n = rec.frames();
    let all: Vec<usize> = (0..n).collect();
    let mut masked = rec.clone();
    let donors = Donors::new(donors.to_vec(), model);
    for map in &model.mirrors {
        let target = map.target.1;
        if measured_fraction(rec, target) < HALF {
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
