//! What a correction stage is: the contract every entry of the catalogue
//! ([`super::stages::CATALOGUE`]) keeps, so that the command line, the app, batch runs and
//! a cluster's phases run any stage without naming it.
//!
//! A stage has a descriptor ([`Stage`]: name, help, the provenance codes it writes, the
//! parameter sections it reads, its report's key) and one of three ways to run ([`Run`]):
//!
//! - [`BlockStage`]: one block at a time (within, the non-rigid stages);
//! - [`GroupedStage`]: over a subject's blocks or the whole study, in three steps that a
//!   cluster can spread over machines: *summarise* each block (a few kB of plain data),
//!   *reduce* the summaries of the group, *apply* the reduction to each block (between
//!   blocks, across subjects). Typed stages implement [`Grouped`]; the erasure to
//!   [`GroupedStage`] is here, once;
//! - [`WholeStage`]: needs every block of its group in memory at once (the learned stage
//!   trains one network on a subject's blocks); it cannot run in a cluster's phases and says
//!   why.
//!
//! Every stage returns a typed [`Report`] that renders itself as tables ([`Section`]) for the
//! terminal, Markdown and the app, and as JSON under its key.

use super::bodies::{BodyPoses, all_body_poses};
use crate::model::{FillMethod, MarkerModel, Recording};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::any::Any;
use std::sync::{Arc, Mutex};

/// How far a stage looks when it corrects a block: the block, its subject's blocks, or every
/// block of the study. A block's result depends on the blocks of its stages' widest scope.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scope {
    Block,
    Subject,
    Study,
}

impl Scope {
    pub fn name(self) -> &'static str {
        match self {
            Scope::Block => "block",
            Scope::Subject => "subject",
            Scope::Study => "study",
        }
    }
}

/// Where a block sits in a study: block `block` (0-based, in order) of subject `subject`.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize,
)]
pub struct BlockAt {
    pub subject: usize,
    pub block: usize,
}

impl BlockAt {
    pub fn new(subject: usize, block: usize) -> BlockAt {
        BlockAt { subject, block }
    }
}

/// Progress and cancel for long work: what a stage reports and checks between its pieces.
pub trait Control: Sync {
    /// How far the current stage is (0..1) and what it does now.
    fn progress(&self, fraction: f64, message: &str);
    /// True once the user asked to stop; the stage returns [`StageError::Cancelled`] at its
    /// next check and its work is thrown away.
    fn cancelled(&self) -> bool;
}

/// A [`Control`] that shows nothing and never cancels.
pub struct Unattended;

impl Control for Unattended {
    fn progress(&self, _: f64, _: &str) {}
    fn cancelled(&self) -> bool {
        false
    }
}

/// A piece of a longer job: progress `0..1` of the piece shown as `lo..lo + width` of the
/// whole, its messages prefixed with `prefix`; cancels pass through.
pub struct Share<'a> {
    pub outer: &'a dyn Control,
    pub prefix: &'a str,
    pub lo: f64,
    pub width: f64,
}

impl Control for Share<'_> {
    fn progress(&self, fraction: f64, message: &str) {
        let at = self.lo + self.width * fraction.clamp(0.0, 1.0);
        if self.prefix.is_empty() {
            self.outer.progress(at, message);
        } else {
            self.outer
                .progress(at, &format!("{}: {message}", self.prefix));
        }
    }

    fn cancelled(&self) -> bool {
        self.outer.cancelled()
    }
}

/// Checks for a cancel: `Err(Cancelled)` once asked.
pub fn check(control: &dyn Control) -> Result<(), StageError> {
    if control.cancelled() {
        Err(StageError::Cancelled)
    } else {
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("cancelled")]
    Cancelled,
    #[error("the {stage} stage: {problem}")]
    Failed {
        stage: &'static str,
        problem: String,
    },
    /// A block without a single frame (the readers refuse such files; a caller that builds
    /// recordings itself may still hand one over).
    #[error("{block}: no frame to correct")]
    EmptyBlock { block: String },
    /// A summary handed to a stage that did not make it (a phase's files mixed up).
    #[error("the {stage} stage: {problem}")]
    Summary {
        stage: &'static str,
        problem: String,
    },
}

/// One catalogue entry.
pub struct Stage {
    /// The word users type (`--stages within,between`) and the app's button.
    pub name: &'static str,
    /// One line: what it does.
    pub title: &'static str,
    /// A few lines for help texts.
    pub help: &'static str,
    /// The provenance methods it writes (filled, replaced or removed by).
    pub writes: &'static [FillMethod],
    /// The `params` sections of the marker model it reads.
    pub params: &'static [&'static str],
    /// Its report's key in JSON reports. Stages sharing a key (the three non-rigid stages)
    /// share one report type, merged per block.
    pub report_key: &'static str,
    /// It changes no marker of a rigid body: body poses fitted before it stay valid.
    pub keeps_rigid: bool,
    /// It writes only missing samples (fills): what was measured stays measured, so
    /// summaries of the measured data made before it stay valid after it.
    pub keeps_measured: bool,
    pub run: Run,
}

/// How a stage runs.
#[derive(Clone, Copy)]
pub enum Run {
    Block(&'static dyn BlockStage),
    Grouped(&'static dyn GroupedStage),
    Whole(&'static dyn WholeStage),
}

impl Stage {
    /// The widest set of blocks its result for one block depends on.
    pub fn scope(&self, model: &MarkerModel) -> Scope {
        match self.run {
            Run::Block(_) => Scope::Block,
            Run::Grouped(g) => g.scope(),
            Run::Whole(w) => w.scope(model),
        }
    }

    /// How its reports are collected: per block, per subject (whole-group stages report per
    /// subject whatever their scope), or one for the study.
    pub fn shape(&self) -> Scope {
        match self.run {
            Run::Block(_) => Scope::Block,
            Run::Grouped(g) => g.scope(),
            Run::Whole(_) => Scope::Subject,
        }
    }
}

impl std::fmt::Debug for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name)
    }
}

impl PartialEq for Stage {
    fn eq(&self, other: &Stage) -> bool {
        self.name == other.name
    }
}

/// Body poses of one block, fitted once and kept while no stage changes a rigid body's
/// markers (the runner forgets them after a stage that may). An hour's are 0.55 GB: a stage
/// that changes them, and after which they are forgotten anyway, takes them rather than
/// copying them.
#[derive(Default)]
pub struct PoseCache(Mutex<Option<Arc<Vec<BodyPoses>>>>);

impl PoseCache {
    /// The block's poses, fitted on the first call.
    pub fn get(&self, rec: &Recording, model: &MarkerModel) -> Arc<Vec<BodyPoses>> {
        let mut kept = self.0.lock().unwrap_or_else(|e| e.into_inner());
        kept.get_or_insert_with(|| Arc::new(all_body_poses(rec, model)))
            .clone()
    }

    /// The block's poses to change (fitted if they were not): the cache holds none after,
    /// and a copy is made only while someone else still holds them.
    pub fn take(&self, rec: &Recording, model: &MarkerModel) -> Vec<BodyPoses> {
        let kept = self.0.lock().unwrap_or_else(|e| e.into_inner()).take();
        match kept {
            Some(poses) => Arc::try_unwrap(poses).unwrap_or_else(|shared| (*shared).clone()),
            None => all_body_poses(rec, model),
        }
    }

    pub fn forget(&mut self) {
        *self.0.get_mut().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

/// What a block-wise stage is given besides its block.
pub struct BlockContext<'a> {
    pub model: &'a MarkerModel,
    pub at: BlockAt,
    pub poses: &'a PoseCache,
    pub control: &'a dyn Control,
}

/// A stage that corrects each block on its own.
pub trait BlockStage: Sync {
    fn run(&self, rec: &mut Recording, cx: &BlockContext) -> Result<Box<dyn Report>, StageError>;
}

/// A summary or reduction of a grouped stage, as the stage made it (in memory), or its JSON
/// (in a cluster's phase files).
pub struct Summary(Box<dyn Any + Send + Sync>);

/// A stage over a subject's blocks or the whole study, in summarise / reduce / apply steps
/// (the object-safe face of [`Grouped`]; implemented for every `Grouped` below).
pub trait GroupedStage: Sync {
    fn scope(&self) -> Scope;
    fn summarise(&self, rec: &Recording, model: &MarkerModel) -> Summary;
    /// `groups[s]`: the summaries of subject s's blocks, in order (one subject for a
    /// subject-wide stage, every subject for a study-wide one).
    fn reduce(&self, groups: &[Vec<&Summary>], model: &MarkerModel) -> Result<Summary, StageError>;
    /// Corrects one block from its own summary and its group's reduction.
    fn apply(
        &self,
        rec: &mut Recording,
        at: BlockAt,
        own: &Summary,
        reduced: &Summary,
        model: &MarkerModel,
    ) -> Result<Box<dyn Report>, StageError>;
    fn summary_to_json(&self, s: &Summary) -> Result<serde_json::Value, StageError>;
    fn summary_from_json(&self, v: serde_json::Value) -> Result<Summary, StageError>;
    fn reduced_to_json(&self, s: &Summary) -> Result<serde_json::Value, StageError>;
    fn reduced_from_json(&self, v: serde_json::Value) -> Result<Summary, StageError>;
}

/// A grouped stage with its summary types (see [`GroupedStage`]).
pub trait Grouped: Sync + 'static {
    /// The stage's name, for errors.
    const NAME: &'static str;
    const SCOPE: Scope;
    type Summary: Serialize + DeserializeOwned + Send + Sync + 'static;
    type Reduced: Serialize + DeserializeOwned + Send + Sync + 'static;
    fn summarise(&self, rec: &Recording, model: &MarkerModel) -> Self::Summary;
    fn reduce(&self, groups: &[Vec<&Self::Summary>], model: &MarkerModel) -> Self::Reduced;
    fn apply(
        &self,
        rec: &mut Recording,
        at: BlockAt,
        own: &Self::Summary,
        reduced: &Self::Reduced,
        model: &MarkerModel,
    ) -> Box<dyn Report>;
}

fn typed<'a, T: 'static>(stage: &'static str, s: &'a Summary) -> Result<&'a T, StageError> {
    s.0.downcast_ref::<T>().ok_or(StageError::Summary {
        stage,
        problem: "handed a summary another stage made".into(),
    })
}

fn json_error(stage: &'static str, e: serde_json::Error) -> StageError {
    StageError::Summary {
        stage,
        problem: e.to_string(),
    }
}

impl<T: Grouped> GroupedStage for T {
    fn scope(&self) -> Scope {
        T::SCOPE
    }

    fn summarise(&self, rec: &Recording, model: &MarkerModel) -> Summary {
        Summary(Box::new(Grouped::summarise(self, rec, model)))
    }

    fn reduce(&self, groups: &[Vec<&Summary>], model: &MarkerModel) -> Result<Summary, StageError> {
        let typed_groups = groups
            .iter()
            .map(|g| {
                g.iter()
                    .map(|s| typed::<T::Summary>(T::NAME, s))
                    .collect::<Result<Vec<_>, _>>()
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Summary(Box::new(Grouped::reduce(
            self,
            &typed_groups,
            model,
        ))))
    }

    fn apply(
        &self,
        rec: &mut Recording,
        at: BlockAt,
        own: &Summary,
        reduced: &Summary,
        model: &MarkerModel,
    ) -> Result<Box<dyn Report>, StageError> {
        let own = typed::<T::Summary>(T::NAME, own)?;
        let reduced = typed::<T::Reduced>(T::NAME, reduced)?;
        Ok(Grouped::apply(self, rec, at, own, reduced, model))
    }

    fn summary_to_json(&self, s: &Summary) -> Result<serde_json::Value, StageError> {
        serde_json::to_value(typed::<T::Summary>(T::NAME, s)?).map_err(|e| json_error(T::NAME, e))
    }

    fn summary_from_json(&self, v: serde_json::Value) -> Result<Summary, StageError> {
        let s: T::Summary = serde_json::from_value(v).map_err(|e| json_error(T::NAME, e))?;
        Ok(Summary(Box::new(s)))
    }

    fn reduced_to_json(&self, s: &Summary) -> Result<serde_json::Value, StageError> {
        serde_json::to_value(typed::<T::Reduced>(T::NAME, s)?).map_err(|e| json_error(T::NAME, e))
    }

    fn reduced_from_json(&self, v: serde_json::Value) -> Result<Summary, StageError> {
        let s: T::Reduced = serde_json::from_value(v).map_err(|e| json_error(T::NAME, e))?;
        Ok(Summary(Box::new(s)))
    }
}

/// What a whole-group stage is given besides the recordings.
pub struct WholeContext<'a> {
    pub model: &'a MarkerModel,
    pub control: &'a dyn Control,
}

/// A stage that needs every block of its group in memory at once.
pub trait WholeStage: Sync {
    fn scope(&self, model: &MarkerModel) -> Scope;
    /// Why it does not run in a cluster's phases, and what to do instead.
    fn not_in_phases(&self) -> &'static str;
    /// Corrects `study[s][b]` in place; one report per subject.
    fn run(
        &self,
        study: &mut [Vec<Recording>],
        cx: &WholeContext,
    ) -> Result<Vec<Box<dyn Report>>, StageError>;
}

/// A file a stage produced besides the corrected recordings (a trained network), for the
/// workflow to store where the user asked (`--save-learned`).
pub enum Artefact {
    Network {
        /// Appended to the folder's prefix: `PREFIX.NAME.safetensors`.
        name: String,
        network: crate::model::network::NetworkData,
    },
}

/// What a stage did, as the stage knows it; rendered by the workflow's reports.
pub trait Report: Any + Send + Sync + std::fmt::Debug {
    fn to_json(&self) -> serde_json::Value;
    /// What it says about one block: tables and lines for the terminal, Markdown and the app.
    fn sections(&self, at: BlockAt) -> Vec<Section>;
    /// Folds in `later`: the report of the next block of a subject- or study-wide stage, or
    /// of a later stage with the same report key on the same block. False when `later` is a
    /// report of another kind (it is then kept apart).
    fn merge(&mut self, later: &dyn Report) -> bool;
    /// Files to store besides the recordings.
    fn artefacts(&self) -> Vec<Artefact> {
        Vec::new()
    }
}

/// `later` as a report of type `T`, for [`Report::merge`].
pub fn same<T: Report>(later: &dyn Report) -> Option<&T> {
    (later as &dyn Any).downcast_ref::<T>()
}

/// A piece of a report.
#[derive(Clone, Debug, PartialEq)]
pub enum Section {
    Table(Table),
    Line(String),
}

/// A table: a header and rows of cells; a row may name the rigid body it is about (the app
/// colours it).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Table {
    pub header: Vec<String>,
    pub rows: Vec<TableRow>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct TableRow {
    pub cells: Vec<String>,
    /// The rigid body (index into the model's) the row is about.
    pub body: Option<usize>,
}

impl Table {
    pub fn new(header: &[&str]) -> Table {
        Table {
            header: header.iter().map(|h| h.to_string()).collect(),
            rows: Vec::new(),
        }
    }

    pub fn row(&mut self, cells: Vec<String>, body: Option<usize>) {
        self.rows.push(TableRow { cells, body });
    }

    /// As text: columns padded, the first left-aligned, the others right-aligned.
    pub fn to_text(&self, indent: &str) -> String {
        let n = self.header.len();
        let mut width = vec![0; n];
        for cells in std::iter::once(&self.header).chain(self.rows.iter().map(|r| &r.cells)) {
            for (i, c) in cells.iter().enumerate().take(n) {
                width[i] = width[i].max(c.chars().count());
            }
        }
        let line = |cells: &[String]| -> String {
            let mut s = indent.to_owned();
            for (i, c) in cells.iter().enumerate().take(n) {
                let pad = " ".repeat(width[i] - c.chars().count());
                if i == 0 {
                    s += c;
                    s += &pad;
                } else {
                    s += "  ";
                    s += &pad;
                    s += c;
                }
            }
            s.trim_end().to_owned() + "\n"
        };
        let mut out = line(&self.header);
        for r in &self.rows {
            out += &line(&r.cells);
        }
        out
    }

    /// As a Markdown table.
    pub fn to_markdown(&self) -> String {
        let mut out = format!("| {} |\n", self.header.join(" | "));
        out += &format!("|{}\n", "---|".repeat(self.header.len()));
        for r in &self.rows {
            out += &format!("| {} |\n", r.cells.join(" | "));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pose_cache_lends_its_poses_and_gives_them_up_once_taken() {
        let model = MarkerModel::audiomaze32();
        let rec = crate::demo::truth(2.0, 1);
        let poses =
            |p: &[BodyPoses]| -> Vec<_> { p.iter().map(|b| b.world_from_body.clone()).collect() };
        let cache = PoseCache::default();
        let lent = cache.get(&rec, &model);
        assert!(Arc::ptr_eq(&lent, &cache.get(&rec, &model)), "fitted once");
        // Taken while lent: a copy, equal; the cache then holds none.
        let taken = cache.take(&rec, &model);
        assert!(poses(&taken) == poses(&lent));
        assert!(cache.0.lock().unwrap().is_none());
        drop(lent);
        // Fitted again when asked, the same.
        let again = cache.get(&rec, &model);
        assert!(poses(&again) == poses(&taken));
        drop(again);
        // Taken when nobody else holds them: the very poses, no copy.
        let held = cache.get(&rec, &model);
        let buffer = held.as_ptr();
        drop(held);
        let taken = cache.take(&rec, &model);
        assert_eq!(taken.as_ptr(), buffer);
    }

    #[test]
    fn tables_render_aligned_text_and_markdown() {
        let mut t = Table::new(&["body", "filled"]);
        t.row(vec!["Head".into(), "12".into()], Some(0));
        t.row(vec!["FootR".into(), "1234".into()], Some(3));
        assert_eq!(
            t.to_text("  "),
            "  body   filled\n  Head       12\n  FootR    1234\n"
        );
        assert_eq!(
            t.to_markdown(),
            "| body | filled |\n|---|---|\n| Head | 12 |\n| FootR | 1234 |\n"
        );
    }
}
