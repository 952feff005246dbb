//! `harl bench`: ground-truth labelling throughput (frames/s) and peak memory on
//! generated logs of two lengths, each run in its own `harl label` process on one
//! thread, side by side with the Python peer (`tools/peer_label.py`: the public `mcap`
//! reader with numpy and scipy applying the same rules) on the same files in the same
//! run: the full copy-through (chunks copied verbatim), the sidecar, the full copy with
//! every chunk re-written (`copy_chunks = false`), a plain file copy (as `cp`), and the
//! same scene as a ROS 2 recording (CDR) labelled with the ros2 preset.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::config::Config;
use crate::error::Error;
use crate::pipeline::Report;

/// Peak resident memory of this process (VmHWM), where the OS tells it.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The run summary `harl label --summary-json` writes; `model_load_s` is the time
/// spent loading and optimising the model (part of `seconds`).
pub fn report_json(report: &Report, seconds: f64, model_load_s: Option<f64>) -> String {
    let value = serde_json::json!({
        "frames": report.frames,
        "labelled": report.labelled,
        "unsafe_frames": report.unsafe_frames,
        "skipped": report.skipped,
        "copied_messages": report.copied_messages,
        "undecodable_messages": report.undecodable,
        "stopped_early": report.stopped_early,
        "reward_min": report.reward_min,
        "reward_max": report.reward_max,
        "reward_mean": if report.labelled > 0 { report.reward_sum / report.labelled as f64 } else { 0.0 },
        "seconds": seconds,
        "frames_per_s": report.frames as f64 / seconds.max(1e-9),
        "model_load_seconds": model_load_s,
        "peak_rss_bytes": peak_rss_bytes(),
    });
    format!("{value}\n")
}

/// Flags of `harl bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Frames of the shorter log (10 Hz); the longer one has `--scale` times as many.
    #[arg(long, default_value_t = 2_000)]
    pub frames: u64,
    /// How much longer the second log is.
    #[arg(long, default_value_t = 10)]
    pub scale: u64,
    /// Where the logs are generated (kept for reruns).
    #[arg(long, default_value = "target/bench")]
    pub dir: PathBuf,
    /// The Python peer to run beside harl; skipped when the file is absent.
    #[arg(long, default_value = "tools/peer_label.py")]
    pub peer: PathBuf,
    /// Python interpreter for the peer.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Runs of each measurement; the best is reported.
    #[arg(long, default_value_t = 3)]
    pub runs: u32,
    /// Benchmark model labelling with this ONNX model instead (frames default to 100).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Inference threads for --model (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// The onnxruntime shared library for the model benchmark (default: ORT_DYLIB_PATH,
    /// else the onnxruntime wheel of python3 on PATH).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// With --model: compare it with this int8 version of it (`harl quantize`) side by
    /// side, on each engine.
    #[arg(long, requires = "model")]
    pub quantized: Option<PathBuf>,
    /// With --quantized: the log to label (default: a generated one of --frames frames).
    #[arg(long, requires = "quantized")]
    pub log: Option<PathBuf>,
}

impl BenchArgs {
    /// Frames of the model benchmark: `--frames`, or 100 when it was left at the
    /// ground-truth benchmark's default.
    pub(crate) fn model_frames(&self) -> u64 {
        if self.frames == 2_000 {
            100
        } else {
            self.frames
        }
    }

    /// Inference threads of the model benchmark (default: the cores).
    pub(crate) fn model_threads(&self) -> usize {
        self.threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from))
    }

    /// The generated fleet log (no semantic maps) of [`BenchArgs::model_frames`] frames
    /// under `--dir`, written once and kept for reruns.
    pub(crate) fn fleet_log(&self) -> Result<PathBuf, Error> {
        let frames = self.model_frames();
        let log = self.dir.join(format!("synth-fleet-{frames}.mcap"));
        if !log.exists() {
            crate::synth::write_file(&log, frames, 1, false)?;
        }
        Ok(log)
    }
}

#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Measure {
    frames: u64,
    pub(crate) fps: f64,
    rss_mib: f64,
    seconds: f64,
}

impl Measure {
    /// Frames, frames/s and peak memory of a `--summary-json` summary.
    fn of_summary(v: &serde_json::Value) -> Self {
        Self {
            frames: v["frames"].as_u64().unwrap_or(0),
            fps: v["frames_per_s"].as_f64().unwrap_or(0.0),
            rss_mib: v["peak_rss_bytes"].as_f64().unwrap_or(0.0) / (1 << 20) as f64,
            seconds: v["seconds"].as_f64().unwrap_or(0.0),
        }
    }
}

/// The best of `runs` copies of `log` to `out` (as `cp` does: read, write, close), in
/// MB/s of the file's size.
fn measure_copy(log: &Path, out: &Path, runs: u32) -> Result<f64, Error> {
    let size = std::fs::metadata(log).map(|m| m.len()).unwrap_or(0) as f64;
    let mut best: f64 = 0.0;
    for _ in 0..runs.max(1) {
        let _ = std::fs::remove_file(out);
        let start = std::time::Instant::now();
        std::fs::copy(log, out).map_err(|e| Error::Write {
            file: out.display().to_string(),
            message: e.to_string(),
        })?;
        best = best.max(size / 1e6 / start.elapsed().as_secs_f64().max(1e-9));
    }
    let _ = std::fs::remove_file(out);
    Ok(best)
}

/// `harl label LOG -o OUT --quiet EXTRA...` in its own process; its `--summary-json`.
fn run_label(
    log: &Path,
    out: &Path,
    extra: &[&std::ffi::OsStr],
) -> Result<serde_json::Value, Error> {
    let exe = std::env::current_exe()
        .map_err(|e| Error::Usage(format!("cannot find harl itself: {e}")))?;
    let json = out.with_extension("summary.json");
    let status = Command::new(&exe)
        .arg("label")
        .arg(log)
        .arg("-o")
        .arg(out)
        .arg("--quiet")
        .arg("--summary-json")
        .arg(&json)
        .args(extra)
        .status()
        .map_err(|e| Error::Usage(format!("cannot run harl label: {e}")))?;
    if !status.success() {
        return Err(Error::Usage(format!(
            "harl label {} failed: {status}",
            log.display()
        )));
    }
    let text = std::fs::read_to_string(&json).unwrap_or_default();
    Ok(serde_json::from_str(&text).unwrap_or_default())
}

/// The best of `runs` runs of `harl label LOG -o OUT` on one thread (with `--sidecar`,
/// with a configuration file).
fn measure_harl_with(
    log: &Path,
    out: &Path,
    sidecar: bool,
    config: Option<&Path>,
    runs: u32,
) -> Result<Measure, Error> {
    let mut extra: Vec<&std::ffi::OsStr> = vec!["--threads".as_ref(), "1".as_ref()];
    if sidecar {
        extra.push("--sidecar".as_ref());
    }
    if let Some(config) = config {
        extra.push("--config".as_ref());
        extra.push(config.as_os_str());
    }
    let mut best = Measure::default();
    for _ in 0..runs {
        let m = Measure::of_summary(&run_label(log, out, &extra)?);
        if m.fps > best.fps {
            best = m;
        }
    }
    Ok(best)
}

fn measure_peer(args: &BenchArgs, log: &Path) -> Option<Measure> {
    let mut best: Option<Measure> = None;
    for _ in 0..args.runs {
        let out = Command::new(&args.python)
            .arg(&args.peer)
            .arg(log)
            .output()
            .ok()?;
        if !out.status.success() {
            eprintln!(
                "harl bench: the peer failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
            return None;
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let v: serde_json::Value = serde_json::from_str(text.lines().last().unwrap_or("")).ok()?;
        let m = Measure {
            frames: v["frames"].as_u64().unwrap_or(0),
            fps: v["frames_per_s"].as_f64().unwrap_or(0.0),
            rss_mib: v["peak_rss_mib"].as_f64().unwrap_or(0.0),
            seconds: v["seconds"].as_f64().unwrap_or(0.0),
        };
        if best.is_none_or(|b| m.fps > b.fps) {
            best = Some(m);
        }
    }
    best
}

/// Bare inference: `workers` threads, each with its own session, `runs` runs of `input`
/// in all (after one untimed run each); returns runs per second.
pub(crate) fn bare_inference(
    engine: &dyn crate::segment::engine::Engine,
    input: &[f32],
    workers: usize,
    runs: usize,
) -> Result<f64, Error> {
    let sessions = (0..workers)
        .map(|_| engine.session())
        .collect::<Result<Vec<_>, _>>()?;
    let ready = std::sync::Barrier::new(workers + 1);
    let seconds = std::thread::scope(|scope| {
        let handles: Vec<_> = sessions
            .into_iter()
            .enumerate()
            .map(|(i, mut session)| {
                let share = runs / workers + usize::from(i < runs % workers);
                let ready = &ready;
                std::thread::Builder::new()
                    .name(format!("harl-bench-{i}"))
                    .spawn_scoped(scope, move || {
                        let warm = session.run(input, &mut |_| ());
                        ready.wait();
                        warm.and_then(|()| {
                            (0..share).try_for_each(|_| session.run(input, &mut |_| ()))
                        })
                    })
            })
            .collect::<Result<_, _>>()
            .map_err(|e| Error::Usage(format!("cannot start a bench thread: {e}")))?;
        ready.wait();
        let start = std::time::Instant::now();
        for h in handles {
            h.join()
                .map_err(|_| Error::Usage("a bench thread panicked".into()))?
                .map_err(|m| Error::Usage(format!("inference failed: {m}")))?;
        }
        Ok::<f64, Error>(start.elapsed().as_secs_f64())
    })?;
    Ok(runs as f64 / seconds)
}

/// `harl label --model` end to end, in its own process; `load_s` is the model loading
/// part of the wall time.
pub(crate) fn label_with_model(
    log: &Path,
    out: &Path,
    model: &Path,
    engine: &str,
    threads: usize,
    ort_lib: Option<&Path>,
) -> Result<(Measure, f64), Error> {
    let t = threads.to_string();
    let mut flags: Vec<&std::ffi::OsStr> = vec![
        "--write-semantic".as_ref(),
        "--prefer-model".as_ref(),
        "--engine".as_ref(),
        engine.as_ref(),
        "--threads".as_ref(),
        t.as_ref(),
        "--model".as_ref(),
        model.as_os_str(),
    ];
    if let Some(lib) = ort_lib {
        flags.extend(["--ort-lib".as_ref(), lib.as_os_str()]);
    }
    let v = run_label(log, out, &flags)?;
    Ok((
        Measure::of_summary(&v),
        v["model_load_seconds"].as_f64().unwrap_or(0.0),
    ))
}

/// Runs `tools/ort_peer.py` with `script_args` (and `envs`); its last stdout line as JSON.
fn python_json(
    args: &BenchArgs,
    script_args: &[&std::ffi::OsStr],
    envs: &[(&str, String)],
) -> Option<serde_json::Value> {
    let script = args.peer.with_file_name("ort_peer.py");
    let out = Command::new(&args.python)
        .arg(&script)
        .args(script_args)
        .envs(envs.iter().map(|(k, v)| (k, v)))
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!(
            "harl bench: {} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
        return None;
    }
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.lines().last().unwrap_or("")).ok()
}

/// One line of the model table.
fn row(what: &str, fps: f64, note: &str) {
    println!("{what:<52} {fps:>9.2}   {note}");
}

/// One end-to-end run: frames/s over the wall time, and over the time after the model
/// was loaded, each against `bare`.
fn e2e_row(what: &str, (m, load_s): (Measure, f64), bare: f64) -> f64 {
    let wall = m.frames as f64 / m.fps.max(1e-9);
    let after = m.frames as f64 / (wall - load_s).max(1e-9);
    row(
        what,
        m.fps,
        &format!(
            "{:.0}% of bare; {after:.2} ({:.0}%) after the {load_s:.2} s model load; peak {:.0} MiB",
            100.0 * m.fps / bare,
            100.0 * after / bare,
            m.rss_mib
        ),
    );
    m.fps
}

/// Model labelling end to end next to bare inference (tract, onnxruntime) on the same
/// ONNX file and thread count, tract's other ways of threading and batching, the
/// argmax agreement with onnxruntime, and the machine's float32 ceiling.
fn run_model(args: &BenchArgs, model: &Path) -> Result<(), Error> {
    use crate::segment::engine::{EngineKind, load};
    let threads = args.model_threads();
    let frames = args.model_frames();
    let config = Config::default();
    let log = args.fleet_log()?;
    let input = {
        let grey = crate::segment::preprocess::Grey {
            width: 224,
            height: 224,
            data: crate::synth::scene(30, 0),
        };
        crate::segment::preprocess::normalised_input(&grey, 224, &config.model)
    };
    let t = threads.to_string();
    let blas = [
        ("OPENBLAS_NUM_THREADS", t.clone()),
        ("OMP_NUM_THREADS", t.clone()),
    ];
    let cost = python_json(args, &["cost".as_ref(), model.as_os_str()], &blas);
    let gflop = cost
        .as_ref()
        .and_then(|c| c["gflop_per_frame"].as_f64())
        .unwrap_or(0.0);
    println!(
        "model {} ({} parameters, {gflop:.2} GFLOP a frame), {frames} frames of 224x224, {threads} threads",
        model.display(),
        cost.as_ref()
            .and_then(|c| c["parameters"].as_u64())
            .map_or("?".into(), |p| p.to_string()),
    );
    println!("{:<52} {:>9}", "", "frames/s");
    let tract = load(EngineKind::Tract, model, &config, None)?.engine;
    let bare = bare_inference(tract.as_ref(), &input, threads, frames as usize)?;
    row(
        &format!("tract bare, {threads} single-threaded states, batch 1"),
        bare,
        "",
    );
    #[cfg(feature = "tract-multithread")]
    {
        crate::segment::tract::set_matmul_threads(threads);
        let one = bare_inference(tract.as_ref(), &input, 1, frames as usize);
        crate::segment::tract::set_matmul_threads(1);
        row(
            &format!("tract bare, 1 state, {threads}-thread matmul, batch 1"),
            one?,
            "",
        );
    }
    #[cfg(not(feature = "tract-multithread"))]
    println!("(tract's multithreaded matmul: build with --features tract-multithread)");
    let file = crate::segment::engine::read_model(model)?;
    for batch in [2usize, 4] {
        let engine =
            crate::segment::tract::TractEngine::load_batched(model, &file.bytes, &config, batch)?;
        let many = input.repeat(batch);
        let runs = (frames as usize / batch).max(threads);
        let fps = batch as f64 * bare_inference(&engine, &many, threads, runs)?;
        row(
            &format!("tract bare, {threads} single-threaded states, batch {batch}"),
            fps,
            "",
        );
    }
    let out = args.dir.join("model-tract.mcap");
    let tract_e2e = e2e_row(
        "harl label --engine tract (end to end)",
        label_with_model(&log, &out, model, "tract", threads, None)?,
        bare,
    );
    let mut best = tract_e2e;
    let mut labelled = vec![("tract", out)];
    let ort_lib = crate::segment::engine::find_ort_library(args.ort_lib.as_deref());
    if let (true, Some(lib)) = (cfg!(feature = "onnxruntime"), &ort_lib) {
        println!("(onnxruntime: {} from {})", lib.path.display(), lib.source);
        let ort = load(EngineKind::Onnxruntime, model, &config, Some(&lib.path))?.engine;
        let bare = bare_inference(ort.as_ref(), &input, threads, frames as usize)?;
        row(
            &format!("onnxruntime via harl bare, {threads} one-thread sessions"),
            bare,
            "",
        );
        let out = args.dir.join("model-ort.mcap");
        best = best.max(e2e_row(
            "harl label --engine onnxruntime (end to end)",
            label_with_model(&log, &out, model, "onnxruntime", threads, Some(&lib.path))?,
            bare,
        ));
        labelled.push(("onnxruntime", out));
    } else {
        println!(
            "(onnxruntime engine: not measured; it needs the onnxruntime feature (default) and its library: --ort-lib, ORT_DYLIB_PATH or the onnxruntime wheel)"
        );
    }
    let n = frames.to_string();
    for sessions in [1, threads] {
        let k = sessions.to_string();
        let py = python_json(
            args,
            &[
                "bench".as_ref(),
                model.as_os_str(),
                "--threads".as_ref(),
                t.as_ref(),
                "--frames".as_ref(),
                n.as_ref(),
                "--sessions".as_ref(),
                k.as_ref(),
            ],
            &[],
        );
        if let Some(v) = py {
            let what = if sessions == 1 {
                format!("onnxruntime (Python) bare, 1 session of {threads} threads")
            } else {
                format!("onnxruntime (Python) bare, {sessions} one-thread sessions")
            };
            row(&what, v["frames_per_s"].as_f64().unwrap_or(0.0), "");
        }
        if threads == 1 {
            break;
        }
    }
    for (engine, out) in &labelled {
        let agree = python_json(
            args,
            &[
                "agree".as_ref(),
                model.as_os_str(),
                log.as_os_str(),
                out.as_os_str(),
            ],
            &[],
        );
        if let Some(v) = agree {
            println!(
                "argmax agreement, harl ({engine}) vs onnxruntime: {:.5} of {} pixels",
                v["agreement"].as_f64().unwrap_or(0.0),
                v["pixels"].as_u64().unwrap_or(0)
            );
        }
    }
    if let Some(gemm) = cost.as_ref().and_then(|c| c["gemm_gflop_per_s"].as_f64()) {
        println!(
            "float32 ceiling: numpy's best matrix product on {threads} threads {gemm:.1} GFLOP/s = {:.2} frames/s of this model",
            gemm / gflop.max(1e-9)
        );
    }
    println!(
        "best end to end {best:.2} frames/s = {:.2}x the paper's ~12 frames/s (22,101 frames in half an hour on a GPU)",
        best / 12.0
    );
    Ok(())
}

/// Runs the benchmark and prints a table.
pub fn run(args: &BenchArgs) -> Result<(), Error> {
    if let Some(model) = &args.model {
        std::fs::create_dir_all(&args.dir).map_err(|e| Error::Write {
            file: args.dir.display().to_string(),
            message: e.to_string(),
        })?;
        if let Some(int8) = &args.quantized {
            let log = match &args.log {
                Some(log) => log.clone(),
                None => args.fleet_log()?,
            };
            return crate::quantize::bench::run(args, model, int8, &log);
        }
        return run_model(args, model);
    }
    std::fs::create_dir_all(&args.dir).map_err(|e| Error::Write {
        file: args.dir.display().to_string(),
        message: e.to_string(),
    })?;
    let peer = args.peer.exists();
    if !peer {
        eprintln!(
            "harl bench: {} not found: the peer is skipped",
            args.peer.display()
        );
    }
    // The same scene as a ROS 2 recording, labelled with the ros2 preset.
    let ros2_config = args.dir.join("ros2.toml");
    std::fs::write(
        &ros2_config,
        Config::preset(crate::config::Preset::Ros2).to_toml(),
    )
    .map_err(|e| Error::Write {
        file: ros2_config.display().to_string(),
        message: e.to_string(),
    })?;
    let rewrite_config = args.dir.join("rewrite.toml");
    let mut rewrite = Config::default();
    rewrite.output.copy_chunks = false;
    std::fs::write(&rewrite_config, rewrite.to_toml()).map_err(|e| Error::Write {
        file: rewrite_config.display().to_string(),
        message: e.to_string(),
    })?;
    let columns = [
        "frames",
        "harl fps",
        "MiB",
        "sidecar fps",
        "MiB",
        "full/side",
        "rewrite fps",
        "peer fps",
        "MiB",
        "speedup",
        "harl MB/s",
        "cp MB/s",
        "cp/harl",
        "ros2 fps",
        "ros2/pb",
    ];
    let row = |cells: &[String]| {
        let line: Vec<String> = cells
            .iter()
            .zip(columns)
            .map(|(c, h)| format!("{c:>w$}", w = h.len().max(6)))
            .collect();
        println!("{}", line.join("  "));
    };
    row(&columns.map(str::to_string));
    for frames in [args.frames, args.frames * args.scale] {
        let log = args.dir.join(format!("synth-{frames}.mcap"));
        if !log.exists() {
            eprintln!("harl bench: generating {}", log.display());
            crate::synth::write_file(&log, frames, 1, true)?;
        }
        let ros2_log = args.dir.join(format!("synth-{frames}.ros2.mcap"));
        if !ros2_log.exists() {
            eprintln!("harl bench: generating {}", ros2_log.display());
            crate::synth::write_file_as(&ros2_log, frames, 1, true, crate::synth::Format::Ros2)?;
        }
        let out = args.dir.join(format!("synth-{frames}.labelled.mcap"));
        // Interleaved: each run measures every variant once, so a slow spell of a
        // noisy machine falls on all of them, not on one.
        let side_out = args.dir.join(format!("synth-{frames}.sidecar.mcap"));
        let rewrite_out = args.dir.join(format!("synth-{frames}.rewrite.mcap"));
        let ros2_out = args.dir.join(format!("synth-{frames}.ros2.labelled.mcap"));
        let variants: [(&Path, &Path, bool, Option<&Path>); 4] = [
            (&log, &out, false, None),
            (&log, &side_out, true, None),
            (&log, &rewrite_out, false, Some(&rewrite_config)),
            (&ros2_log, &ros2_out, false, Some(&ros2_config)),
        ];
        let mut best = [Measure::default(); 4];
        for _ in 0..args.runs.max(1) {
            for (b, &(input, output, sidecar, config)) in best.iter_mut().zip(&variants) {
                let m = measure_harl_with(input, output, sidecar, config, 1)?;
                if m.fps > b.fps {
                    *b = m;
                }
            }
        }
        let [full, side, rewritten, ros2] = best;
        let cp = measure_copy(
            &log,
            &args.dir.join(format!("synth-{frames}.copy.mcap")),
            args.runs,
        )?;
        let size_mb = std::fs::metadata(&log).map(|m| m.len()).unwrap_or(0) as f64 / 1e6;
        let harl_mbs = size_mb / full.seconds.max(1e-9);
        let p = if peer { measure_peer(args, &log) } else { None };
        let (pf, pm, speedup) = match p {
            Some(p) => (
                format!("{:.0}", p.fps),
                format!("{:.1}", p.rss_mib),
                format!("{:.1}x", full.fps / p.fps),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        row(&[
            full.frames.to_string(),
            format!("{:.0}", full.fps),
            format!("{:.1}", full.rss_mib),
            format!("{:.0}", side.fps),
            format!("{:.1}", side.rss_mib),
            format!("{:.2}x", full.fps / side.fps),
            format!("{:.0}", rewritten.fps),
            pf,
            pm,
            speedup,
            format!("{harl_mbs:.0}"),
            format!("{cp:.0}"),
            format!("{:.1}x", cp / harl_mbs.max(1e-9)),
            format!("{:.0}", ros2.fps),
            format!("{:.2}x", ros2.fps / full.fps),
        ]);
    }
    Ok(())
}
