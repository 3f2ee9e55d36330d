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

use super::nonrigid::{BodyPoses, all_body_poses};
use super::position;
use crate::model::marker_model::MirrorMap;
use crate::model::stats::median;
use crate::model::{MarkerIndex, MarkerModel, Provenance, Recording, Stage};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Linear, Module, Optimizer, VarBuilder, VarMap, linear, loss};
use nalgebra::{Point3, UnitQuaternion, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum LearnedError {
    #[error("{0}")]
    Data(String),
    #[error("the network: {0}")]
    Network(#[from] candle_core::Error),
}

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

/// Which side of a mirror map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    Source,
    Target,
}

fn pick(pair: (MarkerIndex, MarkerIndex), side: Side) -> MarkerIndex {
    match side {
        Side::Source => pair.0,
        Side::Target => pair.1,
    }
}

/// The geometry of one side in one frame: inputs and target relative to the origin, in the
/// frame body's axes.
struct Geometry<'a> {
    rec: &'a Recording,
    poses: &'a [BodyPoses],
    map: &'a MirrorMap,
}

impl Geometry<'_> {
    fn inputs(&self, f: usize, side: Side) -> Option<Vec<Vector3<f64>>> {
        let pose = self.poses[self.map.frame_body].world_from_body[f]?;
        let o = position(self.rec, f, pick(self.map.origin, side))?;
        self.map
            .inputs
            .iter()
            .map(|&pair| {
                Some(pose.rotation.inverse() * (position(self.rec, f, pick(pair, side))? - o))
            })
            .collect()
    }

    fn target(&self, f: usize, side: Side) -> Option<Vector3<f64>> {
        let pose = self.poses[self.map.frame_body].world_from_body[f]?;
        let o = position(self.rec, f, pick(self.map.origin, side))?;
        let a = position(self.rec, f, pick(self.map.target, side))?;
        Some(pose.rotation.inverse() * (a - o))
    }

    /// The world position of a target side vector `v` (frame body axes, from the origin).
    fn to_world(&self, f: usize, side: Side, v: Vector3<f64>) -> Option<Point3<f64>> {
        let pose = self.poses[self.map.frame_body].world_from_body[f]?;
        let o = position(self.rec, f, pick(self.map.origin, side))?;
        Some(o + pose.rotation * v)
    }

    /// The unit normal of the sagittal plane in the frame body's axes: the median direction
    /// from the source origin to the target origin (left waist to right waist).
    fn lateral(&self) -> Option<Vector3<f64>> {
        let mut xs: [Vec<f64>; 3] = Default::default();
        let step = (self.rec.frames() / 20_000).max(1);
        for f in (0..self.rec.frames()).step_by(step) {
            let (Some(pose), Some(a), Some(b)) = (
                self.poses[self.map.frame_body].world_from_body[f],
                position(self.rec, f, self.map.origin.0),
                position(self.rec, f, self.map.origin.1),
            ) else {
                continue;
            };
            let d = pose.rotation.inverse() * (b - a);
            if let Some(u) = d.try_normalize(1e-9) {
                for k in 0..3 {
                    xs[k].push(u[k]);
                }
            }
        }
        let [x, y, z] = &mut xs;
        Vector3::new(median(x)?, median(y)?, median(z)?).try_normalize(1e-9)
    }
}

fn reflect(v: Vector3<f64>, n: Vector3<f64>) -> Vector3<f64> {
    v - 2.0 * v.dot(&n) * n
}

/// Trained networks (an ensemble from different seeds, predictions averaged) with their
/// shared input and output normalisation. Member `i`'s weights are named `m{i}.*`.
pub struct LearnedModel {
    varmap: VarMap,
    nets: Vec<Mlp>,
    n_in: usize,
    x_mean: Vec<f32>,
    x_std: Vec<f32>,
    y_mean: Vec<f32>,
    y_std: Vec<f32>,
    /// Mean squared error on the validation blocks (normalised units) at the best epoch,
    /// averaged over the members.
    pub validation_loss: f32,
    /// Epochs trained, summed over the members.
    pub epochs: usize,
    pub samples: usize,
}

/// What a training and application did.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LearnedReport {
    pub map: String,
    pub training_samples: usize,
    pub epochs: usize,
    pub validation_loss: f64,
    pub training_s: f64,
    /// The systematic offset found on frames where the target was visible (mm, frame body
    /// axes), and on how many frames; None when it was never visible.
    pub offset_mm: Option<[f64; 3]>,
    pub offset_frames: usize,
    pub filled: usize,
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

/// Training pairs from one side: (inputs flattened, target), frames where all are present
/// (measured) and the frame body has a pose, evenly subsampled, inputs within the percentile.
fn samples(
    geo: &Geometry,
    side: Side,
    frames: &[usize],
    keep_percentile: f64,
) -> Vec<(usize, Vec<f32>, [f32; 3])> {
    let measured = |f: usize, m: MarkerIndex| geo.rec.provenance(f, m).is_measured();
    let mut out: Vec<(usize, Vec<f32>, [f32; 3], f64)> = Vec::new();
    for &f in frames {
        let all = std::iter::once(pick(geo.map.origin, side))
            .chain(std::iter::once(pick(geo.map.target, side)))
            .chain(geo.map.inputs.iter().map(|&p| pick(p, side)));
        if !all.into_iter().all(|m| measured(f, m)) {
            continue;
        }
        let (Some(x), Some(y)) = (geo.inputs(f, side), geo.target(f, side)) else {
            continue;
        };
        let dist = x.iter().map(|v| v.norm()).sum::<f64>() / x.len().max(1) as f64;
        let flat: Vec<f32> = x
            .iter()
            .flat_map(|v| [v.x as f32, v.y as f32, v.z as f32])
            .collect();
        out.push((f, flat, [y.x as f32, y.y as f32, y.z as f32], dist));
    }
    let mut d: Vec<f64> = out.iter().map(|s| s.3).collect();
    d.sort_by(f64::total_cmp);
    let limit = d
        .get(((d.len().saturating_sub(1)) as f64 * keep_percentile / 100.0).round() as usize)
        .copied()
        .unwrap_or(f64::INFINITY);
    out.into_iter()
        .filter(|s| s.3 <= limit)
        .map(|(f, x, y, _)| (f, x, y))
        .collect()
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
fn train(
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
    // Each member trains alone (its own variables, optimiser and shuffling); the ensemble's
    // variables are then named m0.*, m1.*, ... in one map.
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let (mut nets, mut loss_sum, mut epochs) = (Vec::with_capacity(members), 0.0, 0);
    for i in 0..members.max(1) {
        let member = VarMap::new();
        let (weights, best, n) =
            train_member(&member, n_in, &tr, &xt, &yt, &xv, &yv, seed + i as u64)?;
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
    Ok(LearnedModel {
        varmap,
        validation_loss: loss_sum / nets.len() as f32,
        nets,
        n_in,
        x_mean,
        x_std,
        y_mean,
        y_std,
        epochs,
        samples: tr.len(),
    })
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

impl LearnedModel {
    /// Predicts target vectors for input rows (flattened input vectors, mm).
    pub fn predict(&self, rows: &[Vec<f32>]) -> Result<Vec<[f64; 3]>, LearnedError> {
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

    /// Saves the weights as safetensors at `path`, the normalisation as `NAME.norm.json` and
    /// the marker model as `NAME.model.toml` beside it; each written beside and renamed into
    /// place.
    pub fn save(&self, path: &Path, model: &MarkerModel) -> Result<(), LearnedError> {
        let io = |p: &Path, e: std::io::Error| LearnedError::Data(format!("{}: {e}", p.display()));
        let tmp = path.with_extension("safetensors.tmp");
        self.varmap.save(&tmp)?;
        std::fs::rename(&tmp, path).map_err(|e| io(path, e))?;
        let norm = serde_json::json!({
            "n_in": self.n_in, "members": self.nets.len(), "x_mean": self.x_mean, "x_std": self.x_std,
            "y_mean": self.y_mean, "y_std": self.y_std,
            "validation_loss": self.validation_loss, "epochs": self.epochs, "samples": self.samples,
        });
        for (ext, text) in [
            ("norm.json", norm.to_string()),
            ("model.toml", model.to_toml()),
        ] {
            let p = path.with_extension(ext);
            let t = path.with_extension(format!("{ext}.tmp"));
            std::fs::write(&t, text).map_err(|e| io(&t, e))?;
            std::fs::rename(&t, &p).map_err(|e| io(&p, e))?;
        }
        Ok(())
    }

    /// Loads a network saved by [`LearnedModel::save`].
    pub fn load(path: &Path) -> Result<LearnedModel, LearnedError> {
        let bad = |what: String| LearnedError::Data(format!("{}: {what}", path.display()));
        let norm_path = path.with_extension("norm.json");
        let text = std::fs::read_to_string(&norm_path)
            .map_err(|e| bad(format!("{}: {e}", norm_path.display())))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let floats = |key: &str| -> Result<Vec<f32>, LearnedError> {
            v[key]
                .as_array()
                .ok_or_else(|| bad(format!("no {key} in the normalisation file")))?
                .iter()
                .map(|x| {
                    x.as_f64()
                        .map(|x| x as f32)
                        .ok_or_else(|| bad(format!("{key} is not numbers")))
                })
                .collect()
        };
        let n_in = v["n_in"].as_u64().ok_or_else(|| bad("no n_in".into()))? as usize;
        let members = v["members"]
            .as_u64()
            .filter(|&m| (1..=16).contains(&m))
            .ok_or_else(|| bad("no member count (1-16) in the normalisation file".into()))?;
        let mut varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let nets = (0..members)
            .map(|i| Mlp::new(vb.pp(format!("m{i}")), n_in, 3))
            .collect::<candle_core::Result<Vec<_>>>()?;
        varmap.load(path)?;
        Ok(LearnedModel {
            varmap,
            nets,
            n_in,
            x_mean: floats("x_mean")?,
            x_std: floats("x_std")?,
            y_mean: floats("y_mean")?,
            y_std: floats("y_std")?,
            validation_loss: v["validation_loss"].as_f64().unwrap_or(f64::NAN) as f32,
            epochs: v["epochs"].as_u64().unwrap_or(0) as usize,
            samples: v["samples"].as_u64().unwrap_or(0) as usize,
        })
    }
}

/// World positions estimated per frame asked for (None where the inputs were missing).
pub type Estimates = Vec<Option<Point3<f64>>>;

/// How a learned recovery is trained and applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Recovery {
    /// Train on the source side, apply mirrored to the target side (the dead knee).
    Mirrored,
    /// Train on the target side's frames in `train` only, apply to the target side (an upper
    /// bound, for validation).
    SameSide,
}

/// One recording taking part in a learned recovery: its poses, the frames that train, those
/// that calibrate (where the target is measured), and those to estimate.
pub struct Part<'a> {
    pub rec: &'a Recording,
    pub poses: &'a [BodyPoses],
    pub train: &'a [usize],
    pub calibrate: &'a [usize],
    pub frames: &'a [usize],
}

/// Estimates the target side's target marker in `frames` with a network trained on
/// `train_frames` (source side for `Mirrored`, target side for `SameSide`). Returns the
/// estimates (world, mm), the training report and the network; calibration on frames in
/// `calibrate` where the target marker is measured (offset in the frame body's axes, median).
#[allow(clippy::too_many_arguments)]
pub fn recover(
    rec: &Recording,
    poses: &[BodyPoses],
    map: &MirrorMap,
    model: &MarkerModel,
    recovery: Recovery,
    train_frames: &[usize],
    calibrate: &[usize],
    frames: &[usize],
    seed: u64,
) -> Result<(Estimates, LearnedReport, LearnedModel), LearnedError> {
    let part = Part {
        rec,
        poses,
        train: train_frames,
        calibrate,
        frames,
    };
    let (mut est, report, net) = recover_parts(&[part], map, model, recovery, seed)?;
    Ok((est.pop().unwrap_or_default(), report, net))
}

/// [`recover`] over several recordings of one person (the blocks of a subject): one network
/// trained on all their training frames, one calibration over all their visible frames.
pub fn recover_parts(
    parts: &[Part],
    map: &MirrorMap,
    model: &MarkerModel,
    recovery: Recovery,
    seed: u64,
) -> Result<(Vec<Estimates>, LearnedReport, LearnedModel), LearnedError> {
    let geos: Vec<Geometry> = parts
        .iter()
        .map(|p| Geometry {
            rec: p.rec,
            poses: p.poses,
            map,
        })
        .collect();
    let t0 = std::time::Instant::now();
    let keep = model.params.learned.keep_percentile;
    let mirror = match recovery {
        Recovery::Mirrored => {
            let longest = (0..parts.len()).max_by_key(|&i| parts[i].rec.frames());
            let n = longest.and_then(|i| geos[i].lateral()).ok_or_else(|| {
                LearnedError::Data(format!(
                    "{}: the two origin markers are never seen together with the {} pose",
                    map.name, model.rigid_bodies[map.frame_body].name
                ))
            })?;
            Some(n)
        }
        Recovery::SameSide => None,
    };
    let side = if mirror.is_some() {
        Side::Source
    } else {
        Side::Target
    };
    // The network lives in the training side's frame: target-side inputs are reflected into
    // it, and its outputs back. Frames of later parts are numbered after the earlier ones, so
    // that the validation blocks of time stay blocks.
    let mut data = Vec::new();
    let mut offset_frames = 0;
    for (p, geo) in parts.iter().zip(&geos) {
        data.extend(
            samples(geo, side, p.train, keep)
                .into_iter()
                .map(|(f, x, y)| (f + offset_frames, x, y)),
        );
        offset_frames += p.rec.frames();
    }
    let rate = parts.first().map_or(1.0, |p| p.rec.rate_hz());
    let net = train(&data, rate, seed, model.params.learned.ensemble)?;
    let training_s = t0.elapsed().as_secs_f64();
    // Inputs on the target side, mirrored into the training side's frame when mirroring.
    let predict_at =
        |geo: &Geometry, fs: &[usize]| -> Result<Vec<Option<Vector3<f64>>>, LearnedError> {
            let rows: Vec<(usize, Vec<f32>)> = fs
                .iter()
                .enumerate()
                .filter_map(|(i, &f)| {
                    let x = geo.inputs(f, Side::Target)?;
                    let x: Vec<Vector3<f64>> = match mirror {
                        Some(n) => x.into_iter().map(|v| reflect(v, n)).collect(),
                        None => x,
                    };
                    Some((
                        i,
                        x.iter()
                            .flat_map(|v| [v.x as f32, v.y as f32, v.z as f32])
                            .collect(),
                    ))
                })
                .collect();
            let preds = net.predict(&rows.iter().map(|r| r.1.clone()).collect::<Vec<_>>())?;
            let mut out = vec![None; fs.len()];
            for ((i, _), p) in rows.iter().zip(preds) {
                let v = Vector3::new(p[0], p[1], p[2]);
                out[*i] = Some(match mirror {
                    Some(n) => reflect(v, n),
                    None => v,
                });
            }
            Ok(out)
        };
    // Calibration: the median offset measured - predicted where the target is visible.
    let mut d: [Vec<f64>; 3] = Default::default();
    let mut cal_frames = 0;
    for (p, geo) in parts.iter().zip(&geos) {
        let cal: Vec<usize> = p
            .calibrate
            .iter()
            .copied()
            .filter(|&f| p.rec.provenance(f, map.target.1).is_measured())
            .collect();
        cal_frames += cal.len();
        for (&f, pred) in cal.iter().zip(predict_at(geo, &cal)?) {
            if let (Some(pred), Some(t)) = (pred, geo.target(f, Side::Target)) {
                for k in 0..3 {
                    d[k].push(t[k] - pred[k]);
                }
            }
        }
    }
    let [x, y, z] = &mut d;
    let offset = match (median(x), median(y), median(z)) {
        (Some(x), Some(y), Some(z)) => Some(Vector3::new(x, y, z)),
        _ => None,
    };
    let mut estimates = Vec::with_capacity(parts.len());
    for (p, geo) in parts.iter().zip(&geos) {
        let preds = predict_at(geo, p.frames)?;
        estimates.push(
            p.frames
                .iter()
                .zip(preds)
                .map(|(&f, v)| {
                    geo.to_world(f, Side::Target, v? + offset.unwrap_or_else(Vector3::zeros))
                })
                .collect(),
        );
    }
    let report = LearnedReport {
        map: map.name.clone(),
        training_samples: net.samples,
        epochs: net.epochs,
        validation_loss: net.validation_loss as f64,
        training_s,
        offset_mm: offset.map(|o| [o.x, o.y, o.z]),
        offset_frames: cal_frames,
        filled: 0,
    };
    Ok((estimates, report, net))
}

/// A person's size for the learned stage: the median mean distance of the source side's
/// input markers from its origin (a leg length), mm.
pub fn side_size_mm(rec: &Recording, poses: &[BodyPoses], map: &MirrorMap) -> Option<f64> {
    let geo = Geometry { rec, poses, map };
    let step = (rec.frames() / 20_000).max(1);
    let mut d: Vec<f64> = (0..rec.frames())
        .step_by(step)
        .filter_map(|f| {
            let x = geo.inputs(f, Side::Source)?;
            Some(x.iter().map(|v| v.norm()).sum::<f64>() / x.len().max(1) as f64)
        })
        .collect();
    median(&mut d)
}

/// Other people's recordings to learn a target from, with their body poses (fitted once).
pub struct Donors<'a> {
    recs: Vec<&'a Recording>,
    poses: Vec<Vec<BodyPoses>>,
}

impl<'a> Donors<'a> {
    pub fn new(recs: Vec<&'a Recording>, model: &MarkerModel) -> Donors<'a> {
        let poses = recs.iter().map(|r| all_body_poses(r, model)).collect();
        Donors { recs, poses }
    }
}

/// Estimates the target side's target marker of one person from other people whose target
/// side is intact: a network trained on their target side (no mirroring), their vectors
/// scaled by the ratio of this person's size to theirs ([`side_size_mm`]). For a person whose
/// target is dead in every recording, with nothing to calibrate on.
pub fn recover_from_donors(
    target: &Part,
    donors: &Donors,
    map: &MirrorMap,
    model: &MarkerModel,
    seed: u64,
) -> Result<(Estimates, LearnedReport), LearnedError> {
    let (mut est, report) =
        recover_parts_from_donors(std::slice::from_ref(target), donors, map, model, seed)?;
    Ok((est.pop().unwrap_or_default(), report))
}

/// The rotation turning the frame-body axes of `from` onto those of `to` (each recording's
/// body frame comes from its own template, with its own arbitrary axes).
fn turn_between(from: &[BodyPoses], to: &[BodyPoses], body: usize) -> Option<UnitQuaternion<f64>> {
    let (a, b): (Vec<Point3<f64>>, Vec<Point3<f64>>) = from[body]
        .template
        .markers_in_body
        .iter()
        .zip(&to[body].template.markers_in_body)
        .filter_map(|(a, b)| Some(((*a)?, (*b)?)))
        .unzip();
    Some(super::rigid::fit_rigid(&a, &b)?.world_from_body.rotation)
}

/// [`recover_from_donors`] for the blocks of one person: one network, trained in the axes
/// and at the size of the longest block, applied to every block (each turned onto it).
pub fn recover_parts_from_donors(
    targets: &[Part],
    donors: &Donors,
    map: &MirrorMap,
    model: &MarkerModel,
    seed: u64,
) -> Result<(Vec<Estimates>, LearnedReport), LearnedError> {
    let t0 = std::time::Instant::now();
    let keep = model.params.learned.keep_percentile;
    let reference = (0..targets.len())
        .max_by_key(|&i| targets[i].rec.frames())
        .ok_or_else(|| LearnedError::Data(format!("{}: no recording to fill", map.name)))?;
    let target = &targets[reference];
    let size = side_size_mm(target.rec, target.poses, map).ok_or_else(|| {
        LearnedError::Data(format!("{}: no frame gives the person's size", map.name))
    })?;
    let mut data = Vec::new();
    let mut offset_frames = 0;
    for (rec, poses) in donors.recs.iter().zip(&donors.poses) {
        let train: Vec<usize> = (0..rec.frames()).collect();
        let Some(donor_size) = side_size_mm(rec, poses, map) else {
            continue;
        };
        let Some(turn) = turn_between(poses, target.poses, map.frame_body) else {
            continue;
        };
        let scale = size / donor_size;
        let map_vec = |v: &[f32]| -> Vec<f32> {
            v.chunks(3)
                .flat_map(|c| {
                    let w = turn * Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64) * scale;
                    [w.x as f32, w.y as f32, w.z as f32]
                })
                .collect()
        };
        let geo = Geometry { rec, poses, map };
        data.extend(
            samples(&geo, Side::Target, &train, keep)
                .into_iter()
                .map(|(f, x, y)| {
                    let y2 = map_vec(&y);
                    (f + offset_frames, map_vec(&x), [y2[0], y2[1], y2[2]])
                }),
        );
        offset_frames += rec.frames();
    }
    let net = train(
        &data,
        target.rec.rate_hz(),
        seed,
        model.params.learned.ensemble,
    )?;
    let training_s = t0.elapsed().as_secs_f64();
    let mut out = Vec::with_capacity(targets.len());
    for part in targets {
        let geo = Geometry {
            rec: part.rec,
            poses: part.poses,
            map,
        };
        // This block's axes turned onto the reference block's, where the network lives.
        let turn = turn_between(part.poses, target.poses, map.frame_body);
        let rows: Vec<(usize, Vec<f32>)> = part
            .frames
            .iter()
            .enumerate()
            .filter_map(|(i, &f)| {
                let x = geo.inputs(f, Side::Target)?;
                Some((
                    i,
                    x.iter()
                        .flat_map(|v| {
                            let v = turn? * v;
                            Some([v.x as f32, v.y as f32, v.z as f32])
                        })
                        .flatten()
                        .collect::<Vec<f32>>(),
                ))
            })
            .filter(|(_, x)| x.len() == 3 * map.inputs.len())
            .collect();
        let preds = net.predict(&rows.iter().map(|r| r.1.clone()).collect::<Vec<_>>())?;
        let mut est: Estimates = vec![None; part.frames.len()];
        if let Some(turn) = turn {
            for ((i, _), p) in rows.iter().zip(preds) {
                est[*i] = geo.to_world(
                    part.frames[*i],
                    Side::Target,
                    turn.inverse() * Vector3::new(p[0], p[1], p[2]),
                );
            }
        }
        out.push(est);
    }
    Ok((
        out,
        LearnedReport {
            map: format!("{} (from other people)", map.name),
            training_samples: net.samples,
            epochs: net.epochs,
            validation_loss: net.validation_loss as f64,
            training_s,
            offset_mm: None,
            offset_frames: 0,
            filled: 0,
        },
    ))
}

/// The learned stage over the blocks of one subject: for each mirror map whose target is
/// missing in more than half of some block, one network trained on the source side of every
/// block and calibrated where the target is visible in any of them fills the target's missing
/// samples (provenance 25) in those blocks.
///
/// With `save_as`, each trained network is saved as `SAVE_AS.<map>.safetensors` (see
/// [`LearnedModel::save`]).
pub fn correct_learned(
    blocks: &[Recording],
    model: &MarkerModel,
    save_as: Option<&Path>,
) -> Result<(Vec<Recording>, Vec<LearnedReport>), LearnedError> {
    let mut out = blocks.to_vec();
    let mut reports = Vec::new();
    if model.mirrors.is_empty() {
        return Ok((out, reports));
    }
    let poses: Vec<Vec<BodyPoses>> = blocks.iter().map(|b| all_body_poses(b, model)).collect();
    let all: Vec<Vec<usize>> = blocks.iter().map(|b| (0..b.frames()).collect()).collect();
    for map in &model.mirrors {
        let missing: Vec<Vec<usize>> = blocks
            .iter()
            .map(|b| {
                let m: Vec<usize> = (0..b.frames())
                    .filter(|&f| !b.is_valid(f, map.target.1))
                    .collect();
                if m.len() * 2 > b.frames() {
                    m
                } else {
                    Vec::new()
                }
            })
            .collect();
        if missing.iter().all(Vec::is_empty) {
            continue;
        }
        let parts: Vec<Part> = (0..blocks.len())
            .map(|i| Part {
                rec: &blocks[i],
                poses: &poses[i],
                train: &all[i],
                calibrate: &all[i],
                frames: &missing[i],
            })
            .collect();
        let (est, mut report, net) = recover_parts(&parts, map, model, Recovery::Mirrored, 1)?;
        for (i, est) in est.into_iter().enumerate() {
            for (&f, p) in missing[i].iter().zip(est) {
                if let Some(p) = p {
                    out[i].set(
                        f,
                        map.target.1,
                        [p.x as f32, p.y as f32, p.z as f32],
                        Provenance::filled(Stage::Learned),
                    );
                    report.filled += 1;
                }
            }
        }
        if let Some(prefix) = save_as {
            let slug: String = map
                .name
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
                .collect();
            let name = format!(
                "{}.{slug}.safetensors",
                prefix.file_name().unwrap_or_default().to_string_lossy()
            );
            net.save(&prefix.with_file_name(name), model)?;
        }
        reports.push(report);
    }
    Ok((out, reports))
}

/// Corrected blocks per subject, and the learned stage's reports per subject.
pub type StudyResult = (Vec<Vec<Recording>>, Vec<Vec<LearnedReport>>);

/// The learned stage over a study (`subjects[s]` are the blocks of subject s): per subject as
/// [`correct_learned`], except that with `learned.from_other_subjects` a subject whose target
/// is dead in every block learns it from the subjects where it is seen (in more than half of
/// a block), scaled to its size.
pub fn correct_learned_study(
    subjects: &[Vec<Recording>],
    model: &MarkerModel,
    save_as: &dyn Fn(usize) -> Option<std::path::PathBuf>,
) -> Result<StudyResult, LearnedError> {
    let mut out = Vec::with_capacity(subjects.len());
    let mut reports = Vec::with_capacity(subjects.len());
    let seen_in = |blocks: &[Recording], m: MarkerIndex| {
        blocks.iter().any(|b| {
            (0..b.frames())
                .filter(|&f| b.provenance(f, m).is_measured())
                .count()
                * 2
                > b.frames()
        })
    };
    for (si, blocks) in subjects.iter().enumerate() {
        // The maps this subject learns from other people (its target dead in every block, and
        // seen in some other subject); the others mirror from its own other side.
        let mut from_others: Vec<(&MirrorMap, Vec<&Recording>)> = Vec::new();
        if model.params.learned.from_other_subjects {
            for map in &model.mirrors {
                let target = map.target.1;
                let dead_everywhere = blocks.iter().all(|b| {
                    (0..b.frames())
                        .filter(|&f| b.provenance(f, target).is_measured())
                        .count()
                        < (b.frames() as f64 * model.params.rigid.dead_fraction) as usize + 1
                });
                let donors: Vec<&Recording> = subjects
                    .iter()
                    .enumerate()
                    .filter(|(j, d)| *j != si && seen_in(d, target))
                    .flat_map(|(_, d)| d.iter())
                    .collect();
                if dead_everywhere && !donors.is_empty() {
                    from_others.push((map, donors));
                }
            }
        }
        let mut own = model.clone();
        own.mirrors
            .retain(|m| !from_others.iter().any(|(o, _)| o.name == m.name));
        let (mut recs, mut rs) = correct_learned(blocks, &own, save_as(si).as_deref())?;
        for (map, donors) in from_others {
            let target = map.target.1;
            let donors = Donors::new(donors, model);
            let poses: Vec<Vec<BodyPoses>> =
                blocks.iter().map(|b| all_body_poses(b, model)).collect();
            let frames: Vec<Vec<usize>> = blocks
                .iter()
                .map(|b| {
                    (0..b.frames())
                        .filter(|&f| !b.is_valid(f, target))
                        .collect()
                })
                .collect();
            let parts: Vec<Part> = blocks
                .iter()
                .zip(&poses)
                .zip(&frames)
                .map(|((rec, poses), frames)| Part {
                    rec,
                    poses,
                    train: &[],
                    calibrate: &[],
                    frames,
                })
                .collect();
            let (est, mut report) = recover_parts_from_donors(&parts, &donors, map, model, 1)?;
            for ((rec, fs), est) in recs.iter_mut().zip(&frames).zip(est) {
                for (&f, p) in fs.iter().zip(est) {
                    match p {
                        Some(p) => {
                            rec.set(
                                f,
                                target,
                                [p.x as f32, p.y as f32, p.z as f32],
                                Provenance::filled(Stage::Learned),
                            );
                            report.filled += 1;
                        }
                        None => rec.set_missing(f, target),
                    }
                }
            }
            rs.push(report);
        }
        out.push(recs);
        reports.push(rs);
    }
    Ok((out, reports))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};

    #[test]
    fn the_dead_knee_is_learned_from_the_other_leg() {
        let demo = generate(&DemoConfig {
            seconds: 120.0,
            seed: 2,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let (rigid, _) = crate::engine::within::correct_within(&demo.recording, &model);
        let (out, reports) = correct_learned(std::slice::from_ref(&rigid), &model, None).unwrap();
        let out = &out[0];
        assert_eq!(reports.len(), 1);
        let r = &reports[0];
        assert!(r.filled > rigid.frames() * 9 / 10, "{r:?}");
        assert!(
            r.offset_mm.is_none(),
            "the knee is never visible: no calibration"
        );
        let knee = MarkerIndex(21);
        let mut e: Vec<f64> = (0..out.frames())
            .filter(|&f| out.provenance(f, knee) == Provenance::filled(Stage::Learned))
            .map(|f| {
                let (a, b) = (
                    out.position_mm(f, knee).unwrap(),
                    demo.truth.position_mm(f, knee).unwrap(),
                );
                (0..3)
                    .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        let med = median(&mut e).unwrap();
        eprintln!(
            "learned knee: {} samples, median error {med:.1} mm, {} epochs, {:.1} s",
            e.len(),
            r.epochs,
            r.training_s
        );
        assert!(med < 40.0, "median {med:.1} mm");
    }

    /// A network trained on the left leg of a 30 s demo's truth (`demo_seed`), from `seed`.
    fn mirrored_net(demo_seed: u64, seed: u64) -> LearnedModel {
        let demo = generate(&DemoConfig {
            seconds: 30.0,
            seed: demo_seed,
            ..Default::default()
        });
        let model = MarkerModel::audiomaze32();
        let poses = all_body_poses(&demo.truth, &model);
        let all: Vec<usize> = (0..demo.truth.frames()).collect();
        recover(
            &demo.truth,
            &poses,
            &model.mirrors[0],
            &model,
            Recovery::Mirrored,
            &all,
            &[],
            &all[..10],
            seed,
        )
        .unwrap()
        .2
    }

    #[test]
    fn training_is_reproducible_for_a_seed() {
        let rows = vec![vec![10.0f32; 12], vec![-50.0f32; 12], vec![120.0f32; 12]];
        let (a, b, c) = (mirrored_net(8, 1), mirrored_net(8, 1), mirrored_net(8, 2));
        assert_eq!(a.predict(&rows).unwrap(), b.predict(&rows).unwrap());
        assert_eq!(a.epochs, b.epochs);
        assert_ne!(a.predict(&rows).unwrap(), c.predict(&rows).unwrap());
    }

    #[test]
    fn a_saved_network_loads_and_predicts_the_same() {
        let model = MarkerModel::audiomaze32();
        let net = mirrored_net(3, 1);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("knee.safetensors");
        net.save(&path, &model).unwrap();
        assert!(dir.path().join("knee.model.toml").exists());
        let loaded = LearnedModel::load(&path).unwrap();
        let rows = vec![vec![10.0f32; net.n_in], vec![-50.0f32; net.n_in]];
        assert_eq!(net.predict(&rows).unwrap(), loaded.predict(&rows).unwrap());
        // A missing or broken file is an error naming it, not a panic.
        let err = LearnedModel::load(&dir.path().join("none.safetensors"))
            .err()
            .unwrap();
        assert!(err.to_string().contains("none"), "{err}");
    }

    #[test]
    fn a_block_where_the_knee_is_seen_calibrates_the_blocks_where_it_is_dead() {
        let model = MarkerModel::audiomaze32();
        let knee = MarkerIndex(21);
        let seen = generate(&DemoConfig {
            seconds: 40.0,
            seed: 4,
            dead_markers: Vec::new(),
            ..Default::default()
        });
        let dead = generate(&DemoConfig {
            seconds: 40.0,
            seed: 5,
            ..Default::default()
        });
        let blocks = vec![seen.recording.clone(), dead.recording.clone()];
        let (out, reports) = correct_learned(&blocks, &model, None).unwrap();
        let r = &reports[0];
        assert!(r.offset_mm.is_some() && r.offset_frames > 1000, "{r:?}");
        // The block where the knee is seen is left to the other stages.
        assert!(out[0].provenance_all() == blocks[0].provenance_all());
        let filled = (0..out[1].frames())
            .filter(|&f| out[1].provenance(f, knee) == Provenance::filled(Stage::Learned))
            .count();
        assert_eq!(filled, r.filled);
        assert!(filled > out[1].frames() / 2, "{filled}");
    }

    #[test]
    fn a_subject_dead_everywhere_can_learn_from_other_subjects() {
        let mut model = MarkerModel::audiomaze32();
        model.params.learned.from_other_subjects = true;
        let knee = MarkerIndex(21);
        let donor = generate(&DemoConfig {
            seconds: 40.0,
            seed: 6,
            dead_markers: Vec::new(),
            ..Default::default()
        });
        let dead = generate(&DemoConfig {
            seconds: 30.0,
            seed: 7,
            ..Default::default()
        });
        let subjects = vec![vec![donor.recording.clone()], vec![dead.recording.clone()]];
        let (out, reports) = correct_learned_study(&subjects, &model, &|_| None).unwrap();
        assert!(
            reports[0].is_empty(),
            "the donor's knee is seen: nothing to learn"
        );
        let r = &reports[1][0];
        assert!(r.map.contains("other people"), "{r:?}");
        let mut e: Vec<f64> = (0..out[1][0].frames())
            .filter(|&f| out[1][0].provenance(f, knee) == Provenance::filled(Stage::Learned))
            .map(|f| {
                let (a, b) = (
                    out[1][0].position_mm(f, knee).unwrap(),
                    dead.truth.position_mm(f, knee).unwrap(),
                );
                (0..3)
                    .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        assert_eq!(e.len(), r.filled);
        assert!(r.filled > out[1][0].frames() / 2);
        let med = median(&mut e).unwrap();
        // The demo's people share one body plan: learning from another one works here.
        assert!(med < 30.0, "median {med:.1} mm");
    }
}
