//! Atomic file writes: write a temporary file in the target's folder, flush it to disk,
//! keep a backup of the old file if asked, then rename over the target. A crash or an
//! error leaves either the old file or the complete new one, never half of either.
//!
//! Backups never lose the original: `NAME.bak` is the file as it was before the first write
//! over it and is not replaced by later ones (a second `--in-place` correction of a C3D, or a
//! batch rerun of a block a kill left stored but unrecorded, would otherwise put a corrected
//! file there and the recording would be gone). `NAME.prev.bak` is the file as it was before
//! the latest write (when `NAME.bak` was there already), so a file put in NAME's place
//! between two writes is kept too. Both are hard links where the file system allows (no
//! copy). A user who wants the next write's backup to start afresh removes `NAME.bak`.
//!
//! A process killed while writing leaves its temporary file (`.NAME.XXXXXX.tmp`) behind. Each
//! writer holds an exclusive lock on its temporary file (an advisory `flock`, released by the
//! kernel when the process dies), and the next write of the same target removes the
//! temporaries beside it that nobody holds ([`remove_stale`]): those of a dead writer, never
//! those of one still at work.

use super::IoError;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// The backup name of a file: `NAME.EXT.bak` (the oldest; see the module notes).
pub fn backup_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".bak");
    path.with_file_name(name)
}

/// The name of the backup of a file as it was before its latest write: `NAME.EXT.prev.bak`.
pub fn previous_backup_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".prev.bak");
    path.with_file_name(name)
}

/// Keeps `path`'s current contents under `bak` (replacing what is there): a hard link, or a
/// copy where the file system refuses links.
fn keep_as(path: &Path, bak: &Path) -> Result<(), IoError> {
    let _ = fs::remove_file(bak);
    if fs::hard_link(path, bak).is_err() {
        fs::copy(path, bak).map_err(|e| IoError::os(bak, e))?;
    }
    Ok(())
}

/// Writes `path` atomically with the bytes `fill` produces.
pub fn write_atomic<F>(path: &Path, backup: bool, fill: F) -> Result<(), IoError>
where
    F: FnOnce(&mut dyn Write) -> std::io::Result<()>,
{
    let mut file = AtomicFile::create(path)?;
    fill(file.writer()).map_err(|e| IoError::os(path, e))?;
    file.commit(backup)
}

/// A file written in pieces that appears under its name only when complete: the bytes go
/// to a temporary file beside the target, and [`AtomicFile::commit`] renames it over the
/// target. Dropped without a commit (an error, a cancel), the temporary file is removed and
/// the target is untouched.
pub struct AtomicFile {
    path: PathBuf,
    writer: BufWriter<tempfile::NamedTempFile>,
}

impl AtomicFile {
    pub fn create(path: &Path) -> Result<AtomicFile, IoError> {
        remove_stale(path);
        let tmp = tempfile::Builder::new()
            .prefix(&format!(
                ".{}.",
                path.file_name().unwrap_or_default().to_string_lossy()
            ))
            .suffix(".tmp")
            .tempfile_in(parent_dir(path))
            .map_err(|e| IoError::os(path, e))?;
        // Held until the file is closed (or the process dies): tells a later writer this
        // temporary is in use. A file system without locks only loses the cleanup.
        let _ = tmp.as_file().try_lock();
        Ok(AtomicFile {
            path: path.to_owned(),
            writer: BufWriter::with_capacity(1 << 20, tmp),
        })
    }

    pub fn writer(&mut self) -> &mut BufWriter<tempfile::NamedTempFile> {
        &mut self.writer
    }

    /// Flushes the bytes to disk, keeps the old file as `NAME.bak` if `backup`, and renames
    /// the new one over the target.
    pub fn commit(self, backup: bool) -> Result<(), IoError> {
        let path = self.path;
        let os = |e| IoError::os(&path, e);
        let tmp = self.writer.into_inner().map_err(|e| os(e.into_error()))?;
        // A temporary file is created private (0600); give the result the old file's
        // permissions, or the usual ones for a new file.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = fs::metadata(&path)
                .map(|m| m.permissions().mode())
                .unwrap_or(0o644);
            tmp.as_file()
                .set_permissions(fs::Permissions::from_mode(mode))
                .map_err(os)?;
        }
        tmp.as_file().sync_all().map_err(os)?;
        if backup && path.exists() {
            // The oldest backup stays; the file as it is now becomes the previous one.
            let bak = backup_path(&path);
            if bak.exists() {
                keep_as(&path, &previous_backup_path(&path))?;
            } else {
                keep_as(&path, &bak)?;
            }
        }
        tmp.persist(&path)
            .map_err(|e| IoError::os(&path, e.error))?;
        Ok(())
    }
}

/// A folder of files that appears under its name only when complete (see [`AtomicFile`]):
/// written as a temporary folder beside the target, renamed on commit; removed if dropped
/// before.
pub struct AtomicDir {
    path: PathBuf,
    tmp: tempfile::TempDir,
    /// The lock file inside the temporary folder, held while it is written.
    lock: Option<fs::File>,
}

/// The lock file of a temporary folder (removed before the folder takes its name).
const DIR_LOCK: &str = ".mocapfix-writing.lock";

impl AtomicDir {
    pub fn create(path: &Path) -> Result<AtomicDir, IoError> {
        remove_stale(path);
        let tmp = tempfile::Builder::new()
            .prefix(&format!(
                ".{}.",
                path.file_name().unwrap_or_default().to_string_lossy()
            ))
            .suffix(".tmp")
            .tempdir_in(parent_dir(path))
            .map_err(|e| IoError::os(path, e))?;
        let lock = fs::File::create(tmp.path().join(DIR_LOCK)).map_err(|e| IoError::os(path, e))?;
        let _ = lock.try_lock();
        Ok(AtomicDir {
            path: path.to_owned(),
            tmp,
            lock: Some(lock),
        })
    }

    /// The temporary folder to write into.
    pub fn dir(&self) -> &Path {
        self.tmp.path()
    }

    /// Renames the folder to its name. An existing folder of that name is moved to
    /// `NAME.bak` if `backup` (an older backup removed), else removed; an existing empty
    /// folder is replaced either way.
    pub fn commit(mut self, backup: bool) -> Result<(), IoError> {
        drop(self.lock.take());
        fs::remove_file(self.tmp.path().join(DIR_LOCK)).map_err(|e| IoError::os(&self.path, e))?;
        let path = self.path;
        if path.exists() {
            let empty = fs::read_dir(&path)
                .map(|mut d| d.next().is_none())
                .unwrap_or(false);
            if backup && !empty {
                let bak = backup_path(&path);
                if bak.is_dir() {
                    fs::remove_dir_all(&bak).map_err(|e| IoError::os(&bak, e))?;
                }
                fs::rename(&path, &bak).map_err(|e| IoError::os(&bak, e))?;
            } else if path.is_dir() {
                fs::remove_dir_all(&path).map_err(|e| IoError::os(&path, e))?;
            } else {
                fs::remove_file(&path).map_err(|e| IoError::os(&path, e))?;
            }
        }
        let tmp = self.tmp.keep();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = fs::set_permissions(&tmp, fs::Permissions::from_mode(0o755));
        }
        fs::rename(&tmp, &path).map_err(|e| {
            let _ = fs::remove_dir_all(&tmp);
            IoError::os(&path, e)
        })
    }
}

/// Removes the temporary files and folders a killed writer of `path` left beside it
/// (`.NAME.*.tmp` that no live process holds locked); returns how many. Best effort: what
/// cannot be listed, opened or removed stays.
pub fn remove_stale(path: &Path) -> usize {
    let Some(name) = path.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return 0;
    };
    let prefix = format!(".{name}.");
    let Ok(entries) = fs::read_dir(parent_dir(path)) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let file_name = entry.file_name().to_string_lossy().into_owned();
        let Some(middle) = file_name
            .strip_prefix(&prefix)
            .and_then(|r| r.strip_suffix(".tmp"))
        else {
            continue;
        };
        // tempfile's random part: letters and digits, no dots (NAME.bak's own temporaries,
        // `.NAME.bak.XXXXXX.tmp`, belong to another target).
        if middle.is_empty() || !middle.chars().all(|c| c.is_ascii_alphanumeric()) {
            continue;
        }
        let stale = entry.path();
        let is_dir = entry.file_type().is_ok_and(|t| t.is_dir());
        let lock_path = if is_dir {
            stale.join(DIR_LOCK)
        } else {
            stale.clone()
        };
        // Nobody holds it: its writer is gone. (A folder without its lock file was being
        // created, or written by a version without locks: left alone.)
        let free = fs::File::open(&lock_path).is_ok_and(|f| f.try_lock().is_ok());
        if !free {
            continue;
        }
        let gone = if is_dir {
            fs::remove_dir_all(&stale)
        } else {
            fs::remove_file(&stale)
        };
        removed += usize::from(gone.is_ok());
    }
    removed
}

fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_owned(),
        _ => PathBuf::from("."),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_and_keeps_backup() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.csv");
        write_atomic(&p, true, |w| w.write_all(b"one")).unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"one");
        assert!(!backup_path(&p).exists());
        write_atomic(&p, true, |w| w.write_all(b"two")).unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two");
        assert_eq!(fs::read(backup_path(&p)).unwrap(), b"one");
        assert!(!previous_backup_path(&p).exists());
        write_atomic(&p, false, |w| w.write_all(b"three")).unwrap();
        assert_eq!(fs::read(backup_path(&p)).unwrap(), b"one");
        // The oldest backup is never replaced; the file before the latest write is kept too.
        write_atomic(&p, true, |w| w.write_all(b"four")).unwrap();
        assert_eq!(fs::read(backup_path(&p)).unwrap(), b"one");
        assert_eq!(fs::read(previous_backup_path(&p)).unwrap(), b"three");
        fs::write(&p, b"a new recording put in its place").unwrap();
        write_atomic(&p, true, |w| w.write_all(b"five")).unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"five");
        assert_eq!(fs::read(backup_path(&p)).unwrap(), b"one");
        assert_eq!(
            fs::read(previous_backup_path(&p)).unwrap(),
            b"a new recording put in its place"
        );
        // Backups are links to the old contents, not the files written after them.
        assert_eq!(fs::read(backup_path(&p)).unwrap(), b"one");
    }

    #[test]
    fn failure_leaves_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.csv");
        fs::write(&p, b"old").unwrap();
        let r = write_atomic(&p, true, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("disk on fire"))
        });
        assert!(r.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"old");
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn a_dead_writers_temporaries_are_removed_by_the_next_write_and_a_live_ones_are_not() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.set");
        fs::write(&p, b"old").unwrap();
        let names = || {
            let mut v: Vec<String> = fs::read_dir(dir.path())
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            v.sort();
            v
        };
        // Left by a killed writer: nobody holds them.
        fs::write(dir.path().join(".a.set.Xy12Ab.tmp"), b"half").unwrap();
        fs::create_dir(dir.path().join(".a.set.Qr34St.tmp")).unwrap();
        fs::write(dir.path().join(".a.set.Qr34St.tmp").join(DIR_LOCK), b"").unwrap();
        // One a writer still holds, and files that are not this target's temporaries.
        let live = dir.path().join(".a.set.Lv56Ng.tmp");
        fs::write(&live, b"busy").unwrap();
        let holder = fs::File::open(&live).unwrap();
        holder.try_lock().unwrap();
        for other in [".a.set.bak.Zz99Zz.tmp", ".a.set.notes", ".b.set.Xy12Ab.tmp"] {
            fs::write(dir.path().join(other), b"keep").unwrap();
        }
        write_atomic(&p, true, |w| w.write_all(b"new")).unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"new");
        assert_eq!(
            names(),
            [
                ".a.set.Lv56Ng.tmp",
                ".a.set.bak.Zz99Zz.tmp",
                ".a.set.notes",
                ".b.set.Xy12Ab.tmp",
                "a.set",
                "a.set.bak"
            ]
        );
        // Its writer gone, the next write removes it too.
        drop(holder);
        assert_eq!(remove_stale(&p), 1);
        assert!(!live.exists());
    }

    #[test]
    fn a_folder_being_written_is_locked_until_it_takes_its_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("frames");
        let d = AtomicDir::create(&p).unwrap();
        fs::write(d.dir().join("0001.png"), b"png").unwrap();
        // Held by this writer: another write of the target leaves it.
        assert_eq!(remove_stale(&p), 0);
        assert!(d.dir().is_dir());
        d.commit(false).unwrap();
        let inside: Vec<_> = fs::read_dir(&p)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(inside, ["0001.png"]);
    }
}
