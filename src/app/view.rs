//! A simple orthographic marker view painted with egui: markers coloured by rigid body,
//! lines within each body and from each non-rigid marker to its neighbours, a floor grid.
//! Drag to turn, scroll to zoom. (The wgpu 3D viewport replaces it later.)

use crate::io::Opened;
use crate::model::{MarkerIndex, SignedAxis};
use eframe::egui::{self, Color32, Pos2, Stroke, Vec2};

#[derive(Clone, Debug, PartialEq)]
pub struct ViewState {
    pub yaw_rad: f32,
    pub pitch_rad: f32,
    pub zoom: f32,
}

impl Default for ViewState {
    fn default() -> Self {
        ViewState {
            yaw_rad: 0.6,
            pitch_rad: 0.35,
            zoom: 1.0,
        }
    }
}

const BODY_COLOURS: [Color32; 8] = [
    Color32::from_rgb(240, 200, 80),
    Color32::from_rgb(90, 170, 240),
    Color32::from_rgb(240, 110, 110),
    Color32::from_rgb(120, 210, 120),
    Color32::from_rgb(200, 130, 230),
    Color32::from_rgb(90, 210, 200),
    Color32::from_rgb(230, 150, 80),
    Color32::from_rgb(170, 170, 240),
];

pub fn body_colour(i: usize) -> Color32 {
    BODY_COLOURS[i % BODY_COLOURS.len()]
}

/// Coordinates with up as the third component, in the recording's own right-handed axes.
fn z_up(p: [f32; 3], up: SignedAxis) -> [f32; 3] {
    let k = up.axis.index();
    let (a, b) = ((k + 1) % 3, (k + 2) % 3);
    let s = if up.positive { 1.0 } else { -1.0 };
    [p[a], s * p[b], s * p[k]]
}

pub fn markers_ui(ui: &mut egui::Ui, state: &mut ViewState, opened: &Opened, frame: usize) {
    let rec = &opened.recording;
    let up = rec.source.up_axis().unwrap_or(SignedAxis::PLUS_Z);
    let (rect, response) = ui.allocate_exact_size(ui.available_size(), egui::Sense::drag());
    if response.dragged() {
        let d = response.drag_delta();
        state.yaw_rad -= d.x * 0.01;
        state.pitch_rad = (state.pitch_rad + d.y * 0.01).clamp(-1.5, 1.5);
    }
    if response.hovered() {
        let scroll = ui.input(|i| i.smooth_scroll_delta.y);
        state.zoom = (state.zoom * (1.0 + scroll * 0.002)).clamp(0.1, 20.0);
    }
    let painter = ui.painter_at(rect);
    painter.rect_filled(rect, 0.0, Color32::from_gray(24));

    let points: Vec<Option<[f32; 3]>> = (0..rec.markers())
        .map(|m| rec.position_mm(frame, MarkerIndex(m)).map(|p| z_up(p, up)))
        .collect();
    // Centre on the body (horizontally) and put the floor at 0.
    let present: Vec<[f32; 3]> = points.iter().flatten().copied().collect();
    let n = present.len().max(1) as f32;
    let centre = [
        present.iter().map(|p| p[0]).sum::<f32>() / n,
        present.iter().map(|p| p[1]).sum::<f32>() / n,
        0.0,
    ];
    let (sy, cy) = state.yaw_rad.sin_cos();
    let (sp, cp) = state.pitch_rad.sin_cos();
    let scale = state.zoom * rect.height() / 2600.0;
    let origin = rect.center() + Vec2::new(0.0, rect.height() * 0.3);
    let project = |p: [f32; 3]| -> Pos2 {
        let (x, y, z) = (p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]);
        let xr = cy * x - sy * y;
        let yr = sy * x + cy * y;
        let screen_y = -(cp * z - sp * yr);
        origin + Vec2::new(xr, screen_y) * scale
    };

    // Floor grid, 500 mm cells around the body.
    let grid = Stroke::new(1.0, Color32::from_gray(55));
    for i in -6..=6 {
        let o = i as f32 * 500.0;
        let snap = |v: f32| (v / 500.0).round() * 500.0;
        let (gx, gy) = (snap(centre[0]), snap(centre[1]));
        painter.line_segment(
            [
                project([gx + o, gy - 3000.0, 0.0]),
                project([gx + o, gy + 3000.0, 0.0]),
            ],
            grid,
        );
        painter.line_segment(
            [
                project([gx - 3000.0, gy + o, 0.0]),
                project([gx + 3000.0, gy + o, 0.0]),
            ],
            grid,
        );
    }

    let model = opened.model.as_ref();
    let colour_of = |m: usize| match model.and_then(|md| md.body_of(MarkerIndex(m))) {
        Some(b) => body_colour(b),
        None => Color32::from_gray(210),
    };
    if let Some(model) = model {
        for (bi, body) in model.rigid_bodies.iter().enumerate() {
            let stroke = Stroke::new(1.5, body_colour(bi).gamma_multiply(0.6));
            for (i, a) in body.markers.iter().enumerate() {
                for b in &body.markers[i + 1..] {
                    if let (Some(p), Some(q)) = (points[a.0], points[b.0]) {
                        painter.line_segment([project(p), project(q)], stroke);
                    }
                }
            }
        }
        let link = Stroke::new(1.5, Color32::from_gray(150));
        for nr in &model.non_rigid {
            for nb in nr.neighbours {
                if let (Some(p), Some(q)) = (points[nr.marker.0], points[nb.0]) {
                    painter.line_segment([project(p), project(q)], link);
                }
            }
        }
    }
    for (m, p) in points.iter().enumerate() {
        if let Some(p) = p {
            painter.circle_filled(project(*p), 4.0, colour_of(m));
        }
    }
    painter.text(
        rect.left_top() + Vec2::new(8.0, 8.0),
        egui::Align2::LEFT_TOP,
        format!(
            "{} of {} markers visible · up {up} · drag to turn, scroll to zoom",
            present.len(),
            rec.markers()
        ),
        egui::FontId::proportional(13.0),
        Color32::from_gray(180),
    );
}
