//! A learning-curve PNG without a plotting dependency: axes, grid, one line
//! per series and a 5×7 bitmap font for labels. Enough for a person to read
//! episode-1 vs episode-4 return against frames.

use std::path::Path;

use anyhow::{Context, Result};

use crate::config::TrainConfig;
use crate::trainer::CurvePoint;

const W: usize = 1100;
const H: usize = 540;
const LEFT: usize = 70;
/// The legend lives in the right margin, outside the data.
const RIGHT: usize = 300;
/// Room for the title and, below it, the y-axis label.
const TOP: usize = 70;
const BOTTOM: usize = 60;

/// 5×7 glyphs, one byte per row (low 5 bits, MSB left).
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [28, 18, 17, 17, 17, 18, 28],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 10, 4, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        '/' => [1, 1, 2, 4, 8, 16, 16],
        ',' => [0, 0, 0, 0, 12, 4, 8],
        '_' => [0, 0, 0, 0, 0, 0, 31],
        '+' => [0, 4, 4, 31, 4, 4, 0],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        _ => [0; 7],
    }
}

struct Canvas {
    px: Vec<u8>,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
            let i = (y as usize * W + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&rgb);
        }
    }

    /// Mixes `rgb` into the pixel with weight `alpha`.
    fn blend(&mut self, x: i64, y: i64, rgb: [u8; 3], alpha: f64) {
        if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
            let i = (y as usize * W + x as usize) * 3;
            for (k, &c) in rgb.iter().enumerate() {
                let old = f64::from(self.px[i + k]);
                self.px[i + k] = (old + (f64::from(c) - old) * alpha).round() as u8;
            }
        }
    }

    fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, rgb: [u8; 3]) {
        for (k, c) in s.chars().enumerate() {
            let g = glyph(c);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (1 << (4 - col)) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                self.put(
                                    x + (k as i64 * 6 + col) * scale + dx,
                                    y + row as i64 * scale + dy,
                                    rgb,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), rgb: [u8; 3], width: i64) {
        let steps = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            for d in -(width / 2)..=(width / 2) {
                self.put(x as i64 + d, y as i64, rgb);
                self.put(x as i64, y as i64 + d, rgb);
            }
        }
    }
}

fn label(v: f64) -> String {
    if v >= 1e5 {
        format!("{:.1}M", v / 1e6)
    } else if v >= 1e3 {
        format!("{:.0}K", v / 1e3)
    } else {
        format!("{v:.0}")
    }
}

/// Series of (x, y) drawn with a colour and a legend name.
pub struct Series<'a> {
    /// Legend text.
    pub name: &'a str,
    /// Line colour.
    pub rgb: [u8; 3],
    /// Points.
    pub points: Vec<(f64, f64)>,
    /// A shaded band (x, low, high) around the line (empty: none).
    pub band: Vec<(f64, f64, f64)>,
}

/// Distinct line colours for up to 10 series (then they repeat).
pub const PALETTE: [[u8; 3]; 10] = [
    [220, 60, 40],
    [70, 110, 200],
    [40, 160, 80],
    [150, 80, 190],
    [230, 150, 30],
    [30, 170, 180],
    [120, 120, 120],
    [200, 80, 150],
    [140, 110, 60],
    [20, 20, 20],
];

/// Draws `series` (y in [0, 1]) against x into a PNG at `out`; the x axis
/// runs to `x_max` (default: the largest x drawn).
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    x_max: Option<f64>,
    out: &Path,
) -> Result<()> {
    let mut c = Canvas {
        px: vec![255; W * H * 3],
    };
    let x_max = x_max.unwrap_or_else(|| {
        series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.0))
            .fold(1.0f64, f64::max)
    });
    // Bands first, blended, so every line stays visible on top.
    {
        let (pw, ph) = ((W - LEFT - RIGHT) as f64, (H - TOP - BOTTOM) as f64);
        for s in series {
            for w in s.band.windows(2) {
                let (x0, x1) = (
                    LEFT as f64 + w[0].0 / x_max * pw,
                    LEFT as f64 + w[1].0 / x_max * pw,
                );
                for px in x0 as i64..=(x1 as i64) {
                    let t = if x1 > x0 {
                        (px as f64 - x0) / (x1 - x0)
                    } else {
                        0.0
                    };
                    let lo = w[0].1 + (w[1].1 - w[0].1) * t;
                    let hi = w[0].2 + (w[1].2 - w[0].2) * t;
                    let y_hi = TOP as f64 + (1.0 - hi.clamp(0.0, 1.0)) * ph;
                    let y_lo = TOP as f64 + (1.0 - lo.clamp(0.0, 1.0)) * ph;
                    for py in y_hi as i64..=(y_lo as i64) {
                        c.blend(px, py, s.rgb, 0.18);
                    }
                }
            }
        }
    }
    let (pw, ph) = ((W - LEFT - RIGHT) as f64, (H - TOP - BOTTOM) as f64);
    let to_px = |x: f64, y: f64| {
        (
            LEFT as f64 + x / x_max * pw,
            TOP as f64 + (1.0 - y.clamp(0.0, 1.0)) * ph,
        )
    };
    for i in 0..=5 {
        let y = i as f64 / 5.0;
        let (_, py) = to_px(0.0, y);
        c.line(
            (LEFT as f64, py),
            ((W - RIGHT) as f64, py),
            [225, 225, 225],
            1,
        );
        c.text(
            LEFT as i64 - 36,
            py as i64 - 7,
            &format!("{y:.1}"),
            2,
            [60, 60, 60],
        );
        let x = x_max * i as f64 / 5.0;
        let (px, _) = to_px(x, 0.0);
        c.line(
            (px, TOP as f64),
            (px, (H - BOTTOM) as f64),
            [225, 225, 225],
            1,
        );
        c.text(
            px as i64 - 14,
            (H - BOTTOM) as i64 + 8,
            &label(x),
            2,
            [60, 60, 60],
        );
    }
    c.line(
        (LEFT as f64, TOP as f64),
        (LEFT as f64, (H - BOTTOM) as f64),
        [0, 0, 0],
        2,
    );
    c.line(
        (LEFT as f64, (H - BOTTOM) as f64),
        ((W - RIGHT) as f64, (H - BOTTOM) as f64),
        [0, 0, 0],
        2,
    );
    c.text(LEFT as i64, 10, title, 2, [0, 0, 0]);
    c.text((W / 2) as i64 - 40, (H - 22) as i64, x_label, 2, [0, 0, 0]);
    c.text(6, TOP as i64 - 22, y_label, 2, [0, 0, 0]);
    for (k, s) in series.iter().enumerate() {
        for w in s.points.windows(2) {
            c.line(to_px(w[0].0, w[0].1), to_px(w[1].0, w[1].1), s.rgb, 3);
        }
        if s.points.len() == 1 {
            let (x, y) = to_px(s.points[0].0, s.points[0].1);
            c.line((x - 3.0, y), (x + 3.0, y), s.rgb, 5);
        }
        let lx = (W - RIGHT + 16) as i64;
        let ly = TOP as i64 + 10 + k as i64 * 22;
        c.line(
            (lx as f64, ly as f64 + 7.0),
            (lx as f64 + 24.0, ly as f64 + 7.0),
            s.rgb,
            4,
        );
        c.text(lx + 32, ly, s.name, 2, [0, 0, 0]);
    }
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), W as u32, H as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header()?;
    w.write_image_data(&c.px)?;
    w.finish()?;
    Ok(())
}

/// Episode-1 and episode-N evaluation return against frames.
pub fn learning_curve(curve: &[CurvePoint], cfg: &TrainConfig, out: &Path) -> Result<()> {
    let n = cfg.run.episodes_per_task;
    let pick = |k: usize| {
        curve
            .iter()
            .map(|p| {
                (
                    p.frames as f64,
                    p.eval.returns.get(k).copied().unwrap_or(0.0),
                )
            })
            .collect()
    };
    let last_name = format!("EPISODE {n}");
    let series = [
        Series {
            name: "EPISODE 1",
            rgb: [70, 110, 200],
            points: pick(0),
            band: Vec::new(),
        },
        Series {
            name: &last_name,
            rgb: [220, 60, 40],
            points: pick(n - 1),
            band: Vec::new(),
        },
    ];
    let title = format!(
        "{} ON {}",
        cfg.run.variant,
        cfg.run.env_id.trim_start_matches("MiniGrid-")
    );
    line_chart(
        &title,
        "FRAMES",
        "RETURN (HELD-OUT, GREEDY)",
        &series,
        Some(cfg.run.total_frames as f64),
        out,
    )
}
