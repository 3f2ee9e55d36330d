//! The PCA over all markers (`engine::gpca`) on its own, in the LWPCA benchmark's design:
//! 3, 6 or 9 markers of a complete recording hidden together for 370 frames, 10 trials each
//! (markers and window from a fixed seed), mean absolute error per coordinate of the hidden
//! samples against the recording.
//!
//! `cargo run --release --example gpca_lwpca -- cmu_135_02.c3d [WINDOW_S]`
//!
//! With `--mask MASK.c3d` (the recording with some samples missing, as `benches/lwpca.py`
//! writes them), it fills the mask's missing samples instead and prints one JSON line
//! (`mae_per_coordinate_mm`, `filled`, `hidden`), so the estimator alone and the whole
//! pipeline are scored on the same masks.

use anyhow::{Context, Result, bail};
use mocapfix::engine::gpca::{GpcaOptions, bodies_of, candidates};
use mocapfix::model::MarkerIndex;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .cloned()
        .context("give a complete recording, e.g. cmu_135_02.c3d")?;
    if args.get(2).map(String::as_str) == Some("--mask") {
        let mask = args.get(3).context("--mask needs a file")?;
        return score_mask(&path, mask);
    }
    let window_s: f64 = match args.get(2) {
        Some(s) => s.parse().context("WINDOW_S must be a number of seconds")?,
        None => 60.0,
    };
    let (truth, _, bodies) = open_with_bodies(&path)?;
    let (t, m) = (truth.frames(), truth.markers());
    if t <= 370 || m < 12 {
        bail!("{path}: needs more than 370 frames and at least 12 markers");
    }
    // A fixed linear congruential sequence: the same masks on every run.
    let mut state: u64 = 12345;
    let mut draw = |n: usize| {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((state >> 33) as usize) % n
    };
    for k in [3usize, 6, 9] {
        let mut maes = Vec::new();
        let mut unfilled = 0;
        for _ in 0..10 {
            let mut obs = truth.clone();
            let mut hidden = Vec::new();
            while hidden.len() < k {
                let x = draw(m);
                if !hidden.contains(&x) {
                    hidden.push(x);
                }
            }
            let a = draw(t - 370);
            for &h in &hidden {
                for f in a..a + 370 {
                    obs.set_missing(f, MarkerIndex(h));
                }
            }
            let opts = GpcaOptions {
                window_s,
                min_gap_s: 0.1,
                markers: m,
                bodies: &bodies,
                local_frames: true,
            };
            let c = candidates(&obs, &opts);
            let (mut sum, mut n) = (0.0, 0usize);
            for &h in &hidden {
                for f in a..a + 370 {
                    let (p, Some(q)) = (
                        c.at(f, h).map_or([f32::NAN; 3], |x| x.0),
                        truth.position_mm(f, MarkerIndex(h)),
                    ) else {
                        continue;
                    };
                    if p[0].is_nan() {
                        unfilled += 1;
                        continue;
                    }
                    for i in 0..3 {
                        sum += (p[i] as f64 - q[i] as f64).abs();
                        n += 1;
                    }
                }
            }
            maes.push(sum / n.max(1) as f64);
        }
        let mean = maes.iter().sum::<f64>() / maes.len() as f64;
        let (lo, hi) = maes
            .iter()
            .fold((f64::MAX, 0.0f64), |(l, h), &x| (l.min(x), h.max(x)));
        println!(
            "{k} markers: MAE per coordinate {mean:.2} mm (trials {lo:.2} to {hi:.2}); {unfilled} hidden samples unfilled"
        );
    }
    Ok(())
}

/// Fill the samples `mask` lacks and `truth` has, print the score as one JSON line.
fn score_mask(truth_path: &str, mask_path: &str) -> Result<()> {
    let (truth, model, bodies) = open_with_bodies(truth_path)?;
    // Bound to the recording's model, so the mask's markers are in the same order.
    let mask = mocapfix::workflow::open::open(
        std::path::Path::new(mask_path),
        &Default::default(),
        model.as_ref(),
    )?
    .recording;
    let (t, m) = (truth.frames(), truth.markers());
    if mask.frames() != t || mask.markers() != m {
        bail!(
            "{mask_path}: {} frames x {} markers, the recording has {t} x {m}",
            mask.frames(),
            mask.markers()
        );
    }
    let opts = GpcaOptions {
        window_s: 60.0,
        min_gap_s: 0.1,
        markers: m,
        bodies: &bodies,
        local_frames: true,
    };
    let c = candidates(&mask, &opts);
    let (mut sum, mut n, mut hidden, mut filled) = (0.0, 0usize, 0usize, 0usize);
    for f in 0..t {
        for h in 0..m {
            let (Some(q), None) = (
                truth.position_mm(f, MarkerIndex(h)),
                mask.position_mm(f, MarkerIndex(h)),
            ) else {
                continue;
            };
            hidden += 1;
            let p = c.at(f, h).map_or([f32::NAN; 3], |x| x.0);
            if p[0].is_nan() {
                continue;
            }
            filled += 1;
            for i in 0..3 {
                sum += (p[i] as f64 - q[i] as f64).abs();
                n += 1;
            }
        }
    }
    let mae = if n > 0 {
        format!("{:.4}", sum / n as f64)
    } else {
        "null".to_string()
    };
    println!("{{\"mae_per_coordinate_mm\": {mae}, \"filled\": {filled}, \"hidden\": {hidden}}}");
    Ok(())
}

/// The recording at `path` (bound to the model its labels match, if any), that model and its
/// rigid bodies (0-based markers; none without a model).
fn open_with_bodies(
    path: &str,
) -> Result<(
    mocapfix::model::Recording,
    Option<mocapfix::model::MarkerModel>,
    Vec<Vec<usize>>,
)> {
    let block =
        mocapfix::workflow::open::open(std::path::Path::new(path), &Default::default(), None)?;
    let model = block.model().ok().cloned();
    let bodies = model.as_ref().map(bodies_of).unwrap_or_default();
    Ok((block.recording, model, bodies))
}
