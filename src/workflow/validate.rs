//! Validation over files (`mocapfix validate`): real occlusion lengths taken from other
//! recordings (`--mask-from`), each file validated with the engine's harness, and, with
//! `learned-donors`, each file's target learned from the other files (other people).

use super::WorkflowError;
use super::open::open;
use crate::engine::validate::{
    Method, RealMask, Row, ValidateOptions, Validation, occlusion_lengths_s, validate,
    validate_learned_donors,
};
use crate::io::{self, LoadOptions};
use crate::model::{MarkerModel, Recording};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The occlusions taken from one recording.
#[derive(Clone, Debug, PartialEq)]
pub struct MaskSummary {
    pub path: PathBuf,
    pub occlusions: usize,
    pub median_s: f64,
    pub longest_s: f64,
}

/// Real occlusion lengths from each file (every interior run of missing samples of every
/// marker); a file without any is an error naming it.
pub fn real_masks(paths: &[PathBuf]) -> Result<(Vec<RealMask>, Vec<MaskSummary>), WorkflowError> {
    let mut masks = Vec::new();
    let mut summaries = Vec::new();
    for path in paths {
        let rec = io::load(path, &LoadOptions::default())?;
        let lengths_s = occlusion_lengths_s(&rec);
        if lengths_s.is_empty() {
            return Err(WorkflowError::Input(format!(
                "{}: --mask-from: the recording has no occlusions to take",
                path.display()
            )));
        }
        let mut sorted = lengths_s.clone();
        sorted.sort_by(f64::total_cmp);
        summaries.push(MaskSummary {
            path: path.clone(),
            occlusions: sorted.len(),
            median_s: sorted[sorted.len() / 2],
            longest_s: sorted[sorted.len() - 1],
        });
        masks.push(RealMask {
            source: path.file_name().map_or_else(
                || path.display().to_string(),
                |n| n.to_string_lossy().into(),
            ),
            lengths_s,
        });
    }
    Ok((masks, summaries))
}

/// One file's validation.
pub struct FileValidation {
    pub file: PathBuf,
    pub frames: usize,
    pub rate_hz: f64,
    pub model: String,
    pub seconds: f64,
    pub validation: Validation,
    /// `learned-donors` rows: this file's target learned from the other files.
    pub donor_rows: Vec<Row>,
}

/// Validates each file (`on_file` sees each as it is done), then, with `learned-donors`,
/// recovers each file's target from the other files with the same model.
pub fn validate_files(
    files: &[PathBuf],
    load: &LoadOptions,
    model: Option<&MarkerModel>,
    opts: &ValidateOptions,
    on_file: &mut dyn FnMut(&FileValidation),
) -> Result<Vec<FileValidation>, WorkflowError> {
    let donors_wanted = opts.methods.contains(&Method::LearnedDonors);
    if donors_wanted && files.len() < 2 {
        return Err(WorkflowError::Input(
            "--methods learned-donors needs at least two files (the others are the donors)".into(),
        ));
    }
    let mut out = Vec::new();
    let mut loaded: Vec<(Recording, MarkerModel)> = Vec::new();
    for file in files {
        let block = open(file, load, model)?;
        let m = block.model()?.clone();
        let t = Instant::now();
        let validation = validate(&block.recording, &m, opts);
        let v = FileValidation {
            file: file.clone(),
            frames: block.recording.frames(),
            rate_hz: block.recording.rate_hz(),
            model: m.name.clone(),
            seconds: t.elapsed().as_secs_f64(),
            validation,
            donor_rows: Vec::new(),
        };
        on_file(&v);
        out.push(v);
        loaded.push((block.recording, m));
    }
    if donors_wanted {
        for (i, (rec, m)) in loaded.iter().enumerate() {
            let donors: Vec<&Recording> = loaded
                .iter()
                .enumerate()
                .filter(|(j, (_, other))| *j != i && other.name == m.name)
                .map(|(_, (r, _))| r)
                .collect();
            out[i].donor_rows = validate_learned_donors(rec, &donors, m, opts.seed);
        }
    }
    Ok(out)
}

/// Every row of every file, with its file, as `--json` writes them.
pub fn rows_json(results: &[FileValidation]) -> serde_json::Value {
    #[derive(serde::Serialize)]
    struct FileRow<'a> {
        file: String,
        #[serde(flatten)]
        row: &'a Row,
    }
    let rows: Vec<FileRow> = results
        .iter()
        .flat_map(|v| {
            v.validation
                .rows
                .iter()
                .chain(&v.donor_rows)
                .map(|row| FileRow {
                    file: v.file.display().to_string(),
                    row,
                })
        })
        .collect();
    serde_json::json!({ "rows": rows })
}

/// The pipeline scenario over files: each truth file (complete recordings) hidden with each
/// mask file's occlusions and corrected by `plan` (see `engine::validate::pipeline`).
#[allow(clippy::too_many_arguments)]
pub fn pipeline_files(
    files: &[PathBuf],
    masks: &[PathBuf],
    load: &LoadOptions,
    model: Option<&MarkerModel>,
    plan: &[&'static crate::engine::stage::Stage],
    opts: &crate::engine::validate::pipeline::PipelineOptions,
    overrides: &crate::model::ParamOverrides,
    on_score: &mut dyn FnMut(&Path, &crate::engine::validate::pipeline::PipelineScore),
) -> Result<Vec<(PathBuf, crate::engine::validate::pipeline::PipelineScore)>, WorkflowError> {
    use crate::engine::validate::pipeline::{OcclusionMask, pipeline_trial};
    if masks.is_empty() {
        return Err(WorkflowError::Input(
            "--scenario pipeline needs --mask-from: the recording whose occlusions to apply".into(),
        ));
    }
    let masks = masks
        .iter()
        .map(|p| {
            let rec = io::load(p, &LoadOptions::default())?;
            let name = p
                .file_name()
                .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into());
            Ok(OcclusionMask::of(&rec, &name))
        })
        .collect::<Result<Vec<_>, WorkflowError>>()?;
    let mut out = Vec::new();
    for file in files {
        let block = open(file, load, model)?;
        let mut m = block.model()?.clone();
        overrides
            .apply(&mut m)
            .map_err(|e| WorkflowError::Input(e.to_string()))?;
        for mask in &masks {
            let s = pipeline_trial(&block.recording, &m, mask, plan, opts)?;
            on_score(file, &s);
            out.push((file.clone(), s));
        }
    }
    Ok(out)
}
