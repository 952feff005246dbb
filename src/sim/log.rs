//! Episodes as an MCAP log on INTERFACE.md's default topics, so `harl label` reads it
//! with no configuration: png camera frames, mono8 semantic maps at the same log_time,
//! a calibration per episode, and the simulator's protobuf messages (`harl.v1` in
//! `proto/harl/v1/sim.proto`).
//!
//! The output is a function of the messages alone: no wall-clock time, a fixed library
//! string, compression on the writing thread (zstd's worker threads could cut chunks
//! differently), so the same run gives the same bytes.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use image::ImageEncoder as _;
use mcap::records::MessageHeader;

use super::SimError;
use super::camera::{Camera, SIZE};
use super::episode::{ActorKind, EpisodeInfo, EpisodeStats, Observation, Outcome};
use super::world::Activity;
use crate::proto::harl::v1 as pb;
use crate::proto::{self, foxglove};

/// log_time of the first message of a log: a fixed instant, never the wall clock.
pub const START_NS: u64 = 1_700_000_000_000_000_000;

/// The channels, in registration order.
#[derive(Debug, Clone, Copy)]
enum Topic {
    Image,
    Semantic,
    Calibration,
    Speed,
    Imu,
    Control,
    Collision,
    Distance,
    Actors,
    Episode,
}

const TOPICS: [(Topic, &str, &str); 10] = [
    (Topic::Image, "/camera/image", "foxglove.CompressedImage"),
    (Topic::Semantic, "/camera/semantic", "foxglove.RawImage"),
    (
        Topic::Calibration,
        "/camera/calibration",
        "foxglove.CameraCalibration",
    ),
    (Topic::Speed, "/vehicle/speed", "harl.v1.VehicleSpeed"),
    (Topic::Imu, "/imu", "harl.v1.Imu"),
    (Topic::Control, "/vehicle/control", "harl.v1.VehicleControl"),
    (Topic::Collision, "/sim/collision", "harl.v1.Collision"),
    (
        Topic::Distance,
        "/sim/pedestrian_distance",
        "harl.v1.PedestrianDistance",
    ),
    (Topic::Actors, "/sim/actors", "harl.v1.Actors"),
    (Topic::Episode, "/sim/episode", "harl.v1.Episode"),
];

fn descriptor_set(schema: &str) -> &'static [u8] {
    match schema {
        "foxglove.CompressedImage" => proto::COMPRESSED_IMAGE_FDS,
        "foxglove.RawImage" => proto::RAW_IMAGE_FDS,
        "foxglove.CameraCalibration" => proto::CAMERA_CALIBRATION_FDS,
        _ => proto::SIM_FDS,
    }
}

/// The png of a SIZE x SIZE grey image.
pub fn png(grey: &[u8]) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::with_capacity(16 * 1024);
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Paeth,
    )
    .write_image(grey, SIZE as u32, SIZE as u32, image::ExtendedColorType::L8)?;
    Ok(out)
}

fn vector(v: [f64; 3]) -> Option<pb::Vector3> {
    Some(pb::Vector3 {
        x: v[0],
        y: v[1],
        z: v[2],
    })
}

fn outcome(o: Outcome) -> pb::episode::Outcome {
    match o {
        Outcome::Success => pb::episode::Outcome::Success,
        Outcome::Collision => pb::episode::Outcome::Collision,
        Outcome::Timeout => pb::episode::Outcome::Timeout,
    }
}

fn activity(a: Option<Activity>, kind: ActorKind) -> pb::actor::Activity {
    use pb::actor::Activity as A;
    match (a, kind) {
        (Some(Activity::Waiting), _) => A::Waiting,
        (Some(Activity::Walking), _) => A::Walking,
        (Some(Activity::Running), _) => A::Running,
        (Some(Activity::Crossing), _) => A::Crossing,
        (None, ActorKind::Ego) => A::Driving,
        (None, _) => A::Parked,
    }
}

/// Writes simulated episodes to an MCAP log.
pub struct SimLog<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channels: [u16; TOPICS.len()],
    sequence: [u32; TOPICS.len()],
    file: String,
}

impl<W: Write + Seek> SimLog<W> {
    /// A log written to `out`; `file` names it in errors.
    pub fn new(out: W, file: &str) -> Result<Self, SimError> {
        let fail = |e: mcap::McapError| SimError::write(file, e);
        let mut writer = crate::mcap_io::write_options(&crate::config::Output::default())
            .create(out)
            .map_err(fail)?;
        let mut channels = [0u16; TOPICS.len()];
        let mut schemas: BTreeMap<&str, u16> = BTreeMap::new();
        for (k, (_, topic, schema)) in TOPICS.iter().enumerate() {
            let schema_id = match schemas.get(schema) {
                Some(id) => *id,
                None => {
                    let id = writer
                        .add_schema(schema, "protobuf", descriptor_set(schema))
                        .map_err(fail)?;
                    schemas.insert(schema, id);
                    id
                }
            };
            channels[k] = writer
                .add_channel(schema_id, topic, "protobuf", &BTreeMap::new())
                .map_err(fail)?;
        }
        Ok(Self {
            writer,
            channels,
            sequence: [0; TOPICS.len()],
            file: file.to_string(),
        })
    }

    fn put(
        &mut self,
        topic: Topic,
        log_time: u64,
        message: &impl prost::Message,
    ) -> Result<(), SimError> {
        let k = topic as usize;
        self.sequence[k] = self.sequence[k].wrapping_add(1);
        let header = MessageHeader {
            channel_id: self.channels[k],
            sequence: self.sequence[k],
            log_time,
            publish_time: log_time,
        };
        self.writer
            .write_to_known_channel(&header, &message.encode_to_vec())
            .map_err(|e| SimError::write(&self.file, e))
    }

    fn marker(info: &EpisodeInfo, policy: &str, t: u64, event: pb::episode::Event) -> pb::Episode {
        pb::Episode {
            timestamp: Some(proto::timestamp(t)),
            index: info.index as u32,
            event: event as i32,
            seed: info.seed,
            traffic: info.options.traffic.name().into(),
            occlusion: info.options.occlusion.name().into(),
            policy: policy.into(),
            scripted: info.scripted.name().into(),
            crossing_x_m: info.layout.crossing_x,
            goal_x_m: info.layout.goal_x,
            ..Default::default()
        }
    }

    /// The episode's START marker and the camera's calibration, at its first frame `t`.
    pub fn start_episode(
        &mut self,
        t: u64,
        info: &EpisodeInfo,
        policy: &str,
        camera: &Camera,
    ) -> Result<(), SimError> {
        let marker = Self::marker(info, policy, t, pb::episode::Event::Start);
        self.put(Topic::Episode, t, &marker)?;
        let calibration = proto::pinhole_calibration(t, SIZE as u32, camera.k_row_major());
        self.put(Topic::Calibration, t, &calibration)
    }

    /// An observation of episode `episode` whose start is at `base` ns: the sensor
    /// samples since the previous frame, then the frame's messages at its log_time.
    pub fn observation(
        &mut self,
        base: u64,
        episode: u32,
        obs: &Observation,
    ) -> Result<(), SimError> {
        for s in &obs.speed_samples {
            let t = base + s.t_ns;
            let msg = pb::VehicleSpeed {
                timestamp: Some(proto::timestamp(t)),
                speed_mps: s.speed_mps,
            };
            self.put(Topic::Speed, t, &msg)?;
        }
        for s in &obs.imu_samples {
            let t = base + s.t_ns;
            let msg = pb::Imu {
                timestamp: Some(proto::timestamp(t)),
                linear_acceleration: vector(s.linear_acceleration),
                angular_velocity: vector(s.angular_velocity),
            };
            self.put(Topic::Imu, t, &msg)?;
        }
        let t = base + obs.t_ns;
        let stamp = Some(proto::timestamp(t));
        let data = png(&obs.image).map_err(|e| SimError::Write {
            file: self.file.clone(),
            message: format!("png encoding of frame {} failed: {e}", obs.frame),
        })?;
        let image = foxglove::CompressedImage {
            timestamp: stamp,
            frame_id: "camera".into(),
            data,
            format: "png".into(),
        };
        self.put(Topic::Image, t, &image)?;
        let semantic = proto::mono8_image(t, SIZE as u32, obs.semantic.clone());
        self.put(Topic::Semantic, t, &semantic)?;
        let collision = pb::Collision {
            timestamp: stamp,
            collided: obs.collided.is_some(),
            actor_id: obs.collided.unwrap_or(0),
        };
        self.put(Topic::Collision, t, &collision)?;
        if let Some((actor_id, distance_m)) = obs.pedestrian_distance {
            let msg = pb::PedestrianDistance {
                timestamp: stamp,
                distance_m,
                actor_id,
            };
            self.put(Topic::Distance, t, &msg)?;
        }
        let actors = pb::Actors {
            timestamp: stamp,
            episode,
            frame: obs.frame,
            actors: obs
                .actors
                .iter()
                .map(|a| pb::Actor {
                    id: a.id,
                    kind: match a.kind {
                        ActorKind::Ego => pb::actor::Kind::Ego,
                        ActorKind::Pedestrian => pb::actor::Kind::Pedestrian,
                        ActorKind::Vehicle => pb::actor::Kind::Vehicle,
                    } as i32,
                    position: vector(a.position),
                    velocity: vector(a.velocity),
                    size: vector(a.size),
                    visible: a.visible_pixels > 0,
                    visible_pixels: a.visible_pixels,
                    on_crossing: a.on_crossing,
                    on_road: a.on_road,
                    scripted: a.scripted,
                    depth_m: a.depth_m,
                    activity: activity(a.activity, a.kind) as i32,
                })
                .collect(),
        };
        self.put(Topic::Actors, t, &actors)
    }

    /// The action taken at the frame at `t`.
    pub fn control(&mut self, t: u64, action: f64, policy: &str) -> Result<(), SimError> {
        let msg = pb::VehicleControl {
            timestamp: Some(proto::timestamp(t)),
            action,
            policy: policy.into(),
        };
        self.put(Topic::Control, t, &msg)
    }

    /// The episode's END marker at its last frame `t`.
    #[expect(clippy::too_many_arguments, reason = "one marker's fields")]
    pub fn end_episode(
        &mut self,
        t: u64,
        info: &EpisodeInfo,
        policy: &str,
        frames: u32,
        duration_s: f64,
        result: Outcome,
        stats: EpisodeStats,
    ) -> Result<(), SimError> {
        let marker = pb::Episode {
            outcome: outcome(result) as i32,
            frames,
            duration_s,
            stopping_distance_m: stats.stopping_distance_m,
            min_distance_m: stats.min_distance_m,
            ..Self::marker(info, policy, t, pb::episode::Event::End)
        };
        self.put(Topic::Episode, t, &marker)
    }

    /// Copies every message of `log`, the bytes of a finished log of this module's
    /// topics (another [`SimLog`]'s output), into this one in its order: episodes
    /// simulated side by side, each into a log of its own, written here one after
    /// another. Its metadata is not copied.
    pub fn append(&mut self, log: &[u8]) -> Result<(), SimError> {
        let file = self.file.clone();
        let fail = |e: mcap::McapError| SimError::write(&file, e);
        for message in mcap::MessageStream::new(log).map_err(fail)? {
            let message = message.map_err(fail)?;
            let Some(k) = TOPICS
                .iter()
                .position(|(_, topic, _)| *topic == message.channel.topic)
            else {
                return Err(SimError::write(
                    &file,
                    format!(
                        "expected a simulator topic in the episode to append, found {}",
                        message.channel.topic
                    ),
                ));
            };
            self.sequence[k] = self.sequence[k].wrapping_add(1);
            let header = MessageHeader {
                channel_id: self.channels[k],
                sequence: self.sequence[k],
                log_time: message.log_time,
                publish_time: message.publish_time,
            };
            self.writer
                .write_to_known_channel(&header, &message.data)
                .map_err(fail)?;
        }
        Ok(())
    }

    /// Writes the metadata record `harl.simulate`, the summary and the footer.
    pub fn finish(mut self, metadata: BTreeMap<String, String>) -> Result<W, SimError> {
        let fail = |e: mcap::McapError| SimError::write(&self.file, e);
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: "harl.simulate".into(),
                metadata,
            })
            .map_err(fail)?;
        self.writer.finish().map_err(fail)?;
        Ok(self.writer.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use std::io::Cursor;

    use super::*;
    use crate::sim::{Occlusion, ScenarioOptions, Sim, Traffic, policy};

    /// Episode `index` driven by the rule driver, written alone into a log from `base`.
    fn episode(index: u64, base: u64) -> Vec<u8> {
        let options = ScenarioOptions {
            traffic: Traffic::Low,
            occlusion: Occlusion::Full,
        };
        let (mut sim, mut obs) = Sim::start(options, 9, index);
        let mut driver = policy::build(
            crate::sim::PolicyKind::Rule,
            &sim.info().layout,
            sim.policy_rng(),
        );
        let mut log = SimLog::new(Cursor::new(Vec::new()), "episode").expect("log");
        log.start_episode(base, sim.info(), "rule", sim.camera())
            .expect("start");
        loop {
            log.observation(base, index as u32, &obs).expect("frame");
            let action = driver.act(&obs);
            log.control(base + obs.t_ns, action, "rule")
                .expect("control");
            if let Some(outcome) = obs.outcome {
                let (frames, t) = (obs.frame + 1, obs.t_ns);
                log.end_episode(
                    base + t,
                    sim.info(),
                    "rule",
                    frames,
                    t as f64 / 1e9,
                    outcome,
                    sim.stats(),
                )
                .expect("end");
                break;
            }
            obs = sim.step(action);
        }
        log.finish(BTreeMap::new()).expect("finish").into_inner()
    }

    fn messages(log: &[u8]) -> Vec<(String, u64, Vec<u8>)> {
        mcap::MessageStream::new(log)
            .expect("a log")
            .map(|m| {
                let m = m.expect("a message");
                (m.channel.topic.clone(), m.log_time, m.data.into_owned())
            })
            .collect()
    }

    #[test]
    fn appended_episodes_keep_every_message_in_their_order() {
        let (a, b) = (episode(0, START_NS), episode(1, START_NS + 70_000_000_000));
        let mut log = SimLog::new(Cursor::new(Vec::new()), "joined").expect("log");
        log.append(&a).expect("append");
        log.append(&b).expect("append");
        let joined = log.finish(BTreeMap::new()).expect("finish").into_inner();
        let mut want = messages(&a);
        let first = want.len();
        want.extend(messages(&b));
        assert!(
            first > 100 && want.len() > first + 100,
            "{first} {}",
            want.len()
        );
        assert_eq!(messages(&joined), want);
    }

    #[test]
    fn a_log_of_other_topics_is_refused() {
        let mut other = mcap::Writer::new(Cursor::new(Vec::new())).expect("writer");
        let channel = other
            .add_channel(0, "/elsewhere", "json", &BTreeMap::new())
            .expect("channel");
        let header = MessageHeader {
            channel_id: channel,
            sequence: 1,
            log_time: START_NS,
            publish_time: START_NS,
        };
        other
            .write_to_known_channel(&header, b"{}")
            .expect("message");
        other.finish().expect("finish");
        let bytes = other.into_inner().into_inner();
        let mut log = SimLog::new(Cursor::new(Vec::new()), "joined.mcap").expect("log");
        let err = log.append(&bytes).expect_err("another topic").to_string();
        assert!(
            err.contains("joined.mcap") && err.contains("/elsewhere"),
            "{err}"
        );
    }
}
