//! The network: a small MLP ensemble (candle-nn), trained on (inputs, target) pairs with
//! validation by blocks of time and early stopping, and its conversion to and from plain data
//! (`model::network::NetworkData`), which `io::network` stores.

use super::LearnedError;
use crate::model::MarkerModel;
use crate::model::network::{NetworkData, Normalisation};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Linear, Module, Optimizer, VarBuilder, VarMap, linear, loss};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Training samples at most (evenly spaced): enough for a 6-64-64-3 net, and it keeps an
/// hour at 480 Hz within a minute.
const MAX_SAMPLES: usize = 50_000;
const HIDDEN: usize = 64;
const BATCH: usize = 512;
const MAX_EPOCHS: usize = 150;
const PATIENCE: usize = 8;
const LEARNING_RATE: f64 = 2e-3;
const VALIDATION_BLOCK_S: f64 = 10.0;
struct Mlp {
    l1: Linear,
    l2: Linear,
    l3: Linear,
}

impl Mlp {
    fn new(vb: VarBuilder, n_in: usize, n_out: usize) -> candle_core::Result<Mlp> {
        Ok(Mlp {
            l1: linear(n_in, HIDDEN, vb.pp("l1"))?,
            l2: linear(HIDDEN, HIDDEN, vb.pp("l2"))?,
            l3: linear(HIDDEN, n_out, vb.pp("l3"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = self.l1.forward(x)?.relu()?;
        let x = self.l2.forward(&x)?.relu()?;
        self.l3.forward(&x)
    }
}

/// Trained networks (an ensemble from different seeds, predictions averaged) with their
/// shared input and output normalisation. Member `i`'s weights are named `m{i}.*`.
pub struct LearnedModel {
    varmap: VarMap,
    nets: Vec<Mlp>,
    pub n_in: usize,
    x_mean: Vec<f32>,
    x_std: Vec<f32>,
    y_mean: Vec<f32>,
    y_std: Vec<f32>,
    /// Mean squared error on the validation blocks (normalised units) at the best epoch,
    /// averaged over the members.
    pub validation_loss: f32,
    /// The ensemble's median distance from the target on the validation blocks, mm: what a
    /// fill by it is expected to err where it was trained (a mirrored fill adds the body's
    /// asymmetry).
    pub validation_median_mm: Option<f32>,
    /// Epochs trained, summed over the members.
    pub epochs: usize,
    pub samples: usize,
}

fn mean_std(rows: &[&[f32]], d: usize) -> (Vec<f32>, Vec<f32>) {
    let n = rows.len().max(1) as f64;
    let mut mean = vec![0.0f64; d];
    for r in rows {
        for k in 0..d {
            mean[k] += r[k] as f64 / n;
        }
    }
    let mut var = vec![0.0f64; d];
    for r in rows {
        for k in 0..d {
            var[k] += (r[k] as f64 - mean[k]).powi(2) / n;
        }
    }
    (
        mean.iter().map(|&m| m as f32).collect(),
        var.iter().map(|&v| (v.sqrt().max(1e-3)) as f32).collect(),
    )
}

fn tensor(rows: &[Vec<f32>], d: usize) -> candle_core::Result<Tensor> {
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Tensor::from_vec(flat, (rows.len(), d), &Device::Cpu)
}

/// Sets every weight and bias from the seeded generator: uniform in +-1/sqrt(fan_in), the
/// default of candle's `linear` (and PyTorch's), whose own generator is not seeded. With
/// this, training is a function of its data and seed: the same run gives the same network.
fn seed_weights(varmap: &VarMap, rng: &mut ChaCha8Rng) -> Result<(), LearnedError> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| LearnedError::Data("weights lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        // Weights are (out, in); a bias (out) shares its layer's fan-in.
        let fan_in = if dims.len() == 2 {
            dims[1]
        } else {
            let w = name.replace(".bias", ".weight");
            data.get(&w).map_or(dims[0], |w| w.dims()[1])
        };
        let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
        let n: usize = dims.iter().product();
        let values: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
        var.set(&Tensor::from_vec(values, dims.as_slice(), &Device::Cpu)?)?;
    }
    Ok(())
}

/// Trains a network on (x, y) pairs: validation by blocks of time, early stopping, the best
/// epoch's weights kept.
pub(super) fn train(
    data: &[(usize, Vec<f32>, [f32; 3])],
    rate_hz: f64,
    seed: u64,
    members: usize,
) -> Result<LearnedModel, LearnedError> {
    if data.len() < 200 {
        return Err(LearnedError::Data(format!(
            "{} training samples; the network needs at least 200 frames with the source side measured",
            data.len()
        )));
    }
    let step = data.len().div_ceil(MAX_SAMPLES).max(1);
    let data: Vec<&(usize, Vec<f32>, [f32; 3])> = data.iter().step_by(step).collect();
    let n_in = data[0].1.len();
    let block = (VALIDATION_BLOCK_S * rate_hz).max(1.0) as usize;
    let (val, tr): (Vec<_>, Vec<_>) = data.iter().partition(|s| (s.0 / block) % 5 == 4);
    let (tr, val) = if val.len() < 20 || tr.len() < 100 {
        // Too short for blocks of 10 s: the last fifth of the samples validates.
        let cut = data.len() * 4 / 5;
        (data[..cut].to_vec(), data[cut..].to_vec())
    } else {
        (tr, val)
    };
    let xs: Vec<&[f32]> = tr.iter().map(|s| s.1.as_slice()).collect();
    let ys: Vec<&[f32]> = tr.iter().map(|s| s.2.as_slice()).collect();
    let (x_mean, x_std) = mean_std(&xs, n_in);
    let (y_mean, y_std) = mean_std(&ys, 3);
    let norm = |r: &[f32], m: &[f32], s: &[f32]| -> Vec<f32> {
        r.iter()
            .zip(m)
            .zip(s)
            .map(|((v, m), s)| (v - m) / s)
            .collect()
    };
    // Normalised tensors of inputs (x) or outputs (y) of a set of samples.
    let normalised = |set: &[&(usize, Vec<f32>, [f32; 3])], inputs: bool| {
        let rows: Vec<Vec<f32>> = set
            .iter()
            .map(|s| match inputs {
                true => norm(&s.1, &x_mean, &x_std),
                false => norm(&s.2, &y_mean, &y_std),
            })
            .collect();
        tensor(&rows, if inputs { n_in } else { 3 })
    };
    let (xt, yt) = (normalised(&tr, true)?, normalised(&tr, false)?);
    let (xv, yv) = (normalised(&val, true)?, normalised(&val, false)?);
    // Each member trains alone (its own variables, optimiser and shuffling), so the members
    // train in parallel and each gets the weights it gets alone (on 10 minutes of the demo
    // the stage took 14.5 s one member after another, using 1.2 of the 2 cores); the
    // ensemble's variables are then named m0.*, m1.*, ... in one map, in member order.
    use rayon::prelude::*;
    let trained: Vec<(Weights, f32, usize)> = (0..members.max(1))
        .into_par_iter()
        .map(|i| {
            let member = VarMap::new();
            train_member(&member, n_in, &tr, &xt, &yt, &xv, &yv, seed + i as u64)
        })
        .collect::<Result<_, _>>()?;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let (mut nets, mut loss_sum, mut epochs) = (Vec::with_capacity(members), 0.0, 0);
    for (i, (weights, best, n)) in trained.into_iter().enumerate() {
        let net = Mlp::new(vb.pp(format!("m{i}")), n_in, 3)?;
        let data = varmap
            .data()
            .lock()
            .map_err(|_| LearnedError::Data("weights lock poisoned".into()))?;
        for (k, t) in &weights {
            if let Some(var) = data.get(&format!("m{i}.{k}")) {
                var.set(t)?;
            }
        }
        nets.push(net);
        loss_sum += best;
        epochs += n;
    }
    let mut model = LearnedModel {
        varmap,
        validation_loss: loss_sum / nets.len() as f32,
        validation_median_mm: None,
        nets,
        n_in,
        x_mean,
        x_std,
        y_mean,
        y_std,
        epochs,
        samples: tr.len(),
    };
    let rows: Vec<Vec<f32>> = val.iter().map(|s| s.1.clone()).collect();
    let mut e: Vec<f64> = model
        .predict(&rows)?
        .iter()
        .zip(&val)
        .map(|(p, s)| {
            (0..3)
                .map(|k| (p[k] - s.2[k] as f64).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    model.validation_median_mm = crate::model::stats::median(&mut e).map(|x| x as f32);
    Ok(model)
}

/// Named weight tensors of one network.
type Weights = Vec<(String, Tensor)>;

/// Trains one network in `varmap` from the seed: returns its best epoch's weights, that
/// epoch's validation loss and the epochs run.
#[allow(clippy::too_many_arguments)]
fn train_member<T>(
    varmap: &VarMap,
    n_in: usize,
    tr: &[T],
    xt: &Tensor,
    yt: &Tensor,
    xv: &Tensor,
    yv: &Tensor,
    seed: u64,
) -> Result<(Weights, f32, usize), LearnedError> {
    let vb = VarBuilder::from_varmap(varmap, DType::F32, &Device::Cpu);
    let net = Mlp::new(vb, n_in, 3)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    seed_weights(varmap, &mut rng)?;
    let mut opt = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: LEARNING_RATE,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let mut order: Vec<u32> = (0..tr.len() as u32).collect();
    let (mut best, mut since) = (f32::INFINITY, 0);
    let mut best_weights: Weights = Vec::new();
    let mut epochs = 0;
    for epoch in 0..MAX_EPOCHS {
        epochs = epoch + 1;
        order.shuffle(&mut rng);
        for chunk in order.chunks(BATCH) {
            let idx = Tensor::from_slice(chunk, chunk.len(), &Device::Cpu)?;
            let xb = xt.index_select(&idx, 0)?;
            let yb = yt.index_select(&idx, 0)?;
            let l = loss::mse(&net.forward(&xb)?, &yb)?;
            opt.backward_step(&l)?;
        }
        let v = loss::mse(&net.forward(xv)?, yv)?.to_scalar::<f32>()?;
        if v < best {
            best = v;
            since = 0;
            best_weights = varmap
                .data()
                .lock()
                .map_err(|_| LearnedError::Data("weights lock poisoned".into()))?
                .iter()
                .map(|(k, var)| Ok((k.clone(), var.as_tensor().copy()?)))
                .collect::<candle_core::Result<_>>()?;
        } else {
            since += 1;
            if since >= PATIENCE {
                break;
            }
        }
    }
    Ok((best_weights, best, epochs))
}

/// Rows predicted at once (see [`LearnedModel::predict`]).
pub(crate) const PREDICT_CHUNK: usize = 8192;

impl LearnedModel {
    /// Predicts target vectors for input rows (flattened input vectors, mm), a chunk of
    /// [`PREDICT_CHUNK`] rows at a time: each row's prediction is its own (the networks are
    /// row-wise), and all of a long recording's rows at once held every layer's activations
    /// of every ensemble member for every frame (10 min at 480 Hz: 1 GB more).
    pub fn predict(&self, rows: &[Vec<f32>]) -> Result<Vec<[f64; 3]>, LearnedError> {
        let mut out = Vec::with_capacity(rows.len());
        for chunk in rows.chunks(PREDICT_CHUNK) {
            out.extend(self.predict_chunk(chunk)?);
        }
        Ok(out)
    }

    fn predict_chunk(&self, rows: &[Vec<f32>]) -> Result<Vec<[f64; 3]>, LearnedError> {
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        let norm: Vec<Vec<f32>> = rows
            .iter()
            .map(|r| {
                r.iter()
                    .zip(&self.x_mean)
                    .zip(&self.x_std)
                    .map(|((v, m), s)| (v - m) / s)
                    .collect()
            })
            .collect();
        let x = tensor(&norm, self.n_in)?;
        let mut sum: Option<Tensor> = None;
        for net in &self.nets {
            let y = net.forward(&x)?;
            sum = Some(match sum {
                None => y,
                Some(s) => (s + y)?,
            });
        }
        let Some(sum) = sum else {
            return Err(LearnedError::Data(
                "a learned model without networks".into(),
            ));
        };
        let v: Vec<Vec<f32>> = (sum / self.nets.len() as f64)?.to_vec2()?;
        Ok(v.into_iter()
            .map(|r| {
                [
                    (r[0] * self.y_std[0] + self.y_mean[0]) as f64,
                    (r[1] * self.y_std[1] + self.y_mean[1]) as f64,
                    (r[2] * self.y_std[2] + self.y_mean[2]) as f64,
                ]
            })
            .collect())
    }

    /// The networks as plain data, with the marker model they were trained with.
    pub fn to_data(&self, model: &MarkerModel) -> Result<NetworkData, LearnedError> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| LearnedError::Data("weights lock poisoned".into()))?;
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let tensors = names
            .into_iter()
            .map(|name| {
                let t = data[name].as_tensor();
                Ok((
                    name.clone(),
                    t.dims().to_vec(),
                    t.flatten_all()?.to_vec1::<f32>()?,
                ))
            })
            .collect::<Result<Vec<_>, candle_core::Error>>()?;
        Ok(NetworkData {
            tensors,
            norm: Normalisation {
                n_in: self.n_in,
                members: self.nets.len(),
                x_mean: self.x_mean.clone(),
                x_std: self.x_std.clone(),
                y_mean: self.y_mean.clone(),
                y_std: self.y_std.clone(),
                validation_loss: self.validation_loss,
                validation_median_mm: self.validation_median_mm,
                epochs: self.epochs,
                samples: self.samples,
            },
            model_toml: model.to_toml(),
        })
    }

    /// Networks from plain data (as [`LearnedModel::to_data`] made it; `io::network::load`
    /// reads it from files): every weight the architecture has, with its shape.
    pub fn from_data(d: &NetworkData) -> Result<LearnedModel, LearnedError> {
        let n = &d.norm;
        if !(1..=16).contains(&n.members) {
            return Err(LearnedError::Data(format!(
                "{} members: a network file holds 1 to 16",
                n.members
            )));
        }
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let nets = (0..n.members)
            .map(|i| Mlp::new(vb.pp(format!("m{i}")), n.n_in, 3))
            .collect::<candle_core::Result<Vec<_>>>()?;
        {
            let vars = varmap
                .data()
                .lock()
                .map_err(|_| LearnedError::Data("weights lock poisoned".into()))?;
            if vars.len() != d.tensors.len() {
                return Err(LearnedError::Data(format!(
                    "{} weights, the networks have {}",
                    d.tensors.len(),
                    vars.len()
                )));
            }
            for (name, shape, values) in &d.tensors {
                let var = vars.get(name).ok_or_else(|| {
                    LearnedError::Data(format!("no weight \"{name}\" in these networks"))
                })?;
                if var.dims() != shape.as_slice() {
                    return Err(LearnedError::Data(format!(
                        "weight \"{name}\" has shape {shape:?}, the network {:?}",
                        var.dims()
                    )));
                }
                var.set(&Tensor::from_vec(
                    values.clone(),
                    shape.as_slice(),
                    &Device::Cpu,
                )?)?;
            }
        }
        Ok(LearnedModel {
            varmap,
            nets,
            n_in: n.n_in,
            x_mean: n.x_mean.clone(),
            x_std: n.x_std.clone(),
            y_mean: n.y_mean.clone(),
            y_std: n.y_std.clone(),
            validation_loss: n.validation_loss,
            validation_median_mm: n.validation_median_mm,
            epochs: n.epochs,
            samples: n.samples,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_run_of_rows_is_predicted_in_chunks_as_each_row_alone() {
        // A small linear map to learn; 2 members, as an ensemble averages them.
        let row = |i: usize| -> Vec<f32> {
            let t = i as f32 * 0.01;
            vec![
                t.sin() * 100.0,
                t.cos() * 80.0,
                (2.0 * t).sin() * 50.0,
                t * 0.5,
            ]
        };
        let target = |r: &[f32]| [r[0] + r[1], r[1] - 0.5 * r[2], r[3] * 2.0];
        let data: Vec<(usize, Vec<f32>, [f32; 3])> = (0..600)
            .map(|i| {
                let r = row(i);
                let y = target(&r);
                (i, r, y)
            })
            .collect();
        let model = train(&data, 100.0, 3, 2).unwrap();
        let n = 2 * PREDICT_CHUNK + 17;
        let rows: Vec<Vec<f32>> = (0..n).map(row).collect();
        let all = model.predict(&rows).unwrap();
        assert_eq!(all.len(), n);
        for i in [
            0,
            PREDICT_CHUNK - 1,
            PREDICT_CHUNK,
            2 * PREDICT_CHUNK,
            n - 1,
        ] {
            let alone = model.predict(&rows[i..i + 1]).unwrap();
            let d = (0..3)
                .map(|k| (all[i][k] - alone[0][k]).abs())
                .fold(0.0, f64::max);
            assert!(
                d < 1e-3,
                "row {i}: {:?} in the run, {:?} alone",
                all[i],
                alone[0]
            );
        }
        // The predictions follow the rows (a constant would pass the comparison above).
        let xs: Vec<f64> = all.iter().take(600).map(|p| p[0]).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
        assert!(sd > 10.0, "predictions hardly vary: sd {sd} mm");
    }
}
