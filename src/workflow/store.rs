//! Storing a correction: a block's corrected recording written back into its file's layout
//! (a .set keeps its raw data and gains `phaseSpaceCorrected`; other formats are rewritten),
//! atomically, with a backup unless told otherwise; and the files stages produced beside
//! the recordings (trained networks).

use super::WorkflowError;
use super::open::{Block, FileData, FileRecording, reread_set};
use super::study::StudyPaths;
use crate::engine::run::{RunReport, Scoped};
use crate::engine::stage::{Artefact, Stage};
use crate::io::eeglab::{CorrectionInfo, EncodedCorrection};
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
///
/// `corrected` may be given owned: its samples are then let go as soon as they are encoded,
/// before the file is written (an hour's are 0.9 GB).
pub fn store_block(
    block: &mut Block,
    corrected: std::borrow::Cow<'_, Recording>,
    target: &Path,
    info: &CorrectionInfo,
    backup: bool,
) -> Result<(PathBuf, Option<String>), WorkflowError> {
    if let Some(dir) = target.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| IoError::os(dir, e))?;
    }
    // The file's recording with the corrected markers in their columns (the file's own
    // taken, not copied, where it was read for this).
    let full_of = |file: std::borrow::Cow<'_, Recording>,
                   corrected: std::borrow::Cow<'_, Recording>|
     -> Result<Recording, WorkflowError> {
        match block.file_recording {
            FileRecording::Kept => {
                let mut full = file.into_owned();
                full.put_markers(&corrected, &block.columns)
                    .map_err(|e| IoError::format(&block.path, e.to_string()))?;
                Ok(full)
            }
            // Every column is the corrected recording's: only the file's labels and source
            // are its own.
            FileRecording::Bound => {
                let (labels, source) = (file.labels().to_vec(), file.source.clone());
                drop(file);
                let mut full = corrected.into_owned();
                full.set_labels(labels);
                full.source = source;
                Ok(full)
            }
        }
    };
    match &block.file {
        FileData::Set(read) => {
            let set = match block.file_recording {
                // What is stored of a recording is its samples, provenance and expected
                // errors (the labels are the file's): the corrected one as it is, no copy,
                // encoded and let go before the file is read again, which then needs its
                // layout only (the units are the opened recording's).
                FileRecording::Bound => {
                    let units = block.recording.source.units;
                    let encoded =
                        EncodedCorrection::new(&block.path, read.shape, units, &corrected, info)?;
                    drop(corrected);
                    let (mut set, mocap, _) = reread_set(&block.path, read, Some(units))?;
                    set.store_encoded(&mocap, encoded)?;
                    set
                }
                FileRecording::Kept => {
                    let (mut set, mut mocap, _) = reread_set(&block.path, read, None)?;
                    let shell = mocap.recording.without_frames();
                    let file = std::mem::replace(&mut mocap.recording, shell);
                    let full = full_of(std::borrow::Cow::Owned(file), corrected)?;
                    set.store_corrected(&mocap, &full, info)?;
                    set
                }
            };
            let written = set.write(target, backup)?;
            drop(set);
            if written == block.path {
                // Stored in place: the file opened is now the one written.
                let hash = io::hash_file(&written)?;
                if let FileData::Set(read) = &mut block.file {
                    read.hash = hash;
                }
            }
            let note = (written != target).then(|| {
                format!(
                    "{} is MAT v7.3 (HDF5), which mocapfix reads but does not write: the result went to {} as MAT v7",
                    block.path.display(),
                    written.display()
                )
            });
            Ok((written, note))
        }
        FileData::Other(file) => {
            let full = full_of(std::borrow::Cow::Borrowed(file), corrected)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate, write};
    use crate::io::eeglab::SetLayout;
    use crate::model::{MarkerIndex, Provenance};

    fn demo_set(dir: &Path) -> PathBuf {
        let demo = generate(&DemoConfig {
            seconds: 2.0,
            seed: 4,
            ..Default::default()
        });
        let path = dir.join("walk.set");
        write(&demo, &path, SetLayout::EegVariable).unwrap();
        path
    }

    /// The block's recording with one missing sample filled.
    fn corrected_of(block: &Block) -> Recording {
        let mut rec = block.recording.clone();
        let (f, m) = (0..rec.frames())
            .flat_map(|f| (0..rec.markers()).map(move |m| (f, MarkerIndex(m))))
            .find(|&(f, m)| !rec.is_valid(f, m))
            .unwrap();
        rec.set(
            f,
            m,
            [1.0, 2.0, 3.0],
            Provenance::filled(crate::model::FillMethod::Spline),
        );
        rec
    }

    #[test]
    fn a_set_changed_on_disk_since_it_was_opened_is_not_stored_into() {
        let dir = tempfile::tempdir().unwrap();
        let path = demo_set(dir.path());
        let mut block = super::super::open::open(&path, &Default::default(), None).unwrap();
        let corrected = corrected_of(&block);
        let info = correction_info(block.model().unwrap(), &[]);
        // Another program saves the dataset meanwhile (here: one byte of its header text).
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[10] ^= 0x01;
        std::fs::write(&path, &bytes).unwrap();
        let err = store_block(
            &mut block,
            std::borrow::Cow::Borrowed(&corrected),
            &path,
            &info,
            true,
        )
        .unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("walk.set") && msg.contains("changed on disk since it was opened"),
            "{msg}"
        );
        assert_eq!(
            std::fs::read(&path).unwrap(),
            bytes,
            "the file is left as it is"
        );
        assert!(
            !path.with_extension("set.bak").exists() && !dir.path().join("walk.set.bak").exists()
        );
    }

    #[test]
    fn a_set_stored_in_place_can_be_stored_into_again() {
        let dir = tempfile::tempdir().unwrap();
        let path = demo_set(dir.path());
        let original = std::fs::read(&path).unwrap();
        let mut block = super::super::open::open(&path, &Default::default(), None).unwrap();
        let corrected = corrected_of(&block);
        let info = correction_info(block.model().unwrap(), &[]);
        store_block(
            &mut block,
            std::borrow::Cow::Borrowed(&corrected),
            &path,
            &info,
            true,
        )
        .unwrap();
        let first = std::fs::read(&path).unwrap();
        assert_ne!(first, original);
        // The app stores a second correction of the same open file.
        store_block(
            &mut block,
            std::borrow::Cow::Borrowed(&corrected),
            &path,
            &info,
            true,
        )
        .unwrap();
        assert_eq!(
            std::fs::read(dir.path().join("walk.set.bak")).unwrap(),
            original
        );
        assert_eq!(
            std::fs::read(dir.path().join("walk.set.prev.bak")).unwrap(),
            first
        );
        // And what is stored reads back as the correction.
        let set = crate::io::eeglab::SetFile::read(&path).unwrap();
        assert!(set.audiomaze("phaseSpaceCorrected").is_some());
    }

    #[test]
    fn a_correction_encoded_before_the_file_is_read_again_stores_as_the_direct_way() {
        // The store encodes a correction of every marker in file order before reading the
        // file again (so the corrected recording can go first); the file must come out as
        // storing into the file read afresh makes it, Conf and trigger channels included.
        let dir = tempfile::tempdir().unwrap();
        let path = demo_set(dir.path());
        let mut block = super::super::open::open(&path, &Default::default(), None).unwrap();
        assert_eq!(block.file_recording, FileRecording::Bound);
        let corrected = corrected_of(&block);
        let info = correction_info(block.model().unwrap(), &[]);
        let via_block = dir.path().join("out").join("walk.set");
        store_block(
            &mut block,
            std::borrow::Cow::Owned(corrected.clone()),
            &via_block,
            &info,
            false,
        )
        .unwrap();
        let FileData::Set(read) = &block.file else {
            panic!("a .set block")
        };
        let mut set = crate::io::eeglab::SetFile::read(&path).unwrap();
        let mocap = set.mocap(&read.opts).unwrap();
        set.store_corrected(&mocap, &corrected, &info).unwrap();
        let direct = dir.path().join("direct.set");
        set.write(&direct, false).unwrap();
        assert_eq!(
            std::fs::read(&via_block).unwrap(),
            std::fs::read(&direct).unwrap()
        );
    }
}
