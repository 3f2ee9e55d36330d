//! EEGLAB datasets: the demo's .set in both layouts, real EEGLAB files, storing a correction
//! without touching anything else, and (with Octave, from .ci/run) a real MATLAB-compatible
//! client reading the result.

// A test (or benchmark) may panic where library code may not.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use mocapfix::demo::{Demo, DemoConfig, generate};
use mocapfix::io::LoadOptions;
use mocapfix::io::eeglab::{CorrectionInfo, SetFile, SetLayout};
use mocapfix::io::mat::{Class, MatFile};
use mocapfix::model::{FillMethod, MarkerIndex, MarkerModel, Provenance, Recording};
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

fn demo(seconds: f64) -> Demo {
    generate(&DemoConfig {
        seconds,
        ..Default::default()
    })
}

fn write_demo(dir: &Path, name: &str, layout: SetLayout, d: &Demo) -> PathBuf {
    let p = dir.join(name);
    mocapfix::demo::write(d, &p, layout).unwrap();
    p
}

fn opts() -> LoadOptions {
    LoadOptions {
        markers: Some(32),
        ..Default::default()
    }
}

/// A correction to store: some missing samples filled with the truth, as a stage would.
fn corrected(d: &Demo, rec: &Recording) -> (Recording, usize) {
    let mut c = rec.clone();
    let mut filled = 0;
    for f in (0..rec.frames()).step_by(7) {
        for m in [0usize, 15, 24] {
            if !c.is_valid(f, MarkerIndex(m)) {
                let p = d.truth.position_mm(f, MarkerIndex(m)).unwrap();
                c.set(f, MarkerIndex(m), p, Provenance::filled(FillMethod::Spline));
                filled += 1;
            }
        }
    }
    (c, filled)
}

fn info() -> CorrectionInfo {
    let model = MarkerModel::audiomaze32();
    CorrectionInfo {
        model_toml: model.to_toml(),
        params_toml: model.params.to_toml(),
        stages: vec!["spline".into()],
    }
}

#[test]
fn demo_set_reads_back_as_the_demo_in_both_layouts() {
    let dir = tempfile::tempdir().unwrap();
    let d = demo(8.0);
    for (layout, name) in [
        (SetLayout::FieldsAsVariables, "s.set"),
        (SetLayout::EegVariable, "e.set"),
    ] {
        let path = write_demo(dir.path(), name, layout, &d);
        let set = SetFile::read(&path).unwrap();
        assert_eq!(set.layout, layout);
        let mocap = set.mocap(&opts()).unwrap();
        let rec = &mocap.recording;
        assert_eq!(
            (rec.frames(), rec.markers(), rec.rate_hz()),
            (8 * 480, 32, 480.0),
            "{name}"
        );
        for f in 0..rec.frames() {
            for m in 0..32 {
                let (a, b) = (
                    d.recording.position_mm(f, MarkerIndex(m)),
                    rec.position_mm(f, MarkerIndex(m)),
                );
                assert_eq!(
                    a.is_some(),
                    b.is_some(),
                    "{name}: validity at {f},{m} (Conf decides)"
                );
                if let (Some(a), Some(b)) = (a, b) {
                    for k in 0..3 {
                        assert!((a[k] - b[k]).abs() < 1e-3, "{name}: {a:?} {b:?}");
                    }
                }
            }
        }
        // Opening applies the audiomaze32 model to .set files by default.
        let opened = mocapfix::workflow::open(&path, &LoadOptions::default(), None).unwrap();
        assert_eq!(opened.model.unwrap().name, "audiomaze32");
        assert_eq!(opened.recording.labels()[21], "RKnee");
    }
}

#[test]
fn ambiguous_layout_is_an_error_listing_the_readings() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_demo(
        dir.path(),
        "a.set",
        SetLayout::FieldsAsVariables,
        &demo(2.0),
    );
    let set = SetFile::read(&path).unwrap();
    let e = set.mocap(&LoadOptions::default()).unwrap_err().to_string();
    assert!(
        e.contains("a.set") && e.contains("--mocap-layout") && e.contains("c-t"),
        "{e}"
    );
    assert!(e.contains("43 markers") && e.contains("32 markers"), "{e}");
}

#[test]
fn storing_changes_only_the_audiomaze_struct() {
    let dir = tempfile::tempdir().unwrap();
    let d = demo(6.0);
    for (layout, name) in [
        (SetLayout::FieldsAsVariables, "s.set"),
        (SetLayout::EegVariable, "e.set"),
    ] {
        let path = write_demo(dir.path(), name, layout, &d);
        let original = MatFile::parse(&std::fs::read(&path).unwrap()).unwrap();
        let mut set = SetFile::read(&path).unwrap();
        let mocap = set.mocap(&opts()).unwrap();
        let (c, filled) = corrected(&d, &mocap.recording);
        assert!(filled > 10);
        set.store_corrected(&mocap, &c, &info()).unwrap();
        let out = dir.path().join(format!("out_{name}"));
        set.write(&out, true).unwrap();

        let back = MatFile::parse(&std::fs::read(&out).unwrap()).unwrap();
        match layout {
            SetLayout::FieldsAsVariables => {
                assert_eq!(back.vars.len(), original.vars.len());
                for (a, b) in original.vars.iter().zip(&back.vars) {
                    assert_eq!(a.name(), b.name());
                    if a.name() != "etc" {
                        assert_eq!(
                            a.raw_bytes(),
                            b.raw_bytes(),
                            "{name}: {} must be byte-identical",
                            a.name()
                        );
                    }
                }
            }
            SetLayout::EegVariable => {
                let (a, b) = (original.get("EEG").unwrap(), back.get("EEG").unwrap());
                assert_eq!(a.fields(), b.fields());
                for f in a.fields() {
                    if f != "etc" {
                        assert_eq!(a.field(f), b.field(f), "{name}: EEG.{f}");
                    }
                }
            }
        }
        let set2 = SetFile::read(&out).unwrap();
        let data = set2.audiomaze("phaseSpaceData").unwrap();
        let corr = set2.audiomaze("phaseSpaceCorrected").unwrap();
        assert_eq!(
            (corr.class(), &corr.dims),
            (Some(Class::Single), &data.dims),
            "{name}"
        );
        assert_eq!(
            data,
            set.mocap_array().unwrap(),
            "{name}: phaseSpaceData untouched"
        );
        // The corrected values: filled samples carry the truth and Conf 1.
        let v = corr.to_f64().unwrap();
        let channels = corr.dims[0];
        let mut checked = 0;
        for f in (0..c.frames()).step_by(7) {
            for m in [0usize, 15, 24] {
                if c.provenance(f, MarkerIndex(m)) == Provenance::filled(FillMethod::Spline) {
                    let p = d.truth.position_mm(f, MarkerIndex(m)).unwrap();
                    for k in 0..3 {
                        assert!((v[f * channels + 4 * m + k] * 1000.0 - p[k] as f64).abs() < 1e-2);
                    }
                    assert_eq!(v[f * channels + 4 * m + 3], 1.0);
                    checked += 1;
                }
            }
        }
        assert_eq!(checked, filled);
        // What the correction does not decide stays the file's: the Conf of every measured
        // sample and the trigger channel after the markers.
        let orig = data.to_f64().unwrap();
        assert_eq!(
            channels,
            4 * 32 + 1,
            "{name}: x, y, z, Conf per marker and a trigger"
        );
        let mut kept = 0;
        for f in 0..c.frames() {
            for m in 0..32 {
                if c.provenance(f, MarkerIndex(m)).is_measured() {
                    let i = f * channels + 4 * m + 3;
                    assert_eq!(v[i].to_bits(), orig[i].to_bits(), "{name}: Conf at {f},{m}");
                    kept += 1;
                }
            }
            let i = f * channels + channels - 1;
            assert_eq!(v[i].to_bits(), orig[i].to_bits(), "{name}: trigger at {f}");
        }
        assert!(kept > c.frames() * 20, "{name}: {kept} measured samples");
        // The dead knee stays missing: NaN with Conf -1.
        assert!(v[4 * 21].is_nan() && v[4 * 21 + 3] == -1.0);
        let info = set2.audiomaze("phaseSpaceCorrectionInfo").unwrap();
        let prov = info.field("provenance").unwrap();
        assert_eq!(
            (prov.class(), prov.dims.clone()),
            (Some(Class::UInt8), vec![c.frames(), 32])
        );
        let codes = prov.to_f64().unwrap();
        assert_eq!(
            codes.iter().filter(|&&x| x == 20.0).count(),
            filled,
            "code 16 + spline(4)"
        );
        let counts = info.field("counts").unwrap();
        assert_eq!(
            counts.field("filled").unwrap().to_f64().unwrap(),
            vec![filled as f64]
        );
        assert!(
            info.field("model")
                .unwrap()
                .to_text()
                .unwrap()
                .contains("audiomaze32")
        );
        // Reading the stored file as a recording gives the original data, not the correction.
        let again = set2.mocap(&opts()).unwrap();
        assert_eq!(
            again.recording.positions_mm().len(),
            mocap.recording.positions_mm().len()
        );
    }
}

#[test]
fn in_place_keeps_a_backup_of_the_original() {
    let dir = tempfile::tempdir().unwrap();
    let d = demo(3.0);
    let path = write_demo(dir.path(), "p.set", SetLayout::FieldsAsVariables, &d);
    let before = std::fs::read(&path).unwrap();
    let mut set = SetFile::read(&path).unwrap();
    let mocap = set.mocap(&opts()).unwrap();
    let (c, _) = corrected(&d, &mocap.recording);
    set.store_corrected(&mocap, &c, &info()).unwrap();
    set.write(&path, true).unwrap();
    assert_eq!(std::fs::read(dir.path().join("p.set.bak")).unwrap(), before);
    assert!(
        SetFile::read(&path)
            .unwrap()
            .audiomaze("phaseSpaceCorrected")
            .is_some()
    );
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(!names.iter().any(|n| n.ends_with(".tmp")), "{names:?}");
}

/// Real EEGLAB files get motion-capture data added, then a correction stored: everything the
/// file had before survives, and a .fdt is copied when the output goes elsewhere.
fn real_file_round(rel: &str, dir: &Path) -> (PathBuf, PathBuf, usize) {
    let src = common::shared_data(rel);
    let set0 = SetFile::read(&src).unwrap();
    let pnts = set0.field("pnts").unwrap().to_f64().unwrap()[0] as usize
        * set0.field("trials").unwrap().to_f64().unwrap()[0] as usize;
    let srate = set0.field("srate").unwrap().to_f64().unwrap()[0];
    let d = generate(&DemoConfig {
        seconds: pnts as f64 / 480.0,
        ..Default::default()
    });
    let stream = mocapfix::demo::phasespace_stream(&d, &d.recording);
    assert_eq!(stream.dims[1], pnts, "{rel}");
    let mut with_mocap = set0.clone();
    with_mocap.set_audiomaze("phaseSpaceData", stream).unwrap();
    let stem = Path::new(rel)
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    let orig = dir.join(format!("orig_{stem}"));
    with_mocap.write(&orig, false).unwrap();

    let mut set = SetFile::read(&orig).unwrap();
    let mocap = set.mocap(&opts()).unwrap();
    assert_eq!(
        mocap.recording.rate_hz(),
        srate,
        "{rel}: the rate comes from EEG.srate"
    );
    let (c, _) = corrected(&d, &mocap.recording);
    set.store_corrected(&mocap, &c, &info()).unwrap();
    let sub = dir.join("out");
    std::fs::create_dir_all(&sub).unwrap();
    let out = sub.join(&stem);
    set.write(&out, true).unwrap();
    if let Some(fdt) = set.fdt_name() {
        assert_eq!(
            std::fs::read(src.with_file_name(&fdt)).unwrap(),
            std::fs::read(sub.join(&fdt)).unwrap(),
            "{rel}: the .fdt is copied beside the output"
        );
    }
    (orig, out, pnts)
}

const REAL_SETS: [&str; 3] = [
    "mat/eeglab/eeglab_data.set",
    "mat/eeglab/eeglab_data_numerical_events.set",
    "mat/eeglab/sub-S1_ses-01_task-Experiment_run-01_eeg.set",
];

#[test]
#[ignore = "needs ../shared/data (set MOCAPFIX_SHARED_DATA)"]
fn real_eeglab_files_keep_every_field() {
    let dir = tempfile::tempdir().unwrap();
    for rel in REAL_SETS {
        let src = MatFile::parse(&std::fs::read(common::shared_data(rel)).unwrap()).unwrap();
        let (orig, out, _) = real_file_round(rel, dir.path());
        let back = MatFile::parse(&std::fs::read(&out).unwrap()).unwrap();
        let o = MatFile::parse(&std::fs::read(&orig).unwrap()).unwrap();
        // Every variable but the one holding etc is byte-identical to the original file's.
        for v in &src.vars {
            let b = back.vars.iter().find(|x| x.name() == v.name()).unwrap();
            if v.name() != "etc" && v.name() != "EEG" {
                assert_eq!(v.raw_bytes(), b.raw_bytes(), "{rel}: {}", v.name());
            }
        }
        if let (Some(a), Some(b)) = (src.get("EEG"), back.get("EEG")) {
            for f in a.fields() {
                if f != "etc" {
                    assert_eq!(a.field(f), b.field(f), "{rel}: EEG.{f}");
                }
            }
        }
        assert_eq!(o.vars.len(), back.vars.len(), "{rel}");
    }
}

#[test]
#[ignore = "needs GNU Octave (octave-cli) and ../shared/data; .ci/run installs it and runs this"]
fn octave_loads_what_mocapfix_stores() {
    let dir = tempfile::tempdir().unwrap();
    let script_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/oracle");
    let check = |orig: &Path, out: &Path, t: usize, expected: bool| {
        let cmd = format!(
            "addpath('{}'); octave_check_set('{}', '{}', {t}, 32, {})",
            script_dir.display(),
            orig.display(),
            out.display(),
            expected as u8
        );
        let o = Command::new("octave-cli")
            .args(["--no-gui", "--quiet", "--eval", &cmd])
            .output()
            .expect("octave-cli must be installed for this test");
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            o.status.success() && text.contains("OK"),
            "{}: {text}",
            out.display()
        );
    };
    // The demo, both layouts, written to a new file and in place.
    let d = demo(4.0);
    for (layout, name) in [
        (SetLayout::FieldsAsVariables, "s.set"),
        (SetLayout::EegVariable, "e.set"),
    ] {
        let path = write_demo(dir.path(), name, layout, &d);
        let pristine = dir.path().join(format!("pristine_{name}"));
        std::fs::copy(&path, &pristine).unwrap();
        let mut set = SetFile::read(&path).unwrap();
        let mocap = set.mocap(&opts()).unwrap();
        let (mut c, _) = corrected(&d, &mocap.recording);
        // Every fill expected to err 2.5 mm, as the expected-error pass would store it.
        let errors: Vec<f32> = c
            .provenance_all()
            .iter()
            .map(|p| {
                if p.has_value() && !p.is_measured() {
                    2.5
                } else {
                    f32::NAN
                }
            })
            .collect();
        c.set_expected_errors_mm(Some(errors)).unwrap();
        set.store_corrected(&mocap, &c, &info()).unwrap();
        let out = dir.path().join(format!("out_{name}"));
        set.write(&out, true).unwrap();
        check(&pristine, &out, c.frames(), true);
        set.write(&path, true).unwrap();
        check(&pristine, &path, c.frames(), true);
    }
    // Real EEGLAB files with motion capture added.
    for rel in REAL_SETS {
        let (orig, out, t) = real_file_round(rel, dir.path());
        check(&orig, &out, t, false);
    }
}

#[test]
fn info_on_a_set_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_demo(
        dir.path(),
        "i.set",
        SetLayout::FieldsAsVariables,
        &demo(2.0),
    );
    let v = common::info_json(&path, &[]);
    assert_eq!(v["frames"], 960);
    assert_eq!(v["dead_markers"], serde_json::json!([22]));
    assert_eq!(v["format"], "set");
}

#[test]
#[ignore = "needs ../shared/data (set MOCAPFIX_SHARED_DATA)"]
fn v73_set_is_read_and_a_correction_goes_to_a_v7_file_beside_it() {
    let dir = tempfile::tempdir().unwrap();
    let src = common::shared_data("mat/pymatreader/test_raw_h5.set");
    let fdt = common::shared_data("mat/pymatreader/test_raw.fdt");
    let path = dir.path().join("h5.set");
    std::fs::copy(&src, &path).unwrap();
    std::fs::copy(&fdt, dir.path().join("test_raw.fdt")).unwrap();
    let before = std::fs::read(&path).unwrap();
    let mut set = SetFile::read(&path).unwrap();
    assert!(set.is_v73());
    assert_eq!(set.layout, SetLayout::EegVariable);
    assert_eq!(set.fdt_name().as_deref(), Some("test_raw.fdt"));
    let pnts = set.field("pnts").unwrap().to_f64().unwrap()[0] as usize;
    assert_eq!(set.field("nbchan").unwrap().to_f64().unwrap(), vec![32.0]);
    let d = generate(&DemoConfig {
        seconds: pnts as f64 / 480.0,
        ..Default::default()
    });
    set.set_audiomaze(
        "phaseSpaceData",
        mocapfix::demo::phasespace_stream(&d, &d.recording),
    )
    .unwrap();
    // As long as EEG's, the motion capture takes EEG.srate (128 Hz here).
    let mocap = set.mocap(&opts()).unwrap();
    assert_eq!(mocap.recording.rate_hz(), 128.0);
    let (c, _) = corrected(&d, &mocap.recording);
    set.store_corrected(&mocap, &c, &info()).unwrap();
    // "In place" on a v7.3 file: the original stays, a v7 file goes beside it.
    let written = set.write(&path, true).unwrap();
    assert_eq!(written, dir.path().join("h5.v7.set"));
    assert_eq!(
        std::fs::read(&path).unwrap(),
        before,
        "the v7.3 original is untouched"
    );
    let back = SetFile::read(&written).unwrap();
    assert!(!back.is_v73());
    assert_eq!(back.mat.version, mocapfix::io::mat::Version::V7);
    let orig = MatFile::parse(&before).unwrap();
    let (a, b) = (orig.get("EEG").unwrap(), back.mat.get("EEG").unwrap());
    assert_eq!(a.fields(), b.fields());
    for f in a.fields() {
        if f != "etc" {
            assert!(
                a.field(f).unwrap().same_value(b.field(f).unwrap()),
                "EEG.{f}"
            );
        }
    }
    assert!(back.audiomaze("phaseSpaceCorrected").is_some());
}

/// A correction as large as phaseSpaceData beside it (4 h at 480 Hz: 3.6 GB each) would
/// overflow the 4 GB a MAT v7 variable holds: refused up front, naming the file and the way
/// out.
#[test]
fn a_correction_too_large_for_a_mat_variable_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = demo(2.0);
    for (layout, name, holder) in [
        (SetLayout::FieldsAsVariables, "s.set", "etc"),
        (SetLayout::EegVariable, "e.set", "EEG"),
    ] {
        let path = write_demo(dir.path(), name, layout, &d);
        let set = SetFile::read(&path).unwrap();
        let shape = set.mocap(&opts()).unwrap().shape();
        set.check_correction_fits(&shape).unwrap();
        // The same layout, 5 h long: its correction alone is over 4 GB (a real file of
        // that length holds as much again in phaseSpaceData, so 2.4 h is the limit there).
        let mut long = shape;
        long.layout.frames = 480 * 5 * 3600;
        long.numel = 129 * long.layout.frames;
        let msg = set.check_correction_fits(&long).unwrap_err().to_string();
        assert!(
            msg.contains(name)
                && msg.contains(holder)
                && msg.contains("4 GB")
                && msg.contains("convert"),
            "{msg}"
        );
    }
}
