//! The documented caps on every size read from a file or an argument (contracts 0 and 2),
//! and the one way input files are read: regular files only (never a FIFO, a socket or a
//! device such as `/dev/zero`, which would block or read forever), at most a cap of bytes.
//!
//! Every count a file declares goes through `checked_mul` and one of these caps before
//! anything is allocated for it, so an absurd size is a typed error, never an abort, an
//! out-of-memory kill or a hang.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Largest tensor file (`patch --hidden`, `run --noise`, observation files): 1 GiB.
pub const MAX_TENSOR_FILE_BYTES: u64 = 1 << 30;
/// The largest REB file (contract 1): the paper's REB is 69 MB in f32; K = 15 experts of
/// d = 4096 and d_e = 4096 in f32 are 3 GB.
pub const MAX_REB_BYTES: u64 = 4 << 30;
/// Most elements of one tensor read from a file, and most in one dimension: 2^28.
pub const MAX_TENSOR_ELEMENTS: usize = 1 << 28;
/// Largest `policy.json`: 16 MiB.
pub const MAX_MANIFEST_BYTES: u64 = 16 << 20;
/// Largest ONNX model file: 2 GiB, protobuf's own limit (larger exports keep their
/// weights in external data files, which are checked against their real size instead).
pub const MAX_ONNX_BYTES: u64 = 2 << 30;
/// Largest `tokenizer.json`: 256 MiB.
pub const MAX_TOKENIZER_BYTES: u64 = 256 << 20;
/// Largest PNG file (`run --image`): 256 MiB.
pub const MAX_PNG_BYTES: u64 = 256 << 20;
/// Most pixels (width x height) of a camera frame or model image: 2^26 (8192 x 8192),
/// checked from the PNG header before anything is decompressed.
pub const MAX_IMAGE_PIXELS: usize = 1 << 26;
/// Most denoising steps per chunk (`num_steps`; pi0.5: 10).
pub const MAX_NUM_STEPS: usize = 1000;
/// Longest action horizon (`horizon`; pi0.5: 50).
pub const MAX_HORIZON: usize = 10_000;
/// Widest action, hidden or state vector, and most tokens (`action_dim`, `hidden_dim`,
/// `state.dim`, `state.pad_to`, `state.bins`, `tokenizer.max_length`; pi0.5: 32, 1024,
/// 32, 256, 200).
pub const MAX_DIM: usize = 65_536;
/// Most values in one chunk buffer (`horizon * hidden_dim`, `horizon * action_dim`):
/// 2^24 (64 MiB of f32).
pub const MAX_CHUNK_VALUES: usize = 1 << 24;
/// Most elements of all observation tensors together (and of each): 2^26.
pub const MAX_OBSERVATION_ELEMENTS: usize = 1 << 26;
/// Most elements a graph's `ConstantOfShape` or `Range` of constant inputs may create:
/// 2^30 (the engines fold them while loading, so a bigger one would be allocated then).
pub const MAX_CONSTANT_ELEMENTS: u64 = 1 << 30;
/// Most dimensions of an observation tensor.
pub const MAX_RANK: usize = 8;

/// Why an input file or a declared size was refused. Carried inside the
/// [`std::io::Error`] of the reader's own `Io` variant (downcast with
/// [`LimitError::of`]), or named in its `invalid` message.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum LimitError {
    /// The path is a FIFO, socket, device or directory, which could block or never end.
    #[error("{path}: not a regular file ({kind}): refused")]
    NotRegularFile {
        /// The file.
        path: PathBuf,
        /// What it is instead.
        kind: &'static str,
    },
    /// The file is larger than its documented cap.
    #[error("{path}: {len} bytes, larger than the cap of {cap} bytes")]
    FileTooLarge {
        /// The file.
        path: PathBuf,
        /// Its size (or at least this many bytes were read).
        len: u64,
        /// The cap.
        cap: u64,
    },
}

impl LimitError {
    /// The limit error inside an I/O error, if that is why it failed.
    pub fn of(e: &std::io::Error) -> Option<&LimitError> {
        e.get_ref().and_then(|inner| inner.downcast_ref())
    }

    fn into_io(self) -> std::io::Error {
        std::io::Error::new(std::io::ErrorKind::InvalidInput, self)
    }
}

fn file_kind(ft: std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if ft.is_dir() {
        "a directory"
    } else if ft.is_fifo() {
        "a FIFO"
    } else if ft.is_socket() {
        "a socket"
    } else if ft.is_char_device() {
        "a character device"
    } else if ft.is_block_device() {
        "a block device"
    } else {
        "not a plain file"
    }
}

/// Opens `path` for reading if it is a regular file of at most `cap` bytes; returns the
/// file and its length. Opening never blocks (a FIFO is opened non-blocking, then refused).
pub fn open_regular(path: &Path, cap: u64) -> std::io::Result<(File, u64)> {
    use std::os::unix::fs::OpenOptionsExt;
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)?;
    let meta = file.metadata()?;
    if !meta.file_type().is_file() {
        return Err(LimitError::NotRegularFile {
            path: path.to_path_buf(),
            kind: file_kind(meta.file_type()),
        }
        .into_io());
    }
    if meta.len() > cap {
        return Err(LimitError::FileTooLarge {
            path: path.to_path_buf(),
            len: meta.len(),
            cap,
        }
        .into_io());
    }
    Ok((file, meta.len()))
}

/// The bytes of `path`, a regular file of at most `cap` bytes (a file that grows past the
/// cap while it is read is refused too).
pub fn read_file(path: &Path, cap: u64) -> std::io::Result<Vec<u8>> {
    let (file, len) = open_regular(path, cap)?;
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(cap.saturating_add(1)).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > cap {
        return Err(LimitError::FileTooLarge {
            path: path.to_path_buf(),
            len: bytes.len() as u64,
            cap,
        }
        .into_io());
    }
    Ok(bytes)
}

/// [`read_file`] as UTF-8 text.
pub fn read_text(path: &Path, cap: u64) -> std::io::Result<String> {
    String::from_utf8(read_file(path, cap)?)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))
}

/// The number of elements of `shape` if every dimension and their product (with
/// `checked_mul`) are at most `cap`.
pub fn elements(shape: &[usize], cap: usize) -> Option<usize> {
    shape.iter().try_fold(1usize, |acc, &d| {
        if d > cap {
            return None;
        }
        acc.checked_mul(d).filter(|&n| n <= cap)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elements_checks_each_dimension_and_the_product() {
        assert_eq!(elements(&[2, 3], 6), Some(6));
        assert_eq!(elements(&[], 6), Some(1));
        assert_eq!(elements(&[2, 4], 6), None);
        assert_eq!(elements(&[1 << 40, 0], MAX_TENSOR_ELEMENTS), None);
        assert_eq!(elements(&[usize::MAX, usize::MAX], usize::MAX), None);
    }

    #[test]
    fn devices_fifos_and_directories_are_refused_without_blocking() {
        let e = read_file(Path::new("/dev/zero"), 1 << 20).unwrap_err();
        assert!(
            matches!(
                LimitError::of(&e),
                Some(LimitError::NotRegularFile {
                    kind: "a character device",
                    ..
                })
            ),
            "{e}"
        );
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = read_file(&fifo, 1 << 20).unwrap_err();
        assert!(e.to_string().contains("not a regular file (a FIFO)"), "{e}");
        let e = read_file(dir.path(), 1 << 20).unwrap_err();
        assert!(e.to_string().contains("a directory"), "{e}");
    }

    #[test]
    fn a_file_over_its_cap_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        std::fs::write(&path, [0u8; 10]).unwrap();
        assert_eq!(read_file(&path, 10).unwrap().len(), 10);
        let e = read_file(&path, 9).unwrap_err();
        assert!(
            matches!(
                LimitError::of(&e),
                Some(LimitError::FileTooLarge {
                    len: 10,
                    cap: 9,
                    ..
                })
            ),
            "{e}"
        );
    }
}
