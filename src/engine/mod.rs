//! Correction stages as plain functions over the model, with parameters as data. No I/O, no UI.

pub mod rigid;
pub mod within;
