//! Whole-study batch runs: find the subjects and blocks (a folder per subject, or a manifest),
//! run the stages (the within-block stage per block in parallel, then between the blocks of
//! each subject, across subjects, the non-rigid and learned stages), store every block
//! (atomically, with backups), write a study report, and on a rerun skip what is finished.
//!
//! A block's result depends on other blocks when the between stage (its subject's blocks) or
//! the across stage (the whole study) runs, so finished work is decided per such group: a key
//! hashes the program version, the marker model and parameters, the stages and the raw
//! recordings of every block in the group (content, not timestamps; the raw data, so that a
//! .set stored in place, which keeps its raw data, is still recognised). A block is finished
//! when its state file in `.mocapfix-batch/` holds that key and its output file is there.

use crate::engine::within::{complete_share, correct_within};
use crate::io::eeglab::CorrectionInfo;
use crate::io::{IoError, LoadOptions};
use crate::model::{MarkerModel, Recording};
use crate::pipeline::{
    self, Block, CorrectionStage, Output, PipelineError, StudyPaths, SubjectPaths,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

/// The folder beside the outputs that holds the state of finished blocks.
pub const STATE_DIR: &str = ".mocapfix-batch";

/// Finds a study's subjects and blocks.
///
/// - A folder: each subfolder (sorted by name; hidden ones and `.mocapfix-batch` left out) is a
///   subject, its recordings (sorted) its blocks. A folder with recordings and no subfolders is
///   one subject.
/// - A manifest (`.csv` or `.tsv`): a header naming the columns `subject`, `block` and
///   `path`, then a line per block; paths relative to the manifest's folder. Blocks keep the
///   manifest's order within their subject.
pub fn discover(study: &Path) -> Result<StudyPaths, PipelineError> {
    if study.is_dir() {
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(study)
            .map_err(|e| IoError::os(study, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_dir()
                    && !p
                        .file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with('.'))
            })
            .collect();
        dirs.sort();
        if dirs.is_empty() {
            return pipeline::study_from_args(&[study.to_owned()]);
        }
        return pipeline::study_from_args(&dirs);
    }
    let text = std::fs::read_to_string(study).map_err(|e| IoError::os(study, e))?;
    let sep = if study
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("tsv"))
    {
        '\t'
    } else {
        ','
    };
    let bad = |line: usize, what: String| {
        PipelineError::Input(format!("{}: line {line}: {what}", study.display()))
    };
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let Some((_, header)) = lines.next() else {
        return Err(PipelineError::Input(format!(
            "{}: an empty manifest (expected a header subject{sep}block{sep}path)",
            study.display()
        )));
    };
    let cols: Vec<String> = header.split(sep).map(|c| c.trim().to_lowercase()).collect();
    let col = |name: &str| {
        cols.iter().position(|c| c == name).ok_or_else(|| {
            PipelineError::Input(format!(
                "{}: the header has no column \"{name}\" (expected subject, block, path)",
                study.display()
            ))
        })
    };
    let (cs, cb, cp) = (col("subject")?, col("block")?, col("path")?);
    let base = study.parent().unwrap_or(Path::new("."));
    let mut subjects: Vec<SubjectPaths> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (i, line) in lines {
        let cells: Vec<&str> = line.split(sep).map(str::trim).collect();
        let get = |c: usize| {
            cells
                .get(c)
                .filter(|s| !s.is_empty())
                .copied()
                .ok_or_else(|| {
                    bad(
                        i + 1,
                        format!("{} columns, expected {}", cells.len(), cols.len()),
                    )
                })
        };
        let (subject, block, path) = (get(cs)?, get(cb)?, get(cp)?);
        if !seen.insert((subject.to_owned(), block.to_owned())) {
            return Err(bad(
                i + 1,
                format!("subject {subject} has block {block} twice"),
            ));
        }
        let path = base.join(path);
        if !path.is_file() {
            return Err(bad(i + 1, format!("{}: no such file", path.display())));
        }
        match subjects.iter_mut().find(|s| s.name == subject) {
            Some(s) => s.blocks.push(path),
            None => subjects.push(SubjectPaths {
                name: subject.to_owned(),
                blocks: vec![path],
            }),
        }
    }
    if subjects.is_empty() {
        return Err(PipelineError::Input(format!(
            "{}: the manifest lists no blocks",
            study.display()
        )));
    }
    Ok(StudyPaths { subjects })
}

/// How to run a study.
#[derive(Clone, Debug)]
pub struct BatchOptions {
    pub model: Option<MarkerModel>,
    pub load: LoadOptions,
    pub stages: Vec<CorrectionStage>,
    /// Threads for the per-block work (0: one per core).
    pub jobs: usize,
    pub output: Output,
    pub backup: bool,
    /// Redo finished blocks too.
    pub force: bool,
}

/// What happened to one block.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct BlockResult {
    pub subject: String,
    pub path: PathBuf,
    pub output: Option<PathBuf>,
    /// "done", "skipped" (finished before, same key) or "failed".
    pub status: String,
    pub error: Option<String>,
    /// Per rigid body: share of frames with every marker present, before and after (0..1).
    pub complete: Vec<BodyComplete>,
    pub frames: usize,
    pub seconds: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct BodyComplete {
    pub body: String,
    pub before: f64,
    pub after: f64,
}

/// The study report (also written as JSON).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct BatchReport {
    pub study: PathBuf,
    pub model: String,
    pub stages: Vec<String>,
    pub blocks: Vec<BlockResult>,
    /// The subjects corrected in this run (finished ones are not), in the order of the
    /// stage report's per-subject lists.
    pub corrected_subjects: Vec<String>,
    /// What the stages did (`pipeline::CorrectionReport`): the within reports per block, the
    /// dead markers filled between blocks and across subjects, the non-rigid and learned
    /// reports.
    pub stage_report: serde_json::Value,
    pub load_s: f64,
    pub stages_s: f64,
    pub store_s: f64,
    pub total_s: f64,
}

impl BlockResult {
    /// A block stored at `output`: its bodies' complete shares before and after.
    fn done(
        subject: String,
        path: PathBuf,
        output: PathBuf,
        model: &MarkerModel,
        (before, after): (&Recording, &Recording),
        started: Instant,
    ) -> BlockResult {
        BlockResult {
            subject,
            path,
            output: Some(output),
            status: "done".into(),
            error: None,
            complete: model
                .rigid_bodies
                .iter()
                .map(|b| BodyComplete {
                    body: b.name.clone(),
                    before: complete_share(before, &b.markers),
                    after: complete_share(after, &b.markers),
                })
                .collect(),
            frames: after.frames(),
            seconds: started.elapsed().as_secs_f64(),
        }
    }

    fn failed(subject: String, path: PathBuf, error: String, started: Instant) -> BlockResult {
        BlockResult {
            subject,
            path,
            output: None,
            status: "failed".into(),
            error: Some(error),
            complete: Vec::new(),
            frames: 0,
            seconds: started.elapsed().as_secs_f64(),
        }
    }
}

impl BatchReport {
    pub fn failed(&self) -> impl Iterator<Item = &BlockResult> {
        self.blocks.iter().filter(|b| b.status == "failed")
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

/// Runs a study. Blocks that fail to load or store are reported and the rest go on; an
/// error is returned only when nothing can run (no model, no blocks).
pub fn run_batch(
    study_path: &Path,
    study: &StudyPaths,
    opts: &BatchOptions,
    events: &(dyn Fn(BatchEvent) + Sync),
) -> Result<BatchReport, PipelineError> {
    let t0 = Instant::now();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.jobs)
        .build()
        .map_err(|e| PipelineError::Input(format!("thread pool: {e}")))?;
    pool.install(|| run_in_pool(study_path, study, opts, events, t0))
}

fn run_in_pool(
    study_path: &Path,
    study: &StudyPaths,
    opts: &BatchOptions,
    events: &(dyn Fn(BatchEvent) + Sync),
    t0: Instant,
) -> Result<BatchReport, PipelineError> {
    // The model: the one given, else the first block's default, for every block.
    let model = match &opts.model {
        Some(m) => m.clone(),
        None => {
            let first = study
                .subjects
                .iter()
                .flat_map(|s| s.blocks.first())
                .next()
                .ok_or_else(|| PipelineError::Input("no blocks".into()))?;
            pipeline::load_block_with(first, &opts.load, None)?.1
        }
    };
    // Load every block (in parallel), keeping failures.
    let flat: Vec<(usize, &PathBuf)> = study
        .subjects
        .iter()
        .enumerate()
        .flat_map(|(s, subj)| subj.blocks.iter().map(move |p| (s, p)))
        .collect();
    let loaded: Vec<(usize, PathBuf, Result<Block, String>)> = flat
        .par_iter()
        .map(|&(s, p)| {
            let r = pipeline::load_block(p, &opts.load, &model).map_err(|e| e.to_string());
            match &r {
                Ok(_) => events(BatchEvent::Loaded(p.clone())),
                Err(e) => events(BatchEvent::Failed(p.clone(), e.clone())),
            }
            (s, p.clone(), r)
        })
        .collect();
    let load_s = t0.elapsed().as_secs_f64();

    let stage_names: Vec<String> = opts.stages.iter().map(|s| s.name().to_owned()).collect();
    let settings = format!(
        "{}\n{}\n{}\n{}",
        env!("CARGO_PKG_VERSION"),
        model.to_toml(),
        model.params.to_toml(),
        stage_names.join(",")
    );
    let block_hash: Vec<Option<String>> = loaded
        .par_iter()
        .map(|(_, _, r)| r.as_ref().ok().map(|b| recording_hash(&b.recording)))
        .collect();
    // The group a block's result depends on: the study (across, or learning from other
    // subjects), its subject (between), or itself.
    let across = opts.stages.contains(&CorrectionStage::Across)
        || (opts.stages.contains(&CorrectionStage::Learned)
            && model.params.learned.from_other_subjects);
    let between = opts.stages.contains(&CorrectionStage::Between)
        || opts.stages.contains(&CorrectionStage::Learned);
    let group_of = |i: usize| -> Vec<usize> {
        let s = loaded[i].0;
        (0..loaded.len())
            .filter(|&j| {
                if across {
                    true
                } else if between {
                    loaded[j].0 == s
                } else {
                    j == i
                }
            })
            .collect()
    };
    let key_of = |i: usize| -> String {
        let mut h = blake3::Hasher::new();
        h.update(settings.as_bytes());
        for j in group_of(i) {
            h.update(block_hash[j].as_deref().unwrap_or("failed").as_bytes());
        }
        h.finalize().to_hex().to_string()
    };
    let keys: Vec<String> = (0..loaded.len()).map(key_of).collect();
    let outputs: Vec<PathBuf> = loaded
        .iter()
        .map(|(s, p, _)| output_path(p, &study.subjects[*s].name, &opts.output, study))
        .collect();
    let states: Vec<PathBuf> = (0..loaded.len())
        .map(|i| state_path(&outputs[i], &loaded[i].1))
        .collect();
    let finished: Vec<Option<BlockResult>> = (0..loaded.len())
        .map(|i| {
            if opts.force || loaded[i].2.is_err() || !outputs[i].is_file() {
                return None;
            }
            let text = std::fs::read_to_string(&states[i]).ok()?;
            let state: DoneState = serde_json::from_str(&text).ok()?;
            (state.key == keys[i] && state.output == outputs[i]).then(|| BlockResult {
                status: "skipped".into(),
                ..state.result
            })
        })
        .collect();
    // A group runs when any of its blocks is unfinished; all its blocks are corrected
    // (their results are the same), the unfinished ones stored.
    let run: Vec<bool> = (0..loaded.len())
        .map(|i| {
            group_of(i)
                .iter()
                .any(|&j| finished[j].is_none() && loaded[j].2.is_ok())
        })
        .collect();
    let to_store = (0..loaded.len())
        .filter(|&i| finished[i].is_none() && loaded[i].2.is_ok())
        .count();
    events(BatchEvent::Planned {
        blocks: to_store,
        skipped: finished.iter().flatten().count(),
    });

    // The stages, over the blocks that run, grouped by subject.
    let t1 = Instant::now();
    let mut subjects: Vec<Vec<usize>> = vec![Vec::new(); study.subjects.len()];
    for (i, (s, _, r)) in loaded.iter().enumerate() {
        if r.is_ok() && run[i] {
            subjects[*s].push(i);
        }
    }
    subjects.retain(|s| !s.is_empty());
    let mut recs: Vec<Option<Recording>> = loaded
        .iter()
        .enumerate()
        .map(|(i, (_, _, r))| {
            r.as_ref()
                .ok()
                .filter(|_| run[i])
                .map(|b| b.recording.clone())
        })
        .collect();
    let mut stage_error = None;
    let mut stage_report = serde_json::Value::Null;
    let corrected_subjects: Vec<String> = subjects
        .iter()
        .map(|ids| study.subjects[loaded[ids[0]].0].name.clone())
        .collect();
    if !subjects.is_empty() {
        if opts.stages.contains(&CorrectionStage::Within) {
            events(BatchEvent::Stage("within (per block, in parallel)".into()));
            recs.par_iter_mut().for_each(|r| {
                if let Some(rec) = r {
                    *rec = correct_within(rec, &model).0;
                }
            });
        }
        let rest: Vec<CorrectionStage> = opts
            .stages
            .iter()
            .copied()
            .filter(|s| *s != CorrectionStage::Within)
            .collect();
        if !rest.is_empty() {
            events(BatchEvent::Stage(
                rest.iter().map(|s| s.name()).collect::<Vec<_>>().join(", "),
            ));
            let mut grouped: Vec<Vec<Recording>> = subjects
                .iter()
                .map(|ids| ids.iter().filter_map(|&i| recs[i].take()).collect())
                .collect();
            match pipeline::run_stages(&mut grouped, &model, &rest, None) {
                Ok(r) => {
                    stage_report = serde_json::to_value(&r).unwrap_or_default();
                    for (ids, recs_s) in subjects.iter().zip(grouped) {
                        for (&i, r) in ids.iter().zip(recs_s) {
                            recs[i] = Some(r);
                        }
                    }
                }
                Err(e) => stage_error = Some(e.to_string()),
            }
        }
    }
    let stages_s = t1.elapsed().as_secs_f64();

    // Store the unfinished blocks, in parallel, each atomically; then its state file.
    let t2 = Instant::now();
    let info = CorrectionInfo {
        model_toml: model.to_toml(),
        params_toml: model.params.to_toml(),
        stages: stage_names.clone(),
    };
    let results = Mutex::new(Vec::new());
    let mut blocks: Vec<(usize, PathBuf, Result<Block, String>)> = loaded;
    blocks
        .par_iter_mut()
        .enumerate()
        .for_each(|(i, (s, path, block))| {
            let subject = study.subjects[*s].name.clone();
            let started = Instant::now();
            let result = if let Some(done) = &finished[i] {
                done.clone()
            } else {
                let outcome: Result<BlockResult, String> = (|| {
                    let block = block.as_mut().map_err(|e| e.clone())?;
                    if let Some(e) = &stage_error {
                        return Err(e.clone());
                    }
                    let corrected = recs[i].as_ref().ok_or("not corrected")?;
                    let output = match &opts.output {
                        Output::Dir(_) => {
                            let dir = outputs[i].parent().unwrap_or(Path::new("."));
                            std::fs::create_dir_all(dir)
                                .map_err(|e| format!("{}: {e}", dir.display()))?;
                            Output::Dir(dir.to_owned())
                        }
                        Output::InPlace => Output::InPlace,
                    };
                    let (written, _) =
                        pipeline::store_block(block, corrected, &output, &info, opts.backup)
                            .map_err(|e| e.to_string())?;
                    let result = BlockResult::done(
                        subject.clone(),
                        path.clone(),
                        written.clone(),
                        &model,
                        (&block.recording, corrected),
                        started,
                    );
                    let state = DoneState {
                        key: keys[i].clone(),
                        output: written,
                        result: result.clone(),
                    };
                    let state_file = &states[i];
                    if let Some(d) = state_file.parent() {
                        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
                    }
                    let json = serde_json::to_vec_pretty(&state).map_err(|e| e.to_string())?;
                    crate::io::atomic::write_atomic(state_file, false, |w| w.write_all(&json))
                        .map_err(|e| e.to_string())?;
                    Ok(result)
                })();
                match outcome {
                    Ok(r) => {
                        events(BatchEvent::Stored(path.clone()));
                        r
                    }
                    Err(e) => {
                        events(BatchEvent::Failed(path.clone(), e.clone()));
                        BlockResult::failed(subject, path.clone(), e, started)
                    }
                }
            };
            if let Ok(mut r) = results.lock() {
                r.push((i, result));
            }
        });
    let mut results = results.into_inner().unwrap_or_default();
    results.sort_by_key(|(i, _)| *i);
    Ok(BatchReport {
        study: study_path.to_owned(),
        model: model.name.clone(),
        stages: stage_names,
        blocks: results.into_iter().map(|(_, r)| r).collect(),
        corrected_subjects,
        stage_report,
        load_s,
        stages_s,
        store_s: t2.elapsed().as_secs_f64(),
        total_s: t0.elapsed().as_secs_f64(),
    })
}

/// Where a block's result goes: in place, or `DIR/SUBJECT/NAME`.
fn output_path(path: &Path, subject: &str, output: &Output, _study: &StudyPaths) -> PathBuf {
    match output {
        Output::InPlace => path.to_owned(),
        Output::Dir(d) => d.join(subject).join(path.file_name().unwrap_or_default()),
    }
}

/// A block's state file: `.mocapfix-batch/NAME.json` beside its output.
fn state_path(output: &Path, input: &Path) -> PathBuf {
    let dir = output.parent().unwrap_or(Path::new("."));
    let name = input.file_name().unwrap_or_default().to_string_lossy();
    dir.join(STATE_DIR).join(format!("{name}.json"))
}

/// A hash of a recording's content: rate, labels, positions and which samples are valid.
pub fn recording_hash(rec: &Recording) -> String {
    let mut h = blake3::Hasher::new();
    h.update(&rec.rate_hz().to_le_bytes());
    h.update(&(rec.frames() as u64).to_le_bytes());
    for l in rec.labels() {
        h.update(l.as_bytes());
        h.update(&[0]);
    }
    let mut buf = Vec::with_capacity(1 << 16);
    for p in rec.positions_mm() {
        for v in p {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        if buf.len() >= 1 << 16 {
            h.update(&buf);
            buf.clear();
        }
    }
    h.update(&buf);
    h.finalize().to_hex().to_string()
}

/// The readable summary: per subject and block, per body, complete frames before and after.
/// `chart`: the file name of the SVG chart beside it, to show at the top.
pub fn markdown(report: &BatchReport, chart: Option<&str>) -> String {
    let mut out = String::new();
    let mut w = |s: String| {
        out.push_str(&s);
        out.push('\n');
    };
    w(format!("# mocapfix batch: {}", report.study.display()));
    w(String::new());
    w(format!(
        "Model {}; stages {}. {} blocks: {} done, {} skipped (finished before), {} failed. Load {:.1} s, stages {:.1} s, store {:.1} s, total {:.1} s.",
        report.model,
        report.stages.join(", "),
        report.blocks.len(),
        report.blocks.iter().filter(|b| b.status == "done").count(),
        report
            .blocks
            .iter()
            .filter(|b| b.status == "skipped")
            .count(),
        report.failed().count(),
        report.load_s,
        report.stages_s,
        report.store_s,
        report.total_s
    ));
    let bodies: Vec<String> = report
        .blocks
        .iter()
        .find(|b| !b.complete.is_empty())
        .map(|b| b.complete.iter().map(|c| c.body.clone()).collect())
        .unwrap_or_default();
    if let Some(chart) = chart {
        w(String::new());
        w(format!(
            "![complete frames per subject and body, before and after]({chart})"
        ));
    }
    w(String::new());
    w("## Complete frames per body, before -> after (%)".into());
    w(String::new());
    w(format!(
        "| subject | block | status | {} |",
        bodies.join(" | ")
    ));
    w(format!("|---|---|---|{}", "---|".repeat(bodies.len())));
    for b in &report.blocks {
        let cells: Vec<String> = bodies
            .iter()
            .map(|name| {
                b.complete
                    .iter()
                    .find(|c| &c.body == name)
                    .map_or("".into(), |c| {
                        format!("{:.1} -> {:.1}", c.before * 100.0, c.after * 100.0)
                    })
            })
            .collect();
        w(format!(
            "| {} | {} | {} | {} |",
            b.subject,
            b.path.file_name().unwrap_or_default().to_string_lossy(),
            b.status,
            cells.join(" | ")
        ));
    }
    w(String::new());
    w("## Per subject, mean over its blocks (%)".into());
    w(String::new());
    w(format!("| subject | {} |", bodies.join(" | ")));
    w(format!("|---|{}", "---|".repeat(bodies.len())));
    for (s, means) in subject_means(report).1 {
        let cells: Vec<String> = means
            .iter()
            .map(|m| {
                m.map_or(String::new(), |(a, b)| {
                    format!("{:.1} -> {:.1}", a * 100.0, b * 100.0)
                })
            })
            .collect();
        w(format!("| {s} | {} |", cells.join(" | ")));
    }
    let failed: Vec<&BlockResult> = report.failed().collect();
    if !failed.is_empty() {
        w(String::new());
        w("## Failed".into());
        w(String::new());
        for b in failed {
            w(format!(
                "- {}: {}",
                b.path.display(),
                b.error.as_deref().unwrap_or("unknown")
            ));
        }
    }
    out
}

/// One phase of a study run split for a cluster (see docs/slurm.md): `map` (per block: load,
/// the within stage, the block's small summary of every rigid body), `reduce` (all summaries:
/// the subject summaries the across stage needs), `apply` (per block: load, within again,
/// between and across from the summaries, the non-rigid stages, store). The phases exchange
/// JSON files in a work folder; the results equal [`run_batch`]'s.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Map,
    Reduce,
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
    summary: crate::engine::between::BlockSummary,
}

/// What the reduce phase writes.
#[derive(Serialize, Deserialize)]
struct ReduceOutput {
    settings_hash: String,
    /// Per subject (study order): its blocks' summaries, in order.
    blocks: Vec<Vec<crate::engine::between::BlockSummary>>,
    subjects: Vec<crate::engine::between::SubjectSummary>,
}

/// The blocks of a study in order, with (subject index, block index in subject).
fn block_list(study: &StudyPaths) -> Vec<(usize, usize, PathBuf)> {
    study
        .subjects
        .iter()
        .enumerate()
        .flat_map(|(s, subj)| {
            subj.blocks
                .iter()
                .enumerate()
                .map(move |(b, p)| (s, b, p.clone()))
        })
        .collect()
}

/// Runs one phase over the blocks (`index`: only the block with this 0-based number in study
/// order, as a job array's task id; map and apply only). Returns the block results written
/// (apply), else an empty list.
pub fn run_phase(
    phase: Phase,
    study: &StudyPaths,
    opts: &BatchOptions,
    work: &Path,
    index: Option<usize>,
    events: &(dyn Fn(BatchEvent) + Sync),
) -> Result<Vec<BlockResult>, PipelineError> {
    if opts.stages.contains(&CorrectionStage::Learned) {
        return Err(PipelineError::Input(
            "the learned stage trains on a subject's blocks together and does not run in phases yet: leave it out (--stages within,between,across,outlier,posture,pca) and run it with `mocapfix batch` or `mocapfix correct`".into(),
        ));
    }
    let list = block_list(study);
    let model = match (&opts.model, list.first()) {
        (Some(m), _) => m.clone(),
        (None, Some((_, _, first))) => pipeline::load_block_with(first, &opts.load, None)?.1,
        (None, None) => return Err(PipelineError::Input("no blocks".into())),
    };
    let chosen: Vec<usize> = match index {
        Some(i) if i >= list.len() => {
            return Err(PipelineError::Input(format!(
                "block {i} does not exist: the study has {} blocks (0 to {})",
                list.len(),
                list.len().saturating_sub(1)
            )));
        }
        Some(i) => vec![i],
        None => (0..list.len()).collect(),
    };
    let map_file = |i: usize| work.join("map").join(format!("{i:05}.json"));
    let settings = blake3::hash(
        format!(
            "{}\n{}\n{}\n{:?}",
            env!("CARGO_PKG_VERSION"),
            model.to_toml(),
            model.params.to_toml(),
            opts.stages
        )
        .as_bytes(),
    )
    .to_hex()
    .to_string();
    let within = |rec: Recording| -> Recording {
        if opts.stages.contains(&CorrectionStage::Within) {
            correct_within(&rec, &model).0
        } else {
            rec
        }
    };
    let write_json = |path: &Path, value: &dyn erased_json::Json| -> Result<(), PipelineError> {
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d).map_err(|e| IoError::os(d, e))?;
        }
        let bytes = value
            .to_json()
            .map_err(|e| PipelineError::Input(e.to_string()))?;
        crate::io::atomic::write_atomic(path, false, |w| w.write_all(&bytes))?;
        Ok(())
    };
    match phase {
        Phase::Report => (0..list.len())
            .map(|i| {
                let f = work.join("apply").join(format!("{i:05}.json"));
                let text = std::fs::read_to_string(&f).map_err(|e| {
                    PipelineError::Input(format!(
                        "{}: {e}: the apply phase has not finished block {i} ({})",
                        f.display(),
                        list[i].2.display()
                    ))
                })?;
                serde_json::from_str(&text)
                    .map_err(|e| PipelineError::Input(format!("{}: {e}", f.display())))
            })
            .collect(),
        Phase::Map => {
            chosen
                .par_iter()
                .map(|&i| {
                    let (s, _, path) = &list[i];
                    let block = pipeline::load_block(path, &opts.load, &model)?;
                    events(BatchEvent::Loaded(path.clone()));
                    let raw_hash = recording_hash(&block.recording);
                    let rec = within(block.recording);
                    let out = MapOutput {
                        subject: study.subjects[*s].name.clone(),
                        path: path.clone(),
                        raw_hash,
                        summary: crate::engine::between::summarize_block(&rec, &model),
                    };
                    write_json(&map_file(i), &out)?;
                    events(BatchEvent::Stored(map_file(i)));
                    Ok(())
                })
                .collect::<Result<Vec<()>, PipelineError>>()?;
            Ok(Vec::new())
        }
        Phase::Reduce => {
            let mut blocks: Vec<Vec<crate::engine::between::BlockSummary>> =
                vec![Vec::new(); study.subjects.len()];
            for (i, (s, _, path)) in list.iter().enumerate() {
                let f = map_file(i);
                let text = std::fs::read_to_string(&f).map_err(|e| {
                    PipelineError::Input(format!(
                        "{}: {e}: the map phase has not finished block {i} ({})",
                        f.display(),
                        path.display()
                    ))
                })?;
                let m: MapOutput = serde_json::from_str(&text)
                    .map_err(|e| PipelineError::Input(format!("{}: {e}", f.display())))?;
                if &m.path != path {
                    return Err(PipelineError::Input(format!(
                        "{}: made for {}, but block {i} is {}: run the map phase again",
                        f.display(),
                        m.path.display(),
                        path.display()
                    )));
                }
                blocks[*s].push(m.summary);
            }
            let subjects = blocks
                .iter()
                .map(|b| crate::engine::between::summarize_subject(b))
                .collect();
            write_json(
                &work.join("reduce.json"),
                &ReduceOutput {
                    settings_hash: settings.clone(),
                    blocks,
                    subjects,
                },
            )?;
            Ok(Vec::new())
        }
        Phase::Apply => {
            let f = work.join("reduce.json");
            let text = std::fs::read_to_string(&f).map_err(|e| {
                PipelineError::Input(format!("{}: {e}: run the reduce phase first", f.display()))
            })?;
            let reduced: ReduceOutput = serde_json::from_str(&text)
                .map_err(|e| PipelineError::Input(format!("{}: {e}", f.display())))?;
            if reduced.settings_hash != settings {
                return Err(PipelineError::Input(format!(
                    "{}: made with another model, parameters or stages: run map and reduce again",
                    f.display()
                )));
            }
            let info = CorrectionInfo {
                model_toml: model.to_toml(),
                params_toml: model.params.to_toml(),
                stages: opts.stages.iter().map(|s| s.name().to_owned()).collect(),
            };
            let nr = crate::engine::nonrigid::NonRigidStages {
                outlier: opts.stages.contains(&CorrectionStage::Outlier),
                posture: opts.stages.contains(&CorrectionStage::Posture),
                pca: opts.stages.contains(&CorrectionStage::Pca),
            };
            let results: Vec<BlockResult> = chosen
                .par_iter()
                .map(|&i| {
                    let started = Instant::now();
                    let (s, b, path) = &list[i];
                    let subject = study.subjects[*s].name.clone();
                    let r: Result<BlockResult, PipelineError> = (|| {
                        let mut block = pipeline::load_block(path, &opts.load, &model)?;
                        let mut rec = within(block.recording.clone());
                        if opts.stages.contains(&CorrectionStage::Between) {
                            rec = crate::engine::between::correct_between_from(
                                &rec,
                                *b,
                                &reduced.blocks[*s],
                                &model,
                            )
                            .0;
                        }
                        if opts.stages.contains(&CorrectionStage::Across) {
                            rec = crate::engine::between::correct_across_from(
                                &rec,
                                *s,
                                *b,
                                &reduced.blocks[*s][*b],
                                &reduced.subjects,
                                &model,
                            )
                            .0;
                        }
                        if nr != crate::engine::nonrigid::NonRigidStages::default() {
                            rec = crate::engine::nonrigid::correct_nonrigid(&rec, &model, nr).0;
                        }
                        let output = match &opts.output {
                            Output::Dir(d) => {
                                let d = d.join(&subject);
                                std::fs::create_dir_all(&d).map_err(|e| IoError::os(&d, e))?;
                                Output::Dir(d)
                            }
                            Output::InPlace => Output::InPlace,
                        };
                        let (written, _) =
                            pipeline::store_block(&mut block, &rec, &output, &info, opts.backup)?;
                        events(BatchEvent::Stored(written.clone()));
                        Ok(BlockResult::done(
                            subject.clone(),
                            path.clone(),
                            written,
                            &model,
                            (&block.recording, &rec),
                            started,
                        ))
                    })();
                    let result = r.unwrap_or_else(|e| {
                        events(BatchEvent::Failed(path.clone(), e.to_string()));
                        BlockResult::failed(subject, path.clone(), e.to_string(), started)
                    });
                    let piece = work.join("apply").join(format!("{i:05}.json"));
                    let _ = write_json(&piece, &result);
                    result
                })
                .collect();
            Ok(results)
        }
    }
}

/// Serialising the phases' different outputs through one helper.
mod erased_json {
    pub trait Json: Sync {
        fn to_json(&self) -> serde_json::Result<Vec<u8>>;
    }
    impl<T: serde::Serialize + Sync> Json for T {
        fn to_json(&self) -> serde_json::Result<Vec<u8>> {
            serde_json::to_vec_pretty(self)
        }
    }
}

/// A subject's name and, per rigid body, its mean complete-frame share (before, after);
/// None where none of its blocks has one (they all failed).
pub type SubjectMeans = (String, Vec<Option<(f64, f64)>>);

/// Per subject and rigid body, the mean complete-frame share over its blocks, before and
/// after (0..1), with the body names: what the report's tables and chart show.
pub fn subject_means(report: &BatchReport) -> (Vec<String>, Vec<SubjectMeans>) {
    let bodies: Vec<String> = report
        .blocks
        .iter()
        .find(|b| !b.complete.is_empty())
        .map(|b| b.complete.iter().map(|c| c.body.clone()).collect())
        .unwrap_or_default();
    let mut subjects: Vec<String> = Vec::new();
    for b in &report.blocks {
        if !subjects.contains(&b.subject) {
            subjects.push(b.subject.clone());
        }
    }
    let rows = subjects
        .into_iter()
        .map(|s| {
            let means = bodies
                .iter()
                .map(|name| {
                    let v: Vec<(f64, f64)> = report
                        .blocks
                        .iter()
                        .filter(|b| b.subject == s)
                        .flat_map(|b| b.complete.iter().filter(|c| &c.body == name))
                        .map(|c| (c.before, c.after))
                        .collect();
                    let n = v.len() as f64;
                    (!v.is_empty()).then(|| {
                        (
                            v.iter().map(|x| x.0).sum::<f64>() / n,
                            v.iter().map(|x| x.1).sum::<f64>() / n,
                        )
                    })
                })
                .collect();
            (s, means)
        })
        .collect();
    (bodies, rows)
}

/// A bar chart (SVG) of each subject's complete frames per body, before (pale) and after
/// (full colour): the picture a reader of the report looks at first. Hand-written SVG: a
/// few rectangles and labels need no plotting library.
pub fn svg_chart(report: &BatchReport) -> String {
    let (bodies, rows) = subject_means(report);
    let colours = crate::render::scene::BODY_COLOURS;
    let (bar, gap, top, left, plot_h) = (9.0, 18.0, 40.0, 50.0, 200.0);
    let group_w = bodies.len() as f64 * 2.0 * bar + gap;
    let width = (left + rows.len().max(1) as f64 * group_w + 20.0).max(660.0);
    let height = top + plot_h + 60.0;
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{width:.0}\" height=\"{height:.0}\" font-family=\"sans-serif\" font-size=\"11\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{left}\" y=\"18\" font-size=\"13\">Complete frames per body and subject (mean over blocks): pale before, full after</text>\n"
    );
    for pct in [0, 25, 50, 75, 100] {
        let y = top + plot_h * (1.0 - pct as f64 / 100.0);
        s += &format!(
            "<line x1=\"{left}\" x2=\"{:.0}\" y1=\"{y:.1}\" y2=\"{y:.1}\" stroke=\"#ddd\"/><text x=\"{:.0}\" y=\"{:.1}\" text-anchor=\"end\">{pct} %</text>\n",
            width - 10.0,
            left - 6.0,
            y + 4.0
        );
    }
    for (g, (subject, means)) in rows.iter().enumerate() {
        let x0 = left + g as f64 * group_w + gap / 2.0;
        for (j, (before, after)) in means.iter().map(|m| m.unwrap_or((0.0, 0.0))).enumerate() {
            let [r, gg, b] = colours[j % colours.len()];
            for (k, (v, opacity)) in [(before, 0.35), (after, 1.0)].into_iter().enumerate() {
                let h = plot_h * v.clamp(0.0, 1.0);
                s += &format!(
                    "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{bar}\" height=\"{h:.1}\" fill=\"rgb({r},{gg},{b})\" fill-opacity=\"{opacity}\"><title>{subject} {}: {} {:.1} %</title></rect>\n",
                    x0 + (2 * j + k) as f64 * bar,
                    top + plot_h - h,
                    bodies[j],
                    if k == 0 { "before" } else { "after" },
                    v * 100.0
                );
            }
        }
        s += &format!(
            "<text x=\"{:.1}\" y=\"{:.0}\" text-anchor=\"middle\">{subject}</text>\n",
            x0 + bodies.len() as f64 * bar,
            top + plot_h + 16.0
        );
    }
    for (j, name) in bodies.iter().enumerate() {
        let [r, g, b] = colours[j % colours.len()];
        let x = left + j as f64 * 90.0;
        let y = top + plot_h + 36.0;
        s += &format!(
            "<rect x=\"{x:.0}\" y=\"{:.0}\" width=\"10\" height=\"10\" fill=\"rgb({r},{g},{b})\"/><text x=\"{:.0}\" y=\"{y:.0}\">{name}</text>\n",
            y - 9.0,
            x + 14.0
        );
    }
    s += "</svg>\n";
    s
}
