//! Storing a correction: a block's corrected recording written back into its file's layout
//! (a .set keeps its raw data and gains `phaseSpaceCorrected`; other formats are rewritten),
//! atomically, with a backup unless told otherwise; and the files stages produced beside
//! the recordings (trained networks).

use super::WorkflowError;
use super::open::{Block, FileData, FileRecording};
use super::study::StudyPaths;
use crate::engine::run::{RunReport, Scoped};
use crate::engine::stage::{Artefact, Stage};
use crate::io::eeglab::CorrectionInfo;
use crate::io::{self, IoError, SaveOptions};
use crate::model::{MarkerModel, Recording};
use std::path::{Path, PathBuf};

/// Where results go.
#[derive(Clone, Debug, PartialEq)]
pub enum Output {
    /// Back into the input file (a `.bak` kept unless backups are off). A .set file keeps its
    /// raw data and gains `phaseSpaceCorrected`; other formats are overwritten.
    InPlace,
    /// Into this folder, under the input's file name (in a folder per subject when the
    /// subjects came from folders).
    Dir(PathBuf),
}

impl Output {
    /// The file block `path` of subject `subject` is written to.
    pub fn target(&self, path: &Path, subject: &str, by_folder: bool) -> PathBuf {
        match self {
            Output::InPlace => path.to_owned(),
            Output::Dir(d) if by_folder => {
                d.join(subject).join(path.file_name().unwrap_or_default())
            }
            Output::Dir(d) => d.join(path.file_name().unwrap_or_default()),
        }
    }
}

/// What a .set records of the correction stored into it.
pub fn correction_info(model: &MarkerModel, stages: &[&Stage]) -> CorrectionInfo {
    CorrectionInfo {
        model_toml: model.to_toml(),
        params_toml: model.params.to_toml(),
        stages: stages.iter().map(|s| s.name.to_owned()).collect(),
    }
}

/// Stores a block's corrected recording (model order) at `target` (the block's own file for
/// a correction in place). Returns the path written and a note when it differs from the one
/// asked for (a v7.3 .set written as MAT v7 beside it).
pub fn store_block(
    block: &mut Block,
    corrected: &Recording,
    target: &Path,
    info: &CorrectionInfo,
    backup: bool,
) -> Result<(PathBuf, Option<String>), WorkflowError> {
    if let Some(dir) = target.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| IoError::os(dir, e))?;
    }
    // The file's recording with the corrected markers in their columns.
    let full = match block.file_recording {
        FileRecording::Kept => {
            let mut full = block.file.recording().clone();
            full.put_markers(corrected, &block.columns)
                .map_err(|e| IoError::format(&block.path, e.to_string()))?;
            full
        }
        // Every column is the corrected recording's: only the file's labels and source are
        // its own.
        FileRecording::Bound => {
            let file = block.file.recording();
            let mut full = corrected.clone();
            full.set_labels(file.labels().to_vec());
            full.source = file.source.clone();
            full
        }
    };
    match &mut block.file {
        FileData::Set(set, mocap) => {
            set.store_corrected(mocap, &full, info)?;
            let written = set.write(target, backup)?;
            let note = (written != target).then(|| {
                format!(
                    "{} is MAT v7.3 (HDF5), which mocapfix reads but does not write: the result went to {} as MAT v7",
                    block.path.display(),
                    written.display()
                )
            });
            Ok((written, note))
        }
        FileData::Other(_) => {
            io::save(
                &full,
                target,
                &SaveOptions {
                    units: full.source.units,
                    backup,
                },
            )?;
            Ok((target.to_owned(), None))
        }
    }
}

/// Saves the networks (and any other artefacts) the stages of `run` produced into `dir`:
/// `DIR/STEM.NAME.safetensors` for a subject's artefacts under its first block's stem
/// (`DIR/SUBJECT.STEM...` when there are several subjects). Returns the files written.
pub fn save_artefacts(
    run: &RunReport,
    study: &StudyPaths,
    dir: &Path,
) -> Result<Vec<PathBuf>, WorkflowError> {
    std::fs::create_dir_all(dir).map_err(|e| IoError::os(dir, e))?;
    let several = study.subjects.len() > 1;
    let prefix = |s: usize| -> Option<String> {
        let subject = study.subjects.get(s)?;
        let stem = subject
            .blocks
            .first()?
            .file_stem()?
            .to_string_lossy()
            .into_owned();
        Some(if several {
            format!("{}.{stem}", subject.name)
        } else {
            stem
        })
    };
    let mut written = Vec::new();
    for k in &run.keyed {
        let per_subject: Vec<(usize, &dyn crate::engine::stage::Report)> = match &k.reports {
            Scoped::Subjects(v) => v.iter().enumerate().map(|(s, r)| (s, &**r)).collect(),
            Scoped::Blocks(v) => v
                .iter()
                .enumerate()
                .flat_map(|(s, b)| b.iter().map(move |r| (s, &**r)))
                .collect(),
            Scoped::Study(r) => vec![(0, &**r)],
        };
        for (s, report) in per_subject {
            for artefact in report.artefacts() {
                let Some(prefix) = prefix(s) else { continue };
                match artefact {
                    Artefact::Network { name, network } => {
                        let path = dir.join(format!("{prefix}.{name}.safetensors"));
                        io::network::save(&path, &network)?;
                        written.push(path);
                    }
                }
            }
        }
    }
    Ok(written)
}
