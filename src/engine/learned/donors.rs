//! Learning a target from other people whose target side is intact (for a person whose
//! target is dead in every recording): their vectors turned into this person's axes and
//! scaled to this person's size.

use super::LearnedError;
use super::LearnedReport;
use super::mirror::{Geometry, Side, samples};
use super::network::train;
use super::recover::{Estimates, Part};
use crate::engine::bodies::{BodyPoses, all_body_poses};
use crate::model::marker_model::MirrorMap;
use crate::model::stats::median;
use crate::model::{MarkerModel, Recording};
use nalgebra::{Point3, UnitQuaternion, Vector3};

/// A person's size for the learned stage: the median mean distance of the source side's
/// input markers from its origin (a leg length), mm.
pub fn side_size_mm(rec: &Recording, poses: &[BodyPoses], map: &MirrorMap) -> Option<f64> {
    let geo = Geometry { rec, poses, map };
    let step = (rec.frames() / 20_000).max(1);
    let mut d: Vec<f64> = (0..rec.frames())
        .step_by(step)
        .filter_map(|f| {
            let x = geo.inputs(f, Side::Source)?;
            Some(x.iter().map(|v| v.norm()).sum::<f64>() / x.len().max(1) as f64)
        })
        .collect();
    median(&mut d)
}

/// Other people's recordings to learn a target from, with their body poses (fitted once).
pub struct Donors<'a> {
    recs: Vec<&'a Recording>,
    poses: Vec<Vec<BodyPoses>>,
}

impl<'a> Donors<'a> {
    pub fn new(recs: Vec<&'a Recording>, model: &MarkerModel) -> Donors<'a> {
        let poses = recs.iter().map(|r| all_body_poses(r, model)).collect();
        Donors { recs, poses }
    }
}

/// Estimates the target side's target marker of one person from other people whose target
/// side is intact: a network trained on their target side (no mirroring), their vectors
/// scaled by the ratio of this person's size to theirs ([`side_size_mm`]). For a person whose
/// target is dead in every recording, with nothing to calibrate on.
pub fn recover_from_donors(
    target: &Part,
    donors: &Donors,
    map: &MirrorMap,
    model: &MarkerModel,
    seed: u64,
) -> Result<(Estimates, LearnedReport), LearnedError> {
    let (mut est, report) =
        recover_parts_from_donors(std::slice::from_ref(target), donors, map, model, seed)?;
    Ok((est.pop().unwrap_or_default(), report))
}

/// The rotation turning the frame-body axes of `from` onto those of `to` (each recording's
/// body frame comes from its own template, with its own arbitrary axes).
fn turn_between(from: &[BodyPoses], to: &[BodyPoses], body: usize) -> Option<UnitQuaternion<f64>> {
    let (a, b): (Vec<Point3<f64>>, Vec<Point3<f64>>) = from[body]
        .template
        .markers_in_body
        .iter()
        .zip(&to[body].template.markers_in_body)
        .filter_map(|(a, b)| Some(((*a)?, (*b)?)))
        .unzip();
    Some(
        crate::engine::rigid::fit_rigid(&a, &b)?
            .world_from_body
            .rotation,
    )
}

/// [`recover_from_donors`] for the blocks of one person: one network, trained in the axes
/// and at the size of the longest block, applied to every block (each turned onto it).
pub fn recover_parts_from_donors(
    targets: &[Part],
    donors: &Donors,
    map: &MirrorMap,
    model: &MarkerModel,
    seed: u64,
) -> Result<(Vec<Estimates>, LearnedReport), LearnedError> {
    let t0 = std::time::Instant::now();
    let keep = model.params.learned.keep_percentile;
    let reference = (0..targets.len())
        .max_by_key(|&i| targets[i].rec.frames())
        .ok_or_else(|| LearnedError::Data(format!("{}: no recording to fill", map.name)))?;
    let target = &targets[reference];
    let size = side_size_mm(target.rec, target.poses, map).ok_or_else(|| {
        LearnedError::Data(format!("{}: no frame gives the person's size", map.name))
    })?;
    let mut data = Vec::new();
    let mut offset_frames = 0;
    for (rec, poses) in donors.recs.iter().zip(&donors.poses) {
        let train: Vec<usize> = (0..rec.frames()).collect();
        let Some(donor_size) = side_size_mm(rec, poses, map) else {
            continue;
        };
        let Some(turn) = turn_between(poses, target.poses, map.frame_body) else {
            continue;
        };
        let scale = size / donor_size;
        let map_vec = |v: &[f32]| -> Vec<f32> {
            v.chunks(3)
                .flat_map(|c| {
                    let w = turn * Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64) * scale;
                    [w.x as f32, w.y as f32, w.z as f32]
                })
                .collect()
        };
        let geo = Geometry { rec, poses, map };
        data.extend(
            samples(&geo, Side::Target, &train, keep)
                .into_iter()
                .map(|(f, x, y)| {
                    let y2 = map_vec(&y);
                    (f + offset_frames, map_vec(&x), [y2[0], y2[1], y2[2]])
                }),
        );
        offset_frames += rec.frames();
    }
    let net = train(
        &data,
        target.rec.rate_hz(),
        seed,
        model.params.learned.ensemble,
    )?;
    let training_s = t0.elapsed().as_secs_f64();
    let mut out = Vec::with_capacity(targets.len());
    for part in targets {
        let geo = Geometry {
            rec: part.rec,
            poses: part.poses,
            map,
        };
        // This block's axes turned onto the reference block's, where the network lives.
        let turn = turn_between(part.poses, target.poses, map.frame_body);
        let rows: Vec<(usize, Vec<f32>)> = part
            .frames
            .iter()
            .enumerate()
            .filter_map(|(i, &f)| {
                let x = geo.inputs(f, Side::Target)?;
                Some((
                    i,
                    x.iter()
                        .flat_map(|v| {
                            let v = turn? * v;
                            Some([v.x as f32, v.y as f32, v.z as f32])
                        })
                        .flatten()
                        .collect::<Vec<f32>>(),
                ))
            })
            .filter(|(_, x)| x.len() == 3 * map.inputs.len())
            .collect();
        let preds = net.predict(&rows.iter().map(|r| r.1.clone()).collect::<Vec<_>>())?;
        let mut est: Estimates = vec![None; part.frames.len()];
        if let Some(turn) = turn {
            for ((i, _), p) in rows.iter().zip(preds) {
                est[*i] = geo.to_world(
                    part.frames[*i],
                    Side::Target,
                    turn.inverse() * Vector3::new(p[0], p[1], p[2]),
                );
            }
        }
        out.push(est);
    }
    Ok((
        out,
        LearnedReport {
            map: format!("{} (from other people)", map.name),
            training_samples: net.samples,
            epochs: net.epochs,
            validation_loss: net.validation_loss as f64,
            validation_median_mm: net.validation_median_mm.map(f64::from),
            training_s,
            offset_mm: None,
            offset_frames: 0,
            filled: 0,
            network: None,
        },
    ))
}
