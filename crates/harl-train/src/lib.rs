//! # harl-train: offline RL on harl-labelled logs
//!
//! The trainer's crate, beside the labeller in one cargo workspace so that building
//! `harl` never compiles the training stack. It depends on the labeller's library
//! (decoding, preprocessing, the simulator) and never the other way.
//!
//! - [`dataset`]: labelled logs to (s, a, r, s') [`dataset::Transition`]s, streamed, with
//!   episodes ended by the simulator's markers, collisions and time gaps.

#![deny(missing_docs)]

pub mod algo;
pub mod attention;
pub mod cache;
pub mod conv;
pub mod dataset;
pub mod encoder;
pub mod eval;
pub mod features;
pub mod feed;
pub mod fit;
pub mod history;
pub mod inputs;
pub mod malloc;
pub mod nets;
pub mod norm;
pub mod onnx;
pub mod ope;
pub mod pretrain;
pub mod risk;
pub mod segment;
pub mod table;
