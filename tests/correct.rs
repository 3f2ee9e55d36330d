//! `mocapfix correct` and `mocapfix validate` end to end, on demo recordings written to a
//! temporary folder.

// A test (or benchmark) may panic where library code may not.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use assert_cmd::Command;
use mocapfix::io::eeglab::SetFile;
use mocapfix::io::{self, LoadOptions, SaveOptions};
use mocapfix::model::MarkerIndex;
use serde_json::Value;
use std::path::Path;

fn mocapfix() -> Command {
    Command::cargo_bin("mocapfix").unwrap()
}

fn demo(path: &Path, seconds: u32, seed: u32) {
    mocapfix()
        .args([
            "demo",
            "--seconds",
            &seconds.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .arg(path)
        .assert()
        .success();
}

/// Makes a marker (0-based) missing in every frame of a C3D file.
fn kill_marker(path: &Path, m: usize) {
    let mut rec = io::load(path, &LoadOptions::default()).unwrap();
    for f in 0..rec.frames() {
        rec.set_missing(f, MarkerIndex(m));
    }
    let opts = SaveOptions {
        units: rec.source.units,
        backup: false,
    };
    io::save(&rec, path, &opts).unwrap();
}

fn measured_share(path: &Path, m: usize) -> f64 {
    let rec = io::load(path, &LoadOptions::default()).unwrap();
    (0..rec.frames())
        .filter(|&f| rec.is_valid(f, MarkerIndex(m)))
        .count() as f64
        / rec.frames() as f64
}

/// A C3D holds no raw copy: correcting it in place twice must not put the first result in
/// place of the original backup.
#[test]
fn in_place_twice_on_a_c3d_keeps_the_original_as_its_backup() {
    let dir = tempfile::tempdir().unwrap();
    let c3d = dir.path().join("block.c3d");
    demo(&c3d, 10, 4);
    let original = std::fs::read(&c3d).unwrap();
    let correct = |stages: &str| {
        mocapfix()
            .args([
                "correct",
                "--in-place",
                "--no-expected-error",
                "--stages",
                stages,
            ])
            .arg(&c3d)
            .assert()
            .success();
        std::fs::read(&c3d).unwrap()
    };
    let first = correct("within");
    assert_ne!(first, original);
    let second = correct("within,outlier,pca");
    assert_ne!(second, first);
    let (bak, prev) = (
        dir.path().join("block.c3d.bak"),
        dir.path().join("block.c3d.prev.bak"),
    );
    assert_eq!(
        std::fs::read(&bak).unwrap(),
        original,
        "the original is gone"
    );
    assert_eq!(std::fs::read(&prev).unwrap(), first);
    // Neither backup is taken for a block of the study.
    let found = mocapfix::workflow::study::discover(dir.path()).unwrap();
    assert_eq!(found.block_count(), 1);
}

#[test]
fn in_place_on_a_set_keeps_the_raw_data_and_a_backup() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("block.set");
    demo(&set, 20, 3);
    let before = std::fs::read(&set).unwrap();
    let report = dir.path().join("report.json");
    mocapfix()
        .args(["correct", "--in-place", "--stages", "within", "--report"])
        .arg(&report)
        .arg(&set)
        .assert()
        .success();
    // The backup is the original file, byte for byte.
    let bak = dir.path().join("block.set.bak");
    assert_eq!(std::fs::read(&bak).unwrap(), before);
    let old = SetFile::read(&bak).unwrap();
    let new = SetFile::read(&set).unwrap();
    let raw_old = old.audiomaze("phaseSpaceData").unwrap();
    let raw_new = new.audiomaze("phaseSpaceData").unwrap();
    assert!(raw_old.same_value(raw_new), "the raw data changed");
    let corrected = new
        .audiomaze("phaseSpaceCorrected")
        .expect("phaseSpaceCorrected stored");
    let nan = |a: &mocapfix::io::mat::Array| match &a.kind {
        mocapfix::io::mat::Kind::Numeric { real, .. } => {
            real.to_f64().iter().filter(|v| v.is_nan()).count()
        }
        _ => usize::MAX,
    };
    // The raw stream marks unseen LEDs by Conf = -1 with plausible coordinates; the
    // corrected array has NaN where no value is known.
    let opts = LoadOptions {
        markers: Some(32),
        ..Default::default()
    };
    let missing_raw = mocapfix::model::stats::missing_samples(&old.mocap(&opts).unwrap().recording);
    assert!(
        nan(corrected) / 3 < missing_raw / 2,
        "{} NaN coordinates vs {missing_raw} missing samples",
        nan(corrected)
    );
    let info = new.audiomaze("phaseSpaceCorrectionInfo").unwrap();
    // The expected error of every fill, single T x M: NaN where measured, a value in mm
    // where filled (codes 16-31) or replaced (32-47).
    let codes = match &info.field("provenance").unwrap().kind {
        mocapfix::io::mat::Kind::Numeric { real, .. } => real.to_f64(),
        _ => panic!("provenance is numeric"),
    };
    let expected = info
        .field("expectedErrorMm")
        .expect("expectedErrorMm stored");
    assert_eq!(expected.class(), Some(mocapfix::io::mat::Class::Single));
    assert_eq!(expected.dims, info.field("provenance").unwrap().dims);
    let e = match &expected.kind {
        mocapfix::io::mat::Kind::Numeric { real, .. } => real.to_f32(),
        _ => panic!("expectedErrorMm is numeric"),
    };
    let filled: Vec<f32> = codes
        .iter()
        .zip(&e)
        .filter(|(c, _)| (16.0..48.0).contains(*c))
        .map(|(_, e)| *e)
        .collect();
    assert!(!filled.is_empty());
    let with = filled
        .iter()
        .filter(|e| e.is_finite() && **e >= 0.0)
        .count();
    assert!(
        with * 10 >= filled.len() * 9,
        "{with} of {} fills estimated",
        filled.len()
    );
    assert!(codes.iter().zip(&e).all(|(c, e)| *c != 1.0 || e.is_nan()));
    let r: Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let bodies = r["within"][0][0]["bodies"].as_array().unwrap();
    assert_eq!(bodies.len(), 5);
    for b in bodies {
        let (a, z) = (
            b["complete_before"].as_f64().unwrap(),
            b["complete_after"].as_f64().unwrap(),
        );
        assert!(z >= a && z > 0.85, "{}: {a} -> {z}", b["name"]);
    }
    // Each stage's time and the process's peak memory while it ran (Linux tells it): a
    // 20 s block of 32 markers is held several times over, so tens of MB, not zero.
    assert!(
        r["timing_s"]["within"].as_f64().unwrap() > 0.0,
        "{}",
        r["timing_s"]
    );
    if cfg!(target_os = "linux") {
        let peak = &r["peak_rss_mb"];
        let (within, expected, total) = (
            peak["within"].as_f64().unwrap(),
            peak["expected_error"].as_f64().unwrap(),
            peak["total"].as_f64().unwrap(),
        );
        assert!(within > 10.0, "{peak}");
        assert!(total >= within.max(expected), "{peak}");
    }
}

#[test]
fn folders_are_subjects_and_dead_markers_are_filled_between_and_across() {
    let dir = tempfile::tempdir().unwrap();
    let (s1, s2) = (dir.path().join("s1"), dir.path().join("s2"));
    std::fs::create_dir_all(&s1).unwrap();
    std::fs::create_dir_all(&s2).unwrap();
    demo(&s1.join("a.c3d"), 12, 1);
    demo(&s1.join("b.c3d"), 12, 2);
    demo(&s2.join("a.c3d"), 12, 3);
    // Marker 3 (head) dead in one block of subject 1: the other block knows it.
    kill_marker(&s1.join("b.c3d"), 2);
    // Marker 10 (torso) dead in the only block of subject 2: subject 1 knows it.
    kill_marker(&s2.join("a.c3d"), 9);
    let out = dir.path().join("out");
    let report = dir.path().join("r.json");
    mocapfix()
        .args(["correct", "--model", "audiomaze32", "--output-dir"])
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .arg(&s1)
        .arg(&s2)
        .assert()
        .success();
    // Subjects keep their folders; the demo's truth files were not taken as blocks.
    let r: Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["inputs"].as_array().unwrap().len(), 2);
    assert_eq!(r["inputs"][0].as_array().unwrap().len(), 2);
    let between = &r["between"][0]["fills"];
    let b = between
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["marker"] == 3)
        .expect("marker 3 filled between blocks");
    assert_eq!(b["block"], 1);
    assert!(b["filled"].as_u64().unwrap() > 5000, "{b}");
    let across = r["across"]["fills"].as_array().unwrap();
    let a = across
        .iter()
        .find(|f| f["marker"] == 10)
        .expect("marker 10 filled across subjects");
    assert_eq!(a["block"], 1);
    let scale = a["scale"].as_f64().unwrap();
    assert!(
        (0.95..1.05).contains(&scale),
        "same-size demo people: {scale}"
    );
    assert!(measured_share(&out.join("s1/b.c3d"), 2) > 0.85);
    assert!(measured_share(&out.join("s2/a.c3d"), 9) > 0.85);
    // The inputs are untouched.
    assert_eq!(measured_share(&s2.join("a.c3d"), 9), 0.0);
}

#[test]
fn validate_writes_rows_with_the_promised_fields() {
    let dir = tempfile::tempdir().unwrap();
    let c3d = dir.path().join("d.c3d");
    demo(&c3d, 10, 5);
    let json = dir.path().join("v.json");
    let out = mocapfix()
        .args([
            "validate",
            "--gaps",
            "0.1,1",
            "--trials",
            "2",
            "--methods",
            "rigid,spline",
            "--json",
        ])
        .arg(&json)
        .arg(dir.path().join("d.truth.c3d"))
        .args(["--model", "audiomaze32", "--mask-from"])
        .arg(&c3d)
        .output()
        .unwrap();
    common::assert_success(&out);
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        table.contains("median mm") && table.contains("rigid"),
        "{table}"
    );
    let v: Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let rows = v["rows"].as_array().unwrap();
    for r in rows {
        for key in [
            "method",
            "marker",
            "gap_s",
            "n",
            "median_mm",
            "p90_mm",
            "rmse_mm",
        ] {
            assert!(r.get(key).is_some(), "{key} missing in {r}");
        }
    }
    let all = |m: &str, g: f64| {
        rows.iter()
            .find(|r| {
                r["method"] == m
                    && r["marker"] == "all"
                    && r["gap_s"] == g
                    && r["scenario"] == "marker"
                    && r.get("mask").is_none()
            })
            .unwrap()
    };
    // The demo's own occlusions as real masks: rows marked with their source.
    let real: Vec<_> = rows.iter().filter(|r| r["mask"] == "d.c3d").collect();
    assert!(!real.is_empty() && real.iter().all(|r| r["n"].as_u64().unwrap() > 0));
    let rigid = all("rigid", 1.0)["median_mm"].as_f64().unwrap();
    let spline = all("spline", 1.0)["median_mm"].as_f64().unwrap();
    assert!(rigid < spline, "rigid {rigid} vs spline {spline} at 1 s");
}

#[test]
fn the_pipeline_scenario_scores_the_whole_correction() {
    let dir = tempfile::tempdir().unwrap();
    let (truth_of, mask) = (dir.path().join("t.c3d"), dir.path().join("m.c3d"));
    demo(&truth_of, 10, 6);
    demo(&mask, 6, 7);
    let json = dir.path().join("p.json");
    let run = |stages: &str| {
        let out = mocapfix()
            .args([
                "validate",
                "--scenario",
                "pipeline",
                "--jumps",
                "30",
                "--stages",
                stages,
            ])
            .arg(dir.path().join("t.truth.c3d"))
            .arg("--mask-from")
            .arg(&mask)
            .arg("--json")
            .arg(&json)
            .output()
            .unwrap();
        common::assert_success(&out);
        let v: Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        v["rows"][0].clone()
    };
    let within = run("within");
    assert_eq!(within["scenario"], "pipeline");
    assert_eq!(within["mask"], "m.c3d");
    assert!(within["hidden"].as_u64().unwrap() > 1000, "{within}");
    assert!(within["jump_samples"].as_u64().unwrap() > 0, "{within}");
    // More stages fill more of what was hidden (the non-rigid markers, the dead knee).
    let all = run("all");
    assert!(
        all["filled"].as_u64().unwrap() > within["filled"].as_u64().unwrap(),
        "{all}"
    );
    assert_eq!(all["stages"].as_array().unwrap().len(), 11);
    // No mask: a one-line error naming the option.
    let out = mocapfix()
        .args(["validate", "--scenario", "pipeline"])
        .arg(dir.path().join("t.truth.c3d"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--mask-from"));
}

#[test]
fn bad_arguments_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let c3d = dir.path().join("d.c3d");
    demo(&c3d, 2, 1);
    for args in [
        vec!["correct", "--in-place", "--stages", "sideways"],
        vec!["correct", "--in-place", "--model", "nosuchmodel"],
        vec!["validate", "--gaps", "0", "--model", "audiomaze32"],
    ] {
        let out = mocapfix().args(&args).arg(&c3d).output().unwrap();
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{err}");
        assert!(err.trim().lines().count() <= 2, "{args:?}: {err}");
    }
    // No output mode: refused before anything is written.
    let out = mocapfix().arg("correct").arg(&c3d).output().unwrap();
    assert!(!out.status.success());
    let missing = dir.path().join("missing.c3d");
    let out = mocapfix()
        .args(["correct", "--in-place"])
        .arg(&missing)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.c3d"));
}

#[test]
fn non_rigid_stages_fill_the_knee_and_arm_and_the_learned_stage_the_dead_knee() {
    let dir = tempfile::tempdir().unwrap();
    let c3d = dir.path().join("d.c3d");
    demo(&c3d, 30, 4);
    let out = dir.path().join("out");
    let report = dir.path().join("r.json");
    mocapfix()
        .args(["correct", "--output-dir"])
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .arg(&c3d)
        .assert()
        .success();
    let r: Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let markers = r["nonrigid"][0][0]["markers"].as_array().unwrap();
    assert_eq!(markers.len(), 6);
    for m in markers {
        let (before, after) = (
            m["missing_before"].as_u64().unwrap(),
            m["missing_after"].as_u64().unwrap(),
        );
        if m["label"] == "RKnee" {
            assert_eq!(after, before, "the dead knee has nothing to learn from");
        } else {
            assert!(after * 5 <= before, "{m}");
        }
    }
    // The output file has the left knee (28) almost everywhere, and the dead right knee (22)
    // from the learned stage, mirrored from the left leg.
    let (left, right) = (
        measured_share(&out.join("d.c3d"), 27),
        measured_share(&out.join("d.c3d"), 21),
    );
    // The right knee is learned from the right foot, wherever the foot was there when the
    // learned stage ran: the demo hides a whole foot for seconds now and then, which the body
    // stage leaves missing (it refuses estimates it cannot trust). The expected-error pass
    // fills those foot gaps afterwards (the PCA over all markers, where its reruns found it
    // good enough), not the knee, which has no measured sample to learn it from.
    let foot = (22..26)
        .map(|m| measured_share(&out.join("d.c3d"), m))
        .fold(1.0f64, f64::min);
    assert!(
        left > 0.95 && right > 0.8 && foot > 0.95,
        "left {left}, right {right}, right foot {foot}"
    );
    let learned = &r["learned"][0][0];
    assert_eq!(learned["map"], "left leg to right leg");
    // All but where the right foot is hidden for seconds (see above).
    assert!(learned["filled"].as_u64().unwrap() > 12_000, "{learned}");
    assert!(learned["offset_mm"].is_null());
}

/// The frames of marker `m` missing in `input` and present in `output`, and the median
/// distance (mm) there between `output` and `truth`.
fn median_error_of_fills(input: &Path, output: &Path, truth: &Path, m: usize) -> (usize, f64) {
    let i = io::load(input, &LoadOptions::default()).unwrap();
    let a = io::load(output, &LoadOptions::default()).unwrap();
    let t = io::load(truth, &LoadOptions::default()).unwrap();
    let mut e: Vec<f64> = (0..a.frames())
        .filter(|&f| !i.is_valid(f, MarkerIndex(m)))
        .filter_map(|f| {
            let (p, q) = (
                a.position_mm(f, MarkerIndex(m))?,
                t.position_mm(f, MarkerIndex(m))?,
            );
            Some(
                (0..3)
                    .map(|k| (p[k] as f64 - q[k] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt(),
            )
        })
        .collect();
    e.sort_by(f64::total_cmp);
    (e.len(), e.get(e.len() / 2).copied().unwrap_or(f64::NAN))
}

#[test]
fn a_subject_whose_knee_is_dead_everywhere_can_learn_it_from_other_subjects() {
    let dir = tempfile::tempdir().unwrap();
    let (s1, s2) = (dir.path().join("s1"), dir.path().join("s2"));
    std::fs::create_dir_all(&s1).unwrap();
    std::fs::create_dir_all(&s2).unwrap();
    // Subject 1's knee is seen (its blocks are demo truth files); subject 2's is dead in both.
    for (i, seed) in [(1, 11), (2, 12)] {
        demo(&dir.path().join(format!("t{i}.c3d")), 20, seed);
        std::fs::rename(
            dir.path().join(format!("t{i}.truth.c3d")),
            s1.join(format!("b{i}.c3d")),
        )
        .unwrap();
    }
    demo(&s2.join("b1.c3d"), 20, 13);
    demo(&s2.join("b2.c3d"), 20, 14);
    let toml = std::fs::read_to_string("assets/models/audiomaze32.toml").unwrap();
    let toml = toml.replace(
        "[params.learned]\n",
        "[params.learned]\nfrom_other_subjects = true\n",
    );
    assert!(toml.contains("from_other_subjects = true"));
    let model = dir.path().join("model.toml");
    std::fs::write(&model, toml).unwrap();
    let (out, report) = (dir.path().join("out"), dir.path().join("r.json"));
    mocapfix()
        .args(["correct", "--stages", "within,learned", "--model"])
        .arg(&model)
        .arg("--output-dir")
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .arg(&s1)
        .arg(&s2)
        .assert()
        .success();
    let r: Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    // Subject 1 needs nothing; subject 2 learned from subject 1, one network for both blocks.
    assert_eq!(
        r["learned"][0].as_array().unwrap().len(),
        0,
        "{}",
        r["learned"]
    );
    let l = &r["learned"][1].as_array().unwrap();
    assert_eq!(l.len(), 1, "{l:?}");
    assert!(
        l[0]["map"].as_str().unwrap().contains("other people"),
        "{l:?}"
    );
    // Both blocks' knee, but where the demo hides the whole right foot for seconds.
    assert!(
        l[0]["filled"].as_u64().unwrap() > 2 * 9000 * 95 / 100,
        "{l:?}"
    );
    for b in ["b1", "b2"] {
        let truth = s2.join(format!("{b}.truth.c3d"));
        let (n, med) = median_error_of_fills(
            &s2.join(format!("{b}.c3d")),
            &out.join(format!("s2/{b}.c3d")),
            &truth,
            21,
        );
        eprintln!("{b}: {n} fills, median {med:.1} mm");
        assert!(
            n > 8000,
            "{b}: {n} fills (of 9000 frames, the right foot hidden in some)"
        );
        assert!(med < 40.0, "{b}: median {med:.1} mm from other people");
    }
}
