//! The 3D viewport: an egui widget around the shared scene renderer. It turns drags into
//! camera moves and clicks into marker picks (both returned as commands), and hands the
//! scene to the renderer through a wgpu paint callback.

use super::Command;
use crate::render::{OrbitCamera, Scene, SceneRenderer};
use eframe::egui;
use eframe::egui_wgpu;
use eframe::wgpu;

/// The renderer lives in egui-wgpu's callback resources; registered once at start-up.
pub fn install_renderer(cc: &eframe::CreationContext<'_>) -> bool {
    let Some(state) = cc.wgpu_render_state.as_ref() else {
        return false;
    };
    // No multisampling in the interactive view: on a software renderer 4x costs a third of
    // the frame rate. Exports render with 4x.
    let renderer = SceneRenderer::new(&state.device, Some(state.target_format), 1);
    state.renderer.write().callback_resources.insert(renderer);
    true
}

struct SceneCallback {
    view: u64,
    size_px: [u32; 2],
    scene: Scene,
    camera: OrbitCamera,
}

impl egui_wgpu::CallbackTrait for SceneCallback {
    fn prepare(
        &self,
        device: &wgpu::Device,
        _queue: &wgpu::Queue,
        _screen: &egui_wgpu::ScreenDescriptor,
        encoder: &mut wgpu::CommandEncoder,
        resources: &mut egui_wgpu::CallbackResources,
    ) -> Vec<wgpu::CommandBuffer> {
        if let Some(r) = resources.get_mut::<SceneRenderer>() {
            r.render(
                device,
                encoder,
                self.view,
                self.size_px,
                &self.scene,
                &self.camera,
            );
        }
        Vec::new()
    }

    fn paint(
        &self,
        _info: egui::PaintCallbackInfo,
        pass: &mut wgpu::RenderPass<'static>,
        resources: &egui_wgpu::CallbackResources,
    ) {
        if let Some(r) = resources.get::<SceneRenderer>() {
            r.blit(self.view, pass);
        }
    }
}

/// Draws one view of `scene` into the space given; returns the commands its input asks for.
/// `markers` are the pickable marker positions (z-up world, mm) by model index.
/// `render_scale`: the 3D texture's resolution relative to the screen's (None: no GPU).
pub fn viewport_ui(
    ui: &mut egui::Ui,
    view: u64,
    scene: Scene,
    camera: &OrbitCamera,
    markers: &[(usize, glam::Vec3)],
    title: Option<&str>,
    render_scale: Option<f32>,
) -> Vec<Command> {
    let mut commands = Vec::new();
    let (rect, response) =
        ui.allocate_exact_size(ui.available_size(), egui::Sense::click_and_drag());
    let label = format!("3D view: {}", title.unwrap_or("scene"));
    response.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Image, true, &label));
    let (w, h) = (rect.width().max(1.0), rect.height().max(1.0));
    if response.dragged_by(egui::PointerButton::Primary) {
        let d = response.drag_delta();
        if ui.input(|i| i.modifiers.shift) {
            commands.push(Command::PanCamera(d.x / w, d.y / h));
        } else {
            commands.push(Command::OrbitCamera(-d.x * 0.008, d.y * 0.008));
        }
    }
    if response.dragged_by(egui::PointerButton::Secondary)
        || response.dragged_by(egui::PointerButton::Middle)
    {
        let d = response.drag_delta();
        commands.push(Command::PanCamera(d.x / w, d.y / h));
    }
    if response.hovered() {
        let scroll = ui.input(|i| i.smooth_scroll_delta.y);
        if scroll != 0.0 {
            commands.push(Command::ZoomCamera((-scroll * 0.002).exp()));
        }
    }
    if response.double_clicked() {
        commands.push(Command::ResetCamera);
    } else if response.clicked()
        && let Some(pos) = response.interact_pointer_pos()
    {
        let local = pos - rect.min;
        let nearest = markers
            .iter()
            .filter_map(|&(m, p)| {
                let [x, y] = camera.project(p, w, h)?;
                let d = egui::vec2(x, y) - local;
                Some((m, d.length()))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1));
        commands.push(Command::Select(
            nearest.filter(|&(_, d)| d < 14.0).map(|(m, _)| m),
        ));
    }
    if let Some(scale) = render_scale {
        let ppp = ui.ctx().pixels_per_point() * scale.clamp(0.25, 1.0);
        let size_px = [
            (w * ppp).round().max(1.0) as u32,
            (h * ppp).round().max(1.0) as u32,
        ];
        ui.painter().add(egui_wgpu::Callback::new_paint_callback(
            rect,
            SceneCallback {
                view,
                size_px,
                scene,
                camera: *camera,
            },
        ));
    } else {
        ui.painter()
            .rect_filled(rect, 0.0, egui::Color32::from_rgb(24, 26, 31));
        ui.painter().text(
            rect.center(),
            egui::Align2::CENTER_CENTER,
            "no wgpu renderer: the 3D view needs Vulkan or GL",
            egui::FontId::proportional(14.0),
            egui::Color32::LIGHT_GRAY,
        );
    }
    if let Some(title) = title {
        ui.painter().text(
            rect.left_top() + egui::vec2(8.0, 6.0),
            egui::Align2::LEFT_TOP,
            title,
            egui::FontId::proportional(14.0),
            egui::Color32::from_gray(220),
        );
    }
    commands
}
