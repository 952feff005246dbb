//! Behaviour policies for data collection (`--policy`): drivers of three temperaments
//! that read the scene as a driver would (the pedestrians the camera shows, the parked
//! vehicle, the crossing ahead), a random driver that ignores it, and `mixed`, which
//! draws one of them per episode as the paper's data collection mixed drivers.
//!
//! - rule: keeps the limit, slows to a yielding speed towards a crossing an occluder
//!   hides, stops short of a pedestrian in or stepping into its path; action noise.
//! - conservative: slower, yields earlier, stops further back, wider margins.
//! - aggressive: above the limit, never yields, notices pedestrians late and only
//!   those in its path.
//! - random: chases a target speed redrawn every few seconds, with coloured noise.

use super::episode::{ActorKind, Observation};
use super::rng::Rng;
use super::world::{Dynamics, Layout};

/// A behaviour policy, as `--policy` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PolicyKind {
    /// A careful driver that yields at the crossing.
    Rule,
    /// A driver ignoring the scene.
    Random,
    /// A fast driver that reacts late.
    Aggressive,
    /// A slow driver that yields early.
    Conservative,
    /// One of the above per episode: rule 40%, conservative, aggressive, random 20% each.
    Mixed,
}

impl PolicyKind {
    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            Self::Rule => "rule",
            Self::Random => "random",
            Self::Aggressive => "aggressive",
            Self::Conservative => "conservative",
            Self::Mixed => "mixed",
        }
    }

    /// A concrete policy: `mixed` draws one, the others are themselves.
    pub fn resolve(self, rng: &mut Rng) -> Self {
        if self != Self::Mixed {
            return self;
        }
        match rng.uniform() {
            r if r < 0.4 => Self::Rule,
            r if r < 0.6 => Self::Conservative,
            r if r < 0.8 => Self::Aggressive,
            _ => Self::Random,
        }
    }
}

/// Chooses an action in [-1, 1] for each observation.
pub trait Policy {
    /// The action for this frame, held until the next.
    fn act(&mut self, obs: &Observation) -> f64;
    /// Which policy this is (never `mixed`).
    fn kind(&self) -> PolicyKind;
}

/// A policy of `kind` (resolved first when `mixed`), drawing its variety from `rng`.
pub fn build(kind: PolicyKind, layout: &Layout, mut rng: Rng) -> Box<dyn Policy> {
    let kind = kind.resolve(&mut rng);
    match kind {
        PolicyKind::Random => Box::new(RandomDriver {
            rng,
            limit: layout.speed_limit_mps,
            target: 0.0,
            change_in_s: 0.0,
            colour: 0.0,
        }),
        _ => Box::new(Driver::new(kind, layout, rng)),
    }
}

/// How a driver drives.
#[derive(Debug, Clone)]
struct Style {
    /// Cruising speed as a share of the limit.
    cruise: f64,
    /// Speed at which to pass a crossing a parked vehicle hides, m/s; `None`: no slowing.
    yield_speed: Option<f64>,
    /// Start slowing for the crossing this far before it, m.
    yield_from_m: f64,
    /// Pedestrians further ahead are ignored, m.
    lookahead_m: f64,
    /// Half-width of the path watched, beyond the car's own, m.
    margin_m: f64,
    /// Stop this far short of a pedestrian, m.
    standoff_m: f64,
    /// Planned deceleration, m/s^2.
    comfort_mps2: f64,
    /// Pedestrians showing fewer pixels go unnoticed.
    min_pixels: u32,
    /// React only when the pedestrian is closer than this in time, s.
    react_within_s: f64,
    /// Standard deviation of the action noise.
    noise: f64,
}

/// The rule-based, conservative and aggressive drivers.
#[derive(Debug, Clone)]
struct Driver {
    kind: PolicyKind,
    style: Style,
    layout: Layout,
    dynamics: Dynamics,
    rng: Rng,
}

impl Driver {
    fn new(kind: PolicyKind, layout: &Layout, mut rng: Rng) -> Self {
        let style = match kind {
            PolicyKind::Conservative => Style {
                cruise: rng.range(0.6, 0.75),
                yield_speed: Some(rng.range(2.0, 3.0)),
                yield_from_m: 45.0,
                lookahead_m: 50.0,
                margin_m: 2.0,
                standoff_m: 5.0,
                comfort_mps2: 2.0,
                min_pixels: 4,
                react_within_s: f64::INFINITY,
                noise: 0.05,
            },
            PolicyKind::Aggressive => Style {
                cruise: rng.range(1.25, 1.45),
                yield_speed: None,
                yield_from_m: 0.0,
                lookahead_m: 25.0,
                margin_m: 0.3,
                standoff_m: 1.0,
                comfort_mps2: 6.0,
                min_pixels: 20,
                react_within_s: 1.6,
                noise: 0.12,
            },
            _ => Style {
                cruise: rng.range(0.95, 1.05),
                yield_speed: Some(rng.range(3.5, 5.0)),
                yield_from_m: 35.0,
                lookahead_m: 40.0,
                margin_m: 1.0,
                standoff_m: 3.0,
                comfort_mps2: 3.0,
                min_pixels: 8,
                react_within_s: f64::INFINITY,
                noise: 0.08,
            },
        };
        Self {
            kind,
            style,
            layout: layout.clone(),
            dynamics: Dynamics::default(),
            rng,
        }
    }

    /// The action that holds or approaches `target` speed: proportional, plus the
    /// throttle that balances the car's resistance at its speed.
    fn track(&self, target: f64, v: f64) -> f64 {
        let d = &self.dynamics;
        let power = d.max_acceleration * (1.0 - v / d.power_speed_mps).max(0.1);
        let hold = if target > 0.0 {
            (d.rolling + d.aero * v * v) / power
        } else {
            0.0
        };
        (hold + 0.45 * (target - v)).clamp(-0.5, 1.0)
    }

    /// Distance ahead of the bumper at which to be stopped, if any pedestrian it notices
    /// is in, or stepping into, its path.
    fn stop_point(&self, obs: &Observation) -> Option<f64> {
        let s = &self.style;
        let ego = &obs.ego;
        let v = ego.speed;
        let half = ego.width / 2.0 + s.margin_m;
        obs.actors
            .iter()
            .filter(|a| a.kind == ActorKind::Pedestrian && a.visible_pixels >= s.min_pixels)
            .filter_map(|a| {
                let ahead = a.position[0] - ego.front_x;
                if !(-0.5..s.lookahead_m).contains(&ahead) {
                    return None;
                }
                let lateral = a.position[1] - ego.y;
                let vy = a.velocity[1];
                // Off the road, only one heading for it counts.
                let in_path = lateral.abs() < half && a.on_road;
                let closing = vy * -lateral.signum() > 0.2;
                let t_reach = ahead / v.max(1.0);
                let entering = closing
                    && a.position[1].abs() < self.layout.kerb() + 0.5
                    && (lateral.abs() - half) / vy.abs() < t_reach + 2.0;
                ((in_path || entering) && t_reach < s.react_within_s)
                    .then_some(ahead - s.standoff_m)
            })
            .reduce(f64::min)
    }
}

impl Policy for Driver {
    fn act(&mut self, obs: &Observation) -> f64 {
        let s = &self.style;
        let ego = &obs.ego;
        let v = ego.speed;
        let mut target = s.cruise * self.layout.speed_limit_mps;
        let to_crossing = self.layout.crossing_x - ego.front_x;
        let occluded = obs
            .actors
            .iter()
            .any(|a| a.kind == ActorKind::Vehicle && a.visible_pixels > 0);
        if let Some(yield_speed) = s.yield_speed
            && occluded
            && to_crossing > -self.layout.crossing_length
            && to_crossing < s.yield_from_m
        {
            // The speed from which comfortable braking reaches the yielding speed 10 m
            // before the crossing, alongside the occluder, where a pedestrian can appear.
            let d = (to_crossing - 10.0).max(0.0);
            target = target.min((yield_speed * yield_speed + 2.0 * s.comfort_mps2 * d).sqrt());
        }
        let action = match self.stop_point(obs) {
            Some(d) if d <= 0.2 => {
                if v > 0.05 {
                    -1.0
                } else {
                    -0.3
                }
            }
            Some(d) => {
                let need = v * v / (2.0 * d);
                if need > 0.6 * s.comfort_mps2 {
                    -(1.15 * need / self.dynamics.max_braking).min(1.0)
                } else {
                    self.track(target.min((s.comfort_mps2 * d).sqrt()), v)
                }
            }
            None => self.track(target, v),
        };
        (action + s.noise * self.rng.normal()).clamp(-1.0, 1.0)
    }

    fn kind(&self) -> PolicyKind {
        self.kind
    }
}

/// Chases a random target speed with coloured noise; ignores the scene.
#[derive(Debug, Clone)]
struct RandomDriver {
    rng: Rng,
    limit: f64,
    target: f64,
    change_in_s: f64,
    colour: f64,
}

impl Policy for RandomDriver {
    fn act(&mut self, obs: &Observation) -> f64 {
        const DT: f64 = 0.1;
        self.change_in_s -= DT;
        if self.change_in_s <= 0.0 {
            self.target = self.rng.range(0.0, 1.5 * self.limit);
            self.change_in_s = self.rng.range(1.5, 5.0);
        }
        // Ornstein-Uhlenbeck noise: mean reversion 0.8 /s, stationary sd about 0.28.
        self.colour += -0.8 * self.colour * DT + 0.35 * DT.sqrt() * self.rng.normal();
        (0.35 * (self.target - obs.ego.speed) + 0.1 + self.colour).clamp(-1.0, 1.0)
    }

    fn kind(&self) -> PolicyKind {
        PolicyKind::Random
    }
}

#[cfg(test)]
mod tests {
    use super::super::episode::{Outcome, Sim};
    use super::super::scenario::{Occlusion, ScenarioOptions, Traffic};
    use super::*;

    fn drive(
        kind: PolicyKind,
        options: ScenarioOptions,
        seed: u64,
        index: u64,
    ) -> (Outcome, u32, Sim) {
        let (mut sim, mut obs) = Sim::start(options, seed, index);
        let mut policy = build(kind, &sim.info().layout, sim.policy_rng());
        while obs.outcome.is_none() {
            let a = policy.act(&obs);
            assert!((-1.0..=1.0).contains(&a));
            obs = sim.step(a);
        }
        (obs.outcome.unwrap_or(Outcome::Timeout), obs.frame, sim)
    }

    #[test]
    fn the_rule_driver_yields_and_gets_through_without_a_collision() {
        for occlusion in [Occlusion::Full, Occlusion::Partial] {
            let options = ScenarioOptions {
                traffic: Traffic::Low,
                occlusion,
            };
            for index in 0..6 {
                let (outcome, frames, sim) = drive(PolicyKind::Rule, options, 1, index);
                assert_eq!(outcome, Outcome::Success, "{occlusion:?} episode {index}");
                assert!((120..400).contains(&frames), "{frames}");
                assert!(sim.stats().min_distance_m > 0.5, "{:?}", sim.stats());
            }
        }
    }

    #[test]
    fn mixed_draws_every_kind_in_about_the_stated_shares() {
        let mut counts = [0usize; 4];
        for k in 0..1000 {
            let kind = PolicyKind::Mixed.resolve(&mut Rng::stream(3, k));
            counts[match kind {
                PolicyKind::Rule => 0,
                PolicyKind::Conservative => 1,
                PolicyKind::Aggressive => 2,
                _ => 3,
            }] += 1;
        }
        assert!((350..450).contains(&counts[0]), "{counts:?}");
        assert!(
            counts[1..].iter().all(|c| (150..250).contains(c)),
            "{counts:?}"
        );
    }

    #[test]
    fn an_aggressive_driver_is_faster_than_a_conservative_one() {
        let options = ScenarioOptions {
            traffic: Traffic::Low,
            occlusion: Occlusion::Full,
        };
        let (_, fast, _) = drive(PolicyKind::Aggressive, options, 2, 0);
        let (_, slow, _) = drive(PolicyKind::Conservative, options, 2, 0);
        assert!(fast < slow, "{fast} vs {slow}");
    }
}
