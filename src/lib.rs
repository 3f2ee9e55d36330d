//! mocapfix: inspect and correct optical motion-capture marker data.
//!
//! Layers, with dependencies pointing one way (app -> demo/io -> model):
//! - [`model`]: recordings, marker models, provenance. No I/O, no UI.
//! - [`io`]: file formats. No UI.
//! - [`engine`]: the correction stages, plain functions over the model.
//! - [`demo`]: the synthetic AudioMaze-like demo recording with its ground truth.
//! - [`render`]: the wgpu scene renderer, shared by the viewport, export and tests.
//! - [`pipeline`], [`export`]: file-level jobs (correct and store; frames and movies) shared
//!   by the command line and the app.
//! - [`app`]: the egui desktop application.

pub mod app;
pub mod batch;
pub mod demo;
pub mod engine;
pub mod export;
pub mod io;
pub mod model;
pub mod pipeline;
pub mod render;
