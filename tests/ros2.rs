//! ROS 2 recordings: the fixture scenes rewritten as rosbag2 MCAP by two public writers
//! (`fixtures/ros2/make_ros2.py`: rosbags, mcap-ros2-support) label exactly as their
//! protobuf/JSON originals; the label channel as a ROS 2 message; bad ROS 2 input.

use std::collections::BTreeMap;
use std::path::Path;

use harl::Config;
use harl::config::Preset;
use harl::label_codec::{self, LabelEncoding};
use harl::proto::harl::v1::RewardLabel;

use super::util::*;

/// The labels of a labelled log of either encoding, with their log_time, and the
/// label channel's (message encoding, schema name, schema encoding).
fn any_labels(path: &Path) -> (Vec<(u64, RewardLabel)>, (String, String, String)) {
    let bytes = std::fs::read(path).expect("read log");
    let mut out = Vec::new();
    let mut channel = Default::default();
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        if m.channel.topic != "/harl/reward" {
            continue;
        }
        let schema = m.channel.schema.as_ref().expect("a schema");
        channel = (
            m.channel.message_encoding.clone(),
            schema.name.clone(),
            schema.encoding.clone(),
        );
        let label = label_codec::decode(&m.channel.message_encoding, &m.data).expect("a label");
        out.push((m.log_time, label));
    }
    (out, channel)
}

/// The ROS 2 preset with `edit` applied, written as a config file in `dir`.
fn ros2_config(dir: &Path, edit: impl FnOnce(&mut Config)) -> String {
    let mut c = Config::preset(Preset::Ros2);
    edit(&mut c);
    let path = dir.join("ros2.toml");
    std::fs::write(&path, c.to_toml()).expect("write config");
    path.to_str().unwrap().to_string()
}

fn assert_same_labels(original: &Path, ros2: &Path) {
    let (a, _) = any_labels(original);
    let (b, _) = any_labels(ros2);
    assert!(!a.is_empty());
    assert_eq!(a.len(), b.len(), "frames labelled");
    for ((ta, la), (tb, lb)) in a.iter().zip(&b) {
        assert_eq!(ta, tb, "log_time");
        assert_eq!(la, lb, "the label of the frame at {ta} ns");
    }
}

#[test]
fn crossing_written_by_rosbags_labels_like_the_original() {
    let dir = scratch("ros2-crossing");
    let original = dir.join("original.mcap");
    let ros2 = dir.join("ros2.mcap");
    label_ok(
        fixture("crossing.mcap").to_str().unwrap(),
        original.to_str().unwrap(),
        &[],
    );
    // The camera is compressed: the only edit to the preset is that topic's name.
    let config = ros2_config(&dir, |c| {
        c.topics.camera = "/camera/image_raw/compressed".into()
    });
    label_ok(
        fixture("ros2/crossing_ros2.mcap").to_str().unwrap(),
        ros2.to_str().unwrap(),
        &["--config", &config],
    );
    assert_same_labels(&original, &ros2);
    let (labels, channel) = any_labels(&ros2);
    assert_eq!(
        channel,
        (
            "cdr".into(),
            "harl_msgs/msg/RewardLabel".into(),
            "ros2msg".into()
        ),
        "the preset writes the label as a ROS 2 message"
    );
    assert_eq!(labels.iter().filter(|(_, l)| l.r#unsafe).count(), 25);
    // Every input record is still there, unchanged.
    let input = messages(&fixture("ros2/crossing_ros2.mcap"));
    let copied: Vec<_> = messages(&ros2)
        .into_iter()
        .filter(|m| m.0 != "/harl/reward")
        .collect();
    assert_eq!(input, copied);
    // inspect reads the ROS 2 label channel and names the ROS 2 schemas.
    let json = run_ok(&["inspect", ros2.to_str().unwrap(), "--json"]).stdout;
    let v: serde_json::Value = serde_json::from_slice(&json).expect("json");
    assert_eq!(v["labels"]["frames"], 80);
    let table = String::from_utf8(run_ok(&["inspect", ros2.to_str().unwrap()]).stdout).unwrap();
    for needle in [
        "sensor_msgs/msg/CompressedImage",
        "nav_msgs/msg/Odometry",
        "cdr",
        "31.2% unsafe",
    ] {
        assert!(table.contains(needle), "missing {needle} in\n{table}");
    }
}

#[test]
fn variants_written_by_mcap_ros2_label_like_the_original() {
    let dir = scratch("ros2-variants");
    let original = dir.join("original.mcap");
    let ros2 = dir.join("ros2.mcap");
    label_ok(
        fixture("variants.mcap").to_str().unwrap(),
        original.to_str().unwrap(),
        &[],
    );
    let config = ros2_config(&dir, |c| {
        c.topics.speed = "/vehicle/twist".into();
        c.fields.speed = "twist.linear.x".into();
        c.output.label_encoding = LabelEncoding::Protobuf;
    });
    label_ok(
        fixture("ros2/variants_ros2.mcap").to_str().unwrap(),
        ros2.to_str().unwrap(),
        &["--config", &config],
    );
    assert_same_labels(&original, &ros2);
    let (_, channel) = any_labels(&ros2);
    assert_eq!(
        channel.0, "protobuf",
        "output.label_encoding = protobuf is kept"
    );
    // The flag overrides the file, and the sidecar carries the same labels.
    let sidecar = dir.join("sidecar.mcap");
    label_ok(
        fixture("ros2/variants_ros2.mcap").to_str().unwrap(),
        sidecar.to_str().unwrap(),
        &["--config", &config, "--label-encoding", "cdr", "--sidecar"],
    );
    assert_eq!(any_labels(&sidecar).1.0, "cdr");
    assert_same_labels(&original, &sidecar);
    // The camera's pixels (rgb8 Image) reach the model as the original's do: the
    // model's maps, hence the labels, agree.
    let model = fixture("models/unet_tiny.onnx");
    let with_model = [
        "--model",
        model.to_str().unwrap(),
        "--engine",
        "tract",
        "--prefer-model",
    ];
    let original_model = dir.join("original.model.mcap");
    let ros2_model = dir.join("ros2.model.mcap");
    label_ok(
        fixture("variants.mcap").to_str().unwrap(),
        original_model.to_str().unwrap(),
        &with_model,
    );
    let mut args = vec!["--config", config.as_str()];
    args.extend_from_slice(&with_model);
    label_ok(
        fixture("ros2/variants_ros2.mcap").to_str().unwrap(),
        ros2_model.to_str().unwrap(),
        &args,
    );
    assert_same_labels(&original_model, &ros2_model);
}

#[test]
fn the_ros2_preset_prints_a_complete_configuration() {
    let text = String::from_utf8(run_ok(&["config", "--preset", "ros2"]).stdout).unwrap();
    let c = Config::from_toml(&text, "preset").expect("valid");
    assert_eq!(c, Config::preset(Preset::Ros2));
    assert_eq!(c.fields.speed, "twist.twist.linear.x");
    assert!(text.contains("label_encoding = \"cdr\""), "{text}");
    let paper = String::from_utf8(run_ok(&["config", "--preset", "paper"]).stdout).unwrap();
    assert_eq!(
        paper,
        String::from_utf8(run_ok(&["config"]).stdout).unwrap()
    );
}

/// A copy of `src` with `change` applied to each record: schemas by (name, encoding,
/// data), messages by (topic, data).
fn rewrite(
    src: &Path,
    dst: &Path,
    schema: impl Fn(&str, &str, &[u8]) -> (String, Vec<u8>),
    message: impl Fn(&str, &[u8]) -> Vec<u8>,
) {
    let bytes = std::fs::read(src).expect("read");
    let mut w = mcap::Writer::new(std::io::BufWriter::new(
        std::fs::File::create(dst).expect("create"),
    ))
    .expect("writer");
    let mut channels: BTreeMap<u16, u16> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        let id = match channels.get(&m.channel.id) {
            Some(id) => *id,
            None => {
                let s = m.channel.schema.as_ref().expect("schema");
                let (encoding, data) = schema(&s.name, &s.encoding, &s.data);
                let sid = w.add_schema(&s.name, &encoding, &data).expect("schema");
                let cid = w
                    .add_channel(
                        sid,
                        &m.channel.topic,
                        &m.channel.message_encoding,
                        &BTreeMap::new(),
                    )
                    .expect("channel");
                channels.insert(m.channel.id, cid);
                cid
            }
        };
        let data = message(&m.channel.topic, &m.data);
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &data,
        )
        .expect("write");
    }
    w.finish().expect("finish");
}

/// `harl label` of `input` into `dir`, which must exit 3 with one line and no output.
fn label_fails(input: &Path, dir: &Path, config: &str) -> String {
    let output = dir.join("out.mcap");
    let out = harl(&[
        "label",
        input.to_str().unwrap(),
        "-o",
        output.to_str().unwrap(),
        "--config",
        config,
    ]);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(!output.exists(), "no partial output");
    let err = stderr(&out);
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    err
}

#[test]
fn bad_ros2_input_gets_one_clear_line() {
    let dir = scratch("ros2-bad");
    let src = fixture("ros2/variants_ros2.mcap");
    let config = ros2_config(&dir, |c| {
        c.topics.speed = "/vehicle/twist".into();
        c.fields.speed = "twist.linear.x".into();
    });
    let keep = |_: &str, e: &str, d: &[u8]| (e.to_string(), d.to_vec());
    let same = |_: &str, d: &[u8]| d.to_vec();

    let idl = dir.join("idl.mcap");
    rewrite(
        &src,
        &idl,
        |n, e, d| {
            if n == "sensor_msgs/msg/Image" {
                ("ros2idl".into(), d.to_vec())
            } else {
                keep(n, e, d)
            }
        },
        same,
    );
    let e = label_fails(&idl, &dir, &config);
    assert!(
        e.contains("/camera/image_raw") && e.contains("ros2idl") && e.contains("not supported"),
        "{e}"
    );

    // Written by mcap-ros2-support: maps as 16-bit images.
    let e = label_fails(&fixture("ros2/bad_mono16.mcap"), &dir, &config);
    assert!(
        e.contains("/camera/semantic message at log_time")
            && e.contains("mono8, rgb8 or bgr8")
            && e.contains("mono16"),
        "{e}"
    );

    let cut = dir.join("cut.mcap");
    rewrite(&src, &cut, keep, |topic, d| {
        if topic == "/imu/data" {
            d[..d.len() / 2].to_vec()
        } else {
            d.to_vec()
        }
    });
    let e = label_fails(&cut, &dir, &config);
    assert!(
        e.contains("/imu/data message at log_time") && e.contains("a CDR `sensor_msgs/Imu`"),
        "{e}"
    );

    let wrong_field = ros2_config(&dir, |c| {
        c.topics.speed = "/vehicle/twist".into();
        c.fields.speed = "twist.linear".into();
    });
    let e = label_fails(&src, &dir, &wrong_field);
    assert!(
        e.contains("/vehicle/twist") && e.contains("geometry_msgs/Vector3"),
        "{e}"
    );
}
