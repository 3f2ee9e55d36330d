//! A fill for any marker from all the others: a principal-component model of the whole
//! marker set, local in time, after Gløersen & Federolf 2016 (PLoS ONE 11(3): e0152616) and
//! the locally weighted PCA of Kieu et al. 2022 (PLoS ONE 17(8): e0272407).
//!
//! For a gap of marker m (frames a..b), the predictors are the markers seen throughout the
//! gap (where fewer than three are, each frame has its own: see `fill_gap`). The model is
//! learned from frames near the gap (within `window_s` on either side) where m and every
//! predictor are seen: coordinates in a local frame (relative to the predictors' centroid,
//! which removes walking through the room, or in the frame of a body or of the markers nearest
//! m, which also removes turning: see `Anchor`), standardised per coordinate, the predictors
//! weighted by their distance to m (near markers say more, as in Gløersen & Federolf) and m
//! itself weighted low, so that the components describe the predictors; as many components
//! as best predict m on held-out training frames, in the frame that does so best. In the gap,
//! the components' scores are fitted to the predictors alone and the model gives m; the
//! model's offset from the measurement at the gap's two ends is blended in across it. The
//! estimator only reads what the recording has; which of it is trusted where is decided by the
//! expected-error reruns (`engine::expected`), which run it on their own copies.
//!
//! Written here rather than taken from a crate: no Rust crate fills motion-capture gaps,
//! and the linear algebra is nalgebra's.

use super::nonrigid::{fill_run, runs_of};
use crate::model::stats::median;
use crate::model::{MarkerIndex, MarkerModel, Recording};
use nalgebra::{DMatrix, DVector, Point3};

/// How the estimator is set up.
#[derive(Clone, Copy, Debug)]
pub struct GpcaOptions<'a> {
    /// Frames this far before and after a gap train its model, s.
    pub window_s: f64,
    /// Gaps shorter than this are left to the stages (a spline is as good there), s.
    pub min_gap_s: f64,
    /// Markers the model may use: the first `markers` of the recording (the model's).
    pub markers: usize,
    /// The rigid bodies' markers (0-based), whose frames a gap's model may work in (see
    /// `Anchor::options`).
    pub bodies: &'a [Vec<usize>],
    /// Whether a gap's model may work in a local frame (a body's, or that of the predictors
    /// nearest the hidden marker, whichever predicts best beside the gap), or only relative
    /// to the predictors' centroid (the estimator as it was; for comparisons).
    pub local_frames: bool,
}

/// The model's rigid bodies as [`GpcaOptions::bodies`] takes them (0-based markers).
pub fn bodies_of(model: &MarkerModel) -> Vec<Vec<usize>> {
    model
        .rigid_bodies
        .iter()
        .map(|b| b.markers.iter().map(|k| k.0).collect())
        .collect()
}

/// The most training frames used per gap (spread evenly over the window).
const MAX_TRAIN: usize = 1200;
/// The fewest training frames a model needs.
const MIN_TRAIN: usize = 60;
/// The fewest predictors.
const MIN_PREDICTORS: usize = 3;
/// A predictor's weight is exp(-d^2 / 2 s^2) of its median distance d to the hidden marker,
/// s this, mm (Gløersen & Federolf use 200 mm; on CMU 135_02's LWPCA design 400 mm erred
/// 5.3 / 14.3 mm with 3 / 9 markers hidden, 200 mm 5.6 / 14.5, 1000 mm 6.2 / 14.4).
const DISTANCE_SCALE_MM: f64 = 400.0;
/// The hidden marker's own weight in the components (Gløersen & Federolf's 0.02): small, so
/// the components describe the predictors and the marker follows them (principal component
/// regression); at 1 it pulls the components towards itself and erred 7.9 / 20.9 mm against
/// 5.3 / 14.3 there.
const TARGET_WEIGHT: f64 = 0.02;
/// The model's offset from the measurement on this many frames at each end of the gap is
/// carried into the gap, blended linearly from one end to the other (on the same design:
/// 5.3 / 14.3 mm without, 5.2 / 11.8 with).
const EDGE_FRAMES: usize = 5;

/// The estimator's values for the samples of a recording that have none: per marker, the
/// gaps it offered values for (an hour's gaps, not an hour's samples: a dense frames x
/// markers array held 16 bytes per sample, 0.9 GB for an hour of the suit).
#[derive(Clone, Debug, Default)]
pub struct Candidates {
    /// Per marker, its gaps' values in frame order.
    runs: Vec<Vec<CandidateRun>>,
}

/// One gap's values.
#[derive(Clone, Debug)]
struct CandidateRun {
    /// The gap's first frame.
    start: usize,
    /// How well the gap's model predicted the marker on the training frames nearest the gap
    /// that it learned without (mean distance, mm): the gap's own measure of difficulty,
    /// which the expected-error pass scales to an expected error.
    held_out_mm: f32,
    /// One value per frame of the gap.
    values: Vec<[f32; 3]>,
}

impl Candidates {
    /// The value offered for marker `m` at frame `f` and its gap's held-out error, if any.
    pub fn at(&self, f: usize, m: usize) -> Option<([f32; 3], f32)> {
        let runs = self.runs.get(m)?;
        let i = runs.partition_point(|r| r.start <= f).checked_sub(1)?;
        let r = &runs[i];
        let v = *r.values.get(f - r.start)?;
        v[0].is_finite().then_some((v, r.held_out_mm))
    }

    /// Candidates of one gap only: `values` for marker `m` from frame `start` (for tests).
    #[cfg(test)]
    pub(crate) fn one_gap(m: usize, start: usize, values: Vec<[f32; 3]>, held_out_mm: f32) -> Self {
        let mut runs = vec![Vec::new(); m + 1];
        runs[m].push(CandidateRun {
            start,
            held_out_mm,
            values,
        });
        Candidates { runs }
    }

    /// Every value offered, with its frame and marker, to change in place.
    pub fn values_mut(&mut self) -> impl Iterator<Item = (usize, usize, &mut [f32; 3])> {
        self.runs.iter_mut().enumerate().flat_map(|(m, runs)| {
            runs.iter_mut().flat_map(move |r| {
                let start = r.start;
                r.values
                    .iter_mut()
                    .enumerate()
                    .map(move |(i, v)| (start + i, m, v))
            })
        })
    }
}

/// Candidate values for every sample of `rec` that has none.
pub fn candidates(rec: &Recording, opts: &GpcaOptions<'_>) -> Candidates {
    candidates_where(rec, opts, &|_, _| true)
}

/// [`candidates`] for the gaps `wanted(m, (a, b))` asks for only (marker m missing in frames
/// a..b): each gap's values depend on the recording and the gap alone, so those of the gaps
/// asked for are the same as in [`candidates`], and the others have none.
pub fn candidates_where(
    rec: &Recording,
    opts: &GpcaOptions<'_>,
    wanted: &(dyn Fn(usize, (usize, usize)) -> bool + Sync),
) -> Candidates {
    candidates_for(rec, opts, &offered_gaps(rec, opts, wanted))
}

/// The gaps [`candidates_where`] computes values for, per marker (frames a..b, in frame
/// order): those `wanted` asks for, of `opts.min_gap_s` or more, not the whole recording.
pub fn offered_gaps(
    rec: &Recording,
    opts: &GpcaOptions<'_>,
    wanted: &(dyn Fn(usize, (usize, usize)) -> bool + Sync),
) -> Vec<Vec<(usize, usize)>> {
    use rayon::prelude::*;
    let frames = rec.frames();
    let n = opts.markers.min(rec.markers());
    (0..n)
        .into_par_iter()
        .map(|m| {
            runs_of(rec, MarkerIndex(m))
                .into_iter()
                .filter(|&(a, b)| {
                    let len = b - a;
                    (len as f64) >= opts.min_gap_s * rec.rate_hz()
                        && len != frames
                        && wanted(m, (a, b))
                })
                .collect()
        })
        .collect()
}

/// Candidate values for the gaps `gaps` (per marker, as [`offered_gaps`] lists them).
pub fn candidates_for(
    rec: &Recording,
    opts: &GpcaOptions<'_>,
    gaps: &[Vec<(usize, usize)>],
) -> Candidates {
    use rayon::prelude::*;
    let runs: Vec<Vec<CandidateRun>> = gaps
        .par_iter()
        .enumerate()
        .map(|(m, gaps)| {
            gaps.iter()
                .filter_map(|&gap| {
                    let (values, held) = fill_gap(rec, m, gap, opts)?;
                    Some(CandidateRun {
                        start: gap.0,
                        held_out_mm: held as f32,
                        values,
                    })
                })
                .collect()
        })
        .collect();
    Candidates { runs }
}

/// The model's values of marker `m` over `gap` and its mean error on the held-out training
/// frames, mm (None where no model could be learned).
///
/// The predictors are the markers seen throughout the gap. Where fewer than
/// [`FULL_SHARE`] of the others (or than [`MIN_PREDICTORS`]) are (a long gap in a crowded
/// occlusion pattern: CMU 135_02's forearm, hidden 8.4 s under the OptiTrack walk's
/// occlusions, had two), each frame is predicted from
/// the markers of [`PARTIAL_SHARE`] of the gap's frames that are seen in it, by a model learned
/// for that set; the per-frame estimates are then low-passed at [`PARTIAL_SMOOTH_HZ`] (a set
/// that changes changes the model) and blended onto the measured ends, as the non-rigid
/// stages blend theirs.
fn fill_gap(
    rec: &Recording,
    m: usize,
    gap: (usize, usize),
    opts: &GpcaOptions<'_>,
) -> Option<(Vec<[f32; 3]>, f64)> {
    let (a, b) = gap;
    let n = opts.markers.min(rec.markers());
    let seen = |f: usize, k: usize| rec.is_valid(f, MarkerIndex(k));
    let predictors: Vec<usize> = (0..n)
        .filter(|&k| k != m && (a..b).all(|f| seen(f, k)))
        .collect();
    if predictors.len() >= MIN_PREDICTORS
        && predictors.len() as f64 >= FULL_SHARE * n.saturating_sub(1) as f64
    {
        let learned = Learned::new(rec, m, gap, &predictors, opts)?;
        return learned.fill(rec, m, gap);
    }
    // Markers seen in most of the gap, and per frame those of them seen there.
    let often: Vec<usize> = (0..n)
        .filter(|&k| {
            k != m
                && (a..b).filter(|&f| seen(f, k)).count() as f64 >= PARTIAL_SHARE * (b - a) as f64
        })
        .collect();
    let set_at =
        |f: usize| -> Vec<usize> { often.iter().copied().filter(|&k| seen(f, k)).collect() };
    let mut models: std::collections::HashMap<Vec<usize>, Option<Learned>> =
        std::collections::HashMap::new();
    let frames: Vec<usize> = a
        .checked_sub(1)
        .into_iter()
        .chain(a..b)
        .chain((b < rec.frames()).then_some(b))
        .collect();
    // Per frame, the model of its set (learned once per set): the estimate, and for the
    // frames inside the gap its held-out error, the gap's difficulty (their mean).
    let mut estimates: std::collections::HashMap<usize, Point3<f64>> =
        std::collections::HashMap::new();
    let mut held_sum = 0.0;
    for &f in &frames {
        let set = set_at(f);
        let inside = (a..b).contains(&f);
        let learned = if set.len() < MIN_PREDICTORS {
            None
        } else {
            models
                .entry(set)
                .or_insert_with_key(|set| Learned::new(rec, m, gap, set, opts))
                .as_ref()
        };
        match learned {
            Some(l) => {
                let q = l.predict_at(rec, f);
                estimates.insert(f, Point3::new(q[0], q[1], q[2]));
                if inside {
                    held_sum += l.held_out_mm;
                }
            }
            None if inside => return None,
            None => {}
        }
    }
    let estimate = |f: usize| estimates.get(&f).copied();
    let fill = fill_run(rec, MarkerIndex(m), gap, &estimate, PARTIAL_SMOOTH_HZ);
    let out: Option<Vec<[f32; 3]>> = fill
        .into_iter()
        .map(|p| {
            let p = p?;
            let q = [p.x as f32, p.y as f32, p.z as f32];
            q.iter().all(|v| v.is_finite()).then_some(q)
        })
        .collect();
    Some((out?, held_sum / (b - a) as f64))
}

/// A gap is predicted from the markers seen throughout it if they are at least this share of
/// the others; else frame by frame (pipeline scenario, CMU 135_02 / HDM05 bd / mm / demo,
/// mean absolute error per coordinate: frame by frame only below three markers 7.34 / 1.84 /
/// 3.96 / 3.15 mm, below ten 7.07 / 1.63 / 2.99 / 2.67, below twenty 7.08 / 1.63 / 2.75 / 2.60,
/// always 7.11 / 1.61 / 2.67 / 2.64 with the demo's rigid median 1.30 -> 1.50 mm; a few
/// predictors far from the marker say less than many that each frame has).
const FULL_SHARE: f64 = 0.5;
/// A gap's predictors may be the markers seen in at least this share of its frames (each
/// frame then uses those of them it has).
const PARTIAL_SHARE: f64 = 0.5;
/// Per-frame estimates from changing predictor sets are low-passed at this, Hz (the non-rigid
/// stages' default).
const PARTIAL_SMOOTH_HZ: f64 = 10.0;

/// A gap's model for one set of predictors: how to build its rows and what it predicts.
struct Learned {
    predictors: Vec<usize>,
    anchor: Option<Anchor>,
    model: Model,
    with: Prediction,
    held_out_mm: f64,
}

impl Learned {
    /// Learns the model of marker `m` from `predictors` on the frames near `gap` where all of
    /// them and m are seen (None: too few such frames, or no model).
    fn new(
        rec: &Recording,
        m: usize,
        gap: (usize, usize),
        predictors: &[usize],
        opts: &GpcaOptions<'_>,
    ) -> Option<Learned> {
        let (a, b) = gap;
        let seen = |f: usize, k: usize| rec.is_valid(f, MarkerIndex(k));
        let w = (opts.window_s * rec.rate_hz()).round() as usize;
        let lo = a.saturating_sub(w);
        let hi = (b + w).min(rec.frames());
        let usable: Vec<usize> = (lo..a)
            .chain(b..hi)
            .filter(|&f| seen(f, m) && predictors.iter().all(|&k| seen(f, k)))
            .collect();
        if usable.len() < MIN_TRAIN {
            return None;
        }
        // Every `step`-th frame of the recording, not of the usable ones: a sample removed
        // elsewhere in the window (an LED jump two seconds away) leaves the grid, and so the
        // model, as it was (counted along the usable frames, it shifted every training frame
        // after it, and CMU 135_02's wrist hidden 3 s erred 13 or 20 mm per coordinate by
        // whether two samples 150 frames before the gap were removed).
        let step = usable.len().div_ceil(MAX_TRAIN);
        let mut train: Vec<usize> = usable.iter().copied().filter(|f| f % step == 0).collect();
        if train.len() < MIN_TRAIN {
            // (An occlusion pattern in step with the grid.)
            train = usable.iter().step_by(step).copied().collect();
        }
        // The training frames' predictors and m, read once for every frame tried below:
        // training frame i's marker k is `points[i * slots + slot[k]]`.
        let slots = predictors.len() + 1;
        let mut slot = vec![usize::MAX; rec.markers()];
        for (j, &k) in predictors.iter().chain([m].iter()).enumerate() {
            slot[k] = j;
        }
        let points: Vec<[f64; 3]> = train
            .iter()
            .flat_map(|&f| {
                predictors
                    .iter()
                    .copied()
                    .chain(std::iter::once(m))
                    .map(move |k| position_of(rec, f, k))
            })
            .collect();
        let p = |i: usize, k: usize| points[i * slots + slot[k]];
        // Weights: a predictor's by its median distance to m over the training frames.
        let dist: Vec<f64> = predictors
            .iter()
            .map(|&k| {
                let mut d: Vec<f64> = (0..train.len())
                    .map(|i| {
                        let (x, y) = (p(i, k), p(i, m));
                        ((x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2) + (x[2] - y[2]).powi(2))
                            .sqrt()
                    })
                    .collect();
                let mid = d.len() / 2;
                *d.select_nth_unstable_by(mid, f64::total_cmp).1
            })
            .collect();
        let cols = 3 * predictors.len() + 3;
        let weight: Vec<f64> = (0..cols)
            .map(|j| match j / 3 {
                i if i < predictors.len() => (-(dist[i] / DISTANCE_SCALE_MM).powi(2) / 2.0).exp(),
                _ => TARGET_WEIGHT,
            })
            .collect();
        let known = 3 * predictors.len();
        // How many components: the count that best predicts m on the training frames nearest
        // the gap when the model learns without them (too few miss the posture, too many fit
        // the noise: on CMU 135_02 the error ran from 20 mm at 99 % of the variance to 7 mm at
        // 99.99 % and back to 14 mm at 99.999 %).
        let mut by_distance: Vec<usize> = (0..train.len()).collect();
        let gap_distance = |f: usize| if f < a { a - f } else { f + 1 - b };
        by_distance.sort_by_key(|&i| gap_distance(train[i]));
        // The `n` training frames nearest the gap, as a mask over `train`.
        let nearest_n = |n: usize| {
            let mut held = vec![false; train.len()];
            for &i in &by_distance[..n.min(train.len())] {
                held[i] = true;
            }
            held
        };
        let near = nearest_n((train.len() / 5).clamp(MIN_TRAIN / 2, 300));
        // The gap's difficulty is measured on the nearest of them: how the model does on the
        // poses right beside the gap, not over the whole held-out stretch (CMU 135_02 / HDM05 bd
        // / mm in the pipeline scenario: expected within 1.5x of actual in 61 / 79 / 68 % of the
        // marker x length classes, 59 / 77 / 66 before; choosing the component count on this
        // smaller set too made the fills worse: CMU's rigid median 4.07 -> 4.52 mm).
        // (A tenth clamped to 30..120 is never more than the fifth clamped to 30..300 above.)
        let nearest = nearest_n((train.len() / 10).clamp(MIN_TRAIN / 2, 120));
        // The model's frame: the predictors' centroid, or a local frame (see [`Anchor`]),
        // whichever predicts m best on the held-out frames nearest the gap.
        // (The nearest are among the held-out: both take the first frames by distance.)
        debug_assert!(near.iter().zip(&nearest).all(|(n, e)| *n || !*e));
        let probe_in = |anchor: Option<Anchor>| {
            // The training frames' rows in the anchor's frame, row after row (`cols` values
            // each, in training order): the held-out ones (`near`) and the others apart, and
            // which of the held-out rows are the nearest.
            let held_n = near.iter().filter(|&&h| h).count();
            let mut fit_data = Vec::with_capacity(cols * (train.len() - held_n));
            let mut held_data = Vec::with_capacity(cols * held_n);
            let mut nearest_at = Vec::new();
            for i in 0..train.len() {
                let at = |k: usize| p(i, k);
                let world_from_local = world_from_local(&at, predictors, anchor.as_ref());
                let out = if near[i] {
                    if nearest[i] {
                        nearest_at.push(held_data.len() / cols);
                    }
                    &mut held_data
                } else {
                    &mut fit_data
                };
                push_row(&at, predictors, &world_from_local, Some(m), out);
            }
            let held_rows: Vec<&[f64]> = held_data.chunks_exact(cols).collect();
            let nearest_rows: Vec<&[f64]> = nearest_at.iter().map(|&i| held_rows[i]).collect();
            let (fit_sums, held_sums) = (Sums::of(&fit_data, cols), Sums::of(&held_data, cols));
            let probe = Model::fit(&fit_sums, &weight, known)?;
            // Each row's predictors standardised once, for every count tried.
            let error_sum = |with: &Prediction, rows: &[&[f64]], z: &[Vec<f64>]| -> f64 {
                rows.iter()
                    .zip(z)
                    .map(|(r, z)| {
                        let q = with.predict_standardised(&probe, z);
                        (0..3)
                            .map(|i| (q[i] - r[known + i]).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .sum()
            };
            let standardised = |rows: &[&[f64]]| -> Vec<Vec<f64>> {
                rows.iter().map(|r| probe.standardise(r)).collect()
            };
            let held_z = standardised(&held_rows);
            let (best, held_sum) = probe
                .counts()
                .into_iter()
                .filter_map(|n| {
                    let e = error_sum(&probe.with(n)?, &held_rows, &held_z);
                    e.is_finite().then_some((n, e))
                })
                .min_by(|x, y| x.1.total_cmp(&y.1))?;
            let held_out_mm = error_sum(
                &probe.with(best)?,
                &nearest_rows,
                &standardised(&nearest_rows),
            ) / nearest_rows.len().max(1) as f64;
            Some((
                held_sum,
                anchor,
                fit_sums.plus(&held_sums),
                best,
                held_out_mm,
            ))
        };
        let (_, anchor, all_sums, best, held_out_mm) =
            Anchor::options(rec, m, predictors, &dist, opts, &train, gap)
                .into_iter()
                .filter_map(probe_in)
                .min_by(|x, y| x.0.total_cmp(&y.0))?;
        let model = Model::fit(&all_sums, &weight, known)?;
        let with = model.with(best)?;
        Some(Learned {
            predictors: predictors.to_vec(),
            anchor,
            model,
            with,
            held_out_mm,
        })
    }

    /// The model's m at frame `f` (every predictor seen there).
    fn predict_at(&self, rec: &Recording, f: usize) -> [f64; 3] {
        let at = at_frame(rec, f);
        let world_from_local = world_from_local(&at, &self.predictors, self.anchor.as_ref());
        let q = self.with.predict(
            &self.model,
            &row_at(&at, &self.predictors, &world_from_local, None),
        );
        let q = world_from_local * Point3::new(q[0], q[1], q[2]);
        [q.x, q.y, q.z]
    }

    /// The fill of `gap` (every predictor seen throughout it), with the model's offset from
    /// the measurement just outside it blended in across it.
    fn fill(&self, rec: &Recording, m: usize, gap: (usize, usize)) -> Option<(Vec<[f32; 3]>, f64)> {
        let (a, b) = gap;
        let seen = |f: usize, k: usize| rec.is_valid(f, MarkerIndex(k));
        let mut out = Vec::with_capacity(b - a);
        // The model's offset from the measurement just outside the gap: the median over up to
        // EDGE_FRAMES frames on each side where m and every predictor are seen.
        let offset = |frames: &mut dyn Iterator<Item = usize>| -> Option<[f64; 3]> {
            let mut d: [Vec<f64>; 3] = Default::default();
            for f in frames.take(EDGE_FRAMES) {
                if !(seen(f, m) && self.predictors.iter().all(|&j| seen(f, j))) {
                    break;
                }
                let (q, t) = (self.predict_at(rec, f), position_of(rec, f, m));
                for i in 0..3 {
                    d[i].push(t[i] - q[i]);
                }
            }
            let [x, y, z] = d.each_mut().map(|v| median(v));
            Some([x?, y?, z?])
        };
        let before = offset(&mut (0..a).rev());
        let after = offset(&mut (b..rec.frames()));
        let (o0, o1) = match (before, after) {
            (Some(x), Some(y)) => (x, y),
            (Some(x), None) => (x, x),
            (None, Some(y)) => (y, y),
            (None, None) => ([0.0; 3], [0.0; 3]),
        };
        for f in a..b {
            let q = self.predict_at(rec, f);
            let t = (f - a) as f64 / (b - a).max(1) as f64;
            let q: [f32; 3] =
                std::array::from_fn(|i| (q[i] + (1.0 - t) * o0[i] + t * o1[i]) as f32);
            if q.iter().any(|v| !v.is_finite()) {
                return None;
            }
            out.push(q);
        }
        Some((out, self.held_out_mm))
    }
}

fn position_of(rec: &Recording, f: usize, k: usize) -> [f64; 3] {
    rec.position_mm(f, MarkerIndex(k))
        .map_or([f64::NAN; 3], |v| [v[0] as f64, v[1] as f64, v[2] as f64])
}

/// The predictors' centroid in a frame whose markers `at` gives.
fn centroid_of(at: &impl Fn(usize) -> [f64; 3], predictors: &[usize]) -> [f64; 3] {
    let mut c = [0.0; 3];
    for &k in predictors {
        let q = at(k);
        for i in 0..3 {
            c[i] += q[i];
        }
    }
    c.map(|v| v / predictors.len() as f64)
}

/// The frame a gap's model works in: that of a rigid body whose markers are among the
/// predictors, or of the few predictors nearest the hidden marker. In world coordinates
/// relative to the centroid, a subject who turns makes the whole configuration rotate, which
/// a linear model can only approximate; in the body's frame only the posture is left. On CMU 135_02 (every marker a skin marker), a ridge regression of
/// one marker on all the others, trained on frames more than 5 s away, erred (median / p90
/// mm) 9.0 / 21.0 -> 5.0 / 13.4 for the pelvis marker RFWT in the pelvis' frame, 12.0 / 26.7
/// -> 7.0 / 17.0 for LMT5 in the left foot's, 9.3 / 20.5 -> 6.1 / 10.4 for the knee RKNE in
/// the pelvis' and 12.2 / 19.7 -> 8.2 / 17.6 for the elbow LELB in the torso's; in the frame
/// of the three markers nearest it, the forearm LFRM 20.5 / 38.8 -> 5.8 / 15.7, the shin RSHN
/// 8.4 / 12.5 -> 4.2 / 7.0, the wrist RWRA 54.8 / 113.9 -> 18.8 / 38.8.
struct Anchor {
    /// The markers that define the frame (all of them predictors).
    markers: Vec<usize>,
    /// Their positions at the training frame nearest the gap: the frame's definition.
    template: Vec<Point3<f64>>,
}

/// Besides bodies, the frames of this many predictors nearest the hidden marker are tried.
const NEAREST_ANCHORS: [usize; 2] = [3, 4];

/// A body needs this much spread off the line through its seen markers to define a frame, mm
/// (see [`super::rigid::spread_mm`]).
const MIN_ANCHOR_SPREAD_MM: f64 = 10.0;

impl Anchor {
    /// The frames worth trying for marker `m`'s model: the predictors' centroid (None), the
    /// frame of m's own body where at least three of its other markers are predictors, that
    /// of the other body with three predictors whose centroid is nearest m over the training
    /// frames, and those of the three and the four predictors nearest m (`dist`: each
    /// predictor's median distance to m), each set once. A frame suits what moves with it (a
    /// skin marker of a pelvis in the pelvis' frame, a forearm in that of the elbow and wrist
    /// markers), not what hangs from it (the forearm in the hand's frame erred more than the
    /// centroid's on CMU 135_02), so the gap's held-out frames choose.
    fn options(
        rec: &Recording,
        m: usize,
        predictors: &[usize],
        dist: &[f64],
        opts: &GpcaOptions<'_>,
        train: &[usize],
        gap: (usize, usize),
    ) -> Vec<Option<Anchor>> {
        let (a, b) = gap;
        let bodies = opts.bodies;
        let mut out = vec![None];
        if !opts.local_frames {
            return out;
        }
        let Some(&reference) = train
            .iter()
            .min_by_key(|&&f| if f < a { a - f } else { f + 1 - b })
        else {
            return out;
        };
        let point = |f: usize, k: usize| {
            let q = position_of(rec, f, k);
            Point3::new(q[0], q[1], q[2])
        };
        let anchor_of = |body: &Vec<usize>| {
            let markers: Vec<usize> = body
                .iter()
                .copied()
                .filter(|k| predictors.contains(k))
                .collect();
            let template: Vec<Point3<f64>> = markers.iter().map(|&k| point(reference, k)).collect();
            (markers.len() >= 3 && super::rigid::spread_mm(&template) >= MIN_ANCHOR_SPREAD_MM)
                .then_some(Anchor { markers, template })
        };
        let distance = |anchor: &Anchor| {
            let mut d: Vec<f64> = train
                .iter()
                .step_by(train.len().div_ceil(100).max(1))
                .map(|&f| {
                    let c = anchor
                        .markers
                        .iter()
                        .fold(nalgebra::Vector3::zeros(), |s, &k| s + point(f, k).coords)
                        / anchor.markers.len() as f64;
                    (point(f, m).coords - c).norm()
                })
                .collect();
            d.sort_by(f64::total_cmp);
            d[d.len() / 2]
        };
        let mut push = |anchor: Option<Anchor>| {
            let Some(anchor) = anchor else { return };
            let mut set = anchor.markers.clone();
            set.sort_unstable();
            let known = out.iter().flatten().any(|other| {
                let mut o = other.markers.clone();
                o.sort_unstable();
                o == set
            });
            if !known {
                out.push(Some(anchor));
            }
        };
        if let Some(own) = bodies.iter().find(|body| body.contains(&m)) {
            push(anchor_of(own));
        }
        let nearest_body = bodies
            .iter()
            .filter(|body| !body.contains(&m))
            .filter_map(anchor_of)
            .map(|anchor| (distance(&anchor), anchor))
            .min_by(|x, y| x.0.total_cmp(&y.0));
        push(nearest_body.map(|(_, anchor)| anchor));
        // The nearest three and four predictors, a body or not (LWPCA's locality in space).
        let mut by_distance: Vec<usize> = (0..predictors.len()).collect();
        by_distance.sort_by(|&x, &y| dist[x].total_cmp(&dist[y]));
        for k in NEAREST_ANCHORS {
            if by_distance.len() >= k {
                let nearest: Vec<usize> = by_distance[..k].iter().map(|&i| predictors[i]).collect();
                push(anchor_of(&nearest));
            }
        }
        out
    }
}

/// The markers of frame `f` of `rec`, as [`world_from_local`] and [`row_at`] take them:
/// marker k's position (mm, NaN where missing).
fn at_frame(rec: &Recording, f: usize) -> impl Fn(usize) -> [f64; 3] + '_ {
    move |k| position_of(rec, f, k)
}

/// The transform from the model's coordinates to the world in a frame whose markers `at`
/// gives: the rigid fit of the anchor's template onto its markers there, or else a shift to
/// the predictors' centroid.
fn world_from_local(
    at: &impl Fn(usize) -> [f64; 3],
    predictors: &[usize],
    anchor: Option<&Anchor>,
) -> nalgebra::Isometry3<f64> {
    let shift = || {
        let c = centroid_of(at, predictors);
        nalgebra::Isometry3::translation(c[0], c[1], c[2])
    };
    let Some(anchor) = anchor else {
        return shift();
    };
    let world: Vec<Point3<f64>> = anchor
        .markers
        .iter()
        .map(|&k| {
            let q = at(k);
            Point3::new(q[0], q[1], q[2])
        })
        .collect();
    super::rigid::fit_rigid(&anchor.template, &world).map_or_else(shift, |fit| fit.world_from_body)
}

/// A model row in a frame whose markers `at` gives, whose model frame is `world_from_local`
/// there: the predictors' coordinates, then (with a target) the target's, all in the model's
/// frame.
fn row_at(
    at: &impl Fn(usize) -> [f64; 3],
    predictors: &[usize],
    world_from_local: &nalgebra::Isometry3<f64>,
    target: Option<usize>,
) -> Vec<f64> {
    let mut r = Vec::with_capacity(3 * predictors.len() + 3);
    push_row(at, predictors, world_from_local, target, &mut r);
    r
}

/// [`row_at`] appended to `out`.
fn push_row(
    at: &impl Fn(usize) -> [f64; 3],
    predictors: &[usize],
    world_from_local: &nalgebra::Isometry3<f64>,
    target: Option<usize>,
    out: &mut Vec<f64>,
) {
    let to_local = world_from_local.inverse();
    for &k in predictors.iter().chain(target.as_ref()) {
        let q = at(k);
        let q = to_local * Point3::new(q[0], q[1], q[2]);
        out.extend([q.x, q.y, q.z]);
    }
}

/// The sums a model is fitted from: a set of rows' count, column sums and scatter (the sum
/// of each row's outer product with itself). Sums of disjoint row sets add, so a model fitted
/// without some rows and one fitted with all of them come from one pass over the rows.
#[derive(Clone)]
struct Sums {
    n: usize,
    sum: DVector<f64>,
    scatter: DMatrix<f64>,
}

impl Sums {
    /// The sums of the rows of `data`, `cols` values to a row, one row after another.
    fn of(data: &[f64], cols: usize) -> Sums {
        // Column-major with one column per row: the rows as they lie.
        let xt = DMatrix::from_column_slice(cols, data.len() / cols, data);
        // Each column's sum, adding the rows in order (as a sum along the matrix's row
        // would, read in the order the rows lie).
        let mut sum = vec![0.0; cols];
        for row in data.chunks_exact(cols) {
            for (s, x) in sum.iter_mut().zip(row) {
                *s += x;
            }
        }
        Sums {
            n: xt.ncols(),
            sum: DVector::from_vec(sum),
            scatter: &xt * xt.transpose(),
        }
    }

    fn plus(&self, other: &Sums) -> Sums {
        Sums {
            n: self.n + other.n,
            sum: &self.sum + &other.sum,
            scatter: &self.scatter + &other.scatter,
        }
    }
}

/// The ridge on the least-squares scores of the components from the predictors (a little,
/// for components the predictors hardly see).
const SCORES_RIDGE: f64 = 1e-6;

/// A principal-component model of standardised, weighted rows (the predictors' `known`
/// coordinates, then the target's three).
struct Model {
    mean: Vec<f64>,
    sd: Vec<f64>,
    weight: Vec<f64>,
    known: usize,
    /// Eigenvalues, largest first, and their eigenvectors as columns.
    values: Vec<f64>,
    vectors: DMatrix<f64>,
}

impl Model {
    fn fit(sums: &Sums, weight: &[f64], known: usize) -> Option<Model> {
        let cols = weight.len();
        if sums.n < MIN_TRAIN / 2 {
            return None;
        }
        let nt = sums.n as f64;
        let mean: Vec<f64> = (0..cols).map(|j| sums.sum[j] / nt).collect();
        // The covariance of the raw columns, then of the standardised, weighted ones.
        let cov = |i: usize, j: usize| sums.scatter[(i, j)] / nt - mean[i] * mean[j];
        let sd: Vec<f64> = (0..cols)
            .map(|j| cov(j, j).max(0.0).sqrt().max(1.0))
            .collect();
        let scale: Vec<f64> = (0..cols).map(|j| weight[j] / sd[j]).collect();
        let z = DMatrix::from_fn(cols, cols, |i, j| cov(i, j) * scale[i] * scale[j]);
        let eig = z.symmetric_eigen();
        let mut order: Vec<usize> = (0..cols).collect();
        order.sort_by(|&i, &j| eig.eigenvalues[j].total_cmp(&eig.eigenvalues[i]));
        let values: Vec<f64> = order.iter().map(|&i| eig.eigenvalues[i].max(0.0)).collect();
        if values.iter().sum::<f64>().partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return None;
        }
        let vectors = DMatrix::from_fn(cols, cols, |r, c| eig.eigenvectors[(r, order[c])]);
        Some(Model {
            mean,
            sd,
            weight: weight.to_vec(),
            known,
            values,
            vectors,
        })
    }

    /// A row's predictors standardised and weighted, as the components see them.
    fn standardise(&self, row: &[f64]) -> Vec<f64> {
        row[..self.known]
            .iter()
            .enumerate()
            .map(|(j, x)| (x - self.mean[j]) / self.sd[j] * self.weight[j])
            .collect()
    }

    /// The component counts worth trying: those that reach these shares of the variance.
    fn counts(&self) -> Vec<usize> {
        let total: f64 = self.values.iter().sum();
        let mut out: Vec<usize> = [0.9, 0.99, 0.995, 0.999, 0.9995, 0.9999, 0.99995, 0.99999]
            .iter()
            .map(|&share| {
                let mut acc = 0.0;
                let n = self
                    .values
                    .iter()
                    .position(|v| {
                        acc += v;
                        acc >= share * total
                    })
                    .map_or(self.values.len(), |i| i + 1);
                n.min(self.known)
            })
            .collect();
        out.dedup();
        out
    }

    /// The prediction with `n` components: the least-squares scores from the predictors
    /// (ridge [`SCORES_RIDGE`]), folded into one linear map from the predictors'
    /// standardised, weighted coordinates to the target's.
    ///
    /// With A the first n eigenvectors' predictor rows and B their target rows (3 x n), the
    /// map is B (A'A + rI)^-1 A'. The eigenvectors are orthonormal, so A'A = I - B'B, and
    /// (push-through) B ((1 + r)I - B'B)^-1 = ((1 + r)I - BB')^-1 B: the n x n system is a
    /// 3 x 3 one. (The n x n Cholesky per component count was a fifth of the candidate's
    /// time.)
    fn with(&self, n: usize) -> Option<Prediction> {
        let v = self.vectors.columns(0, n);
        let a = v.rows(0, self.known);
        let b = v.rows(self.known, 3);
        let system = DMatrix::identity(3, 3) * (1.0 + SCORES_RIDGE) - b * b.transpose();
        Some(Prediction {
            map: system.cholesky()?.solve(&(b * a.transpose())),
        })
    }
}

struct Prediction {
    /// 3 x known: the target's standardised, weighted coordinates from the predictors'.
    map: DMatrix<f64>,
}

impl Prediction {
    /// The target's coordinates (in the model's frame) from a row's predictors.
    fn predict(&self, m: &Model, row: &[f64]) -> [f64; 3] {
        self.predict_standardised(m, &m.standardise(row))
    }

    /// [`Prediction::predict`] from the row's predictors as [`Model::standardise`] gives
    /// them (once for a row that every component count predicts).
    fn predict_standardised(&self, m: &Model, z: &[f64]) -> [f64; 3] {
        let k = m.known;
        let mut zm = [0.0; 3];
        // (The map is column-major: column j, the three outputs' weights of predictor j.)
        for (column, z) in self.map.as_slice().chunks_exact(3).zip(&z[..k]) {
            for (out, w) in zm.iter_mut().zip(column) {
                *out += w * z;
            }
        }
        std::array::from_fn(|i| {
            let j = k + i;
            zm[i] / m.weight[j] * m.sd[j] + m.mean[j]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 20 s demo's ground truth (seed 3).
    fn demo20() -> Recording {
        crate::demo::truth(20.0, 3)
    }

    /// The distances of the candidate's values of `m` over `frames` from the truth, sorted
    /// (every frame must have one).
    fn sorted_errors_mm(
        c: &Candidates,
        truth: &Recording,
        m: MarkerIndex,
        frames: std::ops::Range<usize>,
    ) -> Vec<f64> {
        let mut e: Vec<f64> = frames
            .map(|f| {
                let (p, _) = c.at(f, m.0).expect("a value in every frame of the gap");
                let t = truth.position_mm(f, m).unwrap();
                (0..3)
                    .map(|i| (p[i] as f64 - t[i] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        e.sort_by(f64::total_cmp);
        e
    }

    #[test]
    fn a_long_gap_with_no_marker_seen_throughout_is_filled_frame_by_frame() {
        let truth = &demo20();
        // The right elbow hidden for 2 s while every other marker flickers: each is hidden
        // for 0.1 s in every 0.8 s, staggered, so no marker is seen throughout the gap but
        // every frame has most of them.
        let m = MarkerIndex(12);
        let mut obs = truth.clone();
        let (a, b) = (4800, 5760);
        for f in a..b {
            obs.set_missing(f, m);
            for k in (0..32).filter(|&k| k != m.0) {
                if (f + 37 * k) % 384 < 48 {
                    obs.set_missing(f, MarkerIndex(k));
                }
            }
        }
        assert!((0..32).all(|k| k == m.0 || (a..b).any(|f| !obs.is_valid(f, MarkerIndex(k)))));
        let opts = GpcaOptions {
            window_s: 10.0,
            min_gap_s: 0.1,
            markers: 32,
            bodies: &[],
            local_frames: true,
        };
        let c = candidates(&obs, &opts);
        let e = sorted_errors_mm(&c, truth, m, a..b);
        // (5.2 mm median, 8.5 mm p90 here.)
        assert!(e[e.len() / 2] < 10.0, "median {} mm", e[e.len() / 2]);
        // Blended onto the measurement at the gap's ends.
        let p = c.at(a, m.0).unwrap().0;
        let t = truth.position_mm(a - 1, m).unwrap();
        let d = (0..3).map(|i| (p[i] - t[i]).powi(2)).sum::<f32>().sqrt();
        assert!(d < 15.0, "{d} mm from the last measurement");
        // With fewer than three markers in a frame, nothing is offered for the gap.
        let mut bare = obs.clone();
        for k in (0..32).filter(|&k| k != m.0) {
            bare.set_missing(5000, MarkerIndex(k));
        }
        let c = candidates(&bare, &opts);
        assert!(c.at(a, m.0).is_none());
    }

    #[test]
    fn the_gaps_asked_for_get_the_values_they_get_among_all() {
        let truth = &demo20();
        let mut obs = truth.clone();
        // Gaps of three markers, some overlapping.
        for (m, a, b) in [
            (12, 4800, 5280),
            (12, 7000, 7400),
            (3, 5000, 5600),
            (20, 2000, 2500),
        ] {
            for f in a..b {
                obs.set_missing(f, MarkerIndex(m));
            }
        }
        let opts = GpcaOptions {
            window_s: 5.0,
            min_gap_s: 0.1,
            markers: 32,
            bodies: &[],
            local_frames: true,
        };
        let all = candidates(&obs, &opts);
        let wanted = |m: usize, (a, _): (usize, usize)| (m == 12 && a == 7000) || m == 3;
        let some = candidates_where(&obs, &opts, &wanted);
        let mut offered = 0;
        for f in 0..obs.frames() {
            for m in 0..32 {
                let asked = (m == 12 && (7000..7400).contains(&f)) || m == 3;
                if asked {
                    let bits = |c: &Candidates| {
                        c.at(f, m).map(|(v, h)| (v.map(f32::to_bits), h.to_bits()))
                    };
                    assert_eq!(bits(&all), bits(&some));
                    offered += usize::from(some.at(f, m).is_some());
                } else {
                    assert!(some.at(f, m).is_none(), "{f} {m}");
                }
            }
        }
        assert_eq!(offered, 400 + 600, "both gaps asked for have values");
        assert!(all.at(4900, 12).is_some() && all.at(2100, 20).is_some());
    }

    #[test]
    fn a_hidden_marker_comes_back_from_the_others() {
        let truth = &demo20();
        // Hide the right elbow (marker 13) for a second where it was seen.
        let m = MarkerIndex(12);
        let mut obs = truth.clone();
        let (a, b) = (4800, 5280);
        for f in a..b {
            obs.set_missing(f, m);
        }
        let opts = GpcaOptions {
            window_s: 10.0,
            min_gap_s: 0.1,
            markers: 32,
            bodies: &[],
            local_frames: true,
        };
        let c = candidates(&obs, &opts);
        let e = sorted_errors_mm(&c, truth, m, a..b);
        assert!(e[e.len() / 2] < 20.0, "median {} mm", e[e.len() / 2]);
        // The model's offset at the gap's ends is blended in: the fill meets the measurement
        // there (0.1 mm here; the model alone is 2.0-2.6 mm off at these frames).
        for f in [a, b - 1] {
            let p = c.at(f, m.0).unwrap().0;
            let t = truth.position_mm(f, m).unwrap();
            let d = (0..3)
                .map(|i| (p[i] as f64 - t[i] as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(
                d < 0.5,
                "frame {f}: {d:.2} mm from the truth at the gap's end"
            );
        }
        // Nothing is offered where the recording has a value.
        assert!(c.at(100, 0).is_none());
        // Every offered value has its gap's held-out error, a few mm here.
        let (_, held) = c.at(a, m.0).unwrap();
        assert!(held > 0.0 && held < 20.0, "held-out {held} mm");
    }

    /// A subject of eight markers who walks in a circle, turning once every 12 s and
    /// rocking forward and back: a body of four (0..4; marker 3 off the plane of the other
    /// three, a skin marker that slides with the first swinging one) and four that swing
    /// below it.
    fn turning_subject() -> Recording {
        use nalgebra::{Rotation3, Vector3};
        let (rate_hz, frames) = (120.0, 4800);
        let tau = std::f64::consts::TAU;
        let mut positions = Vec::with_capacity(frames * 8);
        for f in 0..frames {
            let t = f as f64 / rate_hz;
            let heading = tau * t / 12.0;
            let world_from_body = Rotation3::from_axis_angle(&Vector3::z_axis(), heading)
                * Rotation3::from_axis_angle(&Vector3::y_axis(), 0.2 * (tau * t / 5.0).sin());
            let centre = Vector3::new(1000.0 * heading.cos(), 1000.0 * heading.sin(), 900.0);
            let swing = |k: f64| {
                Vector3::new(
                    200.0 + 50.0 * (tau * 0.7 * t + k).sin(),
                    if k < 2.0 { 150.0 } else { -150.0 },
                    -300.0 + 30.0 * (tau * 0.7 * t + k).cos(),
                )
            };
            let body = [
                Vector3::new(0.0, 0.0, 0.0),
                Vector3::new(100.0, 0.0, 0.0),
                Vector3::new(0.0, 80.0, 0.0),
                // A skin marker: it slides with the first swinging marker.
                Vector3::new(30.0, 30.0, 60.0)
                    + 0.3 * (swing(0.0) - Vector3::new(200.0, 150.0, -300.0)),
                swing(0.0),
                swing(1.0),
                swing(2.5),
                swing(4.0),
            ];
            for p in body {
                let q = centre + world_from_body * p;
                positions.push([q.x as f32, q.y as f32, q.z as f32]);
            }
        }
        let labels = (1..=8).map(|k| format!("M{k}")).collect();
        Recording::for_test(rate_hz, labels, positions)
    }

    #[test]
    fn a_body_marker_is_predicted_in_its_bodys_frame_where_that_predicts_best() {
        let truth = &turning_subject();
        // The body's off-plane marker hidden for 2 s while the subject turns.
        let m = MarkerIndex(3);
        let mut obs = truth.clone();
        let (a, b) = (2400, 2640);
        for f in a..b {
            obs.set_missing(f, m);
        }
        let errors = |bodies: &[Vec<usize>], local_frames: bool| {
            let opts = GpcaOptions {
                window_s: 10.0,
                min_gap_s: 0.1,
                markers: 8,
                bodies,
                local_frames,
            };
            let c = candidates(&obs, &opts);
            let e = sorted_errors_mm(&c, truth, m, a..b);
            (e[e.len() / 2], e[e.len() * 9 / 10])
        };
        let body = [vec![0, 1, 2, 3]];
        let (with_p50, with_p90) = errors(&body, true);
        let (without_p50, without_p90) = errors(&body, false);
        // In the body's frame the skin marker is a linear function of the others; in the
        // world's it is not (0.00 / 0.00 mm against 0.38 / 0.65 mm here).
        assert!(
            with_p90 < 0.05,
            "in the body's frame {with_p50} / {with_p90} mm"
        );
        assert!(
            without_p50 > 0.2,
            "relative to the centroid {without_p50} / {without_p90} mm"
        );
        // Without the body given, the frame of the three markers nearest it is the same.
        let (nearest_p50, _) = errors(&[], true);
        assert!(
            nearest_p50 < 0.05,
            "in the nearest three's frame {nearest_p50} mm"
        );
        // A frame that moves apart from the marker (here the swinging markers taken as a
        // "body") is tried and not taken where another predicts better.
        let (odd_p50, _) = errors(&[vec![4, 5, 6, 7]], true);
        assert!(
            odd_p50 < 0.05,
            "with the swinging markers as a body {odd_p50} mm"
        );
    }

    #[test]
    fn sums_of_disjoint_rows_add_up_to_those_of_all_rows() {
        // Three columns, five rows, one after another.
        let rows: Vec<f64> = (0..15).map(|i| ((i * 7) % 11) as f64 - 4.5).collect();
        let all = Sums::of(&rows, 3);
        let parts = Sums::of(&rows[..6], 3).plus(&Sums::of(&rows[6..], 3));
        assert_eq!((all.n, parts.n), (5, 5));
        for j in 0..3 {
            let column: f64 = rows.iter().skip(j).step_by(3).sum();
            assert!(
                (all.sum[j] - column).abs() < 1e-12,
                "column {j}: {}",
                all.sum[j]
            );
            assert!((parts.sum[j] - column).abs() < 1e-12);
            for k in 0..3 {
                let scatter: f64 = rows.chunks(3).map(|r| r[j] * r[k]).sum();
                assert!((all.scatter[(j, k)] - scatter).abs() < 1e-9);
                assert!((parts.scatter[(j, k)] - scatter).abs() < 1e-9);
            }
        }
    }
}
