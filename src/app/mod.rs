//! The egui desktop application.
//!
//! Structure as in rerun: time state ([`TimeControl`]) lives outside the timeline widget,
//! every user action is a [`Command`] queued during the frame and handled once at its end,
//! the 3D scene is drawn by `crate::render` (which knows nothing of egui), and every
//! algorithm is the engine's: the app loads, runs stages in a background [`jobs::Job`], and
//! shows what they did.

mod document;
mod jobs;
mod movie;
mod panels;
mod plot_raster;
pub mod time;
mod timeline;
mod viewport;

pub use document::{Document, Step};
pub use time::TimeControl;

use crate::demo::{DemoConfig, generate};
use crate::engine::stage::{BlockAt, Stage};
use crate::io::{self, LoadOptions, SaveOptions};
use crate::model::{MarkerIndex, MarkerModel, Params};
use crate::render::OrbitCamera;
use crate::render::scene::{self, Layer, SceneOptions};
use crate::workflow;
use eframe::egui;
use jobs::{Job, Poll};
use std::path::PathBuf;
use std::sync::mpsc;

/// Seconds of demo recording the app opens with.
pub const DEMO_SECONDS: f64 = 60.0;

/// Opens the app window; returns when it is closed.
pub fn run(files: Vec<PathBuf>) -> anyhow::Result<()> {
    let options = eframe::NativeOptions {
        renderer: eframe::Renderer::Wgpu,
        viewport: egui::ViewportBuilder::default()
            .with_title("mocapfix")
            .with_inner_size([1280.0, 800.0])
            .with_drag_and_drop(true),
        // Dithering costs a noise evaluation per pixel of every egui draw: on a software
        // renderer a measurable part of the frame; the UI's flat colours do not band.
        dithering: false,
        ..Default::default()
    };

    eframe::run_native(
        "mocapfix",
        options,
        Box::new(move |cc| Ok(Box::new(MocapApp::new(cc, files)))),
    )
    .map_err(|e| anyhow::anyhow!("could not open the app window: {e}"))
}

/// How the viewport shows the two compared steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ViewMode {
    /// The `after` step alone.
    After,
    /// `after` drawn over a ghost of `before`.
    Overlay,
    /// `before` left, `after` right, one camera.
    Split,
}

/// Everything a user can ask for, handled once per frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Command {
    TogglePlay,
    Step(i64),
    SetFrame(usize),
    SetSpeed(f64),
    SetLoop(Option<(usize, usize)>),
    OpenDialog,
    Open(Vec<PathBuf>),
    OpenDemo,
    /// Shows another open block.
    SetActive(usize),
    /// A model marker (0-based), or none.
    Select(Option<usize>),
    OrbitCamera(f32, f32),
    PanCamera(f32, f32),
    ZoomCamera(f32),
    ResetCamera,
    /// The camera follows the person (the centroid of the markers) or stays put.
    ToggleFollow,
    SetViewMode(ViewMode),
    SetCompare(usize, usize),
    RunStages(Vec<&'static Stage>),
    CancelJob,
    Undo,
    SetBodyMarkers(usize, Vec<MarkerIndex>),
    /// A non-rigid marker's two neighbours (index into the model's non-rigid list).
    SetNeighbours(usize, [MarkerIndex; 2]),
    /// While editing a body: a click on a marker adds it to the body or takes it out.
    SetEditingBody(Option<usize>),
    SetParams(Box<Params>),
    LoadModelDialog,
    SaveModelDialog,
    LoadModel(PathBuf),
    SaveModel(PathBuf),
    StoreCorrected,
    ExportDialog,
    Export(PathBuf),
    /// The frames-and-movie export dialog: shown or not.
    MovieDialog(bool),
    ChooseMoviePath,
    SetMoviePath(PathBuf),
    /// Export as the dialog says, in the background.
    ExportMovie,
    ToggleHelp,
    DismissNotifications,
}

/// Modifiers a shortcut needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mods {
    None,
    Shift,
    /// Ctrl, or Cmd on a Mac.
    Command,
    Any,
}

/// A key press and the command it gives.
type KeyBinding = (egui::Key, Mods, fn() -> Command);

/// A shortcut: the keys as the help page shows them, what it does, and the key presses that
/// give its command (none for mouse actions, which the viewport handles).
struct Shortcut {
    text: &'static str,
    what: &'static str,
    keys: &'static [KeyBinding],
}

/// Every keyboard and mouse shortcut: the key handler and the help page both read this.
const SHORTCUTS: &[Shortcut] = &[
    Shortcut {
        text: "Space",
        what: "play / pause",
        keys: &[(egui::Key::Space, Mods::Any, || Command::TogglePlay)],
    },
    Shortcut {
        text: "Left / Right",
        what: "one frame back / on (Shift: 10)",
        keys: &[
            (egui::Key::ArrowLeft, Mods::None, || Command::Step(-1)),
            (egui::Key::ArrowRight, Mods::None, || Command::Step(1)),
            (egui::Key::ArrowLeft, Mods::Shift, || Command::Step(-10)),
            (egui::Key::ArrowRight, Mods::Shift, || Command::Step(10)),
        ],
    },
    Shortcut {
        text: "Home / End",
        what: "first / last frame",
        keys: &[
            (egui::Key::Home, Mods::Any, || Command::SetFrame(0)),
            (egui::Key::End, Mods::Any, || Command::SetFrame(usize::MAX)),
        ],
    },
    Shortcut {
        text: "drag",
        what: "turn the camera",
        keys: &[],
    },
    Shortcut {
        text: "Shift+drag, right drag",
        what: "pan",
        keys: &[],
    },
    Shortcut {
        text: "wheel",
        what: "zoom",
        keys: &[],
    },
    Shortcut {
        text: "double-click, R",
        what: "reset the camera",
        keys: &[(egui::Key::R, Mods::None, || Command::ResetCamera)],
    },
    Shortcut {
        text: "F",
        what: "follow the person or stay put (panning stops following)",
        keys: &[(egui::Key::F, Mods::None, || Command::ToggleFollow)],
    },
    Shortcut {
        text: "click a marker",
        what: "select it (or, editing a body, add or remove it)",
        keys: &[],
    },
    Shortcut {
        text: "Esc",
        what: "clear the selection",
        keys: &[(egui::Key::Escape, Mods::Any, || Command::Select(None))],
    },
    Shortcut {
        text: "1 / 2 / 3",
        what: "corrected only / overlay / side by side",
        keys: &[
            (egui::Key::Num1, Mods::None, || {
                Command::SetViewMode(ViewMode::After)
            }),
            (egui::Key::Num2, Mods::None, || {
                Command::SetViewMode(ViewMode::Overlay)
            }),
            (egui::Key::Num3, Mods::None, || {
                Command::SetViewMode(ViewMode::Split)
            }),
        ],
    },
    Shortcut {
        text: "Ctrl+Z",
        what: "undo the last stage",
        keys: &[(egui::Key::Z, Mods::Command, || Command::Undo)],
    },
    Shortcut {
        text: "Ctrl+O",
        what: "open a file",
        keys: &[(egui::Key::O, Mods::Command, || Command::OpenDialog)],
    },
    Shortcut {
        text: "F1",
        what: "this help",
        keys: &[(egui::Key::F1, Mods::Any, || Command::ToggleHelp)],
    },
];

/// What the background job will give.
enum Work {
    Load(Job<Vec<Document>>),
    /// Per open block (in order), the steps of the run.
    Stages(Job<Vec<Vec<Step>>>),
    Movie(Job<workflow::export::ExportSummary>),
}

/// A message in the notification area.
#[derive(Clone, Debug, PartialEq)]
pub struct Notification {
    pub text: String,
    pub error: bool,
}

/// What is remembered between runs (eframe persistence).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Settings {
    pub recent: Vec<PathBuf>,
    pub view_mode: ViewMode,
    pub speed: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            recent: Vec::new(),
            view_mode: ViewMode::Overlay,
            speed: 1.0,
        }
    }
}

pub struct MocapApp {
    /// The open blocks (several files of one or more subjects), and the one shown.
    docs: Vec<Document>,
    active: usize,
    pub time: TimeControl,
    pub camera: OrbitCamera,
    pub follow: bool,
    pub selected: Option<MarkerIndex>,
    pub settings: Settings,
    pub notifications: Vec<Notification>,
    work: Option<Work>,
    dialog: Option<(DialogKind, mpsc::Receiver<Option<PathBuf>>)>,
    movie: movie::MovieDialog,
    commands: Vec<Command>,
    panels: panels::PanelState,
    timeline: timeline::TimelineState,
    gpu: bool,
    /// The 3D view's resolution relative to the screen: halved while playing when frames
    /// take longer than 1/30 s (a software renderer), full again when they are fast or
    /// playback stops.
    render_scale: f32,
    /// Smoothed wall time between UI frames while playing, s.
    frame_dt_s: f64,
    show_help: bool,
    /// `MOCAPFIX_FRAME_STATS=1`: frames per second written to stderr every 5 s (how the
    /// README's responsiveness number is measured).
    frame_stats: Option<(std::time::Instant, u32, f64)>,
    /// Fill the window behind the panels (they draw no fill of their own; see `ui`).
    background_fill: bool,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum DialogKind {
    Open,
    LoadModel,
    SaveModel,
    Export,
    Movie(movie::MovieFormat),
}

impl MocapApp {
    /// Paints the panels' colour behind them, for hosts that do not clear the window to
    /// `clear_color` (egui_kittest clears to transparent); costs a full-window fill.
    pub fn with_background_fill(mut self) -> Self {
        self.background_fill = true;
        self
    }

    pub fn new(cc: &eframe::CreationContext<'_>, files: Vec<PathBuf>) -> Self {
        let gpu = viewport::install_renderer(cc);
        let settings: Settings = cc
            .storage
            .and_then(|s| eframe::get_value(s, eframe::APP_KEY))
            .unwrap_or_default();
        let mut app = MocapApp {
            docs: Vec::new(),
            active: 0,
            time: TimeControl::at_speed(settings.speed),
            camera: OrbitCamera::default(),
            follow: true,
            selected: None,
            settings,
            notifications: Vec::new(),
            work: None,
            dialog: None,
            movie: movie::MovieDialog::default(),
            commands: Vec::new(),
            panels: panels::PanelState::default(),
            timeline: timeline::TimelineState::default(),
            gpu,
            render_scale: 1.0,
            frame_dt_s: 0.0,
            show_help: false,
            frame_stats: std::env::var_os("MOCAPFIX_FRAME_STATS")
                .map(|_| (std::time::Instant::now(), 0, 0.0)),
            background_fill: false,
        };
        if !gpu {
            app.notify_error("no wgpu renderer: the 3D view is off".into());
        }
        app.commands.push(if files.is_empty() {
            Command::OpenDemo
        } else {
            Command::Open(files)
        });
        app
    }

    /// The block shown.
    pub fn doc(&self) -> Option<&Document> {
        self.docs.get(self.active)
    }

    /// Every open block.
    pub fn blocks(&self) -> &[Document] {
        &self.docs
    }

    /// Whether a job (loading or a stage run) is under way.
    pub fn busy(&self) -> bool {
        self.work.is_some()
    }

    /// The movie dialog's time range (s) and image size, as typed into its fields (tests).
    pub fn set_movie_fields(&mut self, from_s: f64, to_s: f64, size_px: [u32; 2]) {
        (self.movie.from_s, self.movie.to_s, self.movie.size_px) = (from_s, to_s, size_px);
    }

    /// Worker threads still running, cancelled ones included (tests wait for them).
    pub fn background_workers(&self) -> usize {
        jobs::live_workers()
    }

    /// Marks the running job cancelled (its worker stops at its next check).
    fn cancel_work(&mut self) {
        match &self.work {
            Some(Work::Load(j)) => j.progress.cancel(),
            Some(Work::Stages(j)) => j.progress.cancel(),
            Some(Work::Movie(j)) => j.progress.cancel(),
            None => {}
        }
    }

    /// Queues a command as a click would (tests drive the app this way too).
    pub fn push(&mut self, cmd: Command) {
        self.commands.push(cmd);
    }

    fn notify(&mut self, text: String) {
        self.notifications.push(Notification { text, error: false });
    }

    fn notify_error(&mut self, text: String) {
        self.notifications.push(Notification { text, error: true });
    }

    fn frames(&self) -> usize {
        self.doc().map_or(0, |d| d.latest().rec.frames())
    }

    fn open_dialog(&mut self, kind: DialogKind) {
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let d = rfd::AsyncFileDialog::new();
            let picked = match kind {
                DialogKind::Open => pollster::block_on(
                    d.add_filter("motion capture", &io::extensions(false))
                        .pick_file(),
                ),
                DialogKind::LoadModel => {
                    pollster::block_on(d.add_filter("marker model", &["toml"]).pick_file())
                }
                DialogKind::SaveModel => pollster::block_on(
                    d.add_filter("marker model", &["toml"])
                        .set_file_name("model.toml")
                        .save_file(),
                ),
                DialogKind::Export => pollster::block_on(
                    io::Format::ALL
                        .into_iter()
                        .filter(|f| f.writable())
                        .fold(d, |d, f| d.add_filter(f.name(), f.extensions()))
                        .set_file_name("corrected.c3d")
                        .save_file(),
                ),
                DialogKind::Movie(f) => {
                    let d = d.set_file_name(f.default_name());
                    pollster::block_on(match f {
                        movie::MovieFormat::Mp4 => d.add_filter("MP4", &["mp4"]).save_file(),
                        movie::MovieFormat::Gif => d.add_filter("GIF", &["gif"]).save_file(),
                        // A folder that does not exist yet: named like a file.
                        movie::MovieFormat::Frames => d.save_file(),
                    })
                }
            };
            let _ = tx.send(picked.map(|f| f.path().to_owned()));
        });
        self.dialog = Some((kind, rx));
    }

    fn handle(&mut self, cmd: Command) {
        let frames = self.frames();
        if matches!(cmd, Command::Open(_) | Command::OpenDemo)
            && matches!(self.work, Some(Work::Stages(_) | Work::Movie(_)))
        {
            self.notify("a job is running; wait for it or cancel it first".into());
            return;
        }
        match cmd {
            Command::TogglePlay => self.time.playing = !self.time.playing,
            Command::Step(d) => {
                self.time.playing = false;
                self.time.step(d, frames);
            }
            Command::SetFrame(f) => self.time.frame = f.min(frames.saturating_sub(1)),
            Command::SetSpeed(s) => {
                self.time.set_speed(s);
                self.settings.speed = self.time.speed;
            }
            Command::SetLoop(r) => self.time.loop_range = r,
            Command::OpenDemo => {
                self.work = Some(Work::Load(Job::spawn("demo recording", |p| {
                    p.set(0.1, "generating");
                    let demo = generate(&DemoConfig {
                        seconds: DEMO_SECONDS,
                        ..DemoConfig::default()
                    });
                    let model = MarkerModel::audiomaze32();
                    let opened =
                        io::bind(demo.recording, Some(model.clone())).map_err(|e| e.to_string())?;
                    p.set(0.6, "preparing views");
                    Ok(vec![Document::new(
                        None,
                        "demo".into(),
                        None,
                        model,
                        opened.recording,
                    )])
                })));
            }
            Command::Open(files) => {
                // Folders are subjects, files the blocks of one subject: the command line's rule.
                let study = match workflow::study::from_inputs(&files) {
                    Ok(s) => s,
                    Err(e) => {
                        self.notify_error(e.to_string());
                        return;
                    }
                };
                for path in files.iter().rev() {
                    self.settings.recent.retain(|p| p != path);
                    self.settings.recent.insert(0, path.clone());
                }
                self.settings.recent.truncate(8);
                let label = match files.as_slice() {
                    [one] => one.display().to_string(),
                    many => format!("{} files", many.len()),
                };
                self.work = Some(Work::Load(Job::spawn(label, move |p| {
                    // The first file picks the model; the others are read with it.
                    let mut model: Option<MarkerModel> = None;
                    let list = study.blocks();
                    let mut docs = Vec::with_capacity(list.len());
                    for (i, &(s, _, path)) in list.iter().enumerate() {
                        if p.is_cancelled() {
                            return Err("cancelled".into());
                        }
                        p.set(
                            i as f64 / list.len() as f64,
                            &format!("reading {}", path.display()),
                        );
                        let block = workflow::open(path, &LoadOptions::default(), model.as_ref())
                            .map_err(|e| e.to_string())?;
                        let m = block.model().map_err(|e| e.to_string())?.clone();
                        let rec = block.recording.clone();
                        docs.push(Document::new(
                            Some(path.to_owned()),
                            study.subjects[s].name.clone(),
                            Some(block),
                            m.clone(),
                            rec,
                        ));
                        model = Some(m);
                    }
                    Ok(docs)
                })));
            }
            Command::SetActive(i) => {
                if i < self.docs.len() {
                    self.active = i;
                    self.selected = None;
                    self.time.frame = self.time.frame.min(self.frames().saturating_sub(1));
                }
            }
            Command::OpenDialog => self.open_dialog(DialogKind::Open),
            Command::LoadModelDialog => self.open_dialog(DialogKind::LoadModel),
            Command::SaveModelDialog => self.open_dialog(DialogKind::SaveModel),
            Command::ExportDialog => self.open_dialog(DialogKind::Export),
            Command::Select(m) => {
                let m = m.map(MarkerIndex);
                if let (Some(bi), Some(mk), Some(doc)) = (self.panels.editing_body, m, self.doc())
                    && let Some(body) = doc.model.rigid_bodies.get(bi)
                {
                    let mut markers = body.markers.clone();
                    match markers.iter().position(|&x| x == mk) {
                        Some(i) => {
                            markers.remove(i);
                        }
                        None => markers.push(mk),
                    }
                    self.commands.push(Command::SetBodyMarkers(bi, markers));
                }
                self.selected = m;
            }
            Command::OrbitCamera(dy, dp) => self.camera.orbit(dy, dp),
            Command::PanCamera(dx, dy) => {
                self.follow = false;
                self.camera.pan(dx, dy);
            }
            Command::ToggleFollow => {
                self.follow = !self.follow;
                self.reset_camera();
            }
            Command::ZoomCamera(f) => self.camera.zoom(f),
            Command::ResetCamera => self.reset_camera(),
            Command::SetViewMode(v) => self.settings.view_mode = v,
            Command::SetCompare(a, b) => {
                // Every block has the same history (stages run over all of them).
                for doc in &mut self.docs {
                    let last = doc.history.len() - 1;
                    doc.before = a.min(last);
                    doc.after = b.min(last);
                }
            }
            Command::RunStages(stages) => self.run_stages(stages),
            Command::CancelJob => {
                if let Some(w) = self.work.take() {
                    let label = match &w {
                        Work::Load(j) => {
                            j.progress.cancel();
                            j.label.clone()
                        }
                        Work::Stages(j) => {
                            j.progress.cancel();
                            j.label.clone()
                        }
                        // The export stops at its next frame and removes what it wrote.
                        Work::Movie(j) => {
                            j.progress.cancel();
                            j.label.clone()
                        }
                    };
                    self.notify(format!("cancelled: {label}"));
                }
            }
            Command::Undo if self.work.is_some() => {
                self.notify("a job is running; wait for it or cancel it".into());
            }
            Command::Undo => {
                let labels: Vec<String> = self.docs.iter_mut().filter_map(|d| d.undo()).collect();
                if let Some(label) = labels.first() {
                    self.notify(format!("undone: {label}"));
                }
            }
            Command::SetBodyMarkers(bi, markers) => self.set_body_markers(bi, markers),
            Command::SetNeighbours(ni, pair) => {
                let r = self.edit_model(|m| {
                    if let Some(n) = m.non_rigid.get_mut(ni) {
                        n.neighbours = pair;
                    }
                });
                match r {
                    Ok(()) => self.panels.neighbour_errors.remove(&ni),
                    Err(e) => self.panels.neighbour_errors.insert(ni, e),
                };
            }
            Command::SetEditingBody(b) => self.panels.editing_body = b,
            Command::SetParams(p) => {
                self.panels.params_error = self.edit_model(|m| m.params = *p).err();
            }
            Command::LoadModel(path) => match std::fs::read_to_string(&path)
                .map_err(|e| e.to_string())
                .and_then(|t| MarkerModel::from_toml(&t).map_err(|e| e.to_string()))
            {
                Ok(m) => match self.doc().map(|d| d.latest().rec.markers()) {
                    Some(n) if n == m.marker_count => {
                        self.set_model(m);
                        self.panels.reset_texts();
                        self.notify(format!("model loaded from {}", path.display()));
                    }
                    Some(n) => self.notify_error(format!(
                        "{}: the model has {} markers, the recording {n}",
                        path.display(),
                        m.marker_count
                    )),
                    None => {}
                },
                Err(e) => self.notify_error(format!("{}: {e}", path.display())),
            },
            Command::SaveModel(path) => {
                if let Some(doc) = self.doc() {
                    let text = doc.model.to_toml();
                    match io::atomic::write_atomic(&path, true, |w| w.write_all(text.as_bytes())) {
                        Ok(()) => self.notify(format!("model saved to {}", path.display())),
                        Err(e) => self.notify_error(format!("{}: {e}", path.display())),
                    }
                }
            }
            Command::StoreCorrected => self.store_corrected(),
            Command::Export(path) => {
                if let Some(doc) = self.doc() {
                    let step = &doc.history[doc.after];
                    let opts = SaveOptions {
                        units: step.rec.source.units,
                        backup: true,
                    };
                    match io::save(&step.rec, &path, &opts) {
                        Ok(()) => {
                            self.notify(format!("{} written to {}", step.label, path.display()))
                        }
                        Err(e) => self.notify_error(e.to_string()),
                    }
                }
            }
            Command::MovieDialog(open) => {
                if open && !self.movie.open {
                    // Offer the loop range, else the ten seconds from here.
                    if let Some(d) = self.doc() {
                        let rec = &d.latest().rec;
                        let rate = rec.rate_hz();
                        let duration = rec.frames() as f64 / rate;
                        let (a, b) = match self.time.loop_range {
                            Some((a, b)) => (a as f64 / rate, b as f64 / rate),
                            None => {
                                let t = self.time.frame as f64 / rate;
                                (t, (t + 10.0).min(duration))
                            }
                        };
                        (self.movie.from_s, self.movie.to_s) = (a, b);
                    }
                }
                self.movie.open = open;
            }
            Command::ChooseMoviePath => self.open_dialog(DialogKind::Movie(self.movie.format)),
            Command::SetMoviePath(path) => self.movie.path = Some(path),
            Command::ExportMovie => self.export_movie(),
            Command::ToggleHelp => self.show_help = !self.show_help,
            Command::DismissNotifications => self.notifications.clear(),
        }
    }

    /// The marker model of every open block (they are corrected together).
    fn set_model(&mut self, m: MarkerModel) {
        for doc in &mut self.docs {
            doc.model = m.clone();
        }
    }

    fn reset_camera(&mut self) {
        self.camera = match (
            self.follow,
            self.person_centre(),
            self.doc().and_then(|d| d.room_mm),
        ) {
            (true, Some(c), _) => OrbitCamera {
                target_mm: c,
                ..OrbitCamera::default()
            },
            (_, _, Some((lo, hi))) => OrbitCamera::framing(lo, hi),
            _ => OrbitCamera::default(),
        };
    }

    /// The centroid of the shown markers in this frame (z-up, mm).
    fn person_centre(&self) -> Option<glam::Vec3> {
        let doc = self.doc()?;
        let rec = &doc.history[doc.after].rec;
        let f = self.time.frame.min(rec.frames().checked_sub(1)?);
        scene::person_centre(rec, f, doc.up)
    }

    fn set_body_markers(&mut self, bi: usize, markers: Vec<MarkerIndex>) {
        let r = self.edit_model(|m| {
            if let Some(body) = m.rigid_bodies.get_mut(bi) {
                body.markers = markers;
            }
        });
        match r {
            Ok(()) => self.panels.body_errors.remove(&bi),
            Err(e) => self.panels.body_errors.insert(bi, e),
        };
    }

    /// Changes the model of every open block, if the changed model passes the same checks
    /// as a model file; otherwise leaves it and returns why.
    fn edit_model(&mut self, change: impl FnOnce(&mut MarkerModel)) -> Result<(), String> {
        let Some(mut candidate) = self.doc().map(|d| d.model.clone()) else {
            return Ok(());
        };
        change(&mut candidate);
        let checked = MarkerModel::from_toml(&candidate.to_toml()).map_err(|e| e.to_string())?;
        self.set_model(checked);
        self.panels.reset_texts();
        Ok(())
    }

    /// Runs stages over every open block, grouped into subjects by folder (the between-block
    /// stage needs a subject's blocks together, the across-subject stage the subjects).
    fn run_stages(&mut self, stages: Vec<&'static Stage>) {
        if self.work.is_some() {
            self.notify("a job is running; wait for it or cancel it".into());
            return;
        }
        let Some(model) = self.doc().map(|d| d.model.clone()) else {
            return;
        };
        // Where each open block sits in the study (subject, block within it), in order.
        let mut names: Vec<String> = Vec::new();
        let mut at = Vec::with_capacity(self.docs.len());
        let mut subjects: Vec<Vec<std::sync::Arc<crate::model::Recording>>> = Vec::new();
        for doc in &self.docs {
            let s = match names.iter().position(|n| *n == doc.subject) {
                Some(s) => s,
                None => {
                    names.push(doc.subject.clone());
                    subjects.push(Vec::new());
                    names.len() - 1
                }
            };
            at.push(BlockAt::new(s, subjects[s].len()));
            subjects[s].push(doc.latest().rec.clone());
        }
        let label = match stages.as_slice() {
            [one] => format!("stage {}", one.name),
            _ => "all stages".into(),
        };
        self.work = Some(Work::Stages(Job::spawn(label, move |p| {
            let mut recs: Vec<Vec<crate::model::Recording>> = subjects
                .iter()
                .map(|s| s.iter().map(|r| (**r).clone()).collect())
                .collect();
            let mut steps: Vec<Vec<Step>> = at.iter().map(|_| Vec::new()).collect();
            // One step of the history per stage, each its share of the progress bar.
            let n = stages.len();
            for (i, stage) in stages.into_iter().enumerate() {
                let share = crate::engine::stage::Share {
                    outer: p,
                    prefix: &format!("{} of {n}", i + 1),
                    lo: i as f64 / n as f64,
                    width: 1.0 / n as f64,
                };
                let report =
                    crate::engine::expected::run_estimated(&mut recs, &model, &[stage], &share)
                        .map_err(|e| format!("{}: {e}", stage.name))?;
                // The stage and its expected-error pass, which is part of running it.
                let seconds = report.timing.iter().map(|c| c.seconds).sum::<f64>()
                    + report.expected.as_ref().map_or(0.0, |e| e.seconds);
                let peak = crate::workflow::report::StudyReport::stages_peak_rss_bytes(&report);
                let report = std::sync::Arc::new(report);
                for (d, &a) in at.iter().enumerate() {
                    steps[d].push(
                        Step::new(
                            stage.name.to_owned(),
                            Some(stage),
                            recs[a.subject][a.block].clone(),
                            Some((report.clone(), a)),
                            seconds,
                        )
                        .with_peak(peak),
                    );
                }
            }
            p.set(1.0, "done");
            Ok(steps)
        })));
    }

    /// Stores the last step of every open block into the file it came from.
    /// Starts the export the movie dialog describes, with the 3D view's camera.
    fn export_movie(&mut self) {
        if self.busy() {
            self.notify("a job is running; wait for it or cancel it".into());
            return;
        }
        let Some(doc) = self.doc() else {
            return;
        };
        let d = &self.movie;
        let rec = &doc.latest().rec;
        if let Some(p) = d.problem(rec.frames() as f64 / rec.rate_hz()) {
            self.notify_error(format!("export: {p}"));
            return;
        }
        let Some(path) = d.path.clone() else {
            return;
        };
        let mut spec = workflow::export::MovieSpec::new(d.format.target(path.clone()));
        spec.from_s = d.from_s;
        spec.to_s = Some(d.to_s);
        spec.fps = d.fps;
        spec.size_px = d.size_px;
        spec.view = d.view;
        spec.caption = d.caption;
        spec.legend = d.legend;
        spec.camera = self.camera;
        spec.follow = self.follow;
        let (before, after) = (&doc.history[doc.before], &doc.history[doc.after]);
        let (before_rec, after_rec) = (before.rec.clone(), after.rec.clone());
        let (before_label, after_label) = (before.label.clone(), after.label.clone());
        let (model, up, source) = (doc.model.clone(), doc.up, doc.name());
        let label = format!("exporting {}", path.display());
        self.movie.open = false;
        self.work = Some(Work::Movie(Job::spawn(label, move |p| {
            let input = workflow::export::MovieInput {
                source,
                before: &before_rec,
                before_label,
                after: &after_rec,
                after_label,
                model: &model,
                up,
            };
            workflow::export::export_movie(&input, &spec, None, &mut |k, n| {
                p.set(k as f64 / n as f64, &format!("frame {k} of {n}"));
                !p.is_cancelled()
            })
            .map_err(|e| e.to_string())
        })));
    }

    fn store_corrected(&mut self) {
        if self.docs.first().is_none_or(|d| d.history.len() < 2) {
            self.notify_error("nothing to store: run a stage first".into());
            return;
        }
        let mut notes = Vec::new();
        for doc in &mut self.docs {
            let stages: Vec<&Stage> = doc.history.iter().filter_map(|s| s.stage).collect();
            let info = workflow::store::correction_info(&doc.model, &stages);
            let rec = doc.latest().rec.clone();
            let Some(block) = doc.block.as_mut() else {
                notes.push(Notification {
                    text: "the demo has no file to store into: use Export…".into(),
                    error: true,
                });
                continue;
            };
            let target = block.path.clone();
            notes.push(
                match workflow::store::store_block(
                    block,
                    std::borrow::Cow::Borrowed(&rec),
                    &target,
                    &info,
                    true,
                ) {
                    Ok((path, note)) => Notification {
                        text: format!(
                            "stored into {} (backup kept){}",
                            path.display(),
                            note.map(|n| format!("; {n}")).unwrap_or_default()
                        ),
                        error: false,
                    },
                    Err(e) => Notification {
                        text: e.to_string(),
                        error: true,
                    },
                },
            );
        }
        self.notifications.extend(notes);
    }

    fn poll_background(&mut self) {
        match self.work.as_ref() {
            Some(Work::Load(job)) => match job.poll() {
                Poll::Running => {}
                Poll::Done(r) => {
                    self.work = None;
                    match r {
                        Ok(docs) => {
                            self.docs = docs;
                            self.active = 0;
                            self.time = TimeControl::at_speed(self.settings.speed);
                            self.selected = None;
                            self.panels = panels::PanelState::default();
                            self.reset_camera();
                        }
                        Err(e) => self.notify_error(e),
                    }
                }
            },
            Some(Work::Stages(job)) => match job.poll() {
                Poll::Running => {}
                Poll::Done(r) => {
                    self.work = None;
                    match r {
                        Ok(steps) => {
                            let summary: Vec<String> = steps
                                .first()
                                .into_iter()
                                .flatten()
                                .map(|s| format!("{} ({})", s.label, s.cost()))
                                .collect();
                            for (doc, steps) in self.docs.iter_mut().zip(steps) {
                                doc.push(steps);
                            }
                            self.notify(format!("ran {}", summary.join(", ")));
                        }
                        Err(e) => self.notify_error(e),
                    }
                }
            },
            Some(Work::Movie(job)) => match job.poll() {
                Poll::Running => {}
                Poll::Done(r) => {
                    self.work = None;
                    match r {
                        Ok(done) => self.notify(format!(
                            "wrote {} ({} frames in {:.1} s, {:.1} frames per second)",
                            done.path.display(),
                            done.frames,
                            done.seconds,
                            done.frames_per_s
                        )),
                        Err(e) => self.notify_error(e),
                    }
                }
            },
            None => {}
        }
        if let Some((kind, rx)) = &self.dialog
            && let Ok(picked) = rx.try_recv()
        {
            let kind = *kind;
            self.dialog = None;
            if let Some(path) = picked {
                self.commands.push(match kind {
                    DialogKind::Open => Command::Open(vec![path]),
                    DialogKind::LoadModel => Command::LoadModel(path),
                    DialogKind::SaveModel => Command::SaveModel(path),
                    DialogKind::Export => Command::Export(path),
                    DialogKind::Movie(_) => Command::SetMoviePath(path),
                });
            }
        }
    }

    fn keyboard(&mut self, ctx: &egui::Context) {
        if ctx.egui_wants_keyboard_input() {
            return;
        }
        ctx.input(|i| {
            for shortcut in SHORTCUTS {
                for &(key, mods, command) in shortcut.keys {
                    let held = match mods {
                        Mods::None => !i.modifiers.shift && !i.modifiers.command,
                        Mods::Shift => i.modifiers.shift,
                        Mods::Command => i.modifiers.command,
                        Mods::Any => true,
                    };
                    if held && i.key_pressed(key) {
                        self.commands.push(command());
                    }
                }
            }
        });
        let dropped: Vec<PathBuf> = ctx.input(|i| {
            i.raw
                .dropped_files
                .iter()
                .map(|f| f.path().to_owned())
                .filter(|p| !p.as_os_str().is_empty())
                .collect()
        });
        if !dropped.is_empty() {
            self.commands.push(Command::Open(dropped));
        }
    }

    fn top_bar_ui(&mut self, ui: &mut egui::Ui) {
        egui::MenuBar::new().ui(ui, |ui| {
            ui.menu_button("File", |ui| {
                if ui.button("Open…").clicked() {
                    self.commands.push(Command::OpenDialog);
                    ui.close();
                }
                if ui.button("Open the demo").clicked() {
                    self.commands.push(Command::OpenDemo);
                    ui.close();
                }
                ui.menu_button("Recent", |ui| {
                    if self.settings.recent.is_empty() {
                        ui.label("none yet");
                    }
                    for p in self.settings.recent.clone() {
                        if ui.button(p.display().to_string()).clicked() {
                            self.commands.push(Command::Open(vec![p]));
                            ui.close();
                        }
                    }
                });
                ui.separator();
                if ui
                    .button("Store the correction into the file")
                    .on_hover_text("A .set gains phaseSpaceCorrected, everything else kept; other formats are rewritten; a .bak is kept")
                    .clicked()
                {
                    self.commands.push(Command::StoreCorrected);
                    ui.close();
                }
                if ui.button("Export…").clicked() {
                    self.commands.push(Command::ExportDialog);
                    ui.close();
                }
                if ui
                    .button("Export frames or a movie…")
                    .on_hover_text("MP4, GIF or PNG frames of the 3D view over a time range, before and after")
                    .clicked()
                {
                    self.commands.push(Command::MovieDialog(true));
                    ui.close();
                }
            });
            ui.menu_button("View", |ui| {
                for (mode, label) in [
                    (ViewMode::After, "corrected only (1)"),
                    (ViewMode::Overlay, "overlay: before ghosted (2)"),
                    (ViewMode::Split, "side by side (3)"),
                ] {
                    if ui.radio(self.settings.view_mode == mode, label).clicked() {
                        self.commands.push(Command::SetViewMode(mode));
                        ui.close();
                    }
                }
                ui.separator();
                if ui.checkbox(&mut self.follow.clone(), "follow the person (F)").clicked() {
                    self.commands.push(Command::ToggleFollow);
                    ui.close();
                }
                if ui.button("Reset camera (R)").clicked() {
                    self.commands.push(Command::ResetCamera);
                    ui.close();
                }
            });
            if ui.button("Help (F1)").clicked() {
                self.commands.push(Command::ToggleHelp);
            }
            ui.separator();
            match &self.work {
                Some(Work::Load(j)) => {
                    ui.spinner();
                    ui.label(format!("loading {}: {}", j.label, j.progress.message()));
                    if ui.button("Cancel").clicked() {
                        self.commands.push(Command::CancelJob);
                    }
                }
                Some(Work::Stages(j)) => {
                    self.commands.extend(job_progress_ui(ui, &j.label, &j.progress));
                }
                Some(Work::Movie(j)) => {
                    self.commands.extend(job_progress_ui(ui, &j.label, &j.progress));
                }
                None => match self.docs.len() {
                    0 => {}
                    1 => {
                        ui.label(self.docs[0].name());
                    }
                    n => {
                        let mut active = self.active;
                        egui::ComboBox::from_id_salt("block")
                            .selected_text(self.docs[self.active].short_name())
                            .show_ui(ui, |ui| {
                                for (i, d) in self.docs.iter().enumerate() {
                                    ui.selectable_value(&mut active, i, d.short_name());
                                }
                            });
                        if active != self.active {
                            self.commands.push(Command::SetActive(active));
                        }
                        let subjects: std::collections::BTreeSet<&str> =
                            self.docs.iter().map(|d| d.subject.as_str()).collect();
                        ui.label(format!("{n} blocks of {} subjects", subjects.len()));
                    }
                },
            }
        });
    }

    fn notifications_ui(&mut self, ui: &mut egui::Ui) {
        if self.notifications.is_empty() {
            return;
        }
        ui.horizontal_wrapped(|ui| {
            if let Some(n) = self.notifications.last() {
                let colour = if n.error {
                    egui::Color32::from_rgb(240, 120, 100)
                } else {
                    egui::Color32::from_rgb(150, 210, 150)
                };
                ui.colored_label(colour, &n.text);
            }
            if self.notifications.len() > 1 {
                ui.label(format!("(+{} earlier)", self.notifications.len() - 1))
                    .on_hover_text(
                        self.notifications
                            .iter()
                            .map(|n| n.text.as_str())
                            .collect::<Vec<_>>()
                            .join("\n"),
                    );
            }
            if ui.small_button("Dismiss").clicked() {
                self.commands.push(Command::DismissNotifications);
            }
        });
    }

    fn help_ui(&mut self, ctx: &egui::Context) {
        let mut open = self.show_help;
        egui::Window::new("Keyboard and mouse")
            .open(&mut open)
            .resizable(false)
            .show(ctx, |ui| {
                egui::Grid::new("help")
                    .num_columns(2)
                    .striped(true)
                    .show(ui, |ui| {
                        for (k, what) in SHORTCUTS.iter().map(|s| (s.text, s.what)) {
                            ui.monospace(k);
                            ui.label(what);
                            ui.end_row();
                        }
                    });
            });
        if open != self.show_help {
            self.commands.push(Command::ToggleHelp);
        }
    }

    fn central_ui(&mut self, ui: &mut egui::Ui) {
        let Some(doc) = self.docs.get(self.active) else {
            ui.centered_and_justified(|ui| {
                ui.label(if self.busy() {
                    "loading…"
                } else {
                    "open a recording (EEGLAB .set, C3D, TRC, CSV) or drop one here"
                })
            });
            return;
        };
        let frame = self.time.frame;
        let opts = SceneOptions {
            up: doc.up,
            room_mm: doc.room_mm,
            selected: self.selected,
            ..Default::default()
        };
        let (before, after) = (&doc.history[doc.before], &doc.history[doc.after]);
        let poses_after = doc
            .fitter
            .poses(&after.rec, frame.min(after.rec.frames().saturating_sub(1)));
        let pickable = |rec: &crate::model::Recording| -> Vec<(usize, glam::Vec3)> {
            (0..rec.markers())
                .filter_map(|m| {
                    let p =
                        rec.position_mm(frame.min(rec.frames().saturating_sub(1)), MarkerIndex(m))?;
                    Some((m, scene::to_z_up(p, doc.up)))
                })
                .collect()
        };
        let mut cmds = Vec::new();
        match self.settings.view_mode {
            ViewMode::After | ViewMode::Overlay => {
                let mut layers = Vec::new();
                if self.settings.view_mode == ViewMode::Overlay && doc.before != doc.after {
                    layers.push(Layer {
                        rec: &before.rec,
                        world_from_body: &[],
                        ghost: true,
                    });
                }
                layers.push(Layer {
                    rec: &after.rec,
                    world_from_body: &poses_after,
                    ghost: false,
                });
                let s = scene::build(&layers, Some(&doc.model), frame, &opts);
                let title = if layers.len() == 2 {
                    format!("{} over {} (ghost)", after.label, before.label)
                } else {
                    after.label.clone()
                };
                cmds.extend(viewport::viewport_ui(
                    ui,
                    0,
                    s,
                    &self.camera,
                    &pickable(&after.rec),
                    Some(&title),
                    self.gpu.then_some(self.render_scale),
                ));
            }
            ViewMode::Split => {
                // The gap between the two views (the panel itself draws no fill).
                ui.painter()
                    .rect_filled(ui.max_rect(), 0.0, ui.visuals().panel_fill);
                let poses_before = doc.fitter.poses(
                    &before.rec,
                    frame.min(before.rec.frames().saturating_sub(1)),
                );
                let half = egui::vec2((ui.available_width() - 4.0) / 2.0, ui.available_height());
                ui.horizontal(|ui| {
                    for (view, step, poses) in
                        [(1u64, before, &poses_before), (2u64, after, &poses_after)]
                    {
                        ui.allocate_ui(half, |ui| {
                            let layers = [Layer {
                                rec: &step.rec,
                                world_from_body: poses,
                                ghost: false,
                            }];
                            let s = scene::build(&layers, Some(&doc.model), frame, &opts);
                            cmds.extend(viewport::viewport_ui(
                                ui,
                                view,
                                s,
                                &self.camera,
                                &pickable(&step.rec),
                                Some(&step.label),
                                self.gpu.then_some(self.render_scale),
                            ));
                        });
                    }
                });
            }
        }
        self.commands.extend(cmds);
    }
}

impl eframe::App for MocapApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let ctx = ui.ctx().clone();
        let (frames_loaded, playing) = (self.frames(), self.time.playing);
        let ui_start = std::time::Instant::now();
        if let Some((since, n, ui_s)) = &mut self.frame_stats {
            *n += 1;
            let s = since.elapsed().as_secs_f64();
            if s >= 5.0 {
                eprintln!(
                    "frame stats: {:.1} frames per second over {s:.1} s, {:.1} ms per frame in the app's UI code ({frames_loaded} frames loaded, playing: {playing})",
                    *n as f64 / s,
                    1000.0 * *ui_s / *n as f64,
                );
                *since = std::time::Instant::now();
                *n = 0;
                *ui_s = 0.0;
            }
        }
        self.poll_background();
        self.keyboard(&ctx);
        let dt = ctx.input(|i| i.stable_dt) as f64;
        let wall_dt = ctx.input(|i| i.unstable_dt) as f64;
        if self.time.playing {
            self.frame_dt_s = 0.9 * self.frame_dt_s + 0.1 * wall_dt;
            if self.frame_dt_s > 1.0 / 30.0 {
                self.render_scale = 0.5;
            } else if self.frame_dt_s < 1.0 / 60.0 {
                self.render_scale = 1.0;
            }
        } else {
            self.render_scale = 1.0;
        }
        if let Some(d) = self.doc() {
            let rec = &d.latest().rec;
            self.time.tick(dt.min(0.25), rec.rate_hz(), rec.frames());
        }
        if self.follow
            && let Some(c) = self.person_centre()
        {
            self.camera.target_mm = self.camera.target_mm.lerp(c, 0.2);
        }

        // No panel fills: the window is cleared to the panel colour (`clear_color`), and
        // on a software rasteriser each full-area fill costs milliseconds (measured: an
        // hour playing with a marker's plots shown, 21 -> 34 fps without them).
        let pframe = egui::Frame::side_top_panel(ui.style()).fill(egui::Color32::TRANSPARENT);
        if self.background_fill {
            let rect = ctx.content_rect();
            ctx.layer_painter(egui::LayerId::background()).rect_filled(
                rect,
                0.0,
                ui.visuals().panel_fill,
            );
        }
        egui::Panel::top("top").frame(pframe).show(ui, |ui| {
            self.top_bar_ui(ui);
            self.notifications_ui(ui);
        });
        egui::Panel::bottom("timeline")
            .frame(pframe)
            .resizable(true)
            .default_size(300.0)
            .min_size(290.0)
            .show(ui, |ui| {
                let cmds = timeline::timeline_ui(
                    ui,
                    &mut self.timeline,
                    &self.time,
                    self.docs.get(self.active),
                    self.selected,
                );
                self.commands.extend(cmds);
            });
        let busy = self.busy();
        egui::Panel::left("panels")
            .frame(pframe)
            .resizable(true)
            .default_size(330.0)
            .max_size(460.0)
            .show(ui, |ui| {
                let cmds = panels::panels_ui(
                    ui,
                    &mut self.panels,
                    self.docs.get(self.active),
                    &self.time,
                    self.selected,
                    busy,
                );
                self.commands.extend(cmds);
            });
        // No panel fill under the 3D view: it covers the whole area (one full-area fill less
        // per frame for a software rasteriser).
        egui::CentralPanel::default()
            .frame(egui::Frame::NONE)
            .show(ui, |ui| self.central_ui(ui));
        self.help_ui(&ctx);
        if let Some(d) = self.doc() {
            let rec = &d.latest().rec;
            let rate = rec.rate_hz();
            let duration = rec.frames() as f64 / rate;
            let range = self
                .time
                .loop_range
                .map(|(a, b)| (a as f64 / rate, b as f64 / rate));
            let busy = self.busy();
            let cmds = movie::movie_dialog_ui(&ctx, &mut self.movie, duration, range, busy);
            self.commands.extend(cmds);
        }

        for cmd in std::mem::take(&mut self.commands) {
            self.handle(cmd);
        }
        if self.time.playing || self.work.is_some() || self.dialog.is_some() {
            ctx.request_repaint();
        }
        if let Some((_, _, ui_s)) = &mut self.frame_stats {
            *ui_s += ui_start.elapsed().as_secs_f64();
        }
    }

    /// Closing the window cancels the running job and waits (a few seconds at most) for the
    /// workers to stop: an export holds a graphics device that must be released before the
    /// process ends.
    fn on_exit(&mut self) {
        self.cancel_work();
        jobs::wait_for_workers(std::time::Duration::from_secs(10));
    }

    /// The panels' colour: the panels draw no fill of their own.
    fn clear_color(&self, visuals: &egui::Visuals) -> [f32; 4] {
        visuals.panel_fill.to_normalized_gamma_f32()
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        eframe::set_value(storage, eframe::APP_KEY, &self.settings);
    }
}

/// A running job's progress bar and its cancel button.
fn job_progress_ui(ui: &mut egui::Ui, label: &str, progress: &jobs::Progress) -> Option<Command> {
    ui.spinner();
    ui.add(
        egui::ProgressBar::new(progress.fraction())
            .desired_width(160.0)
            .text(format!("{label}: {}", progress.message())),
    );
    ui.button("Cancel").clicked().then_some(Command::CancelJob)
}
