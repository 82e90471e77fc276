//! The one place where input files are opened (issue 11's rules):
//!
//! - an input is a **regular file**: a FIFO, a device (`/dev/zero`), a socket or a directory
//!   is a one-line error *before* any read, so nothing blocks and nothing streams forever;
//! - every read is **capped** by its format's bound ([`Cap`]) before anything is allocated,
//!   and the read itself stops at the cap even if the file grows meanwhile;
//! - sizes that come *from* a file are checked with [`checked_size`] (checked arithmetic
//!   and a cap) before they size an allocation; image sizes are bounded by
//!   [`MAX_IMAGE_DIM`] everywhere.

use std::io::Read;
use std::path::Path;

use crate::{Error, Result};

/// The largest image or camera side accepted anywhere (the renderer's bound).
pub const MAX_IMAGE_DIM: u32 = 16384;

/// Per-format read caps, bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cap {
    /// JSON written by people or small tools (labels, transforms, configs, tables): 256 MiB.
    Json,
    /// Encoded images (PNG/JPEG): 1 GiB.
    Image,
    /// Bulk arrays and models (npy, npz, PLY, safetensors, COLMAP binaries, model files): 32 GiB.
    Bulk,
}

impl Cap {
    /// The cap in bytes.
    pub fn bytes(self) -> u64 {
        match self {
            Cap::Json => 256 << 20,
            Cap::Image => 1 << 30,
            Cap::Bulk => 32 << 30,
        }
    }
}

/// What kind of non-regular thing `meta` is, for the error line.
fn kind_name(meta: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = meta.file_type();
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() || t.is_block_device() {
        "a device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// Checks that `path` is a regular file (symbolic links followed) without opening it and
/// returns its size. A FIFO, device, socket or directory is an error before any read.
pub fn check_regular(path: &Path) -> Result<u64> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::format(
            path,
            format!("{}, not a regular file", kind_name(&meta)),
        ));
    }
    Ok(meta.len())
}

/// Whether an optional input is there: `false` when nothing is at `path`, `true` for a
/// regular file, and an error for anything else (a FIFO, a device, a directory, a
/// dangling link) — so such a thing is never mistaken for "absent" and silently skipped.
pub fn present(path: &Path) -> Result<bool> {
    match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(Error::io(path, e)),
        Ok(_) => check_regular(path).map(|_| true),
    }
}

/// Opens a regular file for reading (see [`check_regular`]); the open never blocks on a
/// FIFO because a FIFO is refused before `open`, and the opened handle is checked again.
pub fn open_regular(path: &Path) -> Result<(std::fs::File, u64)> {
    check_regular(path)?;
    use std::os::unix::fs::OpenOptionsExt;
    // O_NONBLOCK: if the path was swapped for a FIFO between the check and the open, the
    // open still returns at once (and the re-check below refuses it).
    const O_NONBLOCK: i32 = 0o4000;
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(O_NONBLOCK)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    let meta = f.metadata().map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::format(
            path,
            format!("{}, not a regular file", kind_name(&meta)),
        ));
    }
    Ok((f, meta.len()))
}

/// Reads a whole regular file of at most `cap` bytes.
pub fn read_capped(path: impl AsRef<Path>, cap: Cap) -> Result<Vec<u8>> {
    let path = path.as_ref();
    let (f, len) = open_regular(path)?;
    let limit = cap.bytes();
    if len > limit {
        return Err(Error::format(
            path,
            format!("{len} bytes is more than this format's limit of {limit}"),
        ));
    }
    let mut out = Vec::new();
    out.try_reserve_exact(len as usize)
        .map_err(|_| Error::format(path, format!("cannot allocate {len} bytes to read it")))?;
    f.take(limit + 1)
        .read_to_end(&mut out)
        .map_err(|e| Error::io(path, e))?;
    if out.len() as u64 > limit {
        return Err(Error::format(path, "file grew past its limit while read"));
    }
    Ok(out)
}

/// Reads a whole regular UTF-8 text file of at most `cap` bytes.
pub fn read_text_capped(path: impl AsRef<Path>, cap: Cap) -> Result<String> {
    let path = path.as_ref();
    let b = read_capped(path, cap)?;
    String::from_utf8(b).map_err(|_| Error::format(path, "not UTF-8 text"))
}

/// `a · b · …` as a byte or element count from sizes read in a file: checked arithmetic,
/// and at most `cap`; `what` names the quantity in the error.
pub fn checked_size(factors: &[u64], cap: u64, what: &str) -> std::result::Result<usize, String> {
    let mut n: u64 = 1;
    for &f in factors {
        n = n
            .checked_mul(f)
            .ok_or_else(|| format!("{what} overflows ({factors:?})"))?;
    }
    if n > cap {
        return Err(format!("{what} {n} is more than the limit {cap}"));
    }
    usize::try_from(n).map_err(|_| format!("{what} {n} does not fit in memory"))
}

/// Checks an image or camera size read from a file: both sides in `1..=MAX_IMAGE_DIM`.
pub fn check_image_size(w: u64, h: u64) -> std::result::Result<(), String> {
    let m = MAX_IMAGE_DIM as u64;
    if w == 0 || h == 0 || w > m || h > m {
        return Err(format!("image size {w}×{h} is outside 1..={m} per side"));
    }
    Ok(())
}
