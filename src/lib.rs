//! mocapfix: inspect and correct optical motion-capture marker data.
//!
//! Layers, with dependencies pointing one way (app, command line -> workflow -> engine,
//! render, io -> model); ARCHITECTURE.md has the whole picture:
//! - [`model`]: recordings, marker models, provenance. No I/O, no UI.
//! - [`io`]: file formats. No UI.
//! - [`engine`]: the correction stages (a catalogue) and the validation harness, plain
//!   functions over the model.
//! - [`render`]: the wgpu scene renderer, shared by the viewport, export and tests.
//! - [`workflow`]: studies of files: grouping, opening, correcting, storing, reports, batch
//!   runs and their cluster phases, validation over files, frames and movies.
//! - [`demo`]: the synthetic AudioMaze-like demo recording with its ground truth.
//! - [`app`]: the egui desktop application.
//! - [`sys`]: what the process costs (peak resident memory), for the reports; below every
//!   layer, it knows none of them.

pub mod app;
pub mod demo;
pub mod engine;
pub mod io;
pub mod model;
pub mod render;
pub mod sys;
pub mod workflow;
