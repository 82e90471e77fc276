//! Names that come from data or from users (label categories, query phrases, image names)
//! become file names only here (issue 11).
//!
//! [`file_name_for`] is a stable, injective escape: ASCII letters and digits, Unicode
//! letters and digits, and ` -_.,+()'&` stay as they are (so `coffee mug` is still
//! `coffee mug`, the name LangSplat's scripts write); every other character — `/`, `\`,
//! `%`, control characters, `:` … — becomes `%XX` per UTF-8 byte, and a leading `.`
//! becomes `%2E` (so `.`, `..` and hidden files cannot be produced). Because `%` itself is
//! escaped, two different names never give the same file name. [`path_inside`] joins an
//! escaped name under a folder and checks that the result stays inside it.

use std::path::{Component, Path, PathBuf};

use crate::{Error, Result};

/// Longest escaped name, bytes (file systems allow 255; room is left for an extension).
pub const MAX_NAME_BYTES: usize = 240;

fn keep(c: char) -> bool {
    if c.is_ascii() {
        c.is_ascii_alphanumeric() || " -_.,+()'&".contains(c)
    } else {
        c.is_alphanumeric()
    }
}

/// The file name (without extension) that stands for `name`; see the module notes.
/// Empty names and names whose escape is longer than [`MAX_NAME_BYTES`] are errors.
pub fn file_name_for(name: &str) -> Result<String> {
    if name.is_empty() {
        return Err(Error::invalid("an empty name cannot become a file name"));
    }
    let mut out = String::with_capacity(name.len());
    for (k, c) in name.chars().enumerate() {
        if keep(c) && !(k == 0 && c == '.') {
            out.push(c);
        } else {
            let mut buf = [0u8; 4];
            for b in c.encode_utf8(&mut buf).bytes() {
                out.push_str(&format!("%{b:02X}"));
            }
        }
    }
    if out.len() > MAX_NAME_BYTES {
        let short: String = name.chars().take(40).collect();
        return Err(Error::invalid(format!(
            "name {short:?}… is too long for a file name ({} bytes escaped, at most {MAX_NAME_BYTES})",
            out.len()
        )));
    }
    Ok(out)
}

/// Reverses [`file_name_for`] (for listing outputs); `None` if `file` is not an escape.
pub fn name_from_file(file: &str) -> Option<String> {
    let b = file.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' {
            let h = std::str::from_utf8(b.get(i + 1..i + 3)?).ok()?;
            out.push(u8::from_str_radix(h, 16).ok()?);
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// `dir/<file_name_for(name)><ext>` (`ext` like `".npy"` or `""`), checked to stay inside
/// `dir`. Every output path built from a name goes through here.
pub fn path_inside(dir: &Path, name: &str, ext: &str) -> Result<PathBuf> {
    let file = format!("{}{ext}", file_name_for(name)?);
    let p = dir.join(&file);
    check_inside(dir, &p)?;
    Ok(p)
}

/// Checks lexically that `path` is `dir` followed only by plain components (no `..`, no
/// root, no prefix) — the last line of defence for every output path.
pub fn check_inside(dir: &Path, path: &Path) -> Result<()> {
    let rest = path.strip_prefix(dir).map_err(|_| {
        Error::invalid(format!(
            "{} would be written outside {}",
            path.display(),
            dir.display()
        ))
    })?;
    if rest.as_os_str().is_empty() || !rest.components().all(|c| matches!(c, Component::Normal(_)))
    {
        return Err(Error::invalid(format!(
            "{} would be written outside {}",
            path.display(),
            dir.display()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_names_stay_and_tricks_escape() {
        assert_eq!(file_name_for("coffee mug").unwrap(), "coffee mug");
        assert_eq!(file_name_for("sake cup").unwrap(), "sake cup");
        assert_eq!(file_name_for("Café").unwrap(), "Café");
        assert_eq!(file_name_for("../../leak").unwrap(), "%2E.%2F..%2Fleak");
        assert_eq!(file_name_for("..").unwrap(), "%2E.");
        assert_eq!(file_name_for("a/b").unwrap(), "a%2Fb");
        assert_eq!(file_name_for("a\nb").unwrap(), "a%0Ab");
        assert_eq!(file_name_for("100%").unwrap(), "100%25");
        assert!(file_name_for("").is_err());
        assert!(file_name_for(&"x".repeat(300)).is_err());
    }

    #[test]
    fn escape_is_injective_and_reversible() {
        let names = [
            "a/b", "a%2Fb", "a%b", "a%25b", ".x", "%2Ex", "x", "a\\b", "a b", "a\u{0}b",
        ];
        let mut seen = std::collections::HashSet::new();
        for n in names {
            let f = file_name_for(n).unwrap();
            assert!(seen.insert(f.clone()), "{n:?} collides as {f:?}");
            assert_eq!(name_from_file(&f).as_deref(), Some(n));
            assert!(!f.contains('/') && !f.contains('\\') && f != "." && f != "..");
        }
    }

    #[test]
    fn paths_stay_inside() {
        let d = Path::new("/tmp/out");
        assert_eq!(
            path_inside(d, "../../etc/passwd", ".npy").unwrap(),
            Path::new("/tmp/out/%2E.%2F..%2Fetc%2Fpasswd.npy")
        );
        assert!(check_inside(d, Path::new("/tmp/out/../x")).is_err());
        assert!(check_inside(d, Path::new("/tmp/other")).is_err());
        assert!(check_inside(d, Path::new("/tmp/out")).is_err());
        assert!(check_inside(d, Path::new("/tmp/out/a/b.npy")).is_ok());
    }
}
