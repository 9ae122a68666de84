//! Reading files a user or another process names: bounded, regular files only.
//!
//! A configuration, recording or model path may point at a FIFO (an `open` that blocks until a
//! writer appears), a device such as /dev/zero (a read that never ends) or a file far larger
//! than anything valid. [`open_regular`] opens without blocking and checks what it opened;
//! [`read_bounded`] then refuses more than a limit before reading it. [`file_in_dir`] keeps a
//! name a recording's meta file gives inside that recording's directory.

use std::fs::File;
use std::io::Read;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Component, Path, PathBuf};

/// Why a file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// No such file.
    #[error("{0}: no such file")]
    Missing(String),
    /// A FIFO, socket, device or directory.
    #[error("{0}: not a regular file (a FIFO, device, socket or directory)")]
    NotRegular(String),
    /// Larger than the limit.
    #[error("{path}: {bytes} bytes, more than the {limit} bytes allowed")]
    TooLarge {
        /// The file.
        path: String,
        /// Its size.
        bytes: u64,
        /// The limit.
        limit: u64,
    },
    /// A name that leaves its directory (`..`, an absolute path, a symlink out).
    #[error("{name:?} in {dir}: the file must lie inside that directory")]
    OutsideDir {
        /// The name as given.
        name: String,
        /// The directory.
        dir: String,
    },
    /// Another I/O error.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
}

fn io(path: &Path, source: std::io::Error) -> FileError {
    if source.kind() == std::io::ErrorKind::NotFound {
        FileError::Missing(path.display().to_string())
    } else {
        FileError::Io {
            path: path.display().to_string(),
            source,
        }
    }
}

/// Open `path` for reading: it must be a regular file of at most `limit` bytes. Opening never
/// blocks (O_NONBLOCK, which reads of a regular file ignore).
pub fn open_regular(path: &Path, limit: u64) -> Result<File, FileError> {
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(|e| io(path, e))?;
    let meta = f.metadata().map_err(|e| io(path, e))?;
    if !meta.is_file() {
        return Err(FileError::NotRegular(path.display().to_string()));
    }
    if meta.len() > limit {
        return Err(FileError::TooLarge {
            path: path.display().to_string(),
            bytes: meta.len(),
            limit,
        });
    }
    Ok(f)
}

/// The whole of a regular file of at most `limit` bytes (a file growing while it is read is
/// cut at the limit and refused).
pub fn read_bounded(path: &Path, limit: u64) -> Result<Vec<u8>, FileError> {
    let f = open_regular(path, limit)?;
    let mut buf = Vec::new();
    f.take(limit + 1)
        .read_to_end(&mut buf)
        .map_err(|e| io(path, e))?;
    if buf.len() as u64 > limit {
        return Err(FileError::TooLarge {
            path: path.display().to_string(),
            bytes: buf.len() as u64,
            limit,
        });
    }
    Ok(buf)
}

/// [`read_bounded`] as UTF-8 text.
pub fn read_text_bounded(path: &Path, limit: u64) -> Result<String, FileError> {
    let bytes = read_bounded(path, limit)?;
    String::from_utf8(bytes).map_err(|e| FileError::Io {
        path: path.display().to_string(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
    })
}

/// The file `name` (as a recording's meta file gives it) inside `dir`: a relative path of
/// plain components whose real location, symlinks resolved, lies inside `dir`.
pub fn file_in_dir(dir: &Path, name: &str) -> Result<PathBuf, FileError> {
    let outside = || FileError::OutsideDir {
        name: name.to_string(),
        dir: dir.display().to_string(),
    };
    let rel = Path::new(name);
    if name.is_empty() || !rel.components().all(|c| matches!(c, Component::Normal(_))) {
        return Err(outside());
    }
    let joined = dir.join(rel);
    let real = joined.canonicalize().map_err(|e| io(&joined, e))?;
    let real_dir = dir.canonicalize().map_err(|e| io(dir, e))?;
    if !real.starts_with(&real_dir) {
        return Err(outside());
    }
    Ok(joined)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("dynamo-files-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn fifo_device_and_oversize_are_refused_without_blocking() {
        let d = tmp("kinds");
        let fifo = d.join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        assert!(matches!(
            read_bounded(&fifo, 100),
            Err(FileError::NotRegular(_))
        ));
        assert!(matches!(
            read_bounded(Path::new("/dev/zero"), 100),
            Err(FileError::NotRegular(_))
        ));
        std::fs::write(d.join("big"), [0u8; 200]).unwrap();
        assert!(matches!(
            read_bounded(&d.join("big"), 100),
            Err(FileError::TooLarge { .. })
        ));
        assert_eq!(read_bounded(&d.join("big"), 200).unwrap().len(), 200);
        assert!(matches!(
            read_bounded(&d.join("nope"), 100),
            Err(FileError::Missing(_))
        ));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn names_stay_inside_their_directory() {
        let d = tmp("confine");
        let rec = d.join("rec");
        std::fs::create_dir_all(&rec).unwrap();
        std::fs::write(rec.join("ok.png"), b"x").unwrap();
        std::fs::write(d.join("secret"), b"x").unwrap();
        std::os::unix::fs::symlink(d.join("secret"), rec.join("link.png")).unwrap();
        assert!(file_in_dir(&rec, "ok.png").is_ok());
        for bad in ["../secret", "/etc/passwd", "link.png", "", "./../secret"] {
            assert!(
                matches!(file_in_dir(&rec, bad), Err(FileError::OutsideDir { .. })),
                "{bad}"
            );
        }
        assert!(matches!(
            file_in_dir(&rec, "missing.png"),
            Err(FileError::Missing(_))
        ));
        std::fs::remove_dir_all(&d).unwrap();
    }
}
