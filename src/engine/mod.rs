//! Correction stages as plain functions over the model, with parameters as data. No I/O, no UI.
//!
//! - [`stage`]: what a stage is (descriptor, ways to run, report); [`stages`]: the catalogue
//!   and each stage's file; [`run`]: runs a plan of stages over a study in memory.
//! - The methods the stages share: [`rigid`] (rigid and similarity fits, templates),
//!   [`bodies`] (a body's template from a block, per-frame fits, poses), [`interp`]
//!   (splines, PCHIP, the low-pass), [`nonrigid`] (the non-rigid stages' report and gap
//!   fills), [`learned`] (the network recovery of a dead marker).
//! - [`expected`]: the expected error of every fill, from reruns of the plan on the
//!   recording's own occlusion pattern, and the decisions it allows.
//! - [`gpca`]: a PCA over all markers, local in time: the candidate fill the expected-error
//!   pass weighs against the stages' fills.
//! - [`validate`]: the knock-out harness, which scores the stages' own estimators.

pub mod bodies;
pub mod expected;
pub mod gpca;
pub mod interp;
pub mod learned;
pub mod nonrigid;
pub mod rigid;
pub mod run;
pub mod stage;
pub mod stages;
pub mod validate;

use crate::model::{MarkerIndex, Recording};
use nalgebra::Point3;

/// A marker's value at a frame as a point in mm (None where it has no value): the one
/// conversion from the recording's `f32` storage that every stage computes with.
pub(crate) fn position(rec: &Recording, frame: usize, marker: MarkerIndex) -> Option<Point3<f64>> {
    rec.position_mm(frame, marker)
        .map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
}

/// [`position`] where the sample is measured (None where a stage filled or replaced it).
pub(crate) fn measured_position(
    rec: &Recording,
    frame: usize,
    marker: MarkerIndex,
) -> Option<Point3<f64>> {
    position(rec, frame, marker).filter(|_| rec.provenance(frame, marker).is_measured())
}

/// [`position`] of several markers at one frame.
pub(crate) fn positions(
    rec: &Recording,
    markers: &[MarkerIndex],
    frame: usize,
) -> Vec<Option<Point3<f64>>> {
    markers.iter().map(|&m| position(rec, frame, m)).collect()
}
