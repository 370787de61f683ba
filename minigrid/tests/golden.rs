//! Differential tests against golden dumps of the real Farama `minigrid`
//! package (`tests/fixtures/minigrid`, made by `scripts/gen-fixtures.sh`).
//!
//! - generate mode: layouts rebuilt from seeds (bit-exact RNG), seedless
//!   resets continuing the stream;
//! - inject mode: the state taken from every reset record, so dynamics are
//!   checked independently of the generators;
//! - the `minigrid replay` binary's output, byte for byte;
//! - numpy RNG vectors.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use flate2::read::GzDecoder;
use minigrid::rng::{NpRandom, Pcg64};
use minigrid::{
    lookup, Action, Color, Grid, InjectedState, MiniGridEnv, Mission, ObjectKind, WorldObj,
};
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn read_gz_lines(path: &Path) -> Vec<String> {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    BufReader::new(GzDecoder::new(file))
        .lines()
        .map(|l| l.expect("utf-8 line"))
        .collect()
}

fn dumps(kind: &str) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(fixtures().join("minigrid").join(kind))
        .expect("fixture dir")
        .map(|e| e.expect("dir entry").path())
        .filter(|p| p.to_string_lossy().ends_with(".jsonl.gz"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no {kind} fixtures");
    files
}

fn triple(v: &Value) -> [u8; 3] {
    let a = v.as_array().expect("triple");
    [0, 1, 2].map(|i| a[i].as_u64().expect("int") as u8)
}

fn opt_triple(v: &Value) -> Option<[u8; 3]> {
    if v.is_null() {
        None
    } else {
        Some(triple(v))
    }
}

fn nested(v: &Value) -> Vec<Vec<[u8; 3]>> {
    v.as_array()
        .expect("[x]")
        .iter()
        .map(|col| col.as_array().expect("[y]").iter().map(triple).collect())
        .collect()
}

fn pos(v: &Value) -> (i32, i32) {
    let a = v.as_array().expect("pos");
    (
        a[0].as_i64().expect("x") as i32,
        a[1].as_i64().expect("y") as i32,
    )
}

/// The reset record's state, as `minigrid_ref_replay.py --mode inject` builds it.
fn injected(rec: &Value, width: usize, height: usize) -> InjectedState {
    let codes = nested(&rec["grid"]);
    let mut grid = Grid::new(width, height);
    for (x, col) in codes.iter().enumerate() {
        for (y, code) in col.iter().enumerate() {
            grid.set(x, y, WorldObj::from_encoding(*code));
        }
    }
    for entry in rec["box_contents"].as_array().expect("box_contents") {
        let e = entry.as_array().expect("[x, y, inner]");
        let (x, y) = (
            e[0].as_u64().expect("x") as usize,
            e[1].as_u64().expect("y") as usize,
        );
        let inner = opt_triple(&e[2])
            .and_then(WorldObj::from_encoding)
            .map(|o| o.as_contents());
        let cell = grid.get_mut(x, y).as_mut().expect("box cell");
        cell.contains = inner;
    }
    let mission_text = rec["mission"].as_str().expect("mission");
    let mut mission = Mission::Fixed("");
    if let Some(rest) = mission_text.strip_prefix("pick up the ") {
        let mut words = rest.split(' ');
        let color = Color::from_name(words.next().expect("colour")).expect("known colour");
        for x in 0..width {
            for y in 0..height {
                if let Some(obj) = grid.get_mut(x, y) {
                    if obj.kind == ObjectKind::Ball && obj.color == color {
                        obj.is_target = true;
                    }
                }
            }
        }
        mission = Mission::PickUp(color, ObjectKind::Ball);
    }
    InjectedState {
        grid,
        agent_pos: pos(&rec["agent_pos"]),
        agent_dir: rec["agent_dir"].as_u64().expect("dir") as u8,
        carrying: opt_triple(&rec["carrying"]).and_then(WorldObj::from_encoding),
        mission,
    }
}

fn box_contents(env: &MiniGridEnv) -> Vec<(usize, usize, Option<[u8; 3]>)> {
    env.grid()
        .iter()
        .filter(|(_, _, c)| c.is_some_and(|o| o.kind == ObjectKind::Box))
        .map(|(x, y, c)| {
            (
                x,
                y,
                c.and_then(|o| o.contains).map(|i| i.to_obj().encode()),
            )
        })
        .collect()
}

fn expected_box_contents(rec: &Value) -> Vec<(usize, usize, Option<[u8; 3]>)> {
    rec["box_contents"]
        .as_array()
        .expect("box_contents")
        .iter()
        .map(|e| {
            let e = e.as_array().expect("entry");
            (
                e[0].as_u64().expect("x") as usize,
                e[1].as_u64().expect("y") as usize,
                opt_triple(&e[2]),
            )
        })
        .collect()
}

#[derive(Clone, Copy, PartialEq)]
enum Mode {
    Generate,
    Inject,
}

/// Replays one dump file; returns the number of records checked.
fn replay_file(path: &Path, mode: Mode) -> usize {
    let lines = read_gz_lines(path);
    let meta: Value = serde_json::from_str(&lines[0]).expect("meta json");
    let env_id = meta["env_id"].as_str().expect("env_id");
    let spec = lookup(env_id).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        meta["max_steps"].as_u64(),
        Some(u64::from(spec.max_steps)),
        "{env_id} max_steps"
    );
    assert_eq!(
        meta["width"].as_u64(),
        Some(spec.width as u64),
        "{env_id} width"
    );
    assert_eq!(
        meta["height"].as_u64(),
        Some(spec.height as u64),
        "{env_id} height"
    );
    assert_eq!(
        meta["see_through_walls"].as_bool(),
        Some(spec.see_through_walls),
        "{env_id}"
    );
    let mut env = MiniGridEnv::new(spec);
    // The full grid as the dump knows it, kept current from grid_changes.
    let mut tracked: Vec<Vec<[u8; 3]>> = Vec::new();
    for (line_no, line) in lines.iter().enumerate().skip(1) {
        let rec: Value = serde_json::from_str(line).expect("record json");
        let at = format!(
            "{} line {} ({:?} mode)",
            path.display(),
            line_no + 1,
            mode as u8
        );
        match rec["type"].as_str() {
            Some("reset") => {
                match mode {
                    Mode::Generate => {
                        let seed = match rec["reset_kind"].as_str() {
                            Some("seed") => Some(rec["seed"].as_u64().expect("seed")),
                            _ => None,
                        };
                        env.reset(seed);
                    }
                    Mode::Inject => {
                        env.inject(injected(&rec, spec.width, spec.height));
                    }
                }
                tracked = nested(&rec["grid"]);
                assert_eq!(env.grid().encode(), tracked, "{at}: grid");
                assert_eq!(env.agent_pos(), pos(&rec["agent_pos"]), "{at}: agent_pos");
                assert_eq!(
                    u64::from(env.agent_dir()),
                    rec["agent_dir"].as_u64().expect("dir"),
                    "{at}"
                );
                assert_eq!(
                    env.carrying().map(|o| o.encode()),
                    opt_triple(&rec["carrying"]),
                    "{at}"
                );
                assert_eq!(
                    box_contents(&env),
                    expected_box_contents(&rec),
                    "{at}: box contents"
                );
                if mode == Mode::Generate {
                    // Injected states carry the record's own mission.
                    assert_eq!(
                        env.mission().to_string(),
                        rec["mission"].as_str().expect("mission"),
                        "{at}"
                    );
                }
                assert_eq!(
                    env.observation().image_nested(),
                    nested(&rec["image"]),
                    "{at}: image"
                );
                assert_eq!(
                    u64::from(env.observation().direction),
                    rec["direction"].as_u64().expect("direction"),
                    "{at}"
                );
            }
            Some("step") => {
                let action =
                    Action::try_from(rec["action"].as_i64().expect("action")).expect("valid");
                let step = env.step(action);
                assert_eq!(
                    env.observation().image_nested(),
                    nested(&rec["image"]),
                    "{at}: image"
                );
                assert_eq!(
                    u64::from(env.observation().direction),
                    rec["direction"].as_u64().expect("direction"),
                    "{at}"
                );
                let reward = rec["reward"].as_f64().expect("reward");
                assert_eq!(
                    step.reward.to_bits(),
                    reward.to_bits(),
                    "{at}: reward {} vs {reward}",
                    step.reward
                );
                assert_eq!(
                    step.terminated,
                    rec["terminated"].as_bool().expect("bool"),
                    "{at}: terminated"
                );
                assert_eq!(
                    step.truncated,
                    rec["truncated"].as_bool().expect("bool"),
                    "{at}: truncated"
                );
                assert_eq!(env.agent_pos(), pos(&rec["agent_pos"]), "{at}: agent_pos");
                assert_eq!(
                    env.carrying().map(|o| o.encode()),
                    opt_triple(&rec["carrying"]),
                    "{at}"
                );
                assert_eq!(
                    u64::from(env.step_count()),
                    rec["step_count"].as_u64().expect("n"),
                    "{at}"
                );
                for change in rec["grid_changes"].as_array().expect("changes") {
                    let c: Vec<u64> = change
                        .as_array()
                        .expect("change")
                        .iter()
                        .map(|v| v.as_u64().expect("int"))
                        .collect();
                    tracked[c[0] as usize][c[1] as usize] = [c[2] as u8, c[3] as u8, c[4] as u8];
                }
                assert_eq!(env.grid().encode(), tracked, "{at}: full grid");
            }
            other => panic!("{at}: unexpected record type {other:?}"),
        }
    }
    lines.len() - 1
}

fn replay_all(kind: &str, mode: Mode) {
    let mut total = 0;
    for path in dumps(kind) {
        total += replay_file(&path, mode);
    }
    assert!(total > 10_000, "only {total} records checked");
}

#[test]
fn random_play_generate_mode() {
    replay_all("random", Mode::Generate);
}

#[test]
fn random_play_inject_mode() {
    replay_all("random", Mode::Inject);
}

#[test]
fn planner_successes_generate_mode() {
    replay_all("planner", Mode::Generate);
}

#[test]
fn planner_successes_inject_mode() {
    replay_all("planner", Mode::Inject);
}

#[test]
fn planner_dumps_reach_every_success_kind() {
    // The planner fixtures exist to cover what random play never reaches.
    for path in dumps("planner") {
        let lines = read_gz_lines(&path);
        let successes = lines
            .iter()
            .filter(|l| l.contains("\"type\":\"step\"") && l.contains("\"terminated\":true"))
            .filter(|l| !l.contains("\"reward\":0.0,"))
            .count();
        assert!(
            successes >= 10,
            "{}: only {successes} successful episodes",
            path.display()
        );
    }
}

fn minigrid_bin() -> &'static str {
    env!("CARGO_BIN_EXE_minigrid")
}

fn run_replay(args: &[&str]) -> Vec<String> {
    let out = std::process::Command::new(minigrid_bin())
        .arg("replay")
        .args(args)
        .output()
        .expect("run minigrid replay");
    assert!(
        out.status.success(),
        "minigrid replay {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .expect("utf-8")
        .lines()
        .map(str::to_owned)
        .collect()
}

#[test]
fn replay_cli_prints_the_reference_dump_byte_for_byte() {
    for path in dumps("random") {
        let expected = read_gz_lines(&path);
        let meta: Value = serde_json::from_str(&expected[0]).expect("meta");
        let env_id = meta["env_id"].as_str().expect("env_id");
        let seeds = meta["seeds"].as_array().expect("seeds");
        let (first, last) = (
            seeds[0].as_u64().expect("seed"),
            seeds[seeds.len() - 1].as_u64().expect("seed"),
        );
        let steps = meta["steps"].as_u64().expect("steps").to_string();
        let got = run_replay(&[
            "--env",
            env_id,
            "--seeds",
            &format!("{first}-{last}"),
            "--steps",
            &steps,
        ]);
        assert_eq!(got.len(), expected.len(), "{env_id}: record count");
        for (i, (g, e)) in got.iter().zip(&expected).enumerate() {
            assert_eq!(g, e, "{env_id}: line {} differs", i + 1);
        }
    }
}

#[test]
fn replay_cli_plays_explicit_actions_like_the_planner_dump() {
    for path in dumps("planner") {
        let lines = read_gz_lines(&path);
        let meta: Value = serde_json::from_str(&lines[0]).expect("meta");
        let env_id = meta["env_id"].as_str().expect("env_id").to_owned();
        // The records of the first seed and the actions it took.
        let first_seed = meta["seeds"][0].as_u64().expect("seed");
        let records: Vec<&String> = lines[1..]
            .iter()
            .take_while(|l| {
                let v: Value = serde_json::from_str(l).expect("json");
                v["seed"].as_u64() == Some(first_seed)
            })
            .collect();
        let actions: Vec<String> = records
            .iter()
            .filter_map(|l| {
                let v: Value = serde_json::from_str(l).expect("json");
                (v["type"] == "step").then(|| v["action"].to_string())
            })
            .collect();
        let got = run_replay(&[
            "--env",
            &env_id,
            "--seed",
            &first_seed.to_string(),
            "--actions",
            &actions.join(","),
        ]);
        assert_eq!(got.len() - 1, records.len(), "{env_id}: record count");
        for (i, (g, e)) in got[1..].iter().zip(&records).enumerate() {
            assert_eq!(g, *e, "{env_id}: record {} differs", i + 1);
        }
    }
}

#[test]
fn replay_cli_rejects_bad_input_clearly() {
    let run = |args: &[&str]| {
        let out = std::process::Command::new(minigrid_bin())
            .args(args)
            .output()
            .expect("run");
        assert!(!out.status.success(), "{args:?} should fail");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = run(&["replay", "--env", "MiniGrid-Nope-v0", "--seed", "1"]);
    assert!(
        err.contains("unknown env id") && err.contains("MiniGrid-DoorKey-5x5-v0"),
        "{err}"
    );
    let err = run(&[
        "replay",
        "--env",
        "MiniGrid-Empty-5x5-v0",
        "--seed",
        "1",
        "--actions",
        "2,9",
    ]);
    assert!(err.contains("invalid action 9"), "{err}");
    let err = run(&["replay", "--env", "MiniGrid-Empty-5x5-v0", "--seeds", "5-2"]);
    assert!(err.contains("end before start"), "{err}");
}

#[test]
fn numpy_rng_vectors() {
    let lines = read_gz_lines(&fixtures().join("np_rng_vectors.txt.gz"));
    let mut rng: Option<NpRandom> = None;
    let mut raw: Option<Pcg64> = None;
    let mut seen_seed_for_ints = std::collections::HashSet::new();
    let (mut n_int, mut n_raw) = (0, 0);
    for line in &lines {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f[0] {
            "S" => {
                let seed: u128 = f[1].parse().expect("seed");
                if seen_seed_for_ints.insert(seed) {
                    rng = Some(NpRandom::from_seed(seed));
                    raw = None;
                } else {
                    raw = Some(Pcg64::from_entropy(seed));
                    rng = None;
                }
            }
            "I" => {
                let (lo, hi, out): (i64, i64, i64) = (
                    f[1].parse().expect("lo"),
                    f[2].parse().expect("hi"),
                    f[3].parse().expect("out"),
                );
                let got = rng.as_mut().expect("generator").integers(lo, hi);
                assert_eq!(got, out, "integers({lo}, {hi}) in {line}");
                n_int += 1;
            }
            "R" => {
                let out: u64 = f[1].parse().expect("raw");
                assert_eq!(raw.as_mut().expect("bit generator").next_u64(), out);
                n_raw += 1;
            }
            other => panic!("unknown vector line kind {other}"),
        }
    }
    assert!(
        n_int >= 27_000 && n_raw >= 300,
        "{n_int} ints, {n_raw} raws"
    );
}
