//! `harl quantize`: the shipped UNet made int8, calibrated on the simulator fixture; the
//! int8 model meets harl's model contract, runs in tract and onnxruntime (harl's engine
//! and Python's), and labels as the float model does; bad inputs get one line and leave
//! nothing.

use std::path::{Path, PathBuf};

use crate::util::{
    assert_fails, fixture, harl, label_ok, labels, messages, run_ok, scratch, stderr,
};

fn model(name: &str) -> String {
    fixture(&format!("models/{name}"))
        .to_str()
        .unwrap()
        .to_string()
}

/// `harl quantize` of the shipped model on the fixture's frames into `dir/int8.onnx`.
fn quantized(dir: &Path, extra: &[&str]) -> PathBuf {
    let out = dir.join("int8.onnx");
    let log = fixture("sim_low_full.mcap");
    let mut args = vec![
        "quantize",
        "--model",
        &*Box::leak(model("unet_sim.onnx").into_boxed_str()),
        "--calibrate",
        log.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--frames",
        "24",
    ];
    args.extend_from_slice(extra);
    let run = run_ok(&args);
    let line = stderr(&run);
    assert!(
        line.contains("quantized 31 convolutions and 50 activations (")
            && line.contains(" on 24 calibration frames)"),
        "{line}"
    );
    out
}

/// The /harl/semantic maps and unsafe flags of the fixture labelled with `model`.
fn label_with(dir: &Path, model: &Path, engine: &str, extra: &[&str]) -> (Vec<Vec<u8>>, Vec<bool>) {
    let name = model.file_stem().unwrap().to_str().unwrap();
    let out = dir.join(format!("{name}-{engine}.mcap"));
    let mut args = vec![
        "--model",
        model.to_str().unwrap(),
        "--prefer-model",
        "--write-semantic",
        "--engine",
        engine,
    ];
    args.extend_from_slice(extra);
    label_ok(
        fixture("sim_low_full.mcap").to_str().unwrap(),
        out.to_str().unwrap(),
        &args,
    );
    let maps = messages(&out)
        .into_iter()
        .filter(|m| m.0 == "/harl/semantic")
        .map(|m| m.4)
        .collect();
    let flags = labels(&out).into_iter().map(|l| l.1.r#unsafe).collect();
    (maps, flags)
}

/// Share of equal bytes over all maps, and share of equal flags.
fn agreement(a: &(Vec<Vec<u8>>, Vec<bool>), b: &(Vec<Vec<u8>>, Vec<bool>)) -> (f64, f64) {
    assert_eq!(a.0.len(), b.0.len());
    assert!(a.0.len() > 100, "the fixture's frames: {}", a.0.len());
    let same: usize =
        a.0.iter()
            .zip(&b.0)
            .map(|(x, y)| x.iter().zip(y).filter(|(p, q)| p == q).count())
            .sum();
    let total: usize = a.0.iter().map(Vec::len).sum();
    let flags = a.1.iter().zip(&b.1).filter(|(x, y)| x == y).count();
    (same as f64 / total as f64, flags as f64 / a.1.len() as f64)
}

#[test]
fn quantizing_the_shipped_model_keeps_its_maps_in_tract() {
    let dir = scratch("quantize-tract");
    let int8 = quantized(&dir, &[]);
    let bytes = std::fs::read(&int8).unwrap();
    let float_size = std::fs::metadata(model("unet_sim.onnx")).unwrap().len() as usize;
    assert!(
        bytes.len() * 2 < float_size,
        "int8 weights: {} bytes against {float_size}",
        bytes.len()
    );
    let text = String::from_utf8_lossy(&bytes);
    for key in [
        "harl.quantize.method",
        "harl.quantize.source_sha256",
        "harl.unet.width",
    ] {
        assert!(text.contains(key), "metadata {key} is missing");
    }
    let float = label_with(&dir, Path::new(&model("unet_sim.onnx")), "tract", &[]);
    let q = label_with(&dir, &int8, "tract", &[]);
    let (pixels, flags) = agreement(&float, &q);
    eprintln!("tract, int8 against float32: pixels {pixels:.4}, flags {flags:.4}");
    assert!(
        pixels >= 0.997 && flags >= 0.97,
        "pixels {pixels:.4}, flags {flags:.4}"
    );
    // A model quantized already is refused, and nothing is written.
    let again = dir.join("again.onnx");
    let run = harl(&[
        "quantize",
        "--model",
        int8.to_str().unwrap(),
        "--calibrate",
        fixture("sim_low_full.mcap").to_str().unwrap(),
        "-o",
        again.to_str().unwrap(),
    ]);
    assert_eq!(run.status.code(), Some(2), "{}", stderr(&run));
    assert!(
        stderr(&run).contains("already quantized"),
        "{}",
        stderr(&run)
    );
    assert!(!again.exists());
}

#[cfg(feature = "onnxruntime")]
#[test]
fn quantized_model_runs_in_onnxruntime_as_in_tract() {
    let Some(lib) = std::env::var_os("ORT_DYLIB_PATH") else {
        eprintln!(
            "quantized_model_runs_in_onnxruntime_as_in_tract: ORT_DYLIB_PATH is not set: the onnxruntime engine is not tested"
        );
        return;
    };
    let lib = lib.to_str().unwrap().to_string();
    let dir = scratch("quantize-ort");
    let int8 = quantized(&dir, &["--method", "minmax"]);
    let ort = ["--ort-lib", lib.as_str()];
    let float = label_with(
        &dir,
        Path::new(&model("unet_sim.onnx")),
        "onnxruntime",
        &ort,
    );
    let q = label_with(&dir, &int8, "onnxruntime", &ort);
    let (pixels, flags) = agreement(&float, &q);
    eprintln!("onnxruntime, int8 against float32: pixels {pixels:.4}, flags {flags:.4}");
    // Measured on the AMD EPYC (Zen 1): pixels 0.9987, flags 0.9674 (178 of 184 frames);
    // the shipped model's pedestrian bias puts more far pedestrians at the 12-pixel edge
    // of a blob, where a pixel moves the flag (the same network without the bias: 0.9891,
    // 182 of 184; the 8,000-step model shipped before: 0.9946).
    assert!(
        pixels >= 0.997 && flags >= 0.96,
        "pixels {pixels:.4}, flags {flags:.4}"
    );
    // The two engines' int8 kernels round differently, but label alike.
    let in_tract = label_with(&dir, &int8, "tract", &[]);
    let (pixels, _) = agreement(&in_tract, &q);
    eprintln!("int8, tract against onnxruntime: pixels {pixels:.4}");
    assert!(pixels >= 0.995, "tract against onnxruntime: {pixels:.4}");
}

#[test]
fn quantize_model_refuses_bad_inputs_with_one_line() {
    let dir = scratch("quantize-bad");
    let out = dir.join("int8.onnx");
    let o = out.to_str().unwrap();
    let sim = fixture("sim_low_full.mcap");
    // A log without camera frames: harl's own channels only.
    let sidecar = dir.join("labels-only.mcap");
    label_ok(
        fixture("crossing.mcap").to_str().unwrap(),
        sidecar.to_str().unwrap(),
        &["--sidecar"],
    );
    let cases: [(Vec<String>, i32, &str); 4] = [
        (
            vec![model("unet_sim.onnx"), sidecar.to_str().unwrap().into()],
            3,
            "expected camera frames on /camera/image to calibrate with, found none",
        ),
        (
            vec![model("not_onnx.onnx"), sim.to_str().unwrap().into()],
            2,
            "not_onnx.onnx: expected an ONNX model",
        ),
        (
            vec![model("bad_classes21.onnx"), sim.to_str().unwrap().into()],
            2,
            "bad_classes21.onnx: expected output [N, 28, 224, 224]",
        ),
        (
            vec![
                model("unet_sim.onnx"),
                dir.join("absent.mcap").to_str().unwrap().into(),
            ],
            3,
            "absent.mcap",
        ),
    ];
    for (files, code, message) in &cases {
        let run = harl(&[
            "quantize",
            "--model",
            &files[0],
            "--calibrate",
            &files[1],
            "-o",
            o,
        ]);
        assert_eq!(
            run.status.code(),
            Some(*code),
            "{files:?}: {}",
            stderr(&run)
        );
        let err = stderr(&run);
        assert!(err.contains(message), "{files:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
        assert!(!out.exists(), "{files:?} left {o}");
    }
    // Bad flags on good inputs: exit 2, nothing written.
    let shipped = model("unet_sim.onnx");
    for (flag, value, message) in [
        ("--percentile", "20", "expected a percentage above 50"),
        ("--threads", "0", "--threads must be at least 1"),
    ] {
        let run = harl(&[
            "quantize",
            "--model",
            &shipped,
            "--calibrate",
            sim.to_str().unwrap(),
            "-o",
            o,
            flag,
            value,
        ]);
        assert_fails(&run, 2, message);
    }
    assert!(!out.exists());
}
