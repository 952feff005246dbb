//! The dataset on real logs: episodes written by harl's simulator, labelled by harl.

mod common;

use std::path::{Path, PathBuf};

use harl::sim::{Occlusion, PolicyKind, RunOptions, ScenarioOptions, Traffic};
use harl_train::dataset::{DatasetError, DatasetOptions, DatasetReader, End, Transition};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("harl-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch");
    dir
}

/// Simulates `episodes` and labels them; the simulator's summary and the labelled log.
fn labelled(dir: &Path, episodes: u32, policy: PolicyKind) -> (harl::sim::RunSummary, PathBuf) {
    let sim = dir.join("sim.mcap");
    let options = RunOptions {
        episodes,
        seed: 7,
        scenario: ScenarioOptions {
            traffic: Traffic::Medium,
            occlusion: Occlusion::Full,
        },
        policy,
    };
    let summary = harl::sim::simulate_file(&sim, &options).expect("simulate");
    let out = dir.join("labelled.mcap");
    common::label(&sim, &out);
    (summary, out)
}

fn read(
    paths: &[&Path],
    options: &DatasetOptions,
) -> (Vec<Transition>, harl_train::dataset::DatasetReport) {
    let mut reader = DatasetReader::new(options);
    let mut all = Vec::new();
    for p in paths {
        let f = std::fs::File::open(p).expect("open");
        reader
            .read_log(
                std::io::BufReader::new(f),
                &p.display().to_string(),
                &mut |t| all.push(t),
            )
            .expect("read");
    }
    (all, reader.finish())
}

#[test]
fn every_labelled_frame_becomes_a_transition_and_episodes_end_where_the_simulator_says() {
    let dir = scratch("episodes");
    let (summary, log) = labelled(&dir, 3, PolicyKind::Mixed);
    let (all, report) = read(&[&log], &DatasetOptions::default());
    assert_eq!(
        report.frames, summary.frames,
        "one labelled frame per camera frame"
    );
    let ends = |e: End| report.episodes.get(&e).copied().unwrap_or(0);
    assert_eq!(ends(End::Goal), u64::from(summary.successes));
    assert_eq!(ends(End::Collision), u64::from(summary.collisions));
    assert_eq!(ends(End::Timeout), u64::from(summary.timeouts));
    assert_eq!(report.episode_count(), 3);
    // A non-terminal episode drops its last frame (no next state); nothing else is lost.
    let open_ended = u64::from(summary.timeouts);
    assert_eq!(report.transitions, summary.frames - open_ended);
    assert_eq!(all.len() as u64, report.transitions);
    let terminals: Vec<&Transition> = all.iter().filter(|t| t.terminal).collect();
    assert_eq!(
        terminals.len() as u64,
        u64::from(summary.successes + summary.collisions)
    );
    for t in &all {
        assert!((-1.0..=1.0).contains(&t.action));
        assert_eq!(t.obs.image.len(), 224 * 224);
        assert_eq!(t.obs.map.len(), 224 * 224);
        if t.terminal {
            assert_eq!(t.next, t.obs);
        } else {
            assert_eq!(
                t.next.log_time - t.obs.log_time,
                100_000_000,
                "10 Hz frames"
            );
        }
    }
    // Episodes are numbered in order and transitions stay inside theirs.
    let numbers: Vec<u64> = all.iter().map(|t| t.episode).collect();
    assert!(numbers.windows(2).all(|w| w[0] <= w[1]));
    assert_eq!(numbers.last(), Some(&2));
    // Rewards and speeds are the labels'.
    let labels = harl_labels(&log);
    for t in &all {
        let l = &labels[&t.obs.log_time];
        assert_eq!((t.reward, t.obs.speed_mps), (l.reward, l.speed_mps));
        assert_eq!(Some(t.action), l.action);
    }
}

#[test]
fn labels_written_as_ros2_messages_give_the_same_transitions() {
    let dir = scratch("cdr");
    let (_, protobuf) = labelled(&dir, 2, PolicyKind::Mixed);
    let cdr = dir.join("cdr.mcap");
    common::label_as(
        &dir.join("sim.mcap"),
        &cdr,
        harl::label_codec::LabelEncoding::Cdr,
    );
    let (a, ra) = read(&[&protobuf], &DatasetOptions::default());
    let (b, rb) = read(&[&cdr], &DatasetOptions::default());
    assert!(ra.transitions > 100);
    assert_eq!((ra.transitions, ra.frames), (rb.transitions, rb.frames));
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            (x.obs.log_time, x.reward, x.action, x.terminal, x.episode),
            (y.obs.log_time, y.reward, y.action, y.terminal, y.episode)
        );
    }
}

fn harl_labels(path: &Path) -> std::collections::BTreeMap<u64, harl::proto::harl::v1::RewardLabel> {
    use prost::Message as _;
    let bytes = std::fs::read(path).expect("read");
    mcap::MessageStream::new(&bytes)
        .expect("mcap")
        .map(|m| m.expect("message"))
        .filter(|m| m.channel.topic == "/harl/reward")
        .map(|m| {
            (
                m.log_time,
                harl::proto::harl::v1::RewardLabel::decode(&m.data[..]).expect("label"),
            )
        })
        .collect()
}

#[test]
fn a_short_gap_setting_splits_episodes_and_two_logs_number_on() {
    let dir = scratch("gaps");
    let (summary, log) = labelled(&dir, 1, PolicyKind::Rule);
    // 10 Hz frames: a gap limit below 0.1 s ends an episode at every frame.
    let options = DatasetOptions {
        gap_s: 0.05,
        ..DatasetOptions::default()
    };
    let (all, report) = read(&[&log], &options);
    let terminal = u64::from(summary.successes + summary.collisions);
    assert_eq!(
        report.episodes.get(&End::Gap).copied(),
        Some(summary.frames - 1)
    );
    assert_eq!(
        report.transitions, terminal,
        "only a terminal last frame remains"
    );
    assert!(all.iter().all(|t| t.terminal));
    // Read twice: the second log's episodes are numbered after the first's.
    let (all, report) = read(&[&log, &log], &DatasetOptions::default());
    assert_eq!(report.logs, 2);
    assert_eq!(report.episode_count(), 2);
    assert_eq!(all.last().map(|t| t.episode), Some(1));
}

#[test]
fn a_log_without_labels_is_refused_naming_the_channel() {
    let dir = scratch("unlabelled");
    let sim = dir.join("sim.mcap");
    let options = RunOptions {
        episodes: 1,
        seed: 1,
        scenario: ScenarioOptions {
            traffic: Traffic::Low,
            occlusion: Occlusion::Partial,
        },
        policy: PolicyKind::Rule,
    };
    harl::sim::simulate_file(&sim, &options).expect("simulate");
    let opts = DatasetOptions::default();
    let mut reader = DatasetReader::new(&opts);
    let f = std::fs::File::open(&sim).expect("open");
    let e = reader
        .read_log(f, "sim.mcap", &mut |_| ())
        .expect_err("no labels");
    assert!(matches!(e, DatasetError::Missing { .. }), "{e}");
    assert_eq!(
        e.to_string(),
        "sim.mcap: missing channel /harl/reward (reward labels): expected a log labelled by `harl label`"
    );
    assert_eq!(e.exit_code(), 3);
}

#[test]
fn labels_written_long_after_their_frames_lose_nothing() {
    // A busy labeller's copy-through runs ahead of its labels. The extreme: the same
    // log with every label moved behind every other message (here some 40 s of log time
    // behind its frame).
    let dir = scratch("lag");
    let (_, log) = labelled(&dir, 2, PolicyKind::Rule);
    let bytes = std::fs::read(&log).expect("read");
    let lagged = dir.join("lagged.mcap");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&lagged).expect("create"));
        let mut w = mcap::Writer::new(file).expect("writer");
        let messages: Vec<mcap::Message<'_>> = mcap::MessageStream::new(&bytes)
            .expect("mcap")
            .map(|m| m.expect("message"))
            .collect();
        let (labels, rest): (Vec<_>, Vec<_>) = messages
            .into_iter()
            .partition(|m| m.channel.topic == "/harl/reward");
        let span = labels.last().expect("labels").log_time - labels[0].log_time;
        assert!(span > 30_000_000_000, "a log of {span} ns");
        for m in rest.iter().chain(&labels) {
            w.write(m).expect("write");
        }
        w.finish().expect("finish");
    }
    let (a, ra) = read(&[&log], &DatasetOptions::default());
    let (b, mut rb) = read(&[&lagged], &DatasetOptions::default());
    // The rewrite carries messages only, not the simulator's metadata record.
    rb.sim_seeds.clone_from(&ra.sim_seeds);
    assert_eq!(ra, rb);
    assert_eq!(a.len(), b.len());
    assert!(a.len() > 300, "{} transitions", a.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            (
                x.obs.log_time,
                x.next.log_time,
                x.action,
                x.reward,
                x.terminal
            ),
            (
                y.obs.log_time,
                y.next.log_time,
                y.action,
                y.reward,
                y.terminal
            )
        );
    }
}
