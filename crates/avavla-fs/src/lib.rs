//! avavla-fs: how every crate of avavla writes to disk, so that a crash never leaves a
//! half-written file or folder behind that a later reader would take for a complete one,
//! and the error that names the path an operation failed on.
//!
//! - [`write_file`]: a sibling temporary `<name>.tmp` is written and flushed, then renamed
//!   over the target (datasets' `meta/*.json`, statistics, `latest`).
//! - [`write_dir`]: a hidden sibling `.<name>.partial-<pid>` is filled, then renamed into
//!   place, replacing an older `dir` (model and training checkpoints);
//!   [`is_leftover_dir`] recognises what a killed writer leaves behind.
//!
//! The standard library has the pieces (write, `sync_all`, rename); `tempfile` names its
//! temporaries at random, which would make a killed writer's leftovers unrecognisable, so
//! the naming is ours.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;

/// An operating-system or JSON failure at a path.
#[derive(Debug, thiserror::Error)]
pub enum FsError {
    /// Reading, writing or renaming failed at the operating-system level.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A JSON file that does not parse (or a value that does not serialise).
    #[error("{}: invalid JSON: {source}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

pub type Result<T, E = FsError> = std::result::Result<T, E>;

impl FsError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        FsError::Io {
            path: path.into(),
            source,
        }
    }

    pub fn json(path: impl Into<PathBuf>, source: serde_json::Error) -> Self {
        FsError::Json {
            path: path.into(),
            source,
        }
    }
}

/// The temporary sibling used while `path` is being written (`<name>.tmp`).
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Creates the parent folders of `path`.
pub fn create_parent(path: &Path) -> Result<()> {
    if let Some(parent) = path.parent() {
        if !parent.as_os_str().is_empty() {
            fs::create_dir_all(parent).map_err(|e| FsError::io(parent, e))?;
        }
    }
    Ok(())
}

/// Renames `from` to `to`, naming the target in the error.
pub fn rename(from: &Path, to: &Path) -> Result<()> {
    fs::rename(from, to).map_err(|e| FsError::io(to, e))
}

/// Writes `bytes` to `path` through a temporary sibling, flushed to disk, and a rename.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    create_parent(path)?;
    let tmp = temp_path(path);
    {
        let mut file = File::create(&tmp).map_err(|e| FsError::io(&tmp, e))?;
        file.write_all(bytes).map_err(|e| FsError::io(&tmp, e))?;
        file.sync_all().map_err(|e| FsError::io(&tmp, e))?;
    }
    rename(&tmp, path)
}

/// [`write_file`] of `value` as pretty-printed JSON.
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| FsError::json(path, e))?;
    write_file(path, text.as_bytes())
}

/// Reads and parses the JSON file at `path`.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = fs::read_to_string(path).map_err(|e| FsError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| FsError::json(path, e))
}

/// Writes a folder atomically: `fill` writes into a hidden temporary sibling, which then
/// replaces `dir` (an older `dir` is removed once the new one is in place). When `fill`
/// fails, the temporary is removed and `dir` is untouched.
pub fn write_dir<E: From<FsError>>(
    dir: &Path,
    fill: impl FnOnce(&Path) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(|e| FsError::io(parent, e))?;
    let name = dir
        .file_name()
        .ok_or_else(|| {
            let e = std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a folder name");
            FsError::io(dir, e)
        })?
        .to_string_lossy()
        .to_string();
    let tmp = parent.join(format!(".{name}{PARTIAL}{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(|e| FsError::io(&tmp, e))?;
    }
    fs::create_dir_all(&tmp).map_err(|e| FsError::io(&tmp, e))?;
    if let Err(e) = fill(&tmp) {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if dir.exists() {
        let old = parent.join(format!(".{name}{OLD}{}", std::process::id()));
        fs::rename(dir, &old).map_err(|e| FsError::io(dir, e))?;
        fs::rename(&tmp, dir).map_err(|e| FsError::io(dir, e))?;
        fs::remove_dir_all(&old).map_err(|e| FsError::io(&old, e))?;
    } else {
        fs::rename(&tmp, dir).map_err(|e| FsError::io(dir, e))?;
    }
    Ok(())
}

/// What [`write_dir`] puts between the folder's name and the writer's process id: in the
/// new folder being filled, and in the old one while it is being replaced.
const PARTIAL: &str = ".partial-";
const OLD: &str = ".old-";

/// Whether `name` is a temporary of a [`write_dir`] of a folder whose name starts with
/// `prefix` (what a writer that was killed leaves behind).
pub fn is_leftover_dir(name: &str, prefix: &str) -> bool {
    name.strip_prefix('.').is_some_and(|rest| {
        rest.starts_with(prefix) && (rest.contains(PARTIAL) || rest.contains(OLD))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_dir_replaces_the_folder_only_when_fill_succeeds() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("ckpt");
        write_dir::<FsError>(&dir, |d| write_file(&d.join("a"), b"1")).unwrap();
        assert_eq!(fs::read(dir.join("a")).unwrap(), b"1");
        let failed = write_dir::<FsError>(&dir, |d| {
            write_file(&d.join("a"), b"2")?;
            Err(FsError::io(d, std::io::Error::other("full disk")))
        });
        assert!(failed.is_err());
        assert_eq!(fs::read(dir.join("a")).unwrap(), b"1");
        let names: Vec<String> = fs::read_dir(tmp.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        assert_eq!(names, ["ckpt"], "no temporary is left behind");
        write_dir::<FsError>(&dir, |d| write_file(&d.join("b"), b"3")).unwrap();
        assert!(!dir.join("a").exists() && dir.join("b").exists());
    }

    #[test]
    fn leftovers_are_recognised_by_prefix() {
        assert!(is_leftover_dir(".step-000004.partial-4242", "step-"));
        assert!(is_leftover_dir(".step-000004.old-4242", "step-"));
        assert!(!is_leftover_dir("step-000004", "step-"));
        assert!(!is_leftover_dir(".final.partial-1", "step-"));
    }

    #[test]
    fn json_round_trips_and_names_the_file_when_broken() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("x/y.json");
        write_json(&path, &vec![1, 2]).unwrap();
        assert_eq!(read_json::<Vec<i32>>(&path).unwrap(), [1, 2]);
        assert!(!temp_path(&path).exists());
        fs::write(&path, "{").unwrap();
        let err = read_json::<Vec<i32>>(&path).unwrap_err().to_string();
        assert!(err.contains("y.json: invalid JSON"), "{err}");
    }
}
