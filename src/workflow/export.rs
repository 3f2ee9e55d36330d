//! Export of frames and movies: the viewport's scene (`render`) rendered offscreen over a
//! time range, with a caption and a legend, written as PNG frames, MP4 or GIF (`io::video`).
//! Shared by `mocapfix export` and the app's export dialog; no UI.

use crate::engine::bodies::BodyFitter;
use crate::io::IoError;
use crate::io::video::{FrameWriter, VideoTarget};
use crate::model::{MarkerModel, Recording, SignedAxis};
use crate::render::overlay::{self, Image};
use crate::render::scene::{self, BODY_COLOURS, FREE_COLOUR, GHOST_COLOUR};
use crate::render::{Layer, OrbitCamera, RenderError, SceneOptions, SceneRenderer};
use eframe::wgpu;
use std::path::PathBuf;
use std::time::Instant;

/// What a movie shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MovieView {
    /// The original (or the compared `before` step) alone.
    Before,
    /// The corrected recording alone.
    After,
    /// Before on the left, after on the right, with the same camera.
    Split,
    /// After over before (before grey and smaller).
    Overlay,
}

impl MovieView {
    pub const ALL: [MovieView; 4] = [
        MovieView::Before,
        MovieView::After,
        MovieView::Split,
        MovieView::Overlay,
    ];

    pub fn name(self) -> &'static str {
        match self {
            MovieView::Before => "before",
            MovieView::After => "after",
            MovieView::Split => "split",
            MovieView::Overlay => "overlay",
        }
    }
}

impl std::str::FromStr for MovieView {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        MovieView::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| format!("unknown view \"{s}\" (before, after, split or overlay)"))
    }
}

/// How to export.
#[derive(Clone, Debug, PartialEq)]
pub struct MovieSpec {
    pub target: VideoTarget,
    /// Start and end time in the recording (s); None: its end.
    pub from_s: f64,
    pub to_s: Option<f64>,
    /// Frames per second of the movie (time runs at 1x: a second of recording is a second
    /// of movie).
    pub fps: f64,
    pub size_px: [u32; 2],
    pub view: MovieView,
    /// The view direction and distance; with `follow`, the target moves with the person
    /// (smoothed, as in the app), else it stays where the camera says.
    pub camera: OrbitCamera,
    pub follow: bool,
    pub caption: bool,
    pub legend: bool,
    /// Keep an existing output as NAME.bak.
    pub backup: bool,
}

impl MovieSpec {
    pub fn new(target: VideoTarget) -> MovieSpec {
        MovieSpec {
            target,
            from_s: 0.0,
            to_s: None,
            fps: 30.0,
            size_px: [1280, 720],
            view: MovieView::After,
            camera: OrbitCamera::default(),
            follow: true,
            caption: true,
            legend: true,
            backup: true,
        }
    }
}

/// The recordings a movie shows (same markers, model order, same rate).
pub struct MovieInput<'a> {
    /// The file or demo the recording came from, for the caption.
    pub source: String,
    pub before: &'a Recording,
    pub before_label: String,
    pub after: &'a Recording,
    pub after_label: String,
    pub model: &'a MarkerModel,
    pub up: SignedAxis,
}

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("{}: rendering: {err}", path.display())]
    Render { path: PathBuf, err: RenderError },
    #[error("{}: {problem}", path.display())]
    Input { path: PathBuf, problem: String },
    #[error("{}: export cancelled; nothing written", path.display())]
    Cancelled { path: PathBuf },
}

/// What an export wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportSummary {
    pub path: PathBuf,
    pub frames: usize,
    /// Wall time of the whole export, and its frames per second (render + encode).
    pub seconds: f64,
    pub frames_per_s: f64,
}

/// The recording frames a movie shows: one per movie frame, at 1x.
pub fn movie_frames(rate_hz: f64, frames: usize, spec: &MovieSpec) -> Result<Vec<usize>, String> {
    let duration_s = frames as f64 / rate_hz;
    let to_s = spec.to_s.unwrap_or(duration_s).min(duration_s);
    if !(spec.from_s >= 0.0 && spec.from_s < duration_s) {
        return Err(format!(
            "start {} s is outside the recording (0 to {duration_s:.3} s)",
            spec.from_s
        ));
    }
    if to_s <= spec.from_s {
        return Err(format!(
            "the end ({to_s} s) must come after the start ({} s)",
            spec.from_s
        ));
    }
    let n = (((to_s - spec.from_s) * spec.fps).floor() as usize).max(1);
    Ok((0..n)
        .map(|k| {
            let t = spec.from_s + k as f64 / spec.fps;
            ((t * rate_hz).round() as usize).min(frames - 1)
        })
        .collect())
}

/// The legend of a movie: each rigid body's colour and markers (1-based), the non-rigid
/// markers, and how filled and ghosted samples look.
pub fn legend_entries(model: &MarkerModel, view: MovieView) -> Vec<(String, [u8; 3])> {
    let mut out: Vec<(String, [u8; 3])> = model
        .rigid_bodies
        .iter()
        .enumerate()
        .map(|(i, b)| {
            (
                format!(
                    "{} {}",
                    b.name,
                    crate::model::index::format_list(&b.markers)
                ),
                BODY_COLOURS[i % BODY_COLOURS.len()],
            )
        })
        .collect();
    out.push(("non-rigid".into(), FREE_COLOUR));
    out.push(("ring: filled by a stage".into(), [200, 200, 200]));
    if view == MovieView::Overlay {
        out.push(("grey: before".into(), GHOST_COLOUR));
    }
    out
}

/// Renders the movie and writes it. `progress(done, total)` is called after each frame;
/// returning false cancels (nothing is left behind). Needs a device: pass the app's, or
/// None for a headless one.
pub fn export_movie(
    input: &MovieInput<'_>,
    spec: &MovieSpec,
    gpu: Option<(&wgpu::Device, &wgpu::Queue)>,
    progress: &mut dyn FnMut(usize, usize) -> bool,
) -> Result<ExportSummary, ExportError> {
    let start = Instant::now();
    let path = spec.target.path().to_owned();
    let input_err = |problem: String| ExportError::Input {
        path: path.clone(),
        problem,
    };
    let render_err = |err| ExportError::Render {
        path: path.clone(),
        err,
    };
    let (before, after) = (input.before, input.after);
    if before.frames() != after.frames() || before.markers() != after.markers() {
        return Err(input_err(
            "before and after differ in frames or markers".into(),
        ));
    }
    if after.frames() == 0 {
        return Err(input_err("the recording has no frames".into()));
    }
    let [w, h] = spec.size_px;
    let max = crate::render::gpu::MAX_SIDE;
    if !(16..=max).contains(&w) || !(16..=max).contains(&h) {
        return Err(input_err(format!(
            "image size {w} x {h}: each side must be 16 to {max} pixels"
        )));
    }
    let frames = movie_frames(after.rate_hz(), after.frames(), spec).map_err(input_err)?;
    // Checks the target (format, size, folder) before any rendering.
    let mut writer = FrameWriter::create(spec.target.clone(), w, h, spec.fps, spec.backup)?;

    let owned;
    let (device, queue) = match gpu {
        Some(g) => g,
        None => {
            let (d, q, _) = crate::render::headless().map_err(render_err)?;
            owned = (d, q);
            (&owned.0, &owned.1)
        }
    };
    let mut renderer = SceneRenderer::new(device, None, 4);
    let fitter = BodyFitter::new(after, input.model);
    let opts = SceneOptions {
        up: input.up,
        room_mm: scene::extent_mm(after, input.up),
        ..Default::default()
    };
    let legend = legend_entries(input.model, spec.view);
    let gap = if spec.view == MovieView::Split { 4 } else { 0 };
    let panel_w = if spec.view == MovieView::Split {
        (w - gap) / 2
    } else {
        w
    };
    let mut camera = spec.camera;
    let smooth = 1.0 - (-1.0 / (spec.fps * 0.25)).exp() as f32;
    let mut frame_rgba = vec![0u8; (w * h * 4) as usize];
    for (k, &f) in frames.iter().enumerate() {
        if spec.follow
            && let Some(c) = scene::person_centre(after, f, input.up)
        {
            camera.target_mm = if k == 0 {
                c
            } else {
                camera.target_mm.lerp(c, smooth)
            };
        }
        let poses_after = fitter.poses(after, f);
        let poses_before = fitter.poses(before, f);
        let panels: Vec<Vec<Layer>> = match spec.view {
            MovieView::Before => vec![vec![Layer {
                rec: before,
                world_from_body: &poses_before,
                ghost: false,
            }]],
            MovieView::After => vec![vec![Layer {
                rec: after,
                world_from_body: &poses_after,
                ghost: false,
            }]],
            MovieView::Overlay => vec![vec![
                Layer {
                    rec: before,
                    world_from_body: &[],
                    ghost: true,
                },
                Layer {
                    rec: after,
                    world_from_body: &poses_after,
                    ghost: false,
                },
            ]],
            MovieView::Split => vec![
                vec![Layer {
                    rec: before,
                    world_from_body: &poses_before,
                    ghost: false,
                }],
                vec![Layer {
                    rec: after,
                    world_from_body: &poses_after,
                    ghost: false,
                }],
            ],
        };
        frame_rgba.fill(0);
        for (i, layers) in panels.iter().enumerate() {
            let s = scene::build(layers, Some(input.model), f, &opts);
            let rgba = crate::render::render_to_rgba(
                &mut renderer,
                device,
                queue,
                &s,
                &camera,
                panel_w,
                h,
            )
            .map_err(render_err)?;
            let x0 = i as u32 * (panel_w + gap);
            for (row, src) in rgba.chunks((panel_w * 4) as usize).enumerate() {
                let at = ((row as u32 * w + x0) * 4) as usize;
                frame_rgba[at..at + src.len()].copy_from_slice(src);
            }
        }
        if gap > 0 {
            for row in 0..h {
                let at = ((row * w + panel_w) * 4) as usize;
                for px in frame_rgba[at..at + (gap * 4) as usize].chunks_mut(4) {
                    px.copy_from_slice(&[27, 27, 27, 255]);
                }
            }
        }
        // Unwritten pixels (the split's odd column) opaque.
        for px in frame_rgba.chunks_mut(4) {
            px[3] = 255;
        }
        let mut img = Image {
            rgba: &mut frame_rgba,
            w,
            h,
        };
        if spec.caption {
            overlay::caption(&mut img, &caption(input, spec.view, f));
        }
        if spec.legend {
            overlay::legend(&mut img, &legend);
        }
        writer.push(&frame_rgba)?;
        if !progress(k + 1, frames.len()) {
            // Dropping the writer removes its temporary output.
            drop(writer);
            return Err(ExportError::Cancelled { path });
        }
    }
    let n = writer.frames();
    let path = writer.finish()?;
    let seconds = start.elapsed().as_secs_f64();
    Ok(ExportSummary {
        path,
        frames: n,
        seconds,
        frames_per_s: n as f64 / seconds.max(1e-9),
    })
}

/// The caption: source, time and frame, and what the picture shows.
fn caption(input: &MovieInput<'_>, view: MovieView, f: usize) -> Vec<String> {
    let rec = input.after;
    let shows = match view {
        MovieView::Before => input.before_label.clone(),
        MovieView::After => input.after_label.clone(),
        MovieView::Overlay => format!("{} over {} (grey)", input.after_label, input.before_label),
        MovieView::Split => format!("left {}, right {}", input.before_label, input.after_label),
    };
    vec![
        input.source.clone(),
        format!(
            "{:.3} s   frame {} of {}",
            f as f64 / rec.rate_hz(),
            f + 1,
            rec.frames()
        ),
        shows,
    ]
}

/// `mocapfix export FILE`: the file opened, `plan` run on it for the "after" view (the
/// stages' seconds are returned), the camera framing the room unless it follows the person,
/// the movie written.
#[allow(clippy::too_many_arguments)]
pub fn export_file(
    path: &std::path::Path,
    load: &crate::io::LoadOptions,
    model: Option<&MarkerModel>,
    plan: &[&'static crate::engine::stage::Stage],
    mut spec: MovieSpec,
    camera_given: bool,
    progress: &mut dyn FnMut(usize, usize) -> bool,
) -> Result<(ExportSummary, f64), super::WorkflowError> {
    let block = super::open(path, load, model)?;
    let model = block.model()?.clone();
    let before = block.recording;
    let mut study = vec![vec![before.clone()]];
    let t0 = Instant::now();
    if !plan.is_empty() {
        crate::engine::expected::run_estimated(
            &mut study,
            &model,
            plan,
            &crate::engine::stage::Unattended,
        )?;
    }
    let stages_s = t0.elapsed().as_secs_f64();
    let after = study.remove(0).remove(0);
    let up = before.source.up_axis().unwrap_or(SignedAxis::PLUS_Z);
    if !spec.follow
        && let Some((lo, hi)) = scene::extent_mm(&after, up)
    {
        let framed = OrbitCamera::framing(lo, hi);
        spec.camera.target_mm = framed.target_mm;
        if !camera_given {
            spec.camera.distance_mm = framed.distance_mm;
        }
    }
    let input = MovieInput {
        source: path.display().to_string(),
        before: &before,
        before_label: "original".into(),
        after: &after,
        after_label: plan
            .last()
            .map_or("original".into(), |s| s.name.to_string()),
        model: &model,
        up,
    };
    Ok((export_movie(&input, &spec, None, progress)?, stages_s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn movie_frames_run_at_1x_over_the_range() {
        let mut spec = MovieSpec::new(VideoTarget::Gif("x.gif".into()));
        spec.from_s = 1.0;
        spec.to_s = Some(2.0);
        spec.fps = 30.0;
        let f = movie_frames(480.0, 4800, &spec).unwrap();
        assert_eq!(f.len(), 30);
        assert_eq!(f[0], 480);
        assert_eq!(f[1], 496);
        assert_eq!(*f.last().unwrap(), 480 + 29 * 16);
        spec.to_s = None;
        assert_eq!(movie_frames(480.0, 4800, &spec).unwrap().len(), 270);
        spec.from_s = 10.0;
        assert!(
            movie_frames(480.0, 4800, &spec)
                .unwrap_err()
                .contains("outside")
        );
        spec.from_s = 2.0;
        spec.to_s = Some(1.0);
        assert!(
            movie_frames(480.0, 4800, &spec)
                .unwrap_err()
                .contains("after the start")
        );
    }

    #[test]
    fn views_parse_by_name() {
        for v in MovieView::ALL {
            assert_eq!(v.name().parse::<MovieView>(), Ok(v));
        }
        assert!("sideways".parse::<MovieView>().is_err());
    }
}
