//! Correcting a study in one go (`mocapfix correct`): open every block, run the plan over
//! them together, save what the stages trained, store every block, report.

use super::WorkflowError;
use super::open::open_study;
use super::report::{BlockResult, StudyReport};
use super::store::{Output, correction_info, save_artefacts, store_block};
use super::study::StudyPaths;
use crate::engine::expected::run_estimated_from;
use crate::engine::run::RunReport;
use crate::engine::stage::{BlockAt, Control, Stage};
use crate::io::{IoError, LoadOptions};
use crate::model::{MarkerModel, ParamOverrides, Recording};
use std::path::PathBuf;
use std::time::Instant;

/// How to correct.
#[derive(Clone, Debug)]
pub struct CorrectOptions {
    pub load: LoadOptions,
    /// The marker model; None: the first block's default, for every block.
    pub model: Option<MarkerModel>,
    pub plan: Vec<&'static Stage>,
    pub output: Output,
    pub backup: bool,
    /// Where to save the networks the learned stage trains.
    pub save_networks: Option<PathBuf>,
    /// Parameters set over the model's.
    pub overrides: ParamOverrides,
}

/// What a correction did.
pub struct Corrected {
    pub report: StudyReport,
    pub run: RunReport,
    /// Where each block of `report.blocks` sits in the study.
    pub at: Vec<BlockAt>,
    /// Things the user should know (a v7.3 .set stored as MAT v7 beside it).
    pub notes: Vec<String>,
    /// The network files saved.
    pub networks: Vec<PathBuf>,
}

impl Corrected {
    /// The inputs, per subject, as the JSON report lists them.
    pub fn inputs(study: &StudyPaths) -> Vec<Vec<String>> {
        study
            .subjects
            .iter()
            .map(|s| s.blocks.iter().map(|p| p.display().to_string()).collect())
            .collect()
    }
}

/// Corrects every block of `study` with `opts.plan` and stores the results.
pub fn correct(
    study: &StudyPaths,
    opts: &CorrectOptions,
    control: &dyn Control,
) -> Result<Corrected, WorkflowError> {
    let t0 = Instant::now();
    if let Output::Dir(d) = &opts.output {
        std::fs::create_dir_all(d).map_err(|e| IoError::os(d, e))?;
    }
    let (mut blocks, mut model) = open_study(study, &opts.load, opts.model.as_ref())?;
    // A correction that could not be stored is refused before the stages run.
    for block in blocks.iter().flatten() {
        block.check_storable()?;
    }
    opts.overrides
        .apply(&mut model)
        .map_err(|e| WorkflowError::Input(e.to_string()))?;
    let load_s = t0.elapsed().as_secs_f64();
    let mut recordings: Vec<Vec<_>> = blocks
        .iter()
        .map(|s| s.iter().map(|b| b.recording.clone()).collect())
        .collect();
    let t1 = Instant::now();
    // The blocks hold the recordings as read: the estimate compares with them, no copy.
    let input: Vec<Vec<&Recording>> = blocks
        .iter()
        .map(|s| s.iter().map(|b| &b.recording).collect())
        .collect();
    let run_report = run_estimated_from(&input, &mut recordings, &model, &opts.plan, control)?;
    drop(input);
    // What the stages freed goes back before the store needs room.
    crate::sys::release_free_memory();
    let networks = match &opts.save_networks {
        Some(dir) => save_artefacts(&run_report, study, dir)?,
        None => Vec::new(),
    };
    let stages_s = t1.elapsed().as_secs_f64();
    let info = correction_info(&model, &opts.plan);
    let t2 = Instant::now();
    let (mut results, mut at, mut notes) = (Vec::new(), Vec::new(), Vec::new());
    for (s, subject) in blocks.iter_mut().enumerate() {
        let name = &study.subjects[s].name;
        for (b, block) in subject.iter_mut().enumerate() {
            // Between files, not inside one: each file stored is complete.
            crate::engine::stage::check(control)?;
            let started = Instant::now();
            let target = opts.output.target(&block.path, name, study.by_folder);
            let mut result = BlockResult::done(
                name.clone(),
                block.path.clone(),
                target.clone(),
                &model,
                (&block.recording, &recordings[s][b]),
                0.0,
            );
            // Neither the block's recording as read nor the corrected one is needed after
            // this (storing reads the file's own again and encodes the corrected one): the
            // first goes before the store needs room, the second is given to it to let go
            // once encoded.
            block.recording = block.recording.without_frames();
            let shell = recordings[s][b].without_frames();
            let corrected = std::mem::replace(&mut recordings[s][b], shell);
            let (written, note) = store_block(
                block,
                std::borrow::Cow::Owned(corrected),
                &target,
                &info,
                opts.backup,
            )?;
            notes.extend(note);
            result.output = Some(written);
            result.seconds = started.elapsed().as_secs_f64();
            results.push(result);
            at.push(BlockAt::new(s, b));
        }
    }
    let store_s = t2.elapsed().as_secs_f64();
    let report = StudyReport {
        study: study
            .subjects
            .first()
            .and_then(|s| s.blocks.first())
            .cloned()
            .unwrap_or_default(),
        model: model.name.clone(),
        stages: opts.plan.iter().map(|s| s.name.to_owned()).collect(),
        blocks: results,
        corrected_subjects: study.subjects.iter().map(|s| s.name.clone()).collect(),
        stage_report: serde_json::Value::Object(run_report.to_json()),
        stage_s: StudyReport::stage_times(&run_report),
        load_s,
        stages_s,
        store_s,
        total_s: t0.elapsed().as_secs_f64(),
        // The process's, since it started: the load, the stages and the store.
        peak_rss_mb: crate::sys::peak_rss_bytes().map(crate::sys::mb),
    };
    Ok(Corrected {
        report,
        run: run_report,
        at,
        notes,
        networks,
    })
}
