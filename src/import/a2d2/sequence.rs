//! Finding an A2D2 sequence below the folder given, and listing its camera frames in
//! recording order (file-name order, checked against cam_tstamp).

use std::path::{Path, PathBuf};

use super::{A2d2Args, name_of, usage};
use crate::import::ImportError;
use crate::storage::tree;

/// The dataset's packages, as their folders are named.
pub const PACKAGES: [&str; 3] = [
    "camera_lidar_semantic",
    "camera_lidar",
    "camera_lidar_semantic_bus",
];
/// How deep below DIR sequences are looked for (root / city / package / sequence).
const SEARCH_DEPTH: usize = 3;
/// Folders inside a sequence, never sequences themselves.
const SEQUENCE_PARTS: [&str; 5] = ["camera", "label", "lidar", "bus", "label3D"];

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
pub(super) struct Frame {
    pub(super) png: PathBuf,
    pub(super) label: Option<PathBuf>,
    pub(super) t_ns: u64,
}

/// The folders inside `dir`, sorted; unreadable entries are skipped.
fn subfolders(dir: &Path) -> Result<Vec<PathBuf>, ImportError> {
    Ok(tree::read_dir(dir)
        .map_err(|e| ImportError::read(dir, e))?
        .into_iter()
        .filter_map(|(p, is_dir)| is_dir.then_some(p))
        .collect())
}

/// The files directly in `dir` (none when it cannot be read), sorted.
fn files_in(dir: &Path) -> Vec<PathBuf> {
    tree::read_dir(dir)
        .unwrap_or_default()
        .into_iter()
        .filter_map(|(p, is_dir)| (!is_dir).then_some(p))
        .collect()
}

fn is_sequence(dir: &Path, camera: &str) -> bool {
    tree::is_dir(&dir.join("camera").join(format!("cam_{camera}")))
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
pub(super) fn find_bus(seq: &Path, name: &str) -> Option<PathBuf> {
    let in_folder = |bus: PathBuf| -> Option<PathBuf> {
        files_in(&bus)
            .into_iter()
            .find(|p| name_of(p).ends_with("_bus_signals.json"))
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
pub(super) fn find_above(seq: &Path, name: &str) -> Option<PathBuf> {
    seq.ancestors()
        .take(4)
        .map(|d| d.join(name))
        .find(|p| tree::is_file(p))
}

pub(super) fn choose_sequence(args: &A2d2Args) -> Result<Sequence, ImportError> {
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
    let labels = |p: &PathBuf| tree::is_dir(&p.join("label").join(format!("cam_{camera}")));
    let score = |p: &PathBuf| (labels(p), tree::is_dir(&p.join("bus")));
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
        labels_dir: tree::is_dir(&labels_dir).then_some(labels_dir),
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
    let bytes = tree::read(json).map_err(|e| match e.kind() {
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

pub(super) fn list_frames(seq: &Sequence, camera: &str) -> Result<Vec<Frame>, ImportError> {
    let token = format!("_camera_{}_", camera.replace('_', ""));
    let listed =
        tree::read_dir(&seq.frames_dir).map_err(|e| ImportError::read(&seq.frames_dir, e))?;
    let jsons: std::collections::BTreeSet<PathBuf> = listed
        .iter()
        .filter(|(p, is_dir)| !is_dir && name_of(p).ends_with(".json"))
        .map(|(p, _)| p.clone())
        .collect();
    let mut pngs: Vec<PathBuf> = listed
        .into_iter()
        .map(|(p, _)| p)
        .filter(|p| {
            let n = name_of(p);
            n.ends_with(".png") && n.contains(&token)
        })
        .collect();
    // The label images, listed once (not one look-up a frame: on a store, a request).
    let labels: std::collections::BTreeSet<PathBuf> = seq
        .labels_dir
        .as_deref()
        .map(files_in)
        .unwrap_or_default()
        .into_iter()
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
        if !jsons.contains(&json) {
            return Err(ImportError::Missing {
                file: png.display().to_string(),
                what: "frame json",
                expected: format!("{} beside it", name_of(&json)),
            });
        }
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
            labels.contains(&path).then_some(path)
        });
        frames.push(Frame { png, label, t_ns });
    }
    Ok(frames)
}
