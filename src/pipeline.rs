//! File-level correction jobs: load the blocks of one or more subjects, run the correction
//! stages of the engine over them, and store each result (the EEGLAB layer's rules for .set files,
//! the format's writer otherwise). Shared by the command line, the app and batch runs; no UI.

use crate::engine::between::{DeadMarkerReport, correct_across, correct_between};
use crate::engine::learned::{LearnedError, LearnedReport, correct_learned_study};
use crate::engine::nonrigid::{NonRigidReport, NonRigidStages, correct_nonrigid};
use crate::engine::within::{WithinReport, correct_within};
use crate::io::eeglab::{CorrectionInfo, Mocap, SetFile};
use crate::io::{self, Format, IoError, LoadOptions, SaveOptions};
use crate::model::{MarkerIndex, MarkerModel, ModelError, Recording};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// A rigid correction stage, in the order they run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CorrectionStage {
    Within,
    Between,
    Across,
    Outlier,
    Posture,
    Pca,
    Learned,
}

impl CorrectionStage {
    pub const ALL: [CorrectionStage; 7] = [
        CorrectionStage::Within,
        CorrectionStage::Between,
        CorrectionStage::Across,
        CorrectionStage::Outlier,
        CorrectionStage::Posture,
        CorrectionStage::Pca,
        CorrectionStage::Learned,
    ];

    pub fn name(self) -> &'static str {
        match self {
            CorrectionStage::Within => "within",
            CorrectionStage::Between => "between",
            CorrectionStage::Across => "across",
            CorrectionStage::Outlier => "outlier",
            CorrectionStage::Posture => "posture",
            CorrectionStage::Pca => "pca",
            CorrectionStage::Learned => "learned",
        }
    }

    /// Parses a comma-separated list ("within,between" or "all"), sorted into run order.
    pub fn parse_list(text: &str) -> Result<Vec<CorrectionStage>, String> {
        let mut out = Vec::new();
        for word in text.split(',').map(str::trim).filter(|w| !w.is_empty()) {
            if word == "all" {
                out.extend(CorrectionStage::ALL);
                continue;
            }
            let stage = CorrectionStage::ALL
                .into_iter()
                .find(|s| s.name() == word)
                .ok_or_else(|| {
                    format!(
                        "unknown stage \"{word}\" (within, between, across, outlier, posture, pca, learned, or all)"
                    )
                })?;
            out.push(stage);
        }
        out.sort();
        out.dedup();
        if out.is_empty() {
            return Err("no stage given".into());
        }
        Ok(out)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("{path}: {err}")]
    Model { path: PathBuf, err: ModelError },
    #[error("{0}")]
    Input(String),
    #[error("the learned stage: {0}")]
    Learned(#[from] LearnedError),
}

/// One block: a file, its recording in model order, and what is needed to store it back.
pub struct Block {
    pub path: PathBuf,
    /// In model order.
    pub recording: Recording,
    /// The file's recording (all its markers, in file order).
    file_recording: Recording,
    /// For each model marker, its column in the file.
    columns: Vec<MarkerIndex>,
    /// The parsed .set file and its mocap array, for .set input.
    set: Option<(SetFile, Mocap)>,
}

/// Loads one block with the given model.
pub fn load_block(
    path: &Path,
    opts: &LoadOptions,
    model: &MarkerModel,
) -> Result<Block, PipelineError> {
    load_block_with(path, opts, Some(model)).map(|(block, _)| block)
}

/// Loads one block with the given model, or without one the file's default: `audiomaze32`
/// for .set files, else a preset whose labels the file carries. Returns the model used.
pub fn load_block_with(
    path: &Path,
    opts: &LoadOptions,
    model: Option<&MarkerModel>,
) -> Result<(Block, MarkerModel), PipelineError> {
    let is_set = Format::from_path(path) == Some(Format::EeglabSet);
    let model = match model {
        Some(m) => Some(m.clone()),
        None if is_set => Some(MarkerModel::audiomaze32()),
        None => None,
    };
    let mut opts = opts.clone();
    if opts.markers.is_none() {
        opts.markers = model.as_ref().map(|m| m.marker_count);
    }
    let (file_recording, set) = if is_set {
        let set = SetFile::read(path)?;
        let mocap = set.mocap(&opts)?;
        (mocap.recording.clone(), Some((set, mocap)))
    } else {
        (io::load(path, &opts)?, None)
    };
    let model = match model {
        Some(m) => m,
        None => io::auto_model(&file_recording).ok_or_else(|| {
            PipelineError::Input(format!(
                "{}: no marker model matches this file's labels; give --model (a preset: audiomaze32, cmu41; or a TOML file)",
                path.display()
            ))
        })?,
    };
    let opened = io::bind(file_recording.clone(), Some(model.clone())).map_err(|err| {
        PipelineError::Model {
            path: path.to_owned(),
            err,
        }
    })?;
    let block = Block {
        path: path.to_owned(),
        recording: opened.recording,
        file_recording,
        columns: opened.columns,
        set,
    };
    Ok((block, model))
}

/// The blocks of each subject, as paths.
#[derive(Clone, Debug, PartialEq)]
pub struct StudyPaths {
    pub subjects: Vec<SubjectPaths>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct SubjectPaths {
    pub name: String,
    pub blocks: Vec<PathBuf>,
}

/// Files a folder-per-subject study takes as blocks: recordings by extension, leaving out
/// backups and the demo's ground truth (`NAME.truth.EXT`).
fn is_block_file(path: &Path) -> bool {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    Format::from_path(path).is_some() && !name.contains(".truth.") && !name.ends_with(".bak")
}

/// Reads the command line's inputs: files are the blocks of one subject; folders are one
/// subject each, their recordings (sorted by name) its blocks.
pub fn study_from_args(inputs: &[PathBuf]) -> Result<StudyPaths, PipelineError> {
    if inputs.is_empty() {
        return Err(PipelineError::Input("no input files".into()));
    }
    let dirs = inputs.iter().filter(|p| p.is_dir()).count();
    if dirs == 0 {
        return Ok(StudyPaths {
            subjects: vec![SubjectPaths {
                name: "subject".into(),
                blocks: inputs.to_vec(),
            }],
        });
    }
    if dirs != inputs.len() {
        return Err(PipelineError::Input(
            "give either files (the blocks of one subject) or folders (one per subject), not both"
                .into(),
        ));
    }
    let mut subjects = Vec::new();
    for dir in inputs {
        let mut blocks: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| IoError::os(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && is_block_file(p))
            .collect();
        blocks.sort();
        if blocks.is_empty() {
            return Err(PipelineError::Input(format!(
                "{}: no recordings (.set, .c3d, .trc, .csv, .tsv) in this subject folder",
                dir.display()
            )));
        }
        subjects.push(SubjectPaths {
            name: dir
                .file_name()
                .map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into()),
            blocks,
        });
    }
    Ok(StudyPaths { subjects })
}

/// What the stages did to a study.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CorrectionReport {
    pub stages: Vec<CorrectionStage>,
    /// Per subject, per block: the within-block report.
    pub within: Vec<Vec<WithinReport>>,
    /// Per subject.
    pub between: Vec<DeadMarkerReport>,
    pub across: Option<DeadMarkerReport>,
    /// Per subject, per block: the non-rigid stages' report.
    pub nonrigid: Vec<Vec<NonRigidReport>>,
    /// Per subject: the learned stage's report (one entry per mirror map used).
    pub learned: Vec<Vec<LearnedReport>>,
}

/// Runs the stages over the recordings (`subjects[s][b]`, model order), in place.
///
/// `save_learned[s][0]`, when given, is the path prefix under which the learned stage saves
/// the networks it trains for subject s (on all its blocks).
pub fn run_stages(
    subjects: &mut [Vec<Recording>],
    model: &MarkerModel,
    stages: &[CorrectionStage],
    save_learned: Option<&[Vec<PathBuf>]>,
) -> Result<CorrectionReport, PipelineError> {
    let mut report = CorrectionReport {
        stages: stages.to_vec(),
        ..Default::default()
    };
    if stages.contains(&CorrectionStage::Within) {
        for blocks in subjects.iter_mut() {
            let mut reports = Vec::new();
            for rec in blocks.iter_mut() {
                let (out, r) = correct_within(rec, model);
                *rec = out;
                reports.push(r);
            }
            report.within.push(reports);
        }
    }
    if stages.contains(&CorrectionStage::Between) {
        for blocks in subjects.iter_mut() {
            let (out, r) = correct_between(blocks, model);
            *blocks = out;
            report.between.push(r);
        }
    }
    if stages.contains(&CorrectionStage::Across) {
        let (out, r) = correct_across(subjects, model);
        for (s, blocks) in out.into_iter().enumerate() {
            subjects[s] = blocks;
        }
        report.across = Some(r);
    }
    let nr = NonRigidStages {
        outlier: stages.contains(&CorrectionStage::Outlier),
        posture: stages.contains(&CorrectionStage::Posture),
        pca: stages.contains(&CorrectionStage::Pca),
    };
    if nr != NonRigidStages::default() {
        for blocks in subjects.iter_mut() {
            let mut reports = Vec::new();
            for rec in blocks.iter_mut() {
                let (out, r) = correct_nonrigid(rec, model, nr);
                *rec = out;
                reports.push(r);
            }
            report.nonrigid.push(reports);
        }
    }
    if stages.contains(&CorrectionStage::Learned) {
        // One network per subject: saved under its first block's prefix.
        let prefix = |si: usize| save_learned.and_then(|p| p.get(si)?.first().cloned());
        let (out, r) = correct_learned_study(subjects, model, &prefix)?;
        for (s, blocks) in out.into_iter().enumerate() {
            subjects[s] = blocks;
        }
        report.learned = r;
    }
    Ok(report)
}

/// Where results go.
#[derive(Clone, Debug, PartialEq)]
pub enum Output {
    /// Back into the input file (a `.bak` kept unless backups are off). A .set file keeps its
    /// raw data and gains `phaseSpaceCorrected`; other formats are overwritten.
    InPlace,
    /// Into this folder, under the input's file name.
    Dir(PathBuf),
}

/// Stores a block's corrected recording (model order). Returns the path written and a note
/// when the output differs from what was asked (a v7.3 .set written as MAT v7 beside it).
pub fn store_block(
    block: &mut Block,
    corrected: &Recording,
    output: &Output,
    info: &CorrectionInfo,
    backup: bool,
) -> Result<(PathBuf, Option<String>), PipelineError> {
    let target = match output {
        Output::InPlace => block.path.clone(),
        Output::Dir(dir) => dir.join(block.path.file_name().unwrap_or_default()),
    };
    let mut full = block.file_recording.clone();
    full.put_markers(corrected, &block.columns)
        .map_err(|e| IoError::format(&block.path, e.to_string()))?;
    match &mut block.set {
        Some((set, mocap)) => {
            set.store_corrected(mocap, &full, info)?;
            let written = set.write(&target, backup)?;
            let note = (written != target).then(|| {
                format!(
                    "{} is MAT v7.3 (HDF5), which mocapfix reads but does not write: the result went to {} as MAT v7",
                    block.path.display(),
                    written.display()
                )
            });
            Ok((written, note))
        }
        None => {
            io::save(
                &full,
                &target,
                &SaveOptions {
                    units: full.source.units,
                    backup,
                },
            )?;
            Ok((target, None))
        }
    }
}
