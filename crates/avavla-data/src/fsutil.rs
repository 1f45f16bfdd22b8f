//! Small filesystem helpers shared by the writer and the statistics: atomic replacement of
//! a file (write a sibling temporary, flush it to disk, rename over the target), so that a
//! crash never leaves a half-written `meta/info.json` or `dataset_statistics.json` behind
//! that a later reader would take for a complete one.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// The temporary sibling used while `path` is being written (`<name>.tmp`, ignored by git).
pub(crate) fn temp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Creates the parent folders of `path`.
pub(crate) fn create_parent(path: &Path) -> Result<()> {
    if let Some(parent) = path.parent() {
        if !parent.as_os_str().is_empty() {
            fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
        }
    }
    Ok(())
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    create_parent(path)?;
    let tmp = temp_path(path);
    {
        let mut file = File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
        file.write_all(bytes).map_err(|e| DataError::io(&tmp, e))?;
        file.sync_all().map_err(|e| DataError::io(&tmp, e))?;
    }
    rename(&tmp, path)
}

/// Renames `from` to `to`, naming the target in the error.
pub(crate) fn rename(from: &Path, to: &Path) -> Result<()> {
    fs::rename(from, to).map_err(|e| DataError::io(to, e))
}
