//! The trainer on real logs: episodes from harl's simulator labelled by harl, an encoder
//! pretrained on them, IQL and BC fitted, the policy put in the simulator, and the
//! binary's answers to bad input.

mod common;

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, MutexGuard, OnceLock};

use harl::segment::preprocess::{Grey, normalised_input};
use harl::sim::policy;
use harl::sim::{Occlusion, PolicyKind, RunOptions, ScenarioOptions, Sim, Traffic};
use harl_train::algo::AlgoKind;
use harl_train::dataset::{DatasetOptions, DatasetReader, End};
use harl_train::encoder::EncoderConfig;
use harl_train::eval::{self, Policy, Setting};
use harl_train::features::{self, Featurizer, Frame};
use harl_train::fit::{self, FitError, FitOptions, Prepared};
use harl_train::history::{History, Memory};
use harl_train::inputs::{Inputs, Part};
use harl_train::ope::{self, OpeOptions};
use harl_train::pretrain::{self, PretrainOptions};
use harl_train::risk::{RiskFeatures, RiskInputs};

const SEED: u64 = 21;

struct Fixture {
    dir: PathBuf,
    sim: PathBuf,
    log: PathBuf,
    encoder: PathBuf,
}

/// Simulated (rule-driven, medium traffic, full occlusion), labelled, an encoder
/// pretrained on it: made once per test binary.
/// burn seeds one generator per device for the whole process, and a network's initial
/// weights come from it: tests that seed and build networks take turns, so that each
/// run's weights depend on its own seed alone (in parallel, a resumed run and its
/// uninterrupted twin could start from different weights).
fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("harl-train-fit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch");
        let sim = dir.join("sim.mcap");
        let options = RunOptions {
            episodes: 8,
            seed: SEED,
            scenario: ScenarioOptions {
                traffic: Traffic::Medium,
                occlusion: Occlusion::Partial,
            },
            policy: PolicyKind::Rule,
        };
        harl::sim::simulate_file(&sim, &options).expect("simulate");
        let log = dir.join("labelled.mcap");
        common::label(&sim, &log);
        let encoder = dir.join("encoder");
        let options = PretrainOptions {
            config: EncoderConfig {
                width: 16,
                ..EncoderConfig::default()
            },
            steps: 60,
            batch_size: 8,
            buffer: 256,
            log_every: 10,
            out: encoder.clone(),
            ..PretrainOptions::default()
        };
        let summary = pretrain::pretrain(
            std::slice::from_ref(&log),
            &DatasetOptions::default(),
            &options,
            &mut |_| {},
        )
        .expect("pretrain");
        assert!(
            summary.last_loss < summary.first_loss,
            "pretraining lowers the reconstruction loss: {summary:?}"
        );
        Fixture {
            dir,
            sim,
            log,
            encoder,
        }
    })
}

/// The fixture log's features by `featurizer`, cached in `f.dir/cache`.
fn feature_set(f: &Fixture, featurizer: &Featurizer, cache: &str) -> harl_train::cache::FeatureSet {
    let cache = f.dir.join(cache);
    let metas = features::entries(
        std::slice::from_ref(&f.log),
        featurizer,
        &DatasetOptions::default(),
        &cache,
        &mut |_, _| {},
    )
    .expect("features");
    harl_train::cache::FeatureSet::open(&cache, metas).expect("open")
}

fn prepared(f: &Fixture, attention: bool) -> Prepared {
    let dataset = DatasetOptions::default();
    let featurizer =
        Featurizer::load(&f.encoder, attention, dataset.config.clone()).expect("encoder");
    Prepared {
        set: feature_set(f, &featurizer, "cache"),
        encoder: (featurizer.config.clone(), featurizer.encoder_sha256.clone()),
        encoder_dir: f.encoder.clone(),
        attention,
        risk: None,
        data: vec![f.log.display().to_string()],
        sim_seeds: vec![SEED],
    }
}

fn options(algo: AlgoKind, steps: u64, out: PathBuf) -> FitOptions {
    FitOptions {
        algo,
        steps,
        batch_size: 64,
        seed: 3,
        uds: None,
        heldout: 0.2,
        log_every: 25,
        checkpoint_every: 1000,
        out,
        ..FitOptions::default()
    }
}

fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect()
}

#[test]
fn features_are_cached_once_and_keyed_by_attention() {
    let _serial = serial();
    let f = fixture();
    let a = prepared(f, true);
    let b = prepared(f, true);
    assert_eq!(
        a.set.metas, b.set.metas,
        "the second run reads the first's entry"
    );
    let plain = prepared(f, false);
    assert_ne!(a.set.metas[0].key, plain.set.metas[0].key);
    assert_eq!(a.set.transitions, plain.set.transitions);
    // The boost changes the rows of frames that show a pedestrian, crossing or vehicle
    // (every frame here shows the occluder), and never the speed column.
    let d = a.set.feature_dim;
    let (mut x, mut y) = (vec![0f32; d], vec![0f32; d]);
    a.set.read_row(0, &mut x).expect("row");
    plain.set.read_row(0, &mut y).expect("row");
    assert_ne!(x[..d - 1], y[..d - 1]);
    assert_eq!(x[d - 1], y[d - 1]);
}

#[test]
fn stacked_inputs_are_the_same_from_the_cache_and_from_a_live_memory() {
    let _serial = serial();
    // Training walks back along the transitions; the collision test remembers the
    // frames it saw. Fed the first episode's frames in order, a memory must build every
    // input the cache builds, of whole rows and of some of their parts alike.
    let f = fixture();
    let p = prepared(f, true);
    let set = &p.set;
    let history = History {
        frames: 3,
        stride: 2,
    };
    let layout = p.layout();
    for inputs in [Inputs::ALL, Inputs::of(&[Part::Speed, Part::Grid])] {
        let columns = p.columns(&inputs).expect("columns");
        let d = columns.width();
        assert_eq!(
            d,
            if inputs.is_all() {
                set.feature_dim
            } else {
                layout.grid + 1
            }
        );
        let mut memory = Memory::new(history);
        let mut row = vec![0f32; set.feature_dim];
        let mut cached = vec![0f32; history.dim(d)];
        let mut checked = 0;
        for t in set.transitions.iter().filter(|t| t.episode == 0) {
            set.read_row(t.obs, &mut row).expect("row");
            set.read_input(t.obs, history, &columns, &mut cached)
                .expect("input");
            let mut picked = vec![0f32; d];
            columns.pick(&row, &mut picked);
            // The whole row, or the grid and the speed that follows it.
            let start = if inputs.is_all() { 0 } else { layout.code };
            assert_eq!(picked[..], row[start..start + d]);
            let mut live = Vec::new();
            memory.input(&picked, &mut live);
            assert_eq!(live, cached, "frame {checked} of the first episode");
            checked += 1;
        }
        assert!(checked > 20, "{checked} frames");
        // Past the first frames the stacked rows are earlier frames', not copies.
        let last = set.transitions.iter().rfind(|t| t.episode == 0).expect("t");
        set.read_input(last.obs, history, &columns, &mut cached)
            .expect("input");
        assert_ne!(cached[..d], cached[d..2 * d]);
    }
}

#[test]
fn tract_runs_the_frozen_encoder_as_burn_does() {
    let _serial = serial();
    let f = fixture();
    let dataset = DatasetOptions::default();
    let mut obs = Vec::new();
    let mut reader = DatasetReader::new(&dataset);
    let file = std::fs::File::open(&f.log).expect("log");
    let mut n = 0;
    reader
        .read_log(std::io::BufReader::new(file), "log", &mut |t| {
            n += 1;
            if n % 25 == 0 {
                obs.push(t.obs);
            }
        })
        .expect("read");
    assert!(obs.len() >= 20, "{} frames", obs.len());
    let frames: Vec<Frame<'_>> = obs.iter().map(Frame::from).collect();
    let mut rows = Vec::new();
    for attention in [true, false] {
        let fz = Featurizer::load(&f.encoder, attention, dataset.config.clone()).expect("encoder");
        let tract = fz.rows(&frames).expect("tract");
        let burn = fz.rows_burn(&frames);
        assert_eq!(tract.len(), frames.len() * fz.dim());
        assert_eq!(tract.len(), burn.len());
        let worst = tract
            .iter()
            .zip(&burn)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let largest = burn.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(
            worst <= 1e-4 * largest.max(1.0),
            "attention {attention}: tract and burn differ by {worst} (values up to {largest})"
        );
        rows.push(tract);
    }
    // The gain reaches the rows: the boosted and the plain cube differ.
    let moved = rows[0].iter().zip(&rows[1]).filter(|(a, b)| a != b).count();
    assert!(
        moved > rows[0].len() / 100,
        "{moved} of {} floats moved",
        rows[0].len()
    );
}

#[test]
fn risk_inputs_in_the_cache_are_the_trackers_run_afresh_on_each_episode() {
    let _serial = serial();
    // The rows' risk tail, read back from the cache, against harl's risk tracker run
    // over each episode's maps in order from a fresh start (what the collision test
    // does on the maps it renders).
    let f = fixture();
    let dataset = DatasetOptions::default();
    let featurizer = Featurizer::load(&f.encoder, true, dataset.config.clone())
        .expect("encoder")
        .with_risk(Some(RiskInputs::Preset(RiskFeatures::Motion)));
    let plain = Featurizer::load(&f.encoder, true, dataset.config.clone()).expect("encoder");
    assert_eq!(featurizer.dim(), plain.dim() + harl_train::risk::DIM);
    let set = feature_set(f, &featurizer, "cache-risk");
    let mut frames: Vec<(u64, harl_train::dataset::Observation)> = Vec::new();
    let file = std::fs::File::open(&f.log).expect("log");
    DatasetReader::new(&dataset)
        .read_log(std::io::BufReader::new(file), "log", &mut |t| {
            if frames
                .last()
                .is_none_or(|(_, o)| o.log_time != t.obs.log_time)
            {
                frames.push((t.episode, t.obs.clone()));
            }
            if !t.terminal {
                frames.push((t.episode, t.next));
            }
        })
        .expect("read");
    frames.dedup_by(|b, a| a.1.log_time == b.1.log_time);
    let d = set.feature_dim;
    let mut row = vec![0f32; d];
    let (mut state, mut episode) = (None, None);
    let (mut flagged, mut checked) = (0, 0);
    for (i, (e, obs)) in frames.iter().enumerate() {
        if episode != Some(*e) {
            episode = Some(*e);
            state = featurizer.risk_state();
        }
        let want = state
            .as_mut()
            .expect("a tracker")
            .row(&obs.map, obs.log_time);
        set.read_row(i as u64, &mut row).expect("row");
        assert_eq!(&row[d - want.len()..], &want[..], "frame {i}, episode {e}");
        flagged += usize::from(want[0] == 1.0);
        checked += 1;
    }
    let rows = set.transitions.iter().map(|t| t.obs.max(t.next)).max();
    assert_eq!(
        Some(checked as u64),
        rows.map(|r| r + 1),
        "every row checked"
    );
    assert!(
        flagged > 0 && flagged < checked,
        "c_t is on for {flagged} of {checked} frames"
    );
    assert!(set.episodes > 1, "episodes: {}", set.episodes);
}

#[test]
fn a_policy_keeps_the_risk_table_of_the_configuration_it_was_trained_with() {
    let _serial = serial();
    // Rows from a configuration file's [risk] table (the motion preset looking 2 s
    // ahead): the policy's config.toml keeps the table, and the policy loaded from it
    // runs that tracker without the file.
    let f = fixture();
    let mut config = harl::Config::preset(harl::config::Preset::Motion);
    config.risk.motion.horizon_s = 2.0;
    let file = f.dir.join("ahead.toml");
    std::fs::write(&file, config.to_toml()).expect("config written");
    let inputs = RiskInputs::parse(&file.display().to_string()).expect("parses");
    let dataset = DatasetOptions::default();
    let featurizer = Featurizer::load(&f.encoder, true, dataset.config.clone())
        .expect("encoder")
        .with_risk(Some(inputs.clone()));
    let prepared = Prepared {
        set: feature_set(f, &featurizer, "cache-risk-file"),
        encoder: (featurizer.config.clone(), featurizer.encoder_sha256.clone()),
        encoder_dir: f.encoder.clone(),
        attention: true,
        risk: Some(inputs.clone()),
        data: vec![f.log.display().to_string()],
        sim_seeds: vec![SEED],
    };
    assert_eq!(prepared.set.feature_dim, featurizer.dim());
    let out = f.dir.join("policy-risk-file");
    let _ = std::fs::remove_dir_all(&out);
    fit::fit(
        &options(AlgoKind::Bc, 2, out.clone()),
        &prepared,
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("fit");
    std::fs::remove_file(&file).expect("file gone");
    let policy = Policy::load(&out, harl::Config::default()).expect("policy");
    assert_eq!(policy.config.risk_features, None);
    let kept = policy
        .config
        .risk_config
        .as_ref()
        .expect("the table is kept");
    assert_eq!(
        (kept.name.as_str(), kept.risk.motion.horizon_s),
        ("ahead.toml", 2.0)
    );
    assert_eq!(policy.risk_inputs(), Some(&inputs));
    assert_ne!(
        policy.risk_inputs().map(RiskInputs::cache_key),
        Some(RiskInputs::Preset(RiskFeatures::Motion).cache_key()),
        "rows of another table are cached apart"
    );
    assert_eq!(policy.config.risk_version, harl_train::risk::VERSION);
    // A policy whose rows have another layout (one written before the corridors joined
    // them, say) is refused, not fed rows of the wrong meaning.
    let path = out.join("config.toml");
    let text = std::fs::read_to_string(&path).expect("config");
    let old = text.replace(
        &format!("risk_version = {}", harl_train::risk::VERSION),
        "risk_version = 1",
    );
    assert_ne!(old, text);
    std::fs::write(&path, old).expect("config rewritten");
    let Err(err) = Policy::load(&out, harl::Config::default()) else {
        panic!("a policy of the old layout loaded");
    };
    assert!(err.contains("expected risk inputs of layout"), "{err}");
}

#[test]
fn the_collision_test_sees_the_frames_the_logs_hold() {
    let _serial = serial();
    // The first frame of the fixture's first episode, read back from the labelled log,
    // against the same frame as the collision test builds it from `Sim::start`.
    let f = fixture();
    let dataset = DatasetOptions::default();
    let mut first = None;
    let file = std::fs::File::open(&f.log).expect("log");
    DatasetReader::new(&dataset)
        .read_log(std::io::BufReader::new(file), "log", &mut |t| {
            first.get_or_insert(t.obs);
        })
        .expect("read");
    let logged = first.expect("a transition");
    let options = ScenarioOptions {
        traffic: Traffic::Medium,
        occlusion: Occlusion::Partial,
    };
    let (_, obs) = Sim::start(options, SEED, 0);
    let grey = Grey {
        width: 224,
        height: 224,
        data: obs.image.clone(),
    };
    let image = normalised_input(&grey, 224, &dataset.config.model);
    assert!(logged.image[..] == image[..], "the grey input differs");
    assert!(logged.map[..] == obs.semantic[..], "the map differs");
    let fz = Featurizer::load(&f.encoder, true, dataset.config.clone()).expect("encoder");
    let live = Frame {
        image: &image,
        map: &obs.semantic,
        speed_mps: logged.speed_mps,
        risk: &[],
    };
    assert_eq!(
        fz.rows(&[Frame::from(&logged)]).expect("rows"),
        fz.rows(&[live]).expect("rows")
    );
}

#[test]
fn a_short_iql_fit_lowers_the_td_error() {
    let _serial = serial();
    let f = fixture();
    let p = prepared(f, true);
    let out = f.dir.join("iql-td");
    let summary = fit::fit(&options(AlgoKind::Iql, 400, out.clone()), &p, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("fit");
    let m = metrics(&out);
    assert_eq!(m.len(), 16);
    // The critic's loss is the squared TD error of the batches it trains on. (On held-out
    // episodes the error first grows while Q climbs from 0 towards the returns' scale.)
    let td = |i: usize| m[i]["critic_loss"].as_f64().expect("critic loss");
    assert!(
        td(15) < 0.7 * td(0),
        "squared TD error of the training batches: {} over steps 1-25, {} over 376-400",
        td(0),
        td(15)
    );
    let held = m[15]["td_error_heldout"]
        .as_f64()
        .expect("held-out TD error");
    assert!(held.is_finite() && held > 0.0);
    assert_eq!(summary.td_error_heldout, Some(held));
    for name in [
        "policy.safetensors",
        "config.toml",
        "summary.json",
        "encoder/encoder.safetensors",
    ] {
        assert!(out.join(name).exists(), "{name}");
    }
}

#[test]
fn cql_and_td3bc_lower_their_critic_loss() {
    let _serial = serial();
    let f = fixture();
    let p = prepared(f, true);
    for algo in [AlgoKind::Cql, AlgoKind::Td3Bc] {
        let out = f.dir.join(format!("{}-loss", algo.name()));
        fit::fit(&options(algo, 200, out.clone()), &p, &mut |_| {
            ControlFlow::Continue(())
        })
        .expect("fit");
        let m = metrics(&out);
        assert_eq!(m.len(), 8);
        let loss = |i: usize| m[i]["critic_loss"].as_f64().expect("critic loss");
        assert!(
            loss(7) < 0.7 * loss(0),
            "{}: squared TD error of the training batches {} over steps 1-25, {} over 176-200",
            algo.name(),
            loss(0),
            loss(7)
        );
        let held = m[7]["td_error_heldout"]
            .as_f64()
            .expect("held-out TD error");
        assert!(held.is_finite() && held > 0.0);
    }
}

#[test]
fn bppo_learns_its_value_q_and_behaviour_then_improves() {
    let _serial = serial();
    let f = fixture();
    let p = prepared(f, true);
    let out = f.dir.join("bppo-loss");
    fit::fit(&options(AlgoKind::Bppo, 200, out.clone()), &p, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("fit");
    let m = metrics(&out);
    assert_eq!(m.len(), 8);
    let at = |i: usize, k: &str| m[i][k].as_f64();
    for k in ["value_loss", "q_loss", "bc_loss"] {
        let (first, last) = (at(0, k).expect(k), at(6, k).expect(k));
        assert!(
            last < first,
            "{k}: {first} over steps 1-25, {last} over 151-175"
        );
        // The first phase ends at step 180: its figures are over steps 176-179.
        assert!(at(7, k).is_some(), "{k} at the last line");
        assert!(
            at(6, "improve_loss").is_none(),
            "no improvement before step 180"
        );
    }
    let accepted = at(7, "accepted").expect("accepted share");
    assert!((0.0..=1.0).contains(&accepted), "{accepted}");
    let clip = at(7, "clip").expect("clip");
    assert!(clip < 0.25 && clip > 0.25 * 0.96f64.powi(21), "{clip}");
    assert!(at(6, "shift").is_none(), "no trust region before step 180");
    let shift = at(7, "shift").expect("the policy's shift from the clone");
    assert!(shift.is_finite() && shift >= 0.0, "{shift}");
    assert!(at(7, "td_error_heldout").is_some_and(f64::is_finite));
}

#[test]
fn bppo_accepts_by_the_collision_test_when_asked() {
    let _serial = serial();
    let f = fixture();
    let p = prepared(f, true);
    let score = |dir: &Path| {
        let text = std::fs::read_to_string(dir.join("checkpoint").join("accepted.txt"))
            .expect("accepted.txt");
        text.split_whitespace().nth(1).expect("score").to_string()
    };
    // 60 steps: the improvement is steps 54 to 59, decisions after 5 of them and at the end.
    let by_q = f.dir.join("bppo-ope");
    fit::fit(&options(AlgoKind::Bppo, 60, by_q.clone()), &p, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("fit");
    assert_eq!(score(&by_q), "none", "the off-policy estimate decided");
    let by_sim = f.dir.join("bppo-sim");
    let mut o = options(AlgoKind::Bppo, 60, by_sim.clone());
    o.accept_by_sim = 1;
    o.accept_every = 5;
    fit::fit(&o, &p, &mut |_| ControlFlow::Continue(())).expect("fit");
    let bits: u64 = score(&by_sim)
        .parse()
        .expect("the old policy's success rate");
    let success = f64::from_bits(bits);
    assert!((0.0..=1.0).contains(&success), "{success}");
    let m = metrics(&by_sim);
    assert!(m.last().and_then(|l| l["accepted"].as_f64()).is_some());
    let config = std::fs::read_to_string(by_sim.join("config.toml")).expect("config");
    assert!(config.contains("accept_by_sim = 1"), "{config}");
}

#[test]
fn the_table_runs_every_cell_once_and_picks_up_where_it_stopped() {
    use harl_train::table::{self, Labels, Progress, TableOptions};
    let _serial = serial();
    let f = fixture();
    let p = prepared(f, true);
    let out = f.dir.join("table");
    let _ = std::fs::remove_dir_all(&out);
    let options = TableOptions {
        out: out.clone(),
        steps: 20,
        batch_size: 32,
        seed: 1,
        uds: 0.5,
        episodes: 1,
        eval_seed: harl_train::eval::DEFAULT_SEED,
        accept_by_sim: 0,
        trust: 1.0,
        alpha: 2.5,
        inputs: harl_train::inputs::Inputs::ALL,
    };
    let mut stages = Vec::new();
    let mut ticks = 0u64;
    let rows = table::run(&options, &p, &mut |e| match e {
        Progress::Stage(s) => stages.push(s.to_string()),
        Progress::Steps { done, total } | Progress::Episodes { done, total } => {
            assert!(done >= 1 && done <= total, "{done} of {total}");
            ticks += 1;
        }
    })
    .expect("table");
    // Every run's 20 steps and every test's 6 episodes are told of as they finish.
    assert_eq!(ticks, 8 * 20 + 8 * 6);
    assert_eq!(rows.len(), 8, "four algorithms on Gen and UDS");
    assert_eq!(stages.len(), 16, "a fit and a test each: {stages:?}");
    assert_eq!(stages[0], "fit td3bc (Gen)", "the cheapest fits run first");
    assert_eq!(
        stages[15], "collision test cql (UDS)",
        "CQL, the dearest, last"
    );
    for r in &rows {
        let report = r.report.as_ref().expect("tested");
        assert_eq!(report.cells.len(), 6);
        assert!(report.cells.iter().all(|c| c.episodes == 1));
    }
    let md = std::fs::read_to_string(out.join("table.md")).expect("table.md");
    assert_eq!(
        md.lines().filter(|l| l.starts_with("| harl ")).count(),
        8,
        "{md}"
    );
    // The paper has IQL, CQL and BPPO rows; TD3+BC is harl's addition.
    assert_eq!(
        md.lines().filter(|l| l.starts_with("| paper ")).count(),
        6,
        "{md}"
    );
    assert!(md.contains("| paper IQL (Gen) | 100/0/0, 3.89 |"), "{md}");
    let order: Vec<&str> = md
        .lines()
        .filter_map(|l| l.strip_prefix("| harl ")?.split(" |").next())
        .collect();
    assert_eq!(
        order,
        [
            "IQL (Gen)",
            "IQL (UDS)",
            "CQL (Gen)",
            "CQL (UDS)",
            "BPPO (Gen)",
            "BPPO (UDS)",
            "TD3BC (Gen)",
            "TD3BC (UDS)"
        ],
        "the table keeps the paper's order whatever order the cells ran in"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).expect("json"))
            .expect("json");
    assert_eq!(json["rows"].as_array().map(Vec::len), Some(8));
    // A cut-short table: one test lost, one run stopped before its first checkpoint.
    let lost = table::run_dir(&out, AlgoKind::Cql, Labels::Uds).join("eval.json");
    std::fs::remove_file(&lost).expect("remove");
    let cut = table::run_dir(&out, AlgoKind::Td3Bc, Labels::Gen);
    std::fs::remove_file(cut.join("summary.json")).expect("remove");
    std::fs::remove_dir_all(cut.join("checkpoint")).expect("remove");
    let mut again = Vec::new();
    table::run(&options, &p, &mut |e| {
        if let Progress::Stage(s) = e {
            again.push(s.to_string());
        }
    })
    .expect("table");
    assert_eq!(
        again,
        vec![
            "fit td3bc (Gen)",
            "collision test td3bc (Gen)",
            "collision test cql (UDS)"
        ],
        "only what was missing is redone (a run trained anew is tested anew), cheapest first"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("table.md")).expect("table.md"),
        md,
        "the same seeds give the same table"
    );
}

#[test]
fn a_resumed_run_ends_where_an_uninterrupted_one_does() {
    let _serial = serial();
    let f = fixture();
    let p = prepared(f, true);
    // IQL, and the learners that draw noise (its generator is in the checkpoint); BPPO
    // stops in its first phase and resumes into its improvement (from step 108).
    for algo in [
        AlgoKind::Iql,
        AlgoKind::Cql,
        AlgoKind::Td3Bc,
        AlgoKind::Bppo,
    ] {
        resume_equals_whole(f, &p, algo);
    }
}

fn resume_equals_whole(f: &Fixture, p: &Prepared, algo: AlgoKind) {
    let name = algo.name();
    let whole = f.dir.join(format!("{name}-whole"));
    fit::fit(&options(algo, 120, whole.clone()), p, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("fit");
    let parts = f.dir.join(format!("{name}-parts"));
    let mut o = options(algo, 120, parts.clone());
    let err = fit::fit(&o, p, &mut |s| {
        if s == 70 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })
    .expect_err("interrupted");
    assert!(matches!(err, FitError::Interrupted(70)), "{err}");
    assert!(!parts.join("policy.safetensors").exists());
    // Without --resume the directory is refused; with it the run goes on.
    assert!(matches!(
        fit::fit(&o, p, &mut |_| ControlFlow::Continue(())),
        Err(FitError::Usage(_))
    ));
    o.resume = true;
    fit::fit(&o, p, &mut |_| ControlFlow::Continue(())).expect("resume");
    assert_eq!(metrics(&whole), metrics(&parts), "{name}");
    assert!(
        tensors(&whole.join("policy.safetensors")) == tensors(&parts.join("policy.safetensors")),
        "{name}: the resumed run's policy differs from the uninterrupted run's"
    );
}

/// A safetensors file's tensor table and bytes (its free-form metadata aside).
fn tensors(path: &Path) -> (serde_json::Value, Vec<u8>) {
    let bytes = std::fs::read(path).expect("safetensors");
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("header length")) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).expect("header");
    header
        .as_object_mut()
        .expect("table")
        .remove("__metadata__");
    (header, bytes[8 + n..].to_vec())
}

/// Rule-driven episodes the policy never saw: its actions where the rule driver brakes
/// firmly for the scripted pedestrian on the road ahead, its actions while setting off
/// on a clear road, and the rule driver's actions in the first set.
fn probe(policy: &Policy) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let harl = harl::Config::default();
    let options = ScenarioOptions {
        traffic: Traffic::Low,
        occlusion: Occlusion::Partial,
    };
    let (mut brake, mut go, mut rule) = (Vec::new(), Vec::new(), Vec::new());
    for index in 0..3 {
        let (mut sim, mut obs) = Sim::start(options, SEED + 1000, index);
        let mut memory = policy.memory();
        let mut driver = policy::build(PolicyKind::Rule, &sim.info().layout, sim.policy_rng());
        while obs.outcome.is_none() {
            let grey = Grey {
                width: 224,
                height: 224,
                data: obs.image.clone(),
            };
            let image = normalised_input(&grey, 224, &harl.model);
            let speed = obs.ego.speed;
            let frame = Frame {
                image: &image,
                map: &obs.semantic,
                speed_mps: speed,
                risk: &[],
            };
            let action = policy.act(&[frame], &mut [&mut memory]).expect("act")[0];
            let ego_front = sim.world().ego.front_x;
            let on_road_ahead = obs.actors.iter().any(|a| {
                a.scripted
                    && a.on_road
                    && a.position[0] > ego_front
                    && a.position[0] - ego_front < 15.0
            });
            if obs.frame < 20 && !on_road_ahead {
                // Setting off from standstill with the road clear.
                go.push(action);
            }
            let rule_action = driver.act(&obs);
            if on_road_ahead && speed > 1.0 && rule_action < -0.3 {
                // The careful driver brakes firmly for the pedestrian.
                brake.push(action);
                rule.push(rule_action);
            }
            obs = sim.step(rule_action);
        }
    }
    (brake, go, rule)
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

#[test]
fn a_trained_policy_brakes_for_a_pedestrian_on_the_road_and_an_untrained_one_does_not() {
    let _serial = serial();
    let f = fixture();
    let p = prepared(f, true);
    let untrained = f.dir.join("bc-untrained");
    fit::fit(
        &options(AlgoKind::Bc, 1, untrained.clone()),
        &p,
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("fit");
    let trained = f.dir.join("bc-trained");
    fit::fit(
        &options(AlgoKind::Bc, 1500, trained.clone()),
        &p,
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("fit");
    let harl = harl::Config::default();
    for (dir, should) in [(&trained, true), (&untrained, false)] {
        let policy = Policy::load(dir, harl.clone()).expect("policy");
        let (brake, go, rule) = probe(&policy);
        assert!(
            brake.len() >= 5 && go.len() >= 5,
            "{} {}",
            brake.len(),
            go.len()
        );
        // Brakes (a negative action) for the pedestrian; accelerates on a clear road.
        let ok = mean(&brake) < -0.05 && mean(&go) - mean(&brake) > 0.4;
        assert_eq!(
            ok,
            should,
            "{}: mean action {:.2} with a pedestrian on the road ahead (the rule driver's {:.2}), {:.2} on a clear road",
            dir.display(),
            mean(&brake),
            mean(&rule),
            mean(&go)
        );
    }
    // Fitted Q evaluation, from the logs alone, ranks the policy that drives above the
    // one that barely moves, and brackets its estimate.
    let ope = |dir: &Path| {
        let policy = Policy::load(dir, harl.clone()).expect("policy");
        let options = OpeOptions {
            steps: 3000,
            ..OpeOptions::default()
        };
        ope::fqe(&policy, &p.set, &options, &mut |_| {}).expect("ope")
    };
    let (good, bad) = (ope(&trained), ope(&untrained));
    assert!(
        good.estimate > bad.estimate,
        "FQE: trained {good:?}, untrained {bad:?}"
    );
    assert!(
        good.low <= good.estimate && good.estimate <= good.high,
        "{good:?}"
    );
    // The collision test's result does not depend on how many episodes run side by
    // side (the last lanes to finish once stepped on another lane's action).
    let policy = Policy::load(&trained, harl.clone()).expect("policy");
    let setting = Setting {
        traffic: Traffic::Low,
        occlusion: Occlusion::Partial,
    };
    let run = |lanes| {
        let mut traces = Vec::new();
        let path = f.dir.join(format!("recorded-{lanes}.mcap"));
        let mut record = eval::Recorder::create(&path, "trained").expect("recorder");
        let cell = eval::run_driver(
            eval::Driver::Policy(&policy),
            &harl,
            setting,
            9,
            5_000_011,
            lanes,
            &mut |t| traces.push(t.clone()),
            Some(&mut record),
        )
        .expect("collision test");
        assert_eq!(record.finish(5_000_011).expect("recorded"), 9);
        traces.sort_by_key(|t| t.index);
        (cell, traces, path)
    };
    let ((side_by_side, traces, recorded), (alone, alone_traces, recorded_alone)) =
        (run(8), run(1));
    assert_eq!(side_by_side, alone);
    // The recording (--record) holds the episodes in their order whatever order the
    // lanes ended them in: the same bytes. harl labels it like any simulator log: every
    // frame the policy acted on, then the frame each episode ended on, without an
    // action; a transition for every acted frame but a timeout's last (nothing follows
    // it to bootstrap from); each episode ended as the test found.
    let bytes = std::fs::read(&recorded).expect("recording");
    assert!(bytes == std::fs::read(&recorded_alone).expect("recording"));
    let labelled = f.dir.join("recorded.labelled.mcap");
    common::label(&recorded, &labelled);
    let dataset = DatasetOptions::default();
    let mut reader = DatasetReader::new(&dataset);
    let file = std::fs::File::open(&labelled).expect("labelled recording");
    reader
        .read_log(std::io::BufReader::new(file), "recorded", &mut |_| ())
        .expect("the recording reads as training data");
    let report = reader.finish();
    let acted = traces.iter().map(|t| u64::from(t.frames)).sum::<u64>();
    let count = |outcome| traces.iter().filter(|t| t.outcome == outcome).count() as u64;
    assert_eq!(report.frames, acted + 9, "{report:?}");
    assert_eq!(
        report.skipped.get("no action in the label"),
        Some(&9),
        "{report:?}"
    );
    assert_eq!(report.transitions, acted - count("timeout"), "{report:?}");
    let ends = |end| report.episodes.get(&end).copied().unwrap_or(0);
    assert_eq!(ends(End::Goal), count("success"), "{report:?}");
    assert_eq!(ends(End::Collision), count("collision"), "{report:?}");
    assert_eq!(ends(End::Timeout), count("timeout"), "{report:?}");
    assert_eq!(report.episode_count(), 9, "{report:?}");
    assert!(report.sim_seeds.contains(&5_000_011), "{report:?}");
    // The traces (--trace) are the episodes' own too, one per episode, and add up to
    // the cell.
    assert_eq!(traces, alone_traces);
    assert_eq!(
        traces.iter().map(|t| t.index).collect::<Vec<_>>(),
        (0..9).collect::<Vec<_>>()
    );
    let share = |outcome| traces.iter().filter(|t| t.outcome == outcome).count() as f64 / 9.0;
    assert_eq!(share("success"), side_by_side.success);
    assert_eq!(share("collision"), side_by_side.collision);
    for t in &traces {
        assert!(
            !t.last.is_empty() && t.last.len() <= eval::TRACE_FRAMES,
            "{t:?}"
        );
        assert!(t.last.windows(2).all(|w| w[0].t_s < w[1].t_s), "{t:?}");
        assert_eq!(t.hit.is_some(), t.outcome == "collision", "{t:?}");
        if t.hit.is_some() {
            assert!(t.last.iter().all(|s| s.hit_ahead_m.is_some()), "{t:?}");
        }
    }
    assert_eq!(
        ((side_by_side.success + side_by_side.collision + side_by_side.timeout) * 9.0).round(),
        9.0
    );
}

#[test]
fn a_policy_reads_the_parts_of_the_row_it_was_fitted_on_and_no_others() {
    let _serial = serial();
    // `--inputs speed,grid`: the policy's config keeps the choice, its input is those
    // columns, and in the collision test a frame whose code differs (another image,
    // the same map and speed) gets the very same action, while one with another map
    // (the gain grid) or speed does not.
    let f = fixture();
    let p = prepared(f, true);
    let out = f.dir.join("bc-speed-grid");
    let _ = std::fs::remove_dir_all(&out);
    let inputs = Inputs::of(&[Part::Speed, Part::Grid]);
    fit::fit(
        &FitOptions {
            inputs: inputs.clone(),
            ..options(AlgoKind::Bc, 300, out.clone())
        },
        &p,
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("fit");
    let text = std::fs::read_to_string(out.join("config.toml")).expect("config");
    assert!(text.contains(r#"inputs = ["grid", "speed"]"#), "{text}");
    let harl = harl::Config::default();
    let policy = Policy::load(&out, harl.clone()).expect("policy");
    assert_eq!(policy.config.feature_dim, p.layout().grid + 1);
    assert_eq!(policy.config.inputs, inputs);
    let whole = f.dir.join("bc-whole-row");
    let _ = std::fs::remove_dir_all(&whole);
    fit::fit(&options(AlgoKind::Bc, 300, whole.clone()), &p, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("fit");
    let whole = Policy::load(&whole, harl.clone()).expect("policy");
    // A frame of the scripted pedestrian's episode, 3 s in.
    let (mut sim, mut obs) = Sim::start(
        ScenarioOptions {
            traffic: Traffic::Low,
            occlusion: Occlusion::Partial,
        },
        SEED + 1000,
        0,
    );
    for _ in 0..30 {
        obs = sim.step(0.3);
    }
    let grey = Grey {
        width: 224,
        height: 224,
        data: obs.image.clone(),
    };
    let image = normalised_input(&grey, 224, &harl.model);
    let dark: Vec<f32> = image.iter().map(|x| x * 0.5 - 0.7).collect();
    let road: Vec<u8> = vec![harl.classes.road_surface[0]; obs.semantic.len()];
    let act = |policy: &Policy, image: &[f32], map: &[u8], speed_mps: f64| {
        let frame = Frame {
            image,
            map,
            speed_mps,
            risk: &[],
        };
        policy
            .act(&[frame], &mut [&mut policy.memory()])
            .expect("act")[0]
    };
    let v = obs.ego.speed;
    let seen = act(&policy, &image, &obs.semantic, v);
    assert_eq!(
        act(&policy, &dark, &obs.semantic, v),
        seen,
        "the code is not read"
    );
    assert_ne!(act(&policy, &image, &road, v), seen, "the grid is read");
    assert_ne!(
        act(&policy, &image, &obs.semantic, v + 3.0),
        seen,
        "the speed is read"
    );
    assert_ne!(
        act(&whole, &dark, &obs.semantic, v),
        act(&whole, &image, &obs.semantic, v),
        "a policy of the whole row reads the code"
    );
    // Off-policy evaluation feeds it the same columns from the cache.
    let estimate = ope::fqe(
        &policy,
        &p.set,
        &OpeOptions {
            steps: 200,
            ..OpeOptions::default()
        },
        &mut |_| {},
    )
    .expect("ope");
    assert!(estimate.estimate.is_finite(), "{estimate:?}");
    // Risk floats the rows do not carry are refused, before anything is written.
    let refused = f.dir.join("bc-risk-without-rows");
    let _ = std::fs::remove_dir_all(&refused);
    let err = fit::fit(
        &FitOptions {
            inputs: Inputs::of(&[Part::Risk]),
            ..options(AlgoKind::Bc, 10, refused.clone())
        },
        &p,
        &mut |_| ControlFlow::Continue(()),
    )
    .expect_err("risk inputs without risk rows");
    assert!(matches!(err, FitError::Usage(_)), "{err}");
    assert!(err.to_string().contains("--risk-features"), "{err}");
    assert!(!refused.exists());
}

#[test]
fn cql_td3bc_and_bppo_policies_brake_for_a_pedestrian_on_the_road() {
    let _serial = serial();
    let f = fixture();
    let p = prepared(f, true);
    let harl = harl::Config::default();
    let mut failed = Vec::new();
    // TD3+BC's actor follows its critic's Q (alpha 2.5) more than the logged actions,
    // and the critic needs more steps to learn that speed near a pedestrian costs:
    // after 4000 steps it brakes at -0.07 on average, after 6000 at -0.15.
    for (algo, steps) in [
        (AlgoKind::Td3Bc, 6000),
        (AlgoKind::Cql, 1500),
        (AlgoKind::Bppo, 1500),
    ] {
        let dir = f.dir.join(format!("{}-trained", algo.name()));
        fit::fit(&options(algo, steps, dir.clone()), &p, &mut |_| {
            ControlFlow::Continue(())
        })
        .expect("fit");
        let policy = Policy::load(&dir, harl.clone()).expect("policy");
        let (brake, go, rule) = probe(&policy);
        let line = format!(
            "{}: mean action {:.2} with a pedestrian on the road ahead (the rule driver's {:.2}), {:.2} on a clear road",
            algo.name(),
            mean(&brake),
            mean(&rule),
            mean(&go)
        );
        if !(mean(&brake) < -0.05 && mean(&go) - mean(&brake) > 0.4) {
            failed.push(line);
        }
    }
    assert!(failed.is_empty(), "{}", failed.join("\n"));
    // Chosen by the CQL run's critic (--q-select 5), the actions are the candidates:
    // the actor's own or one of -1, -0.5, 0, 0.5, 1.
    let dir = f.dir.join("cql-trained");
    let setting = Setting {
        traffic: Traffic::Low,
        occlusion: Occlusion::Partial,
    };
    let actions = |policy: &Policy| {
        let mut traces = Vec::new();
        eval::run_driver(
            eval::Driver::Policy(policy),
            &harl,
            setting,
            2,
            5_000_011,
            2,
            &mut |t| traces.push(t.clone()),
            None,
        )
        .expect("collision test");
        traces.sort_by_key(|t| t.index);
        traces
            .iter()
            .flat_map(|t| t.last.iter().map(|s| s.action))
            .collect::<Vec<f64>>()
    };
    let own = actions(&Policy::load(&dir, harl.clone()).expect("policy"));
    let picked = Policy::load(&dir, harl.clone())
        .and_then(|p| p.with_q_select(&dir, 5))
        .expect("CQL keeps a critic");
    let picked = actions(&picked);
    let on_grid = picked
        .iter()
        .filter(|a| [-1.0, -0.5, 0.0, 0.5, 1.0].contains(*a))
        .count();
    assert!(
        on_grid > 0,
        "the critic picked the actor's action every time: {picked:?}"
    );
    assert_ne!(picked, own, "the critic changed no action");
}

fn harl_train(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_harl-train"))
        .args(args)
        .env("HARL_CACHE_DIR", fixture().dir.join("cache"))
        .output()
        .expect("run harl-train");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    (out.status.code().unwrap_or(-1), stderr)
}

#[test]
fn bad_input_gets_one_line_and_the_documented_status() {
    let _serial = serial();
    let f = fixture();
    let s = |p: &Path| p.display().to_string();
    let out = f.dir.join("bad");
    // A log with no labels: exit 3, naming the log and the missing channel.
    let (code, err) = harl_train(&[
        "fit",
        "--algo",
        "iql",
        "--data",
        &s(&f.sim),
        "--encoder",
        &s(&f.encoder),
        "--out",
        &s(&out),
        "--steps",
        "5",
    ]);
    assert_eq!(code, 3, "{err}");
    assert!(
        err.contains("sim.mcap") && err.contains("/harl/reward"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(!out.exists(), "nothing written for a failed run");
    // Not an encoder directory: exit 2.
    let (code, err) = harl_train(&[
        "fit",
        "--algo",
        "bc",
        "--data",
        &s(&f.log),
        "--encoder",
        &s(&f.dir),
        "--out",
        &s(&out),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("config.toml"), "{err}");
    // Off-policy evaluation of a directory that holds no policy: exit 2.
    let (code, err) = harl_train(&["ope", "--policy", &s(&f.dir), "--data", &s(&f.log)]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("config.toml") && err.trim().lines().count() == 1,
        "{err}"
    );
    // An IQL fit on the fixture with one flag more.
    let iql_with = |flag: &str, value: &str| {
        let (log, encoder, out) = (s(&f.log), s(&f.encoder), s(&out));
        harl_train(&[
            "fit",
            "--algo",
            "iql",
            "--data",
            &log,
            "--encoder",
            &encoder,
            "--out",
            &out,
            flag,
            value,
        ])
    };
    // A flag's value out of its range: exit 2, one line naming the flag, nothing
    // written. A UDS share outside [0, 1], an IQL expectile outside (0, 1), a TD3+BC
    // weight that is no number at least 0, risk inputs picked from rows that carry none.
    for (flag, value) in [
        ("--uds", "1.5"),
        ("--expectile", "1.5"),
        ("--alpha", "inf"),
        ("--inputs", "speed,risk"),
    ] {
        let (code, err) = iql_with(flag, value);
        assert_eq!(code, 2, "{flag} {value}: {err}");
        assert!(
            err.contains(flag) && err.trim().lines().count() == 1,
            "{flag} {value}: {err}"
        );
        assert!(!out.exists(), "nothing written for a refused run");
    }
    // Risk inputs that are neither a method nor a configuration file: exit 2.
    let (code, err) = iql_with("--risk-features", "no-such-config.toml");
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("--risk-features")
            && err.contains("expected paper, motion or a harl configuration file"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written for a refused run");
    // The collision test needs a policy or --obey-risk: exit 2.
    let (code, err) = harl_train(&["eval", "--episodes", "1"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--policy"), "{err}");
    // A policy directory of another format: exit 2, saying so.
    let policy = f.dir.join("bad-policy");
    fit::fit(
        &options(AlgoKind::Bc, 2, policy.clone()),
        &prepared(f, true),
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("fit");
    let cp = policy.join("config.toml");
    let text = std::fs::read_to_string(&cp).expect("config");
    std::fs::write(&cp, text.replacen("format = 1", "format = 99", 1)).expect("write");
    let (code, err) = harl_train(&["eval", "--policy", &s(&policy), "--episodes", "1"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("format 1, found 99"), "{err}");
    // The collision test of that policy, one episode, with one flag more.
    let eval_with = |flag: &str, value: &str| {
        harl_train(&[
            "eval",
            "--policy",
            &s(&policy),
            "--episodes",
            "1",
            flag,
            value,
        ])
    };
    // The training logs' own seed is refused for evaluation.
    std::fs::write(&cp, text).expect("write");
    let (code, err) = eval_with("--seed", &SEED.to_string());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--seed"), "{err}");
    // Choosing actions by the critic needs a run that keeps one (BC's does not): exit 2.
    let (code, err) = eval_with("--q-select", "11");
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("critic.bpk") && err.trim().lines().count() == 1,
        "{err}"
    );
    // A recording that cannot be written: exit 1 before any episode, naming it, and
    // nothing left behind.
    let record = f.dir.join("no-such-dir").join("recorded.mcap");
    let (code, err) = eval_with("--record", &s(&record));
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("recorded.mcap") && err.trim().lines().count() == 1,
        "{err}"
    );
    assert!(!f.dir.join("no-such-dir").exists());
}

/// `GLIBC_TUNABLES` as `harl-train ARGS` (run with `env` added) holds it once it has
/// started, read from /proc while it runs, and its exit status.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn running_tunables(args: &[String], env: &[(&str, &str)]) -> (Option<String>, i32) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_harl-train"));
    command
        .args(args)
        .env("HARL_CACHE_DIR", fixture().dir.join("cache"))
        .env_remove(harl_train::malloc::VARIABLE)
        .env_remove(harl_train::malloc::CHOICE)
        .envs(env.iter().copied())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
    let mut child = command.spawn().expect("run harl-train");
    let environ = format!("/proc/{}/environ", child.id());
    let mut last = None;
    loop {
        // Read before asking whether it ended: a finished child's environ reads empty.
        if let Ok(bytes) = std::fs::read(&environ)
            && let Some(entry) = bytes
                .split(|&b| b == 0)
                .map(String::from_utf8_lossy)
                .find_map(|e| e.strip_prefix("GLIBC_TUNABLES=").map(str::to_string))
        {
            last = Some(entry);
        }
        if let Some(status) = child.try_wait().expect("wait") {
            return (last, status.code().unwrap_or(-1));
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
fn the_trainer_restarts_itself_with_the_allocator_tuned_unless_the_user_chose() {
    use harl_train::malloc::{CHOICE, TUNABLES, VARIABLE};
    let _serial = serial();
    let f = fixture();
    let (log, encoder) = (f.log.display().to_string(), f.encoder.display().to_string());
    let fit = |out: &str| {
        let out = f.dir.join(out).display().to_string();
        let args = ["fit", "--algo", "bc", "--steps", "300", "--data", &log];
        let args = args
            .into_iter()
            .chain(["--encoder", &encoder, "--out", &out]);
        args.map(String::from).collect::<Vec<_>>()
    };
    let (seen, code) = running_tunables(&fit("malloc-tuned"), &[]);
    assert_eq!(code, 0);
    // glibc (2.36 here) rewrites the variable as it starts and the process's own copy
    // may keep only the first entry; the allocator has both (README, "The allocator").
    let seen = seen.expect("harl-train restarted with GLIBC_TUNABLES");
    assert!(
        seen.starts_with("glibc.malloc.mmap_threshold=33554432") && TUNABLES.starts_with(&seen),
        "{seen}"
    );
    assert!(f.dir.join("malloc-tuned/summary.json").exists());
    // The user's own allocator setting stays as it is; `default` keeps glibc's.
    let own = "glibc.malloc.trim_threshold=131072";
    let (seen, code) = running_tunables(&fit("malloc-own"), &[(VARIABLE, own)]);
    assert_eq!((seen.as_deref(), code), (Some(own), 0));
    let (seen, code) = running_tunables(&fit("malloc-default"), &[(CHOICE, "default")]);
    assert_eq!((seen, code), (None, 0));
}
