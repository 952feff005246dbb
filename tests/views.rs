//! The views of harl's labels: `harl compare` on crossing.mcap's labels and the two
//! annotators under `fixtures/human/` (every figure against a hand computation), and
//! `harl report` (its browser test is tests/python/check_report.py).

use serde_json::Value;

use crate::util::{fixture, harl, label_ok, run_ok, scratch, stderr};

fn human(name: &str) -> String {
    fixture(&format!("human/{name}"))
        .to_str()
        .unwrap()
        .to_string()
}

fn close(v: &Value, want: f64, what: &str) {
    let got = v.as_f64().unwrap_or_else(|| panic!("{what}: {v}"));
    assert!((got - want).abs() < 1e-9, "{what}: {got} against {want}");
}

/// Runs compare with `extra` and returns the JSON it wrote.
fn compare_json(labelled: &str, dir: &std::path::Path, name: &str, extra: &[&str]) -> Value {
    let json = dir.join(name);
    let (a, b) = (
        human("crossing.annotator-a.csv"),
        human("crossing.annotator-b.json"),
    );
    let mut args = vec!["compare", labelled, "--human", &a, "--human", &b];
    args.extend_from_slice(&["--json", json.to_str().unwrap()]);
    args.extend_from_slice(extra);
    run_ok(&args);
    serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap()
}

#[test]
fn figures_match_a_hand_computation() {
    let dir = scratch("compare-figures");
    let labelled = dir.join("crossing.mcap");
    let labelled = labelled.to_str().unwrap();
    label_ok(
        fixture("crossing.mcap").to_str().unwrap(),
        labelled,
        &["--quiet"],
    );
    let v = compare_json(labelled, &dir, "c.json", &[]);
    assert_eq!(v["labelled_frames"], 80);
    // harl (fixtures/README.md): unsafe 16-23, 54, 56-63, 72-79 = 25 frames.
    assert_eq!(v["unsafe_frames"], 25);

    // A, all 80 frames, unsafe 14-23, 50-53, 56-63, 72-79 (30):
    // tp = 8 + 8 + 8 = 24 (16-23, 56-63, 72-79); fp = 1 (54); fn = 6 (14, 15, 50-53);
    // tn = 80 - 31 = 49. precision 24/25, recall 24/30, F1 48/55, accuracy 73/80;
    // p_e = (25/80)(30/80) + (55/80)(50/80) = 0.546875,
    // kappa = (0.9125 - 0.546875) / 0.453125 = 117/145.
    let a = &v["annotators"][0];
    assert_eq!(a["key"], "log_time_ns");
    assert_eq!(
        (a["rows"].clone(), a["unmatched"].clone()),
        (80.into(), 0.into())
    );
    assert_eq!(
        [&a["tp"], &a["fp"], &a["fn"], &a["tn"], &a["frames"]],
        [24, 1, 6, 49, 80].map(Value::from).each_ref()
    );
    close(&a["precision"], 24.0 / 25.0, "A precision");
    close(&a["recall"], 24.0 / 30.0, "A recall");
    close(&a["f1"], 48.0 / 55.0, "A f1");
    close(&a["accuracy"], 73.0 / 80.0, "A accuracy");
    close(&a["cohen_kappa"], 117.0 / 145.0, "A kappa");

    // B, frames 10-79 (70; its row for frame 200 names no frame), unsafe 16-24, 54,
    // 56-63, 73-79 (25): tp = 8 + 1 + 8 + 7 = 24; fp = 1 (72); fn = 1 (24); tn = 44.
    // p_o = 68/70, p_e = (25/70)^2 + (45/70)^2 = 2650/4900,
    // kappa = (4760 - 2650) / (4900 - 2650) = 2110/2250.
    let b = &v["annotators"][1];
    assert_eq!(b["key"], "frame");
    assert_eq!(
        (b["rows"].clone(), b["unmatched"].clone()),
        (71.into(), 1.into())
    );
    assert_eq!(
        [&b["tp"], &b["fp"], &b["fn"], &b["tn"], &b["frames"]],
        [24, 1, 1, 44, 70].map(Value::from).each_ref()
    );
    close(&b["precision"], 24.0 / 25.0, "B precision");
    close(&b["recall"], 24.0 / 25.0, "B recall");
    close(&b["f1"], 48.0 / 50.0, "B f1");
    close(&b["cohen_kappa"], 2110.0 / 2250.0, "B kappa");

    // Fleiss over frames 10-79, judged by both. Unsafe votes: 2 on 23 frames (16-23,
    // 56-63, 73-79), 1 on 9 (A: 14, 15, 50-53, 72; B: 24, 54), 0 on 38.
    // sum of squares 23*4 + 9*2 + 38*4 = 262; P = (262 - 140) / 140 = 61/70;
    // p_unsafe = 55/140 = 11/28, P_e = (121 + 289) / 784 = 205/392;
    // kappa = (61/70 - 205/392) / (1 - 205/392) = 683/935.
    assert_eq!(v["fleiss_frames"], 70);
    close(&v["fleiss_kappa"], 683.0 / 935.0, "Fleiss");
    // With harl as a third rater: 3 votes on 23 frames, 2 on 2 (54, 72), 1 on 7 (14, 15,
    // 24, 50-53), 0 on 38. Sum of squares 23*9 + 2*5 + 7*5 + 38*9 = 594;
    // P = (594 - 210) / 420 = 32/35; p_unsafe = 80/210, P_e = (64 + 169) / 441;
    // kappa = (32/35 - 233/441) / (208/441) = 851/1040.
    close(
        &v["fleiss_kappa_with_harl"],
        851.0 / 1040.0,
        "Fleiss with harl",
    );

    // Disagreements: the nine frames above, in log order, with harl's factors.
    let d = v["disagreements"].as_array().unwrap();
    let frames: Vec<u64> = d.iter().map(|d| d["frame"].as_u64().unwrap()).collect();
    assert_eq!(frames, [14, 15, 24, 50, 51, 52, 53, 54, 72]);
    let hidden = &d[7];
    assert_eq!(hidden["log_time_ns"], 6_400_000_000_u64);
    assert_eq!(hidden["harl"], true);
    assert_eq!(hidden["human"], serde_json::json!([false, true]));
    close(&hidden["risk_history"], 0.5, "F_h of 54");
    assert_eq!(hidden["pedestrian_distance_m"], Value::Null);
    assert_eq!(d[0]["human"], serde_json::json!([true, false]));

    // Every interval holds its point figure and lies in [-1, 1].
    for who in v["annotators"].as_array().unwrap() {
        for f in ["precision", "recall", "f1", "accuracy", "cohen_kappa"] {
            let i = &who["intervals"][f];
            let (lo, hi) = (i[0].as_f64().unwrap(), i[1].as_f64().unwrap());
            let x = who[f].as_f64().unwrap();
            assert!(
                (-1.0..=x).contains(&lo) && (x..=1.0).contains(&hi),
                "{f}: {x} in {i}"
            );
            assert!(hi - lo > 0.0, "{f}: the bootstrap varies: {i}");
        }
    }

    // The same seed, the same figures; the sidecar log gives the same comparison;
    // --bootstrap 0 has no intervals.
    assert_eq!(
        compare_json(labelled, &dir, "again.json", &[])["annotators"],
        v["annotators"]
    );
    let sidecar = dir.join("sidecar.mcap");
    let sidecar = sidecar.to_str().unwrap();
    label_ok(
        fixture("crossing.mcap").to_str().unwrap(),
        sidecar,
        &["--quiet", "--sidecar"],
    );
    let s = compare_json(sidecar, &dir, "sidecar.json", &[]);
    assert_eq!(s["annotators"], v["annotators"]);
    assert_eq!(s["disagreements"], v["disagreements"]);
    let n = compare_json(labelled, &dir, "none.json", &["--bootstrap", "0"]);
    assert_eq!(n["annotators"][0]["intervals"]["cohen_kappa"], Value::Null);
    assert_eq!(n["annotators"][0]["cohen_kappa"], a["cohen_kappa"]);

    // The table says the same.
    let out = run_ok(&[
        "compare",
        labelled,
        "--human",
        &human("crossing.annotator-a.csv"),
    ]);
    let table = String::from_utf8(out.stdout).unwrap();
    assert!(table.contains("80 labelled frames, 25 unsafe"), "{table}");
    assert!(table.contains("0.807 ["), "{table}");
    assert!(table.contains("7 frames with a disagreement"), "{table}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_inputs_get_one_line_and_exit_3() {
    let dir = scratch("compare-bad");
    let labelled = dir.join("crossing.mcap");
    let labelled = labelled.to_str().unwrap();
    label_ok(
        fixture("crossing.mcap").to_str().unwrap(),
        labelled,
        &["--quiet"],
    );
    let json = dir.join("out.json");
    let json = json.to_str().unwrap();
    let far = dir.join("far.csv");
    std::fs::write(&far, "log_time_ns,unsafe\n5,1\n6,0\n").unwrap();
    let bad_row = dir.join("bad.csv");
    std::fs::write(&bad_row, "frame,unsafe\n0,1\n1,yes\n").unwrap();
    let unlabelled = fixture("crossing.mcap");
    let a = human("crossing.annotator-a.csv");
    for (log, human, says) in [
        (
            labelled,
            far.to_str().unwrap(),
            "found none of its 80 labelled frames",
        ),
        (
            labelled,
            bad_row.to_str().unwrap(),
            "line 3: expected `unsafe` 0 or 1, found `yes`",
        ),
        (labelled, "/nonexistent/h.csv", "cannot open"),
        (
            unlabelled.to_str().unwrap(),
            &a,
            "missing channel /harl/reward",
        ),
    ] {
        let out = harl(&["compare", log, "--human", human, "--json", json]);
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(3), "{human}: {err}");
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.contains(says), "{err}");
        assert!(
            !std::path::Path::new(json).exists(),
            "no JSON after a failure"
        );
    }
    let out = harl(&["compare", labelled]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn report_of_a_labelled_log_and_its_bad_inputs() {
    let dir = scratch("report");
    let labelled = dir.join("crossing.mcap");
    let labelled = labelled.to_str().unwrap();
    label_ok(
        fixture("crossing.mcap").to_str().unwrap(),
        labelled,
        &["--quiet", "--annotate"],
    );
    let page = dir.join("report.html");
    let page = page.to_str().unwrap();
    run_ok(&["report", labelled, "-o", page]);
    let html = std::fs::read_to_string(page).unwrap();
    // The fixture's 80 frames, 25 unsafe, one pseudo-episode; its 7 flips (15-16, 23-24,
    // 53-54, 54-55, 55-56, 63-64, 71-72) all shown, with overlays.
    assert!(
        html.contains("<td>80</td><td>80</td><td>0</td><td>31.2%</td>"),
        "counts"
    );
    assert_eq!(html.matches("class=\"flip\"").count(), 7);
    assert!(html.contains("class=\"overlay\""));
    assert!(html.contains("data-plot=\"log0-ep0-risk\""));
    // With both annotators: the comparison of figures_match_a_hand_computation, and
    // its nine disagreeing frames as thumbnails.
    let (a, b) = (
        human("crossing.annotator-a.csv"),
        human("crossing.annotator-b.json"),
    );
    run_ok(&["report", labelled, "-o", page, "--human", &a, "--human", &b]);
    let html = std::fs::read_to_string(page).unwrap();
    assert!(html.contains("<td>80</td><td>24</td><td>1</td><td>6</td><td>49</td><td>0.960 ["));
    assert!(html.contains("<td>70</td><td>24</td><td>1</td><td>1</td><td>44</td>"));
    assert_eq!(html.matches("class=\"flip disagreement\"").count(), 9);
    assert!(html.contains("frame 54 (log_time 6400000000): harl 1, annotators 0 1"));
    let unlabelled = fixture("crossing.mcap");
    for (log, says) in [
        (unlabelled.to_str().unwrap(), "missing channel /harl/reward"),
        ("/nonexistent.mcap", "cannot open"),
    ] {
        let out = dir.join("bad.html");
        let run = harl(&["report", labelled, log, "-o", out.to_str().unwrap()]);
        let err = stderr(&run);
        assert_eq!(run.status.code(), Some(3), "{err}");
        assert!(err.contains(says) && err.lines().count() == 1, "{err}");
        assert!(!out.exists(), "no page after a failure");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
