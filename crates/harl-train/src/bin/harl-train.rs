//! `harl-train`: offline RL on labelled logs. Parses flags, calls the library, maps
//! errors to exit statuses (0 ok, 1 the run's own files, 2 usage, 3 bad input, 130
//! stopped by Ctrl-C or SIGTERM after a checkpoint).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use clap::{Parser, Subcommand, ValueEnum};
use harl::sim::{Occlusion, Traffic};
use harl_train::algo::AlgoKind;
use harl_train::dataset::{DatasetOptions, DatasetReader};
use harl_train::encoder::EncoderConfig;
use harl_train::eval::{self, Policy, Report, Setting};
use harl_train::features::{self, Featurizer};
use harl_train::fit::{self, FitOptions, Prepared};
use harl_train::history::History;
use harl_train::inputs::{Inputs, Part};
use harl_train::ope::{self, OpeOptions};
use harl_train::pretrain::{self, PretrainOptions};
use harl_train::risk::RiskInputs;
use harl_train::segment::augment::{Augment, FocusOn};
use harl_train::segment::train::{self as segment, Progress, SegmentOptions};

#[derive(Parser)]
#[command(
    name = "harl-train",
    version,
    about = "Offline RL on harl-labelled driving logs"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Read labelled logs as training data and count what they give: transitions,
    /// episodes by how they ended, frames skipped by reason.
    Dataset {
        /// Labelled logs (`harl label` output).
        #[arg(long, required = true, num_args = 1..)]
        data: Vec<PathBuf>,
        /// A gap between labelled frames longer than this ends an episode (seconds).
        #[arg(long, default_value_t = 1.0)]
        gap_s: f64,
        /// Print the counts as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Train the ResNet18-UNet on the logs' ground-truth maps and export it to ONNX.
    Segment {
        /// Logs with camera frames and ground-truth maps (labelled or not).
        #[arg(long, required = true, num_args = 1..)]
        data: Vec<PathBuf>,
        /// The model to write (harl's model contract); the run's files go to
        /// UNET.train/ beside it.
        #[arg(long)]
        out: PathBuf,
        /// Scale of every channel count (1.0: the paper's network, 14.3 M parameters).
        #[arg(long, default_value_t = SegmentOptions::default().width)]
        width: f64,
        /// The fewest channels of a decoder block (0: scaled with --width alone).
        #[arg(long, default_value_t = SegmentOptions::default().decoder_min)]
        decoder_min: usize,
        /// The last decoder block also takes the input frame (a skip at full resolution).
        #[arg(long)]
        input_skip: bool,
        /// Gradient steps.
        #[arg(long, default_value_t = SegmentOptions::default().steps)]
        steps: u64,
        /// Frames per step.
        #[arg(long, default_value_t = SegmentOptions::default().batch_size)]
        batch_size: usize,
        /// Adam's initial learning rate (divided by 10 after each third of the run).
        #[arg(long, default_value_t = SegmentOptions::default().learning_rate)]
        learning_rate: f64,
        /// Weight of the Dice loss beside the cross-entropy.
        #[arg(long, default_value_t = SegmentOptions::default().dice_weight)]
        dice_weight: f64,
        /// Train without augmentation (brightness, contrast, shifts).
        #[arg(long)]
        no_augment: bool,
        /// Train on square crops of this side (a multiple of 32; default the whole frame).
        #[arg(long)]
        crop: Option<usize>,
        /// Share of the crops centred on a pedestrian pixel when the frame has one.
        #[arg(long, default_value_t = SegmentOptions::default().focus)]
        focus: f64,
        /// How a focused crop's pedestrian pixel is drawn: `pixels` (every pedestrian
        /// pixel alike) or `pedestrians` (every pedestrian alike, then one of its pixels).
        #[arg(long, default_value = SegmentOptions::default().focus_on.name())]
        focus_on: FocusOn,
        /// Share of episodes held out for validation.
        #[arg(long, default_value_t = SegmentOptions::default().heldout)]
        heldout: f64,
        /// Most validation frames (spread evenly over the held-out episodes).
        #[arg(long, default_value_t = SegmentOptions::default().val_frames)]
        val_frames: usize,
        /// A validation every this many steps.
        #[arg(long, default_value_t = SegmentOptions::default().val_every)]
        val_every: u64,
        /// A checkpoint every this many steps.
        #[arg(long, default_value_t = SegmentOptions::default().checkpoint_every)]
        checkpoint_every: u64,
        /// Frames the shuffle buffer holds.
        #[arg(long, default_value_t = SegmentOptions::default().buffer)]
        buffer: usize,
        /// Seed of the weights, the split, the sampling and the augmentation.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// harl's configuration (topics, class count, preprocessing); default: harl's.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Continue the run beside --out from its last checkpoint.
        #[arg(long)]
        resume: bool,
    },
    /// Pretrain the frame encoder as an autoencoder on the logs' frames.
    Encoder {
        /// Labelled logs.
        #[arg(long, required = true, num_args = 1..)]
        data: Vec<PathBuf>,
        /// ENC_DIR: encoder.safetensors, config.toml, metrics.jsonl.
        #[arg(long)]
        out: PathBuf,
        /// Gradient steps.
        #[arg(long, default_value_t = PretrainOptions::default().steps)]
        steps: u64,
        /// Frames per step.
        #[arg(long, default_value_t = PretrainOptions::default().batch_size)]
        batch_size: usize,
        /// Channels of the stem and the blocks (ResNet18: 64).
        #[arg(long, default_value_t = EncoderConfig::default().width)]
        width: usize,
        /// Extra loss weight of pedestrian, crossing and vehicle pixels (times the
        /// attention weights; 0: every pixel alike).
        #[arg(long, default_value_t = PretrainOptions::default().object_weight)]
        object_weight: f64,
        /// Seed of the initialisation and the sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A gap between labelled frames longer than this ends an episode (seconds).
        #[arg(long, default_value_t = 1.0)]
        gap_s: f64,
    },
    /// Train a policy on labelled logs through a pretrained encoder.
    Fit {
        /// The algorithm.
        #[arg(long, value_enum)]
        algo: Algo,
        /// Labelled logs.
        #[arg(long, required = true, num_args = 1..)]
        data: Vec<PathBuf>,
        /// ENC_DIR from `harl-train encoder`.
        #[arg(long)]
        encoder: PathBuf,
        /// The run's directory.
        #[arg(long)]
        out: PathBuf,
        /// Gradient steps.
        #[arg(long, default_value_t = FitOptions::default().steps)]
        steps: u64,
        /// Transitions per step.
        #[arg(long, default_value_t = FitOptions::default().batch_size)]
        batch_size: usize,
        /// Seed of the networks, the split, UDS and the sampler.
        #[arg(long, default_value_t = FitOptions::default().seed)]
        seed: u64,
        /// UDS baseline: this share of whole episodes relabelled with zero reward.
        #[arg(long, num_args = 0..=1, default_missing_value = "0.5")]
        uds: Option<f64>,
        /// Train on the plain cube (no boost by the class masks).
        #[arg(long)]
        no_attention: bool,
        /// Add harl's risk tracker to each row (c_t, P_t, F_p, F_c, F_h, the nearest
        /// pedestrian's nearness), run on the frames' maps by the paper's or the
        /// motion-aware method, or with the [risk] table of a harl configuration file
        /// (the one the logs were labelled with); the collision test runs the same
        /// tracker. Beyond the paper.
        #[arg(long, value_name = "paper|motion|FILE", value_parser = RiskInputs::parse)]
        risk_features: Option<RiskInputs>,
        /// Continue the run in --out from its last checkpoint.
        #[arg(long)]
        resume: bool,
        /// Share of episodes held out for the TD error.
        #[arg(long, default_value_t = FitOptions::default().heldout)]
        heldout: f64,
        /// A metrics line every this many steps.
        #[arg(long, default_value_t = FitOptions::default().log_every)]
        log_every: u64,
        /// A checkpoint every this many steps.
        #[arg(long, default_value_t = FitOptions::default().checkpoint_every)]
        checkpoint_every: u64,
        /// The feature cache (default: $HARL_CACHE_DIR, $XDG_CACHE_HOME/harl-train or
        /// ~/.cache/harl-train).
        #[arg(long)]
        cache: Option<PathBuf>,
        /// A gap between labelled frames longer than this ends an episode (seconds).
        #[arg(long, default_value_t = 1.0)]
        gap_s: f64,
        /// Earlier frames stacked after the current one in each input (motion).
        #[arg(long, default_value_t = 0)]
        history: usize,
        /// Frames between two stacked frames (10 frames a second in the simulator).
        #[arg(long, default_value_t = 3)]
        history_stride: usize,
        /// CQL: tune the conservative term's multiplier (Lagrange) instead of fixing it.
        #[arg(long)]
        cql_lagrange: bool,
        /// BPPO: accept an improved policy by the collision test, N episodes a setting
        /// (seed 2000003), instead of by the off-policy estimate.
        #[arg(long, value_name = "N")]
        accept_by_sim: Option<u64>,
        /// BPPO: improvement steps between two acceptance decisions (default 1; 100
        /// with --accept-by-sim).
        #[arg(long, value_name = "K")]
        accept_every: Option<u64>,
        /// BPPO: the off-policy estimate accepts an improved policy only while its mean
        /// actions stay within this many of the cloned behaviour's standard deviations
        /// of the clone's (root mean square over the batch); 0: no limit.
        #[arg(long, value_name = "S", default_value_t = FitOptions::default().trust)]
        trust: f64,
        /// IQL: the expectile of the value regression (the reference's 0.7; higher
        /// values the data's better actions more).
        #[arg(long, default_value_t = FitOptions::default().expectile)]
        expectile: f64,
        /// IQL: the inverse temperature of the advantage weights (the reference's 3.0;
        /// higher imitates only the best actions).
        #[arg(long, default_value_t = FitOptions::default().temperature)]
        temperature: f64,
        /// TD3+BC: the weight of the Q term against the behaviour cloning term (the
        /// authors' 2.5; higher follows the critic more, 0 is behaviour cloning).
        #[arg(long, default_value_t = FitOptions::default().alpha)]
        alpha: f64,
        /// The parts of each row the policy reads, comma-separated: code (the
        /// encoder's), grid (the attention's gain grid), speed, risk (the tracker's
        /// floats, with --risk-features). Default: all of them. Beyond the paper.
        #[arg(long, value_name = "PARTS", value_delimiter = ',', value_parser = Part::parse)]
        inputs: Vec<Part>,
    },
    /// The collision test: the policy drives the simulator.
    Eval {
        /// The policy's directory (`harl-train fit --out`).
        #[arg(
            long,
            required_unless_present = "obey_risk",
            conflicts_with = "obey_risk"
        )]
        policy: Option<PathBuf>,
        /// No policy: brake fully while this method's risk tracker (or one with a harl
        /// configuration file's [risk] table) has c_t on, else drive at the speed
        /// limit (what the labels' safety flag alone allows).
        #[arg(long, value_name = "paper|motion|FILE", value_parser = RiskInputs::parse)]
        obey_risk: Option<RiskInputs>,
        /// Episodes per setting.
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        /// Traffic levels (default: all three).
        #[arg(long, value_enum)]
        traffic: Vec<Traffic>,
        /// Occlusions (default: both).
        #[arg(long, value_enum)]
        occlusion: Vec<Occlusion>,
        /// Seed of the episodes (must differ from the training logs').
        #[arg(long, default_value_t = eval::DEFAULT_SEED)]
        seed: u64,
        /// Write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write one JSON line per episode: its setting, index and outcome, and its
        /// last 3 s (speed, action, c_t; for a collision, the pedestrian hit).
        #[arg(long, value_name = "FILE")]
        trace: Option<PathBuf>,
        /// Write every episode as a simulator log (the topics `harl simulate` writes,
        /// the policy's actions on /vehicle/control), to label, inspect or report.
        #[arg(long, value_name = "FILE.mcap")]
        record: Option<PathBuf>,
        /// Drive with the action the run's critic values most among the actor's own
        /// and K evenly spaced over [-1, 1] (IQL, CQL, TD3+BC; beyond the paper).
        #[arg(long, value_name = "K", requires = "policy")]
        q_select: Option<usize>,
    },
    /// Off-policy evaluation: fitted Q evaluation of a policy on labelled logs.
    Ope {
        /// The policy's directory (`harl-train fit --out`).
        #[arg(long)]
        policy: PathBuf,
        /// Labelled logs (ones the policy did not train on, for a held-out estimate).
        #[arg(long, required = true, num_args = 1..)]
        data: Vec<PathBuf>,
        /// Gradient steps of the Q network.
        #[arg(long, default_value_t = OpeOptions::default().steps)]
        steps: u64,
        /// Seed of the network, the sampler and the bootstrap.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The feature cache (as for `fit`).
        #[arg(long)]
        cache: Option<PathBuf>,
        /// A gap between labelled frames longer than this ends an episode (seconds).
        #[arg(long, default_value_t = 1.0)]
        gap_s: f64,
        /// Write the estimate as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The paper's comparison: IQL, CQL, BPPO and TD3+BC on Gen and UDS labels, each in
    /// the collision test's six settings; DIR/table.md and DIR/table.json (resumable).
    Table {
        /// Labelled logs (`harl label` output).
        #[arg(long, required = true, num_args = 1..)]
        data: Vec<PathBuf>,
        /// The table's directory (runs, tests and tables; rerun to continue).
        #[arg(long)]
        out: PathBuf,
        /// A trained encoder (`harl-train encoder`); default: DIR/encoder, trained on
        /// the logs with the encoder's defaults unless it is there.
        #[arg(long)]
        encoder: Option<PathBuf>,
        /// Training steps of every run.
        #[arg(long, default_value_t = 30_000)]
        steps: u64,
        /// Transitions a step.
        #[arg(long, default_value_t = 256)]
        batch_size: usize,
        /// Seed of every run.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Share of episodes the UDS rows relabel with reward 0 (the paper: 50 of 100).
        #[arg(long, default_value_t = 0.5)]
        uds: f64,
        /// Collision-test episodes a setting.
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        /// Seed of the collision test's episodes.
        #[arg(long, default_value_t = eval::DEFAULT_SEED)]
        eval_seed: u64,
        /// BPPO cells: the collision test (N episodes a setting, every 100 steps)
        /// decides whether an improved policy is kept, as for `fit`.
        #[arg(long, value_name = "N")]
        accept_by_sim: Option<u64>,
        /// BPPO cells: the off-policy acceptance's trust region, as for `fit`.
        #[arg(long, value_name = "S", default_value_t = FitOptions::default().trust)]
        trust: f64,
        /// TD3+BC cells: the weight of the critic's term, as for `fit`.
        #[arg(long, default_value_t = FitOptions::default().alpha)]
        alpha: f64,
        /// The parts of each row every run reads, as for `fit`.
        #[arg(long, value_name = "PARTS", value_delimiter = ',', value_parser = Part::parse)]
        inputs: Vec<Part>,
        /// Every run reads harl's risk tracker too (as for `fit`).
        #[arg(long, value_name = "paper|motion|FILE", value_parser = RiskInputs::parse)]
        risk_features: Option<RiskInputs>,
        /// The feature cache (as for `fit`).
        #[arg(long)]
        cache: Option<PathBuf>,
        /// A gap between labelled frames longer than this ends an episode (seconds).
        #[arg(long, default_value_t = 1.0)]
        gap_s: f64,
    },
}

/// `--algo`.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum Algo {
    /// Implicit Q-learning.
    Iql,
    /// Behaviour cloning.
    Bc,
    /// Conservative Q-learning.
    Cql,
    /// TD3 with behaviour cloning.
    #[value(name = "td3bc")]
    Td3Bc,
    /// Behavior proximal policy optimisation.
    Bppo,
}

type Failure = (String, i32);

fn bar(total: u64, unit: &str) -> indicatif::ProgressBar {
    let style = indicatif::ProgressStyle::with_template(&format!(
        "{{elapsed_precise}} {{msg}} [{{bar:30}}] {{pos}}/{{len}} {unit}, ETA {{eta}}"
    ))
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
    .progress_chars("=> ");
    let bar = indicatif::ProgressBar::new(total).with_style(style);
    bar.set_draw_target(indicatif::ProgressDrawTarget::stderr_with_hz(5));
    bar
}

fn dataset_options(gap_s: f64) -> Result<DatasetOptions, Failure> {
    if !(gap_s.is_finite() && gap_s > 0.0) {
        return Err((format!("--gap-s: expected seconds > 0, found {gap_s}"), 2));
    }
    Ok(DatasetOptions {
        gap_s,
        ..DatasetOptions::default()
    })
}

/// Set by the first Ctrl-C (or SIGTERM) once [`stop_on_signal`] has run: `fit` and
/// `segment` stop after the step they are in, write their checkpoint and exit 130. A
/// second signal quits at once.
static STOP: AtomicBool = AtomicBool::new(false);

/// Listens for Ctrl-C and SIGTERM on a thread of its own.
fn stop_on_signal() {
    let watching = harl::signal::watch("signals", |n| {
        if n > 1 {
            std::process::exit(130);
        }
        STOP.store(true, Ordering::SeqCst);
        eprintln!("\nharl-train: stopping after this step with a checkpoint (again to quit now)");
    });
    if let Err(e) = watching {
        eprintln!("harl-train: warning: Ctrl-C will not checkpoint: {e}");
    }
}

/// `Break` once a stop was asked for.
fn go_on() -> std::ops::ControlFlow<()> {
    if STOP.load(Ordering::SeqCst) {
        std::ops::ControlFlow::Break(())
    } else {
        std::ops::ControlFlow::Continue(())
    }
}

fn segment_cmd(
    data: &[PathBuf],
    config: Option<&Path>,
    options: &SegmentOptions,
) -> Result<(), Failure> {
    stop_on_signal();
    let config = match config {
        Some(path) => harl::Config::from_file(path).map_err(|e| (e.to_string(), 2))?,
        None => harl::Config::default(),
    };
    let bar = bar(options.steps, "steps");
    bar.set_message("reading");
    let summary = segment::train(data, &config, options, &mut |p| {
        match p {
            Progress::Reading => bar.set_message("counting frames, decoding validation frames"),
            Progress::Filling(n) => bar.set_message(format!("shuffle buffer {n}")),
            Progress::Step(s, _) => {
                if s == 1 || s % 10 == 0 {
                    bar.set_message("UNet");
                }
                bar.set_position(s)
            }
            Progress::Validating => bar.set_message("validating"),
        }
        go_on()
    })
    .map_err(|e| (e.to_string(), e.exit_code()))?;
    bar.finish_and_clear();
    let scores = summary.validation.as_ref().map_or_else(
        || "no held-out episode to validate on".to_string(),
        |v| {
            let iou = |name: &str| {
                v["iou"][name]
                    .as_f64()
                    .map_or_else(|| "-".into(), |x| format!("{x:.3}"))
            };
            format!(
                "held-out mean IoU {:.3} (Pedestrian {}, Road {}, ZebraCrossing {}), pixel accuracy {:.3}",
                v["mean_iou"].as_f64().unwrap_or(f64::NAN),
                iou("Pedestrian"),
                iou("Road"),
                iou("ZebraCrossing"),
                v["pixel_accuracy"].as_f64().unwrap_or(f64::NAN)
            )
        },
    );
    println!(
        "harl-train: UNet in {} ({} parameters, width {}): {} steps on {} frames of {} episodes, {:.1} frames/s, loss {:.3} -> {:.3}; {}",
        summary.out,
        summary.parameters,
        summary.unet.width,
        summary.steps,
        summary.frames - summary.heldout_frames,
        summary.episodes - summary.heldout_episodes,
        summary.frames_per_s,
        summary.first_loss,
        summary.last_loss,
        scores
    );
    Ok(())
}

fn encoder_cmd(data: &[PathBuf], options: &PretrainOptions, gap_s: f64) -> Result<(), Failure> {
    let dataset = dataset_options(gap_s)?;
    let bar = bar(options.steps, "steps");
    bar.set_message("encoder");
    let summary = pretrain::pretrain(data, &dataset, options, &mut |s| bar.set_position(s))
        .map_err(|e| (e.to_string(), e.exit_code()))?;
    bar.finish_and_clear();
    println!(
        "harl-train: encoder in {}: {} steps on {} frames read, reconstruction loss {:.4} -> {:.4}, {:.0} s",
        options.out.display(),
        summary.steps,
        summary.frames_read,
        summary.first_loss,
        summary.last_loss,
        summary.wall_s
    );
    Ok(())
}

fn prepare(
    data: &[PathBuf],
    encoder: &Path,
    (attention, risk): (bool, Option<RiskInputs>),
    cache: Option<PathBuf>,
    dataset: &DatasetOptions,
) -> Result<Prepared, Failure> {
    let featurizer = Featurizer::load(encoder, attention, dataset.config.clone())
        .map_err(|e| (e, 2))?
        .with_risk(risk.clone());
    let dir = cache.unwrap_or_else(harl_train::cache::default_dir);
    let bar = bar(0, "frames");
    bar.set_message("features");
    let mut n = 0;
    let metas = features::entries(data, &featurizer, dataset, &dir, &mut |_, k| {
        n += k;
        bar.set_length(n);
        bar.set_position(n);
    })
    .map_err(|e| (e.to_string(), e.exit_code()))?;
    bar.finish_and_clear();
    let mut sim_seeds: Vec<u64> = metas
        .iter()
        .filter_map(|m| m.report.get("sim_seeds"))
        .filter_map(|v| v.as_array())
        .flatten()
        .filter_map(serde_json::Value::as_u64)
        .collect();
    sim_seeds.sort_unstable();
    sim_seeds.dedup();
    let set = harl_train::cache::FeatureSet::open(&dir, metas).map_err(|e| (e.to_string(), 1))?;
    Ok(Prepared {
        set,
        encoder: (featurizer.config.clone(), featurizer.encoder_sha256.clone()),
        encoder_dir: encoder.to_path_buf(),
        attention,
        risk,
        data: data.iter().map(|p| p.display().to_string()).collect(),
        sim_seeds,
    })
}

fn fit_cmd(
    data: &[PathBuf],
    encoder: &Path,
    options: &FitOptions,
    inputs: (bool, Option<RiskInputs>),
    cache: Option<PathBuf>,
    gap_s: f64,
) -> Result<(), Failure> {
    stop_on_signal();
    options.validate().map_err(|e| (e, 2))?;
    let dataset = dataset_options(gap_s)?;
    let prepared = prepare(data, encoder, inputs, cache, &dataset)?;
    let bar = bar(options.steps, "steps");
    bar.set_message(options.algo.name());
    let summary = fit::fit(options, &prepared, &mut |s| {
        bar.set_position(s);
        go_on()
    })
    .map_err(|e| (e.to_string(), e.exit_code()))?;
    bar.finish_and_clear();
    println!(
        "harl-train: {} in {}: {} steps on {} transitions of {} episodes, {:.0} steps/s{}",
        summary.algo,
        options.out.display(),
        summary.steps,
        summary.transitions,
        summary.episodes,
        summary.steps_per_s,
        summary
            .td_error_heldout
            .map_or_else(String::new, |td| format!(", held-out TD error {td:.4}"))
    );
    Ok(())
}

fn table_cmd(
    data: &[PathBuf],
    encoder: Option<PathBuf>,
    options: &harl_train::table::TableOptions,
    risk_features: Option<RiskInputs>,
    cache: Option<PathBuf>,
    gap_s: f64,
) -> Result<(), Failure> {
    if options.steps == 0 || options.episodes == 0 || options.batch_size == 0 {
        return Err((
            "--steps, --episodes and --batch-size: expected at least 1".into(),
            2,
        ));
    }
    if !(0.0..=1.0).contains(&options.uds) {
        return Err((
            format!(
                "--uds: expected a fraction in [0, 1], found {}",
                options.uds
            ),
            2,
        ));
    }
    // The cells' own flags are checked before the encoder trains, not at the first cell.
    options
        .fit_options(AlgoKind::Bppo, harl_train::table::Labels::Gen, false)
        .validate()
        .map_err(|e| (e, 2))?;
    std::fs::create_dir_all(&options.out)
        .map_err(|e| (format!("{}: {e}", options.out.display()), 1))?;
    let encoder = match encoder {
        Some(e) => e,
        None => {
            let dir = options.out.join("encoder");
            if !dir.join("encoder.safetensors").exists() {
                let _ = std::fs::remove_dir_all(&dir);
                let pretrain = PretrainOptions {
                    seed: options.seed,
                    out: dir.clone(),
                    ..PretrainOptions::default()
                };
                encoder_cmd(data, &pretrain, gap_s)?;
            }
            dir
        }
    };
    let dataset = dataset_options(gap_s)?;
    let prepared = prepare(data, &encoder, (true, risk_features), cache, &dataset)?;
    let started = std::time::Instant::now();
    // One bar a stage: a fit's steps, then its test's episodes.
    let mut current: Option<indicatif::ProgressBar> = None;
    let rows = harl_train::table::run(options, &prepared, &mut |event| match event {
        harl_train::table::Progress::Stage(stage) => {
            if let Some(b) = current.take() {
                b.finish_and_clear();
            }
            eprintln!("harl-train: table: {stage}");
        }
        harl_train::table::Progress::Steps { done, total } => {
            current
                .get_or_insert_with(|| bar(total, "steps"))
                .set_position(done);
        }
        harl_train::table::Progress::Episodes { done, total } => {
            current
                .get_or_insert_with(|| bar(total, "episodes"))
                .set_position(done);
        }
    })
    .map_err(|e| (e.to_string(), e.exit_code()))?;
    if let Some(b) = current.take() {
        b.finish_and_clear();
    }
    print!("{}", harl_train::table::markdown(&rows));
    println!(
        "harl-train: table in {}: {} setups, {:.0} s this run",
        options.out.display(),
        rows.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn ope_cmd(
    dir: &Path,
    data: &[PathBuf],
    options: &OpeOptions,
    cache: Option<PathBuf>,
    gap_s: f64,
    json: Option<&Path>,
) -> Result<(), Failure> {
    if options.steps == 0 {
        return Err(("--steps: expected at least 1".into(), 2));
    }
    let dataset = dataset_options(gap_s)?;
    let harl = harl::Config::default();
    let policy = Policy::load(dir, harl).map_err(|e| (e, 2))?;
    let prepared = prepare(
        data,
        &dir.join("encoder"),
        (policy.config.attention, policy.config.risk_inputs()),
        cache,
        &dataset,
    )?;
    let bar = bar(options.steps, "steps");
    bar.set_message("fitted Q evaluation");
    let estimate = ope::fqe(&policy, &prepared.set, options, &mut |s| {
        bar.set_position(s)
    })
    .map_err(|e| (format!("{}: {e}", prepared.data.join(", ")), e.exit_code()))?;
    bar.finish_and_clear();
    if let Some(path) = json {
        let text = serde_json::to_vec_pretty(&estimate).map_err(|e| (e.to_string(), 1))?;
        fit::write_atomic(path, &text).map_err(|e| (e.to_string(), e.exit_code()))?;
    }
    println!(
        "harl-train: ope of {}: estimated return {:.3} (95 % bootstrap interval {:.3} to {:.3}) over {} episodes; the logs' drivers got {:.3}",
        dir.display(),
        estimate.estimate,
        estimate.low,
        estimate.high,
        estimate.episodes,
        estimate.behaviour_return
    );
    Ok(())
}

/// What `eval` writes besides its table.
struct EvalOutputs<'a> {
    json: Option<&'a Path>,
    trace: Option<&'a Path>,
    record: Option<&'a Path>,
}

fn eval_cmd(
    driver: (Option<&Path>, Option<RiskInputs>, Option<usize>),
    episodes: u64,
    traffic: &[Traffic],
    occlusion: &[Occlusion],
    seed: u64,
    out: EvalOutputs<'_>,
) -> Result<(), Failure> {
    let EvalOutputs {
        json,
        trace,
        record,
    } = out;
    if episodes == 0 {
        return Err(("--episodes: expected at least 1".into(), 2));
    }
    let harl = harl::Config::default();
    let (dir, obey, q_select) = driver;
    let policy = match dir {
        Some(dir) => {
            let mut policy = Policy::load(dir, harl.clone()).map_err(|e| (e, 2))?;
            eval::check_seed(&policy.config, seed, dir).map_err(|e| (e, 2))?;
            if let Some(k) = q_select {
                policy = policy.with_q_select(dir, k).map_err(|e| (e, 2))?;
            }
            Some(policy)
        }
        None => None,
    };
    let (driver, name) = match (&policy, dir, &obey) {
        (Some(p), Some(dir), _) => (eval::Driver::Policy(p), dir.display().to_string()),
        (None, _, Some(inputs)) => (
            eval::Driver::ObeyRisk(inputs),
            format!("obey-risk {}", inputs.name()),
        ),
        _ => return Err(("expected --policy or --obey-risk".into(), 2)),
    };
    // The recorded episodes name their driver: the policy directory's name, or
    // obey-risk.
    let mut recorder = match record {
        Some(path) => {
            let driver = match dir {
                Some(dir) => dir.file_name().map_or_else(
                    || dir.display().to_string(),
                    |n| n.to_string_lossy().into_owned(),
                ),
                None => "obey-risk".to_string(),
            };
            Some(eval::Recorder::create(path, &driver).map_err(|e| (e, 1))?)
        }
        None => None,
    };
    let settings: Vec<Setting> = eval::all_settings()
        .into_iter()
        .filter(|s| traffic.is_empty() || traffic.contains(&s.traffic))
        .filter(|s| occlusion.is_empty() || occlusion.contains(&s.occlusion))
        .collect();
    let bar = bar(episodes * settings.len() as u64, "episodes");
    bar.set_message("collision test");
    let started = std::time::Instant::now();
    let mut lines = Vec::new();
    let cells = eval::run_driver_settings(
        driver,
        &harl,
        &settings,
        episodes,
        seed,
        &mut |t| {
            bar.inc(1);
            if trace.is_some() {
                lines.extend(serde_json::to_vec(t).expect("a trace serialises"));
                lines.push(b'\n');
            }
        },
        recorder.as_mut(),
    )
    .map_err(|e| (format!("{name}: {e}"), 1))?;
    bar.finish_and_clear();
    if let Some(recorder) = recorder {
        recorder.finish(seed).map_err(|e| (e, 1))?;
    }
    if let Some(path) = trace {
        fit::write_atomic(path, &lines).map_err(|e| (e.to_string(), e.exit_code()))?;
    }
    let report = Report {
        policy: name.clone(),
        seed,
        cells,
    };
    print!("{}", eval::table(&report));
    if let Some(path) = json {
        let text = serde_json::to_vec_pretty(&report).map_err(|e| (e.to_string(), 1))?;
        fit::write_atomic(path, &text).map_err(|e| (e.to_string(), e.exit_code()))?;
    }
    println!(
        "harl-train: eval of {name}: {} episodes in {} settings, {:.0} s",
        episodes * settings.len() as u64,
        settings.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn dataset(data: &[PathBuf], gap_s: f64, json: bool) -> Result<(), Failure> {
    let options = dataset_options(gap_s)?;
    let mut reader = DatasetReader::new(&options);
    for path in data {
        let name = path.display().to_string();
        let file =
            std::fs::File::open(path).map_err(|e| (format!("{name}: cannot open: {e}"), 3))?;
        reader
            .read_log(std::io::BufReader::new(file), &name, &mut |_| ())
            .map_err(|e| (e.to_string(), e.exit_code()))?;
    }
    let report = reader.finish();
    if json {
        let text = serde_json::to_string_pretty(&report)
            .map_err(|e| (format!("cannot write JSON: {e}"), 1))?;
        println!("{text}");
    } else {
        let ends: Vec<String> = report
            .episodes
            .iter()
            .map(|(end, n)| {
                format!(
                    "{n} {}",
                    serde_json::to_value(end).map_or_else(
                        |_| String::new(),
                        |v| v.as_str().unwrap_or_default().to_string()
                    )
                )
            })
            .collect();
        let skipped: Vec<String> = report
            .skipped
            .iter()
            .map(|(why, n)| format!("{n} {why}"))
            .collect();
        println!(
            "harl-train: {} logs: {} transitions from {} labelled frames; {} episodes ({}){}",
            report.logs,
            report.transitions,
            report.frames,
            report.episode_count(),
            ends.join(", "),
            if skipped.is_empty() {
                String::new()
            } else {
                format!("; skipped {}", skipped.join("; "))
            }
        );
    }
    Ok(())
}

fn main() {
    harl_train::malloc::restart_tuned();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Dataset { data, gap_s, json } => dataset(&data, gap_s, json),
        Command::Segment {
            data,
            out,
            width,
            decoder_min,
            input_skip,
            steps,
            batch_size,
            learning_rate,
            dice_weight,
            no_augment,
            crop,
            focus,
            focus_on,
            heldout,
            val_frames,
            val_every,
            checkpoint_every,
            buffer,
            seed,
            config,
            resume,
        } => {
            let options = SegmentOptions {
                width,
                decoder_min,
                input_skip,
                steps,
                batch_size,
                learning_rate,
                dice_weight,
                seed,
                buffer,
                augment: if no_augment {
                    Augment::OFF
                } else {
                    Augment::default()
                },
                crop,
                focus,
                focus_on,
                heldout,
                val_frames,
                val_every,
                checkpoint_every,
                resume,
                out,
                ..SegmentOptions::default()
            };
            segment_cmd(&data, config.as_deref(), &options)
        }
        Command::Encoder {
            data,
            out,
            steps,
            batch_size,
            width,
            object_weight,
            seed,
            gap_s,
        } => {
            let options = PretrainOptions {
                config: EncoderConfig {
                    width,
                    ..EncoderConfig::default()
                },
                steps,
                batch_size,
                seed,
                object_weight,
                out,
                ..PretrainOptions::default()
            };
            encoder_cmd(&data, &options, gap_s)
        }
        Command::Fit {
            algo,
            data,
            encoder,
            out,
            steps,
            batch_size,
            seed,
            uds,
            no_attention,
            risk_features,
            resume,
            heldout,
            log_every,
            checkpoint_every,
            cache,
            gap_s,
            history,
            history_stride,
            cql_lagrange,
            accept_by_sim,
            accept_every,
            trust,
            expectile,
            temperature,
            alpha,
            inputs,
        } => {
            let inputs = Inputs::of(&inputs);
            let options = FitOptions {
                algo: match algo {
                    Algo::Iql => AlgoKind::Iql,
                    Algo::Bc => AlgoKind::Bc,
                    Algo::Cql => AlgoKind::Cql,
                    Algo::Td3Bc => AlgoKind::Td3Bc,
                    Algo::Bppo => AlgoKind::Bppo,
                },
                steps,
                batch_size,
                seed,
                uds,
                heldout,
                log_every,
                checkpoint_every,
                resume,
                out,
                history: History {
                    frames: history,
                    stride: history_stride,
                },
                cql_lagrange,
                accept_by_sim: accept_by_sim.unwrap_or(0),
                accept_every: accept_every
                    .unwrap_or(FitOptions::default_accept_every(accept_by_sim.is_some())),
                trust,
                expectile,
                temperature,
                alpha,
                inputs,
            };
            fit_cmd(
                &data,
                &encoder,
                &options,
                (!no_attention, risk_features),
                cache,
                gap_s,
            )
        }
        Command::Table {
            data,
            out,
            encoder,
            steps,
            batch_size,
            seed,
            uds,
            episodes,
            eval_seed,
            accept_by_sim,
            trust,
            alpha,
            inputs,
            risk_features,
            cache,
            gap_s,
        } => {
            let inputs = Inputs::of(&inputs);
            let options = harl_train::table::TableOptions {
                out,
                steps,
                batch_size,
                seed,
                uds,
                episodes,
                eval_seed,
                accept_by_sim: accept_by_sim.unwrap_or(0),
                trust,
                alpha,
                inputs,
            };
            table_cmd(&data, encoder, &options, risk_features, cache, gap_s)
        }
        Command::Ope {
            policy,
            data,
            steps,
            seed,
            cache,
            gap_s,
            json,
        } => {
            let options = OpeOptions {
                steps,
                seed,
                ..OpeOptions::default()
            };
            ope_cmd(&policy, &data, &options, cache, gap_s, json.as_deref())
        }
        Command::Eval {
            policy,
            obey_risk,
            episodes,
            traffic,
            occlusion,
            seed,
            json,
            trace,
            record,
            q_select,
        } => eval_cmd(
            (policy.as_deref(), obey_risk, q_select),
            episodes,
            &traffic,
            &occlusion,
            seed,
            EvalOutputs {
                json: json.as_deref(),
                trace: trace.as_deref(),
                record: record.as_deref(),
            },
        ),
    };
    if let Err((message, code)) = result {
        eprintln!("harl-train: error: {message}");
        std::process::exit(code);
    }
}
