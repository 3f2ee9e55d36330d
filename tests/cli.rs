//! The `mocapfix` binary end to end: info, convert, demo, and clear errors.

// A test (or benchmark) may panic where library code may not.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use assert_cmd::Command;
use serde_json::Value;
use std::path::PathBuf;

mod common;

/// A recording kept in tests/data/mocap.
fn data_file(name: &str) -> PathBuf {
    common::data(&format!("mocap/{name}"))
}

fn mocapfix() -> Command {
    Command::cargo_bin("mocapfix").unwrap()
}

use common::info_json;

fn fail(args: &[&std::ffi::OsStr]) -> String {
    let out = mocapfix().args(args).output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(1),
        "stdout {}",
        String::from_utf8_lossy(&out.stdout)
    );
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    assert!(!err.contains("panicked"), "{err}");
    err
}

#[test]
fn info_json_has_the_promised_fields() {
    let v = info_json(&data_file("ktk_optitrack_walking.c3d"), &[]);
    assert_eq!(v["frames"], 3361);
    assert_eq!(v["rate_hz"], 160.0);
    assert_eq!(v["markers"], 12);
    assert_eq!(v["labels"].as_array().unwrap().len(), 12);
    let m = v["missing_fraction"].as_f64().unwrap();
    assert!((m - 0.0743).abs() < 0.0005, "{m}");
    let per = v["per_marker_missing"].as_array().unwrap();
    assert_eq!(per.len(), 12);
    let mean: f64 = per.iter().map(|x| x.as_f64().unwrap()).sum::<f64>() / 12.0;
    assert!((mean - m).abs() < 1e-9);
    assert_eq!(v["dead_markers"].as_array().unwrap().len(), 0);
    assert_eq!(v["per_marker_longest_gap_frames"][0], 1007);
}

#[test]
fn info_in_model_order_with_a_model() {
    let v = info_json(&data_file("cmu_85_02.c3d"), &["--model", "cmu41"]);
    assert_eq!(v["model"], "cmu41");
    assert_eq!(v["markers"], 41);
    assert!(
        v["labels"][0].as_str().unwrap().ends_with("LFHD"),
        "{}",
        v["labels"][0]
    );
    assert_eq!(v["up_axis"], "+Z");
    let hdm = info_json(&data_file("hdm05_bd_excerpt.c3d"), &[]);
    assert_eq!(hdm["file_markers"], 44);
    assert_eq!(hdm["markers"], 41);
}

#[test]
fn demo_then_info_and_convert() {
    let dir = tempfile::tempdir().unwrap();
    let c3d = dir.path().join("demo.c3d");
    let out = mocapfix()
        .args(["demo", "--seconds", "12", "--seed", "7"])
        .arg(&c3d)
        .output()
        .unwrap();
    common::assert_success(&out);
    for side in ["demo.truth.c3d", "demo.truth.json"] {
        assert!(dir.path().join(side).exists(), "{side}");
    }
    let v = info_json(&c3d, &[]);
    assert_eq!(v["frames"], 12 * 480);
    assert_eq!(v["rate_hz"], 480.0);
    assert_eq!(v["markers"], 32);
    assert_eq!(v["units"], "m");
    assert_eq!(v["model"], "audiomaze32");
    assert_eq!(v["up_axis"], "+Y");
    assert_eq!(v["dead_markers"], serde_json::json!([22]));
    let truth = info_json(&dir.path().join("demo.truth.c3d"), &[]);
    assert_eq!(truth["missing_fraction"], 0.0);
    let events: Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("demo.truth.json")).unwrap())
            .unwrap();
    assert!(!events["gaps"].as_array().unwrap().is_empty());

    // c3d -> csv -> c3d keeps what info reports.
    let csv = dir.path().join("demo.csv");
    mocapfix()
        .arg("convert")
        .arg(&c3d)
        .arg(&csv)
        .assert()
        .success();
    let back = dir.path().join("back.c3d");
    mocapfix()
        .arg("convert")
        .arg(&csv)
        .arg(&back)
        .assert()
        .success();
    let w = info_json(&back, &[]);
    for key in [
        "frames",
        "rate_hz",
        "markers",
        "labels",
        "dead_markers",
        "per_marker_missing",
        "units",
    ] {
        assert_eq!(w[key], v[key], "{key}");
    }
    // Overwriting keeps a backup; --no-backup does not make one.
    mocapfix()
        .arg("convert")
        .arg(&c3d)
        .arg(&csv)
        .assert()
        .success();
    assert!(dir.path().join("demo.csv.bak").exists());
    let csv2 = dir.path().join("other.csv");
    std::fs::write(&csv2, "old").unwrap();
    mocapfix()
        .arg("convert")
        .arg(&c3d)
        .arg(&csv2)
        .arg("--no-backup")
        .assert()
        .success();
    assert!(!dir.path().join("other.csv.bak").exists());
}

#[test]
fn errors_name_the_file_and_exit_1() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.c3d");
    let e = fail(&["info".as_ref(), missing.as_os_str()]);
    assert!(e.contains("nope.c3d"), "{e}");
    assert_eq!(e.matches("No such file").count(), 1, "the reason once: {e}");

    let junk = dir.path().join("junk.c3d");
    std::fs::write(
        &junk,
        b"this is not a c3d file at all, just some text that is long enough",
    )
    .unwrap();
    let e = fail(&["info".as_ref(), junk.as_os_str()]);
    assert!(
        e.contains("junk.c3d") && e.contains("not a C3D file"),
        "{e}"
    );

    let short = dir.path().join("short.c3d");
    std::fs::write(
        &short,
        &std::fs::read(data_file("cmu_85_02.c3d")).unwrap()[..3000],
    )
    .unwrap();
    let out = mocapfix().arg("info").arg(&short).output().unwrap();
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));

    let e = fail(&["info".as_ref(), common::data("README.md").as_os_str()]);
    assert!(
        e.contains("README.md") && e.contains("unknown file type"),
        "{e}"
    );

    let model = dir.path().join("bad.toml");
    std::fs::write(
        &model,
        "name = 'x'\nmarkers = 4\n[[rigid_body]]\nname = 'Arm'\nmarkers = [1, 2]\n",
    )
    .unwrap();
    let e = fail(&[
        "info".as_ref(),
        data_file("cmu_85_02.c3d").as_os_str(),
        "--model".as_ref(),
        model.as_os_str(),
    ]);
    assert!(
        e.contains("bad.toml") && e.contains("rigid body \"Arm\" has 2 markers"),
        "{e}"
    );

    let e = fail(&[
        "info".as_ref(),
        data_file("ktk_optitrack_walking.c3d").as_os_str(),
        "--model".as_ref(),
        "cmu41".as_ref(),
    ]);
    assert!(
        e.contains("ktk_optitrack_walking.c3d") && e.contains("no matching labels"),
        "{e}"
    );

    let csv = dir.path().join("norate.csv");
    std::fs::write(&csv, "a_x,a_y,a_z\n1,2,3\n").unwrap();
    let e = fail(&["info".as_ref(), csv.as_os_str()]);
    assert!(e.contains("norate.csv") && e.contains("--rate-hz"), "{e}");
    // ... and the override works.
    let v = info_json(&csv, &["--rate-hz", "200", "--units", "mm"]);
    assert_eq!(v["rate_hz"], 200.0);

    let same = dir.path().join("same.csv");
    std::fs::write(&same, "# rate_hz: 10\na_x,a_y,a_z\n1,2,3\n").unwrap();
    let e = fail(&["convert".as_ref(), same.as_os_str(), same.as_os_str()]);
    assert!(e.contains("same file"), "{e}");
    assert_eq!(
        std::fs::read_to_string(&same).unwrap(),
        "# rate_hz: 10\na_x,a_y,a_z\n1,2,3\n"
    );
}

#[test]
fn a_file_cut_short_is_corrected_with_a_warning_and_one_with_no_frame_is_an_error() {
    let full = std::fs::read(data_file("cmu_85_02.c3d")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Cut inside the parameter section: nothing to read.
    let none = dir.path().join("none.c3d");
    std::fs::write(&none, &full[..3000]).unwrap();
    let out_dir = dir.path().join("out");
    for cmd in [&["info"][..], &["correct", "--output-dir"]] {
        let mut args: Vec<&std::ffi::OsStr> = cmd.iter().map(|a| a.as_ref()).collect();
        if cmd.len() > 1 {
            args.push(out_dir.as_os_str());
        }
        args.push(none.as_os_str());
        let e = fail(&args);
        assert!(
            e.contains("none.c3d") && e.contains("no frame could be read"),
            "{e}"
        );
    }
    assert!(!out_dir.join("none.c3d").exists());
    // Cut after some frames: corrected, and the report says the file was cut short.
    let part = dir.path().join("part.c3d");
    std::fs::write(&part, &full[..full.len() / 3]).unwrap();
    let report = dir.path().join("r.json");
    let out = mocapfix()
        .args(["correct".as_ref(), part.as_os_str()])
        .args(["--stages", "within", "--no-expected-error", "--output-dir"])
        .arg(&out_dir)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    common::assert_success(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("warning: the header announces"), "{text}");
    let v: Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let w = &v["warnings"][part.display().to_string()][0];
    assert!(w.as_str().unwrap().contains("truncated"), "{v}");
}

#[test]
fn info_prints_a_readable_table() {
    let out = mocapfix()
        .arg("info")
        .arg(data_file("ktk_optitrack_walking.c3d"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("frames      3361 at 160 Hz (21.01 s)"),
        "{text}"
    );
    assert!(text.contains("Foot_Marker1"), "{text}");
    assert!(text.contains("1007 frames (6.294 s)"), "{text}");
}

#[test]
fn a_closed_pipe_ends_output_quietly() {
    // `mocapfix info FILE | head -1`: the reader is gone before the output is written.
    for args in [vec!["info"], vec!["info", "--json"]] {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_mocapfix"))
            .args(&args)
            .arg(data_file("cmu_85_02.c3d"))
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success() && !err.contains("panicked"),
            "{args:?}: {err}"
        );
    }
}
