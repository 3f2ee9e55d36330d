//! Captions and the body-colour legend drawn onto rendered frames (exported images and
//! movies carry them; the app shows the same facts in its own widgets).
//!
//! Glyphs come from ab_glyph with the Ubuntu font egui ships (`epaint_default_fonts`), so
//! exports look like the app without a font file of our own. Only the compositing of
//! coverage and flat boxes is written here: a few lines of alpha blending.

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use std::sync::OnceLock;

/// An sRGB RGBA image, rows top to bottom.
pub struct Image<'a> {
    pub rgba: &'a mut [u8],
    pub w: u32,
    pub h: u32,
}

fn font() -> Option<&'static FontRef<'static>> {
    static FONT: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT.get_or_init(|| FontRef::try_from_slice(epaint_default_fonts::UBUNTU_LIGHT).ok())
        .as_ref()
}

impl Image<'_> {
    /// Blends `colour` at `alpha` (0..1) into the pixel, ignoring pixels outside.
    fn blend(&mut self, x: i64, y: i64, colour: [u8; 3], alpha: f32) {
        if x < 0 || y < 0 || x >= self.w as i64 || y >= self.h as i64 || alpha <= 0.0 {
            return;
        }
        let i = ((y as usize) * self.w as usize + x as usize) * 4;
        let a = alpha.min(1.0);
        for (c, dst) in colour.iter().zip(&mut self.rgba[i..i + 3]) {
            *dst = (*dst as f32 * (1.0 - a) + *c as f32 * a).round() as u8;
        }
        self.rgba[i + 3] = 255;
    }

    /// A filled box (x, y, w, h in pixels) at `alpha`.
    pub fn fill_rect(&mut self, x: i64, y: i64, w: i64, h: i64, colour: [u8; 3], alpha: f32) {
        for yy in y.max(0)..(y + h).min(self.h as i64) {
            for xx in x.max(0)..(x + w).min(self.w as i64) {
                self.blend(xx, yy, colour, alpha);
            }
        }
    }

    /// Draws `text` with its top-left corner at (x, y), `px` pixels high; returns the
    /// text's width in pixels.
    pub fn text(&mut self, x: f32, y: f32, px: f32, text: &str, colour: [u8; 3]) -> f32 {
        let Some(font) = font() else {
            return 0.0;
        };
        let scaled = font.as_scaled(PxScale::from(px));
        let mut caret = x;
        let baseline = y + scaled.ascent();
        let mut last = None;
        for ch in text.chars() {
            let id = scaled.glyph_id(ch);
            if let Some(prev) = last {
                caret += scaled.kern(prev, id);
            }
            let glyph = id.with_scale_and_position(px, ab_glyph::point(caret, baseline));
            caret += scaled.h_advance(id);
            last = Some(id);
            if let Some(outline) = font.outline_glyph(glyph) {
                let b = outline.px_bounds();
                outline.draw(|gx, gy, c| {
                    self.blend(
                        b.min.x as i64 + gx as i64,
                        b.min.y as i64 + gy as i64,
                        colour,
                        c,
                    );
                });
            }
        }
        caret - x
    }

    /// The width `text` would take at `px`.
    pub fn text_width(px: f32, text: &str) -> f32 {
        let Some(font) = font() else {
            return 0.0;
        };
        let scaled = font.as_scaled(PxScale::from(px));
        let mut w = 0.0;
        let mut last = None;
        for ch in text.chars() {
            let id = scaled.glyph_id(ch);
            if let Some(prev) = last {
                w += scaled.kern(prev, id);
            }
            w += scaled.h_advance(id);
            last = Some(id);
        }
        w
    }
}

/// Text size for an image: readable at 640 x 360 and at 3840 x 2160.
pub fn text_px(h: u32) -> f32 {
    (h as f32 / 40.0).clamp(11.0, 48.0)
}

/// Caption lines at the top left, on a dark translucent box.
pub fn caption(img: &mut Image<'_>, lines: &[String]) {
    if lines.is_empty() {
        return;
    }
    let px = text_px(img.h);
    let pad = px * 0.5;
    let line_h = px * 1.25;
    let w = lines
        .iter()
        .map(|l| Image::text_width(px, l))
        .fold(0.0, f32::max);
    img.fill_rect(
        0,
        0,
        (w + 2.0 * pad).ceil() as i64,
        (lines.len() as f32 * line_h + 2.0 * pad).ceil() as i64,
        [10, 11, 14],
        0.65,
    );
    for (i, l) in lines.iter().enumerate() {
        img.text(pad, pad + i as f32 * line_h, px, l, [235, 235, 235]);
    }
}

/// The legend (a colour swatch and a name per entry) at the bottom left.
pub fn legend(img: &mut Image<'_>, entries: &[(String, [u8; 3])]) {
    if entries.is_empty() {
        return;
    }
    let px = text_px(img.h) * 0.85;
    let pad = px * 0.5;
    let line_h = px * 1.3;
    let swatch = px * 0.8;
    let w = entries
        .iter()
        .map(|(n, _)| Image::text_width(px, n))
        .fold(0.0, f32::max)
        + swatch
        + pad;
    let box_h = entries.len() as f32 * line_h + 2.0 * pad;
    let top = img.h as f32 - box_h;
    img.fill_rect(
        0,
        top as i64,
        (w + 2.0 * pad).ceil() as i64,
        box_h.ceil() as i64,
        [10, 11, 14],
        0.65,
    );
    for (i, (name, colour)) in entries.iter().enumerate() {
        let y = top + pad + i as f32 * line_h;
        let sy = y + (line_h - swatch) * 0.35;
        img.fill_rect(
            pad as i64,
            sy as i64,
            swatch as i64,
            swatch as i64,
            *colour,
            1.0,
        );
        img.text(pad + swatch + pad, y, px, name, [225, 225, 225]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_marks_pixels_inside_its_box_only() {
        let (w, h) = (200u32, 60u32);
        let mut rgba = vec![0u8; (w * h * 4) as usize];
        let mut img = Image {
            rgba: &mut rgba,
            w,
            h,
        };
        let width = img.text(10.0, 10.0, 20.0, "Head 1-7", [255, 255, 255]);
        assert!(width > 40.0 && width < 150.0, "{width}");
        let lit = |x: u32, y: u32| rgba[((y * w + x) * 4) as usize] > 100;
        let inside = (10..10 + width as u32)
            .flat_map(|x| (10..34).map(move |y| (x, y)))
            .filter(|&(x, y)| lit(x, y))
            .count();
        assert!(inside > 50, "only {inside} pixels lit");
        let outside = (0..w)
            .flat_map(|x| (40..h).map(move |y| (x, y)))
            .filter(|&(x, y)| lit(x, y))
            .count();
        assert_eq!(outside, 0);
    }

    #[test]
    fn the_legend_swatches_carry_their_colours() {
        let (w, h) = (320u32, 240u32);
        let mut rgba = vec![0u8; (w * h * 4) as usize];
        let mut img = Image {
            rgba: &mut rgba,
            w,
            h,
        };
        legend(
            &mut img,
            &[
                ("Head".into(), [250, 10, 10]),
                ("Torso".into(), [10, 250, 10]),
            ],
        );
        let red = rgba
            .chunks(4)
            .filter(|p| p[0] == 250 && p[1] == 10 && p[2] == 10)
            .count();
        let green = rgba.chunks(4).filter(|p| p[0] == 10 && p[1] == 250).count();
        assert!(red > 20 && green > 20, "{red} {green}");
        // The legend sits at the bottom: the top half is untouched.
        assert!(rgba[..(w * h * 2) as usize].iter().all(|&b| b == 0));
    }
}
