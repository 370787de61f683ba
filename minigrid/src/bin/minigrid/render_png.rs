//! `minigrid render`: PNG output of the full grid beside the agent's view.

use std::path::Path;

use anyhow::{Context, Result};
use minigrid::render::{render_side_by_side, RgbImage};
use minigrid::{Action, EnvSpec, MiniGridEnv};

/// Resets `spec` on `seed`, plays `actions` and writes the picture to `out`.
pub fn render(spec: EnvSpec, seed: u64, actions: &[Action], out: &Path) -> Result<()> {
    let mut env = MiniGridEnv::new(spec);
    env.reset(Some(seed));
    for &a in actions {
        if env.step(a).done() {
            env.reset(None);
        }
    }
    write_png(&render_side_by_side(&env), out)
}

/// Encodes an RGB image as PNG.
pub fn write_png(img: &RgbImage, out: &Path) -> Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut encoder = png::Encoder::new(
        std::io::BufWriter::new(file),
        img.width as u32,
        img.height as u32,
    );
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().context("writing PNG header")?;
    writer
        .write_image_data(&img.pixels)
        .context("writing PNG data")?;
    writer.finish().context("finishing PNG")?;
    Ok(())
}
