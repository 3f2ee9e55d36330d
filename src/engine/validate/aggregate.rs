//! Validation's tallies: the errors of each hidden sample, kept per scenario, method and
//! marker, and turned into rows (per marker, per rigid body for marker gaps, and "all").

use super::{Method, Row, Scenario};
use std::collections::BTreeMap;

/// The distance (mm) between a stored sample and an estimate.
pub(super) fn distance_mm(a: [f32; 3], b: [f64; 3]) -> f64 {
    (0..3)
        .map(|k| (a[k] as f64 - b[k]).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// One row from the errors of its hidden samples.
#[allow(clippy::too_many_arguments)]
pub(super) fn row(
    method: Method,
    scenario: Scenario,
    marker: String,
    gap_s: f64,
    mask: Option<String>,
    trials: usize,
    mut e: Vec<f64>,
    unfilled: usize,
) -> Row {
    e.sort_by(|a, b| a.total_cmp(b));
    let pick = |q: f64| crate::model::stats::quantile_sorted(&e, q);
    Row {
        method,
        scenario,
        marker,
        gap_s,
        mask,
        trials,
        n: e.len(),
        unfilled,
        median_mm: pick(0.5),
        p90_mm: pick(0.9),
        rmse_mm: (!e.is_empty())
            .then(|| (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()),
        expected_mm: None,
    }
}

/// One marker's (or body's) errors, samples left unfilled, and trials placed.
#[derive(Clone, Debug, Default)]
pub(super) struct MarkerErrors {
    pub label: String,
    /// The rigid body it belongs to (marker gaps), for the per-body rows.
    pub body: String,
    pub errors: Vec<f64>,
    pub unfilled: usize,
    pub trials: usize,
}

/// The errors of one gap-length spec, by (scenario, method), each a list per target in the
/// order tried.
#[derive(Default)]
pub(super) struct Tally(BTreeMap<(Scenario, Method), Vec<MarkerErrors>>);

impl Tally {
    pub fn push(&mut self, scenario: Scenario, method: Method, errors: MarkerErrors) {
        self.0.entry((scenario, method)).or_default().push(errors);
    }

    /// The rows, scenario by scenario and method by method: one per marker, for marker gaps
    /// one per rigid body (`body:NAME`), then `all`.
    pub fn rows(self, gap_s: f64, mask: Option<String>) -> Vec<Row> {
        let mut out = Vec::new();
        for ((scenario, method), per_marker) in self.0 {
            let mut all = Vec::new();
            let (mut all_unfilled, mut all_trials) = (0, 0);
            let mut bodies: Vec<MarkerErrors> = Vec::new();
            for me in per_marker {
                all.extend_from_slice(&me.errors);
                all_unfilled += me.unfilled;
                all_trials += me.trials;
                if scenario == Scenario::Marker {
                    if bodies.last().is_none_or(|b| b.body != me.body) {
                        bodies.push(MarkerErrors {
                            label: format!("body:{}", me.body),
                            body: me.body.clone(),
                            ..Default::default()
                        });
                    }
                    if let Some(b) = bodies.last_mut() {
                        b.errors.extend_from_slice(&me.errors);
                        b.unfilled += me.unfilled;
                        b.trials += me.trials;
                    }
                }
                out.push(row(
                    method,
                    scenario,
                    me.label,
                    gap_s,
                    mask.clone(),
                    me.trials,
                    me.errors,
                    me.unfilled,
                ));
            }
            for b in bodies {
                out.push(row(
                    method,
                    scenario,
                    b.label,
                    gap_s,
                    mask.clone(),
                    b.trials,
                    b.errors,
                    b.unfilled,
                ));
            }
            out.push(row(
                method,
                scenario,
                "all".into(),
                gap_s,
                mask.clone(),
                all_trials,
                all,
                all_unfilled,
            ));
        }
        out
    }
}
