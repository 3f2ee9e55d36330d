//! A recording: frames x markers positions in millimetres, with per-sample provenance.

use super::axes::{SignedAxis, UpAxisEstimate};
use super::index::MarkerIndex;
use super::provenance::Provenance;
use super::units::LengthUnit;
use std::path::PathBuf;

/// Where a recording came from and how the source stored it.
#[derive(Clone, Debug, PartialEq)]
pub struct SourceInfo {
    /// The file it was read from, if any.
    pub path: Option<PathBuf>,
    /// Short format name ("c3d", "trc", "csv", "demo", ...).
    pub format: String,
    /// The unit the source stored lengths in (positions here are always millimetres).
    pub units: LengthUnit,
    /// True when `units` was guessed from the data rather than declared by the file.
    pub units_guessed: bool,
    /// The source's up axis, as declared by the file or detected from the data.
    pub up: Option<UpAxisEstimate>,
    /// Number of the first frame in the source (C3D and TRC count from 1 or any offset).
    pub first_frame: i64,
    /// Things the reader noticed and worked around, for the user to see.
    pub warnings: Vec<String>,
    /// Columns that hold computed quantities rather than markers (C3D model outputs such as
    /// joint angles and forces stored as points). Kept, but ignored where the body's shape
    /// matters.
    pub derived_points: Vec<MarkerIndex>,
}

impl SourceInfo {
    pub fn new(format: &str, units: LengthUnit) -> Self {
        SourceInfo {
            path: None,
            format: format.to_owned(),
            units,
            units_guessed: false,
            up: None,
            first_frame: 1,
            warnings: Vec::new(),
            derived_points: Vec::new(),
        }
    }

    pub fn up_axis(&self) -> Option<SignedAxis> {
        self.up.map(|u| u.up)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RecordingError {
    #[error("the sample rate must be a positive finite number of Hz, got {0}")]
    BadRate(f64),
    #[error("{labels} marker labels for {markers} markers")]
    LabelCount { labels: usize, markers: usize },
    #[error("{values} positions do not fill {frames} frames of {markers} markers")]
    Shape {
        values: usize,
        frames: usize,
        markers: usize,
    },
    #[error("{0}")]
    Mismatch(String),
}

/// Marker positions over time.
///
/// Positions are stored frame-major (`frame * markers + marker`) as `f32` millimetres:
/// one hour at 480 Hz with 32 markers is 660 MB, and `f32` resolves 0.5 um at 6 m. Computation
/// happens in `f64`. A sample without a value is NaN and its provenance says why.
#[derive(Clone, Debug)]
pub struct Recording {
    rate_hz: f64,
    labels: Vec<String>,
    positions_mm: Vec<[f32; 3]>,
    provenance: Vec<Provenance>,
    /// The expected error of each sample's value, mm (frame-major like the positions; NaN
    /// where none was estimated, for example a measured sample). None until a correction
    /// estimates it (`engine::expected`); any later change of a sample forgets its entry.
    expected_error_mm: Option<Vec<f32>>,
    pub source: SourceInfo,
}

impl Recording {
    /// A recording with every sample missing.
    pub fn new_missing(
        rate_hz: f64,
        labels: Vec<String>,
        frames: usize,
        source: SourceInfo,
    ) -> Result<Self, RecordingError> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(RecordingError::BadRate(rate_hz));
        }
        let n = frames * labels.len();
        Ok(Recording {
            rate_hz,
            positions_mm: vec![[f32::NAN; 3]; n],
            provenance: vec![Provenance::MISSING; n],
            expected_error_mm: None,
            labels,
            source,
        })
    }

    /// This recording's rate, labels and source, without frames (what a file's recording
    /// keeps of itself where another holds its samples).
    pub fn without_frames(&self) -> Self {
        Recording {
            rate_hz: self.rate_hz,
            labels: self.labels.clone(),
            positions_mm: Vec::new(),
            provenance: Vec::new(),
            expected_error_mm: None,
            source: self.source.clone(),
        }
    }

    /// Builds a recording from frame-major positions in millimetres; non-finite samples
    /// become missing, all others measured.
    pub fn from_positions_mm(
        rate_hz: f64,
        labels: Vec<String>,
        positions_mm: Vec<[f32; 3]>,
        source: SourceInfo,
    ) -> Result<Self, RecordingError> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(RecordingError::BadRate(rate_hz));
        }
        let markers = labels.len();
        if markers == 0 && !positions_mm.is_empty()
            || markers > 0 && !positions_mm.len().is_multiple_of(markers)
        {
            return Err(RecordingError::Shape {
                values: positions_mm.len(),
                frames: positions_mm.len() / markers.max(1),
                markers,
            });
        }
        let mut positions_mm = positions_mm;
        let provenance = positions_mm
            .iter_mut()
            .map(|p| {
                if p.iter().all(|v| v.is_finite()) {
                    Provenance::MEASURED
                } else {
                    *p = [f32::NAN; 3];
                    Provenance::MISSING
                }
            })
            .collect();
        Ok(Recording {
            rate_hz,
            labels,
            positions_mm,
            provenance,
            expected_error_mm: None,
            source,
        })
    }

    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    pub fn frames(&self) -> usize {
        if self.labels.is_empty() {
            0
        } else {
            self.positions_mm.len() / self.labels.len()
        }
    }

    pub fn markers(&self) -> usize {
        self.labels.len()
    }

    pub fn duration_s(&self) -> f64 {
        self.frames() as f64 / self.rate_hz
    }

    pub fn labels(&self) -> &[String] {
        &self.labels
    }

    /// Renames the markers; the count must stay the same (ignored otherwise).
    pub fn set_labels(&mut self, labels: Vec<String>) {
        if labels.len() == self.labels.len() {
            self.labels = labels;
        }
    }

    pub fn label(&self, marker: MarkerIndex) -> &str {
        &self.labels[marker.0]
    }

    /// Finds a marker by label; a subject prefix (`"male:LFHD"`) is ignored on both sides.
    pub fn find_label(&self, label: &str) -> Option<MarkerIndex> {
        let want = strip_subject_prefix(label);
        self.labels
            .iter()
            .position(|l| strip_subject_prefix(l).eq_ignore_ascii_case(want))
            .map(MarkerIndex)
    }

    fn at(&self, frame: usize, marker: MarkerIndex) -> usize {
        debug_assert!(marker.0 < self.markers());
        frame * self.labels.len() + marker.0
    }

    /// The position of a marker in one frame, or `None` if it has no value there.
    pub fn position_mm(&self, frame: usize, marker: MarkerIndex) -> Option<[f32; 3]> {
        let i = self.at(frame, marker);
        self.provenance[i].has_value().then(|| self.positions_mm[i])
    }

    pub fn provenance(&self, frame: usize, marker: MarkerIndex) -> Provenance {
        self.provenance[self.at(frame, marker)]
    }

    /// True where the sample holds a value.
    pub fn is_valid(&self, frame: usize, marker: MarkerIndex) -> bool {
        self.provenance(frame, marker).has_value()
    }

    /// All markers of one frame (NaN where missing).
    pub fn frame_mm(&self, frame: usize) -> &[[f32; 3]] {
        let m = self.labels.len();
        &self.positions_mm[frame * m..(frame + 1) * m]
    }

    pub fn frame_provenance(&self, frame: usize) -> &[Provenance] {
        let m = self.labels.len();
        &self.provenance[frame * m..(frame + 1) * m]
    }

    /// Sets a sample's value and provenance. A non-finite position is stored as missing.
    pub fn set(
        &mut self,
        frame: usize,
        marker: MarkerIndex,
        position_mm: [f32; 3],
        provenance: Provenance,
    ) {
        let i = self.at(frame, marker);
        if let Some(e) = &mut self.expected_error_mm {
            e[i] = f32::NAN;
        }
        if provenance.has_value() && position_mm.iter().all(|v| v.is_finite()) {
            self.positions_mm[i] = position_mm;
            self.provenance[i] = provenance;
        } else {
            self.positions_mm[i] = [f32::NAN; 3];
            self.provenance[i] = if provenance.has_value() {
                Provenance::MISSING
            } else {
                provenance
            };
        }
    }

    /// Marks a sample missing (for example an invalid flag in the source file).
    pub fn set_missing(&mut self, frame: usize, marker: MarkerIndex) {
        self.set(frame, marker, [f32::NAN; 3], Provenance::MISSING);
    }

    /// A sample's expected error, mm, where one was estimated.
    pub fn expected_error_mm(&self, frame: usize, marker: MarkerIndex) -> Option<f32> {
        let e = self.expected_error_mm.as_ref()?[self.at(frame, marker)];
        e.is_finite().then_some(e)
    }

    /// Every sample's expected error (frame-major, NaN where none), if any was estimated.
    pub fn expected_errors_mm(&self) -> Option<&[f32]> {
        self.expected_error_mm.as_deref()
    }

    /// Sets the expected errors of the given samples (frame, marker, mm), keeping every other
    /// sample's: how a stage gives its fills its own estimate.
    pub fn give_expected_errors_mm(
        &mut self,
        entries: impl IntoIterator<Item = (usize, MarkerIndex, f32)>,
    ) {
        let mut entries = entries.into_iter().peekable();
        if entries.peek().is_none() {
            return;
        }
        let n = self.positions_mm.len();
        let mut errors = self
            .expected_error_mm
            .take()
            .unwrap_or_else(|| vec![f32::NAN; n]);
        for (frame, marker, e) in entries {
            errors[self.at(frame, marker)] = e;
        }
        self.expected_error_mm = Some(errors);
    }

    /// Sets the expected errors of every sample (frame-major, NaN where none), or forgets
    /// them (`None`).
    pub fn set_expected_errors_mm(
        &mut self,
        errors_mm: Option<Vec<f32>>,
    ) -> Result<(), RecordingError> {
        if let Some(e) = &errors_mm
            && e.len() != self.positions_mm.len()
        {
            return Err(RecordingError::Mismatch(format!(
                "{} expected errors for {} samples",
                e.len(),
                self.positions_mm.len()
            )));
        }
        self.expected_error_mm = errors_mm;
        Ok(())
    }

    /// The raw frame-major positions (NaN where missing).
    pub fn positions_mm(&self) -> &[[f32; 3]] {
        &self.positions_mm
    }

    /// A hash of what was recorded: rate, frame count, labels and every position (NaN where
    /// missing), not the provenance. The same data gives the same hash wherever it is and
    /// whatever else is open (batch runs use it to tell a changed block; the expected-error
    /// pass seeds its reruns with it, so a block's result does not depend on the other blocks
    /// of the run).
    pub fn content_hash(&self) -> [u8; 32] {
        let mut h = blake3::Hasher::new();
        h.update(&self.rate_hz.to_le_bytes());
        h.update(&(self.frames() as u64).to_le_bytes());
        for l in &self.labels {
            h.update(l.as_bytes());
            h.update(&[0]);
        }
        let mut buf = Vec::with_capacity(1 << 16);
        for p in &self.positions_mm {
            for v in p {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            if buf.len() >= 1 << 16 {
                h.update(&buf);
                buf.clear();
            }
        }
        h.update(&buf);
        *h.finalize().as_bytes()
    }

    /// The raw frame-major provenance codes.
    pub fn provenance_all(&self) -> &[Provenance] {
        &self.provenance
    }

    /// Runs `f` on this recording as if it held its measured samples only (every filled or
    /// replaced sample missing), then puts those samples back as they were (values,
    /// provenance, expected errors): what a copy with them removed would give, without
    /// holding a second copy of an hour's samples.
    pub fn with_measured_only<R>(&mut self, f: impl FnOnce(&Recording) -> R) -> R {
        /// Puts the samples back even if `f` panics.
        struct Restore<'a> {
            rec: &'a mut Recording,
            saved: Vec<(usize, [f32; 3], Provenance)>,
        }
        impl Drop for Restore<'_> {
            fn drop(&mut self) {
                for &(i, p, q) in &self.saved {
                    self.rec.positions_mm[i] = p;
                    self.rec.provenance[i] = q;
                }
            }
        }
        let saved: Vec<(usize, [f32; 3], Provenance)> = self
            .provenance
            .iter()
            .enumerate()
            .filter(|(_, p)| p.has_value() && !p.is_measured())
            .map(|(i, &p)| (i, self.positions_mm[i], p))
            .collect();
        for &(i, _, _) in &saved {
            self.positions_mm[i] = [f32::NAN; 3];
            self.provenance[i] = Provenance::MISSING;
        }
        let guard = Restore { rec: self, saved };
        f(guard.rec)
    }

    /// Copies every marker `i` of `src` (same frame count) into this recording's marker
    /// `columns[i]`, values and provenance: the inverse of [`Recording::select_markers`].
    pub fn put_markers(
        &mut self,
        src: &Recording,
        columns: &[MarkerIndex],
    ) -> Result<(), RecordingError> {
        if src.frames() != self.frames()
            || columns.len() != src.markers()
            || columns.iter().any(|c| c.0 >= self.markers())
        {
            return Err(RecordingError::Mismatch(format!(
                "cannot put {} markers of {} frames into a recording of {} markers and {} frames",
                src.markers(),
                src.frames(),
                self.markers(),
                self.frames()
            )));
        }
        for f in 0..self.frames() {
            for (i, &c) in columns.iter().enumerate() {
                let (from, to) = (src.at(f, MarkerIndex(i)), self.at(f, c));
                self.positions_mm[to] = src.positions_mm[from];
                self.provenance[to] = src.provenance[from];
            }
        }
        match &src.expected_error_mm {
            Some(e) => {
                let n = self.positions_mm.len();
                let mine = self
                    .expected_error_mm
                    .get_or_insert_with(|| vec![f32::NAN; n]);
                for f in 0..src.frames() {
                    for (i, &c) in columns.iter().enumerate() {
                        mine[f * self.labels.len() + c.0] = e[src.at(f, MarkerIndex(i))];
                    }
                }
            }
            None => {
                if let Some(mine) = &mut self.expected_error_mm {
                    for f in 0..src.frames() {
                        for &c in columns {
                            mine[f * self.labels.len() + c.0] = f32::NAN;
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// The frames in `range` (clipped to the recording) as a recording of their own.
    pub fn slice_frames(&self, range: std::ops::Range<usize>) -> Recording {
        let (a, b) = (range.start.min(self.frames()), range.end.min(self.frames()));
        let m = self.markers();
        let mut source = self.source.clone();
        source.first_frame += a as i64;
        Recording {
            rate_hz: self.rate_hz,
            labels: self.labels.clone(),
            positions_mm: self.positions_mm[a * m..b.max(a) * m].to_vec(),
            provenance: self.provenance[a * m..b.max(a) * m].to_vec(),
            expected_error_mm: self
                .expected_error_mm
                .as_ref()
                .map(|e| e[a * m..b.max(a) * m].to_vec()),
            source,
        }
    }

    /// Keeps only the given markers, in the given order.
    pub fn select_markers(&self, markers: &[MarkerIndex]) -> Recording {
        let frames = self.frames();
        let mut positions = Vec::with_capacity(frames * markers.len());
        let mut provenance = Vec::with_capacity(frames * markers.len());
        for f in 0..frames {
            for &m in markers {
                let i = self.at(f, m);
                positions.push(self.positions_mm[i]);
                provenance.push(self.provenance[i]);
            }
        }
        let mut source = self.source.clone();
        source.derived_points = markers
            .iter()
            .enumerate()
            .filter(|(_, m)| self.source.derived_points.contains(m))
            .map(|(j, _)| MarkerIndex(j))
            .collect();
        Recording {
            rate_hz: self.rate_hz,
            labels: markers.iter().map(|&m| self.labels[m.0].clone()).collect(),
            positions_mm: positions,
            provenance,
            expected_error_mm: self.expected_error_mm.as_ref().map(|e| {
                (0..frames)
                    .flat_map(|f| markers.iter().map(move |&m| (f, m)))
                    .map(|(f, m)| e[self.at(f, m)])
                    .collect()
            }),
            source,
        }
    }
}

/// `"male:LFHD"` -> `"LFHD"`: CMU and HDM05 files prefix labels with the subject's name.
pub fn strip_subject_prefix(label: &str) -> &str {
    let label = label.trim();
    match label.rfind(':') {
        Some(i) => &label[i + 1..],
        None => label,
    }
}

#[cfg(test)]
impl Recording {
    /// A test's recording from frame-major positions in mm (non-finite samples missing).
    pub(crate) fn for_test(rate_hz: f64, labels: Vec<String>, positions_mm: Vec<[f32; 3]>) -> Self {
        let source = SourceInfo::new("test", LengthUnit::Millimetres);
        Recording::from_positions_mm(rate_hz, labels, positions_mm, source)
            .expect("a test recording of a whole number of frames at a positive rate")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec() -> Recording {
        let labels = vec!["a".into(), "male:B".into()];
        let pos = vec![
            [1.0, 2.0, 3.0],
            [f32::NAN, 0.0, 0.0],
            [4.0, 5.0, 6.0],
            [7.0, 8.0, 9.0],
        ];
        Recording::for_test(100.0, labels, pos)
    }

    #[test]
    fn shape_and_access() {
        let r = rec();
        assert_eq!(r.frames(), 2);
        assert_eq!(r.markers(), 2);
        assert_eq!(r.duration_s(), 0.02);
        assert_eq!(r.position_mm(0, MarkerIndex(0)), Some([1.0, 2.0, 3.0]));
        assert_eq!(r.position_mm(0, MarkerIndex(1)), None);
        assert_eq!(r.provenance(0, MarkerIndex(1)), Provenance::MISSING);
        assert_eq!(r.find_label("b"), Some(MarkerIndex(1)));
        assert_eq!(r.find_label("other:B"), Some(MarkerIndex(1)));
        assert_eq!(r.find_label("c"), None);
    }

    #[test]
    fn set_keeps_value_and_provenance_consistent() {
        let mut r = rec();
        r.set(
            0,
            MarkerIndex(1),
            [1.0, 1.0, 1.0],
            Provenance::filled(super::super::FillMethod::Spline),
        );
        assert!(r.is_valid(0, MarkerIndex(1)));
        r.set(
            0,
            MarkerIndex(1),
            [f32::NAN, 1.0, 1.0],
            Provenance::MEASURED,
        );
        assert!(!r.is_valid(0, MarkerIndex(1)));
        assert!(r.frame_mm(0)[1][0].is_nan());
    }

    #[test]
    fn measured_only_hides_fills_and_replacements_then_puts_them_back() {
        use super::super::FillMethod;
        let mut r = rec();
        r.set(
            0,
            MarkerIndex(1),
            [1.0, 1.0, 1.0],
            Provenance::filled(FillMethod::Spline),
        );
        r.set(
            1,
            MarkerIndex(0),
            [2.0, 2.0, 2.0],
            Provenance::replaced(FillMethod::RigidWithin),
        );
        r.set_expected_errors_mm(Some(vec![f32::NAN, 3.0, 4.0, f32::NAN]))
            .unwrap();
        let before = r.clone();
        let seen = r.with_measured_only(|v| {
            let valid: Vec<bool> = (0..4)
                .map(|i| v.is_valid(i / 2, MarkerIndex(i % 2)))
                .collect();
            assert!(v.frame_mm(0)[1][0].is_nan() && v.frame_mm(1)[0][0].is_nan());
            (
                valid,
                v.position_mm(0, MarkerIndex(0)),
                v.position_mm(1, MarkerIndex(1)),
            )
        });
        assert_eq!(seen.0, [true, false, false, true]);
        assert_eq!(seen.1, Some([1.0, 2.0, 3.0]));
        assert_eq!(seen.2, Some([7.0, 8.0, 9.0]));
        assert_eq!(r.provenance_all(), before.provenance_all());
        assert_eq!(r.content_hash(), before.content_hash());
        let bits = |x: &Recording| {
            (0..4)
                .map(|i| {
                    x.expected_error_mm(i / 2, MarkerIndex(i % 2))
                        .map(f32::to_bits)
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&r), bits(&before));
        assert_eq!(r.position_mm(0, MarkerIndex(1)), Some([1.0, 1.0, 1.0]));
    }

    #[test]
    fn bad_shapes_are_errors() {
        let src = SourceInfo::new("test", LengthUnit::Millimetres);
        assert_eq!(
            Recording::from_positions_mm(0.0, vec!["a".into()], vec![], src.clone()).unwrap_err(),
            RecordingError::BadRate(0.0)
        );
        assert!(
            Recording::from_positions_mm(
                10.0,
                vec!["a".into(), "b".into()],
                vec![[0.0; 3]; 3],
                src
            )
            .is_err()
        );
    }
}
