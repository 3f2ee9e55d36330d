//! Level 4 MAT files (read only): a sequence of numeric, text or sparse matrices, each with a
//! 20-byte header `type, mrows, ncols, imagf, namlen`, the name, then column-major data.
//! `type` = M*1000 + O*100 + P*10 + T: M byte order (0 little, 1 big), P the stored number
//! type (0 double, 1 single, 2 int32, 3 int16, 4 uint16, 5 uint8), T 0 full, 1 text, 2 sparse.

use super::array::{Array, Class, Data, Kind, MiType};
use super::v5::Endian;
use super::{MatError, MatFile, Variable, Version};

struct Header {
    endian: Endian,
    precision: u32,
    kind: u32,
    rows: usize,
    cols: usize,
    imag: bool,
    name_len: usize,
}

fn header_at(b: &[u8], pos: usize) -> Option<Header> {
    let h = b.get(pos..pos + 20)?;
    for endian in [Endian::Little, Endian::Big] {
        let w = |i: usize| {
            let a = [h[4 * i], h[4 * i + 1], h[4 * i + 2], h[4 * i + 3]];
            match endian {
                Endian::Little => i32::from_le_bytes(a),
                Endian::Big => i32::from_be_bytes(a),
            }
        };
        let t = w(0);
        let m = t / 1000;
        let o = (t / 100) % 10;
        let p = (t / 10) % 10;
        let k = t % 10;
        let m_ok = match endian {
            Endian::Little => m == 0,
            Endian::Big => m == 1,
        };
        if !(0..=4052).contains(&(t - 1000 * m)) || !m_ok || o != 0 || p > 5 || k > 2 {
            continue;
        }
        let (rows, cols, imagf, name_len) = (w(1), w(2), w(3), w(4));
        if rows < 0 || cols < 0 || !(0..=1).contains(&imagf) || !(1..=4096).contains(&name_len) {
            continue;
        }
        return Some(Header {
            endian,
            precision: p as u32,
            kind: k as u32,
            rows: rows as usize,
            cols: cols as usize,
            imag: imagf == 1,
            name_len: name_len as usize,
        });
    }
    None
}

pub(crate) fn looks_like_v4(b: &[u8]) -> bool {
    header_at(b, 0).is_some_and(|h| 20 + h.name_len <= b.len())
}

fn mi_of(p: u32) -> MiType {
    match p {
        0 => MiType::Double,
        1 => MiType::Single,
        2 => MiType::Int32,
        3 => MiType::Int16,
        4 => MiType::UInt16,
        _ => MiType::UInt8,
    }
}

/// The class a level 4 matrix reads as: its stored type (as scipy reads it).
fn class_of(p: u32) -> Class {
    match p {
        0 => Class::Double,
        1 => Class::Single,
        2 => Class::Int32,
        3 => Class::Int16,
        4 => Class::UInt16,
        _ => Class::UInt8,
    }
}

pub(crate) fn parse(b: &[u8]) -> Result<MatFile, MatError> {
    let mut vars = Vec::new();
    let mut pos = 0;
    let mut endian = Endian::Little;
    while pos < b.len() {
        let ctx = format!("level 4 matrix {} (at byte {pos})", vars.len() + 1);
        let h = header_at(b, pos)
            .ok_or_else(|| MatError::corrupt(&ctx, "not a valid matrix header"))?;
        endian = h.endian;
        let name_start = pos + 20;
        let name_bytes = b
            .get(name_start..name_start + h.name_len)
            .ok_or_else(|| MatError::corrupt(&ctx, "the name runs past the end"))?;
        let name = String::from_utf8_lossy(name_bytes)
            .trim_end_matches('\0')
            .to_owned();
        let mi = mi_of(h.precision);
        let n = h
            .rows
            .checked_mul(h.cols)
            .ok_or_else(|| MatError::corrupt(&ctx, "dims overflow"))?;
        let part = n
            .checked_mul(mi.size())
            .ok_or_else(|| MatError::corrupt(&ctx, "size overflow"))?;
        let data_start = name_start + h.name_len;
        let parts = if h.imag { 2 } else { 1 };
        let data_end = part
            .checked_mul(parts)
            .and_then(|p| data_start.checked_add(p))
            .filter(|&e| e <= b.len())
            .ok_or_else(|| {
                MatError::corrupt(&ctx, format!("not enough bytes for matrix {name}"))
            })?;
        let read = |at: usize| -> Data {
            let raw = &b[at..at + part];
            let mut le = raw.to_vec();
            if h.endian == Endian::Big && mi.size() > 1 {
                for c in le.chunks_exact_mut(mi.size()) {
                    c.reverse();
                }
            }
            Data {
                mi,
                le_bytes: le.into(),
            }
        };
        let real = read(data_start);
        let imag = h.imag.then(|| read(data_start + part));
        let array = match h.kind {
            // Complex integers read as complex doubles (as scipy reads them).
            0 => Array {
                flags: if h.imag {
                    Class::Double as u32 | 0x0800
                } else {
                    class_of(h.precision) as u32
                },
                kind: Kind::Numeric { real, imag },
                ..Array::double(&name, vec![h.rows, h.cols], &[])
            },
            1 => {
                let units: Vec<u16> = real.to_f64().iter().map(|&v| v as u16).collect();
                Array {
                    flags: Class::Char as u32,
                    kind: Kind::Char {
                        data: Data::from_u16(&units),
                    },
                    ..Array::double(&name, vec![h.rows, h.cols], &[])
                }
            }
            _ => sparse_from_triplets(&name, &real, h.rows, &ctx)?,
        };
        vars.push(Variable::new(array));
        pos = data_end;
    }
    if vars.is_empty() {
        return Err(MatError::NotMat("an empty file".into()));
    }
    Ok(MatFile {
        header: [0; 128],
        endian,
        version: Version::V4,
        vars,
    })
}

/// A level 4 sparse matrix is stored as an N x 3 (or x 4) matrix of 1-based row, column,
/// real (and imaginary) values whose last row gives the dims.
fn sparse_from_triplets(
    name: &str,
    real: &Data,
    rows: usize,
    ctx: &str,
) -> Result<Array, MatError> {
    let v = real.to_f64();
    let cols = v.len() / rows.max(1);
    if rows == 0 || !(3..=4).contains(&cols) {
        return Err(MatError::corrupt(
            ctx,
            "a sparse matrix must be N x 3 or N x 4",
        ));
    }
    let col = |c: usize| &v[c * rows..(c + 1) * rows];
    let (ri, ci, re) = (col(0), col(1), col(2));
    let im = (cols == 4).then(|| col(3));
    let (m_f, n_f) = (ri[rows - 1], ci[rows - 1]);
    // Sizes beyond 2^24 columns in a level 4 file are damage, not data.
    if !(m_f.is_finite()
        && n_f.is_finite()
        && (0.0..16_777_216.0).contains(&m_f)
        && (0.0..16_777_216.0).contains(&n_f))
    {
        return Err(MatError::corrupt(
            ctx,
            "a sparse matrix with impossible dims",
        ));
    }
    let (m, n) = (m_f as usize, n_f as usize);
    let nnz = rows - 1;
    let mut jc = vec![0i32; n + 1];
    let mut entries: Vec<(usize, usize, f64, f64)> = (0..nnz)
        .map(|k| {
            (
                ci[k] as usize,
                ri[k] as usize,
                re[k],
                im.map_or(0.0, |x| x[k]),
            )
        })
        .collect();
    entries.sort_by_key(|e| (e.0, e.1));
    for &(c, r, _, _) in &entries {
        if c == 0 || c > n || r == 0 || r > m {
            return Err(MatError::corrupt(ctx, "a sparse index is out of range"));
        }
        jc[c] += 1;
    }
    for j in 0..n {
        jc[j + 1] += jc[j];
    }
    let ir: Vec<i32> = entries.iter().map(|e| e.1 as i32 - 1).collect();
    let pr: Vec<f64> = entries.iter().map(|e| e.2).collect();
    let pi: Option<Vec<f64>> = im.map(|_| entries.iter().map(|e| e.3).collect());
    Ok(Array {
        name: name.to_owned(),
        flags: Class::Sparse as u32 | if pi.is_some() { 0x0800 } else { 0 },
        nzmax: nnz as u32,
        dims: vec![m, n],
        kind: Kind::Sparse {
            ir: Data::from_i32(&ir),
            jc: Data::from_i32(&jc),
            real: Data::from_f64(&pr),
            imag: pi.as_deref().map(Data::from_f64),
        },
        zero_byte_empty: false,
    })
}
