//! Rigid-body correction of markers dead in a whole block: the template of the missing
//! markers comes from the subject's other blocks (between blocks, a rigid alignment: the same
//! person) or from other subjects (across subjects, a similarity alignment: bodies differ in
//! size, and the scale found is reported). Only the dead markers' missing samples are filled;
//! everything else is left to the within-block stage.

use crate::engine::bodies::{FrameFit, SpreadTable, body_template, fit_frame, observed};
use crate::engine::rigid::{Template, fit_rigid, fit_similarity};
use crate::engine::stage::{BlockAt, Grouped, Report, Run, Scope, Section, Stage, same};
use crate::model::marker_model::RigidParams;
use crate::model::stats::{complete_share, is_dead, measured_fraction, median};
use crate::model::{FillMethod, MarkerIndex, MarkerModel, Provenance, Recording};
use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub static BETWEEN: Stage = Stage {
    name: "between",
    title: "rigid bodies between the blocks of a subject: dead markers from the other blocks",
    help: "A marker measured in less than rigid.dead_fraction of a block's frames takes its place in its body from the subject's other blocks (their templates aligned rigidly onto this block's); only its missing samples are filled.",
    writes: &[FillMethod::RigidBetween],
    params: &["rigid"],
    report_key: "between",
    keeps_rigid: false,
    keeps_measured: true,
    run: Run::Grouped(&Between),
};

pub static ACROSS: Stage = Stage {
    name: "across",
    title: "rigid bodies across subjects: markers dead in every block of a subject from other subjects",
    help: "A marker dead in every block of a subject takes its place in its body from the other subjects' templates, aligned with a similarity transform (people differ in size; the scale is reported).",
    writes: &[FillMethod::RigidAcross],
    params: &["rigid"],
    report_key: "across",
    keeps_rigid: false,
    keeps_measured: true,
    run: Run::Grouped(&Across),
};

struct Between;

impl Grouped for Between {
    const NAME: &'static str = "between";
    const SCOPE: Scope = Scope::Subject;
    type Summary = BlockSummary;
    /// The summaries of the subject's blocks, in order.
    type Reduced = Vec<BlockSummary>;

    fn summarise(&self, rec: &Recording, model: &MarkerModel) -> BlockSummary {
        summarize_block(rec, model)
    }

    fn reduce(&self, groups: &[Vec<&BlockSummary>], _: &MarkerModel) -> Vec<BlockSummary> {
        groups.iter().flatten().map(|s| (*s).clone()).collect()
    }

    fn apply(
        &self,
        rec: &mut Recording,
        at: BlockAt,
        _: &BlockSummary,
        reduced: &Vec<BlockSummary>,
        model: &MarkerModel,
    ) -> Box<dyn Report> {
        Box::new(correct_between_from(rec, at.block, reduced, model))
    }
}

struct Across;

impl Grouped for Across {
    const NAME: &'static str = "across";
    const SCOPE: Scope = Scope::Study;
    type Summary = BlockSummary;
    /// Per subject: its markers dead everywhere and its combined templates.
    type Reduced = Vec<SubjectSummary>;

    fn summarise(&self, rec: &Recording, model: &MarkerModel) -> BlockSummary {
        summarize_block(rec, model)
    }

    fn reduce(&self, groups: &[Vec<&BlockSummary>], _: &MarkerModel) -> Vec<SubjectSummary> {
        groups
            .iter()
            .map(|g| summarize_subject(&g.iter().map(|s| (*s).clone()).collect::<Vec<_>>()))
            .collect()
    }

    fn apply(
        &self,
        rec: &mut Recording,
        at: BlockAt,
        own: &BlockSummary,
        reduced: &Vec<SubjectSummary>,
        model: &MarkerModel,
    ) -> Box<dyn Report> {
        Box::new(correct_across_from(
            rec, at.subject, at.block, own, reduced, model,
        ))
    }
}

impl Report for DeadMarkerReport {
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    fn sections(&self, at: BlockAt) -> Vec<Section> {
        self.fills
            .iter()
            .filter(|f| match f.subject_block {
                // Across subjects: `block` is the subject.
                Some(b) => f.block == at.subject && b == at.block,
                None => f.block == at.block,
            })
            .map(|f| {
                Section::Line(format!(
                    "dead marker {} {} ({}, measured {:.1} %): {} filled from {} {:?}{}, {} left{}",
                    f.marker,
                    f.label,
                    f.body,
                    f.measured_fraction * 100.0,
                    f.filled,
                    if f.subject_block.is_some() {
                        "subjects"
                    } else {
                        "blocks"
                    },
                    f.donors,
                    if f.subject_block.is_some() {
                        format!(", scale {:.3}", f.scale)
                    } else {
                        String::new()
                    },
                    f.left,
                    f.problem
                        .as_deref()
                        .map(|p| format!(" ({p})"))
                        .unwrap_or_default()
                ))
            })
            .collect()
    }

    /// The next block's fills and shares.
    fn merge(&mut self, later: &dyn Report) -> bool {
        let Some(later) = same::<DeadMarkerReport>(later) else {
            return false;
        };
        self.fills.extend(later.fills.iter().cloned());
        self.complete.extend(later.complete.iter().cloned());
        true
    }
}

/// What one fill of a dead marker did.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct DeadMarkerFill {
    /// Block index in the subject (between) or subject index (across), 0-based as given.
    pub block: usize,
    /// For across-subject fills, the block within the subject.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub subject_block: Option<usize>,
    pub body: String,
    /// 1-based marker number.
    pub marker: usize,
    pub label: String,
    /// Share of the block's frames in which the marker was measured.
    pub measured_fraction: f64,
    /// Blocks (or subjects) whose templates gave the marker's position.
    pub donors: Vec<usize>,
    /// Median RMS of the donor templates aligned onto this block's template, mm.
    pub alignment_rms_mm: Option<f64>,
    /// Median scale of those alignments (1 for rigid alignments).
    pub scale: f64,
    pub filled: usize,
    /// Missing samples left (frames where the body could not be fitted).
    pub left: usize,
    /// Why nothing was filled, when so.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub problem: Option<String>,
}

/// Complete-body shares of one block, before and after the stage.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct BlockBodyShare {
    pub block: usize,
    pub body: String,
    pub complete_before: f64,
    pub complete_after: f64,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct DeadMarkerReport {
    pub stage: String,
    pub fills: Vec<DeadMarkerFill>,
    /// Only bodies that had a dead marker somewhere.
    pub complete: Vec<BlockBodyShare>,
}

/// A body's markers (body-local indices) dead in a block.
fn dead_in(rec: &Recording, ms: &[MarkerIndex], p: &RigidParams) -> Vec<bool> {
    ms.iter()
        .map(|&m| is_dead(rec, m, p.dead_fraction))
        .collect()
}

/// A template with the dead markers taken out (too few observations to trust).
fn alive_template(rec: &Recording, ms: &[MarkerIndex], p: &RigidParams) -> Template {
    let mut t = body_template(rec, ms, p, &|_| false);
    for (i, dead) in dead_in(rec, ms, p).into_iter().enumerate() {
        if dead {
            t.markers_in_body[i] = None;
            t.spread_mm[i] = None;
        }
    }
    t
}

/// A template's markers in body coordinates (None: unknown).
type Markers = Vec<Option<Point3<f64>>>;

/// Maps `donor` into `target`'s body coordinates on the markers both know (and that are not
/// `skip`), rigidly or with a scale. Returns the mapped template, the alignment RMS and scale.
fn align_template(
    donor: &Template,
    target: &Template,
    skip: &[bool],
    with_scale: bool,
) -> Option<(Markers, f64, f64)> {
    let (d, t): (Vec<Point3<f64>>, Vec<Point3<f64>>) = (0..target.markers_in_body.len())
        .filter(|&i| !skip[i])
        .filter_map(|i| Some((donor.markers_in_body[i]?, target.markers_in_body[i]?)))
        .unzip();
    let (mapped, rms, scale) = if with_scale {
        let fit = fit_similarity(&d, &t)?;
        let mapped = donor
            .markers_in_body
            .iter()
            .map(|p| p.map(|p| fit.world_from_body * p))
            .collect();
        (mapped, fit.rms_mm, fit.scale)
    } else {
        let fit = fit_rigid(&d, &t)?;
        let mapped = donor
            .markers_in_body
            .iter()
            .map(|p| p.map(|p| fit.world_from_body * p))
            .collect();
        (mapped, fit.rms_mm, 1.0)
    };
    Some((mapped, rms, scale))
}

/// Fills the missing samples of `dead` markers in `rec` from a template completed by the
/// donors. Returns (filled, left) per dead marker, or None when no donor could be aligned.
struct DeadFill {
    filled: Vec<usize>,
    left: Vec<usize>,
    donors: Vec<usize>,
    alignment_rms_mm: Option<f64>,
    scale: f64,
}

#[allow(clippy::too_many_arguments)]
fn fill_dead(
    rec: &mut Recording,
    ms: &[MarkerIndex],
    own: &Template,
    dead: &[bool],
    donors: &[(usize, &Template)],
    p: &RigidParams,
    with_scale: bool,
    stage: FillMethod,
) -> DeadFill {
    let k = ms.len();
    let mut positions: Vec<[Vec<f64>; 3]> = (0..k).map(|_| Default::default()).collect();
    let (mut used, mut rms, mut scales) = (Vec::new(), Vec::new(), Vec::new());
    for &(id, donor) in donors {
        // A donor helps only if it knows a marker dead here.
        if !(0..k).any(|i| dead[i] && donor.markers_in_body[i].is_some()) {
            continue;
        }
        let Some((mapped, r, s)) = align_template(donor, own, dead, with_scale) else {
            continue;
        };
        used.push(id);
        rms.push(r);
        scales.push(s);
        for i in (0..k).filter(|&i| dead[i]) {
            if let Some(q) = mapped[i] {
                for a in 0..3 {
                    positions[i][a].push(q[a]);
                }
            }
        }
    }
    let mut template = own.clone();
    for i in (0..k).filter(|&i| dead[i]) {
        let [x, y, z] = &mut positions[i];
        template.markers_in_body[i] = match (median(x), median(y), median(z)) {
            (Some(x), Some(y), Some(z)) => Some(Point3::new(x, y, z)),
            _ => None,
        };
    }
    let mut filled = vec![0; k];
    let mut left = vec![0; k];
    // The fit uses the markers alive here; the dead ones are placed from the donors.
    let mut fit_template = template.clone();
    for i in (0..k).filter(|&i| dead[i]) {
        fit_template.markers_in_body[i] = None;
    }
    let spreads = SpreadTable::new(&fit_template);
    let fits: Vec<_> = (0..rec.frames())
        .into_par_iter()
        .map(|f| {
            if (0..k).all(|i| !dead[i] || rec.is_valid(f, ms[i])) {
                return None;
            }
            // Measured markers first; where too few are measured, the values an earlier
            // stage filled (the within-block fit or its bridging) carry the body's pose.
            [observed(rec, ms, f), crate::engine::positions(rec, ms, f)]
                .iter()
                .find_map(|obs| match fit_frame(obs, &fit_template, &spreads, p) {
                    FrameFit::Fitted {
                        world_from_body, ..
                    } => Some(world_from_body),
                    _ => None,
                })
        })
        .collect();
    for (f, fit) in fits.into_iter().enumerate() {
        for i in (0..k).filter(|&i| dead[i]) {
            if rec.is_valid(f, ms[i]) {
                continue;
            }
            match (fit, template.markers_in_body[i]) {
                (Some(w), Some(t)) => {
                    let q = w * t;
                    rec.set(
                        f,
                        ms[i],
                        [q.x as f32, q.y as f32, q.z as f32],
                        Provenance::filled(stage),
                    );
                    filled[i] += 1;
                }
                _ => left[i] += 1,
            }
        }
    }
    DeadFill {
        filled,
        left,
        donors: used,
        alignment_rms_mm: median(&mut rms),
        scale: median(&mut scales).unwrap_or(1.0),
    }
}

#[allow(clippy::too_many_arguments)]
fn record(
    report: &mut DeadMarkerReport,
    model: &MarkerModel,
    ms: &[MarkerIndex],
    body: &str,
    dead: &[bool],
    fractions: &[f64],
    fill: &DeadFill,
    block: usize,
    subject_block: Option<usize>,
) {
    for i in (0..ms.len()).filter(|&i| dead[i]) {
        report.fills.push(DeadMarkerFill {
            block,
            subject_block,
            body: body.to_owned(),
            marker: ms[i].one_based(),
            label: model.label(ms[i]),
            measured_fraction: fractions[i],
            donors: fill.donors.clone(),
            alignment_rms_mm: fill.alignment_rms_mm,
            scale: fill.scale,
            filled: fill.filled[i],
            left: fill.left[i],
            problem: fill
                .donors
                .is_empty()
                .then(|| "no other block or subject has this marker alive".to_owned()),
        });
    }
}

/// One rigid body in one block, as the stages over several blocks need it: the template of
/// the markers alive in the block, which markers are dead in it, and each marker's measured
/// share. A few numbers per marker: what a cluster's map phase hands to the reduce phase.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BodySummary {
    pub body: String,
    /// Empty (every marker None) when no block needed it (the in-memory stages skip bodies
    /// dead nowhere).
    pub template: Template,
    pub dead: Vec<bool>,
    pub measured_fraction: Vec<f64>,
}

/// Every rigid body of one block (model order).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BlockSummary {
    pub bodies: Vec<BodySummary>,
}

/// Per rigid body of one subject: the markers dead in every one of its blocks, and the
/// subject's template (its blocks' templates combined): what the across stage needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubjectSummary {
    pub dead_everywhere: Vec<Vec<bool>>,
    pub templates: Vec<Template>,
}

/// A block's summary: every body's template of its alive markers, dead flags and measured
/// shares (summarised once per block, by a cluster's map phase or in memory).
pub fn summarize_block(rec: &Recording, model: &MarkerModel) -> BlockSummary {
    let p = &model.params.rigid;
    BlockSummary {
        bodies: model
            .rigid_bodies
            .iter()
            .map(|body| {
                let ms = &body.markers;
                BodySummary {
                    body: body.name.clone(),
                    template: alive_template(rec, ms, p),
                    dead: dead_in(rec, ms, p),
                    measured_fraction: ms.iter().map(|&m| measured_fraction(rec, m)).collect(),
                }
            })
            .collect(),
    }
}

/// A subject's summary from its blocks' (the reduce phase, per subject).
pub fn summarize_subject(blocks: &[BlockSummary]) -> SubjectSummary {
    let n = blocks.first().map_or(0, |b| b.bodies.len());
    SubjectSummary {
        dead_everywhere: (0..n)
            .map(|j| {
                let k = blocks[0].bodies[j].dead.len();
                (0..k)
                    .map(|i| blocks.iter().all(|b| b.bodies[j].dead[i]))
                    .collect()
            })
            .collect(),
        templates: (0..n)
            .map(|j| {
                let ts: Vec<Template> = blocks
                    .iter()
                    .map(|b| b.bodies[j].template.clone())
                    .collect();
                combine(&ts)
            })
            .collect(),
    }
}

/// The between stage for one block (`summaries[bi]` is its own, the others its subject's
/// other blocks): the between stage's apply step, in place (an hour's copy is 0.7 GB).
pub fn correct_between_from(
    out: &mut Recording,
    bi: usize,
    summaries: &[BlockSummary],
    model: &MarkerModel,
) -> DeadMarkerReport {
    let p = &model.params.rigid;
    let mut report = DeadMarkerReport {
        stage: FillMethod::RigidBetween.name().to_owned(),
        ..Default::default()
    };
    for (j, body) in model.rigid_bodies.iter().enumerate() {
        if summaries
            .iter()
            .all(|s| s.bodies[j].dead.iter().all(|d| !d))
        {
            continue;
        }
        let ms = &body.markers;
        let own = &summaries[bi].bodies[j];
        let before = complete_share(out, ms);
        if own.dead.iter().any(|&d| d) {
            let donors: Vec<(usize, &Template)> = summaries
                .iter()
                .enumerate()
                .filter(|(o, _)| *o != bi)
                .map(|(o, s)| (o, &s.bodies[j].template))
                .collect();
            let fill = fill_dead(
                out,
                ms,
                &own.template,
                &own.dead,
                &donors,
                p,
                false,
                FillMethod::RigidBetween,
            );
            record(
                &mut report,
                model,
                ms,
                &body.name,
                &own.dead,
                &own.measured_fraction,
                &fill,
                bi,
                None,
            );
        }
        report.complete.push(BlockBodyShare {
            block: bi,
            body: body.name.clone(),
            complete_before: before,
            complete_after: complete_share(out, ms),
        });
    }
    report
}

/// The across stage for block `bi` of subject `si` (`own` its summary, `subjects` every
/// subject's): the across stage's apply step, in place.
pub fn correct_across_from(
    out: &mut Recording,
    si: usize,
    bi: usize,
    own: &BlockSummary,
    subjects: &[SubjectSummary],
    model: &MarkerModel,
) -> DeadMarkerReport {
    let p = &model.params.rigid;
    let mut report = DeadMarkerReport {
        stage: FillMethod::RigidAcross.name().to_owned(),
        ..Default::default()
    };
    for (j, body) in model.rigid_bodies.iter().enumerate() {
        let dead = &subjects[si].dead_everywhere[j];
        if !dead.iter().any(|&d| d) {
            continue;
        }
        let ms = &body.markers;
        let donors: Vec<(usize, &Template)> = subjects
            .iter()
            .enumerate()
            .filter(|(o, _)| *o != si)
            .map(|(o, s)| (o, &s.templates[j]))
            .collect();
        let before = complete_share(out, ms);
        let fill = fill_dead(
            out,
            ms,
            &own.bodies[j].template,
            dead,
            &donors,
            p,
            true,
            FillMethod::RigidAcross,
        );
        record(
            &mut report,
            model,
            ms,
            &body.name,
            dead,
            &own.bodies[j].measured_fraction,
            &fill,
            si,
            Some(bi),
        );
        report.complete.push(BlockBodyShare {
            block: si,
            body: format!("{} (block {})", body.name, bi),
            complete_before: before,
            complete_after: complete_share(out, ms),
        });
    }
    report
}

/// Combines templates of one body (one person): each aligned rigidly onto the first that can
/// be, per-marker median.
fn combine(templates: &[Template]) -> Template {
    let k = templates.first().map_or(0, |t| t.markers_in_body.len());
    let Some(reference) = templates
        .iter()
        .max_by_key(|t| t.markers_in_body.iter().flatten().count())
    else {
        return Template {
            markers_in_body: Vec::new(),
            spread_mm: Vec::new(),
            frames_used: 0,
        };
    };
    let none = vec![false; k];
    let mut positions: Vec<[Vec<f64>; 3]> = (0..k).map(|_| Default::default()).collect();
    let mut frames = 0;
    for t in templates {
        let Some((mapped, _, _)) = align_template(t, reference, &none, false) else {
            continue;
        };
        frames += t.frames_used;
        for (i, q) in mapped.iter().enumerate() {
            if let Some(q) = q {
                for a in 0..3 {
                    positions[i][a].push(q[a]);
                }
            }
        }
    }
    let markers_in_body = positions
        .iter_mut()
        .map(|[x, y, z]| Some(Point3::new(median(x)?, median(y)?, median(z)?)))
        .collect();
    Template {
        markers_in_body,
        spread_mm: reference.spread_mm.clone(),
        frames_used: frames,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};

    /// Runs one stage over a study with the engine's runner; its report, gathered over the
    /// study (between: the first subject's).
    fn run_one(
        mut study: Vec<Vec<Recording>>,
        stage: &'static Stage,
        model: &MarkerModel,
    ) -> (Vec<Vec<Recording>>, DeadMarkerReport) {
        let r = crate::engine::run::run(
            &mut study,
            model,
            &[stage],
            &crate::engine::stage::Unattended,
        )
        .unwrap();
        let report = r
            .get::<DeadMarkerReport>(stage.report_key, BlockAt::default())
            .unwrap()
            .clone();
        (study, report)
    }

    fn kill(rec: &mut Recording, m: MarkerIndex) {
        for f in 0..rec.frames() {
            rec.set_missing(f, m);
        }
    }

    fn median_error(out: &Recording, truth: &Recording, m: MarkerIndex, stage: FillMethod) -> f64 {
        let mut e: Vec<f64> = (0..out.frames())
            .filter(|&f| out.provenance(f, m) == Provenance::filled(stage))
            .map(|f| {
                let (a, b) = (
                    out.position_mm(f, m).unwrap(),
                    truth.position_mm(f, m).unwrap(),
                );
                (0..3)
                    .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        median(&mut e).unwrap_or(f64::INFINITY)
    }

    #[test]
    fn a_marker_dead_in_one_block_is_filled_from_the_others() {
        let model = MarkerModel::audiomaze32();
        let demos: Vec<_> = (0..3)
            .map(|seed| {
                generate(&DemoConfig {
                    seconds: 15.0,
                    seed,
                    ..Default::default()
                })
            })
            .collect();
        let torso_marker = MarkerIndex(9); // marker 10, torso
        let mut blocks: Vec<Recording> = demos.iter().map(|d| d.recording.clone()).collect();
        kill(&mut blocks[1], torso_marker);
        let (out, report) = run_one(vec![blocks.clone()], &BETWEEN, &model);
        let out = out.into_iter().next().unwrap();
        let fill = report
            .fills
            .iter()
            .find(|f| f.marker == 10 && f.block == 1)
            .expect("marker 10 in block 1 reported");
        assert_eq!(fill.donors, vec![0, 2]);
        assert!(fill.filled > blocks[1].frames() * 9 / 10, "{fill:?}");
        let e = median_error(
            &out[1],
            &demos[1].truth,
            torso_marker,
            FillMethod::RigidBetween,
        );
        assert!(e < 3.0, "median error {e:.2} mm");
        // Other blocks and other markers are untouched.
        let bits = |r: &Recording| -> Vec<u32> {
            r.positions_mm()
                .iter()
                .flatten()
                .map(|v| v.to_bits())
                .collect()
        };
        assert!(bits(&out[0]) == bits(&blocks[0]), "block 0 changed");
        assert!(out[0].provenance_all() == blocks[0].provenance_all());
        assert!(report.fills.iter().all(|f| f.block == 1 || f.marker == 22));
        let share = report
            .complete
            .iter()
            .find(|s| s.block == 1 && s.body == "Torso")
            .unwrap();
        assert!(
            share.complete_before == 0.0 && share.complete_after > 0.5,
            "{share:?}"
        );
    }

    #[test]
    fn across_subjects_finds_the_body_scale() {
        let model = MarkerModel::audiomaze32();
        let scaled = |seed: u64, s: f32| {
            let d = generate(&DemoConfig {
                seconds: 10.0,
                seed,
                ..Default::default()
            });
            // Scale the person about the origin: a bigger body, same motion shape.
            let scale = |r: &Recording| {
                let mut r = r.clone();
                for f in 0..r.frames() {
                    for m in 0..r.markers() {
                        let mi = MarkerIndex(m);
                        if let Some(p) = r.position_mm(f, mi) {
                            let pr = r.provenance(f, mi);
                            r.set(f, mi, [p[0] * s, p[1] * s, p[2] * s], pr);
                        }
                    }
                }
                r
            };
            (scale(&d.recording), scale(&d.truth))
        };
        let (a, _) = scaled(1, 1.0);
        let (b, _) = scaled(2, 1.1);
        let (mut c, c_truth) = scaled(3, 0.9);
        let head_marker = MarkerIndex(2); // marker 3
        kill(&mut c, head_marker);
        let subjects = vec![vec![a], vec![b], vec![c]];
        let (out, report) = run_one(subjects, &ACROSS, &model);
        let fill = report
            .fills
            .iter()
            .find(|f| f.marker == 3 && f.block == 2)
            .expect("marker 3 of subject 3");
        // Donors are 1.0 and 1.1 times the size of a 0.9 person: scales about 0.9 and 0.82.
        assert!(
            (0.8..0.92).contains(&fill.scale),
            "scale {:.3}, {fill:?}",
            fill.scale
        );
        let e = median_error(&out[2][0], &c_truth, head_marker, FillMethod::RigidAcross);
        assert!(e < 5.0, "median error {e:.2} mm");
    }
}
