//! The JSON-lines record format of `tools/minigrid_dump.py` (meta, reset and
//! step records, field for field and in the same key order), so `replay`
//! output diffs cleanly against the Python dump.

use std::io::Write;

use anyhow::Result;
use minigrid::splitmix::{SplitMix64, ACTION_TABLE};
use minigrid::{Action, EnvSpec, MiniGridEnv, ObjectKind};
use serde::Serialize;

type Triple = [u8; 3];

#[derive(Serialize)]
struct Meta<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    env_id: &'a str,
    width: usize,
    height: usize,
    max_steps: u32,
    see_through_walls: bool,
    agent_view_size: usize,
    seeds: &'a [u64],
    steps: usize,
    minigrid: &'static str,
    gymnasium: &'static str,
    numpy: &'static str,
    actions: &'static str,
    action_table: &'static [u8],
    grid_layout: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    policy: Option<&'static str>,
}

#[derive(Serialize)]
struct ResetRecord<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    seed: u64,
    reset_kind: &'a str,
    t: usize,
    grid: Vec<Vec<Triple>>,
    agent_pos: [i32; 2],
    agent_dir: u8,
    carrying: Option<Triple>,
    box_contents: Vec<(usize, usize, Option<Triple>)>,
    mission: String,
    image: Vec<Vec<Triple>>,
    direction: u8,
}

#[derive(Serialize)]
struct StepRecord {
    #[serde(rename = "type")]
    kind: &'static str,
    seed: u64,
    t: usize,
    step_count: u32,
    action: u8,
    image: Vec<Vec<Triple>>,
    direction: u8,
    reward: f64,
    terminated: bool,
    truncated: bool,
    agent_pos: [i32; 2],
    carrying: Option<Triple>,
    grid_changes: Vec<[usize; 5]>,
}

fn reset_record(env: &MiniGridEnv, seed: u64, reset_kind: &str, t: usize) -> ResetRecord<'static> {
    let box_contents = env
        .grid()
        .iter()
        .filter(|(_, _, c)| c.is_some_and(|o| o.kind == ObjectKind::Box))
        .map(|(x, y, c)| {
            (
                x,
                y,
                c.and_then(|o| o.contains)
                    .map(|inner| inner.to_obj().encode()),
            )
        })
        .collect();
    ResetRecord {
        kind: "reset",
        seed,
        reset_kind: if reset_kind == "seed" {
            "seed"
        } else {
            "continue"
        },
        t,
        grid: env.grid().encode(),
        agent_pos: [env.agent_pos().0, env.agent_pos().1],
        agent_dir: env.agent_dir(),
        carrying: env.carrying().map(|o| o.encode()),
        box_contents,
        mission: env.mission().to_string(),
        image: env.observation().image_nested(),
        direction: env.observation().direction,
    }
}

fn grid_changes(prev: &[Vec<Triple>], cur: &[Vec<Triple>]) -> Vec<[usize; 5]> {
    let mut changes = Vec::new();
    for (x, (pcol, ccol)) in prev.iter().zip(cur).enumerate() {
        for (y, (p, c)) in pcol.iter().zip(ccol).enumerate() {
            if p != c {
                changes.push([
                    x,
                    y,
                    usize::from(c[0]),
                    usize::from(c[1]),
                    usize::from(c[2]),
                ]);
            }
        }
    }
    changes
}

fn write_line(out: &mut impl Write, record: &impl Serialize) -> Result<()> {
    serde_json::to_writer(&mut *out, record)?;
    out.write_all(b"\n")?;
    Ok(())
}

/// Plays every seed like the reference dump: `reset(seed)`, then `steps`
/// SplitMix64 actions (or exactly `actions`), with a seedless reset after
/// each episode end.
pub fn replay(
    spec: EnvSpec,
    seeds: &[u64],
    steps: usize,
    actions: Option<&[Action]>,
    out: impl Write,
) -> Result<()> {
    let mut out = std::io::BufWriter::new(out);
    let n_steps = actions.map_or(steps, <[Action]>::len);
    let meta = Meta {
        kind: "meta",
        env_id: spec.id,
        width: spec.width,
        height: spec.height,
        max_steps: spec.max_steps,
        see_through_walls: spec.see_through_walls,
        agent_view_size: minigrid::VIEW_SIZE,
        seeds,
        steps: n_steps,
        minigrid: "3.3.0",
        gymnasium: "1.4.0",
        numpy: "2.4.6",
        actions: if actions.is_some() {
            "explicit action list (--actions)"
        } else {
            "SplitMix64(seed ^ 0x9E3779B97F4A7C15); ACTION_TABLE[out % 20]"
        },
        action_table: &ACTION_TABLE,
        grid_layout: "grid[x][y] = [object_idx, color_idx, state]",
        policy: actions.map(|_| "actions"),
    };
    write_line(&mut out, &meta)?;
    let mut env = MiniGridEnv::new(spec);
    for &seed in seeds {
        env.reset(Some(seed));
        write_line(&mut out, &reset_record(&env, seed, "seed", 0))?;
        let mut prev = env.grid().encode();
        let mut mix = SplitMix64::for_seed(seed);
        for t in 1..=n_steps {
            let action = match actions {
                Some(list) => list[t - 1],
                None => mix.next_action(),
            };
            let step = env.step(action);
            let cur = env.grid().encode();
            let record = StepRecord {
                kind: "step",
                seed,
                t,
                step_count: env.step_count(),
                action: action as u8,
                image: env.observation().image_nested(),
                direction: env.observation().direction,
                reward: step.reward,
                terminated: step.terminated,
                truncated: step.truncated,
                agent_pos: [env.agent_pos().0, env.agent_pos().1],
                carrying: env.carrying().map(|o| o.encode()),
                grid_changes: grid_changes(&prev, &cur),
            };
            write_line(&mut out, &record)?;
            prev = cur;
            if step.done() {
                env.reset(None);
                write_line(&mut out, &reset_record(&env, seed, "continue", t))?;
                prev = env.grid().encode();
            }
        }
    }
    out.flush()?;
    Ok(())
}
