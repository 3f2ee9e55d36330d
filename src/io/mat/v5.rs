//! Level 5 MAT files (MATLAB `-v6` and `-v7`): parsing and encoding.
//!
//! Layout: a 128-byte header (text, subsystem offset, version 0x0100, endian marker "IM"),
//! then data elements. Each element has an 8-byte tag (type, byte count) and is padded to 8
//! bytes, or is a "small" element whose type and count share 4 bytes and whose data fits in
//! the other 4. Top-level elements are miMATRIX arrays, or (v7) miCOMPRESSED zlib streams that
//! each hold one miMATRIX and are not padded.

use super::array::{Array, Class, Data, Kind, MiType, decode_chars, dims_text};
use super::{MatError, MatFile, RawVar, Variable, Version};
use bytes::Bytes;
use std::io::{Read, Write};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Endian {
    Little,
    Big,
}

/// How changed variables are written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compression {
    /// As the file was: compressed if any variable was (a v7 file), else not.
    LikeFile,
    /// Uncompressed (`-v6`, as EEGLAB writes).
    None,
    /// zlib (`-v7`).
    Zlib,
}

/// Nesting deeper than this is refused (a malicious file could otherwise exhaust the stack).
const MAX_DEPTH: usize = 64;

fn u32_of(b: &[u8], e: Endian) -> u32 {
    let a = [b[0], b[1], b[2], b[3]];
    match e {
        Endian::Little => u32::from_le_bytes(a),
        Endian::Big => u32::from_be_bytes(a),
    }
}

fn put_u32(v: u32, e: Endian) -> [u8; 4] {
    match e {
        Endian::Little => v.to_le_bytes(),
        Endian::Big => v.to_be_bytes(),
    }
}

fn pad8(n: usize) -> usize {
    n.div_ceil(8) * 8
}

/// One data element found at a position.
struct Element<'a> {
    mi: u32,
    data: &'a [u8],
    /// Position just after the element (padding included).
    next: usize,
}

fn read_element<'a>(
    b: &'a [u8],
    pos: usize,
    end: usize,
    e: Endian,
    ctx: &str,
) -> Result<Element<'a>, MatError> {
    if pos + 8 > end {
        return Err(MatError::corrupt(
            ctx,
            format!("a data element tag at byte {pos} runs past the end"),
        ));
    }
    let first = u32_of(&b[pos..], e);
    if first >> 16 != 0 {
        let n = (first >> 16) as usize;
        if n > 4 {
            return Err(MatError::corrupt(
                ctx,
                format!("a small data element claims {n} bytes"),
            ));
        }
        return Ok(Element {
            mi: first & 0xffff,
            data: &b[pos + 4..pos + 4 + n],
            next: pos + 8,
        });
    }
    let n = u32_of(&b[pos + 4..], e) as usize;
    let start = pos + 8;
    let stop = start.checked_add(n).filter(|&s| s <= end).ok_or_else(|| {
        MatError::corrupt(
            ctx,
            format!("a data element of {n} bytes at byte {pos} runs past the end"),
        )
    })?;
    let next = if first == MiType::Compressed as u32 {
        stop
    } else {
        (start + pad8(n)).min(end)
    };
    Ok(Element {
        mi: first,
        data: &b[start..stop],
        next,
    })
}

fn to_le(data: &[u8], size: usize, e: Endian) -> Vec<u8> {
    match e {
        Endian::Little => data.to_vec(),
        Endian::Big => {
            let mut v = data.to_vec();
            if size > 1 {
                for c in v.chunks_exact_mut(size) {
                    c.reverse();
                }
            }
            v
        }
    }
}

fn data_of(buf: &Bytes, el: &Element, e: Endian, ctx: &str) -> Result<Data, MatError> {
    let mi = MiType::from_u32(el.mi)
        .filter(|m| !matches!(m, MiType::Matrix | MiType::Compressed))
        .ok_or_else(|| MatError::corrupt(ctx, format!("unknown data type {}", el.mi)))?;
    if !el.data.len().is_multiple_of(mi.size()) {
        return Err(MatError::corrupt(
            ctx,
            format!(
                "{} bytes are not a whole number of {} values",
                el.data.len(),
                mi.name()
            ),
        ));
    }
    let le_bytes = match e {
        Endian::Little => buf.slice_ref(el.data),
        Endian::Big => Bytes::from(to_le(el.data, mi.size(), e)),
    };
    Ok(Data { mi, le_bytes })
}

pub(crate) fn new_header(endian: Endian) -> [u8; 128] {
    let mut h = [b' '; 128];
    let text = format!(
        "MATLAB 5.0 MAT-file, Platform: {}, Created by: mocapfix {}",
        std::env::consts::OS,
        env!("CARGO_PKG_VERSION")
    );
    let n = text.len().min(116);
    h[..n].copy_from_slice(&text.as_bytes()[..n]);
    h[116..124].fill(0);
    match endian {
        Endian::Little => {
            h[124..126].copy_from_slice(&0x0100u16.to_le_bytes());
            h[126..128].copy_from_slice(b"IM");
        }
        Endian::Big => {
            h[124..126].copy_from_slice(&0x0100u16.to_be_bytes());
            h[126..128].copy_from_slice(b"MI");
        }
    }
    h
}

pub(crate) fn parse(file: Bytes) -> Result<MatFile, MatError> {
    let bytes: &[u8] = &file;
    if bytes.len() < 128 {
        return Err(MatError::NotMat("shorter than the 128-byte header".into()));
    }
    let endian = match &bytes[126..128] {
        b"IM" => Endian::Little,
        b"MI" => Endian::Big,
        _ => {
            return Err(MatError::NotMat(
                "no IM/MI endian marker at byte 126".into(),
            ));
        }
    };
    let mut header = [0u8; 128];
    header.copy_from_slice(&bytes[..128]);
    let mut vars = Vec::new();
    let mut pos = 128;
    while pos < bytes.len() {
        // Trailing zero padding after the last element is harmless.
        if bytes[pos..].iter().all(|&b| b == 0) {
            break;
        }
        let ctx = format!("variable {} (at byte {pos})", vars.len() + 1);
        let el = read_element(bytes, pos, bytes.len(), endian, &ctx)?;
        let (array, compressed) = match MiType::from_u32(el.mi) {
            Some(MiType::Compressed) => {
                let inner = Bytes::from(inflate(el.data, &ctx)?);
                let iel = read_element(&inner, 0, inner.len(), endian, &ctx)?;
                if iel.mi != MiType::Matrix as u32 {
                    return Err(MatError::corrupt(
                        &ctx,
                        "a compressed element that holds no matrix",
                    ));
                }
                if inner[iel.next..].iter().any(|&b| b != 0) {
                    return Err(MatError::corrupt(
                        &ctx,
                        "data after the matrix in a compressed element",
                    ));
                }
                (parse_array(&inner, iel.data, endian, &ctx, 0)?, true)
            }
            Some(MiType::Matrix) => (parse_array(&file, el.data, endian, &ctx, 0)?, false),
            _ => {
                return Err(MatError::corrupt(
                    &ctx,
                    format!(
                        "top-level element of type {} (expected miMATRIX or miCOMPRESSED)",
                        el.mi
                    ),
                ));
            }
        };
        vars.push(Variable {
            array,
            raw: Some(RawVar {
                bytes: file.slice(pos..el.next),
                compressed,
            }),
        });
        pos = el.next;
    }
    let version = if vars.iter().any(|v| v.was_compressed()) {
        Version::V7
    } else {
        Version::V6
    };
    Ok(MatFile {
        header,
        endian,
        version,
        vars,
    })
}

fn inflate(data: &[u8], ctx: &str) -> Result<Vec<u8>, MatError> {
    let mut dec = flate2::read::ZlibDecoder::new(data);
    let mut out = Vec::new();
    dec.read_to_end(&mut out)
        .map_err(|e| MatError::corrupt(ctx, format!("bad zlib data: {e}")))?;
    if (dec.total_in() as usize) < data.len() {
        return Err(MatError::corrupt(
            ctx,
            format!(
                "the zlib stream ends after {} of {} bytes",
                dec.total_in(),
                data.len()
            ),
        ));
    }
    Ok(out)
}

/// Reads the sub-elements of a miMATRIX in order.
struct Sub<'a> {
    b: &'a [u8],
    pos: usize,
    e: Endian,
}

impl<'a> Sub<'a> {
    fn next(&mut self, ctx: &str, what: &str) -> Result<Element<'a>, MatError> {
        let el = read_element(
            self.b,
            self.pos,
            self.b.len(),
            self.e,
            &format!("{ctx}, {what}"),
        )?;
        self.pos = el.next;
        Ok(el)
    }

    fn at_end(&self) -> bool {
        self.pos >= self.b.len() || self.b[self.pos..].iter().all(|&x| x == 0)
    }
}

fn name_of(el: &Element, e: Endian, ctx: &str) -> Result<String, MatError> {
    match MiType::from_u32(el.mi) {
        Some(MiType::Int8) | Some(MiType::UInt8) => {
            if el.data.iter().any(|b| !b.is_ascii()) {
                return Err(MatError::corrupt(
                    ctx,
                    "a name with non-ASCII bytes stored as miINT8",
                ));
            }
            Ok(String::from_utf8_lossy(el.data)
                .trim_end_matches('\0')
                .to_owned())
        }
        // MATLAB names are ASCII identifiers, whatever type they are stored as.
        Some(MiType::Utf8) => match std::str::from_utf8(el.data) {
            Ok(s) if s.is_ascii() => Ok(s.trim_end_matches('\0').to_owned()),
            _ => Err(MatError::corrupt(ctx, "a name that is not ASCII")),
        },
        _ => {
            let _ = e;
            Err(MatError::corrupt(
                ctx,
                format!("a name stored as data type {}", el.mi),
            ))
        }
    }
}

/// Parses the contents `c` of a miMATRIX; `c` lies inside `buf`, which the arrays share.
fn parse_array(
    buf: &Bytes,
    c: &[u8],
    e: Endian,
    ctx: &str,
    depth: usize,
) -> Result<Array, MatError> {
    if depth > MAX_DEPTH {
        return Err(MatError::corrupt(ctx, "arrays nested too deeply"));
    }
    if c.is_empty() {
        return Ok(Array {
            zero_byte_empty: true,
            ..Array::empty("")
        });
    }
    let mut s = Sub { b: c, pos: 0, e };
    let flags_el = s.next(ctx, "array flags")?;
    if flags_el.mi != MiType::UInt32 as u32 || flags_el.data.len() != 8 {
        return Err(MatError::corrupt(
            ctx,
            "array flags are not two miUINT32 words",
        ));
    }
    let flags = u32_of(flags_el.data, e);
    let nzmax = u32_of(&flags_el.data[4..], e);
    let class = Class::from_u8((flags & 0xff) as u8)
        .ok_or_else(|| MatError::corrupt(ctx, format!("unknown array class {}", flags & 0xff)))?;

    if matches!(class, Class::Opaque | Class::Function) {
        let contents = buf.slice_ref(&c[s.pos..]);
        // Opaque objects have no dims: name first. Function handles: dims, then name.
        let (name, dims) = if class == Class::Opaque {
            (name_of(&s.next(ctx, "name")?, e, ctx)?, vec![1, 1])
        } else {
            let d = s.next(ctx, "dims")?;
            let dims = dims_of(&d, e, ctx)?;
            (name_of(&s.next(ctx, "name")?, e, ctx)?, dims)
        };
        return Ok(Array {
            name,
            flags,
            nzmax,
            dims,
            kind: Kind::Raw {
                contents,
                big_endian: e == Endian::Big,
            },
            zero_byte_empty: false,
        });
    }

    let dims_el = s.next(ctx, "dims")?;
    let dims = dims_of(&dims_el, e, ctx)?;
    let name = name_of(&s.next(ctx, "name")?, e, ctx)?;
    let ctx = if name.is_empty() {
        ctx.to_owned()
    } else {
        format!("{ctx} \"{name}\"")
    };
    let ctx = ctx.as_str();
    let numel = dims
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| MatError::corrupt(ctx, "dims overflow"))?;
    let complex = flags & 0x0800 != 0;
    let kind = match class {
        Class::Double
        | Class::Single
        | Class::Int8
        | Class::UInt8
        | Class::Int16
        | Class::UInt16
        | Class::Int32
        | Class::UInt32
        | Class::Int64
        | Class::UInt64 => {
            let real = data_of(buf, &s.next(ctx, "real part")?, e, ctx)?;
            if real.len() != numel {
                return Err(MatError::corrupt(
                    ctx,
                    format!("{} values for a {} array", real.len(), dims_text(&dims)),
                ));
            }
            let imag = if complex {
                let im = data_of(buf, &s.next(ctx, "imaginary part")?, e, ctx)?;
                if im.len() != numel {
                    return Err(MatError::corrupt(
                        ctx,
                        "the imaginary part has the wrong length",
                    ));
                }
                Some(im)
            } else {
                None
            };
            Kind::Numeric { real, imag }
        }
        Class::Char => {
            let data = if s.at_end() && numel == 0 {
                Data {
                    mi: MiType::UInt16,
                    le_bytes: Bytes::new(),
                }
            } else {
                data_of(buf, &s.next(ctx, "text")?, e, ctx)?
            };
            // Text must decode (broken UTF-8 is damage). Its length is not checked against
            // the dims: MATLAB writes 1x1 chars with no data, which read as a blank.
            decode_chars(&data).map_err(|p| MatError::corrupt(ctx, p))?;
            Kind::Char { data }
        }
        Class::Cell => {
            let mut cells = Vec::with_capacity(numel.min(1 << 16));
            for i in 0..numel {
                let el = s.next(ctx, "cell")?;
                if el.mi != MiType::Matrix as u32 {
                    return Err(MatError::corrupt(
                        ctx,
                        format!("cell {} is not a matrix", i + 1),
                    ));
                }
                cells.push(parse_array(
                    buf,
                    el.data,
                    e,
                    &format!("{ctx}{{{}}}", i + 1),
                    depth + 1,
                )?);
            }
            Kind::Cell(cells)
        }
        Class::Struct | Class::Object => {
            let class_name = if class == Class::Object {
                name_of(&s.next(ctx, "class name")?, e, ctx)?
            } else {
                String::new()
            };
            let len_el = s.next(ctx, "field name length")?;
            let len_data = data_of(buf, &len_el, e, ctx)?;
            let field_name_len = *len_data
                .to_i64()
                .first()
                .ok_or_else(|| MatError::corrupt(ctx, "no field name length"))?
                as u32;
            let names_el = s.next(ctx, "field names")?;
            let fields: Vec<String> = if field_name_len == 0 {
                Vec::new()
            } else {
                // Field names are MATLAB identifiers: ASCII.
                let names: Option<Vec<String>> = names_el
                    .data
                    .chunks(field_name_len as usize)
                    .map(|c| {
                        let end = c.iter().position(|&b| b == 0).unwrap_or(c.len());
                        std::str::from_utf8(&c[..end])
                            .ok()
                            .filter(|n| n.is_ascii())
                            .map(str::to_owned)
                    })
                    .collect();
                names.ok_or_else(|| MatError::corrupt(ctx, "a field name that is not ASCII"))?
            };
            if field_name_len > 0 && names_el.data.len() % field_name_len as usize != 0 {
                return Err(MatError::corrupt(
                    ctx,
                    "field names do not fill whole names",
                ));
            }
            let total = numel
                .checked_mul(fields.len())
                .ok_or_else(|| MatError::corrupt(ctx, "too many fields"))?;
            let mut values = Vec::with_capacity(total.min(1 << 16));
            for i in 0..total {
                let fname = &fields[i % fields.len()];
                let el = s.next(ctx, "field value")?;
                if el.mi != MiType::Matrix as u32 {
                    return Err(MatError::corrupt(
                        ctx,
                        format!("field {fname} is not a matrix"),
                    ));
                }
                let sub = if numel == 1 {
                    format!("{ctx}.{fname}")
                } else {
                    format!("{ctx}({}).{fname}", i / fields.len() + 1)
                };
                values.push(parse_array(buf, el.data, e, &sub, depth + 1)?);
            }
            if class == Class::Object {
                Kind::Object {
                    class_name,
                    field_name_len,
                    fields,
                    values,
                }
            } else {
                Kind::Struct {
                    field_name_len,
                    fields,
                    values,
                }
            }
        }
        Class::Sparse => {
            let ir = data_of(buf, &s.next(ctx, "row indices")?, e, ctx)?;
            let jc = data_of(buf, &s.next(ctx, "column starts")?, e, ctx)?;
            let values = s.next(ctx, "values")?;
            // MATLAB writes logical sparse values as one byte each under a miDOUBLE tag.
            let real = if flags & 0x0200 != 0 && values.data.len() % 8 != 0 {
                Data {
                    mi: MiType::UInt8,
                    le_bytes: buf.slice_ref(values.data),
                }
            } else {
                data_of(buf, &values, e, ctx)?
            };
            let imag = if complex {
                Some(data_of(buf, &s.next(ctx, "imaginary values")?, e, ctx)?)
            } else {
                None
            };
            let cols = dims.get(1).copied().unwrap_or(0);
            if jc.len() != cols + 1 {
                return Err(MatError::corrupt(
                    ctx,
                    "sparse column starts do not match the columns",
                ));
            }
            Kind::Sparse { ir, jc, real, imag }
        }
        Class::Function | Class::Opaque => unreachable!("handled above"),
    };
    if !s.at_end() {
        return Err(MatError::corrupt(
            ctx,
            "unexpected data after the array's contents",
        ));
    }
    Ok(Array {
        name,
        flags,
        nzmax,
        dims,
        kind,
        zero_byte_empty: false,
    })
}

fn dims_of(el: &Element, e: Endian, ctx: &str) -> Result<Vec<usize>, MatError> {
    if !matches!(
        MiType::from_u32(el.mi),
        Some(MiType::Int32) | Some(MiType::UInt32)
    ) {
        return Err(MatError::corrupt(
            ctx,
            format!("dims stored as data type {}", el.mi),
        ));
    }
    if !el.data.len().is_multiple_of(4) {
        return Err(MatError::corrupt(ctx, "dims are not whole 32-bit numbers"));
    }
    // miUINT32 dims are tolerated (some writers use them) unless they read as negative.
    let v: Vec<i64> = el
        .data
        .chunks_exact(4)
        .map(|c| u32_of(c, e) as i32 as i64)
        .collect();
    if v.len() < 2 {
        return Err(MatError::corrupt(ctx, "fewer than 2 dims"));
    }
    if v.iter().any(|&x| x < 0) {
        return Err(MatError::corrupt(ctx, format!("negative dims {v:?}")));
    }
    Ok(v.into_iter().map(|x| x as usize).collect())
}

// ---------------------------------------------------------------------------------------------
// Encoding. Lengths are computed first so that arrays stream straight to the writer, however
// large and deeply nested, without building each level in memory.

fn io_err(e: std::io::Error) -> MatError {
    MatError::Io(e.to_string())
}

/// Bytes a data element of `n` bytes takes, tag and padding included.
fn element_len(n: usize) -> usize {
    if (1..=4).contains(&n) { 8 } else { 8 + pad8(n) }
}

fn write_element(
    w: &mut dyn Write,
    mi: MiType,
    le_bytes: &[u8],
    e: Endian,
) -> Result<(), MatError> {
    let converted;
    let bytes = match e {
        Endian::Little => le_bytes,
        Endian::Big => {
            converted = to_le(le_bytes, mi.size(), Endian::Big);
            &converted
        }
    };
    let n = bytes.len();
    let zeros = [0u8; 8];
    if (1..=4).contains(&n) {
        w.write_all(&put_u32(((n as u32) << 16) | mi as u32, e))
            .map_err(io_err)?;
        w.write_all(bytes).map_err(io_err)?;
        w.write_all(&zeros[..4 - n]).map_err(io_err)
    } else {
        w.write_all(&put_u32(mi as u32, e)).map_err(io_err)?;
        w.write_all(&put_u32(n as u32, e)).map_err(io_err)?;
        w.write_all(bytes).map_err(io_err)?;
        w.write_all(&zeros[..pad8(n) - n]).map_err(io_err)
    }
}

fn name_type(name: &str) -> MiType {
    if name.is_ascii() {
        MiType::Int8
    } else {
        MiType::Utf8
    }
}

fn is_zero_byte_empty(a: &Array) -> bool {
    a.zero_byte_empty
        && a.class() == Some(Class::Double)
        && a.dims.iter().all(|&d| d == 0)
        && matches!(&a.kind, Kind::Numeric { real, imag: None } if real.is_empty())
}

/// The field name length a struct is written with: as read when it still fits, else
/// MATLAB's 32 (or longer for longer names).
fn field_name_len(stored: u32, fields: &[String]) -> u32 {
    let longest = fields.iter().map(|f| f.len()).max().unwrap_or(0) as u32;
    // A name may fill its slot without a terminating NUL.
    if stored > 0 && stored >= longest {
        stored
    } else {
        (longest + 1).max(32)
    }
}

/// Bytes of a whole miMATRIX element for `a`, tag included (uncompressed).
pub(crate) fn matrix_len(a: &Array) -> usize {
    if is_zero_byte_empty(a) {
        return 8;
    }
    let mut n = 16; // array flags
    if let Kind::Raw { contents, .. } = &a.kind {
        return 8 + n + contents.len();
    }
    n += element_len(4 * a.dims.len()) + element_len(a.name.len());
    let fields_len = |stored: u32, fields: &[String], values: &[Array]| {
        let len = field_name_len(stored, fields) as usize;
        element_len(4)
            + element_len(len * fields.len())
            + values.iter().map(matrix_len).sum::<usize>()
    };
    n += match &a.kind {
        Kind::Numeric { real, imag } => {
            element_len(real.le_bytes.len())
                + imag.as_ref().map_or(0, |d| element_len(d.le_bytes.len()))
        }
        Kind::Char { data } => element_len(data.le_bytes.len()),
        Kind::Cell(cells) => cells.iter().map(matrix_len).sum(),
        Kind::Struct {
            field_name_len,
            fields,
            values,
        } => fields_len(*field_name_len, fields, values),
        Kind::Object {
            class_name,
            field_name_len,
            fields,
            values,
        } => element_len(class_name.len()) + fields_len(*field_name_len, fields, values),
        Kind::Sparse { ir, jc, real, imag } => {
            element_len(ir.le_bytes.len())
                + element_len(jc.le_bytes.len())
                + element_len(real.le_bytes.len())
                + imag.as_ref().map_or(0, |d| element_len(d.le_bytes.len()))
        }
        Kind::Raw { .. } => 0,
    };
    8 + n
}

/// Writes one array as a complete miMATRIX element (tag included).
pub(crate) fn write_matrix(w: &mut dyn Write, a: &Array, e: Endian) -> Result<(), MatError> {
    let total = matrix_len(a);
    if total - 8 > u32::MAX as usize {
        return Err(MatError::Unsupported(format!(
            "{} is over 4 GB, more than a level 5 MAT file can hold (MATLAB saves such data as -v7.3)",
            if a.name.is_empty() {
                "an array"
            } else {
                &a.name
            }
        )));
    }
    w.write_all(&put_u32(MiType::Matrix as u32, e))
        .map_err(io_err)?;
    w.write_all(&put_u32((total - 8) as u32, e))
        .map_err(io_err)?;
    if is_zero_byte_empty(a) {
        return Ok(());
    }
    let mut flags = [0u8; 8];
    flags[..4].copy_from_slice(&a.flags.to_le_bytes());
    flags[4..].copy_from_slice(&a.nzmax.to_le_bytes());
    write_element(w, MiType::UInt32, &flags, e)?;
    if let Kind::Raw {
        contents,
        big_endian,
    } = &a.kind
    {
        if *big_endian != (e == Endian::Big) {
            return Err(MatError::Unsupported(format!(
                "{}: a function handle or opaque object cannot change byte order",
                a.name
            )));
        }
        return w.write_all(contents).map_err(io_err);
    }
    if let Some(d) = a.dims.iter().find(|&&d| d > i32::MAX as usize) {
        return Err(MatError::Unsupported(format!(
            "{}: a dimension of {d} is more than a level 5 MAT file can hold",
            if a.name.is_empty() {
                "an array"
            } else {
                &a.name
            }
        )));
    }
    let dims: Vec<u8> = a
        .dims
        .iter()
        .flat_map(|&d| (d as i32).to_le_bytes())
        .collect();
    write_element(w, MiType::Int32, &dims, e)?;
    write_element(w, name_type(&a.name), a.name.as_bytes(), e)?;
    match &a.kind {
        Kind::Numeric { real, imag } => {
            write_element(w, real.mi, &real.le_bytes, e)?;
            if let Some(im) = imag {
                write_element(w, im.mi, &im.le_bytes, e)?;
            }
        }
        Kind::Char { data } => write_element(w, data.mi, &data.le_bytes, e)?,
        Kind::Cell(cells) => {
            for cell in cells {
                write_matrix(w, cell, e)?;
            }
        }
        Kind::Struct {
            field_name_len,
            fields,
            values,
        } => write_fields(w, *field_name_len, fields, values, e)?,
        Kind::Object {
            class_name,
            field_name_len,
            fields,
            values,
        } => {
            write_element(w, name_type(class_name), class_name.as_bytes(), e)?;
            write_fields(w, *field_name_len, fields, values, e)?;
        }
        Kind::Sparse { ir, jc, real, imag } => {
            for d in [Some(ir), Some(jc), Some(real), imag.as_ref()]
                .into_iter()
                .flatten()
            {
                write_element(w, d.mi, &d.le_bytes, e)?;
            }
        }
        Kind::Raw { .. } => unreachable!("written above"),
    }
    Ok(())
}

fn write_fields(
    w: &mut dyn Write,
    stored_len: u32,
    fields: &[String],
    values: &[Array],
    e: Endian,
) -> Result<(), MatError> {
    let len = field_name_len(stored_len, fields);
    write_element(w, MiType::Int32, &(len as i32).to_le_bytes(), e)?;
    let mut names = Vec::with_capacity(len as usize * fields.len());
    for f in fields {
        let mut b = f.as_bytes().to_vec();
        b.resize(len as usize, 0);
        names.extend(b);
    }
    write_element(w, MiType::Int8, &names, e)?;
    for v in values {
        write_matrix(w, v, e)?;
    }
    Ok(())
}

/// Encodes one array as a complete miMATRIX element (tag included).
pub(crate) fn write_file(
    file: &MatFile,
    compression: Compression,
    w: &mut dyn Write,
) -> Result<(), MatError> {
    if file.version == Version::V4 {
        return Err(MatError::Unsupported(
            "level 4 MAT files are read only; write a level 5 file instead".into(),
        ));
    }
    let v73 = file.version == Version::V73;
    let compress = match compression {
        Compression::LikeFile => file.any_compressed() || v73,
        Compression::None => false,
        Compression::Zlib => true,
    };
    let header = if v73 {
        new_header(file.endian)
    } else {
        file.header
    };
    w.write_all(&header).map_err(io_err)?;
    for v in &file.vars {
        // Unchanged variables are copied as they were, unless a compression was asked for
        // that they do not have.
        if let Some(raw) = &v.raw
            && (compression == Compression::LikeFile || raw.compressed == compress)
        {
            w.write_all(&raw.bytes).map_err(io_err)?;
            continue;
        }
        if compress {
            // Encoded straight into the compressor: the variable's uncompressed bytes (an
            // hour's EEG struct, most of the file) are never held whole.
            let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
            write_matrix(&mut z, &v.array, file.endian)?;
            let zbytes = z.finish().map_err(io_err)?;
            w.write_all(&put_u32(MiType::Compressed as u32, file.endian))
                .map_err(io_err)?;
            w.write_all(&put_u32(zbytes.len() as u32, file.endian))
                .map_err(io_err)?;
            w.write_all(&zbytes).map_err(io_err)?;
        } else {
            write_matrix(w, &v.array, file.endian)?;
        }
    }
    Ok(())
}
