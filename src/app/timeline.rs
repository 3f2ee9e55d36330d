//! The timeline: transport (play, speed, stepping, loop range), the coverage strip (markers
//! x time, reduced per column when the document is built, so an hour draws as fast as a
//! minute) which is also the scrub bar, and the plot of the selected marker before and
//! after with level of detail.

use super::plot_raster::{self, Bounds, Series};
use super::time::{MAX_SPEED, MIN_SPEED, TimeControl};
use super::{Command, Document};
use crate::model::MarkerIndex;
use crate::model::stats::{Coverage, envelope};
use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotImage, PlotPoints, VLine};
use std::sync::Arc;

/// Points per line in the plot at most (two per bucket).
const PLOT_BUCKETS: usize = 500;

#[derive(Default)]
pub struct TimelineState {
    /// The coverage texture and the coverage it shows.
    texture: Option<(usize, egui::TextureHandle)>,
    /// The plot's visible time range (s), from its last frame.
    plot_range_s: Option<(f64, f64)>,
    plot_marker: Option<MarkerIndex>,
    /// The plotted lines and filled spans, kept until the steps, marker or range change
    /// (recomputing them walks every frame in the range).
    plot_cache: Option<(PlotKey, PlotData)>,
    position_raster: RasterSlot,
    speed_raster: RasterSlot,
}

/// The plot's axes, named as in the legend, and their colours.
const AXES: [(&str, egui::Color32); 3] = [
    ("x", egui::Color32::from_rgb(230, 90, 90)),
    ("y", egui::Color32::from_rgb(90, 200, 90)),
    ("z", egui::Color32::from_rgb(100, 140, 240)),
];

/// The plots' ids (their memory holds the legend's switched-off series).
const POSITION_PLOT: &str = "mocapfix marker plot";
const SPEED_PLOT: &str = "mocapfix speed plot";

/// The filled spans' shade.
const SPAN_COLOUR: egui::Color32 = egui::Color32::from_rgba_premultiplied(13, 24, 38, 40);

/// What one drawn image shows: the data, the compare mode, which series the legend left
/// visible, its size in pixels and the plot units it covers.
#[derive(Clone, Debug, PartialEq)]
struct RasterKey {
    data: PlotKey,
    compare: bool,
    visible: Vec<bool>,
    size_px: [usize; 2],
    bounds: Bounds,
}

/// A plot's lines drawn into a texture (see `plot_raster`), redrawn only when what it
/// shows changes, so playing only moves the cursor line.
#[derive(Default)]
struct RasterSlot {
    drawn: Option<RasterKey>,
    texture: Option<egui::TextureHandle>,
}

impl RasterSlot {
    /// Adds the image of `series` (legend name, series) and an entry per series to the
    /// legend; series the legend has switched off are left out of the image.
    fn draw(
        &mut self,
        plot: &mut egui_plot::PlotUi<'_>,
        plot_id: egui::Id,
        data: PlotKey,
        compare: bool,
        series: &[(String, Series<'_>)],
        spans: &[(f64, f64)],
    ) {
        let ctx = plot.ctx().clone();
        let hidden = egui_plot::PlotMemory::load(&ctx, plot_id)
            .map(|m| m.hidden_items)
            .unwrap_or_default();
        let visible: Vec<bool> = series
            .iter()
            .map(|(name, _)| !hidden.contains(&egui_plot::ItemId::new(name)))
            .collect();
        for (name, s) in series {
            // Empty lines: legend entries only (`PlotUi::line` would drop them).
            plot.add(
                Line::new(name.clone(), PlotPoints::from(Vec::<[f64; 2]>::new())).color(s.colour),
            );
        }
        let shown: Vec<Series<'_>> = series
            .iter()
            .zip(&visible)
            .filter(|(_, v)| **v)
            .map(|((_, s), _)| *s)
            .collect();
        // Bounds of every series, shown or not, so switching one off does not rescale.
        let all: Vec<Series<'_>> = series.iter().map(|(_, s)| *s).collect();
        let Some(bounds) = Bounds::of(&all) else {
            return;
        };
        // As many pixels as the image covers on screen (this frame's transform, which the
        // previous frame's bounds set), never more than the plot's area (the first frame's
        // transform comes from default bounds).
        let transform = plot.transform();
        let [dx, dy] = transform.dpos_dvalue();
        let area = transform.frame().size();
        let ppp = ctx.pixels_per_point() as f64;
        let [w, h] = bounds.size();
        let side = |units: f64, per: f64, area: f32| {
            let cap = ((area as f64 * ppp).ceil() as usize).clamp(1, plot_raster::MAX_SIDE_PX);
            ((units * per.abs() * ppp).round().max(1.0) as usize).min(cap)
        };
        let key = RasterKey {
            data,
            compare,
            visible,
            size_px: [side(w, dx, area.x), side(h, dy, area.y)],
            bounds,
        };
        if self.drawn.as_ref() != Some(&key) || self.texture.is_none() {
            let image = plot_raster::raster(&shown, spans, SPAN_COLOUR, bounds, key.size_px);
            match &mut self.texture {
                Some(t) => t.set(image, egui::TextureOptions::LINEAR),
                None => {
                    self.texture =
                        Some(ctx.load_texture("plot lines", image, egui::TextureOptions::LINEAR))
                }
            }
            self.drawn = Some(key);
        }
        if let Some(t) = &self.texture {
            let [cx, cy] = bounds.centre();
            let size = egui::vec2(w as f32, h as f32);
            let centre = egui_plot::PlotPoint::new(cx, cy);
            plot.image(PlotImage::new("", t.id(), centre, size).allow_hover(false));
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct PlotKey {
    before: usize,
    after: usize,
    marker: MarkerIndex,
    lo: usize,
    hi: usize,
}

/// Per axis: runs of points before and after; and the filled spans (frames).
struct PlotData {
    before: [Vec<Vec<[f64; 2]>>; 3],
    after: [Vec<Vec<[f64; 2]>>; 3],
    /// Speed (mm/s), before and after.
    speed: [Vec<Vec<[f64; 2]>>; 2],
    spans: Vec<(usize, usize)>,
}

pub fn coverage_colour(c: Coverage) -> egui::Color32 {
    match c {
        Coverage::Measured => egui::Color32::from_rgb(52, 74, 60),
        Coverage::Filled => egui::Color32::from_rgb(80, 150, 240),
        Coverage::Outlier => egui::Color32::from_rgb(240, 160, 60),
        Coverage::Missing => egui::Color32::from_rgb(200, 60, 60),
    }
}

pub fn timeline_ui(
    ui: &mut egui::Ui,
    state: &mut TimelineState,
    time: &TimeControl,
    doc: Option<&Document>,
    selected: Option<MarkerIndex>,
) -> Vec<Command> {
    let mut cmds = Vec::new();
    let Some(doc) = doc else {
        return cmds;
    };
    let after = &doc.history[doc.after];
    let (frames, rate) = (after.rec.frames(), after.rec.rate_hz());
    transport_ui(ui, time, frames, rate, &mut cmds);
    coverage_ui(ui, state, time, doc, &mut cmds);
    plot_ui(ui, state, time, doc, selected);
    cmds
}

fn transport_ui(
    ui: &mut egui::Ui,
    time: &TimeControl,
    frames: usize,
    rate: f64,
    cmds: &mut Vec<Command>,
) {
    ui.horizontal(|ui| {
        // The transport buttons give the keyboard focus back at once: a focused button
        // would also take Space and Enter, and Space already toggles playback.
        let play = ui
            .button(if time.playing { "Pause" } else { "Play" })
            .on_hover_text("Space");
        if play.clicked() {
            cmds.push(Command::TogglePlay);
        }
        play.surrender_focus();
        let back = ui.button("<").on_hover_text("one frame back (Left)");
        if back.clicked() {
            cmds.push(Command::Step(-1));
        }
        back.surrender_focus();
        let on = ui.button(">").on_hover_text("one frame on (Right)");
        if on.clicked() {
            cmds.push(Command::Step(1));
        }
        on.surrender_focus();
        let mut speed = time.speed;
        if ui
            .add(
                egui::Slider::new(&mut speed, MIN_SPEED..=MAX_SPEED)
                    .logarithmic(true)
                    .text("speed")
                    .fixed_decimals(1),
            )
            .changed()
        {
            cmds.push(Command::SetSpeed(speed));
        }
        ui.separator();
        ui.monospace(format!(
            "frame {} / {}   {:.3} s",
            time.frame + 1,
            frames,
            time.frame as f64 / rate
        ));
        ui.separator();
        let (a, b) = time.loop_range.unwrap_or((0, frames.saturating_sub(1)));
        if ui.button("loop from here").clicked() {
            cmds.push(Command::SetLoop(Some((time.frame, b.max(time.frame + 1)))));
        }
        if ui.button("loop to here").clicked() {
            cmds.push(Command::SetLoop(Some((
                a.min(time.frame.saturating_sub(1)),
                time.frame,
            ))));
        }
        if time.loop_range.is_some() {
            ui.label(format!(
                "loop {:.2}-{:.2} s",
                a as f64 / rate,
                b as f64 / rate
            ));
            if ui.button("no loop").clicked() {
                cmds.push(Command::SetLoop(None));
            }
        }
    });
}

fn coverage_ui(
    ui: &mut egui::Ui,
    state: &mut TimelineState,
    time: &TimeControl,
    doc: &Document,
    cmds: &mut Vec<Command>,
) {
    let step = &doc.history[doc.after];
    let key = Arc::as_ptr(&step.coverage) as usize;
    let markers = step.rec.markers().max(1);
    let columns = step.coverage.len() / markers;
    if state.texture.as_ref().is_none_or(|(k, _)| *k != key) && columns > 0 {
        let pixels: Vec<egui::Color32> = (0..markers)
            .flat_map(|m| (0..columns).map(move |c| (m, c)))
            .map(|(m, c)| coverage_colour(step.coverage[m * columns + c]))
            .collect();
        let image = egui::ColorImage::new([columns, markers], pixels);
        let tex = ui
            .ctx()
            .load_texture("coverage", image, egui::TextureOptions::NEAREST);
        state.texture = Some((key, tex));
    }
    let height = (markers as f32 * 2.0).clamp(40.0, 80.0);
    let (rect, response) = ui.allocate_exact_size(
        egui::vec2(ui.available_width(), height),
        egui::Sense::click_and_drag(),
    );
    response.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Slider, true, "coverage strip"));
    if let Some((_, tex)) = &state.texture {
        ui.painter().image(
            tex.id(),
            rect,
            egui::Rect::from_min_max(egui::pos2(0.0, 0.0), egui::pos2(1.0, 1.0)),
            egui::Color32::WHITE,
        );
    }
    let frames = step.rec.frames().max(1);
    let x_of = |f: usize| rect.left() + rect.width() * f as f32 / frames as f32;
    if let Some((a, b)) = time.loop_range {
        let r = egui::Rect::from_x_y_ranges(x_of(a)..=x_of(b + 1), rect.y_range());
        ui.painter().rect_stroke(
            r,
            0.0,
            egui::Stroke::new(1.0, egui::Color32::from_gray(230)),
            egui::StrokeKind::Inside,
        );
    }
    let x = x_of(time.frame);
    ui.painter().line_segment(
        [egui::pos2(x, rect.top()), egui::pos2(x, rect.bottom())],
        egui::Stroke::new(2.0, egui::Color32::WHITE),
    );
    if (response.dragged() || response.clicked())
        && let Some(p) = response.interact_pointer_pos()
    {
        let f =
            ((p.x - rect.left()) / rect.width() * frames as f32).clamp(0.0, frames as f32 - 1.0);
        cmds.push(Command::SetFrame(f as usize));
    }
    response.on_hover_text(format!(
        "coverage of {}: markers top (1) to bottom ({}); green measured, blue filled, orange outlier, red missing; click or drag to scrub",
        step.label, markers
    ));
}

fn plot_ui(
    ui: &mut egui::Ui,
    state: &mut TimelineState,
    time: &TimeControl,
    doc: &Document,
    selected: Option<MarkerIndex>,
) {
    let Some(m) = selected else {
        ui.label("select a marker to plot its x, y, z before and after");
        return;
    };
    if state.plot_marker != Some(m) {
        state.plot_marker = Some(m);
        state.plot_range_s = None;
    }
    let (before, after) = (&doc.history[doc.before], &doc.history[doc.after]);
    let rate = after.rec.rate_hz();
    let frames = after.rec.frames();
    let (t0, t1) = state.plot_range_s.unwrap_or((0.0, frames as f64 / rate));
    let lo = ((t0 * rate).floor().max(0.0) as usize).min(frames);
    let hi = (((t1 * rate).ceil().max(0.0) as usize) + 1).min(frames);
    let key = PlotKey {
        before: Arc::as_ptr(&before.rec) as usize,
        after: Arc::as_ptr(&after.rec) as usize,
        marker: m,
        lo,
        hi,
    };
    if state.plot_cache.as_ref().is_none_or(|(k, _)| *k != key) {
        state.plot_cache = Some((key, plot_data(before, after, m, lo, hi, rate)));
    }
    let Some((_, data)) = &state.plot_cache else {
        return;
    };
    let compare = doc.before != doc.after;
    let ppp = ui.ctx().pixels_per_point();
    let thin = |runs, colour| Series {
        runs,
        colour,
        width_px: ppp,
    };
    let thick = |runs, colour| Series {
        runs,
        colour,
        width_px: 1.5 * ppp,
    };
    let mut position = Vec::new();
    for (axis, (name, colour)) in AXES.iter().enumerate() {
        if compare {
            let c = colour.gamma_multiply(0.45);
            position.push((
                format!("{name} {}", before.label),
                thin(&data.before[axis], c),
            ));
        }
        position.push((
            format!("{name} {}", after.label),
            thick(&data.after[axis], *colour),
        ));
    }
    let mut speed = Vec::new();
    if compare {
        let c = egui::Color32::from_gray(120);
        speed.push((format!("speed {}", before.label), thin(&data.speed[0], c)));
    }
    let c = egui::Color32::from_rgb(230, 200, 90);
    speed.push((format!("speed {}", after.label), thick(&data.speed[1], c)));
    let spans_s: Vec<(f64, f64)> = data
        .spans
        .iter()
        .map(|(a, b)| (*a as f64 / rate, *b as f64 / rate))
        .collect();
    let cursor_s = time.frame as f64 / rate;
    let total = ui.available_height().max(120.0);
    let link = egui::Id::unique("mocapfix marker time");
    // Time zooms and pans; the value axis follows the data (the lines are one image, and a
    // vertical zoom would stretch it).
    let plot = |id: &str| {
        Plot::new(id)
            .id(egui::Id::unique(id))
            .link_axis(link, [true, false])
            .allow_zoom([true, false])
            .allow_drag([true, false])
            .allow_scroll([true, false])
            .allow_boxed_zoom(false)
            .show_background(false)
            .x_axis_label("s")
    };
    let response = plot(POSITION_PLOT)
        .legend(Legend::default().position(egui_plot::Corner::LeftTop))
        .height(total * 0.62)
        .y_axis_label("mm")
        .show(ui, |plot| {
            let raster = &mut state.position_raster;
            let id = egui::Id::unique(POSITION_PLOT);
            raster.draw(plot, id, key, compare, &position, &spans_s);
            let b = plot.plot_bounds();
            plot.vline(VLine::new("", cursor_s).color(egui::Color32::WHITE));
            (b.min()[0], b.max()[0])
        });
    plot(SPEED_PLOT)
        .height(ui.available_height().max(40.0))
        .y_axis_label("mm/s")
        .include_y(0.0)
        .show(ui, |plot| {
            let raster = &mut state.speed_raster;
            let id = egui::Id::unique(SPEED_PLOT);
            raster.draw(plot, id, key, compare, &speed, &[]);
            plot.vline(VLine::new("", cursor_s).color(egui::Color32::WHITE));
        });
    // The detail follows the visible range only once the user zooms or pans: the plot's
    // automatic bounds come from the data, and taking them back as the data's range would
    // feed back on itself.
    let (a, b) = response.inner;
    let interacted = response.response.dragged()
        || (response.response.hovered()
            && ui.input(|i| i.smooth_scroll_delta != egui::Vec2::ZERO || i.zoom_delta() != 1.0));
    if interacted && a.is_finite() && b.is_finite() && b > a {
        state.plot_range_s = Some((a, b));
    }
    if response.response.double_clicked() {
        state.plot_range_s = None;
    }
}

/// The plot's lines (level of detail: min and max per bucket) and filled spans.
fn plot_data(
    before: &super::Step,
    after: &super::Step,
    m: MarkerIndex,
    lo: usize,
    hi: usize,
    rate: f64,
) -> PlotData {
    let lines = |rec: &crate::model::Recording, axis: usize| -> Vec<Vec<[f64; 2]>> {
        runs(envelope(rec, m, axis, lo..hi, PLOT_BUCKETS), rate)
    };
    // Samples a stage filled in the shown step, as shaded spans (merged per plot bucket).
    let mut spans = Vec::new();
    let per = (hi.saturating_sub(lo)).div_ceil(PLOT_BUCKETS).max(1);
    let mut run: Option<(usize, usize)> = None;
    for start in (lo..hi).step_by(per) {
        let filled = (start..(start + per).min(hi)).any(|f| {
            matches!(
                after.rec.provenance(f, m).kind(),
                crate::model::ProvenanceKind::Filled(_) | crate::model::ProvenanceKind::Replaced(_)
            )
        });
        run = match (run, filled) {
            (None, true) => Some((start, start + per)),
            (Some((a, _)), true) => Some((a, start + per)),
            (Some(r), false) => {
                spans.push(r);
                None
            }
            (None, false) => None,
        };
    }
    spans.extend(run);
    let speed = |rec: &crate::model::Recording| -> Vec<Vec<[f64; 2]>> {
        runs(
            crate::model::stats::speed_envelope(rec, m, lo..hi, PLOT_BUCKETS),
            rate,
        )
    };
    PlotData {
        before: [0, 1, 2].map(|a| lines(&before.rec, a)),
        after: [0, 1, 2].map(|a| lines(&after.rec, a)),
        speed: [speed(&before.rec), speed(&after.rec)],
        spans,
    }
}

/// Reduced samples (frame, value; None at gaps) as runs of plot points (s, value).
fn runs(points: Vec<Option<(usize, f32)>>, rate: f64) -> Vec<Vec<[f64; 2]>> {
    let mut runs = vec![Vec::new()];
    for p in points {
        match (p, runs.last_mut()) {
            (Some((f, v)), Some(r)) => r.push([f as f64 / rate, v as f64]),
            (None, _) => runs.push(Vec::new()),
            (Some(_), None) => {}
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}
