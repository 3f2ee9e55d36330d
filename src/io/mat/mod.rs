//! MATLAB MAT-files: level 5 (v6 uncompressed, v7 zlib, both byte orders) read and written
//! losslessly, level 4 read.
//!
//! Written by hand because no Rust crate reads and writes a default EEGLAB `.set` without
//! damage (../shared/docs/FACTS.md section 2): `matfile` skips structs, cells and chars and
//! fails on int32; `matrw` panics on MATLAB's 16-bit text and turns empties into uint8; `mat5`
//! rejects structs; `matio-rs` (C libmatio) writes compressed structs Octave refuses.
//!
//! Losslessness: every array remembers how it was stored (the on-disk type of numeric data,
//! such as a double stored as miUINT8; the char encoding; the raw flag words; a zero-byte
//! empty element), and every top-level variable keeps its original bytes until it is changed.
//! Writing copies unchanged variables byte for byte and encodes only changed ones, in the
//! file's own byte order and with the file's compression unless told otherwise. Function
//! handles and opaque (MCOS) objects are kept as raw bytes and written back unchanged.

mod array;
mod tree;
mod v4;
mod v5;
mod v73;

pub use array::{Array, Class, Data, Kind, MiType};
pub use tree::{TreeNode, render as render_tree, tree};
pub use v5::{Compression, Endian};

/// A problem with a MAT file's contents. The I/O layer adds the file name.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MatError {
    #[error("not a MAT file: {0}")]
    NotMat(String),
    #[error("{context}: {problem}")]
    Corrupt { context: String, problem: String },
    #[error("{0}")]
    Unsupported(String),
    #[error("writing: {0}")]
    Io(String),
}

impl MatError {
    pub(crate) fn corrupt(context: impl Into<String>, problem: impl Into<String>) -> Self {
        MatError::Corrupt {
            context: context.into(),
            problem: problem.into(),
        }
    }
}

/// The MAT-file format versions mocapfix knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Version {
    /// Level 4: numeric matrices only. Read only.
    V4,
    /// Level 5 without compression (`save -v6`, EEGLAB's default).
    V6,
    /// Level 5 with zlib-compressed variables (`save -v7`, MATLAB's default).
    V7,
    /// HDF5-based (`save -v7.3`).
    V73,
}

/// Guesses a file's version from its first bytes.
/// Bytes `a` takes encoded as a level 5 miMATRIX element, uncompressed, tag included.
pub(crate) fn encoded_len(a: &Array) -> usize {
    v5::matrix_len(a)
}

pub fn detect_version(bytes: &[u8]) -> Option<Version> {
    if bytes.len() >= 128 {
        let endian = &bytes[126..128];
        if endian == b"IM" || endian == b"MI" {
            let version = if endian == b"IM" {
                u16::from_le_bytes([bytes[124], bytes[125]])
            } else {
                u16::from_be_bytes([bytes[124], bytes[125]])
            };
            if version == 0x0200 {
                return Some(Version::V73);
            }
            return Some(Version::V6);
        }
    }
    if bytes.len() >= 520 && &bytes[512..520] == b"\x89HDF\r\n\x1a\n" {
        return Some(Version::V73);
    }
    if v4::looks_like_v4(bytes) {
        return Some(Version::V4);
    }
    None
}

/// A parsed MAT file.
#[derive(Clone, Debug, PartialEq)]
pub struct MatFile {
    /// The 128-byte header as read (text, subsystem offset, version, endian marker).
    pub header: [u8; 128],
    pub endian: Endian,
    pub version: Version,
    pub vars: Vec<Variable>,
}

/// One top-level variable.
#[derive(Clone, Debug, PartialEq)]
pub struct Variable {
    pub array: Array,
    /// The variable's bytes exactly as in the file (tag, contents, padding); `None` once the
    /// variable was changed or when it was created here.
    pub(crate) raw: Option<RawVar>,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct RawVar {
    pub bytes: bytes::Bytes,
    pub compressed: bool,
}

impl Variable {
    pub fn new(array: Array) -> Self {
        Variable { array, raw: None }
    }

    pub fn name(&self) -> &str {
        &self.array.name
    }

    /// True while the variable holds its original bytes.
    pub fn is_unchanged(&self) -> bool {
        self.raw.is_some()
    }

    /// The variable's original bytes in the file, while it is unchanged.
    pub fn raw_bytes(&self) -> Option<&[u8]> {
        self.raw.as_ref().map(|r| &r.bytes[..])
    }

    pub fn was_compressed(&self) -> bool {
        self.raw.as_ref().is_some_and(|r| r.compressed)
    }
}

impl MatFile {
    /// Parses a MAT file of any supported version (v7.3 read only).
    pub fn parse(bytes: &[u8]) -> Result<MatFile, MatError> {
        match detect_version(bytes) {
            Some(Version::V73) => v73::parse(bytes.to_vec()),
            Some(Version::V6) | Some(Version::V7) => {
                v5::parse(bytes::Bytes::copy_from_slice(bytes))
            }
            Some(Version::V4) => v4::parse(bytes),
            None => Err(MatError::NotMat(format!(
                "{} bytes, neither a level 5 header nor a level 4 matrix",
                bytes.len()
            ))),
        }
    }

    /// Parses a MAT file from an owned buffer; level 5 arrays then share it (no copy).
    pub fn parse_owned(bytes: Vec<u8>) -> Result<MatFile, MatError> {
        match detect_version(&bytes) {
            Some(Version::V6) | Some(Version::V7) => v5::parse(bytes::Bytes::from(bytes)),
            Some(Version::V73) => v73::parse(bytes),
            _ => Self::parse(&bytes),
        }
    }

    /// A new, empty level 5 file in the given byte order (MATLAB-style header text).
    pub fn new_v5(endian: Endian) -> MatFile {
        MatFile {
            header: v5::new_header(endian),
            endian,
            version: Version::V6,
            vars: Vec::new(),
        }
    }

    /// Encodes the file. Unchanged variables are copied as their original bytes; changed ones
    /// are encoded in the file's byte order, compressed as `compression` says. A v7.3 file is
    /// written as level 5 (v7, compressed, unless told otherwise): v7.3 is read only.
    pub fn to_bytes(&self, compression: Compression) -> Result<Vec<u8>, MatError> {
        let mut out = Vec::new();
        v5::write_file(self, compression, &mut out)?;
        Ok(out)
    }

    /// Writes the file to `w` as [`MatFile::to_bytes`] encodes it, without building it in
    /// memory first.
    pub fn write_to(
        &self,
        compression: Compression,
        w: &mut dyn std::io::Write,
    ) -> Result<(), MatError> {
        v5::write_file(self, compression, w)
    }

    pub fn get(&self, name: &str) -> Option<&Array> {
        self.vars
            .iter()
            .find(|v| v.array.name == name)
            .map(|v| &v.array)
    }

    /// Mutable access to a variable; it counts as changed from now on.
    pub fn get_mut(&mut self, name: &str) -> Option<&mut Array> {
        self.vars
            .iter_mut()
            .find(|v| v.array.name == name)
            .map(|v| {
                v.raw = None;
                &mut v.array
            })
    }

    /// Adds a variable, or replaces the one with the same name in place.
    pub fn set(&mut self, array: Array) {
        match self.vars.iter_mut().find(|v| v.array.name == array.name) {
            Some(v) => *v = Variable::new(array),
            None => self.vars.push(Variable::new(array)),
        }
    }

    /// Forgets every variable's original bytes, so that writing encodes everything anew.
    pub fn mark_all_changed(&mut self) {
        for v in &mut self.vars {
            v.raw = None;
        }
    }

    /// True if any variable was stored compressed (a v7 file).
    pub fn any_compressed(&self) -> bool {
        self.vars.iter().any(|v| v.was_compressed())
    }
}
