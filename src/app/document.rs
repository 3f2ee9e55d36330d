//! An open recording and its correction history: the original and the result of each stage
//! run, any two of which the views compare.

use crate::engine::bodies::BodyFitter;
use crate::engine::run::RunReport;
use crate::engine::stage::{BlockAt, Stage};
use crate::model::stats::{Coverage, coverage};
use crate::model::{MarkerModel, Recording, SignedAxis};
use crate::workflow::Block;
use glam::Vec3;
use std::path::PathBuf;
use std::sync::Arc;

/// Columns of the coverage strip (frames reduced per column, worst state kept).
pub const COVERAGE_COLUMNS: usize = 2048;

/// One state of the recording: the original, or after a stage.
pub struct Step {
    pub label: String,
    pub stage: Option<&'static Stage>,
    pub rec: Arc<Recording>,
    /// The stage's report over every open block, and where this block is in it.
    pub report: Option<(Arc<RunReport>, BlockAt)>,
    pub coverage: Arc<Vec<Coverage>>,
    pub seconds: f64,
    /// The process's peak resident memory while the stage ran, bytes (None: not measured).
    pub peak_rss_bytes: Option<u64>,
}

impl Step {
    pub fn new(
        label: String,
        stage: Option<&'static Stage>,
        rec: Recording,
        report: Option<(Arc<RunReport>, BlockAt)>,
        seconds: f64,
    ) -> Step {
        let coverage = Arc::new(coverage(&rec, COVERAGE_COLUMNS));
        Step {
            label,
            stage,
            rec: Arc::new(rec),
            report,
            coverage,
            seconds,
            peak_rss_bytes: None,
        }
    }

    /// The step with the peak memory of the stage that made it.
    pub fn with_peak(mut self, peak_rss_bytes: Option<u64>) -> Step {
        self.peak_rss_bytes = peak_rss_bytes;
        self
    }

    /// "1.23 s", with ", peak 0.45 GB" where the memory was measured.
    pub fn cost(&self) -> String {
        match self.peak_rss_bytes {
            Some(b) => format!("{:.2} s, peak {:.2} GB", self.seconds, b as f64 / 1e9),
            None => format!("{:.2} s", self.seconds),
        }
    }
}

pub struct Document {
    /// None for the built-in demo.
    pub path: Option<PathBuf>,
    /// The subject this block belongs to (blocks of one subject are corrected together by
    /// the between-block stage), as `workflow::study` groups files.
    pub subject: String,
    /// The file as loaded, for storing the correction back (a .set keeps all its other
    /// variables).
    pub block: Option<Block>,
    pub model: MarkerModel,
    pub history: Vec<Step>,
    /// The steps the views compare: `before` ghosted or on the left, `after` on top or on
    /// the right.
    pub before: usize,
    pub after: usize,
    pub up: SignedAxis,
    pub room_mm: Option<(Vec3, Vec3)>,
    pub fitter: Arc<BodyFitter>,
    /// The original's share of missing samples and its dead markers (computed once: each is
    /// a pass over the whole recording).
    pub missing_share: f64,
    pub dead: Vec<crate::model::MarkerIndex>,
}

impl Document {
    /// Built off the UI thread (coverage and templates take a pass over the recording).
    pub fn new(
        path: Option<PathBuf>,
        subject: String,
        block: Option<Block>,
        model: MarkerModel,
        rec: Recording,
    ) -> Document {
        let up = rec.source.up_axis().unwrap_or(SignedAxis::PLUS_Z);
        let room_mm = crate::render::scene::extent_mm(&rec, up);
        let fitter = Arc::new(BodyFitter::new(&rec, &model));
        let all: Vec<crate::model::MarkerIndex> =
            (0..rec.markers()).map(crate::model::MarkerIndex).collect();
        let missing_share = crate::model::stats::missing_fraction(&rec, &all);
        let dead = crate::model::stats::dead_markers(&rec, model.params.rigid.dead_fraction);
        let original = Step::new("original".into(), None, rec, None, 0.0);
        Document {
            path,
            subject,
            block,
            model,
            history: vec![original],
            before: 0,
            after: 0,
            up,
            room_mm,
            fitter,
            missing_share,
            dead,
        }
    }

    pub fn latest(&self) -> &Step {
        &self.history[self.history.len() - 1]
    }

    pub fn name(&self) -> String {
        self.path
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| "built-in demo".into())
    }

    /// "subject / file" for the block selector.
    pub fn short_name(&self) -> String {
        match self.path.as_ref().and_then(|p| p.file_name()) {
            Some(f) => format!("{} / {}", self.subject, f.to_string_lossy()),
            None => "built-in demo".into(),
        }
    }

    /// Appends the steps of a stage run; the views then compare the original with the last.
    pub fn push(&mut self, steps: Vec<Step>) {
        self.history.extend(steps);
        self.before = 0;
        self.after = self.history.len() - 1;
    }

    /// Drops the last stage's result (never the original).
    pub fn undo(&mut self) -> Option<String> {
        if self.history.len() <= 1 {
            return None;
        }
        let step = self.history.pop()?;
        let last = self.history.len() - 1;
        self.before = self.before.min(last);
        self.after = self.after.min(last);
        Some(step.label)
    }
}
