//! Rigid bodies in a recording: a body's template from a block's measured samples, the fit
//! of one frame (robust to LED jumps, gated on near-collinear markers), every frame's pose,
//! and the app's fitter for the axes triads. Shared by the stages, validation and the app.

use super::rigid::{RigidFit, Template, build_template, fit_rigid, spread_mm};
use super::{measured_position, positions};
use crate::model::marker_model::RigidParams;
use crate::model::{MarkerIndex, MarkerModel, Recording};
use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;

/// Frames used to build a template at most (evenly spaced): the median needs no more, and it
/// keeps one hour at 480 Hz fast.
const TEMPLATE_FRAMES: usize = 20_000;
/// Alignment iterations of the template.
const TEMPLATE_ITERATIONS: usize = 3;

/// The measured samples of a body's markers in frame `f` (filled or missing ones: None).
pub fn observed(rec: &Recording, ms: &[MarkerIndex], f: usize) -> Vec<Option<Point3<f64>>> {
    ms.iter().map(|&m| measured_position(rec, f, m)).collect()
}

/// A body's template from the recording's measured samples, leaving out the frames for which
/// `exclude` says so (the validation harness hides its gaps' neighbourhood this way).
pub fn body_template(
    rec: &Recording,
    ms: &[MarkerIndex],
    p: &RigidParams,
    exclude: &(dyn Fn(usize) -> bool + Sync),
) -> Template {
    body_template_from(rec, ms, p, exclude, TEMPLATE_FRAMES)
}

/// [`body_template`] from at most `max_frames` evenly spaced frames.
pub fn body_template_from(
    rec: &Recording,
    ms: &[MarkerIndex],
    p: &RigidParams,
    exclude: &(dyn Fn(usize) -> bool + Sync),
    max_frames: usize,
) -> Template {
    let step = rec.frames().div_ceil(max_frames.max(1)).max(1);
    let sample: Vec<_> = (0..rec.frames())
        .step_by(step)
        .filter(|&f| !exclude(f))
        .map(|f| observed(rec, ms, f))
        .collect();
    build_template(&sample, p.template_min_markers, TEMPLATE_ITERATIONS)
}

/// Fits with the worst markers left out while one sits farther than `limit_mm` and at least
/// `min_markers` remain. Returns the fit and which of the given pairs it kept.
fn robust_fit(
    body: &[Point3<f64>],
    world: &[Point3<f64>],
    limit_mm: f64,
    min_markers: usize,
) -> Option<(RigidFit, Vec<bool>)> {
    let mut keep = vec![true; body.len()];
    loop {
        let (b, w): (Vec<_>, Vec<_>) = body
            .iter()
            .zip(world)
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|((b, w), _)| (*b, *w))
            .unzip();
        let fit = fit_rigid(&b, &w)?;
        let worst = (0..body.len())
            .filter(|&i| keep[i])
            .map(|i| (i, (fit.world_from_body * body[i] - world[i]).norm()))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            Some((i, r)) if r > limit_mm && b.len() > min_markers => {
                // Leave out the marker whose removal fits the others best.
                let best = (0..body.len())
                    .filter(|&j| keep[j])
                    .filter_map(|j| {
                        let (bb, ww): (Vec<_>, Vec<_>) = (0..body.len())
                            .filter(|&x| keep[x] && x != j)
                            .map(|x| (body[x], world[x]))
                            .unzip();
                        fit_rigid(&bb, &ww).map(|f| (j, f.rms_mm))
                    })
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map_or(i, |(j, _)| j);
                keep[best] = false;
            }
            _ => return Some((fit, keep)),
        }
    }
}

/// The outcome of fitting one frame of one body.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FrameFit {
    Fitted {
        world_from_body: Isometry3<f64>,
        rms_mm: f64,
        /// Body-local markers present but left out as outliers (bit i: marker i).
        outliers: u64,
    },
    /// The present markers are too close to collinear.
    Gated,
    /// Fewer markers present than a fit needs.
    TooFew,
}

/// The spread (see [`spread_mm`]) of each subset of a template's markers, by bit mask, for
/// bodies of up to 12 markers; larger bodies compute it per frame.
pub struct SpreadTable {
    by_mask: Option<Vec<f64>>,
}

impl SpreadTable {
    pub fn new(template: &Template) -> Self {
        let k = template.markers_in_body.len();
        let by_mask = (k <= 12).then(|| {
            (0..1u64 << k)
                .map(|mask| {
                    let pts: Vec<Point3<f64>> = (0..k)
                        .filter(|&i| mask & (1 << i) != 0)
                        .filter_map(|i| template.markers_in_body[i])
                        .collect();
                    spread_mm(&pts)
                })
                .collect()
        });
        SpreadTable { by_mask }
    }

    fn get(&self, template: &Template, mask: u64) -> f64 {
        match &self.by_mask {
            Some(t) => t[mask as usize],
            None => {
                let pts: Vec<Point3<f64>> = (0..template.markers_in_body.len())
                    .filter(|&i| mask & (1 << i) != 0)
                    .filter_map(|i| template.markers_in_body[i])
                    .collect();
                spread_mm(&pts)
            }
        }
    }
}

/// Fits the template to one frame's observations (robustly, gated on conditioning).
pub fn fit_frame(
    obs: &[Option<Point3<f64>>],
    template: &Template,
    spreads: &SpreadTable,
    p: &RigidParams,
) -> FrameFit {
    let pairs: Vec<usize> = (0..obs.len())
        .filter(|&i| obs[i].is_some() && template.markers_in_body[i].is_some())
        .collect();
    if pairs.len() < p.fit_min_markers {
        return FrameFit::TooFew;
    }
    let b: Vec<Point3<f64>> = pairs
        .iter()
        .filter_map(|&i| template.markers_in_body[i])
        .collect();
    let w: Vec<Point3<f64>> = pairs.iter().filter_map(|&i| obs[i]).collect();
    let Some((fit, keep)) = robust_fit(&b, &w, p.outlier_residual_mm, p.fit_min_markers) else {
        return FrameFit::TooFew;
    };
    let (kept, outliers) = pairs
        .iter()
        .zip(&keep)
        .fold((0u64, 0u64), |(kept, out), (&i, &k)| {
            if k {
                (kept | (1 << i), out)
            } else {
                (kept, out | (1 << i))
            }
        });
    if spreads.get(template, kept) < p.min_spread_mm {
        return FrameFit::Gated;
    }
    FrameFit::Fitted {
        world_from_body: fit.world_from_body,
        rms_mm: fit.rms_mm,
        outliers,
    }
}

/// Every rigid body's template, ready to fit single frames: the viewport's axes triads.
pub struct BodyFitter {
    bodies: Vec<(Vec<MarkerIndex>, Template, SpreadTable)>,
    params: RigidParams,
}

impl BodyFitter {
    /// Templates from at most 2000 evenly spaced frames of `rec` (model order).
    pub fn new(rec: &Recording, model: &MarkerModel) -> BodyFitter {
        let p = &model.params.rigid;
        let bodies = model
            .rigid_bodies
            .iter()
            .map(|b| {
                let t = body_template_from(rec, &b.markers, p, &|_| false, 2000);
                let s = SpreadTable::new(&t);
                (b.markers.clone(), t, s)
            })
            .collect();
        BodyFitter {
            bodies,
            params: p.clone(),
        }
    }

    /// Each body's pose in frame `f` (None where it cannot be fitted).
    pub fn poses(&self, rec: &Recording, f: usize) -> Vec<Option<Isometry3<f64>>> {
        self.bodies
            .iter()
            .map(
                |(ms, t, s)| match fit_frame(&observed(rec, ms, f), t, s, &self.params) {
                    FrameFit::Fitted {
                        world_from_body, ..
                    } => Some(world_from_body),
                    _ => None,
                },
            )
            .collect()
    }
}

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

/// The centroid of a template's markers (body coordinates).
pub fn centroid(t: &Template) -> Option<Point3<f64>> {
    let pts: Vec<&Point3<f64>> = t.markers_in_body.iter().flatten().collect();
    (!pts.is_empty()).then(|| {
        Point3::from(pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / pts.len() as f64)
    })
}
