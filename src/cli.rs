//! The command line: `mocapfix [COMMAND]`. Without a command the desktop app opens on the
//! built-in demo recording.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use mocapfix::demo::DemoConfig;
use mocapfix::io::{self, LoadOptions, Opened, SaveOptions};
use mocapfix::model::stats::{dead_markers, marker_stats, missing_fraction};
use mocapfix::model::{LengthUnit, MarkerIndex};
use mocapfix::pipeline::{
    CorrectionStage, Output, load_block_with, run_stages, store_block, study_from_args,
};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `writeln!` into a String (which cannot fail).
macro_rules! outln {
    ($buf:expr, $($arg:tt)*) => {{
        use std::fmt::Write as _;
        let _ = writeln!($buf, $($arg)*);
    }};
}

#[derive(Parser, Debug)]
#[command(
    name = "mocapfix",
    version,
    about = "Inspect and correct optical motion-capture marker data"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Summarise a recording: frames, rate, missing data per marker, dead markers
    Info {
        file: PathBuf,
        #[command(flatten)]
        load: LoadArgs,
        /// Print one JSON object instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Convert between formats (by extension: .c3d, .trc, .csv, .tsv)
    Convert {
        input: PathBuf,
        output: PathBuf,
        #[command(flatten)]
        load: LoadArgs,
        /// Length unit to write (default: the input's unit)
        #[arg(long, value_parser = parse_units)]
        out_units: Option<LengthUnit>,
        /// Overwrite an existing output without keeping OUTPUT.bak
        #[arg(long)]
        no_backup: bool,
    },
    /// Write the synthetic AudioMaze-like demo recording, with its ground truth beside it
    Demo {
        /// Output file (.c3d, .csv, .tsv or .trc); the truth goes to NAME.truth.EXT and NAME.truth.json
        output: PathBuf,
        /// Length of the recording in seconds
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Random seed: the same seed gives the same recording
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// For .set output: every EEG field a variable (struct, EEGLAB's default) or one EEG variable (eeg)
        #[arg(long, default_value = "struct", value_parser = ["struct", "eeg"])]
        set_layout: String,
        /// Markers dead for the whole recording, 1-based (e.g. "22" or "3,22"; "none")
        #[arg(long, default_value = "22")]
        dead: String,
    },
    /// Correct recordings (rigid-body and non-rigid stages) and store the results.
    ///
    /// Files given together are the blocks of one subject. For the across-subject stage give
    /// one folder per subject: its recordings (.set, .c3d, .trc, .csv, .tsv, sorted by name;
    /// backups and NAME.truth.* skipped) are that subject's blocks.
    Correct {
        /// Recordings (blocks of one subject), or folders (one per subject)
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        #[command(flatten)]
        load: LoadArgs,
        /// Stages to run, comma-separated, in this order whatever the order given: within, between, across (rigid bodies), outlier, posture, pca (non-rigid markers), learned (a dead marker from the mirrored other side), or all
        #[arg(long, default_value = "all")]
        stages: String,
        /// Store results back into the input files (.set: as EEG.etc.audiomaze.phaseSpaceCorrected beside the raw data; other formats: overwritten; a .bak is kept)
        #[arg(
            long,
            conflicts_with = "output_dir",
            required_unless_present = "output_dir"
        )]
        in_place: bool,
        /// Write results into this folder under the inputs' names
        #[arg(long)]
        output_dir: Option<PathBuf>,
        /// Write the stage report as JSON here
        #[arg(long)]
        report: Option<PathBuf>,
        /// Overwrite without keeping NAME.bak
        #[arg(long)]
        no_backup: bool,
        /// Save the networks the learned stage trains into this folder (BLOCK.MAP.safetensors, with the normalisation and the marker model beside)
        #[arg(long)]
        save_learned: Option<PathBuf>,
    },
    /// Measure the correction methods' error by hiding measured samples and filling them
    Validate {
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
        /// Methods, comma-separated: rigid, spline, pchip (one marker hidden); pose, body-spline, body-pchip (a whole body hidden); posture, pca (a non-rigid marker hidden); learned-same, learned-mirror, learned-mirror-cal (a mirror map's target hidden in the whole recording); or all
        #[arg(long, default_value = "all")]
        methods: String,
        /// Also hide gaps as long as the real occlusions of this recording (every interior run of missing samples of every marker; repeatable)
        #[arg(long)]
        mask_from: Vec<PathBuf>,
        /// Write every row (per method, marker and gap) as JSON here
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Render a recording before and after correction as a movie, PNG frames or a GIF
    ///
    /// The scene is the app's 3D view (markers coloured by rigid body, rings on filled samples,
    /// floor and room), rendered offscreen with a caption (file, time, what is shown) and a
    /// legend of the body colours. Time runs at 1x.
    #[command(group(clap::ArgGroup::new("out").required(true).args(["movie", "frames", "gif"])))]
    Export {
        file: PathBuf,
        #[command(flatten)]
        load: LoadArgs,
        /// Write an MP4 (H.264) movie
        #[arg(long)]
        movie: Option<PathBuf>,
        /// Write PNG images DIR/frame_000001.png, ... (the folder appears when complete)
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Write an animated GIF
        #[arg(long)]
        gif: Option<PathBuf>,
        /// Start time in the recording (s)
        #[arg(long, default_value_t = 0.0)]
        from: f64,
        /// End time in the recording (s); default: its end
        #[arg(long)]
        to: Option<f64>,
        /// Frames per second of the output
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// Image size, WIDTHxHEIGHT (up to 3840x2160 and beyond, 4096 a side at most)
        #[arg(long, default_value = "1280x720", value_parser = parse_size)]
        size: [u32; 2],
        /// before (the original), after (corrected), split (side by side) or overlay (after over before)
        #[arg(long, default_value = "after")]
        view: mocapfix::export::MovieView,
        /// What "after" is: the stages run in order up to this one (within, between, across, outlier, posture, pca, learned), a comma-separated list of stages, all, or none
        #[arg(long, default_value = "all")]
        stage: String,
        /// Camera direction and distance: yaw and pitch in degrees, distance in mm (e.g. -50,20,4000); the camera follows the person unless --fixed-camera
        #[arg(long, value_parser = parse_camera)]
        camera: Option<[f32; 3]>,
        /// Frame the whole room from a fixed camera instead of following the person
        #[arg(long)]
        fixed_camera: bool,
        /// Leave out the caption
        #[arg(long)]
        no_caption: bool,
        /// Leave out the legend
        #[arg(long)]
        no_legend: bool,
        /// Overwrite an existing output without keeping NAME.bak
        #[arg(long)]
        no_backup: bool,
    },
    /// Correct a whole study: every block of every subject, stored, with a study report
    ///
    /// STUDY is a folder with a subfolder per subject (its recordings are the subject's
    /// blocks, sorted by name), or a manifest (.csv or .tsv with columns subject, block, path).
    /// Finished blocks are skipped on a rerun (decided by content hashes of the raw recordings,
    /// the model, parameters and stages).
    Batch {
        study: PathBuf,
        #[command(flatten)]
        load: LoadArgs,
        /// Stages to run, comma-separated (as for correct), or all
        #[arg(long, default_value = "all")]
        stages: String,
        /// Threads for the per-block work (default: one per core)
        #[arg(long, default_value_t = 0)]
        jobs: usize,
        /// Store results back into the input files (.set: beside the raw data; a .bak is kept)
        #[arg(
            long,
            conflicts_with = "output_dir",
            required_unless_present = "output_dir"
        )]
        in_place: bool,
        /// Write results into this folder, as FOLDER/SUBJECT/NAME
        #[arg(long)]
        output_dir: Option<PathBuf>,
        /// The study report, as JSON; a Markdown summary is written beside it (default: batch-report.json in the output folder, or in the study folder when in place)
        #[arg(long)]
        report: Option<PathBuf>,
        /// Overwrite without keeping NAME.bak
        #[arg(long)]
        no_backup: bool,
        /// Redo blocks that are finished too
        #[arg(long)]
        force: bool,
        /// Run one phase of the study for a cluster (docs/slurm.md): map (per block), reduce (per study), apply (per block), report (gather the results); needs --work
        #[arg(long, requires = "work")]
        phase: Option<mocapfix::batch::Phase>,
        /// The folder the phases exchange their files in
        #[arg(long)]
        work: Option<PathBuf>,
        /// With map or apply: only this block (0-based, in study order; a job array's task id)
        #[arg(long, requires = "phase")]
        index: Option<usize>,
    },
    /// Open files in the desktop app
    Open { files: Vec<PathBuf> },
    /// Print the variable tree of a MAT file (name, class, dims, struct fields): for files that do not load
    MatTree {
        file: PathBuf,
        /// Print JSON instead of an indented tree
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args, Debug, Clone)]
pub struct LoadArgs {
    /// Marker model: a preset (audiomaze32, cmu41) or a TOML file; default: a preset whose labels the file carries
    #[arg(long)]
    model: Option<String>,
    /// The file's length unit, where it does not say or says wrong (m, cm, mm)
    #[arg(long, value_parser = parse_units)]
    units: Option<LengthUnit>,
    /// The file's sample rate, where it does not say or says wrong
    #[arg(long)]
    rate_hz: Option<f64>,
    /// How EEGLAB phaseSpaceData is oriented, where its dims allow several readings:
    /// t-3-m, t-m-3, m-3-t (3-D), c-t (channels x time) or t-c (time x channels)
    #[arg(long, value_parser = parse_orientation)]
    mocap_layout: Option<mocapfix::io::eeglab::Orientation>,
}

fn parse_orientation(s: &str) -> Result<mocapfix::io::eeglab::Orientation, String> {
    mocapfix::io::eeglab::Orientation::parse(s)
        .ok_or_else(|| format!("unknown layout \"{s}\" (t-3-m, t-m-3, m-3-t, c-t, t-c)"))
}

fn parse_size(s: &str) -> Result<[u32; 2], String> {
    let bad = || format!("size \"{s}\": give WIDTHxHEIGHT in pixels, e.g. 1280x720");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    Ok([
        w.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    ])
}

fn parse_camera(s: &str) -> Result<[f32; 3], String> {
    let bad = || {
        format!("camera \"{s}\": give yaw,pitch,distance (degrees, degrees, mm), e.g. -50,20,4000")
    };
    let v: Vec<f32> = s
        .split(',')
        .map(|p| p.trim().parse::<f32>().map_err(|_| bad()))
        .collect::<Result<_, _>>()?;
    match v[..] {
        [y, p, d] if y.is_finite() && (-89.0..=89.0).contains(&p) && d > 0.0 && d.is_finite() => {
            Ok([y, p, d])
        }
        _ => Err(bad()),
    }
}

/// `--stage`: one stage (the stages run in order up to it), a list, all, or none.
fn stages_up_to(text: &str) -> Result<Vec<CorrectionStage>> {
    let t = text.trim();
    if t == "none" {
        return Ok(Vec::new());
    }
    if let Some(last) = CorrectionStage::ALL.into_iter().find(|s| s.name() == t) {
        return Ok(CorrectionStage::ALL
            .into_iter()
            .filter(|s| *s <= last)
            .collect());
    }
    CorrectionStage::parse_list(t)
        .map_err(|e| anyhow::anyhow!("--stage: {e}, or none (the file as it is)"))
}

fn parse_units(s: &str) -> Result<LengthUnit, String> {
    LengthUnit::parse(s).ok_or_else(|| format!("unknown unit \"{s}\" (m, cm, mm)"))
}

impl LoadArgs {
    fn options(&self) -> Result<LoadOptions> {
        if let Some(r) = self.rate_hz
            && !(r.is_finite() && r > 0.0)
        {
            bail!("--rate-hz must be a positive number, got {r}");
        }
        Ok(LoadOptions {
            units: self.units,
            rate_hz: self.rate_hz,
            markers: None,
            mocap_layout: self.mocap_layout,
        })
    }

    fn open(&self, path: &Path) -> Result<Opened> {
        let opts = self.options()?;
        let model = self.model.as_deref().map(io::load_model).transpose()?;
        Ok(io::open(path, &opts, model)?)
    }
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => mocapfix::app::run(Vec::new()),
        Some(Command::Open { files }) => mocapfix::app::run(files),
        Some(Command::Info { file, load, json }) => info(&file, &load, json),
        Some(Command::Batch {
            study,
            load,
            stages,
            jobs,
            in_place,
            output_dir,
            report,
            no_backup,
            force,
            phase,
            work,
            index,
        }) => {
            let output = match (in_place, output_dir) {
                (_, Some(d)) => Output::Dir(d),
                _ => Output::InPlace,
            };
            let phase = phase.zip(work).map(|(p, w)| (p, w, index));
            batch(
                &study, &load, &stages, jobs, output, report, !no_backup, force, phase,
            )
        }
        Some(Command::Export {
            file,
            load,
            movie,
            frames,
            gif,
            from,
            to,
            fps,
            size,
            view,
            stage,
            camera,
            fixed_camera,
            no_caption,
            no_legend,
            no_backup,
        }) => {
            use mocapfix::io::video::VideoTarget;
            let target = match (movie, frames, gif) {
                (Some(p), _, _) => VideoTarget::Mp4(p),
                (_, Some(p), _) => VideoTarget::Frames(p),
                (_, _, Some(p)) => VideoTarget::Gif(p),
                _ => bail!("give --movie, --frames or --gif"),
            };
            let mut spec = mocapfix::export::MovieSpec::new(target);
            spec.from_s = from;
            spec.to_s = to;
            spec.fps = fps;
            spec.size_px = size;
            spec.view = view;
            if let Some([yaw, pitch, dist]) = camera {
                spec.camera.yaw_rad = yaw.to_radians();
                spec.camera.pitch_rad = pitch.to_radians();
                spec.camera.distance_mm = dist;
            }
            spec.follow = !fixed_camera;
            spec.caption = !no_caption;
            spec.legend = !no_legend;
            spec.backup = !no_backup;
            export(&file, &load, &stage, spec, camera.is_some())
        }
        Some(Command::Convert {
            input,
            output,
            load,
            out_units,
            no_backup,
        }) => convert(&input, &output, &load, out_units, no_backup),
        Some(Command::Demo {
            output,
            seconds,
            seed,
            set_layout,
            dead,
        }) => demo(&output, seconds, seed, &set_layout, &dead),
        Some(Command::MatTree { file, json }) => mat_tree(&file, json),
        Some(Command::Validate {
            files,
            load,
            gaps,
            trials,
            seed,
            methods,
            mask_from,
            json,
        }) => validate(
            &files,
            &load,
            &ValidateArgs {
                gaps,
                trials,
                seed,
                methods,
                mask_from,
            },
            json.as_deref(),
        ),
        Some(Command::Correct {
            inputs,
            load,
            stages,
            in_place,
            output_dir,
            report,
            no_backup,
            save_learned,
        }) => {
            let output = match (in_place, output_dir) {
                (_, Some(d)) => Output::Dir(d),
                _ => Output::InPlace,
            };
            correct(
                &inputs,
                &load,
                &stages,
                &output,
                report.as_deref(),
                !no_backup,
                save_learned.as_deref(),
            )
        }
    }
}

#[derive(Serialize)]
struct InfoJson {
    file: String,
    format: String,
    frames: usize,
    rate_hz: f64,
    duration_s: f64,
    markers: usize,
    file_markers: usize,
    labels: Vec<String>,
    units: String,
    units_guessed: bool,
    model: Option<String>,
    up_axis: Option<String>,
    up_axis_method: Option<String>,
    missing_fraction: f64,
    per_marker_missing: Vec<f64>,
    per_marker_longest_gap_frames: Vec<usize>,
    per_marker_longest_gap_s: Vec<f64>,
    per_marker_gaps: Vec<usize>,
    dead_markers: Vec<usize>,
    warnings: Vec<String>,
}

#[allow(clippy::too_many_arguments)]
fn batch(
    study_path: &Path,
    load: &LoadArgs,
    stages: &str,
    jobs: usize,
    output: Output,
    report_path: Option<PathBuf>,
    backup: bool,
    force: bool,
    phase: Option<(mocapfix::batch::Phase, PathBuf, Option<usize>)>,
) -> Result<()> {
    use mocapfix::batch::{BatchEvent, BatchOptions, BatchReport, Phase, discover, markdown};
    use mocapfix::batch::{run_batch, run_phase};
    let study = discover(study_path)?;
    let opts = BatchOptions {
        model: load.model.as_deref().map(io::load_model).transpose()?,
        load: load.options()?,
        stages: CorrectionStage::parse_list(stages).map_err(anyhow::Error::msg)?,
        jobs,
        output: output.clone(),
        backup,
        force,
    };
    let n: usize = study.subjects.iter().map(|s| s.blocks.len()).sum();
    eprintln!(
        "{}: {} subjects, {n} blocks",
        study_path.display(),
        study.subjects.len()
    );
    let bars = indicatif::MultiProgress::new();
    let style = indicatif::ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} {msg}")
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    let loading = bars.add(indicatif::ProgressBar::new(n as u64).with_style(style.clone()));
    loading.set_prefix("load");
    let storing = bars.add(indicatif::ProgressBar::new(0).with_style(style));
    storing.set_prefix("store");
    let events = |e: BatchEvent| match e {
        BatchEvent::Loaded(p) => {
            loading.inc(1);
            loading.set_message(
                p.file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned(),
            );
        }
        BatchEvent::Planned { blocks, skipped } => {
            loading.finish();
            storing.set_length(blocks as u64);
            if skipped > 0 {
                let _ = bars.println(format!("{skipped} blocks finished before: skipped"));
            }
        }
        BatchEvent::Stage(s) => storing.set_message(format!("running {s}")),
        BatchEvent::Stored(p) => {
            storing.inc(1);
            storing.set_message(
                p.file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned(),
            );
        }
        BatchEvent::Failed(p, e) => {
            let _ = bars.println(format!("failed: {}: {e}", p.display()));
        }
    };
    let t0 = Instant::now();
    let report = match phase {
        None => run_batch(study_path, &study, &opts, &events)?,
        Some((p, work, index)) => {
            let blocks = run_phase(p, &study, &opts, &work, index, &events)?;
            storing.finish_and_clear();
            loading.finish_and_clear();
            match (p, index) {
                (Phase::Map, _) | (Phase::Reduce, _) | (Phase::Apply, Some(_)) => {
                    let failed: Vec<String> = blocks
                        .iter()
                        .filter(|b| b.status == "failed")
                        .map(|b| {
                            format!(
                                "{}: {}",
                                b.path.display(),
                                b.error.as_deref().unwrap_or("?")
                            )
                        })
                        .collect();
                    println!(
                        "phase {p:?} done in {:.1} s; files in {}",
                        t0.elapsed().as_secs_f64(),
                        work.display()
                    );
                    if !failed.is_empty() {
                        bail!("{} blocks failed:\n  {}", failed.len(), failed.join("\n  "));
                    }
                    return Ok(());
                }
                (Phase::Apply, None) | (Phase::Report, _) => BatchReport {
                    study: study_path.to_owned(),
                    model: opts
                        .model
                        .as_ref()
                        .map_or("(the files' default)".into(), |m| m.name.clone()),
                    stages: opts.stages.iter().map(|s| s.name().to_owned()).collect(),
                    blocks,
                    corrected_subjects: study.subjects.iter().map(|s| s.name.clone()).collect(),
                    stage_report: serde_json::Value::Null,
                    load_s: 0.0,
                    stages_s: 0.0,
                    store_s: 0.0,
                    total_s: t0.elapsed().as_secs_f64(),
                },
            }
        }
    };
    storing.finish_and_clear();
    loading.finish_and_clear();
    let report_path = report_path.unwrap_or_else(|| match &output {
        Output::Dir(d) => d.join("batch-report.json"),
        Output::InPlace if study_path.is_dir() => study_path.join("batch-report.json"),
        Output::InPlace => study_path.with_file_name("batch-report.json"),
    });
    if let Some(d) = report_path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("{}: cannot create", d.display()))?;
    }
    let json = serde_json::to_vec_pretty(&report)?;
    io::atomic::write_atomic(&report_path, false, |w| w.write_all(&json))?;
    let svg_path = report_path.with_extension("svg");
    let svg = mocapfix::batch::svg_chart(&report);
    io::atomic::write_atomic(&svg_path, false, |w| w.write_all(svg.as_bytes()))?;
    let chart = svg_path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned());
    let md = markdown(&report, chart.as_deref());
    let md_path = report_path.with_extension("md");
    io::atomic::write_atomic(&md_path, false, |w| w.write_all(md.as_bytes()))?;
    let count = |s: &str| report.blocks.iter().filter(|b| b.status == s).count();
    println!(
        "{} blocks: {} done, {} skipped, {} failed in {:.1} s (load {:.1} s, stages {:.1} s, store {:.1} s)\nreport: {} and {}",
        report.blocks.len(),
        count("done"),
        count("skipped"),
        count("failed"),
        report.total_s,
        report.load_s,
        report.stages_s,
        report.store_s,
        report_path.display(),
        md_path.display()
    );
    let failed: Vec<String> = report
        .failed()
        .map(|b| {
            format!(
                "{}: {}",
                b.path.display(),
                b.error.as_deref().unwrap_or("?")
            )
        })
        .collect();
    if !failed.is_empty() {
        bail!("{} blocks failed:\n  {}", failed.len(), failed.join("\n  "));
    }
    Ok(())
}

fn export(
    path: &Path,
    load: &LoadArgs,
    stage: &str,
    mut spec: mocapfix::export::MovieSpec,
    camera_given: bool,
) -> Result<()> {
    use mocapfix::model::SignedAxis;
    let stages = stages_up_to(stage)?;
    let opts = load.options()?;
    let model = load.model.as_deref().map(io::load_model).transpose()?;
    let (block, model) = load_block_with(path, &opts, model.as_ref())?;
    let before = block.recording;
    let mut subjects = vec![vec![before.clone()]];
    let t0 = Instant::now();
    if !stages.is_empty() {
        run_stages(&mut subjects, &model, &stages, None)?;
        eprintln!(
            "ran {} in {:.1} s",
            stages
                .iter()
                .map(|s| s.name())
                .collect::<Vec<_>>()
                .join(", "),
            t0.elapsed().as_secs_f64()
        );
    }
    let after = subjects.remove(0).remove(0);
    let up = before.source.up_axis().unwrap_or(SignedAxis::PLUS_Z);
    if !spec.follow
        && let Some((lo, hi)) = mocapfix::render::scene::extent_mm(&after, up)
    {
        let framed = mocapfix::render::OrbitCamera::framing(lo, hi);
        spec.camera.target_mm = framed.target_mm;
        if !camera_given {
            spec.camera.distance_mm = framed.distance_mm;
        }
    }
    let input = mocapfix::export::MovieInput {
        source: path.display().to_string(),
        before: &before,
        before_label: "original".into(),
        after: &after,
        after_label: stages
            .last()
            .map_or("original".into(), |s| s.name().to_string()),
        model: &model,
        up,
    };
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:40}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!(
        "{} {}",
        spec.target.kind(),
        spec.target.path().display()
    ));
    let done = mocapfix::export::export_movie(&input, &spec, None, &mut |k, n| {
        bar.set_length(n as u64);
        bar.set_position(k as u64);
        true
    });
    bar.finish_and_clear();
    let done = done?;
    println!(
        "wrote {} ({} frames {}x{}, {} view) in {:.1} s: {:.1} frames per second",
        done.path.display(),
        done.frames,
        spec.size_px[0],
        spec.size_px[1],
        spec.view.name(),
        done.seconds,
        done.frames_per_s
    );
    Ok(())
}

fn info(path: &Path, load: &LoadArgs, json: bool) -> Result<()> {
    let opened = load.open(path)?;
    let rec = &opened.recording;
    let all: Vec<MarkerIndex> = (0..rec.markers()).map(MarkerIndex).collect();
    let stats: Vec<_> = all.iter().map(|&m| marker_stats(rec, m)).collect();
    let up = rec.source.up;
    let out = InfoJson {
        file: path.display().to_string(),
        format: rec.source.format.clone(),
        frames: rec.frames(),
        rate_hz: rec.rate_hz(),
        duration_s: rec.duration_s(),
        markers: rec.markers(),
        file_markers: opened.file_markers,
        labels: rec.labels().to_vec(),
        units: rec.source.units.symbol().into(),
        units_guessed: rec.source.units_guessed,
        model: opened.model.as_ref().map(|m| m.name.clone()),
        up_axis: up.map(|u| u.up.to_string()),
        up_axis_method: up.map(|u| format!("{:?}", u.method)),
        missing_fraction: missing_fraction(rec, &all),
        per_marker_missing: stats.iter().map(|s| s.missing_fraction).collect(),
        per_marker_longest_gap_frames: stats.iter().map(|s| s.longest_gap_frames).collect(),
        per_marker_longest_gap_s: stats
            .iter()
            .map(|s| s.longest_gap_frames as f64 / rec.rate_hz())
            .collect(),
        per_marker_gaps: stats.iter().map(|s| s.gaps).collect(),
        dead_markers: dead_markers(rec).iter().map(|m| m.one_based()).collect(),
        warnings: rec.source.warnings.clone(),
    };
    let mut text = String::new();
    if json {
        return print_stdout(&format!("{}\n", serde_json::to_string_pretty(&out)?));
    }
    outln!(text, "file        {} ({})", out.file, out.format);
    outln!(
        text,
        "frames      {} at {} Hz ({:.2} s)",
        out.frames,
        out.rate_hz,
        out.duration_s
    );
    if out.file_markers == out.markers {
        outln!(text, "markers     {}", out.markers);
    } else {
        outln!(
            text,
            "markers     {} of the file's {} (those of the model)",
            out.markers,
            out.file_markers
        );
    }
    outln!(
        text,
        "units       {}{}",
        out.units,
        if out.units_guessed { " (guessed)" } else { "" }
    );
    match &opened.model {
        Some(m) => outln!(
            text,
            "model       {}{}",
            m.name,
            match (opened.model_auto, rec.source.format.as_str()) {
                (true, "set") => " (the default for EEGLAB files)",
                (true, _) => " (matched by labels)",
                _ => "",
            }
        ),
        None => outln!(text, "model       none (give --model to use one)"),
    }
    match up {
        Some(u) => outln!(
            text,
            "up axis     {} (from {}, confidence {:.2})",
            u.up,
            match u.method {
                mocapfix::model::UpAxisMethod::Declared => "the file",
                mocapfix::model::UpAxisMethod::ModelBodies => "head above feet",
                mocapfix::model::UpAxisMethod::CloudShape => "the marker cloud's shape",
            },
            u.confidence
        ),
        None => outln!(text, "up axis     unknown"),
    }
    outln!(
        text,
        "missing     {:.2} % of samples",
        100.0 * out.missing_fraction
    );
    if out.dead_markers.is_empty() {
        outln!(text, "dead        none");
    } else {
        let d: Vec<String> = out
            .dead_markers
            .iter()
            .map(|&n| format!("{n} {}", out.labels[n - 1]))
            .collect();
        outln!(text, "dead        {}", d.join(", "));
    }
    for w in &out.warnings {
        outln!(text, "warning     {w}");
    }
    text.push('\n');
    outln!(
        text,
        "  #  marker               missing   gaps   longest gap"
    );
    for (i, s) in stats.iter().enumerate() {
        outln!(
            text,
            "{:>3}  {:<18} {:>8.2} % {:>6}   {:>7} frames ({:.3} s)",
            i + 1,
            truncate(&out.labels[i], 18),
            100.0 * s.missing_fraction,
            s.gaps,
            s.longest_gap_frames,
            s.longest_gap_frames as f64 / out.rate_hz
        );
    }
    print_stdout(&text)
}

/// Writes to stdout; a closed pipe (`mocapfix info X | head`) ends the output quietly.
fn print_stdout(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|_| out.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => Ok(r?),
    }
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_owned()
    } else {
        let mut t: String = s.chars().take(n - 1).collect();
        t.push('~');
        t
    }
}

fn convert(
    input: &Path,
    output: &Path,
    load: &LoadArgs,
    out_units: Option<LengthUnit>,
    no_backup: bool,
) -> Result<()> {
    if let (Ok(a), Ok(b)) = (input.canonicalize(), output.canonicalize())
        && a == b
    {
        bail!("{}: input and output are the same file", input.display());
    }
    let opened = load.open(input)?;
    let rec = &opened.recording;
    let opts = SaveOptions {
        units: out_units.unwrap_or(rec.source.units),
        backup: !no_backup,
    };
    io::save(rec, output, &opts)?;
    eprintln!(
        "wrote {} ({} frames, {} markers, {})",
        output.display(),
        rec.frames(),
        rec.markers(),
        opts.units
    );
    Ok(())
}

fn demo(output: &Path, seconds: f64, seed: u64, set_layout: &str, dead: &str) -> Result<()> {
    let dead_markers = if dead.trim() == "none" {
        Vec::new()
    } else {
        mocapfix::model::index::parse_list(dead).map_err(|e| anyhow::anyhow!("--dead: {e}"))?
    };
    if let Some(m) = dead_markers.iter().find(|m| m.0 >= 32) {
        bail!(
            "--dead: marker {} does not exist (the demo has 32)",
            m.0 + 1
        );
    }
    let set_layout = if set_layout == "eeg" {
        mocapfix::io::eeglab::SetLayout::EegVariable
    } else {
        mocapfix::io::eeglab::SetLayout::FieldsAsVariables
    };
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 24.0 * 3600.0) {
        bail!("--seconds must be between 0 and 86400, got {seconds}");
    }
    let cfg = DemoConfig {
        seconds,
        seed,
        dead_markers,
        ..DemoConfig::default()
    };
    let t0 = std::time::Instant::now();
    let demo = mocapfix::demo::generate(&cfg);
    let written = mocapfix::demo::write(&demo, output, set_layout)
        .with_context(|| format!("writing the demo to {}", output.display()))?;
    eprintln!(
        "wrote {} frames x {} markers ({:.0} s at {} Hz) in {:.1} s:",
        demo.recording.frames(),
        demo.recording.markers(),
        seconds,
        demo.recording.rate_hz(),
        t0.elapsed().as_secs_f64()
    );
    for p in written {
        eprintln!("  {}", p.display());
    }
    Ok(())
}

fn mat_tree(path: &Path, json: bool) -> Result<()> {
    let bytes = std::fs::read(path).with_context(|| path.display().to_string())?;
    let file = mocapfix::io::mat::MatFile::parse(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let vars: Vec<(String, mocapfix::io::mat::TreeNode)> = file
        .vars
        .iter()
        .map(|v| (v.name().to_owned(), mocapfix::io::mat::tree(&v.array)))
        .collect();
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({ "vars": vars }))?
        );
        return Ok(());
    }
    let mut out = format!(
        "{} ({:?}, {:?} endian, {} variables)\n",
        path.display(),
        file.version,
        file.endian,
        vars.len()
    );
    for (name, node) in &vars {
        mocapfix::io::mat::render_tree(name, node, 2, &mut out);
    }
    print_stdout(&out)
}

fn correct(
    inputs: &[PathBuf],
    load: &LoadArgs,
    stages: &str,
    output: &Output,
    report_path: Option<&Path>,
    backup: bool,
    save_learned: Option<&Path>,
) -> Result<()> {
    let stages = CorrectionStage::parse_list(stages).map_err(anyhow::Error::msg)?;
    let study = study_from_args(inputs)?;
    if let Output::Dir(d) = output {
        std::fs::create_dir_all(d).with_context(|| format!("{}: cannot create", d.display()))?;
    }
    for subject in &study.subjects {
        let mut names: Vec<_> = subject.blocks.iter().map(|p| p.file_name()).collect();
        names.sort();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            bail!(
                "two blocks of one subject share the file name {}: their results would overwrite each other",
                w[0].unwrap_or_default().to_string_lossy()
            );
        }
    }
    let opts = load.options()?;
    let mut model = load.model.as_deref().map(io::load_model).transpose()?;
    let t0 = Instant::now();
    let mut blocks = Vec::new();
    for subject in &study.subjects {
        let mut loaded = Vec::new();
        for path in &subject.blocks {
            // The first block decides the model when none is given; the others follow it.
            let (block, used) = load_block_with(path, &opts, model.as_ref())?;
            model = Some(used);
            loaded.push(block);
        }
        blocks.push(loaded);
    }
    let Some(model) = model else {
        bail!("no input files");
    };
    let load_s = t0.elapsed().as_secs_f64();
    let mut recordings: Vec<Vec<_>> = blocks
        .iter()
        .map(|s| s.iter().map(|b| b.recording.clone()).collect())
        .collect();
    let t1 = Instant::now();
    let prefixes: Option<Vec<Vec<PathBuf>>> = match save_learned {
        Some(dir) => {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("{}: cannot create", dir.display()))?;
            let several = study.subjects.len() > 1;
            Some(
                study
                    .subjects
                    .iter()
                    .map(|subject| {
                        subject
                            .blocks
                            .iter()
                            .map(|p| {
                                let stem = p.file_stem().unwrap_or_default().to_string_lossy();
                                if several {
                                    dir.join(format!("{}.{stem}", subject.name))
                                } else {
                                    dir.join(stem.as_ref())
                                }
                            })
                            .collect()
                    })
                    .collect(),
            )
        }
        None => None,
    };
    let report = run_stages(&mut recordings, &model, &stages, prefixes.as_deref())?;
    let stages_s = t1.elapsed().as_secs_f64();
    let info = mocapfix::io::eeglab::CorrectionInfo {
        model_toml: model.to_toml(),
        params_toml: model.params.to_toml(),
        stages: stages.iter().map(|s| s.name().to_owned()).collect(),
    };
    let t2 = Instant::now();
    let mut written = Vec::new();
    let by_folder = inputs.iter().all(|p| p.is_dir());
    for (s, subject) in blocks.iter_mut().enumerate() {
        // Subjects given as folders keep their folder under the output folder.
        let output = match output {
            Output::Dir(d) if by_folder => {
                let d = d.join(&study.subjects[s].name);
                std::fs::create_dir_all(&d)
                    .with_context(|| format!("{}: cannot create", d.display()))?;
                Output::Dir(d)
            }
            o => o.clone(),
        };
        for (b, block) in subject.iter_mut().enumerate() {
            let (path, note) = store_block(block, &recordings[s][b], &output, &info, backup)?;
            if let Some(note) = note {
                eprintln!("note: {note}");
            }
            written.push(path);
        }
    }
    let store_s = t2.elapsed().as_secs_f64();
    let mut out = String::new();
    outln!(
        out,
        "model {}; stages {}",
        model.name,
        stages
            .iter()
            .map(|s| s.name())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let mut k = 0;
    for (s, subject) in study.subjects.iter().enumerate() {
        for (b, path) in subject.blocks.iter().enumerate() {
            outln!(out, "\n{} -> {}", path.display(), written[k].display());
            k += 1;
            if let Some(w) = report.within.get(s).and_then(|r| r.get(b)) {
                outln!(
                    out,
                    "  {:<8} {:>17} {:>9} {:>9} {:>9} {:>10} {:>8}",
                    "body",
                    "complete",
                    "filled",
                    "replaced",
                    "bridged",
                    "gaps left",
                    "gated"
                );
                for body in &w.bodies {
                    outln!(
                        out,
                        "  {:<8} {:>7.1} -> {:>5.1} % {:>9} {:>9} {:>9} {:>10} {:>8}",
                        body.name,
                        body.complete_before * 100.0,
                        body.complete_after * 100.0,
                        body.filled,
                        body.replaced,
                        body.bridged_samples,
                        body.gaps_left,
                        body.gated_frames
                    );
                }
            }
            if let Some(nr) = report.nonrigid.get(s).and_then(|r| r.get(b)) {
                outln!(
                    out,
                    "  {:<12} {:>17} {:>9} {:>8} {:>9} {:>9} {:>8}",
                    "non-rigid",
                    "missing",
                    "outliers",
                    "spline",
                    "bad pose",
                    "posture",
                    "pca"
                );
                for m in &nr.markers {
                    outln!(
                        out,
                        "  {:<12} {:>8} -> {:>6} {:>9} {:>8} {:>9} {:>9} {:>8}",
                        format!("{} {}", m.marker, m.label),
                        m.missing_before,
                        m.missing_after,
                        m.distance_outliers,
                        m.spline_filled,
                        m.posture_bad,
                        m.posture_filled,
                        m.pca_filled
                    );
                }
            }
            // One network per subject: reported under its first block.
            for l in report
                .learned
                .get(s)
                .into_iter()
                .flatten()
                .filter(|_| b == 0)
            {
                outln!(out, "  learned {l}");
            }
            let dead_fills = report
                .between
                .get(s)
                .into_iter()
                .flat_map(|r| r.fills.iter().filter(|f| f.block == b))
                .chain(report.across.iter().flat_map(|r| {
                    r.fills
                        .iter()
                        .filter(|f| f.block == s && f.subject_block == Some(b))
                }));
            for f in dead_fills {
                outln!(
                    out,
                    "  dead marker {} {} ({}, measured {:.1} %): {} filled from {} {:?}{}{}",
                    f.marker,
                    f.label,
                    f.body,
                    f.measured_fraction * 100.0,
                    f.filled,
                    if f.subject_block.is_some() {
                        "subjects"
                    } else {
                        "blocks"
                    },
                    f.donors,
                    if f.subject_block.is_some() {
                        format!(", scale {:.3}", f.scale)
                    } else {
                        String::new()
                    },
                    f.problem
                        .as_deref()
                        .map(|p| format!(" ({p})"))
                        .unwrap_or_default()
                );
            }
        }
    }
    outln!(
        out,
        "\ntime: load {load_s:.2} s, stages {stages_s:.2} s, store {store_s:.2} s"
    );
    print_stdout(&out)?;
    if let Some(path) = report_path {
        #[derive(Serialize)]
        struct Json<'a> {
            inputs: Vec<Vec<String>>,
            outputs: Vec<String>,
            model: &'a str,
            timing_s: serde_json::Value,
            #[serde(flatten)]
            report: &'a mocapfix::pipeline::CorrectionReport,
        }
        let json = Json {
            inputs: study
                .subjects
                .iter()
                .map(|s| s.blocks.iter().map(|p| p.display().to_string()).collect())
                .collect(),
            outputs: written.iter().map(|p| p.display().to_string()).collect(),
            model: &model.name,
            timing_s: serde_json::json!({"load": load_s, "stages": stages_s, "store": store_s}),
            report: &report,
        };
        let text = serde_json::to_string_pretty(&json)?;
        mocapfix::io::atomic::write_atomic(path, false, |w| w.write_all(text.as_bytes()))
            .with_context(|| format!("{}: cannot write the report", path.display()))?;
    }
    Ok(())
}

struct ValidateArgs {
    gaps: String,
    trials: usize,
    seed: u64,
    methods: String,
    mask_from: Vec<PathBuf>,
}

fn validate(
    files: &[PathBuf],
    load: &LoadArgs,
    args: &ValidateArgs,
    json: Option<&Path>,
) -> Result<()> {
    use mocapfix::engine::validate::{
        Method, RealMask, ValidateOptions, occlusion_lengths_s, validate,
    };
    let (trials, seed) = (args.trials, args.seed);
    let mut real_masks = Vec::new();
    for path in &args.mask_from {
        let rec = io::load(path, &LoadOptions::default())?;
        let lengths_s = occlusion_lengths_s(&rec);
        if lengths_s.is_empty() {
            bail!(
                "{}: --mask-from: the recording has no occlusions to take",
                path.display()
            );
        }
        let mut sorted = lengths_s.clone();
        sorted.sort_by(f64::total_cmp);
        eprintln!(
            "{}: {} occlusions, median {:.3} s, longest {:.2} s",
            path.display(),
            sorted.len(),
            sorted[sorted.len() / 2],
            sorted[sorted.len() - 1]
        );
        real_masks.push(RealMask {
            source: path.file_name().map_or_else(
                || path.display().to_string(),
                |n| n.to_string_lossy().into(),
            ),
            lengths_s,
        });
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
    if trials == 0 {
        bail!("--trials must be at least 1");
    }
    let opts = ValidateOptions {
        gaps_s,
        trials,
        seed,
        methods: Method::parse_list(&args.methods).map_err(anyhow::Error::msg)?,
        real_masks,
        ..Default::default()
    };
    #[derive(Serialize)]
    struct FileRow<'a> {
        file: String,
        #[serde(flatten)]
        row: &'a mocapfix::engine::validate::Row,
    }
    let mut results = Vec::new();
    let mut loaded = Vec::new();
    for file in files {
        let opened = load.open(file)?;
        let model = opened.model.with_context(|| {
            format!(
                "{}: no marker model matches this file's labels; give --model",
                file.display()
            )
        })?;
        let t = Instant::now();
        let v = validate(&opened.recording, &model, &opts);
        let mut out = String::new();
        outln!(
            out,
            "{} ({} frames at {} Hz, model {}, {} trials per marker and gap, seed {}; {:.1} s)",
            file.display(),
            opened.recording.frames(),
            opened.recording.rate_hz(),
            model.name,
            trials,
            seed,
            t.elapsed().as_secs_f64()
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
        let fmt = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.2}"));
        let mut all: Vec<_> = v
            .rows
            .iter()
            .filter(|r| {
                r.marker == "all" || r.scenario == mocapfix::engine::validate::Scenario::Learned
            })
            .collect();
        all.sort_by(|a, b| {
            (a.scenario as u8, a.gap_s.to_bits()).cmp(&(b.scenario as u8, b.gap_s.to_bits()))
        });
        for r in all {
            outln!(
                out,
                "  {:<8} {:<18} {:>11} {:>9} {:>9} {:>9} {:>9} {:>9}",
                match r.scenario {
                    mocapfix::engine::validate::Scenario::Marker => "marker",
                    mocapfix::engine::validate::Scenario::Body => "body",
                    mocapfix::engine::validate::Scenario::NonRigid => "nonrigid",
                    mocapfix::engine::validate::Scenario::Learned => "learned",
                },
                r.method,
                match (&r.mask, r.scenario) {
                    (_, mocapfix::engine::validate::Scenario::Learned) => r.marker.clone(),
                    (Some(_), _) => format!("~{:.2} real", r.gap_s),
                    (None, _) => r.gap_s.to_string(),
                },
                r.n,
                r.unfilled,
                fmt(r.median_mm),
                fmt(r.p90_mm),
                fmt(r.rmse_mm)
            );
        }
        // The learned targets' own rows from the gap scenarios, for comparison: same posture
        // and PCA need the marker's other frames, so they can only fill gaps, not a marker
        // hidden in the whole recording.
        let targets: Vec<&str> = v
            .rows
            .iter()
            .filter(|r| r.scenario == mocapfix::engine::validate::Scenario::Learned)
            .map(|r| r.marker.as_str())
            .collect();
        let same: Vec<_> = v
            .rows
            .iter()
            .filter(|r| {
                r.scenario == mocapfix::engine::validate::Scenario::NonRigid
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
                outln!(
                    out,
                    "  {:<8} {:<18} {:>11} {:>9} {:>9} {:>9} {:>9} {:>9}",
                    "gap",
                    r.method,
                    format!("{} {}s", r.marker, r.gap_s),
                    r.n,
                    r.unfilled,
                    fmt(r.median_mm),
                    fmt(r.p90_mm),
                    fmt(r.rmse_mm)
                );
            }
        }
        for why in &v.skipped {
            outln!(out, "  not measured: {why}");
        }
        print_stdout(&out)?;
        results.push((file.display().to_string(), v));
        loaded.push((opened.recording, model));
    }
    // learned-donors: each file's target recovered from the other files (other people).
    if opts.methods.contains(&Method::LearnedDonors) {
        if loaded.len() < 2 {
            bail!("--methods learned-donors needs at least two files (the others are the donors)");
        }
        let mut out = String::from(
            "learned-donors: each file's target hidden, learned from the other files\n",
        );
        for (i, (rec, model)) in loaded.iter().enumerate() {
            let donors: Vec<&mocapfix::model::Recording> = loaded
                .iter()
                .enumerate()
                .filter(|(j, (_, m))| *j != i && m.name == model.name)
                .map(|(_, (r, _))| r)
                .collect();
            let rows =
                mocapfix::engine::validate::validate_learned_donors(rec, &donors, model, seed);
            for r in &rows {
                let fmt = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.2}"));
                outln!(
                    out,
                    "  {:<40} {:<8} n {:>7}  median {:>8} mm  p90 {:>8} mm",
                    results[i].0,
                    r.marker,
                    r.n,
                    fmt(r.median_mm),
                    fmt(r.p90_mm)
                );
            }
            results[i].1.rows.extend(rows);
        }
        print_stdout(&out)?;
    }
    if let Some(path) = json {
        let rows: Vec<FileRow> = results
            .iter()
            .flat_map(|(file, v)| {
                v.rows.iter().map(|row| FileRow {
                    file: file.clone(),
                    row,
                })
            })
            .collect();
        let text = serde_json::to_string_pretty(&serde_json::json!({ "rows": rows }))?;
        mocapfix::io::atomic::write_atomic(path, false, |w| w.write_all(text.as_bytes()))
            .with_context(|| format!("{}: cannot write", path.display()))?;
    }
    Ok(())
}
