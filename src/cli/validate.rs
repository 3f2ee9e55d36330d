//! `mocapfix validate FILES`: each method's error with measured samples hidden, as tables
//! and JSON rows.

use super::{LoadArgs, outln, print_stdout, write_json};
use anyhow::{Context, Result, bail};
use mocapfix::engine::validate::{Method, Row, Scenario, ValidateOptions};
use mocapfix::workflow::validate::{FileValidation, real_masks, rows_json, validate_files};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(required = true)]
    files: Vec<PathBuf>,
    #[command(flatten)]
    load: LoadArgs,
    /// Gap lengths in seconds, comma-separated
    #[arg(long, default_value = "0.05,0.1,0.5,1,3")]
    gaps: String,
    /// Gaps per marker (or per body, for whole-body methods) and gap length
    #[arg(long, default_value_t = 20)]
    trials: usize,
    /// Random seed for the gap positions
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Methods, comma-separated: rigid, spline, pchip (one marker hidden); pose, body-spline, body-pchip (a whole body hidden); posture, pca (a non-rigid marker hidden); learned-same, learned-mirror, learned-mirror-cal (a mirror map's target hidden in the whole recording); learned-donors (learned from the other files); or all
    #[arg(long, default_value = "all")]
    methods: String,
    /// Also hide gaps as long as the real occlusions of this recording (every interior run of missing samples of every marker; repeatable)
    #[arg(long)]
    mask_from: Vec<PathBuf>,
    /// Write every row (per method, marker and gap) as JSON here
    #[arg(long)]
    json: Option<PathBuf>,
    /// gaps: each method on gaps hidden in measured samples; pipeline: the whole correction (the stages of --stages) on the file hidden with the occlusions of --mask-from and given --jumps LED jumps, scored against the file
    #[arg(long, default_value = "gaps", value_parser = ["gaps", "pipeline"])]
    scenario: String,
    /// The pipeline scenario: LED jumps added (each one marker displaced 20-400 mm for 1-30 frames)
    #[arg(long, default_value_t = 100)]
    jumps: usize,
    /// The pipeline scenario: lay the mask from this frame of it (0: the mask's frames fall on the same frames of the file; default: a start drawn from --seed)
    #[arg(long)]
    mask_start: Option<usize>,
    /// The pipeline scenario: the stages run, as for correct
    #[arg(long, default_value = "all")]
    stages: String,
    /// The pipeline scenario: the expected error of the fills, as for correct
    #[command(flatten)]
    expected: super::ExpectedArgs,
}

fn mm(v: Option<f64>) -> String {
    v.map_or("-".to_owned(), |v| format!("{v:.2}"))
}

/// One row of the tables: what was hidden, the method, the gap, and the numbers.
fn line(out: &mut String, hidden: &str, method: Method, gap: &str, r: &Row) {
    outln!(
        out,
        "  {:<8} {:<18} {:>11} {:>9} {:>9} {:>9} {:>9} {:>9}",
        hidden,
        method.name(),
        gap,
        r.n,
        r.unfilled,
        mm(r.median_mm),
        mm(r.p90_mm),
        mm(r.rmse_mm)
    );
}

/// A file's tables: the `all` rows of every scenario, the learned rows, and the learned
/// targets' own rows from the gap scenarios (same posture and PCA need the marker's other
/// frames, so they can only fill gaps, not a marker hidden in the whole recording).
fn table(v: &FileValidation, trials: usize, seed: u64) -> String {
    let mut out = String::new();
    outln!(
        out,
        "{} ({} frames at {} Hz, model {}, {} trials per marker and gap, seed {}; {:.1} s)",
        v.file.display(),
        v.frames,
        v.rate_hz,
        v.model,
        trials,
        seed,
        v.seconds
    );
    outln!(
        out,
        "  {:<8} {:<18} {:>11} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "hidden",
        "method",
        "gap s",
        "samples",
        "unfilled",
        "median mm",
        "p90 mm",
        "rmse mm"
    );
    let rows = &v.validation.rows;
    let mut all: Vec<&Row> = rows
        .iter()
        .filter(|r| r.marker == "all" || r.scenario == Scenario::Learned)
        .collect();
    all.sort_by_key(|a| (a.scenario, a.gap_s.to_bits()));
    for r in all {
        let gap = match (&r.mask, r.scenario) {
            (_, Scenario::Learned) => r.marker.clone(),
            (Some(_), _) => format!("~{:.2} real", r.gap_s),
            (None, _) => r.gap_s.to_string(),
        };
        let hidden = match r.scenario {
            Scenario::Marker => "marker",
            Scenario::Body => "body",
            Scenario::NonRigid => "nonrigid",
            Scenario::Learned => "learned",
        };
        line(&mut out, hidden, r.method, &gap, r);
    }
    let targets: Vec<&str> = rows
        .iter()
        .filter(|r| r.scenario == Scenario::Learned)
        .map(|r| r.marker.as_str())
        .collect();
    let same: Vec<&Row> = rows
        .iter()
        .filter(|r| {
            r.scenario == Scenario::NonRigid
                && r.mask.is_none()
                && targets.contains(&r.marker.as_str())
        })
        .collect();
    if !same.is_empty() {
        outln!(
            out,
            "  the same markers in gaps of an otherwise measured recording, for comparison:"
        );
        for r in same {
            line(
                &mut out,
                "gap",
                r.method,
                &format!("{} {}s", r.marker, r.gap_s),
                r,
            );
        }
    }
    for why in &v.validation.skipped {
        outln!(out, "  not measured: {why}");
    }
    out
}

/// The pipeline scenario's table: one line per file and mask.
fn pipeline(args: &Args) -> Result<()> {
    use mocapfix::engine::validate::pipeline::{ErrorSummary, PipelineOptions};
    let plan = super::plan(&args.stages)?;
    let opts = PipelineOptions {
        jumps: args.jumps,
        seed: args.seed,
        mask_start: args.mask_start,
        ..Default::default()
    };
    let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
    let err = |e: &ErrorSummary| format!("{} / {}", mm(e.median_mm), mm(e.p90_mm));
    let mut header = String::new();
    outln!(
        header,
        "pipeline: stages {}; {} jumps of {}-{} mm; seed {}",
        plan.iter().map(|s| s.name).collect::<Vec<_>>().join(","),
        opts.jumps,
        opts.jump_mm.0,
        opts.jump_mm.1,
        opts.seed
    );
    print_stdout(&header)?;
    let mut printed = Ok(());
    let results = mocapfix::workflow::validate::pipeline_files(
        &args.files,
        &args.mask_from,
        &args.load.options()?,
        args.load.model()?.as_ref(),
        &plan,
        &opts,
        &args.expected.overrides()?,
        &mut |file, s| {
            let mut out = String::new();
            outln!(
                out,
                "{} with the occlusions of {} ({} frames):",
                file.display(),
                s.mask,
                s.frames
            );
            outln!(
                out,
                "  hidden {} samples: filled {:.1} % ({:.1} % of those another body supports); fill error median / p90 mm: rigid-body markers {}, non-rigid {}; mean absolute error per coordinate {} mm",
                s.hidden,
                pct(s.filled, s.hidden),
                pct(s.supported_filled, s.supported),
                err(&s.fill_rigid),
                err(&s.fill_nonrigid),
                mm(s.fill_mae_per_coordinate_mm)
            );
            outln!(
                out,
                "  jumps: {} samples, {:.1} % repaired (within {} mm), {:.1} % found but filled farther off, {:.1} % not found (kept as measured), {:.1} % left missing",
                s.jump_samples,
                pct(s.jumps_repaired, s.jump_samples),
                opts.repaired_mm,
                pct(
                    s.jumps_changed
                        .saturating_sub(s.jumps_repaired + s.jumps_removed),
                    s.jump_samples
                ),
                pct(
                    s.jump_samples.saturating_sub(s.jumps_changed),
                    s.jump_samples
                ),
                pct(s.jumps_removed, s.jump_samples)
            );
            outln!(
                out,
                "  good samples: {}, moved by > {} mm or removed {:.2} % (worst marker {} {:.2} %); measured samples left missing: {}",
                s.good,
                opts.moved_mm,
                100.0 * s.good_moved_share,
                s.worst_marker.map_or("-".into(), |m| m.to_string()),
                100.0 * s.worst_marker_moved_share,
                s.measured_ended_missing
            );
            if let Some(share) = s.calibrated_share {
                outln!(
                    out,
                    "  expected error: {:.1} % of the fills carry one; within a factor of 1.5 of the actual median error in {:.0} % of {} marker x gap length classes (with fills from >= {} gaps), in {} of {} gaps one by one",
                    pct(s.filled_with_expected, s.filled),
                    100.0 * share,
                    s.calibration_rows_judged,
                    mocapfix::engine::validate::pipeline::CALIBRATION_MIN_GAPS,
                    s.gap_calibrated_share
                        .map_or("-".into(), |x| format!("{:.0} %", 100.0 * x)),
                    s.gap_calibration.iter().map(|g| g.runs).sum::<usize>()
                );
            }
            if let Some(share) = s.jump_calibrated_share {
                outln!(
                    out,
                    "  expected error of the jumps' fills: within a factor of 1.5 of the actual median error in {:.0} % of {} jumps replaced whole",
                    100.0 * share,
                    s.jumps_judged
                );
            }
            if printed.is_ok() {
                printed = print_stdout(&out);
            }
        },
    )?;
    printed?;
    if let Some(path) = &args.json {
        let rows: Vec<serde_json::Value> = results
            .iter()
            .map(|(file, s)| {
                let mut v = serde_json::to_value(s).unwrap_or_default();
                v["file"] = serde_json::json!(file.display().to_string());
                v["scenario"] = serde_json::json!("pipeline");
                v
            })
            .collect();
        write_json(path, &serde_json::json!({ "rows": rows }))?;
    }
    Ok(())
}

pub(super) fn run(args: &Args) -> Result<()> {
    if args.scenario == "pipeline" {
        return pipeline(args);
    }
    let (real_masks, summaries) = real_masks(&args.mask_from)?;
    for s in &summaries {
        eprintln!(
            "{}: {} occlusions, median {:.3} s, longest {:.2} s",
            s.path.display(),
            s.occlusions,
            s.median_s,
            s.longest_s
        );
    }
    let gaps_s = args
        .gaps
        .split(',')
        .map(|g| {
            g.trim()
                .parse::<f64>()
                .ok()
                .filter(|g| g.is_finite() && *g > 0.0)
                .with_context(|| format!("--gaps: \"{g}\" is not a positive number of seconds"))
        })
        .collect::<Result<Vec<_>>>()?;
    if args.trials == 0 {
        bail!("--trials must be at least 1");
    }
    let mut methods = Method::parse_list(&args.methods).map_err(anyhow::Error::msg)?;
    // `all` on one file: everything that one file can measure.
    if args.files.len() < 2 && args.methods.split(',').any(|w| w.trim() == "all") {
        methods.retain(|&m| m != Method::LearnedDonors);
        eprintln!(
            "note: learned-donors needs two files or more (the others are the donors): left out"
        );
    }
    let opts = ValidateOptions {
        gaps_s,
        trials: args.trials,
        seed: args.seed,
        methods,
        real_masks,
        ..Default::default()
    };
    let mut printed = Ok(());
    let results = validate_files(
        &args.files,
        &args.load.options()?,
        args.load.model()?.as_ref(),
        &opts,
        &mut |v| {
            if printed.is_ok() {
                printed = print_stdout(&table(v, args.trials, args.seed));
            }
        },
    )?;
    printed?;
    if opts.methods.contains(&Method::LearnedDonors) {
        let mut out = String::from(
            "learned-donors: each file's target hidden, learned from the other files\n",
        );
        for v in &results {
            for r in &v.donor_rows {
                outln!(
                    out,
                    "  {:<40} {:<8} n {:>7}  median {:>8} mm  p90 {:>8} mm",
                    v.file.display().to_string(),
                    r.marker,
                    r.n,
                    mm(r.median_mm),
                    mm(r.p90_mm)
                );
            }
        }
        print_stdout(&out)?;
    }
    if let Some(path) = &args.json {
        write_json(path, &rows_json(&results))?;
    }
    Ok(())
}
