//! The learned stage: a marker missing in most of a block (the dead right knee) is filled by
//! a network trained on the mirrored other side of the subject's blocks (`engine::learned`),
//! or, with `learned.from_other_subjects`, on other people where it is dead in every block.

use crate::engine::bodies::{BodyPoses, all_body_poses};
use crate::engine::learned::{
    Donors, LearnedError, LearnedReport, Part, Recovery, recover_parts, recover_parts_from_donors,
};
use crate::engine::stage::{
    Artefact, BlockAt, Report, Run, Scope, Section, Stage, StageError, WholeContext, WholeStage,
    check, same,
};
use crate::model::marker_model::MirrorMap;
use crate::model::stats::{HALF, is_dead, measured_fraction, valid_fraction};
use crate::model::{FillMethod, MarkerIndex, MarkerModel, Provenance, Recording};

pub static STAGE: Stage = Stage {
    name: "learned",
    title: "a dead marker from a network trained on the mirrored other side",
    help: "A marker missing in more than half of a block that a mirror map targets (the right knee) is filled by a small network trained on the other side of the subject's blocks (foot markers -> knee, in the torso's axes) and mirrored across the torso's sagittal plane, calibrated where the marker is seen; with learned.from_other_subjects, a subject whose marker is dead in every block learns it from other subjects.",
    writes: &[FillMethod::Learned],
    params: &["learned"],
    report_key: "learned",
    keeps_rigid: true,
    keeps_measured: true,
    run: Run::Whole(&Learned),
};

struct Learned;

impl WholeStage for Learned {
    fn scope(&self, model: &MarkerModel) -> Scope {
        if model.params.learned.from_other_subjects {
            Scope::Study
        } else {
            Scope::Subject
        }
    }

    fn not_in_phases(&self) -> &'static str {
        "the learned stage trains on a subject's blocks together and does not run in phases yet: leave it out (--stages within,between,across,outlier,posture,pca) and run it with `mocapfix batch` or `mocapfix correct`"
    }

    fn run(
        &self,
        study: &mut [Vec<Recording>],
        cx: &WholeContext,
    ) -> Result<Vec<Box<dyn Report>>, StageError> {
        check(cx.control)?;
        cx.control.progress(0.0, "training");
        // The fills are worked out on the blocks as they are, then written into them: no
        // copy of the study.
        let (edits, reports) =
            learned_study_edits(study, cx.model).map_err(|e| StageError::Failed {
                stage: "learned",
                problem: e.to_string(),
            })?;
        apply_study_edits(study, &edits);
        Ok(reports
            .into_iter()
            .map(|r| Box::new(LearnedReports(r)) as Box<dyn Report>)
            .collect())
    }
}

/// The learned stage's reports of one subject: one per mirror map used (JSON: a list).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LearnedReports(pub Vec<LearnedReport>);

impl Report for LearnedReports {
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.0).unwrap_or_default()
    }

    /// One network per subject: reported under its first block.
    fn sections(&self, at: BlockAt) -> Vec<Section> {
        if at.block != 0 {
            return Vec::new();
        }
        self.0
            .iter()
            .map(|l| Section::Line(format!("learned {l}")))
            .collect()
    }

    fn merge(&mut self, later: &dyn Report) -> bool {
        let Some(later) = same::<LearnedReports>(later) else {
            return false;
        };
        self.0.extend(later.0.iter().cloned());
        true
    }

    /// The trained networks, named by their map (`PREFIX.<map>.safetensors`).
    fn artefacts(&self) -> Vec<Artefact> {
        self.0
            .iter()
            .filter_map(|r| {
                let network = (**r.network.as_ref()?).clone();
                let name: String = r
                    .map
                    .chars()
                    .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
                    .collect();
                Some(Artefact::Network { name, network })
            })
            .collect()
    }
}

/// The learned stage over the blocks of one subject: for each mirror map whose target is
/// missing in more than half of some block, one network trained on the source side of every
/// block and calibrated where the target is visible in any of them fills the target's missing
/// samples (provenance 25) in those blocks.
/// Each report carries its trained network as data (for `--save-learned`).
pub fn correct_learned(
    blocks: &[Recording],
    model: &MarkerModel,
) -> Result<(Vec<Recording>, Vec<LearnedReport>), LearnedError> {
    let (edits, reports) = learned_edits(blocks, model)?;
    let mut out = blocks.to_vec();
    for (rec, edits) in out.iter_mut().zip(&edits) {
        apply_edits(rec, edits);
    }
    Ok((out, reports))
}

/// A change the learned stage makes to a block, applied in order by [`apply_edits`].
#[derive(Clone, Debug)]
enum Edit {
    /// A learned fill of marker m at frame f.
    Fill(usize, MarkerIndex, [f32; 3]),
    /// Nothing could be learned for marker m at frame f.
    Missing(usize, MarkerIndex),
    /// Marker m's learned fills get this expected error (see [`give_expected_error`]).
    Expected(MarkerIndex, f64),
}

fn apply_edits(rec: &mut Recording, edits: &[Edit]) {
    for e in edits {
        match *e {
            Edit::Fill(f, m, p) => rec.set(f, m, p, Provenance::filled(FillMethod::Learned)),
            Edit::Missing(f, m) => rec.set_missing(f, m),
            Edit::Expected(m, x) => give_expected_error(rec, m, x),
        }
    }
}

/// [`apply_edits`] per subject and block.
fn apply_study_edits(study: &mut [Vec<Recording>], edits: &[Vec<Vec<Edit>>]) {
    for (blocks, edits) in study.iter_mut().zip(edits) {
        for (rec, edits) in blocks.iter_mut().zip(edits) {
            apply_edits(rec, edits);
        }
    }
}

/// [`correct_learned`]'s changes to each block, worked out on `blocks` as they are.
fn learned_edits(
    blocks: &[Recording],
    model: &MarkerModel,
) -> Result<(Vec<Vec<Edit>>, Vec<LearnedReport>), LearnedError> {
    let mut out: Vec<Vec<Edit>> = vec![Vec::new(); blocks.len()];
    let mut reports = Vec::new();
    if model.mirrors.is_empty() {
        return Ok((out, reports));
    }
    let poses: Vec<Vec<BodyPoses>> = blocks.iter().map(|b| all_body_poses(b, model)).collect();
    let all: Vec<Vec<usize>> = blocks.iter().map(|b| (0..b.frames()).collect()).collect();
    for map in &model.mirrors {
        let missing: Vec<Vec<usize>> = blocks
            .iter()
            .map(|b| {
                let m: Vec<usize> = (0..b.frames())
                    .filter(|&f| !b.is_valid(f, map.target.1))
                    .collect();
                // Missing in more than half the block: a marker to recover.
                if valid_fraction(b, map.target.1) < HALF {
                    m
                } else {
                    Vec::new()
                }
            })
            .collect();
        if missing.iter().all(Vec::is_empty) {
            continue;
        }
        let parts: Vec<Part> = (0..blocks.len())
            .map(|i| Part {
                rec: &blocks[i],
                poses: &poses[i],
                train: &all[i],
                calibrate: &all[i],
                frames: &missing[i],
            })
            .collect();
        let (est, mut report, net) = recover_parts(&parts, map, model, Recovery::Mirrored, 1)?;
        for (i, est) in est.into_iter().enumerate() {
            for (&f, p) in missing[i].iter().zip(est) {
                if let Some(p) = p {
                    out[i].push(Edit::Fill(
                        f,
                        map.target.1,
                        [p.x as f32, p.y as f32, p.z as f32],
                    ));
                    report.filled += 1;
                }
            }
            if let Some(e) = report.validation_median_mm {
                out[i].push(Edit::Expected(map.target.1, e));
            }
        }
        report.network = Some(std::sync::Arc::new(net.to_data(model)?));
        reports.push(report);
    }
    Ok((out, reports))
}

/// Corrected blocks per subject, and the learned stage's reports per subject.
pub type StudyResult = (Vec<Vec<Recording>>, Vec<Vec<LearnedReport>>);

/// The learned stage over a study (`subjects[s]` are the blocks of subject s): per subject as
/// [`correct_learned`], except that with `learned.from_other_subjects` a subject whose target
/// is dead in every block learns it from the subjects where it is seen (in more than half of
/// a block), scaled to its size.
pub fn correct_learned_study(
    subjects: &[Vec<Recording>],
    model: &MarkerModel,
) -> Result<StudyResult, LearnedError> {
    let (edits, reports) = learned_study_edits(subjects, model)?;
    let mut out = subjects.to_vec();
    apply_study_edits(&mut out, &edits);
    Ok((out, reports))
}

/// Per subject and block, [`correct_learned_study`]'s changes, worked out on `subjects` as
/// they are (every subject's before any is changed: they are each other's donors).
#[allow(clippy::type_complexity)]
fn learned_study_edits(
    subjects: &[Vec<Recording>],
    model: &MarkerModel,
) -> Result<(Vec<Vec<Vec<Edit>>>, Vec<Vec<LearnedReport>>), LearnedError> {
    let mut out = Vec::with_capacity(subjects.len());
    let mut reports = Vec::with_capacity(subjects.len());
    let seen_in = |blocks: &[Recording], m: MarkerIndex| {
        blocks.iter().any(|b| measured_fraction(b, m) >= HALF)
    };
    for (si, blocks) in subjects.iter().enumerate() {
        // The maps this subject learns from other people (its target dead in every block, and
        // seen in some other subject); the others mirror from its own other side.
        let mut from_others: Vec<(&MirrorMap, Vec<&Recording>)> = Vec::new();
        if model.params.learned.from_other_subjects {
            for map in &model.mirrors {
                let target = map.target.1;
                let dead_everywhere = blocks
                    .iter()
                    .all(|b| is_dead(b, target, model.params.rigid.dead_fraction));
                let donors: Vec<&Recording> = subjects
                    .iter()
                    .enumerate()
                    .filter(|(j, d)| *j != si && seen_in(d, target))
                    .flat_map(|(_, d)| d.iter())
                    .collect();
                if dead_everywhere && !donors.is_empty() {
                    from_others.push((map, donors));
                }
            }
        }
        let mut own = model.clone();
        own.mirrors
            .retain(|m| !from_others.iter().any(|(o, _)| o.name == m.name));
        let (mut recs, mut rs) = learned_edits(blocks, &own)?;
        for (map, donors) in from_others {
            let target = map.target.1;
            let donors = Donors::new(donors, model);
            let poses: Vec<Vec<BodyPoses>> =
                blocks.iter().map(|b| all_body_poses(b, model)).collect();
            let frames: Vec<Vec<usize>> = blocks
                .iter()
                .map(|b| {
                    (0..b.frames())
                        .filter(|&f| !b.is_valid(f, target))
                        .collect()
                })
                .collect();
            let parts: Vec<Part> = blocks
                .iter()
                .zip(&poses)
                .zip(&frames)
                .map(|((rec, poses), frames)| Part {
                    rec,
                    poses,
                    train: &[],
                    calibrate: &[],
                    frames,
                })
                .collect();
            let (est, mut report) = recover_parts_from_donors(&parts, &donors, map, model, 1)?;
            for ((rec, fs), est) in recs.iter_mut().zip(&frames).zip(est) {
                for (&f, p) in fs.iter().zip(est) {
                    match p {
                        Some(p) => {
                            rec.push(Edit::Fill(f, target, [p.x as f32, p.y as f32, p.z as f32]));
                            report.filled += 1;
                        }
                        None => rec.push(Edit::Missing(f, target)),
                    }
                }
                if let Some(e) = report.validation_median_mm {
                    rec.push(Edit::Expected(target, e));
                }
            }
            rs.push(report);
        }
        out.push(recs);
        reports.push(rs);
    }
    Ok((out, reports))
}

/// Gives marker `m`'s learned fills in `rec` their expected error: the network's median
/// error on its validation blocks (no rerun can hide a marker that is dead throughout, so the
/// expected-error pass takes the stage's own estimate for them). A lower bound for a
/// mirrored fill, which adds the body's asymmetry; docs/validation.md measures how far.
fn give_expected_error(rec: &mut Recording, m: MarkerIndex, e: f64) {
    let filled: Vec<usize> = (0..rec.frames())
        .filter(|&f| rec.provenance(f, m) == Provenance::filled(FillMethod::Learned))
        .collect();
    rec.give_expected_errors_mm(filled.into_iter().map(|f| (f, m, e as f32)));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};
    use crate::engine::learned::{LearnedModel, recover};
    use crate::model::stats::median;

    #[test]
    fn the_dead_knee_is_learned_from_the_other_leg() {
        let demo = generate(&DemoConfig {
            seconds: 120.0,
            seed: 2,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let (rigid, _) = crate::engine::stages::within::correct_within(&demo.recording, &model);
        let (out, reports) = correct_learned(std::slice::from_ref(&rigid), &model).unwrap();
        let out = &out[0];
        assert_eq!(reports.len(), 1);
        let r = &reports[0];
        assert!(r.filled > rigid.frames() * 9 / 10, "{r:?}");
        assert!(
            r.offset_mm.is_none(),
            "the knee is never visible: no calibration"
        );
        let knee = MarkerIndex(21);
        let mut e: Vec<f64> = (0..out.frames())
            .filter(|&f| out.provenance(f, knee) == Provenance::filled(FillMethod::Learned))
            .map(|f| {
                let (a, b) = (
                    out.position_mm(f, knee).unwrap(),
                    demo.truth.position_mm(f, knee).unwrap(),
                );
                (0..3)
                    .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        let med = median(&mut e).unwrap();
        eprintln!(
            "learned knee: {} samples, median error {med:.1} mm, {} epochs, {:.1} s",
            e.len(),
            r.epochs,
            r.training_s
        );
        assert!(med < 40.0, "median {med:.1} mm");
        // Every learned fill carries the network's error on its validation blocks as its
        // expected error (no other sample gets one from this stage), and on the demo, whose
        // legs are alike, that is close to the actual error.
        let expected = r.validation_median_mm.expect("a validation error") as f32;
        for f in 0..out.frames() {
            let learned = out.provenance(f, knee) == Provenance::filled(FillMethod::Learned);
            assert_eq!(
                out.expected_error_mm(f, knee),
                learned.then_some(expected),
                "frame {f}"
            );
        }
        // (the within stage's pose bridges of the head keep theirs, untouched).
        let head = MarkerIndex(0);
        assert!(
            (0..out.frames())
                .all(|f| out.expected_error_mm(f, head) == rigid.expected_error_mm(f, head))
        );
        assert!((0..out.frames()).any(|f| rigid.expected_error_mm(f, head).is_some()));
        let ratio = expected as f64 / med;
        assert!(
            ratio > 0.5 && ratio < 2.0,
            "expected {expected} vs actual {med}"
        );
    }

    /// A network trained on the left leg of a 30 s demo's truth (`demo_seed`), from `seed`.
    fn mirrored_net(demo_seed: u64, seed: u64) -> LearnedModel {
        let demo = generate(&DemoConfig {
            seconds: 30.0,
            seed: demo_seed,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let poses = all_body_poses(&demo.truth, &model);
        let all: Vec<usize> = (0..demo.truth.frames()).collect();
        recover(
            &demo.truth,
            &poses,
            &model.mirrors[0],
            &model,
            Recovery::Mirrored,
            &all,
            &[],
            &all[..10],
            seed,
        )
        .unwrap()
        .2
    }

    #[test]
    fn training_is_reproducible_for_a_seed() {
        let rows = vec![vec![10.0f32; 12], vec![-50.0f32; 12], vec![120.0f32; 12]];
        let (a, b, c) = (mirrored_net(8, 1), mirrored_net(8, 1), mirrored_net(8, 2));
        assert_eq!(a.predict(&rows).unwrap(), b.predict(&rows).unwrap());
        assert_eq!(a.epochs, b.epochs);
        assert_ne!(a.predict(&rows).unwrap(), c.predict(&rows).unwrap());
    }

    #[test]
    fn a_saved_network_loads_and_predicts_the_same() {
        let model = MarkerModel::audiomaze32();
        let net = mirrored_net(3, 1);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("knee.safetensors");
        crate::io::network::save(&path, &net.to_data(&model).unwrap()).unwrap();
        assert!(dir.path().join("knee.model.toml").exists());
        let loaded = LearnedModel::from_data(&crate::io::network::load(&path).unwrap()).unwrap();
        let rows = vec![vec![10.0f32; net.n_in], vec![-50.0f32; net.n_in]];
        assert_eq!(net.predict(&rows).unwrap(), loaded.predict(&rows).unwrap());
        // A missing or broken file is an error naming it, not a panic.
        let err = crate::io::network::load(&dir.path().join("none.safetensors"))
            .err()
            .unwrap();
        assert!(err.to_string().contains("none"), "{err}");
    }

    #[test]
    fn a_block_where_the_knee_is_seen_calibrates_the_blocks_where_it_is_dead() {
        let model = MarkerModel::audiomaze32();
        let knee = MarkerIndex(21);
        let seen = generate(&DemoConfig {
            seconds: 40.0,
            seed: 4,
            dead_markers: Vec::new(),
            ..Default::default()
        });
        let dead = generate(&DemoConfig {
            seconds: 40.0,
            seed: 5,
            ..Default::default()
        });
        let blocks = vec![seen.recording.clone(), dead.recording.clone()];
        let (out, reports) = correct_learned(&blocks, &model).unwrap();
        let r = &reports[0];
        assert!(r.offset_mm.is_some() && r.offset_frames > 1000, "{r:?}");
        // The block where the knee is seen is left to the other stages.
        assert!(out[0].provenance_all() == blocks[0].provenance_all());
        let filled = (0..out[1].frames())
            .filter(|&f| out[1].provenance(f, knee) == Provenance::filled(FillMethod::Learned))
            .count();
        assert_eq!(filled, r.filled);
        assert!(filled > out[1].frames() / 2, "{filled}");
    }

    #[test]
    fn a_subject_dead_everywhere_can_learn_from_other_subjects() {
        let mut model = MarkerModel::audiomaze32();
        model.params.learned.from_other_subjects = true;
        let knee = MarkerIndex(21);
        let donor = generate(&DemoConfig {
            seconds: 40.0,
            seed: 6,
            dead_markers: Vec::new(),
            ..Default::default()
        });
        let dead = generate(&DemoConfig {
            seconds: 30.0,
            seed: 7,
            ..Default::default()
        });
        let subjects = vec![vec![donor.recording.clone()], vec![dead.recording.clone()]];
        let (out, reports) = correct_learned_study(&subjects, &model).unwrap();
        assert!(
            reports[0].is_empty(),
            "the donor's knee is seen: nothing to learn"
        );
        let r = &reports[1][0];
        assert!(r.map.contains("other people"), "{r:?}");
        let mut e: Vec<f64> = (0..out[1][0].frames())
            .filter(|&f| out[1][0].provenance(f, knee) == Provenance::filled(FillMethod::Learned))
            .map(|f| {
                let (a, b) = (
                    out[1][0].position_mm(f, knee).unwrap(),
                    dead.truth.position_mm(f, knee).unwrap(),
                );
                (0..3)
                    .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        assert_eq!(e.len(), r.filled);
        assert!(r.filled > out[1][0].frames() / 2);
        let med = median(&mut e).unwrap();
        // The demo's people share one body plan: learning from another one works here.
        assert!(med < 30.0, "median {med:.1} mm");
    }
}
