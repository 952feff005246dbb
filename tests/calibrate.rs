//! `harl calibrate`: the shipped UNet's pedestrian logit biased on the simulator fixture.
//! What it reports for a bias is what `harl label` then gives with the written model;
//! the rule picks the bias it says; bad inputs get one line and leave nothing.

use std::path::{Path, PathBuf};

use prost::Message as _;

use crate::util::{assert_fails, fixture, harl, label_ok, labels, run_ok, scratch};

fn shipped() -> String {
    fixture("models/unet_sim.onnx")
        .to_str()
        .unwrap()
        .to_string()
}

fn log() -> String {
    fixture("sim_low_full.mcap").to_str().unwrap().to_string()
}

/// `harl calibrate` of the shipped model on the fixture into `dir/NAME.onnx`, with its
/// JSON.
fn calibrated(dir: &Path, name: &str, model: &str, extra: &[&str]) -> (PathBuf, serde_json::Value) {
    let out = dir.join(format!("{name}.onnx"));
    let json = dir.join(format!("{name}.json"));
    let (log, out_s, json_s) = (log(), out.to_str().unwrap(), json.to_str().unwrap());
    let mut args = vec![
        "calibrate",
        "--model",
        model,
        "--logs",
        &log,
        "-o",
        out_s,
        "--json",
        json_s,
        "--engine",
        "tract",
        "--quiet",
    ];
    args.extend_from_slice(extra);
    run_ok(&args);
    let doc = serde_json::from_slice(&std::fs::read(&json).expect("json")).expect("parse");
    (out, doc)
}

/// The unsafe flags of the fixture labelled with `model` (or its own maps).
fn flags(dir: &Path, name: &str, model: Option<&Path>) -> Vec<bool> {
    let out = dir.join(format!("{name}.mcap"));
    let mut extra = vec!["--engine", "tract"];
    if let Some(m) = model {
        extra.extend_from_slice(&["--model", m.to_str().unwrap(), "--prefer-model"]);
    }
    label_ok(&log(), out.to_str().unwrap(), &extra);
    labels(&out).iter().map(|(_, l)| l.r#unsafe).collect()
}

fn metadata(model: &Path, key: &str) -> Option<String> {
    let bytes = std::fs::read(model).expect("model");
    let proto = tract_onnx::pb::ModelProto::decode(&bytes[..]).expect("onnx");
    proto
        .metadata_props
        .iter()
        .find(|p| p.key == key)
        .map(|p| p.value.clone())
}

#[test]
fn what_calibrate_reports_is_what_label_then_gives() {
    let dir = scratch("calibrate-agrees");
    let (out, doc) = calibrated(
        &dir,
        "b",
        &shipped(),
        &["--biases", "0,1.5", "--recall", "0.8"],
    );
    let rows = doc["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 2);
    let recall = |i: usize| rows[i]["recall"].as_f64().expect("recall");
    // The bias raises the recall of the truth's unsafe frames on this log; the rule
    // takes the least bias that reaches 0.8.
    assert!(recall(1) > recall(0), "{rows:?}");
    let want = if recall(0) >= 0.8 { 0.0 } else { 1.5 };
    assert_eq!(doc["chosen"].as_f64(), Some(want), "{doc}");
    assert_eq!(
        doc["meets_recall"].as_bool(),
        Some(recall(usize::from(want > 0.0)) >= 0.8)
    );
    let row = &rows[usize::from(want > 0.0)];
    // The shipped model carries a bias already; the written one adds to it.
    let earlier = doc["earlier_bias"].as_f64().expect("earlier_bias");
    assert_eq!(
        metadata(&out, "harl.calibration.bias").as_deref(),
        Some(&*format!("{}", earlier + want))
    );
    // harl label with the written model, against harl label with the log's own maps.
    let truth = flags(&dir, "truth", None);
    let model = flags(&dir, "model", Some(&out));
    assert_eq!(truth.len(), model.len());
    let same = truth.iter().zip(&model).filter(|(a, b)| a == b).count();
    let truth_unsafe = truth.iter().filter(|t| **t).count();
    let found = truth.iter().zip(&model).filter(|(a, b)| **a && **b).count();
    assert_eq!(row["frames"].as_u64(), Some(truth.len() as u64));
    assert_eq!(row["truth_unsafe"].as_u64(), Some(truth_unsafe as u64));
    assert_eq!(
        row["agreement"].as_f64(),
        Some(same as f64 / truth.len() as f64),
        "{row}"
    );
    assert_eq!(
        row["recall"].as_f64(),
        Some(found as f64 / truth_unsafe as f64),
        "{row}"
    );
    // Calibrating the written model again adds to its bias.
    let (again, doc) = calibrated(&dir, "again", out.to_str().unwrap(), &["--biases", "0.5"]);
    assert_eq!(doc["earlier_bias"].as_f64(), Some(earlier + want));
    assert_eq!(
        metadata(&again, "harl.calibration.bias").as_deref(),
        Some(&*format!("{}", earlier + want + 0.5))
    );
}

#[test]
fn bad_inputs_get_one_line_and_leave_nothing() {
    let dir = scratch("calibrate-bad");
    let out = dir.join("out.onnx");
    let out_s = out.to_str().unwrap();
    let no_truth = fixture("bad/no_semantic.mcap");
    let (model, log) = (shipped(), log());
    let run = |extra: &[&str]| {
        let mut args = vec![
            "calibrate",
            "--model",
            &model,
            "-o",
            out_s,
            "--quiet",
            "--engine",
            "tract",
        ];
        args.extend_from_slice(extra);
        harl(&args)
    };
    assert_fails(
        &run(&["--logs", no_truth.to_str().unwrap()]),
        3,
        "no_semantic.mcap: missing channel /camera/semantic (ground-truth semantic maps)",
    );
    let corrupt = fixture("bad/corrupt_camera.mcap");
    assert_fails(
        &run(&["--logs", corrupt.to_str().unwrap()]),
        3,
        "corrupt_camera.mcap: /camera/image message at log_time 1500000000 ns: expected a decodable camera image",
    );
    assert_fails(
        &run(&["--logs", &log, "--recall", "1.5"]),
        2,
        "expected a share from 0 to 1",
    );
    assert_fails(
        &run(&["--logs", &log, "--biases", "nan"]),
        2,
        "--biases: expected finite numbers",
    );
    assert_fails(
        &run(&["--logs", &log, "--threads", "0"]),
        2,
        "--threads must be at least 1",
    );
    let not_a_model = dir.join("model.onnx");
    std::fs::write(&not_a_model, b"not onnx").expect("write");
    let mut args = vec!["calibrate", "--model", not_a_model.to_str().unwrap()];
    args.extend_from_slice(&["--logs", &log, "-o", out_s, "--quiet", "--engine", "tract"]);
    assert_fails(&harl(&args), 2, "model.onnx: expected an ONNX model");
    assert!(!out.exists());
}
