//! Interpolation over time: natural cubic splines, PCHIP (Fritsch-Carlson), a zero-phase
//! low-pass of the knots, and gap filling of one trajectory with a maximum gap length.
//!
//! Written here rather than taken from a crate: the spline crates (splines, enterpolation,
//! bspline) offer Catmull-Rom, Bezier and B-spline curves but not the two interpolants the
//! motion-capture literature compares (natural cubic and shape-preserving PCHIP) on irregular
//! knots; both are a few dozen lines (a tridiagonal solve, and the Fritsch-Carlson slopes).
//! The low-pass is the `biquad` crate's Butterworth section, run forward and backward.

use biquad::{Biquad, Coefficients, DirectForm2Transposed, Q_BUTTERWORTH_F64, ToHertz, Type};
use serde::{Deserialize, Serialize};

/// The interpolant used to bridge a gap.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Interpolant {
    /// Natural cubic spline (zero second derivative at the end knots).
    #[default]
    Spline,
    /// Piecewise cubic Hermite, shape preserving (no overshoot), after Fritsch and Carlson.
    Pchip,
}

/// A piecewise cubic over knots `t` (strictly increasing): value `y` and slope `d` per knot.
#[derive(Clone, Debug)]
pub struct PiecewiseCubic {
    t: Vec<f64>,
    y: Vec<f64>,
    d: Vec<f64>,
}

impl PiecewiseCubic {
    /// The natural cubic spline through the knots, or None with fewer than 2 knots or knots
    /// not strictly increasing.
    pub fn natural(t: &[f64], y: &[f64]) -> Option<Self> {
        let n = check_knots(t, y)?;
        if n == 2 {
            let s = (y[1] - y[0]) / (t[1] - t[0]);
            return Some(Self::hermite(t, y, vec![s, s]));
        }
        // Second derivatives m: natural ends m0 = m(n-1) = 0; Thomas algorithm on the rest.
        let h: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
        let mut diag = vec![0.0; n];
        let mut rhs = vec![0.0; n];
        let mut upper = vec![0.0; n];
        for i in 1..n - 1 {
            diag[i] = 2.0 * (h[i - 1] + h[i]);
            upper[i] = h[i];
            rhs[i] = 6.0 * ((y[i + 1] - y[i]) / h[i] - (y[i] - y[i - 1]) / h[i - 1]);
        }
        // Forward sweep over rows 1..n-2 (row i has lower h[i-1], diag, upper h[i]).
        for i in 2..n - 1 {
            let w = h[i - 1] / diag[i - 1];
            diag[i] -= w * upper[i - 1];
            rhs[i] -= w * rhs[i - 1];
        }
        let mut m = vec![0.0; n];
        for i in (1..n - 1).rev() {
            m[i] = (rhs[i] - upper[i] * m[i + 1]) / diag[i];
        }
        // Slopes at the knots from the second derivatives.
        let mut d = vec![0.0; n];
        for i in 0..n - 1 {
            d[i] = (y[i + 1] - y[i]) / h[i] - h[i] * (2.0 * m[i] + m[i + 1]) / 6.0;
        }
        d[n - 1] = (y[n - 1] - y[n - 2]) / h[n - 2] + h[n - 2] * (m[n - 2] + 2.0 * m[n - 1]) / 6.0;
        Some(Self::hermite(t, y, d))
    }

    /// The shape-preserving PCHIP through the knots (Fritsch-Carlson slopes with the
    /// weighted harmonic mean, one-sided three-point ends as in MATLAB's pchip).
    pub fn pchip(t: &[f64], y: &[f64]) -> Option<Self> {
        let n = check_knots(t, y)?;
        let h: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
        let delta: Vec<f64> = (0..n - 1).map(|i| (y[i + 1] - y[i]) / h[i]).collect();
        if n == 2 {
            return Some(Self::hermite(t, y, vec![delta[0], delta[0]]));
        }
        let mut d = vec![0.0; n];
        for i in 1..n - 1 {
            let (a, b) = (delta[i - 1], delta[i]);
            if a * b > 0.0 {
                let (w1, w2) = (2.0 * h[i] + h[i - 1], h[i] + 2.0 * h[i - 1]);
                d[i] = (w1 + w2) / (w1 / a + w2 / b);
            }
        }
        let end = |h0: f64, h1: f64, d0: f64, d1: f64| {
            let s = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1);
            if s.signum() != d0.signum() {
                0.0
            } else if d0.signum() != d1.signum() && s.abs() > 3.0 * d0.abs() {
                3.0 * d0
            } else {
                s
            }
        };
        d[0] = end(h[0], h[1], delta[0], delta[1]);
        d[n - 1] = end(h[n - 2], h[n - 3], delta[n - 2], delta[n - 3]);
        Some(Self::hermite(t, y, d))
    }

    fn hermite(t: &[f64], y: &[f64], d: Vec<f64>) -> Self {
        PiecewiseCubic {
            t: t.to_vec(),
            y: y.to_vec(),
            d,
        }
    }

    /// The value at `x`; outside the knots, the end cubic extended.
    pub fn eval(&self, x: f64) -> f64 {
        let n = self.t.len();
        let i = self.t.partition_point(|&k| k <= x).clamp(1, n - 1) - 1;
        let h = self.t[i + 1] - self.t[i];
        let s = (x - self.t[i]) / h;
        let (s2, s3) = (s * s, s * s * s);
        let h00 = 2.0 * s3 - 3.0 * s2 + 1.0;
        let h10 = s3 - 2.0 * s2 + s;
        let h01 = -2.0 * s3 + 3.0 * s2;
        let h11 = s3 - s2;
        h00 * self.y[i] + h10 * h * self.d[i] + h01 * self.y[i + 1] + h11 * h * self.d[i + 1]
    }
}

/// The least-squares line through `y` (at 0, 1, ...) evaluated at its first sample, or at
/// its last with `at_end`.
/// A least-squares line through `y` (at 0, 1, ...): its value at the first or last sample, and
/// its slope per sample.
fn line_end(y: &[f64], at_end: bool) -> (f64, f64) {
    let n = y.len() as f64;
    let mx = (n - 1.0) / 2.0;
    let my = y.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, v) in y.iter().enumerate() {
        let dx = i as f64 - mx;
        sxy += dx * (v - my);
        sxx += dx * dx;
    }
    let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    (
        my + slope * (if at_end { n - 1.0 } else { 0.0 } - mx),
        slope,
    )
}

fn check_knots(t: &[f64], y: &[f64]) -> Option<usize> {
    let n = t.len();
    (n >= 2 && y.len() == n && t.windows(2).all(|w| w[1] > w[0])).then_some(n)
}

/// Zero-phase second-order Butterworth low-pass (forward and backward, so a fourth-order
/// magnitude response), with the ends padded by odd reflection to keep the edges from
/// ringing. Leaves the data as is when the cutoff is not below the Nyquist frequency or the
/// series is too short to pad.
pub fn lowpass_zero_phase(y: &mut [f64], rate_hz: f64, cutoff_hz: f64) {
    let n = y.len();
    if n < 4 || !(cutoff_hz > 0.0 && cutoff_hz < rate_hz / 2.0) {
        return;
    }
    let Ok(coeffs) = Coefficients::<f64>::from_params(
        Type::LowPass,
        rate_hz.hz(),
        cutoff_hz.hz(),
        Q_BUTTERWORTH_F64,
    ) else {
        return;
    };
    // About three time constants of padding at the cutoff: the start-up transient dies out
    // in it. Within the series the padding is its odd reflection; beyond (a series shorter
    // than the padding) the end line continued, so that short series are not pulled about by
    // the transient (a 4-sample line once moved by 4 units).
    let pad = ((3.0 * rate_hz / cutoff_hz) as usize).max(1);
    // Reflect about a line fitted to the samples near each end rather than about the end
    // sample itself, which would pin the filtered edge to that sample's noise.
    let w = ((rate_hz / cutoff_hz / 2.0) as usize).clamp(2, n);
    let ((p0, s0), (pn, sn)) = (line_end(&y[..w], false), line_end(&y[n - w..], true));
    let mut buf = Vec::with_capacity(n + 2 * pad);
    buf.extend((1..=pad).rev().map(|k| match y.get(k) {
        Some(v) if k < n => 2.0 * p0 - v,
        _ => p0 - s0 * k as f64,
    }));
    buf.extend_from_slice(y);
    buf.extend((1..=pad).map(|k| match k < n {
        true => 2.0 * pn - y[n - 1 - k],
        false => pn + sn * k as f64,
    }));
    for _ in 0..2 {
        let mut f = DirectForm2Transposed::<f64>::new(coeffs);
        // Start in steady state at the first value to avoid a step response.
        let first = buf[0];
        for _ in 0..pad {
            f.run(first);
        }
        for v in buf.iter_mut() {
            *v = f.run(*v);
        }
        buf.reverse();
    }
    y.copy_from_slice(&buf[pad..pad + n]);
}

/// How to bridge gaps over time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TemporalOptions {
    pub interpolant: Interpolant,
    /// Gaps longer than this stay missing.
    pub max_gap_s: f64,
    /// Low-pass cutoff for the knots on either side (0: none).
    pub lowpass_hz: f64,
    /// Knots taken on either side of a gap: this long, or the gap's own length if longer
    /// (capped at 1 s), within the present run next to the gap.
    pub context_s: f64,
}

impl Default for TemporalOptions {
    fn default() -> Self {
        TemporalOptions {
            interpolant: Interpolant::Spline,
            max_gap_s: 1.0,
            lowpass_hz: 10.0,
            context_s: 0.1,
        }
    }
}

/// The gaps of one trajectory bridged and left.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct GapCounts {
    pub gaps_filled: usize,
    pub samples_filled: usize,
    /// Gaps longer than the limit, or at the start or end of the recording.
    pub gaps_left: usize,
    pub samples_left: usize,
}

/// Maximal runs of `None` in `series` as half-open ranges.
pub fn missing_runs<T>(series: &[Option<T>]) -> Vec<(usize, usize)> {
    let mut runs = Vec::new();
    let mut start = None;
    for (i, v) in series.iter().enumerate() {
        match (v.is_none(), start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                runs.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        runs.push((s, series.len()));
    }
    runs
}

/// How many stretches, half a gap apart, a stage that tests its method beside a gap tries on
/// each side of it ([`stretches_beside`]).
pub const TEST_STRETCH_TRIES: usize = 8;

/// Where a stage tests its method beside the gap `a..b`: the first frame of the nearest
/// stretch of the gap's length on each side for which `ok` holds (before: ending before `a`;
/// after: from `b + 1`; [`TEST_STRETCH_TRIES`] tries each, half a gap apart).
pub fn stretches_beside(a: usize, b: usize, ok: impl Fn(usize) -> bool) -> [Option<usize>; 2] {
    let len = b - a;
    let step = (len / 2).max(1);
    let before = (1..=TEST_STRETCH_TRIES)
        .filter_map(|k| a.checked_sub(1 + k * step).filter(|&s| s + len < a))
        .find(|&s| ok(s));
    let after = (0..TEST_STRETCH_TRIES)
        .map(|k| b + 1 + k * step)
        .find(|&s| ok(s));
    [before, after]
}

/// Context frames [`bridge_gap`] reads on either side of a gap of `gap` frames.
pub fn context_frames(gap: usize, rate_hz: f64, opts: &TemporalOptions) -> usize {
    ((opts.context_s * rate_hz).ceil() as usize)
        .max(gap.min(rate_hz as usize))
        .max(2)
}

/// Interpolates `series[a..b]` (all missing) from the present samples on either side.
/// Returns None when one side has no sample.
pub fn bridge_gap<const D: usize>(
    series: &[Option<[f64; D]>],
    a: usize,
    b: usize,
    rate_hz: f64,
    opts: &TemporalOptions,
) -> Option<Vec<[f64; D]>> {
    if a == 0 || b >= series.len() || a >= b {
        return None;
    }
    let gap = b - a;
    let ctx = context_frames(gap, rate_hz, opts);
    let left: Vec<usize> = (a.saturating_sub(ctx)..a)
        .rev()
        .take_while(|&i| series[i].is_some())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    let right: Vec<usize> = (b..(b + ctx).min(series.len()))
        .take_while(|&i| series[i].is_some())
        .collect();
    if left.is_empty() || right.is_empty() {
        return None;
    }
    let mut out = vec![[0.0; D]; gap];
    for k in 0..D {
        let side = |idx: &[usize]| -> Vec<f64> {
            let mut v: Vec<f64> = idx
                .iter()
                .filter_map(|&i| series[i].map(|p| p[k]))
                .collect();
            if opts.lowpass_hz > 0.0 {
                lowpass_zero_phase(&mut v, rate_hz, opts.lowpass_hz);
            }
            v
        };
        let (yl, yr) = (side(&left), side(&right));
        let t: Vec<f64> = left.iter().chain(&right).map(|&i| i as f64).collect();
        let y: Vec<f64> = yl.into_iter().chain(yr).collect();
        let curve = match opts.interpolant {
            Interpolant::Spline => PiecewiseCubic::natural(&t, &y)?,
            Interpolant::Pchip => PiecewiseCubic::pchip(&t, &y)?,
        };
        for (j, o) in out.iter_mut().enumerate() {
            o[k] = curve.eval((a + j) as f64);
        }
    }
    Some(out)
}

/// Fills every gap of `series` up to the maximum length; returns the fills (frame, value)
/// and the counts.
pub fn fill_gaps<const D: usize>(
    series: &[Option<[f64; D]>],
    rate_hz: f64,
    opts: &TemporalOptions,
) -> (Vec<(usize, [f64; D])>, GapCounts) {
    let max_frames = (opts.max_gap_s * rate_hz).floor() as usize;
    let mut fills = Vec::new();
    let mut counts = GapCounts::default();
    for (a, b) in missing_runs(series) {
        let bridged = if b - a <= max_frames {
            bridge_gap(series, a, b, rate_hz, opts)
        } else {
            None
        };
        match bridged {
            Some(v) => {
                counts.gaps_filled += 1;
                counts.samples_filled += b - a;
                fills.extend(v.into_iter().enumerate().map(|(j, p)| (a + j, p)));
            }
            None => {
                counts.gaps_left += 1;
                counts.samples_left += b - a;
            }
        }
    }
    (fills, counts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_spline_reproduces_a_line_and_interpolates_the_knots() {
        let t = [0.0, 1.0, 2.5, 4.0];
        let y = [1.0, 3.0, 6.0, 9.0];
        let s = PiecewiseCubic::natural(&t, &y).unwrap();
        for (&x, &v) in t.iter().zip(&y) {
            assert!((s.eval(x) - v).abs() < 1e-12);
        }
        assert!((s.eval(3.0) - 7.0).abs() < 1e-12, "{}", s.eval(3.0));
        // A natural spline of a sine is close to the sine between dense knots.
        let t: Vec<f64> = (0..50).map(|i| i as f64 * 0.1).collect();
        let y: Vec<f64> = t.iter().map(|x: &f64| x.sin()).collect();
        let s = PiecewiseCubic::natural(&t, &y).unwrap();
        assert!((s.eval(2.55) - 2.55f64.sin()).abs() < 1e-4);
    }

    #[test]
    fn pchip_does_not_overshoot_a_step() {
        let t = [0.0, 1.0, 2.0, 3.0, 4.0];
        let y = [0.0, 0.0, 1.0, 1.0, 1.0];
        let p = PiecewiseCubic::pchip(&t, &y).unwrap();
        let s = PiecewiseCubic::natural(&t, &y).unwrap();
        let xs: Vec<f64> = (0..=400).map(|i| i as f64 / 100.0).collect();
        assert!(
            xs.iter()
                .all(|&x| (-1e-12..=1.0 + 1e-12).contains(&p.eval(x)))
        );
        assert!(xs.iter().any(|&x| s.eval(x) > 1.01 || s.eval(x) < -0.01));
    }

    #[test]
    fn bad_knots_are_refused() {
        assert!(PiecewiseCubic::natural(&[0.0], &[1.0]).is_none());
        assert!(PiecewiseCubic::natural(&[0.0, 0.0, 1.0], &[1.0, 2.0, 3.0]).is_none());
        assert!(PiecewiseCubic::pchip(&[0.0, 1.0], &[1.0]).is_none());
    }

    #[test]
    fn lowpass_keeps_a_line_at_every_length() {
        for n in 4..200 {
            let line: Vec<f64> = (0..n).map(|i| 3.0 + 0.5 * i as f64).collect();
            let mut y = line.clone();
            lowpass_zero_phase(&mut y, 480.0, 10.0);
            let worst = y
                .iter()
                .zip(&line)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(worst < 0.05, "n = {n}: a line moved by {worst}");
        }
    }

    #[test]
    fn lowpass_keeps_slow_motion_and_removes_fast_noise() {
        let rate = 480.0;
        let clean: Vec<f64> = (0..960)
            .map(|i| (i as f64 / rate * std::f64::consts::TAU).sin() * 100.0)
            .collect();
        let mut noisy: Vec<f64> = clean
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i % 2 == 0 { 2.0 } else { -2.0 })
            .collect();
        lowpass_zero_phase(&mut noisy, rate, 10.0);
        let worst = clean
            .iter()
            .zip(&noisy)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.5, "worst {worst}");
    }

    #[test]
    fn gaps_are_filled_up_to_the_limit_only() {
        let rate = 100.0;
        let mut s: Vec<Option<[f64; 1]>> = (0..1000)
            .map(|i| Some([(i as f64 / rate).sin() * 50.0]))
            .collect();
        let truth = s.clone();
        for v in &mut s[100..120] {
            *v = None; // 0.2 s: filled
        }
        for v in &mut s[300..500] {
            *v = None; // 2 s: left
        }
        for v in &mut s[0..5] {
            *v = None; // at the start: left
        }
        let opts = TemporalOptions {
            max_gap_s: 1.0,
            ..Default::default()
        };
        let (fills, counts) = fill_gaps(&s, rate, &opts);
        assert_eq!(counts.gaps_filled, 1);
        assert_eq!(counts.samples_filled, 20);
        assert_eq!(counts.gaps_left, 2);
        assert_eq!(counts.samples_left, 205);
        for (f, v) in fills {
            assert!((100..120).contains(&f));
            assert!((v[0] - truth[f].unwrap()[0]).abs() < 0.05, "{f}: {v:?}");
        }
    }
}
