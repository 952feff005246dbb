//! Features on disk: one entry per (log, encoder, attention), computed once.
//!
//! An entry is a directory named by the hash of what its features depend on (the log's
//! bytes, the encoder's weights, attention on or off, the dataset options, the feature
//! layout's version). It holds `frames.f32` (one row of `feature_dim` little-endian f32
//! per distinct frame), `transitions.bin` (fixed [`RECORD`]-byte records pointing into
//! it) and `meta.json`, written last: an entry without `meta.json` is unfinished and is
//! built again. Entries are built in a temporary directory beside them and renamed
//! whole, so a failed or interrupted run leaves nothing half-written behind.
//!
//! [`FeatureSet`] opens many entries as one dataset. Transitions (20 bytes each) stay
//! in memory; feature rows are read from the files on demand (`pread`), so a dataset
//! larger than RAM trains with the page cache as its only buffer.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::history::History;
use crate::inputs::Columns;

/// The version of the feature layout; part of every key.
pub const LAYOUT: u32 = 2;
/// Bytes of one transition record.
pub const RECORD: usize = 20;

/// One transition, its states as rows of the entry's features.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// Row of the state.
    pub obs: u32,
    /// Row of the next state (the state's own when terminal).
    pub next: u32,
    /// Action in [-1, 1].
    pub action: f32,
    /// Reward label.
    pub reward: f32,
    /// Episode within the log, from 0.
    pub episode: u32,
    /// No bootstrapping past the next state.
    pub terminal: bool,
}

impl Record {
    fn encode(&self) -> [u8; RECORD] {
        let mut b = [0u8; RECORD];
        b[0..4].copy_from_slice(&self.obs.to_le_bytes());
        b[4..8].copy_from_slice(&self.next.to_le_bytes());
        b[8..12].copy_from_slice(&self.action.to_le_bytes());
        b[12..16].copy_from_slice(&self.reward.to_le_bytes());
        let episode = self.episode & 0x7fff_ffff;
        let word = episode | if self.terminal { 1 << 31 } else { 0 };
        b[16..20].copy_from_slice(&word.to_le_bytes());
        b
    }

    fn decode(b: &[u8]) -> Self {
        let u = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        Self {
            obs: u(0),
            next: u(4),
            action: f32::from_bits(u(8)),
            reward: f32::from_bits(u(12)),
            episode: u(16) & 0x7fff_ffff,
            terminal: u(16) >> 31 == 1,
        }
    }
}

/// What an entry records about itself (`meta.json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Meta {
    /// The entry's key.
    pub key: String,
    /// The log as given.
    pub log: String,
    /// sha256 of the log's bytes.
    pub log_sha256: String,
    /// sha256 of the encoder's weights.
    pub encoder_sha256: String,
    /// Whether the cube was boosted by the masks.
    pub attention: bool,
    /// Floats per row.
    pub feature_dim: usize,
    /// Rows in `frames.f32`.
    pub frames: u64,
    /// Records in `transitions.bin`.
    pub transitions: u64,
    /// Episodes in the log.
    pub episodes: u64,
    /// What reading the log gave (`harl-train dataset`'s report).
    pub report: serde_json::Value,
}

/// Why the cache cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// A file of the cache or a log cannot be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What the OS said.
        source: std::io::Error,
    },
    /// An entry does not hold what its metadata says.
    #[error("{path}: {what}")]
    Corrupt {
        /// The file.
        path: String,
        /// Expected and found.
        what: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CacheError + '_ {
    move |source| CacheError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// sha256 of a file's bytes, hex, read in 1 MiB pieces.
pub fn file_sha256(path: &Path) -> Result<String, CacheError> {
    let mut f = File::open(path).map_err(io(path))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = std::io::Read::read(&mut f, &mut buf).map_err(io(path))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The key of an entry: everything its features depend on.
pub fn key(log_sha256: &str, encoder_sha256: &str, attention: bool, options: &str) -> String {
    let mut h = Sha256::new();
    h.update(format!("layout {LAYOUT}\nlog {log_sha256}\nencoder {encoder_sha256}\nattention {attention}\noptions {options}\n"));
    hex(&h.finalize())[..32].to_string()
}

/// The default cache directory: `$HARL_CACHE_DIR`, else `$XDG_CACHE_HOME/harl-train`,
/// else `~/.cache/harl-train`.
pub fn default_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("HARL_CACHE_DIR") {
        return d.into();
    }
    if let Some(d) = std::env::var_os("XDG_CACHE_HOME") {
        return Path::new(&d).join("harl-train");
    }
    let home = std::env::var_os("HOME").unwrap_or_else(|| ".".into());
    Path::new(&home).join(".cache").join("harl-train")
}

/// A finished entry, if there is one for `key`.
pub fn lookup(dir: &Path, key: &str) -> Result<Option<Meta>, CacheError> {
    let meta = dir.join(key).join("meta.json");
    match std::fs::read(&meta) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| CacheError::Corrupt {
                path: meta.display().to_string(),
                what: format!("expected the entry's metadata, found {e}"),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(&meta)(e)),
    }
}

/// Writes one entry; [`EntryWriter::finish`] makes it visible.
pub struct EntryWriter {
    dir: PathBuf,
    tmp: PathBuf,
    frames: BufWriter<File>,
    transitions: BufWriter<File>,
    feature_dim: usize,
    rows: u64,
    records: u64,
}

impl EntryWriter {
    /// Starts the entry `key` under `dir`.
    pub fn create(dir: &Path, key: &str, feature_dim: usize) -> Result<Self, CacheError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let tmp = dir.join(format!(".{key}.{}.{n}.tmp", std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir(&tmp).map_err(io(&tmp))?;
        let open = |name: &str| {
            let p = tmp.join(name);
            File::create(&p).map(BufWriter::new).map_err(io(&p))
        };
        Ok(Self {
            frames: open("frames.f32")?,
            transitions: open("transitions.bin")?,
            dir: dir.join(key),
            tmp,
            feature_dim,
            rows: 0,
            records: 0,
        })
    }

    /// Appends a feature row; returns its row number.
    pub fn push_row(&mut self, row: &[f32]) -> Result<u32, CacheError> {
        assert_eq!(
            row.len(),
            self.feature_dim,
            "feature row of the wrong length"
        );
        let mut bytes = Vec::with_capacity(row.len() * 4);
        for v in row {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let path = self.tmp.join("frames.f32");
        self.frames.write_all(&bytes).map_err(io(&path))?;
        self.rows += 1;
        Ok((self.rows - 1) as u32)
    }

    /// Appends a transition.
    pub fn push_record(&mut self, r: &Record) -> Result<(), CacheError> {
        let path = self.tmp.join("transitions.bin");
        self.transitions.write_all(&r.encode()).map_err(io(&path))?;
        self.records += 1;
        Ok(())
    }

    /// Rows written so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Flushes, writes `meta.json` (its counts filled in) and renames the entry into place.
    /// When another run finished the same entry first, that one stays (it holds the same
    /// rows) and is returned.
    pub fn finish(mut self, mut meta: Meta) -> Result<Meta, CacheError> {
        let (fp, tp) = (
            self.tmp.join("frames.f32"),
            self.tmp.join("transitions.bin"),
        );
        self.frames.flush().map_err(io(&fp))?;
        self.transitions.flush().map_err(io(&tp))?;
        meta.frames = self.rows;
        meta.transitions = self.records;
        meta.feature_dim = self.feature_dim;
        let mp = self.tmp.join("meta.json");
        let json = serde_json::to_vec_pretty(&meta).expect("metadata serialises");
        std::fs::write(&mp, json).map_err(io(&mp))?;
        match std::fs::rename(&self.tmp, &self.dir) {
            Ok(()) => Ok(meta),
            Err(e) => match lookup(self.dir.parent().unwrap_or(&self.dir), &meta.key)? {
                Some(theirs) => Ok(theirs),
                None => Err(io(&self.dir)(e)),
            },
        }
    }
}

impl Drop for EntryWriter {
    fn drop(&mut self) {
        // Unfinished: nothing of it stays behind.
        if self.tmp.exists() {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// A transition of a [`FeatureSet`], rows global across its entries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// Global row of the state.
    pub obs: u64,
    /// Global row of the next state.
    pub next: u64,
    /// Action in [-1, 1].
    pub action: f32,
    /// Reward label (before any scaling).
    pub reward: f32,
    /// Episode, global across the entries.
    pub episode: u32,
    /// No bootstrapping past the next state.
    pub terminal: bool,
}

struct Part {
    file: File,
    path: PathBuf,
    first_row: u64,
}

/// Many entries opened as one dataset.
pub struct FeatureSet {
    parts: Vec<Part>,
    /// Every transition, in log order.
    pub transitions: Vec<Transition>,
    /// Floats per row.
    pub feature_dim: usize,
    /// Episodes in all.
    pub episodes: u32,
    /// The entries' metadata, in order.
    pub metas: Vec<Meta>,
    /// Per global row, the row of the frame before it in its episode (its own for an
    /// episode's first frame): the state of the transition whose next state it is.
    prev: Vec<u64>,
}

impl FeatureSet {
    /// Opens finished entries (all of one `feature_dim`) under `dir`.
    pub fn open(dir: &Path, metas: Vec<Meta>) -> Result<Self, CacheError> {
        let mut parts = Vec::new();
        let mut transitions = Vec::new();
        let (mut rows, mut episodes) = (0u64, 0u32);
        let feature_dim = metas.first().map_or(0, |m| m.feature_dim);
        for meta in &metas {
            let entry = dir.join(&meta.key);
            let fp = entry.join("frames.f32");
            let file = File::open(&fp).map_err(io(&fp))?;
            let len = file.metadata().map_err(io(&fp))?.len();
            let want = meta.frames * meta.feature_dim as u64 * 4;
            if len != want || meta.feature_dim != feature_dim {
                return Err(CacheError::Corrupt {
                    path: fp.display().to_string(),
                    what: format!(
                        "expected {want} bytes ({} rows of {feature_dim} floats), found {len} bytes of rows of {}",
                        meta.frames, meta.feature_dim
                    ),
                });
            }
            let tp = entry.join("transitions.bin");
            let bytes = std::fs::read(&tp).map_err(io(&tp))?;
            if bytes.len() as u64 != meta.transitions * RECORD as u64 {
                return Err(CacheError::Corrupt {
                    path: tp.display().to_string(),
                    what: format!(
                        "expected {} records of {RECORD} bytes, found {} bytes",
                        meta.transitions,
                        bytes.len()
                    ),
                });
            }
            for chunk in bytes.chunks_exact(RECORD) {
                let r = Record::decode(chunk);
                if u64::from(r.obs.max(r.next)) >= meta.frames {
                    return Err(CacheError::Corrupt {
                        path: tp.display().to_string(),
                        what: format!(
                            "expected rows below {}, found a record pointing at row {}",
                            meta.frames,
                            r.obs.max(r.next)
                        ),
                    });
                }
                transitions.push(Transition {
                    obs: rows + u64::from(r.obs),
                    next: rows + u64::from(r.next),
                    action: r.action,
                    reward: r.reward,
                    episode: episodes + r.episode,
                    terminal: r.terminal,
                });
            }
            parts.push(Part {
                file,
                path: fp,
                first_row: rows,
            });
            rows += meta.frames;
            episodes += meta.episodes as u32;
        }
        let mut prev: Vec<u64> = (0..rows).collect();
        for t in &transitions {
            if t.next != t.obs {
                prev[t.next as usize] = t.obs;
            }
        }
        Ok(Self {
            parts,
            transitions,
            feature_dim,
            episodes,
            metas,
            prev,
        })
    }

    /// The row of the frame `back` frames before `row` in its episode, or of the
    /// episode's first frame when it has fewer.
    pub fn back(&self, mut row: u64, back: usize) -> u64 {
        for _ in 0..back {
            row = self.prev[row as usize];
        }
        row
    }

    /// Reads the policy input of global row `row` into `out`
    /// (`history.dim(columns.width())` floats): the row's `columns`, then the earlier
    /// frames' ([`crate::history`], [`crate::inputs`]).
    pub fn read_input(
        &self,
        row: u64,
        history: History,
        columns: &Columns,
        out: &mut [f32],
    ) -> Result<(), CacheError> {
        let d = columns.width();
        // Picked columns go through a whole row; a whole row is read in place.
        let mut whole = (d != self.feature_dim).then(|| vec![0f32; self.feature_dim]);
        let mut read = |at: u64, out: &mut [f32]| match &mut whole {
            None => self.read_row(at, out),
            Some(whole) => {
                self.read_row(at, whole)?;
                columns.pick(whole, out);
                Ok(())
            }
        };
        read(row, &mut out[..d])?;
        let mut at = row;
        for j in 1..=history.frames {
            at = self.back(at, history.stride);
            read(at, &mut out[j * d..(j + 1) * d])?;
        }
        Ok(())
    }

    /// Reads global row `row` into `out` (`feature_dim` floats).
    pub fn read_row(&self, row: u64, out: &mut [f32]) -> Result<(), CacheError> {
        let i = self.parts.partition_point(|p| p.first_row <= row) - 1;
        let part = &self.parts[i];
        let mut bytes = vec![0u8; self.feature_dim * 4];
        let offset = (row - part.first_row) * bytes.len() as u64;
        part.file
            .read_exact_at(&mut bytes, offset)
            .map_err(io(&part.path))?;
        for (o, b) in out.iter_mut().zip(bytes.chunks_exact(4)) {
            *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_round_trips() {
        let r = Record {
            obs: 7,
            next: 8,
            action: -0.25,
            reward: 0.5,
            episode: 3,
            terminal: true,
        };
        assert_eq!(Record::decode(&r.encode()), r);
    }

    #[test]
    fn entries_open_as_one_set_and_unfinished_ones_vanish() {
        let dir = std::env::temp_dir().join(format!("harl-cache-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let meta = |key: &str| Meta {
            key: key.into(),
            log: "x".into(),
            log_sha256: "0".into(),
            encoder_sha256: "0".into(),
            attention: true,
            feature_dim: 0,
            frames: 0,
            transitions: 0,
            episodes: 1,
            report: serde_json::Value::Null,
        };
        let mut metas = Vec::new();
        for (k, base) in [("a", 0.0), ("b", 10.0)] {
            let mut w = EntryWriter::create(&dir, k, 2).unwrap();
            for i in 0..3 {
                w.push_row(&[base + i as f32, -1.0]).unwrap();
            }
            w.push_record(&Record {
                obs: 1,
                next: 2,
                action: 0.5,
                reward: 1.0,
                episode: 0,
                terminal: false,
            })
            .unwrap();
            metas.push(w.finish(meta(k)).unwrap());
        }
        {
            let mut w = EntryWriter::create(&dir, "c", 2).unwrap();
            w.push_row(&[1.0, 2.0]).unwrap();
        }
        assert!(lookup(&dir, "c").unwrap().is_none());
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 2);
        assert_eq!(lookup(&dir, "b").unwrap().unwrap().frames, 3);
        let set = FeatureSet::open(&dir, metas).unwrap();
        assert_eq!(set.transitions.len(), 2);
        let t = set.transitions[1];
        assert_eq!((t.obs, t.next, t.episode), (4, 5, 1));
        let mut row = [0f32; 2];
        set.read_row(t.next, &mut row).unwrap();
        assert_eq!(row, [12.0, -1.0]);
        // Row 5's predecessor is row 4 (the transition 4 -> 5), and row 4 starts its
        // chain: further back stays there.
        assert_eq!((set.back(5, 1), set.back(5, 3), set.back(3, 1)), (4, 4, 3));
        let mut input = [0f32; 6];
        let history = History {
            frames: 2,
            stride: 1,
        };
        set.read_input(5, history, &Columns::all(2), &mut input)
            .unwrap();
        assert_eq!(input, [12.0, -1.0, 11.0, -1.0, 11.0, -1.0]);
        // The first column alone, frame by frame.
        let first = crate::inputs::Inputs::of(&[crate::inputs::Part::Code])
            .columns(&crate::inputs::RowLayout {
                code: 1,
                grid: 0,
                risk: 0,
            })
            .unwrap();
        let mut input = [0f32; 3];
        set.read_input(5, history, &first, &mut input).unwrap();
        assert_eq!(input, [12.0, 11.0, 11.0]);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
