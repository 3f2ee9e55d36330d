//! Kill safety: `mocapfix correct --in-place` and `mocapfix batch --in-place` killed with
//! SIGKILL at many moments (while loading, running the stages, storing, renaming) leave every
//! input either as it was, byte for byte, or the complete new result (the bytes of an
//! uninterrupted run), with the backup promised beside a new one; the next run completes and
//! leaves no temporary file behind. Ctrl-C (SIGINT) stops with exit status 130 and a message.
//!
//! With `SOURCE_DATE_EPOCH` set, a correction's stored date is fixed, so the complete new
//! result is known byte for byte. The moments are drawn from a fixed seed over the length of an uninterrupted run measured
//! first, most of them near its end, where the store and the rename are. Nothing here is
//! timed: a kill that lands after the run ended only checks the finished result.

// A test (or benchmark) may panic where library code may not.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn mocapfix() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_mocapfix"));
    // The stored correction's date, fixed: the same input gives the same bytes.
    c.env("SOURCE_DATE_EPOCH", "1766577600");
    c
}

fn demo(path: &Path, seconds: u32, seed: u32) {
    let out = mocapfix()
        .args([
            "demo",
            "--seconds",
            &seconds.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The demo's truth files are not blocks of a study.
    for entry in std::fs::read_dir(path.parent().unwrap()).unwrap() {
        let p = entry.unwrap().path();
        if p.to_string_lossy().contains(".truth.") {
            std::fs::remove_file(p).unwrap();
        }
    }
}

/// The names in `dir` (recursively, relative) that are temporary files of an atomic write.
fn temporaries(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with('.') && name.ends_with(".tmp") {
            out.push(p.clone());
        }
        if p.is_dir() {
            out.extend(temporaries(&p));
        }
    }
    out
}

/// A file's bytes as a short hash (assertions print it, not the bytes).
fn hash(path: &Path) -> String {
    blake3::hash(&std::fs::read(path).unwrap()).to_hex()[..16].to_owned()
}

/// Empties `dir` (the trials reuse one folder: the stored files name their own path, so a
/// result is compared with the reference's only at the same path).
fn clear(dir: &Path) {
    if dir.exists() {
        std::fs::remove_dir_all(dir).unwrap();
    }
    std::fs::create_dir_all(dir).unwrap();
}

/// Runs `cmd` to its end, returning how long it took.
fn run_whole(mut cmd: Command) -> Duration {
    let t0 = Instant::now();
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    t0.elapsed()
}

/// Starts `cmd` and kills it (SIGKILL) after `delay`, counted from the start or, with
/// `storing_in`, from when a temporary file of an atomic write appears in that folder (the store
/// has begun). True if the moment came while it ran (it was running, or the store was seen).
fn kill(mut cmd: Command, storing_in: Option<&Path>, delay: Duration) -> bool {
    let mut child = cmd
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let came = match storing_in {
        None => {
            std::thread::sleep(delay);
            child.try_wait().unwrap().is_none()
        }
        Some(dir) => loop {
            if child.try_wait().unwrap().is_some() {
                break false;
            }
            if !temporaries(dir).is_empty() {
                std::thread::sleep(delay);
                break true;
            }
            std::thread::sleep(Duration::from_micros(300));
        },
    };
    let _ = child.kill();
    child.wait().unwrap();
    came
}

/// The kill moments: `n` over `whole`, a third of them in its last fifth and a third in its
/// last 7 % (where the store and the rename are: a few tens of ms of a second's run).
fn moments(n: usize, whole: Duration, seed: u64) -> Vec<Duration> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let s = whole.as_secs_f64();
    (0..n)
        .map(|i| {
            let (lo, hi) = match i % 3 {
                0 => (0.0, s),
                1 => (0.8 * s, 1.02 * s),
                _ => (0.93 * s, 1.0 * s),
            };
            Duration::from_secs_f64(rng.random_range(lo..hi))
        })
        .collect()
}

#[test]
fn correct_in_place_killed_at_any_moment_leaves_the_old_file_or_the_whole_new_one() {
    let dir = tempfile::tempdir().unwrap();
    let original = dir.path().join("original/block.set");
    std::fs::create_dir_all(original.parent().unwrap()).unwrap();
    demo(&original, 20, 4);
    let old = hash(&original);
    let work = dir.path().join("work");
    let target = work.join("block.set");
    let bak = work.join("block.set.bak");
    let correct = || {
        let mut c = mocapfix();
        c.args(["correct", "--in-place", "--stages", "within"])
            .arg(&target);
        c
    };
    let fresh = || {
        clear(&work);
        std::fs::copy(&original, &target).unwrap();
    };
    // The uninterrupted run: the new bytes, and how long it takes.
    fresh();
    let whole = run_whole(correct());
    let new = hash(&target);
    assert_ne!(new, old);
    // Kills at moments over the run, then while the store writes (a temporary file seen) or
    // just after it, around the rename.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let trials = moments(24, whole, 17)
        .into_iter()
        .map(|d| (false, d))
        .chain((0..12).map(|_| (true, Duration::from_micros(rng.random_range(0..30_000)))));
    let (mut killed, mut storing, mut kept_old, mut got_new) = (0, 0, 0, 0);
    for (i, (while_storing, delay)) in trials.enumerate() {
        fresh();
        let came = kill(correct(), while_storing.then_some(work.as_path()), delay);
        if while_storing {
            storing += usize::from(came);
        } else {
            killed += usize::from(came);
        }
        let at = format!("trial {i} (killed after {delay:?}, storing {while_storing})");
        let now = hash(&target);
        if now == old {
            kept_old += 1;
            // A backup made just before the rename is the old file too.
            if bak.exists() {
                assert_eq!(hash(&bak), old, "{at}: early backup");
            }
        } else {
            assert_eq!(now, new, "{at}: neither old nor new");
            // A new file only ever appears with its backup beside it.
            assert_eq!(hash(&bak), old, "{at}: backup");
            got_new += 1;
        }
        // The next run completes, from the old file, and leaves no temporary behind.
        std::fs::copy(&original, &target).unwrap();
        run_whole(correct());
        assert_eq!(hash(&target), new, "{at}: rerun");
        assert_eq!(temporaries(&work), Vec::<PathBuf>::new(), "{at}");
    }
    eprintln!(
        "correct: {killed} of 24 kills while running, {storing} of 12 while storing; {kept_old} left the old file, {got_new} the new one"
    );
    assert!(
        storing >= 6,
        "the store was seen in only {storing} of 12 runs"
    );
    // Both outcomes occurred (the kills while storing make sure of it).
    assert!(
        kept_old >= 1 && got_new >= 1 && got_new + kept_old == 36,
        "{kept_old} old, {got_new} new"
    );
}

#[test]
fn batch_killed_at_any_moment_leaves_each_block_old_or_whole_and_the_next_run_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let original = dir.path().join("original");
    let blocks = ["sub1/block1.set", "sub1/block2.set", "sub2/block1.set"];
    for (k, b) in blocks.iter().enumerate() {
        let p = original.join(b);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        demo(&p, 8, 10 + k as u32);
    }
    let study = dir.path().join("study");
    let fresh = || {
        clear(&study);
        for b in blocks {
            std::fs::create_dir_all(study.join(b).parent().unwrap()).unwrap();
            std::fs::copy(original.join(b), study.join(b)).unwrap();
        }
    };
    let batch = || {
        let mut c = mocapfix();
        c.args([
            "batch",
            "--in-place",
            "--stages",
            "within,between",
            "--jobs",
            "2",
        ])
        .arg(&study);
        c
    };
    let hashes =
        |root: &Path| -> Vec<String> { blocks.iter().map(|b| hash(&root.join(b))).collect() };
    fresh();
    let whole = run_whole(batch());
    let (old, new) = (hashes(&original), hashes(&study));
    assert!(old.iter().zip(&new).all(|(o, n)| o != n));
    // Kills at moments over the run, then while the store writes (a temporary file seen).
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
    let (mut killed, mut storing, mut partial) = (0, 0, 0);
    let trials = moments(12, whole, 29)
        .into_iter()
        .map(|d| (false, d))
        .chain((0..8).map(|_| (true, Duration::from_micros(rng.random_range(0..20_000)))));
    for (i, (while_storing, delay)) in trials.enumerate() {
        fresh();
        let came = kill(batch(), while_storing.then_some(study.as_path()), delay);
        if while_storing {
            storing += usize::from(came);
        } else {
            killed += usize::from(came);
        }
        let now = hashes(&study);
        partial += usize::from(now != old && now != new);
        for (k, b) in blocks.iter().enumerate() {
            assert!(
                now[k] == old[k] || now[k] == new[k],
                "trial {i} (killed after {delay:?}, storing {while_storing}): {b} neither old nor new"
            );
        }
        // The next run finishes what was left (a block stored before the kill is kept or
        // redone from its raw data: either way its bytes are the new ones) and leaves no
        // temporary behind.
        run_whole(batch());
        assert_eq!(
            hashes(&study),
            new,
            "trial {i} (killed after {delay:?}, storing {while_storing}; after the kill {now:?}, old {old:?}): rerun"
        );
        assert_eq!(temporaries(&study), Vec::<PathBuf>::new(), "trial {i}");
    }
    eprintln!(
        "batch: {killed} of 12 kills while running, {storing} of 8 while storing; {partial} left some blocks new and some old"
    );
    assert!(
        storing >= 4,
        "the store was seen in only {storing} of 8 runs"
    );
}

#[cfg(unix)]
#[test]
fn ctrl_c_stops_a_correction_with_a_message_and_no_file_changed() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("block.set");
    demo(&target, 60, 6);
    let old = hash(&target);
    let child = mocapfix()
        .args(["correct", "--in-place", "--stages", "all"])
        .arg(&target)
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Well inside the stages (the run takes tens of seconds), then SIGINT as a terminal sends.
    std::thread::sleep(Duration::from_secs(3));
    let sent = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("interrupted"), "{stderr}");
    assert_eq!(hash(&target), old);
    assert!(!dir.path().join("block.set.bak").exists());
    assert_eq!(temporaries(dir.path()), Vec::<PathBuf>::new());
}
