//! The same-posture stage over long demo recordings (10 min, 30 min and 1 h at 480 Hz by
//! default; `MOCAPFIX_BENCH_NONRIGID_S=600,1800` sets the lengths in seconds), to show that
//! its time grows about linearly with the length. The demo's non-rigid markers have about
//! 5.5 % of their samples missing or flagged by the same-posture check (the dead right knee,
//! which has no donors, aside); the bench hides 0.5 s of each of them in every 10 s on top
//! (staggered), so that about 10 % need repair.
//!
//! `cargo bench --bench nonrigid`. The time includes fitting every rigid body in every frame.

// A test (or benchmark) may panic where library code may not.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use mocapfix::demo::{DemoConfig, generate};
use mocapfix::engine::run::run;
use mocapfix::engine::stage::Unattended;
use mocapfix::engine::stages::posture::{self, classify};
use mocapfix::model::MarkerModel;
use std::time::Duration;

fn lengths() -> Vec<f64> {
    std::env::var("MOCAPFIX_BENCH_NONRIGID_S")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![600.0, 1800.0, 3600.0])
}

/// The share of the non-rigid samples (dead markers aside) that are missing or that the
/// same-posture check flags.
fn missing_or_bad_share(rec: &mocapfix::model::Recording, model: &MarkerModel) -> f64 {
    let pp = &model.params.posture;
    let (mut todo, mut total) = (0usize, 0usize);
    for nr in &model.non_rigid {
        let valid = (0..rec.frames())
            .filter(|&f| rec.is_valid(f, nr.marker))
            .count();
        if valid == 0 {
            continue;
        }
        let (bad, _) = classify(rec, nr, &model.params.distance, pp);
        todo += rec.frames() - valid + bad.iter().filter(|b| **b).count();
        total += rec.frames();
    }
    todo as f64 / total.max(1) as f64
}

fn posture(c: &mut Criterion) {
    let model = MarkerModel::audiomaze32();
    let mut g = c.benchmark_group("nonrigid");
    g.sample_size(10).measurement_time(Duration::from_secs(60));
    for s in lengths() {
        let mut rec = generate(&DemoConfig {
            seconds: s,
            ..Default::default()
        })
        .recording;
        let rate = rec.rate_hz();
        for (k, nr) in model.non_rigid.iter().enumerate() {
            for f in 0..rec.frames() {
                let t = f as f64 / rate + k as f64 * 1.3;
                if t % 10.0 < 0.5 {
                    rec.set_missing(f, nr.marker);
                }
            }
        }
        let share = missing_or_bad_share(&rec, &model);
        eprintln!(
            "{s} s: {:.1} % of the non-rigid samples to repair",
            share * 100.0
        );
        g.bench_function(format!("same_posture_{s}s_480hz"), |b| {
            b.iter(|| {
                let mut study = vec![vec![rec.clone()]];
                run(&mut study, &model, &[&posture::STAGE], &Unattended)
            })
        });
    }
    g.finish();
}

criterion_group!(benches, posture);
criterion_main!(benches);
