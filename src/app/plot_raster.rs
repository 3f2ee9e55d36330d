//! The marker plots' lines and filled spans drawn once into an image (tiny-skia), shown in
//! egui_plot as one textured rectangle until the data, range or size change.
//!
//! Why: egui_plot tessellates every line every frame, and on a software renderer
//! (lavapipe) rasterising those thousands of thin anti-aliased triangles cost more than
//! the 3D view (a profile of the app playing an hour with a marker selected: 86 % of the
//! time in the rasteriser's shaders; 15-16 fps). One image costs two triangles. egui_plot
//! keeps the axes, grid, legend, zoom and pan.

use eframe::egui;
use tiny_skia::{Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

/// One line series: runs of (x, y) points in plot units (a gap between runs).
#[derive(Clone, Copy)]
pub struct Series<'a> {
    pub runs: &'a [Vec<[f64; 2]>],
    pub colour: egui::Color32,
    pub width_px: f32,
}

/// The plot-unit rectangle an image covers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub x: (f64, f64),
    pub y: (f64, f64),
}

impl Bounds {
    /// The bounds of every point of `series` in x and y (None without points). The y range
    /// is padded by 5 % of its height (and 1 unit when flat) so lines at the extremes are
    /// not cut in half by the image's edge.
    pub fn of(series: &[Series<'_>]) -> Option<Self> {
        let mut b: Option<Bounds> = None;
        for p in series.iter().flat_map(|s| s.runs.iter().flatten()) {
            let (x, y) = (p[0], p[1]);
            if !x.is_finite() || !y.is_finite() {
                continue;
            }
            b = Some(match b {
                None => Bounds {
                    x: (x, x),
                    y: (y, y),
                },
                Some(b) => Bounds {
                    x: (b.x.0.min(x), b.x.1.max(x)),
                    y: (b.y.0.min(y), b.y.1.max(y)),
                },
            });
        }
        b.map(|mut b| {
            let pad = ((b.y.1 - b.y.0) * 0.05).max(1.0);
            b.y = (b.y.0 - pad, b.y.1 + pad);
            if b.x.1 <= b.x.0 {
                b.x.1 = b.x.0 + 1.0;
            }
            b
        })
    }

    pub fn centre(&self) -> [f64; 2] {
        [(self.x.0 + self.x.1) / 2.0, (self.y.0 + self.y.1) / 2.0]
    }

    pub fn size(&self) -> [f64; 2] {
        [self.x.1 - self.x.0, self.y.1 - self.y.0]
    }
}

/// The largest image side drawn (a zoom that would need more is drawn at this size and
/// stretched).
pub const MAX_SIDE_PX: usize = 4096;

/// Draws `spans` (x ranges, full height, `span_colour`) and then `series` over `bounds`
/// into a transparent image of `size_px` (width, height; clamped to 1..=MAX_SIDE_PX).
pub fn raster(
    series: &[Series<'_>],
    spans: &[(f64, f64)],
    span_colour: egui::Color32,
    bounds: Bounds,
    size_px: [usize; 2],
) -> egui::ColorImage {
    let [w, h] = size_px.map(|s| s.clamp(1, MAX_SIDE_PX));
    let Some(mut pixmap) = Pixmap::new(w as u32, h as u32) else {
        return egui::ColorImage::filled([w, h], egui::Color32::TRANSPARENT);
    };
    let (sx, sy) = (
        w as f64 / (bounds.x.1 - bounds.x.0),
        h as f64 / (bounds.y.1 - bounds.y.0),
    );
    let to_px = |p: [f64; 2]| -> (f32, f32) {
        (
            ((p[0] - bounds.x.0) * sx) as f32,
            ((bounds.y.1 - p[1]) * sy) as f32,
        )
    };
    let paint_of = |c: egui::Color32| {
        let mut paint = Paint::default();
        // egui's colours are premultiplied; tiny-skia wants them straight.
        let [r, g, b, a] = c.to_srgba_unmultiplied();
        paint.set_color_rgba8(r, g, b, a);
        paint.anti_alias = true;
        paint
    };
    let span_paint = paint_of(span_colour);
    for &(a, b) in spans {
        let (l, _) = to_px([a, 0.0]);
        let (r, _) = to_px([b, 0.0]);
        // At least a pixel wide: a short fill in an hour is still visible.
        let r = r.max(l + 1.0);
        if let Some(rect) = Rect::from_ltrb(l, 0.0, r, h as f32) {
            pixmap.fill_rect(rect, &span_paint, Transform::identity(), None);
        }
    }
    for s in series {
        let paint = paint_of(s.colour);
        let stroke = Stroke {
            width: s.width_px,
            ..Stroke::default()
        };
        for run in s.runs {
            let mut path = PathBuilder::new();
            for (i, p) in run.iter().enumerate() {
                let (x, y) = to_px(*p);
                if i == 0 {
                    path.move_to(x, y);
                } else {
                    path.line_to(x, y);
                }
            }
            if run.len() == 1 {
                // A lone sample between gaps: a dot as wide as the line.
                let (x, y) = to_px(run[0]);
                path.line_to(x + 0.5, y);
            }
            if let Some(path) = path.finish() {
                pixmap.stroke_path(&path, &paint, &stroke, Transform::identity(), None);
            }
        }
    }
    egui::ColorImage::from_rgba_premultiplied([w, h], pixmap.data())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn alpha(img: &egui::ColorImage, x: usize, y: usize) -> u8 {
        img.pixels[y * img.size[0] + x].a()
    }

    #[test]
    fn a_flat_line_lights_its_row_and_nothing_far_from_it() {
        let runs = vec![vec![[0.0, 5.0], [10.0, 5.0]]];
        let s = [Series {
            runs: &runs,
            colour: egui::Color32::RED,
            width_px: 2.0,
        }];
        let b = Bounds {
            x: (0.0, 10.0),
            y: (0.0, 10.0),
        };
        let img = raster(&s, &[], egui::Color32::BLUE, b, [100, 100]);
        // y = 5 of 0..10 is the middle row; the top row stays empty.
        assert!(alpha(&img, 50, 50) > 200, "{:?}", img.pixels[50 * 100 + 50]);
        assert_eq!(img.pixels[50 * 100 + 50].r(), 255);
        assert_eq!(alpha(&img, 50, 10), 0);
        assert_eq!(alpha(&img, 50, 90), 0);
    }

    #[test]
    fn a_gap_between_runs_stays_empty_and_spans_fill_their_columns() {
        let runs = vec![vec![[0.0, 5.0], [3.0, 5.0]], vec![[7.0, 5.0], [10.0, 5.0]]];
        let s = [Series {
            runs: &runs,
            colour: egui::Color32::WHITE,
            width_px: 2.0,
        }];
        let b = Bounds {
            x: (0.0, 10.0),
            y: (0.0, 10.0),
        };
        let img = raster(&s, &[(8.0, 9.0)], egui::Color32::BLUE, b, [100, 100]);
        assert!(alpha(&img, 20, 50) > 200);
        assert_eq!(alpha(&img, 50, 50), 0, "the gap is drawn");
        assert!(alpha(&img, 85, 5) > 200, "the span is missing at its top");
        assert!(img.pixels[5 * 100 + 85].b() > 200);
        assert_eq!(alpha(&img, 75, 5), 0);
    }

    #[test]
    fn bounds_cover_every_point_with_padding_in_y() {
        let runs = vec![vec![[1.0, -2.0], [4.0, 8.0]], vec![[6.0, f64::NAN]]];
        let s = [Series {
            runs: &runs,
            colour: egui::Color32::WHITE,
            width_px: 1.0,
        }];
        let b = Bounds::of(&s).expect("points");
        assert_eq!(b.x, (1.0, 4.0));
        assert!(b.y.0 < -2.0 && b.y.1 > 8.0);
        assert!(Bounds::of(&[]).is_none());
    }
}
