//! Axis conventions and the up-axis detector.
//!
//! Recordings keep the source's coordinates unchanged; the up axis is remembered beside them
//! and used to draw the floor and to build body-fixed frames. It is never hard-coded: the
//! AudioMaze recordings changed their axis convention between recalibrations.

use super::index::MarkerIndex;
use super::recording::Recording;
use super::stats::median;
use serde::{Deserialize, Serialize};
use std::fmt;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    pub const ALL: [Axis; 3] = [Axis::X, Axis::Y, Axis::Z];

    pub fn index(self) -> usize {
        self as usize
    }
}

/// An axis with a direction: `+Z`, `-Y`, ...
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SignedAxis {
    pub axis: Axis,
    pub positive: bool,
}

impl SignedAxis {
    pub const PLUS_Z: SignedAxis = SignedAxis {
        axis: Axis::Z,
        positive: true,
    };
    pub const PLUS_Y: SignedAxis = SignedAxis {
        axis: Axis::Y,
        positive: true,
    };

    /// The unit vector of this axis.
    pub fn unit(self) -> [f64; 3] {
        let mut v = [0.0; 3];
        v[self.axis.index()] = if self.positive { 1.0 } else { -1.0 };
        v
    }

    pub fn parse(text: &str) -> Option<SignedAxis> {
        let t = text.trim().to_ascii_lowercase();
        let (positive, rest) = match t.strip_prefix('-') {
            Some(r) => (false, r),
            None => (true, t.strip_prefix('+').unwrap_or(&t)),
        };
        let axis = match rest {
            "x" => Axis::X,
            "y" => Axis::Y,
            "z" => Axis::Z,
            _ => return None,
        };
        Some(SignedAxis { axis, positive })
    }
}

impl fmt::Display for SignedAxis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = if self.positive { '+' } else { '-' };
        let a = match self.axis {
            Axis::X => 'X',
            Axis::Y => 'Y',
            Axis::Z => 'Z',
        };
        write!(f, "{s}{a}")
    }
}

/// How an up axis was decided.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UpAxisMethod {
    /// Given by the user or the file.
    Declared,
    /// From the marker model's top and bottom bodies (head above feet).
    ModelBodies,
    /// From the shape of the marker cloud alone (a standing person is taller than wide).
    CloudShape,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct UpAxisEstimate {
    pub up: SignedAxis,
    pub method: UpAxisMethod,
    /// 0 (a guess) to 1 (certain).
    pub confidence: f64,
}

/// Frames looked at by the detector: evenly spaced, at most this many.
const MAX_SAMPLED_FRAMES: usize = 4000;

fn sampled_frames(frames: usize) -> impl Iterator<Item = usize> {
    let step = frames.div_ceil(MAX_SAMPLED_FRAMES).max(1);
    (0..frames).step_by(step)
}

fn centroid(rec: &Recording, frame: usize, markers: &[MarkerIndex]) -> Option<[f64; 3]> {
    let mut sum = [0.0; 3];
    let mut n = 0;
    for &m in markers {
        if let Some(p) = rec.position_mm(frame, m) {
            for k in 0..3 {
                sum[k] += p[k] as f64;
            }
            n += 1;
        }
    }
    (n > 0).then(|| sum.map(|s| s / n as f64))
}

/// Detects the up axis from the vector between a top group of markers (the head) and a
/// bottom group (the feet): its median over the recording points up.
pub fn detect_up_from_bodies(
    rec: &Recording,
    top: &[MarkerIndex],
    bottom: &[MarkerIndex],
) -> Option<UpAxisEstimate> {
    let mut comps: [Vec<f64>; 3] = Default::default();
    for f in sampled_frames(rec.frames()) {
        if let (Some(t), Some(b)) = (centroid(rec, f, top), centroid(rec, f, bottom)) {
            for k in 0..3 {
                comps[k].push(t[k] - b[k]);
            }
        }
    }
    let v: Vec<f64> = comps
        .iter_mut()
        .map(|c| median(c))
        .collect::<Option<Vec<f64>>>()?;
    let (k, &vk) = v
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))?;
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    if norm <= 0.0 {
        return None;
    }
    Some(UpAxisEstimate {
        up: SignedAxis {
            axis: Axis::ALL[k],
            positive: vk > 0.0,
        },
        method: UpAxisMethod::ModelBodies,
        confidence: vk.abs() / norm,
    })
}

/// The valid marker positions of a frame, without derived points.
fn markers_of(rec: &Recording, frame: usize) -> impl Iterator<Item = &[f32; 3]> {
    let derived = &rec.source.derived_points;
    rec.frame_mm(frame)
        .iter()
        .enumerate()
        .filter(move |(i, p)| p[0].is_finite() && !derived.contains(&MarkerIndex(*i)))
        .map(|(_, p)| p)
}

/// Detects the up axis from the marker cloud alone.
///
/// Calibrated systems put the origin on the floor, so the vertical coordinates all share one
/// sign while horizontal ones straddle the origin: such an axis is up. Where no single axis
/// is one-signed, a person is taller than wide: the axis with the largest median per-frame
/// extent is up, pointing to where more markers are (the upper body has more than the feet).
pub fn detect_up_from_cloud(rec: &Recording) -> Option<UpAxisEstimate> {
    let mut extents: [Vec<f64>; 3] = Default::default();
    let frames: Vec<usize> = sampled_frames(rec.frames()).collect();
    for &f in &frames {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        let mut n = 0;
        for p in markers_of(rec, f) {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k] as f64);
                hi[k] = hi[k].max(p[k] as f64);
            }
            n += 1;
        }
        if n >= 3 {
            for k in 0..3 {
                extents[k].push(hi[k] - lo[k]);
            }
        }
    }
    let med: Vec<f64> = extents
        .iter_mut()
        .map(|e| median(e))
        .collect::<Option<Vec<f64>>>()?;
    // Calibrated systems put the origin on the floor: the vertical coordinates all have one
    // sign, while the horizontal ones usually straddle the origin in the room's middle.
    let mut positive = [0usize; 3];
    let mut total = 0usize;
    for &f in &frames {
        for p in markers_of(rec, f) {
            total += 1;
            for k in 0..3 {
                positive[k] += (p[k] > 0.0) as usize;
            }
        }
    }
    let frac_positive = positive.map(|n| n as f64 / total.max(1) as f64);
    let largest = |ks: &[usize]| {
        ks.iter()
            .copied()
            .max_by(|&a, &b| med[a].total_cmp(&med[b]))
    };
    let all = [0usize, 1, 2];
    let widest = med[largest(&all).unwrap_or(0)];
    // A one-signed axis counts only where the body is not flat along it: a person spans at
    // least half as much vertically as along the widest axis (a sprinter's stride, an arm
    // span), while horizontal axes of a room with its origin in a corner are one-signed too.
    let one_signed: Vec<usize> = (0..3)
        .filter(|&k| frac_positive[k] >= 0.98 || frac_positive[k] <= 0.02)
        .filter(|&k| med[k] >= 0.5 * widest)
        .collect();
    let k = largest(if one_signed.is_empty() {
        &all
    } else {
        &one_signed
    })
    .unwrap_or(0);
    if med[k] <= 0.0 {
        return None;
    }
    let mut others: Vec<f64> = all.iter().filter(|&&j| j != k).map(|&j| med[j]).collect();
    others.sort_by(|a, b| b.total_cmp(a));
    let axis_confidence = if one_signed.len() == 1 {
        0.9
    } else {
        ((med[k] - others[0]) / med[k]).max(0.0)
    };

    // Direction: the sign of the floor-origin axis, else more markers sit in the upper half
    // of the body than in the lower.
    let mut skews = Vec::new();
    for &f in &frames {
        let mut vals: Vec<f64> = markers_of(rec, f).map(|p| p[k] as f64).collect();
        if vals.len() >= 3 {
            let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if let Some(m) = median(&mut vals)
                && hi > lo
            {
                skews.push((m - lo) / (hi - lo));
            }
        }
    }
    let fp = frac_positive[k];
    let (up_positive, sign_confidence) = if fp >= 0.98 {
        (true, fp)
    } else if fp <= 0.02 {
        (false, 1.0 - fp)
    } else {
        let s = median(&mut skews).unwrap_or(0.5);
        (s >= 0.5, (s - 0.5).abs() * 2.0)
    };
    Some(UpAxisEstimate {
        up: SignedAxis {
            axis: Axis::ALL[k],
            positive: up_positive,
        },
        method: UpAxisMethod::CloudShape,
        confidence: (axis_confidence.min(sign_confidence)).clamp(0.0, 1.0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{LengthUnit, SourceInfo};

    /// A crude standing figure: head high, feet low, narrow, with the given up axis.
    fn figure(up: SignedAxis, floor_offset: f64) -> Recording {
        let body_height = [
            1700.0, 1650.0, 1500.0, 1400.0, 1000.0, 950.0, 500.0, 80.0, 60.0,
        ];
        let mut pos = Vec::new();
        for f in 0..200 {
            let walk = f as f64 * 10.0;
            for (i, h) in body_height.iter().enumerate() {
                let side = if i % 2 == 0 { 150.0 } else { -150.0 };
                let mut p = [0.0f64; 3];
                let k = up.axis.index();
                let h1 = (k + 1) % 3;
                let h2 = (k + 2) % 3;
                p[k] = if up.positive {
                    h + floor_offset
                } else {
                    -h - floor_offset
                };
                p[h1] = walk + side * 0.3;
                p[h2] = side - 2000.0;
                pos.push(p.map(|v| v as f32));
            }
        }
        let labels = (0..body_height.len()).map(|i| format!("m{i}")).collect();
        Recording::from_positions_mm(
            100.0,
            labels,
            pos,
            SourceInfo::new("t", LengthUnit::Millimetres),
        )
        .unwrap()
    }

    #[test]
    fn cloud_finds_every_up_axis() {
        for axis in Axis::ALL {
            for positive in [true, false] {
                let up = SignedAxis { axis, positive };
                let est = detect_up_from_cloud(&figure(up, 0.0)).unwrap();
                assert_eq!(est.up, up, "{up}");
                // The origin not on the floor: the skew rule decides.
                let est = detect_up_from_cloud(&figure(up, -900.0)).unwrap();
                assert_eq!(est.up, up, "{up} with the origin at the hip");
            }
        }
    }

    #[test]
    fn bodies_find_up() {
        let up = SignedAxis {
            axis: Axis::Y,
            positive: false,
        };
        let rec = figure(up, 0.0);
        let est = detect_up_from_bodies(&rec, &[MarkerIndex(0), MarkerIndex(1)], &[MarkerIndex(7)])
            .unwrap();
        assert_eq!(est.up, up);
        assert!(est.confidence > 0.9);
    }

    #[test]
    fn parse_display() {
        let a = SignedAxis::parse("-y").unwrap();
        assert_eq!(a.to_string(), "-Y");
        assert_eq!(SignedAxis::parse("+Z"), Some(SignedAxis::PLUS_Z));
        assert_eq!(SignedAxis::parse("w"), None);
    }
}
