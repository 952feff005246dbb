//! `harl import a2d2`: one A2D2 sequence (camera frames, label images, bus signals) to
//! one MCAP log with INTERFACE.md's default topics.
//!
//! The layout read (README.md, "harl import a2d2", says which facts it relies on):
//! ```text
//! <root>/<package>/<date>_<time>/camera/cam_<camera>/<stamp>_camera_<cam>_<id>.png + .json
//! <root>/<package>/<date>_<time>/label/cam_<camera>/<stamp>_label_<cam>_<id>.png   (optional)
//! <root>/<package>/<date>_<time>/bus/<stamp>_bus_signals.json                      (optional)
//! <root>/cams_lidars.json, <root>/class_list.json      (or beside the package or sequence)
//! ```
//! `<package>` is camera_lidar_semantic, camera_lidar (sensor fusion, no labels, under a
//! city folder) or camera_lidar_semantic_bus; a sequence's bus signals may sit in a
//! sibling package's folder of the same name.
//!
//! [`plan`] finds the sequence ([`sequence`]), lists its frames, reads cams_lidars.json
//! ([`calibration`]) and the four bus signals harl needs ([`bus`]), and decides which
//! clock the bus is on. [`Plan::write`] then streams ([`frames`], [`write`]): a reader
//! thread reads, checks and converts one frame at a time and hands it over through a
//! channel of [`IN_FLIGHT`] frames; the writer merges frames with the bus samples in time
//! order. Times are the cameras' (cam_tstamp, microseconds) in nanoseconds; the bus
//! timestamps are taken as they are unless `--bus-clock-offset-s` shifts them, or no
//! frame falls inside their range unshifted and a shift of 37 s (UTC to TAI) puts frames
//! inside it ([`bus::choose_clock`]).

pub mod bus;
pub mod calibration;
pub mod frames;
pub mod sequence;
pub mod write;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub use bus::{ActionMapping, BusClock, ClockChoice, LEAP_SECONDS_S};
pub use sequence::{PACKAGES, Sequence};

use super::ImportError;
use super::classes::{ClassTable, Unknown};
use bus::{Bus, choose_clock, read_bus};
use calibration::{Calibration, read_calibration};
use sequence::{Frame, choose_sequence, find_above, find_bus, list_frames};

/// Converted frames waiting for the writer: bounds memory at a few frames.
pub const IN_FLIGHT: usize = 2;
/// Largest label image side decoded.
const MAX_SIDE: u32 = 16_384;

/// Flags of `harl import a2d2`.
#[derive(Debug, Clone, clap::Args)]
pub struct A2d2Args {
    /// The dataset root, a package folder (camera_lidar_semantic, camera_lidar,
    /// camera_lidar_semantic_bus) or one sequence folder.
    pub dir: PathBuf,
    /// Output MCAP log.
    #[arg(short, long)]
    pub output: PathBuf,
    /// The camera, as cams_lidars.json names it (frames in camera/cam_<CAMERA>/).
    #[arg(long, default_value = "front_center")]
    pub camera: String,
    /// The sequence folder's name (<date>_<time>) when DIR holds several.
    #[arg(long)]
    pub sequence: Option<String>,
    /// A class map (the shape of schemas/a2d2_classes.toml) in place of the built-in one.
    #[arg(long)]
    pub class_map: Option<PathBuf>,
    /// The bus signals json, in place of the one found for the sequence.
    #[arg(long)]
    pub bus: Option<PathBuf>,
    /// Import a sequence without bus signals (the log then has no speed, acceleration or
    /// action channels, and `harl label` needs them from elsewhere).
    #[arg(long)]
    pub allow_missing_bus: bool,
    /// cams_lidars.json, in place of the one found above the sequence.
    #[arg(long)]
    pub cams_lidars: Option<PathBuf>,
    /// Seconds added to bus timestamps to put them on the cameras' clock. Default: none,
    /// unless no frame falls inside the bus signals' time range as they are and a shift
    /// of 37 s (UTC to TAI) puts frames inside it.
    #[arg(long, allow_negative_numbers = true)]
    pub bus_clock_offset_s: Option<f64>,
    /// How pedal and brake become the action.
    #[command(flatten)]
    pub action: ActionMapping,
    /// zstd's compression workers, beside the thread that reads (default: all cores;
    /// the output's bytes are the same for any count).
    #[arg(long)]
    pub threads: Option<usize>,
    /// No progress bar and no summary line.
    #[arg(short, long)]
    pub quiet: bool,
}

/// Everything found before writing: what will be imported.
pub struct Plan {
    source: PathBuf,
    output: PathBuf,
    camera: String,
    sequence: Sequence,
    frames: Vec<Frame>,
    calibration: Calibration,
    bus: Option<Bus>,
    /// The bus clock's shift, when there is a bus.
    clock: Option<BusClock>,
    classes: ClassTable,
    class_list: Option<PathBuf>,
    action: ActionMapping,
    write_options: mcap::WriteOptions,
}

/// What an import did.
#[derive(Debug, Clone, Default)]
pub struct ImportReport {
    /// The sequence's name.
    pub sequence: String,
    /// Its package, when known.
    pub package: Option<String>,
    /// Camera frames written.
    pub frames: u64,
    /// Frames with a semantic map.
    pub labelled: u64,
    /// Frames of a labelled sequence without a label image.
    pub frames_without_label: u64,
    /// Pixels of colours not in the class map, and which.
    pub unknown: Unknown,
    /// Frames with any such pixel.
    pub frames_with_unknown: u64,
    /// Speed, acceleration and control messages written.
    pub bus_messages: u64,
    /// Frames more than half a second outside the bus signals' time range.
    pub frames_outside_bus: u64,
    /// How the bus timestamps were put on the cameras' clock.
    pub bus_clock: Option<BusClock>,
}

impl ImportReport {
    /// The one line printed at the end of a run.
    pub fn summary_line(&self, source: &str, seconds: f64) -> String {
        let mut line = format!(
            "harl: {source}: imported {} frames of {}{} ({} with semantic maps, {} bus messages) in {seconds:.2} s ({:.0} frames/s)",
            self.frames,
            self.package
                .as_ref()
                .map_or(String::new(), |p| format!("{p}/")),
            self.sequence,
            self.labelled,
            self.bus_messages,
            self.frames as f64 / seconds.max(1e-9),
        );
        if self.frames_without_label > 0 {
            line.push_str(&format!(
                "; {} frames without a label image",
                self.frames_without_label
            ));
        }
        if self.unknown.pixels > 0 {
            let colours: Vec<String> = self
                .unknown
                .colours()
                .iter()
                .take(5)
                .map(|(c, n)| format!("{c} {n} px"))
                .collect();
            line.push_str(&format!(
                "; unknown colours (as Unlabeled): {} px in {} of {} frames ({})",
                self.unknown.pixels,
                self.frames_with_unknown,
                self.frames,
                colours.join(", ")
            ));
        }
        if let Some(clock) = self.bus_clock
            && clock.choice != ClockChoice::SameClock
        {
            line.push_str(&format!("; {}", clock.describe()));
        }
        if self.frames_outside_bus > 0 {
            line.push_str(&format!(
                "; {} frames outside the bus signals' time range",
                self.frames_outside_bus
            ));
        }
        line
    }
}

fn usage(message: impl Into<String>) -> ImportError {
    ImportError::Usage(message.into())
}

fn name_of(path: &Path) -> String {
    path.file_name().map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// Finds and reads everything but the frames' pixels.
pub fn plan(args: &A2d2Args) -> Result<Plan, ImportError> {
    if args.threads == Some(0) {
        return Err(usage("--threads must be at least 1"));
    }
    if args.camera.is_empty()
        || !args
            .camera
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b == b'_')
    {
        return Err(usage(format!(
            "--camera: expected a camera name such as front_center, found {:?}",
            args.camera
        )));
    }
    if let Some(s) = args.bus_clock_offset_s
        && !(s.is_finite() && s.abs() <= 1e6)
    {
        return Err(usage(format!(
            "--bus-clock-offset-s: expected seconds (e.g. 37 for a bus on UTC and cameras on TAI), found {s}"
        )));
    }
    args.action.validate()?;
    let classes = match &args.class_map {
        Some(path) => {
            let text = crate::storage::tree::read(path)
                .and_then(|b| String::from_utf8(b).map_err(std::io::Error::other))
                .map_err(|e| ImportError::ClassMap {
                    file: path.display().to_string(),
                    entry: "file".into(),
                    expected: "a readable TOML file".into(),
                    found: e.to_string(),
                })?;
            ClassTable::parse(&text, &path.display().to_string())?
        }
        None => ClassTable::a2d2()?,
    };

    let sequence = choose_sequence(args)?;
    let frames = list_frames(&sequence, &args.camera)?;
    let cams_lidars = match &args.cams_lidars {
        Some(f) => f.clone(),
        None => find_above(&sequence.dir, "cams_lidars.json").ok_or_else(|| {
            ImportError::Missing {
                file: sequence.dir.display().to_string(),
                what: "cams_lidars.json",
                expected: "it in the sequence folder or up to three folders above (or give --cams-lidars FILE)".into(),
            }
        })?,
    };
    let calibration = read_calibration(&cams_lidars, &args.camera)?;

    let class_list = find_above(&sequence.dir, "class_list.json");
    if let (Some(file), Some(_)) = (&class_list, &sequence.labels_dir) {
        check_class_list(file, &classes)?;
    }

    let bus_file = args
        .bus
        .clone()
        .or_else(|| find_bus(&sequence.dir, &sequence.name));
    let mut bus = match bus_file {
        Some(file) => Some(read_bus(&file, &args.action)?),
        None if args.allow_missing_bus => {
            tracing::warn!(
                "{}: no bus signals: the log has no speed, acceleration or action",
                sequence.dir.display()
            );
            None
        }
        None => {
            return Err(ImportError::Missing {
                file: sequence.dir.display().to_string(),
                what: "bus signals (speed, acceleration, pedal, brake)",
                expected: format!(
                    "bus/<YYYYMMDDHHMMSS>_bus_signals.json in it or in <package>/{}/bus/ beside its package; give --bus FILE, or --allow-missing-bus to import without speed",
                    sequence.name
                ),
            });
        }
    };
    let clock = match bus.as_mut() {
        Some(bus) => {
            let times: Vec<u64> = frames.iter().map(|f| f.t_ns).collect();
            let clock = choose_clock(bus, &times, args.bus_clock_offset_s)?;
            bus.shift(clock.offset_s)?;
            if let ClockChoice::Detected { .. } = clock.choice {
                tracing::info!("{}: {}", bus.file.display(), clock.describe());
            }
            Some(clock)
        }
        None => None,
    };
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from));
    Ok(Plan {
        source: args.dir.clone(),
        output: args.output.clone(),
        camera: args.camera.clone(),
        sequence,
        frames,
        calibration,
        bus,
        clock,
        classes,
        class_list,
        action: args.action,
        // Camera frames are most of an import's bytes: their chunks go to zstd's
        // workers, at least one. zstd's output is the same for any number of workers
        // (though not the same as inline compression), so the bytes do not depend on
        // --threads.
        write_options: crate::mcap_io::write_options(&crate::Config::default().output)
            .compression_threads(u32::try_from(threads.max(1)).unwrap_or(u32::MAX)),
    })
}

/// Warns about colours the dataset lists that the class map lacks.
fn check_class_list(file: &Path, classes: &ClassTable) -> Result<(), ImportError> {
    let bytes = crate::storage::tree::read(file).map_err(|e| ImportError::read(file, e))?;
    let listed: BTreeMap<String, String> = serde_json::from_slice(&bytes).map_err(|e| {
        ImportError::invalid(file, "class list", "{\"#rrggbb\": \"class name\", ...}", e)
    })?;
    let missing = classes.missing_from(&listed);
    if !missing.is_empty() {
        let names: Vec<String> = missing.iter().map(|(c, n)| format!("{c} {n}")).collect();
        tracing::warn!(
            "{}: {} classes not in class map {} ({}): {}; their pixels count as Unlabeled",
            file.display(),
            missing.len(),
            classes.name,
            classes.source,
            names.join(", ")
        );
    }
    Ok(())
}
