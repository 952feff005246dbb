//! `harl`: the labeller and its tools. Parses flags, sets up logging and progress, calls
//! the library, maps errors to exit statuses (0 ok, 1 output failure, 2 usage or
//! configuration, 3 bad input, 75 transient).

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use clap::{Parser, Subcommand};
use harl::pipeline::{LabelOptions, Progress, Quiet, Report};
use harl::{Config, Error, ErrorKind};

#[derive(Parser)]
#[command(
    name = "harl",
    version,
    about = "Human-Aligned Reward Labelling for MCAP driving logs"
)]
struct Cli {
    /// More log output on stderr (-v info, -vv debug, -vvv trace).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Label every camera frame of a log with a reward.
    Label(LabelArgs),
    /// Print a full configuration as TOML (the default, or a preset's).
    Config {
        /// paper: the default configuration; ros2: the usual ROS 2 topics and fields.
        #[arg(long, value_enum, default_value = "paper")]
        preset: harl::config::Preset,
    },
    /// Show a log's channels, counts and time range (and label statistics).
    Inspect {
        /// The MCAP log, or - for stdin.
        file: String,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Measure labelling throughput and peak memory on generated logs.
    Bench(harl::bench::BenchArgs),
    /// Write a synthetic log with the default topics (for trying harl and benchmarks).
    Synth {
        /// Output file.
        #[arg(short, long)]
        output: PathBuf,
        /// Camera frames (10 Hz).
        #[arg(long, default_value_t = 600)]
        frames: u64,
        /// Seed of the scene's variety.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Leave out the semantic channel (a log for `harl label --model`).
        #[arg(long)]
        no_semantic: bool,
        /// Write a ROS 2 recording (CDR, the topics of `harl config --preset ros2`).
        #[arg(long)]
        ros2: bool,
    },
    /// Turn a dataset's recordings into a log `harl label` takes (INTERFACE.md topics).
    Import {
        #[command(subcommand)]
        dataset: harl::import::Dataset,
    },
    /// Simulate the occluded-crossing scenario into a log `harl label` takes.
    Simulate(SimulateArgs),
    /// Label logs over HTTP: POST /v1/label streams the labelled log back.
    Serve(ServeArgs),
    /// Label every recording that lands under SRC into DST, once each.
    Watch(WatchArgs),
    /// Measure c_t and the reward of a labelled simulator log against the simulator's truth.
    Quality {
        /// The simulator's log (`harl simulate`), with /sim/actors and /sim/episode.
        sim: PathBuf,
        /// `harl label`'s output for it (may be the same file's labelled copy).
        labelled: PathBuf,
        /// A TOML file: `[quality]` defines "needs yielding", `[topics] reward` the labels.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Also write the figures, per setting and per episode, as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Compare harl's unsafe flag with human safe / unsafe judgments of the same frames.
    Compare(CompareArgs),
    /// Write one self-contained HTML page that shows what harl decided over labelled logs.
    Report(ReportArgs),
    /// Label one shard of a manifest's inputs (Kubernetes Indexed Jobs, AWS Batch arrays);
    /// `harl batch report PREFIX` merges the shards' reports.
    Batch(BatchArgs),
    /// Make a float UNet a static int8 (QDQ) model, calibrated on the frames of logs.
    Quantize(QuantizeArgs),
    /// Bias a UNet's pedestrian logit so that its unsafe flags match the ground truth's
    /// on logs with ground-truth maps (the least bias reaching --recall, or the best
    /// agreement), and write the model with that bias.
    Calibrate(CalibrateArgs),
}

#[derive(clap::Args)]
struct CalibrateArgs {
    /// The float32 ONNX model (harl's model contract).
    #[arg(long)]
    model: PathBuf,
    /// Logs with ground-truth maps (harl simulate, harl import a2d2), not the ones the
    /// model trained on.
    #[arg(long, required = true, num_args = 1..)]
    logs: Vec<PathBuf>,
    /// The model to write, with the chosen bias.
    #[arg(short, long)]
    output: PathBuf,
    /// Biases to try on the pedestrian logit, comma-separated (default 0 to 3 in steps
    /// of 0.25).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    biases: Vec<f64>,
    /// Take the least bias whose recall of the truth's unsafe frames reaches this share
    /// (0 to 1); without it, the bias of the highest agreement.
    #[arg(long, value_parser = share)]
    recall: Option<f64>,
    /// Every bias's figures as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Inference sessions side by side (default: the cores).
    #[arg(long)]
    threads: Option<usize>,
    /// The inference engine (as for `harl label`).
    #[arg(long, value_enum, default_value = "auto")]
    engine: harl::segment::engine::EngineKind,
    /// The onnxruntime shared library (as for `harl label`).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    /// A TOML file overriding any default (the risk tracker's settings decide the flags).
    #[arg(long)]
    config: Option<PathBuf>,
    /// No progress bar and no summary.
    #[arg(long, short)]
    quiet: bool,
}

fn share(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("expected a share from 0 to 1, found {s}")),
    }
}

#[derive(clap::Args)]
struct QuantizeArgs {
    /// The float32 ONNX model (harl's model contract).
    #[arg(long)]
    model: PathBuf,
    /// Logs whose camera frames calibrate the activations' ranges.
    #[arg(long, required = true, num_args = 1..)]
    calibrate: Vec<PathBuf>,
    /// The int8 model to write.
    #[arg(short, long)]
    output: PathBuf,
    /// How each activation's range is chosen: minmax (all values seen), percentile
    /// (`--percentile` quantiles), entropy (the clipping of least KL divergence).
    #[arg(long, value_enum, default_value = "percentile")]
    method: harl::quantize::calibrate::Method,
    /// The quantile for `--method percentile`, in percent.
    #[arg(long, default_value_t = 99.999, value_parser = percent)]
    percentile: f64,
    /// Calibration frames, spread evenly over the logs.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..))]
    frames: u64,
    /// Threads (default: the cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Activations (tensor names of the float model) to leave float, comma-separated.
    #[arg(long, value_delimiter = ',')]
    keep_float: Vec<String>,
    /// The weights' levels: reduced ([-63, 63], right on every processor) or full
    /// ([-127, 127], for processors with VNNI or AMX, ARM, or tract alone: on other x86
    /// processors onnxruntime's int8 kernels overflow with full-range weights).
    #[arg(long, value_enum, default_value = "reduced")]
    weights: harl::quantize::qdq::WeightRange,
    /// A TOML file naming the camera topic and the model's preprocessing.
    #[arg(long)]
    config: Option<PathBuf>,
    /// No progress bar and no summary line.
    #[arg(long, short)]
    quiet: bool,
}

fn percent(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(p) if p > 50.0 && p <= 100.0 => Ok(p),
        _ => Err(format!(
            "expected a percentage above 50 and at most 100, found {s}"
        )),
    }
}

#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct BatchArgs {
    #[command(subcommand)]
    command: Option<BatchCommand>,
    /// A file or object with one input a line: a path, a file:// or object URL
    /// (s3://, gs://, az://), or a directory or prefix ending in / (every *.mcap under it).
    #[arg(long, required = true)]
    manifest: Option<String>,
    /// The output prefix, a directory or an object prefix: PREFIX/NAME.labelled.mcap,
    /// PREFIX/_reports/shard-I-of-N.json.
    #[arg(long, required = true)]
    out: Option<String>,
    /// This shard (default: JOB_COMPLETION_INDEX, else AWS_BATCH_JOB_ARRAY_INDEX, else 0).
    #[arg(long)]
    shard_index: Option<u64>,
    /// The number of shards (default: HARL_SHARD_COUNT, else AWS_BATCH_JOB_ARRAY_SIZE, else 1).
    #[arg(long)]
    shard_count: Option<u64>,
    #[command(flatten)]
    setup: Setup,
    /// Threads for inference (default: the cores).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(clap::Subcommand)]
enum BatchCommand {
    /// Merge the shard reports under PREFIX/_reports into one table.
    Report {
        /// The batch run's output prefix (a directory or an object prefix).
        prefix: String,
        /// Also write the merged report as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
struct ReportArgs {
    /// `harl label` outputs.
    #[arg(required = true)]
    logs: Vec<PathBuf>,
    /// The HTML file to write.
    #[arg(short, long)]
    output: PathBuf,
    /// A TOML file naming the topics (`[topics]`) and classes.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Episodes per log drawn over time (collisions first).
    #[arg(long, default_value_t = 6)]
    episodes: usize,
    /// Frames where c_t flips shown per log, sampled uniformly.
    #[arg(long, default_value_t = 12)]
    thumbnails: usize,
    /// Frames sampled for the state views, over all logs.
    #[arg(long, default_value_t = 1500)]
    sample: usize,
    /// The samplers' seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Human judgments (as `harl compare --human`): each log whose frames a file judges
    /// gets the comparison and its disagreeing frames (a file keyed by frame index goes
    /// with the first log).
    #[arg(long)]
    human: Vec<PathBuf>,
}

#[derive(clap::Args)]
struct CompareArgs {
    /// `harl label`'s output (or its sidecar).
    labelled: PathBuf,
    /// An annotator's judgments: CSV with a header `log_time_ns,unsafe` (or `frame,unsafe`,
    /// frame = index among the labelled frames), or the same as a JSON list of objects.
    /// Repeat for several annotators.
    #[arg(long, required = true)]
    human: Vec<PathBuf>,
    /// Also write the figures and every disagreeing frame as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// A TOML file whose `[topics] reward` names the label channel.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Bootstrap resamples for the 95% intervals (0: none).
    #[arg(long, default_value_t = 2000)]
    bootstrap: usize,
    /// Consecutive labelled frames resampled together (frames close in time are not
    /// independent).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    block_frames: u64,
    /// The bootstrap's seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Disagreeing frames shown in the table.
    #[arg(long, default_value_t = 20)]
    list: usize,
}

#[derive(clap::Args)]
struct WatchArgs {
    /// Directory or object prefix where recordings land (searched recursively for
    /// *.mcap).
    src: String,
    /// Directory or object prefix for the labelled logs (NAME.labelled.mcap, same
    /// subdirectories).
    dst: String,
    /// Seconds between listings; a file is taken once it has not changed for one.
    #[arg(long, default_value_t = 5.0)]
    interval: f64,
    /// Label what is there (once it stops growing) and exit.
    #[arg(long)]
    once: bool,
    #[command(flatten)]
    setup: Setup,
    /// Threads for inference (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

/// The configuration and model of a long-running command (`serve`, `watch`).
#[derive(clap::Args)]
struct Setup {
    /// A TOML file overriding any default (see `harl config`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// A ResNet18-UNet in ONNX, loaded once: segments frames of logs without maps.
    #[arg(long)]
    model: Option<PathBuf>,
    /// The inference engine for --model (as for `harl label`).
    #[arg(long, value_enum, default_value = "auto")]
    engine: harl::segment::engine::EngineKind,
    /// The onnxruntime shared library (as for `harl label`).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
}

impl Setup {
    /// The configuration and the source of maps (the model loaded, `workers` threads),
    /// with the engine chosen.
    fn load(
        &self,
        workers: usize,
    ) -> Result<(Config, harl::segment::Source, Option<String>), Error> {
        let config = config_of(self.config.as_deref())?;
        let Some(path) = &self.model else {
            return Ok((config, harl::segment::Source::GroundTruth, None));
        };
        let (source, choice) = load_model(
            path,
            self.engine,
            self.ort_lib.as_deref(),
            &config,
            workers,
            false,
        )?;
        Ok((config, source, Some(choice)))
    }
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Address to listen on (port 0: any free port, printed on stderr).
    #[arg(long, default_value = "127.0.0.1:8080")]
    listen: std::net::SocketAddr,
    #[command(flatten)]
    setup: Setup,
    /// Labelling requests at once (default: the cores).
    #[arg(long)]
    max_concurrent: Option<usize>,
    /// Requests that may wait for a free slot beyond --max-concurrent (default 0: a
    /// request past the limit gets 503 with Retry-After at once).
    #[arg(long, default_value_t = 0)]
    queue: usize,
    /// Largest request body, MiB.
    #[arg(long, default_value_t = 65_536)]
    max_body_mib: u64,
    /// Drop a request whose body sends nothing for this many seconds.
    #[arg(long, default_value_t = 60.0)]
    idle_timeout_s: f64,
    /// After SIGTERM, in-flight requests get this many seconds to finish.
    #[arg(long, default_value_t = 30.0)]
    drain_timeout_s: f64,
}

#[derive(clap::Args)]
struct SimulateArgs {
    /// Output MCAP log.
    #[arg(short, long)]
    output: PathBuf,
    /// Episodes, one after another in the log.
    #[arg(long, default_value_t = 1)]
    episodes: u32,
    /// Seed of every episode's variety; the same arguments give the same bytes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Pedestrian traffic.
    #[arg(long, value_enum, default_value_t = harl::sim::Traffic::Low)]
    traffic: harl::sim::Traffic,
    /// What is parked before the crossing: a small car (partial) or a van (full).
    #[arg(long, value_enum, default_value_t = harl::sim::Occlusion::Full)]
    occlusion: harl::sim::Occlusion,
    /// Who drives.
    #[arg(long, value_enum, default_value_t = harl::sim::PolicyKind::Rule)]
    policy: harl::sim::PolicyKind,
    /// No summary line.
    #[arg(short, long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct LabelArgs {
    /// Input MCAP log, or - for stdin.
    input: String,
    /// Output MCAP log, or - for stdout.
    #[arg(short, long)]
    output: String,
    /// A TOML file overriding any default (see `harl config`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write only harl's channels, not the input's records.
    #[arg(long)]
    sidecar: bool,
    /// Label what is readable of a truncated or corrupt log, and say where it stopped.
    #[arg(long)]
    recover: bool,
    /// Threads for inference (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// A ResNet18-UNet in ONNX: segments the camera frames of logs without semantic maps.
    #[arg(long)]
    model: Option<PathBuf>,
    /// The inference engine for --model: auto takes onnxruntime when its library is
    /// found (--ort-lib, $ORT_DYLIB_PATH, or the onnxruntime wheel of python3 on PATH),
    /// tract otherwise.
    #[arg(long, value_enum, default_value = "auto")]
    engine: harl::segment::engine::EngineKind,
    /// The onnxruntime shared library (default: $ORT_DYLIB_PATH, else the onnxruntime
    /// wheel's), for --engine auto and onnxruntime.
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    /// Run the model even when the log has semantic maps.
    #[arg(long, requires = "model")]
    prefer_model: bool,
    /// Also write each labelled frame's map on /harl/semantic (foxglove.RawImage mono8).
    #[arg(long)]
    write_semantic: bool,
    /// Also write why each labelled frame is (un)safe as foxglove.ImageAnnotations on
    /// /harl/annotations: pedestrian boxes by level, probe bands, occluding vehicles, and
    /// a line of c_t, P_t and the reward.
    #[arg(long)]
    annotate: bool,
    /// No progress bar and no summary line.
    #[arg(short, long)]
    quiet: bool,
    /// Also write the run's summary as JSON to this file.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// Succeed even when no frame could be labelled (by default that exits 3).
    #[arg(long)]
    allow_empty: bool,
    /// The label channel's encoding (default: the configuration's
    /// `output.label_encoding`, protobuf): cdr writes the ROS 2 message
    /// harl_msgs/msg/RewardLabel.
    #[arg(long, value_enum)]
    label_encoding: Option<harl::label_codec::LabelEncoding>,
}

struct Bar(indicatif::ProgressBar);

impl Progress for Bar {
    fn advance(&self, frames: u64, _log_time: u64) {
        self.0.set_position(frames);
    }
}

fn rate(state: &indicatif::ProgressState, w: &mut dyn std::fmt::Write) {
    let _ = write!(w, "{:.0} frames/s", state.per_sec());
}

fn progress_bar(total: Option<u64>) -> indicatif::ProgressBar {
    let bar = match total {
        Some(n) => indicatif::ProgressBar::new(n).with_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} frames, {rate}, ETA {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .with_key("rate", rate)
            .progress_chars("=> "),
        ),
        None => indicatif::ProgressBar::new_spinner().with_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} {spinner} {pos} frames, {rate}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner())
            .with_key("rate", rate),
        ),
    };
    bar.set_draw_target(indicatif::ProgressDrawTarget::stderr_with_hz(10));
    bar
}

fn summary_line(report: &Report, input: &str, seconds: f64) -> String {
    let mut line = format!(
        "harl: {input}: labelled {} of {} frames ({} unsafe) in {seconds:.2} s ({:.0} frames/s)",
        report.labelled,
        report.frames,
        report.unsafe_frames,
        report.frames as f64 / seconds.max(1e-9),
    );
    for (reason, n) in &report.skipped {
        line.push_str(&format!("; skipped {n}: {reason}"));
    }
    if report.undecodable > 0 {
        line.push_str(&format!(
            "; {} undecodable messages skipped",
            report.undecodable
        ));
    }
    line
}

fn label(args: LabelArgs) -> Result<(), Error> {
    let mut config = config_of(args.config.as_deref())?;
    if let Some(encoding) = args.label_encoding {
        config.output.label_encoding = encoding;
    }
    let threads = threads_of(args.threads)?;
    let started = Instant::now();
    let input = harl::files::open_input(&args.input)?;
    let total = input
        .summary
        .as_ref()
        .and_then(|s| s.count_on(&config.topics.camera));
    let show_bar = !args.quiet && std::io::stderr().is_terminal();
    let bar = show_bar.then(|| progress_bar(total));
    let progress: Arc<dyn Progress> = match &bar {
        Some(b) => Arc::new(Bar(b.clone())),
        None => Arc::new(Quiet),
    };
    let write_options = harl::mcap_io::write_options(&config.output);
    let mut model_load_s = None;
    let mut metadata = std::collections::BTreeMap::new();
    let mut engine_choice = None;
    let source = match &args.model {
        None => harl::segment::Source::GroundTruth,
        Some(path) => {
            let loading = Instant::now();
            let (source, choice) = load_model(
                path,
                args.engine,
                args.ort_lib.as_deref(),
                &config,
                threads,
                args.prefer_model,
            )?;
            model_load_s = Some(loading.elapsed().as_secs_f64());
            metadata.insert("engine_choice".to_string(), choice.clone());
            engine_choice = Some(choice);
            source
        }
    };
    let name = input.name.clone();
    let options = LabelOptions {
        config,
        sidecar: args.sidecar,
        recover: args.recover,
        input_name: name.clone(),
        summary: None,
        source,
        write_semantic: args.write_semantic,
        annotate: args.annotate,
        metadata,
        write_options,
        allow_empty: args.allow_empty,
    };
    let result = harl::files::label_paths(input, &args.output, options, progress);
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let report = result?;
    let seconds = started.elapsed().as_secs_f64();
    if let Some(stopped) = &report.stopped_early {
        eprintln!("harl: warning: {stopped}");
    }
    if !args.quiet {
        let mut line = summary_line(&report, &name, seconds);
        if let Some(choice) = engine_choice {
            line.push_str(&format!("; engine {choice}"));
        }
        eprintln!("{line}");
    }
    if let Some(path) = &args.summary_json {
        let json = harl::bench::report_json(&report, seconds, model_load_s);
        std::fs::write(path, json).map_err(|e| Error::Write {
            file: path.display().to_string(),
            message: e.to_string(),
        })?;
    }
    Ok(())
}

/// The configuration `--config` names, else the defaults.
fn config_of(path: Option<&std::path::Path>) -> Result<Config, Error> {
    Ok(match path {
        Some(path) => Config::from_file(path)?,
        None => Config::default(),
    })
}

/// `value` as pretty JSON with a final newline, written atomically to `path`.
fn write_json(path: &std::path::Path, value: &impl serde::Serialize) -> Result<(), Error> {
    let text = serde_json::to_string_pretty(value).expect("harl's own figures serialize");
    harl::files::write_atomic(path, format!("{text}\n").as_bytes())
}

/// The machine's cores (1 when unknown): what `--threads` is by default.
fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// `--threads`: the machine's cores when not given; 0 is refused (exit 2).
fn threads_of(threads: Option<usize>) -> Result<usize, Error> {
    match threads {
        Some(0) => Err(Error::Usage("--threads must be at least 1".into())),
        Some(n) => Ok(n),
        None => Ok(cores()),
    }
}

/// Loads a model as the source of maps; also says which engine was chosen.
fn load_model(
    path: &std::path::Path,
    engine: harl::segment::engine::EngineKind,
    ort_lib: Option<&std::path::Path>,
    config: &Config,
    threads: usize,
    prefer: bool,
) -> Result<(harl::segment::Source, String), Error> {
    let loaded = harl::segment::engine::load(engine, path, config, ort_lib)?;
    let source = harl::segment::Source::Model(harl::segment::ModelSource {
        engine: Arc::from(loaded.engine),
        workers: threads,
        prefer,
        sha256: loaded.file.sha256,
        file: path.display().to_string(),
    });
    Ok((source, loaded.choice))
}

fn serve(args: ServeArgs) -> Result<(), Error> {
    let cores = cores();
    let max_concurrent = args.max_concurrent.unwrap_or(cores);
    let queue = args.queue;
    if max_concurrent == 0 {
        return Err(Error::Usage("--max-concurrent must be at least 1".into()));
    }
    for (flag, v) in [
        ("--idle-timeout-s", args.idle_timeout_s),
        ("--drain-timeout-s", args.drain_timeout_s),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Error::Usage(format!(
                "{flag} must be a positive number of seconds, found {v}"
            )));
        }
    }
    let (config, source, choice) = args.setup.load(1)?;
    if let (Some(path), Some(choice)) = (&args.setup.model, choice) {
        eprintln!("harl serve: model {} loaded ({choice})", path.display());
    }
    harl::serve::run(harl::serve::ServeOptions {
        listen: args.listen,
        config,
        source,
        max_concurrent,
        queue,
        max_body_bytes: args.max_body_mib.saturating_mul(1 << 20),
        idle_timeout: std::time::Duration::from_secs_f64(args.idle_timeout_s),
        drain_timeout: std::time::Duration::from_secs_f64(args.drain_timeout_s),
        on_ready: Box::new(move |addr| {
            eprintln!(
                "harl serve: listening on http://{addr} (at most {max_concurrent} requests at once, {queue} waiting)"
            );
        }),
    })
}

fn watch(args: WatchArgs) -> Result<(), Error> {
    if !(args.interval.is_finite() && args.interval > 0.0) {
        return Err(Error::Usage(format!(
            "--interval must be a positive number of seconds, found {}",
            args.interval
        )));
    }
    let threads = threads_of(args.threads)?;
    let (config, source, _) = args.setup.load(threads)?;
    harl::watch::run(harl::watch::WatchOptions {
        src: harl::storage::Location::parse(&args.src)?,
        dst: harl::storage::Location::parse(&args.dst)?,
        interval: std::time::Duration::from_secs_f64(args.interval),
        once: args.once,
        config,
        source,
    })
}

fn import(dataset: harl::import::Dataset) -> Result<(), harl::import::ImportError> {
    let harl::import::Dataset::A2d2(args) = dataset;
    let started = Instant::now();
    let plan = harl::import::a2d2::plan(&args)?;
    let bar = (!args.quiet && std::io::stderr().is_terminal())
        .then(|| progress_bar(Some(plan.frame_count())));
    let progress: Arc<dyn Progress> = match &bar {
        Some(b) => Arc::new(Bar(b.clone())),
        None => Arc::new(Quiet),
    };
    let result = plan.write(progress.as_ref());
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let report = result?;
    if !args.quiet {
        let source = args.dir.display().to_string();
        eprintln!(
            "{}",
            report.summary_line(&source, started.elapsed().as_secs_f64())
        );
    }
    Ok(())
}

fn quantize(args: QuantizeArgs) -> Result<(), Error> {
    let config = config_of(args.config.as_deref())?;
    let started = std::time::Instant::now();
    let options = harl::quantize::Options {
        model: args.model.clone(),
        calibrate: args.calibrate.clone(),
        output: args.output.clone(),
        method: args.method,
        percentile: args.percentile,
        frames: args.frames as usize,
        threads: threads_of(args.threads)?,
        keep_float: args.keep_float.clone(),
        weights: args.weights,
    };
    let bar = (!args.quiet).then(|| progress_bar(Some(0)));
    let stage = std::sync::Mutex::new(String::new());
    let progress = |name: &str, done: usize, total: usize| {
        if let (Some(b), Ok(mut s)) = (&bar, stage.lock()) {
            if *s != name {
                *s = name.to_string();
                b.set_length(total as u64);
                b.set_message(name.to_string());
                b.reset();
            }
            b.set_position(done as u64);
        }
    };
    let result = harl::quantize::run(&options, &config, &progress);
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let s = result?;
    if !args.quiet {
        eprintln!(
            "harl: {}: quantized {} convolutions and {} activations ({}, {}-range weights, on {} calibration frames) into {} ({:.1} MB) in {:.1} s; maps agree with float32 on {:.2}% of the pixels of {} of those frames",
            args.model.display(),
            s.convolutions,
            s.activations,
            args.method.name(),
            args.weights.name(),
            s.frames,
            args.output.display(),
            s.bytes as f64 / 1e6,
            started.elapsed().as_secs_f64(),
            100.0 * s.agreement,
            s.checked,
        );
    }
    Ok(())
}

fn calibrate(args: CalibrateArgs) -> Result<(), Error> {
    let config = config_of(args.config.as_deref())?;
    let started = std::time::Instant::now();
    let options = harl::calibrate::Options {
        model: args.model.clone(),
        logs: args.logs.clone(),
        output: args.output.clone(),
        biases: if args.biases.is_empty() {
            harl::calibrate::default_biases()
        } else {
            args.biases.clone()
        },
        recall: args.recall,
        engine: args.engine,
        ort_lib: args.ort_lib.clone(),
        threads: threads_of(args.threads)?,
    };
    let bar = (!args.quiet).then(|| {
        progress_bar(harl::calibrate::count_frames(
            &args.logs,
            &config.topics.camera,
        ))
    });
    let progress = |done: u64| {
        if let Some(b) = &bar {
            b.set_position(done);
        }
    };
    let result = harl::calibrate::run(&options, &config, &progress);
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let s = result?;
    let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.1}", 100.0 * v));
    let iou = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    if let Some(path) = &args.json {
        let rows: Vec<serde_json::Value> = s
            .rows
            .iter()
            .map(|r| {
                serde_json::json!({
                    "bias": r.bias, "frames": r.frames, "agreement": r.agreement(),
                    "recall": r.recall(), "precision": r.precision(),
                    "pedestrian_iou": r.pedestrian_iou(), "truth_unsafe": r.truth_unsafe,
                    "model_unsafe": r.model_unsafe,
                })
            })
            .collect();
        let doc = serde_json::json!({
            "model": args.model, "output": args.output, "class": s.class,
            "earlier_bias": s.earlier_bias, "chosen": s.rows[s.chosen].bias,
            "meets_recall": s.meets_recall, "recall_wanted": args.recall,
            "frames_without_truth": s.without_truth, "rows": rows,
        });
        write_json(path, &doc)?;
    }
    if !s.meets_recall {
        tracing::warn!(
            "no bias tried reaches recall {}: took the highest recall, {} %",
            args.recall.unwrap_or(0.0),
            pct(s.rows[s.chosen].recall())
        );
    }
    if !args.quiet {
        let mut out = String::from(
            "| bias | agreement % | recall % | precision % | pedestrian IoU |\n| --- | --- | --- | --- | --- |\n",
        );
        for (i, r) in s.rows.iter().enumerate() {
            out.push_str(&format!(
                "| {}{} | {} | {} | {} | {} |\n",
                r.bias,
                if i == s.chosen { " (chosen)" } else { "" },
                pct(r.agreement()),
                pct(r.recall()),
                pct(r.precision()),
                iou(r.pedestrian_iou()),
            ));
        }
        print!("{out}");
        let chosen = &s.rows[s.chosen];
        eprintln!(
            "harl: {}: pedestrian bias {} (class {}, {} in all) on {} frames with ground truth ({} without) into {} ({:.1} MB) in {:.1} s, engine {}",
            args.model.display(),
            chosen.bias,
            s.class,
            s.earlier_bias + chosen.bias,
            chosen.frames,
            s.without_truth,
            args.output.display(),
            s.bytes as f64 / 1e6,
            started.elapsed().as_secs_f64(),
            s.engine,
        );
    }
    Ok(())
}

fn simulate(args: SimulateArgs) -> Result<(), Error> {
    let options = harl::sim::RunOptions {
        episodes: args.episodes,
        seed: args.seed,
        scenario: harl::sim::ScenarioOptions {
            traffic: args.traffic,
            occlusion: args.occlusion,
        },
        policy: args.policy,
    };
    let summary = harl::sim::simulate_file(&args.output, &options)?;
    if !args.quiet {
        eprintln!("{}", summary.line(&args.output.display().to_string()));
    }
    Ok(())
}

/// A failure of any command: its one line and exit status.
struct Failure {
    message: String,
    kind: harl::ErrorKind,
}

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        Self {
            message: e.to_string(),
            kind: e.kind(),
        }
    }
}

impl From<harl::import::ImportError> for Failure {
    fn from(e: harl::import::ImportError) -> Self {
        Self {
            message: e.to_string(),
            kind: e.kind(),
        }
    }
}

fn run(cli: Cli) -> Result<(), Failure> {
    match cli.command {
        Command::Label(args) => Ok(label(args)?),
        Command::Config { preset } => {
            print!("{}", Config::preset(preset).to_toml());
            Ok(())
        }
        Command::Inspect { file, json } => {
            let info = harl::inspect::inspect(&file)?;
            if json {
                println!("{}", info.to_json());
            } else {
                print!("{}", info.to_table());
            }
            Ok(())
        }
        Command::Bench(args) => Ok(harl::bench::run(&args)?),
        Command::Synth {
            output,
            frames,
            seed,
            no_semantic,
            ros2,
        } => Ok(harl::synth::write_file_as(
            &output,
            frames,
            seed,
            !no_semantic,
            if ros2 {
                harl::synth::Format::Ros2
            } else {
                harl::synth::Format::Foxglove
            },
        )?),
        Command::Import { dataset } => Ok(import(dataset)?),
        Command::Simulate(args) => Ok(simulate(args)?),
        Command::Quantize(args) => Ok(quantize(args)?),
        Command::Calibrate(args) => Ok(calibrate(args)?),
        Command::Serve(args) => Ok(serve(args)?),
        Command::Watch(args) => Ok(watch(args)?),
        Command::Compare(args) => Ok(compare(args)?),
        Command::Report(args) => Ok(report(args)?),
        Command::Batch(args) => batch(args),
        Command::Quality {
            sim,
            labelled,
            config,
            json,
        } => {
            let config = config_of(config.as_deref())?;
            let q = harl::quality::measure(&sim, &labelled, &config, &config.quality)?;
            print!("{}", q.to_table());
            if let Some(path) = json {
                let text = format!("{}\n", q.to_json(&config.quality));
                harl::files::write_atomic(&path, text.as_bytes())?;
            }
            Ok(())
        }
    }
}

fn batch(args: BatchArgs) -> Result<(), Failure> {
    if let Some(BatchCommand::Report { prefix, json }) = args.command {
        let prefix = harl::storage::Location::parse(&prefix)?;
        let (found, merged, missing) = harl::batch::merge(&prefix)?;
        println!(
            "{prefix}: {found} shard reports of {}{}",
            merged.shard_count,
            if missing.is_empty() {
                String::new()
            } else {
                format!(" (missing: {missing:?})")
            }
        );
        println!(
            "done {}, skipped {}, failed {}, frames {}, unsafe {:.1}%, longest shard {:.1} s",
            merged.done.len(),
            merged.skipped.len(),
            merged.failed.len(),
            merged.frames,
            100.0 * merged.unsafe_frames as f64 / merged.frames.max(1) as f64,
            merged.wall_s
        );
        for f in &merged.failed {
            println!("failed {}: {}", f.input, f.reason);
        }
        if let Some(path) = json {
            write_json(&path, &merged)?;
        }
        return Ok(());
    }
    let threads = threads_of(args.threads)?;
    let shard = harl::batch::Shard::resolve(args.shard_index, args.shard_count, &|k| {
        std::env::var(k).ok()
    })?;
    let manifest = harl::storage::Location::parse(&args.manifest.unwrap_or_default())?;
    let out = harl::storage::Location::parse(&args.out.unwrap_or_default())?;
    let (config, source, _) = args.setup.load(threads)?;
    stop_on_signal();
    let report = harl::batch::run(&harl::batch::BatchOptions {
        manifest,
        out,
        shard,
        config,
        source,
    })
    .map_err(|e| match e.kind() {
        // A write that failed mid-batch is worth a retry of the index.
        ErrorKind::Output => Failure {
            message: e.to_string(),
            kind: ErrorKind::Transient,
        },
        _ => e.into(),
    })?;
    if report.failed.is_empty() {
        Ok(())
    } else {
        Err(Failure {
            message: format!(
                "shard {} of {}: {} of {} inputs failed (listed in the report)",
                shard.index,
                shard.count,
                report.failed.len(),
                report.failed.len() + report.done.len() + report.skipped.len()
            ),
            kind: ErrorKind::BadInput,
        })
    }
}

/// On SIGTERM or SIGINT: remove the temporary files of the items in flight (or abort their
/// upload) and exit 75, so the engine retries the index and the rerun redoes only what
/// is not done.
fn stop_on_signal() {
    let _ = harl::signal::watch("harl-signal", |_| {
        harl::batch::cancel_in_flight();
        // Not eprintln!: stderr may be a pipe whose reader is gone (a killed worker).
        let _ = writeln!(
            std::io::stderr(),
            "harl: error: batch: stopped by a signal; the items in flight left nothing, rerun the shard"
        );
        std::process::exit(ErrorKind::Transient.exit_code());
    });
}

fn report(args: ReportArgs) -> Result<(), Error> {
    let config = config_of(args.config.as_deref())?;
    let started = std::time::Instant::now();
    let humans = args
        .human
        .iter()
        .map(|p| harl::compare::read_human(p))
        .collect::<Result<Vec<_>, _>>()?;
    let made = harl::report::write(
        &args.logs,
        &humans,
        &args.output,
        &config,
        &harl::report::Options {
            episodes: args.episodes,
            thumbnails: args.thumbnails,
            sample: args.sample,
            seed: args.seed,
            ..harl::report::Options::default()
        },
    )?;
    eprintln!(
        "harl: wrote {} ({} logs, {} labelled frames, {} kB) in {:.2} s",
        args.output.display(),
        made.logs,
        made.frames,
        made.bytes / 1000,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn compare(args: CompareArgs) -> Result<(), Error> {
    let config = config_of(args.config.as_deref())?;
    let humans = args
        .human
        .iter()
        .map(|p| harl::compare::read_human(p))
        .collect::<Result<Vec<_>, _>>()?;
    let c = harl::compare::compare(
        &args.labelled,
        &humans,
        &config,
        harl::compare::Bootstrap {
            resamples: args.bootstrap,
            block_frames: args.block_frames,
            seed: args.seed,
        },
    )?;
    print!("{}", c.to_table(args.list));
    if let Some(path) = &args.json {
        write_json(path, &c)?;
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    let level = match cli.verbose {
        0 => tracing::Level::WARN,
        1 => tracing::Level::INFO,
        2 => tracing::Level::DEBUG,
        _ => tracing::Level::TRACE,
    };
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_max_level(level)
        .with_target(false)
        .without_time()
        .init();
    if let Err(e) = run(cli) {
        eprintln!("harl: error: {}", e.message);
        std::process::exit(e.kind.exit_code());
    }
}
