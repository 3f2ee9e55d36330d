//! EEGLAB datasets (.set, with data inside or in a .fdt beside it) and the motion-capture
//! data they carry at `EEG.etc.audiomaze.phaseSpaceData`.
//!
//! Both layouts are read and written: one variable `EEG` (EEGLAB before 2021) or every field
//! of EEG as its own top-level variable (`save -struct`, the default since 2021). Storing a
//! correction adds `etc.audiomaze.phaseSpaceCorrected` (same layout and class as the input) and
//! `etc.audiomaze.phaseSpaceCorrectionInfo`, and leaves every other variable byte for byte as
//! it was (the MAT codec copies unchanged variables).
//!
//! The motion-capture array may be numeric `[T x 3 x M]` (MoBILAB), `[T x M x 3]`,
//! `[M x 3 x T]`, or 2-D `[C x T]` / `[T x C]` with C = 3M (x, y, z per marker), 4M (x, y, z,
//! Conf, as the PhaseSpace LSL stream) or 4M + 1 (a trailing trigger channel); or a struct
//! holding such an array with optional `srate` and `labels` fields. The orientation follows
//! from the marker count and the longest axis being time; where that leaves more than one
//! reading, loading fails and lists them, and `--mocap-layout` picks one.

use super::mat::{Array, Class, Data, Kind, MatFile, MiType};
use super::{IoError, LoadOptions};
use crate::model::stats::median_frame_extent;
use crate::model::{LengthUnit, ProvenanceKind, Recording, SourceInfo};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// How EEG's fields are stored in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SetLayout {
    /// One variable `EEG` (EEGLAB before 2021).
    EegVariable,
    /// Each field of EEG a top-level variable (`save -struct`, EEGLAB's default since 2021).
    FieldsAsVariables,
}

/// How the motion-capture array is oriented.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Orientation {
    /// `[T x 3 x M]` (MoBILAB).
    TimeXyzMarker,
    /// `[T x M x 3]`.
    TimeMarkerXyz,
    /// `[M x 3 x T]`.
    MarkerXyzTime,
    /// `[C x T]`, channels x time.
    ChannelsTime,
    /// `[T x C]`, time x channels.
    TimeChannels,
}

impl Orientation {
    pub const ALL: [Orientation; 5] = [
        Orientation::TimeXyzMarker,
        Orientation::TimeMarkerXyz,
        Orientation::MarkerXyzTime,
        Orientation::ChannelsTime,
        Orientation::TimeChannels,
    ];

    /// The name used by `--mocap-layout`.
    pub fn name(self) -> &'static str {
        match self {
            Orientation::TimeXyzMarker => "t-3-m",
            Orientation::TimeMarkerXyz => "t-m-3",
            Orientation::MarkerXyzTime => "m-3-t",
            Orientation::ChannelsTime => "c-t",
            Orientation::TimeChannels => "t-c",
        }
    }

    pub fn parse(s: &str) -> Option<Orientation> {
        Orientation::ALL
            .into_iter()
            .find(|o| o.name().eq_ignore_ascii_case(s.trim()))
    }
}

/// A reading of the motion-capture array: orientation, sizes and channel kinds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MocapLayout {
    pub orientation: Orientation,
    pub frames: usize,
    pub markers: usize,
    /// Channels per marker in 2-D layouts: 3 (x, y, z) or 4 (x, y, z, Conf).
    pub per_marker: usize,
    /// A trailing trigger channel (2-D layouts).
    pub trigger: bool,
}

impl MocapLayout {
    fn describe(&self, dims: &[usize]) -> String {
        let dims = dims
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join("x");
        let what = match self.orientation {
            Orientation::TimeXyzMarker => "time x xyz x marker".to_owned(),
            Orientation::TimeMarkerXyz => "time x marker x xyz".to_owned(),
            Orientation::MarkerXyzTime => "marker x xyz x time".to_owned(),
            Orientation::ChannelsTime | Orientation::TimeChannels => {
                let ch = match (self.per_marker, self.trigger) {
                    (3, _) => "x, y, z per marker",
                    (_, false) => "x, y, z, Conf per marker",
                    (_, true) => "x, y, z, Conf per marker and a trigger",
                };
                let o = if self.orientation == Orientation::ChannelsTime {
                    "channels x time"
                } else {
                    "time x channels"
                };
                format!("{o} ({ch})")
            }
        };
        format!(
            "{} = {what}: {} frames of {} markers (dims {dims})",
            self.orientation.name(),
            self.frames,
            self.markers
        )
    }

    /// Index of (frame, marker, axis 0..3) in the column-major array; axis 3 is Conf.
    fn index(&self, t: usize, m: usize, axis: usize) -> usize {
        let (tn, mn) = (self.frames, self.markers);
        match self.orientation {
            Orientation::TimeXyzMarker => t + tn * (axis + 3 * m),
            Orientation::TimeMarkerXyz => t + tn * (m + mn * axis),
            Orientation::MarkerXyzTime => m + mn * (axis + 3 * t),
            Orientation::ChannelsTime => m * self.per_marker + axis + self.channels() * t,
            Orientation::TimeChannels => t + tn * (m * self.per_marker + axis),
        }
    }

    fn channels(&self) -> usize {
        self.markers * self.per_marker + self.trigger as usize
    }
}

/// Every reading of an array of these dims, given the marker count if known, with time the
/// longest axis.
pub fn candidate_layouts(dims: &[usize], markers: Option<usize>) -> Vec<MocapLayout> {
    let mut out = Vec::new();
    let dims: Vec<usize> = {
        // Trailing singleton dims carry nothing.
        let mut d = dims.to_vec();
        while d.len() > 2 && d.last() == Some(&1) {
            d.pop();
        }
        d
    };
    let m_ok = |m: usize| m > 0 && markers.is_none_or(|k| k == m);
    match *dims.as_slice() {
        [a, b, c] => {
            if b == 3 && m_ok(c) {
                out.push((Orientation::TimeXyzMarker, a, c));
            }
            if c == 3 && m_ok(b) {
                out.push((Orientation::TimeMarkerXyz, a, b));
            }
            if b == 3 && m_ok(a) {
                out.push((Orientation::MarkerXyzTime, c, a));
            }
            out.into_iter()
                .map(|(orientation, frames, m)| MocapLayout {
                    orientation,
                    frames,
                    markers: m,
                    per_marker: 3,
                    trigger: false,
                })
                .filter(|l| l.frames >= a.max(b).max(c))
                .collect()
        }
        [r, c] => {
            let mut v = Vec::new();
            for (orientation, channels, frames) in [
                (Orientation::ChannelsTime, r, c),
                (Orientation::TimeChannels, c, r),
            ] {
                if frames < channels {
                    continue;
                }
                for (per, trig) in [(3usize, false), (4, false), (4, true)] {
                    let rest = channels - trig as usize;
                    if rest > 0 && rest.is_multiple_of(per) && m_ok(rest / per) {
                        v.push(MocapLayout {
                            orientation,
                            frames,
                            markers: rest / per,
                            per_marker: per,
                            trigger: trig,
                        });
                    }
                }
            }
            v
        }
        _ => Vec::new(),
    }
}

/// Decoded motion-capture data with what is needed to write a correction back alike.
#[derive(Clone, Debug)]
pub struct Mocap {
    pub recording: Recording,
    pub layout: MocapLayout,
    /// The numeric array as found (for the class, dims and the Conf and trigger channels).
    pub original: Array,
    /// Where the numeric array sat: directly at phaseSpaceData, or in its field of that name.
    pub data_field: Option<String>,
}

/// Whether [`SetFile::mocap_reading`] reads the samples.
#[derive(Clone, Copy, PartialEq)]
enum Samples {
    Read,
    Skip,
}

/// What storing a correction must know of a file's phaseSpaceData before reading the file
/// again: how it is laid out, its class and its number of elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MocapShape {
    pub layout: MocapLayout,
    pub class: Option<Class>,
    pub numel: usize,
}

impl MocapShape {
    /// Bytes per element of phaseSpaceData's class, which a correction is stored in; None
    /// for a class other than single and double.
    fn width(&self) -> Option<usize> {
        match self.class {
            Some(Class::Double) => Some(8),
            Some(Class::Single) => Some(4),
            _ => None,
        }
    }
}

impl Mocap {
    pub fn shape(&self) -> MocapShape {
        MocapShape {
            layout: self.layout,
            class: self.original.class(),
            numel: self.original.numel(),
        }
    }
}

/// A corrected recording encoded as the file will store it, before the file is read again:
/// phaseSpaceCorrected's elements (in the class and layout of phaseSpaceData; the elements
/// the correction does not decide, the Conf of a measured sample and a trigger channel,
/// are left to [`SetFile::store_encoded`], which copies them from the file) and
/// phaseSpaceCorrectionInfo. Encoding first lets the corrected recording go before the
/// file's bytes are read: at an hour that is 0.9 GB less at the store's peak.
pub struct EncodedCorrection {
    shape: MocapShape,
    bytes: Vec<u8>,
    /// One bit per element: set where `bytes` holds the correction's value.
    written: Vec<u64>,
    info: Array,
}

impl EncodedCorrection {
    /// Encodes `corrected` (lengths in mm) for a phaseSpaceData of `shape` stored in `units`;
    /// `path` names the file in errors.
    pub fn new(
        path: &Path,
        shape: MocapShape,
        units: LengthUnit,
        corrected: &Recording,
        info: &CorrectionInfo,
    ) -> Result<EncodedCorrection, IoError> {
        let err = |p: String| IoError::format(path, p);
        let layout = shape.layout;
        if corrected.frames() != layout.frames || corrected.markers() != layout.markers {
            return Err(err(format!(
                "the corrected recording has {} frames of {} markers, phaseSpaceData {} of {}",
                corrected.frames(),
                corrected.markers(),
                layout.frames,
                layout.markers
            )));
        }
        let Some(width) = shape.width() else {
            return Err(err(format!(
                "phaseSpaceData is {}; only single and double arrays can be stored",
                shape.class.map_or("unknown", |c| c.name())
            )));
        };
        let per_unit = 1.0 / units.mm_per_unit();
        let mut bytes = vec![0u8; shape.numel * width];
        let mut written = vec![0u64; shape.numel.div_ceil(64)];
        let mut put = |i: usize, v: f64| {
            let at = &mut bytes[i * width..(i + 1) * width];
            if width == 8 {
                at.copy_from_slice(&v.to_le_bytes());
            } else {
                at.copy_from_slice(&(v as f32).to_le_bytes());
            }
            written[i / 64] |= 1 << (i % 64);
        };
        for t in 0..layout.frames {
            let pos = corrected.frame_mm(t);
            let prov = corrected.frame_provenance(t);
            for m in 0..layout.markers {
                let pr = prov[m];
                for (k, &v) in pos[m].iter().enumerate() {
                    put(
                        layout.index(t, m, k),
                        if pr.has_value() {
                            v as f64 * per_unit
                        } else {
                            f64::NAN
                        },
                    );
                }
                if layout.per_marker == 4 {
                    // Conf: measured samples keep theirs; filled ones say 1, missing ones -1.
                    match pr.kind() {
                        ProvenanceKind::Measured => {}
                        _ if pr.has_value() => put(layout.index(t, m, 3), 1.0),
                        _ => put(layout.index(t, m, 3), -1.0),
                    }
                }
            }
        }
        Ok(EncodedCorrection {
            shape,
            bytes,
            written,
            info: info.to_array(corrected),
        })
    }
}

/// A parsed .set file.
#[derive(Clone, Debug)]
pub struct SetFile {
    pub path: PathBuf,
    pub mat: MatFile,
    pub layout: SetLayout,
}

const AUDIOMAZE: &str = "audiomaze";
const DATA_NAME: &str = "phaseSpaceData";
const CORRECTED_NAME: &str = "phaseSpaceCorrected";
const INFO_NAME: &str = "phaseSpaceCorrectionInfo";

impl SetFile {
    pub fn read(path: &Path) -> Result<SetFile, IoError> {
        Ok(Self::read_hashed(path)?.0)
    }

    /// [`SetFile::read`], and the BLAKE3 hash of the bytes read (what tells, when a
    /// correction is stored later, whether the file is still the one that was opened).
    pub fn read_hashed(path: &Path) -> Result<(SetFile, [u8; 32]), IoError> {
        let bytes = super::read_bytes(path)?;
        let hash = *blake3::hash(&bytes).as_bytes();
        Ok((Self::parse(path, bytes)?, hash))
    }

    fn parse(path: &Path, bytes: Vec<u8>) -> Result<SetFile, IoError> {
        let mat = MatFile::parse_owned(bytes).map_err(|e| IoError::format(path, e.to_string()))?;
        let layout = if mat
            .get("EEG")
            .is_some_and(|a| a.class() == Some(Class::Struct))
        {
            SetLayout::EegVariable
        } else if mat.get("srate").is_some()
            || mat.get("etc").is_some()
            || mat.get("data").is_some()
        {
            SetLayout::FieldsAsVariables
        } else {
            return Err(IoError::format(
                path,
                "not an EEGLAB dataset: no EEG variable and no srate/data/etc variables",
            ));
        };
        Ok(SetFile {
            path: path.to_owned(),
            mat,
            layout,
        })
    }

    /// A field of EEG, in either layout.
    pub fn field(&self, name: &str) -> Option<&Array> {
        match self.layout {
            SetLayout::EegVariable => self.mat.get("EEG")?.field(name),
            SetLayout::FieldsAsVariables => self.mat.get(name),
        }
    }

    fn scalar(&self, name: &str) -> Option<f64> {
        self.field(name)?.to_f64()?.first().copied()
    }

    /// `EEG.etc.audiomaze.<name>`.
    pub fn audiomaze(&self, name: &str) -> Option<&Array> {
        self.field("etc")?.field(AUDIOMAZE)?.field(name)
    }

    /// The raw phaseSpaceData array (or struct).
    pub fn mocap_array(&self) -> Option<&Array> {
        self.audiomaze(DATA_NAME)
    }

    /// Whether a correction of the motion capture (`shape`) still fits into the variable
    /// that will hold it (`etc`, or `EEG`): a level 5 MAT variable holds at most 4 GB, and
    /// phaseSpaceCorrected is as large as phaseSpaceData (PhaseSpace's 129 single channels at
    /// 480 Hz are 0.89 GB an hour each: about 2.3 h is the longest recording whose correction
    /// fits beside it). The error, naming the file, says so before hours of correcting; the
    /// estimate leaves out the correction's smaller fields, so a file within a few percent
    /// of the limit may still be refused when stored.
    pub fn check_correction_fits(&self, shape: &MocapShape) -> Result<(), IoError> {
        let holder_name = match self.layout {
            SetLayout::EegVariable => "EEG",
            SetLayout::FieldsAsVariables => "etc",
        };
        let Some(holder) = self.mat.get(holder_name) else {
            return Ok(());
        };
        // (Another class is refused when the correction is encoded.)
        let width = shape.width().unwrap_or(4);
        let replaced = self
            .audiomaze(CORRECTED_NAME)
            .map_or(0, super::mat::encoded_len);
        // The corrected array and the provenance codes (one byte per sample).
        let added = shape.numel * width + shape.layout.frames * shape.layout.markers;
        let total = super::mat::encoded_len(holder) - replaced + added;
        if total - 8 > u32::MAX as usize {
            return Err(IoError::format(
                &self.path,
                format!(
                    "a correction cannot be stored in this .set: {holder_name} with phaseSpaceCorrected beside phaseSpaceData would hold {:.1} GB, more than the 4 GB a variable of a MAT v7 file can hold (mocapfix does not write v7.3); convert it first (mocapfix convert FILE.set FILE.c3d) and correct that",
                    total as f64 / 1e9
                ),
            ));
        }
        Ok(())
    }

    /// Decodes `etc.audiomaze.phaseSpaceData` into a recording in millimetres.
    pub fn mocap(&self, opts: &LoadOptions) -> Result<Mocap, IoError> {
        self.mocap_reading(opts, Samples::Read)
    }

    /// The motion capture's layout, array and rate without its samples (a recording of no
    /// frames), for storing a correction into the file: when `opts` gives the units, which
    /// the samples would otherwise be read to guess. Without them, as [`SetFile::mocap`].
    pub fn mocap_layout(&self, opts: &LoadOptions) -> Result<Mocap, IoError> {
        self.mocap_reading(opts, Samples::Skip)
    }

    fn mocap_reading(&self, opts: &LoadOptions, samples: Samples) -> Result<Mocap, IoError> {
        let err = |p: String| IoError::format(&self.path, p);
        let found = self.mocap_array().ok_or_else(|| {
            err("no motion-capture data: EEG.etc.audiomaze.phaseSpaceData is missing".into())
        })?;
        let (numeric, data_field, srate_field, labels) = if found.class() == Some(Class::Struct) {
            let field = ["data", "positions", "pos", "xyz", "mocap"]
                .into_iter()
                .find(|f| {
                    found
                        .field(f)
                        .is_some_and(|a| matches!(a.kind, Kind::Numeric { .. }))
                })
                .or_else(|| {
                    found
                        .fields()
                        .iter()
                        .filter(|f| {
                            found
                                .field(f)
                                .is_some_and(|a| matches!(a.kind, Kind::Numeric { .. }))
                        })
                        .max_by_key(|f| found.field(f).map_or(0, |a| a.numel()))
                        .map(String::as_str)
                })
                .ok_or_else(|| err("phaseSpaceData is a struct without a numeric array".into()))?;
            let srate = ["srate", "rate", "sampleRate", "srate_hz"]
                .into_iter()
                .find_map(|f| found.field(f)?.to_f64()?.first().copied());
            let labels = found.field("labels").and_then(labels_of);
            (
                found.field(field).unwrap_or(found),
                Some(field.to_owned()),
                srate,
                labels,
            )
        } else {
            (found, None, None, None)
        };
        let Kind::Numeric { real, .. } = &numeric.kind else {
            return Err(err(format!(
                "phaseSpaceData is a {} array, not numeric",
                numeric.class_name()
            )));
        };
        let markers_hint = opts.markers.or(labels.as_ref().map(Vec::len));
        let mut candidates = candidate_layouts(&numeric.dims, markers_hint);
        if let Some(o) = opts.mocap_layout {
            candidates.retain(|c| c.orientation == o);
        }
        let layout = match candidates.as_slice() {
            [one] => *one,
            [] => {
                return Err(err(format!(
                    "phaseSpaceData has dims {} which fit no layout{}",
                    numeric
                        .dims
                        .iter()
                        .map(|d| d.to_string())
                        .collect::<Vec<_>>()
                        .join("x"),
                    markers_hint.map_or(String::new(), |m| format!(" of {m} markers")),
                )));
            }
            many => {
                let list: Vec<String> = many.iter().map(|c| c.describe(&numeric.dims)).collect();
                return Err(err(format!(
                    "phaseSpaceData can be read in {} ways; pick one with --mocap-layout: {}",
                    many.len(),
                    list.join("; ")
                )));
            }
        };
        let (t_n, m_n) = (layout.frames, layout.markers);
        let rate_hz = match opts.rate_hz.or(srate_field) {
            Some(r) => r,
            None => {
                let pnts =
                    self.scalar("pnts").unwrap_or(0.0) * self.scalar("trials").unwrap_or(1.0);
                match self.scalar("srate") {
                    Some(r) if pnts as usize == t_n => r,
                    Some(r) => {
                        return Err(err(format!(
                            "no sample rate for phaseSpaceData: it has {t_n} frames but EEG has {pnts} points at {r} Hz; give --rate-hz"
                        )));
                    }
                    None => {
                        return Err(err(
                            "no sample rate for phaseSpaceData; give --rate-hz".into()
                        ));
                    }
                }
            }
        };
        let labels = labels
            .filter(|l| l.len() == m_n)
            .unwrap_or_else(|| (1..=m_n).map(|i| i.to_string()).collect());
        if let (Samples::Skip, Some(units)) = (samples, opts.units) {
            let mut source = SourceInfo::new("set", units);
            source.units_guessed = false;
            let recording = Recording::new_missing(rate_hz, labels, 0, source)
                .map_err(|e| err(e.to_string()))?;
            return Ok(Mocap {
                recording,
                layout,
                original: numeric.clone(),
                data_field,
            });
        }
        // Read where they lie in the file's buffer when stored as single (an hour is 0.9 GB
        // there; a copy of it as numbers made the load's peak); other classes are converted.
        // Frames are decoded in parallel, each on its own.
        fn decode(raw: &mut [[f32; 3]], layout: &MocapLayout, value: impl Fn(usize) -> f32 + Sync) {
            raw.par_chunks_mut(layout.markers.max(1))
                .enumerate()
                .for_each(|(t, frame)| {
                    for (m, out) in frame.iter_mut().enumerate() {
                        let p = [0, 1, 2].map(|k| value(layout.index(t, m, k)));
                        let conf_bad =
                            layout.per_marker == 4 && value(layout.index(t, m, 3)) <= 0.0;
                        if !(conf_bad || p == [0.0; 3] || p.iter().any(|v| !v.is_finite())) {
                            *out = p;
                        }
                    }
                });
        }
        let mut raw = vec![[f32::NAN; 3]; t_n * m_n];
        if real.mi == MiType::Single {
            let bytes = &real.le_bytes[..];
            decode(&mut raw, &layout, |i: usize| {
                let c = &bytes[4 * i..4 * i + 4];
                f32::from_le_bytes([c[0], c[1], c[2], c[3]])
            });
        } else {
            let converted = real.to_f32();
            decode(&mut raw, &layout, |i: usize| converted[i]);
        }
        let mut warnings = Vec::new();
        let units = match opts.units {
            Some(u) => u,
            None => {
                let u = LengthUnit::guess_from_extent(median_frame_extent(&raw, m_n))
                    .unwrap_or(LengthUnit::Metres);
                warnings.push(format!(
                    "units guessed as {u} from the body's size (override with --units)"
                ));
                u
            }
        };
        let to_mm = units.mm_per_unit() as f32;
        raw.par_iter_mut().for_each(|p| {
            for v in p.iter_mut() {
                *v *= to_mm;
            }
        });
        let mut source = SourceInfo::new("set", units);
        source.units_guessed = opts.units.is_none();
        source.warnings = warnings;
        let recording = Recording::from_positions_mm(rate_hz, labels, raw, source)
            .map_err(|e| err(e.to_string()))?;
        Ok(Mocap {
            recording,
            layout,
            original: numeric.clone(),
            data_field,
        })
    }

    /// Stores a corrected recording and its provenance as `etc.audiomaze.phaseSpaceCorrected`
    /// (same layout, class and units as the input) and `etc.audiomaze.phaseSpaceCorrectionInfo`.
    /// Of `corrected` only the samples, their provenance and expected errors are stored (in
    /// the file's marker order; its labels and source are not read).
    pub fn store_corrected(
        &mut self,
        mocap: &Mocap,
        corrected: &Recording,
        info: &CorrectionInfo,
    ) -> Result<(), IoError> {
        let encoded = EncodedCorrection::new(
            &self.path,
            mocap.shape(),
            mocap.recording.source.units,
            corrected,
            info,
        )?;
        self.store_encoded(mocap, encoded)
    }

    /// Stores a correction encoded before the file was read again (see
    /// [`EncodedCorrection`]): the channels it did not write (the Conf of measured samples,
    /// a trigger) are taken from this file's phaseSpaceData, which must have the shape it
    /// was encoded for.
    pub fn store_encoded(
        &mut self,
        mocap: &Mocap,
        encoded: EncodedCorrection,
    ) -> Result<(), IoError> {
        let path = self.path.clone();
        let err = |p: String| IoError::format(&path, p);
        if mocap.shape() != encoded.shape {
            return Err(err(format!(
                "phaseSpaceData is {:?} now, the correction was encoded for {:?}",
                mocap.shape(),
                encoded.shape
            )));
        }
        let Kind::Numeric { real, .. } = &mocap.original.kind else {
            return Err(err("phaseSpaceData is not numeric".into()));
        };
        let EncodedCorrection {
            shape,
            mut bytes,
            written,
            info: info_array,
        } = encoded;
        // (Encoding refused a class other than single and double.)
        let width = shape.width().unwrap_or(4);
        // The original's elements in the output's type: as stored when the file holds
        // doubles as doubles and singles as singles; widened otherwise (MATLAB may store
        // integer-valued doubles as smaller integers).
        let converted;
        let double = shape.class == Some(Class::Double);
        let original: &[u8] = match (double, real.mi) {
            (true, MiType::Double) | (false, MiType::Single) => &real.le_bytes,
            (true, _) => {
                converted = Data::from_f64(&real.to_f64()).le_bytes;
                &converted
            }
            _ => {
                converted = Data::from_f32(&real.to_f32()).le_bytes;
                &converted
            }
        };
        if original.len() != bytes.len() {
            return Err(err(format!(
                "phaseSpaceData holds {} bytes, the correction {}",
                original.len(),
                bytes.len()
            )));
        }
        for (i, chunk) in bytes.chunks_exact_mut(width).enumerate() {
            if written[i / 64] & (1 << (i % 64)) == 0 {
                chunk.copy_from_slice(&original[i * width..(i + 1) * width]);
            }
        }
        let data = Data {
            mi: if double {
                MiType::Double
            } else {
                MiType::Single
            },
            le_bytes: bytes.into(),
        };
        let mut out = mocap.original.clone();
        out.name.clear();
        out.zero_byte_empty = false;
        out.kind = Kind::Numeric {
            real: data,
            imag: None,
        };
        out.flags &= !0x0800;
        // If the input was a struct holding the array, the output is a struct alike.
        let stored = match (&mocap.data_field, self.mocap_array()) {
            (Some(field), Some(orig)) if orig.class() == Some(Class::Struct) => {
                let mut s = orig.clone();
                s.set_field(field, out).map_err(|e| err(e.to_string()))?;
                s
            }
            _ => out,
        };
        self.set_audiomaze(CORRECTED_NAME, stored)?;
        self.set_audiomaze(INFO_NAME, info_array)
    }

    /// Sets `EEG.etc.audiomaze.<name>`, making `etc` and `audiomaze` structs where they are
    /// missing or `[]`. The variable holding them counts as changed; nothing else does.
    pub fn set_audiomaze(&mut self, name: &str, value: Array) -> Result<(), IoError> {
        let path = self.path.clone();
        let err = |p: &str| IoError::format(&path, p.to_owned());
        let is_empty_placeholder = |a: &Array| a.class() != Some(Class::Struct) && a.numel() == 0;
        let etc: &mut Array = match self.layout {
            SetLayout::EegVariable => {
                let eeg = self
                    .mat
                    .get_mut("EEG")
                    .ok_or_else(|| err("no EEG variable"))?;
                if eeg.field("etc").is_none_or(is_empty_placeholder) {
                    eeg.set_field("etc", Array::struct_1x1("", vec![]))
                        .map_err(|e| err(&e.to_string()))?;
                }
                eeg.field_mut("etc").ok_or_else(|| err("no EEG.etc"))?
            }
            SetLayout::FieldsAsVariables => {
                if self.mat.get("etc").is_none_or(is_empty_placeholder) {
                    self.mat.set(Array::struct_1x1("etc", vec![]));
                }
                self.mat
                    .get_mut("etc")
                    .ok_or_else(|| err("no etc variable"))?
            }
        };
        if etc.class() != Some(Class::Struct) || etc.numel() != 1 {
            return Err(err("EEG.etc is neither a 1x1 struct nor []"));
        }
        if etc.field(AUDIOMAZE).is_none_or(is_empty_placeholder) {
            etc.set_field(AUDIOMAZE, Array::struct_1x1("", vec![]))
                .map_err(|e| err(&e.to_string()))?;
        }
        let am = etc
            .field_mut(AUDIOMAZE)
            .ok_or_else(|| err("no EEG.etc.audiomaze"))?;
        if am.class() != Some(Class::Struct) || am.numel() != 1 {
            return Err(err("EEG.etc.audiomaze is not a 1x1 struct"));
        }
        am.set_field(name, value).map_err(|e| err(&e.to_string()))
    }

    /// The .fdt file EEG.data names, if the data lives outside the .set.
    pub fn fdt_name(&self) -> Option<String> {
        let d = self.field("data")?;
        if d.class() == Some(Class::Char) {
            d.to_text().filter(|s| !s.trim().is_empty())
        } else {
            None
        }
    }

    /// Where [`SetFile::write`] puts a dataset asked to go to `path`: there, except that a v7.3
    /// (HDF5) dataset, which mocapfix cannot write, is never overwritten: it is written as MAT
    /// v7 to `NAME.v7.set` beside it.
    pub fn output_path(&self, path: &Path) -> PathBuf {
        let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
            (Ok(a), Ok(b)) => a == b,
            _ => a == b,
        };
        if self.mat.version == super::mat::Version::V73 && same(path, &self.path) {
            let stem = path
                .file_stem()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned();
            path.with_file_name(format!("{stem}.v7.set"))
        } else {
            path.to_owned()
        }
    }

    /// True when the file read was MAT v7.3, so that writing produces MAT v7 instead.
    pub fn is_v73(&self) -> bool {
        self.mat.version == super::mat::Version::V73
    }

    /// Writes the dataset atomically to [`SetFile::output_path`] of `path` (keeping a `.bak`
    /// of a file it replaces if `backup`), with changed variables encoded and the others
    /// copied, and returns where it went. When the data lives in a .fdt and the output is in
    /// another folder, the .fdt is copied beside it.
    pub fn write(&self, path: &Path, backup: bool) -> Result<PathBuf, IoError> {
        let path = &self.output_path(path);
        if let Some(fdt) = self.fdt_name() {
            let from = self.path.with_file_name(&fdt);
            let to = path.with_file_name(&fdt);
            let same_dir = from.parent().and_then(|p| p.canonicalize().ok())
                == to.parent().and_then(|p| p.canonicalize().ok());
            if !same_dir {
                if !from.exists() {
                    return Err(IoError::format(
                        &from,
                        "the .fdt data file this dataset names is missing",
                    ));
                }
                if to.exists() {
                    let same = std::fs::metadata(&from).map(|m| m.len()).ok()
                        == std::fs::metadata(&to).map(|m| m.len()).ok()
                        && super::read_bytes(&from)? == super::read_bytes(&to)?;
                    if !same {
                        return Err(IoError::format(
                            &to,
                            "a different .fdt of this name is already there; not overwritten",
                        ));
                    }
                } else {
                    let data = super::read_bytes(&from)?;
                    super::atomic::write_atomic(&to, false, |w| w.write_all(&data))?;
                }
            }
        }
        super::atomic::write_atomic(path, backup, |w| {
            self.mat
                .write_to(super::mat::Compression::LikeFile, w)
                .map_err(std::io::Error::other)
        })?;
        Ok(path.clone())
    }
}

fn labels_of(a: &Array) -> Option<Vec<String>> {
    match &a.kind {
        Kind::Cell(cells) => cells.iter().map(Array::to_text).collect(),
        Kind::Char { .. } => a
            .to_text()
            .map(|t| t.lines().map(|l| l.trim().to_owned()).collect()),
        _ => None,
    }
}

/// What a correction did, stored beside it for MATLAB users.
#[derive(Clone, Debug)]
pub struct CorrectionInfo {
    /// The marker model, as TOML.
    pub model_toml: String,
    /// The stage parameters, as TOML.
    pub params_toml: String,
    /// Stages run, in order.
    pub stages: Vec<String>,
}

impl CorrectionInfo {
    fn to_array(&self, rec: &Recording) -> Array {
        let (t, m) = (rec.frames(), rec.markers());
        // uint8 [T x M], column-major: marker by marker.
        let mut codes = vec![0u8; t * m];
        let mut counts = [0usize; 5];
        for f in 0..t {
            for (k, p) in rec.frame_provenance(f).iter().enumerate() {
                codes[f + t * k] = p.code();
                counts[match p.kind() {
                    ProvenanceKind::Measured => 0,
                    ProvenanceKind::Missing => 1,
                    ProvenanceKind::Filled(_) => 2,
                    ProvenanceKind::Replaced(_) => 3,
                    ProvenanceKind::Removed(_) => 4,
                }] += 1;
            }
        }
        let count = |n: usize| Array::double("", vec![1, 1], &[n as f64]);
        let summary = Array::struct_1x1(
            "",
            vec![
                ("measured".into(), count(counts[0])),
                ("missing".into(), count(counts[1])),
                ("filled".into(), count(counts[2])),
                ("replaced".into(), count(counts[3])),
                ("removed".into(), count(counts[4])),
            ],
        );
        let legend = crate::model::provenance::legend();
        // single [T x M], column-major, NaN where none was estimated (measured samples,
        // missing ones): the expected error of each fill, mm.
        let expected = rec.expected_errors_mm().map(|e| {
            let mut v = vec![f32::NAN; t * m];
            for f in 0..t {
                for k in 0..m {
                    v[f + t * k] = e[f * m + k];
                }
            }
            Array::single("", vec![t, m], &v)
        });
        let mut fields = vec![
            (
                "mocapfixVersion".into(),
                Array::text("", env!("CARGO_PKG_VERSION")),
            ),
            ("date".into(), Array::text("", &utc_now_iso8601())),
            ("stages".into(), Array::text("", &self.stages.join(","))),
            ("model".into(), Array::text("", &self.model_toml)),
            ("parameters".into(), Array::text("", &self.params_toml)),
            ("provenance".into(), Array::uint8("", vec![t, m], &codes)),
            ("provenanceLegend".into(), Array::text("", &legend)),
            ("counts".into(), summary),
        ];
        if let Some(e) = expected {
            fields.push(("expectedErrorMm".into(), e));
        }
        Array::struct_1x1("", fields)
    }
}

/// The current time as `YYYY-MM-DDTHH:MM:SSZ`, or that of `SOURCE_DATE_EPOCH` (seconds since
/// 1970) where it is set, as reproducible builds define it: the same input then gives the same
/// bytes (the kill-safety tests compare files so). (A date string is all that is needed here,
/// not worth a date-time crate: days to civil date after Howard Hinnant's algorithm.)
pub fn utc_now_iso8601() -> String {
    let fixed = std::env::var("SOURCE_DATE_EPOCH")
        .ok()
        .and_then(|s| s.trim().parse::<i64>().ok());
    let secs = fixed.unwrap_or_else(|| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs() as i64)
    });
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + (month <= 2) as i64;
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

/// What a new dataset holds (the demo writes these).
pub struct NewDataset<'a> {
    pub setname: &'a str,
    pub filename: &'a str,
    pub srate_hz: f64,
    /// EEG samples, `nbchan x pnts` column-major (channel fastest), in microvolts.
    pub eeg_uv: &'a [f32],
    pub channel_labels: &'a [String],
    /// `(type, latency in samples, 1-based)`.
    pub events: &'a [(String, f64)],
    /// Stored as `etc.audiomaze.phaseSpaceData`.
    pub mocap: Array,
    pub layout: SetLayout,
}

/// Builds an EEGLAB dataset with data inside the .set (one-file mode), the fields in the
/// order `pop_saveset` writes them.
pub fn new_dataset(d: &NewDataset) -> MatFile {
    let nbchan = d.channel_labels.len().max(1);
    let pnts = d.eeg_uv.len() / nbchan;
    let num = |v: f64| Array::double("", vec![1, 1], &[v]);
    let empty = || Array::empty("");
    let text = |t: &str| Array::text("", t);
    let times: Vec<f64> = (0..pnts).map(|i| i as f64 * 1000.0 / d.srate_hz).collect();
    let chan_fields: Vec<String> = [
        "labels", "type", "theta", "radius", "X", "Y", "Z", "urchan", "ref",
    ]
    .map(String::from)
    .to_vec();
    let mut chan_values = Vec::new();
    for (i, l) in d.channel_labels.iter().enumerate() {
        chan_values.extend([
            text(l),
            text("EEG"),
            empty(),
            empty(),
            empty(),
            empty(),
            empty(),
            num((i + 1) as f64),
            text(""),
        ]);
    }
    let event_fields: Vec<String> = ["type", "latency", "urevent"].map(String::from).to_vec();
    let mut event_values = Vec::new();
    let mut urevent_values = Vec::new();
    for (i, (t, lat)) in d.events.iter().enumerate() {
        event_values.extend([text(t), num(*lat), num((i + 1) as f64)]);
        urevent_values.extend([text(t), num(*lat)]);
    }
    let n_ev = d.events.len();
    let etc = Array::struct_1x1(
        "",
        vec![
            ("eeglabvers".into(), text("2024.2")),
            (
                AUDIOMAZE.into(),
                Array::struct_1x1("", vec![(DATA_NAME.into(), d.mocap.clone())]),
            ),
        ],
    );
    let fields: Vec<(&str, Array)> = vec![
        ("setname", text(d.setname)),
        ("filename", text(d.filename)),
        ("filepath", text("")),
        ("subject", text("")),
        ("group", text("")),
        ("condition", text("")),
        ("session", empty()),
        (
            "comments",
            text("Synthetic AudioMaze-like recording written by mocapfix demo"),
        ),
        ("nbchan", num(nbchan as f64)),
        ("trials", num(1.0)),
        ("pnts", num(pnts as f64)),
        ("srate", num(d.srate_hz)),
        ("xmin", num(0.0)),
        ("xmax", num((pnts.max(1) - 1) as f64 / d.srate_hz)),
        ("times", Array::double("", vec![1, pnts], &times)),
        ("data", Array::single("", vec![nbchan, pnts], d.eeg_uv)),
        ("icaact", empty()),
        ("icawinv", empty()),
        ("icasphere", empty()),
        ("icaweights", empty()),
        ("icachansind", empty()),
        (
            "chanlocs",
            Array::struct_array(
                "",
                vec![1, d.channel_labels.len()],
                chan_fields,
                chan_values,
            ),
        ),
        ("urchanlocs", empty()),
        (
            "chaninfo",
            Array::struct_1x1(
                "",
                vec![("plotrad".into(), empty()), ("nosedir".into(), text("+X"))],
            ),
        ),
        ("ref", text("common")),
        (
            "event",
            Array::struct_array("", vec![1, n_ev], event_fields, event_values),
        ),
        (
            "urevent",
            Array::struct_array(
                "",
                vec![1, n_ev],
                ["type", "latency"].map(String::from).to_vec(),
                urevent_values,
            ),
        ),
        ("eventdescription", Array::cell("", vec![0, 0], vec![])),
        ("epoch", empty()),
        ("epochdescription", Array::cell("", vec![0, 0], vec![])),
        (
            "reject",
            Array::struct_1x1("", vec![("rejmanual".into(), empty())]),
        ),
        ("stats", Array::struct_1x1("", vec![("jp".into(), empty())])),
        ("specdata", empty()),
        ("specicaact", empty()),
        ("splinefile", text("")),
        ("icasplinefile", text("")),
        ("dipfit", empty()),
        ("history", text("")),
        ("saved", text("yes")),
        ("etc", etc),
        ("datfile", text("")),
    ];
    let mut mat = MatFile::new_v5(super::mat::Endian::Little);
    match d.layout {
        SetLayout::EegVariable => {
            let eeg = Array::struct_1x1(
                "EEG",
                fields.into_iter().map(|(n, a)| (n.to_owned(), a)).collect(),
            );
            mat.set(eeg);
        }
        SetLayout::FieldsAsVariables => {
            for (n, mut a) in fields {
                a.name = n.to_owned();
                mat.set(a);
            }
        }
    }
    mat
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A double phaseSpaceData laid out time x xyz x marker decodes sample by sample: in the
    /// unit given, a NaN or an all-zero sample missing, the rest in millimetres.
    #[test]
    fn a_double_time_xyz_marker_array_decodes_to_millimetres() {
        let (frames, markers) = (5, 3);
        let layout = MocapLayout {
            orientation: Orientation::TimeXyzMarker,
            frames,
            markers,
            per_marker: 3,
            trigger: false,
        };
        let truth = |t: usize, m: usize, k: usize| (t * 100 + m * 10 + k) as f64 + 0.25;
        let mut values = vec![0.0; frames * 3 * markers];
        for t in 0..frames {
            for m in 0..markers {
                for k in 0..3 {
                    values[layout.index(t, m, k)] = truth(t, m, k);
                }
            }
        }
        values[layout.index(1, 2, 1)] = f64::NAN;
        for k in 0..3 {
            values[layout.index(3, 0, k)] = 0.0;
        }
        let data = Array::double("", vec![frames, 3, markers], &values);
        let audiomaze = Array::struct_1x1("", vec![(DATA_NAME.to_owned(), data)]);
        let mut mat = MatFile::new_v5(super::super::mat::Endian::Little);
        mat.set(Array::struct_1x1(
            "etc",
            vec![(AUDIOMAZE.to_owned(), audiomaze)],
        ));
        let set = SetFile {
            path: PathBuf::from("t.set"),
            mat,
            layout: SetLayout::FieldsAsVariables,
        };
        let opts = LoadOptions {
            units: Some(LengthUnit::Centimetres),
            rate_hz: Some(100.0),
            mocap_layout: Some(Orientation::TimeXyzMarker),
            markers: Some(markers),
        };
        let rec = set.mocap(&opts).unwrap().recording;
        assert_eq!((rec.frames(), rec.markers()), (frames, markers));
        for t in 0..frames {
            for m in 0..markers {
                let got = rec.position_mm(t, crate::model::MarkerIndex(m));
                if (t, m) == (1, 2) || (t, m) == (3, 0) {
                    assert!(got.is_none(), "{t},{m} missing");
                } else {
                    for (k, &v) in got.unwrap().iter().enumerate() {
                        assert_eq!(v, (truth(t, m, k) as f32) * 10.0, "{t},{m},{k}");
                    }
                }
            }
        }
    }

    #[test]
    fn layouts_from_dims_and_marker_count() {
        let c = candidate_layouts(&[129, 4800], Some(32));
        assert_eq!(c.len(), 1);
        assert_eq!(
            (c[0].orientation, c[0].per_marker, c[0].trigger),
            (Orientation::ChannelsTime, 4, true)
        );
        // Without a marker count 129 channels read as 43 x 3 or 32 x 4 + trigger.
        assert_eq!(candidate_layouts(&[129, 4800], None).len(), 2);
        let c = candidate_layouts(&[4800, 3, 32], Some(32));
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].orientation, Orientation::TimeXyzMarker);
        let c = candidate_layouts(&[32, 3, 4800], Some(32));
        assert_eq!(c[0].orientation, Orientation::MarkerXyzTime);
        let c = candidate_layouts(&[4800, 32, 3], None);
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].orientation, Orientation::TimeMarkerXyz);
        let c = candidate_layouts(&[4800, 96], Some(32));
        assert_eq!(
            (c[0].orientation, c[0].per_marker),
            (Orientation::TimeChannels, 3)
        );
        // Time is the longest axis: a 3 x 3 x 3 block is nothing.
        assert!(candidate_layouts(&[96, 10], Some(32)).is_empty());
    }

    #[test]
    fn index_matches_column_major_layouts() {
        let l = MocapLayout {
            orientation: Orientation::ChannelsTime,
            frames: 10,
            markers: 2,
            per_marker: 4,
            trigger: true,
        };
        assert_eq!(l.index(0, 0, 0), 0);
        assert_eq!(l.index(0, 1, 3), 7);
        assert_eq!(l.index(1, 0, 0), 9);
        let l = MocapLayout {
            orientation: Orientation::TimeXyzMarker,
            frames: 10,
            markers: 2,
            per_marker: 3,
            trigger: false,
        };
        assert_eq!(l.index(3, 1, 2), 3 + 10 * (2 + 3));
    }

    #[test]
    fn date_format() {
        let d = utc_now_iso8601();
        assert_eq!(d.len(), 20, "{d}");
        assert!(d.starts_with("20") && d.ends_with('Z'));
    }
}
