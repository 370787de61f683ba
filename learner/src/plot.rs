//! Line charts as PNG: a learning curve per run, the study report's
//! method/ablation/adaptation figures. Text is a real font (see `raster`),
//! the legend sits outside the data, the y label runs along its axis, frames
//! are in millions, and several seeds of one method draw a band.

use std::path::Path;

use anyhow::Result;

use crate::config::TrainConfig;
use crate::raster::{Anchor, Canvas, Face, Rgb, Style};
use crate::trainer::CurvePoint;

const W: usize = 1200;
const H: usize = 600;
/// Room for the y tick labels and the vertical y-axis label.
const LEFT: f64 = 90.0;
/// The legend lives in the right margin, outside the data.
const RIGHT: f64 = 290.0;
/// The title.
const TOP: f64 = 60.0;
/// The x tick labels and the x-axis label.
const BOTTOM: f64 = 70.0;

const INK: Rgb = [30, 30, 30];
const MUTED: Rgb = [90, 90, 90];
const GRID: Rgb = [228, 228, 228];

/// What the x axis counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum XAxis {
    /// Environment frames, from 0, ticks in millions (or thousands).
    Frames,
    /// Small whole numbers (episodes): a tick at each, from the first x.
    Count,
}

/// A chart's labels and axes.
#[derive(Clone, Copy, Debug)]
pub struct Chart<'a> {
    /// Title, above the data.
    pub title: &'a str,
    /// Under the x axis.
    pub x_label: &'a str,
    /// Along the y axis.
    pub y_label: &'a str,
    /// What x counts.
    pub x_axis: XAxis,
    /// The x axis runs to this (default: the largest x drawn).
    pub x_max: Option<f64>,
}

/// Series of (x, y) drawn with a colour and a legend name.
pub struct Series<'a> {
    /// Legend text.
    pub name: &'a str,
    /// Line colour.
    pub rgb: Rgb,
    /// Points.
    pub points: Vec<(f64, f64)>,
    /// A shaded band (x, low, high) around the line (empty: none).
    pub band: Vec<(f64, f64, f64)>,
    /// A thin continuation after `points` (empty: none): a seed mean
    /// over fewer seeds, past where every seed has data.
    pub tail: Vec<(f64, f64)>,
}

/// Distinct line colours for up to 10 series (then they repeat).
pub const PALETTE: [Rgb; 10] = [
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

/// Tick positions and labels for frames from 0 to `max`: a round step in
/// millions (thousands below 1M) giving 4 to 8 intervals.
fn frame_ticks(max: f64) -> Vec<(f64, String)> {
    let max = max.max(1.0);
    let unit = if max >= 1e6 { 1e6 } else { 1e3 };
    let suffix = if unit == 1e6 { "M" } else { "k" };
    let span = max / unit;
    let step = [
        0.1, 0.2, 0.25, 0.5, 1.0, 2.0, 2.5, 5.0, 10.0, 20.0, 25.0, 50.0, 100.0, 200.0, 250.0, 500.0,
    ]
    .into_iter()
    .find(|s| span / s <= 8.0)
    .unwrap_or(1000.0);
    let mut ticks = Vec::new();
    let mut k = 0u32;
    loop {
        let v = f64::from(k) * step;
        if v > span + 1e-9 {
            break;
        }
        let text = if k == 0 {
            "0".to_owned()
        } else if (v - v.round()).abs() < 1e-9 {
            format!("{v:.0}{suffix}")
        } else if (v * 10.0 - (v * 10.0).round()).abs() < 1e-9 {
            format!("{v:.1}{suffix}")
        } else {
            format!("{v:.2}{suffix}")
        };
        ticks.push((v * unit, text));
        k += 1;
    }
    ticks
}

/// Draws `series` (y in [0, 1]) into a PNG at `out`.
pub fn line_chart(chart: &Chart, series: &[Series], out: &Path) -> Result<()> {
    let mut c = Canvas::new(W, H, [255; 3]);
    let xs = || series.iter().flat_map(|s| s.points.iter().map(|p| p.0));
    let x_max = chart
        .x_max
        .unwrap_or_else(|| xs().fold(f64::MIN, f64::max))
        .max(1.0);
    let x_min = match chart.x_axis {
        XAxis::Frames => 0.0,
        XAxis::Count => xs().fold(f64::MAX, f64::min).min(x_max - 1.0),
    };
    let (x0, x1) = (LEFT, W as f64 - RIGHT);
    let (y0, y1) = (TOP, H as f64 - BOTTOM);
    let px = |x: f64| x0 + (x - x_min) / (x_max - x_min) * (x1 - x0);
    let py = |y: f64| y1 - y.clamp(0.0, 1.0) * (y1 - y0);

    let ticks: Vec<(f64, String)> = match chart.x_axis {
        XAxis::Frames => frame_ticks(x_max),
        XAxis::Count => (x_min.round() as i64..=x_max.round() as i64)
            .map(|k| (k as f64, k.to_string()))
            .collect(),
    };
    for k in 0..=5 {
        let y = f64::from(k) / 5.0;
        c.line((x0, py(y)), (x1, py(y)), GRID, 1.0);
        c.text(
            x0 - 10.0,
            py(y) + 5.0,
            &format!("{y:.1}"),
            Style::new(15.0, Face::Regular, MUTED),
            Anchor::Right,
        );
    }
    for (x, text) in &ticks {
        c.line((px(*x), y0), (px(*x), y1), GRID, 1.0);
        c.line((px(*x), y1), (px(*x), y1 + 5.0), INK, 1.5);
        c.text(
            px(*x),
            y1 + 24.0,
            text,
            Style::new(15.0, Face::Regular, MUTED),
            Anchor::Center,
        );
    }
    // Bands first, so every line stays visible on top.
    for s in series {
        let band: Vec<(f64, f64, f64)> = s
            .band
            .iter()
            .map(|&(x, lo, hi)| (px(x), py(lo), py(hi)))
            .collect();
        c.fill_between(&band, s.rgb, 0.16);
    }
    c.line((x0, y0), (x0, y1), INK, 1.5);
    c.line((x0, y1), (x1, y1), INK, 1.5);
    c.text(
        x0,
        36.0,
        chart.title,
        Style::new(20.0, Face::Bold, INK),
        Anchor::Left,
    );
    c.text(
        (x0 + x1) / 2.0,
        H as f64 - 18.0,
        chart.x_label,
        Style::new(16.0, Face::Regular, INK),
        Anchor::Center,
    );
    c.text_vertical(
        28.0,
        (y0 + y1) / 2.0,
        chart.y_label,
        Style::new(16.0, Face::Regular, INK),
    );
    for (k, s) in series.iter().enumerate() {
        let pts: Vec<(f64, f64)> = s.points.iter().map(|&(x, y)| (px(x), py(y))).collect();
        c.polyline(&pts, s.rgb, 2.5);
        if let [only] = pts.as_slice() {
            c.line(*only, *only, s.rgb, 7.0);
        }
        let tail: Vec<(f64, f64)> = pts
            .last()
            .into_iter()
            .copied()
            .chain(s.tail.iter().map(|&(x, y)| (px(x), py(y))))
            .collect();
        c.polyline(&tail, s.rgb, 1.2);
        let lx = x1 + 24.0;
        let ly = y0 + 14.0 + k as f64 * 26.0;
        c.line((lx, ly - 5.0), (lx + 26.0, ly - 5.0), s.rgb, 3.5);
        c.text(
            lx + 36.0,
            ly,
            s.name,
            Style::new(15.0, Face::Regular, INK),
            Anchor::Left,
        );
    }
    c.save_png(out)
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
    let last_name = format!("episode {n}");
    let series = [
        Series {
            name: "episode 1",
            rgb: [70, 110, 200],
            points: pick(0),
            band: Vec::new(),
            tail: Vec::new(),
        },
        Series {
            name: &last_name,
            rgb: [220, 60, 40],
            points: pick(n - 1),
            band: Vec::new(),
            tail: Vec::new(),
        },
    ];
    let title = format!(
        "{} on {}",
        cfg.run.variant,
        cfg.run.env_id.trim_start_matches("MiniGrid-")
    );
    let chart = Chart {
        title: &title,
        x_label: "frames",
        y_label: "held-out return (greedy)",
        x_axis: XAxis::Frames,
        x_max: Some(cfg.run.total_frames as f64),
    };
    line_chart(&chart, &series, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_ticks_are_round_millions_or_thousands() {
        let labels =
            |max: f64| -> Vec<String> { frame_ticks(max).into_iter().map(|t| t.1).collect() };
        assert_eq!(labels(5e6), ["0", "1M", "2M", "3M", "4M", "5M"]);
        assert_eq!(labels(2.5e6), ["0", "0.5M", "1M", "1.5M", "2M", "2.5M"]);
        assert_eq!(labels(5e5), ["0", "100k", "200k", "300k", "400k", "500k"]);
        assert_eq!(labels(1.2e7), ["0", "2M", "4M", "6M", "8M", "10M", "12M"]);
        for max in [1e3, 3e4, 7.7e5, 5e6, 3.3e7] {
            let t = frame_ticks(max);
            assert!((4..=9).contains(&t.len()), "{max}: {t:?}");
            assert!(t.last().expect("ticks").0 <= max * (1.0 + 1e-9));
        }
    }

    #[test]
    fn a_chart_draws_lines_bands_and_its_legend_outside_the_data() {
        let out = std::env::temp_dir().join(format!("bimrl-chart-{}.png", std::process::id()));
        let series = [
            Series {
                name: "bimrl (n=2)",
                rgb: PALETTE[0],
                points: vec![(0.0, 0.0), (2.5e6, 0.5), (5e6, 0.9)],
                band: vec![(0.0, 0.0, 0.1), (2.5e6, 0.3, 0.7), (5e6, 0.8, 1.0)],
                tail: Vec::new(),
            },
            Series {
                name: "rl2 (n=2)",
                rgb: PALETTE[1],
                points: vec![(0.0, 0.2), (1e6, 0.2)],
                band: Vec::new(),
                tail: vec![(5e6, 0.2)],
            },
        ];
        let chart = Chart {
            title: "MultiRoom-N4-S5-v1: episode-4 return",
            x_label: "frames",
            y_label: "held-out return (greedy)",
            x_axis: XAxis::Frames,
            x_max: Some(5e6),
        };
        line_chart(&chart, &series, &out).expect("chart");
        let file = std::fs::File::open(&out).expect("png");
        let mut reader = png::Decoder::new(std::io::BufReader::new(file))
            .read_info()
            .expect("png");
        let mut px = vec![0; reader.output_buffer_size().expect("size")];
        let info = reader.next_frame(&mut px).expect("frame");
        assert_eq!((info.width, info.height), (W as u32, H as u32));
        let at = |x: usize, y: usize| {
            let i = (y * W + x) * 3;
            [px[i], px[i + 1], px[i + 2]]
        };
        // The line's midpoint is line-coloured; the band around it tinted.
        let (mx, my) = (
            (LEFT + (W as f64 - RIGHT)) / 2.0,
            (H as f64 - BOTTOM) - 0.5 * (H as f64 - BOTTOM - TOP),
        );
        let line = at(mx as usize, my as usize);
        assert!(line[0] > 150 && line[1] < 120, "{line:?}");
        let band = at(mx as usize, (my - 40.0) as usize);
        assert!(band[0] > 240 && band[1] < 240 && band[1] > 180, "{band:?}");
        // The second series runs at y = 0.2 on a whole pixel row: 2.5 px wide
        // up to 1M frames, then its tail goes on to 5M, 1.2 px wide, so the
        // rows 1.5 px off the line are tinted before 1M and white after.
        let y = ((H as f64 - BOTTOM) - 0.2 * (H as f64 - BOTTOM - TOP)) as usize;
        let x_at = |f: f64| (LEFT + f / 5e6 * (W as f64 - RIGHT - LEFT)) as usize;
        let blue = |p: [u8; 3]| p[2] > 180 && p[0] < 180;
        for x in [x_at(0.5e6), x_at(3.3e6), x_at(4.5e6)] {
            assert!(blue(at(x, y)), "line at {x}: {:?}", at(x, y));
        }
        assert!(at(x_at(0.5e6), y - 2)[0] < 250, "the line is thick");
        assert_eq!(at(x_at(3.3e6), y - 2), [255; 3], "the tail is thin");
        // Legend: red ink right of the plot area.
        let legend_red = (W - RIGHT as usize + 20..W - RIGHT as usize + 55)
            .any(|x| (60..90).any(|y| at(x, y)[0] > 150 && at(x, y)[1] < 120));
        assert!(legend_red);
        // The y label is vertical, left of the tick labels, clear of the title.
        let dark = |x: usize, y: usize| at(x, y)[0] < 120;
        let label_rows = (0..H).filter(|&y| (14..34).any(|x| dark(x, y))).count();
        assert!(label_rows > 80, "{label_rows} rows of y label");
        assert!(!(0..TOP as usize).any(|y| (14..34).any(|x| dark(x, y))));
        std::fs::remove_file(&out).ok();
    }
}
