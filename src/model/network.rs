//! A trained network as plain data (named tensors and the normalisation of its inputs and
//! outputs), so that `io` can store and read it without knowing the engine that trains and
//! runs it (`engine::learned`).

use serde::{Deserialize, Serialize};

/// A network's weights and what it needs beside them.
#[derive(Clone, Debug, PartialEq)]
pub struct NetworkData {
    /// `(name, shape, values)`, values in row-major order.
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    pub norm: Normalisation,
    /// The marker model the network was trained with (TOML), stored beside it.
    pub model_toml: String,
}

/// The normalisation of a network's inputs and outputs and how it was trained: the
/// `NAME.norm.json` file beside the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    pub n_in: usize,
    /// Networks in the ensemble (1-16); member `i`'s weights are named `m{i}.*`.
    pub members: usize,
    pub x_mean: Vec<f32>,
    pub x_std: Vec<f32>,
    pub y_mean: Vec<f32>,
    pub y_std: Vec<f32>,
    pub validation_loss: f32,
    /// The ensemble's median error on the validation blocks, mm (in its own frame's axes; a
    /// network saved before it was recorded has none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation_median_mm: Option<f32>,
    pub epochs: usize,
    pub samples: usize,
}
