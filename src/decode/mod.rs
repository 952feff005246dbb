//! Outside bytes to typed values. Each input channel gets a [`ChannelDecoder`] built from
//! its topic's role and the schema the log embeds: `protobuf` messages are decoded
//! dynamically from their FileDescriptorSet, `json` messages as JSON, ROS 2 `cdr`
//! messages by their `ros2msg` definition text; scalar inputs are read by dotted field
//! path, so any schema with such a field works.

pub mod cdr;
pub mod image;
pub mod ros2;
pub mod scalar;
pub mod wire;

use std::sync::Arc;

use crate::config::Config;
use crate::map::ClassMap;

pub use image::{CameraFrame, FrameImage};

/// What a channel is to harl, by its topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    /// Camera frames: one label per frame.
    Camera,
    /// Ground-truth semantic maps.
    Semantic,
    /// Camera intrinsics.
    Calibration,
    /// Ego speed.
    Speed,
    /// Longitudinal acceleration.
    Acceleration,
    /// Action taken.
    Action,
    /// Collision events.
    Collision,
    /// Measured pedestrian distance.
    Distance,
}

impl Role {
    /// The role of `topic` under `config`, if harl reads it.
    pub fn of_topic(topic: &str, config: &Config) -> Option<Self> {
        let t = &config.topics;
        [
            (&t.camera, Self::Camera),
            (&t.semantic, Self::Semantic),
            (&t.calibration, Self::Calibration),
            (&t.speed, Self::Speed),
            (&t.acceleration, Self::Acceleration),
            (&t.action, Self::Action),
            (&t.collision, Self::Collision),
            (&t.distance, Self::Distance),
        ]
        .into_iter()
        .find(|(name, _)| name.as_str() == topic)
        .map(|(_, role)| role)
    }

    /// The field path of a scalar role.
    fn field<'c>(&self, config: &'c Config) -> Option<&'c str> {
        let f = &config.fields;
        match self {
            Self::Speed => Some(&f.speed),
            Self::Acceleration => Some(&f.acceleration),
            Self::Action => Some(&f.action),
            Self::Collision => Some(&f.collision),
            Self::Distance => Some(&f.distance),
            _ => None,
        }
    }
}

/// A message that cannot be decoded, or a channel whose schema does not fit its role.
#[derive(Debug, thiserror::Error)]
#[error("{topic}{at}: expected {expected}, found {found}")]
pub struct DecodeError {
    /// The channel's topic.
    pub topic: String,
    /// ` message at log_time N ns`, or empty for a channel-level error.
    pub at: String,
    /// What harl expected.
    pub expected: String,
    /// What it found.
    pub found: String,
}

impl DecodeError {
    fn channel(topic: &str, expected: impl Into<String>, found: impl Into<String>) -> Self {
        Self {
            topic: topic.to_string(),
            at: String::new(),
            expected: expected.into(),
            found: found.into(),
        }
    }

    fn message(
        topic: &str,
        log_time: u64,
        expected: impl Into<String>,
        found: impl Into<String>,
    ) -> Self {
        Self {
            topic: topic.to_string(),
            at: format!(" message at log_time {log_time} ns"),
            expected: expected.into(),
            found: found.into(),
        }
    }
}

/// A decoded input message.
#[derive(Debug, Clone)]
pub enum Decoded {
    /// A camera frame.
    Frame(CameraFrame),
    /// A semantic map, already brought to map size.
    Map(ClassMap),
    /// Vertical focal length and image height of a calibration.
    Calibration {
        /// fy = K[4], pixels.
        fy: f64,
        /// Image height the calibration is for.
        height: u32,
    },
    /// A scalar sample (speed, acceleration, action, distance; collision as 0 or 1).
    Scalar(f64),
}

/// The schema of a channel, as the log embeds it.
#[derive(Debug, Clone)]
pub struct Schema {
    /// Schema name.
    pub name: String,
    /// Schema encoding.
    pub encoding: String,
    /// Schema data.
    pub data: Arc<[u8]>,
}

enum Kind {
    Image(image::ImageDecoder),
    Calibration(scalar::ProtoFields),
    Scalar(scalar::ScalarDecoder),
    Ros2Image(ros2::ImageDecoder),
    Ros2Calibration(ros2::CalibrationDecoder),
    Ros2Scalar(ros2::ScalarDecoder),
}

/// Decodes the messages of one channel.
pub struct ChannelDecoder {
    /// The channel's role.
    pub role: Role,
    topic: String,
    kind: Kind,
    map_size: usize,
}

impl ChannelDecoder {
    /// A decoder for a channel of `role`; fails when the schema does not fit the role.
    pub fn new(
        role: Role,
        topic: &str,
        message_encoding: &str,
        schema: Option<&Schema>,
        config: &Config,
    ) -> Result<Self, DecodeError> {
        let path = role.field(config).unwrap_or_default();
        let kind = match role {
            _ if message_encoding == "cdr" => {
                let s = ros2::schema(topic, schema)?;
                match role {
                    Role::Camera | Role::Semantic => {
                        Kind::Ros2Image(ros2::ImageDecoder::new(topic, s)?)
                    }
                    Role::Calibration => {
                        Kind::Ros2Calibration(ros2::CalibrationDecoder::new(topic, s)?)
                    }
                    _ => Kind::Ros2Scalar(ros2::ScalarDecoder::new(topic, s, path)?),
                }
            }
            Role::Camera | Role::Semantic => {
                let pool = scalar::protobuf_message(topic, message_encoding, schema, "an image")?;
                Kind::Image(image::ImageDecoder::new(topic, pool)?)
            }
            Role::Calibration => {
                let desc =
                    scalar::protobuf_message(topic, message_encoding, schema, "a calibration")?;
                Kind::Calibration(scalar::ProtoFields::new(topic, desc, &["K", "height"])?)
            }
            _ => Kind::Scalar(scalar::ScalarDecoder::new(
                topic,
                message_encoding,
                schema,
                path,
            )?),
        };
        Ok(Self {
            role,
            topic: topic.to_string(),
            kind,
            map_size: config.classes.map_size as usize,
        })
    }

    /// Decodes one message logged at `log_time`.
    pub fn decode(&self, log_time: u64, data: &Arc<[u8]>) -> Result<Decoded, DecodeError> {
        match &self.kind {
            Kind::Image(d) => self.image(log_time, d.decode(&self.topic, log_time, data)?),
            Kind::Ros2Image(d) => self.image(log_time, d.decode(&self.topic, log_time, data)?),
            Kind::Calibration(fields) => {
                let msg = fields.decode(&self.topic, log_time, data)?;
                let k = scalar::doubles(&msg, &fields.fields[0]);
                let height = scalar::number(&msg, &fields.fields[1]).unwrap_or(0.0);
                self.calibration(log_time, &k, height)
            }
            Kind::Ros2Calibration(d) => {
                let (k, height) = d.decode(&self.topic, log_time, data)?;
                self.calibration(log_time, &k, height)
            }
            Kind::Scalar(d) => d.decode(&self.topic, log_time, data).map(Decoded::Scalar),
            Kind::Ros2Scalar(d) => d.decode(&self.topic, log_time, data).map(Decoded::Scalar),
        }
    }

    fn image(&self, log_time: u64, image: FrameImage) -> Result<Decoded, DecodeError> {
        if self.role == Role::Semantic {
            image::class_map(&self.topic, log_time, &image, self.map_size).map(Decoded::Map)
        } else {
            Ok(Decoded::Frame(CameraFrame { log_time, image }))
        }
    }

    fn calibration(&self, log_time: u64, k: &[f64], height: f64) -> Result<Decoded, DecodeError> {
        match k.get(4) {
            Some(&fy) if fy > 0.0 && height >= 1.0 => Ok(Decoded::Calibration {
                fy,
                height: height as u32,
            }),
            _ => Err(DecodeError::message(
                &self.topic,
                log_time,
                "a calibration with K[4] > 0 and height > 0",
                format!("K = {k:?}, height = {height}"),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::{self, foxglove};
    use prost::Message as _;

    fn schema(name: &str, data: &'static [u8]) -> Schema {
        Schema {
            name: name.into(),
            encoding: "protobuf".into(),
            data: Arc::from(data),
        }
    }

    /// Deterministic pseudo-random bytes.
    fn noise(seed: &mut u64, len: usize) -> Vec<u8> {
        (0..len)
            .map(|_| {
                *seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (*seed >> 56) as u8
            })
            .collect()
    }

    /// Valid messages, each bit-flipped and truncated everywhere, and random bytes:
    /// every decoder answers Ok or Err, never panics.
    #[test]
    fn decoders_survive_damaged_and_random_messages() {
        let config = Config::default();
        let raw = foxglove::RawImage {
            width: 8,
            height: 4,
            encoding: "mono8".into(),
            step: 8,
            data: vec![12; 32],
            ..Default::default()
        }
        .encode_to_vec();
        let mut png = Vec::new();
        ::image::ImageEncoder::write_image(
            ::image::codecs::png::PngEncoder::new(&mut png),
            &[1u8; 64],
            8,
            8,
            ::image::ExtendedColorType::L8,
        )
        .expect("png");
        let compressed = foxglove::CompressedImage {
            data: png,
            format: "png".into(),
            ..Default::default()
        }
        .encode_to_vec();
        let calibration = foxglove::CameraCalibration {
            height: 224,
            k: vec![112.0, 0.0, 112.0, 0.0, 112.0, 112.0, 0.0, 0.0, 1.0],
            ..Default::default()
        }
        .encode_to_vec();
        let label = proto::harl::v1::RewardLabel {
            speed_mps: 3.0,
            ..Default::default()
        }
        .encode_to_vec();
        let cases: Vec<(Role, &str, Option<Schema>, Vec<u8>)> = vec![
            (
                Role::Semantic,
                "protobuf",
                Some(schema("foxglove.RawImage", proto::RAW_IMAGE_FDS)),
                raw.clone(),
            ),
            (
                Role::Camera,
                "protobuf",
                Some(schema("foxglove.RawImage", proto::RAW_IMAGE_FDS)),
                raw,
            ),
            (
                Role::Semantic,
                "protobuf",
                Some(schema(
                    "foxglove.CompressedImage",
                    proto::COMPRESSED_IMAGE_FDS,
                )),
                compressed,
            ),
            (
                Role::Calibration,
                "protobuf",
                Some(schema(
                    "foxglove.CameraCalibration",
                    proto::CAMERA_CALIBRATION_FDS,
                )),
                calibration,
            ),
            (
                Role::Speed,
                "protobuf",
                Some(schema("harl.v1.RewardLabel", proto::REWARD_LABEL_FDS)),
                label,
            ),
            (
                Role::Acceleration,
                "json",
                None,
                br#"{"linear_acceleration":{"x":1.5}}"#.to_vec(),
            ),
        ];
        let mut seed = 7;
        for (role, encoding, schema, valid) in cases {
            let d = ChannelDecoder::new(role, "/t", encoding, schema.as_ref(), &config)
                .expect("decoder");
            assert!(
                d.decode(0, &Arc::from(valid.as_slice())).is_ok(),
                "{role:?} decodes its valid message"
            );
            for cut in 0..valid.len() {
                let _ = d.decode(0, &Arc::from(&valid[..cut]));
            }
            for i in 0..valid.len() * 8 {
                let mut bad = valid.clone();
                bad[i / 8] ^= 1 << (i % 8);
                let _ = d.decode(0, &Arc::from(bad.as_slice()));
            }
            for len in 0..300 {
                let _ = d.decode(0, &Arc::from(noise(&mut seed, len % 97).as_slice()));
            }
        }
    }

    #[test]
    fn schemas_that_do_not_fit_their_role_are_refused() {
        let config = Config::default();
        let label = schema("harl.v1.RewardLabel", proto::REWARD_LABEL_FDS);
        let e = ChannelDecoder::new(
            Role::Camera,
            "/camera/image",
            "protobuf",
            Some(&label),
            &config,
        )
        .err()
        .expect("refused");
        assert!(
            e.to_string()
                .contains("foxglove.CompressedImage or foxglove.RawImage"),
            "{e}"
        );
        let e = ChannelDecoder::new(Role::Semantic, "/s", "json", None, &config)
            .err()
            .expect("refused");
        assert!(e.to_string().contains("`json`"), "{e}");
        let broken = Schema {
            name: "x.Y".into(),
            encoding: "protobuf".into(),
            data: Arc::from(&b"\xff\x00"[..]),
        };
        assert!(
            ChannelDecoder::new(Role::Speed, "/v", "protobuf", Some(&broken), &config).is_err()
        );
    }
}
