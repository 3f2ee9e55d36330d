//! Runs a plan of catalogue stages over a study in memory (`study[s][b]`: block b of subject
//! s, each in model order), the one way every caller runs stages: the command line, the app,
//! batch runs. Block-wise stages and the summarise and apply steps of grouped stages run
//! over the blocks in parallel (rayon; the caller's pool decides how many at once); body
//! poses are fitted once per block and kept while the stages leave rigid bodies alone.

use super::stage::{
    BlockAt, BlockContext, Control, PoseCache, Report, Run, Scope, Section, Share, Stage,
    StageError, Summary, WholeContext, check,
};
use crate::model::{MarkerModel, Recording};
use rayon::prelude::*;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// A stage's reports, as its scope collects them.
#[derive(Debug)]
pub enum Scoped {
    /// `[s][b]`: one per block.
    Blocks(Vec<Vec<Box<dyn Report>>>),
    /// `[s]`: one per subject.
    Subjects(Vec<Box<dyn Report>>),
    /// One for the study.
    Study(Box<dyn Report>),
}

impl Scoped {
    fn to_json(&self) -> serde_json::Value {
        use serde_json::Value;
        match self {
            Scoped::Blocks(v) => Value::Array(
                v.iter()
                    .map(|s| Value::Array(s.iter().map(|r| r.to_json()).collect()))
                    .collect(),
            ),
            Scoped::Subjects(v) => Value::Array(v.iter().map(|r| r.to_json()).collect()),
            Scoped::Study(r) => r.to_json(),
        }
    }

    /// The report about block `at`.
    pub fn at(&self, at: BlockAt) -> Option<&dyn Report> {
        match self {
            Scoped::Blocks(v) => v.get(at.subject)?.get(at.block).map(|r| &**r),
            Scoped::Subjects(v) => v.get(at.subject).map(|r| &**r),
            Scoped::Study(r) => Some(&**r),
        }
    }

    /// Folds a later run's reports of the same shape in; false when the shapes differ.
    fn merge(&mut self, later: &Scoped) -> bool {
        match (self, later) {
            (Scoped::Blocks(a), Scoped::Blocks(b)) if a.len() == b.len() => {
                a.iter_mut().zip(b).all(|(x, y)| {
                    x.len() == y.len() && x.iter_mut().zip(y).all(|(r, l)| r.merge(&**l))
                })
            }
            (Scoped::Subjects(a), Scoped::Subjects(b)) if a.len() == b.len() => {
                a.iter_mut().zip(b).all(|(r, l)| r.merge(&**l))
            }
            (Scoped::Study(a), Scoped::Study(b)) => a.merge(&**b),
            _ => false,
        }
    }
}

/// The reports under one report key (one stage, or several sharing a key, merged).
#[derive(Debug)]
pub struct Keyed {
    pub key: &'static str,
    pub stages: Vec<&'static str>,
    pub reports: Scoped,
}

/// What one stage of a plan cost.
#[derive(Clone, Copy, Debug)]
pub struct StageCost {
    pub stage: &'static Stage,
    /// Wall time, s.
    pub seconds: f64,
    /// The process's peak resident memory while it ran, bytes (None where the platform
    /// does not tell: [`crate::sys`]).
    pub peak_rss_bytes: Option<u64>,
}

/// What a plan did: each stage's time, and its reports by key.
#[derive(Debug, Default)]
pub struct RunReport {
    /// The stages in the order they ran, with their wall time and peak memory.
    pub timing: Vec<StageCost>,
    pub keyed: Vec<Keyed>,
    /// The expected errors of the fills, when the plan ran through
    /// [`super::expected::run_estimated`] with the estimate on.
    pub expected: Option<super::expected::ExpectedReport>,
}

impl RunReport {
    pub fn stages(&self) -> Vec<&'static Stage> {
        self.timing.iter().map(|c| c.stage).collect()
    }

    fn add(&mut self, cost: StageCost, reports: Scoped) {
        let stage = cost.stage;
        self.timing.push(cost);
        if let Some(k) = self.keyed.iter_mut().find(|k| k.key == stage.report_key)
            && k.reports.merge(&reports)
        {
            k.stages.push(stage.name);
            return;
        }
        self.keyed.push(Keyed {
            key: stage.report_key,
            stages: vec![stage.name],
            reports,
        });
    }

    /// The report of type `R` under `key` about block `at`.
    pub fn get<R: Report>(&self, key: &str, at: BlockAt) -> Option<&R> {
        let r = self.keyed.iter().find(|k| k.key == key)?.reports.at(at)?;
        (r as &dyn std::any::Any).downcast_ref::<R>()
    }

    /// What every report says about block `at`, by report key.
    pub fn sections(&self, at: BlockAt) -> Vec<(&'static str, Vec<Section>)> {
        self.keyed
            .iter()
            .filter_map(|k| Some((k.key, k.reports.at(at)?.sections(at))))
            .chain(self.expected.iter().map(|e| ("expected", e.sections(at))))
            .filter(|(_, s)| !s.is_empty())
            .collect()
    }

    /// The JSON of every report under its key, `stages` (names, in order), and for every
    /// catalogue key that did not run its empty value (`[]`, or `null` for a study-wide
    /// report), so that readers find every key.
    pub fn to_json(&self) -> serde_json::Map<String, serde_json::Value> {
        let mut out = serde_json::Map::new();
        out.insert(
            "stages".into(),
            serde_json::Value::Array(
                self.timing
                    .iter()
                    .map(|c| serde_json::Value::String(c.stage.name.into()))
                    .collect(),
            ),
        );
        for stage in super::stages::CATALOGUE {
            let empty = match stage.shape() {
                Scope::Study => serde_json::Value::Null,
                _ => serde_json::Value::Array(Vec::new()),
            };
            out.entry(stage.report_key).or_insert(empty);
        }
        for k in &self.keyed {
            out.insert(k.key.into(), k.reports.to_json());
        }
        out.insert(
            "expected".into(),
            serde_json::to_value(&self.expected).unwrap_or_default(),
        );
        out
    }
}

/// A control that passes cancels on and shows no progress (a block among several in
/// parallel; the runner counts finished blocks instead).
struct Quiet<'a>(&'a dyn Control);

impl Control for Quiet<'_> {
    fn progress(&self, _: f64, _: &str) {}
    fn cancelled(&self) -> bool {
        self.0.cancelled()
    }
}

/// Runs `plan` (in the order given) over `study` in place.
pub fn run(
    study: &mut [Vec<Recording>],
    model: &MarkerModel,
    plan: &[&'static Stage],
    control: &dyn Control,
) -> Result<RunReport, StageError> {
    if let Some(empty) = study.iter().flatten().find(|r| r.frames() == 0) {
        return Err(StageError::EmptyBlock {
            block: empty
                .source
                .path
                .as_ref()
                .map_or_else(|| "a recording".to_owned(), |p| p.display().to_string()),
        });
    }
    let mut report = RunReport::default();
    let mut poses: Vec<Vec<PoseCache>> = study
        .iter()
        .map(|s| s.iter().map(|_| PoseCache::default()).collect())
        .collect();
    let n_blocks: usize = study.iter().map(Vec::len).sum();
    for (i, &stage) in plan.iter().enumerate() {
        check(control)?;
        let part = Share {
            outer: control,
            prefix: stage.name,
            lo: i as f64 / plan.len() as f64,
            width: 1.0 / plan.len() as f64,
        };
        part.progress(0.0, "starting");
        let memory = crate::sys::PeakSampler::start();
        let t0 = Instant::now();
        let done = AtomicUsize::new(0);
        let one_block = n_blocks == 1;
        let block_done = || {
            let k = done.fetch_add(1, Ordering::Relaxed) + 1;
            if !one_block {
                part.progress(
                    k as f64 / n_blocks as f64,
                    &format!("{k} of {n_blocks} blocks"),
                );
            }
        };
        let quiet = Quiet(control);
        let inner: &dyn Control = if one_block { &part } else { &quiet };
        // A stage over the whole study is given no cache: the poses are let go while it
        // runs (an hour's are 0.5 GB; the learned stage fits its own) and fitted again if a
        // later stage asks.
        if matches!(stage.run, Run::Whole(_)) {
            poses.iter_mut().flatten().for_each(PoseCache::forget);
        }
        let reports = match stage.run {
            Run::Block(b) => {
                let results: Vec<Vec<Result<Box<dyn Report>, StageError>>> = study
                    .par_iter_mut()
                    .zip(&poses)
                    .enumerate()
                    .map(|(s, (blocks, caches))| {
                        blocks
                            .par_iter_mut()
                            .zip(caches)
                            .enumerate()
                            .map(|(bi, (rec, cache))| {
                                let cx = BlockContext {
                                    model,
                                    at: BlockAt::new(s, bi),
                                    poses: cache,
                                    control: inner,
                                };
                                let r = b.run(rec, &cx);
                                block_done();
                                r
                            })
                            .collect()
                    })
                    .collect();
                Scoped::Blocks(
                    results
                        .into_iter()
                        .map(|s| s.into_iter().collect::<Result<Vec<_>, _>>())
                        .collect::<Result<Vec<_>, _>>()?,
                )
            }
            Run::Grouped(g) => {
                let summaries: Vec<Vec<_>> = study
                    .par_iter()
                    .map(|blocks| blocks.par_iter().map(|r| g.summarise(r, model)).collect())
                    .collect();
                check(control)?;
                let reduced = match g.scope() {
                    Scope::Study => {
                        let all: Vec<Vec<_>> =
                            summaries.iter().map(|s| s.iter().collect()).collect();
                        vec![g.reduce(&all, model)?]
                    }
                    _ => summaries
                        .iter()
                        .map(|s| g.reduce(&[s.iter().collect()], model))
                        .collect::<Result<Vec<_>, _>>()?,
                };
                let study_wide = g.scope() == Scope::Study;
                let per_block: Vec<Vec<Result<Box<dyn Report>, StageError>>> = study
                    .par_iter_mut()
                    .enumerate()
                    .map(|(s, blocks)| {
                        let red = &reduced[if study_wide { 0 } else { s }];
                        blocks
                            .par_iter_mut()
                            .enumerate()
                            .map(|(bi, rec)| {
                                let r = g.apply(
                                    rec,
                                    BlockAt::new(s, bi),
                                    &summaries[s][bi],
                                    red,
                                    model,
                                );
                                block_done();
                                r
                            })
                            .collect()
                    })
                    .collect();
                let mut per_block = per_block
                    .into_iter()
                    .map(|s| s.into_iter().collect::<Result<Vec<_>, _>>())
                    .collect::<Result<Vec<_>, _>>()?;
                // Gather the block reports: per subject, or over the whole study.
                let gather = |reports: &mut dyn Iterator<Item = Box<dyn Report>>| {
                    let mut first = reports.next()?;
                    for r in reports {
                        first.merge(&*r);
                    }
                    Some(first)
                };
                if study_wide {
                    let mut all = per_block.drain(..).flatten();
                    match gather(&mut all) {
                        Some(r) => Scoped::Study(r),
                        None => continue,
                    }
                } else {
                    Scoped::Subjects(
                        per_block
                            .into_iter()
                            .filter_map(|s| gather(&mut s.into_iter()))
                            .collect(),
                    )
                }
            }
            Run::Whole(w) => {
                let cx = WholeContext {
                    model,
                    control: &part,
                };
                Scoped::Subjects(w.run(study, &cx)?)
            }
        };
        if !stage.keeps_rigid {
            poses.iter_mut().flatten().for_each(PoseCache::forget);
        }
        crate::sys::release_free_memory();
        report.add(
            StageCost {
                stage,
                seconds: t0.elapsed().as_secs_f64(),
                peak_rss_bytes: memory.finish(),
            },
            reports,
        );
    }
    control.progress(1.0, "done");
    Ok(report)
}

/// A stage and its report on one block.
pub type StageOutcome = (&'static Stage, Box<dyn Report>);

/// Runs `plan` over one block on its own (block `at` of the study), taking each grouped
/// stage's summary of this block and its group's reduction from `grouped` (a cluster's
/// apply phase reads them from the map and reduce phases' files): the block comes out as
/// [`run`] over the whole study leaves it. Whole-group stages cannot run this way.
pub fn apply_block(
    rec: &mut Recording,
    at: BlockAt,
    model: &MarkerModel,
    plan: &[&'static Stage],
    grouped: &dyn Fn(&'static Stage) -> Result<(Summary, Summary), StageError>,
    control: &dyn Control,
) -> Result<Vec<StageOutcome>, StageError> {
    let mut poses = PoseCache::default();
    let mut out = Vec::with_capacity(plan.len());
    for &stage in plan {
        check(control)?;
        let report = match stage.run {
            Run::Block(b) => b.run(
                rec,
                &BlockContext {
                    model,
                    at,
                    poses: &poses,
                    control,
                },
            )?,
            Run::Grouped(g) => {
                let (own, reduced) = grouped(stage)?;
                g.apply(rec, at, &own, &reduced, model)?
            }
            Run::Whole(w) => {
                return Err(StageError::Failed {
                    stage: stage.name,
                    problem: w.not_in_phases().into(),
                });
            }
        };
        if !stage.keeps_rigid {
            poses.forget();
        }
        out.push((stage, report));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{DemoConfig, generate};
    use crate::engine::stage::{BlockStage, Section, Unattended, same};
    use crate::engine::stages;
    use crate::model::{FillMethod, MarkerIndex, Provenance};

    #[test]
    fn a_block_without_frames_is_an_error_naming_it_not_a_panic() {
        let mut empty =
            Recording::for_test(120.0, vec!["a".into(), "b".into(), "c".into()], Vec::new());
        empty.source.path = Some("empty.c3d".into());
        let model = MarkerModel::audiomaze32();
        let plan = stages::parse_list("all").unwrap();
        let err = run(&mut [vec![empty]], &model, &plan, &Unattended).unwrap_err();
        assert!(matches!(err, StageError::EmptyBlock { .. }), "{err}");
        assert_eq!(err.to_string(), "empty.c3d: no frame to correct");
    }

    /// A stage defined outside the catalogue: fills marker 1's missing samples with a fixed
    /// point. The runner needs nothing else to run it.
    struct FillOrigin;

    #[derive(Debug, Default)]
    struct Filled(usize);

    impl Report for Filled {
        fn to_json(&self) -> serde_json::Value {
            serde_json::json!({ "filled": self.0 })
        }
        fn sections(&self, _: BlockAt) -> Vec<Section> {
            vec![Section::Line(format!("{} filled", self.0))]
        }
        fn merge(&mut self, later: &dyn Report) -> bool {
            same::<Filled>(later).map(|l| self.0 += l.0).is_some()
        }
    }

    impl BlockStage for FillOrigin {
        fn run(
            &self,
            rec: &mut Recording,
            _: &BlockContext,
        ) -> Result<Box<dyn Report>, StageError> {
            let mut n = 0;
            for f in 0..rec.frames() {
                if !rec.is_valid(f, MarkerIndex(0)) {
                    rec.set(
                        f,
                        MarkerIndex(0),
                        [1.0, 2.0, 3.0],
                        Provenance::filled(FillMethod::Spline),
                    );
                    n += 1;
                }
            }
            Ok(Box::new(Filled(n)))
        }
    }

    static ORIGIN: Stage = Stage {
        name: "origin",
        title: "test",
        help: "test",
        writes: &[FillMethod::Spline],
        params: &[],
        report_key: "origin",
        keeps_rigid: false,
        keeps_measured: true,
        run: Run::Block(&FillOrigin),
    };

    fn study() -> Vec<Vec<Recording>> {
        let d = |seed| {
            generate(&DemoConfig {
                seconds: 10.0,
                seed,
                ..Default::default()
            })
            .recording
        };
        vec![vec![d(1), d(2)], vec![d(3)]]
    }

    #[test]
    fn a_stage_outside_the_catalogue_runs_and_reports_through_the_runner() {
        let mut s = study();
        let missing: Vec<usize> = s
            .iter()
            .flatten()
            .map(|r| {
                (0..r.frames())
                    .filter(|&f| !r.is_valid(f, MarkerIndex(0)))
                    .count()
            })
            .collect();
        assert!(missing.iter().any(|&m| m > 0), "the demo has gaps to fill");
        let model = MarkerModel::audiomaze32();
        let r = run(&mut s, &model, &[&ORIGIN], &Unattended).unwrap();
        for (i, at) in [BlockAt::new(0, 0), BlockAt::new(0, 1), BlockAt::new(1, 0)]
            .into_iter()
            .enumerate()
        {
            assert_eq!(r.get::<Filled>("origin", at).unwrap().0, missing[i]);
            let rec = &s[at.subject][at.block];
            assert!((0..rec.frames()).all(|f| rec.is_valid(f, MarkerIndex(0))));
        }
        assert_eq!(
            r.sections(BlockAt::new(1, 0)),
            [(
                "origin",
                vec![Section::Line(format!("{} filled", missing[2]))]
            )]
        );
        // The JSON has the stage's key, and every catalogue key that did not run as empty.
        let json = r.to_json();
        assert_eq!(json["origin"][0][1]["filled"], missing[1]);
        assert_eq!(json["stages"], serde_json::json!(["origin"]));
        assert_eq!(json["within"], serde_json::json!([]));
        assert_eq!(json["across"], serde_json::Value::Null);
    }

    #[test]
    fn stages_sharing_a_key_merge_and_grouped_stages_gather_per_subject() {
        let mut s = study();
        let model = MarkerModel::audiomaze32();
        let plan = [
            &stages::within::STAGE,
            &stages::between::BETWEEN,
            &stages::outlier::STAGE,
            &stages::posture::STAGE,
        ];
        let r = run(&mut s, &model, &plan, &Unattended).unwrap();
        assert_eq!(r.timing.len(), 4);
        let k: Vec<&str> = r.keyed.iter().map(|k| k.key).collect();
        assert_eq!(k, ["within", "between", "nonrigid"]);
        let nr = r
            .get::<crate::engine::nonrigid::NonRigidReport>("nonrigid", BlockAt::new(0, 1))
            .unwrap();
        assert!(nr.ran.outlier && nr.ran.posture && !nr.ran.pca);
        assert!(nr.markers.iter().any(|m| m.posture_filled > 0));
        // Between blocks: one report per subject.
        let json = r.to_json();
        assert_eq!(json["between"].as_array().unwrap().len(), 2);
        assert_eq!(json["nonrigid"][0].as_array().unwrap().len(), 2);
    }

    #[test]
    fn a_cancel_stops_the_run_and_the_stage() {
        struct Cancelled;
        impl Control for Cancelled {
            fn progress(&self, _: f64, _: &str) {}
            fn cancelled(&self) -> bool {
                true
            }
        }
        let mut s = study();
        let before: Vec<Vec<u8>> = s
            .iter()
            .flatten()
            .map(|r| r.provenance_all().iter().map(|p| p.code()).collect())
            .collect();
        let e = run(
            &mut s,
            &MarkerModel::audiomaze32(),
            &[&stages::within::STAGE],
            &Cancelled,
        )
        .unwrap_err();
        assert!(matches!(e, StageError::Cancelled));
        let after: Vec<Vec<u8>> = s
            .iter()
            .flatten()
            .map(|r| r.provenance_all().iter().map(|p| p.code()).collect())
            .collect();
        assert_eq!(before, after);
    }
}
