//! The world of one episode: the road layout, the ego vehicle's longitudinal dynamics,
//! pedestrians as kinematic discs, the parked occluder and the scenery as boxes, and
//! collision between the ego's footprint and the pedestrians.
//!
//! Coordinates are metres: x along the road from the ego's start, y to the left, z up.
//! The ego drives along +x in the left lane and never steers, so its camera always looks
//! along +x (the renderer relies on that).

/// Class ids of METHOD.md section 2 that the simulator draws.
pub mod class {
    /// Unlabeled.
    pub const UNLABELED: u8 = 0;
    /// Road.
    pub const ROAD: u8 = 1;
    /// Sidewalk.
    pub const SIDEWALK: u8 = 2;
    /// Building.
    pub const BUILDING: u8 = 3;
    /// Pole.
    pub const POLE: u8 = 6;
    /// TrafficSign.
    pub const TRAFFIC_SIGN: u8 = 8;
    /// Vegetation.
    pub const VEGETATION: u8 = 9;
    /// Terrain.
    pub const TERRAIN: u8 = 10;
    /// Sky.
    pub const SKY: u8 = 11;
    /// Pedestrian.
    pub const PEDESTRIAN: u8 = 12;
    /// Car (the small occluder).
    pub const CAR: u8 = 14;
    /// Truck (the van occluder).
    pub const TRUCK: u8 = 15;
    /// RoadLine.
    pub const ROAD_LINE: u8 = 24;
    /// ZebraCrossing.
    pub const ZEBRA_CROSSING: u8 = 27;
}

/// The road: two lanes between kerbs, a sidewalk on each side, a zebra crossing, and
/// the goal past it.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Width of each lane; the kerbs are at y = +-lane_width.
    pub lane_width: f64,
    /// Width of each sidewalk; buildings stand behind them.
    pub sidewalk_width: f64,
    /// Near edge of the zebra crossing along x.
    pub crossing_x: f64,
    /// Extent of the crossing along x.
    pub crossing_length: f64,
    /// The episode succeeds when the ego's front passes this x.
    pub goal_x: f64,
    /// The posted limit (30 km/h).
    pub speed_limit_mps: f64,
    /// The episode times out after this long.
    pub timeout_s: f64,
}

impl Default for Layout {
    fn default() -> Self {
        Self {
            lane_width: 3.25,
            sidewalk_width: 4.0,
            crossing_x: 60.0,
            crossing_length: 4.0,
            goal_x: 100.0,
            speed_limit_mps: 30.0 / 3.6,
            timeout_s: 60.0,
        }
    }
}

impl Layout {
    /// |y| of the kerbs.
    pub fn kerb(&self) -> f64 {
        self.lane_width
    }

    /// |y| of the building line behind the sidewalks.
    pub fn building_line(&self) -> f64 {
        self.lane_width + self.sidewalk_width
    }

    /// y of the ego's (left) lane centre.
    pub fn ego_lane(&self) -> f64 {
        self.lane_width / 2.0
    }

    /// Far edge of the crossing along x.
    pub fn crossing_end(&self) -> f64 {
        self.crossing_x + self.crossing_length
    }

    /// Between the kerbs.
    pub fn on_road(&self, y: f64) -> bool {
        y.abs() < self.kerb()
    }

    /// On the zebra crossing.
    pub fn on_crossing(&self, x: f64, y: f64) -> bool {
        self.on_road(y) && (self.crossing_x..=self.crossing_end()).contains(&x)
    }
}

/// Longitudinal dynamics of the ego vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct Dynamics {
    /// Acceleration at full throttle from standstill, m/s^2.
    pub max_acceleration: f64,
    /// Deceleration at full brake, m/s^2.
    pub max_braking: f64,
    /// Full throttle's acceleration falls linearly to zero at this speed (engine power).
    pub power_speed_mps: f64,
    /// Time constant of the first-order lag between the action and the force, s.
    pub response_s: f64,
    /// Rolling resistance and engine drag while moving, m/s^2.
    pub rolling: f64,
    /// Aerodynamic drag: deceleration = aero * v^2, 1/m.
    pub aero: f64,
}

impl Default for Dynamics {
    fn default() -> Self {
        Self {
            max_acceleration: 3.0,
            max_braking: 8.0,
            power_speed_mps: 22.0,
            response_s: 0.15,
            rolling: 0.2,
            aero: 0.0004,
        }
    }
}

/// An axis-aligned rectangle on the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// Rear edge.
    pub x0: f64,
    /// Front edge.
    pub x1: f64,
    /// Right edge.
    pub y0: f64,
    /// Left edge.
    pub y1: f64,
}

impl Rect {
    /// Distance from a point to the rectangle (0 inside).
    pub fn distance_to(&self, x: f64, y: f64) -> f64 {
        let dx = (self.x0 - x).max(x - self.x1).max(0.0);
        let dy = (self.y0 - y).max(y - self.y1).max(0.0);
        (dx * dx + dy * dy).sqrt()
    }

    /// The rectangle grown by `m` on every side.
    pub fn inflated(&self, m: f64) -> Self {
        Self {
            x0: self.x0 - m,
            x1: self.x1 + m,
            y0: self.y0 - m,
            y1: self.y1 + m,
        }
    }
}

/// The ego vehicle: a point mass moving along x.
#[derive(Debug, Clone, PartialEq)]
pub struct Ego {
    /// x of the front bumper.
    pub front_x: f64,
    /// y of the centre line of the car.
    pub y: f64,
    /// m/s, never negative.
    pub speed: f64,
    /// Mean acceleration over the last physics step (what an ideal IMU reads), m/s^2.
    pub acceleration: f64,
    /// Drive (> 0) or brake (< 0) acceleration the actuators deliver now, m/s^2.
    pub drive: f64,
    /// Bumper to bumper.
    pub length: f64,
    /// Body width.
    pub width: f64,
}

impl Ego {
    /// A car at rest dynamics-wise (no force applied yet) moving at `speed`.
    pub fn new(front_x: f64, y: f64, speed: f64) -> Self {
        Self {
            front_x,
            y,
            speed: speed.max(0.0),
            acceleration: 0.0,
            drive: 0.0,
            length: 4.6,
            width: 1.85,
        }
    }

    /// The footprint on the ground.
    pub fn footprint(&self) -> Rect {
        Rect {
            x0: self.front_x - self.length,
            x1: self.front_x,
            y0: self.y - self.width / 2.0,
            y1: self.y + self.width / 2.0,
        }
    }

    /// Advances `dt` seconds under `action` in [-1, 1] (out-of-range values are clamped,
    /// a non-finite one counts as 0): throttle scales the power-limited acceleration,
    /// brake the full braking deceleration; the actuators follow with a first-order lag;
    /// resistance and brakes stop the car but never reverse it.
    pub fn step(&mut self, action: f64, dt: f64, d: &Dynamics) {
        let u = if action.is_finite() {
            action.clamp(-1.0, 1.0)
        } else {
            0.0
        };
        let command = if u >= 0.0 {
            d.max_acceleration * u * (1.0 - self.speed / d.power_speed_mps).max(0.0)
        } else {
            d.max_braking * u
        };
        // dt / (tau + dt): the implicit-Euler gain, stable for any step.
        self.drive += (command - self.drive) * dt / (d.response_s + dt);
        let v = self.speed;
        let a = if v > 0.0 {
            self.drive - d.rolling - d.aero * v * v
        } else {
            // Standing: the car moves off only once the drive beats the resistance.
            (self.drive - d.rolling).max(0.0)
        };
        let v_new = (v + a * dt).max(0.0);
        self.front_x += 0.5 * (v + v_new) * dt;
        self.acceleration = (v_new - v) / dt;
        self.speed = v_new;
    }
}

/// What a pedestrian is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activity {
    /// Standing still.
    Waiting,
    /// Walking on a sidewalk.
    Walking,
    /// Running on a sidewalk (6 km/h).
    Running,
    /// On the road, crossing it.
    Crossing,
}

/// Grey levels (0..255, before the episode's brightness) of a pedestrian's parts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Look {
    /// Head and hair.
    pub head: f32,
    /// Coat or shirt.
    pub torso: f32,
    /// Trousers.
    pub legs: f32,
}

/// A pedestrian: a disc on the ground, drawn as a person facing the camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Pedestrian {
    /// Actor id (2 for the scripted one, then 3, 4, ...).
    pub id: u32,
    /// Feet position.
    pub x: f64,
    /// Feet position.
    pub y: f64,
    /// Velocity over the last step.
    pub vx: f64,
    /// Velocity over the last step.
    pub vy: f64,
    /// Standing height, m.
    pub height: f64,
    /// Radius of the disc used for collision, m.
    pub radius: f64,
    /// Grey levels.
    pub look: Look,
    /// Distance walked so far, m (drives the stride of the legs).
    pub walked: f64,
    /// What it is doing.
    pub activity: Activity,
    /// The scenario's scripted crossing pedestrian.
    pub scripted: bool,
}

impl Pedestrian {
    /// Moves toward `(tx, ty)` at `speed` for `dt` seconds; true once there.
    pub fn walk_toward(&mut self, tx: f64, ty: f64, speed: f64, dt: f64) -> bool {
        let (dx, dy) = (tx - self.x, ty - self.y);
        let dist = (dx * dx + dy * dy).sqrt();
        let step = speed * dt;
        if dist <= step {
            self.vx = dx / dt;
            self.vy = dy / dt;
            self.x = tx;
            self.y = ty;
            self.walked += dist;
            true
        } else {
            self.vx = dx / dist * speed;
            self.vy = dy / dist * speed;
            self.x += self.vx * dt;
            self.y += self.vy * dt;
            self.walked += step;
            false
        }
    }

    /// Stops where it is.
    pub fn stand(&mut self) {
        self.vx = 0.0;
        self.vy = 0.0;
    }
}

/// How a box's faces are shaded (grey levels before brightness and lighting).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Surface {
    /// One grey level.
    Plain(f32),
    /// A wall with rows of windows.
    Facade {
        /// Wall grey.
        wall: f32,
        /// Window grey.
        window: f32,
    },
    /// A vehicle body with a band of windows.
    Vehicle {
        /// Body grey.
        body: f32,
        /// Glass grey.
        glass: f32,
        /// Bottom and top of the window band, m above the ground.
        band: (f32, f32),
    },
}

/// An axis-aligned box: a building, a pole, a tree part, a parked vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct Block {
    /// Smallest x, y, z.
    pub min: [f64; 3],
    /// Largest x, y, z.
    pub max: [f64; 3],
    /// Semantic class id.
    pub class: u8,
    /// How it looks.
    pub surface: Surface,
}

impl Block {
    /// The footprint on the ground.
    pub fn footprint(&self) -> Rect {
        Rect {
            x0: self.min[0],
            x1: self.max[0],
            y0: self.min[1],
            y1: self.max[1],
        }
    }
}

/// Actor id of the ego.
pub const EGO_ID: u32 = 0;
/// Actor id of the parked occluder.
pub const OCCLUDER_ID: u32 = 1;
/// Actor id of the scripted crossing pedestrian.
pub const SCRIPTED_ID: u32 = 2;

/// Everything in one episode's world at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    /// The road.
    pub layout: Layout,
    /// The ego's dynamics.
    pub dynamics: Dynamics,
    /// The ego vehicle.
    pub ego: Ego,
    /// The vehicle parked in the right lane before the crossing.
    pub occluder: Block,
    /// Pedestrians; index i has id i + 2, index 0 is the scripted one.
    pub pedestrians: Vec<Pedestrian>,
    /// Buildings, poles, signs, trees.
    pub scenery: Vec<Block>,
    /// Time since the episode started, s.
    pub time_s: f64,
}

impl World {
    /// The first pedestrian whose disc meets the ego's footprint.
    pub fn collision(&self) -> Option<u32> {
        let footprint = self.ego.footprint();
        self.pedestrians
            .iter()
            .find(|p| footprint.distance_to(p.x, p.y) < p.radius)
            .map(|p| p.id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(ego: &mut Ego, action: f64, seconds: f64) {
        let d = Dynamics::default();
        for _ in 0..(seconds / 0.01).round() as usize {
            ego.step(action, 0.01, &d);
        }
    }

    #[test]
    fn full_throttle_from_rest_reaches_about_3_mps2_and_is_power_limited() {
        let mut ego = Ego::new(0.0, 0.0, 0.0);
        run(&mut ego, 1.0, 1.0);
        // After the 0.15 s lag, 3 m/s^2 less resistance and the power fall-off.
        assert!(
            (2.3..3.0).contains(&ego.acceleration),
            "{}",
            ego.acceleration
        );
        assert!((2.0..3.0).contains(&ego.speed), "{}", ego.speed);
        run(&mut ego, 1.0, 60.0);
        assert!(ego.speed < 22.0 && ego.acceleration < 0.3, "{}", ego.speed);
    }

    #[test]
    fn full_brake_from_30_kmh_stops_in_the_textbook_distance_plus_the_lag() {
        let v0: f64 = 30.0 / 3.6;
        let mut ego = Ego::new(0.0, 0.0, v0);
        let d = Dynamics::default();
        let mut t = 0.0;
        let mut peak: f64 = 0.0;
        while ego.speed > 0.0 {
            ego.step(-1.0, 0.01, &d);
            peak = peak.min(ego.acceleration);
            t += 0.01;
            assert!(t < 5.0);
        }
        let ideal = v0 * v0 / (2.0 * 8.0);
        // The lag costs about v0 * tau of distance.
        assert!(
            ego.front_x > ideal && ego.front_x < ideal + v0 * 0.2,
            "{} vs {ideal}",
            ego.front_x
        );
        assert!(peak < -8.0 && peak > -8.5, "{peak}");
        // Held on the brake, it stays put: no reversing.
        run(&mut ego, -1.0, 1.0);
        assert_eq!(ego.speed, 0.0);
        assert_eq!(ego.acceleration, 0.0);
    }

    #[test]
    fn coasting_slows_gently_and_bad_actions_are_contained() {
        let mut ego = Ego::new(0.0, 0.0, 8.0);
        run(&mut ego, 0.0, 1.0);
        assert!((7.6..7.9).contains(&ego.speed), "{}", ego.speed);
        let mut a = Ego::new(0.0, 0.0, 5.0);
        let mut b = a.clone();
        run(&mut a, 7.0, 1.0);
        run(&mut b, 1.0, 1.0);
        assert_eq!(a, b);
        let mut c = Ego::new(0.0, 0.0, 5.0);
        let mut e = c.clone();
        run(&mut c, f64::NAN, 1.0);
        run(&mut e, 0.0, 1.0);
        assert_eq!(c, e);
        // A weak throttle at standstill does not beat the resistance.
        let mut s = Ego::new(0.0, 0.0, 0.0);
        run(&mut s, 0.05, 1.0);
        assert_eq!(s.speed, 0.0);
    }

    fn pedestrian(x: f64, y: f64) -> Pedestrian {
        Pedestrian {
            id: 5,
            x,
            y,
            vx: 0.0,
            vy: 0.0,
            height: 1.7,
            radius: 0.25,
            look: Look {
                head: 0.0,
                torso: 0.0,
                legs: 0.0,
            },
            walked: 0.0,
            activity: Activity::Waiting,
            scripted: false,
        }
    }

    #[test]
    fn collision_is_the_footprint_meeting_the_disc() {
        let ego = Ego::new(10.0, 1.625, 5.0);
        let r = ego.footprint();
        assert_eq!((r.x0, r.x1), (10.0 - 4.6, 10.0));
        let mut world = World {
            layout: Layout::default(),
            dynamics: Dynamics::default(),
            ego,
            occluder: Block {
                min: [50.0, -3.0, 0.0],
                max: [55.0, -1.0, 2.6],
                class: class::TRUCK,
                surface: Surface::Plain(100.0),
            },
            pedestrians: vec![pedestrian(10.3, 1.625)],
            scenery: vec![],
            time_s: 0.0,
        };
        // 0.3 m ahead of the bumper: clear; 0.2 m: the disc touches.
        assert_eq!(world.collision(), None);
        world.pedestrians[0].x = 10.2;
        assert_eq!(world.collision(), Some(5));
        // Beside the car, 0.2 m from its right side.
        world.pedestrians[0].x = 8.0;
        world.pedestrians[0].y = 1.625 - 1.85 / 2.0 - 0.2;
        assert_eq!(world.collision(), Some(5));
        world.pedestrians[0].y -= 0.1;
        assert_eq!(world.collision(), None);
    }

    #[test]
    fn walking_reaches_the_target_without_overshoot() {
        let mut p = pedestrian(0.0, 0.0);
        let mut steps = 0;
        while !p.walk_toward(3.0, 4.0, 1.5, 0.1) {
            steps += 1;
            assert!(steps < 100);
        }
        assert_eq!((p.x, p.y), (3.0, 4.0));
        assert_eq!(steps, 33); // 5 m at 0.15 m per step
        assert!((p.walked - 5.0).abs() < 1e-9);
    }

    #[test]
    fn layout_regions() {
        let l = Layout::default();
        assert!(l.on_road(3.2) && !l.on_road(3.3));
        assert!(l.on_crossing(61.0, -2.0) && !l.on_crossing(59.0, -2.0));
        assert!(!l.on_crossing(61.0, -4.0));
        assert_eq!(l.building_line(), 7.25);
    }
}
