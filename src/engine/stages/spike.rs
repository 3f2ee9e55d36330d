//! The spike stage: LED jumps found on every marker, rigid and non-rigid, by their steps
//! against the markers around it, and removed (the stages after it fill them).
//!
//! A jump displaces a marker by a constant offset for a few frames: its position relative to
//! any marker it moves with (the other markers of its rigid body; a non-rigid marker's two
//! neighbours and the markers of the bodies it connects) steps away and back. Relative
//! positions change slowly (a cluster turning, a joint bending), so their second difference
//! over three frames is small, and a step shows there as a pair of opposite spikes, whatever
//! its direction: unlike distances, which a displacement across the connection hardly
//! changes, and unlike the fit residual, which a body of three markers cannot attribute. A
//! spike counts for the marker only when it shows against most of its partners (a partner's
//! own jump shows against that partner alone) and the marker itself accelerates far more than
//! them; where no partner is seen, the marker's own world second difference against its own
//! statistics. Each cluster of step frames gives its step's change of displacement (the
//! change across the cluster, the relative velocity taken as the mean of those before and
//! after it); a step and its return (opposite changes) no farther apart than
//! `spike.max_jump_s` are a jump, as is a chain of steps whose sum comes back to nil within
//! that time, the marker displaced throughout (jumps back to back), as are a step into a gap
//! and the opposite step out of it within that time, the marker nearer to where the first put
//! it than to back across the gap; a step without return near either end of a run of
//! measured frames (the marker was hidden across the other end) is one if it is
//! `spike.unpaired_share` times the threshold (on a rigid body, only if the short side's
//! distances to the body's other markers are the ones off); a short run seen after a gap that
//! such a jump ran into, with the marker still where the jump put it, is the same jump.
//! Threshold per marker from its own data: the median plus `spike.k` (20) robust standard
//! deviations (1.4826 x MAD) of the spike sizes, never below `spike.floor_mm` (the BeMoBIL
//! rule for velocities, applied to relative accelerations).

use crate::engine::measured_position;
use crate::engine::stage::{
    BlockAt, BlockContext, BlockStage, Report, Run, Section, Stage, StageError, Table, check, same,
};
use crate::model::marker_model::SpikeParams;
use crate::model::stats::{median, robust_spread, robust_spread_of};
use crate::model::{FillMethod, MarkerIndex, MarkerModel, Provenance, Recording};
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::Serialize;

pub static STAGE: Stage = Stage {
    name: "spike",
    title: "LED jumps on every marker, found by their steps against the markers around them, removed",
    help: "A marker's position relative to each marker it moves with (its rigid body's other markers; a non-rigid marker's neighbours and connecting bodies) changes slowly; a jump shows as a pair of opposite steps in it. Steps against most partners, above spike.k robust standard deviations of the marker's own (at least spike.floor_mm), in excursions up to spike.max_jump_s, are removed for the stages after to fill.",
    writes: &[FillMethod::Spike],
    params: &["spike"],
    report_key: "spike",
    keeps_rigid: false,
    keeps_measured: false,
    run: Run::Block(&Spike),
};

struct Spike;

/// What the spike stage found on one marker.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct SpikeMarkerReport {
    /// 1-based.
    pub marker: usize,
    pub label: String,
    /// The spike threshold found for it, mm.
    pub threshold_mm: Option<f64>,
    pub jumps: usize,
    pub removed: usize,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct SpikeReport {
    pub markers: Vec<SpikeMarkerReport>,
}

impl Report for SpikeReport {
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    fn sections(&self, _: BlockAt) -> Vec<Section> {
        let found: Vec<&SpikeMarkerReport> = self.markers.iter().filter(|m| m.jumps > 0).collect();
        if found.is_empty() {
            return vec![Section::Line("spike: no LED jump found".into())];
        }
        let mut t = Table::new(&["LED jumps", "jumps", "samples removed", "threshold mm"]);
        for m in found {
            t.row(
                vec![
                    format!("{} {}", m.marker, m.label),
                    m.jumps.to_string(),
                    m.removed.to_string(),
                    m.threshold_mm.map_or("-".into(), |t| format!("{t:.1}")),
                ],
                None,
            );
        }
        vec![Section::Table(t)]
    }

    fn merge(&mut self, later: &dyn Report) -> bool {
        same::<SpikeReport>(later).is_some_and(|l| {
            self.markers.extend(l.markers.iter().cloned());
            true
        })
    }
}

/// The markers a marker moves with: its rigid body's others; for a non-rigid marker its
/// neighbours and the markers of the bodies it connects.
pub fn partners(model: &MarkerModel, m: MarkerIndex) -> Vec<MarkerIndex> {
    if let Some(b) = model.body_of(m) {
        return model.rigid_bodies[b]
            .markers
            .iter()
            .copied()
            .filter(|&x| x != m)
            .collect();
    }
    let Some(nr) = model.non_rigid.iter().find(|n| n.marker == m) else {
        return Vec::new();
    };
    let mut out: Vec<MarkerIndex> = nr.neighbours.to_vec();
    for &b in &nr.bodies {
        out.extend(model.rigid_bodies[b].markers.iter().copied());
    }
    out.sort_by_key(|x| x.0);
    out.dedup();
    out.retain(|&x| x != m);
    out
}

fn measured(rec: &Recording, f: usize, m: MarkerIndex) -> Option<Vector3<f64>> {
    measured_position(rec, f, m).map(|p| p.coords)
}

/// A step is the marker's only if its world second difference exceeds its partners' median
/// by this factor.
const OWN_ACCELERATION_RATIO: f64 = 2.0;

/// A cluster of step frames is a step only if the velocity change it leaves is at most this
/// share of its displacement change.
const STEP_VELOCITY_SHARE: f64 = 0.5;

/// A partner counts for a run too short to have steps only if its distance to the marker
/// has at most this robust spread, mm ...
const SHORT_RUN_MAX_SPREAD_MM: f64 = 15.0;

/// ... and it votes for a jump beyond this many of those spreads.
const SHORT_RUN_K: f64 = 8.0;

/// The relative velocity on either side of a gap, for the drift across it, from up to this
/// many frames.
const ACROSS_VELOCITY_FRAMES: usize = 3;

/// A step: the first frame it displaced, and the change of displacement.
type StepEvent = (usize, Vector3<f64>);

/// Jump segments (half-open frame ranges) and the threshold used (None when the marker has
/// too few measured frames with partners).
pub type Jumps = (Vec<(usize, usize)>, Option<f64>);

/// Frames per chunk of [`d2_table`].
const D2_CHUNK: usize = 4096;

/// The second difference of marker `m`'s position relative to each of `partners` at frames
/// `frames` (of a recording of `n`), frame-major (`[i * partners.len() + j]` for frame
/// `frames.start + i`, partner `j`): None at the first and last frame and where `m` or the
/// partner is not measured at the frame, the one before or the one after. Each relative
/// position is read once.
fn d2_table(
    rec: &Recording,
    m: MarkerIndex,
    partners: &[MarkerIndex],
    frames: std::ops::Range<usize>,
    n: usize,
) -> Vec<Option<Vector3<f64>>> {
    let (start, end) = (frames.start, frames.end.min(n));
    let np = partners.len();
    // Relative positions at frames start - 1 ..= end (where they exist).
    let lo = start.saturating_sub(1);
    let hi = (end + 1).min(n);
    let mut rel: Vec<Option<Vector3<f64>>> = Vec::with_capacity(hi.saturating_sub(lo) * np);
    for f in lo..hi {
        let own = measured(rec, f, m);
        rel.extend(partners.iter().map(|&j| Some(own? - measured(rec, f, j)?)));
    }
    let at = |f: usize, j: usize| rel[(f - lo) * np + j];
    let d2 = |f: usize, j: usize| Some(at(f + 1, j)? - 2.0 * at(f, j)? + at(f - 1, j)?);
    let mut out = Vec::with_capacity(end.saturating_sub(start) * np);
    for f in start..end {
        let inside = f > 0 && f + 1 < n;
        out.extend((0..np).map(|j| if inside { d2(f, j) } else { None }));
    }
    out
}

/// The jumps of marker `m` against `partners` (`rigid`: they are its rigid body's others,
/// whose distances to it are constant).
pub fn find_jumps(
    rec: &Recording,
    m: MarkerIndex,
    partners: &[MarkerIndex],
    rigid: bool,
    p: &SpikeParams,
) -> Jumps {
    let n = rec.frames();
    if n < 3 || partners.is_empty() {
        return (Vec::new(), None);
    }
    // Per frame f (1..n-1) with m measured at f-1, f, f+1: the second difference of m's
    // position relative to each partner measured there too.
    let rel = |f: usize, j: MarkerIndex| -> Option<Vector3<f64>> {
        Some(measured(rec, f, m)? - measured(rec, f, j)?)
    };
    // The world second difference of a marker at f (for the one-partner tie-break).
    let acc = |f: usize, j: MarkerIndex| -> Option<f64> {
        Some(
            (measured(rec, f + 1, j)? - 2.0 * measured(rec, f, j)? + measured(rec, f - 1, j)?)
                .norm(),
        )
    };
    // Computed a chunk of frames at a time rather than kept: kept per frame, they were the
    // stage's peak (1.7 GB at an hour, for one marker). Within a chunk each relative position
    // is read once (frame by frame it was read three times). Per frame, the largest and the
    // number of them are kept, so that the frames where a step can be are found again
    // without computing the rest a second time.
    let np = partners.len();
    let mut largest: Vec<(f64, u32)> = vec![(0.0, 0); n];
    let sizes: Vec<f64> = largest
        .par_chunks_mut(D2_CHUNK)
        .enumerate()
        .flat_map_iter(|(c, out)| {
            let table = d2_table(rec, m, partners, c * D2_CHUNK..(c + 1) * D2_CHUNK, n);
            let mut norms = Vec::with_capacity(table.len());
            for (i, o) in out.iter_mut().enumerate() {
                for v in table[i * np..(i + 1) * np].iter().flatten() {
                    let x = v.norm();
                    norms.push(x);
                    *o = (o.0.max(x), o.1 + 1);
                }
            }
            norms
        })
        .collect();
    // The second differences at one frame, with their partners (for the frames found above).
    let d2 = |f: usize| -> Vec<(MarkerIndex, Vector3<f64>)> {
        partners
            .iter()
            .zip(d2_table(rec, m, partners, f..f + 1, n))
            .filter_map(|(&j, v)| Some((j, v?)))
            .collect()
    };
    if sizes.len() < 50 {
        return (Vec::new(), None);
    }
    let (med, spread) = robust_spread_of(sizes).unwrap_or((0.0, 0.0));
    let thr = (med + p.k * spread).max(p.floor_mm);
    // Where no partner is seen, the marker's own world second difference against its own
    // robust statistics (a 320 mm return of a wrist marker while the hand's other markers
    // were hidden showed nowhere else, and its step out stayed unpaired).
    let world = |f: usize| -> Option<Vector3<f64>> {
        if f == 0 || f + 1 >= n {
            return None;
        }
        Some(measured(rec, f + 1, m)? - 2.0 * measured(rec, f, m)? + measured(rec, f - 1, m)?)
    };
    let world_thr = {
        let sizes: Vec<f64> = (1..n.saturating_sub(1))
            .into_par_iter()
            .filter_map(|f| Some(world(f)?.norm()))
            .collect();
        (sizes.len() >= 50)
            .then(|| robust_spread_of(sizes))
            .flatten()
            .map(|(med, spread)| (med + p.k * spread).max(p.floor_mm))
    };
    // The marker's own step at f: the median of its flagged partners' second differences,
    // when most partners show it, taken over the calm ones: those whose own world second
    // difference is less than 1 / `OWN_ACCELERATION_RATIO` of the marker's (with one partner
    // seen, that decides which of the two jumped; with two, a partner jumping at the same
    // frame does not bend the step: CMU's heel returned from a 95 mm jump as its toe jumped
    // 78 mm, and the median of both partners gave a return 39 mm off the step out).
    let step_at = |f: usize, ds: &[(MarkerIndex, Vector3<f64>)]| -> Option<Vector3<f64>> {
        if ds.is_empty() {
            let v = world(f)?;
            return (v.norm() > world_thr?).then_some(v);
        }
        let flagged: Vec<(MarkerIndex, Vector3<f64>)> =
            ds.iter().copied().filter(|(_, v)| v.norm() > thr).collect();
        if flagged.is_empty() || flagged.len() * 2 <= ds.len() && ds.len() > 1 {
            return None;
        }
        // The marker that jumped accelerates far more than the markers it moves with (a
        // 20 mm step against a body's few mm per frame squared); a fast limb whose
        // markers all accelerate is not a jump, however few partners are seen.
        let own = acc(f, m)?;
        let calm: Vec<Vector3<f64>> = flagged
            .iter()
            .filter(|(j, _)| acc(f, *j).is_some_and(|a| OWN_ACCELERATION_RATIO * a < own))
            .map(|(_, v)| *v)
            .collect();
        if calm.is_empty() {
            return None;
        }
        let mut c: [Vec<f64>; 3] = Default::default();
        for v in &calm {
            for k in 0..3 {
                c[k].push(v[k]);
            }
        }
        let [x, y, z] = &mut c;
        Some(Vector3::new(median(x)?, median(y)?, median(z)?))
    };
    // A frame with no second difference takes the world one; one whose largest is within the
    // threshold has no partner flagged, and no step.
    let step: Vec<Option<Vector3<f64>>> = (0..n)
        .into_par_iter()
        .map(|f| match largest[f] {
            (_, 0) => step_at(f, &[]),
            (x, _) if x <= thr => None,
            _ => step_at(f, &d2(f)),
        })
        .collect();
    let max_len = ((p.max_jump_s * rec.rate_hz()).ceil() as usize).max(1);
    // Its median distance to each partner and that distance's robust spread (over at most
    // about 2000 frames spread over the recording), for the unpaired steps of a rigid marker
    // and for runs too short to have steps; and how far a stretch's distances are from them
    // (the median over its frames of the mean over partners seen).
    let typical: std::cell::OnceCell<Vec<Option<(f64, f64)>>> = std::cell::OnceCell::new();
    let typical = || {
        typical.get_or_init(|| {
            let step = n.div_ceil(2000).max(1);
            partners
                .iter()
                .map(|&j| {
                    let d: Vec<f64> = (0..n)
                        .step_by(step)
                        .filter_map(|f| Some((measured(rec, f, m)? - measured(rec, f, j)?).norm()))
                        .collect();
                    (d.len() >= 50).then(|| robust_spread(&d)).flatten()
                })
                .collect::<Vec<_>>()
        })
    };
    let distance_offset = |a: usize, b: usize| -> Option<f64> {
        let typical = typical();
        let mut per_frame: Vec<f64> = (a..b)
            .filter_map(|f| {
                let here = measured(rec, f, m)?;
                let offs: Vec<f64> = partners
                    .iter()
                    .zip(typical)
                    .filter_map(|(&j, t)| {
                        Some(((here - measured(rec, f, j)?).norm() - (*t)?.0).abs())
                    })
                    .collect();
                (!offs.is_empty()).then(|| offs.iter().sum::<f64>() / offs.len() as f64)
            })
            .collect();
        median(&mut per_frame)
    };
    // A run of one or two measured frames has no second difference to show a step: it is a
    // jump where, in every frame, most of the partners whose distance to the marker is stable
    // (robust spread at most `SHORT_RUN_MAX_SPREAD_MM`) and seen put it farther than
    // `SHORT_RUN_K` spreads (at least `spike.floor_mm`) from its usual distance (HDM05's C7
    // seen for single frames between occlusions, displaced 220 mm, stayed, and the rigid fill
    // on either side was blended onto it).
    let short_run_jumped = |a: usize, b: usize| -> bool {
        let typical = typical();
        (a..b).all(|f| {
            let Some(here) = measured(rec, f, m) else {
                return false;
            };
            let votes: Vec<bool> = partners
                .iter()
                .zip(typical)
                .filter_map(|(&j, t)| {
                    let (centre, spread) = (*t)?;
                    if spread > SHORT_RUN_MAX_SPREAD_MM {
                        return None;
                    }
                    let d = (here - measured(rec, f, j)?).norm();
                    Some((d - centre).abs() > (SHORT_RUN_K * spread).max(p.floor_mm))
                })
                .collect();
            !votes.is_empty() && votes.iter().filter(|&&v| v).count() * 2 > votes.len()
        })
    };
    // Across a gap: how the marker's position relative to its partners changed from frame `x`
    // (the last measured before the gap; frames from `x_lo` on are on its side) to frame `y`
    // (the first after it; frames before `y_hi` on its side), less the drift that the relative
    // velocities on either side (over up to `ACROSS_VELOCITY_FRAMES` frames each, the partner
    // seen throughout) explain; the median over the partners seen at both frames.
    let across = |x_lo: usize, x: usize, y: usize, y_hi: usize| -> Option<Vector3<f64>> {
        let k = (y - x) as f64;
        let mut c: [Vec<f64>; 3] = Default::default();
        for &j in partners {
            let (Some(rx), Some(ry)) = (rel(x, j), rel(y, j)) else {
                continue;
            };
            let before = (1..=ACROSS_VELOCITY_FRAMES.min(x - x_lo))
                .map_while(|w| Some((rx - rel(x - w, j)?) / w as f64))
                .last();
            let after = (1..=ACROSS_VELOCITY_FRAMES.min(y_hi.saturating_sub(y + 1)))
                .map_while(|w| Some((rel(y + w, j)? - ry) / w as f64))
                .last();
            let v = match (before, after) {
                (Some(a), Some(b)) => (a + b) / 2.0,
                (Some(a), None) | (None, Some(a)) => a,
                (None, None) => Vector3::zeros(),
            };
            let d = ry - rx - v * k;
            for i in 0..3 {
                c[i].push(d[i]);
            }
        }
        let [a, b, z] = &mut c;
        Some(Vector3::new(median(a)?, median(b)?, median(z)?))
    };
    // A short run seen after a gap that a jump found earlier ran into, where the marker is
    // where the jump had put it: the jump went on behind the gap (HDM05's elbow, 310 mm off
    // for 10 frames, then 2 frames hidden, then 2 more seen between occlusions, which stayed,
    // and the local fill across the gap was drawn onto them, up to 287 mm off).
    // How close two changes of displacement must come to cancel, for a change of `size_mm`:
    // half the threshold, or a fifth of the change.
    let tolerance_mm = |size_mm: f64| (thr / 2.0).max(0.2 * size_mm);
    let continues_jump = |a: usize, b: usize, flagged: &[(usize, usize)]| -> bool {
        let Some(x) = (a.saturating_sub(max_len + 1)..a)
            .rev()
            .find(|&g| measured(rec, g, m).is_some())
        else {
            return false;
        };
        let Some(&(p, _)) = flagged.iter().find(|&&(p, q)| q == x + 1 && p >= 1) else {
            return false;
        };
        if measured(rec, p - 1, m).is_none() {
            return false;
        }
        let (Some(jump), Some(since)) = (across(0, p - 1, p, x + 1), across(p, x, a, b)) else {
            return false;
        };
        jump.norm() >= thr && since.norm() < tolerance_mm(jump.norm())
    };
    let mut out = Vec::new();
    // The previous run of measured frames (first frame, end) and its steps without return
    // near its end, too small to count alone, for a return seen after the gap.
    let mut into_gap: Option<(usize, usize, Vec<StepEvent>)> = None;
    // Each run of measured frames: the displacement rebuilt from the steps.
    let mut f = 0;
    while f < n {
        if measured(rec, f, m).is_none() {
            f += 1;
            continue;
        }
        let start = f;
        while f < n && measured(rec, f, m).is_some() {
            f += 1;
        }
        let end = f;
        let before_gap = into_gap.take();
        if end - start < 3 {
            if short_run_jumped(start, end) || continues_jump(start, end, &out) {
                out.push((start, end));
            }
            continue;
        }
        // A short run seen between occlusions, displaced throughout, has no step inside:
        // the same vote as for one or two frames (CMU's pelvis marker seen for 5 frames
        // between gaps, 39 mm off).
        let between_gaps = end - start <= max_len;
        if !(start + 1..end).any(|g| step[g].is_some()) {
            if between_gaps && (short_run_jumped(start, end) || continues_jump(start, end, &out)) {
                out.push((start, end));
            }
            continue;
        }
        let mut velocity = Vector3::zeros();
        let mut disp = vec![Vector3::zeros(); end - start];
        // A displacement is constant outside the steps: its velocity only lives within a run
        // of step frames (so that the steps' small errors cannot drift the rest of the run).
        for g in start + 1..end {
            match step[g - 1] {
                Some(s) => velocity += s,
                None => velocity = Vector3::zeros(),
            }
            disp[g - start] = disp[g - start - 1] + velocity;
        }
        let at = |g: usize| disp[g - start];
        // Step events: clusters of consecutive step frames h0..=h1, each changing the
        // displacement by `d` from frame h0 + 1 on. A cluster whose net change is nil (a
        // jump of one or two frames) holds its excursion inside.
        let mut events: Vec<StepEvent> = Vec::new();
        let mut h = start;
        while h < end {
            if step[h].is_none() {
                h += 1;
                continue;
            }
            let h0 = h;
            while h < end && step[h].is_some() {
                h += 1;
            }
            let h1 = (h - 1).min(end.saturating_sub(2));
            if h1 < h0 || h1 + 1 >= end {
                continue;
            }
            // A single step frame next to either end of the run is a step whose other half
            // fell in the gap: the marker displaced in the run's last frame (the second
            // difference at end - 1 needs the missing frame end), or in its first. The
            // weights below, which take the velocity after the cluster, would make it nil
            // (HDM05's and CMU's foot markers jumped 23-63 mm for the one frame before an
            // occlusion and stayed); its velocity change cannot be told from a step's.
            if h0 == h1 && end - start > 3 && (h1 + 2 == end || h0 == start + 1) {
                if let Some(s) = step[h0] {
                    events.push(if h1 + 2 == end {
                        (end - 1, s)
                    } else {
                        (start + 1, -s)
                    });
                }
                continue;
            }
            // The change of displacement across the cluster, with the relative velocity
            // taken as the mean of the velocities before and after it: the second
            // differences weighted (h1 - g) - (h1 - h0) / 2, which for a step (+J, -J) is
            // (J + J) / 2. Summing the velocity from before the cluster instead (weights
            // h1 + 1 - g: 2J - J) carries the natural relative acceleration of the two
            // frames in three times over: on a foot at heel strike, 10-14 mm of a 39 mm
            // step, enough that a step and its return no longer matched.
            let half = (h1 - h0) as f64 / 2.0;
            let d: Vector3<f64> = (h0..=h1)
                .filter_map(|g| Some(step[g]? * ((h1 - g) as f64 - half)))
                .sum();
            // A step leaves the velocity as it found it (+J then -J); an acceleration the
            // partners do not share (a skin marker on a fast limb) does not.
            let dv: Vector3<f64> = (h0..=h1).filter_map(|g| step[g]).sum();
            if dv.norm() > STEP_VELOCITY_SHARE * d.norm().max(thr) {
                continue;
            }
            if d.norm() < thr / 2.0 {
                let inside: Vec<usize> = (h0 + 1..=h1)
                    .filter(|&g| (at(g) - at(h0)).norm() > thr / 2.0)
                    .collect();
                if let (Some(&x), Some(&y)) = (inside.first(), inside.last()) {
                    out.push((x, y + 1));
                }
            } else {
                events.push((h0 + 1, d));
            }
        }
        // A jump is a step and its return: pairs of events with opposite changes, no farther
        // apart than `spike.max_jump_s`, found by the steps alone (so that the steps' small
        // errors elsewhere in the run cannot shift what counts as displaced). A step with no
        // return near the run's start or end is a jump the marker was hidden across.
        let mut used = vec![false; events.len()];
        for i in 0..events.len() {
            if used[i] {
                continue;
            }
            let (pi, di) = events[i];
            let partner = (i + 1..events.len()).find(|&j| {
                !used[j]
                    && events[j].0 - pi <= max_len
                    && (di + events[j].1).norm() < tolerance_mm(di.norm())
            });
            if let Some(j) = partner {
                used[i] = true;
                used[j] = true;
                out.push((pi, events[j].0));
            }
        }
        // Jumps back to back (one displacement ending where another begins, the LED
        // jumping on before it came back) leave a chain of steps whose sum returns to nil
        // within `spike.max_jump_s`, the marker displaced all along: one excursion, however
        // no two of its steps are opposite (HDM05 mm's front waist marker 29 mm off for 9
        // frames, then 25 mm off in another direction for 16, stayed, and the rigid fit
        // replaced only the first 10 frames, blended onto the next).
        for i in 0..events.len() {
            if used[i] {
                continue;
            }
            let (pi, mut cum) = events[i];
            let mut largest = cum.norm();
            for j in i + 1..events.len() {
                if used[j] || events[j].0 - pi > max_len || cum.norm() < thr / 2.0 {
                    break;
                }
                cum += events[j].1;
                if cum.norm() < tolerance_mm(largest) {
                    used[i..=j].fill(true);
                    out.push((pi, events[j].0));
                    break;
                }
                largest = largest.max(cum.norm());
            }
        }
        // A step into a gap and the opposite step out of it, no farther apart than
        // `spike.max_jump_s`, the marker where the first put it on both sides of the gap
        // (its position relative to its partners unchanged across it, less the drift): a
        // jump that went on while the marker was hidden, with both its steps seen (HDM05
        // bd's elbow 24 mm off for 3 frames before a 15-frame gap and 12 after it; each step
        // alone is under `spike.unpaired_share` x the threshold).
        if let Some((prev_start, prev_end, prev)) = before_gap {
            let mut paired = vec![false; prev.len()];
            for i in 0..events.len() {
                let (pj, dj) = events[i];
                if used[i] || pj - start > max_len {
                    continue;
                }
                let tol = tolerance_mm(dj.norm());
                let Some(k) = (0..prev.len()).find(|&k| {
                    !paired[k] && pj - prev[k].0 <= max_len && (prev[k].1 + dj).norm() < tol
                }) else {
                    continue;
                };
                let (pi, di) = prev[k];
                // Nearer to having stayed than to having come back in the gap (across a
                // gap the partners' drift is only extrapolated: 11 mm over that elbow's 14
                // frames).
                let held = across(pi.max(prev_start), prev_end - 1, start, pj)
                    .is_some_and(|v| v.norm() < (v + di).norm());
                if held {
                    used[i] = true;
                    paired[k] = true;
                    out.push((pi, prev_end));
                    out.push((start, pj));
                }
            }
        }
        into_gap = Some((
            start,
            end,
            events
                .iter()
                .zip(&used)
                .filter(|&(&(pi, di), &u)| {
                    !u && end - pi <= max_len && di.norm() < p.unpaired_share * thr
                })
                .map(|(&e, _)| e)
                .collect(),
        ));
        for (i, &(pi, di)) in events.iter().enumerate() {
            if used[i] || di.norm() < p.unpaired_share * thr {
                continue;
            }
            let (head, tail) = (pi - start, end - pi);
            let side = match (head <= max_len, tail <= max_len) {
                (true, true) if head <= tail => Some((start, pi)),
                (true, true) => Some((pi, end)),
                (true, false) => Some((start, pi)),
                (false, true) => Some((pi, end)),
                (false, false) => None,
            };
            // On a rigid body the displaced side is the one whose distances to the body's
            // other markers are off: the short side is removed only if they are more off
            // there than on as many frames across the step (CMU 135_02's truth has a pelvis
            // marker stepping 100 mm 41 frames after an occlusion and back later; the short
            // side was the good one).
            let side = side.filter(|&(a, b)| {
                !rigid || {
                    let other = if a == start {
                        (pi, (pi + (b - a)).min(end))
                    } else {
                        (pi.saturating_sub(b - a).max(start), pi)
                    };
                    match (distance_offset(a, b), distance_offset(other.0, other.1)) {
                        (Some(x), Some(y)) => x > y,
                        _ => true,
                    }
                }
            });
            out.extend(side);
        }
    }
    out.sort_unstable();
    (out, Some(thr))
}

/// [`find_jumps`] of marker `m` against the partners `model` gives it ([`partners`]; rigid
/// where it is on a rigid body): what the stage runs on every marker.
pub fn find_jumps_in_model(
    rec: &Recording,
    model: &MarkerModel,
    m: MarkerIndex,
    p: &SpikeParams,
) -> Jumps {
    find_jumps(rec, m, &partners(model, m), model.body_of(m).is_some(), p)
}

impl BlockStage for Spike {
    fn run(&self, rec: &mut Recording, cx: &BlockContext) -> Result<Box<dyn Report>, StageError> {
        let model = cx.model;
        let p = &model.params.spike;
        let mut report = SpikeReport::default();
        if !p.enabled {
            return Ok(Box::new(report));
        }
        let ms: Vec<MarkerIndex> = (0..rec.markers()).map(MarkerIndex).collect();
        check(cx.control)?;
        cx.control.progress(0.0, "finding steps");
        // Found on the recording as it came in, every marker against the same partners.
        let found: Vec<Jumps> = ms
            .iter()
            .map(|&m| find_jumps_in_model(rec, model, m, p))
            .collect();
        for (&m, (segments, thr)) in ms.iter().zip(found) {
            let mut r = SpikeMarkerReport {
                marker: m.one_based(),
                label: model.label(m),
                threshold_mm: thr,
                jumps: segments.len(),
                removed: 0,
            };
            for (a, b) in segments {
                for f in a..b {
                    rec.set(f, m, [f32::NAN; 3], Provenance::removed(FillMethod::Spike));
                    r.removed += 1;
                }
            }
            report.markers.push(r);
        }
        Ok(Box::new(report))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ten seconds of the demo's truth (no jump anywhere).
    fn truth() -> Recording {
        crate::demo::truth(10.0, 5)
    }

    /// Moves marker `m` by `by` mm at frame `f`, keeping it measured.
    fn shift(rec: &mut Recording, f: usize, m: MarkerIndex, by: [f32; 3]) {
        let q = rec.position_mm(f, m).unwrap();
        rec.set(
            f,
            m,
            [q[0] + by[0], q[1] + by[1], q[2] + by[2]],
            Provenance::MEASURED,
        );
    }

    #[test]
    fn a_jump_in_any_direction_is_found_on_a_three_marker_body_and_a_non_rigid_marker() {
        let model = MarkerModel::audiomaze32();
        let truth = truth();
        let p = SpikeParams::default();
        // Nothing on the truth: no false jump anywhere.
        for m in 0..32 {
            let m = MarkerIndex(m);
            let (j, _) = find_jumps_in_model(&truth, &model, m, &p);
            assert!(j.is_empty(), "marker {}: {j:?}", m.one_based());
        }
        // A 25 mm jump of hand marker 16 (Hand has five markers) for 12 frames, and of the
        // right elbow (13, non-rigid) for 3 frames, across and along.
        for (m, len, dir) in [
            (15usize, 12usize, [0.0f32, 0.0, 1.0]),
            (12, 3, [1.0, 0.0, 0.0]),
        ] {
            let mut rec = truth.clone();
            let mi = MarkerIndex(m);
            for f in 2000..2000 + len {
                shift(&mut rec, f, mi, dir.map(|d| 25.0 * d));
            }
            let (j, thr) = find_jumps_in_model(&rec, &model, mi, &p);
            assert_eq!(
                j,
                vec![(2000, 2000 + len)],
                "marker {}, threshold {thr:?}",
                m + 1
            );
            // Its partners are not blamed.
            for q in partners(&model, mi) {
                let (jq, _) = find_jumps_in_model(&rec, &model, q, &p);
                assert!(jq.is_empty(), "partner {} blamed: {jq:?}", q.one_based());
            }
        }
    }

    #[test]
    fn a_jump_the_marker_is_hidden_across_is_found_and_a_smooth_push_is_not() {
        let model = MarkerModel::audiomaze32();
        let truth = truth();
        let p = SpikeParams::default();
        let m = MarkerIndex(2); // a head marker: six partners
        // A 60 mm jump from frame 3000 until the marker is hidden at 3010 (for 100 frames):
        // its return is never seen, its start is.
        let mut rec = truth.clone();
        for f in 3000..3010 {
            shift(&mut rec, f, m, [0.0, 60.0, 0.0]);
        }
        for f in 3010..3110 {
            rec.set_missing(f, m);
        }
        let (j, thr) = find_jumps_in_model(&rec, &model, m, &p);
        assert_eq!(j, vec![(3000, 3010)], "threshold {thr:?}");
        // The same step of 1.5 x the threshold has too little evidence without its return
        // (a real recording's single step of a centimetre), and counts with the share at 1.
        let small = 1.5 * thr.unwrap() as f32;
        let mut rec = truth.clone();
        for f in 3000..3010 {
            shift(&mut rec, f, m, [0.0, small, 0.0]);
        }
        for f in 3010..3110 {
            rec.set_missing(f, m);
        }
        let (j, _) = find_jumps_in_model(&rec, &model, m, &p);
        assert!(j.is_empty(), "{j:?}");
        let lenient = SpikeParams {
            unpaired_share: 1.0,
            ..SpikeParams::default()
        };
        let (j, _) = find_jumps_in_model(&rec, &model, m, &lenient);
        assert_eq!(j, vec![(3000, 3010)]);
        // A smooth push of the marker alone (30 mm over 40 frames and back, a skin marker
        // pushed by a sleeve) is no jump.
        let mut rec = truth.clone();
        for f in 4000..4080 {
            let x = (f - 4000) as f32 / 80.0;
            let bump = 30.0 * (std::f32::consts::PI * x).sin().powi(2);
            shift(&mut rec, f, m, [bump, 0.0, 0.0]);
        }
        let (j, thr) = find_jumps_in_model(&rec, &model, m, &p);
        assert!(j.is_empty(), "{j:?}, threshold {thr:?}");
    }

    /// Three markers 150 mm from a centre, turning about it by `rad_per_frame` at 120 Hz
    /// (their relative positions accelerate by about 7 mm per frame squared at 0.163).
    fn turning(frames: usize, rad_per_frame: f64) -> Recording {
        let mut pos = Vec::new();
        for f in 0..frames {
            for k in 0..3 {
                let a = f as f64 * rad_per_frame + k as f64 * std::f64::consts::TAU / 3.0;
                pos.push([
                    (150.0 * a.cos() + 0.5 * f as f64) as f32,
                    (150.0 * a.sin()) as f32,
                    1000.0,
                ]);
            }
        }
        Recording::from_positions_mm(
            120.0,
            vec!["a".into(), "b".into(), "c".into()],
            pos,
            crate::model::SourceInfo::new("t", crate::model::LengthUnit::Millimetres),
        )
        .unwrap()
    }

    #[test]
    fn a_jump_on_a_fast_turning_body_pairs_with_its_return() {
        // The relative positions accelerate by about 7 mm per frame squared: summing the
        // step's velocity from before it (weights 2, 1) put 20 mm of that into a 39 mm
        // step, and its return no longer matched it; the symmetric estimate does.
        let p = SpikeParams::default();
        let (a, others) = (MarkerIndex(0), [MarkerIndex(1), MarkerIndex(2)]);
        let clean = turning(600, 0.163);
        let (j, _) = find_jumps(&clean, a, &others, true, &p);
        assert!(j.is_empty(), "{j:?}");
        let mut rec = clean.clone();
        for f in 200..221 {
            shift(&mut rec, f, a, [6.0, 35.0, -17.0]);
        }
        let (j, thr) = find_jumps(&rec, a, &others, true, &p);
        assert_eq!(j, vec![(200, 221)], "threshold {thr:?}");
    }

    #[test]
    fn a_jump_whose_return_comes_while_the_body_is_hidden_is_found_by_the_marker_alone() {
        // A wrist marker jumps 320 mm off and back; the hand's other markers are hidden
        // when it comes back. Its own world second difference shows the return.
        let p = SpikeParams::default();
        let (a, others) = (MarkerIndex(0), [MarkerIndex(1), MarkerIndex(2)]);
        let mut rec = turning(600, 0.02);
        for f in 200..227 {
            shift(&mut rec, f, a, [-230.0, 220.0, -30.0]);
        }
        for f in 215..240 {
            for &o in &others {
                rec.set_missing(f, o);
            }
        }
        let (j, thr) = find_jumps(&rec, a, &others, true, &p);
        assert_eq!(j, vec![(200, 227)], "threshold {thr:?}");
    }

    #[test]
    fn a_step_after_an_occlusion_removes_the_side_whose_body_distances_are_off() {
        let p = SpikeParams::default();
        let ms: Vec<MarkerIndex> = (0..4).map(MarkerIndex).collect();
        let still = |frames: usize| {
            let mut pos = Vec::new();
            for f in 0..frames {
                for k in 0..4 {
                    let x = f as f32 * 0.3;
                    pos.push([
                        x + [0.0, 120.0, 0.0, 80.0][k],
                        [0.0, 0.0, 140.0, 60.0][k],
                        1000.0,
                    ]);
                }
            }
            Recording::from_positions_mm(
                120.0,
                (0..4).map(|k| format!("m{k}")).collect(),
                pos,
                crate::model::SourceInfo::new("t", crate::model::LengthUnit::Millimetres),
            )
            .unwrap()
        };
        let hidden = |rec: &mut Recording| {
            for f in 100..150 {
                rec.set_missing(f, ms[0]);
            }
        };
        // The marker comes back in place and steps 100 mm off 40 frames later for longer
        // than a jump lasts (a glitch of the recording, not a jump of the short side):
        // nothing is removed.
        let mut rec = still(400);
        hidden(&mut rec);
        for f in 190..270 {
            shift(&mut rec, f, ms[0], [0.0, 100.0, 0.0]);
        }
        let (j, _) = find_jumps(&rec, ms[0], &ms[1..], true, &p);
        assert!(j.is_empty(), "{j:?}");
        // Without the body's distances (a non-rigid marker) the short side is taken.
        let (j, _) = find_jumps(&rec, ms[0], &ms[1..], false, &p);
        assert_eq!(j, vec![(150, 190)]);
        // It comes back 100 mm off and steps into place 40 frames later: that side goes.
        let mut rec = still(400);
        hidden(&mut rec);
        for f in 150..190 {
            shift(&mut rec, f, ms[0], [0.0, 100.0, 0.0]);
        }
        let (j, _) = find_jumps(&rec, ms[0], &ms[1..], true, &p);
        assert_eq!(j, vec![(150, 190)]);
    }

    #[test]
    fn a_jump_that_returns_as_its_partner_jumps_is_found_and_so_is_the_partners() {
        let model = MarkerModel::audiomaze32();
        let truth = truth();
        let p = SpikeParams::default();
        // The right foot (23-26) with 26 hidden throughout: three markers, two partners each.
        // 23 jumps 95 mm for 20 frames and returns in the frame 24 jumps 78 mm for 15.
        let (heel, toe) = (MarkerIndex(22), MarkerIndex(23));
        let mut rec = truth.clone();
        for f in 0..rec.frames() {
            rec.set_missing(f, MarkerIndex(25));
        }
        for f in 2000..2020 {
            shift(&mut rec, f, heel, [55.0, -55.0, 55.0]);
        }
        for f in 2020..2035 {
            shift(&mut rec, f, toe, [0.0, 78.0, 0.0]);
        }
        let found = |m: MarkerIndex| {
            let ps: Vec<MarkerIndex> = partners(&model, m)
                .into_iter()
                .filter(|&q| q != MarkerIndex(25))
                .collect();
            find_jumps(&rec, m, &ps, true, &p)
        };
        let (j, thr) = found(heel);
        assert_eq!(j, vec![(2000, 2020)], "heel, threshold {thr:?}");
        let (j, thr) = found(toe);
        assert_eq!(j, vec![(2020, 2035)], "toe, threshold {thr:?}");
        // The third marker did not jump.
        let (j, _) = found(MarkerIndex(24));
        assert!(j.is_empty(), "{j:?}");
    }

    #[test]
    fn a_single_frame_seen_between_gaps_is_removed_only_if_its_distances_are_off() {
        let model = MarkerModel::audiomaze32();
        let truth = truth();
        let p = SpikeParams::default();
        let m = MarkerIndex(2); // a head marker: six partners at constant distances
        let mut rec = truth.clone();
        // Seen at frames 3000 and 3010-3011 only, between hidden stretches.
        for f in (2990..3000).chain(3001..3010).chain(3012..3020) {
            rec.set_missing(f, m);
        }
        let run = |rec: &Recording| find_jumps_in_model(rec, &model, m, &p).0;
        assert!(run(&rec).is_empty(), "{:?}", run(&rec));
        shift(&mut rec, 3000, m, [0.0, 0.0, 220.0]);
        for f in 3010..3012 {
            shift(&mut rec, f, m, [40.0, 0.0, 0.0]);
        }
        assert_eq!(run(&rec), vec![(3000, 3001), (3010, 3012)]);
    }

    #[test]
    fn a_jump_in_the_last_or_first_frame_before_a_gap_is_found() {
        let model = MarkerModel::audiomaze32();
        let truth = truth();
        let p = SpikeParams::default();
        let m = MarkerIndex(2);
        let mut rec = truth.clone();
        // Hidden over 3000..3020; displaced 60 mm in the frame before and the frame after.
        for f in 3000..3020 {
            rec.set_missing(f, m);
        }
        let run = |rec: &Recording| find_jumps_in_model(rec, &model, m, &p).0;
        assert!(run(&rec).is_empty(), "{:?}", run(&rec));
        shift(&mut rec, 2999, m, [0.0, 60.0, 0.0]);
        assert_eq!(run(&rec), vec![(2999, 3000)]);
        shift(&mut rec, 3020, m, [-60.0, 0.0, 0.0]);
        assert_eq!(run(&rec), vec![(2999, 3000), (3020, 3021)]);
    }

    #[test]
    fn jumps_back_to_back_are_removed_as_one_excursion() {
        let model = MarkerModel::audiomaze32();
        let truth = truth();
        let p = SpikeParams::default();
        // Hand marker 16 (rigid) and the right elbow (13, non-rigid): 29 mm up for 9 frames,
        // then, without coming back, 24 mm off in another direction for 16 frames. No two of
        // the three steps are opposite (+A, B - A, -B), and none is big enough alone.
        for m in [15usize, 12] {
            let mut rec = truth.clone();
            let mi = MarkerIndex(m);
            for f in 2000..2009 {
                shift(&mut rec, f, mi, [0.0, 0.0, 29.0]);
            }
            for f in 2009..2025 {
                shift(&mut rec, f, mi, [20.0, 0.0, -14.0]);
            }
            let (j, thr) = find_jumps_in_model(&rec, &model, mi, &p);
            assert_eq!(j, vec![(2000, 2025)], "marker {}, threshold {thr:?}", m + 1);
            // A chain that does not come back within spike.max_jump_s stays: the same two
            // displacements with the second held for a second.
            let mut long = truth.clone();
            for f in 2000..2009 {
                shift(&mut long, f, mi, [0.0, 0.0, 29.0]);
            }
            for f in 2009..2009 + 480 {
                shift(&mut long, f, mi, [20.0, 0.0, -14.0]);
            }
            let (j, _) = find_jumps_in_model(&long, &model, mi, &p);
            assert!(
                j.iter().all(|&(a, b)| b <= 2009 || a >= 2009 + 480),
                "marker {}: {j:?}",
                m + 1
            );
        }
    }

    #[test]
    fn a_jump_seen_stepping_into_a_gap_and_out_of_it_is_removed_on_both_sides() {
        let model = MarkerModel::audiomaze32();
        let truth = truth();
        let p = SpikeParams::default();
        // Hand marker 16 (rigid) and the right elbow (13, non-rigid), hidden over 2004..2018;
        // displaced 30 mm from 2001 to 2030, across the gap: each step alone is under
        // spike.unpaired_share x the threshold.
        for m in [15usize, 12] {
            let mi = MarkerIndex(m);
            let mut rec = truth.clone();
            for f in 2004..2018 {
                rec.set_missing(f, mi);
            }
            let run = |rec: &Recording| find_jumps_in_model(rec, &model, mi, &p);
            assert!(run(&rec).0.is_empty(), "{:?}", run(&rec));
            for f in (2001..2004).chain(2018..2030) {
                shift(&mut rec, f, mi, [0.0, 21.0, 21.4]);
            }
            let (j, thr) = run(&rec);
            assert!(thr.is_some_and(|t| 30.0 < p.unpaired_share * t), "{thr:?}");
            assert_eq!(j, vec![(2001, 2004), (2018, 2030)], "marker {}", m + 1);
            // Back in the gap, and from 2030 on shifted the other way: the same two
            // opposite steps, but the stretch after the gap is where it belongs.
            let mut other = truth.clone();
            for f in 2004..2018 {
                other.set_missing(f, mi);
            }
            for f in 2001..2004 {
                shift(&mut other, f, mi, [0.0, 21.0, 21.4]);
            }
            for f in 2030..other.frames() {
                shift(&mut other, f, mi, [0.0, -21.0, -21.4]);
            }
            let (j, _) = run(&other);
            assert!(!j.contains(&(2018, 2030)), "marker {}: {j:?}", m + 1);
        }
    }

    #[test]
    fn a_jump_that_goes_on_behind_a_short_gap_is_removed_on_both_sides() {
        let model = MarkerModel::audiomaze32();
        let truth = truth();
        let p = SpikeParams::default();
        // The right elbow (13, non-rigid): displaced from 2000 for 14 frames, of which 2010 and
        // 2011 are hidden; then hidden again from 2014.
        let m = MarkerIndex(12);
        let mut rec = truth.clone();
        for f in (2010..2012).chain(2014..2040) {
            rec.set_missing(f, m);
        }
        let run = |rec: &Recording| find_jumps_in_model(rec, &model, m, &p).0;
        assert!(run(&rec).is_empty(), "{:?}", run(&rec));
        // Displaced by its mirror image through the plane of its partners whose distance to it
        // is stable (the hand's): those distances, all a run of two frames has to vote with,
        // stay as they were, and only the jump before the gap tells.
        let at = |f: usize, j: MarkerIndex| {
            let p = truth.position_mm(f, j).expect("the truth is complete");
            Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
        };
        let stable: Vec<MarkerIndex> = partners(&model, m)
            .into_iter()
            .filter(|&j| {
                let d: Vec<f64> = (0..truth.frames())
                    .map(|f| (at(f, m) - at(f, j)).norm())
                    .collect();
                robust_spread(&d).is_some_and(|(_, s)| s <= SHORT_RUN_MAX_SPREAD_MM)
            })
            .collect();
        assert!(stable.len() >= 3, "{stable:?}");
        let (a, b, c) = (
            at(2000, stable[0]),
            at(2000, stable[1]),
            at(2000, stable[2]),
        );
        let normal = (b - a).cross(&(c - a)).normalize();
        let e = at(2000, m);
        let by = -2.0 * (e - a).dot(&normal) * normal;
        assert!(by.norm() > 60.0, "{}", by.norm());
        for f in (2000..2010).chain(2012..2014) {
            shift(&mut rec, f, m, [by.x as f32, by.y as f32, by.z as f32]);
        }
        assert_eq!(run(&rec), vec![(2000, 2010), (2012, 2014)]);
        // Back where it belongs behind the gap: only the jump before it.
        let mut back = rec.clone();
        for f in 2012..2014 {
            let t = truth.position_mm(f, m).expect("truth");
            back.set(f, m, t, Provenance::MEASURED);
        }
        assert_eq!(run(&back), vec![(2000, 2010)]);
    }

    #[test]
    fn a_short_run_seen_between_gaps_is_removed_only_if_displaced() {
        let model = MarkerModel::audiomaze32();
        let truth = truth();
        let p = SpikeParams::default();
        let m = MarkerIndex(2);
        let mut rec = truth.clone();
        // Seen for 6 frames (3010..3016) between hidden stretches: no step inside.
        for f in (2990..3010).chain(3016..3030) {
            rec.set_missing(f, m);
        }
        let run = |rec: &Recording| find_jumps_in_model(rec, &model, m, &p).0;
        assert!(run(&rec).is_empty(), "{:?}", run(&rec));
        for f in 3010..3016 {
            shift(&mut rec, f, m, [0.0, 0.0, 40.0]);
        }
        assert_eq!(run(&rec), vec![(3010, 3016)]);
    }
}
