//! The command line: `mocapfix [COMMAND]`. Without a command the desktop app opens on the
//! built-in demo recording. Each command's file parses nothing and prints what the library's
//! workflow returns; the arguments are defined here.

mod batch;
mod convert;
mod correct;
mod demo;
mod export;
mod info;
mod mat_tree;
mod validate;

use anyhow::{Result, bail};
use clap::{Args, Parser, Subcommand};
use mocapfix::engine::stage::Stage;
use mocapfix::engine::stages;
use mocapfix::io::{self, LoadOptions};
use mocapfix::model::{LengthUnit, MarkerModel};
use mocapfix::workflow::{self, Output};
use std::path::{Path, PathBuf};

/// `writeln!` into a String (which cannot fail).
macro_rules! outln {
    ($buf:expr, $($arg:tt)*) => {{
        use std::fmt::Write as _;
        let _ = writeln!($buf, $($arg)*);
    }};
}
pub(crate) use outln;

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
    /// Convert between formats (by extension)
    #[command(long_about = format!("Convert between formats, chosen by the output's extension ({})", io::extension_list(true)))]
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
    /// Correct recordings (rigid-body and non-rigid stages) and store the results
    #[command(long_about = correct_about())]
    Correct {
        /// Recordings (blocks of one subject), or folders (one per subject)
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        #[command(flatten)]
        load: LoadArgs,
        #[arg(long, default_value = "all", help = stages_help())]
        stages: String,
        #[command(flatten)]
        output: OutputArgs,
        /// Write the stage report as JSON here
        #[arg(long)]
        report: Option<PathBuf>,
        /// Save the networks the learned stage trains into this folder (BLOCK.MAP.safetensors, with the normalisation and the marker model beside)
        #[arg(long)]
        save_learned: Option<PathBuf>,
        #[command(flatten)]
        expected: ExpectedArgs,
    },
    /// Measure the correction methods' error by hiding measured samples and filling them
    Validate(validate::Args),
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
        view: workflow::export::MovieView,
        #[arg(long, default_value = "all", help = format!("What \"after\" is: the stages run in order up to this one ({}), a comma-separated list of stages, all, or none", stages::names()))]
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
        #[command(flatten)]
        output: OutputArgs,
        /// The study report, as JSON; a Markdown summary is written beside it (default: batch-report.json in the output folder, or in the study folder when in place)
        #[arg(long)]
        report: Option<PathBuf>,
        /// Redo blocks that are finished too
        #[arg(long)]
        force: bool,
        /// Run one phase of the study for a cluster (docs/slurm.md): map (per block), reduce (per study), apply (per block), report (gather the results); needs --work
        #[arg(long, requires = "work")]
        phase: Option<workflow::batch::Phase>,
        /// The folder the phases exchange their files in
        #[arg(long)]
        work: Option<PathBuf>,
        /// With map or apply: only this block (0-based, in study order; a job array's task id)
        #[arg(long, requires = "phase")]
        index: Option<usize>,
        /// Print the study's blocks and stop: per line its number (0-based, as --index), subject, file and output, tab-separated
        #[arg(long, conflicts_with_all = ["phase", "force", "report"])]
        list: bool,
        #[command(flatten)]
        expected: ExpectedArgs,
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

/// Where corrected blocks go.
#[derive(Args, Debug, Clone)]
pub struct OutputArgs {
    /// Store results back into the input files (.set: as EEG.etc.audiomaze.phaseSpaceCorrected beside the raw data; other formats: overwritten; a .bak is kept)
    #[arg(
        long,
        conflicts_with = "output_dir",
        required_unless_present = "output_dir"
    )]
    in_place: bool,
    /// Write results into this folder under the inputs' names (FOLDER/SUBJECT/NAME when the subjects are folders, and always for batch)
    #[arg(long)]
    output_dir: Option<PathBuf>,
    /// Overwrite without keeping NAME.bak
    #[arg(long)]
    no_backup: bool,
}

impl OutputArgs {
    fn output(&self) -> Output {
        match (&self.output_dir, self.in_place) {
            (Some(d), _) => Output::Dir(d.clone()),
            (None, _) => Output::InPlace,
        }
    }
}

/// The expected error of the fills (params.expected in a model file).
#[derive(Args, Debug, Clone, Default)]
pub struct ExpectedArgs {
    /// Do not estimate the expected error of the fills (it reruns the stages on the recording's own occlusion pattern; without it, replacements are not checked against it either)
    #[arg(long, conflicts_with = "max_expected_error_mm")]
    no_expected_error: bool,
    /// Leave fills whose expected error is above this missing (and keep the measurement where a replacement is), mm; the report says how many
    #[arg(long, value_name = "MM")]
    max_expected_error_mm: Option<f64>,
}

impl ExpectedArgs {
    fn overrides(&self) -> Result<mocapfix::model::ParamOverrides> {
        if let Some(x) = self.max_expected_error_mm
            && !(x.is_finite() && x > 0.0)
        {
            bail!("--max-expected-error-mm must be a positive number of mm, got {x}");
        }
        Ok(mocapfix::model::ParamOverrides {
            expected_enabled: self.no_expected_error.then_some(false),
            max_expected_error_mm: self.max_expected_error_mm,
        })
    }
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
fn stages_up_to(text: &str) -> Result<Vec<&'static Stage>> {
    let t = text.trim();
    if t == "none" {
        return Ok(Vec::new());
    }
    if let Some(last) = stages::find(t) {
        return Ok(stages::up_to(last));
    }
    stages::parse_list(t).map_err(|e| anyhow::anyhow!("--stage: {e}, or none (the file as it is)"))
}

/// `--stages`: a comma-separated list, or all.
fn plan(text: &str) -> Result<Vec<&'static Stage>> {
    stages::parse_list(text).map_err(|e| anyhow::anyhow!("--stages: {e}"))
}

/// The `--stages` help: every stage of the catalogue.
fn stages_help() -> String {
    format!(
        "Stages to run, comma-separated, in this order whatever the order given: {}, or all",
        stages::CATALOGUE
            .iter()
            .map(|s| format!("{} ({})", s.name, s.title))
            .collect::<Vec<_>>()
            .join("; ")
    )
}

/// `mocapfix correct --help`: what each stage does.
fn correct_about() -> String {
    let mut s = format!(
        "Correct recordings and store the results.\n\nFiles given together are the blocks of one subject. For the across-subject stage give one folder per subject: its recordings ({}, sorted by name; backups and NAME.truth.* skipped) are that subject's blocks.\n\nThe stages, in the order they run:",
        io::extension_list(false)
    );
    for st in stages::CATALOGUE {
        s += &format!(
            "\n\n{} ({} scope; parameters: {}): {}",
            st.name,
            st.shape().name(),
            st.params.join(", "),
            st.help
        );
    }
    s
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

    fn model(&self) -> Result<Option<MarkerModel>> {
        Ok(self.model.as_deref().map(io::load_model).transpose()?)
    }

    fn open(&self, path: &Path) -> Result<workflow::Block> {
        Ok(workflow::open(
            path,
            &self.options()?,
            self.model()?.as_ref(),
        )?)
    }
}

/// Set by the first Ctrl-C (SIGINT); the long commands' stages see it as a cancel.
static INTERRUPTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// The flag Ctrl-C sets, for options that take one.
pub fn interrupt_flag() -> &'static std::sync::atomic::AtomicBool {
    &INTERRUPTED
}

/// Whether the user pressed Ctrl-C.
pub fn interrupted() -> bool {
    INTERRUPTED.load(std::sync::atomic::Ordering::Relaxed)
}

/// Makes Ctrl-C a cancel: the first asks the stages to stop at their next check (every file
/// written so far is complete: writes are atomic), the second stops at once (still nothing
/// half-written under a file's name: an unfinished temporary is removed by the next run).
pub fn catch_interrupt() {
    let _ = ctrlc::set_handler(|| {
        if INTERRUPTED.swap(true, std::sync::atomic::Ordering::Relaxed) {
            eprintln!("\nmocapfix: interrupted again: stopping now");
            std::process::exit(130);
        }
        eprintln!("\nmocapfix: interrupted: stopping at the next check (Ctrl-C again to stop now)");
    });
}

/// A [`Control`](mocapfix::engine::stage::Control) that cancels on Ctrl-C and shows nothing.
pub(crate) struct Interruptible;

impl mocapfix::engine::stage::Control for Interruptible {
    fn progress(&self, _: f64, _: &str) {}
    fn cancelled(&self) -> bool {
        interrupted()
    }
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => mocapfix::app::run(Vec::new()),
        Some(Command::Open { files }) => mocapfix::app::run(files),
        Some(Command::Info { file, load, json }) => info::run(&file, &load, json),
        Some(Command::MatTree { file, json }) => mat_tree::run(&file, json),
        Some(Command::Convert {
            input,
            output,
            load,
            out_units,
            no_backup,
        }) => convert::run(&input, &output, &load, out_units, no_backup),
        Some(Command::Demo {
            output,
            seconds,
            seed,
            set_layout,
            dead,
        }) => demo::run(&output, seconds, seed, &set_layout, &dead),
        Some(Command::Correct {
            inputs,
            load,
            stages,
            output,
            report,
            save_learned,
            expected,
        }) => correct::run(&correct::Args {
            inputs,
            load,
            plan: plan(&stages)?,
            output: output.output(),
            report,
            backup: !output.no_backup,
            save_learned,
            overrides: expected.overrides()?,
        }),
        Some(Command::Validate(args)) => validate::run(&args),
        Some(Command::Batch {
            study,
            load,
            stages,
            jobs,
            output,
            report,
            force,
            phase,
            work,
            index,
            list,
            expected,
        }) => batch::run(&batch::Args {
            study,
            load,
            plan: plan(&stages)?,
            jobs,
            output: output.output(),
            report,
            backup: !output.no_backup,
            force,
            phase: phase.zip(work).map(|(p, w)| (p, w, index)),
            list,
            overrides: expected.overrides()?,
        }),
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
            let mut spec = workflow::export::MovieSpec::new(target);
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
            export::run(&file, &load, &stages_up_to(&stage)?, spec, camera.is_some())
        }
    }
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

/// Writes a JSON report atomically.
fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    use anyhow::Context;
    let text = serde_json::to_string_pretty(value)?;
    io::atomic::write_atomic(path, false, |w| w.write_all(text.as_bytes()))
        .with_context(|| format!("{}: cannot write", path.display()))
}
