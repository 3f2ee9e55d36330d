//! Opening a recording for work: the file read (an EEGLAB .set through its own layer, every
//! other format by `io::load`), a marker model chosen (the one given; for a .set the
//! `audiomaze32` suit; else a preset whose labels the file carries), the markers put in
//! model order, and what storing a correction back into the file needs kept beside it.

use super::WorkflowError;
use crate::io::eeglab::{Mocap, MocapShape, SetFile};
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
    /// A .set: what identifies it and how its motion capture was read. It is read again
    /// when a correction is stored (it must still be the file opened: [`SetRead::hash`]), so
    /// an hour's file (0.9 GB) is not held while the stages run.
    Set(Box<SetRead>),
    /// Any other format: its recording (all its markers, in file order).
    Other(Box<Recording>),
}

/// A .set as opened.
pub(super) struct SetRead {
    /// The BLAKE3 hash of its bytes when opened (or last stored in place).
    pub(super) hash: [u8; 32],
    /// How its phaseSpaceData was read (the same reading gives the same columns).
    pub(super) opts: LoadOptions,
    /// Its phaseSpaceData's layout, class and size, for encoding a correction before the
    /// file is read again.
    pub(super) shape: MocapShape,
    /// Why a correction could not be stored into it, if it could not (too large for a MAT
    /// v7 variable): a correction says so before it starts.
    pub(super) cannot_store: Option<String>,
}

impl Block {
    /// An error naming the file if a correction of this block could not be stored into it.
    pub fn check_storable(&self) -> Result<(), WorkflowError> {
        match &self.file {
            FileData::Set(read) => match &read.cannot_store {
                Some(why) => Err(WorkflowError::Input(why.clone())),
                None => Ok(()),
            },
            FileData::Other(_) => Ok(()),
        }
    }
}

/// Whether a block's markers are all of the file's, in file order.
fn is_identity(columns: &[MarkerIndex], file_markers: usize) -> bool {
    columns.len() == file_markers && columns.iter().enumerate().all(|(i, c)| c.0 == i)
}

/// Reads the .set `path` again for storing into it: it must be the file opened (`hash`).
/// Returns the file, its motion capture read as when it was opened, and the hash. With
/// `units` (the ones the opened recording has), the samples are not read: the recording
/// returned has no frames (what a correction of every marker in file order needs).
pub(super) fn reread_set(
    path: &Path,
    read: &SetRead,
    units: Option<crate::model::LengthUnit>,
) -> Result<(SetFile, Mocap, [u8; 32]), WorkflowError> {
    let (set, hash) = SetFile::read_hashed(path)?;
    if hash != read.hash {
        return Err(WorkflowError::Input(format!(
            "{}: the file changed on disk since it was opened; nothing was stored (open it again to correct what it holds now)",
            path.display()
        )));
    }
    let mut mocap = match units {
        Some(units) => set.mocap_layout(&LoadOptions {
            units: Some(units),
            ..read.opts.clone()
        })?,
        None => set.mocap(&read.opts)?,
    };
    mocap.recording.source.path = Some(path.to_owned());
    Ok((set, mocap, hash))
}

/// Reads the .set `path`, its motion capture with `opts`, and the hash of its bytes.
fn read_set(path: &Path, opts: &LoadOptions) -> Result<(SetFile, Mocap, [u8; 32]), WorkflowError> {
    let (set, hash) = SetFile::read_hashed(path)?;
    let mut mocap = set.mocap(opts)?;
    mocap.recording.source.path = Some(path.to_owned());
    Ok((set, mocap, hash))
}

/// How the block's recording stands to the file's.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum FileRecording {
    /// The model keeps some of the file's markers, or reorders them: storing puts the
    /// corrected ones into the file's recording (kept in [`FileData`], or for a .set read
    /// again).
    Kept,
    /// The block's recording is the file's, every marker in file order: storing takes the
    /// samples from the corrected recording, the labels and source from the file.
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
    // A .set's recording is read, bound, then let go with the file's bytes (see `SetRead`).
    let (read, set_read) = if is_set {
        let (set, mocap, hash) = read_set(path, &opts)?;
        io::require_frames(&mocap.recording, path)?;
        let shape = mocap.shape();
        let cannot_store = set
            .check_correction_fits(&shape)
            .err()
            .map(|e| e.to_string());
        drop(set);
        (
            mocap.recording,
            Some(SetRead {
                hash,
                opts: opts.clone(),
                shape,
                cannot_store,
            }),
        )
    } else {
        (io::load(path, &opts)?, None)
    };
    let read_markers = read.markers();
    let (model, source) = match model {
        Some(m) => (Some(m), source),
        None => match io::auto_model(&read) {
            Some(m) => (Some(m), ModelSource::MatchedLabels),
            None => (None, ModelSource::None),
        },
    };
    let bind = |read: Recording| {
        io::bind(read, model.clone()).map_err(|err| WorkflowError::Model {
            path: path.to_owned(),
            err,
        })
    };
    // A .set's recording goes into the block's (storing reads the file again); another
    // file's is kept beside it unless the block's is all of it in file order.
    let (bound, file) = match set_read {
        Some(r) => (bind(read)?, FileData::Set(Box::new(r))),
        None => {
            let bound = bind(read.clone())?;
            let file = if is_identity(&bound.columns, read_markers) {
                read.without_frames()
            } else {
                read
            };
            (bound, FileData::Other(Box::new(file)))
        }
    };
    let file_recording = if is_identity(&bound.columns, read_markers) {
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
