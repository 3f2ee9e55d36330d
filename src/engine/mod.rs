//! Correction stages as plain functions over the model, with parameters as data. No I/O, no UI.

pub mod between;
pub mod interp;
pub mod learned;
pub mod nonrigid;
pub mod rigid;
pub mod validate;
pub mod within;

use crate::model::{MarkerIndex, Recording};
use nalgebra::Point3;

/// A marker's value at a frame as a point in mm (None where it has no value): the one
/// conversion from the recording's `f32` storage that every stage computes with.
pub(crate) fn position(rec: &Recording, frame: usize, marker: MarkerIndex) -> Option<Point3<f64>> {
    rec.position_mm(frame, marker)
        .map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
}

/// [`position`] of several markers at one frame.
pub(crate) fn positions(
    rec: &Recording,
    markers: &[MarkerIndex],
    frame: usize,
) -> Vec<Option<Point3<f64>>> {
    markers.iter().map(|&m| position(rec, frame, m)).collect()
}
