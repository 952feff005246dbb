//! The occluded-crossing scenario of METHOD.md section 7: who is where when an episode
//! starts, and how the pedestrians behave.
//!
//! A van (full occlusion) or a small car (partial) is parked in the right lane just
//! before the zebra crossing; the ego drives in the left lane. The scripted pedestrian
//! either stands on the sidewalk beside the occluder (visible from afar, hidden by it as
//! the ego nears) and then walks out over the crossing, or waits on the crossing in front
//! of the occluder (hidden) and steps out. It sets off when the ego comes within a
//! drawn distance plus a drawn time at its current speed, so it meets fast and slow
//! drivers alike. The other pedestrians stroll along the sidewalks (some running at
//! 6 km/h), stand, cross at the zebra when the ego leaves them a gap, or cross anywhere
//! right in front of the ego (the unexpected crossers).
//!
//! Pedestrians never walk into the side of the ego, nor into its front while it is
//! stopped; a moving ego can still hit them with its front.

use std::collections::VecDeque;

use super::rng::Rng;
use super::scenery;
use super::world::{
    Activity, Block, Ego, Layout, Look, Pedestrian, SCRIPTED_ID, Surface, World, class,
};

/// How many pedestrians, and how they behave.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Traffic {
    /// 10 pedestrians.
    Low,
    /// 25 pedestrians, 20% running, 20% crossing unexpectedly.
    Medium,
    /// 50 pedestrians, 40% running, 30% crossing unexpectedly.
    High,
}

impl Traffic {
    /// Pedestrians in the scene, the scripted one included.
    pub fn pedestrians(self) -> usize {
        match self {
            Self::Low => 10,
            Self::Medium => 25,
            Self::High => 50,
        }
    }

    /// Share of the other pedestrians that run at 6 km/h.
    pub fn running_share(self) -> f64 {
        match self {
            Self::Low => 0.0,
            Self::Medium => 0.2,
            Self::High => 0.4,
        }
    }

    /// Share of the other pedestrians that cross the road unexpectedly.
    pub fn unexpected_share(self) -> f64 {
        match self {
            Self::Low => 0.0,
            Self::Medium => 0.2,
            Self::High => 0.3,
        }
    }

    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            Self::Low => "low",
            Self::Medium => "medium",
            Self::High => "high",
        }
    }
}

/// What stands in the right lane before the crossing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Occlusion {
    /// A small car (1.45 m tall): a pedestrian's head and shoulders show above it.
    Partial,
    /// A van (2.6 m tall, taller than the camera): it hides a pedestrian whole.
    Full,
}

impl Occlusion {
    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            Self::Partial => "partial",
            Self::Full => "full",
        }
    }
}

/// How the scripted pedestrian behaves in an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scripted {
    /// On the sidewalk beside the occluder, hidden by it as the ego nears, then crossing.
    VisibleThenHidden,
    /// In front of the occluder, hidden, until it steps out.
    Hidden,
}

impl Scripted {
    /// As the episode marker names it.
    pub fn name(self) -> &'static str {
        match self {
            Self::VisibleThenHidden => "visible_then_hidden",
            Self::Hidden => "hidden",
        }
    }
}

/// The scenario's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScenarioOptions {
    /// Pedestrian traffic.
    pub traffic: Traffic,
    /// The occluder.
    pub occlusion: Occlusion,
}

/// The ego, going at least `min_speed`, has its front within `distance` plus `seconds`
/// at its current speed of `at` (or of the pedestrian's own x); or the episode has run
/// `latest_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Trigger {
    at: Option<f64>,
    distance: f64,
    seconds: f64,
    min_speed: f64,
    latest_s: f64,
}

impl Trigger {
    fn fired(&self, ego: &Ego, time_s: f64, own_x: f64) -> bool {
        let gap = self.at.unwrap_or(own_x) - ego.front_x;
        let near = gap > 0.0 && gap < self.distance + ego.speed * self.seconds;
        (near && ego.speed >= self.min_speed) || time_s >= self.latest_s
    }
}

/// One leg of a pedestrian's plan.
#[derive(Debug, Clone, PartialEq)]
enum Leg {
    /// Along the sidewalk in direction `dir` (+1 or -1), turning at the street's ends
    /// and pausing now and then; with `cross`, crossing the road where it is once that
    /// fires.
    Stroll { dir: f64, cross: Option<Trigger> },
    /// Stand for `s` seconds.
    Stand { s: f64 },
    /// Walk straight to a point.
    Goto { x: f64, y: f64 },
    /// Stand until the trigger fires.
    Await(Trigger),
    /// Stand at the kerb for at least `s` seconds and until the ego leaves a gap.
    AwaitGap { s: f64 },
}

/// A pedestrian's plan and gait.
#[derive(Debug, Clone)]
struct Mind {
    legs: VecDeque<Leg>,
    speed: f64,
    running: bool,
    /// |y| of its path on a sidewalk.
    lane: f64,
    rng: Rng,
}

/// Strollers turn around beyond these x.
const STREET_X: (f64, f64) = (-15.0, 150.0);
/// Pauses per second of strolling.
const PAUSE_RATE: f64 = 0.03;
/// Shares of the other pedestrians that cross at the zebra, and that stand still.
const ZEBRA_SHARE: f64 = 0.12;
const STANDING_SHARE: f64 = 0.15;

/// The scenario of one episode: drives the pedestrians.
#[derive(Debug, Clone)]
pub struct Scenario {
    minds: Vec<Mind>,
    /// How the scripted pedestrian behaves.
    pub scripted: Scripted,
    /// The options it was built with.
    pub options: ScenarioOptions,
}

fn look(rng: &mut Rng) -> Look {
    Look {
        head: rng.range(55.0, 150.0) as f32,
        torso: rng.range(25.0, 215.0) as f32,
        legs: rng.range(20.0, 140.0) as f32,
    }
}

/// A pedestrian standing still, waiting, not scripted.
pub(super) fn pedestrian(id: u32, x: f64, y: f64, height: f64, look: Look) -> Pedestrian {
    Pedestrian {
        id,
        x,
        y,
        vx: 0.0,
        vy: 0.0,
        height,
        radius: 0.25,
        look,
        walked: 0.0,
        activity: Activity::Waiting,
        scripted: false,
    }
}

fn occluder(layout: &Layout, occlusion: Occlusion, rng: &mut Rng) -> Block {
    let front = layout.crossing_x - rng.range(0.3, 0.9);
    let right = -layout.kerb() + 0.15;
    let (length, width, height, class, surface) = match occlusion {
        Occlusion::Full => (
            5.9,
            2.0,
            2.6,
            class::TRUCK,
            Surface::Vehicle {
                body: rng.range(170.0, 230.0) as f32,
                glass: 35.0,
                band: (1.2, 2.0),
            },
        ),
        Occlusion::Partial => (
            4.3,
            1.8,
            1.45,
            class::CAR,
            Surface::Vehicle {
                body: rng.range(40.0, 210.0) as f32,
                glass: 30.0,
                band: (0.9, 1.35),
            },
        ),
    };
    Block {
        min: [front - length, right, 0.0],
        max: [front, right + width, height],
        class,
        surface,
    }
}

impl Scenario {
    /// The world at the start of an episode and the scenario that drives it, all drawn
    /// from `rng`.
    pub fn build(options: ScenarioOptions, rng: &mut Rng) -> (World, Self) {
        let layout = Layout::default();
        let ego = Ego::new(rng.range(0.0, 5.0), layout.ego_lane(), rng.range(0.0, 6.0));
        let occluder = occluder(&layout, options.occlusion, rng);
        let scenery = scenery::build(&layout, rng);
        let kerb = layout.kerb();
        let sidewalk_lane = |rng: &mut Rng| kerb + rng.range(1.0, layout.sidewalk_width - 0.4);

        let mut pedestrians = Vec::new();
        let mut minds = Vec::new();

        // The scripted pedestrian crosses just past the occluder's front.
        let scripted = if rng.chance(0.5) {
            Scripted::VisibleThenHidden
        } else {
            Scripted::Hidden
        };
        let wx = layout.crossing_x + rng.range(0.5, 1.1);
        let far_side = kerb + rng.range(1.0, 2.5);
        let (start, legs) = match scripted {
            Scripted::VisibleThenHidden => {
                let x = rng.range(occluder.min[0] + 1.0, occluder.max[0] - 0.6);
                let trigger = Trigger {
                    at: Some(layout.crossing_x),
                    distance: rng.range(5.0, 10.0),
                    seconds: rng.range(3.2, 4.8),
                    min_speed: 0.0,
                    latest_s: 25.0,
                };
                (
                    (x, -(kerb + rng.range(0.9, 1.6))),
                    vec![
                        Leg::Await(trigger),
                        Leg::Goto {
                            x: wx,
                            y: -(kerb + 0.3),
                        },
                        Leg::Goto { x: wx, y: far_side },
                    ],
                )
            }
            Scripted::Hidden => {
                let centre = 0.5 * (occluder.min[1] + occluder.max[1]);
                let trigger = Trigger {
                    at: Some(layout.crossing_x),
                    distance: rng.range(3.0, 8.0),
                    seconds: rng.range(1.0, 2.6),
                    min_speed: 0.0,
                    latest_s: 25.0,
                };
                (
                    (wx, centre + rng.range(-0.25, 0.25)),
                    vec![Leg::Await(trigger), Leg::Goto { x: wx, y: far_side }],
                )
            }
        };
        let mut legs: VecDeque<Leg> = legs.into();
        legs.push_back(Leg::Stroll {
            dir: if rng.chance(0.5) { 1.0 } else { -1.0 },
            cross: None,
        });
        let mut p = pedestrian(
            SCRIPTED_ID,
            start.0,
            start.1,
            rng.range(1.6, 1.85),
            look(rng),
        );
        p.scripted = true;
        pedestrians.push(p);
        minds.push(Mind {
            legs,
            speed: rng.range(1.2, 1.7),
            running: false,
            lane: far_side,
            rng: rng.fork(),
        });

        let traffic = options.traffic;
        for k in 1..traffic.pedestrians() {
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let lane = sidewalk_lane(rng);
            let r = rng.uniform();
            let unexpected = traffic.unexpected_share();
            let dir = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let (x, legs, standing) = if r < unexpected {
                let cross = Trigger {
                    at: None,
                    distance: rng.range(8.0, 30.0),
                    seconds: rng.range(0.5, 2.0),
                    // Unexpected: in front of a moving car, not one that waits.
                    min_speed: 2.0,
                    latest_s: f64::INFINITY,
                };
                let x = rng.range(10.0, 140.0);
                (
                    x,
                    vec![Leg::Stroll {
                        dir,
                        cross: Some(cross),
                    }],
                    false,
                )
            } else if r < unexpected + ZEBRA_SHARE {
                // Toward the zebra from either side along the sidewalk, then over it.
                let zx = rng.range(layout.crossing_x + 0.5, layout.crossing_end() - 0.5);
                let x = zx + rng.range(5.0, 35.0) * if rng.chance(0.5) { 1.0 } else { -1.0 };
                let other = kerb + rng.range(1.0, layout.sidewalk_width - 0.4);
                (
                    x,
                    vec![
                        Leg::Goto {
                            x: zx,
                            y: side * lane,
                        },
                        Leg::Goto {
                            x: zx,
                            y: side * (kerb + 0.3),
                        },
                        Leg::AwaitGap {
                            s: rng.range(0.3, 2.0),
                        },
                        Leg::Goto {
                            x: zx,
                            y: -side * other,
                        },
                        Leg::Stroll { dir, cross: None },
                    ],
                    false,
                )
            } else if r < unexpected + ZEBRA_SHARE + STANDING_SHARE {
                (
                    rng.range(-5.0, 140.0),
                    vec![Leg::Stand { s: f64::INFINITY }],
                    true,
                )
            } else {
                (
                    rng.range(-10.0, 150.0),
                    vec![Leg::Stroll { dir, cross: None }],
                    false,
                )
            };
            let running = !standing && rng.chance(traffic.running_share());
            let speed = if running {
                6.0 / 3.6 * rng.range(0.95, 1.05)
            } else {
                rng.range(1.0, 1.6)
            };
            let id = SCRIPTED_ID + k as u32;
            pedestrians.push(pedestrian(
                id,
                x,
                side * lane,
                rng.range(1.55, 1.9),
                look(rng),
            ));
            minds.push(Mind {
                legs: legs.into(),
                speed,
                running,
                lane,
                rng: rng.fork(),
            });
        }
        let world = World {
            layout,
            dynamics: Default::default(),
            ego,
            occluder,
            pedestrians,
            scenery,
            time_s: 0.0,
        };
        (
            world,
            Self {
                minds,
                scripted,
                options,
            },
        )
    }

    /// Moves every pedestrian on by `dt` seconds.
    pub fn update(&mut self, world: &mut World, dt: f64) {
        let ego = world.ego.clone();
        let time_s = world.time_s;
        let layout = world.layout.clone();
        let beside_occluder = |x: f64, y: f64| {
            y < 0.0 && x > world.occluder.min[0] - 0.8 && x < world.occluder.max[0] + 0.8
        };
        let blocked_zones: Vec<bool> = world
            .pedestrians
            .iter()
            .map(|p| beside_occluder(p.x, p.y))
            .collect();
        for ((p, mind), beside) in world
            .pedestrians
            .iter_mut()
            .zip(&mut self.minds)
            .zip(blocked_zones)
        {
            let before = (p.x, p.y);
            let moved = step_plan(p, mind, &ego, &layout, time_s, beside, dt);
            if moved && walks_into(&ego, p, before) {
                p.x = before.0;
                p.y = before.1;
                p.stand();
            }
            let moving = p.vx != 0.0 || p.vy != 0.0;
            p.activity = if !moving {
                Activity::Waiting
            } else if layout.on_road(p.y) {
                Activity::Crossing
            } else if mind.running {
                Activity::Running
            } else {
                Activity::Walking
            };
        }
    }
}

/// Did the step from `before` take the pedestrian closer into a margin around the ego's
/// body (0.3 m at the sides, 5 cm ahead of it)? Steps away are always allowed, so nobody
/// freezes inside the margin; the ego driving into a pedestrian is still a collision.
fn walks_into(ego: &Ego, p: &Pedestrian, before: (f64, f64)) -> bool {
    let ahead = p.x > ego.front_x - 0.2;
    let zone = ego.footprint().inflated(if ahead { 0.05 } else { 0.3 });
    let now = zone.distance_to(p.x, p.y);
    now < p.radius && now < zone.distance_to(before.0, before.1)
}

/// The ego leaves a zebra crosser at `x` a gap: it has passed, stopped short of the
/// pedestrian, or is more than 4 s away.
fn gap_for(ego: &Ego, x: f64) -> bool {
    let gap = x - ego.front_x;
    gap < -ego.length - 0.5
        || (gap > 0.3 && ego.speed < 0.5)
        || (gap > 2.0 && gap / ego.speed > 4.0)
}

/// Follows the plan for `dt`; true when the pedestrian moved.
fn step_plan(
    p: &mut Pedestrian,
    mind: &mut Mind,
    ego: &Ego,
    layout: &Layout,
    time_s: f64,
    beside_occluder: bool,
    dt: f64,
) -> bool {
    let Some(leg) = mind.legs.pop_front() else {
        p.stand();
        return false;
    };
    let speed = mind.speed;
    let (keep, moved) = match leg {
        Leg::Stroll { mut dir, cross } => {
            if let Some(t) = cross
                && !beside_occluder
                && t.fired(ego, time_s, p.x)
            {
                // Straight over the road where it is, then on along the far sidewalk.
                let to = -p.y.signum() * (layout.kerb() + mind.rng.range(1.0, 3.0));
                mind.lane = to.abs();
                mind.legs.push_front(Leg::Stroll { dir, cross: None });
                mind.legs.push_front(Leg::Goto { x: p.x, y: to });
                p.stand();
                return false;
            }
            if mind.rng.chance(PAUSE_RATE * dt) {
                mind.legs.push_front(Leg::Stroll { dir, cross });
                mind.legs.push_front(Leg::Stand {
                    s: mind.rng.range(1.0, 5.0),
                });
                p.stand();
                return false;
            }
            if (p.x > STREET_X.1 && dir > 0.0) || (p.x < STREET_X.0 && dir < 0.0) {
                dir = -dir;
            }
            let y = p.y.signum() * mind.lane;
            p.walk_toward(p.x + dir * 10.0, y, speed, dt);
            (Some(Leg::Stroll { dir, cross }), true)
        }
        Leg::Stand { s } => {
            p.stand();
            let left = s - dt;
            ((left > 0.0).then_some(Leg::Stand { s: left }), false)
        }
        Leg::Goto { x, y } => {
            let arrived = p.walk_toward(x, y, speed, dt);
            ((!arrived).then_some(Leg::Goto { x, y }), true)
        }
        Leg::Await(t) => {
            p.stand();
            ((!t.fired(ego, time_s, p.x)).then_some(Leg::Await(t)), false)
        }
        Leg::AwaitGap { s } => {
            p.stand();
            let left = s - dt;
            let go = left <= 0.0 && gap_for(ego, p.x);
            ((!go).then_some(Leg::AwaitGap { s: left }), false)
        }
    };
    if let Some(leg) = keep {
        mind.legs.push_front(leg);
    }
    moved
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(traffic: Traffic, occlusion: Occlusion) -> ScenarioOptions {
        ScenarioOptions { traffic, occlusion }
    }

    #[test]
    fn traffic_levels_set_counts_and_shares() {
        for (traffic, n) in [
            (Traffic::Low, 10),
            (Traffic::Medium, 25),
            (Traffic::High, 50),
        ] {
            let (world, scenario) = Scenario::build(
                options(traffic, Occlusion::Full),
                &mut Rng::new(traffic as u64),
            );
            assert_eq!(world.pedestrians.len(), n);
            assert_eq!(scenario.minds.len(), n);
            assert!(world.pedestrians[0].scripted);
            let ids: Vec<u32> = world.pedestrians.iter().map(|p| p.id).collect();
            assert_eq!(ids, (2..2 + n as u32).collect::<Vec<_>>());
        }
        // Over many episodes of high traffic: about 40% run, about 30% cross unexpectedly.
        let (mut runners, mut unexpected, mut total) = (0, 0, 0);
        for seed in 0..40 {
            let (_, s) =
                Scenario::build(options(Traffic::High, Occlusion::Full), &mut Rng::new(seed));
            for m in &s.minds[1..] {
                total += 1;
                runners += usize::from(m.running);
                unexpected += usize::from(matches!(
                    m.legs.front(),
                    Some(Leg::Stroll { cross: Some(_), .. })
                ));
            }
        }
        let share = |n: usize| n as f64 / total as f64;
        assert!(
            (share(unexpected) - 0.3).abs() < 0.05,
            "{}",
            share(unexpected)
        );
        // Runners are drawn among the moving ones (not the 15% standing).
        assert!(
            (share(runners) - 0.4 * 0.85).abs() < 0.06,
            "{}",
            share(runners)
        );
    }

    #[test]
    fn the_occluder_stands_in_the_right_lane_just_before_the_crossing() {
        for occlusion in [Occlusion::Full, Occlusion::Partial] {
            let (w, _) = Scenario::build(options(Traffic::Low, occlusion), &mut Rng::new(9));
            let o = &w.occluder;
            let l = &w.layout;
            assert!(o.max[0] < l.crossing_x && o.max[0] > l.crossing_x - 1.0);
            assert!(o.min[1] > -l.kerb() && o.max[1] < 0.0);
            // The ego in the left lane clears it.
            assert!(w.ego.footprint().y0 > o.max[1] + 1.0);
            let tall = o.max[2] > 2.4;
            assert_eq!(tall, occlusion == Occlusion::Full);
        }
    }

    /// Runs the pedestrians with the ego crawling towards the crossing.
    fn crawl(world: &mut World, scenario: &mut Scenario, seconds: f64) {
        for _ in 0..(seconds / 0.01) as usize {
            world.ego.front_x += 0.03;
            world.ego.speed = 3.0;
            scenario.update(world, 0.01);
            world.time_s += 0.01;
        }
    }

    #[test]
    fn the_scripted_pedestrian_waits_for_the_ego_then_crosses_the_road() {
        for seed in 0..8 {
            let (mut w, mut s) =
                Scenario::build(options(Traffic::Low, Occlusion::Full), &mut Rng::new(seed));
            w.ego.front_x = 0.0;
            let start = (w.pedestrians[0].x, w.pedestrians[0].y);
            crawl(&mut w, &mut s, 5.0);
            // 15 m to go at 3 m/s is beyond every trigger: still waiting.
            assert_eq!((w.pedestrians[0].x, w.pedestrians[0].y), start);
            assert_eq!(w.pedestrians[0].activity, Activity::Waiting);
            w.ego.front_x = 50.0;
            crawl(&mut w, &mut s, 15.0);
            let p = &w.pedestrians[0];
            assert!(
                p.y > w.layout.kerb(),
                "seed {seed}: {p:?} of {:?}",
                s.scripted
            );
            assert!(w.layout.on_crossing(p.x.min(63.0), 0.0) || p.x > 63.0 || p.x < 60.0);
        }
    }

    #[test]
    fn pedestrians_stay_off_the_ego_when_it_stands() {
        let (mut w, mut s) =
            Scenario::build(options(Traffic::High, Occlusion::Full), &mut Rng::new(4));
        // Stop the ego on the crossing and let every pedestrian do what it does.
        w.ego.front_x = 63.0;
        w.ego.speed = 0.0;
        for _ in 0..6000 {
            s.update(&mut w, 0.01);
            w.time_s += 0.01;
            assert_eq!(w.collision(), None);
        }
    }
}
