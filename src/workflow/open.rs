//! Opening a recording for work: the file read (an EEGLAB .set through its own layer, every
//! other format by `io::load`), a marker model chosen (the one given; for a .set the
//! `audiomaze32` suit; else a preset whose labels the file carries), the markers put in
//! model order, and what storing a correction back into the file needs kept beside it.

use super::WorkflowError;
use crate::io::eeglab::{Mocap, SetFile};
use crate::io::{self, Format, LoadOptions};
use crate::model::{MarkerIndex, MarkerModel, Recording};
use std::path::{Path, PathBuf};

/// Where an open block's marker model came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelSource {
    Given,
    /// The default for EEGLAB files (`audiomaze32`).
    SetDefault,
    /// A preset every one of whose labels the file carries.
    MatchedLabels,
    /// No model applies.
    None,
}

/// One open block: its recording (in model order when a model applies) and what is needed
/// to store a correction back.
pub struct Block {
    pub path: PathBuf,
    pub recording: Recording,
    pub model: Option<MarkerModel>,
    pub model_source: ModelSource,
    /// The markers the file holds (the recording keeps the model's).
    pub file_markers: usize,
    /// The file as read.
    pub(super) file: FileData,
    /// For each marker of `recording`, its column in the file.
    pub(super) columns: Vec<MarkerIndex>,
    pub(super) file_recording: FileRecording,
}

/// A file as read, for storing back into it.
pub(super) enum FileData {
    /// The parsed .set file and its mocap array (which holds the file's recording).
    Set(Box<SetFile>, Box<Mocap>),
    /// Any other format: its recording (all its markers, in file order).
    Other(Box<Recording>),
}

impl FileData {
    /// The file's recording: all its markers in file order, or without any frames when the
    /// block's recording holds them all in that order ([`FileRecording::Bound`]).
    pub(super) fn recording(&self) -> &Recording {
        match self {
            FileData::Set(_, mocap) => &mocap.recording,
            FileData::Other(r) => r,
        }
    }

    fn recording_mut(&mut self) -> &mut Recording {
        match self {
            FileData::Set(_, mocap) => &mut mocap.recording,
            FileData::Other(r) => r,
        }
    }
}

/// Where the file's own recording is kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum FileRecording {
    /// In [`FileData`], all its markers (the model keeps some, or reorders them).
    Kept,
    /// The block's recording is the file's, every marker in file order: the file data keeps
    /// only its labels and source (no second copy of an hour's samples); storing takes the
    /// samples from the corrected recording.
    Bound,
}

impl Block {
    /// The model, or an error naming the file when none applies.
    pub fn model(&self) -> Result<&MarkerModel, WorkflowError> {
        self.model.as_ref().ok_or_else(|| {
            WorkflowError::Input(format!(
                "{}: no marker model matches this file's labels; give --model (a preset: audiomaze32, cmu41; or a TOML file)",
                self.path.display()
            ))
        })
    }
}

/// The model a file takes without one given, decided by its name alone: for a .set the
/// `audiomaze32` suit (else the labels decide once the file is read).
pub(super) fn default_model_by_name(path: &Path) -> Option<MarkerModel> {
    (Format::from_path(path) == Some(Format::EeglabSet)).then(MarkerModel::audiomaze32)
}

/// Opens `path` with `model`, or without one the file's default (see the module notes).
pub fn open(
    path: &Path,
    opts: &LoadOptions,
    model: Option<&MarkerModel>,
) -> Result<Block, WorkflowError> {
    let is_set = Format::from_path(path) == Some(Format::EeglabSet);
    let (model, source) = match (model, default_model_by_name(path)) {
        (Some(m), _) => (Some(m.clone()), ModelSource::Given),
        (None, Some(m)) => (Some(m), ModelSource::SetDefault),
        (None, None) => (None, ModelSource::None),
    };
    let mut opts = opts.clone();
    if opts.markers.is_none() {
        opts.markers = model.as_ref().map(|m| m.marker_count);
    }
    let file = if is_set {
        let set = SetFile::read(path)?;
        let mut mocap = set.mocap(&opts)?;
        mocap.recording.source.path = Some(path.to_owned());
        io::require_frames(&mocap.recording, path)?;
        FileData::Set(Box::new(set), Box::new(mocap))
    } else {
        FileData::Other(Box::new(io::load(path, &opts)?))
    };
    let read = file.recording();
    let read_markers = read.markers();
    let (model, source) = match model {
        Some(m) => (Some(m), source),
        None => match io::auto_model(read) {
            Some(m) => (Some(m), ModelSource::MatchedLabels),
            None => (None, ModelSource::None),
        },
    };
    let bound = io::bind(read.clone(), model.clone()).map_err(|err| WorkflowError::Model {
        path: path.to_owned(),
        err,
    })?;
    let mut file = file;
    let file_recording = if bound.columns.len() == read_markers
        && bound.columns.iter().enumerate().all(|(i, c)| c.0 == i)
    {
        let r = file.recording_mut();
        let shell = Recording::new_missing(r.rate_hz(), r.labels().to_vec(), 0, r.source.clone())
            .map_err(|e| crate::io::IoError::format(path, e.to_string()))?;
        *r = shell;
        FileRecording::Bound
    } else {
        FileRecording::Kept
    };
    Ok(Block {
        path: path.to_owned(),
        recording: bound.recording,
        model,
        model_source: source,
        file_markers: bound.file_markers,
        file,
        columns: bound.columns,
        file_recording,
    })
}

/// The blocks of a study, opened: the first block decides the model when none is given and
/// the others are read with it.
pub fn open_study(
    study: &super::StudyPaths,
    opts: &LoadOptions,
    model: Option<&MarkerModel>,
) -> Result<(Vec<Vec<Block>>, MarkerModel), WorkflowError> {
    let mut model = model.cloned();
    let mut out = Vec::with_capacity(study.subjects.len());
    for subject in &study.subjects {
        let mut blocks = Vec::with_capacity(subject.blocks.len());
        for path in &subject.blocks {
            let block = open(path, opts, model.as_ref())?;
            model = Some(block.model()?.clone());
            blocks.push(block);
        }
        out.push(blocks);
    }
    let model = model.ok_or_else(|| WorkflowError::Input("no input files".into()))?;
    Ok((out, model))
}
