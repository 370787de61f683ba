//! The study report (`learner report SPEC.toml`), from the runs' CSVs only
//! (`eval.csv`, `final_eval.csv`, `metrics.csv`): per task a PNG of every
//! method's held-out episode-4 return against frames (mean over seeds with a
//! 95% band), the ablation PNG, an adaptation PNG (final return by episode
//! 1–4 per method), and the results page with a table per task (mean ± 95%
//! CI over seeds of the final evaluation, the ep-4 − ep-1 gain, frames to
//! reach ep-4 success 0.5 and 0.9, wall-clock, frames/s) and the commit and
//! configs of the runs. A hand-written discussion between the page's
//! `<!-- discussion -->` markers is kept across regenerations.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::csv_table::CsvTable;
use crate::eval::EvalRow;
use crate::plot::{line_chart, Chart, Series, XAxis, PALETTE};
use crate::recorder::{read_wall_clock, wall_clock_at, BUILDS_FILE, FINAL_EVAL_FILE};
use crate::study::{short_task, StudyRun, StudySpec};

/// Parses an evaluation CSV (header `frames,updates,mode,tasks,return_ep1..`);
/// a malformed row is an error naming it.
pub fn read_eval_csv(path: &Path) -> Result<Vec<EvalRow>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let episodes = header.iter().filter(|c| c.starts_with("return_ep")).count();
    lines
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, line)| {
            EvalRow::parse(line, episodes)
                .ok_or_else(|| anyhow::anyhow!("{}: malformed row {}", path.display(), n + 2))
        })
        .collect()
}

/// What the report reads of one run.
#[derive(Clone, Debug)]
pub struct RunData {
    /// The run.
    pub run: StudyRun,
    /// Greedy evaluations during training, in order.
    pub curve: Vec<EvalRow>,
    /// The final evaluation (greedy, sampled), when finished.
    pub final_eval: Option<(EvalRow, EvalRow)>,
    /// Frames trained so far.
    pub frames: u64,
    /// Wall-clock seconds of training so far.
    pub wall_s: f64,
    /// The builds that trained it (`builds.csv`): from which update, which
    /// commit. Empty for runs trained before runs recorded their build.
    pub builds: Vec<(u64, String)>,
    /// `(updates, wall_s)` per `metrics.csv` row: the training wall clock
    /// after each update, counted across resumes.
    pub wall_by_update: Vec<(u64, f64)>,
}

/// Reads a run dir (absent files give an empty record: a pending run).
pub fn read_run(run: &StudyRun, dir: &Path) -> Result<RunData> {
    let curve = match dir.join("eval.csv") {
        p if p.is_file() => read_eval_csv(&p)?
            .into_iter()
            .filter(|r| r.mode == "greedy")
            .collect(),
        _ => Vec::new(),
    };
    let final_eval = match dir.join(FINAL_EVAL_FILE) {
        p if p.is_file() => {
            let rows = read_eval_csv(&p)?;
            let g = rows.iter().find(|r| r.mode == "greedy").cloned();
            let s = rows.iter().find(|r| r.mode == "sampled").cloned();
            g.zip(s)
        }
        _ => None,
    };
    let progress = crate::study::progress(dir);
    Ok(RunData {
        run: run.clone(),
        curve,
        final_eval,
        frames: progress.frames,
        wall_s: progress.wall_s,
        builds: read_builds(&dir.join(BUILDS_FILE))?,
        wall_by_update: read_wall_clock(&dir.join("metrics.csv")),
    })
}

/// `(updates, commit)` per row of a run's `builds.csv` (none without one).
fn read_builds(path: &Path) -> Result<Vec<(u64, String)>> {
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let table = CsvTable::read(path).with_context(|| format!("reading {}", path.display()))?;
    let col = |name: &str| {
        table
            .column(name)
            .with_context(|| format!("{} has no `{name}` column", path.display()))
    };
    // A row torn by a kill mid-write is skipped, as the trainer does.
    Ok(table.pairs(col("updates")?, col("commit")?))
}

/// The page's "Code:" line: which commits built the runs (and from which
/// update, where a run was resumed by another build), the runs that predate
/// build recording, and the commit the page was generated at.
fn code_line(runs: &[&RunData], head: &str) -> String {
    let mut by_commit: BTreeMap<&str, usize> = BTreeMap::new();
    let (mut unrecorded, mut partly) = (0, 0);
    for r in runs.iter().filter(|r| r.frames > 0) {
        match r.builds.first() {
            None => unrecorded += 1,
            Some((first, _)) => {
                if *first > 0 {
                    partly += 1;
                }
                let mut seen: Vec<&str> = r.builds.iter().map(|(_, c)| c.as_str()).collect();
                seen.sort_unstable();
                seen.dedup();
                for c in seen {
                    *by_commit.entry(c).or_default() += 1;
                }
            }
        }
    }
    let mut parts = Vec::new();
    if !by_commit.is_empty() {
        let list: Vec<String> = by_commit
            .iter()
            .map(|(c, n)| format!("`{c}` ({n} run{})", if *n == 1 { "" } else { "s" }))
            .collect();
        let mut s = format!("the runs' binaries were built from {}", list.join(", "));
        if partly > 0 {
            let _ = write!(
                s,
                " ({partly} of them only from a resume on: they started before runs recorded \
                 their build)"
            );
        }
        parts.push(s);
    }
    if unrecorded > 0 {
        parts.push(format!(
            "{unrecorded} run{} trained before runs recorded their build (`{BUILDS_FILE}`) \
             and name{} no commit",
            if unrecorded == 1 { "" } else { "s" },
            if unrecorded == 1 { "s" } else { "" }
        ));
    }
    parts.push(format!("this page was generated at commit `{head}`"));
    format!(
        "Code: {}; each run's resolved config is `config.toml` in its run dir.\n",
        parts.join("; ")
    )
}

/// Two-sided 95% Student-t critical value for `df` degrees of freedom.
fn t95(df: usize) -> f64 {
    const T: [f64; 10] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    ];
    match df {
        0 => f64::NAN,
        1..=10 => T[df - 1],
        11..=30 => 2.1,
        _ => 1.96,
    }
}

/// Mean and 95% half-width over seeds (NaN half-width for one seed).
pub fn mean_ci(xs: &[f64]) -> (f64, f64) {
    let n = xs.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return (mean, f64::NAN);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    (mean, t95(n - 1) * (var / n as f64).sqrt())
}

/// A run's greedy episode-`k` (0-based) return at `x` frames: linear
/// between evaluations, 0 before the first, the last one after the end.
fn at(curve: &[EvalRow], k: usize, x: f64) -> Option<f64> {
    let first = curve.first()?;
    if x <= first.frames as f64 {
        return Some(first.returns[k] * x / (first.frames as f64).max(1.0));
    }
    for w in curve.windows(2) {
        let (a, b) = (w[0].frames as f64, w[1].frames as f64);
        if x <= b {
            let t = if b > a { (x - a) / (b - a) } else { 1.0 };
            return Some(w[0].returns[k] + (w[1].returns[k] - w[0].returns[k]) * t);
        }
    }
    curve.last().map(|r| r.returns[k])
}

/// The first evaluation where episode-4 success ≥ `level`.
fn first_reaching(curve: &[EvalRow], level: f64) -> Option<&EvalRow> {
    curve
        .iter()
        .find(|r| r.success.last().is_some_and(|&s| s >= level))
}

/// The frames at the first evaluation where episode-4 success ≥ `level`.
fn frames_to(curve: &[EvalRow], level: f64) -> Option<u64> {
    first_reaching(curve, level).map(|r| r.frames)
}

/// The training wall clock (seconds) at the first evaluation where
/// episode-4 success ≥ `level`: that of the last update at or before it.
fn wall_clock_to(run: &RunData, level: f64) -> Option<f64> {
    let hit = first_reaching(&run.curve, level)?;
    wall_clock_at(&run.wall_by_update, hit.updates)
}

/// The cell "A / B min": the mean over the runs that reached each level
/// of their wall clock to episode-4 success 0.5 and 0.9.
fn wall_clock_cell(runs: &[RunData]) -> String {
    let mean_minutes = |level: f64| {
        let hits: Vec<f64> = runs
            .iter()
            .filter_map(|r| wall_clock_to(r, level))
            .collect();
        (!hits.is_empty()).then(|| hits.iter().sum::<f64>() / hits.len() as f64 / 60.0)
    };
    match (mean_minutes(0.5), mean_minutes(0.9)) {
        (None, None) => "not reached".to_owned(),
        (Some(a), None) => format!("{a:.0} min / not reached"),
        (a, Some(b)) => format!(
            "{} / {b:.0} min",
            a.map_or("-".to_owned(), |a| format!("{a:.0}"))
        ),
    }
}

/// A method's seed-mean curve: the line and its 95% band up to where every
/// seed has data, then a tail over the seeds that went further.
#[derive(Debug, Default)]
struct MeanCurve {
    line: Vec<(f64, f64)>,
    /// `(x, low, high)`.
    band: Vec<(f64, f64, f64)>,
    /// Past the shortest seed's last evaluation: at each x, the mean over
    /// the seeds whose curve reaches x, so a finished seed is not hidden
    /// while another catches up (drawn thin: fewer seeds, no band).
    tail: Vec<(f64, f64)>,
}

/// Points per curve over the longest seed's frames.
const CURVE_POINTS: usize = 60;

fn mean_curve(runs: &[&RunData], k: usize) -> MeanCurve {
    let ends: Vec<(f64, &RunData)> = runs
        .iter()
        .filter_map(|r| r.curve.last().map(|e| (e.frames as f64, *r)))
        .collect();
    let reached = ends.iter().map(|e| e.0).fold(f64::INFINITY, f64::min);
    let furthest = ends.iter().map(|e| e.0).fold(0.0, f64::max);
    if !reached.is_finite() || reached <= 0.0 {
        return MeanCurve::default();
    }
    let mut curve = MeanCurve::default();
    for i in 0..=CURVE_POINTS {
        let x = reached * i as f64 / CURVE_POINTS as f64;
        let ys: Vec<f64> = ends.iter().filter_map(|e| at(&e.1.curve, k, x)).collect();
        let (m, h) = mean_ci(&ys);
        curve.line.push((x, m));
        if h.is_finite() {
            curve.band.push((x, m - h, m + h));
        }
    }
    // The same spacing as the line's where it is the longer part, and at
    // least one point per seed end, so the tail steps where a seed stops.
    let step = furthest / CURVE_POINTS as f64;
    let mut xs: Vec<f64> = (1..)
        .map(|i| reached + step * f64::from(i))
        .take_while(|&x| x < furthest)
        .chain(ends.iter().map(|e| e.0).filter(|&x| x > reached))
        .collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    for x in xs {
        let ys: Vec<f64> = ends
            .iter()
            .filter(|e| e.0 >= x)
            .filter_map(|e| at(&e.1.curve, k, x))
            .collect();
        curve.tail.push((x, mean_ci(&ys).0));
    }
    curve
}

/// Writes the figures into `figures` (default: the study's out dir) and
/// the page at `page`.
pub fn write_report(spec_path: &Path, figures: Option<&Path>, page: &Path) -> Result<()> {
    let spec = StudySpec::load(spec_path)?;
    let base = spec_path.parent().unwrap_or(Path::new("."));
    let out = base.join(&spec.out_dir);
    let fig_dir = figures.map_or_else(|| out.clone(), Path::to_path_buf);
    std::fs::create_dir_all(&fig_dir).with_context(|| format!("creating {}", fig_dir.display()))?;
    let mut by_task: BTreeMap<String, BTreeMap<String, Vec<RunData>>> = BTreeMap::new();
    for run in spec.runs() {
        let data = read_run(&run, &run.dir(&out))?;
        by_task
            .entry(run.task.clone())
            .or_default()
            .entry(run.method())
            .or_default()
            .push(data);
    }
    let page_dir = page.parent().unwrap_or(Path::new("."));
    let rel = |p: &Path| relative(p, page_dir);
    let mut md = String::new();
    let _ = writeln!(md, "# Results: {}\n", spec.name);
    let _ = writeln!(
        md,
        "Generated by `learner report {}` from the runs' CSVs (`eval.csv`, `final_eval.csv`, \
         `metrics.csv` in each run dir under `{}`). Final evaluation: the same held-out tasks \
         for every run, greedy and sampled actions; ± is the 95% CI over seeds (Student t). \
         \"Frames to 0.5 / 0.9\" is the first periodic evaluation with greedy episode-4 success \
         at or above that level (mean over the seeds that reached it, and how many did); \
         \"wall-clock to 0.5 / 0.9\" is the run's wall clock at that evaluation (`wall_s` of \
         `metrics.csv`: training and periodic evaluations, summed over resumes), which depends on the host \
         and on what else ran beside the run, so compare it only between runs that ran alike. \
         In the curves, a method's line and band are the mean over all its seeds up to its \
         shortest seed's last evaluation; where its seeds have run further, a thin line goes on \
         as the mean of those that have (one seed's curve where only one has).\n",
        spec_path.display(),
        rel(&out)
    );
    if spec.runs().iter().any(|r| r.actors > 0) {
        let _ = writeln!(
            md,
            "A method named `VARIANT-grpc-1actor` (or `-Nactors`) is that variant trained \
             through the distributed path: a learner serving gRPC on a local port and that many \
             actor processes, under the same config and budget as the in-process runs; \
             `-lagK` added when its learner trained only on tasks acted at most K versions \
             before its weights (`-lag0`: on-policy, as in-process; without it, the learner's \
             default window, where one actor's tasks are 3 versions old).\n"
        );
    }
    let arms = arm_lines(&spec);
    if !arms.is_empty() {
        let _ = writeln!(
            md,
            "A method named `VARIANT+ARM` is that variant trained under the arm's settings, \
             merged over the study's (its group in the spec); everything else is as for the \
             variant:\n\n{}\n",
            arms.join("\n")
        );
    }
    let all: Vec<&RunData> = by_task
        .values()
        .flat_map(|v| v.values())
        .flatten()
        .collect();
    let _ = writeln!(md, "{}", code_line(&all, &git_commit()));
    let discussion = existing_discussion(page);
    let _ = writeln!(
        md,
        "## Discussion\n\n<!-- discussion -->\n{discussion}<!-- /discussion -->\n"
    );
    for (task, variants) in &by_task {
        let name = short_task(task);
        let _ = writeln!(md, "## {name}\n");
        if variants.values().all(|runs| not_started(runs)) {
            let pending: Vec<String> = variants
                .iter()
                .map(|(v, runs)| format!("{v} × {}", runs.len()))
                .collect();
            let _ = writeln!(
                md,
                "No run of this task has started yet ({}).\n",
                pending.join(", ")
            );
            continue;
        }
        // Figures draw the methods with data (the table lists the others).
        // One colour per method in every figure of the task, those with data
        // first, so that they stay distinct while the palette has room.
        let (drawn, rest): (Vec<&String>, Vec<&String>) = variants
            .keys()
            .partition(|v| variants[*v].iter().any(|r| !r.curve.is_empty()));
        let order: Vec<&String> = drawn.iter().chain(&rest).copied().collect();
        let colour =
            |v: &str| PALETTE[order.iter().position(|k| *k == v).unwrap_or(0) % PALETTE.len()];
        let main: Vec<&String> = drawn
            .iter()
            .copied()
            .filter(|v| !v.starts_with("bimrl-no-"))
            .collect();
        let ablations: Vec<&String> = drawn
            .iter()
            .copied()
            .filter(|v| v.as_str() == "bimrl" || v.starts_with("bimrl-no-"))
            .collect();
        for (kind, set) in [("methods", &main), ("ablations", &ablations)] {
            if set.is_empty() || (kind == "ablations" && set.len() < 2) {
                continue;
            }
            let fig = fig_dir.join(format!("{}-{kind}.png", name.to_lowercase()));
            let names: Vec<String> = set
                .iter()
                .map(|v| {
                    let with_data = variants[*v].iter().filter(|r| !r.curve.is_empty()).count();
                    format!("{v} (n={with_data})")
                })
                .collect();
            let mut series = Vec::new();
            for (i, v) in set.iter().enumerate() {
                let runs: Vec<&RunData> = variants[*v].iter().collect();
                let curve = mean_curve(&runs, 3);
                series.push(Series {
                    name: &names[i],
                    rgb: colour(v),
                    points: curve.line,
                    band: curve.band,
                    tail: curve.tail,
                });
            }
            let budget = set
                .iter()
                .flat_map(|v| variants[*v].iter().map(|r| r.run.frames))
                .max()
                .unwrap_or(1) as f64;
            let title = format!("{name}: episode-4 return ({kind}; mean over seeds, band: 95% CI)");
            let chart = Chart {
                title: &title,
                x_label: "frames",
                y_label: "held-out return (greedy)",
                x_axis: XAxis::Frames,
                x_max: Some(budget),
            };
            line_chart(&chart, &series, &fig)?;
            let _ = writeln!(md, "![{name} {kind}]({})\n", rel(&fig));
        }
        // Adaptation: final return by episode, per method.
        let fig = fig_dir.join(format!("{}-adaptation.png", name.to_lowercase()));
        let names: Vec<String> = variants.keys().cloned().collect();
        let series: Vec<Series> = names
            .iter()
            .filter_map(|v| {
                let finals: Vec<&EvalRow> = variants[v]
                    .iter()
                    .filter_map(|r| r.final_eval.as_ref().map(|f| &f.0))
                    .collect();
                let episodes = finals.first()?.returns.len();
                let points = (0..episodes)
                    .map(|k| {
                        let xs: Vec<f64> = finals.iter().map(|f| f.returns[k]).collect();
                        ((k + 1) as f64, mean_ci(&xs).0)
                    })
                    .collect();
                Some(Series {
                    name: v,
                    rgb: colour(v),
                    points,
                    band: Vec::new(),
                    tail: Vec::new(),
                })
            })
            .collect();
        if !series.is_empty() {
            let title = format!("{name}: final return by episode of a task");
            let chart = Chart {
                title: &title,
                x_label: "episode",
                y_label: "held-out return (greedy)",
                x_axis: XAxis::Count,
                x_max: None,
            };
            line_chart(&chart, &series, &fig)?;
            let _ = writeln!(md, "![{name} adaptation]({})\n", rel(&fig));
        }
        let _ = writeln!(
            md,
            "| method | seeds (done) | frames trained | tasks | ep-1 return | ep-4 return | ep-4 success | ep-4 − ep-1 | ep-4 return (sampled) | ep-4 success (sampled) | frames to 0.5 | frames to 0.9 | wall-clock to 0.5 / 0.9 | wall-clock | frames/s |"
        );
        let _ = writeln!(
            md,
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
        );
        for (variant, runs) in variants {
            let _ = writeln!(md, "{}", method_row(variant, runs));
        }
        md.push('\n');
        for runs in variants.values() {
            if let Some(text) = agreement(runs, variants) {
                let _ = writeln!(md, "{text}\n");
            }
        }
    }
    if let Some(dir) = page.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(page, md).with_context(|| format!("writing {}", page.display()))?;
    common::outln!(
        "wrote {} and the figures in {}",
        page.display(),
        fig_dir.display()
    );
    Ok(())
}

/// One list item per treatment arm of the spec: its name and its settings
/// as `section.key = value`.
fn arm_lines(spec: &StudySpec) -> Vec<String> {
    fn flatten(prefix: &str, table: &toml::Table, out: &mut Vec<String>) {
        for (k, v) in table {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            match v {
                toml::Value::Table(t) => flatten(&key, t, out),
                other => out.push(format!("`{key} = {other}`")),
            }
        }
    }
    let mut lines = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for group in &spec.group {
        let Some(arm) = &group.arm else { continue };
        if !seen.insert(arm.clone()) {
            continue;
        }
        let mut settings = Vec::new();
        if let Some(t) = &group.overrides {
            flatten("", t, &mut settings);
        }
        let settings = if settings.is_empty() {
            "no setting changed".to_string()
        } else {
            settings.join(", ")
        };
        lines.push(format!("- `+{arm}`: {settings}"));
    }
    lines
}

/// For a distributed method (`VARIANT-grpc-…`) with a finished run: how its
/// final greedy episode-4 return and success and its frames to success 0.5
/// and 0.9 compare with the range of the same variant's finished
/// in-process seeds (at least two). The test of the distributed
/// path: its curve must agree with the in-process ones within their spread.
fn agreement(runs: &[RunData], variants: &BTreeMap<String, Vec<RunData>>) -> Option<String> {
    let first = runs.first()?;
    if first.run.actors == 0 {
        return None;
    }
    let base: Vec<&RunData> = variants
        .get(&first.run.in_process_method())?
        .iter()
        .filter(|r| r.final_eval.is_some())
        .collect();
    if base.len() < 2 {
        return None;
    }
    fn ep4(v: &[f64]) -> f64 {
        v.last().copied().unwrap_or(f64::NAN)
    }
    type Measure = fn(&RunData) -> Option<f64>;
    let measures: [(&str, Measure, bool); 4] = [
        (
            "final greedy ep-4 return",
            |r| r.final_eval.as_ref().map(|f| ep4(&f.0.returns)),
            false,
        ),
        (
            "ep-4 success",
            |r| r.final_eval.as_ref().map(|f| ep4(&f.0.success)),
            false,
        ),
        (
            "frames to success 0.5",
            |r| frames_to(&r.curve, 0.5).map(|f| f as f64),
            true,
        ),
        (
            "frames to 0.9",
            |r| frames_to(&r.curve, 0.9).map(|f| f as f64),
            true,
        ),
    ];
    let show = |x: f64, frames: bool| {
        if frames {
            format!("{:.2}M", x / 1e6)
        } else {
            format!("{x:.3}")
        }
    };
    let mut parts = Vec::new();
    let mut inside = 0;
    let mut compared = 0;
    for run in runs.iter().filter(|r| r.final_eval.is_some()) {
        for (name, measure, frames) in measures {
            let seeds: Vec<f64> = base.iter().filter_map(|r| measure(r)).collect();
            let Some(x) = measure(run) else {
                parts.push(format!("{name} not reached"));
                continue;
            };
            if seeds.len() < 2 {
                parts.push(format!("{name} {}", show(x, frames)));
                continue;
            }
            let lo = seeds.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = seeds.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let within = (lo..=hi).contains(&x);
            compared += 1;
            inside += usize::from(within);
            parts.push(format!(
                "{name} {} ({}–{}: {})",
                show(x, frames),
                show(lo, frames),
                show(hi, frames),
                if within { "inside" } else { "outside" }
            ));
        }
        if !parts.is_empty() {
            parts
                .last_mut()?
                .push_str(&format!(" [seed {}]", run.run.seed));
        }
    }
    if parts.is_empty() {
        return None;
    }
    Some(format!(
        "**{} against {}'s {} in-process seeds** (their range): {}; inside on {inside} of {compared}.",
        first.run.method(),
        first.run.in_process_method(),
        base.len(),
        parts.join(", ")
    ))
}

fn fmt_ci((m, h): (f64, f64)) -> String {
    if m.is_nan() {
        "-".into()
    } else if h.is_nan() {
        format!("{m:.3}")
    } else {
        format!("{m:.3} ± {h:.3}")
    }
}

/// The hand-written discussion of an existing page (between the markers).
fn existing_discussion(page: &Path) -> String {
    let Ok(text) = std::fs::read_to_string(page) else {
        return "(to be written once the runs are done)\n".into();
    };
    match (
        text.find("<!-- discussion -->"),
        text.find("<!-- /discussion -->"),
    ) {
        (Some(a), Some(b)) if b > a => text[a + "<!-- discussion -->".len()..b]
            .trim_start_matches('\n')
            .to_owned(),
        _ => "(to be written once the runs are done)\n".into(),
    }
}

/// `path` relative to `from` when both are relative to the same root (the
/// working directory); otherwise as given.
fn relative(path: &Path, from: &Path) -> String {
    let abs = |p: &Path| -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            std::env::current_dir().unwrap_or_default().join(p)
        }
    };
    let (p, f) = (abs(path), abs(from));
    let pc: Vec<_> = p.components().collect();
    let fc: Vec<_> = f.components().collect();
    let common = pc.iter().zip(&fc).take_while(|(a, b)| a == b).count();
    let mut out = PathBuf::new();
    for _ in common..fc.len() {
        out.push("..");
    }
    for c in &pc[common..] {
        out.push(c);
    }
    out.display().to_string()
}

fn git_commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
        .unwrap_or_else(|| "unknown".into())
}

/// No frame trained and no evaluation yet in any of these runs.
fn not_started(runs: &[RunData]) -> bool {
    runs.iter().all(|r| r.frames == 0 && r.curve.is_empty())
}

/// One method's row of a task's table; a method none of whose runs has
/// started says so instead of a row of empty cells.
fn method_row(variant: &str, runs: &[RunData]) -> String {
    if not_started(runs) {
        let budget: u64 = runs.iter().map(|r| r.run.frames).sum();
        let dashes = ["-"; 12].join(" | ");
        return format!(
            "| {variant} | {} (0) | not started ({:.2}M to train) | {dashes} |",
            runs.len(),
            budget as f64 / 1e6
        );
    }
    let finals: Vec<&(EvalRow, EvalRow)> =
        runs.iter().filter_map(|r| r.final_eval.as_ref()).collect();
    let col = |f: &dyn Fn(&(EvalRow, EvalRow)) -> f64| {
        let xs: Vec<f64> = finals.iter().map(|x| f(x)).collect();
        fmt_ci(mean_ci(&xs))
    };
    let last = |v: &[f64]| v.last().copied().unwrap_or(f64::NAN);
    let reach = |level: f64| {
        let hits: Vec<f64> = runs
            .iter()
            .filter_map(|r| frames_to(&r.curve, level).map(|f| f as f64))
            .collect();
        if hits.is_empty() {
            "not reached".to_owned()
        } else {
            format!(
                "{:.2}M ({}/{})",
                hits.iter().sum::<f64>() / hits.len() as f64 / 1e6,
                hits.len(),
                runs.len()
            )
        }
    };
    // Per run that has started: pending runs have no wall-clock yet.
    let started = runs.iter().filter(|r| r.wall_s > 0.0).count();
    let wall: f64 = runs.iter().map(|r| r.wall_s).sum::<f64>() / started.max(1) as f64;
    let frames: f64 = runs.iter().map(|r| r.frames as f64).sum();
    let secs: f64 = runs.iter().map(|r| r.wall_s).sum();
    let budget: u64 = runs.iter().map(|r| r.run.frames).sum();
    format!(
        "| {variant} | {} ({}) | {:.2}M / {:.2}M | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.0} min | {} |",
        runs.len(),
        finals.len(),
        frames / 1e6,
        budget as f64 / 1e6,
        finals.first().map_or("-".to_owned(), |f| f.0.tasks.to_string()),
        col(&|f| f.0.returns[0]),
        col(&|f| last(&f.0.returns)),
        col(&|f| last(&f.0.success)),
        col(&|f| last(&f.0.returns) - f.0.returns[0]),
        col(&|f| last(&f.1.returns)),
        col(&|f| last(&f.1.success)),
        reach(0.5),
        reach(0.9),
        wall_clock_cell(runs),
        wall / 60.0,
        if secs > 0.0 {
            format!("{:.0}", frames / secs)
        } else {
            "-".to_owned()
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(frames: u64, r4: f64, s4: f64) -> EvalRow {
        EvalRow {
            frames,
            updates: 0,
            mode: "greedy".into(),
            tasks: 4,
            returns: vec![0.0, 0.0, 0.0, r4],
            success: vec![0.0, 0.0, 0.0, s4],
            lengths: vec![1.0; 4],
        }
    }

    fn data(actors: usize, seed: i64, r4: f64, s4: f64, curve: Vec<EvalRow>) -> RunData {
        RunData {
            run: StudyRun {
                task: "MiniGrid-Empty-5x5-v0".into(),
                variant: "bimrl".into(),
                seed,
                frames: 1000,
                actors,
                max_policy_lag: None,
                arm: None,
            },
            curve,
            final_eval: Some((row(1000, r4, s4), row(1000, r4, s4))),
            frames: 1000,
            wall_s: 1.0,
            builds: Vec::new(),
            wall_by_update: Vec::new(),
        }
    }

    #[test]
    fn a_distributed_run_is_placed_in_the_in_process_seeds_range() {
        const M: u64 = 1_000_000;
        let seeds = vec![
            data(
                0,
                1,
                0.70,
                0.96,
                vec![row(M, 0.3, 0.6), row(2 * M, 0.7, 0.95)],
            ),
            data(
                0,
                2,
                0.76,
                1.00,
                vec![row(3 * M, 0.4, 0.5), row(4 * M, 0.7, 0.9)],
            ),
        ];
        let grpc = vec![data(
            1,
            1,
            0.74,
            0.90,
            vec![row(2 * M, 0.5, 0.7), row(5 * M, 0.7, 0.9)],
        )];
        let mut variants = BTreeMap::new();
        variants.insert("bimrl".to_owned(), seeds);
        variants.insert("bimrl-grpc-1actor".to_owned(), grpc);
        assert_eq!(agreement(&variants["bimrl"], &variants), None, "in-process");
        let text = agreement(&variants["bimrl-grpc-1actor"], &variants).expect("text");
        assert!(
            text.starts_with("**bimrl-grpc-1actor against bimrl's 2 in-process seeds**"),
            "{text}"
        );
        for part in [
            "final greedy ep-4 return 0.740 (0.700–0.760: inside)",
            "ep-4 success 0.900 (0.960–1.000: outside)",
            "frames to success 0.5 2.00M (1.00M–3.00M: inside)",
            "frames to 0.9 5.00M (2.00M–4.00M: outside) [seed 1]",
            "inside on 2 of 4",
        ] {
            assert!(text.contains(part), "{part:?} in {text}");
        }
    }

    #[test]
    fn the_seed_mean_stops_at_the_shortest_seed_and_a_thin_tail_follows_the_longer_ones() {
        const M: u64 = 1_000_000;
        let short = data(0, 1, 0.0, 0.0, vec![row(M, 0.2, 0.0), row(2 * M, 0.4, 0.0)]);
        let long = data(
            0,
            2,
            0.0,
            0.0,
            vec![row(M, 0.4, 0.0), row(3 * M, 0.8, 0.0), row(5 * M, 0.9, 0.0)],
        );
        let curve = mean_curve(&[&short, &long], 3);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
        let &(x_end, y_end) = curve.line.last().expect("line");
        // At 2M: seed 1 at 0.4, seed 2 halfway from 0.4 to 0.8.
        assert!(close(x_end, 2e6) && close(y_end, 0.5), "{x_end} {y_end}");
        assert_eq!(curve.band.len(), curve.line.len(), "two seeds: a band");
        assert!(curve.line.iter().all(|p| p.0 <= 2e6 + 1e-6));
        let &(x_last, y_last) = curve.tail.last().expect("tail");
        assert!(
            close(x_last, 5e6) && close(y_last, 0.9),
            "{x_last} {y_last}"
        );
        assert!(curve.tail.iter().all(|p| p.0 > 2e6));
        let at_4m = curve
            .tail
            .iter()
            .find(|p| (p.0 - 4e6).abs() < 1.0)
            .expect("4M");
        assert!((at_4m.1 - 0.85).abs() < 1e-6, "seed 2 alone: {at_4m:?}");
        assert!(
            curve.tail.len() >= 30,
            "the line's spacing: {}",
            curve.tail.len()
        );
        // Seeds of one length: no tail.
        let curve = mean_curve(&[&short, &short], 3);
        assert!(curve.tail.is_empty() && close(curve.line.last().expect("line").0, 2e6));
        assert!(mean_curve(&[], 3).line.is_empty());
    }

    #[test]
    fn a_method_with_no_started_run_says_so_in_one_row() {
        let mut pending = data(0, 1, 0.0, 0.0, Vec::new());
        pending.final_eval = None;
        pending.frames = 0;
        pending.wall_s = 0.0;
        let runs = vec![pending.clone(), pending];
        let line = method_row("hyperx", &runs);
        let budget = 2.0 * runs[0].run.frames as f64 / 1e6;
        assert!(
            line.starts_with(&format!(
                "| hyperx | 2 (0) | not started ({budget:.2}M to train) |"
            )),
            "{line}"
        );
        assert_eq!(line.matches('|').count(), 16, "15 cells: {line}");
        let started = method_row("bimrl", &[data(0, 1, 0.7, 0.9, vec![row(1000, 0.5, 0.6)])]);
        assert!(started.starts_with("| bimrl | 1 (1) |"), "{started}");
        assert_eq!(started.matches('|').count(), 16, "{started}");
        assert!(!started.contains("not started"), "{started}");
    }

    #[test]
    fn each_arm_is_listed_once_with_its_settings() {
        let spec = StudySpec::parse(
            "name = \"t\"\nout_dir = \"o\"\nframes = 10\n\
             [[group]]\ntasks = [\"MiniGrid-Empty-5x5-v0\"]\nvariants = [\"bimrl\"]\nseeds = [1]\n\
             [[group]]\ntasks = [\"MiniGrid-Empty-5x5-v0\"]\nvariants = [\"bimrl\"]\nseeds = [1]\n\
             arm = \"free\"\n[group.overrides.memory_loss]\nhebb_l2 = 0.0\n\
             [group.overrides.optim]\nhebb_lr_step = 1000\n\
             [[group]]\ntasks = [\"MiniGrid-DoorKey-5x5-v0\"]\nvariants = [\"bimrl\"]\nseeds = [2]\n\
             arm = \"free\"\n[group.overrides.memory_loss]\nhebb_l2 = 0.0\n\
             [group.overrides.optim]\nhebb_lr_step = 1000\n",
        )
        .expect("spec");
        assert_eq!(
            arm_lines(&spec),
            ["- `+free`: `memory_loss.hebb_l2 = 0.0`, `optim.hebb_lr_step = 1000`"]
        );
    }

    #[test]
    fn statistics_by_hand() {
        let (m, h) = mean_ci(&[1.0, 3.0]);
        assert_eq!(m, 2.0);
        // sd √2, se 1, t(1) = 12.706.
        assert!((h - 12.706).abs() < 1e-9);
        assert!(mean_ci(&[5.0]).1.is_nan());
        let curve = [row(100, 0.2, 0.4), row(200, 0.6, 0.95)];
        assert_eq!(at(&curve, 3, 50.0), Some(0.1));
        assert!((at(&curve, 3, 150.0).unwrap() - 0.4).abs() < 1e-12);
        assert_eq!(at(&curve, 3, 900.0), Some(0.6));
        assert_eq!(frames_to(&curve, 0.5), Some(200));
        assert_eq!(frames_to(&curve, 0.99), None);
        assert_eq!(
            relative(Path::new("results/a/b.png"), Path::new("docs")),
            "../results/a/b.png"
        );
    }

    #[test]
    fn wall_clock_to_a_level_is_read_at_the_update_of_the_first_evaluation_reaching_it() {
        let at_update = |updates: u64, s4: f64| EvalRow {
            updates,
            ..row(updates * 100, 0.5, s4)
        };
        let mut fast = data(0, 1, 0.7, 0.95, Vec::new());
        fast.curve = vec![at_update(5, 0.4), at_update(10, 0.6), at_update(15, 0.95)];
        // Update 15's metrics row was torn: its evaluation counts the wall
        // clock of update 14.
        let dir = std::env::temp_dir().join(format!("bimrl-wall-to-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let metrics = dir.join("metrics.csv");
        std::fs::write(
            &metrics,
            "frames,updates,fps,wall_s\n100,1,1,60\n500,5,1,300\n1000,10,1,600\n1400,14,1,840\n1500,15\n",
        )
        .unwrap();
        fast.wall_by_update = read_wall_clock(&metrics);
        assert_eq!(wall_clock_to(&fast, 0.5), Some(600.0));
        assert_eq!(wall_clock_to(&fast, 0.9), Some(840.0));
        assert_eq!(wall_clock_to(&fast, 0.99), None);
        let mut slow = data(0, 2, 0.6, 0.7, Vec::new());
        slow.curve = vec![at_update(5, 0.7)];
        slow.wall_by_update = vec![(5, 1200.0)];
        // 0.5: (600 + 1200) / 2 s; 0.9: the first run only.
        assert_eq!(
            wall_clock_cell(&[fast.clone(), slow.clone()]),
            "15 / 14 min"
        );
        assert_eq!(wall_clock_cell(&[slow]), "20 min / not reached");
        let none = data(0, 3, 0.0, 0.0, Vec::new());
        assert_eq!(wall_clock_cell(&[none]), "not reached");
        // A file without a wall_s column gives no clock, not an error.
        std::fs::write(&metrics, "frames,updates\n100,1\n").unwrap();
        assert!(read_wall_clock(&metrics).is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_code_line_names_the_commits_that_built_the_runs() {
        let dir = std::env::temp_dir().join(format!("bimrl-builds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join(BUILDS_FILE);
        // A run resumed by a second build, its last row torn by a kill.
        std::fs::write(
            &path,
            "frames,updates,commit,started_unix\n0,0,aaa,1\n900,9,bbb,2\n950,9",
        )
        .expect("write");
        let builds = read_builds(&path).expect("read");
        assert_eq!(builds, [(0, "aaa".to_owned()), (9, "bbb".to_owned())]);
        assert!(read_builds(&dir.join("none.csv"))
            .expect("absent")
            .is_empty());
        std::fs::write(&path, "frames,commit\n0,aaa\n").expect("write");
        let err = read_builds(&path).expect_err("no updates column");
        assert!(
            format!("{err:#}").contains("no `updates` column"),
            "{err:#}"
        );
        std::fs::remove_dir_all(&dir).ok();

        let mut resumed = data(0, 1, 0.5, 0.5, Vec::new());
        resumed.builds = builds;
        let mut late = data(0, 2, 0.5, 0.5, Vec::new());
        late.builds = vec![(40, "bbb".to_owned())];
        let old = data(0, 3, 0.5, 0.5, Vec::new());
        let mut pending = data(0, 4, 0.0, 0.0, Vec::new());
        pending.frames = 0;
        let line = code_line(&[&resumed, &late, &old, &pending], "ccc");
        assert_eq!(
            line,
            "Code: the runs' binaries were built from `aaa` (1 run), `bbb` (2 runs) (1 of them \
             only from a resume on: they started before runs recorded their build); 1 run \
             trained before runs recorded their build (`builds.csv`) and names no commit; this \
             page was generated at commit `ccc`; each run's resolved config is `config.toml` in \
             its run dir.\n"
        );
        assert_eq!(
            code_line(&[], "ccc"),
            "Code: this page was generated at commit `ccc`; each run's resolved config is \
             `config.toml` in its run dir.\n"
        );
    }
}
