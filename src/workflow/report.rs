//! The report of a correction or a batch run over a study: per block its status, output and
//! complete-body shares before and after, every stage's report (JSON), and the timings. One
//! type, rendered as the terminal's text, Markdown, an SVG chart and JSON (the app renders
//! the stages' reports as tables from the same [`RunReport`]).

use crate::engine::run::RunReport;
use crate::engine::stage::{BlockAt, Section};
use crate::model::stats::complete_share;
use crate::model::{MarkerModel, Recording};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// What happened to one block.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BlockStatus {
    /// Corrected and stored in this run.
    Done,
    /// Finished by an earlier run with the same data and settings.
    Skipped,
    Failed,
}

impl BlockStatus {
    pub fn name(self) -> &'static str {
        match self {
            BlockStatus::Done => "done",
            BlockStatus::Skipped => "skipped",
            BlockStatus::Failed => "failed",
        }
    }
}

impl std::fmt::Display for BlockStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One block of the report.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct BlockResult {
    pub subject: String,
    pub path: PathBuf,
    pub output: Option<PathBuf>,
    pub status: BlockStatus,
    pub error: Option<String>,
    /// Per rigid body: share of frames with every marker present, before and after (0..1).
    pub complete: Vec<BodyComplete>,
    pub frames: usize,
    pub seconds: f64,
    /// What the reader said of the input (a file cut short: the frames it holds were read).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct BodyComplete {
    pub body: String,
    pub before: f64,
    pub after: f64,
}

impl BlockResult {
    /// A block stored at `output`: its bodies' complete shares before and after.
    pub fn done(
        subject: String,
        path: PathBuf,
        output: PathBuf,
        model: &MarkerModel,
        (before, after): (&Recording, &Recording),
        seconds: f64,
    ) -> BlockResult {
        let mut result = BlockResult::before(subject, path, model, before);
        result.after(model, after, output, seconds);
        result
    }

    /// [`BlockResult::done`] in two steps, so that the block's recording as read can go
    /// before it is corrected: this one reads it (the "after" shares are its own until
    /// [`BlockResult::after`]).
    pub fn before(
        subject: String,
        path: PathBuf,
        model: &MarkerModel,
        before: &Recording,
    ) -> BlockResult {
        BlockResult {
            subject,
            path,
            output: None,
            status: BlockStatus::Done,
            error: None,
            complete: model
                .rigid_bodies
                .iter()
                .map(|b| {
                    let share = complete_share(before, &b.markers);
                    BodyComplete {
                        body: b.name.clone(),
                        before: share,
                        after: share,
                    }
                })
                .collect(),
            frames: before.frames(),
            seconds: 0.0,
            warnings: before.source.warnings.clone(),
        }
    }

    /// The corrected recording's shares, where it was stored and how long it took.
    pub fn after(&mut self, model: &MarkerModel, after: &Recording, output: PathBuf, seconds: f64) {
        for (c, b) in self.complete.iter_mut().zip(&model.rigid_bodies) {
            c.after = complete_share(after, &b.markers);
        }
        self.frames = after.frames();
        self.output = Some(output);
        self.seconds = seconds;
    }

    pub fn failed(subject: String, path: PathBuf, error: String, seconds: f64) -> BlockResult {
        BlockResult {
            subject,
            path,
            output: None,
            status: BlockStatus::Failed,
            error: Some(error),
            complete: Vec::new(),
            frames: 0,
            seconds,
            warnings: Vec::new(),
        }
    }
}

/// A stage's wall time in a run, and the process's peak resident memory while it ran.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct StageTime {
    pub stage: String,
    pub seconds: f64,
    /// MB (10^6 bytes); None where the platform does not tell (and in reports written before
    /// it was measured).
    #[serde(default)]
    pub peak_rss_mb: Option<f64>,
}

/// The report of a correction or batch run (written as JSON by `batch`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct StudyReport {
    /// The study: its folder or manifest (`batch`), or the first input (`correct`).
    pub study: PathBuf,
    pub model: String,
    pub stages: Vec<String>,
    pub blocks: Vec<BlockResult>,
    /// The subjects corrected in this run (finished ones are not), in the order of the
    /// stage report's per-subject lists.
    pub corrected_subjects: Vec<String>,
    /// What the stages did, under each stage's report key (see `engine::run::RunReport`):
    /// the within reports per block, the dead markers filled between blocks and across
    /// subjects, the non-rigid and learned reports.
    pub stage_report: serde_json::Value,
    /// Each stage's wall time, in run order.
    #[serde(default)]
    pub stage_s: Vec<StageTime>,
    pub load_s: f64,
    pub stages_s: f64,
    pub store_s: f64,
    pub total_s: f64,
    /// The process's peak resident memory over the run (load, stages, store), MB; None where
    /// the platform does not tell.
    #[serde(default)]
    pub peak_rss_mb: Option<f64>,
}

impl StudyReport {
    pub fn failed(&self) -> impl Iterator<Item = &BlockResult> {
        self.blocks
            .iter()
            .filter(|b| b.status == BlockStatus::Failed)
    }

    pub fn count(&self, status: BlockStatus) -> usize {
        self.blocks.iter().filter(|b| b.status == status).count()
    }

    /// The stage timings of a run.
    /// Each stage's wall time, then the expected-error pass's (its reruns of the plan).
    pub fn stage_times(run: &RunReport) -> Vec<StageTime> {
        run.timing
            .iter()
            .map(|c| StageTime {
                stage: c.stage.name.into(),
                seconds: c.seconds,
                peak_rss_mb: c.peak_rss_bytes.map(crate::sys::mb),
            })
            .chain(run.expected.iter().map(|e| StageTime {
                stage: "expected_error".into(),
                seconds: e.seconds,
                peak_rss_mb: e.peak_rss_bytes.map(crate::sys::mb),
            }))
            .collect()
    }

    /// The peak of a run's stages (and its expected-error pass), bytes.
    pub fn stages_peak_rss_bytes(run: &RunReport) -> Option<u64> {
        run.timing
            .iter()
            .map(|c| c.peak_rss_bytes)
            .chain(run.expected.iter().map(|e| e.peak_rss_bytes))
            .flatten()
            .max()
    }

    /// The failed blocks as one error text (None when none failed).
    pub fn failures(&self) -> Option<String> {
        failures(&self.blocks)
    }

    /// The rigid bodies the blocks report on, in model order.
    pub fn body_names(&self) -> Vec<String> {
        self.blocks
            .iter()
            .find(|b| !b.complete.is_empty())
            .map(|b| b.complete.iter().map(|c| c.body.clone()).collect())
            .unwrap_or_default()
    }
}

/// The failed ones of `blocks` as one error text (None when none failed).
pub fn failures(blocks: &[BlockResult]) -> Option<String> {
    let failed: Vec<String> = blocks
        .iter()
        .filter(|b| b.status == BlockStatus::Failed)
        .map(|b| {
            format!(
                "{}: {}",
                b.path.display(),
                b.error.as_deref().unwrap_or("?")
            )
        })
        .collect();
    (!failed.is_empty())
        .then(|| format!("{} blocks failed:\n  {}", failed.len(), failed.join("\n  ")))
}

/// A stage report's sections as text, indented.
pub fn sections_text(sections: &[(&str, Vec<Section>)], indent: &str) -> String {
    let mut out = String::new();
    for (_, secs) in sections {
        for s in secs {
            match s {
                Section::Table(t) => out += &t.to_text(indent),
                Section::Line(l) => {
                    out += indent;
                    out += l;
                    out.push('\n');
                }
            }
        }
    }
    out
}

/// The terminal's report of `mocapfix correct`: the model and stages, then per block its
/// input and output and what each stage did to it, then the times.
pub fn text(report: &StudyReport, run: &RunReport, at: &[BlockAt]) -> String {
    let mut out = format!(
        "model {}; stages {}\n",
        report.model,
        report.stages.join(", ")
    );
    for (b, at) in report.blocks.iter().zip(at) {
        out += &format!(
            "\n{} -> {}\n",
            b.path.display(),
            b.output
                .as_ref()
                .map_or("(not stored)".into(), |p| p.display().to_string())
        );
        for w in &b.warnings {
            out += &format!("  warning: {w}\n");
        }
        out += &sections_text(&run.sections(*at), "  ");
    }
    let per_stage: Vec<String> = report
        .stage_s
        .iter()
        .map(|t| format!("{} {:.2} s", t.stage, t.seconds))
        .collect();
    out += &format!(
        "\ntime: load {:.2} s, stages {:.2} s ({}), store {:.2} s\n",
        report.load_s,
        report.stages_s,
        per_stage.join(", "),
        report.store_s
    );
    out += &memory_line(report);
    out
}

/// The terminal line of a run's peak resident memory, overall and per stage (empty where the
/// platform does not tell).
pub fn memory_line(report: &StudyReport) -> String {
    let Some(total) = report.peak_rss_mb else {
        return String::new();
    };
    let per_stage: Vec<String> = report
        .stage_s
        .iter()
        .filter_map(|t| Some(format!("{} {}", t.stage, gb(t.peak_rss_mb?))))
        .collect();
    if per_stage.is_empty() {
        return format!("peak memory: {}\n", gb(total));
    }
    format!("peak memory: {} ({})\n", gb(total), per_stage.join(", "))
}

/// MB as the memory line writes them: GB with two decimals.
fn gb(mb: f64) -> String {
    format!("{:.2} GB", mb / 1000.0)
}

/// The JSON report of `mocapfix correct`: `inputs` (per subject, its blocks), `outputs`,
/// `model`, `timing_s` and every stage's report under its key.
pub fn correct_json(report: &StudyReport, inputs: &[Vec<String>]) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    m.insert("inputs".into(), serde_json::json!(inputs));
    m.insert(
        "outputs".into(),
        serde_json::json!(
            report
                .blocks
                .iter()
                .filter_map(|b| b.output.as_ref().map(|p| p.display().to_string()))
                .collect::<Vec<_>>()
        ),
    );
    m.insert("model".into(), serde_json::json!(report.model));
    // What the readers said of the inputs (a file cut short), by input.
    let warnings: serde_json::Map<String, serde_json::Value> = report
        .blocks
        .iter()
        .filter(|b| !b.warnings.is_empty())
        .map(|b| (b.path.display().to_string(), serde_json::json!(b.warnings)))
        .collect();
    if !warnings.is_empty() {
        m.insert("warnings".into(), serde_json::Value::Object(warnings));
    }
    let mut timing = serde_json::json!({
        "load": report.load_s, "stages": report.stages_s, "store": report.store_s
    });
    let mut peak = serde_json::json!({ "total": report.peak_rss_mb });
    for t in &report.stage_s {
        timing[&t.stage] = serde_json::json!(t.seconds);
        peak[&t.stage] = serde_json::json!(t.peak_rss_mb);
    }
    m.insert("timing_s".into(), timing);
    m.insert("peak_rss_mb".into(), peak);
    if let serde_json::Value::Object(stages) = &report.stage_report {
        for (k, v) in stages {
            m.insert(k.clone(), v.clone());
        }
    }
    serde_json::Value::Object(m)
}

/// The readable summary: per subject and block, per body, complete frames before and after.
/// `chart`: the file name of the SVG chart beside it, to show at the top.
pub fn markdown(report: &StudyReport, chart: Option<&str>) -> String {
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
        report.count(BlockStatus::Done),
        report.count(BlockStatus::Skipped),
        report.failed().count(),
        report.load_s,
        report.stages_s,
        report.store_s,
        report.total_s
    ));
    if let Some(mb) = report.peak_rss_mb {
        w(format!("Peak resident memory {}.", gb(mb)));
    }
    let bodies = report.body_names();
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

/// A subject's name and, per rigid body, its mean complete-frame share (before, after);
/// None where none of its blocks has one (they all failed).
pub type SubjectMeans = (String, Vec<Option<(f64, f64)>>);

/// Per subject and rigid body, the mean complete-frame share over its blocks, before and
/// after (0..1), with the body names: what the report's tables and chart show.
pub fn subject_means(report: &StudyReport) -> (Vec<String>, Vec<SubjectMeans>) {
    let bodies = report.body_names();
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
pub fn svg_chart(report: &StudyReport) -> String {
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
