//! Atomic file writes: write a temporary file in the target's folder, flush it to disk,
//! keep a backup of the old file if asked, then rename over the target. A crash or an
//! error leaves either the old file or the complete new one, never half of either.

use super::IoError;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// The backup name of a file: `NAME.EXT.bak`.
pub fn backup_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".bak");
    path.with_file_name(name)
}

/// Writes `path` atomically with the bytes `fill` produces.
pub fn write_atomic<F>(path: &Path, backup: bool, fill: F) -> Result<(), IoError>
where
    F: FnOnce(&mut dyn Write) -> std::io::Result<()>,
{
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_owned(),
        _ => PathBuf::from("."),
    };
    let os = |e| IoError::os(path, e);
    let tmp = tempfile::Builder::new()
        .prefix(&format!(
            ".{}.",
            path.file_name().unwrap_or_default().to_string_lossy()
        ))
        .suffix(".tmp")
        .tempfile_in(&dir)
        .map_err(os)?;
    {
        let mut w = BufWriter::with_capacity(1 << 20, tmp.as_file());
        fill(&mut w).map_err(os)?;
        w.flush().map_err(os)?;
    }
    // A temporary file is created private (0600); give the result the old file's
    // permissions, or the usual ones for a new file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = fs::metadata(path)
            .map(|m| m.permissions().mode())
            .unwrap_or(0o644);
        tmp.as_file()
            .set_permissions(fs::Permissions::from_mode(mode))
            .map_err(os)?;
    }
    tmp.as_file().sync_all().map_err(os)?;
    if backup && path.exists() {
        let bak = backup_path(path);
        let _ = fs::remove_file(&bak);
        // A hard link keeps the old contents under the backup name at no cost; where the
        // file system refuses links, copy.
        if fs::hard_link(path, &bak).is_err() {
            fs::copy(path, &bak).map_err(|e| IoError::os(&bak, e))?;
        }
    }
    tmp.persist(path).map_err(|e| IoError::os(path, e.error))?;
    Ok(())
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
        write_atomic(&p, false, |w| w.write_all(b"three")).unwrap();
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
}
