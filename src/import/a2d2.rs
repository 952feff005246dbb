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
//! [`plan`] finds the sequence, lists its frames in file-name order, reads their small
//! json files (checking cam_tstamp increases), cams_lidars.json and the four bus signals
//! harl needs. [`Plan::write`] then streams: a reader thread reads, checks and converts
//! one frame at a time and hands it over through a channel of [`IN_FLIGHT`] frames; the
//! writer merges frames with the bus samples in time order. All times are TAI
//! nanoseconds: cam_tstamp is TAI microseconds; the bus is UTC microseconds, moved onto
//! TAI by `--bus-clock-offset-s` (37 s).

use std::collections::BTreeMap;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};

use image::ImageDecoder as _;
use prost::Message as _;
use serde::Deserialize;

use super::classes::{ClassTable, Unknown};
use super::{ImportError, LogOut, class_map_image, compressed_image};
use crate::error::Error;
use crate::files::AtomicFile;
use crate::pipeline::Progress;
use crate::proto::{self, foxglove};

/// The dataset's packages, as their folders are named.
pub const PACKAGES: [&str; 3] = [
    "camera_lidar_semantic",
    "camera_lidar",
    "camera_lidar_semantic_bus",
];
/// Converted frames waiting for the writer: bounds memory at a few frames.
pub const IN_FLIGHT: usize = 2;
/// Largest label image side decoded.
const MAX_SIDE: u32 = 16_384;
/// How deep below DIR sequences are looked for (root / city / package / sequence).
const SEARCH_DEPTH: usize = 3;
/// Folders inside a sequence, never sequences themselves.
const SEQUENCE_PARTS: [&str; 5] = ["camera", "label", "lidar", "bus", "label3D"];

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
    /// Seconds added to bus timestamps to put them on the cameras' TAI clock (A2D2's bus
    /// signals are UTC, 37 s behind TAI).
    #[arg(long, default_value_t = 37.0, allow_negative_numbers = true)]
    pub bus_clock_offset_s: f64,
    /// How pedal and brake become the action.
    #[command(flatten)]
    pub action: ActionMapping,
    /// Threads for compression (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// No progress bar and no summary line.
    #[arg(short, long)]
    pub quiet: bool,
}

/// The action in [-1, 1] from accelerator pedal and brake pressure: braking (brake
/// pressure above `brake_threshold_bar`) gives `-min(brake / full_brake_bar, 1)`,
/// otherwise the pedal gives `min(pedal / full_pedal_pct, 1)`. Braking wins when both
/// are pressed.
#[derive(Debug, Clone, Copy, PartialEq, clap::Args)]
pub struct ActionMapping {
    /// Brake pressure (bar) above which the action is braking; below it the pressure
    /// is taken as noise or a foot resting on the pedal.
    #[arg(long, default_value_t = 1.0)]
    pub brake_threshold_bar: f64,
    /// Brake pressure (bar) that counts as full braking, action -1.
    #[arg(long, default_value_t = 100.0)]
    pub full_brake_bar: f64,
    /// Accelerator pedal position (percent; 100 = fully pressed) that counts as full
    /// throttle, action 1.
    #[arg(long, default_value_t = 100.0)]
    pub full_pedal_pct: f64,
}

impl Default for ActionMapping {
    fn default() -> Self {
        Self {
            brake_threshold_bar: 1.0,
            full_brake_bar: 100.0,
            full_pedal_pct: 100.0,
        }
    }
}

impl ActionMapping {
    /// Checks the thresholds make a mapping onto [-1, 1].
    pub fn validate(&self) -> Result<(), ImportError> {
        let usage = |flag: &str, expected: &str, v: f64| {
            Err(ImportError::Usage(format!(
                "--{flag}: expected {expected}, found {v}"
            )))
        };
        if !(self.full_brake_bar.is_finite() && self.full_brake_bar > 0.0) {
            return usage("full-brake-bar", "a number > 0", self.full_brake_bar);
        }
        if !(self.brake_threshold_bar.is_finite()
            && (0.0..self.full_brake_bar).contains(&self.brake_threshold_bar))
        {
            return usage(
                "brake-threshold-bar",
                "a number >= 0 and below --full-brake-bar",
                self.brake_threshold_bar,
            );
        }
        if !(self.full_pedal_pct > 0.0 && self.full_pedal_pct <= 100.0) {
            return usage(
                "full-pedal-pct",
                "a number in (0, 100]",
                self.full_pedal_pct,
            );
        }
        Ok(())
    }

    /// The action for a pedal position (percent) and a brake pressure (bar).
    pub fn action(&self, pedal_pct: f64, brake_bar: f64) -> f64 {
        if brake_bar > self.brake_threshold_bar {
            -(brake_bar / self.full_brake_bar).min(1.0)
        } else {
            (pedal_pct / self.full_pedal_pct).clamp(0.0, 1.0)
        }
    }

    /// The mapping in words, for the metadata record.
    pub fn describe(&self) -> String {
        format!(
            "brake_pressure > {} bar: -min(brake_pressure / {} bar, 1); else min(accelerator_pedal / {} %, 1) (0 when released)",
            self.brake_threshold_bar, self.full_brake_bar, self.full_pedal_pct
        )
    }
}

/// The sequence folder chosen.
#[derive(Debug, Clone)]
pub struct Sequence {
    /// Its folder.
    pub dir: PathBuf,
    /// Its name (`<date>_<time>`).
    pub name: String,
    /// The package folder it sits in, when it is one of [`PACKAGES`].
    pub package: Option<String>,
    /// `camera/cam_<camera>`.
    pub frames_dir: PathBuf,
    /// `label/cam_<camera>`, when it exists.
    pub labels_dir: Option<PathBuf>,
}

/// One camera frame as listed.
#[derive(Debug, Clone)]
struct Frame {
    png: PathBuf,
    label: Option<PathBuf>,
    t_ns: u64,
}

/// The camera's calibration from cams_lidars.json.
#[derive(Debug, Clone)]
struct Calibration {
    file: PathBuf,
    width: u32,
    height: u32,
    /// CamMatrix, row-major.
    k: [f64; 9],
    lens: String,
    original: serde_json::Value,
    distortion: serde_json::Value,
}

/// One sample of the bus, on the TAI clock.
#[derive(Debug, Clone, Copy, PartialEq)]
enum BusValue {
    Speed { kmh: f64 },
    Acceleration(f64),
    Control { action: f64, pedal: f64, brake: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct BusEvent {
    t_ns: u64,
    value: BusValue,
}

/// The bus signals harl uses, merged into one time-ordered list.
#[derive(Debug, Clone)]
struct Bus {
    file: PathBuf,
    events: Vec<BusEvent>,
    speed_samples: u64,
    acceleration_samples: u64,
    control_messages: u64,
    /// First and last speed sample, TAI ns.
    speed_range: Option<(u64, u64)>,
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
    bus_clock_offset_s: f64,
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

/// The folders inside `dir`, sorted; unreadable entries are skipped.
fn subfolders(dir: &Path) -> Result<Vec<PathBuf>, ImportError> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| ImportError::read(dir, e))?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    out.sort();
    Ok(out)
}

fn is_sequence(dir: &Path, camera: &str) -> bool {
    dir.join("camera").join(format!("cam_{camera}")).is_dir()
}

fn find_sequences(dir: &Path, camera: &str, depth: usize, out: &mut Vec<PathBuf>) {
    let Ok(children) = subfolders(dir) else {
        return;
    };
    for child in children {
        let name = name_of(&child);
        if name.starts_with('.') || SEQUENCE_PARTS.contains(&name.as_str()) {
            continue;
        }
        if is_sequence(&child, camera) {
            out.push(child);
        } else if depth > 1 {
            find_sequences(&child, camera, depth - 1, out);
        }
    }
}

/// The bus signals file of a sequence: in its own `bus/` folder, else in the `bus/`
/// folder of the same-named sequence of a sibling package.
fn find_bus(seq: &Path, name: &str) -> Option<PathBuf> {
    let in_folder = |bus: PathBuf| -> Option<PathBuf> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&bus)
            .ok()?
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| name_of(p).ends_with("_bus_signals.json") && p.is_file())
            .collect();
        files.sort();
        files.into_iter().next()
    };
    if let Some(f) = in_folder(seq.join("bus")) {
        return Some(f);
    }
    let root = seq.parent()?.parent()?;
    subfolders(root)
        .ok()?
        .into_iter()
        .filter(|package| Some(package.as_path()) != seq.parent())
        .find_map(|package| in_folder(package.join(name).join("bus")))
}

/// `name` in the sequence folder or up to three folders above it.
fn find_above(seq: &Path, name: &str) -> Option<PathBuf> {
    seq.ancestors()
        .take(4)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

fn choose_sequence(args: &A2d2Args) -> Result<Sequence, ImportError> {
    let dir = &args.dir;
    let camera = &args.camera;
    let mut found = Vec::new();
    if is_sequence(dir, camera) {
        found.push(dir.clone());
    } else {
        // Reading DIR itself must work: a missing folder is named as such.
        subfolders(dir)?;
        find_sequences(dir, camera, SEARCH_DEPTH, &mut found);
    }
    if found.is_empty() {
        let mut looked_for = format!(
            "camera/cam_{camera}/ in it, in <sequence>/, <package>/<sequence>/ or <city>/<package>/<sequence>/ below it (packages: {})",
            PACKAGES.join(", ")
        );
        let cameras: Vec<String> = subfolders(&dir.join("camera"))
            .unwrap_or_default()
            .iter()
            .map(|p| name_of(p))
            .filter(|n| n.starts_with("cam_"))
            .collect();
        if !cameras.is_empty() {
            looked_for.push_str(&format!(
                "; its camera/ has {} (see --camera)",
                cameras.join(", ")
            ));
        }
        return Err(ImportError::NotFound {
            dir: dir.display().to_string(),
            dataset: "A2D2",
            looked_for,
        });
    }
    if let Some(wanted) = &args.sequence {
        let names: Vec<String> = found.iter().map(|p| name_of(p)).collect();
        found.retain(|p| &name_of(p) == wanted);
        if found.is_empty() {
            return Err(ImportError::NotFound {
                dir: dir.display().to_string(),
                dataset: "A2D2",
                looked_for: format!("sequence {wanted} (found {})", dedup(names).join(", ")),
            });
        }
    }
    let names = dedup(found.iter().map(|p| name_of(p)).collect());
    if names.len() > 1 {
        return Err(usage(format!(
            "{}: holds {} sequences ({}): give --sequence NAME, or a sequence folder",
            dir.display(),
            names.len(),
            names.join(", ")
        )));
    }
    // One sequence, perhaps in several packages: the copy with labels, then with bus
    // signals, is the most complete.
    let labels = |p: &PathBuf| p.join("label").join(format!("cam_{camera}")).is_dir();
    let score = |p: &PathBuf| (labels(p), p.join("bus").is_dir());
    let best = found
        .iter()
        .max_by(|a, b| score(a).cmp(&score(b)).then_with(|| b.cmp(a)))
        .cloned()
        .ok_or_else(|| usage("no sequence"))?;
    let package = best
        .parent()
        .map(name_of)
        .filter(|p| PACKAGES.contains(&p.as_str()));
    let labels_dir = best.join("label").join(format!("cam_{camera}"));
    Ok(Sequence {
        name: name_of(&best),
        package,
        frames_dir: best.join("camera").join(format!("cam_{camera}")),
        labels_dir: labels_dir.is_dir().then_some(labels_dir),
        dir: best,
    })
}

fn dedup(mut names: Vec<String>) -> Vec<String> {
    names.sort();
    names.dedup();
    names
}

/// cam_tstamp of a frame json, checked against the camera's name.
fn frame_time(json: &Path, camera: &str) -> Result<u64, ImportError> {
    let bytes = std::fs::read(json).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => ImportError::Missing {
            file: json.with_extension("png").display().to_string(),
            what: "frame json",
            expected: format!("{} beside it", name_of(json)),
        },
        _ => ImportError::read(json, e),
    })?;
    let value: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| ImportError::invalid(json, "frame json", "a JSON object", e))?;
    let object = value
        .as_object()
        .ok_or_else(|| ImportError::invalid(json, "frame json", "a JSON object", &value))?;
    let t = object.get("cam_tstamp").ok_or_else(|| {
        ImportError::invalid(
            json,
            "cam_tstamp",
            "the frame's time (TAI microseconds)",
            "no cam_tstamp key",
        )
    })?;
    let t = t.as_u64().ok_or_else(|| {
        ImportError::invalid(
            json,
            "cam_tstamp",
            "TAI microseconds as a whole number >= 0",
            t,
        )
    })?;
    if let Some(name) = object.get("cam_name").and_then(|n| n.as_str())
        && name != camera
    {
        return Err(ImportError::invalid(json, "cam_name", camera, name));
    }
    t.checked_mul(1000)
        .ok_or_else(|| ImportError::invalid(json, "cam_tstamp", "a time before the year 2554", t))
}

fn list_frames(seq: &Sequence, camera: &str) -> Result<Vec<Frame>, ImportError> {
    let token = format!("_camera_{}_", camera.replace('_', ""));
    let mut pngs: Vec<PathBuf> = std::fs::read_dir(&seq.frames_dir)
        .map_err(|e| ImportError::read(&seq.frames_dir, e))?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            let n = name_of(p);
            n.ends_with(".png") && n.contains(&token)
        })
        .collect();
    if pngs.is_empty() {
        return Err(ImportError::NotFound {
            dir: seq.frames_dir.display().to_string(),
            dataset: "A2D2",
            looked_for: format!("camera frames *{token}<id>.png"),
        });
    }
    // Frame ids are zero-padded, so name order is recording order; cam_tstamp must agree.
    pngs.sort();
    let mut frames: Vec<Frame> = Vec::with_capacity(pngs.len());
    for png in pngs {
        let json = png.with_extension("json");
        let t_ns = frame_time(&json, camera)?;
        if let Some(last) = frames.last()
            && t_ns <= last.t_ns
        {
            return Err(ImportError::invalid(
                &json,
                "cam_tstamp",
                format!(
                    "a time after {} (the frame before, {})",
                    last.t_ns / 1000,
                    name_of(&last.png.with_extension("json"))
                ),
                format!(
                    "{}: the timestamp goes {}",
                    t_ns / 1000,
                    if t_ns == last.t_ns {
                        "nowhere"
                    } else {
                        "backwards"
                    }
                ),
            ));
        }
        let label = seq.labels_dir.as_ref().and_then(|dir| {
            let path = dir.join(name_of(&png).replacen("_camera_", "_label_", 1));
            path.is_file().then_some(path)
        });
        frames.push(Frame { png, label, t_ns });
    }
    Ok(frames)
}

fn matrix(file: &Path, key: &str, v: Option<&serde_json::Value>) -> Result<[f64; 9], ImportError> {
    let found = v.map_or("nothing".to_string(), |v| v.to_string());
    let rows = v.and_then(|v| v.as_array()).filter(|r| r.len() == 3);
    let mut k = [0.0; 9];
    let mut ok = rows.is_some();
    for (r, row) in rows.into_iter().flatten().enumerate() {
        match row.as_array().filter(|c| c.len() == 3) {
            Some(cols) => {
                for (c, x) in cols.iter().enumerate() {
                    match x.as_f64() {
                        Some(x) => k[r * 3 + c] = x,
                        None => ok = false,
                    }
                }
            }
            None => ok = false,
        }
    }
    if ok && k[0] > 0.0 && k[4] > 0.0 {
        Ok(k)
    } else {
        Err(ImportError::invalid(
            file,
            key,
            "a 3x3 matrix of numbers with fx, fy > 0",
            found,
        ))
    }
}

fn read_calibration(file: &Path, camera: &str) -> Result<Calibration, ImportError> {
    let bytes = std::fs::read(file).map_err(|e| ImportError::read(file, e))?;
    let value: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| ImportError::invalid(file, "cams_lidars.json", "a JSON object", e))?;
    let cameras = value.get("cameras").and_then(|c| c.as_object());
    let Some(cam) = cameras.and_then(|c| c.get(camera)) else {
        let names: Vec<&str> = cameras
            .map(|c| c.keys().map(String::as_str).collect())
            .unwrap_or_default();
        return Err(ImportError::invalid(
            file,
            format!("cameras.{camera}"),
            "the camera's calibration",
            if names.is_empty() {
                "no cameras".to_string()
            } else {
                format!("cameras {}", names.join(", "))
            },
        ));
    };
    let key = |k: &str| format!("cameras.{camera}.{k}");
    let k = matrix(file, &key("CamMatrix"), cam.get("CamMatrix"))?;
    let resolution = cam.get("Resolution");
    let size = resolution
        .and_then(|r| r.as_array())
        .filter(|r| r.len() == 2)
        .and_then(|r| Some((r[0].as_u64()?, r[1].as_u64()?)))
        .filter(|&(w, h)| {
            (1..=u64::from(MAX_SIDE)).contains(&w) && (1..=u64::from(MAX_SIDE)).contains(&h)
        });
    let Some((width, height)) = size else {
        return Err(ImportError::invalid(
            file,
            key("Resolution"),
            "[width, height] in pixels",
            resolution.map_or("nothing".to_string(), |r| r.to_string()),
        ));
    };
    Ok(Calibration {
        file: file.to_path_buf(),
        width: width as u32,
        height: height as u32,
        k,
        lens: cam
            .get("Lens")
            .and_then(|l| l.as_str())
            .unwrap_or("")
            .to_string(),
        original: cam
            .get("CamMatrixOriginal")
            .cloned()
            .unwrap_or(serde_json::Value::Null),
        distortion: cam
            .get("Distortion")
            .cloned()
            .unwrap_or(serde_json::Value::Null),
    })
}

/// The bus signals file: only the four signals harl needs are kept; serde skips the
/// rest without building them.
#[derive(Deserialize)]
struct BusFile {
    vehicle_speed: Option<Signal>,
    acceleration_x: Option<Signal>,
    accelerator_pedal: Option<Signal>,
    brake_pressure: Option<Signal>,
}

#[derive(Deserialize)]
struct Signal {
    unit: Option<String>,
    /// [t_us (UTC), value] pairs.
    values: Vec<(u64, f64)>,
}

fn signal(
    file: &Path,
    name: &str,
    unit: &str,
    s: Option<Signal>,
    offset_us: i64,
) -> Result<Option<Vec<(u64, f64)>>, ImportError> {
    let Some(s) = s else {
        return Ok(None);
    };
    if s.unit.as_deref() != Some(unit) {
        return Err(ImportError::invalid(
            file,
            format!("{name}.unit"),
            unit,
            s.unit.map_or("null".to_string(), |u| format!("{u:?}")),
        ));
    }
    let mut out = Vec::with_capacity(s.values.len());
    for (t_us, v) in s.values {
        let t_ns = i128::from(t_us)
            .checked_add(i128::from(offset_us))
            .map(|t| t * 1000)
            .and_then(|t| u64::try_from(t).ok())
            .ok_or_else(|| {
                ImportError::invalid(
                    file,
                    format!("{name}.values"),
                    "timestamps that stay after 1970 and before 2554 on the TAI clock",
                    t_us,
                )
            })?;
        out.push((t_ns, v));
    }
    out.sort_by_key(|&(t, _)| t);
    Ok(Some(out))
}

fn read_bus(file: &Path, offset_us: i64, mapping: &ActionMapping) -> Result<Bus, ImportError> {
    let f = std::fs::File::open(file).map_err(|e| ImportError::read(file, e))?;
    let parsed: BusFile =
        serde_json::from_reader(BufReader::with_capacity(1 << 20, f)).map_err(|e| {
            ImportError::invalid(
                file,
                "bus signals",
                "{\"<signal>\": {\"unit\": ..., \"values\": [[t_us, value], ...]}, ...}",
                e,
            )
        })?;
    let required = |name: &str, s: Option<Vec<(u64, f64)>>| {
        s.ok_or_else(|| ImportError::invalid(file, name, "a signal {\"unit\", \"values\"}", "none"))
    };
    let speed = required(
        "vehicle_speed",
        signal(
            file,
            "vehicle_speed",
            "Unit_KiloMeterPerHour",
            parsed.vehicle_speed,
            offset_us,
        )?,
    )?;
    let acceleration = required(
        "acceleration_x",
        signal(
            file,
            "acceleration_x",
            "Unit_MeterPerSeconSquar",
            parsed.acceleration_x,
            offset_us,
        )?,
    )?;
    let pedal = signal(
        file,
        "accelerator_pedal",
        "Unit_PerCent",
        parsed.accelerator_pedal,
        offset_us,
    )?;
    let brake = signal(
        file,
        "brake_pressure",
        "Unit_Bar",
        parsed.brake_pressure,
        offset_us,
    )?;
    let control = match (&pedal, &brake) {
        (Some(p), Some(b)) => control_events(p, b, mapping),
        _ => {
            tracing::warn!(
                "{}: no {}: the log gets no /vehicle/control (action)",
                file.display(),
                if pedal.is_none() {
                    "accelerator_pedal"
                } else {
                    "brake_pressure"
                }
            );
            Vec::new()
        }
    };
    let speed_range = speed.first().zip(speed.last()).map(|(a, b)| (a.0, b.0));
    let mut events: Vec<BusEvent> =
        Vec::with_capacity(speed.len() + acceleration.len() + control.len());
    events.extend(speed.iter().map(|&(t_ns, kmh)| BusEvent {
        t_ns,
        value: BusValue::Speed { kmh },
    }));
    events.extend(acceleration.iter().map(|&(t_ns, a)| BusEvent {
        t_ns,
        value: BusValue::Acceleration(a),
    }));
    let control_messages = control.len() as u64;
    events.extend(control);
    // Stable: at one time, speed before acceleration before control.
    events.sort_by_key(|e| e.t_ns);
    Ok(Bus {
        file: file.to_path_buf(),
        events,
        speed_samples: speed.len() as u64,
        acceleration_samples: acceleration.len() as u64,
        control_messages,
        speed_range,
    })
}

/// One control message at every time pedal or brake was sampled, from the latest
/// value of each (starting once both have been seen).
fn control_events(pedal: &[(u64, f64)], brake: &[(u64, f64)], m: &ActionMapping) -> Vec<BusEvent> {
    let mut out = Vec::with_capacity(pedal.len().max(brake.len()));
    let (mut i, mut j) = (0, 0);
    let (mut p, mut b) = (None, None);
    while i < pedal.len() || j < brake.len() {
        let t = match (pedal.get(i), brake.get(j)) {
            (Some(x), Some(y)) => x.0.min(y.0),
            (Some(x), None) => x.0,
            (None, Some(y)) => y.0,
            (None, None) => break,
        };
        while let Some(&(tp, v)) = pedal.get(i)
            && tp == t
        {
            p = Some(v);
            i += 1;
        }
        while let Some(&(tb, v)) = brake.get(j)
            && tb == t
        {
            b = Some(v);
            j += 1;
        }
        if let (Some(pedal), Some(brake)) = (p, b) {
            out.push(BusEvent {
                t_ns: t,
                value: BusValue::Control {
                    action: m.action(pedal, brake),
                    pedal,
                    brake,
                },
            });
        }
    }
    out
}

/// Finds and reads everything but the frames' pixels.
pub fn plan(args: &A2d2Args) -> Result<Plan, Error> {
    if args.threads == Some(0) {
        return Err(usage("--threads must be at least 1").into());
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
        ))
        .into());
    }
    if !args.bus_clock_offset_s.is_finite() || args.bus_clock_offset_s.abs() > 1e6 {
        return Err(usage(format!(
            "--bus-clock-offset-s: expected seconds (37 for A2D2), found {}",
            args.bus_clock_offset_s
        ))
        .into());
    }
    args.action.validate()?;
    let classes = match &args.class_map {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| ImportError::ClassMap {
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

    let offset_us = (args.bus_clock_offset_s * 1e6).round() as i64;
    let bus_file = args
        .bus
        .clone()
        .or_else(|| find_bus(&sequence.dir, &sequence.name));
    let bus = match bus_file {
        Some(file) => Some(read_bus(&file, offset_us, &args.action)?),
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
            }
            .into());
        }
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
        bus_clock_offset_s: args.bus_clock_offset_s,
        classes,
        class_list,
        action: args.action,
        write_options: crate::bench::write_options(&crate::Config::default(), threads),
    })
}

/// Warns about colours the dataset lists that the class map lacks.
fn check_class_list(file: &Path, classes: &ClassTable) -> Result<(), ImportError> {
    let bytes = std::fs::read(file).map_err(|e| ImportError::read(file, e))?;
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

/// A frame read and converted, ready to write.
struct Prepared {
    t_ns: u64,
    image: Vec<u8>,
    semantic: Option<Vec<u8>>,
    unknown: Unknown,
}

/// Reads, checks and converts one frame; `pixels` is a reused decode buffer.
fn prepare(
    frame: &Frame,
    plan: &Plan,
    frame_id: &str,
    pixels: &mut Vec<u8>,
    warned_size: &mut bool,
) -> Result<Prepared, ImportError> {
    let png = std::fs::read(&frame.png).map_err(|e| ImportError::read(&frame.png, e))?;
    let header = super::png::check(&png)
        .map_err(|p| ImportError::invalid(&frame.png, "camera frame", p.expected, p.found))?;
    let calib = &plan.calibration;
    if (header.width, header.height) != (calib.width, calib.height) && !*warned_size {
        *warned_size = true;
        tracing::warn!(
            "{}: {}x{}, but {} gives the camera's Resolution as {}x{}: distances from the calibration will be off",
            frame.png.display(),
            header.width,
            header.height,
            calib.file.display(),
            calib.width,
            calib.height
        );
    }
    let mut unknown = Unknown::default();
    let semantic = match &frame.label {
        Some(label) => {
            let ids = class_ids(
                label,
                &plan.classes,
                (header.width, header.height),
                pixels,
                &mut unknown,
            )?;
            Some(class_map_image(
                frame.t_ns,
                frame_id,
                header.width,
                header.height,
                ids,
            ))
        }
        None => None,
    };
    Ok(Prepared {
        t_ns: frame.t_ns,
        image: compressed_image(frame.t_ns, frame_id, png),
        semantic,
        unknown,
    })
}

/// Decodes a label png (8-bit RGB, or RGBA with alpha ignored) to class ids.
fn class_ids(
    label: &Path,
    classes: &ClassTable,
    frame_size: (u32, u32),
    pixels: &mut Vec<u8>,
    unknown: &mut Unknown,
) -> Result<Vec<u8>, ImportError> {
    let bytes = std::fs::read(label).map_err(|e| ImportError::read(label, e))?;
    super::png::check(&bytes)
        .map_err(|p| ImportError::invalid(label, "label image", p.expected, p.found))?;
    let bad =
        |e: image::ImageError| ImportError::invalid(label, "label image", "a readable png", e);
    let decoder = image::codecs::png::PngDecoder::new(std::io::Cursor::new(&bytes)).map_err(bad)?;
    let (w, h) = decoder.dimensions();
    if (w, h) != frame_size {
        return Err(ImportError::invalid(
            label,
            "label image",
            format!(
                "{}x{}, the size of its camera frame",
                frame_size.0, frame_size.1
            ),
            format!("{w}x{h}"),
        ));
    }
    let channels = match decoder.color_type() {
        image::ColorType::Rgb8 => 3,
        image::ColorType::Rgba8 => 4,
        other => {
            return Err(ImportError::invalid(
                label,
                "label image",
                "8-bit RGB or RGBA colours",
                format!("{other:?}"),
            ));
        }
    };
    if w > MAX_SIDE || h > MAX_SIDE {
        return Err(ImportError::invalid(
            label,
            "label image",
            format!("at most {MAX_SIDE} pixels a side"),
            format!("{w}x{h}"),
        ));
    }
    pixels.resize(w as usize * h as usize * channels, 0);
    decoder.read_image(pixels).map_err(bad)?;
    let mut ids = Vec::new();
    classes.convert(pixels, channels, &mut ids, unknown);
    Ok(ids)
}

fn reader(plan: &Plan, frame_id: &str, tx: SyncSender<Result<Prepared, ImportError>>) {
    let mut pixels = Vec::new();
    let mut warned_size = false;
    for frame in &plan.frames {
        let prepared = prepare(frame, plan, frame_id, &mut pixels, &mut warned_size);
        let failed = prepared.is_err();
        if tx.send(prepared).is_err() || failed {
            return;
        }
    }
}

fn bus_message(value: BusValue) -> String {
    match value {
        BusValue::Speed { kmh } => {
            format!(r#"{{"speed_mps":{},"vehicle_speed_kmh":{kmh}}}"#, kmh / 3.6)
        }
        BusValue::Acceleration(a) => format!(r#"{{"linear_acceleration":{{"x":{a}}}}}"#),
        BusValue::Control {
            action,
            pedal,
            brake,
        } => format!(
            r#"{{"action":{action},"accelerator_pedal_pct":{pedal},"brake_pressure_bar":{brake}}}"#
        ),
    }
}

impl Plan {
    /// Camera frames to import.
    pub fn frame_count(&self) -> u64 {
        self.frames.len() as u64
    }

    /// The sequence chosen.
    pub fn sequence(&self) -> &Sequence {
        &self.sequence
    }

    fn calibration_message(&self, t_ns: u64, frame_id: &str) -> Vec<u8> {
        let c = &self.calibration;
        let k = c.k.to_vec();
        foxglove::CameraCalibration {
            timestamp: Some(proto::timestamp(t_ns)),
            frame_id: frame_id.to_string(),
            width: c.width,
            height: c.height,
            // CamMatrix describes the undistorted camera; the frames are passed through
            // as recorded (README: "harl import a2d2").
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: k.clone(),
            r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: vec![
                k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
            ],
        }
        .encode_to_vec()
    }

    /// Writes the log: frames one at a time, merged with the bus samples in time order,
    /// to the output file (through a temporary file) or, for `-`, to standard output.
    pub fn write(self, progress: &dyn Progress) -> Result<ImportReport, Error> {
        if self.output.as_os_str() == "-" {
            let sink = mcap::write::NoSeek::new(BufWriter::new(std::io::stdout()));
            let options = self.write_options.clone().disable_seeking(true);
            let (report, sink) = self.write_into(sink, options, "<stdout>", progress)?;
            let mut out = sink.into_inner();
            std::io::Write::flush(&mut out).map_err(|e| Error::Write {
                file: "<stdout>".into(),
                message: e.to_string(),
            })?;
            return Ok(report);
        }
        let out_name = self.output.display().to_string();
        let (guard, file) = AtomicFile::create(&self.output)?;
        let options = self.write_options.clone();
        let (report, sink) = self.write_into(BufWriter::new(file), options, &out_name, progress)?;
        let file = sink.into_inner().map_err(|e| Error::Write {
            file: out_name.clone(),
            message: e.error().to_string(),
        })?;
        guard.commit(file)?;
        Ok(report)
    }

    fn write_into<W: std::io::Write + std::io::Seek>(
        &self,
        sink: W,
        options: mcap::WriteOptions,
        out_name: &str,
        progress: &dyn Progress,
    ) -> Result<(ImportReport, W), Error> {
        let log = LogOut::new(
            sink,
            options,
            out_name,
            self.sequence.labels_dir.is_some(),
            self.bus.is_some(),
        )?;
        let frame_id = format!("cam_{}", self.camera);
        let (report, log) = std::thread::scope(|s| {
            let (tx, rx) = sync_channel(IN_FLIGHT);
            let plan = self;
            let id = frame_id.as_str();
            let handle = std::thread::Builder::new()
                .name("harl-a2d2-read".into())
                .spawn_scoped(s, move || reader(plan, id, tx))
                .map_err(|e| Error::Usage(format!("cannot start the reader thread: {e}")))?;
            let written = self.write_frames(log, rx, &frame_id, progress);
            handle
                .join()
                .map_err(|_| Error::Usage("internal error: the frame reader panicked".into()))?;
            written
        })?;
        let metadata = self.metadata(&report);
        let sink = log.finish("a2d2", metadata)?;
        Ok((report, sink))
    }

    fn write_frames<W: std::io::Write + std::io::Seek>(
        &self,
        mut log: LogOut<W>,
        rx: Receiver<Result<Prepared, ImportError>>,
        frame_id: &str,
        progress: &dyn Progress,
    ) -> Result<(ImportReport, LogOut<W>), Error> {
        let mut report = ImportReport {
            sequence: self.sequence.name.clone(),
            package: self.sequence.package.clone(),
            ..ImportReport::default()
        };
        let empty = Vec::new();
        let events = self.bus.as_ref().map_or(&empty, |b| &b.events);
        let mut events = events.iter().peekable();
        let channels = log.channels;
        let put_event = |log: &mut LogOut<W>, e: &BusEvent| -> Result<(), Error> {
            let Some(bus) = channels.bus else {
                return Ok(());
            };
            let channel = match e.value {
                BusValue::Speed { .. } => bus.speed,
                BusValue::Acceleration(_) => bus.imu,
                BusValue::Control { .. } => bus.control,
            };
            log.put(channel, e.t_ns, bus_message(e.value).as_bytes())
        };
        let mut bus_messages = 0u64;
        for prepared in rx {
            let p = prepared?;
            while let Some(e) = events.peek()
                && e.t_ns < p.t_ns
            {
                put_event(&mut log, e)?;
                bus_messages += 1;
                events.next();
            }
            if report.frames == 0 {
                let calib = self.calibration_message(p.t_ns, frame_id);
                log.put(channels.calibration, p.t_ns, &calib)?;
            }
            log.put(channels.camera, p.t_ns, &p.image)?;
            if let (Some(channel), Some(map)) = (channels.semantic, &p.semantic) {
                log.put(channel, p.t_ns, map)?;
                report.labelled += 1;
            }
            report.frames += 1;
            if p.unknown.pixels > 0 {
                report.frames_with_unknown += 1;
                report.unknown.merge(&p.unknown);
            }
            progress.advance(report.frames, p.t_ns);
        }
        if report.frames != self.frame_count() {
            return Err(Error::Usage(format!(
                "internal error: {} of {} frames read",
                report.frames,
                self.frame_count()
            )));
        }
        for e in events {
            put_event(&mut log, e)?;
            bus_messages += 1;
        }
        report.bus_messages = bus_messages;
        if self.sequence.labels_dir.is_some() {
            report.frames_without_label = report.frames - report.labelled;
            if report.frames_without_label > 0 {
                tracing::warn!(
                    "{}: {} of {} frames have no label image: they have no semantic map",
                    self.sequence
                        .labels_dir
                        .as_ref()
                        .map_or(String::new(), |d| d.display().to_string()),
                    report.frames_without_label,
                    report.frames
                );
            }
        }
        report.frames_outside_bus = self.frames_outside_bus();
        if report.frames_outside_bus > 0 {
            tracing::warn!(
                "{} frames lie more than 0.5 s outside the bus signals' time range: is --bus-clock-offset-s ({} s) right for this sequence?",
                report.frames_outside_bus,
                self.bus_clock_offset_s
            );
        }
        Ok((report, log))
    }

    fn frames_outside_bus(&self) -> u64 {
        const MARGIN_NS: u64 = 500_000_000;
        let Some((first, last)) = self.bus.as_ref().and_then(|b| b.speed_range) else {
            return 0;
        };
        self.frames
            .iter()
            .filter(|f| f.t_ns + MARGIN_NS < first || f.t_ns > last.saturating_add(MARGIN_NS))
            .count() as u64
    }

    fn metadata(&self, report: &ImportReport) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        let path = |p: &Path| p.display().to_string();
        put("importer", "harl import a2d2".into());
        put("version", env!("CARGO_PKG_VERSION").into());
        put("clock", "TAI".into());
        put(
            "clock_detail",
            format!(
                "log_time = publish_time = TAI nanoseconds since 1970-01-01: frames cam_tstamp (TAI microseconds) x 1000; bus signal timestamps (UTC microseconds) + {} s, x 1000",
                self.bus_clock_offset_s
            ),
        );
        put("bus_clock_offset_s", self.bus_clock_offset_s.to_string());
        put("source", path(&self.source));
        put("sequence", self.sequence.name.clone());
        put("sequence_dir", path(&self.sequence.dir));
        put("package", self.sequence.package.clone().unwrap_or_default());
        put("camera", self.camera.clone());
        put("class_map", self.classes.name.clone());
        put("class_map_source", self.classes.source.clone());
        put("class_map_sha256", self.classes.sha256.clone());
        put(
            "class_list",
            self.class_list.as_deref().map_or("none".into(), path),
        );
        put("frames", report.frames.to_string());
        put("labelled_frames", report.labelled.to_string());
        put(
            "frames_without_label",
            report.frames_without_label.to_string(),
        );
        put("unknown_colour_pixels", report.unknown.pixels.to_string());
        put(
            "unknown_colours",
            serde_json::Value::Object(
                report
                    .unknown
                    .colours()
                    .into_iter()
                    .map(|(c, n)| (c, n.into()))
                    .collect(),
            )
            .to_string(),
        );
        put(
            "unknown_colour_pixels_untracked",
            report.unknown.other_pixels.to_string(),
        );
        put(
            "frames_with_unknown_colours",
            report.frames_with_unknown.to_string(),
        );
        if let (Some(first), Some(last)) = (self.frames.first(), self.frames.last()) {
            put("first_frame_ns", first.t_ns.to_string());
            put("last_frame_ns", last.t_ns.to_string());
        }
        match &self.bus {
            Some(bus) => {
                put("bus_signals", path(&bus.file));
                put("speed_samples", bus.speed_samples.to_string());
                put("acceleration_samples", bus.acceleration_samples.to_string());
                put("control_messages", bus.control_messages.to_string());
            }
            None => put("bus_signals", "none".into()),
        }
        put(
            "frames_outside_bus_range",
            report.frames_outside_bus.to_string(),
        );
        put("action_mapping", self.action.describe());
        put(
            "brake_threshold_bar",
            self.action.brake_threshold_bar.to_string(),
        );
        put("full_brake_bar", self.action.full_brake_bar.to_string());
        put("full_pedal_pct", self.action.full_pedal_pct.to_string());
        let c = &self.calibration;
        put("cams_lidars", path(&c.file));
        put("lens", c.lens.clone());
        put("cam_matrix_original", c.original.to_string());
        put("distortion", c.distortion.to_string());
        put(
            "calibration_note",
            "/camera/calibration: K = CamMatrix (the undistorted camera), D = 0; frames are stored as recorded, described by cam_matrix_original and distortion".into(),
        );
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_mapping_brakes_above_the_threshold_and_saturates() {
        let m = ActionMapping::default();
        assert_eq!(m.action(0.0, 0.0), 0.0);
        assert_eq!(m.action(25.0, 0.0), 0.25);
        assert_eq!(m.action(100.0, 0.5), 1.0);
        // At the threshold: still the pedal; above: braking, whatever the pedal.
        assert_eq!(m.action(30.0, 1.0), 0.3);
        assert_eq!(m.action(30.0, 40.0), -0.4);
        assert_eq!(m.action(0.0, 100.0), -1.0);
        assert_eq!(m.action(0.0, 250.0), -1.0);
        assert_eq!(m.action(120.0, 0.0), 1.0);
        let soft = ActionMapping {
            brake_threshold_bar: 5.0,
            full_brake_bar: 50.0,
            full_pedal_pct: 50.0,
        };
        assert_eq!(soft.action(0.0, 4.0), 0.0);
        assert_eq!(soft.action(0.0, 25.0), -0.5);
        assert_eq!(soft.action(25.0, 0.0), 0.5);
        assert_eq!(soft.action(80.0, 0.0), 1.0);
        for pedal in [0.0, 10.0, 50.0, 100.0] {
            for brake in [0.0, 1.0, 2.0, 60.0, 300.0] {
                assert!((-1.0..=1.0).contains(&m.action(pedal, brake)));
            }
        }
    }

    #[test]
    fn action_mapping_rejects_flags_that_do_not_map_onto_minus_one_to_one() {
        let bad = [
            ActionMapping {
                full_brake_bar: 0.0,
                ..Default::default()
            },
            ActionMapping {
                full_brake_bar: f64::NAN,
                ..Default::default()
            },
            ActionMapping {
                brake_threshold_bar: -1.0,
                ..Default::default()
            },
            ActionMapping {
                brake_threshold_bar: 100.0,
                ..Default::default()
            },
            ActionMapping {
                full_pedal_pct: 0.0,
                ..Default::default()
            },
            ActionMapping {
                full_pedal_pct: 150.0,
                ..Default::default()
            },
        ];
        for m in bad {
            let e = m.validate().expect_err("invalid");
            assert_eq!(e.kind(), crate::ErrorKind::Usage, "{e}");
            assert!(e.to_string().starts_with("--"), "{e}");
        }
        assert!(ActionMapping::default().validate().is_ok());
    }

    #[test]
    fn control_follows_the_latest_pedal_and_brake_once_both_are_known() {
        let m = ActionMapping::default();
        let pedal = [(10, 20.0), (30, 0.0)];
        let brake = [(20, 0.0), (30, 50.0), (40, 0.0)];
        let got: Vec<(u64, f64)> = control_events(&pedal, &brake, &m)
            .into_iter()
            .map(|e| match e.value {
                BusValue::Control { action, .. } => (e.t_ns, action),
                _ => panic!("not control"),
            })
            .collect();
        assert_eq!(got, vec![(20, 0.2), (30, -0.5), (40, 0.0)]);
    }

    #[test]
    fn bus_messages_carry_the_fields_harl_label_reads() {
        let speed: serde_json::Value =
            serde_json::from_str(&bus_message(BusValue::Speed { kmh: 36.0 })).expect("json");
        assert_eq!(speed["speed_mps"], 10.0);
        assert_eq!(speed["vehicle_speed_kmh"], 36.0);
        let imu: serde_json::Value =
            serde_json::from_str(&bus_message(BusValue::Acceleration(-0.5))).expect("json");
        assert_eq!(imu["linear_acceleration"]["x"], -0.5);
        let control: serde_json::Value = serde_json::from_str(&bus_message(BusValue::Control {
            action: -0.25,
            pedal: 0.0,
            brake: 25.0,
        }))
        .expect("json");
        assert_eq!(control["action"], -0.25);
    }
}
