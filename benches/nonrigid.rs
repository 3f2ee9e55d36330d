//! The same-posture stage over long demo recordings (10 min, 30 min and 1 h at 480 Hz by
//! default; `MOCAPFIX_BENCH_NONRIGID_S=600,1800` sets the lengths in seconds), to show that
//! its time grows about linearly with the length. The demo's non-rigid markers have about
//! 5 % of their samples missing or flagged by the same-posture check (the dead right knee,
//! which has no donors, aside).
//!
//! `cargo bench --bench nonrigid`. The time includes fitting every rigid body in every frame.

use criterion::{Criterion, criterion_group, criterion_main};
use mocapfix::demo::{DemoConfig, generate};
use mocapfix::engine::nonrigid::{NonRigidStages, correct_nonrigid};
use mocapfix::model::MarkerModel;
use std::time::Duration;

fn lengths() -> Vec<f64> {
    std::env::var("MOCAPFIX_BENCH_NONRIGID_S")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![600.0, 1800.0, 3600.0])
}

fn posture(c: &mut Criterion) {
    let model = MarkerModel::audiomaze32();
    let mut g = c.benchmark_group("nonrigid");
    g.sample_size(10).measurement_time(Duration::from_secs(60));
    for s in lengths() {
        let demo = generate(&DemoConfig {
            seconds: s,
            ..Default::default()
        });
        let stages = NonRigidStages {
            outlier: false,
            posture: true,
            pca: false,
        };
        g.bench_function(format!("same_posture_{s}s_480hz"), |b| {
            b.iter(|| correct_nonrigid(&demo.recording, &model, stages))
        });
    }
    g.finish();
}

criterion_group!(benches, posture);
criterion_main!(benches);
