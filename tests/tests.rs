//! Integration tests: the real `harl` binary on the fixture logs under `fixtures/`
//! (written by `fixtures/make_fixtures.py` with the public Python `mcap` writer) and on
//! logs harl generates itself.

#![expect(
    clippy::unwrap_used,
    reason = "paths in tests are UTF-8; a panic is a test failure"
)]

mod batch;
mod calibrate;
mod quantize;
mod ros2;
mod serve;
mod views;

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

    /// Runs harl; a run that hangs is killed after five minutes and fails the test.
    pub fn harl(args: &[&str]) -> Output {
        let out = Command::new("timeout")
            .args(["--kill-after=10", "300", env!("CARGO_BIN_EXE_harl")])
            .args(args)
            .stdin(Stdio::null())
            .output()
            .expect("run harl");
        assert_ne!(out.status.code(), Some(124), "harl {args:?} hung");
        out
    }

    pub fn stderr(out: &Output) -> String {
        String::from_utf8_lossy(&out.stderr).into_owned()
    }

    /// A run that failed with exit status `code` and said `text` on stderr.
    pub fn assert_fails(out: &Output, code: i32, text: &str) {
        let err = stderr(out);
        assert_eq!(out.status.code(), Some(code), "{err}");
        assert!(err.contains(text), "expected {text:?} in: {err}");
    }

    /// `harl label INPUT -o OUTPUT EXTRA...`.
    pub fn label(input: &str, output: &str, extra: &[&str]) -> Output {
        let mut args = vec!["label", input, "-o", output];
        args.extend_from_slice(extra);
        harl(&args)
    }

    /// `harl label INPUT -o OUTPUT EXTRA...`, which must succeed.
    pub fn label_ok(input: &str, output: &str, extra: &[&str]) -> Output {
        let mut args = vec!["label", input, "-o", output];
        args.extend_from_slice(extra);
        run_ok(&args)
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

    /// The key-value pairs of the metadata record `name` of a log.
    pub fn metadata_record(path: &Path, name: &str) -> std::collections::BTreeMap<String, String> {
        let bytes = std::fs::read(path).expect("read");
        let summary = mcap::Summary::read(&bytes)
            .expect("summary")
            .expect("has one");
        let index = summary
            .metadata_indexes
            .iter()
            .find(|m| m.name == name)
            .unwrap_or_else(|| panic!("a {name} metadata record"));
        mcap::read::metadata(&bytes, index)
            .expect("metadata")
            .metadata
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
        label_ok(
            fixture("crossing.mcap").to_str().unwrap(),
            out.to_str().unwrap(),
            &[],
        );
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

    /// The chunk records of a log (content after opcode and length), in file order.
    fn chunk_records(bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut pos = 8;
        while pos + 9 <= bytes.len() {
            let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
            if bytes[pos] == 0x06 {
                out.push(bytes[pos + 9..pos + 9 + len].to_vec());
            }
            if bytes[pos] == 0x0F {
                break;
            }
            pos += 9 + len;
        }
        out
    }

    /// Issue 18: input chunks are copied as stored; the mcap crate reads the result,
    /// sequentially and through its summary, to the same messages as the re-writing
    /// run; labels are the same either way.
    #[test]
    fn chunks_are_copied_verbatim_and_read_back_by_the_mcap_crate() {
        let dir = scratch("verbatim");
        let input = fixture("sim_low_full.mcap");
        let (out, reference) = (dir.join("out.mcap"), dir.join("ref.mcap"));
        let config = dir.join("rewrite.toml");
        std::fs::write(&config, "[output]\ncopy_chunks = false\n").expect("config");
        label_ok(input.to_str().unwrap(), out.to_str().unwrap(), &["--quiet"]);
        label_ok(
            input.to_str().unwrap(),
            reference.to_str().unwrap(),
            &["--quiet", "--config", config.to_str().unwrap()],
        );
        let (in_bytes, out_bytes) = (std::fs::read(&input).unwrap(), std::fs::read(&out).unwrap());
        let (ins, outs) = (chunk_records(&in_bytes), chunk_records(&out_bytes));
        assert!(ins.len() > 5, "{} input chunks", ins.len());
        let copied: Vec<&Vec<u8>> = outs.iter().filter(|c| ins.contains(c)).collect();
        assert_eq!(
            copied,
            ins.iter().collect::<Vec<_>>(),
            "every input chunk byte for byte, in order"
        );
        assert!(outs.len() > ins.len(), "and chunks of labels between them");
        let ref_chunks = chunk_records(&std::fs::read(&reference).unwrap());
        assert!(
            ins.iter().all(|c| !ref_chunks.contains(c)),
            "the re-writing run really re-writes (so the test above can fail)"
        );

        let mine = messages(&out);
        let theirs = messages(&reference);
        let strip = |m: &[(String, u64, u64, u32, Vec<u8>)]| {
            let mut v: Vec<_> = m
                .iter()
                .filter(|m| m.0 != "/harl/reward")
                .cloned()
                .collect();
            v.sort();
            v
        };
        assert_eq!(strip(&mine), strip(&theirs));
        assert_eq!(strip(&mine), strip(&messages(&input)));
        assert_eq!(labels(&out).len(), labels(&reference).len());
        let mut a = labels(&out);
        let mut b = labels(&reference);
        a.sort_by_key(|l| l.0);
        b.sort_by_key(|l| l.0);
        assert_eq!(a, b);

        // Through the summary: statistics, and each chunk index at a chunk whose
        // messages, read by the crate, are the ones the message indexes point at.
        let summary = mcap::Summary::read(&out_bytes)
            .expect("summary")
            .expect("present");
        let stats = summary.stats.as_ref().expect("statistics");
        assert_eq!(stats.message_count as usize, mine.len());
        assert_eq!(stats.chunk_count as usize, outs.len());
        assert_eq!(summary.chunk_indexes.len(), outs.len());
        let mut by_index = 0;
        for index in &summary.chunk_indexes {
            let offsets = summary
                .read_message_indexes(&out_bytes, index)
                .expect("message indexes");
            for (channel, entries) in offsets {
                for e in entries {
                    let m = summary
                        .seek_message(&out_bytes, index, &e)
                        .expect("message at its index entry");
                    assert_eq!(m.channel.id, channel.id);
                    assert_eq!(m.log_time, e.log_time);
                    by_index += 1;
                }
            }
        }
        assert_eq!(by_index, mine.len());
        assert_eq!(
            metadata_record(&out, "harl")
                .get("input")
                .map(String::as_str),
            Some("sim_low_full.mcap")
        );
    }

    /// The same input and configuration give the same bytes, whatever the threads and
    /// however the stages' timing falls (a model slows the labels against the copies);
    /// and where labels sit follows from the data: in a re-written log each label comes
    /// after the next frame's camera message and before the one after it.
    #[test]
    fn the_same_input_gives_the_same_bytes_and_labels_sit_by_their_frames() {
        let dir = scratch("deterministic");
        let rewrite = dir.join("rewrite.toml");
        std::fs::write(&rewrite, "[output]\ncopy_chunks = false\n").expect("config");
        let tiny = fixture("models/unet_tiny.onnx");
        let (rewrite, tiny) = (rewrite.to_str().unwrap(), tiny.to_str().unwrap());
        let model = ["--model", tiny, "--prefer-model", "--engine", "tract"];
        let both = ["--write-semantic", "--annotate"];
        // Each as stored (chunks copied verbatim) and re-written; and a sidecar.
        let runs: [(&str, &str, &[&str]); 7] = [
            (
                "sidecar",
                "crossing.mcap",
                &["--sidecar", "--write-semantic"],
            ),
            ("sim", "sim_low_full.mcap", &[]),
            ("sim-rewrite", "sim_low_full.mcap", &[]),
            ("python", "crossing.mcap", &both),
            ("python-rewrite", "crossing.mcap", &both),
            ("model", "crossing.mcap", &model),
            ("model-rewrite", "crossing.mcap", &model),
        ];
        for (name, input, extra) in runs {
            let input = fixture(input);
            let outs: Vec<Vec<u8>> = ["1", "2", "1"]
                .iter()
                .enumerate()
                .map(|(k, threads)| {
                    let out = dir.join(format!("{name}-{k}.mcap"));
                    let mut args = vec!["--quiet", "--threads", threads];
                    args.extend_from_slice(extra);
                    if name.ends_with("rewrite") {
                        args.extend(["--config", rewrite]);
                    }
                    label_ok(input.to_str().unwrap(), out.to_str().unwrap(), &args);
                    std::fs::read(&out).expect("output")
                })
                .collect();
            assert!(
                outs[0] == outs[1] && outs[1] == outs[2],
                "{name}: outputs differ"
            );
            if !name.ends_with("rewrite") {
                continue;
            }
            let order = messages(&dir.join(format!("{name}-0.mcap")));
            let at = |topic: &str| -> Vec<(u64, usize)> {
                order
                    .iter()
                    .enumerate()
                    .filter(|(_, m)| m.0 == topic)
                    .map(|(k, m)| (m.1, k))
                    .collect()
            };
            let (frames, labels) = (at("/camera/image"), at("/harl/reward"));
            assert_eq!(labels.len(), frames.len(), "{name}: a label a frame");
            for (k, &(t, pos)) in labels.iter().enumerate() {
                assert_eq!(t, frames[k].0, "{name}: labels in frame order");
                if k + 2 < frames.len() {
                    assert!(
                        frames[k + 1].1 < pos && pos < frames[k + 2].1,
                        "{name}: label {k} at record {pos}, frames at {:?}",
                        &frames[k..k + 3]
                    );
                }
            }
        }
    }

    /// Issue 9, item 2: a run that labels nothing is a failure, not a success.
    #[test]
    fn a_run_that_labels_no_frame_exits_3_unless_allow_empty() {
        let dir = scratch("empty-run");
        let config = dir.join("tight.toml");
        // crossing.mcap's speed samples lie 7 ms off its frames: a 1 ms gap finds none.
        std::fs::write(&config, "[align]\nmax_sample_gap_s = 0.001\n").expect("config");
        let out = dir.join("out.mcap");
        let input = fixture("crossing.mcap");
        let args = [
            "label",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
        ];
        let run = harl(&args);
        let err = stderr(&run);
        assert_eq!(run.status.code(), Some(3), "{err}");
        assert_eq!(err.lines().count(), 1, "one line: {err}");
        assert!(err.contains("crossing.mcap"), "{err}");
        assert!(
            err.contains("labelled 0 of 80 camera frames")
                && err.contains("80 no speed sample within max_sample_gap_s")
                && err.contains("--allow-empty"),
            "{err}"
        );
        assert_eq!(listing(&dir), vec!["tight.toml"], "no output left behind");

        let mut allowed = args.to_vec();
        allowed.push("--allow-empty");
        run_ok(&allowed);
        assert!(labels(&out).is_empty());
        assert_eq!(
            messages(&out).len(),
            messages(&input).len(),
            "the input's messages copied"
        );
    }

    #[test]
    fn designed_phases_get_the_methods_labels() {
        let dir = scratch("phases");
        let out = dir.join("out.mcap");
        label_ok(
            fixture("crossing.mcap").to_str().unwrap(),
            out.to_str().unwrap(),
            &[],
        );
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
        label_ok(
            fixture("variants.mcap").to_str().unwrap(),
            out.to_str().unwrap(),
            &[],
        );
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
        let run = label_ok(
            fixture("variants.mcap").to_str().unwrap(),
            out.to_str().unwrap(),
            &[],
        );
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
        label_ok(
            fixture("crossing.mcap").to_str().unwrap(),
            out.to_str().unwrap(),
            &["--sidecar"],
        );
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
        label_ok(
            fixture("crossing.mcap").to_str().unwrap(),
            once.to_str().unwrap(),
            &[],
        );
        label_ok(once.to_str().unwrap(), twice.to_str().unwrap(), &[]);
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
        label_ok(
            fixture("crossing.mcap").to_str().unwrap(),
            file.to_str().unwrap(),
            &[],
        );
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
        label_ok(
            log.to_str().unwrap(),
            out.to_str().unwrap(),
            &["--threads", "1"],
        );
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
        let out = label(
            fixture("crossing.mcap").to_str().unwrap(),
            dir.join("o.mcap").to_str().unwrap(),
            &["--config", bad_key.to_str().unwrap()],
        );
        assert_fails(&out, 2, "zetta");
        let bad_value = dir.join("bad_value.toml");
        std::fs::write(&bad_value, "[align]\nmax_sample_gap_s = -1.0\n").expect("write");
        let out = label(
            fixture("crossing.mcap").to_str().unwrap(),
            dir.join("o.mcap").to_str().unwrap(),
            &["--config", bad_value.to_str().unwrap()],
        );
        assert_fails(&out, 2, "align.max_sample_gap_s");
        assert_eq!(listing(&dir), vec!["bad_key.toml", "bad_value.toml"]);
    }

    #[test]
    fn overrides_change_the_labels() {
        let dir = scratch("config-override");
        let cfg = dir.join("harl.toml");
        std::fs::write(&cfg, "[risk]\nhistory_lookback = 3\n").expect("write");
        let (a, b) = (dir.join("a.mcap"), dir.join("b.mcap"));
        label_ok(
            fixture("crossing.mcap").to_str().unwrap(),
            a.to_str().unwrap(),
            &[],
        );
        label_ok(
            fixture("crossing.mcap").to_str().unwrap(),
            b.to_str().unwrap(),
            &["--config", cfg.to_str().unwrap()],
        );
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
        let out = label(
            fixture("crossing.mcap").to_str().unwrap(),
            dir.join("c.mcap").to_str().unwrap(),
            &["--config", cfg.to_str().unwrap()],
        );
        assert_fails(&out, 3, "missing channel /can/speed");
    }
}

mod inspect {
    use super::util::*;

    #[test]
    fn table_and_json_of_a_labelled_log() {
        let dir = scratch("inspect");
        let out = dir.join("out.mcap");
        label_ok(
            fixture("crossing.mcap").to_str().unwrap(),
            out.to_str().unwrap(),
            &[],
        );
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
        let run = label(input.to_str().unwrap(), out.to_str().unwrap(), &[]);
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
    fn a_length_larger_than_its_record_is_refused_without_allocating_it() {
        fails_cleanly("huge_length.mcap", "claims 3772055552 bytes");
        // Under a 2 GB address-space limit the claimed 3.7 GB could not even be asked
        // for: the same clean exit 3 shows nothing tried.
        let dir = scratch("bad-huge-limited");
        let input = fixture("bad/huge_length.mcap");
        let run = std::process::Command::new("sh")
            .arg("-c")
            .arg("ulimit -v 2000000 && exec \"$0\" label \"$1\" -o \"$2\"")
            .arg(env!("CARGO_BIN_EXE_harl"))
            .arg(&input)
            .arg(dir.join("out.mcap"))
            .output()
            .expect("run harl under ulimit");
        assert_eq!(run.status.code(), Some(3), "{}", stderr(&run));
        assert!(listing(&dir).is_empty());
    }

    #[test]
    fn not_an_mcap_log() {
        fails_cleanly("not_mcap.mcap", "not an MCAP log");
    }

    #[test]
    fn missing_file_and_directory() {
        let dir = scratch("bad-missing");
        let out = dir.join("out.mcap");
        let run = label(
            dir.join("nope.mcap").to_str().unwrap(),
            out.to_str().unwrap(),
            &[],
        );
        assert_fails(&run, 3, "nope.mcap: cannot open");
        let run = harl(&["label", dir.to_str().unwrap(), "-o", out.to_str().unwrap()]);
        assert_eq!(run.status.code(), Some(3));
        assert!(listing(&dir).is_empty());
    }

    #[test]
    fn output_over_its_input_is_refused() {
        let dir = scratch("bad-same");
        let copy = dir.join("in.mcap");
        std::fs::copy(fixture("crossing.mcap"), &copy).expect("copy");
        let run = label(copy.to_str().unwrap(), copy.to_str().unwrap(), &[]);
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
        let run = label(
            input.to_str().unwrap(),
            out.to_str().unwrap(),
            &["--recover"],
        );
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
            write_options: harl::mcap_io::write_options(&config.output),
            config,
            sidecar: false,
            recover: false,
            input_name: "synthetic".into(),
            summary: None,
            source: harl::segment::Source::GroundTruth,
            write_semantic: false,
            annotate: false,
            metadata: Default::default(),
            allow_empty: false,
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

mod import_a2d2 {
    //! `harl import a2d2` on `fixtures/a2d2` (written by `fixtures/a2d2/make_a2d2.py`):
    //! sequence 20180807_145028 (6 labelled frames, bus signals in the sibling
    //! camera_lidar_semantic_bus package) and the sensor-fusion sequence
    //! Gaimersheim/camera_lidar/20190401_121727 (3 frames, no labels).

    use std::path::{Path, PathBuf};
    use std::process::Output;

    use harl::proto::foxglove;
    use prost::Message as _;

    use super::util::*;

    const SEQ: &str = "20180807_145028";
    const FUSION: &str = "20190401_121727";
    /// Frame 0's cam_tstamp (TAI microseconds); frames are 100 ms apart.
    const T0_US: u64 = 1_533_653_465_250_017;
    const FRAME_US: u64 = 100_000;

    fn root() -> PathBuf {
        fixture("a2d2")
    }

    fn frames_dir(root: &Path) -> PathBuf {
        root.join("camera_lidar_semantic")
            .join(SEQ)
            .join("camera/cam_front_center")
    }

    fn frame_file(root: &Path, id: u32, ext: &str) -> PathBuf {
        frames_dir(root).join(format!("20180807145028_camera_frontcenter_{id:09}.{ext}"))
    }

    fn label_file(root: &Path, id: u32) -> PathBuf {
        root.join("camera_lidar_semantic").join(SEQ).join(format!(
            "label/cam_front_center/20180807145028_label_frontcenter_{id:09}.png"
        ))
    }

    fn import(args: &[&str]) -> Output {
        let mut all = vec!["import", "a2d2"];
        all.extend_from_slice(args);
        harl(&all)
    }

    fn import_ok(dir: &Path, out: &Path, extra: &[&str]) -> Output {
        let mut args = vec![
            "import",
            "a2d2",
            dir.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        run_ok(&args)
    }

    #[test]
    fn import_to_standard_output_gives_the_same_messages_as_to_a_file() {
        let dir = scratch("a2d2-stdout");
        let file = dir.join("file.mcap");
        let seq = ["--sequence", "20180807_145028"];
        import_ok(&root(), &file, &seq);
        let run = import(&[
            root().to_str().unwrap(),
            "-o",
            "-",
            "--quiet",
            seq[0],
            seq[1],
        ]);
        assert!(run.status.success(), "{}", stderr(&run));
        let piped = dir.join("piped.mcap");
        std::fs::write(&piped, &run.stdout).expect("write");
        let (a, b) = (messages(&file), messages(&piped));
        assert!(!a.is_empty());
        assert_eq!(a, b);
    }

    #[test]
    fn the_bytes_are_the_same_at_any_thread_count() {
        let dir = scratch("a2d2-threads");
        let seq = ["--sequence", SEQ, "--quiet"];
        let bytes: Vec<Vec<u8>> = ["1", "2", "1", "3"]
            .iter()
            .enumerate()
            .map(|(i, threads)| {
                let out = dir.join(format!("run{i}-t{threads}.mcap"));
                let mut extra = seq.to_vec();
                extra.extend_from_slice(&["--threads", threads]);
                import_ok(&root(), &out, &extra);
                std::fs::read(&out).expect("read import")
            })
            .collect();
        assert!(bytes[0].len() > 100_000, "{} bytes", bytes[0].len());
        for (i, b) in bytes.iter().enumerate().skip(1) {
            assert!(*b == bytes[0], "run {i} differs from run 0");
        }
    }

    fn copy_dir(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).expect("mkdir");
        for entry in std::fs::read_dir(from).expect("read_dir") {
            let entry = entry.expect("entry");
            let target = to.join(entry.file_name());
            if entry.file_type().expect("type").is_dir() {
                copy_dir(&entry.path(), &target);
            } else {
                std::fs::copy(entry.path(), &target).expect("copy");
            }
        }
    }

    /// A copy of the fixture root to break, and an empty output folder.
    fn broken(name: &str, edit: impl FnOnce(&Path)) -> (PathBuf, PathBuf) {
        let data = scratch(&format!("a2d2-{name}-data"));
        copy_dir(&root(), &data);
        edit(&data);
        (data, scratch(&format!("a2d2-{name}-out")))
    }

    /// Exit 3, one line naming `file` and containing `needle`, nothing left behind.
    fn fails_cleanly(data: &Path, out_dir: &Path, extra: &[&str], file: &str, needle: &str) {
        let out = out_dir.join("out.mcap");
        let mut args = vec![data.to_str().unwrap(), "-o", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        let run = import(&args);
        let err = stderr(&run);
        assert_eq!(run.status.code(), Some(3), "{err}");
        let lines: Vec<&str> = err.lines().collect();
        assert_eq!(lines.len(), 1, "one line: {err}");
        assert!(lines[0].contains(file), "names {file}: {err}");
        assert!(err.contains(needle), "{needle}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(
            listing(out_dir).is_empty(),
            "left behind: {:?}",
            listing(out_dir)
        );
    }

    fn metadata(path: &Path) -> std::collections::BTreeMap<String, String> {
        metadata_record(path, "a2d2")
    }

    fn topics(path: &Path) -> std::collections::BTreeSet<String> {
        messages(path).into_iter().map(|m| m.0).collect()
    }

    fn json(data: &[u8]) -> serde_json::Value {
        serde_json::from_slice(data).expect("json message")
    }

    #[test]
    fn import_then_label_flags_the_pedestrian_on_the_road_only() {
        let dir = scratch("a2d2-e2e");
        let (log, labelled) = (dir.join("a2d2.mcap"), dir.join("labelled.mcap"));
        import_ok(&root(), &log, &["--sequence", SEQ]);
        label_ok(log.to_str().unwrap(), labelled.to_str().unwrap(), &[]);
        let l = labels(&labelled);
        assert_eq!(l.len(), 6, "every frame labelled");
        for (i, (t, _)) in l.iter().enumerate() {
            assert_eq!(*t, (T0_US + i as u64 * FRAME_US) * 1000);
        }
        let l: Vec<_> = l.into_iter().map(|(_, l)| l).collect();
        let unsafe_frames: Vec<usize> = (0..6).filter(|&i| l[i].r#unsafe).collect();
        assert_eq!(unsafe_frames, vec![2], "only the pedestrian on the road");
        assert_eq!(l[2].risk_pedestrian, 1.0);
        // On the sidewalk: low, safe; the frame after a pedestrian vanished: history.
        assert_eq!((l[1].risk_pedestrian, l[1].r#unsafe), (0.1, false));
        assert_eq!(l[3].risk_history, 0.5);
        // Frame 4: a crossing with the ego car's bonnet (14% of the image) in view and
        // no other vehicle: clear, because Ego car is Unlabeled, not a vehicle.
        assert_eq!(l[4].risk_crossing, 0.1);
        // Frame 5: the same crossing behind a truck: occluded.
        assert_eq!(l[5].risk_crossing, 0.5);
        assert_eq!(l[5].risk_pedestrian, 0.1);
        // Bus: km/h to m/s (10 m/s at frame 0, +1 m/s^2), on the TAI clock.
        for (i, label) in l.iter().enumerate() {
            let expected = 10.0 + 0.1 * i as f64;
            assert!(
                (label.speed_mps - expected).abs() < 1e-6,
                "frame {i}: {}",
                label.speed_mps
            );
            assert!((label.acceleration_mps2 - 1.0).abs() < 1e-9);
        }
        // Pedal 25 % until 0.25 s, brake 40 bar from 0.35 s (of 100 bar full).
        let actions: Vec<f64> = l.iter().map(|l| l.action.expect("action")).collect();
        assert_eq!(actions, vec![0.25, 0.25, 0.25, 0.0, -0.4, -0.4]);
    }

    #[test]
    fn channels_hold_the_frames_as_they_are_on_one_clock() {
        let dir = scratch("a2d2-channels");
        let log = dir.join("a2d2.mcap");
        // DIR is the sequence folder itself: bus signals in the sibling package,
        // cams_lidars.json and class_list.json two folders up.
        let run = import_ok(&root().join("camera_lidar_semantic").join(SEQ), &log, &[]);
        let err = stderr(&run);
        assert_eq!(err.lines().count(), 1, "one summary line: {err}");
        assert!(
            err.contains("imported 6 frames of camera_lidar_semantic/20180807_145028")
                && err.contains("frames/s"),
            "{err}"
        );
        let all = messages(&log);
        let times: Vec<u64> = all.iter().map(|m| m.1).collect();
        assert!(
            times.windows(2).all(|w| w[0] <= w[1]),
            "merged in time order"
        );
        let ids = [91, 95, 100, 104, 109, 113];
        let images: Vec<_> = all.iter().filter(|m| m.0 == "/camera/image").collect();
        assert_eq!(images.len(), 6);
        for (i, m) in images.iter().enumerate() {
            assert_eq!(
                m.1,
                (T0_US + i as u64 * FRAME_US) * 1000,
                "log_time from cam_tstamp"
            );
            assert_eq!(m.2, m.1);
            let image = foxglove::CompressedImage::decode(m.4.as_slice()).expect("image");
            assert_eq!(image.format, "png");
            let file = std::fs::read(frame_file(&root(), ids[i], "png")).expect("png");
            assert!(image.data == file, "frame {i}: the png bytes as they are");
        }
        let maps: Vec<_> = all.iter().filter(|m| m.0 == "/camera/semantic").collect();
        assert_eq!(maps.len(), 6);
        for (m, image) in maps.iter().zip(&images) {
            assert_eq!(m.1, image.1, "same log_time as the frame");
        }
        let map = foxglove::RawImage::decode(maps[4].4.as_slice()).expect("raw image");
        assert_eq!(
            (map.width, map.height, map.step, map.encoding.as_str()),
            (192, 120, 192, "mono8")
        );
        assert_eq!(map.data.len(), 192 * 120);
        assert!(map.data.iter().all(|&c| c < 28), "taxonomy ids only");
        let at = |x: usize, y: usize| map.data[y * 192 + x];
        assert_eq!(at(96, 110), 0, "Ego car: Unlabeled");
        assert_eq!(
            (at(96, 5), at(60, 70), at(5, 70)),
            (11, 1, 2),
            "sky, road, sidewalk"
        );
        assert_eq!(
            (at(45, 90), at(96, 57), at(43, 60)),
            (27, 24, 24),
            "crossing, lines"
        );
        assert!(
            !map.data.iter().any(|c| (14..=19).contains(c)),
            "no vehicle"
        );
        let calibration: Vec<_> = all
            .iter()
            .filter(|m| m.0 == "/camera/calibration")
            .collect();
        assert_eq!(calibration.len(), 1);
        let c = foxglove::CameraCalibration::decode(calibration[0].4.as_slice()).expect("calib");
        let cams: serde_json::Value =
            serde_json::from_slice(&std::fs::read(root().join("cams_lidars.json")).unwrap())
                .unwrap();
        let k: Vec<f64> = cams["cameras"]["front_center"]["CamMatrix"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|row| row.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
            .collect();
        assert_eq!(c.k, k, "K row-major from CamMatrix");
        assert_eq!((c.width, c.height), (192, 120));
        // Speed in m/s; the fixture's bus shares the cameras' clock: no shift.
        let bus: serde_json::Value = serde_json::from_slice(
            &std::fs::read(
                root()
                    .join("camera_lidar_semantic_bus")
                    .join(SEQ)
                    .join("bus/20180807145028_bus_signals.json"),
            )
            .unwrap(),
        )
        .unwrap();
        let first = &bus["vehicle_speed"]["values"][0];
        let speeds: Vec<_> = all.iter().filter(|m| m.0 == "/vehicle/speed").collect();
        assert_eq!(
            speeds.len(),
            bus["vehicle_speed"]["values"].as_array().unwrap().len()
        );
        assert_eq!(speeds[0].1, first[0].as_u64().unwrap() * 1000);
        for m in &speeds {
            let v = json(&m.4);
            let kmh = v["vehicle_speed_kmh"].as_f64().unwrap();
            assert!((v["speed_mps"].as_f64().unwrap() - kmh / 3.6).abs() < 1e-12);
        }
        let imu = all.iter().find(|m| m.0 == "/imu").expect("imu");
        assert_eq!(json(&imu.4)["linear_acceleration"]["x"], 1.0);
        let meta = metadata(&log);
        for (key, value) in [
            ("clock", "cameras (cam_tstamp)"),
            ("bus_clock_offset_s", "0"),
            ("bus_clock", "same clock as the cameras"),
            ("sequence", SEQ),
            ("package", "camera_lidar_semantic"),
            ("camera", "front_center"),
            ("class_map", "a2d2"),
            ("frames", "6"),
            ("labelled_frames", "6"),
            ("frames_outside_bus_range", "0"),
        ] {
            assert_eq!(meta.get(key).map(String::as_str), Some(value), "{key}");
        }
        assert!(meta["source"].ends_with(SEQ), "{}", meta["source"]);
        assert!(meta["bus_signals"].contains("camera_lidar_semantic_bus"));
        assert!(meta["action_mapping"].contains("100 bar"));
    }

    #[test]
    fn unknown_colours_become_unlabeled_and_are_counted() {
        let dir = scratch("a2d2-unknown");
        let log = dir.join("a2d2.mcap");
        let run = import_ok(&root(), &log, &["--sequence", SEQ]);
        let err = stderr(&run);
        assert!(
            err.contains(
                "unknown colours (as Unlabeled): 100 px in 1 of 6 frames (#123456 100 px)"
            ),
            "{err}"
        );
        let meta = metadata(&log);
        assert_eq!(meta["unknown_colour_pixels"], "100");
        assert_eq!(meta["frames_with_unknown_colours"], "1");
        assert_eq!(meta["unknown_colours"], r##"{"#123456":100}"##);
        let maps: Vec<_> = messages(&log)
            .into_iter()
            .filter(|m| m.0 == "/camera/semantic")
            .collect();
        let map = foxglove::RawImage::decode(maps[5].4.as_slice()).expect("raw image");
        // The 10x10 patch at (0..10, 40..50) is Unlabeled.
        assert!((40..50).all(|y| (0..10).all(|x| map.data[y * 192 + x] == 0)));
    }

    #[test]
    fn class_map_is_data_and_another_can_be_given() {
        let dir = scratch("a2d2-class-map");
        // The built-in table, with Ego car turned into a car: frame 4's crossing then
        // looks occluded by the bonnet, which is why the table says 0.
        let table = harl::import::classes::A2D2.replace(
            r##"{ colour = "#48d1cc", name = "Ego car", id = 0,"##,
            r##"{ colour = "#48d1cc", name = "Ego car", id = 14,"##,
        );
        assert_ne!(table, harl::import::classes::A2D2);
        let map = dir.join("ego_is_a_car.toml");
        std::fs::write(&map, table).expect("write");
        let (log, labelled) = (dir.join("a.mcap"), dir.join("l.mcap"));
        import_ok(
            &root(),
            &log,
            &["--sequence", SEQ, "--class-map", map.to_str().unwrap()],
        );
        label_ok(log.to_str().unwrap(), labelled.to_str().unwrap(), &[]);
        assert_eq!(labels(&labelled)[4].1.risk_crossing, 0.5);
        assert_eq!(metadata(&log)["class_map_source"], map.to_str().unwrap());
        // A broken table is a usage error naming the entry.
        std::fs::write(&map, "name = \"x\"\ntaxonomy = \"harl28\"\nclasses = [{ colour = \"#ff00ff\", name = \"Road\", id = 99 }]\n").unwrap();
        let out = dir.join("b.mcap");
        let run = import(&[
            root().to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--sequence",
            SEQ,
            "--class-map",
            map.to_str().unwrap(),
        ]);
        assert_eq!(run.status.code(), Some(2), "{}", stderr(&run));
        assert!(stderr(&run).contains("classes[0]") && stderr(&run).contains("99"));
        assert!(!out.exists());
    }

    #[test]
    fn sensor_fusion_sequence_without_labels_has_no_semantic_channel() {
        let dir = scratch("a2d2-fusion");
        let log = dir.join("fusion.mcap");
        let run = import_ok(&root(), &log, &["--sequence", FUSION]);
        assert!(
            stderr(&run).contains("0 with semantic maps"),
            "{}",
            stderr(&run)
        );
        let t = topics(&log);
        assert!(!t.contains("/camera/semantic"), "{t:?}");
        for topic in [
            "/camera/image",
            "/camera/calibration",
            "/vehicle/speed",
            "/imu",
            "/vehicle/control",
        ] {
            assert!(t.contains(topic), "{topic}: {t:?}");
        }
        let speed = messages(&log)
            .into_iter()
            .find(|m| m.0 == "/vehicle/speed")
            .unwrap();
        assert_eq!(json(&speed.4)["speed_mps"], 5.0);
        assert_eq!(metadata(&log)["package"], "camera_lidar");
        // harl label then asks for a model.
        let run = label(
            log.to_str().unwrap(),
            dir.join("l.mcap").to_str().unwrap(),
            &[],
        );
        assert_fails(&run, 3, "missing channel /camera/semantic");
        assert!(stderr(&run).contains("--model"), "{}", stderr(&run));
    }

    #[test]
    fn missing_bus_fails_unless_allowed() {
        let (data, out_dir) = broken("no-bus", |d| {
            std::fs::remove_dir_all(d.join("camera_lidar_semantic_bus")).unwrap();
        });
        fails_cleanly(
            &data,
            &out_dir,
            &["--sequence", SEQ],
            SEQ,
            "missing bus signals",
        );
        let x = out_dir.join("x.mcap");
        let run = import(&[
            data.to_str().unwrap(),
            "-o",
            x.to_str().unwrap(),
            "--sequence",
            SEQ,
        ]);
        assert!(
            stderr(&run).contains("--allow-missing-bus"),
            "{}",
            stderr(&run)
        );
        let log = out_dir.join("no_bus.mcap");
        import_ok(&data, &log, &["--sequence", SEQ, "--allow-missing-bus"]);
        let t = topics(&log);
        assert!(
            t.contains("/camera/semantic") && !t.contains("/vehicle/speed"),
            "{t:?}"
        );
        assert_eq!(metadata(&log)["bus_signals"], "none");
    }

    #[test]
    fn backwards_timestamp() {
        let (data, out_dir) = broken("backwards", |d| {
            let json = frame_file(d, 104, "json");
            let text = std::fs::read_to_string(&json).unwrap();
            let moved = text.replace(
                &(T0_US + 3 * FRAME_US).to_string(),
                &(T0_US + FRAME_US / 2).to_string(),
            );
            assert_ne!(text, moved);
            std::fs::write(&json, moved).unwrap();
        });
        fails_cleanly(
            &data,
            &out_dir,
            &["--sequence", SEQ],
            "20180807145028_camera_frontcenter_000000104.json",
            "goes backwards",
        );
    }

    #[test]
    fn missing_frame_json_and_json_without_cam_tstamp() {
        let (data, out_dir) = broken("no-json", |d| {
            std::fs::remove_file(frame_file(d, 95, "json")).unwrap();
        });
        fails_cleanly(
            &data,
            &out_dir,
            &["--sequence", SEQ],
            "20180807145028_camera_frontcenter_000000095.png",
            "missing frame json",
        );
        let (data, out_dir) = broken("no-tstamp", |d| {
            std::fs::write(frame_file(d, 95, "json"), r#"{"cam_name": "front_center"}"#).unwrap();
        });
        fails_cleanly(
            &data,
            &out_dir,
            &["--sequence", SEQ],
            "20180807145028_camera_frontcenter_000000095.json",
            "no cam_tstamp key",
        );
    }

    #[test]
    fn corrupt_pngs() {
        let (data, out_dir) = broken("cut-label", |d| {
            let label = label_file(d, 100);
            let bytes = std::fs::read(&label).unwrap();
            std::fs::write(&label, &bytes[..bytes.len() / 2]).unwrap();
        });
        fails_cleanly(
            &data,
            &out_dir,
            &["--sequence", SEQ],
            "20180807145028_label_frontcenter_000000100.png",
            "label image",
        );
        let (data, out_dir) = broken("bad-label-data", |d| {
            // Whole chunks, but the compressed pixels are garbage: only decoding finds it.
            let label = label_file(d, 100);
            let mut bytes = std::fs::read(&label).unwrap();
            let idat = bytes.windows(4).position(|w| w == b"IDAT").unwrap();
            for b in &mut bytes[idat + 4..idat + 40] {
                *b = 0xa5;
            }
            std::fs::write(&label, bytes).unwrap();
        });
        fails_cleanly(
            &data,
            &out_dir,
            &["--sequence", SEQ],
            "20180807145028_label_frontcenter_000000100.png",
            "label image",
        );
        let (data, out_dir) = broken("not-png", |d| {
            std::fs::write(frame_file(d, 109, "png"), b"not a png at all").unwrap();
        });
        fails_cleanly(
            &data,
            &out_dir,
            &["--sequence", SEQ],
            "20180807145028_camera_frontcenter_000000109.png",
            "signature",
        );
    }

    #[test]
    fn wrong_folder_names_what_was_looked_for() {
        let out_dir = scratch("a2d2-wrong");
        let bad = fixture("bad");
        fails_cleanly(
            &bad,
            &out_dir,
            &[],
            bad.to_str().unwrap(),
            "not an A2D2 folder: looked for camera/cam_front_center/",
        );
        fails_cleanly(
            &root(),
            &out_dir,
            &["--camera", "rear_center"],
            "a2d2",
            "cam_rear_center",
        );
        let missing = out_dir.join("nowhere");
        let run = import(&[
            missing.to_str().unwrap(),
            "-o",
            out_dir.join("o.mcap").to_str().unwrap(),
        ]);
        assert_fails(&run, 3, "nowhere: cannot read");
        fails_cleanly(
            &root(),
            &out_dir,
            &["--sequence", "20990101_000000"],
            "a2d2",
            "sequence 20990101_000000",
        );
        assert!(listing(&out_dir).is_empty());
    }

    #[test]
    fn usage_errors_exit_2() {
        let out_dir = scratch("a2d2-usage");
        let out = out_dir.join("o.mcap");
        let o = out.to_str().unwrap();
        let r = root();
        let dir = r.to_str().unwrap();
        let several = import(&[dir, "-o", o]);
        assert_eq!(several.status.code(), Some(2));
        let err = stderr(&several);
        assert!(
            err.contains(SEQ) && err.contains(FUSION) && err.contains("--sequence"),
            "{err}"
        );
        for flags in [
            &["--full-brake-bar", "0"][..],
            &["--brake-threshold-bar", "200"],
            &["--full-pedal-pct", "101"],
            &["--camera", "../etc"],
            &["--threads", "0"],
        ] {
            let mut args = vec![dir, "-o", o, "--sequence", SEQ];
            args.extend_from_slice(flags);
            let run = import(&args);
            assert_eq!(run.status.code(), Some(2), "{flags:?}: {}", stderr(&run));
            assert_eq!(stderr(&run).lines().count(), 1, "{}", stderr(&run));
        }
        assert!(listing(&out_dir).is_empty());
    }

    /// The fixture with sequence SEQ's bus timestamps moved by `shift_us`.
    fn bus_shifted(name: &str, shift_us: i64) -> (PathBuf, PathBuf) {
        broken(name, |data| {
            let file = data
                .join("camera_lidar_semantic_bus")
                .join(SEQ)
                .join("bus/20180807145028_bus_signals.json");
            let mut bus: serde_json::Value =
                serde_json::from_slice(&std::fs::read(&file).expect("bus")).expect("json");
            for signal in bus.as_object_mut().expect("object").values_mut() {
                for pair in signal["values"].as_array_mut().expect("values") {
                    pair[0] = (pair[0].as_i64().expect("t_us") + shift_us).into();
                }
            }
            std::fs::write(&file, serde_json::to_vec(&bus).expect("json")).expect("write");
        })
    }

    /// Issue 9, item 1: a bus on UTC (37 s behind the cameras' TAI) is found from the
    /// data and shifted; the labels are those of the fixture on one clock.
    #[test]
    fn a_bus_on_utc_is_detected_and_shifted_by_37_s() {
        let (data, out) = bus_shifted("utc", -37_000_000);
        let log = out.join("a.mcap");
        let run = import_ok(&data, &log, &["--sequence", SEQ]);
        let err = stderr(&run);
        assert!(
            err.contains("bus timestamps shifted by +37 s onto the cameras' clock (UTC to TAI)")
                && err.contains("unshifted, 0 frames fell inside"),
            "{err}"
        );
        let meta = metadata(&log);
        assert_eq!(meta["bus_clock"], "detected (UTC to TAI)");
        assert_eq!(meta["bus_clock_offset_s"], "37");
        assert_eq!(meta["frames_outside_bus_range"], "0");
        let reference = out.join("reference.mcap");
        import_ok(&root(), &reference, &["--sequence", SEQ]);
        let (a, b) = (out.join("a.labelled.mcap"), out.join("ref.labelled.mcap"));
        label_ok(log.to_str().unwrap(), a.to_str().unwrap(), &[]);
        label_ok(reference.to_str().unwrap(), b.to_str().unwrap(), &[]);
        let (got, want) = (labels(&a), labels(&b));
        assert_eq!(got.len(), 6);
        assert_eq!(got, want);
    }

    #[test]
    fn a_given_bus_clock_offset_is_used_as_it_is() {
        let (data, out) = bus_shifted("given", -37_000_000);
        let log = out.join("a.mcap");
        let run = import_ok(
            &data,
            &log,
            &["--sequence", SEQ, "--bus-clock-offset-s", "37"],
        );
        assert!(
            stderr(&run).contains("bus timestamps shifted by +37 s (--bus-clock-offset-s)"),
            "{}",
            stderr(&run)
        );
        assert_eq!(metadata(&log)["bus_clock"], "given (--bus-clock-offset-s)");
        std::fs::remove_file(&log).expect("rm");
        // A given shift that leaves every frame outside the bus's time range: exit 3.
        fails_cleanly(
            &data,
            &out,
            &["--sequence", SEQ, "--bus-clock-offset-s", "0"],
            "20180807145028_bus_signals.json",
            "shifted by +0 s (--bus-clock-offset-s)",
        );
    }

    #[test]
    fn a_bus_on_an_unrelated_clock_exits_3_naming_both_time_ranges() {
        let hour_us = 3_600_000_000;
        let (data, out) = bus_shifted("unrelated", -hour_us);
        let first_speed = T0_US - 1_000_000 + 7_000 - hour_us as u64;
        fails_cleanly(
            &data,
            &out,
            &["--sequence", SEQ],
            "20180807145028_bus_signals.json",
            &format!(
                "camera frames' ({}..{} us), unshifted and shifted by +37 s, found {first_speed}..",
                T0_US,
                T0_US + 5 * FRAME_US
            ),
        );
    }

    #[test]
    fn action_mapping_flags_change_the_actions() {
        let dir = scratch("a2d2-action");
        let log = dir.join("a.mcap");
        import_ok(
            &root(),
            &log,
            &[
                "--sequence",
                SEQ,
                "--full-brake-bar",
                "80",
                "--full-pedal-pct",
                "50",
            ],
        );
        let actions: Vec<f64> = messages(&log)
            .into_iter()
            .filter(|m| m.0 == "/vehicle/control")
            .map(|m| json(&m.4)["action"].as_f64().unwrap())
            .collect();
        assert_eq!(actions.first(), Some(&0.5), "25 % of a 50 % full pedal");
        assert_eq!(actions.last(), Some(&-0.5), "40 bar of 80");
        assert!(actions.iter().all(|a| (-1.0..=1.0).contains(a)));
        assert_eq!(metadata(&log)["full_brake_bar"], "80");
    }
}

mod model {
    use super::util::*;

    fn model(name: &str) -> String {
        fixture(&format!("models/{name}"))
            .to_str()
            .unwrap()
            .to_string()
    }

    fn unlabelled_log(dir: &std::path::Path) -> std::path::PathBuf {
        let log = dir.join("fleet.mcap");
        run_ok(&[
            "synth",
            "-o",
            log.to_str().unwrap(),
            "--frames",
            "30",
            "--no-semantic",
        ]);
        log
    }

    /// The shipped model's unsafe-flag agreement with the ground truth's labels on
    /// `sim_low_full.mcap`, and its recall of the unsafe frames, at least (measured
    /// with tract: 0.734 and 0.796, 74 of 93; a margin of a few frames for other
    /// CPUs' kernels). Its pedestrian bias was chosen for a recall of 0.95 on other
    /// logs, which costs this one episode agreement (without the bias: 0.804 and
    /// 0.667). Issue 11 aims at 0.97 and 0.95: raise these as the model gets there.
    const AGREEMENT: f64 = 0.71;
    const RECALL: f64 = 0.76;

    /// `fixtures/models/unet_sim.onnx` (trained by `harl-train segment` on simulator
    /// logs of other seeds, fixtures/README.md) labels the simulator fixture nearly as
    /// its own ground-truth maps do.
    #[test]
    fn the_shipped_model_labels_a_simulator_log_as_its_ground_truth_does() {
        let dir = scratch("model-shipped");
        let log = fixture("sim_low_full.mcap");
        let (truth, by_model) = (dir.join("truth.mcap"), dir.join("model.mcap"));
        label_ok(log.to_str().unwrap(), truth.to_str().unwrap(), &[]);
        label_ok(
            log.to_str().unwrap(),
            by_model.to_str().unwrap(),
            &[
                "--model",
                &model("unet_sim.onnx"),
                "--prefer-model",
                "--engine",
                "tract",
            ],
        );
        let (a, b) = (labels(&truth), labels(&by_model));
        assert_eq!(a.len(), b.len());
        let same = a
            .iter()
            .zip(&b)
            .filter(|(x, y)| x.1.r#unsafe == y.1.r#unsafe)
            .count();
        let unsafe_truth = a.iter().filter(|x| x.1.r#unsafe).count();
        let found = a
            .iter()
            .zip(&b)
            .filter(|(x, y)| x.1.r#unsafe && y.1.r#unsafe)
            .count();
        assert!(
            unsafe_truth > 10,
            "the fixture has unsafe frames: {unsafe_truth}"
        );
        let agreement = same as f64 / a.len() as f64;
        let recall = found as f64 / unsafe_truth as f64;
        assert!(
            agreement >= AGREEMENT && recall >= RECALL,
            "unsafe flag agreement {agreement:.3}, recall {recall:.3} ({found} of {unsafe_truth})"
        );
    }

    #[test]
    fn a_real_model_segments_a_log_without_maps_end_to_end() {
        let dir = scratch("model-e2e");
        let log = unlabelled_log(&dir);
        let out = dir.join("out.mcap");
        // Without a model the semantic channel is missing.
        let run = harl(&["label", log.to_str().unwrap(), "-o", out.to_str().unwrap()]);
        assert_fails(&run, 3, "give --model");
        label_ok(
            log.to_str().unwrap(),
            out.to_str().unwrap(),
            &[
                "--model",
                &model("unet_tiny.onnx"),
                "--engine",
                "tract",
                "--write-semantic",
                "--threads",
                "2",
            ],
        );
        let l = labels(&out);
        assert_eq!(l.len(), 30);
        let maps: Vec<_> = messages(&out)
            .into_iter()
            .filter(|m| m.0 == "/harl/semantic")
            .collect();
        assert_eq!(maps.len(), 30);
        let label_times: Vec<u64> = l.iter().map(|(t, _)| *t).collect();
        let map_times: Vec<u64> = maps.iter().map(|m| m.1).collect();
        assert_eq!(label_times, map_times, "maps and labels in frame order");
        // The model's sha256 is in the metadata record.
        let sha = std::process::Command::new("sha256sum")
            .arg(model("unet_tiny.onnx"))
            .output()
            .expect("sha256sum");
        let sha = String::from_utf8_lossy(&sha.stdout)
            .split_whitespace()
            .next()
            .unwrap_or_default()
            .to_string();
        let meta = metadata_record(&out, "harl");
        assert_eq!(meta.get("model_sha256"), Some(&sha));
        assert_eq!(meta.get("engine").map(String::as_str), Some("tract"));
        assert_eq!(meta["engine_choice"], "tract (--engine tract)");
    }

    /// Issue 9, item 3: `--engine auto` (the default) takes onnxruntime when its
    /// library is found and loads, and tract otherwise, and says which.
    #[test]
    fn auto_takes_tract_without_an_onnxruntime_library_and_when_it_does_not_load() {
        let dir = scratch("model-auto");
        let log = unlabelled_log(&dir);
        let empty_path = dir.join("no-python");
        std::fs::create_dir_all(&empty_path).expect("mkdir");
        let run = |out: &std::path::Path, extra: &[&str]| {
            // No ORT_DYLIB_PATH and no python3 on PATH: nothing to find.
            std::process::Command::new(env!("CARGO_BIN_EXE_harl"))
                .args(["label", log.to_str().unwrap(), "-o", out.to_str().unwrap()])
                .args(["--model", &model("unet_tiny.onnx")])
                .args(extra)
                .env("ORT_DYLIB_PATH", "")
                .env("PATH", &empty_path)
                .stdin(std::process::Stdio::null())
                .output()
                .expect("run harl")
        };
        let out = dir.join("none.mcap");
        let done = run(&out, &[]);
        assert!(done.status.success(), "{}", stderr(&done));
        assert!(
            stderr(&done).contains("engine tract (--engine auto: no onnxruntime library found)"),
            "{}",
            stderr(&done)
        );
        let meta = metadata_record(&out, "harl");
        assert_eq!(meta["engine"], "tract");
        assert_eq!(labels(&out).len(), 30);

        // A library that is found but does not load: a warning, then tract.
        let fake = dir.join("libonnxruntime.so.1.32.0");
        std::fs::write(&fake, b"not a shared library").expect("write");
        let out = dir.join("broken.mcap");
        let done = run(&out, &["--ort-lib", fake.to_str().unwrap()]);
        let err = stderr(&done);
        assert!(done.status.success(), "{err}");
        assert!(err.contains("cannot run the model, using tract"), "{err}");
        assert_eq!(metadata_record(&out, "harl")["engine"], "tract");
        // Asked for by name, the same library is an error.
        let out = dir.join("named.mcap");
        let done = run(
            &out,
            &[
                "--engine",
                "onnxruntime",
                "--ort-lib",
                fake.to_str().unwrap(),
            ],
        );
        assert_eq!(done.status.code(), Some(2), "{}", stderr(&done));
        assert!(stderr(&done).contains("cannot load"), "{}", stderr(&done));
        assert!(!out.exists());
    }

    #[cfg(feature = "onnxruntime")]
    #[test]
    fn auto_takes_onnxruntime_when_its_library_is_found() {
        let Some(lib) = std::env::var_os("ORT_DYLIB_PATH").filter(|l| !l.is_empty()) else {
            eprintln!(
                "auto_takes_onnxruntime_when_its_library_is_found: ORT_DYLIB_PATH is not set: the onnxruntime engine is not tested"
            );
            return;
        };
        let dir = scratch("model-auto-ort");
        let log = unlabelled_log(&dir);
        let out = dir.join("out.mcap");
        let done = label_ok(
            log.to_str().unwrap(),
            out.to_str().unwrap(),
            &["--model", &model("unet_tiny.onnx")],
        );
        let meta = metadata_record(&out, "harl");
        assert_eq!(meta["engine"], "onnxruntime");
        let choice = format!(
            "onnxruntime (--engine auto: {} from ORT_DYLIB_PATH)",
            lib.to_string_lossy()
        );
        assert_eq!(meta["engine_choice"], choice);
        assert!(stderr(&done).contains(&choice), "{}", stderr(&done));
    }

    #[test]
    fn the_logs_own_maps_win_unless_the_model_is_preferred() {
        let dir = scratch("model-prefer");
        let (a, b, c) = (dir.join("a.mcap"), dir.join("b.mcap"), dir.join("c.mcap"));
        let input = fixture("crossing.mcap");
        run_ok(&["label", input.to_str().unwrap(), "-o", a.to_str().unwrap()]);
        label_ok(
            input.to_str().unwrap(),
            b.to_str().unwrap(),
            &["--model", &model("unet_tiny.onnx")],
        );
        label_ok(
            input.to_str().unwrap(),
            c.to_str().unwrap(),
            &["--model", &model("unet_tiny.onnx"), "--prefer-model"],
        );
        let unsafe_of = |p: &std::path::Path| {
            labels(p)
                .iter()
                .map(|(_, l)| l.r#unsafe)
                .collect::<Vec<_>>()
        };
        assert_eq!(
            unsafe_of(&a),
            unsafe_of(&b),
            "ground truth used when present"
        );
        assert_ne!(
            unsafe_of(&a),
            unsafe_of(&c),
            "the untrained model sees other things"
        );
    }

    /// Each (model, needle): exit 2, one line naming the model file and saying `needle`,
    /// nothing left behind.
    fn refused(scratch_name: &str, engine: &[&str], cases: &[(&str, &str)]) {
        let dir = scratch(scratch_name);
        let out = dir.join("out.mcap");
        let input = fixture("crossing.mcap");
        for (name, needle) in cases {
            let path = model(name);
            let mut args = vec![
                "label",
                input.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
                "--model",
                &path,
                "--prefer-model",
            ];
            args.extend_from_slice(engine);
            let run = harl(&args);
            let err = stderr(&run);
            assert_eq!(run.status.code(), Some(2), "{name}: {err}");
            assert!(err.contains(&path) && err.contains(needle), "{name}: {err}");
            assert_eq!(err.lines().count(), 1, "{err}");
        }
        assert!(listing(&dir).is_empty());
    }

    #[test]
    fn models_that_break_the_contract_exit_2_naming_the_file() {
        refused(
            "model-bad",
            &["--engine", "tract"],
            &[
                (
                    "bad_rgb_input.onnx",
                    "expected 1 input channels (grey), found 3",
                ),
                ("bad_classes21.onnx", "expected output [N, 28, 224, 224]"),
                ("bad_size256.onnx", "expected 224 input rows, found 256"),
                ("not_onnx.onnx", "expected an ONNX model"),
                ("missing.onnx", "cannot read the model"),
            ],
        );
    }

    #[test]
    fn a_corrupt_camera_frame_stops_a_model_run_with_exit_3() {
        // Frame 5 of 40 is a png cut off halfway: more frames follow than the
        // workers' queues hold, so the run must stop cleanly, not wait forever.
        let dir = scratch("model-corrupt");
        let out = dir.join("out.mcap");
        let input = fixture("bad/corrupt_camera.mcap");
        for threads in ["1", "2"] {
            let run = label(
                input.to_str().unwrap(),
                out.to_str().unwrap(),
                &[
                    "--model",
                    &model("unet_tiny.onnx"),
                    "--prefer-model",
                    "--threads",
                    threads,
                ],
            );
            let err = stderr(&run);
            assert_eq!(run.status.code(), Some(3), "{err}");
            assert!(
                err.contains("corrupt_camera.mcap") && err.contains("/camera/image"),
                "{err}"
            );
            assert_eq!(err.lines().count(), 1, "{err}");
            assert!(listing(&dir).is_empty(), "nothing left behind");
        }
    }

    #[test]
    fn other_class_counts_work_when_the_configuration_says_so() {
        let dir = scratch("model-classes");
        let cfg = dir.join("harl.toml");
        std::fs::write(
            &cfg,
            "[classes]\ncount = 21\nroad_surface = [1]\ncrossing = []\n",
        )
        .expect("write");
        let out = dir.join("out.mcap");
        label_ok(
            fixture("crossing.mcap").to_str().unwrap(),
            out.to_str().unwrap(),
            &[
                "--model",
                &model("bad_classes21.onnx"),
                "--prefer-model",
                "--config",
                cfg.to_str().unwrap(),
            ],
        );
        assert_eq!(labels(&out).len(), 80);
    }

    #[cfg(feature = "onnxruntime")]
    #[test]
    fn onnxruntime_refuses_models_that_break_the_contract() {
        let Some(lib) = std::env::var_os("ORT_DYLIB_PATH") else {
            eprintln!(
                "onnxruntime_refuses_models_that_break_the_contract: ORT_DYLIB_PATH is not set: the onnxruntime engine is not tested"
            );
            return;
        };
        refused(
            "model-ort-bad",
            &[
                "--engine",
                "onnxruntime",
                "--ort-lib",
                lib.to_str().unwrap(),
            ],
            &[
                ("bad_rgb_input.onnx", "expected input [N, 1, 224, 224]"),
                ("bad_classes21.onnx", "expected output [N, 28, 224, 224]"),
                ("bad_size256.onnx", "expected input [N, 1, 224, 224]"),
                ("not_onnx.onnx", "expected an ONNX model"),
            ],
        );
    }

    #[cfg(feature = "onnxruntime")]
    #[test]
    fn onnxruntime_and_tract_agree_on_the_tiny_model() {
        let Some(lib) = std::env::var_os("ORT_DYLIB_PATH") else {
            eprintln!(
                "onnxruntime_and_tract_agree_on_the_tiny_model: ORT_DYLIB_PATH is not set: the onnxruntime engine is not tested"
            );
            return;
        };
        let dir = scratch("model-ort");
        let log = unlabelled_log(&dir);
        let maps = |engine: &str| {
            let out = dir.join(format!("{engine}.mcap"));
            label_ok(
                log.to_str().unwrap(),
                out.to_str().unwrap(),
                &[
                    "--model",
                    &model("unet_tiny.onnx"),
                    "--engine",
                    engine,
                    "--ort-lib",
                    lib.to_str().unwrap(),
                    "--write-semantic",
                ],
            );
            messages(&out)
                .into_iter()
                .filter(|m| m.0 == "/harl/semantic")
                .map(|m| m.4)
                .collect::<Vec<_>>()
        };
        let (a, b) = (maps("tract"), maps("onnxruntime"));
        assert_eq!(a.len(), 30);
        let same: usize = a
            .iter()
            .zip(&b)
            .map(|(x, y)| x.iter().zip(y).filter(|(p, q)| p == q).count())
            .sum();
        let total: usize = a.iter().map(Vec::len).sum();
        assert!(
            same as f64 >= 0.999 * total as f64,
            "{same} of {total} bytes agree"
        );
    }
}

mod simulate {
    use std::collections::BTreeMap;

    use harl::proto::harl::v1::{Actors, Episode, PedestrianDistance, episode};

    use super::util::*;

    /// The command recorded in fixtures/README.md for fixtures/sim_low_full.mcap.
    const FIXTURE_ARGS: [&str; 11] = [
        "--episodes",
        "1",
        "--seed",
        "0",
        "--traffic",
        "low",
        "--occlusion",
        "full",
        "--policy",
        "rule",
        "--quiet",
    ];

    fn simulate(out: &std::path::Path, args: &[&str]) -> std::process::Output {
        let mut all = vec!["simulate", "-o", out.to_str().unwrap()];
        all.extend_from_slice(args);
        run_ok(&all)
    }

    fn decoded<M: prost::Message + Default>(
        messages: &[(String, u64, u64, u32, Vec<u8>)],
        topic: &str,
    ) -> Vec<(u64, M)> {
        messages
            .iter()
            .filter(|m| m.0 == topic)
            .map(|m| (m.1, M::decode(m.4.as_slice()).expect(topic)))
            .collect()
    }

    #[test]
    fn rule_driver_crossing_frames_are_flagged_unsafe() {
        let dir = scratch("sim-label");
        let (log, out) = (dir.join("sim.mcap"), dir.join("labelled.mcap"));
        simulate(
            &log,
            &[
                "--episodes",
                "4",
                "--seed",
                "3",
                "--traffic",
                "low",
                "--occlusion",
                "full",
                "--policy",
                "rule",
            ],
        );
        // No configuration: the default topics and schemas are what harl reads.
        run_ok(&["label", log.to_str().unwrap(), "-o", out.to_str().unwrap()]);
        let all = messages(&out);
        let labels: BTreeMap<u64, _> = labels(&out).into_iter().collect();
        let actors = decoded::<Actors>(&all, "/sim/actors");
        assert_eq!(labels.len(), actors.len(), "every frame labelled");
        // Frames where the scripted pedestrian is on the road ahead of the ego and the
        // camera shows it as a blob: all unsafe.
        let mut crossing = 0;
        for (t, frame) in &actors {
            let ego = &frame.actors[0];
            let front = ego.position.as_ref().unwrap().x + ego.size.as_ref().unwrap().x / 2.0;
            let p = frame.actors.iter().find(|a| a.scripted).unwrap();
            let ahead = p.position.as_ref().unwrap().x > front;
            if p.on_road && ahead && p.visible_pixels >= 12 {
                crossing += 1;
                let l = &labels[t];
                assert!(
                    l.r#unsafe && l.risk_pedestrian == 1.0,
                    "episode {} frame {}: {l:?}",
                    frame.episode,
                    frame.frame
                );
            }
        }
        assert!(crossing >= 40, "only {crossing} crossing frames");
        // The measured distance channel overrides the pinhole estimate.
        for (t, d) in decoded::<PedestrianDistance>(&all, "/sim/pedestrian_distance") {
            assert_eq!(labels[&t].pedestrian_distance_m, Some(d.distance_m));
        }
        // Episode markers split the log: START and END per episode, in order, and the
        // rule-based driver yields its way to the goal.
        let markers = decoded::<Episode>(&all, "/sim/episode");
        assert_eq!(markers.len(), 8);
        let mut frames = 0;
        for (k, pair) in markers.chunks(2).enumerate() {
            let (start, end) = (&pair[0].1, &pair[1].1);
            assert_eq!((start.index, end.index), (k as u32, k as u32));
            assert_eq!(start.event(), episode::Event::Start);
            assert_eq!(end.event(), episode::Event::End);
            assert_eq!(end.outcome(), episode::Outcome::Success);
            assert!(pair[0].0 < pair[1].0);
            frames += end.frames as usize;
        }
        assert_eq!(frames, actors.len());
        let times: Vec<u64> = markers.iter().map(|m| m.0).collect();
        assert!(times.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn same_arguments_give_the_same_bytes() {
        let dir = scratch("sim-determinism");
        let args = [
            "--episodes",
            "2",
            "--seed",
            "11",
            "--traffic",
            "medium",
            "--occlusion",
            "partial",
            "--policy",
            "mixed",
        ];
        let (a, b, c) = (dir.join("a.mcap"), dir.join("b.mcap"), dir.join("c.mcap"));
        simulate(&a, &args);
        simulate(&b, &args);
        let (a, b) = (std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
        assert!(a == b, "two runs differ");
        let mut other = args;
        other[3] = "12";
        simulate(&c, &other);
        assert!(
            std::fs::read(c).unwrap() != a,
            "another seed gave the same log"
        );
    }

    #[test]
    fn the_fixture_is_what_its_recorded_command_makes() {
        let dir = scratch("sim-fixture");
        let out = dir.join("sim_low_full.mcap");
        simulate(&out, &FIXTURE_ARGS);
        let fresh = std::fs::read(&out).unwrap();
        let shipped = std::fs::read(fixture("sim_low_full.mcap")).unwrap();
        assert!(
            fresh == shipped,
            "fixtures/sim_low_full.mcap is stale: rerun the command in fixtures/README.md"
        );
        assert!(shipped.len() < 2_000_000, "{} bytes", shipped.len());
    }

    #[test]
    fn bad_flags_exit_2_and_leave_nothing() {
        let dir = scratch("sim-bad");
        let out = dir.join("o.mcap");
        let o = out.to_str().unwrap();
        for args in [
            vec!["simulate", "-o", o, "--traffic", "heavy"],
            vec!["simulate", "-o", o, "--episodes", "0"],
            vec!["simulate", "-o", o, "--policy", "reckless"],
            vec!["simulate", "--episodes", "2"],
        ] {
            let run = harl(&args);
            assert_eq!(run.status.code(), Some(2), "{args:?}: {}", stderr(&run));
        }
        assert!(stderr(&harl(&["simulate", "-o", o, "--episodes", "0"])).contains("--episodes"));
        assert!(listing(&dir).is_empty(), "{:?}", listing(&dir));
    }
}
