//! Rigid-body correction within one block: per body, a template from the block itself; in every
//! frame with enough markers, the rigid fit fills the missing markers and replaces present ones
//! that sit far from the fitted template (LED jumps). Frames with too few markers, and fits
//! gated for near-collinear markers, are left for the temporal stages (and counted).

use super::rigid::{RigidFit, Template, build_template, fit_rigid};
use crate::model::stats::median;
use crate::model::{MarkerIndex, MarkerModel, Provenance, Recording, Stage};
use nalgebra::Point3;
use serde::Serialize;

/// Frames used to build a template at most (evenly spaced): the median needs no more, and it
/// keeps one hour at 480 Hz fast.
const TEMPLATE_FRAMES: usize = 20_000;
/// Alignment iterations of the template.
const TEMPLATE_ITERATIONS: usize = 3;

/// What the stage did to one rigid body.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct BodyReport {
    pub name: String,
    /// Per marker (model order within the body), the template's spread in mm.
    pub template_spread_mm: Vec<Option<f64>>,
    pub template_frames: usize,
    /// Share of frames with every marker of the body present, before and after.
    pub complete_before: f64,
    pub complete_after: f64,
    pub filled: usize,
    pub replaced: usize,
    /// Frames fitted (enough markers present and not gated).
    pub fitted_frames: usize,
    /// Frames whose present markers were too close to collinear to fit.
    pub gated_frames: usize,
    /// Frames with fewer markers present than a fit needs.
    pub too_few_frames: usize,
    /// Median RMS residual of the fits, mm.
    pub median_fit_rms_mm: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct WithinReport {
    pub bodies: Vec<BodyReport>,
}

fn point(p: [f32; 3]) -> Point3<f64> {
    Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)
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

fn complete_share(rec: &Recording, markers: &[MarkerIndex]) -> f64 {
    if rec.frames() == 0 {
        return 0.0;
    }
    let n = (0..rec.frames())
        .filter(|&f| markers.iter().all(|&m| rec.is_valid(f, m)))
        .count();
    n as f64 / rec.frames() as f64
}

/// Runs the within-block rigid stage. `rec` must be in model order (see `io::bind`).
pub fn correct_within(rec: &Recording, model: &MarkerModel) -> (Recording, WithinReport) {
    let p = &model.params.rigid;
    let mut out = rec.clone();
    let mut report = WithinReport::default();
    for body in &model.rigid_bodies {
        let ms = &body.markers;
        let observed = |f: usize| -> Vec<Option<Point3<f64>>> {
            ms.iter()
                .map(|&m| {
                    rec.position_mm(f, m)
                        .filter(|_| rec.provenance(f, m).is_measured())
                        .map(point)
                })
                .collect()
        };
        let step = rec.frames().div_ceil(TEMPLATE_FRAMES).max(1);
        let sample: Vec<_> = (0..rec.frames()).step_by(step).map(observed).collect();
        let template: Template =
            build_template(&sample, p.template_min_markers, TEMPLATE_ITERATIONS);
        let mut br = BodyReport {
            name: body.name.clone(),
            template_spread_mm: template.spread_mm.clone(),
            template_frames: template.frames_used,
            complete_before: complete_share(rec, ms),
            ..Default::default()
        };
        let mut rms = Vec::new();
        for f in 0..rec.frames() {
            let obs = observed(f);
            let pairs: Vec<usize> = (0..ms.len())
                .filter(|&i| obs[i].is_some() && template.markers_in_body[i].is_some())
                .collect();
            if pairs.len() < p.fit_min_markers {
                br.too_few_frames += 1;
                continue;
            }
            let b: Vec<Point3<f64>> = pairs
                .iter()
                .filter_map(|&i| template.markers_in_body[i])
                .collect();
            let w: Vec<Point3<f64>> = pairs.iter().filter_map(|&i| obs[i]).collect();
            let Some((fit, keep)) = robust_fit(&b, &w, p.outlier_residual_mm, p.fit_min_markers)
            else {
                br.too_few_frames += 1;
                continue;
            };
            if fit.spread_mm < p.min_spread_mm {
                br.gated_frames += 1;
                continue;
            }
            br.fitted_frames += 1;
            rms.push(fit.rms_mm);
            for (k, &i) in pairs.iter().enumerate() {
                if !keep[k]
                    && let Some(t) = template.markers_in_body[i]
                {
                    let q = fit.world_from_body * t;
                    out.set(
                        f,
                        ms[i],
                        [q.x as f32, q.y as f32, q.z as f32],
                        Provenance::replaced(Stage::RigidWithin),
                    );
                    br.replaced += 1;
                }
            }
            for (i, &m) in ms.iter().enumerate() {
                if !rec.is_valid(f, m)
                    && let Some(t) = template.markers_in_body[i]
                {
                    let q = fit.world_from_body * t;
                    out.set(
                        f,
                        m,
                        [q.x as f32, q.y as f32, q.z as f32],
                        Provenance::filled(Stage::RigidWithin),
                    );
                    br.filled += 1;
                }
            }
        }
        br.median_fit_rms_mm = median(&mut rms);
        br.complete_after = complete_share(&out, ms);
        report.bodies.push(br);
    }
    (out, report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};

    fn errors_mm(
        out: &Recording,
        truth: &Recording,
        pick: impl Fn(Provenance) -> bool,
    ) -> Vec<f64> {
        let mut e = Vec::new();
        for f in 0..out.frames() {
            for m in 0..out.markers() {
                let mi = MarkerIndex(m);
                if pick(out.provenance(f, mi)) {
                    let (a, b) = (
                        out.position_mm(f, mi).unwrap(),
                        truth.position_mm(f, mi).unwrap(),
                    );
                    e.push(
                        (0..3)
                            .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                            .sum::<f64>()
                            .sqrt(),
                    );
                }
            }
        }
        e.sort_by(|a, b| a.total_cmp(b));
        e
    }

    #[test]
    fn fills_the_demo_close_to_the_truth_and_catches_jumps() {
        let demo = generate(&DemoConfig {
            seconds: 40.0,
            jumps_per_minute: 30.0,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let (out, report) = correct_within(&demo.recording, &model);
        let filled = errors_mm(&out, &demo.truth, |p| {
            p == Provenance::filled(Stage::RigidWithin)
        });
        assert!(filled.len() > 1000, "{} filled", filled.len());
        let median = filled[filled.len() / 2];
        let p90 = filled[filled.len() * 9 / 10];
        eprintln!(
            "rigid fill on the demo: {} samples, median {median:.2} mm, p90 {p90:.2} mm",
            filled.len()
        );
        assert!(
            median < 1.5 && p90 < 5.0,
            "filled: median {median:.2} mm, p90 {p90:.2} mm"
        );
        let replaced = errors_mm(&out, &demo.truth, |p| {
            p == Provenance::replaced(Stage::RigidWithin)
        });
        assert!(!replaced.is_empty());
        assert!(
            replaced[replaced.len() / 2] < 5.0,
            "replaced median {:.1} mm",
            replaced[replaced.len() / 2]
        );
        for b in &report.bodies {
            assert!(b.complete_after >= b.complete_before, "{}", b.name);
            assert!(
                b.template_spread_mm
                    .iter()
                    .all(|s| s.is_some_and(|s| s < 2.0)),
                "{}: {:?}",
                b.name,
                b.template_spread_mm
            );
        }
        let hand = report.bodies.iter().find(|b| b.name == "Hand").unwrap();
        assert!(
            hand.complete_after > hand.complete_before + 0.03,
            "{hand:?}"
        );
        // Nothing else changed: measured samples that were not replaced keep their values.
        for f in (0..out.frames()).step_by(13) {
            for m in 0..32 {
                let mi = MarkerIndex(m);
                if out.provenance(f, mi).is_measured() {
                    assert_eq!(out.position_mm(f, mi), demo.recording.position_mm(f, mi));
                }
            }
        }
        // Non-rigid markers are not touched by this stage.
        assert_eq!(
            crate::model::stats::dead_markers(&out),
            vec![MarkerIndex(21)],
            "the knee stays dead here"
        );
    }
}
