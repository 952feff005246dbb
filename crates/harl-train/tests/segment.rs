//! `harl-train segment` on real logs: simulator episodes (harl's own) and the Python-
//! written fixtures. A short run must learn, the exported model must pass harl's
//! model contract and give burn's logits in tract and onnxruntime, a resumed run must
//! end where an uninterrupted one does, and bad input gets one line.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use harl::segment::engine::{self, EngineKind};
use harl::sim::{Occlusion, PolicyKind, RunOptions, ScenarioOptions, Traffic};
use harl_train::fit::FitError;
use harl_train::segment::augment::Augment;
use harl_train::segment::frames::{FrameReader, Sample};
use harl_train::segment::train::{self, Progress, SegmentOptions};
use harl_train::segment::unet::{Unet, UnetConfig};

struct Fixture {
    dir: PathBuf,
    sim: PathBuf,
}

/// Four simulated episodes (high traffic, partial occlusion: pedestrians in most
/// frames, the crossing, vans), made once per test binary.
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("harl-train-segment-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch");
        let sim = dir.join("sim.mcap");
        let options = RunOptions {
            episodes: 4,
            seed: 33,
            scenario: ScenarioOptions {
                traffic: Traffic::High,
                occlusion: Occlusion::Partial,
            },
            policy: PolicyKind::Rule,
        };
        harl::sim::simulate_file(&sim, &options).expect("simulate");
        Fixture { dir, sim }
    })
}

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(path)
}

/// harl's configuration with the model's input at `side` (96 and 64 keep the tests
/// quick; the model contract holds at any multiple of 32).
fn config(side: u32) -> harl::Config {
    let mut c = harl::Config::default();
    c.model.input_size = side;
    c
}

fn options(out: PathBuf, steps: u64) -> SegmentOptions {
    SegmentOptions {
        width: 0.125,
        steps,
        batch_size: 8,
        buffer: 4096,
        refresh: 0,
        val_frames: 48,
        val_every: steps,
        log_every: 10,
        checkpoint_every: 1000,
        out,
        ..SegmentOptions::default()
    }
}

fn metrics(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.with_extension("train").join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect()
}

fn go(_: Progress) -> ControlFlow<()> {
    ControlFlow::Continue(())
}

#[test]
fn a_short_run_lowers_the_loss_and_finds_pedestrians_the_untrained_model_misses() {
    let f = fixture();
    let out = f.dir.join("learn/unet.onnx");
    let o = SegmentOptions {
        learning_rate: 3e-3,
        ..options(out.clone(), 200)
    };
    let summary =
        train::train(std::slice::from_ref(&f.sim), &config(96), &o, &mut go).expect("train");
    assert!(out.exists());
    assert_eq!(summary.heldout_episodes, 1, "{summary:?}");
    assert!(summary.last_loss < 0.6 * summary.first_loss, "{summary:?}");
    let m = metrics(&out);
    let val: Vec<&serde_json::Value> = m.iter().filter_map(|l| l.get("validation")).collect();
    assert_eq!(val.len(), 2, "before the first step and at the end: {m:?}");
    let ped = |v: &serde_json::Value| v["iou"]["Pedestrian"].as_f64().unwrap_or(0.0);
    let (before, after) = (ped(val[0]), ped(val[1]));
    assert!(
        after > before + 0.04 && after > 0.05,
        "pedestrian IoU {before} -> {after}"
    );
    let road = |v: &serde_json::Value| v["iou"]["Road"].as_f64().unwrap_or(0.0);
    assert!(road(val[1]) > 0.7, "road IoU {}", road(val[1]));
}

#[test]
fn a_model_trained_on_crops_labels_whole_frames() {
    let f = fixture();
    let out = f.dir.join("crop/unet.onnx");
    let o = SegmentOptions {
        learning_rate: 3e-3,
        crop: Some(64),
        focus: 0.5,
        ..options(out.clone(), 150)
    };
    let summary =
        train::train(std::slice::from_ref(&f.sim), &config(96), &o, &mut go).expect("train");
    assert!(summary.last_loss < 0.6 * summary.first_loss, "{summary:?}");
    // Validation scores the whole 96-pixel frames the 64-pixel crops were cut from.
    let m = metrics(&out);
    let val: Vec<&serde_json::Value> = m.iter().filter_map(|l| l.get("validation")).collect();
    let iou = |v: &serde_json::Value, k: &str| v["iou"][k].as_f64().unwrap_or(0.0);
    let mean = |v: &serde_json::Value| v["mean_iou"].as_f64().unwrap_or(0.0);
    assert!(
        iou(val[1], "Road") > 0.7 && iou(val[1], "Sidewalk") > 0.5,
        "whole frames after crops: {}",
        val[1]
    );
    assert!(
        mean(val[1]) > mean(val[0]) + 0.1,
        "{} -> {}",
        val[0],
        val[1]
    );
    let model = std::fs::read(&out).unwrap();
    let text = String::from_utf8_lossy(&model);
    assert!(text.contains("harl.training.crop") && text.contains("harl.training.focus"));
}

/// The first frames of `log` as the model sees them.
fn samples(log: &Path, config: &harl::Config, n: usize) -> Vec<Sample> {
    let mut reader = FrameReader::new(config);
    let mut out = Vec::new();
    let file = std::fs::File::open(log).expect("log");
    reader
        .read_log(std::io::BufReader::new(file), "log", &mut |pair| {
            out.push(pair.decode()?);
            Ok(out.len() < n)
        })
        .expect("read");
    out
}

#[test]
fn the_exported_model_passes_the_contract_and_gives_burns_logits_in_tract_and_onnxruntime() {
    let f = fixture();
    let config = harl::Config::default();
    let frames = samples(&f.sim, &config, 2);
    let ort = engine::find_ort_library(None)
        .expect("onnxruntime's shared library (pip install onnxruntime, or set ORT_DYLIB_PATH)");
    // The paper's network, and the one whose last block also takes the frame.
    for input_skip in [false, true] {
        let out = f.dir.join(format!("export-{input_skip}/unet.onnx"));
        let o = SegmentOptions {
            width: 0.0625,
            input_skip,
            steps: 3,
            batch_size: 2,
            buffer: 16,
            refresh: 2,
            val_frames: 0,
            checkpoint_every: 3,
            out: out.clone(),
            ..SegmentOptions::default()
        };
        train::train(std::slice::from_ref(&f.sim), &config, &o, &mut go).expect("train");
        // burn's network, from the checkpoint the export was made from, in inference mode.
        let shape = UnetConfig {
            width: 0.0625,
            decoder_min: 16,
            input_skip,
            classes: 28,
            input: 224,
        };
        let device = Device::flex();
        let model = Unet::new(&shape, &device)
            .try_load_file(out.with_extension("train").join("checkpoint/unet.bpk"))
            .expect("checkpoint");
        assert_eq!(model.takes_frame(), input_skip);
        for frame in &frames {
            let x = Tensor::<4>::from_data(
                TensorData::new(frame.image.to_vec(), [1, 1, 224, 224]),
                &device,
            );
            let want: Vec<f32> = model.forward(x).into_data().try_to_vec::<f32>().unwrap();
            for kind in [EngineKind::Tract, EngineKind::Onnxruntime] {
                let loaded = engine::load(kind, &out, &config, Some(&ort.path))
                    .unwrap_or_else(|e| panic!("{kind:?} loads the model: {e}"));
                let got = loaded
                    .engine
                    .session()
                    .expect("session")
                    .logits(&frame.image)
                    .expect("run");
                assert_eq!(got.len(), want.len());
                let worst = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(
                    worst < 1e-4,
                    "{kind:?}, input skip {input_skip}: largest difference {worst}"
                );
            }
        }
    }
}

#[test]
fn a_resumed_run_ends_where_an_uninterrupted_one_does() {
    let f = fixture();
    let logs = std::slice::from_ref(&f.sim);
    let c = config(64);
    let whole = f.dir.join("whole/unet.onnx");
    let o = SegmentOptions {
        augment: Augment::default(),
        ..options(whole.clone(), 12)
    };
    train::train(logs, &c, &o, &mut go).expect("whole run");
    let parts = f.dir.join("parts/unet.onnx");
    let o = SegmentOptions {
        out: parts.clone(),
        ..o
    };
    let stopped = train::train(logs, &c, &o, &mut |p| match p {
        Progress::Step(5, _) => ControlFlow::Break(()),
        _ => ControlFlow::Continue(()),
    });
    assert!(
        matches!(stopped, Err(FitError::Interrupted(5))),
        "{:?}",
        stopped.err()
    );
    assert!(!parts.exists(), "no model before the run ends");
    // Without --resume the run refuses to start over it.
    let again = train::train(logs, &c, &o, &mut go);
    assert!(matches!(again, Err(FitError::Usage(_))));
    let o = SegmentOptions { resume: true, ..o };
    train::train(logs, &c, &o, &mut go).expect("resumed run");
    assert!(
        std::fs::read(&whole).unwrap() == std::fs::read(&parts).unwrap(),
        "the resumed model is the uninterrupted one"
    );
    let strip = |m: Vec<serde_json::Value>| -> Vec<serde_json::Value> {
        m.into_iter()
            .map(|mut l| {
                l.as_object_mut().unwrap().remove("wall_s");
                l
            })
            .collect()
    };
    assert_eq!(strip(metrics(&whole)), strip(metrics(&parts)));
}

fn harl_train(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_harl-train"))
        .args(args)
        .output()
        .expect("run harl-train");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

/// Ctrl-C and SIGTERM stop the binary after the step it is in: exit 130, one line
/// saying where, the checkpoint holds that step and no model is written; `--resume`
/// then finishes the run.
#[cfg(unix)]
#[test]
fn a_signal_stops_the_binary_after_a_checkpoint_and_resume_finishes() {
    let f = fixture();
    let sim = f.sim.display().to_string();
    for signal in ["INT", "TERM"] {
        let out = f.dir.join(format!("signal-{signal}/unet.onnx"));
        let o = out.display().to_string();
        let common = [
            "segment",
            "--data",
            &sim,
            "--out",
            &o,
            "--width",
            "0.125",
            "--crop",
            "64",
            "--batch-size",
            "2",
            "--val-frames",
            "1",
            "--val-every",
            "1000000",
            "--checkpoint-every",
            "1000000",
        ];
        let mut child = Command::new(env!("CARGO_BIN_EXE_harl-train"))
            .args(common)
            .args(["--steps", "1000000"])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("start harl-train");
        // Wait for the first loss line (step 25): training is under way.
        let lines = out.with_extension("train").join("metrics.jsonl");
        let started = std::time::Instant::now();
        while !std::fs::read_to_string(&lines).is_ok_and(|t| t.contains("\"loss\"")) {
            assert!(
                started.elapsed().as_secs() < 300,
                "{signal}: no loss line in 300 s"
            );
            assert!(
                child.try_wait().expect("poll").is_none(),
                "{signal}: exited early"
            );
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let killed = Command::new("kill")
            .args([format!("-{signal}"), child.id().to_string()])
            .status()
            .expect("kill");
        assert!(killed.success());
        let done = child.wait_with_output().expect("wait");
        let err = String::from_utf8_lossy(&done.stderr);
        assert_eq!(done.status.code(), Some(130), "{signal}: {err}");
        let last = err.lines().last().unwrap_or_default();
        assert!(
            last.starts_with("harl-train: error: interrupted after step ")
                && last.ends_with("--resume continues"),
            "{signal}: {err}"
        );
        let step: u64 = last["harl-train: error: interrupted after step ".len()..]
            .split(';')
            .next()
            .and_then(|n| n.parse().ok())
            .expect("the step");
        assert!(step >= 25, "{signal}: stopped at step {step}");
        let state: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.with_extension("train").join("checkpoint/state.json"))
                .expect("checkpoint"),
        )
        .expect("json");
        assert_eq!(state["step"], step, "{signal}: the checkpoint's step");
        assert!(!out.exists(), "{signal}: no model from a stopped run");
        let more = (step + 2).to_string();
        let mut args = common.to_vec();
        args.extend(["--steps", &more, "--resume"]);
        let (code, err) = harl_train(&args);
        assert_eq!(code, 0, "{signal}: resume: {err}");
        assert!(out.exists(), "{signal}: the resumed run writes the model");
    }
}

#[test]
fn bad_input_gets_one_line_and_the_documented_status() {
    let f = fixture();
    let out = f.dir.join("bad/unet.onnx");
    let o = out.display().to_string();
    for (log, words) in [
        (
            "fixtures/bad/no_semantic.mcap",
            vec!["no_semantic.mcap", "/camera/semantic"],
        ),
        (
            "fixtures/bad/class_out_of_table.mcap",
            vec![
                "class_out_of_table.mcap",
                "/camera/semantic",
                "below 28",
                "found 40",
            ],
        ),
        ("fixtures/bad/truncated.mcap", vec!["truncated.mcap"]),
        (
            "fixtures/bad/corrupt_camera.mcap",
            vec!["corrupt_camera.mcap", "/camera/image", "log_time"],
        ),
    ] {
        let log = repo(log).display().to_string();
        let (code, err) = harl_train(&["segment", "--data", &log, "--out", &o, "--steps", "2"]);
        assert_eq!(code, 3, "{log}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        for w in words {
            assert!(err.contains(w), "{w:?} in {err}");
        }
        assert!(
            !out.exists() && !out.with_extension("train").exists(),
            "nothing left: {log}"
        );
    }
    // A Python-written log with maps trains (one episode: nothing held out).
    let crossing = repo("fixtures/crossing.mcap").display().to_string();
    let args = [
        "segment",
        "--data",
        &crossing,
        "--out",
        &o,
        "--steps",
        "1",
        "--width",
        "0.0625",
        "--batch-size",
        "2",
    ];
    let (code, err) = harl_train(&args);
    assert_eq!(code, 0, "{err}");
    assert!(out.exists());
    // The model is there: a second run must not overwrite it (usage, exit 2).
    let (code, err) = harl_train(&args);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--resume"), "{err}");
    let (code, err) = harl_train(&["segment", "--data", &crossing, "--out", &o, "--width", "0"]);
    assert_eq!(code, 2, "{err}");
    for (flag, value, words) in [
        ("--crop", "100", "multiple of 32"),
        ("--crop", "256", "at most the input size 224"),
        ("--focus", "1.5", "[0, 1]"),
    ] {
        let fresh = f.dir.join("bad/fresh.onnx").display().to_string();
        let (code, err) =
            harl_train(&["segment", "--data", &crossing, "--out", &fresh, flag, value]);
        assert_eq!(code, 2, "{flag} {value}: {err}");
        assert!(err.contains(flag) && err.contains(words), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
    }
}
