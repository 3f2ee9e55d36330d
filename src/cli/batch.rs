//! `mocapfix batch STUDY`: a whole study, with progress bars, a JSON, Markdown and SVG
//! report, and the phases of a cluster run.

use super::LoadArgs;
use anyhow::{Context, Result, bail};
use mocapfix::engine::stage::Stage;
use mocapfix::io;
use mocapfix::workflow::batch::{BatchEvent, BatchOptions, Phase, run_batch, run_phase};
use mocapfix::workflow::report::{BlockStatus, StudyReport, failures, markdown, svg_chart};
use mocapfix::workflow::{Output, study};
use std::path::PathBuf;
use std::time::Instant;

pub(super) struct Args {
    pub study: PathBuf,
    pub load: LoadArgs,
    pub plan: Vec<&'static Stage>,
    pub jobs: usize,
    pub output: Output,
    pub report: Option<PathBuf>,
    pub backup: bool,
    pub force: bool,
    pub phase: Option<(Phase, PathBuf, Option<usize>)>,
    /// Print the blocks and stop.
    pub list: bool,
    pub overrides: mocapfix::model::ParamOverrides,
}

pub(super) fn run(args: &Args) -> Result<()> {
    let study_path = &args.study;
    let study = study::discover(study_path)?;
    if args.list {
        // One line per block on stdout, for scripts (docs/slurm/submit_study.sh counts them).
        for (i, (s, _, path)) in study.blocks().into_iter().enumerate() {
            let subject = &study.subjects[s].name;
            println!(
                "{i}\t{subject}\t{}\t{}",
                path.display(),
                args.output.target(path, subject, true).display()
            );
        }
        return Ok(());
    }
    let opts = BatchOptions {
        model: args.load.model()?,
        load: args.load.options()?,
        plan: args.plan.clone(),
        jobs: args.jobs,
        output: args.output.clone(),
        backup: args.backup,
        force: args.force,
        overrides: args.overrides.clone(),
        cancel: Some(super::interrupt_flag()),
    };
    eprintln!(
        "{}: {} subjects, {} blocks",
        study_path.display(),
        study.subjects.len(),
        study.block_count()
    );
    let bars = indicatif::MultiProgress::new();
    let style = indicatif::ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} {msg}")
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    let loading =
        bars.add(indicatif::ProgressBar::new(study.block_count() as u64).with_style(style.clone()));
    loading.set_prefix("load");
    let storing = bars.add(indicatif::ProgressBar::new(0).with_style(style));
    storing.set_prefix("store");
    let file_name = |p: &std::path::Path| {
        p.file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned()
    };
    let events = |e: BatchEvent| match e {
        BatchEvent::Loaded(p) => {
            loading.inc(1);
            loading.set_message(file_name(&p));
        }
        BatchEvent::Planned { blocks, skipped } => {
            loading.finish();
            storing.set_length(blocks as u64);
            if skipped > 0 {
                bars.suspend(|| eprintln!("{skipped} blocks finished before: skipped"));
            }
        }
        BatchEvent::Stage(s) => storing.set_message(format!("running {s}")),
        BatchEvent::Stored(p) => {
            storing.inc(1);
            storing.set_message(file_name(&p));
        }
        BatchEvent::Failed(p, e) => {
            bars.suspend(|| eprintln!("failed: {}: {e}", p.display()));
        }
    };
    let t0 = Instant::now();
    let report = match &args.phase {
        None => run_batch(study_path, &study, &opts, &events)?,
        Some((p, work, index)) => {
            if *p == Phase::Apply && args.overrides.expected_enabled != Some(false) {
                eprintln!(
                    "note: the cluster's phases do not estimate the fills' expected error (it reruns the whole plan on each block's own occlusions, which the phases do not split yet): run batch without --phase for it, or pass --no-expected-error to say so"
                );
            }
            let blocks = run_phase(*p, &study, &opts, work, *index, &events)?;
            storing.finish_and_clear();
            loading.finish_and_clear();
            match (p, index) {
                (Phase::Map, _) | (Phase::Reduce, _) | (Phase::Apply, Some(_)) => {
                    println!(
                        "phase {p:?} done in {:.1} s; files in {}",
                        t0.elapsed().as_secs_f64(),
                        work.display()
                    );
                    if let Some(failures) = failures(&blocks) {
                        bail!("{failures}");
                    }
                    return Ok(());
                }
                (Phase::Apply, None) | (Phase::Report, _) => StudyReport {
                    study: study_path.to_owned(),
                    model: opts
                        .model
                        .as_ref()
                        .map_or("(the files' default)".into(), |m| m.name.clone()),
                    stages: opts.plan.iter().map(|s| s.name.to_owned()).collect(),
                    blocks,
                    corrected_subjects: study.subjects.iter().map(|s| s.name.clone()).collect(),
                    stage_report: serde_json::Value::Null,
                    stage_s: Vec::new(),
                    load_s: 0.0,
                    stages_s: 0.0,
                    store_s: 0.0,
                    total_s: t0.elapsed().as_secs_f64(),
                    peak_rss_mb: None,
                },
            }
        }
    };
    storing.finish_and_clear();
    loading.finish_and_clear();
    let report_path = args.report.clone().unwrap_or_else(|| match &args.output {
        Output::Dir(d) => d.join("batch-report.json"),
        Output::InPlace if study_path.is_dir() => study_path.join("batch-report.json"),
        Output::InPlace => study_path.with_file_name("batch-report.json"),
    });
    if let Some(d) = report_path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("{}: cannot create", d.display()))?;
    }
    super::write_json(&report_path, &report)?;
    let svg_path = report_path.with_extension("svg");
    let svg = svg_chart(&report);
    io::atomic::write_atomic(&svg_path, false, |w| w.write_all(svg.as_bytes()))?;
    let chart = svg_path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned());
    let md = markdown(&report, chart.as_deref());
    let md_path = report_path.with_extension("md");
    io::atomic::write_atomic(&md_path, false, |w| w.write_all(md.as_bytes()))?;
    println!(
        "{} blocks: {} done, {} skipped, {} failed in {:.1} s (load {:.1} s, stages {:.1} s, store {:.1} s)\n{}report: {} and {}",
        report.blocks.len(),
        report.count(BlockStatus::Done),
        report.count(BlockStatus::Skipped),
        report.count(BlockStatus::Failed),
        report.total_s,
        report.load_s,
        report.stages_s,
        report.store_s,
        mocapfix::workflow::report::memory_line(&report),
        report_path.display(),
        md_path.display()
    );
    if let Some(failures) = report.failures() {
        bail!("{failures}");
    }
    Ok(())
}
