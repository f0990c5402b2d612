//! JSON files read and written the way every lumos artifact is: gzip-compressed when the
//! name ends in `.gz` (and decompressed by content, so a renamed file still loads), written
//! through a fsynced temporary sibling and a rename so a reader never sees half a file.
//! [`crate::map_file`] (undo maps) and the runtime's action-plan files use it; each wraps
//! [`JsonFileError`] in its own error, which names the kind of file.

use std::fs::{self, OpenOptions};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Serialize;
use serde_json::Value;

/// Errors of [`read`] and [`write_atomic`]; the message starts with the path.
#[derive(Debug, thiserror::Error)]
pub enum JsonFileError {
    /// The file could not be read.
    #[error("{}: cannot read: {source}", .path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
    /// The file (or its temporary sibling) could not be written or renamed.
    #[error("{}: cannot write: {source}", .path.display())]
    Write {
        /// The destination file.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
    /// The file starts as gzip but does not decompress (truncated or corrupt).
    #[error("{}: gzip data does not decompress: {source}", .path.display())]
    Gzip {
        /// The file.
        path: PathBuf,
        /// The decoder's error.
        source: io::Error,
    },
    /// The file is not JSON (syntax error, truncation).
    #[error("{}: invalid JSON: {source}", .path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's error, with line and column.
        source: serde_json::Error,
    },
}

/// A file that starts with these bytes is gzip, whatever its name.
const GZIP_MAGIC: [u8; 2] = [0x1f, 0x8b];

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// The file's JSON value, decompressed first when the file is gzip.
pub fn read(path: &Path) -> Result<Value, JsonFileError> {
    let mut bytes = fs::read(path).map_err(|source| JsonFileError::Read { path: path.to_path_buf(), source })?;
    if bytes.starts_with(&GZIP_MAGIC) {
        let mut json = Vec::new();
        flate2::read::MultiGzDecoder::new(bytes.as_slice())
            .read_to_end(&mut json)
            .map_err(|source| JsonFileError::Gzip { path: path.to_path_buf(), source })?;
        bytes = json;
    }
    serde_json::from_slice(&bytes).map_err(|source| JsonFileError::Parse { path: path.to_path_buf(), source })
}

/// Writes `value` as pretty JSON (plus a newline; gzip-compressed when `path` ends in
/// `.gz`) to `path` through a fsynced temporary sibling and a rename. A missing parent
/// directory is created.
pub fn write_atomic(path: &Path, value: &impl Serialize) -> Result<(), JsonFileError> {
    let write_err = |source| JsonFileError::Write { path: path.to_path_buf(), source };
    let mut json = serde_json::to_vec_pretty(value).map_err(|e| write_err(io::Error::other(e)))?;
    json.push(b'\n');
    if path.extension().is_some_and(|e| e == "gz") {
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        gz.write_all(&json).map_err(write_err)?;
        json = gz.finish().map_err(write_err)?;
    }
    write_bytes_atomic(path, &json).map_err(write_err)
}

/// Writes `bytes` to `path` through a fsynced temporary sibling and a rename, so a reader
/// sees the old file or the new one, never a part; a missing parent directory is created.
/// Shared by every artifact the runtime writes (maps, action plans, both checkpoints).
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let file_name = path.file_name().ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "path has no file name"))?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    // A user naming a new directory for their files expects it to be created.
    fs::create_dir_all(dir)?;
    // Same directory, so the rename cannot cross filesystems; pid and counter keep
    // concurrent writers from sharing a temporary file.
    let tmp = dir.join(format!(
        ".{}.tmp-{}-{}",
        file_name.to_string_lossy(),
        std::process::id(),
        TEMP_COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let result = (|| {
        let mut f = OpenOptions::new().write(true).create_new(true).open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        fs::rename(&tmp, path)
    })();
    if let Err(source) = result {
        let _ = fs::remove_file(&tmp);
        return Err(source);
    }
    // Makes the rename itself durable; some filesystems refuse to sync a directory,
    // and the file is already in place, so a failure here is not worth reporting.
    if let Ok(d) = fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}
