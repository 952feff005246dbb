//! Integration tests: the real `harl` binary on the fixture logs under `fixtures/`
//! (written by `fixtures/make_fixtures.py` with the public Python `mcap` writer) and on
//! logs harl generates itself.

#![expect(
    clippy::unwrap_used,
    reason = "paths in tests are UTF-8; a panic is a test failure"
)]

mod util {
    use std::path::{Path, PathBuf};
    use std::process::{Command, Output, Stdio};

    use harl::proto::harl::v1::RewardLabel;
    use prost::Message as _;

    pub fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fixtures")
            .join(name)
    }

    /// A fresh, empty directory for one test.
    pub fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("harl-test-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch dir");
        dir
    }

    pub fn harl(args: &[&str]) -> Output {
        Command::new(env!("CARGO_BIN_EXE_harl"))
            .args(args)
            .stdin(Stdio::null())
            .output()
            .expect("run harl")
    }

    pub fn stderr(out: &Output) -> String {
        String::from_utf8_lossy(&out.stderr).into_owned()
    }

    pub fn run_ok(args: &[&str]) -> Output {
        let out = harl(args);
        assert!(
            out.status.success(),
            "harl {args:?} failed: {}",
            stderr(&out)
        );
        out
    }

    /// Every message of a log: (topic, log_time, publish_time, sequence, data).
    pub fn messages(path: &Path) -> Vec<(String, u64, u64, u32, Vec<u8>)> {
        let bytes = std::fs::read(path).expect("read log");
        mcap::MessageStream::new(&bytes)
            .expect("mcap")
            .map(|m| {
                let m = m.expect("message");
                (
                    m.channel.topic.clone(),
                    m.log_time,
                    m.publish_time,
                    m.sequence,
                    m.data.into_owned(),
                )
            })
            .collect()
    }

    /// The labels of a labelled log, in file order, with their log_time.
    pub fn labels(path: &Path) -> Vec<(u64, RewardLabel)> {
        messages(path)
            .into_iter()
            .filter(|m| m.0 == "/harl/reward")
            .map(|m| {
                (
                    m.1,
                    RewardLabel::decode(m.4.as_slice()).expect("RewardLabel"),
                )
            })
            .collect()
    }

    /// Files left in a directory.
    pub fn listing(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .expect("listing")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }
}

mod label {
    use super::util::*;

    const FRAME0_NS: u64 = 1_000_000_000;
    const FRAME_NS: u64 = 100_000_000;

    fn frame_index(log_time: u64) -> u64 {
        (log_time - FRAME0_NS + FRAME_NS / 2) / FRAME_NS
    }

    #[test]
    fn every_frame_gets_one_label_at_its_log_time() {
        let dir = scratch("every-frame");
        let out = dir.join("out.mcap");
        run_ok(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let frames: Vec<u64> = messages(&fixture("crossing.mcap"))
            .into_iter()
            .filter(|m| m.0 == "/camera/image")
            .map(|m| m.1)
            .collect();
        let mut label_times: Vec<u64> = labels(&out).iter().map(|(t, _)| *t).collect();
        label_times.sort();
        assert_eq!(frames.len(), 80);
        assert_eq!(label_times, frames);
        for (t, l) in labels(&out) {
            let ts = l.timestamp.expect("timestamp");
            assert_eq!(ts.seconds as u64 * 1_000_000_000 + ts.nanos as u64, t);
        }
    }

    #[test]
    fn designed_phases_get_the_methods_labels() {
        let dir = scratch("phases");
        let out = dir.join("out.mcap");
        run_ok(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let by_frame: std::collections::BTreeMap<u64, _> = labels(&out)
            .into_iter()
            .map(|(t, l)| (frame_index(t), l))
            .collect();
        let unsafe_frames: Vec<u64> = by_frame
            .iter()
            .filter(|(_, l)| l.r#unsafe)
            .map(|(i, _)| *i)
            .collect();
        let expected: Vec<u64> = (16..=23)
            .chain([54])
            .chain(56..=63)
            .chain(72..=79)
            .collect();
        assert_eq!(unsafe_frames, expected);
        // Sidewalk pedestrian: low; the history fires for one frame after it vanishes.
        assert_eq!(by_frame[&10].risk_pedestrian, 0.1);
        assert_eq!(by_frame[&24].risk_history, 0.5);
        assert_eq!(by_frame[&25].risk_history, 0.0);
        // Crossing: 49 pixels none, 50 clear, 2509 vehicle pixels occluded.
        assert_eq!(
            (by_frame[&30].risk_crossing, by_frame[&31].risk_crossing),
            (0.0, 0.1)
        );
        assert_eq!(
            (by_frame[&39].risk_crossing, by_frame[&40].risk_crossing),
            (0.1, 0.5)
        );
        // Frame 19: the road blob's pinhole distance, not the closer sidewalk blob's.
        let d = by_frame[&19].pedestrian_distance_m.expect("distance");
        assert!((d - 1.7 * 112.0 / 32.0).abs() < 1e-9, "{d}");
        // Frame 54: unsafe with no pedestrian in view: no distance, safety with 15 m.
        let l = &by_frame[&54];
        assert_eq!(l.pedestrian_distance_m, None);
        let expected_safety = -0.1 * l.speed_mps * l.speed_mps / (15.0 + 1.0);
        assert!((l.safety - expected_safety).abs() < 1e-12);
        // Every label's terms add up and follow the formulas.
        for l in by_frame.values() {
            assert!((l.reward - (l.safety + l.efficiency + l.smoothness)).abs() < 1e-12);
            let eff = if l.r#unsafe { 0.0 } else { 0.05 * l.speed_mps };
            assert!((l.efficiency - eff).abs() < 1e-12);
            let smooth = -0.5 * (l.acceleration_mps2 * l.dt_s).powi(2);
            assert!((l.smoothness - smooth).abs() < 1e-12);
            assert!((l.dt_s - 0.1).abs() < 1e-9);
            assert!(l.action.is_some());
        }
    }

    #[test]
    fn copy_through_keeps_every_input_message_byte_for_byte() {
        let dir = scratch("copy");
        let out = dir.join("out.mcap");
        run_ok(&[
            "label",
            fixture("variants.mcap").to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let input = messages(&fixture("variants.mcap"));
        let output: Vec<_> = messages(&out)
            .into_iter()
            .filter(|m| !m.0.starts_with("/harl/"))
            .collect();
        assert_eq!(input.len(), output.len());
        let mut a = input.clone();
        let mut b = output;
        a.sort();
        b.sort();
        assert!(a == b, "copied messages differ");
        // The attachment and the input's metadata record survive, and harl adds its own.
        let bytes = std::fs::read(&out).expect("read");
        let summary = mcap::Summary::read(&bytes)
            .expect("summary")
            .expect("has summary");
        assert_eq!(summary.attachment_indexes.len(), 1);
        let names: Vec<&str> = summary
            .metadata_indexes
            .iter()
            .map(|m| m.name.as_str())
            .collect();
        assert!(
            names.contains(&"fixture") && names.contains(&"harl"),
            "{names:?}"
        );
        let stats = summary.stats.expect("statistics");
        assert_eq!(
            stats.message_count as usize,
            input.len() + labels(&out).len()
        );
    }

    #[test]
    fn variants_skip_frames_without_a_map_or_speed_and_say_why() {
        let dir = scratch("variants");
        let out = dir.join("out.mcap");
        let run = run_ok(&[
            "label",
            fixture("variants.mcap").to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let err = stderr(&run);
        assert!(err.contains("labelled 17 of 20 frames"), "{err}");
        assert!(err.contains("skipped 1: no semantic map"), "{err}");
        assert!(err.contains("skipped 2: no speed sample"), "{err}");
        let l = labels(&out);
        // The collision frame: d = 0 and the collision penalty.
        let collided: Vec<_> = l
            .iter()
            .filter(|(_, l)| l.pedestrian_distance_m == Some(0.0))
            .collect();
        assert_eq!(collided.len(), 1);
        let c = &collided[0].1;
        assert!(c.r#unsafe);
        assert!((c.safety - -(0.1 * c.speed_mps * c.speed_mps / 1.0 + 10.0)).abs() < 1e-9);
        // Odd frames have no action.
        assert!(l.iter().any(|(_, l)| l.action.is_none()));
    }

    #[test]
    fn sidecar_holds_only_harl_channels() {
        let dir = scratch("sidecar");
        let out = dir.join("labels.mcap");
        run_ok(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--sidecar",
        ]);
        let topics: std::collections::BTreeSet<String> =
            messages(&out).into_iter().map(|m| m.0).collect();
        assert_eq!(
            topics.into_iter().collect::<Vec<_>>(),
            vec!["/harl/reward".to_string()]
        );
        assert_eq!(labels(&out).len(), 80);
    }

    #[test]
    fn relabelling_a_labelled_log_keeps_one_set_of_labels() {
        let dir = scratch("relabel");
        let once = dir.join("once.mcap");
        let twice = dir.join("twice.mcap");
        run_ok(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            once.to_str().unwrap(),
        ]);
        run_ok(&[
            "label",
            once.to_str().unwrap(),
            "-o",
            twice.to_str().unwrap(),
        ]);
        let a: Vec<_> = labels(&once)
            .into_iter()
            .map(|(t, l)| (t, l.reward))
            .collect();
        let b: Vec<_> = labels(&twice)
            .into_iter()
            .map(|(t, l)| (t, l.reward))
            .collect();
        assert_eq!(a, b);
    }

    #[test]
    fn pipes_from_stdin_to_stdout() {
        let dir = scratch("pipe");
        let piped = dir.join("piped.mcap");
        let file = dir.join("file.mcap");
        run_ok(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            file.to_str().unwrap(),
        ]);
        let status = std::process::Command::new("sh")
            .arg("-c")
            .arg(format!(
                "cat '{}' | '{}' label - -o - | cat > '{}'",
                fixture("crossing.mcap").display(),
                env!("CARGO_BIN_EXE_harl"),
                piped.display()
            ))
            .status()
            .expect("sh");
        assert!(status.success());
        let a: Vec<_> = labels(&file)
            .into_iter()
            .map(|(t, l)| (t, l.reward, l.r#unsafe))
            .collect();
        let b: Vec<_> = labels(&piped)
            .into_iter()
            .map(|(t, l)| (t, l.reward, l.r#unsafe))
            .collect();
        assert_eq!(a, b);
        assert_eq!(messages(&piped).len(), messages(&file).len());
    }

    #[test]
    fn synthetic_log_round_trip() {
        let dir = scratch("synth");
        let log = dir.join("synth.mcap");
        let out = dir.join("out.mcap");
        run_ok(&["synth", "-o", log.to_str().unwrap(), "--frames", "200"]);
        run_ok(&[
            "label",
            log.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--threads",
            "1",
        ]);
        let l = labels(&out);
        assert_eq!(l.len(), 200);
        // Frames 100..=129 put the pedestrian on the road in front of the van.
        let start = l[0].0;
        let unsafe_on_road = l
            .iter()
            .filter(|(t, _)| (100..130).contains(&((t - start) / 100_000_000)))
            .all(|(_, l)| l.r#unsafe && l.risk_pedestrian == 1.0);
        assert!(unsafe_on_road);
        assert!(l.iter().any(|(_, l)| !l.r#unsafe));
    }
}

mod config {
    use super::util::*;

    #[test]
    fn printed_defaults_hold_every_constant_and_parse_back() {
        let out = run_ok(&["config"]);
        let text = String::from_utf8(out.stdout).expect("utf8");
        let parsed = harl::Config::from_toml(&text, "printed").expect("parses");
        assert_eq!(parsed, harl::Config::default());
        for key in [
            "sigmoid_gain = 6.0",
            "threshold = 0.75",
            "min_blob_pixels = 12",
            "pedestrian_height_m = 1.7",
            "zeta = 0.1",
            "reorder_window_s = 1.0",
            "road_surface = [1, 24, 27]",
            "speed = \"/vehicle/speed\"",
        ] {
            assert!(text.contains(key), "missing {key}");
        }
    }

    #[test]
    fn unknown_key_and_bad_value_exit_2_naming_the_key() {
        let dir = scratch("config-bad");
        let bad_key = dir.join("bad_key.toml");
        std::fs::write(&bad_key, "[reward]\nzeta = 0.1\nzetta = 3\n").expect("write");
        let out = harl(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            dir.join("o.mcap").to_str().unwrap(),
            "--config",
            bad_key.to_str().unwrap(),
        ]);
        assert_eq!(out.status.code(), Some(2));
        assert!(stderr(&out).contains("zetta"), "{}", stderr(&out));
        let bad_value = dir.join("bad_value.toml");
        std::fs::write(&bad_value, "[align]\nmax_sample_gap_s = -1.0\n").expect("write");
        let out = harl(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            dir.join("o.mcap").to_str().unwrap(),
            "--config",
            bad_value.to_str().unwrap(),
        ]);
        assert_eq!(out.status.code(), Some(2));
        assert!(
            stderr(&out).contains("align.max_sample_gap_s"),
            "{}",
            stderr(&out)
        );
        assert_eq!(listing(&dir), vec!["bad_key.toml", "bad_value.toml"]);
    }

    #[test]
    fn overrides_change_the_labels() {
        let dir = scratch("config-override");
        let cfg = dir.join("harl.toml");
        std::fs::write(&cfg, "[risk]\nhistory_lookback = 3\n").expect("write");
        let (a, b) = (dir.join("a.mcap"), dir.join("b.mcap"));
        run_ok(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            a.to_str().unwrap(),
        ]);
        run_ok(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            b.to_str().unwrap(),
            "--config",
            cfg.to_str().unwrap(),
        ]);
        // A pedestrian blob exists exactly where F_p > 0; with lookback 3 the history
        // fires on a frame without one when any of the 3 before had one.
        let seen: Vec<bool> = labels(&a)
            .iter()
            .map(|(_, l)| l.risk_pedestrian > 0.0)
            .collect();
        let expected: Vec<bool> = (0..seen.len())
            .map(|i| !seen[i] && (i.saturating_sub(3)..i).any(|j| seen[j]))
            .collect();
        let fired: Vec<bool> = labels(&b)
            .iter()
            .map(|(_, l)| l.risk_history > 0.0)
            .collect();
        assert_eq!(fired, expected);
        let default_fired = labels(&a)
            .iter()
            .filter(|(_, l)| l.risk_history > 0.0)
            .count();
        assert!(fired.iter().filter(|f| **f).count() > default_fired);
        // A renamed topic that the log lacks: a missing channel, exit 3.
        std::fs::write(&cfg, "[topics]\nspeed = \"/can/speed\"\n").expect("write");
        let out = harl(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            dir.join("c.mcap").to_str().unwrap(),
            "--config",
            cfg.to_str().unwrap(),
        ]);
        assert_eq!(out.status.code(), Some(3));
        assert!(
            stderr(&out).contains("missing channel /can/speed"),
            "{}",
            stderr(&out)
        );
    }
}

mod inspect {
    use super::util::*;

    #[test]
    fn table_and_json_of_a_labelled_log() {
        let dir = scratch("inspect");
        let out = dir.join("out.mcap");
        run_ok(&[
            "label",
            fixture("crossing.mcap").to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let table =
            String::from_utf8(run_ok(&["inspect", out.to_str().unwrap()]).stdout).expect("utf8");
        for needle in [
            "/camera/image",
            "/harl/reward",
            "harl.v1.RewardLabel",
            "80 frames",
            "31.2% unsafe",
            "metadata harl",
        ] {
            assert!(table.contains(needle), "missing {needle} in\n{table}");
        }
        let json = run_ok(&["inspect", out.to_str().unwrap(), "--json"]).stdout;
        let v: serde_json::Value = serde_json::from_slice(&json).expect("json");
        assert_eq!(v["labels"]["frames"], 80);
        let rewards: Vec<f64> = labels(&out).iter().map(|(_, l)| l.reward).collect();
        let max = rewards.iter().copied().fold(f64::MIN, f64::max);
        assert_eq!(v["labels"]["reward_max"].as_f64(), Some(max));
        let camera = v["channels"]
            .as_array()
            .expect("channels")
            .iter()
            .find(|c| c["topic"] == "/camera/image")
            .cloned();
        assert_eq!(camera.expect("camera")["messages"], 80);
    }

    #[test]
    fn unlabelled_log_has_no_label_statistics() {
        let json = run_ok(&[
            "inspect",
            fixture("crossing.mcap").to_str().unwrap(),
            "--json",
        ])
        .stdout;
        let v: serde_json::Value = serde_json::from_slice(&json).expect("json");
        assert!(v["labels"].is_null());
        assert_eq!(
            v["messages"].as_u64(),
            Some(messages(&fixture("crossing.mcap")).len() as u64)
        );
    }
}

mod bad_input {
    use super::util::*;

    fn fails_cleanly(name: &str, needle: &str) {
        let dir = scratch(&format!("bad-{}", name.replace('.', "-")));
        let out = dir.join("out.mcap");
        let input = fixture(&format!("bad/{name}"));
        let run = harl(&[
            "label",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let err = stderr(&run);
        assert_eq!(run.status.code(), Some(3), "{err}");
        let lines: Vec<&str> = err.lines().collect();
        assert_eq!(lines.len(), 1, "one line: {err}");
        assert!(
            lines[0].contains(input.to_str().unwrap()),
            "names the file: {err}"
        );
        assert!(err.contains(needle), "{err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(
            listing(&dir).is_empty(),
            "no output left behind: {:?}",
            listing(&dir)
        );
    }

    #[test]
    fn truncated_log() {
        fails_cleanly("truncated.mcap", "truncated log");
    }

    #[test]
    fn corrupt_chunk() {
        fails_cleanly("corrupt_chunk.mcap", "corrupt log");
    }

    #[test]
    fn missing_channel() {
        fails_cleanly("no_speed.mcap", "missing channel /vehicle/speed");
    }

    #[test]
    fn undecodable_message() {
        fails_cleanly("undecodable.mcap", "/imu message at log_time");
    }

    #[test]
    fn image_size_disagrees_with_its_header() {
        fails_cleanly("raw_size_mismatch.mcap", "224x224 mono8");
    }

    #[test]
    fn not_an_mcap_log() {
        fails_cleanly("not_mcap.mcap", "not an MCAP log");
    }

    #[test]
    fn missing_file_and_directory() {
        let dir = scratch("bad-missing");
        let out = dir.join("out.mcap");
        let run = harl(&[
            "label",
            dir.join("nope.mcap").to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        assert_eq!(run.status.code(), Some(3));
        assert!(
            stderr(&run).contains("nope.mcap: cannot open"),
            "{}",
            stderr(&run)
        );
        let run = harl(&["label", dir.to_str().unwrap(), "-o", out.to_str().unwrap()]);
        assert_eq!(run.status.code(), Some(3));
        assert!(listing(&dir).is_empty());
    }

    #[test]
    fn output_over_its_input_is_refused() {
        let dir = scratch("bad-same");
        let copy = dir.join("in.mcap");
        std::fs::copy(fixture("crossing.mcap"), &copy).expect("copy");
        let run = harl(&[
            "label",
            copy.to_str().unwrap(),
            "-o",
            copy.to_str().unwrap(),
        ]);
        assert_eq!(run.status.code(), Some(2));
        assert_eq!(
            std::fs::read(&copy).expect("read"),
            std::fs::read(fixture("crossing.mcap")).expect("read")
        );
    }

    #[test]
    fn recover_labels_what_is_readable_of_a_truncated_log() {
        let dir = scratch("recover");
        let out = dir.join("out.mcap");
        let input = fixture("bad/truncated.mcap");
        let run = harl(&[
            "label",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--recover",
        ]);
        let err = stderr(&run);
        assert!(run.status.success(), "{err}");
        assert!(
            err.contains("stopped reading") && err.contains("truncated log"),
            "{err}"
        );
        assert!(!labels(&out).is_empty(), "some frames labelled");
        // The output is a whole log: summary and footer written.
        let bytes = std::fs::read(&out).expect("read");
        assert!(mcap::Summary::read(&bytes).expect("summary").is_some());
    }
}

mod backpressure {
    use std::io::{Cursor, Read, Seek, SeekFrom, Write};
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::{Arc, Condvar, Mutex};
    use std::time::Duration;

    use harl::pipeline::{LabelOptions, Quiet, label};

    /// Counts the bytes the pipeline has pulled from its input.
    struct Counting {
        inner: Cursor<Vec<u8>>,
        read: Arc<AtomicU64>,
    }

    impl Read for Counting {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = self.inner.read(buf)?;
            self.read.fetch_add(n as u64, Ordering::SeqCst);
            Ok(n)
        }
    }

    /// A sink that blocks every write until the gate opens.
    struct Gated {
        gate: Arc<(Mutex<bool>, Condvar)>,
        position: u64,
    }

    impl Gated {
        fn wait(&self) {
            let (open, cv) = &*self.gate;
            let mut open = open.lock().expect("lock");
            while !*open {
                open = cv.wait(open).expect("wait");
            }
        }
    }

    impl Write for Gated {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.wait();
            self.position += buf.len() as u64;
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Seek for Gated {
        fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
            if let SeekFrom::Start(p) = pos {
                self.position = p;
            }
            Ok(self.position)
        }
    }

    #[test]
    fn a_stalled_writer_holds_the_reader_back() {
        let log = harl::synth::write_log(Cursor::new(Vec::new()), 3000, 7)
            .expect("synthetic log")
            .into_inner();
        let total = log.len() as u64;
        let read = Arc::new(AtomicU64::new(0));
        let gate = Arc::new((Mutex::new(false), Condvar::new()));
        let input = Counting {
            inner: Cursor::new(log),
            read: read.clone(),
        };
        let output = Gated {
            gate: gate.clone(),
            position: 0,
        };
        let config = harl::Config::default();
        let options = LabelOptions {
            write_options: harl::bench::write_options(&config, 1),
            config,
            sidecar: false,
            recover: false,
            input_name: "synthetic".into(),
            summary: None,
            source: harl::segment::Source::GroundTruth,
            write_semantic: false,
            metadata: Default::default(),
        };
        let run = std::thread::Builder::new()
            .name("pipeline".into())
            .spawn(move || label(input, output, options, Arc::new(Quiet)))
            .expect("spawn");
        std::thread::sleep(Duration::from_millis(700));
        let while_stalled = read.load(Ordering::SeqCst);
        assert!(
            while_stalled * 4 < total,
            "the reader ran ahead of a stalled writer: {while_stalled} of {total} bytes"
        );
        {
            let (open, cv) = &*gate;
            *open.lock().expect("lock") = true;
            cv.notify_all();
        }
        let (report, _) = run.join().expect("join").expect("labelled");
        assert_eq!(report.labelled, 3000);
        assert_eq!(read.load(Ordering::SeqCst), total);
    }
}
