//! Whole-study batch runs: every block of every subject corrected by the plan's stages (in
//! parallel where the stages allow), each stored atomically with a backup, a study report,
//! and on a rerun the finished blocks skipped.
//!
//! A block's result depends on the blocks of its plan's widest scope (its subject's for a
//! subject-wide stage, the study's for a study-wide one), so finished work is decided per
//! such group: a key hashes the program version, the marker model and parameters, the stages
//! and the raw recordings of every block in the group (content, not timestamps; the raw data,
//! so that a .set stored in place, which keeps its raw data, is still recognised). A block is
//! finished when its state file in `.mocapfix-batch/` holds that key and its output is there.
//!
//! For a cluster the run splits into phases ([`Phase`], docs/slurm.md) over the catalogue's
//! contract: `map` runs the block-wise stages before the first grouped stage and summarises
//! the block for every grouped stage; `reduce` reduces the summaries per group; `apply` runs
//! the whole plan on each block with those reductions; `report` gathers the results.

use super::WorkflowError;
use super::open::{Block, open};
use super::report::{BlockResult, BlockStatus, StudyReport};
use super::store::{Output, correction_info, store_block};
use super::study::StudyPaths;
use crate::engine::run::{apply_block, run};
use crate::engine::stage::{BlockAt, Control, Run, Scope, Stage, StageError};
use crate::io::{IoError, LoadOptions};
use crate::model::{MarkerModel, Recording};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

/// The folder beside the outputs that holds the state of finished blocks.
pub const STATE_DIR: &str = ".mocapfix-batch";

/// How to run a study.
#[derive(Clone, Debug)]
pub struct BatchOptions {
    pub model: Option<MarkerModel>,
    pub load: LoadOptions,
    pub plan: Vec<&'static Stage>,
    /// Threads for the per-block work (0: one per core).
    pub jobs: usize,
    pub output: Output,
    pub backup: bool,
    /// Redo finished blocks too.
    pub force: bool,
    /// Parameters set over the model's.
    pub overrides: crate::model::ParamOverrides,
    /// Set to stop (the command line's Ctrl-C): the stages stop at their next check, and no
    /// further block is stored; those stored are complete, the others are redone next time.
    pub cancel: Option<&'static std::sync::atomic::AtomicBool>,
}

impl BatchOptions {
    fn cancelled(&self) -> bool {
        self.cancel
            .is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed))
    }
}

/// The options' cancel as a stage control that shows nothing (the phases' runs).
impl Control for BatchOptions {
    fn progress(&self, _: f64, _: &str) {}
    fn cancelled(&self) -> bool {
        BatchOptions::cancelled(self)
    }
}

/// Progress events for a terminal or a log.
#[derive(Clone, Debug, PartialEq)]
pub enum BatchEvent {
    /// Work units ahead: blocks to load, correct and store.
    Planned {
        blocks: usize,
        skipped: usize,
    },
    Loaded(PathBuf),
    /// A stage started (its name and what it does now).
    Stage(String),
    Stored(PathBuf),
    Failed(PathBuf, String),
}

/// The state file of a finished block.
#[derive(Serialize, Deserialize)]
struct DoneState {
    key: String,
    output: PathBuf,
    result: BlockResult,
}

/// Turns the runner's progress into a stage event whenever the stage changes.
struct StageEvents<'a> {
    events: &'a (dyn Fn(BatchEvent) + Sync),
    last: Mutex<String>,
    opts: &'a BatchOptions,
}

impl Control for StageEvents<'_> {
    fn progress(&self, _: f64, message: &str) {
        let stage = message.split(':').next().unwrap_or(message).to_owned();
        if let Ok(mut last) = self.last.lock()
            && *last != stage
        {
            (self.events)(BatchEvent::Stage(stage.clone()));
            *last = stage;
        }
    }

    fn cancelled(&self) -> bool {
        self.opts.cancelled()
    }
}

/// The model of a run: the one given, else the first block's default, for every block.
fn study_model(study: &StudyPaths, opts: &BatchOptions) -> Result<MarkerModel, WorkflowError> {
    let mut model = match &opts.model {
        Some(m) => m.clone(),
        // The first block that opens decides it (one that cannot be read fails on its own
        // later, as in a run with the model given); a .set needs no reading: it is the suit's.
        None => {
            let mut first_error = None;
            let mut found = None;
            for (_, _, path) in study.blocks() {
                if let Some(m) = super::open::default_model_by_name(path) {
                    found = Some(m);
                    break;
                }
                match open(path, &opts.load, None) {
                    Ok(b) => {
                        found = Some(b.model()?.clone());
                        break;
                    }
                    Err(e) => {
                        first_error.get_or_insert(e);
                    }
                }
            }
            match (found, first_error) {
                (Some(m), _) => m,
                (None, Some(e)) => return Err(e),
                (None, None) => return Err(WorkflowError::Input("no blocks".into())),
            }
        }
    };
    opts.overrides
        .apply(&mut model)
        .map_err(|e| WorkflowError::Input(e.to_string()))?;
    Ok(model)
}

/// The widest scope of the plan's stages: what a block's result depends on.
fn widest_scope(plan: &[&'static Stage], model: &MarkerModel) -> Scope {
    plan.iter()
        .map(|s| s.scope(model))
        .max()
        .unwrap_or(Scope::Block)
}

/// Runs a study. Blocks that fail to load or store are reported and the rest go on; an
/// error is returned only when nothing can run (no model, no blocks).
pub fn run_batch(
    study_path: &Path,
    study: &StudyPaths,
    opts: &BatchOptions,
    events: &(dyn Fn(BatchEvent) + Sync),
) -> Result<StudyReport, WorkflowError> {
    let t0 = Instant::now();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.jobs)
        .build()
        .map_err(|e| WorkflowError::Input(format!("thread pool: {e}")))?;
    pool.install(|| run_in_pool(study_path, study, opts, events, t0))
}

fn run_in_pool(
    study_path: &Path,
    study: &StudyPaths,
    opts: &BatchOptions,
    events: &(dyn Fn(BatchEvent) + Sync),
    t0: Instant,
) -> Result<StudyReport, WorkflowError> {
    let model = study_model(study, opts)?;
    // Load every block (in parallel), keeping failures.
    let list = study.blocks();
    let loaded: Vec<Result<Block, String>> = list
        .par_iter()
        .map(|&(_, _, p)| {
            // A block whose correction could not be stored fails now, not after its stages.
            let r = open(p, &opts.load, Some(&model))
                .and_then(|b| b.check_storable().map(|()| b))
                .map_err(|e| e.to_string());
            match &r {
                Ok(_) => events(BatchEvent::Loaded(p.to_owned())),
                Err(e) => events(BatchEvent::Failed(p.to_owned(), e.clone())),
            }
            r
        })
        .collect();
    let load_s = t0.elapsed().as_secs_f64();

    let stage_names: Vec<String> = opts.plan.iter().map(|s| s.name.to_owned()).collect();
    let settings = format!(
        "{}\n{}\n{}\n{}",
        env!("CARGO_PKG_VERSION"),
        model.to_toml(),
        model.params.to_toml(),
        stage_names.join(",")
    );
    let block_hash: Vec<Option<String>> = loaded
        .par_iter()
        .map(|r| r.as_ref().ok().map(|b| recording_hash(&b.recording)))
        .collect();
    let scope = widest_scope(&opts.plan, &model);
    let group_of = |i: usize| -> Vec<usize> {
        let s = list[i].0;
        (0..list.len())
            .filter(|&j| match scope {
                Scope::Study => true,
                Scope::Subject => list[j].0 == s,
                Scope::Block => j == i,
            })
            .collect()
    };
    let keys: Vec<String> = (0..list.len())
        .map(|i| {
            let mut h = blake3::Hasher::new();
            h.update(settings.as_bytes());
            for j in group_of(i) {
                h.update(block_hash[j].as_deref().unwrap_or("failed").as_bytes());
            }
            h.finalize().to_hex().to_string()
        })
        .collect();
    let outputs: Vec<PathBuf> = list
        .iter()
        .map(|&(s, _, p)| opts.output.target(p, &study.subjects[s].name, true))
        .collect();
    let states: Vec<PathBuf> = (0..list.len())
        .map(|i| state_path(&outputs[i], list[i].2))
        .collect();
    let finished: Vec<Option<BlockResult>> = (0..list.len())
        .map(|i| {
            if opts.force || loaded[i].is_err() || !outputs[i].is_file() {
                return None;
            }
            let text = std::fs::read_to_string(&states[i]).ok()?;
            let state: DoneState = serde_json::from_str(&text).ok()?;
            (state.key == keys[i] && state.output == outputs[i]).then_some(BlockResult {
                status: BlockStatus::Skipped,
                ..state.result
            })
        })
        .collect();
    // A group runs when any of its blocks is unfinished; all its blocks are corrected
    // (their results are the same), the unfinished ones stored.
    let runs: Vec<bool> = (0..list.len())
        .map(|i| {
            group_of(i)
                .iter()
                .any(|&j| finished[j].is_none() && loaded[j].is_ok())
        })
        .collect();
    events(BatchEvent::Planned {
        blocks: (0..list.len())
            .filter(|&i| finished[i].is_none() && loaded[i].is_ok())
            .count(),
        skipped: finished.iter().flatten().count(),
    });

    // The stages, over the blocks that run, grouped by subject.
    let t1 = Instant::now();
    let mut subjects: Vec<Vec<usize>> = vec![Vec::new(); study.subjects.len()];
    for (i, r) in loaded.iter().enumerate() {
        if r.is_ok() && runs[i] {
            subjects[list[i].0].push(i);
        }
    }
    subjects.retain(|s| !s.is_empty());
    let corrected_subjects: Vec<String> = subjects
        .iter()
        .map(|ids| study.subjects[list[ids[0]].0].name.clone())
        .collect();
    let mut grouped: Vec<Vec<Recording>> = subjects
        .iter()
        .map(|ids| {
            ids.iter()
                .filter_map(|&i| loaded[i].as_ref().ok().map(|b| b.recording.clone()))
                .collect()
        })
        .collect();
    let mut stage_error = None;
    let mut stage_report = serde_json::Value::Null;
    let mut stage_s = Vec::new();
    let mut corrected: Vec<Option<Recording>> = vec![None; list.len()];
    if !grouped.is_empty() {
        let control = StageEvents {
            events,
            last: Mutex::new(String::new()),
            opts,
        };
        // The loaded blocks hold the recordings as read: the estimate compares with them.
        let input: Vec<Vec<&Recording>> = subjects
            .iter()
            .map(|ids| {
                ids.iter()
                    .filter_map(|&i| loaded[i].as_ref().ok().map(|b| &b.recording))
                    .collect()
            })
            .collect();
        match crate::engine::expected::run_estimated_from(
            &input,
            &mut grouped,
            &model,
            &opts.plan,
            &control,
        ) {
            Ok(r) => {
                stage_report = serde_json::Value::Object(r.to_json());
                stage_s = StudyReport::stage_times(&r);
                for (ids, recs) in subjects.iter().zip(grouped) {
                    for (&i, rec) in ids.iter().zip(recs) {
                        corrected[i] = Some(rec);
                    }
                }
            }
            Err(e) => stage_error = Some(e.to_string()),
        }
    }
    let stages_s = t1.elapsed().as_secs_f64();

    // Store the unfinished blocks, in parallel, each atomically; then its state file.
    let t2 = Instant::now();
    let info = correction_info(&model, &opts.plan);
    let mut loaded = loaded;
    let results: Vec<BlockResult> = loaded
        .par_iter_mut()
        .enumerate()
        .map(|(i, block)| {
            let (s, _, path) = list[i];
            let subject = study.subjects[s].name.clone();
            let started = Instant::now();
            if let Some(done) = &finished[i] {
                return done.clone();
            }
            let outcome: Result<BlockResult, String> = (|| {
                let block = block.as_mut().map_err(|e| e.clone())?;
                if let Some(e) = &stage_error {
                    return Err(e.clone());
                }
                if opts.cancelled() {
                    return Err("interrupted before it was stored (the next run does it)".into());
                }
                let rec = corrected[i].as_ref().ok_or("not corrected")?;
                let (written, _) = store_block(
                    block,
                    std::borrow::Cow::Borrowed(rec),
                    &outputs[i],
                    &info,
                    opts.backup,
                )
                .map_err(|e| e.to_string())?;
                let result = BlockResult::done(
                    subject.clone(),
                    path.to_owned(),
                    written.clone(),
                    &model,
                    (&block.recording, rec),
                    started.elapsed().as_secs_f64(),
                );
                write_json(
                    &states[i],
                    &DoneState {
                        key: keys[i].clone(),
                        output: written,
                        result: result.clone(),
                    },
                )
                .map_err(|e| e.to_string())?;
                Ok(result)
            })();
            match outcome {
                Ok(r) => {
                    events(BatchEvent::Stored(path.to_owned()));
                    r
                }
                Err(e) => {
                    events(BatchEvent::Failed(path.to_owned(), e.clone()));
                    BlockResult::failed(
                        subject,
                        path.to_owned(),
                        e,
                        started.elapsed().as_secs_f64(),
                    )
                }
            }
        })
        .collect();
    Ok(StudyReport {
        study: study_path.to_owned(),
        model: model.name.clone(),
        stages: stage_names,
        blocks: results,
        corrected_subjects,
        stage_report,
        stage_s,
        load_s,
        stages_s,
        store_s: t2.elapsed().as_secs_f64(),
        total_s: t0.elapsed().as_secs_f64(),
        // The process's, since it started: the load, the stages and the store.
        peak_rss_mb: crate::sys::peak_rss_bytes().map(crate::sys::mb),
    })
}

/// A block's state file: `.mocapfix-batch/NAME.json` beside its output.
fn state_path(output: &Path, input: &Path) -> PathBuf {
    let dir = output.parent().unwrap_or(Path::new("."));
    let name = input.file_name().unwrap_or_default().to_string_lossy();
    dir.join(STATE_DIR).join(format!("{name}.json"))
}

/// A hash of a recording's content: rate, labels, positions and which samples are valid.
pub fn recording_hash(rec: &Recording) -> String {
    blake3::Hash::from_bytes(rec.content_hash())
        .to_hex()
        .to_string()
}

/// Writes `value` as JSON at `path` (atomically, creating its folder).
fn write_json(path: &Path, value: &impl Serialize) -> Result<(), WorkflowError> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| IoError::os(d, e))?;
    }
    let bytes =
        serde_json::to_vec_pretty(value).map_err(|e| IoError::format(path, e.to_string()))?;
    crate::io::atomic::write_atomic(path, false, |w| w.write_all(&bytes))?;
    Ok(())
}

/// Reads a phase's JSON file, saying which phase has not run when it is not there.
fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    missing: &str,
) -> Result<T, WorkflowError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| WorkflowError::Input(format!("{}: {e}: {missing}", path.display())))?;
    serde_json::from_str(&text)
        .map_err(|e| WorkflowError::Input(format!("{}: {e}", path.display())))
}

/// One phase of a study run split for a cluster (see docs/slurm.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Per block: the block-wise stages before the first grouped stage, and the block's
    /// summary for every grouped stage.
    Map,
    /// Per study: every grouped stage's reduction of its groups' summaries.
    Reduce,
    /// Per block: the whole plan, the grouped stages from the reductions; the block stored.
    Apply,
    /// Gathers the apply phase's per-block results into the study report.
    Report,
}

impl std::str::FromStr for Phase {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "map" => Ok(Phase::Map),
            "reduce" => Ok(Phase::Reduce),
            "apply" => Ok(Phase::Apply),
            "report" => Ok(Phase::Report),
            _ => Err(format!(
                "unknown phase \"{s}\" (map, reduce, apply or report)"
            )),
        }
    }
}

/// What the map phase writes per block.
#[derive(Serialize, Deserialize)]
struct MapOutput {
    subject: String,
    path: PathBuf,
    raw_hash: String,
    /// Per grouped stage (by name): this block's summary.
    summaries: BTreeMap<String, serde_json::Value>,
    /// Why the block could not be mapped (not readable, or a stage before the first grouped
    /// stage failed): the study goes on without it, as one `batch` run does.
    #[serde(default)]
    failed: Option<String>,
}

/// A grouped stage's reduction: one per subject, or one for the study.
#[derive(Serialize, Deserialize)]
enum Reduced {
    PerSubject(Vec<serde_json::Value>),
    Study(serde_json::Value),
}

/// What the reduce phase writes.
#[derive(Serialize, Deserialize)]
struct ReduceOutput {
    settings_hash: String,
    /// Per grouped stage (by name).
    reduced: BTreeMap<String, Reduced>,
    /// The blocks the map phase failed on (0-based study order) and why: left out of the
    /// reductions, reported failed by apply.
    #[serde(default)]
    failed: BTreeMap<usize, String>,
}

/// Each block's place among the blocks that take part (those not in `failed`): its subject
/// among the subjects with such a block, and its number among that subject's, as one `batch`
/// run numbers them (it leaves blocks it cannot read out of their groups). None for a failed
/// block.
fn places(
    list: &[(usize, usize, &Path)],
    failed: &BTreeMap<usize, String>,
) -> Vec<Option<BlockAt>> {
    let mut out = Vec::with_capacity(list.len());
    let (mut subject, mut block, mut last) = (0, 0, None);
    for (i, &(s, _, _)) in list.iter().enumerate() {
        if failed.contains_key(&i) {
            out.push(None);
            continue;
        }
        match last {
            Some(l) if l == s => block += 1,
            Some(_) => {
                subject += 1;
                block = 0;
            }
            None => {}
        }
        last = Some(s);
        out.push(Some(BlockAt::new(subject, block)));
    }
    out
}

/// The plan split for the phases: the stages the map phase runs before summarising, and the
/// grouped stages. Refused (with the reason) when a whole-group stage is in the plan, or when
/// a stage between two grouped stages changes measured samples (the summaries the map phase
/// makes would then differ from those the later grouped stage needs).
fn phase_plan(plan: &[&'static Stage]) -> Result<(usize, Vec<&'static Stage>), WorkflowError> {
    if let Some((s, w)) = plan.iter().find_map(|s| match s.run {
        Run::Whole(w) => Some((s, w)),
        _ => None,
    }) {
        return Err(WorkflowError::Stage(StageError::Failed {
            stage: s.name,
            problem: w.not_in_phases().into(),
        }));
    }
    let grouped: Vec<usize> = (0..plan.len())
        .filter(|&i| matches!(plan[i].run, Run::Grouped(_)))
        .collect();
    let first = grouped.first().copied().unwrap_or(plan.len());
    if let Some(&last) = grouped.last()
        && let Some(s) = plan[first..last].iter().find(|s| !s.keeps_measured)
    {
        return Err(WorkflowError::Input(format!(
            "the {} stage changes measured samples between grouped stages: these stages cannot run in phases together",
            s.name
        )));
    }
    Ok((first, grouped.into_iter().map(|i| plan[i]).collect()))
}

/// Runs one phase over the blocks (`index`: only the block with this 0-based number in study
/// order, as a job array's task id; map and apply only). Returns the block results written
/// (apply, report), else an empty list.
pub fn run_phase(
    phase: Phase,
    study: &StudyPaths,
    opts: &BatchOptions,
    work: &Path,
    index: Option<usize>,
    events: &(dyn Fn(BatchEvent) + Sync),
) -> Result<Vec<BlockResult>, WorkflowError> {
    let (first_grouped, grouped) = phase_plan(&opts.plan)?;
    let list = study.blocks();
    let model = study_model(study, opts)?;
    let chosen: Vec<usize> = match index {
        Some(i) if i >= list.len() => {
            return Err(WorkflowError::Input(format!(
                "block {i} does not exist: the study has {} blocks (0 to {})",
                list.len(),
                list.len().saturating_sub(1)
            )));
        }
        Some(i) => vec![i],
        None => (0..list.len()).collect(),
    };
    let map_file = |i: usize| work.join("map").join(format!("{i:05}.json"));
    let apply_file = |i: usize| work.join("apply").join(format!("{i:05}.json"));
    let settings = blake3::hash(
        format!(
            "{}\n{}\n{}\n{}",
            env!("CARGO_PKG_VERSION"),
            model.to_toml(),
            model.params.to_toml(),
            opts.plan
                .iter()
                .map(|s| s.name)
                .collect::<Vec<_>>()
                .join(",")
        )
        .as_bytes(),
    )
    .to_hex()
    .to_string();
    let read_map = |i: usize| -> Result<MapOutput, WorkflowError> {
        let m: MapOutput = read_json(
            &map_file(i),
            &format!(
                "the map phase has not finished block {i} ({})",
                list[i].2.display()
            ),
        )?;
        if m.path != list[i].2 {
            return Err(WorkflowError::Input(format!(
                "{}: made for {}, but block {i} is {}: run the map phase again",
                map_file(i).display(),
                m.path.display(),
                list[i].2.display()
            )));
        }
        Ok(m)
    };
    match phase {
        Phase::Report => (0..list.len())
            .map(|i| {
                read_json(
                    &apply_file(i),
                    &format!(
                        "the apply phase has not finished block {i} ({})",
                        list[i].2.display()
                    ),
                )
            })
            .collect(),
        Phase::Map => {
            // A block that cannot be mapped is recorded as failed (and returned, so the task
            // fails visibly): reduce goes on without it, apply and report list it.
            let results = chosen
                .par_iter()
                .map(|&i| {
                    let started = Instant::now();
                    let (s, _, path) = list[i];
                    let subject = study.subjects[s].name.clone();
                    let mapped = (|| -> Result<_, WorkflowError> {
                        let block = open(path, &opts.load, Some(&model))?;
                        events(BatchEvent::Loaded(path.to_owned()));
                        let raw_hash = recording_hash(&block.recording);
                        let mut one = vec![vec![block.recording]];
                        run(&mut one, &model, &opts.plan[..first_grouped], opts)?;
                        let rec = &one[0][0];
                        let mut summaries = BTreeMap::new();
                        for g in &grouped {
                            if let Run::Grouped(gs) = g.run {
                                summaries.insert(
                                    g.name.to_owned(),
                                    gs.summary_to_json(&gs.summarise(rec, &model))?,
                                );
                            }
                        }
                        Ok((raw_hash, summaries))
                    })();
                    if opts.cancelled() {
                        return Err(WorkflowError::Input("interrupted".into()));
                    }
                    let (raw_hash, summaries, failed) = match mapped {
                        Ok((h, m)) => (h, m, None),
                        Err(e) => {
                            events(BatchEvent::Failed(path.to_owned(), e.to_string()));
                            (String::new(), BTreeMap::new(), Some(e.to_string()))
                        }
                    };
                    write_json(
                        &map_file(i),
                        &MapOutput {
                            subject: subject.clone(),
                            path: path.to_owned(),
                            raw_hash,
                            summaries,
                            failed: failed.clone(),
                        },
                    )?;
                    events(BatchEvent::Stored(map_file(i)));
                    Ok(failed.map(|e| {
                        BlockResult::failed(
                            subject,
                            path.to_owned(),
                            e,
                            started.elapsed().as_secs_f64(),
                        )
                    }))
                })
                .collect::<Result<Vec<_>, WorkflowError>>()?;
            Ok(results.into_iter().flatten().collect())
        }
        Phase::Reduce => {
            let maps = (0..list.len())
                .map(read_map)
                .collect::<Result<Vec<_>, _>>()?;
            let failed: BTreeMap<usize, String> = maps
                .iter()
                .enumerate()
                .filter_map(|(i, m)| m.failed.clone().map(|e| (i, e)))
                .collect();
            let at = places(&list, &failed);
            let subjects = at
                .iter()
                .flatten()
                .map(|a| a.subject + 1)
                .max()
                .unwrap_or(0);
            let mut reduced = BTreeMap::new();
            for g in &grouped {
                let Run::Grouped(gs) = g.run else { continue };
                let summary = |i: usize| -> Result<_, WorkflowError> {
                    let v = maps[i].summaries.get(g.name).cloned().ok_or_else(|| {
                        WorkflowError::Input(format!(
                            "{}: no {} summary: run the map phase again with these stages",
                            map_file(i).display(),
                            g.name
                        ))
                    })?;
                    Ok(gs.summary_from_json(v)?)
                };
                // By subject, as one run groups them: only the blocks that take part.
                let mut by_subject: Vec<Vec<_>> = (0..subjects).map(|_| Vec::new()).collect();
                for (i, a) in at.iter().enumerate() {
                    if let Some(a) = a {
                        by_subject[a.subject].push(summary(i)?);
                    }
                }
                let refs: Vec<Vec<_>> = by_subject.iter().map(|v| v.iter().collect()).collect();
                let r = match gs.scope() {
                    Scope::Study => Reduced::Study(gs.reduced_to_json(&gs.reduce(&refs, &model)?)?),
                    _ => Reduced::PerSubject(
                        refs.iter()
                            .map(|one| {
                                Ok(gs.reduced_to_json(
                                    &gs.reduce(std::slice::from_ref(one), &model)?,
                                )?)
                            })
                            .collect::<Result<Vec<_>, WorkflowError>>()?,
                    ),
                };
                reduced.insert(g.name.to_owned(), r);
            }
            write_json(
                &work.join("reduce.json"),
                &ReduceOutput {
                    settings_hash: settings.clone(),
                    reduced,
                    failed,
                },
            )?;
            Ok(Vec::new())
        }
        Phase::Apply => {
            let f = work.join("reduce.json");
            let reduced: ReduceOutput = read_json(&f, "run the reduce phase first")?;
            if reduced.settings_hash != settings {
                return Err(WorkflowError::Input(format!(
                    "{}: made with another model, parameters or stages: run map and reduce again",
                    f.display()
                )));
            }
            let info = correction_info(&model, &opts.plan);
            let places = places(&list, &reduced.failed);
            let results: Vec<(BlockResult, Result<(), WorkflowError>)> = chosen
                .par_iter()
                .map(|&i| {
                    let started = Instant::now();
                    let (s, _, path) = list[i];
                    let subject = study.subjects[s].name.clone();
                    let r: Result<BlockResult, WorkflowError> = (|| {
                        let at = places[i].ok_or_else(|| {
                            WorkflowError::Input(format!(
                                "the map phase failed on it: {}",
                                reduced.failed.get(&i).map_or("?", |e| e.as_str())
                            ))
                        })?;
                        let map = if grouped.is_empty() {
                            None
                        } else {
                            Some(read_map(i)?)
                        };
                        let grouped_input = |stage: &'static Stage| -> Result<_, StageError> {
                            let Run::Grouped(gs) = stage.run else {
                                return Err(StageError::Summary {
                                    stage: stage.name,
                                    problem: "not a grouped stage".into(),
                                });
                            };
                            let missing = |what: &str| StageError::Summary {
                                stage: stage.name,
                                problem: format!(
                                    "no {what} in the phase files: run map and reduce again"
                                ),
                            };
                            let own = map
                                .as_ref()
                                .and_then(|m| m.summaries.get(stage.name).cloned())
                                .ok_or_else(|| missing("summary"))?;
                            let red = match reduced.reduced.get(stage.name) {
                                Some(Reduced::Study(v)) => v.clone(),
                                Some(Reduced::PerSubject(v)) => v
                                    .get(at.subject)
                                    .cloned()
                                    .ok_or_else(|| missing("subject reduction"))?,
                                None => return Err(missing("reduction")),
                            };
                            Ok((gs.summary_from_json(own)?, gs.reduced_from_json(red)?))
                        };
                        let mut block = open(path, &opts.load, Some(&model))?;
                        block.check_storable()?;
                        // The recording as read is corrected itself (no copy: the result
                        // takes what it needs of it first), and given to the store to let
                        // go once encoded.
                        let mut result = BlockResult::before(
                            subject.clone(),
                            path.to_owned(),
                            &model,
                            &block.recording,
                        );
                        let shell = block.recording.without_frames();
                        let mut rec = std::mem::replace(&mut block.recording, shell);
                        apply_block(&mut rec, at, &model, &opts.plan, &grouped_input, opts)?;
                        let target = opts.output.target(path, &subject, true);
                        result.after(&model, &rec, target.clone(), 0.0);
                        let (written, _) = store_block(
                            &mut block,
                            std::borrow::Cow::Owned(rec),
                            &target,
                            &info,
                            opts.backup,
                        )?;
                        events(BatchEvent::Stored(written.clone()));
                        result.output = Some(written);
                        result.seconds = started.elapsed().as_secs_f64();
                        Ok(result)
                    })();
                    let result = r.unwrap_or_else(|e| {
                        events(BatchEvent::Failed(path.to_owned(), e.to_string()));
                        BlockResult::failed(
                            subject,
                            path.to_owned(),
                            e.to_string(),
                            started.elapsed().as_secs_f64(),
                        )
                    });
                    let written = write_json(&apply_file(i), &result);
                    (result, written)
                })
                .collect();
            let mut out = Vec::with_capacity(results.len());
            for (result, written) in results {
                written?;
                out.push(result);
            }
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::stages::{self, CATALOGUE};

    #[test]
    fn the_blocks_that_take_part_are_numbered_as_one_run_numbers_them() {
        let p = Path::new("x");
        // Subjects 0 (one block), 1 (three), 2 (two).
        let list = [
            (0, 0, p),
            (1, 0, p),
            (1, 1, p),
            (1, 2, p),
            (2, 0, p),
            (2, 1, p),
        ];
        let at = |failed: &[usize]| {
            let f: BTreeMap<usize, String> = failed.iter().map(|&i| (i, String::new())).collect();
            places(&list, &f)
                .into_iter()
                .map(|a| a.map(|a| (a.subject, a.block)))
                .collect::<Vec<_>>()
        };
        assert_eq!(
            at(&[]),
            [0, 1, 1, 1, 2, 2]
                .iter()
                .zip([0, 0, 1, 2, 0, 1])
                .map(|(&s, b)| Some((s, b)))
                .collect::<Vec<_>>()
        );
        // Subject 0 has no block left: the others move up; a failed block in the middle of
        // subject 1 shifts the blocks after it.
        assert_eq!(
            at(&[0, 2]),
            [
                None,
                Some((0, 0)),
                None,
                Some((0, 1)),
                Some((1, 0)),
                Some((1, 1))
            ]
        );
        assert_eq!(at(&[0, 1, 2, 3, 4, 5]), [None; 6]);
    }

    #[test]
    fn the_phases_split_at_grouped_stages_and_refuse_what_they_cannot_do() {
        let plan: Vec<&'static Stage> = CATALOGUE[..8].to_vec();
        let (first, grouped) = phase_plan(&plan).unwrap();
        assert_eq!(
            first, 3,
            "spike, local and within run before the first grouped stage"
        );
        let names: Vec<&str> = grouped.iter().map(|s| s.name).collect();
        assert_eq!(names, ["between", "across"]);
        let e = phase_plan(CATALOGUE).unwrap_err().to_string();
        assert!(
            e.contains("learned") && e.contains("does not run in phases"),
            "{e}"
        );
        // A stage that changes measured samples between two grouped stages would make the
        // map phase's summaries wrong for the later one.
        let e = phase_plan(&[
            &stages::between::BETWEEN,
            &stages::outlier::STAGE,
            &stages::between::ACROSS,
        ])
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("outlier") && e.contains("changes measured samples"),
            "{e}"
        );
        assert_eq!(phase_plan(&[&stages::pca::STAGE]).unwrap().0, 1);
    }
}
