//! The GPU side of the scene renderer (wgpu): markers as instanced sphere impostors, lines,
//! a depth buffer and optional 4x multisampling, rendered into a texture of its own. The viewport
//! copies that texture into egui's pass ([`SceneRenderer::blit`]); frame export and tests
//! read it back ([`render_to_rgba`]). Nothing here knows of egui.

use super::camera::OrbitCamera;
use super::scene::{LineVertex, PointInstance, Scene};
use bytemuck::{Pod, Zeroable};
use eframe::wgpu;
use std::collections::HashMap;
use wgpu::util::DeviceExt;

/// The scene texture's format (sRGB: shaders write linear colour).
pub const COLOUR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// Largest texture side (export up to 3840 x 2160).
pub const MAX_SIDE: u32 = 4096;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("no graphics adapter (install mesa-vulkan-drivers or a GPU driver): {0}")]
    NoAdapter(String),
    #[error("the graphics device: {0}")]
    Device(String),
    #[error("image size {0} x {1}: each side must be 1 to {MAX_SIDE} pixels")]
    Size(u32, u32),
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CameraUniform {
    clip_from_world: [[f32; 4]; 4],
    view_from_world: [[f32; 4]; 4],
    clip_from_view: [[f32; 4]; 4],
}

/// One view's render target (the viewport, each half of a split view, an export).
struct Target {
    size: [u32; 2],
    /// The multisampled colour, resolved into `resolved`; None without multisampling.
    msaa_view: Option<wgpu::TextureView>,
    resolved: wgpu::Texture,
    resolved_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    blit_group: Option<wgpu::BindGroup>,
}

pub struct SceneRenderer {
    samples: u32,
    camera_layout: wgpu::BindGroupLayout,
    point_pipeline: wgpu::RenderPipeline,
    line_pipeline: wgpu::RenderPipeline,
    blit: Option<(wgpu::RenderPipeline, wgpu::BindGroupLayout, wgpu::Sampler)>,
    targets: HashMap<u64, Target>,
    /// What was drawn last, per view: (points, lines) counts, for tests and statistics.
    pub drawn: HashMap<u64, (usize, usize)>,
}

impl SceneRenderer {
    /// Pipelines for the scene; with `blit_format`, also the copy into a pass of that format
    /// (egui's). `samples`: 1 (no antialiasing, fastest on a software renderer) or 4.
    pub fn new(
        device: &wgpu::Device,
        blit_format: Option<wgpu::TextureFormat>,
        samples: u32,
    ) -> Self {
        let samples = if samples >= 4 { 4 } else { 1 };
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("mocapfix scene"),
            source: wgpu::ShaderSource::Wgsl(include_str!("scene.wgsl").into()),
        });
        let camera_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("camera"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("scene"),
            bind_group_layouts: &[Some(&camera_layout)],
            immediate_size: 0,
        });
        let depth = Some(wgpu::DepthStencilState {
            format: DEPTH_FORMAT,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::Less),
            stencil: wgpu::StencilState::default(),
            bias: wgpu::DepthBiasState::default(),
        });
        let targets = [Some(wgpu::ColorTargetState {
            format: COLOUR_FORMAT,
            blend: None,
            write_mask: wgpu::ColorWrites::ALL,
        })];
        let multisample = wgpu::MultisampleState {
            count: samples,
            ..Default::default()
        };
        let point_attrs =
            wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32, 2 => Float32x4, 3 => Uint32];
        let point_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("points"),
            layout: Some(&layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("point_vs"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<PointInstance>() as u64,
                    step_mode: wgpu::VertexStepMode::Instance,
                    attributes: &point_attrs,
                })],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: depth.clone(),
            multisample,
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("point_fs"),
                compilation_options: Default::default(),
                targets: &targets,
            }),
            multiview_mask: None,
            cache: None,
        });
        let line_attrs = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x4];
        let line_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("lines"),
            layout: Some(&layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("line_vs"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<LineVertex>() as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &line_attrs,
                })],
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::LineList,
                ..Default::default()
            },
            depth_stencil: depth,
            multisample,
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("line_fs"),
                compilation_options: Default::default(),
                targets: &targets,
            }),
            multiview_mask: None,
            cache: None,
        });
        let blit = blit_format.map(|format| blit_pipeline(device, format));
        SceneRenderer {
            samples,
            camera_layout,
            point_pipeline,
            line_pipeline,
            blit,
            targets: HashMap::new(),
            drawn: HashMap::new(),
        }
    }

    fn target(&mut self, device: &wgpu::Device, view: u64, size: [u32; 2]) -> &Target {
        let stale = self.targets.get(&view).is_none_or(|t| t.size != size);
        if stale {
            let target = make_target(device, size, self.samples, self.blit.as_ref());
            self.targets.insert(view, target);
        }
        &self.targets[&view]
    }

    /// Renders `scene` seen by `camera` into view `view`'s texture of `size` pixels.
    pub fn render(
        &mut self,
        device: &wgpu::Device,
        encoder: &mut wgpu::CommandEncoder,
        view: u64,
        size: [u32; 2],
        scene: &Scene,
        camera: &OrbitCamera,
    ) {
        let size = [size[0].clamp(1, MAX_SIDE), size[1].clamp(1, MAX_SIDE)];
        let aspect = size[0] as f32 / size[1] as f32;
        let uniform = CameraUniform {
            clip_from_world: camera.clip_from_world(aspect).to_cols_array_2d(),
            view_from_world: camera.view_from_world().to_cols_array_2d(),
            clip_from_view: camera.clip_from_view(aspect).to_cols_array_2d(),
        };
        let camera_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("camera"),
            contents: bytemuck::bytes_of(&uniform),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let camera_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("camera"),
            layout: &self.camera_layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: camera_buf.as_entire_binding(),
            }],
        });
        let points = (!scene.points.is_empty()).then(|| {
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("points"),
                contents: bytemuck::cast_slice(&scene.points),
                usage: wgpu::BufferUsages::VERTEX,
            })
        });
        let lines = (!scene.lines.is_empty()).then(|| {
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("lines"),
                contents: bytemuck::cast_slice(&scene.lines),
                usage: wgpu::BufferUsages::VERTEX,
            })
        });
        let (point_pipeline, line_pipeline) =
            (self.point_pipeline.clone(), self.line_pipeline.clone());
        let target = self.target(device, view, size);
        let [r, g, b, a] = scene.background.map(f64::from);
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("scene"),
                color_attachments: &[Some(match &target.msaa_view {
                    Some(msaa) => wgpu::RenderPassColorAttachment {
                        view: msaa,
                        depth_slice: None,
                        resolve_target: Some(&target.resolved_view),
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color { r, g, b, a }),
                            store: wgpu::StoreOp::Discard,
                        },
                    },
                    None => wgpu::RenderPassColorAttachment {
                        view: &target.resolved_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color { r, g, b, a }),
                            store: wgpu::StoreOp::Store,
                        },
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &target.depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_bind_group(0, &camera_group, &[]);
            if let Some(lines) = &lines {
                pass.set_pipeline(&line_pipeline);
                pass.set_vertex_buffer(0, lines.slice(..));
                pass.draw(0..scene.lines.len() as u32, 0..1);
            }
            if let Some(points) = &points {
                pass.set_pipeline(&point_pipeline);
                pass.set_vertex_buffer(0, points.slice(..));
                pass.draw(0..6, 0..scene.points.len() as u32);
            }
        }
        self.drawn
            .insert(view, (scene.points.len(), scene.lines.len() / 2));
    }

    /// Copies view `view`'s texture into `pass` (whose viewport the caller has set to the
    /// view's rectangle). Needs the renderer made with a blit format.
    pub fn blit(&self, view: u64, pass: &mut wgpu::RenderPass<'_>) {
        let (Some((pipeline, _, _)), Some(target)) = (&self.blit, self.targets.get(&view)) else {
            return;
        };
        let Some(group) = &target.blit_group else {
            return;
        };
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, group, &[]);
        pass.draw(0..3, 0..1);
    }
}

fn blit_pipeline(
    device: &wgpu::Device,
    format: wgpu::TextureFormat,
) -> (wgpu::RenderPipeline, wgpu::BindGroupLayout, wgpu::Sampler) {
    let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("mocapfix blit"),
        source: wgpu::ShaderSource::Wgsl(include_str!("blit.wgsl").into()),
    });
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("blit"),
        entries: &[
            wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: true },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                },
                count: None,
            },
            wgpu::BindGroupLayoutEntry {
                binding: 1,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                count: None,
            },
        ],
    });
    let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("blit"),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some("blit"),
        layout: Some(&pl),
        vertex: wgpu::VertexState {
            module: &shader,
            entry_point: Some("blit_vs"),
            compilation_options: Default::default(),
            buffers: &[],
        },
        primitive: wgpu::PrimitiveState::default(),
        depth_stencil: None,
        multisample: wgpu::MultisampleState::default(),
        fragment: Some(wgpu::FragmentState {
            module: &shader,
            entry_point: Some(if format.is_srgb() {
                "blit_fs"
            } else {
                "blit_fs_encode"
            }),
            compilation_options: Default::default(),
            targets: &[Some(wgpu::ColorTargetState {
                format,
                blend: None,
                write_mask: wgpu::ColorWrites::ALL,
            })],
        }),
        multiview_mask: None,
        cache: None,
    });
    let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
        label: Some("blit"),
        mag_filter: wgpu::FilterMode::Linear,
        min_filter: wgpu::FilterMode::Linear,
        ..Default::default()
    });
    (pipeline, layout, sampler)
}

fn make_target(
    device: &wgpu::Device,
    size: [u32; 2],
    samples: u32,
    blit: Option<&(wgpu::RenderPipeline, wgpu::BindGroupLayout, wgpu::Sampler)>,
) -> Target {
    let extent = wgpu::Extent3d {
        width: size[0],
        height: size[1],
        depth_or_array_layers: 1,
    };
    let texture = |label, format, samples, usage| {
        device.create_texture(&wgpu::TextureDescriptor {
            label: Some(label),
            size: extent,
            mip_level_count: 1,
            sample_count: samples,
            dimension: wgpu::TextureDimension::D2,
            format,
            usage,
            view_formats: &[],
        })
    };
    let msaa = (samples > 1).then(|| {
        texture(
            "scene msaa",
            COLOUR_FORMAT,
            samples,
            wgpu::TextureUsages::RENDER_ATTACHMENT,
        )
    });
    let resolved = texture(
        "scene",
        COLOUR_FORMAT,
        1,
        wgpu::TextureUsages::RENDER_ATTACHMENT
            | wgpu::TextureUsages::TEXTURE_BINDING
            | wgpu::TextureUsages::COPY_SRC,
    );
    let depth = texture(
        "scene depth",
        DEPTH_FORMAT,
        samples,
        wgpu::TextureUsages::RENDER_ATTACHMENT,
    );
    let resolved_view = resolved.create_view(&Default::default());
    let blit_group = blit.map(|(_, layout, sampler)| {
        device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("blit"),
            layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::TextureView(&resolved_view),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::Sampler(sampler),
                },
            ],
        })
    });
    Target {
        size,
        msaa_view: msaa.map(|t| t.create_view(&Default::default())),
        resolved,
        resolved_view,
        depth_view: depth.create_view(&Default::default()),
        blit_group,
    }
}

/// A device without a window (Vulkan lavapipe or GL llvmpipe on a machine without a GPU;
/// `WGPU_BACKEND` picks one). Returns the device, its queue and the adapter's name.
pub fn headless() -> Result<(wgpu::Device, wgpu::Queue, String), RenderError> {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::default(),
        force_fallback_adapter: false,
        compatible_surface: None,
        ..Default::default()
    }))
    .map_err(|e| RenderError::NoAdapter(e.to_string()))?;
    let name = adapter.get_info().name;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("mocapfix headless"),
        required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
        ..Default::default()
    }))
    .map_err(|e| RenderError::Device(e.to_string()))?;
    Ok((device, queue, name))
}

/// Renders a scene offscreen and reads it back: `w * h * 4` bytes of sRGB RGBA, rows top
/// to bottom.
pub fn render_to_rgba(
    renderer: &mut SceneRenderer,
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    scene: &Scene,
    camera: &OrbitCamera,
    w: u32,
    h: u32,
) -> Result<Vec<u8>, RenderError> {
    if !(1..=MAX_SIDE).contains(&w) || !(1..=MAX_SIDE).contains(&h) {
        return Err(RenderError::Size(w, h));
    }
    const VIEW: u64 = u64::MAX;
    let mut encoder = device.create_command_encoder(&Default::default());
    renderer.render(device, &mut encoder, VIEW, [w, h], scene, camera);
    let padded =
        (w * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
    let buffer = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("readback"),
        size: padded as u64 * h as u64,
        usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
        mapped_at_creation: false,
    });
    let target = &renderer.targets[&VIEW];
    encoder.copy_texture_to_buffer(
        wgpu::TexelCopyTextureInfo {
            texture: &target.resolved,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        wgpu::TexelCopyBufferInfo {
            buffer: &buffer,
            layout: wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(padded),
                rows_per_image: Some(h),
            },
        },
        wgpu::Extent3d {
            width: w,
            height: h,
            depth_or_array_layers: 1,
        },
    );
    queue.submit([encoder.finish()]);
    let slice = buffer.slice(..);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| RenderError::Device(e.to_string()))?;
    rx.recv()
        .map_err(|e| RenderError::Device(e.to_string()))?
        .map_err(|e| RenderError::Device(e.to_string()))?;
    let data = slice
        .get_mapped_range()
        .map_err(|e| RenderError::Device(e.to_string()))?;
    let mut out = Vec::with_capacity((w * h * 4) as usize);
    for row in data.chunks(padded as usize).take(h as usize) {
        out.extend_from_slice(&row[..(w * 4) as usize]);
    }
    Ok(out)
}
