//! The one error type of the host: every failure a user can cause becomes one line.

use std::path::{Path, PathBuf};

/// Result with the host error.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A failure the CLI reports as a single line on stderr with exit code 2.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file involved.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A file was read but its contents are wrong (corrupt, wrong shape, NaN...).
    #[error("{path}: {msg}")]
    Format {
        /// The file involved.
        path: PathBuf,
        /// What is wrong with it.
        msg: String,
    },
    /// Arguments or inputs that do not fit together.
    #[error("{0}")]
    Invalid(String),
    /// No usable Vulkan loader, driver or device.
    #[error("no Vulkan device: {0}")]
    NoVulkan(String),
    /// A Vulkan call failed after the device was set up.
    #[error("Vulkan error: {0}")]
    Gpu(String),
}

impl Error {
    /// An IO error on `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
    /// A content error in `path`.
    pub fn format(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            msg: msg.into(),
        }
    }
    /// An invalid argument or combination of inputs.
    pub fn invalid(msg: impl Into<String>) -> Self {
        Error::Invalid(msg.into())
    }
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, then a rename, so a
/// crash or a full disk never leaves a half-written file in place of an earlier result.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let path = path.as_ref();
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // Only a regular file (or a link, which the rename replaces) is ever replaced: a
    // device, FIFO, socket or folder at `path` is refused, so `--out /dev/full` is an
    // error rather than the device node swapped for a file (issue 11's campaign).
    if let Ok(meta) = std::fs::symlink_metadata(path) {
        let t = meta.file_type();
        if !(t.is_file() || t.is_symlink()) {
            return Err(Error::invalid(format!(
                "{}: exists and is not a regular file; not replaced",
                path.display()
            )));
        }
    }
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}
