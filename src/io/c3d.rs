//! C3D reading and writing.
//!
//! Written by hand: the Rust crate `c3dio` 0.8 reads 0 frames from files without a parameter
//! section (the PhaseSpace sample from c3d.org) and ignores the residual word that marks
//! invalid samples (OptiTrack writes plausible coordinates there, so only the flag tells);
//! see ../shared/data/mocap/README.md. The format is small: a 512-byte header, a parameter
//! section of groups and parameters, then frames of points (x, y, z, residual word) and
//! analog samples, stored as IEEE or DEC floats or as scaled 16-bit integers, little- or
//! big-endian.
//!
//! A sample is missing when its residual word is negative, a coordinate is not finite, or
//! all three coordinates are exactly zero.

use super::atomic::write_atomic;
use super::{IoError, LoadOptions, SaveOptions, read_bytes};
use crate::model::{LengthUnit, Provenance, Recording, SourceInfo};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

const BLOCK: usize = 512;
/// The residual's step in float files, mm: 0.5 mm steps reach 127.5 mm in the word's byte.
const RESIDUAL_STEP_MM: f64 = 0.5;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Processor {
    Intel,
    Dec,
    Mips,
}

impl Processor {
    fn from_byte(b: u8) -> Option<Self> {
        match b {
            84 => Some(Processor::Intel),
            85 => Some(Processor::Dec),
            86 => Some(Processor::Mips),
            _ => None,
        }
    }

    fn i16(self, b: &[u8]) -> i16 {
        let a = [b[0], b[1]];
        match self {
            Processor::Mips => i16::from_be_bytes(a),
            _ => i16::from_le_bytes(a),
        }
    }

    fn u16(self, b: &[u8]) -> u16 {
        self.i16(b) as u16
    }

    fn put_i16(self, v: i16) -> [u8; 2] {
        match self {
            Processor::Mips => v.to_be_bytes(),
            _ => v.to_le_bytes(),
        }
    }

    fn put_f32(self, v: f32) -> [u8; 4] {
        match self {
            Processor::Intel => v.to_le_bytes(),
            Processor::Mips => v.to_be_bytes(),
            Processor::Dec => ieee_to_dec(v),
        }
    }

    fn code(self) -> u8 {
        match self {
            Processor::Intel => 84,
            Processor::Dec => 85,
            Processor::Mips => 86,
        }
    }

    fn f32(self, b: &[u8]) -> f32 {
        let a = [b[0], b[1], b[2], b[3]];
        match self {
            Processor::Intel => f32::from_le_bytes(a),
            Processor::Mips => f32::from_be_bytes(a),
            Processor::Dec => dec_f32(a),
        }
    }
}

/// DEC (VAX F-floating) to IEEE: the two 16-bit halves are swapped, the exponent bias is
/// one higher and the hidden bit sits one place lower, so the IEEE value is 4 times too big.
fn dec_f32(b: [u8; 4]) -> f32 {
    let hi = u16::from_le_bytes([b[0], b[1]]) as u32;
    let lo = u16::from_le_bytes([b[2], b[3]]) as u32;
    if (hi >> 7) & 0xff == 0 {
        return 0.0;
    }
    f32::from_bits((hi << 16) | lo) / 4.0
}

/// IEEE to DEC (VAX F-floating), the inverse of [`dec_f32`].
fn ieee_to_dec(v: f32) -> [u8; 4] {
    if v == 0.0 || !v.is_finite() {
        return [0; 4];
    }
    let bits = (v * 4.0).to_bits();
    let hi = ((bits >> 16) as u16).to_le_bytes();
    let lo = ((bits & 0xffff) as u16).to_le_bytes();
    [hi[0], hi[1], lo[0], lo[1]]
}

/// One parameter's raw contents.
#[derive(Clone, Debug)]
struct Param {
    kind: i8,
    dims: Vec<usize>,
    data: Vec<u8>,
}

impl Param {
    fn ints(&self, p: Processor) -> Vec<i64> {
        match self.kind {
            1 => self.data.iter().map(|&b| b as i8 as i64).collect(),
            2 => self.data.chunks_exact(2).map(|c| p.i16(c) as i64).collect(),
            4 => self.data.chunks_exact(4).map(|c| p.f32(c) as i64).collect(),
            _ => vec![],
        }
    }

    fn floats(&self, p: Processor) -> Vec<f64> {
        match self.kind {
            1 => self.data.iter().map(|&b| b as f64).collect(),
            2 => self.data.chunks_exact(2).map(|c| p.i16(c) as f64).collect(),
            4 => self.data.chunks_exact(4).map(|c| p.f32(c) as f64).collect(),
            _ => vec![],
        }
    }

    /// An unsigned 16-bit count (C3D stores counts above 32767 as negative int16).
    fn u16_first(&self, p: Processor) -> Option<u64> {
        match self.kind {
            2 => self.data.get(..2).map(|c| p.u16(c) as u64),
            4 => self.floats(p).first().map(|v| v.max(0.0) as u64),
            1 => self.data.first().map(|&b| b as u64),
            _ => None,
        }
    }

    /// Strings of a char parameter: dims [width, count].
    fn strings(&self) -> Vec<String> {
        if self.kind != -1 {
            return vec![];
        }
        let text = |b: &[u8]| {
            String::from_utf8_lossy(b)
                .trim_matches(|c: char| c == '\0' || c.is_whitespace())
                .to_owned()
        };
        match self.dims.len() {
            0 | 1 => vec![text(&self.data)],
            _ => {
                let w = self.dims[0].max(1);
                self.data.chunks(w).map(text).collect()
            }
        }
    }
}

struct Params {
    map: HashMap<(String, String), Param>,
    processor: Processor,
}

impl Params {
    fn get(&self, group: &str, name: &str) -> Option<&Param> {
        self.map.get(&(group.to_owned(), name.to_owned()))
    }
}

fn parse_params(bytes: &[u8], start: usize, p: Processor, warnings: &mut Vec<String>) -> Params {
    let mut map = HashMap::new();
    let mut groups: HashMap<i8, String> = HashMap::new();
    let mut raw: Vec<(i8, String, Param)> = Vec::new();
    let mut pos = start + 4;
    let end = bytes.len();
    loop {
        if pos + 2 > end {
            break;
        }
        let name_len = (bytes[pos] as i8).unsigned_abs() as usize;
        let id = bytes[pos + 1] as i8;
        if name_len == 0 || id == 0 {
            break;
        }
        let name_end = pos + 2 + name_len;
        if name_end + 2 > end {
            warnings
                .push("the parameter section ends inside a parameter; the rest is ignored".into());
            break;
        }
        let name = String::from_utf8_lossy(&bytes[pos + 2..name_end]).to_ascii_uppercase();
        let offset_at = name_end;
        let offset = p.u16(&bytes[offset_at..offset_at + 2]) as usize;
        let mut q = offset_at + 2;
        if id < 0 {
            // Group ids are 1..=127; -128 has no positive twin.
            if let Some(gid) = id.checked_neg() {
                groups.insert(gid, name);
            }
        } else {
            let parsed = (|| {
                let kind = *bytes.get(q)? as i8;
                let ndims = *bytes.get(q + 1)? as usize;
                q += 2;
                let dims: Vec<usize> = bytes
                    .get(q..q + ndims)?
                    .iter()
                    .map(|&d| d as usize)
                    .collect();
                q += ndims;
                let elem = (kind as i64).unsigned_abs() as usize;
                if !matches!(kind, -1 | 1 | 2 | 4) {
                    return None;
                }
                let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d))?;
                let data = bytes.get(q..q.checked_add(n.checked_mul(elem)?)?)?.to_vec();
                Some(Param { kind, dims, data })
            })();
            match parsed {
                Some(param) => raw.push((id, name, param)),
                None => warnings.push(format!("parameter {name} is malformed and was skipped")),
            }
        }
        if offset == 0 {
            break;
        }
        pos = offset_at + offset;
    }
    for (id, name, param) in raw {
        if let Some(g) = groups.get(&id) {
            map.insert((g.clone(), name), param);
        }
    }
    Params { map, processor: p }
}

/// Reads a C3D file.
pub fn read(path: &Path, opts: &LoadOptions) -> Result<Recording, IoError> {
    let bytes = read_bytes(path)?;
    parse(&bytes, opts).map_err(|problem| IoError::format(path, problem))
}

/// Parses C3D bytes. Errors are plain descriptions; [`read`] adds the file name.
pub fn parse(bytes: &[u8], opts: &LoadOptions) -> Result<Recording, String> {
    if bytes.len() < BLOCK {
        return Err(format!(
            "not a C3D file: {} bytes, shorter than the 512-byte header",
            bytes.len()
        ));
    }
    if bytes[1] != 0x50 {
        return Err(format!(
            "not a C3D file: header byte 2 is 0x{:02x}, expected 0x50",
            bytes[1]
        ));
    }
    let mut warnings = Vec::new();
    let param_block = bytes[0] as usize;
    let param_start = param_block.saturating_sub(1) * BLOCK;
    let processor = if param_block >= 1 && param_start + 4 <= bytes.len() {
        Processor::from_byte(bytes[param_start + 3])
    } else {
        None
    };
    let processor = processor.unwrap_or_else(|| {
        warnings.push("no processor type in the parameter section; assuming Intel".into());
        Processor::Intel
    });
    let params = if param_block >= 1 && param_start + 4 <= bytes.len() {
        parse_params(bytes, param_start, processor, &mut warnings)
    } else {
        Params {
            map: HashMap::new(),
            processor,
        }
    };
    if params.map.is_empty() {
        warnings.push(
            "the file has no parameters: marker labels and units are unknown (mm assumed)".into(),
        );
    }
    let p = params.processor;
    let hw = |i: usize| p.u16(&bytes[2 * (i - 1)..2 * i]);
    let hf = |i: usize| p.f32(&bytes[2 * (i - 1)..2 * (i - 1) + 4]);

    let points = params
        .get("POINT", "USED")
        .and_then(|x| x.u16_first(p))
        .map(|v| v as usize)
        .unwrap_or(hw(2) as usize);
    let header_scale = hf(7) as f64;
    let scale = params
        .get("POINT", "SCALE")
        .and_then(|x| x.floats(p).first().copied())
        .unwrap_or(header_scale);
    let rate_hz = match opts.rate_hz {
        Some(r) => r,
        None => params
            .get("POINT", "RATE")
            .and_then(|x| x.floats(p).first().copied())
            .filter(|r| *r > 0.0)
            .unwrap_or(hf(11) as f64),
    };
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(format!(
            "the frame rate {rate_hz} is not a positive number; give one with --rate-hz"
        ));
    }
    let data_start_block = params
        .get("POINT", "DATA_START")
        .and_then(|x| x.u16_first(p))
        .map(|v| v as usize)
        .filter(|&v| v > 0) // OptiTrack writes 0 here; the header has the value
        .unwrap_or(hw(9) as usize);
    if data_start_block == 0 {
        return Err("the data start block is 0".into());
    }
    let data_start = (data_start_block - 1) * BLOCK;
    let analog_per_frame = hw(3) as usize;
    let is_float = scale < 0.0;
    let point_bytes = if is_float { 16 } else { 8 };
    let frame_bytes = points * point_bytes + analog_per_frame * if is_float { 4 } else { 2 };

    // Frame count: the 32-bit TRIAL fields for long files, else the header's 16-bit range.
    let header_first = hw(4) as i64;
    let header_last = hw(5) as i64;
    let mut first_frame = header_first;
    let mut frames = (header_last - header_first + 1).max(0) as usize;
    if let (Some(s), Some(e)) = (
        params.get("TRIAL", "ACTUAL_START_FIELD"),
        params.get("TRIAL", "ACTUAL_END_FIELD"),
    ) {
        let u32_of = |x: &Param| {
            let v = x.ints(p);
            match v.as_slice() {
                [lo, hi, ..] => Some((*lo as u16 as u64) | ((*hi as u16 as u64) << 16)),
                [lo] => Some(*lo as u16 as u64),
                [] => None,
            }
        };
        if let (Some(s), Some(e)) = (u32_of(s), u32_of(e))
            && e >= s
            && (e - s + 1) as usize > frames
        {
            first_frame = s as i64;
            frames = (e - s + 1) as usize;
        }
    }
    if let Some(lf) = params
        .get("POINT", "LONG_FRAMES")
        .and_then(|x| x.floats(p).first().copied())
        && lf as usize > frames
    {
        frames = lf as usize;
    }
    match bytes
        .len()
        .saturating_sub(data_start)
        .checked_div(frame_bytes)
    {
        None => frames = 0,
        Some(available) if available < frames => {
            warnings.push(format!(
                "the header announces {frames} frames but the file holds only {available}; the file is truncated"
            ));
            frames = available;
        }
        Some(_) => {}
    }

    let mut labels: Vec<String> = Vec::new();
    for name in [
        "LABELS", "LABELS2", "LABELS3", "LABELS4", "LABELS5", "LABELS6",
    ] {
        if let Some(l) = params.get("POINT", name) {
            labels.extend(l.strings());
        }
    }
    labels.truncate(points);
    for i in labels.len()..points {
        labels.push(format!("M{}", i + 1));
    }
    for l in labels.iter_mut() {
        if l.is_empty() {
            *l = "unnamed".into();
        }
    }

    // Plug-in Gait and similar models store computed angles, forces, moments and powers as
    // points; their labels are listed in these POINT parameters.
    let mut derived = Vec::new();
    for group in [
        "ANGLES",
        "FORCES",
        "MOMENTS",
        "POWERS",
        "SCALARS",
        "REACTIONS",
    ] {
        if let Some(list) = params.get("POINT", group) {
            for name in list.strings() {
                if let Some(i) = labels.iter().position(|l| !name.is_empty() && *l == name)
                    && !derived.contains(&crate::model::MarkerIndex(i))
                {
                    derived.push(crate::model::MarkerIndex(i));
                }
            }
        }
    }
    derived.sort();
    if !derived.is_empty() {
        warnings.push(format!(
            "{} of the {points} points are model outputs (angles, forces, moments, powers), not markers",
            derived.len()
        ));
    }

    let units = match opts.units {
        Some(u) => u,
        None => match params
            .get("POINT", "UNITS")
            .and_then(|u| u.strings().into_iter().next())
        {
            Some(text) => LengthUnit::parse(&text).unwrap_or_else(|| {
                warnings.push(format!("unknown POINT:UNITS \"{text}\"; assuming mm"));
                LengthUnit::Millimetres
            }),
            None => LengthUnit::Millimetres,
        },
    };
    let to_mm = units.mm_per_unit();

    let mut source = SourceInfo::new("c3d", units);
    source.first_frame = first_frame;
    source.derived_points = derived;
    let mut rec =
        Recording::new_missing(rate_hz, labels, frames, source).map_err(|e| e.to_string())?;
    let abs_scale = scale.abs();
    for f in 0..frames {
        let base = data_start + f * frame_bytes;
        for m in 0..points {
            let o = base + m * point_bytes;
            let (xyz, residual_word) = if is_float {
                let x = p.f32(&bytes[o..]) as f64;
                let y = p.f32(&bytes[o + 4..]) as f64;
                let z = p.f32(&bytes[o + 8..]) as f64;
                let w = p.f32(&bytes[o + 12..]);
                ([x, y, z], if w.is_finite() { w as i32 } else { -1 })
            } else {
                let x = p.i16(&bytes[o..]) as f64 * abs_scale;
                let y = p.i16(&bytes[o + 2..]) as f64 * abs_scale;
                let z = p.i16(&bytes[o + 4..]) as f64 * abs_scale;
                ([x, y, z], p.i16(&bytes[o + 6..]) as i32)
            };
            let invalid =
                residual_word < 0 || xyz.iter().any(|v| !v.is_finite()) || xyz == [0.0, 0.0, 0.0];
            if !invalid {
                let mm = xyz.map(|v| (v * to_mm) as f32);
                rec.set(f, crate::model::MarkerIndex(m), mm, Provenance::MEASURED);
            }
        }
    }
    rec.source.warnings = warnings;
    Ok(rec)
}

// ---------------------------------------------------------------------------------------------
// Writing

struct ParamWriter {
    buf: Vec<u8>,
    p: Processor,
}

impl ParamWriter {
    fn item_header(&mut self, name: &str, id: i8) -> usize {
        self.buf.push(name.len() as u8);
        self.buf.push(id as u8);
        self.buf.extend_from_slice(name.as_bytes());
        let at = self.buf.len();
        self.buf.extend_from_slice(&[0, 0]);
        at
    }

    fn finish_item(&mut self, offset_at: usize) {
        let offset = (self.buf.len() - offset_at) as u16 as i16;
        let bytes = self.p.put_i16(offset);
        self.buf[offset_at..offset_at + 2].copy_from_slice(&bytes);
    }

    fn group(&mut self, name: &str, id: i8) {
        let at = self.item_header(name, -id);
        self.buf.push(0); // no description
        self.finish_item(at);
    }

    fn param(&mut self, group: i8, name: &str, kind: i8, dims: &[usize], data: &[u8]) {
        let at = self.item_header(name, group);
        self.buf.push(kind as u8);
        self.buf.push(dims.len() as u8);
        for &d in dims {
            self.buf.push(d as u8);
        }
        self.buf.extend_from_slice(data);
        self.buf.push(0);
        self.finish_item(at);
    }

    fn i16s(&mut self, group: i8, name: &str, values: &[i16]) {
        let data: Vec<u8> = values.iter().flat_map(|&v| self.p.put_i16(v)).collect();
        let dims = if values.len() == 1 {
            vec![]
        } else {
            vec![values.len()]
        };
        self.param(group, name, 2, &dims, &data);
    }

    fn f32s(&mut self, group: i8, name: &str, values: &[f32]) {
        let data: Vec<u8> = values.iter().flat_map(|&v| self.p.put_f32(v)).collect();
        let dims = if values.len() == 1 {
            vec![]
        } else {
            vec![values.len()]
        };
        self.param(group, name, 4, &dims, &data);
    }

    fn text(&mut self, group: i8, name: &str, value: &str) {
        self.param(group, name, -1, &[value.len()], value.as_bytes());
    }

    fn texts(&mut self, group: i8, name: &str, values: &[String], width: usize) {
        let mut data = Vec::with_capacity(width * values.len());
        for v in values {
            let mut b: Vec<u8> = v.bytes().take(width).collect();
            b.resize(width, b' ');
            data.extend(b);
        }
        self.param(group, name, -1, &[width, values.len()], &data);
    }
}

/// Writes a C3D file (Intel, float format) atomically.
pub fn write(rec: &Recording, path: &Path, opts: &SaveOptions) -> Result<(), IoError> {
    let bytes = encode(rec, opts.units).map_err(|p| IoError::format(path, p))?;
    write_atomic(path, opts.backup, |w: &mut dyn Write| w.write_all(&bytes))
}

/// How a written file stores its numbers. mocapfix writes Intel floats; the others exist so
/// that the reader's DEC, MIPS and integer paths are tested against the writer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Storage {
    IntelFloat,
    DecFloat,
    MipsFloat,
    /// Scaled 16-bit integers, Intel byte order.
    IntelInteger,
}

/// Encodes a recording as C3D bytes (Intel floats; coordinates in `units`).
///
/// Residual words: measured samples 1, filled or replaced samples 0 (C3D's "interpolated"),
/// missing samples -1 with zero coordinates.
pub fn encode(rec: &Recording, units: LengthUnit) -> Result<Vec<u8>, String> {
    encode_as(rec, units, Storage::IntelFloat)
}

pub fn encode_as(rec: &Recording, units: LengthUnit, storage: Storage) -> Result<Vec<u8>, String> {
    let points = rec.markers();
    if points > 255 * 6 || points > i16::MAX as usize {
        return Err(format!(
            "{points} markers are more than a C3D file can label"
        ));
    }
    let frames = rec.frames();
    if frames > u32::MAX as usize {
        return Err(format!(
            "{frames} frames are more than a C3D file can count"
        ));
    }
    let p = match storage {
        Storage::IntelFloat | Storage::IntelInteger => Processor::Intel,
        Storage::DecFloat => Processor::Dec,
        Storage::MipsFloat => Processor::Mips,
    };
    let per_unit = 1.0 / units.mm_per_unit();
    let rate = rec.rate_hz() as f32;
    // Float files carry a negative scale (its size scales the residual); integer files scale
    // the coordinates so that the largest fits into 16 bits.
    let scale: f32 = match storage {
        Storage::IntelInteger => {
            let max = rec
                .positions_mm()
                .iter()
                .flat_map(|p| p.iter())
                .filter(|v| v.is_finite())
                .fold(0.0f64, |m, &v| m.max((v as f64 * per_unit).abs()));
            if max > 0.0 {
                (max / 32000.0) as f32
            } else {
                1.0
            }
        }
        _ => -(RESIDUAL_STEP_MM * per_unit) as f32,
    };

    let build = |data_start_block: u16| {
        let mut w = ParamWriter { buf: Vec::new(), p };
        w.group("POINT", 1);
        w.i16s(1, "USED", &[points as u16 as i16]);
        w.f32s(1, "SCALE", &[scale]);
        w.f32s(1, "RATE", &[rate]);
        w.i16s(1, "DATA_START", &[data_start_block as i16]);
        w.i16s(1, "FRAMES", &[frames.min(65535) as u16 as i16]);
        w.f32s(1, "LONG_FRAMES", &[frames as f32]);
        w.text(1, "UNITS", units.symbol());
        let width = rec
            .labels()
            .iter()
            .map(|l| l.len())
            .max()
            .unwrap_or(1)
            .clamp(1, 255);
        let chunks: Vec<&[String]> = rec.labels().chunks(255).collect();
        for (i, chunk) in chunks.iter().enumerate() {
            let name = if i == 0 {
                "LABELS".to_owned()
            } else {
                format!("LABELS{}", i + 1)
            };
            w.texts(1, &name, chunk, width);
            let desc = if i == 0 {
                "DESCRIPTIONS".to_owned()
            } else {
                format!("DESCRIPTIONS{}", i + 1)
            };
            w.texts(1, &desc, &vec![String::new(); chunk.len()], 1);
        }
        w.group("ANALOG", 2);
        w.i16s(2, "USED", &[0]);
        w.f32s(2, "RATE", &[rate]);
        w.group("TRIAL", 3);
        let f = frames as u32;
        w.i16s(3, "ACTUAL_START_FIELD", &[1, 0]);
        w.i16s(
            3,
            "ACTUAL_END_FIELD",
            &[(f & 0xffff) as u16 as i16, (f >> 16) as u16 as i16],
        );
        w.group("MANUFACTURER", 4);
        w.text(4, "COMPANY", "mocapfix");
        w.text(
            4,
            "SOFTWARE",
            concat!("mocapfix ", env!("CARGO_PKG_VERSION")),
        );
        w.buf
    };
    // The parameter section's size depends only on counts, not on the data start value.
    let param_len = 4 + build(0).len() + 1;
    let param_blocks = param_len.div_ceil(BLOCK);
    if param_blocks > 255 {
        return Err("the marker labels do not fit into a C3D parameter section".into());
    }
    let data_start_block = 2 + param_blocks as u16;
    let params = build(data_start_block);

    let point_bytes = if storage == Storage::IntelInteger {
        8
    } else {
        16
    };
    let mut out =
        Vec::with_capacity((data_start_block as usize - 1) * BLOCK + frames * points * point_bytes);
    // Header block.
    let mut header = [0u8; BLOCK];
    let put16 = |h: &mut [u8; BLOCK], word: usize, v: u16| {
        h[2 * (word - 1)..2 * word].copy_from_slice(&p.put_i16(v as i16));
    };
    header[0] = 2;
    header[1] = 0x50;
    put16(&mut header, 2, points as u16);
    put16(&mut header, 3, 0);
    put16(&mut header, 4, 1);
    put16(&mut header, 5, frames.min(65535) as u16);
    put16(&mut header, 6, 0);
    header[12..16].copy_from_slice(&p.put_f32(scale));
    put16(&mut header, 9, data_start_block);
    put16(&mut header, 10, 1);
    header[20..24].copy_from_slice(&p.put_f32(rate));
    out.extend_from_slice(&header);
    // Parameter section.
    let mut section = vec![0x01, 0x50, param_blocks as u8, p.code()];
    section.extend_from_slice(&params);
    section.resize(param_blocks * BLOCK, 0);
    out.extend_from_slice(&section);
    // Data.
    // The residual word's low byte times |POINT:SCALE| is the residual in the file's units:
    // measured samples say one step, fills their expected error (at least one step, at most
    // 255), fills without one 0 (interpolated, as Vicon and QTM write them).
    let residual_step = match storage {
        Storage::IntelInteger => scale as f64,
        _ => RESIDUAL_STEP_MM * per_unit,
    };
    let expected = rec.expected_errors_mm();
    let markers = rec.markers();
    for f in 0..frames {
        let pos = rec.frame_mm(f);
        let prov = rec.frame_provenance(f);
        for (k, (xyz, pr)) in pos.iter().zip(prov).enumerate() {
            let (xyz, residual) = if pr.has_value() {
                let e = expected
                    .map(|e| e[f * markers + k])
                    .filter(|e| e.is_finite() && !pr.is_measured());
                let r = match e {
                    _ if pr.is_measured() => 1i16,
                    Some(e) => (e as f64 * per_unit / residual_step)
                        .round()
                        .clamp(1.0, 255.0) as i16,
                    None => 0,
                };
                (xyz.map(|v| v as f64 * per_unit), r)
            } else {
                ([0.0f64; 3], -1i16)
            };
            if storage == Storage::IntelInteger {
                for v in xyz {
                    let q = (v / scale as f64).round().clamp(-32767.0, 32767.0) as i16;
                    out.extend_from_slice(&p.put_i16(q));
                }
                out.extend_from_slice(&p.put_i16(residual));
            } else {
                for v in xyz {
                    out.extend_from_slice(&p.put_f32(v as f32));
                }
                out.extend_from_slice(&p.put_f32(residual as f32));
            }
        }
    }
    let pad = out.len().div_ceil(BLOCK) * BLOCK - out.len();
    out.resize(out.len() + pad, 0);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{FillMethod, MarkerIndex};

    fn sample() -> Recording {
        let labels: Vec<String> = (0..3).map(|i| format!("mk{i}")).collect();
        let mut pos = Vec::new();
        for f in 0..5 {
            for m in 0..3 {
                pos.push([f as f32 * 10.0 + m as f32, 100.0 + m as f32, 1000.5]);
            }
        }
        pos[4] = [f32::NAN; 3];
        let mut r = Recording::from_positions_mm(
            480.0,
            labels,
            pos,
            SourceInfo::new("t", LengthUnit::Millimetres),
        )
        .unwrap();
        r.set(
            2,
            MarkerIndex(2),
            [1.0, 2.0, 3.0],
            Provenance::filled(FillMethod::Spline),
        );
        r
    }

    #[test]
    fn round_trip_every_storage_and_unit() {
        let r = sample();
        let storages = [
            Storage::IntelFloat,
            Storage::DecFloat,
            Storage::MipsFloat,
            Storage::IntelInteger,
        ];
        for storage in storages {
            for units in [LengthUnit::Millimetres, LengthUnit::Metres] {
                let bytes = encode_as(&r, units, storage).unwrap();
                let back = parse(&bytes, &LoadOptions::default()).unwrap();
                let what = format!("{storage:?} in {units}");
                assert!(
                    back.source.warnings.is_empty(),
                    "{what}: {:?}",
                    back.source.warnings
                );
                assert_eq!(back.source.units, units, "{what}");
                assert_eq!(back.frames(), 5, "{what}");
                assert_eq!(back.labels(), r.labels(), "{what}");
                assert_eq!(back.rate_hz(), 480.0, "{what}");
                // Integers resolve 1/32000 of the largest coordinate (1000.5 mm here).
                let tolerance = if storage == Storage::IntelInteger {
                    0.02
                } else {
                    1e-3
                };
                for f in 0..5 {
                    for m in 0..3 {
                        let (a, b) = (
                            r.position_mm(f, MarkerIndex(m)),
                            back.position_mm(f, MarkerIndex(m)),
                        );
                        match (a, b) {
                            (Some(a), Some(b)) => {
                                for k in 0..3 {
                                    assert!((a[k] - b[k]).abs() < tolerance, "{what}: {a:?} {b:?}");
                                }
                            }
                            (None, None) => {}
                            _ => panic!("{what}: validity differs at {f},{m}"),
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn residuals_carry_the_expected_error_of_fills() {
        let mut r = sample();
        let (frames, markers) = (r.frames(), r.markers());
        let mut e = vec![f32::NAN; frames * markers];
        e[2 * markers + 2] = 7.3; // the spline fill at frame 2, marker 3
        r.set_expected_errors_mm(Some(e)).unwrap();
        // The residual word of frame f, point k (floats: 16 bytes a point; integers: 8).
        let residual = |bytes: &[u8], f: usize, k: usize, float: bool| -> f64 {
            let start = (u16::from_le_bytes([bytes[16], bytes[17]]) as usize - 1) * BLOCK;
            let size = if float { 16 } else { 8 };
            let o = start + (f * markers + k) * size + size / 4 * 3;
            if float {
                f32::from_le_bytes(bytes[o..o + 4].try_into().unwrap()) as f64
            } else {
                i16::from_le_bytes([bytes[o], bytes[o + 1]]) as f64
            }
        };
        for (units, storage) in [
            (LengthUnit::Millimetres, Storage::IntelFloat),
            (LengthUnit::Metres, Storage::IntelFloat),
            (LengthUnit::Millimetres, Storage::IntelInteger),
        ] {
            let bytes = encode_as(&r, units, storage).unwrap();
            let float = storage == Storage::IntelFloat;
            let back = parse(&bytes, &LoadOptions::default()).unwrap();
            // |SCALE| in mm: the residual's step.
            let step_mm = if float {
                RESIDUAL_STEP_MM
            } else {
                let max = r.positions_mm().iter().flatten().filter(|v| v.is_finite());
                max.fold(0.0f64, |m, &v| m.max(v.abs() as f64)) / 32000.0
            };
            // The fill: its expected error in steps; a measured sample one step, the
            // missing one -1.
            let fill = residual(&bytes, 2, 2, float) * step_mm;
            assert!(
                (fill - 7.3).abs() <= step_mm / 2.0 + 1e-4,
                "{units:?} {storage:?}: {fill}"
            );
            assert_eq!(residual(&bytes, 0, 0, float), 1.0);
            assert_eq!(residual(&bytes, 1, 1, float), -1.0);
            // Positions unchanged by the residuals.
            assert_eq!(
                back.position_mm(2, MarkerIndex(2)).map(|p| p[0].round()),
                Some(1.0)
            );
        }
    }

    #[test]
    fn group_id_minus_128_is_not_an_overflow() {
        // Found by fuzzing: a group id of -128 has no positive twin.
        let mut b = encode(&sample(), LengthUnit::Millimetres).unwrap();
        b[512 + 4 + 1] = 0x80;
        let _ = parse(&b, &LoadOptions::default());
    }

    #[test]
    fn dec_round_trip() {
        for v in [1.0f32, -1.0, 0.5, 1234.5678, -0.001, 3.0e5] {
            assert_eq!(dec_f32(ieee_to_dec(v)), v);
        }
    }

    #[test]
    fn dec_floats_decode() {
        // 1.0 in VAX F-floating: exponent 129, mantissa 0 -> bytes 0x80 0x40 0x00 0x00.
        assert_eq!(dec_f32([0x80, 0x40, 0, 0]), 1.0);
        assert_eq!(dec_f32([0x80, 0xc0, 0, 0]), -1.0);
        assert_eq!(dec_f32([0, 0, 0, 0]), 0.0);
    }

    #[test]
    fn a_file_with_no_readable_frame_is_an_error_and_a_partial_one_reads_what_is_there() {
        let full = encode(&sample(), LengthUnit::Millimetres).unwrap();
        // Frames of three float points (x, y, z, residual: 4 bytes each) from the data
        // start block (header word 9).
        let frame_bytes = 3 * 4 * 4;
        let data_start = (u16::from_le_bytes([full[16], full[17]]) as usize - 1) * 512;
        let dir = tempfile::tempdir().unwrap();
        let cut = |keep: usize, name: &str| {
            let path = dir.path().join(name);
            std::fs::write(&path, &full[..keep]).unwrap();
            (crate::io::load(&path, &LoadOptions::default()), path)
        };
        let (none, path) = cut(data_start + frame_bytes / 2, "none.c3d");
        let msg = none.expect_err("no frame read must fail").to_string();
        assert!(msg.contains(&path.display().to_string()), "{msg}");
        assert!(msg.contains("no frame could be read"), "{msg}");
        assert!(msg.contains("truncated"), "{msg}");
        let (two, _) = cut(data_start + 2 * frame_bytes + 5, "two.c3d");
        let two = two.expect("a partly readable file reads");
        assert_eq!(two.frames(), 2);
        assert!(
            two.source.warnings.iter().any(|w| w.contains("truncated")),
            "{:?}",
            two.source.warnings
        );
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        assert!(parse(b"hello", &LoadOptions::default()).is_err());
        let mut b = encode(&sample(), LengthUnit::Millimetres).unwrap();
        b[1] = 0;
        assert!(parse(&b, &LoadOptions::default()).is_err());
        // Every truncation of a valid file reads or fails cleanly.
        let full = encode(&sample(), LengthUnit::Millimetres).unwrap();
        for n in (0..full.len()).step_by(7) {
            let _ = parse(&full[..n], &LoadOptions::default());
        }
        // Random bytes after a valid header byte pair.
        let mut x: u32 = 12345;
        for _ in 0..200 {
            let mut junk = full.clone();
            for _ in 0..64 {
                x = x.wrapping_mul(1664525).wrapping_add(1013904223);
                let i = (x as usize >> 8) % junk.len();
                junk[i] = (x >> 24) as u8;
            }
            let _ = parse(&junk, &LoadOptions::default());
        }
    }
}
