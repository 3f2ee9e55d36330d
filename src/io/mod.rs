//! File formats. No UI.
//!
//! Every reader returns a [`Recording`] in millimetres with provenance `Measured` or
//! `Missing`, and every error names the file and the problem. Writers never leave a
//! half-written file: they write beside the target and rename (see [`atomic`]).

pub mod atomic;
pub mod c3d;
pub mod csv;
pub mod eeglab;
pub mod mat;
pub mod network;
pub mod trc;
pub mod video;

use crate::model::axes::detect_up_from_cloud;
use crate::model::{LengthUnit, MarkerIndex, MarkerModel, ModelError, Recording};
use std::path::{Path, PathBuf};

/// An I/O problem, always naming the file.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error("{}: {err}", path.display())]
    Os {
        path: PathBuf,
        // Not a `source`: the message already carries it, and error chains would repeat it.
        err: std::io::Error,
    },
    #[error("{}: {problem}", path.display())]
    Format { path: PathBuf, problem: String },
    #[error("{}: {err}", path.display())]
    Model { path: PathBuf, err: ModelError },
    #[error("{}: unknown file type (expected {expected})", path.display())]
    UnknownType { path: PathBuf, expected: String },
}

impl IoError {
    pub fn os(path: &Path, err: std::io::Error) -> Self {
        IoError::Os {
            path: path.to_owned(),
            err,
        }
    }

    pub fn format(path: &Path, problem: impl Into<String>) -> Self {
        IoError::Format {
            path: path.to_owned(),
            problem: problem.into(),
        }
    }
}

/// What the user may tell a reader that the file does not say.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// Override the length unit (otherwise declared by the file, or guessed for CSV).
    pub units: Option<LengthUnit>,
    /// Override the sample rate.
    pub rate_hz: Option<f64>,
    /// The marker count, where the file's layout needs it (EEGLAB phaseSpaceData).
    pub markers: Option<usize>,
    /// How EEGLAB phaseSpaceData is oriented, where its dims allow several readings.
    pub mocap_layout: Option<eeglab::Orientation>,
}

/// Options for writers.
#[derive(Clone, Debug)]
pub struct SaveOptions {
    /// The unit to store lengths in.
    pub units: LengthUnit,
    /// Keep `NAME.bak` when overwriting an existing file.
    pub backup: bool,
}

impl Default for SaveOptions {
    fn default() -> Self {
        SaveOptions {
            units: LengthUnit::Millimetres,
            backup: true,
        }
    }
}

/// File formats mocapfix knows: the one list every extension list (help texts, error
/// messages, the app's file dialogs, which files of a folder are blocks) comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    EeglabSet,
    C3d,
    Trc,
    Csv,
}

impl Format {
    pub const ALL: [Format; 4] = [Format::EeglabSet, Format::C3d, Format::Trc, Format::Csv];

    /// Its file extensions, lower case, without the dot.
    pub fn extensions(self) -> &'static [&'static str] {
        match self {
            Format::EeglabSet => &["set"],
            Format::C3d => &["c3d"],
            Format::Trc => &["trc"],
            Format::Csv => &["csv", "tsv"],
        }
    }

    /// Its name in dialogs.
    pub fn name(self) -> &'static str {
        match self {
            Format::EeglabSet => "EEGLAB",
            Format::C3d => "C3D",
            Format::Trc => "TRC",
            Format::Csv => "CSV",
        }
    }

    /// A file of this format can be written from any recording (a .set is not: corrections
    /// are stored into the .set they came from).
    pub fn writable(self) -> bool {
        self != Format::EeglabSet
    }

    pub fn from_path(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Format::ALL
            .into_iter()
            .find(|f| f.extensions().contains(&ext.as_str()))
    }
}

/// The extensions mocapfix reads (`writable: false`) or writes (`true`).
pub fn extensions(writable: bool) -> Vec<&'static str> {
    Format::ALL
        .into_iter()
        .filter(|f| !writable || f.writable())
        .flat_map(|f| f.extensions().iter().copied())
        .collect()
}

/// The extensions as a text: ".set, .c3d, .trc, .csv, .tsv".
pub fn extension_list(writable: bool) -> String {
    extensions(writable)
        .iter()
        .map(|e| format!(".{e}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Reads any supported file, chosen by its extension.
pub fn load(path: &Path, opts: &LoadOptions) -> Result<Recording, IoError> {
    let mut rec = match Format::from_path(path) {
        Some(Format::C3d) => c3d::read(path, opts)?,
        Some(Format::Trc) => trc::read(path, opts)?,
        Some(Format::Csv) => csv::read(path, opts)?,
        Some(Format::EeglabSet) => eeglab::SetFile::read(path)?.mocap(opts)?.recording,
        None => {
            return Err(IoError::UnknownType {
                path: path.to_owned(),
                expected: extension_list(false),
            });
        }
    };
    rec.source.path = Some(path.to_owned());
    require_frames(&rec, path)?;
    Ok(rec)
}

/// A file from which no frame could be read is an error, not an empty recording (a C3D cut
/// short inside its parameter section reads as zero frames): the reader's warnings say why.
/// A partly readable file keeps its warnings and what could be read.
pub(crate) fn require_frames(rec: &Recording, path: &Path) -> Result<(), IoError> {
    if rec.frames() > 0 {
        return Ok(());
    }
    let why = match rec.source.warnings.as_slice() {
        [] => String::new(),
        w => format!(" ({})", w.join("; ")),
    };
    Err(IoError::format(
        path,
        format!("no frame could be read{why}"),
    ))
}

/// Writes a recording, format chosen by the extension, atomically.
pub fn save(rec: &Recording, path: &Path, opts: &SaveOptions) -> Result<(), IoError> {
    match Format::from_path(path) {
        Some(Format::C3d) => c3d::write(rec, path, opts),
        Some(Format::Trc) => trc::write(rec, path, opts),
        Some(Format::Csv) => csv::write(rec, path, opts),
        Some(Format::EeglabSet) => Err(IoError::format(
            path,
            "a new .set cannot be made from another format; corrections are stored into the .set they came from",
        )),
        None => Err(IoError::UnknownType {
            path: path.to_owned(),
            expected: extension_list(true),
        }),
    }
}

/// Reads a whole file, naming it on error.
pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>, IoError> {
    std::fs::read(path).map_err(|e| IoError::os(path, e))
}

/// The BLAKE3 hash of the file at `path`, read in pieces (not held whole).
pub(crate) fn hash_file(path: &Path) -> Result<[u8; 32], IoError> {
    let file = std::fs::File::open(path).map_err(|e| IoError::os(path, e))?;
    let mut h = blake3::Hasher::new();
    h.update_reader(file).map_err(|e| IoError::os(path, e))?;
    Ok(*h.finalize().as_bytes())
}

/// Reads a marker model: a preset name (`audiomaze32`, `cmu41`) or a path to a TOML file.
pub fn load_model(arg: &str) -> Result<MarkerModel, IoError> {
    let path = Path::new(arg);
    if path.exists() || arg.ends_with(".toml") {
        let text = std::fs::read_to_string(path).map_err(|e| IoError::os(path, e))?;
        MarkerModel::from_toml(&text).map_err(|err| IoError::Model {
            path: path.to_owned(),
            err,
        })
    } else {
        MarkerModel::preset(arg).map_err(|err| IoError::Model {
            path: path.to_owned(),
            err,
        })
    }
}

/// A recording opened for work: its markers in model order when a model applies.
#[derive(Clone, Debug)]
pub struct Opened {
    pub recording: Recording,
    pub model: Option<MarkerModel>,
    /// True when the model was picked because the file's labels match a preset.
    pub model_auto: bool,
    /// How many markers the file holds (the recording may keep fewer: the model's).
    pub file_markers: usize,
    /// For each marker of `recording`, its column in the file.
    pub columns: Vec<MarkerIndex>,
}

/// Opens a file with a model: the given one, or a preset whose labels the file carries.
/// The recording comes back in model order, with its up axis detected.
pub fn open(
    path: &Path,
    opts: &LoadOptions,
    model: Option<MarkerModel>,
) -> Result<Opened, IoError> {
    let is_set = Format::from_path(path) == Some(Format::EeglabSet);
    // EEGLAB files carry AudioMaze data: without a model, the audiomaze32 suit.
    let model = match model {
        None if is_set => Some((MarkerModel::audiomaze32(), true)),
        m => m.map(|m| (m, false)),
    };
    let mut opts = opts.clone();
    if opts.markers.is_none() {
        opts.markers = model.as_ref().map(|(m, _)| m.marker_count);
    }
    let rec = load(path, &opts)?;
    let (model, auto) = match model {
        Some((m, auto)) => (Some(m), auto),
        None => (auto_model(&rec), true),
    };
    let mut opened = bind(rec, model).map_err(|err| IoError::Model {
        path: path.to_owned(),
        err,
    })?;
    opened.model_auto = auto && opened.model.is_some();
    Ok(opened)
}

/// A preset every one of whose labels the recording carries.
pub fn auto_model(rec: &Recording) -> Option<MarkerModel> {
    crate::model::marker_model::PRESETS
        .iter()
        .filter_map(|(name, _)| MarkerModel::preset(name).ok())
        .find(|m| m.bind(rec).is_ok_and(|b| b.by_label))
}

/// Reorders a recording into model order and detects its up axis.
pub fn bind(rec: Recording, model: Option<MarkerModel>) -> Result<Opened, ModelError> {
    let file_markers = rec.markers();
    let mut columns: Vec<MarkerIndex> = (0..file_markers).map(MarkerIndex).collect();
    let mut rec = match &model {
        Some(m) => {
            let binding = m.bind(&rec)?;
            columns = binding.columns.clone();
            let identity = binding.columns.len() == rec.markers()
                && binding.columns.iter().enumerate().all(|(i, c)| c.0 == i);
            let mut rec = if identity {
                rec
            } else {
                rec.select_markers(&binding.columns)
            };
            // Files without marker names (numbered 1..M) take the model's labels.
            if !binding.by_label
                && let Some(labels) = &m.labels
                && rec
                    .labels()
                    .iter()
                    .enumerate()
                    .all(|(i, l)| l.trim() == MarkerIndex(i).one_based().to_string())
            {
                rec.set_labels(labels.clone());
            }
            rec
        }
        None => rec,
    };
    if rec.source.up.is_none() {
        rec.source.up = model
            .as_ref()
            .and_then(|m| m.detect_up(&rec))
            .or_else(|| detect_up_from_cloud(&rec));
    }
    Ok(Opened {
        recording: rec,
        model,
        model_auto: false,
        file_markers,
        columns,
    })
}
