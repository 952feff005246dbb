//! The risk tracker (METHOD.md section 3): pedestrian blobs, the three risk factors and
//! the memory bank, deciding the adaptive safety flag c_t frame by frame.
//!
//! [`blobs`] finds pedestrians and the surface they stand on, [`factors`] holds the pure
//! rules, and [`tracker::RiskTracker`] is the small state machine that joins them;
//! [`motion`] is the opt-in motion-aware variant of the three factors.

pub mod blobs;
pub mod factors;
pub mod motion;
pub mod tracker;

pub use blobs::{Blob, ClassGroups, Level};
pub use factors::Assessment;
pub use motion::{Motion, MotionTracker};
pub use tracker::RiskTracker;
