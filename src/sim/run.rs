//! `harl simulate`: episodes one after another in one log, each driven by a behaviour
//! policy, with a one-second gap of log_time between them. Memory holds one episode's
//! state and one frame, however many episodes are written.

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;
use std::time::{Duration, Instant};

use super::SimError;
use super::episode::{FRAME_NS, Outcome, Sim};
use super::log::{START_NS, SimLog};
use super::policy::{self, PolicyKind};
use super::scenario::ScenarioOptions;

/// log_time between the last frame of an episode and the first of the next.
const EPISODE_GAP_NS: u64 = 1_000_000_000;

/// What to simulate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunOptions {
    /// Episodes to write (at least 1).
    pub episodes: u32,
    /// Every episode's randomness derives from it and the episode's index.
    pub seed: u64,
    /// Traffic and occlusion.
    pub scenario: ScenarioOptions,
    /// Who drives.
    pub policy: PolicyKind,
}

impl RunOptions {
    /// Checks the options before any work starts.
    pub fn validate(&self) -> Result<(), SimError> {
        if self.episodes == 0 {
            return Err(SimError::Invalid {
                flag: "--episodes",
                expected: "at least 1",
                found: "0".into(),
            });
        }
        Ok(())
    }
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunSummary {
    /// Episodes written.
    pub episodes: u32,
    /// Camera frames written.
    pub frames: u64,
    /// Episodes that reached the goal.
    pub successes: u32,
    /// Episodes that ended in a collision.
    pub collisions: u32,
    /// Episodes that timed out.
    pub timeouts: u32,
    /// Stopping distances to the scripted pedestrian, where the ego stopped for it.
    pub stopping_distances_m: Vec<f64>,
    /// Time spent in dynamics and rendering.
    pub simulating: Duration,
    /// Time of the whole run, encoding and writing included.
    pub total: Duration,
}

impl RunSummary {
    /// One line for stderr: outcomes, frames and frames per second.
    pub fn line(&self, file: &str) -> String {
        let per_s = |d: Duration| self.frames as f64 / d.as_secs_f64().max(1e-9);
        let stops = &self.stopping_distances_m;
        let stopping = if stops.is_empty() {
            String::new()
        } else {
            let mean = stops.iter().sum::<f64>() / stops.len() as f64;
            format!("; mean stopping distance {mean:.1} m over {}", stops.len())
        };
        format!(
            "harl: {file}: simulated {} episodes, {} frames ({:.0} per episode; {} success, {} collision, {} timeout{stopping}) in {:.2} s ({:.0} frames/s; dynamics and rendering alone {:.0} frames/s)",
            self.episodes,
            self.frames,
            self.frames as f64 / f64::from(self.episodes.max(1)),
            self.successes,
            self.collisions,
            self.timeouts,
            self.total.as_secs_f64(),
            per_s(self.total),
            per_s(self.simulating),
        )
    }
}

/// Simulates the episodes of `options` into an MCAP log written to `out`.
pub fn simulate<W: Write + Seek>(
    out: W,
    file: &str,
    options: &RunOptions,
) -> Result<(RunSummary, W), SimError> {
    options.validate()?;
    let started = Instant::now();
    let mut log = SimLog::new(out, file)?;
    let mut summary = RunSummary::default();
    let mut base = START_NS;
    for index in 0..options.episodes {
        let clock = Instant::now();
        let (mut sim, mut obs) = Sim::start(options.scenario, options.seed, u64::from(index));
        summary.simulating += clock.elapsed();
        let mut driver = policy::build(options.policy, &sim.info().layout, sim.policy_rng());
        let name = driver.kind().name();
        log.start_episode(base, sim.info(), name, sim.camera())?;
        loop {
            log.observation(base, index, &obs)?;
            summary.frames += 1;
            let action = driver.act(&obs);
            log.control(base + obs.t_ns, action, name)?;
            let Some(outcome) = obs.outcome else {
                let clock = Instant::now();
                obs = sim.step(action);
                summary.simulating += clock.elapsed();
                continue;
            };
            let stats = sim.stats();
            log.end_episode(
                base + obs.t_ns,
                sim.info(),
                name,
                obs.frame + 1,
                obs.t_ns as f64 / 1e9,
                outcome,
                stats,
            )?;
            match outcome {
                Outcome::Success => summary.successes += 1,
                Outcome::Collision => summary.collisions += 1,
                Outcome::Timeout => summary.timeouts += 1,
            }
            summary
                .stopping_distances_m
                .extend(stats.stopping_distance_m);
            base += obs.t_ns + EPISODE_GAP_NS;
            break;
        }
        summary.episodes += 1;
    }
    let metadata = BTreeMap::from([
        ("version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
        ("episodes".to_string(), options.episodes.to_string()),
        ("seed".to_string(), options.seed.to_string()),
        (
            "traffic".to_string(),
            options.scenario.traffic.name().to_string(),
        ),
        (
            "occlusion".to_string(),
            options.scenario.occlusion.name().to_string(),
        ),
        ("policy".to_string(), options.policy.name().to_string()),
        ("frame_period_ns".to_string(), FRAME_NS.to_string()),
    ]);
    let out = log.finish(metadata)?;
    summary.total = started.elapsed();
    Ok((summary, out))
}

/// Simulates into the file at `path`, written under a temporary name and renamed at the
/// end, so a failed run leaves nothing behind.
pub fn simulate_file(path: &Path, options: &RunOptions) -> Result<RunSummary, crate::Error> {
    options.validate()?;
    let name = path.display().to_string();
    let (guard, file) = crate::files::AtomicFile::create(path)?;
    let (summary, out) = simulate(BufWriter::with_capacity(1 << 20, file), &name, options)?;
    let file = out.into_inner().map_err(|e| SimError::Write {
        file: name.clone(),
        message: e.error().to_string(),
    })?;
    guard.commit(file)?;
    Ok(summary)
}
