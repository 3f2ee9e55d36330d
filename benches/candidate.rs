//! The PCA candidate (`engine::gpca`, the expected-error pass's largest cost) on every gap of
//! 0.04 s or more of a 20 s demo as generated (its own occlusions; the dead knee, which has
//! no gaps, aside), with the model's bodies and local frames as the pass runs it. Prints the
//! gaps offered and the time per gap; run it with `RAYON_NUM_THREADS=1` for one core's.
//!
//! `cargo bench --bench candidate`.

// A test (or benchmark) may panic where library code may not.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use mocapfix::demo::{DemoConfig, generate};
use mocapfix::engine::gpca::{GpcaOptions, bodies_of, candidates_for, offered_gaps};
use mocapfix::model::MarkerModel;
use std::time::{Duration, Instant};

fn candidate(c: &mut Criterion) {
    let model = MarkerModel::audiomaze32();
    let rec = generate(&DemoConfig {
        seconds: 20.0,
        ..Default::default()
    })
    .recording;
    let bodies = bodies_of(&model);
    let opts = GpcaOptions {
        window_s: model.params.expected.pca_window_s,
        min_gap_s: 0.04,
        markers: model.marker_count,
        bodies: &bodies,
        local_frames: true,
    };
    let gaps = offered_gaps(&rec, &opts, &|_, _| true);
    let n: usize = gaps.iter().map(Vec::len).sum();
    let t = Instant::now();
    let offered = candidates_for(&rec, &opts, &gaps);
    let once = t.elapsed().as_secs_f64();
    // (Keeps the values alive until here, as the pass does.)
    let some =
        (0..rec.frames()).any(|f| (0..model.marker_count).any(|m| offered.at(f, m).is_some()));
    assert!(some, "the candidate offers values");
    eprintln!(
        "{n} gaps: {:.2} ms per gap (one run, {} threads)",
        once * 1e3 / n.max(1) as f64,
        rayon::current_num_threads()
    );
    let mut g = c.benchmark_group("candidate");
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    g.bench_function("demo_20s_all_gaps", |b| {
        b.iter(|| candidates_for(&rec, &opts, &gaps))
    });
    g.finish();
}

criterion_group!(benches, candidate);
criterion_main!(benches);
