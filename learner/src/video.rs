//! `learner watch`: a trained agent playing held-out tasks, as an animated
//! GIF — every step of all the task's episodes, the full grid beside the
//! agent's 7×7 view, with the episode, step and returns on each frame.
//!
//! The task is played by the same [`Sampler`] the evaluation uses (one
//! slot, the final evaluation's held-out seeds), then replayed action by
//! action in a fresh env for the pictures: MiniGrid is deterministic given
//! the seed and the actions, and the replay checks every reward against the
//! recorded one, so the video is that rollout and not a look-alike.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use common::model::Agent;
use common::rollout::TaskTrajectory;
use common::sampler::{Sampler, SeedStream};
use minigrid::render::{render_full, render_view, RgbImage};
use minigrid::{lookup, Action, MiniGridEnv};
use tch::Device;

use crate::config::TrainConfig;
use crate::raster::{Anchor, Canvas, Face, Rgb, Style};
use crate::recorder::FINAL_EVAL_OFFSET;

/// What to watch and where the GIF goes.
#[derive(Clone, Debug)]
pub struct WatchOptions {
    /// The run dir (its `config.toml`; weights from `final/`, else the
    /// newest intact checkpoint).
    pub run_dir: PathBuf,
    /// Weights dir (`weights.safetensors` + `model.json`) instead of the
    /// run dir's.
    pub weights: Option<PathBuf>,
    /// Index of the first held-out task (the final evaluation's task seeds).
    pub task: u64,
    /// Tasks to play, one after the other in one GIF.
    pub tasks: u64,
    /// Sample actions instead of taking the argmax.
    pub sampled: bool,
    /// The GIF (default: `RUN_DIR/agent-task{task}.gif`).
    pub out: Option<PathBuf>,
    /// Milliseconds per step.
    pub step_ms: u16,
}

/// What `watch` played.
#[derive(Clone, Debug)]
pub struct WatchSummary {
    /// The GIF written.
    pub out: PathBuf,
    /// Frames in it.
    pub frames: usize,
    /// Per task: its seed and its per-episode returns.
    pub tasks: Vec<(u64, Vec<f64>)>,
}

const HEADER: usize = 64;
const MARGIN: usize = 12;
/// The full grid is shrunk by a whole factor until it is at most this wide.
const MAX_GRID_PX: usize = 560;
const INK: Rgb = [25, 25, 25];
const MUTED: Rgb = [95, 95, 95];

/// Loads the run's agent, plays the tasks and writes the GIF.
pub fn watch(opts: &WatchOptions, device: Device) -> Result<WatchSummary> {
    let cfg_path = opts.run_dir.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("reading {} (is it a run dir?)", cfg_path.display()))?;
    let cfg: TrainConfig =
        toml::from_str(&text).with_context(|| format!("parsing {}", cfg_path.display()))?;
    cfg.validate()
        .with_context(|| format!("checking {}", cfg_path.display()))?;
    let spec = lookup(&cfg.run.env_id)?;
    let (agent, source) = load_agent(opts, &cfg, device)?;
    if opts.tasks == 0 {
        bail!("--tasks must be at least 1");
    }
    let episodes = cfg.run.episodes_per_task;
    let mut sampler = Sampler::new(
        &agent.model,
        spec,
        episodes,
        1,
        SeedStream::evaluation(FINAL_EVAL_OFFSET + opts.task),
        device,
    );
    sampler.greedy = !opts.sampled;
    let mut frames: Vec<Canvas> = Vec::new();
    let mut delays: Vec<u16> = Vec::new();
    let mut played = Vec::new();
    for k in 0..opts.tasks {
        let mut traj = None;
        sampler
            .run_round(&agent.model, 0, 1, |t| traj = Some(t))
            .context("playing the task")?;
        let traj = traj.context("the sampler finished no task")?;
        let caption = Caption {
            title: format!(
                "{} on {}: held-out task {} (seed {}), {} actions, weights: {source}",
                cfg.run.variant,
                cfg.run.env_id,
                opts.task + k,
                traj.seed,
                if opts.sampled { "sampled" } else { "greedy" },
            ),
            episodes,
        };
        let returns = replay(
            &traj,
            spec,
            &caption,
            opts.step_ms,
            &mut frames,
            &mut delays,
        )?;
        played.push((traj.seed, returns));
    }
    let out = opts
        .out
        .clone()
        .unwrap_or_else(|| opts.run_dir.join(format!("agent-task{}.gif", opts.task)));
    write_gif(&out, &frames, &delays)?;
    Ok(WatchSummary {
        out,
        frames: frames.len(),
        tasks: played,
    })
}

/// The agent from `--weights`, the run's `final/`, or its newest intact
/// checkpoint; and a few words saying which.
fn load_agent(opts: &WatchOptions, cfg: &TrainConfig, device: Device) -> Result<(Agent, String)> {
    let final_dir = opts.run_dir.join("final");
    if let Some(dir) = opts.weights.as_ref() {
        let agent = Agent::load(dir, device)
            .with_context(|| format!("loading the weights in {}", dir.display()))?;
        return Ok((agent, dir.display().to_string()));
    }
    if final_dir.join("model.json").is_file() {
        let agent = Agent::load(&final_dir, device)
            .with_context(|| format!("loading the weights in {}", final_dir.display()))?;
        return Ok((agent, "final".to_owned()));
    }
    let Some(ckpt) = crate::checkpoint::latest_intact(&opts.run_dir)? else {
        bail!(
            "{} has neither final weights (final/) nor a checkpoint to watch",
            opts.run_dir.display()
        );
    };
    let model_cfg = cfg.model_config()?;
    let mut agent = Agent::new(&model_cfg, device, 0);
    let path = ckpt.join("agent.safetensors");
    agent
        .vs
        .load(&path)
        .with_context(|| format!("loading {}", path.display()))?;
    let name = ckpt
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok((agent, name))
}

struct Caption {
    title: String,
    episodes: usize,
}

/// Replays `traj` in a fresh env, appending one frame per state (each
/// episode's start, then after every action) and returning the episodes'
/// returns. Fails if a replayed reward differs from the recorded one.
fn replay(
    traj: &TaskTrajectory,
    spec: minigrid::EnvSpec,
    caption: &Caption,
    step_ms: u16,
    frames: &mut Vec<Canvas>,
    delays: &mut Vec<u16>,
) -> Result<Vec<f64>> {
    let mut env = MiniGridEnv::new(spec);
    let mut returns: Vec<f64> = Vec::new();
    let step_cs = (step_ms / 10).max(2);
    let mut episode = 0usize;
    let mut step_in_episode = 0usize;
    for (t, &action) in traj.actions.iter().enumerate() {
        if traj.episode_start.get(t).copied().unwrap_or(t == 0) {
            if t > 0 {
                episode += 1;
            }
            env.reset(Some(traj.seed));
            returns.push(0.0);
            step_in_episode = 0;
            frames.push(frame(&env, caption, episode, 0, &returns, None));
            delays.push(step_cs * 4);
        }
        let action = Action::from_index(usize::from(action))
            .with_context(|| format!("step {t}: action {action} is not a MiniGrid action"))?;
        let step = env.step(action);
        step_in_episode += 1;
        let recorded = f64::from(traj.rewards[t]);
        if (step.reward - recorded).abs() > 1e-4 {
            bail!(
                "replaying task seed {} diverged at step {t}: reward {} vs the recorded {recorded}",
                traj.seed,
                step.reward
            );
        }
        if let Some(r) = returns.last_mut() {
            *r += step.reward;
        }
        frames.push(frame(
            &env,
            caption,
            episode,
            step_in_episode,
            &returns,
            Some(action),
        ));
        // Hold the last frame of an episode so its outcome can be read.
        delays.push(if step.done() { step_cs * 12 } else { step_cs });
    }
    Ok(returns)
}

fn action_name(a: Action) -> &'static str {
    match a {
        Action::Left => "left",
        Action::Right => "right",
        Action::Forward => "forward",
        Action::Pickup => "pick up",
        Action::Drop => "drop",
        Action::Toggle => "toggle",
        Action::Done => "done",
    }
}

/// The part of the full-grid picture that holds the layout: the bounding
/// box of the non-empty cells (MultiRoom draws a few rooms on a 25×25 grid
/// that is mostly empty floor nobody can reach).
fn crop_to_layout(env: &MiniGridEnv, img: &RgbImage) -> RgbImage {
    let grid = env.grid();
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for (x, y, cell) in grid.iter() {
        if cell.is_some() {
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
        }
    }
    if x0 > x1 || y0 > y1 {
        return img.clone();
    }
    let tile = img.width / grid.width().max(1);
    let (w, h) = ((x1 - x0 + 1) * tile, (y1 - y0 + 1) * tile);
    let mut pixels = Vec::with_capacity(w * h * 3);
    for y in y0 * tile..(y1 + 1) * tile {
        let row = (y * img.width + x0 * tile) * 3;
        pixels.extend_from_slice(&img.pixels[row..row + w * 3]);
    }
    RgbImage {
        width: w,
        height: h,
        pixels,
    }
}

/// Shrinks `img` by a whole factor (box filter) until it is at most
/// `max` pixels wide.
fn shrink(img: &RgbImage, max: usize) -> (usize, usize, Vec<u8>) {
    let f = img.width.div_ceil(max).max(1);
    if f == 1 {
        return (img.width, img.height, img.pixels.clone());
    }
    let (w, h) = (img.width / f, img.height / f);
    let mut out = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0u32; 3];
            for dy in 0..f {
                for dx in 0..f {
                    let p = img.pixel(x * f + dx, y * f + dy);
                    for k in 0..3 {
                        acc[k] += u32::from(p[k]);
                    }
                }
            }
            let n = (f * f) as u32;
            out.extend(acc.iter().map(|a| ((a + n / 2) / n) as u8));
        }
    }
    (w, h, out)
}

fn frame(
    env: &MiniGridEnv,
    caption: &Caption,
    episode: usize,
    step: usize,
    returns: &[f64],
    last_action: Option<Action>,
) -> Canvas {
    let (gw, gh, grid) = shrink(&crop_to_layout(env, &render_full(env)), MAX_GRID_PX);
    let view = render_view(env.observation());
    let done: Vec<String> = returns[..returns.len().saturating_sub(1)]
        .iter()
        .enumerate()
        .map(|(k, r)| format!("ep {}: {r:.2}", k + 1))
        .collect();
    let line = format!(
        "episode {}/{}   step {step}   return {:.2}{}",
        episode + 1,
        caption.episodes,
        returns.last().copied().unwrap_or(0.0),
        if done.is_empty() {
            String::new()
        } else {
            format!("   ({})", done.join(", "))
        }
    );
    let text_w = Canvas::text_width(&caption.title, 13.0, Face::Regular)
        .max(Canvas::text_width(&line, 17.0, Face::Bold))
        .ceil() as usize;
    let width = (MARGIN + gw + MARGIN + view.width + MARGIN).max(text_w + 2 * MARGIN);
    let body = gh.max(view.height + 24);
    let mut c = Canvas::new(width, HEADER + body + MARGIN, [255; 3]);
    c.text(
        MARGIN as f64,
        22.0,
        &caption.title,
        Style::new(13.0, Face::Regular, MUTED),
        Anchor::Left,
    );
    c.text(
        MARGIN as f64,
        48.0,
        &line,
        Style::new(17.0, Face::Bold, INK),
        Anchor::Left,
    );
    c.paste(MARGIN as i64, HEADER as i64, gw, gh, &grid);
    let vx = (MARGIN + gw + MARGIN) as i64;
    c.paste(vx, HEADER as i64, view.width, view.height, &view.pixels);
    let under = format!(
        "agent's view{}",
        last_action.map_or(String::new(), |a| format!(
            " · last action: {}",
            action_name(a)
        ))
    );
    c.text(
        vx as f64,
        (HEADER + view.height + 18) as f64,
        &under,
        Style::new(13.0, Face::Regular, MUTED),
        Anchor::Left,
    );
    c
}

/// Writes the frames as a looping GIF (delays in 1/100 s). Each frame gets
/// its own palette: its exact colours when there are at most 256, else
/// NeuQuant's 256.
fn write_gif(out: &Path, frames: &[Canvas], delays: &[u16]) -> Result<()> {
    let Some(first) = frames.first() else {
        bail!("no frames to write");
    };
    let (w, h) = frames
        .iter()
        .fold((first.width(), first.height()), |(w, h), f| {
            (w.max(f.width()), h.max(f.height()))
        });
    let (w16, h16) = (
        u16::try_from(w).context("frame too wide for a GIF")?,
        u16::try_from(h).context("frame too tall for a GIF")?,
    );
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = out.with_extension("gif.tmp");
    let file =
        std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut enc = gif::Encoder::new(std::io::BufWriter::new(file), w16, h16, &[])
        .with_context(|| format!("writing {}", tmp.display()))?;
    enc.set_repeat(gif::Repeat::Infinite)?;
    let mut shown: Option<Canvas> = None;
    for (f, &delay) in frames.iter().zip(delays) {
        // Frames of one size: a smaller one (a narrower grid) is padded.
        let mut full = Canvas::new(w, h, [255; 3]);
        full.paste(0, 0, f.width(), f.height(), f.pixels());
        // Only the rectangle that changed, its unchanged pixels
        // transparent over the frame before (a step moves one agent and a
        // few words): the file shrinks by an order of magnitude.
        let (rect, rgba) = match &shown {
            None => ((0, 0, w, h), opaque(full.pixels())),
            Some(prev) => match changed(prev, &full) {
                Some(rect) => (rect, delta(prev, &full, rect)),
                // Nothing moved (e.g. a turn against a wall): one pixel.
                None => ((0, 0, 1, 1), vec![0, 0, 0, 0]),
            },
        };
        let (x, y, rw, rh) = rect;
        let (rw16, rh16) = (rw as u16, rh as u16);
        let mut frame = indexed(rw16, rh16, &rgba).unwrap_or_else(|| {
            let mut quantised = rgba.clone();
            gif::Frame::from_rgba_speed(rw16, rh16, &mut quantised, 10)
        });
        frame.left = x as u16;
        frame.top = y as u16;
        frame.delay = delay;
        frame.dispose = gif::DisposalMethod::Keep;
        enc.write_frame(&frame)
            .with_context(|| format!("writing {}", tmp.display()))?;
        shown = Some(full);
    }
    drop(enc);
    std::fs::rename(&tmp, out).with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

fn opaque(rgb: &[u8]) -> Vec<u8> {
    rgb.chunks_exact(3)
        .flat_map(|p| [p[0], p[1], p[2], 255])
        .collect()
}

/// The bounding box (x, y, w, h) of the pixels that differ.
fn changed(prev: &Canvas, next: &Canvas) -> Option<(usize, usize, usize, usize)> {
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for y in 0..next.height() {
        let (a, b) = (prev.row(y), next.row(y));
        if a == b {
            continue;
        }
        let first = a
            .chunks_exact(3)
            .zip(b.chunks_exact(3))
            .position(|(p, q)| p != q);
        let last = a
            .chunks_exact(3)
            .zip(b.chunks_exact(3))
            .rposition(|(p, q)| p != q);
        if let (Some(f), Some(l)) = (first, last) {
            (x0, y0, x1, y1) = (x0.min(f), y0.min(y), x1.max(l), y1.max(y));
        }
    }
    (x0 <= x1).then(|| (x0, y0, x1 - x0 + 1, y1 - y0 + 1))
}

/// `next` inside `rect` as RGBA, transparent where it equals `prev`.
fn delta(prev: &Canvas, next: &Canvas, (x0, y0, w, h): (usize, usize, usize, usize)) -> Vec<u8> {
    let mut out = Vec::with_capacity(w * h * 4);
    for y in y0..y0 + h {
        let a = &prev.row(y)[x0 * 3..(x0 + w) * 3];
        let b = &next.row(y)[x0 * 3..(x0 + w) * 3];
        for (p, q) in a.chunks_exact(3).zip(b.chunks_exact(3)) {
            out.extend_from_slice(&[q[0], q[1], q[2], if p == q { 0 } else { 255 }]);
        }
    }
    out
}

/// The frame with its exact colours as a local palette (transparent
/// pixels — alpha 0 — as one more entry), when they fit in 256.
fn indexed(w: u16, h: u16, rgba: &[u8]) -> Option<gif::Frame<'static>> {
    let mut palette: Vec<[u8; 3]> = Vec::new();
    let mut index = std::collections::HashMap::new();
    let mut transparent = None;
    let mut pixels = Vec::with_capacity(rgba.len() / 4);
    // Runs of one colour are the common case: skip the map for them.
    let mut last: Option<(Option<[u8; 3]>, u8)> = None;
    for p in rgba.chunks_exact(4) {
        let key = if p[3] == 0 {
            None
        } else {
            Some([p[0], p[1], p[2]])
        };
        if let Some((k, i)) = last {
            if k == key {
                pixels.push(i);
                continue;
            }
        }
        let i = match index.get(&key) {
            Some(&i) => i,
            None => {
                if palette.len() == 256 {
                    return None;
                }
                palette.push(key.unwrap_or([0, 0, 0]));
                let i = (palette.len() - 1) as u8;
                if key.is_none() {
                    transparent = Some(i);
                }
                index.insert(key, i);
                i
            }
        };
        last = Some((key, i));
        pixels.push(i);
    }
    let flat: Vec<u8> = palette.concat();
    Some(gif::Frame::from_palette_pixels(
        w,
        h,
        pixels,
        flat,
        transparent,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shrinking_averages_whole_blocks_down_to_the_limit() {
        let img = RgbImage {
            width: 4,
            height: 2,
            pixels: [[0, 0, 0], [255, 255, 255], [10, 20, 30], [10, 20, 30]]
                .repeat(2)
                .concat(),
        };
        let (w, h, px) = shrink(&img, 2);
        assert_eq!((w, h), (2, 1));
        assert_eq!(px, vec![128, 128, 128, 10, 20, 30]);
        let (w, h, px2) = shrink(&img, 4);
        assert_eq!((w, h), (4, 2));
        assert_eq!(px2, img.pixels);
    }

    #[test]
    fn a_few_colours_keep_an_exact_palette_and_many_do_not() {
        let few: Vec<u8> = (0..100u32)
            .flat_map(|i| [(i % 7) as u8 * 30, 0, 255, 255])
            .collect();
        let f = indexed(10, 10, &few).expect("7 colours");
        assert_eq!(f.palette.as_ref().map(Vec::len), Some(7 * 3));
        assert_eq!(f.transparent, None);
        let many: Vec<u8> = (0..300u32)
            .flat_map(|i| [(i % 256) as u8, (i / 256) as u8, 0, 255])
            .collect();
        assert!(indexed(30, 10, &many).is_none());
    }

    #[test]
    fn a_delta_frame_is_the_changed_box_with_the_rest_transparent() {
        let prev = Canvas::new(8, 6, [255; 3]);
        let mut next = prev.clone();
        next.fill_rect(2, 1, 4, 2, [0, 0, 255]);
        next.fill_rect(5, 3, 6, 4, [255, 0, 0]);
        let rect = changed(&prev, &next).expect("a change");
        assert_eq!(rect, (2, 1, 4, 3));
        let rgba = delta(&prev, &next, rect);
        let alpha: Vec<u8> = rgba.chunks_exact(4).map(|p| p[3]).collect();
        assert_eq!(alpha, [255, 255, 0, 0, 0, 0, 0, 0, 0, 0, 0, 255]);
        let f = indexed(4, 3, &rgba).expect("3 colours");
        assert!(f.transparent.is_some());
        assert!(changed(&next, &next).is_none());
    }
}
