//! Frame stacking: the policy reads the current frame's feature row followed by the rows
//! of earlier frames of the same episode, so that motion (a pedestrian heading for the
//! road or away from it) is in what it sees, not only position.
//!
//! A policy input is `row(t) ++ row(t - s) ++ row(t - 2s) ++ ... ++ row(t - n s)` for
//! `n` = [`History::frames`] and `s` = [`History::stride`], each a whole encoder row.
//! Before the episode's first frame the first frame stands in (an episode starts from
//! standstill, so "nothing moved yet" is what it shows).
//!
//! Training walks back along the dataset's transitions (each frame's predecessor is the
//! state of the transition whose next state it is, [`crate::cache::FeatureSet`]); the
//! collision test keeps the rows of each lane's last frames in a [`Memory`]. Both build
//! the same input from the same rows: a test holds it.

use std::collections::VecDeque;

/// Which earlier frames a policy input carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct History {
    /// Earlier frames stacked after the current one; 0: the current frame alone.
    pub frames: usize,
    /// Frames between two stacked ones (the simulator's camera runs at 10 Hz).
    pub stride: usize,
}

/// The current frame alone (what policies written before stacking read).
impl Default for History {
    fn default() -> Self {
        Self::NONE
    }
}

impl History {
    /// The current frame alone.
    pub const NONE: Self = Self {
        frames: 0,
        stride: 1,
    };

    /// Checks the flags (exit 2).
    pub fn validate(&self) -> Result<(), String> {
        if self.frames > 0 && self.stride == 0 {
            return Err("--history-stride: expected at least 1".into());
        }
        if self.frames * self.stride.max(1) > 600 {
            return Err(format!(
                "--history {} --history-stride {}: expected to reach back at most 600 frames, found {}",
                self.frames,
                self.stride,
                self.frames * self.stride
            ));
        }
        Ok(())
    }

    /// Floats of a policy input made of encoder rows of `row` floats.
    pub fn dim(&self, row: usize) -> usize {
        row * (1 + self.frames)
    }

    /// Frames a [`Memory`] keeps: how far back the oldest stacked frame is.
    pub fn reach(&self) -> usize {
        self.frames * self.stride
    }
}

/// The rows of a lane's last frames, newest first, for building inputs live.
#[derive(Debug, Clone)]
pub struct Memory {
    history: History,
    rows: VecDeque<Vec<f32>>,
}

impl Memory {
    /// An empty memory: the next frame is an episode's first.
    pub fn new(history: History) -> Self {
        Self {
            history,
            rows: VecDeque::with_capacity(history.reach()),
        }
    }

    /// Appends the policy input of the frame whose row is `row` to `out`, then
    /// remembers the row.
    pub fn input(&mut self, row: &[f32], out: &mut Vec<f32>) {
        out.extend_from_slice(row);
        for j in 1..=self.history.frames {
            let back = j * self.history.stride;
            // rows[k] is the frame k + 1 back; short of it, the episode's first frame.
            let past = self
                .rows
                .get(back - 1)
                .or_else(|| self.rows.back())
                .map_or(row, Vec::as_slice);
            out.extend_from_slice(past);
        }
        let reach = self.history.reach();
        if reach > 0 {
            if self.rows.len() == reach {
                self.rows.pop_back();
            }
            self.rows.push_front(row.to_vec());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_stacks_the_strided_past_and_the_first_frame_before_it() {
        let h = History {
            frames: 2,
            stride: 2,
        };
        let mut m = Memory::new(h);
        let mut inputs = Vec::new();
        for t in 0..6 {
            let mut out = Vec::new();
            m.input(&[t as f32, -(t as f32)], &mut out);
            assert_eq!(out.len(), h.dim(2));
            inputs.push(out.iter().step_by(2).copied().collect::<Vec<_>>());
        }
        assert_eq!(inputs[0], [0.0, 0.0, 0.0]);
        assert_eq!(inputs[1], [1.0, 0.0, 0.0]);
        assert_eq!(inputs[2], [2.0, 0.0, 0.0]);
        assert_eq!(inputs[3], [3.0, 1.0, 0.0]);
        assert_eq!(inputs[4], [4.0, 2.0, 0.0]);
        assert_eq!(inputs[5], [5.0, 3.0, 1.0]);
        let mut none = Memory::new(History::NONE);
        let mut out = Vec::new();
        none.input(&[7.0], &mut out);
        none.input(&[8.0], &mut out);
        assert_eq!(out, [7.0, 8.0]);
    }

    #[test]
    fn a_stride_of_zero_or_a_far_reach_is_refused() {
        assert!(
            History {
                frames: 1,
                stride: 0
            }
            .validate()
            .is_err()
        );
        assert!(
            History {
                frames: 100,
                stride: 7
            }
            .validate()
            .is_err()
        );
        assert!(
            History {
                frames: 0,
                stride: 0
            }
            .validate()
            .is_ok()
        );
        assert!(
            History {
                frames: 3,
                stride: 3
            }
            .validate()
            .is_ok()
        );
    }
}
