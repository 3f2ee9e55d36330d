//! Frame and movie export (`mocapfix::workflow::export`, `mocapfix export`): the movie has exactly the
//! frames asked for and is H.264 (read back and decoded here; ffprobe from Debian's ffmpeg
//! is the independent oracle CI also runs), a frame matches the reference image, and a
//! cancelled or failed export leaves nothing behind.

// A test (or benchmark) may panic where library code may not.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use mocapfix::demo::{DemoConfig, generate};
use mocapfix::io::video::VideoTarget;
use mocapfix::model::{MarkerModel, Recording, SignedAxis};
use mocapfix::workflow::export::{ExportError, MovieInput, MovieSpec, MovieView, export_movie};
use std::path::Path;
use std::process::Command;

fn demo() -> Recording {
    generate(&DemoConfig {
        seconds: 4.0,
        ..Default::default()
    })
    .recording
}

/// "original" before and after (what is shown does not matter for these tests, only the
/// frames and files).
fn export(
    rec: &Recording,
    spec: &MovieSpec,
    progress: &mut dyn FnMut(usize, usize) -> bool,
) -> Result<mocapfix::workflow::export::ExportSummary, ExportError> {
    let model = MarkerModel::audiomaze32();
    let input = MovieInput {
        source: "demo".into(),
        before: rec,
        before_label: "original".into(),
        after: rec,
        after_label: "original".into(),
        model: &model,
        up: SignedAxis::PLUS_Y,
    };
    export_movie(&input, spec, None, progress)
}

#[cfg(feature = "h264")]
fn ffprobe(path: &Path, entries: &str) -> String {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0"])
        .args([
            "-show_entries",
            entries,
            "-of",
            "default=noprint_wrappers=1",
        ])
        .arg(path)
        .output()
        .expect("ffprobe (Debian package ffmpeg, which .ci/run installs) must be on PATH");
    assert!(
        out.status.success(),
        "ffprobe failed on {}: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// The split view of 1.5 s at 24 fps, 320 x 240.
#[cfg(feature = "h264")]
fn write_test_movie(dir: &Path) -> std::path::PathBuf {
    let rec = demo();
    let path = dir.join("walk.mp4");
    let mut spec = MovieSpec::new(VideoTarget::Mp4(path.clone()));
    spec.from_s = 0.5;
    spec.to_s = Some(2.0);
    spec.fps = 24.0;
    spec.size_px = [320, 240];
    spec.view = MovieView::Split;
    let mut calls = 0;
    let done = export(&rec, &spec, &mut |_, _| {
        calls += 1;
        true
    })
    .unwrap();
    assert_eq!(done.frames, 36);
    assert_eq!(calls, 36);
    path
}

/// Read back with an MP4 reader of its own (the `mp4` crate) and decoded frame by frame
/// with OpenH264's decoder: every sample is an H.264 picture of the right size.
#[cfg(feature = "h264")]
#[test]
fn a_movie_of_n_frames_is_h264_with_exactly_n_frames() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_test_movie(dir.path());
    let file = std::fs::File::open(&path).unwrap();
    let size = file.metadata().unwrap().len();
    let mut mp4 = mp4::Mp4Reader::read_header(std::io::BufReader::new(file), size).unwrap();
    let (&id, track) = mp4
        .tracks()
        .iter()
        .find(|(_, t)| t.media_type().ok() == Some(mp4::MediaType::H264))
        .expect("an H.264 track");
    assert_eq!((track.width(), track.height()), (320, 240));
    assert!(
        (track.frame_rate() - 24.0).abs() < 0.01,
        "{}",
        track.frame_rate()
    );
    let (sps, pps) = (
        track.sequence_parameter_set().unwrap().to_vec(),
        track.picture_parameter_set().unwrap().to_vec(),
    );
    let n = mp4.sample_count(id).unwrap();
    assert_eq!(n, 36);
    let mut decoder = openh264::decoder::Decoder::new().unwrap();
    let annex_b = |nal: &[u8]| [&[0u8, 0, 0, 1][..], nal].concat();
    let mut headers = annex_b(&sps);
    headers.extend(annex_b(&pps));
    let _ = decoder.decode(&headers);
    let mut decoded = 0;
    for i in 1..=n {
        let sample = mp4.read_sample(id, i).unwrap().expect("a sample");
        // AVCC (4-byte lengths) to Annex B (start codes) for the decoder.
        let mut bytes = &sample.bytes[..];
        let mut packet = Vec::new();
        while bytes.len() >= 4 {
            let len = u32::from_be_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]) as usize;
            packet.extend(annex_b(&bytes[4..4 + len]));
            bytes = &bytes[4 + len..];
        }
        assert!(bytes.is_empty(), "sample {i} does not split into NAL units");
        if let Some(yuv) = decoder.decode(&packet).unwrap() {
            use openh264::formats::YUVSource;
            assert_eq!(yuv.dimensions(), (320, 240));
            decoded += 1;
        }
    }
    decoded += decoder.flush_remaining().unwrap().len();
    assert_eq!(decoded, 36);
    // Only the movie: no temporary file left beside it.
    assert_eq!(files_in(dir.path()), ["walk.mp4"]);
}

/// The same movie through an independent reader: ffprobe (Debian's ffmpeg), run by
/// `.ci/run` with the other oracles (`cargo test --release --test export -- --ignored`).
#[cfg(feature = "h264")]
#[test]
#[ignore = "oracle: needs ffprobe (apt-get install ffmpeg); .ci/run runs it"]
fn ffprobe_reads_the_movie_as_h264_with_exactly_n_frames() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_test_movie(dir.path());
    let probe = ffprobe(
        &path,
        "stream=codec_name,width,height,nb_read_frames,avg_frame_rate",
    );
    assert!(probe.contains("codec_name=h264"), "{probe}");
    assert!(
        probe.contains("width=320") && probe.contains("height=240"),
        "{probe}"
    );
    assert!(probe.contains("nb_read_frames=36"), "{probe}");
    assert!(probe.contains("avg_frame_rate=24/1"), "{probe}");
}

#[cfg(feature = "h264")]
#[test]
fn the_command_line_writes_a_movie_and_refuses_an_odd_size() {
    let dir = tempfile::tempdir().unwrap();
    let rec_path = dir.path().join("demo.c3d");
    let demo = generate(&DemoConfig {
        seconds: 3.0,
        ..Default::default()
    });
    mocapfix::demo::write(
        &demo,
        &rec_path,
        mocapfix::io::eeglab::SetLayout::FieldsAsVariables,
    )
    .unwrap();
    let movie = dir.path().join("out.mp4");
    let bin = env!("CARGO_BIN_EXE_mocapfix");
    let out = Command::new(bin)
        .args(["export"])
        .arg(&rec_path)
        .arg("--movie")
        .arg(&movie)
        .args([
            "--from", "1", "--to", "2", "--fps", "25", "--size", "480x270",
        ])
        .args(["--view", "overlay", "--stage", "within"])
        .output()
        .unwrap();
    common::assert_success(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("25 frames 480x270"), "{stdout}");
    let file = std::fs::File::open(&movie).unwrap();
    let size = file.metadata().unwrap().len();
    let mp4 = mp4::Mp4Reader::read_header(std::io::BufReader::new(file), size).unwrap();
    let counts: Vec<u32> = mp4.tracks().values().map(|t| t.sample_count()).collect();
    assert_eq!(counts, [25]);

    let odd = dir.path().join("odd.mp4");
    let out = Command::new(bin)
        .args(["export"])
        .arg(&rec_path)
        .arg("--movie")
        .arg(&odd)
        .args(["--size", "481x270", "--stage", "none"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("odd.mp4") && stderr.contains("even width and height"),
        "{stderr}"
    );
    assert!(!odd.exists());
}

#[test]
fn gif_and_png_frames_have_the_frames_asked_for() {
    let rec = demo();
    let dir = tempfile::tempdir().unwrap();
    let gif_path = dir.path().join("walk.gif");
    let mut spec = MovieSpec::new(VideoTarget::Gif(gif_path.clone()));
    spec.from_s = 1.0;
    spec.to_s = Some(1.5);
    spec.fps = 20.0;
    spec.size_px = [200, 150];
    export(&rec, &spec, &mut |_, _| true).unwrap();
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::RGBA);
    let mut decoder = opts
        .read_info(std::fs::File::open(&gif_path).unwrap())
        .unwrap();
    let (mut n, mut delay_cs) = (0, 0u32);
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        assert_eq!((frame.width, frame.height), (200, 150));
        delay_cs += frame.delay as u32;
        n += 1;
    }
    assert_eq!(n, 10);
    // Ten frames at 20 fps last half a second.
    assert_eq!(delay_cs, 50);

    let frames = dir.path().join("frames");
    spec.target = VideoTarget::Frames(frames.clone());
    spec.view = MovieView::Overlay;
    export(&rec, &spec, &mut |_, _| true).unwrap();
    let names = files_in(&frames);
    assert_eq!(names.len(), 10);
    assert_eq!(names[0], "frame_000001.png");
    assert_eq!(names[9], "frame_000010.png");
}

/// The reference: the demo at 2 s, overlay view, 320 x 180, default camera following the
/// person. `UPDATE_REFERENCE=1` rewrites it (look at it before committing).
#[test]
fn a_rendered_frame_matches_the_reference_image() {
    let rec = demo();
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("one");
    let mut spec = MovieSpec::new(VideoTarget::Frames(frames.clone()));
    spec.from_s = 2.0;
    spec.to_s = Some(2.0 + 1.0 / 30.0);
    spec.size_px = [320, 180];
    spec.view = MovieView::Overlay;
    export(&rec, &spec, &mut |_, _| true).unwrap();
    let png = frames.join("frame_000001.png");
    let reference = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/export_frame.png");
    if std::env::var_os("UPDATE_REFERENCE").is_some() {
        std::fs::copy(&png, &reference).unwrap();
    }
    let read = |p: &Path| {
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        ((info.width, info.height), buf)
    };
    let (size, got) = read(&png);
    let (ref_size, want) = read(&reference);
    assert_eq!(size, ref_size);
    let diffs: Vec<u8> = got.iter().zip(&want).map(|(a, b)| a.abs_diff(*b)).collect();
    let mean = diffs.iter().map(|&d| d as f64).sum::<f64>() / diffs.len() as f64;
    let far = diffs.iter().filter(|&&d| d > 40).count() as f64 / diffs.len() as f64;
    // Rasterisers differ in edge pixels (lavapipe and llvmpipe; other drivers): a tolerance,
    // not identity. A wrong camera, view, caption or colour moves thousands of pixels.
    assert!(mean < 2.0, "mean difference {mean:.2} of 255");
    assert!(
        far < 0.01,
        "{:.2} % of channels differ by more than 40",
        far * 100.0
    );
    // And the image is not blank: the markers and caption are in it.
    let bright = got.chunks(4).filter(|p| p[0] > 150 || p[1] > 150).count();
    assert!(bright > 200, "only {bright} bright pixels");
}

#[test]
fn a_cancelled_export_leaves_nothing_behind_and_keeps_the_old_output() {
    let rec = demo();
    let dir = tempfile::tempdir().unwrap();
    let mut targets = vec![
        VideoTarget::Gif(dir.path().join("walk.gif")),
        VideoTarget::Frames(dir.path().join("frames")),
    ];
    if cfg!(feature = "h264") {
        targets.push(VideoTarget::Mp4(dir.path().join("walk.mp4")));
    }
    // An older output of the same name stays as it was.
    std::fs::write(dir.path().join("walk.gif"), b"old movie").unwrap();
    for target in targets {
        let mut spec = MovieSpec::new(target.clone());
        spec.size_px = [160, 120];
        let err = export(&rec, &spec, &mut |k, _| k < 3).unwrap_err();
        assert!(
            matches!(err, ExportError::Cancelled { .. }),
            "{}: {err}",
            target.kind()
        );
        assert!(err.to_string().contains("cancelled"), "{err}");
    }
    assert_eq!(files_in(dir.path()), ["walk.gif"]);
    assert_eq!(
        std::fs::read(dir.path().join("walk.gif")).unwrap(),
        b"old movie"
    );
}

#[test]
fn a_failed_export_says_why_and_writes_nothing() {
    let rec = demo();
    let dir = tempfile::tempdir().unwrap();
    // A folder that does not exist.
    let missing = dir.path().join("no/such/folder/walk.gif");
    let mut spec = MovieSpec::new(VideoTarget::Gif(missing.clone()));
    spec.size_px = [160, 120];
    let err = export(&rec, &spec, &mut |_, _| true).unwrap_err();
    assert!(err.to_string().contains("no/such/folder/walk.gif"), "{err}");
    // A time range outside the recording.
    spec.target = VideoTarget::Gif(dir.path().join("late.gif"));
    spec.from_s = 100.0;
    let err = export(&rec, &spec, &mut |_, _| true).unwrap_err();
    assert!(
        err.to_string().contains("late.gif") && err.to_string().contains("outside"),
        "{err}"
    );
    // Too large an image.
    spec.from_s = 0.0;
    spec.size_px = [5000, 100];
    let err = export(&rec, &spec, &mut |_, _| true).unwrap_err();
    assert!(err.to_string().contains("5000 x 100"), "{err}");
    assert!(
        files_in(dir.path()).is_empty(),
        "{:?}",
        files_in(dir.path())
    );
}
