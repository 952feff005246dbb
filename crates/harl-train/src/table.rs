//! `harl-train table`: the paper's comparison on the user's data. Every algorithm of
//! [`ALGOS`] is trained on the logs' own labels (Gen) and on UDS labels (the same with a
//! seeded half of the episodes' rewards zeroed), each policy runs the collision test in
//! all six settings, and the results are written beside the paper's (its Table of
//! collision tests, 100 episodes a cell) as `table.md` and `table.json`.
//!
//! Long, so resumable: a cell's run lives in `DIR/runs/ALGO-LABELS/` (a `harl-train fit`
//! directory, resumed from its checkpoint when it was cut short) with its test in
//! `eval.json` beside it; a finished run or test is never redone, and the tables are
//! rewritten after every cell. The paper's VLM column has no run here (it needs a
//! vision-language model endpoint); the table says so.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use crate::algo::AlgoKind;
use crate::eval::{self, Policy, Report};
use crate::fit::{self, FitError, FitOptions, Prepared};
use crate::inputs::Inputs;

/// The table's algorithms, in its order.
pub const ALGOS: [AlgoKind; 4] = [
    AlgoKind::Iql,
    AlgoKind::Cql,
    AlgoKind::Bppo,
    AlgoKind::Td3Bc,
];

/// The order the cells run in: the cheapest fits first (TD3+BC and BPPO take minutes,
/// IQL a quarter of an hour, CQL, which values 31 actions a state, over an hour on 2
/// cores at 30,000 steps), so a table cut short holds as many cells as it can.
const RUN_ORDER: [AlgoKind; 4] = [
    AlgoKind::Td3Bc,
    AlgoKind::Bppo,
    AlgoKind::Iql,
    AlgoKind::Cql,
];

/// Which reward labels a run trained on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Labels {
    /// The logs' own labels (harl's method).
    Gen,
    /// Unlabelled data sharing: half of the episodes' rewards zeroed.
    Uds,
}

impl Labels {
    /// The name the paper uses.
    pub fn name(self) -> &'static str {
        match self {
            Self::Gen => "Gen",
            Self::Uds => "UDS",
        }
    }
}

/// One row of the paper's table: per setting (low partial, low full, medium partial,
/// medium full, high partial, high full) success, collision and timeout in % and the
/// mean stopping distance in m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperRow {
    /// Success, %.
    pub success: [f64; 6],
    /// Collision, %.
    pub collision: [f64; 6],
    /// Timeout, %.
    pub timeout: [f64; 6],
    /// Stopping distance, m.
    pub stopping_m: [f64; 6],
}

/// The paper's figures for `algo` on `labels` (it has no TD3+BC row).
pub fn paper(algo: AlgoKind, labels: Labels) -> Option<PaperRow> {
    let row = |s: [f64; 6], c: [f64; 6], t: [f64; 6], d: [f64; 6]| PaperRow {
        success: s,
        collision: c,
        timeout: t,
        stopping_m: d,
    };
    Some(match (algo, labels) {
        (AlgoKind::Iql, Labels::Gen) => row(
            [100.0, 96.0, 98.0, 93.0, 98.0, 91.0],
            [0.0, 1.0, 2.0, 5.0, 2.0, 3.0],
            [0.0, 3.0, 0.0, 2.0, 0.0, 6.0],
            [3.89, 4.40, 3.75, 4.07, 3.82, 4.29],
        ),
        (AlgoKind::Iql, Labels::Uds) => row(
            [99.0, 92.0, 97.0, 85.0, 95.0, 89.0],
            [1.0, 2.0, 2.0, 6.0, 3.0, 0.0],
            [0.0, 6.0, 1.0, 9.0, 2.0, 11.0],
            [4.07, 4.12, 3.83, 4.08, 3.90, 4.08],
        ),
        (AlgoKind::Cql, Labels::Gen) => row(
            [96.0, 61.0, 94.0, 66.0, 87.0, 42.0],
            [0.0, 0.0, 2.0, 3.0, 1.0, 0.0],
            [4.0, 39.0, 4.0, 31.0, 12.0, 58.0],
            [4.94, 5.69, 4.97, 6.14, 4.92, 4.78],
        ),
        (AlgoKind::Cql, Labels::Uds) => row(
            [94.0, 54.0, 92.0, 53.0, 91.0, 38.0],
            [1.0, 1.0, 0.0, 1.0, 0.0, 1.0],
            [5.0, 45.0, 8.0, 46.0, 9.0, 61.0],
            [4.99, 5.78, 4.77, 5.54, 4.75, 5.70],
        ),
        (AlgoKind::Bppo, Labels::Gen) => row(
            [99.0, 96.0, 95.0, 94.0, 90.0, 91.0],
            [1.0, 4.0, 5.0, 6.0, 10.0, 9.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [3.19, 3.22, 3.20, 3.29, 3.12, 2.84],
        ),
        (AlgoKind::Bppo, Labels::Uds) => row(
            [99.0, 96.0, 95.0, 90.0, 91.0, 89.0],
            [1.0, 4.0, 5.0, 10.0, 9.0, 11.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [3.16, 3.06, 3.83, 2.92, 2.70, 2.92],
        ),
        _ => return None,
    })
}

/// What the table runs.
#[derive(Debug, Clone)]
pub struct TableOptions {
    /// The table's directory.
    pub out: PathBuf,
    /// Training steps of every run.
    pub steps: u64,
    /// Transitions a step.
    pub batch_size: usize,
    /// Seed of every run.
    pub seed: u64,
    /// Share of episodes UDS zeroes.
    pub uds: f64,
    /// Collision-test episodes a setting.
    pub episodes: u64,
    /// Seed of the collision test's episodes.
    pub eval_seed: u64,
    /// BPPO cells: collision-test episodes a setting that decide each acceptance
    /// (every 100 steps; 0: the off-policy estimate decides).
    pub accept_by_sim: u64,
    /// BPPO cells: the off-policy acceptance's trust region (`fit --trust`).
    pub trust: f64,
    /// TD3+BC cells: the weight of the critic's term (`fit --alpha`).
    pub alpha: f64,
    /// The parts of each row every run reads (`fit --inputs`).
    pub inputs: Inputs,
}

impl TableOptions {
    /// The fit options of one cell.
    pub fn fit_options(&self, algo: AlgoKind, labels: Labels, resume: bool) -> FitOptions {
        let bppo = algo == AlgoKind::Bppo;
        let accept_by_sim = if bppo { self.accept_by_sim } else { 0 };
        FitOptions {
            algo,
            steps: self.steps,
            batch_size: self.batch_size,
            seed: self.seed,
            uds: (labels == Labels::Uds).then_some(self.uds),
            log_every: 1000.min(self.steps.max(1)),
            checkpoint_every: 1000,
            resume,
            out: run_dir(&self.out, algo, labels),
            accept_by_sim,
            accept_every: FitOptions::default_accept_every(accept_by_sim > 0),
            trust: self.trust,
            alpha: self.alpha,
            inputs: self.inputs.clone(),
            ..FitOptions::default()
        }
    }
}

/// One cell of the table: a run and its test (None until it has run).
#[derive(Debug, Clone)]
pub struct Row {
    /// The algorithm.
    pub algo: AlgoKind,
    /// The labels.
    pub labels: Labels,
    /// The collision test, when done.
    pub report: Option<Report>,
}

/// What [`run`] tells of its work.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress<'a> {
    /// A stage begins: "fit ALGO (LABELS)" or "collision test ALGO (LABELS)".
    Stage(&'a str),
    /// A fit has taken `done` of its `total` steps.
    Steps {
        /// Steps done.
        done: u64,
        /// Steps in all.
        total: u64,
    },
    /// A collision test has run `done` of its `total` episodes.
    Episodes {
        /// Episodes done.
        done: u64,
        /// Episodes in all (every setting's).
        total: u64,
    },
}

/// The cells' directory.
pub fn run_dir(out: &Path, algo: AlgoKind, labels: Labels) -> PathBuf {
    out.join("runs")
        .join(format!("{}-{}", algo.name(), labels.name().to_lowercase()))
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> FitError + '_ {
    move |e| FitError::Io(format!("{}: {e}", path.display()))
}

/// Trains, tests and tabulates every cell not done yet; `progress` hears of each stage
/// and of its steps or episodes as they finish.
pub fn run(
    options: &TableOptions,
    prepared: &Prepared,
    progress: &mut dyn FnMut(Progress<'_>),
) -> Result<Vec<Row>, FitError> {
    let harl = harl::Config::default();
    let mut rows: Vec<Row> = Vec::new();
    for algo in RUN_ORDER {
        for labels in [Labels::Gen, Labels::Uds] {
            let dir = run_dir(&options.out, algo, labels);
            let what = format!("{} ({})", algo.name(), labels.name());
            if !dir.join("summary.json").exists() {
                let resume = crate::fit::recover_checkpoint(&dir.join("checkpoint"))?;
                if !resume && dir.exists() {
                    // Cut short before its first checkpoint: nothing to keep.
                    std::fs::remove_dir_all(&dir).map_err(io(&dir))?;
                }
                progress(Progress::Stage(&format!("fit {what}")));
                let o = options.fit_options(algo, labels, resume);
                let total = options.steps;
                fit::fit(&o, prepared, &mut |done| {
                    progress(Progress::Steps { done, total });
                    ControlFlow::Continue(())
                })?;
            }
            let eval_path = dir.join("eval.json");
            let report = if eval_path.exists() {
                let text = std::fs::read(&eval_path).map_err(io(&eval_path))?;
                serde_json::from_slice(&text)
                    .map_err(|e| FitError::Io(format!("{}: {e}", eval_path.display())))?
            } else {
                progress(Progress::Stage(&format!("collision test {what}")));
                let policy = Policy::load(&dir, harl.clone()).map_err(FitError::Input)?;
                eval::check_seed(&policy.config, options.eval_seed, &dir)
                    .map_err(FitError::Usage)?;
                let settings = eval::all_settings();
                let total = options.episodes * settings.len() as u64;
                let mut done = 0;
                let cells = eval::run_settings(
                    &policy,
                    &harl,
                    &settings,
                    options.episodes,
                    options.eval_seed,
                    &mut |_| {
                        done += 1;
                        progress(Progress::Episodes { done, total });
                    },
                )
                .map_err(FitError::Io)?;
                let report = Report {
                    policy: dir.display().to_string(),
                    seed: options.eval_seed,
                    cells,
                };
                let text =
                    serde_json::to_vec_pretty(&report).map_err(|e| FitError::Io(e.to_string()))?;
                fit::write_atomic(&eval_path, &text)?;
                report
            };
            rows.push(Row {
                algo,
                labels,
                report: Some(report),
            });
            rows.sort_by_key(|r| {
                (
                    ALGOS.iter().position(|&a| a == r.algo),
                    r.labels != Labels::Gen,
                )
            });
            write_tables(&options.out, &rows)?;
        }
    }
    Ok(rows)
}

/// Writes `table.md` and `table.json` of the cells done so far.
pub fn write_tables(out: &Path, rows: &[Row]) -> Result<(), FitError> {
    fit::write_atomic(&out.join("table.md"), markdown(rows).as_bytes())?;
    let text = serde_json::to_vec_pretty(&json(rows)).map_err(|e| FitError::Io(e.to_string()))?;
    fit::write_atomic(&out.join("table.json"), &text)
}

const SETTINGS: [&str; 6] = ["low P", "low F", "medium P", "medium F", "high P", "high F"];

fn pct(v: f64) -> String {
    format!("{:.0}", 100.0 * v)
}

/// The table as markdown: per setup harl's row (success / collision / timeout in % and
/// the stopping distance per setting, the mean success) and the paper's row under it.
pub fn markdown(rows: &[Row]) -> String {
    let mut s = String::from("| setup | ");
    s += &SETTINGS.map(|x| format!("{x} S/C/T %, SD m")).join(" | ");
    s += " | mean S % |\n|---|";
    s += &"---|".repeat(7);
    s += "\n";
    for r in rows {
        let Some(report) = &r.report else { continue };
        let name = format!("{} ({})", r.algo.name().to_uppercase(), r.labels.name());
        let cells: Vec<String> = report
            .cells
            .iter()
            .map(|c| {
                let sd = c
                    .stopping_distance_m
                    .map_or_else(|| "-".to_string(), |d| format!("{d:.2}"));
                format!(
                    "{}/{}/{}, {sd}",
                    pct(c.success),
                    pct(c.collision),
                    pct(c.timeout)
                )
            })
            .collect();
        let mean = eval::mean_success(&report.cells);
        s += &format!("| harl {name} | {} | {} |\n", cells.join(" | "), pct(mean));
        if let Some(p) = paper(r.algo, r.labels) {
            let cells: Vec<String> = (0..6)
                .map(|i| {
                    format!(
                        "{:.0}/{:.0}/{:.0}, {:.2}",
                        p.success[i], p.collision[i], p.timeout[i], p.stopping_m[i]
                    )
                })
                .collect();
            let mean = p.success.iter().sum::<f64>() / 6.0;
            s += &format!("| paper {name} | {} | {mean:.0} |\n", cells.join(" | "));
        }
    }
    s += "\nVLM labels: not run (they need a vision-language model endpoint; the paper's VLM rows are in its table).\n";
    s
}

/// The table as JSON: `{"rows": [{"algo", "labels", "cells", "mean_success", "paper"}], "vlm"}`.
pub fn json(rows: &[Row]) -> serde_json::Value {
    let rows: Vec<serde_json::Value> = rows
        .iter()
        .filter_map(|r| {
            let report = r.report.as_ref()?;
            let mean = eval::mean_success(&report.cells);
            let paper = paper(r.algo, r.labels).map(|p| {
                serde_json::json!({
                    "success": p.success.map(|v| v / 100.0),
                    "collision": p.collision.map(|v| v / 100.0),
                    "timeout": p.timeout.map(|v| v / 100.0),
                    "stopping_distance_m": p.stopping_m,
                    "mean_success": p.success.iter().sum::<f64>() / 600.0,
                })
            });
            Some(serde_json::json!({
                "algo": r.algo.name(),
                "labels": r.labels.name(),
                "cells": report.cells,
                "mean_success": mean,
                "paper": paper,
            }))
        })
        .collect();
    serde_json::json!({
        "rows": rows,
        "vlm": "not run: no vision-language model endpoint",
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_flag_reaches_the_cells_it_is_for() {
        let options = TableOptions {
            out: PathBuf::from("t"),
            steps: 30_000,
            batch_size: 256,
            seed: 1,
            uds: 0.5,
            episodes: 100,
            eval_seed: 1,
            accept_by_sim: 3,
            trust: 0.5,
            alpha: 5.0,
            inputs: Inputs::of(&[crate::inputs::Part::Speed]),
        };
        let bppo = options.fit_options(AlgoKind::Bppo, Labels::Uds, true);
        assert_eq!((bppo.accept_by_sim, bppo.accept_every), (3, 100));
        assert_eq!(bppo.trust, 0.5);
        assert_eq!(bppo.uds, Some(0.5));
        assert!(bppo.resume);
        assert_eq!(bppo.out, PathBuf::from("t/runs/bppo-uds"));
        let td3bc = options.fit_options(AlgoKind::Td3Bc, Labels::Gen, false);
        assert_eq!(td3bc.alpha, 5.0);
        let iql = options.fit_options(AlgoKind::Iql, Labels::Gen, false);
        assert_eq!(
            iql.inputs,
            Inputs::of(&[crate::inputs::Part::Speed]),
            "every cell reads the same parts"
        );
        assert_eq!(
            (iql.accept_by_sim, iql.uds),
            (0, None),
            "no simulator in IQL's fit"
        );
        let off = TableOptions {
            accept_by_sim: 0,
            ..options
        };
        let bppo = off.fit_options(AlgoKind::Bppo, Labels::Gen, false);
        assert_eq!(
            (bppo.accept_by_sim, bppo.accept_every),
            (0, 1),
            "fit's defaults"
        );
        assert_eq!(
            FitOptions {
                trust: -1.0,
                ..bppo
            }
            .validate()
            .unwrap_err(),
            "--trust: expected a number at least 0, found -1"
        );
    }
}
