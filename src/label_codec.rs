//! The label channel's two encodings: `harl.v1.RewardLabel` as protobuf (the default)
//! and `harl_msgs/msg/RewardLabel` as a ROS 2 message in CDR, with its `ros2msg`
//! definition embedded as the schema (proto/harl_msgs/msg/RewardLabel.msg, then the
//! builtin_interfaces/Time it uses). Both carry the same fields; an absent optional
//! (distance, action) is an empty `float64[<=1]` in CDR.

use std::sync::LazyLock;

use prost::Message as _;
use serde::{Deserialize, Serialize};

use crate::decode::cdr::{CdrWriter, MsgSchema, Path, Value};
use crate::proto::harl::v1::RewardLabel;

/// How `/harl/reward` is written.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LabelEncoding {
    /// `harl.v1.RewardLabel`, message encoding `protobuf`.
    #[default]
    Protobuf,
    /// `harl_msgs/msg/RewardLabel`, message encoding `cdr`, schema encoding `ros2msg`.
    Cdr,
}

/// The ROS 2 message's type name.
pub const ROS2_NAME: &str = "harl_msgs/msg/RewardLabel";

/// The ROS 2 schema text, as rosbag2 embeds one: the message, then each type it uses.
pub const ROS2_SCHEMA: &str = concat!(
    include_str!("../proto/harl_msgs/msg/RewardLabel.msg"),
    "================================================================================\n",
    "MSG: builtin_interfaces/Time\n",
    "int32 sec\n",
    "uint32 nanosec\n",
);

/// The field order of the ROS 2 message.
const FIELDS: [&str; 17] = [
    "timestamp.sec",
    "timestamp.nanosec",
    "reward",
    "safety",
    "efficiency",
    "smoothness",
    "unsafe",
    "risk_probability",
    "risk_total",
    "risk_pedestrian",
    "risk_crossing",
    "risk_history",
    "speed_mps",
    "acceleration_mps2",
    "dt_s",
    "pedestrian_distance_m",
    "action",
];

static SCHEMA: LazyLock<Result<(MsgSchema, Vec<Path>), String>> = LazyLock::new(|| {
    let s = MsgSchema::parse(ROS2_NAME, ROS2_SCHEMA)?;
    let paths = FIELDS.iter().map(|f| s.path(f)).collect::<Result<_, _>>()?;
    Ok((s, paths))
});

impl LabelEncoding {
    /// The channel's message encoding.
    pub fn message_encoding(self) -> &'static str {
        match self {
            Self::Protobuf => "protobuf",
            Self::Cdr => "cdr",
        }
    }

    /// The schema's name, encoding and data.
    pub fn schema(self) -> (&'static str, &'static str, &'static [u8]) {
        match self {
            Self::Protobuf => (
                "harl.v1.RewardLabel",
                "protobuf",
                crate::proto::REWARD_LABEL_FDS,
            ),
            Self::Cdr => (ROS2_NAME, "ros2msg", ROS2_SCHEMA.as_bytes()),
        }
    }

    /// One label's bytes.
    pub fn encode(self, label: &RewardLabel) -> Vec<u8> {
        match self {
            Self::Protobuf => label.encode_to_vec(),
            Self::Cdr => {
                let ts = label.timestamp.unwrap_or_default();
                let mut w = CdrWriter::default();
                w.i32(ts.seconds.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32)
                    .u32(ts.nanos.max(0) as u32)
                    .f64(label.reward)
                    .f64(label.safety)
                    .f64(label.efficiency)
                    .f64(label.smoothness)
                    .bool(label.r#unsafe)
                    .f64(label.risk_probability)
                    .f64(label.risk_total)
                    .f64(label.risk_pedestrian)
                    .f64(label.risk_crossing)
                    .f64(label.risk_history)
                    .f64(label.speed_mps)
                    .f64(label.acceleration_mps2)
                    .f64(label.dt_s)
                    .f64_seq(label.pedestrian_distance_m.as_slice())
                    .f64_seq(label.action.as_slice());
                w.finish()
            }
        }
    }
}

/// Reads a label of either encoding (by the channel's message encoding).
pub fn decode(message_encoding: &str, data: &[u8]) -> Result<RewardLabel, String> {
    match message_encoding {
        "protobuf" => RewardLabel::decode(data).map_err(|e| e.to_string()),
        "cdr" => {
            let (schema, paths) = SCHEMA.as_ref().map_err(Clone::clone)?;
            let all: Vec<&Path> = paths.iter().collect();
            let v = schema.read(data, &all)?;
            let num = |v: &Value<'_>| match v {
                Value::Number(x) => *x,
                _ => 0.0,
            };
            let opt = |v: &Value<'_>| match v {
                Value::Numbers(x) => x.first().copied(),
                _ => None,
            };
            Ok(RewardLabel {
                timestamp: Some(prost_types::Timestamp {
                    seconds: num(&v[0]) as i64,
                    nanos: num(&v[1]) as i32,
                }),
                reward: num(&v[2]),
                safety: num(&v[3]),
                efficiency: num(&v[4]),
                smoothness: num(&v[5]),
                r#unsafe: num(&v[6]) != 0.0,
                risk_probability: num(&v[7]),
                risk_total: num(&v[8]),
                risk_pedestrian: num(&v[9]),
                risk_crossing: num(&v[10]),
                risk_history: num(&v[11]),
                speed_mps: num(&v[12]),
                acceleration_mps2: num(&v[13]),
                dt_s: num(&v[14]),
                pedestrian_distance_m: opt(&v[15]),
                action: opt(&v[16]),
            })
        }
        other => Err(format!(
            "message encoding `protobuf` or `cdr`, found `{other}`"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_encodings_carry_every_field() {
        let full = RewardLabel {
            timestamp: Some(crate::proto::timestamp(12_345_678_901)),
            reward: -1.5,
            safety: -2.0,
            efficiency: 0.25,
            smoothness: 0.25,
            r#unsafe: true,
            risk_probability: 0.9,
            risk_total: 1.5,
            risk_pedestrian: 1.0,
            risk_crossing: 0.5,
            risk_history: 0.0,
            speed_mps: 7.5,
            acceleration_mps2: -3.0,
            dt_s: 0.1,
            pedestrian_distance_m: Some(4.25),
            action: Some(-0.75),
        };
        let empty = RewardLabel {
            pedestrian_distance_m: None,
            action: None,
            r#unsafe: false,
            ..full
        };
        for label in [full, empty] {
            for enc in [LabelEncoding::Protobuf, LabelEncoding::Cdr] {
                let bytes = enc.encode(&label);
                let back = decode(enc.message_encoding(), &bytes).expect("decodes");
                assert_eq!(back, label, "{enc:?}");
            }
        }
        assert!(decode("cdr", &[0, 1, 0, 0, 1]).is_err());
        assert!(decode("json", b"{}").is_err());
    }
}
