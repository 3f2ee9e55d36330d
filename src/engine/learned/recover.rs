//! Train a network on some frames, calibrate it where the target is seen, estimate it in
//! others: what the learned stage applies to a dead marker and what validation scores with
//! the target hidden.

use super::LearnedError;
use super::LearnedReport;
use super::mirror::{Geometry, Side, reflect, samples};
use super::network::{LearnedModel, PREDICT_CHUNK, train};
use crate::engine::bodies::BodyPoses;
use crate::model::marker_model::MirrorMap;
use crate::model::stats::median;
use crate::model::{MarkerModel, Recording};
use nalgebra::{Point3, Vector3};

/// World positions estimated per frame asked for (None where the inputs were missing).
pub type Estimates = Vec<Option<Point3<f64>>>;

/// How a learned recovery is trained and applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Recovery {
    /// Train on the source side, apply mirrored to the target side (the dead knee).
    Mirrored,
    /// Train on the target side's frames in `train` only, apply to the target side (an upper
    /// bound, for validation).
    SameSide,
}

/// One recording taking part in a learned recovery: its poses, the frames that train, those
/// that calibrate (where the target is measured), and those to estimate.
pub struct Part<'a> {
    pub rec: &'a Recording,
    pub poses: &'a [BodyPoses],
    pub train: &'a [usize],
    pub calibrate: &'a [usize],
    pub frames: &'a [usize],
}

/// Estimates the target side's target marker in `frames` with a network trained on
/// `train_frames` (source side for `Mirrored`, target side for `SameSide`). Returns the
/// estimates (world, mm), the training report and the network; calibration on frames in
/// `calibrate` where the target marker is measured (offset in the frame body's axes, median).
#[allow(clippy::too_many_arguments)]
pub fn recover(
    rec: &Recording,
    poses: &[BodyPoses],
    map: &MirrorMap,
    model: &MarkerModel,
    recovery: Recovery,
    train_frames: &[usize],
    calibrate: &[usize],
    frames: &[usize],
    seed: u64,
) -> Result<(Estimates, LearnedReport, LearnedModel), LearnedError> {
    let part = Part {
        rec,
        poses,
        train: train_frames,
        calibrate,
        frames,
    };
    let (mut est, report, net) = recover_parts(&[part], map, model, recovery, seed)?;
    Ok((est.pop().unwrap_or_default(), report, net))
}

/// [`recover`] over several recordings of one person (the blocks of a subject): one network
/// trained on all their training frames, one calibration over all their visible frames.
pub fn recover_parts(
    parts: &[Part],
    map: &MirrorMap,
    model: &MarkerModel,
    recovery: Recovery,
    seed: u64,
) -> Result<(Vec<Estimates>, LearnedReport, LearnedModel), LearnedError> {
    let geos: Vec<Geometry> = parts
        .iter()
        .map(|p| Geometry {
            rec: p.rec,
            poses: p.poses,
            map,
        })
        .collect();
    let t0 = std::time::Instant::now();
    let keep = model.params.learned.keep_percentile;
    let mirror = match recovery {
        Recovery::Mirrored => {
            let longest = (0..parts.len()).max_by_key(|&i| parts[i].rec.frames());
            let n = longest.and_then(|i| geos[i].lateral()).ok_or_else(|| {
                LearnedError::Data(format!(
                    "{}: the two origin markers are never seen together with the {} pose",
                    map.name, model.rigid_bodies[map.frame_body].name
                ))
            })?;
            Some(n)
        }
        Recovery::SameSide => None,
    };
    let side = if mirror.is_some() {
        Side::Source
    } else {
        Side::Target
    };
    // The network lives in the training side's frame: target-side inputs are reflected into
    // it, and its outputs back. Frames of later parts are numbered after the earlier ones, so
    // that the validation blocks of time stay blocks.
    let mut data = Vec::new();
    let mut offset_frames = 0;
    for (p, geo) in parts.iter().zip(&geos) {
        data.extend(
            samples(geo, side, p.train, keep)
                .into_iter()
                .map(|(f, x, y)| (f + offset_frames, x, y)),
        );
        offset_frames += p.rec.frames();
    }
    let rate = parts.first().map_or(1.0, |p| p.rec.rate_hz());
    let net = train(&data, rate, seed, model.params.learned.ensemble)?;
    let training_s = t0.elapsed().as_secs_f64();
    // Inputs on the target side, mirrored into the training side's frame when mirroring.
    let predict_at =
        |geo: &Geometry, fs: &[usize]| -> Result<Vec<Option<Vector3<f64>>>, LearnedError> {
            // The rows are built and predicted a chunk at a time (the network's own chunks:
            // the same rows together, so the same bits), not all of a recording's at once.
            let mut out = vec![None; fs.len()];
            let (mut at, mut rows): (Vec<usize>, Vec<Vec<f32>>) = (Vec::new(), Vec::new());
            let mut flush =
                |at: &mut Vec<usize>, rows: &mut Vec<Vec<f32>>| -> Result<(), LearnedError> {
                    for (i, p) in at.drain(..).zip(net.predict(rows)?) {
                        let v = Vector3::new(p[0], p[1], p[2]);
                        out[i] = Some(match mirror {
                            Some(n) => reflect(v, n),
                            None => v,
                        });
                    }
                    rows.clear();
                    Ok(())
                };
            for (i, &f) in fs.iter().enumerate() {
                let Some(x) = geo.inputs(f, Side::Target) else {
                    continue;
                };
                let x: Vec<Vector3<f64>> = match mirror {
                    Some(n) => x.into_iter().map(|v| reflect(v, n)).collect(),
                    None => x,
                };
                at.push(i);
                rows.push(
                    x.iter()
                        .flat_map(|v| [v.x as f32, v.y as f32, v.z as f32])
                        .collect(),
                );
                if rows.len() == PREDICT_CHUNK {
                    flush(&mut at, &mut rows)?;
                }
            }
            flush(&mut at, &mut rows)?;
            Ok(out)
        };
    // Calibration: the median offset measured - predicted where the target is visible.
    let mut d: [Vec<f64>; 3] = Default::default();
    let mut cal_frames = 0;
    for (p, geo) in parts.iter().zip(&geos) {
        let cal: Vec<usize> = p
            .calibrate
            .iter()
            .copied()
            .filter(|&f| p.rec.provenance(f, map.target.1).is_measured())
            .collect();
        cal_frames += cal.len();
        for (&f, pred) in cal.iter().zip(predict_at(geo, &cal)?) {
            if let (Some(pred), Some(t)) = (pred, geo.target(f, Side::Target)) {
                for k in 0..3 {
                    d[k].push(t[k] - pred[k]);
                }
            }
        }
    }
    let [x, y, z] = &mut d;
    let offset = match (median(x), median(y), median(z)) {
        (Some(x), Some(y), Some(z)) => Some(Vector3::new(x, y, z)),
        _ => None,
    };
    let mut estimates = Vec::with_capacity(parts.len());
    for (p, geo) in parts.iter().zip(&geos) {
        let preds = predict_at(geo, p.frames)?;
        estimates.push(
            p.frames
                .iter()
                .zip(preds)
                .map(|(&f, v)| {
                    geo.to_world(f, Side::Target, v? + offset.unwrap_or_else(Vector3::zeros))
                })
                .collect(),
        );
    }
    let report = LearnedReport {
        map: map.name.clone(),
        training_samples: net.samples,
        epochs: net.epochs,
        validation_loss: net.validation_loss as f64,
        validation_median_mm: net.validation_median_mm.map(f64::from),
        training_s,
        offset_mm: offset.map(|o| [o.x, o.y, o.z]),
        offset_frames: cal_frames,
        filled: 0,
        network: None,
    };
    Ok((estimates, report, net))
}
