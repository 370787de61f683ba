//! An RGB canvas with anti-aliased text, lines and fills, shared by the
//! charts (`plot`) and the agent videos (`video`): enough drawing for a
//! person to read a figure, without a plotting or GUI dependency.
//!
//! Text is DejaVu Sans, embedded at build time from the `dejavu` crate and
//! rasterised with `ab_glyph`, so a figure looks the same on every machine
//! and needs no system font.

use std::path::Path;
use std::sync::OnceLock;

use ab_glyph::{point, Font, FontRef, PxScale, ScaleFont};
use anyhow::{Context, Result};

/// RGB colour.
pub type Rgb = [u8; 3];

/// The typefaces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Face {
    /// DejaVu Sans.
    Regular,
    /// DejaVu Sans Bold.
    Bold,
}

fn font(face: Face) -> &'static FontRef<'static> {
    static REGULAR: OnceLock<FontRef<'static>> = OnceLock::new();
    static BOLD: OnceLock<FontRef<'static>> = OnceLock::new();
    let (cell, bytes) = match face {
        Face::Regular => (&REGULAR, dejavu::sans::regular()),
        Face::Bold => (&BOLD, dejavu::sans::bold()),
    };
    // The bytes are a font compiled into the binary: failing to parse them
    // is a build defect, caught by this module's tests.
    cell.get_or_init(|| FontRef::try_from_slice(bytes).expect("the embedded DejaVu font parses"))
}

/// How a text looks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Style {
    /// Size in pixels (the em square).
    pub size: f32,
    /// Typeface.
    pub face: Face,
    /// Colour.
    pub rgb: Rgb,
}

impl Style {
    /// `size` px of `face` in `rgb`.
    pub const fn new(size: f32, face: Face, rgb: Rgb) -> Style {
        Style { size, face, rgb }
    }
}

/// Where a text's anchor point sits on the text.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Anchor {
    /// Anchor at the text's left end.
    Left,
    /// Anchor at the text's middle.
    Center,
    /// Anchor at the text's right end.
    Right,
}

/// An RGB image being drawn.
#[derive(Clone, Debug)]
pub struct Canvas {
    width: usize,
    height: usize,
    px: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with `fill`.
    pub fn new(width: usize, height: usize, fill: Rgb) -> Canvas {
        let mut px = vec![fill[0]; width * height * 3];
        if fill[1..].iter().any(|&c| c != fill[0]) {
            px.chunks_exact_mut(3)
                .for_each(|p| p.copy_from_slice(&fill));
        }
        Canvas { width, height, px }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The pixels, row-major RGB.
    pub fn pixels(&self) -> &[u8] {
        &self.px
    }

    /// The pixel at (x, y).
    pub fn pixel(&self, x: usize, y: usize) -> Rgb {
        let i = (y * self.width + x) * 3;
        [self.px[i], self.px[i + 1], self.px[i + 2]]
    }

    /// Mixes `rgb` into the pixel with weight `alpha` (0..1); outside the
    /// canvas nothing happens.
    pub fn blend(&mut self, x: i64, y: i64, rgb: Rgb, alpha: f64) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let a = alpha.clamp(0.0, 1.0);
        let i = (y as usize * self.width + x as usize) * 3;
        for (k, &c) in rgb.iter().enumerate() {
            let old = f64::from(self.px[i + k]);
            self.px[i + k] = (old + (f64::from(c) - old) * a).round() as u8;
        }
    }

    /// A filled rectangle of pixels [x0, x1) × [y0, y1).
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, rgb: Rgb) {
        for y in y0.max(0)..y1.min(self.height as i64) {
            for x in x0.max(0)..x1.min(self.width as i64) {
                self.blend(x, y, rgb, 1.0);
            }
        }
    }

    /// Copies `img` (row-major RGB, `w` × `h`) with its top-left at (x, y),
    /// clipped to the canvas.
    pub fn paste(&mut self, x: i64, y: i64, w: usize, h: usize, img: &[u8]) {
        let (cw, ch) = (self.width as i64, self.height as i64);
        let (c0, c1) = ((-x).max(0), (cw - x).min(w as i64));
        if c0 >= c1 {
            return;
        }
        for row in 0..h as i64 {
            let ty = y + row;
            if ty < 0 || ty >= ch {
                continue;
            }
            let src = ((row * w as i64 + c0) * 3) as usize;
            let dst = ((ty * cw + x + c0) * 3) as usize;
            let n = ((c1 - c0) * 3) as usize;
            self.px[dst..dst + n].copy_from_slice(&img[src..src + n]);
        }
    }

    /// Row `y`'s pixels (RGB).
    pub fn row(&self, y: usize) -> &[u8] {
        &self.px[y * self.width * 3..(y + 1) * self.width * 3]
    }

    /// An anti-aliased line of `width` pixels between two points (pixel
    /// centres at integer + 0.5), with round ends.
    pub fn line(&mut self, a: (f64, f64), b: (f64, f64), rgb: Rgb, width: f64) {
        let r = width / 2.0;
        let (x0, x1) = (a.0.min(b.0) - r - 1.0, a.0.max(b.0) + r + 1.0);
        let (y0, y1) = (a.1.min(b.1) - r - 1.0, a.1.max(b.1) + r + 1.0);
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len2 = dx * dx + dy * dy;
        for y in y0.floor() as i64..=y1.ceil() as i64 {
            for x in x0.floor() as i64..=x1.ceil() as i64 {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let t = if len2 > 0.0 {
                    (((px - a.0) * dx + (py - a.1) * dy) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let (cx, cy) = (a.0 + t * dx, a.1 + t * dy);
                let d = ((px - cx).powi(2) + (py - cy).powi(2)).sqrt();
                let cover = (r + 0.5 - d).clamp(0.0, 1.0);
                if cover > 0.0 {
                    self.blend(x, y, rgb, cover);
                }
            }
        }
    }

    /// A polyline through `points` (joints drawn once per segment: a joint
    /// darkens slightly where two anti-aliased ends overlap, which is not
    /// visible at these widths).
    pub fn polyline(&mut self, points: &[(f64, f64)], rgb: Rgb, width: f64) {
        for w in points.windows(2) {
            self.line(w[0], w[1], rgb, width);
        }
    }

    /// Fills the area between two curves over x, `lower` and `upper`
    /// given as (x, y) at the same x positions, blending `rgb` with
    /// `alpha` once per pixel.
    pub fn fill_between(&mut self, band: &[(f64, f64, f64)], rgb: Rgb, alpha: f64) {
        let Some(first) = band.first() else {
            return;
        };
        let last = band.last().map_or(first.0, |b| b.0);
        for x in first.0.floor() as i64..=last.ceil() as i64 {
            let xc = x as f64 + 0.5;
            if xc < first.0 || xc > last {
                continue;
            }
            // The segment holding this column (band x's ascend).
            let k = band
                .partition_point(|b| b.0 <= xc)
                .clamp(1, band.len().max(2) - 1);
            let (l, r) = (band[k - 1], band.get(k).copied().unwrap_or(band[k - 1]));
            let t = if r.0 > l.0 {
                (xc - l.0) / (r.0 - l.0)
            } else {
                0.0
            };
            let y_a = l.1 + (r.1 - l.1) * t;
            let y_b = l.2 + (r.2 - l.2) * t;
            let (top, bottom) = (y_a.min(y_b), y_a.max(y_b));
            for y in top.floor() as i64..=bottom.ceil() as i64 {
                let (yt, yb) = (y as f64, y as f64 + 1.0);
                let cover = (yb.min(bottom) - yt.max(top)).clamp(0.0, 1.0);
                if cover > 0.0 {
                    self.blend(x, y, rgb, alpha * cover);
                }
            }
        }
    }

    /// Width in pixels of `text` at `size` px.
    pub fn text_width(text: &str, size: f32, face: Face) -> f64 {
        let f = font(face).as_scaled(PxScale::from(size));
        let mut w = 0.0f32;
        let mut prev = None;
        for c in text.chars() {
            let id = f.glyph_id(c);
            if let Some(p) = prev {
                w += f.kern(p, id);
            }
            w += f.h_advance(id);
            prev = Some(id);
        }
        f64::from(w)
    }

    /// Draws `text` with its baseline at `y`, anchored at `x`.
    pub fn text(&mut self, x: f64, y: f64, text: &str, style: Style, anchor: Anchor) {
        let width = Canvas::text_width(text, style.size, style.face);
        let left = match anchor {
            Anchor::Left => x,
            Anchor::Center => x - width / 2.0,
            Anchor::Right => x - width,
        };
        self.glyphs(left, y, text, style.size, style.face, |c, gx, gy, cover| {
            c.blend(gx, gy, style.rgb, f64::from(cover));
        });
    }

    /// Draws `text` turned 90° anticlockwise (reading bottom to top, as a
    /// y-axis label), centred on `y`, its baseline at `x`.
    pub fn text_vertical(&mut self, x: f64, y: f64, text: &str, style: Style) {
        let width = Canvas::text_width(text, style.size, style.face);
        let bottom = y + width / 2.0;
        // Rendered horizontally at the origin, then each pixel (u, v) goes
        // to (x + v, bottom - u).
        self.glyphs(0.0, 0.0, text, style.size, style.face, |c, u, v, cover| {
            c.blend(
                (x as i64) + v,
                (bottom as i64) - u,
                style.rgb,
                f64::from(cover),
            );
        });
    }

    fn glyphs(
        &mut self,
        left: f64,
        baseline: f64,
        text: &str,
        size: f32,
        face: Face,
        mut put: impl FnMut(&mut Canvas, i64, i64, f32),
    ) {
        let f = font(face);
        let scaled = f.as_scaled(PxScale::from(size));
        let mut caret = left as f32;
        let mut prev = None;
        for ch in text.chars() {
            let id = scaled.glyph_id(ch);
            if let Some(p) = prev {
                caret += scaled.kern(p, id);
            }
            let glyph = id.with_scale_and_position(size, point(caret, baseline as f32));
            caret += scaled.h_advance(id);
            prev = Some(id);
            if let Some(outline) = f.outline_glyph(glyph) {
                let b = outline.px_bounds();
                outline.draw(|gx, gy, cover| {
                    put(
                        self,
                        b.min.x as i64 + i64::from(gx),
                        b.min.y as i64 + i64::from(gy),
                        cover,
                    );
                });
            }
        }
    }

    /// Writes the canvas as an 8-bit RGB PNG.
    pub fn save_png(&self, out: &Path) -> Result<()> {
        let file =
            std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
        let mut enc = png::Encoder::new(
            std::io::BufWriter::new(file),
            self.width as u32,
            self.height as u32,
        );
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc
            .write_header()
            .with_context(|| format!("writing {}", out.display()))?;
        w.write_image_data(&self.px)
            .with_context(|| format!("writing {}", out.display()))?;
        w.finish()
            .with_context(|| format!("writing {}", out.display()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inked(c: &Canvas, bg: Rgb) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for y in 0..c.height() {
            for x in 0..c.width() {
                if c.pixel(x, y) != bg {
                    out.push((x, y));
                }
            }
        }
        out
    }

    #[test]
    fn both_embedded_faces_parse_and_draw() {
        for face in [Face::Regular, Face::Bold] {
            let mut c = Canvas::new(200, 40, [255; 3]);
            c.text(
                10.0,
                28.0,
                "Frames 1.5M",
                Style::new(18.0, face, [0; 3]),
                Anchor::Left,
            );
            let ink = inked(&c, [255; 3]);
            assert!(ink.len() > 100, "{face:?}: {} pixels inked", ink.len());
            // Anti-aliased: some pixels are neither background nor ink.
            assert!(ink.iter().any(|&(x, y)| c.pixel(x, y)[0] > 40));
            // Inside the line box: above the baseline by at most the size.
            assert!(ink
                .iter()
                .all(|&(x, y)| (10..200).contains(&x) && (8..34).contains(&y)));
        }
    }

    #[test]
    fn anchors_place_text_where_they_say() {
        let w = Canvas::text_width("Return", 16.0, Face::Regular);
        assert!(w > 30.0 && w < 70.0, "{w}");
        let extent = |anchor| {
            let mut c = Canvas::new(300, 30, [255; 3]);
            c.text(
                150.0,
                20.0,
                "Return",
                Style::new(16.0, Face::Regular, [0; 3]),
                anchor,
            );
            let xs: Vec<usize> = inked(&c, [255; 3]).iter().map(|p| p.0).collect();
            (
                *xs.iter().min().expect("ink") as f64,
                *xs.iter().max().expect("ink") as f64,
            )
        };
        let (l0, _) = extent(Anchor::Left);
        let (_, r1) = extent(Anchor::Right);
        let (c0, c1) = extent(Anchor::Center);
        assert!((l0 - 150.0).abs() <= 3.0, "{l0}");
        assert!((r1 - 150.0).abs() <= 3.0, "{r1}");
        assert!(((c0 + c1) / 2.0 - 150.0).abs() <= 3.0, "{c0} {c1}");
    }

    #[test]
    fn vertical_text_is_taller_than_wide() {
        let mut c = Canvas::new(40, 200, [255; 3]);
        c.text_vertical(
            25.0,
            100.0,
            "Held-out return",
            Style::new(14.0, Face::Regular, [0; 3]),
        );
        let ink = inked(&c, [255; 3]);
        let (xs, ys): (Vec<usize>, Vec<usize>) = ink.iter().copied().unzip();
        let h = ys.iter().max().expect("ink") - ys.iter().min().expect("ink");
        let w = xs.iter().max().expect("ink") - xs.iter().min().expect("ink");
        assert!(h > 3 * w, "{w} x {h}");
        let mid = (ys.iter().max().expect("ink") + ys.iter().min().expect("ink")) / 2;
        assert!((mid as i64 - 100).abs() <= 3, "{mid}");
    }

    #[test]
    fn a_band_is_blended_once_per_pixel() {
        // Three segments sharing end columns: each covered pixel gets the
        // same alpha (the old per-segment fill blended the shared columns
        // twice, which striped the bands).
        let mut c = Canvas::new(100, 50, [255; 3]);
        let band = [
            (10.0, 10.0, 40.0),
            (40.0, 10.0, 40.0),
            (60.0, 10.0, 40.0),
            (90.0, 10.0, 40.0),
        ];
        c.fill_between(&band, [0; 3], 0.5);
        let row: Vec<u8> = (11..89).map(|x| c.pixel(x, 25)[0]).collect();
        assert!(row.iter().all(|&v| v == row[0]), "{row:?}");
        assert_eq!(row[0], 128);
        assert_eq!(c.pixel(5, 25), [255; 3]);
        assert_eq!(c.pixel(50, 5), [255; 3]);
    }

    #[test]
    fn paste_copies_and_clips() {
        let mut c = Canvas::new(4, 3, [0; 3]);
        let img: Vec<u8> = (0..2 * 2 * 3).map(|i| i as u8 + 1).collect();
        c.paste(3, 2, 2, 2, &img);
        assert_eq!(c.pixel(3, 2), [1, 2, 3]);
        assert_eq!(c.pixel(2, 2), [0; 3]);
        c.paste(-1, -1, 2, 2, &img);
        assert_eq!(c.pixel(0, 0), [10, 11, 12]);
        assert_eq!(c.pixel(1, 0), [0; 3]);
    }

    #[test]
    fn lines_are_anti_aliased_and_as_wide_as_asked() {
        let mut c = Canvas::new(60, 60, [255; 3]);
        c.line((10.0, 30.0), (50.0, 30.0), [0; 3], 3.0);
        let column: Vec<u8> = (20..40).map(|y| c.pixel(30, y)[0]).collect();
        let dark = column.iter().filter(|&&v| v < 128).count();
        assert!((2..=4).contains(&dark), "{column:?}");
        let mut d = Canvas::new(60, 60, [255; 3]);
        d.line((10.0, 10.0), (50.0, 45.0), [0; 3], 2.0);
        let partial = inked(&d, [255; 3])
            .iter()
            .filter(|&&(x, y)| d.pixel(x, y)[0] > 30)
            .count();
        assert!(partial > 20, "a diagonal has soft edges: {partial}");
    }
}
