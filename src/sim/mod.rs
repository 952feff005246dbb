//! The occluded-crossing simulator (METHOD.md section 7, `harl simulate`): small, fast
//! and deterministic, writing MCAP logs that `harl label` labels with no configuration.
//!
//! - [`world`]: the road, the ego's longitudinal dynamics, pedestrians, collision;
//! - [`scenario`]: traffic levels, the occluder, the scripted crossing pedestrian;
//! - [`scenery`]: buildings, lamps, signs and trees along the street;
//! - [`camera`] and [`render`]: the pinhole camera and the depth-buffered rendering of
//!   the grey image and the semantic map;
//! - [`episode`]: [`Sim`], the closed loop: step with an action, get an [`Observation`];
//! - [`policy`]: behaviour policies for data collection;
//! - [`log`]: the MCAP writer; [`run`]: episodes one after another into one log.
//!
//! Everything random comes from [`rng::Rng`] streams of the run's seed and the
//! episode's index, so the same arguments give byte-identical logs.

pub mod camera;
pub mod episode;
pub mod log;
pub mod policy;
pub mod render;
pub mod rng;
pub mod run;
pub mod scenario;
pub mod scenery;
pub mod world;

pub use episode::{Observation, Outcome, Sim};
pub use policy::{Policy, PolicyKind};
pub use run::{RunOptions, RunSummary, simulate, simulate_file};
pub use scenario::{Occlusion, ScenarioOptions, Traffic};

/// A failure of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// An option out of range (exit status 2).
    #[error("{flag} must be {expected}, found {found}")]
    Invalid {
        /// The flag.
        flag: &'static str,
        /// What it must be.
        expected: &'static str,
        /// The value given.
        found: String,
    },
    /// The log cannot be written (exit status 1).
    #[error("{file}: cannot write: {message}")]
    Write {
        /// The output file.
        file: String,
        /// What went wrong.
        message: String,
    },
}

impl SimError {
    fn write(file: &str, e: impl std::fmt::Display) -> Self {
        Self::Write {
            file: file.to_string(),
            message: e.to_string(),
        }
    }
}

impl From<SimError> for crate::Error {
    fn from(e: SimError) -> Self {
        match e {
            SimError::Invalid { .. } => Self::Usage(e.to_string()),
            SimError::Write { file, message } => Self::Write { file, message },
        }
    }
}
