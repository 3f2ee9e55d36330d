//! The 3D scene renderer (wgpu), shared by the app's viewport, frame export and tests. It
//! knows nothing of egui: [`scene`] turns recordings into points and lines, [`camera`] is the
//! orbit camera, [`gpu`] draws a scene into a texture.

pub mod camera;
pub mod gpu;
pub mod overlay;
pub mod scene;

pub use camera::OrbitCamera;
pub use gpu::{RenderError, SceneRenderer, headless, render_to_rgba};
pub use scene::{Layer, Scene, SceneOptions};
