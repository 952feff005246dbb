//! One episode as a closed loop: [`Sim`] steps the world with an action and returns what
//! the ego observes ([`Observation`]: camera frame, semantic map, speed, acceleration,
//! collision, pedestrian distance, every actor's true state). `harl simulate` and the
//! trainer's collision test both drive it. The dynamics live in [`super::world`] and
//! [`super::scenario`], the drawing in [`super::render`], file output in [`super::log`].
//!
//! Time: control and camera at 10 Hz, physics at 100 Hz, wheel speed at 50 Hz, IMU at
//! 100 Hz. Frame k is at k * 100 ms from the episode's start; the action given to
//! [`Sim::step`] is held for the 100 ms that follow.

use nalgebra::Point3;

use super::camera::Camera;
use super::render::{Lighting, Renderer};
use super::rng::Rng;
use super::scenario::{Scenario, ScenarioOptions, Scripted};
use super::world::{Activity, EGO_ID, Ego, Layout, OCCLUDER_ID, World};

/// Nanoseconds between camera frames.
pub const FRAME_NS: u64 = 100_000_000;
/// Physics steps per camera frame.
pub const PHYSICS_STEPS: u64 = 10;
const PHYSICS_NS: u64 = FRAME_NS / PHYSICS_STEPS;
/// A wheel-speed sample every this many physics steps (50 Hz).
const SPEED_EVERY: u64 = 2;

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The ego reached the goal past the crossing without a collision.
    Success,
    /// The ego's footprint met a pedestrian.
    Collision,
    /// Neither within the layout's timeout.
    Timeout,
}

impl Outcome {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Success => "success",
            Self::Collision => "collision",
            Self::Timeout => "timeout",
        }
    }
}

/// What an actor is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorKind {
    /// The ego vehicle.
    Ego,
    /// A pedestrian.
    Pedestrian,
    /// The parked occluder.
    Vehicle,
}

/// The true state of one actor at a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorState {
    /// 0 the ego, 1 the occluder, 2 the scripted pedestrian, 3.. the others.
    pub id: u32,
    /// What it is.
    pub kind: ActorKind,
    /// Pedestrians: the feet; vehicles: the footprint's centre on the ground.
    pub position: [f64; 3],
    /// m/s.
    pub velocity: [f64; 3],
    /// Length, width, height.
    pub size: [f64; 3],
    /// Pixels of the semantic map that show it.
    pub visible_pixels: u32,
    /// On the zebra crossing.
    pub on_crossing: bool,
    /// Between the kerbs.
    pub on_road: bool,
    /// The scripted crossing pedestrian.
    pub scripted: bool,
    /// Depth of its centre in front of the camera, m.
    pub depth_m: f64,
    /// Pedestrians only.
    pub activity: Option<Activity>,
}

/// A wheel-speed sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedSample {
    /// ns since the episode's start.
    pub t_ns: u64,
    /// m/s, with sensor noise, never negative.
    pub speed_mps: f64,
}

/// An IMU sample (vehicle frame: x forward, y left, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// ns since the episode's start.
    pub t_ns: u64,
    /// m/s^2 with noise and a per-episode bias on x; z holds gravity.
    pub linear_acceleration: [f64; 3],
    /// rad/s: noise only, the ego never turns.
    pub angular_velocity: [f64; 3],
}

/// What the ego observes at a camera frame, and the truth behind it.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Frame number in the episode, from 0.
    pub frame: u32,
    /// ns since the episode's start (frame * 100 ms).
    pub t_ns: u64,
    /// 224x224 grey camera image, row-major.
    pub image: Vec<u8>,
    /// 224x224 class ids (METHOD.md section 2), row-major.
    pub semantic: Vec<u8>,
    /// The ego's state (true speed and acceleration).
    pub ego: Ego,
    /// The pedestrian hit since the previous frame, if any.
    pub collided: Option<u32>,
    /// (id, depth in m) of the nearest pedestrian the camera sees.
    pub pedestrian_distance: Option<(u32, f64)>,
    /// Every actor: ego, occluder, pedestrians.
    pub actors: Vec<ActorState>,
    /// Wheel-speed samples since the previous frame, up to this frame's time.
    pub speed_samples: Vec<SpeedSample>,
    /// IMU samples since the previous frame, up to this frame's time.
    pub imu_samples: Vec<ImuSample>,
    /// Set on the episode's last frame.
    pub outcome: Option<Outcome>,
}

/// Per-episode figures for the collision test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStats {
    /// Gap from the ego's front to the scripted pedestrian when the ego first stopped
    /// with it ahead and not yet past the ego's lane, m.
    pub stopping_distance_m: Option<f64>,
    /// Smallest gap between the ego's footprint and the scripted pedestrian's disc, m.
    pub min_distance_m: f64,
}

/// What identifies an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeInfo {
    /// Index in the run.
    pub index: u64,
    /// The run's seed.
    pub seed: u64,
    /// Traffic and occlusion.
    pub options: ScenarioOptions,
    /// How the scripted pedestrian behaves.
    pub scripted: Scripted,
    /// The road.
    pub layout: Layout,
}

/// One episode of the scenario, stepped by actions.
#[derive(Debug, Clone)]
pub struct Sim {
    world: World,
    scenario: Scenario,
    camera: Camera,
    renderer: Renderer,
    lighting: Lighting,
    noise: Rng,
    imu_bias: f64,
    physics_steps: u64,
    frame: u32,
    collided: Option<u32>,
    outcome: Option<Outcome>,
    stats: EpisodeStats,
    info: EpisodeInfo,
}

impl Sim {
    /// Episode `index` of a run with `seed`, and its first observation (frame 0). An
    /// episode depends only on (options, seed, index).
    pub fn start(options: ScenarioOptions, seed: u64, index: u64) -> (Self, Observation) {
        let mut rng = Rng::stream(seed, 2 * index);
        let (world, scenario) = Scenario::build(options, &mut rng);
        let sky_top = rng.range(150.0, 185.0) as f32;
        let sky_horizon = sky_top + rng.range(25.0, 50.0) as f32;
        let lighting = Lighting {
            gain: rng.range(0.7, 1.25) as f32,
            sky_top,
            sky_horizon,
            haze: sky_horizon - 20.0,
            ..Lighting::default()
        };
        let renderer = Renderer::new(rng.next_u64());
        let mut noise = rng.fork();
        let imu_bias = 0.02 * noise.normal();
        let info = EpisodeInfo {
            index,
            seed,
            options,
            scripted: scenario.scripted,
            layout: world.layout.clone(),
        };
        let mut sim = Self {
            world,
            scenario,
            camera: Camera::default(),
            renderer,
            lighting,
            noise,
            imu_bias,
            physics_steps: 0,
            frame: 0,
            collided: None,
            outcome: None,
            stats: EpisodeStats {
                stopping_distance_m: None,
                min_distance_m: f64::INFINITY,
            },
            info,
        };
        sim.track_scripted();
        let (speed, imu) = (sim.speed_sample(), sim.imu_sample());
        let obs = sim.observe(vec![speed], vec![imu]);
        (sim, obs)
    }

    /// A generator for the episode's behaviour policy, independent of the world's.
    pub fn policy_rng(&self) -> Rng {
        Rng::stream(self.info.seed, 2 * self.info.index + 1)
    }

    /// Holds `action` in [-1, 1] for one frame period and returns the next observation.
    /// Once the episode has ended, the world stands still and the last frame is
    /// returned again (without sensor samples).
    pub fn step(&mut self, action: f64) -> Observation {
        if self.outcome.is_some() {
            return self.observe(vec![], vec![]);
        }
        let mut speeds = Vec::with_capacity((PHYSICS_STEPS / SPEED_EVERY) as usize);
        let mut imus = Vec::with_capacity(PHYSICS_STEPS as usize);
        let dt = PHYSICS_NS as f64 / 1e9;
        for _ in 0..PHYSICS_STEPS {
            let dynamics = self.world.dynamics.clone();
            self.world.ego.step(action, dt, &dynamics);
            self.scenario.update(&mut self.world, dt);
            self.physics_steps += 1;
            self.world.time_s = (self.physics_steps * PHYSICS_NS) as f64 / 1e9;
            if self.collided.is_none() {
                self.collided = self.world.collision();
            }
            self.track_scripted();
            imus.push(self.imu_sample());
            if self.physics_steps.is_multiple_of(SPEED_EVERY) {
                speeds.push(self.speed_sample());
            }
        }
        self.frame += 1;
        let layout = &self.world.layout;
        self.outcome = if self.collided.is_some() {
            Some(Outcome::Collision)
        } else if self.world.ego.front_x >= layout.goal_x {
            Some(Outcome::Success)
        } else if self.world.time_s >= layout.timeout_s {
            Some(Outcome::Timeout)
        } else {
            None
        };
        self.observe(speeds, imus)
    }

    /// The world as it is now.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The front camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// What identifies the episode.
    pub fn info(&self) -> &EpisodeInfo {
        &self.info
    }

    /// The episode's figures so far.
    pub fn stats(&self) -> EpisodeStats {
        self.stats
    }

    /// Set once the episode has ended.
    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    fn now_ns(&self) -> u64 {
        self.physics_steps * PHYSICS_NS
    }

    fn speed_sample(&mut self) -> SpeedSample {
        let v = self.world.ego.speed;
        // Wheel sensors read exactly 0 at standstill.
        let speed_mps = if v > 0.0 {
            (v + 0.02 * self.noise.normal()).max(0.0)
        } else {
            0.0
        };
        SpeedSample {
            t_ns: self.now_ns(),
            speed_mps,
        }
    }

    fn imu_sample(&mut self) -> ImuSample {
        let n = &mut self.noise;
        ImuSample {
            t_ns: self.physics_steps * PHYSICS_NS,
            linear_acceleration: [
                self.world.ego.acceleration + self.imu_bias + 0.05 * n.normal(),
                0.03 * n.normal(),
                9.81 + 0.05 * n.normal(),
            ],
            angular_velocity: [0.002 * n.normal(), 0.002 * n.normal(), 0.002 * n.normal()],
        }
    }

    fn track_scripted(&mut self) {
        let ego = &self.world.ego;
        let Some(p) = self.world.pedestrians.iter().find(|p| p.scripted) else {
            return;
        };
        let gap = (ego.footprint().distance_to(p.x, p.y) - p.radius).max(0.0);
        self.stats.min_distance_m = self.stats.min_distance_m.min(gap);
        let ahead = p.x - ego.front_x;
        let before_lane_cleared = p.y < ego.footprint().y1 + p.radius;
        if self.stats.stopping_distance_m.is_none()
            && ego.speed == 0.0
            && ahead > 0.0
            && ahead < 30.0
            && before_lane_cleared
        {
            self.stats.stopping_distance_m = Some(ahead);
        }
    }

    fn observe(
        &mut self,
        speed_samples: Vec<SpeedSample>,
        imu_samples: Vec<ImuSample>,
    ) -> Observation {
        let frame = self
            .renderer
            .render(&self.world, &self.camera, &self.lighting);
        let w = &self.world;
        let eye = self.camera.eye(w.ego.front_x, w.ego.y);
        let depth = |x: f64, y: f64, z: f64| self.camera.to_camera(&eye, &Point3::new(x, y, z)).z;
        let pixels = |id: u32| frame.visible_pixels.get(id as usize).copied().unwrap_or(0);
        let ego = &w.ego;
        let mut actors = Vec::with_capacity(w.pedestrians.len() + 2);
        let ego_x = ego.front_x - ego.length / 2.0;
        actors.push(ActorState {
            id: EGO_ID,
            kind: ActorKind::Ego,
            position: [ego_x, ego.y, 0.0],
            velocity: [ego.speed, 0.0, 0.0],
            size: [ego.length, ego.width, 1.5],
            visible_pixels: 0,
            on_crossing: w.layout.on_crossing(ego.front_x, ego.y),
            on_road: true,
            scripted: false,
            depth_m: depth(ego_x, ego.y, 0.0),
            activity: None,
        });
        let o = &w.occluder;
        let (ox, oy) = (0.5 * (o.min[0] + o.max[0]), 0.5 * (o.min[1] + o.max[1]));
        actors.push(ActorState {
            id: OCCLUDER_ID,
            kind: ActorKind::Vehicle,
            position: [ox, oy, 0.0],
            velocity: [0.0; 3],
            size: [o.max[0] - o.min[0], o.max[1] - o.min[1], o.max[2]],
            visible_pixels: pixels(OCCLUDER_ID),
            on_crossing: false,
            on_road: true,
            scripted: false,
            depth_m: depth(ox, oy, 0.0),
            activity: None,
        });
        let mut nearest: Option<(u32, f64)> = None;
        for p in &w.pedestrians {
            let d = depth(p.x, p.y, 0.0);
            let seen = pixels(p.id);
            if seen > 0 && nearest.is_none_or(|(_, n)| d < n) {
                nearest = Some((p.id, d));
            }
            actors.push(ActorState {
                id: p.id,
                kind: ActorKind::Pedestrian,
                position: [p.x, p.y, 0.0],
                velocity: [p.vx, p.vy, 0.0],
                size: [2.0 * p.radius, 2.0 * p.radius, p.height],
                visible_pixels: seen,
                on_crossing: w.layout.on_crossing(p.x, p.y),
                on_road: w.layout.on_road(p.y),
                scripted: p.scripted,
                depth_m: d,
                activity: Some(p.activity),
            });
        }
        Observation {
            frame: self.frame,
            t_ns: u64::from(self.frame) * FRAME_NS,
            image: frame.image,
            semantic: frame.semantic,
            ego: ego.clone(),
            collided: self.collided,
            pedestrian_distance: nearest,
            actors,
            speed_samples,
            imu_samples,
            outcome: self.outcome,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::scenario::{Occlusion, Traffic};
    use super::*;

    fn options() -> ScenarioOptions {
        ScenarioOptions {
            traffic: Traffic::Medium,
            occlusion: Occlusion::Full,
        }
    }

    #[test]
    fn same_seed_same_observations_and_sensor_rates() {
        let (mut a, first_a) = Sim::start(options(), 5, 3);
        let (mut b, first_b) = Sim::start(options(), 5, 3);
        assert_eq!(first_a, first_b);
        assert_eq!(first_a.speed_samples.len(), 1);
        for k in 1..=20u32 {
            let action = if k < 10 { 0.6 } else { -0.4 };
            let (oa, ob) = (a.step(action), b.step(action));
            assert_eq!(oa, ob);
            assert_eq!(oa.frame, k);
            assert_eq!(oa.t_ns, u64::from(k) * FRAME_NS);
            assert_eq!(oa.speed_samples.len(), 5);
            assert_eq!(oa.imu_samples.len(), 10);
            assert_eq!(oa.imu_samples[9].t_ns, oa.t_ns);
            assert_eq!(oa.speed_samples[4].t_ns, oa.t_ns);
        }
        let (_, other) = Sim::start(options(), 5, 4);
        assert_ne!(other.image, first_a.image);
    }

    #[test]
    fn flooring_it_ends_in_success_or_collision_and_stays_ended() {
        let (mut sim, _) = Sim::start(options(), 11, 0);
        let mut last = None;
        for _ in 0..400 {
            let obs = sim.step(1.0);
            if obs.outcome.is_some() {
                last = Some(obs);
                break;
            }
        }
        let last = last.expect("ends");
        let outcome = last.outcome.expect("outcome");
        assert!(matches!(outcome, Outcome::Success | Outcome::Collision));
        assert_eq!(last.collided.is_some(), outcome == Outcome::Collision);
        let again = sim.step(1.0);
        assert_eq!(
            (again.frame, again.ego.front_x),
            (last.frame, last.ego.front_x)
        );
        assert!(again.speed_samples.is_empty());
    }

    #[test]
    fn standing_still_times_out() {
        let (mut sim, _) = Sim::start(options(), 2, 0);
        let mut frames = 0;
        while sim.step(-1.0).outcome.is_none() {
            frames += 1;
        }
        assert_eq!(sim.outcome(), Some(Outcome::Timeout));
        assert_eq!(frames + 1, 600);
    }

    #[test]
    fn actors_report_truth_and_distance_is_to_the_nearest_seen_pedestrian() {
        let (_, obs) = Sim::start(options(), 8, 0);
        assert_eq!(obs.actors.len(), 2 + 25);
        assert_eq!(obs.actors[0].kind, ActorKind::Ego);
        assert_eq!(obs.actors[1].kind, ActorKind::Vehicle);
        assert!(obs.actors[2].scripted);
        let seen: Vec<&ActorState> = obs
            .actors
            .iter()
            .filter(|a| a.kind == ActorKind::Pedestrian && a.visible_pixels > 0)
            .collect();
        let total: u32 = seen.iter().map(|a| a.visible_pixels).sum();
        let in_map = obs.semantic.iter().filter(|&&c| c == 12).count() as u32;
        assert_eq!(total, in_map);
        match obs.pedestrian_distance {
            Some((id, d)) => {
                let min = seen.iter().map(|a| a.depth_m).fold(f64::INFINITY, f64::min);
                assert_eq!(d, min);
                assert!(seen.iter().any(|a| a.id == id));
            }
            None => assert!(seen.is_empty()),
        }
    }
}
