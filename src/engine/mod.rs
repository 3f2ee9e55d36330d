//! Correction stages as plain functions over the model, with parameters as data. No I/O, no UI.

pub mod between;
pub mod interp;
pub mod learned;
pub mod nonrigid;
pub mod rigid;
pub mod validate;
pub mod within;
