//! Learned recovery of a marker dead for a whole recording (the right knee of the AudioMaze
//! suit): a small MLP learns the knee from the foot on the intact leg, and is applied to the
//! other leg through a reflection across the torso's sagittal plane.
//!
//! Inputs: each input marker (foot cluster) minus the origin marker (the waist of that side),
//! rotated into the frame body's axes (the torso), so that walking direction and position in
//! the room do not matter; output: the knee minus the origin, in the same axes. Training keeps
//! the samples whose inputs lie within `learned.keep_percentile` of their distance to the
//! origin (the reference's rule against LED jumps). The validation split is by blocks of time
//! (every fifth block of 10 s), not random frames, since neighbouring frames are near
//! duplicates; training stops early when the validation loss stops improving. candle-nn does
//! the network (FACTS.md: far lighter to build than burn).
//!
//! The pieces: [`network`] (the MLP ensemble, its training and prediction), [`mirror`] (a
//! mirror map's geometry: inputs and target in the frame body's axes, the reflection, the
//! training samples), [`recover`] (train on some frames, calibrate, estimate others: the
//! estimator the stage applies and validation scores), [`donors`] (learning from other
//! people). The stage itself is `engine::stages::learned`.

pub mod donors;
pub mod mirror;
pub mod network;
pub mod recover;

pub use donors::{Donors, recover_from_donors, recover_parts_from_donors, side_size_mm};
pub use network::LearnedModel;
pub use recover::{Estimates, Part, Recovery, recover, recover_parts};

use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum LearnedError {
    #[error("{0}")]
    Data(String),
    #[error("the network: {0}")]
    Network(#[from] candle_core::Error),
}

/// What a training and application did.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LearnedReport {
    pub map: String,
    pub training_samples: usize,
    pub epochs: usize,
    pub validation_loss: f64,
    /// The network's median error on its validation blocks, mm: the expected error of its
    /// fills (`engine::expected` takes it, no rerun can hide a dead marker).
    pub validation_median_mm: Option<f64>,
    pub training_s: f64,
    /// The systematic offset found on frames where the target was visible (mm, frame body
    /// axes), and on how many frames; None when it was never visible.
    pub offset_mm: Option<[f64; 3]>,
    pub offset_frames: usize,
    pub filled: usize,
    /// The trained network (not in JSON reports; stored with `--save-learned`).
    #[serde(skip)]
    pub network: Option<std::sync::Arc<crate::model::network::NetworkData>>,
}

impl std::fmt::Display for LearnedReport {
    /// One line, as the command line and the app show it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (all blocks of the subject): {} filled; trained on {} samples, {} epochs, {:.1} s; ",
            self.map, self.filled, self.training_samples, self.epochs, self.training_s
        )?;
        match self.offset_mm {
            Some(o) => write!(
                f,
                "offset {:.1} mm calibrated on {} frames",
                (o[0] * o[0] + o[1] * o[1] + o[2] * o[2]).sqrt(),
                self.offset_frames
            ),
            None => f.write_str("not calibrated (the target is never visible)"),
        }
    }
}
