//! `mocapfix batch`: a study found as folders or from a manifest, every block corrected and
//! stored, a report written, finished blocks skipped on a rerun (by content, not time), a
//! changed block rerun with the blocks that depend on it, a failed block reported with a
//! non-zero exit while the others are stored.

// A test (or benchmark) may panic where library code may not.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use mocapfix::demo::{DemoConfig, generate};
use mocapfix::io::eeglab::SetLayout;
use mocapfix::workflow::report::{BlockStatus, StudyReport as BatchReport};
use mocapfix::workflow::study::discover;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn write_block(path: &Path, seed: u64) {
    let d = generate(&DemoConfig {
        seconds: 8.0,
        seed,
        ..Default::default()
    });
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    mocapfix::demo::write(&d, path, SetLayout::FieldsAsVariables).unwrap();
}

/// Two subjects with two blocks each, as folders.
fn study(root: &Path) -> PathBuf {
    let study = root.join("study");
    for (s, b) in [(1, 1), (1, 2), (2, 1), (2, 2)] {
        write_block(&study.join(format!("sub{s}/block{b}.c3d")), s * 10 + b);
    }
    study
}

fn batch(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mocapfix"))
        .arg("batch")
        .args(args)
        .output()
        .unwrap()
}

fn report(path: &Path) -> BatchReport {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn statuses(r: &BatchReport) -> Vec<(String, String, String)> {
    r.blocks
        .iter()
        .map(|b| {
            (
                b.subject.clone(),
                b.path.file_name().unwrap().to_string_lossy().into_owned(),
                b.status.to_string(),
            )
        })
        .collect()
}

#[test]
fn a_study_is_corrected_reported_and_skipped_when_rerun_unless_its_data_changed() {
    let dir = tempfile::tempdir().unwrap();
    let study = study(dir.path());
    let out = dir.path().join("out");
    let (s, o) = (study.to_str().unwrap(), out.to_str().unwrap());
    let args = [
        "--output-dir",
        o,
        "--stages",
        "within,between",
        "--jobs",
        "2",
    ];
    let run = |extra: &[&str]| {
        let mut a = vec![s];
        a.extend(args);
        a.extend(extra);
        batch(&a)
    };
    let first = run(&[]);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let r = report(&out.join("batch-report.json"));
    let want = |status: &str| {
        vec![
            ("sub1".into(), "block1.c3d".into(), status.into()),
            ("sub1".into(), "block2.c3d".into(), status.into()),
            ("sub2".into(), "block1.c3d".into(), status.into()),
            ("sub2".into(), "block2.c3d".into(), status.into()),
        ]
    };
    assert_eq!(statuses(&r), want("done"));
    // The run's peak memory, overall and for each stage (Linux tells it).
    if cfg!(target_os = "linux") {
        let total = r.peak_rss_mb.expect("peak memory measured");
        assert!(!r.stage_s.is_empty());
        for t in &r.stage_s {
            let p = t.peak_rss_mb.expect("a stage's peak");
            assert!(p > 1.0 && p <= total, "{}: {p} of {total} MB", t.stage);
        }
    }
    for b in &r.blocks {
        let output = b.output.as_ref().unwrap();
        assert!(output.starts_with(&out), "{}", output.display());
        assert!(output.is_file());
        // Five bodies, each at least as complete after as before, and some gained.
        assert_eq!(b.complete.len(), 5);
        assert!(b.complete.iter().all(|c| c.after >= c.before));
        assert!(b.complete.iter().any(|c| c.after > c.before + 0.05));
    }
    let md = std::fs::read_to_string(out.join("batch-report.md")).unwrap();
    assert!(md.contains("| sub1 | block1.c3d | done |"), "{md}");
    assert!(md.contains("Per subject"), "{md}");
    assert!(md.contains("](batch-report.svg)"), "{md}");
    // The chart: a background, two bars per subject and body, a legend swatch per body.
    let svg = std::fs::read_to_string(out.join("batch-report.svg")).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains(">sub2</text>"),
        "{svg}"
    );
    assert_eq!(svg.matches("<rect").count(), 1 + 2 * 5 * 2 + 5);
    let stored = std::fs::read(out.join("sub2/block2.c3d")).unwrap();

    // Rerun: nothing to do, outputs untouched.
    let second = run(&[]);
    assert!(second.status.success());
    assert_eq!(
        statuses(&report(&out.join("batch-report.json"))),
        want("skipped")
    );
    assert_eq!(std::fs::read(out.join("sub2/block2.c3d")).unwrap(), stored);
    assert!(!out.join("sub2/block2.c3d.bak").exists());

    // A touched file with the same content is still finished (content, not timestamps);
    // a block with new data reruns its subject (the between stage uses both), not the other.
    let b11 = study.join("sub1/block1.c3d");
    let bytes = std::fs::read(&b11).unwrap();
    std::fs::write(&b11, &bytes).unwrap();
    let third = run(&[]);
    assert!(third.status.success());
    assert_eq!(
        statuses(&report(&out.join("batch-report.json"))),
        want("skipped")
    );
    write_block(&study.join("sub1/block2.c3d"), 99);
    let fourth = run(&[]);
    assert!(fourth.status.success());
    let r = report(&out.join("batch-report.json"));
    assert_eq!(
        statuses(&r),
        [
            ("sub1".into(), "block1.c3d".into(), "done".into()),
            ("sub1".into(), "block2.c3d".into(), "done".into()),
            ("sub2".into(), "block1.c3d".into(), "skipped".into()),
            ("sub2".into(), "block2.c3d".into(), "skipped".into()),
        ]
    );
    // The overwritten outputs kept their old version as .bak.
    assert!(out.join("sub1/block2.c3d.bak").is_file());
    // --force redoes everything.
    let fifth = run(&["--force"]);
    assert!(fifth.status.success());
    assert_eq!(
        statuses(&report(&out.join("batch-report.json"))),
        want("done")
    );
}

#[test]
fn a_block_that_fails_is_reported_with_its_reason_and_the_others_are_stored() {
    let dir = tempfile::tempdir().unwrap();
    let study = study(dir.path());
    std::fs::write(study.join("sub2/block3.c3d"), b"not a c3d file at all").unwrap();
    let out = dir.path().join("out");
    let r = batch(&[
        study.to_str().unwrap(),
        "--output-dir",
        out.to_str().unwrap(),
        "--stages",
        "within",
    ]);
    assert!(!r.status.success());
    let stderr = String::from_utf8_lossy(&r.stderr);
    assert!(
        stderr.contains("1 blocks failed") && stderr.contains("block3.c3d"),
        "{stderr}"
    );
    let rep = report(&out.join("batch-report.json"));
    let failed: Vec<_> = rep.failed().collect();
    assert_eq!(failed.len(), 1);
    assert!(failed[0].path.ends_with("sub2/block3.c3d"));
    assert!(failed[0].error.as_deref().unwrap().contains("block3.c3d"));
    assert_eq!(
        rep.blocks
            .iter()
            .filter(|b| b.status == BlockStatus::Done)
            .count(),
        4
    );
    assert!(!out.join("sub2/block3.c3d").exists());
}

#[test]
fn a_manifest_lists_subjects_blocks_and_paths_and_its_mistakes_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let study = study(dir.path());
    let manifest = dir.path().join("study.csv");
    std::fs::write(
        &manifest,
        "# the lab's blocks\nsubject,block,path\nA,2,study/sub1/block2.c3d\nA,1,study/sub1/block1.c3d\nB,1,study/sub2/block1.c3d\n",
    )
    .unwrap();
    let s = discover(&manifest).unwrap();
    assert_eq!(s.subjects.len(), 2);
    assert_eq!(s.subjects[0].name, "A");
    assert_eq!(
        s.subjects[0].blocks,
        [study.join("sub1/block2.c3d"), study.join("sub1/block1.c3d")]
    );
    assert_eq!(s.subjects[1].blocks, [study.join("sub2/block1.c3d")]);
    // Folders: subjects sorted, their recordings sorted, the demo's truth files left out.
    let f = discover(&study).unwrap();
    assert_eq!(
        f.subjects
            .iter()
            .map(|s| s.name.as_str())
            .collect::<Vec<_>>(),
        ["sub1", "sub2"]
    );
    assert_eq!(f.subjects[0].blocks.len(), 2);

    for (text, expect) in [
        ("subject,path\nA,x.c3d\n", "no column \"block\""),
        (
            "subject,block,path\nA,1,study/sub1/block1.c3d\nA,1,study/sub1/block2.c3d\n",
            "line 3: subject A has block 1 twice",
        ),
        ("subject,block,path\nA,1,missing.c3d\n", "line 2: "),
        ("subject,block,path\nA,1\n", "line 2: 2 columns, expected 3"),
    ] {
        std::fs::write(&manifest, text).unwrap();
        let err = discover(&manifest).unwrap_err().to_string();
        assert!(
            err.contains("study.csv") && err.contains(expect),
            "{err} (expected {expect})"
        );
    }
}

/// Writes a demo block with the given dead markers (0-based).
fn write_dead_block(path: &Path, seed: u64, dead: &[usize]) {
    let d = generate(&DemoConfig {
        seconds: 8.0,
        seed,
        dead_markers: dead
            .iter()
            .map(|&m| mocapfix::model::MarkerIndex(m))
            .collect(),
        ..Default::default()
    });
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    mocapfix::demo::write(&d, path, SetLayout::FieldsAsVariables).unwrap();
}

#[test]
fn dead_markers_are_filled_between_blocks_and_across_subjects() {
    let dir = tempfile::tempdir().unwrap();
    let study = dir.path().join("study");
    // Subject 1: head marker 3 dead in block 1 only. Subject 2: torso marker 9 dead in
    // both blocks. (The right knee, 22, is dead everywhere as in the lab's recordings.)
    write_dead_block(&study.join("s1/b1.c3d"), 11, &[2, 21]);
    write_dead_block(&study.join("s1/b2.c3d"), 12, &[21]);
    write_dead_block(&study.join("s2/b1.c3d"), 21, &[8, 21]);
    write_dead_block(&study.join("s2/b2.c3d"), 22, &[8, 21]);
    let out = dir.path().join("out");
    let r = batch(&[
        study.to_str().unwrap(),
        "--output-dir",
        out.to_str().unwrap(),
        "--stages",
        "within,between,across",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let rep = report(&out.join("batch-report.json"));
    assert_eq!(rep.corrected_subjects, ["s1", "s2"]);
    let fills = |stage: &str| -> Vec<(u64, u64, u64)> {
        let v = &rep.stage_report[stage];
        let list: Vec<&serde_json::Value> = match v {
            serde_json::Value::Array(per_subject) => per_subject
                .iter()
                .flat_map(|s| s["fills"].as_array().unwrap().iter())
                .collect(),
            other => other["fills"].as_array().unwrap().iter().collect(),
        };
        list.iter()
            .map(|f| {
                (
                    f["block"].as_u64().unwrap(),
                    f["marker"].as_u64().unwrap(),
                    f["filled"].as_u64().unwrap(),
                )
            })
            .collect()
    };
    let between = fills("between");
    assert!(
        between
            .iter()
            .any(|&(b, m, n)| b == 0 && m == 3 && n > 3000),
        "{between:?}"
    );
    let across = fills("across");
    assert!(
        across.iter().any(|&(s, m, n)| s == 1 && m == 9 && n > 3000),
        "{across:?}"
    );
    // And the stored files have them.
    let opened =
        mocapfix::workflow::open(&out.join("s2/b1.c3d"), &Default::default(), None).unwrap();
    let rec = &opened.recording;
    let valid = (0..rec.frames())
        .filter(|&f| {
            rec.position_mm(f, mocapfix::model::MarkerIndex(8))
                .is_some()
        })
        .count();
    assert!(
        valid as f64 > 0.9 * rec.frames() as f64,
        "{valid} of {}",
        rec.frames()
    );
}

/// The cluster's way (docs/slurm.md), run locally: map per block as array tasks, reduce,
/// apply per block, report. The stored files are byte for byte those of one `batch` run
/// without the expected-error estimate, which the phases do not make (and say so). Blocks
/// no reader can read (a subject's only block, and one between two good blocks) fail in map
/// and apply and are listed by the report, and the others are corrected without them, as one
/// run does: the numbering of the blocks that take part must not shift.
#[test]
fn the_map_reduce_apply_phases_give_the_same_files_as_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let study = dir.path().join("study");
    write_dead_block(&study.join("s1/b1.c3d"), 11, &[2, 21]);
    write_dead_block(&study.join("s1/b2.c3d"), 12, &[21]);
    write_dead_block(&study.join("s2/b1.c3d"), 21, &[8, 21]);
    write_dead_block(&study.join("s2/b2.c3d"), 22, &[8, 21]);
    // Cut inside the first frame: no frame can be read.
    let cut = std::fs::read(study.join("s1/b2.c3d")).unwrap()[..2000].to_vec();
    std::fs::create_dir_all(study.join("s0")).unwrap();
    std::fs::write(study.join("s0/only.c3d"), &cut).unwrap();
    std::fs::write(study.join("s1/b1x.c3d"), &cut).unwrap();
    let broken = [0usize, 2];
    let stages = "within,between,across,outlier,posture,pca";
    let (one, phased, work) = (
        dir.path().join("one"),
        dir.path().join("phased"),
        dir.path().join("work"),
    );
    let s = study.to_str().unwrap();
    let r = batch(&[
        s,
        "--output-dir",
        one.to_str().unwrap(),
        "--stages",
        stages,
        "--no-expected-error",
    ]);
    assert!(!r.status.success(), "the broken blocks fail the run");
    assert_eq!(
        report(&one.join("batch-report.json"))
            .blocks
            .iter()
            .filter(|b| b.status == BlockStatus::Done)
            .count(),
        4,
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
    let phase = |p: &str, index: Option<usize>| {
        let i = index.map(|i| i.to_string());
        let mut args = vec![
            s,
            "--output-dir",
            phased.to_str().unwrap(),
            "--stages",
            stages,
            "--phase",
            p,
            "--work",
            work.to_str().unwrap(),
        ];
        if let Some(i) = &i {
            args.extend(["--index", i.as_str()]);
        }
        let r = batch(&args);
        let stderr = String::from_utf8_lossy(&r.stderr);
        // A broken block fails its map and apply tasks (naming it), and so the report.
        let fails = p == "report" || index.is_some_and(|i| broken.contains(&i));
        assert_eq!(!r.status.success(), fails, "phase {p} {index:?}: {stderr}");
        if fails {
            assert!(
                stderr.contains("blocks failed") && stderr.contains(".c3d: "),
                "phase {p} {index:?}: {stderr}"
            );
        }
        if p == "apply" {
            assert!(stderr.contains("expected error"), "{stderr}");
        }
    };
    // The blocks as the phases number them (what submit_study.sh counts).
    let r = batch(&[
        s,
        "--output-dir",
        phased.to_str().unwrap(),
        "--stages",
        stages,
        "--list",
    ]);
    assert!(r.status.success());
    let listed = String::from_utf8_lossy(&r.stdout).into_owned();
    let rows: Vec<Vec<&str>> = listed.lines().map(|l| l.split('\t').collect()).collect();
    assert_eq!(rows.len(), 6, "{listed}");
    assert_eq!(rows[2][..2], ["2", "s1"]);
    assert!(rows[2][2].ends_with("b1x.c3d") && rows[2][3].ends_with("phased/s1/b1x.c3d"));
    // Reduce before every map task has run is refused, naming the missing block.
    phase("map", Some(0));
    let early = batch(&[
        s,
        "--output-dir",
        phased.to_str().unwrap(),
        "--stages",
        stages,
        "--phase",
        "reduce",
        "--work",
        work.to_str().unwrap(),
    ]);
    assert!(!early.status.success());
    assert!(
        String::from_utf8_lossy(&early.stderr).contains("has not finished block 1"),
        "{}",
        String::from_utf8_lossy(&early.stderr)
    );
    for i in 1..6 {
        phase("map", Some(i));
    }
    phase("reduce", None);
    for i in 0..6 {
        phase("apply", Some(i));
    }
    phase("report", None);
    for f in ["s1/b1.c3d", "s1/b2.c3d", "s2/b1.c3d", "s2/b2.c3d"] {
        assert_eq!(
            std::fs::read(one.join(f)).unwrap(),
            std::fs::read(phased.join(f)).unwrap(),
            "{f} differs between one run and the phases"
        );
    }
    let rep = report(&phased.join("batch-report.json"));
    assert_eq!(
        rep.blocks
            .iter()
            .filter(|b| b.status == BlockStatus::Done)
            .count(),
        4
    );
    let failed: Vec<String> = rep
        .failed()
        .map(|b| b.path.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(failed, ["only.c3d", "b1x.c3d"]);
    assert!(rep.failed().all(|b| {
        b.error
            .as_deref()
            .is_some_and(|e| e.contains("map phase failed") && e.contains("no frame"))
    }));
    // The learned stage does not run in phases and says so.
    let r = batch(&[
        s,
        "--output-dir",
        phased.to_str().unwrap(),
        "--stages",
        "all",
        "--phase",
        "map",
        "--work",
        work.to_str().unwrap(),
    ]);
    assert!(!r.status.success());
    assert!(String::from_utf8_lossy(&r.stderr).contains("learned stage"));
}
