//! The egui desktop application.
//!
//! This app is a first window: it opens the built-in demo (or the given files, loaded
//! off the UI thread), shows the recording's summary and a simple orthographic marker view
//! painted with egui, and plays it back. The wgpu 3D viewport, the timeline with coverage
//! strip and the stage panels replace the marker view in later work.
//!
//! Structure as in rerun: time state ([`TimeControl`]) lives outside the panels, and every
//! user action is a [`Command`] queued during the frame and handled once at its end.

mod view;

use crate::demo::{DemoConfig, generate};
use crate::io::{self, LoadOptions, Opened};
use crate::model::stats::{dead_markers, missing_fraction};
use crate::model::{MarkerIndex, MarkerModel};
use eframe::egui;
use std::path::PathBuf;
use std::sync::mpsc;

/// Seconds of demo recording the app opens with.
const DEMO_SECONDS: f64 = 60.0;

/// Opens the app window; returns when it is closed.
pub fn run(files: Vec<PathBuf>) -> anyhow::Result<()> {
    let options = eframe::NativeOptions {
        renderer: eframe::Renderer::Wgpu,
        viewport: egui::ViewportBuilder::default()
            .with_title("mocapfix")
            .with_inner_size([1280.0, 800.0]),
        ..Default::default()
    };
    eframe::run_native(
        "mocapfix",
        options,
        Box::new(move |_cc| Ok(Box::new(MocapApp::new(files)))),
    )
    .map_err(|e| anyhow::anyhow!("could not open the app window: {e}"))
}

/// Playback position and speed.
#[derive(Clone, Debug, PartialEq)]
pub struct TimeControl {
    pub frame: usize,
    pub playing: bool,
    pub speed: f64,
    /// Fractional frames carried between UI frames while playing.
    carry: f64,
}

impl Default for TimeControl {
    fn default() -> Self {
        TimeControl {
            frame: 0,
            playing: true,
            speed: 1.0,
            carry: 0.0,
        }
    }
}

impl TimeControl {
    /// Advances playback by `dt_s` of wall time, looping at the end.
    pub fn tick(&mut self, dt_s: f64, rate_hz: f64, frames: usize) {
        if !self.playing || frames == 0 {
            return;
        }
        self.carry += dt_s * self.speed * rate_hz;
        let whole = self.carry.floor();
        self.carry -= whole;
        self.frame = (self.frame + whole as usize) % frames;
    }

    pub fn step(&mut self, delta: i64, frames: usize) {
        if frames == 0 {
            return;
        }
        let f = (self.frame as i64 + delta).clamp(0, frames as i64 - 1);
        self.frame = f as usize;
        self.carry = 0.0;
    }
}

/// Everything a user can ask for, handled once per frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Command {
    TogglePlay,
    Step(i64),
    SetFrame(usize),
    SetSpeed(f64),
    OpenDialog,
    Open(Vec<PathBuf>),
    OpenDemo,
}

enum Loading {
    Idle,
    Busy(String, mpsc::Receiver<Result<Opened, String>>),
}

pub struct MocapApp {
    opened: Option<Opened>,
    time: TimeControl,
    view: view::ViewState,
    loading: Loading,
    dialog: Option<mpsc::Receiver<Vec<PathBuf>>>,
    notifications: Vec<String>,
    commands: Vec<Command>,
}

impl MocapApp {
    pub fn new(files: Vec<PathBuf>) -> Self {
        let mut app = MocapApp {
            opened: None,
            time: TimeControl::default(),
            view: view::ViewState::default(),
            loading: Loading::Idle,
            dialog: None,
            notifications: Vec::new(),
            commands: Vec::new(),
        };
        if files.is_empty() {
            app.commands.push(Command::OpenDemo);
        } else {
            app.commands.push(Command::Open(files));
        }
        app
    }

    fn start_loading(
        &mut self,
        label: String,
        job: impl FnOnce() -> Result<Opened, String> + Send + 'static,
    ) {
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(job());
        });
        self.loading = Loading::Busy(label, rx);
    }

    fn handle(&mut self, cmd: Command) {
        let frames = self.opened.as_ref().map_or(0, |o| o.recording.frames());
        match cmd {
            Command::TogglePlay => self.time.playing = !self.time.playing,
            Command::Step(d) => {
                self.time.playing = false;
                self.time.step(d, frames);
            }
            Command::SetFrame(f) => self.time.frame = f.min(frames.saturating_sub(1)),
            Command::SetSpeed(s) => self.time.speed = s.clamp(0.1, 4.0),
            Command::OpenDemo => self.start_loading("demo recording".into(), || {
                let demo = generate(&DemoConfig {
                    seconds: DEMO_SECONDS,
                    ..DemoConfig::default()
                });
                io::bind(demo.recording, Some(MarkerModel::audiomaze32()))
                    .map_err(|e| e.to_string())
            }),
            Command::Open(files) => {
                if files.len() > 1 {
                    self.notifications.push(format!(
                        "{} files given; this version shows the first",
                        files.len()
                    ));
                }
                if let Some(path) = files.into_iter().next() {
                    let label = path.display().to_string();
                    self.start_loading(label, move || {
                        io::open(&path, &LoadOptions::default(), None).map_err(|e| e.to_string())
                    });
                }
            }
            Command::OpenDialog => {
                let (tx, rx) = mpsc::channel();
                std::thread::spawn(move || {
                    let picked = pollster::block_on(
                        rfd::AsyncFileDialog::new()
                            .add_filter("motion capture", &["set", "c3d", "trc", "csv", "tsv"])
                            .pick_file(),
                    );
                    let _ = tx.send(
                        picked
                            .map(|f| vec![f.path().to_owned()])
                            .unwrap_or_default(),
                    );
                });
                self.dialog = Some(rx);
            }
        }
    }

    fn poll_background(&mut self) {
        if let Loading::Busy(_, rx) = &self.loading {
            match rx.try_recv() {
                Ok(Ok(opened)) => {
                    self.opened = Some(opened);
                    self.time = TimeControl::default();
                    self.view = view::ViewState::default();
                    self.loading = Loading::Idle;
                }
                Ok(Err(e)) => {
                    self.notifications.push(e);
                    self.loading = Loading::Idle;
                }
                Err(mpsc::TryRecvError::Empty) => {}
                Err(mpsc::TryRecvError::Disconnected) => {
                    self.notifications
                        .push("loading stopped unexpectedly".into());
                    self.loading = Loading::Idle;
                }
            }
        }
        if let Some(rx) = &self.dialog
            && let Ok(files) = rx.try_recv()
        {
            self.dialog = None;
            if !files.is_empty() {
                self.commands.push(Command::Open(files));
            }
        }
    }

    fn keyboard(&mut self, ctx: &egui::Context) {
        ctx.input(|i| {
            if i.key_pressed(egui::Key::Space) {
                self.commands.push(Command::TogglePlay);
            }
            if i.key_pressed(egui::Key::ArrowRight) {
                self.commands.push(Command::Step(1));
            }
            if i.key_pressed(egui::Key::ArrowLeft) {
                self.commands.push(Command::Step(-1));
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
        ui.horizontal(|ui| {
            if ui.button("Open…").clicked() {
                self.commands.push(Command::OpenDialog);
            }
            if ui
                .button("Demo")
                .on_hover_text("Open the built-in demo recording")
                .clicked()
            {
                self.commands.push(Command::OpenDemo);
            }
            ui.separator();
            if let Loading::Busy(label, _) = &self.loading {
                ui.spinner();
                ui.label(format!("loading {label}"));
            } else if let Some(o) = &self.opened {
                let name = o
                    .recording
                    .source
                    .path
                    .as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_else(|| "built-in demo".into());
                ui.label(name);
            }
        });
    }

    fn summary_ui(&self, ui: &mut egui::Ui) {
        let Some(o) = &self.opened else {
            ui.label("no recording");
            return;
        };
        let rec = &o.recording;
        let all: Vec<MarkerIndex> = (0..rec.markers()).map(MarkerIndex).collect();
        egui::Grid::new("summary").num_columns(2).show(ui, |ui| {
            ui.label("frames");
            ui.label(format!("{} at {} Hz", rec.frames(), rec.rate_hz()));
            ui.end_row();
            ui.label("duration");
            ui.label(format!("{:.1} s", rec.duration_s()));
            ui.end_row();
            ui.label("markers");
            ui.label(rec.markers().to_string());
            ui.end_row();
            ui.label("model");
            ui.label(o.model.as_ref().map_or("none".into(), |m| m.name.clone()));
            ui.end_row();
            ui.label("source units");
            ui.label(rec.source.units.symbol());
            ui.end_row();
            ui.label("up axis");
            ui.label(rec.source.up.map_or("unknown".into(), |u| u.up.to_string()));
            ui.end_row();
            ui.label("missing");
            ui.label(format!("{:.1} %", 100.0 * missing_fraction(rec, &all)));
            ui.end_row();
            let dead: Vec<String> = dead_markers(rec).iter().map(|m| m.to_string()).collect();
            ui.label("dead markers");
            ui.label(if dead.is_empty() {
                "none".into()
            } else {
                dead.join(", ")
            });
            ui.end_row();
        });
        ui.separator();
        ui.label(format!(
            "frame {} ({:.3} s)",
            self.time.frame + 1,
            self.time.frame as f64 / rec.rate_hz()
        ));
        if let Some(model) = &o.model {
            ui.separator();
            egui::ScrollArea::vertical().show(ui, |ui| {
                for (bi, body) in model.rigid_bodies.iter().enumerate() {
                    let present = body
                        .markers
                        .iter()
                        .filter(|&&m| rec.is_valid(self.time.frame, m))
                        .count();
                    ui.horizontal(|ui| {
                        let (dot, _) =
                            ui.allocate_exact_size(egui::vec2(12.0, 12.0), egui::Sense::hover());
                        ui.painter()
                            .circle_filled(dot.center(), 5.0, view::body_colour(bi));
                        ui.label(format!(
                            "{}: {present} of {} markers",
                            body.name,
                            body.markers.len()
                        ));
                    });
                }
            });
        }
    }

    fn timeline_ui(&mut self, ui: &mut egui::Ui) {
        let frames = self.opened.as_ref().map_or(0, |o| o.recording.frames());
        ui.horizontal(|ui| {
            let label = if self.time.playing { "Pause" } else { "Play" };
            if ui.button(label).clicked() {
                self.commands.push(Command::TogglePlay);
            }
            let mut speed = self.time.speed;
            if ui
                .add(
                    egui::Slider::new(&mut speed, 0.1..=4.0)
                        .logarithmic(true)
                        .text("speed"),
                )
                .changed()
            {
                self.commands.push(Command::SetSpeed(speed));
            }
            let mut frame = self.time.frame;
            ui.spacing_mut().slider_width = (ui.available_width() - 20.0).max(100.0);
            if frames > 0
                && ui
                    .add(egui::Slider::new(&mut frame, 0..=frames - 1).show_value(false))
                    .changed()
            {
                self.commands.push(Command::SetFrame(frame));
            }
        });
    }
}

impl eframe::App for MocapApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let ctx = ui.ctx().clone();
        self.poll_background();
        self.keyboard(&ctx);
        let dt = ctx.input(|i| i.stable_dt) as f64;
        if let Some(o) = &self.opened {
            self.time
                .tick(dt, o.recording.rate_hz(), o.recording.frames());
        }

        egui::Panel::top("top").show(ui, |ui| self.top_bar_ui(ui));
        egui::Panel::bottom("timeline").show(ui, |ui| self.timeline_ui(ui));
        egui::Panel::left("summary")
            .default_size(260.0)
            .show(ui, |ui| {
                self.summary_ui(ui);
                if !self.notifications.is_empty() {
                    ui.separator();
                    let mut dismiss = false;
                    for n in &self.notifications {
                        ui.colored_label(egui::Color32::from_rgb(230, 120, 90), n);
                    }
                    if ui.button("Dismiss").clicked() {
                        dismiss = true;
                    }
                    if dismiss {
                        self.notifications.clear();
                    }
                }
            });
        egui::CentralPanel::default().show(ui, |ui| match &self.opened {
            Some(o) => view::markers_ui(ui, &mut self.view, o, self.time.frame),
            None => {
                ui.centered_and_justified(|ui| {
                    ui.label("open a recording (EEGLAB .set, C3D, TRC, CSV) or drop one here")
                });
            }
        });

        for cmd in std::mem::take(&mut self.commands) {
            self.handle(cmd);
        }
        if self.time.playing || !matches!(self.loading, Loading::Idle) || self.dialog.is_some() {
            ctx.request_repaint();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_control_plays_loops_and_steps() {
        let mut t = TimeControl::default();
        t.tick(0.5, 100.0, 1000);
        assert_eq!(t.frame, 50);
        t.speed = 2.0;
        // 5 s at 2x is 1000 frames: a whole loop brings it back to frame 50.
        t.tick(5.0, 100.0, 1000);
        assert_eq!(t.frame, 50);
        t.tick(0.25, 100.0, 1000);
        assert_eq!(t.frame, 100);
        t.step(-100, 1000);
        assert_eq!(t.frame, 0);
        t.step(5000, 1000);
        assert_eq!(t.frame, 999);
        t.playing = false;
        t.tick(1.0, 100.0, 1000);
        assert_eq!(t.frame, 999);
    }
}
