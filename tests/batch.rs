//! `harl batch`: shards as separate processes over one manifest, idempotent reruns, a
//! bad item, a shard stopped by SIGTERM, and `harl batch report`.

use std::path::Path;
use std::process::{Command, Stdio};

use crate::util::{fixture, harl, listing, metadata_record, run_ok, scratch, stderr};

fn sim(out: &Path, seed: u64) {
    run_ok(&[
        "simulate",
        "-o",
        out.to_str().unwrap(),
        "--episodes",
        "1",
        "--seed",
        &seed.to_string(),
        "--traffic",
        "low",
        "--occlusion",
        "full",
    ]);
}

fn report(prefix: &Path, i: u64, n: u64) -> serde_json::Value {
    let p = prefix
        .join("_reports")
        .join(format!("shard-{i}-of-{n}.json"));
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn shards_label_every_item_once_and_reruns_redo_nothing() {
    let dir = scratch("batch");
    let input = dir.join("in");
    std::fs::create_dir_all(input.join("sub")).unwrap();
    for seed in 1..=4 {
        sim(&input.join(format!("s{seed}.mcap")), seed);
    }
    sim(&input.join("sub").join("s5.mcap"), 5);
    std::fs::copy(fixture("bad/not_mcap.mcap"), input.join("bad.mcap")).unwrap();
    let manifest = dir.join("manifest.txt");
    let i = input.display();
    std::fs::write(
        &manifest,
        format!("# the inputs\n{i}/s1.mcap\nfile://{i}/s2.mcap\n\n{i}/sub/\n{i}/s3.mcap\n{i}/s4.mcap\n{i}/bad.mcap\n{i}/s1.mcap\n"),
    )
    .unwrap();
    let out = dir.join("out");
    let (m, o) = (manifest.to_str().unwrap(), out.to_str().unwrap());
    // Sorted: bad, s1, s2, s3, s4, sub/s5; shard 0 of 2 takes bad, s2, s4.
    let first = harl(&[
        "batch",
        "--manifest",
        m,
        "--out",
        o,
        "--shard-index",
        "0",
        "--shard-count",
        "2",
    ]);
    assert_eq!(first.status.code(), Some(3), "{}", stderr(&first));
    assert!(
        stderr(&first).contains("1 of 3 inputs failed"),
        "{}",
        stderr(&first)
    );
    // Shard 1 from a Kubernetes Indexed Job's environment.
    let second = Command::new(env!("CARGO_BIN_EXE_harl"))
        .args(["batch", "--manifest", m, "--out", o])
        .env("JOB_COMPLETION_INDEX", "1")
        .env("HARL_SHARD_COUNT", "2")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(
        second.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&second.stderr)
    );
    let (r0, r1) = (report(&out, 0, 2), report(&out, 1, 2));
    let names = |v: &serde_json::Value| -> Vec<String> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|s| {
                Path::new(s.as_str().unwrap())
                    .file_name()
                    .unwrap()
                    .to_string_lossy()
                    .into_owned()
            })
            .collect()
    };
    assert_eq!(names(&r0["done"]), ["s2.mcap", "s4.mcap"]);
    assert_eq!(names(&r1["done"]), ["s1.mcap", "s3.mcap", "s5.mcap"]);
    assert_eq!(r0["failed"][0]["exit"], 3);
    assert!(
        r0["failed"][0]["reason"]
            .as_str()
            .unwrap()
            .contains("not an MCAP log")
    );
    assert_eq!(
        listing(&out),
        [
            "_reports",
            "s1.labelled.mcap",
            "s2.labelled.mcap",
            "s3.labelled.mcap",
            "s4.labelled.mcap",
            "s5.labelled.mcap"
        ]
    );
    for k in 1..=5 {
        let meta = metadata_record(&out.join(format!("s{k}.labelled.mcap")), "harl");
        assert_eq!(meta["input"], format!("s{k}.mcap"));
    }
    let frames = r0["frames"].as_u64().unwrap() + r1["frames"].as_u64().unwrap();

    // A rerun of both shards redoes nothing: every item skipped, no output touched.
    let before: Vec<_> = (1..=5)
        .map(|k| {
            std::fs::metadata(out.join(format!("s{k}.labelled.mcap")))
                .unwrap()
                .modified()
                .unwrap()
        })
        .collect();
    for shard in ["0", "1"] {
        let again = harl(&[
            "batch",
            "--manifest",
            m,
            "--out",
            o,
            "--shard-index",
            shard,
            "--shard-count",
            "2",
        ]);
        assert!(
            String::from_utf8_lossy(&again.stdout)
                .matches("\"status\":\"skipped\"")
                .count()
                >= 2
        );
        assert!(!String::from_utf8_lossy(&again.stdout).contains("\"status\":\"done\""));
    }
    let after: Vec<_> = (1..=5)
        .map(|k| {
            std::fs::metadata(out.join(format!("s{k}.labelled.mcap")))
                .unwrap()
                .modified()
                .unwrap()
        })
        .collect();
    assert_eq!(before, after);

    // The merged report: the last run of each shard.
    let json = dir.join("merged.json");
    let merged = run_ok(&["batch", "report", o, "--json", json.to_str().unwrap()]);
    let text = String::from_utf8(merged.stdout).unwrap();
    assert!(text.contains("2 shard reports of 2"), "{text}");
    assert!(text.contains("done 0, skipped 5, failed 1"), "{text}");
    let m2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    assert_eq!(m2["skipped"].as_array().unwrap().len(), 5);
    assert!(frames > 0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_stopped_shard_leaves_nothing_and_its_rerun_finishes() {
    let dir = scratch("batch-stop");
    let big = dir.join("big.mcap");
    run_ok(&["synth", "-o", big.to_str().unwrap(), "--frames", "40000"]);
    let small = dir.join("a.mcap");
    sim(&small, 1);
    let manifest = dir.join("m.txt");
    std::fs::write(
        &manifest,
        format!("{}\n{}\n", small.display(), big.display()),
    )
    .unwrap();
    let out = dir.join("out");
    let child = Command::new(env!("CARGO_BIN_EXE_harl"))
        .args([
            "batch",
            "--manifest",
            manifest.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--threads",
            "1",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the small item to be done (committed: its output is in place; the commit
    // runs beside the next item's labelling) and the big one to be under way.
    let temp = out.join(format!(".big.labelled.mcap.harl-{}.tmp", child.id()));
    let done = out.join("a.labelled.mcap");
    let t0 = std::time::Instant::now();
    while !(temp.exists() && done.exists()) && t0.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert!(temp.exists(), "the big item never started");
    assert!(done.exists(), "the small item was never committed");
    Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    let stopped = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&stopped.stderr);
    assert_eq!(stopped.status.code(), Some(75), "{err}");
    assert!(err.contains("stopped by a signal"), "{err}");
    assert_eq!(
        listing(&out),
        ["_reports", "a.labelled.mcap"],
        "no partial output, no temporary file, no report"
    );
    assert!(listing(&out.join("_reports")).is_empty());
    // The rerun skips the done item and labels the other.
    let rerun = run_ok(&[
        "batch",
        "--manifest",
        manifest.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let lines = String::from_utf8(rerun.stdout).unwrap();
    assert!(
        lines.contains("\"input\":") && lines.matches("\"status\":\"skipped\"").count() == 1,
        "{lines}"
    );
    assert_eq!(lines.matches("\"status\":\"done\"").count(), 1, "{lines}");
    assert_eq!(report(&out, 0, 1)["frames"], 40000);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn manifest_errors_exit_2_before_any_work() {
    let dir = scratch("batch-usage");
    let a = dir.join("x").join("log.mcap");
    let b = dir.join("y").join("log.mcap");
    std::fs::create_dir_all(a.parent().unwrap()).unwrap();
    std::fs::create_dir_all(b.parent().unwrap()).unwrap();
    sim(&a, 1);
    std::fs::copy(&a, &b).unwrap();
    let out = dir.join("out");
    for (text, says) in [
        (
            format!("{}\n{}\n", a.display(), b.display()),
            "would both be written to log.labelled.mcap",
        ),
        (
            "ftp://host/log.mcap\n".to_string(),
            "expected a path, file://, s3://, gs:// or az://",
        ),
    ] {
        let m = dir.join("m.txt");
        std::fs::write(&m, text).unwrap();
        let run = harl(&[
            "batch",
            "--manifest",
            m.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = stderr(&run);
        assert_eq!(run.status.code(), Some(2), "{err}");
        assert!(err.contains(says) && err.lines().count() == 1, "{err}");
        assert!(!out.exists(), "nothing written");
    }
    let run = harl(&[
        "batch",
        "--manifest",
        "m",
        "--out",
        "o",
        "--shard-index",
        "2",
        "--shard-count",
        "2",
    ]);
    assert_eq!(run.status.code(), Some(2), "{}", stderr(&run));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_listed_folder_takes_linked_logs_and_skips_dangling_links() {
    let dir = scratch("batch-links");
    let store = dir.join("store");
    let listed = dir.join("listed");
    std::fs::create_dir_all(&store).unwrap();
    std::fs::create_dir_all(&listed).unwrap();
    sim(&store.join("real.mcap"), 3);
    std::os::unix::fs::symlink(store.join("real.mcap"), listed.join("linked.mcap")).unwrap();
    std::os::unix::fs::symlink(store.join("gone.mcap"), listed.join("dangling.mcap")).unwrap();
    let m = dir.join("m.txt");
    std::fs::write(&m, format!("{}/\n", listed.display())).unwrap();
    let out = dir.join("out");
    let run = run_ok(&[
        "batch",
        "--manifest",
        m.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let lines = String::from_utf8(run.stdout).unwrap();
    assert_eq!(lines.lines().count(), 1, "{lines}");
    assert!(
        lines.contains("linked.mcap") && lines.contains("\"status\":\"done\""),
        "{lines}"
    );
    assert_eq!(listing(&out), ["_reports", "linked.labelled.mcap"]);
    let _ = std::fs::remove_dir_all(&dir);
}
