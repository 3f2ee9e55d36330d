//! The 3D scene renderer (wgpu), shared by the app's viewport, frame export and tests. It
//! knows nothing of egui: [`scene`] turns recordings into points and lines, [`camera`] is the
//! orbit camera, [`gpu`] draws a scene into a texture.

pub mod camera;
pub mod gpu;
pub mod scene;

pub use camera::OrbitCamera;
pub use gpu::{RenderError, SceneRenderer, headless, render_to_rgba};
pub use scene::{Layer, Scene, SceneOptions};

/// PNG bytes of an sRGB RGBA image (`w * h * 4` bytes, rows top to bottom).
pub fn encode_png(w: u32, h: u32, rgba: &[u8]) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgba);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
        let mut writer = enc.write_header()?;
        writer.write_image_data(rgba)?;
    }
    Ok(out)
}
