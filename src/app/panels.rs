//! The side panels: the recording, the selected marker, the marker model (rigid bodies
//! edited as 1-based lists or by clicking markers), the stage parameters, running stages,
//! the history of results and the report of the step shown. Each returns commands; none
//! changes the document itself.

use super::time::TimeControl;
use super::{Command, Document};
use crate::engine::run::RunReport;
use crate::engine::stage::{BlockAt, Section};
use crate::engine::stages::CATALOGUE;
use crate::model::MarkerIndex;
use crate::model::index::{format_list, parse_list};
use crate::model::marker_model::GapMethod;
use crate::render::scene::body_colour;
use eframe::egui;
use std::collections::HashMap;

/// The side panel's pages.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Page {
    /// The recording, the selected marker, running stages and their reports.
    #[default]
    Correct,
    /// The marker model and the stage parameters.
    Model,
}

#[derive(Default)]
pub struct PanelState {
    pub page: Page,
    /// The rigid body whose markers a click in the viewport adds or removes.
    pub editing_body: Option<usize>,
    /// Text being typed per body (1-based list); absent = show the model's.
    body_texts: HashMap<usize, String>,
    pub body_errors: HashMap<usize, String>,
    neighbour_texts: HashMap<usize, String>,
    pub neighbour_errors: HashMap<usize, String>,
    pub params_error: Option<String>,
}

impl PanelState {
    /// Shows the model's lists again (after the model changed).
    pub fn reset_texts(&mut self) {
        self.body_texts.clear();
        self.neighbour_texts.clear();
    }
}

fn colour(c: [u8; 3]) -> egui::Color32 {
    egui::Color32::from_rgb(c[0], c[1], c[2])
}

pub fn panels_ui(
    ui: &mut egui::Ui,
    state: &mut PanelState,
    doc: Option<&Document>,
    time: &TimeControl,
    selected: Option<MarkerIndex>,
    busy: bool,
) -> Vec<Command> {
    let mut cmds = Vec::new();
    let Some(doc) = doc else {
        ui.label("no recording");
        return cmds;
    };
    ui.horizontal(|ui| {
        ui.selectable_value(&mut state.page, Page::Correct, "Correct");
        ui.selectable_value(&mut state.page, Page::Model, "Model and parameters");
    });
    ui.separator();
    egui::ScrollArea::vertical().show(ui, |ui| match state.page {
        Page::Correct => {
            egui::CollapsingHeader::new("Recording")
                .default_open(true)
                .show(ui, |ui| recording_ui(ui, doc));
            egui::CollapsingHeader::new("Selected marker")
                .default_open(true)
                .show(ui, |ui| selection_ui(ui, doc, time.frame, selected));
            egui::CollapsingHeader::new("Stages")
                .default_open(true)
                .show(ui, |ui| stages_ui(ui, doc, busy, &mut cmds));
            egui::CollapsingHeader::new("Report")
                .default_open(true)
                .show(ui, |ui| report_ui(ui, doc));
        }
        Page::Model => {
            egui::CollapsingHeader::new("Marker model")
                .default_open(true)
                .show(ui, |ui| model_ui(ui, state, doc, &mut cmds));
            egui::CollapsingHeader::new("Parameters")
                .default_open(true)
                .show(ui, |ui| params_ui(ui, state, doc, &mut cmds));
        }
    });
    cmds
}

fn recording_ui(ui: &mut egui::Ui, doc: &Document) {
    let rec = &doc.history[0].rec;
    egui::Grid::new("recording").num_columns(2).show(ui, |ui| {
        for (k, v) in [
            ("file", doc.name()),
            (
                "frames",
                format!("{} at {} Hz", rec.frames(), rec.rate_hz()),
            ),
            ("duration", format!("{:.1} s", rec.duration_s())),
            ("markers", rec.markers().to_string()),
            ("model", doc.model.name.clone()),
            ("up axis", doc.up.to_string()),
            (
                "missing",
                format!("{:.1} % of samples", 100.0 * doc.missing_share),
            ),
            ("dead", {
                let d: Vec<String> = doc
                    .dead
                    .iter()
                    .map(|m| format!("{m} {}", doc.model.label(*m)))
                    .collect();
                if d.is_empty() {
                    "none".into()
                } else {
                    d.join(", ")
                }
            }),
        ] {
            ui.label(k);
            ui.label(v);
            ui.end_row();
        }
    });
}

fn selection_ui(ui: &mut egui::Ui, doc: &Document, frame: usize, selected: Option<MarkerIndex>) {
    let Some(m) = selected else {
        ui.label("click a marker in the 3D view");
        return;
    };
    let body = doc
        .model
        .body_of(m)
        .map(|b| doc.model.rigid_bodies[b].name.clone())
        .or_else(|| {
            doc.model
                .non_rigid
                .iter()
                .any(|n| n.marker == m)
                .then(|| "non-rigid".to_string())
        })
        .unwrap_or_else(|| "none".into());
    egui::Grid::new("selection").num_columns(2).show(ui, |ui| {
        ui.label("marker");
        ui.strong(format!("{m} {}", doc.model.label(m)));
        ui.end_row();
        ui.label("body");
        ui.label(body);
        ui.end_row();
        for (what, step) in [("before", doc.before), ("after", doc.after)] {
            let s = &doc.history[step];
            let f = frame.min(s.rec.frames().saturating_sub(1));
            ui.label(format!("{what} ({})", s.label));
            let value = s
                .rec
                .position_mm(f, m)
                .map(|p| format!("{:.1}, {:.1}, {:.1} mm", p[0], p[1], p[2]))
                .unwrap_or_else(|| "no position".into());
            ui.label(value);
            ui.end_row();
            ui.label("");
            ui.label(s.rec.provenance(f, m).to_string());
            ui.end_row();
        }
    });
}

fn stages_ui(ui: &mut egui::Ui, doc: &Document, busy: bool, cmds: &mut Vec<Command>) {
    ui.add_enabled_ui(!busy, |ui| {
        ui.horizontal_wrapped(|ui| {
            if ui
                .button("Run all")
                .on_hover_text("every stage in order, each kept as a step of the history")
                .clicked()
            {
                cmds.push(Command::RunStages(CATALOGUE.to_vec()));
            }
            for &stage in CATALOGUE {
                if ui.button(stage.name).on_hover_text(stage.title).clicked() {
                    cmds.push(Command::RunStages(vec![stage]));
                }
            }
        });
    });
    ui.separator();
    ui.label("history: compare any two steps");
    egui::Grid::new("history").num_columns(4).show(ui, |ui| {
        ui.label("");
        ui.label("before");
        ui.label("after");
        ui.label("");
        ui.end_row();
        for (i, step) in doc.history.iter().enumerate() {
            ui.label(&step.label);
            if ui.radio(doc.before == i, "").clicked() {
                cmds.push(Command::SetCompare(i, doc.after));
            }
            if ui.radio(doc.after == i, "").clicked() {
                cmds.push(Command::SetCompare(doc.before, i));
            }
            ui.label(if i == 0 {
                String::new()
            } else {
                format!("{:.2} s", step.seconds)
            });
            ui.end_row();
        }
    });
    if ui
        .add_enabled(
            doc.history.len() > 1 && !busy,
            egui::Button::new("Undo the last stage"),
        )
        .clicked()
    {
        cmds.push(Command::Undo);
    }
}

fn report_ui(ui: &mut egui::Ui, doc: &Document) {
    let step = &doc.history[doc.after];
    let Some((report, at)) = &step.report else {
        ui.label("run a stage to see what it did");
        return;
    };
    ui.label(format!("{} ({})", step.label, step.cost()));
    stage_report_ui(ui, report, *at);
}

/// One stage's report for the block `at`: the tables and lines the command line prints.
pub fn stage_report_ui(ui: &mut egui::Ui, report: &RunReport, at: BlockAt) {
    let sections = report.sections(at);
    if sections.is_empty() {
        ui.label("nothing to do for this block");
    }
    for (key, secs) in sections {
        for (i, section) in secs.iter().enumerate() {
            match section {
                Section::Line(l) => {
                    ui.label(l);
                }
                // In a horizontal scroll area: a wide table does not widen the panel.
                Section::Table(t) => {
                    egui::ScrollArea::horizontal()
                        .id_salt((key, i, "scroll"))
                        .show(ui, |ui| {
                            egui::Grid::new((key, i))
                                .striped(true)
                                .num_columns(t.header.len())
                                .show(ui, |ui| {
                                    for h in &t.header {
                                        ui.strong(h);
                                    }
                                    ui.end_row();
                                    for row in &t.rows {
                                        for (c, cell) in row.cells.iter().enumerate() {
                                            match row.body.filter(|_| c == 0) {
                                                Some(b) => {
                                                    ui.colored_label(colour(body_colour(b)), cell)
                                                }
                                                None => ui.label(cell),
                                            };
                                        }
                                        ui.end_row();
                                    }
                                });
                        });
                }
            }
        }
    }
}

fn model_ui(ui: &mut egui::Ui, state: &mut PanelState, doc: &Document, cmds: &mut Vec<Command>) {
    ui.label("rigid bodies: 1-based marker lists (\"8-11, 21, 27\")");
    for (bi, body) in doc.model.rigid_bodies.iter().enumerate() {
        ui.horizontal(|ui| {
            let (dot, _) = ui.allocate_exact_size(egui::vec2(12.0, 12.0), egui::Sense::hover());
            ui.painter()
                .circle_filled(dot.center(), 5.0, colour(body_colour(bi)));
            ui.label(&body.name);
            let text = state
                .body_texts
                .entry(bi)
                .or_insert_with(|| format_list(&body.markers));
            let r = ui.add(
                egui::TextEdit::singleline(text)
                    .desired_width(120.0)
                    .id_salt(("body", bi)),
            );
            if r.lost_focus() || (r.changed() && ui.input(|i| i.key_pressed(egui::Key::Enter))) {
                match parse_list(text) {
                    Ok(list) if list != body.markers => {
                        cmds.push(Command::SetBodyMarkers(bi, list))
                    }
                    Ok(_) => {
                        state.body_errors.remove(&bi);
                    }
                    Err(e) => {
                        state.body_errors.insert(bi, e);
                    }
                }
            }
            let editing = state.editing_body == Some(bi);
            if ui
                .selectable_label(editing, "pick")
                .on_hover_text("click markers in the 3D view to add or remove them")
                .clicked()
            {
                cmds.push(Command::SetEditingBody((!editing).then_some(bi)));
            }
        });
        if let Some(e) = state.body_errors.get(&bi) {
            ui.colored_label(egui::Color32::from_rgb(240, 120, 100), e);
        }
    }
    ui.separator();
    ui.label("non-rigid markers: the two neighbours of the distance check (1-based)");
    for (ni, n) in doc.model.non_rigid.iter().enumerate() {
        ui.horizontal(|ui| {
            ui.label(format!("{} {}", n.marker, doc.model.label(n.marker)));
            let text = state
                .neighbour_texts
                .entry(ni)
                .or_insert_with(|| format_list(&n.neighbours));
            let r = ui.add(
                egui::TextEdit::singleline(text)
                    .desired_width(80.0)
                    .id_salt(("neighbours", ni)),
            );
            if r.lost_focus() {
                match parse_list(text) {
                    Ok(list) if list.len() == 2 => {
                        if list != n.neighbours {
                            cmds.push(Command::SetNeighbours(ni, [list[0], list[1]]));
                        }
                        state.neighbour_errors.remove(&ni);
                    }
                    Ok(list) => {
                        state
                            .neighbour_errors
                            .insert(ni, format!("two markers, not {}", list.len()));
                    }
                    Err(e) => {
                        state.neighbour_errors.insert(ni, e);
                    }
                }
            }
        });
        if let Some(e) = state.neighbour_errors.get(&ni) {
            ui.colored_label(egui::Color32::from_rgb(240, 120, 100), e);
        }
    }
    if !doc.model.mirrors.is_empty() {
        ui.separator();
        ui.label("mirror maps (learned stage)");
        for m in &doc.model.mirrors {
            ui.label(format!(
                "{}: {} from {}",
                m.name,
                doc.model.label(m.target.1),
                doc.model.label(m.target.0)
            ));
        }
    }
    ui.horizontal(|ui| {
        if ui.button("Load model…").clicked() {
            cmds.push(Command::LoadModelDialog);
        }
        if ui.button("Save model…").clicked() {
            cmds.push(Command::SaveModelDialog);
        }
    });
}

fn params_ui(ui: &mut egui::Ui, state: &mut PanelState, doc: &Document, cmds: &mut Vec<Command>) {
    let mut p = doc.model.params.clone();
    let before = p.clone();
    egui::Grid::new("params").num_columns(2).show(ui, |ui| {
        let num = |ui: &mut egui::Ui,
                   label: &str,
                   v: &mut f64,
                   range: std::ops::RangeInclusive<f64>,
                   speed: f64| {
            ui.label(label);
            ui.add(egui::DragValue::new(v).range(range).speed(speed));
            ui.end_row();
        };
        num(
            ui,
            "rigid: longest gap bridged, s",
            &mut p.rigid.max_gap_s,
            0.0..=10.0,
            0.01,
        );
        num(
            ui,
            "rigid: outlier residual, mm",
            &mut p.rigid.outlier_residual_mm,
            1.0..=500.0,
            1.0,
        );
        num(
            ui,
            "rigid: dead below, share of frames",
            &mut p.rigid.dead_fraction,
            0.0..=1.0,
            0.01,
        );
        num(
            ui,
            "distance: outlier factor",
            &mut p.distance.outlier_factor,
            1.0..=10.0,
            0.05,
        );
        num(
            ui,
            "distance: spline gap, s",
            &mut p.distance.max_spline_gap_s,
            0.0..=10.0,
            0.01,
        );
        num(
            ui,
            "posture: bad above z",
            &mut p.posture.z_bad,
            0.1..=10.0,
            0.05,
        );
        num(
            ui,
            "posture: good percentile",
            &mut p.posture.good_percentile,
            1.0..=100.0,
            0.5,
        );
        num(
            ui,
            "learned: keep percentile",
            &mut p.learned.keep_percentile,
            1.0..=100.0,
            0.5,
        );
        ui.label("rigid: gap method");
        egui::ComboBox::from_id_salt("gap method")
            .selected_text(format!("{:?}", p.rigid.gap_method).to_lowercase())
            .show_ui(ui, |ui| {
                for g in [GapMethod::Pose, GapMethod::Spline, GapMethod::Pchip] {
                    ui.selectable_value(
                        &mut p.rigid.gap_method,
                        g,
                        format!("{g:?}").to_lowercase(),
                    );
                }
            });
        ui.end_row();
        ui.label("posture: neighbours");
        ui.add(egui::DragValue::new(&mut p.posture.max_neighbours).range(1..=1000));
        ui.end_row();
        ui.label("learned: networks");
        ui.add(egui::DragValue::new(&mut p.learned.ensemble).range(1..=16));
        ui.end_row();
    });
    if p != before {
        cmds.push(Command::SetParams(Box::new(p)));
    }
    if let Some(e) = &state.params_error {
        ui.colored_label(egui::Color32::from_rgb(240, 120, 100), e);
    }
    if ui.button("Reset to the reference defaults").clicked() {
        state.params_error = None;
        cmds.push(Command::SetParams(Box::default()));
    }
}
