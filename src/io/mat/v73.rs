//! MAT v7.3 files (HDF5 with MATLAB's conventions), read through the pure-Rust `hdf5-pure`.
//!
//! Each variable is a dataset or group of the root carrying a `MATLAB_class` attribute. Arrays
//! are stored with their dims reversed (HDF5 is row-major, MATLAB column-major), so the element
//! order is MATLAB's. Empty arrays carry `MATLAB_empty` and hold their dims as data. Text is
//! uint16 (UTF-16 code units). Cells, and the fields of struct arrays, are datasets of object
//! references into the hidden `#refs#` group. A sparse matrix is a group with `data`, `ir`
//! and `jc` and its row count in `MATLAB_sparse`.
//!
//! Reading only: writing v7.3 is not supported, so a correction stored into a v7.3 dataset goes
//! into a v7 file beside it (see `eeglab::SetFile::write`). Opaque objects (MATLAB `string`,
//! `table`, ...) and function handles are refused with a message naming them.

use super::array::{Array, Class, Data, Kind, MiType};
use super::{MatError, MatFile, Variable, Version};
use hdf5_pure::{AttrValue, Dataset, File, Group, Object};
use std::collections::HashMap;

/// Nesting deeper than this is refused.
const MAX_DEPTH: usize = 64;

fn h5(ctx: &str, e: hdf5_pure::Error) -> MatError {
    MatError::corrupt(ctx, format!("HDF5: {e}"))
}

fn text_attr(attrs: &HashMap<String, AttrValue>, key: &str) -> Option<String> {
    match attrs.get(key)? {
        AttrValue::String(s) | AttrValue::AsciiString(s) => Some(s.clone()),
        AttrValue::StringSized { value, .. } | AttrValue::AsciiStringSized { value, .. } => {
            Some(value.clone())
        }
        _ => None,
    }
}

fn int_attr(attrs: &HashMap<String, AttrValue>, key: &str) -> Option<i64> {
    Some(match attrs.get(key)? {
        AttrValue::U8(v) => *v as i64,
        AttrValue::U16(v) => *v as i64,
        AttrValue::U32(v) => *v as i64,
        AttrValue::U64(v) => *v as i64,
        AttrValue::I8(v) => *v as i64,
        AttrValue::I16(v) => *v as i64,
        AttrValue::I32(v) => *v as i64,
        AttrValue::I64(v) => *v,
        AttrValue::F64(v) => *v as i64,
        _ => return None,
    })
}

fn class_of(name: &str) -> Option<Class> {
    Some(match name {
        "double" => Class::Double,
        "single" => Class::Single,
        "int8" => Class::Int8,
        "uint8" | "logical" => Class::UInt8,
        "int16" => Class::Int16,
        "uint16" => Class::UInt16,
        "int32" => Class::Int32,
        "uint32" => Class::UInt32,
        "int64" => Class::Int64,
        "uint64" => Class::UInt64,
        "char" => Class::Char,
        "cell" => Class::Cell,
        "struct" => Class::Struct,
        _ => return None,
    })
}

pub(crate) fn parse(bytes: Vec<u8>) -> Result<MatFile, MatError> {
    let mut header = [0u8; 128];
    let n = bytes.len().min(128);
    header[..n].copy_from_slice(&bytes[..n]);
    let file = File::from_bytes(bytes).map_err(|e| h5("the file", e))?;
    let root = file.root();
    let mut vars = Vec::new();
    let mut names: Vec<(String, bool)> = Vec::new();
    for d in root.datasets().map_err(|e| h5("the root group", e))? {
        names.push((d, true));
    }
    for g in root.groups().map_err(|e| h5("the root group", e))? {
        names.push((g, false));
    }
    names.retain(|(n, _)| !n.starts_with('#'));
    names.sort();
    for (name, is_dataset) in names {
        let ctx = format!("variable \"{name}\"");
        let mut array = if is_dataset {
            let ds = root.dataset(&name).map_err(|e| h5(&ctx, e))?;
            from_dataset(&ds, &ctx, 0)?
        } else {
            let g = root.group(&name).map_err(|e| h5(&ctx, e))?;
            from_group(&g, &ctx, 0)?
        };
        array.name = name;
        vars.push(Variable::new(array));
    }
    Ok(MatFile {
        header,
        endian: super::Endian::Little,
        version: Version::V73,
        vars,
    })
}

fn dims_of(shape: &[u64]) -> Vec<usize> {
    let mut d: Vec<usize> = shape.iter().rev().map(|&x| x as usize).collect();
    while d.len() < 2 {
        d.push(1);
    }
    d
}

fn array(class: Class, dims: Vec<usize>, kind: Kind, logical: bool) -> Array {
    Array {
        name: String::new(),
        flags: class as u32 | if logical { 0x0200 } else { 0 },
        nzmax: 0,
        dims,
        kind,
        zero_byte_empty: false,
    }
}

fn empty_of(class: Class, dims: Vec<usize>, logical: bool) -> Array {
    let kind = match class {
        Class::Char => Kind::Char {
            data: Data::from_u16(&[]),
        },
        Class::Cell => Kind::Cell(Vec::new()),
        Class::Struct => Kind::Struct {
            field_name_len: 0,
            fields: Vec::new(),
            values: Vec::new(),
        },
        c => Kind::Numeric {
            real: Data {
                mi: c.mi_type().unwrap_or(MiType::Double),
                le_bytes: bytes::Bytes::new(),
            },
            imag: None,
        },
    };
    array(class, dims, kind, logical)
}

fn from_dataset(ds: &Dataset, ctx: &str, depth: usize) -> Result<Array, MatError> {
    if depth > MAX_DEPTH {
        return Err(MatError::corrupt(ctx, "arrays nested too deeply"));
    }
    let attrs = ds.attrs().map_err(|e| h5(ctx, e))?;
    let class_name = text_attr(&attrs, "MATLAB_class").unwrap_or_else(|| "double".into());
    if class_name == "canonical empty" {
        return Ok(Array::empty(""));
    }
    let logical = class_name == "logical";
    let class = class_of(&class_name).ok_or_else(|| {
        MatError::Unsupported(format!(
            "{ctx}: MATLAB class \"{class_name}\" in a v7.3 file is not supported"
        ))
    })?;
    let shape = ds.shape().map_err(|e| h5(ctx, e))?;
    if int_attr(&attrs, "MATLAB_empty").unwrap_or(0) != 0 {
        // The data holds the dims of the empty array.
        let dims: Vec<usize> = ds
            .read_u64()
            .map_err(|e| h5(ctx, e))?
            .iter()
            .map(|&d| d as usize)
            .collect();
        let dims = if dims.len() >= 2 { dims } else { vec![0, 0] };
        return Ok(empty_of(class, dims, logical));
    }
    let dims = dims_of(&shape);
    let err = |e| h5(ctx, e);
    let kind = match class {
        Class::Cell => {
            let objects = ds.dereference().map_err(err)?;
            let mut cells = Vec::with_capacity(objects.len());
            for (i, o) in objects.iter().enumerate() {
                cells.push(from_object(o, &format!("{ctx}{{{}}}", i + 1), depth + 1)?);
            }
            Kind::Cell(cells)
        }
        Class::Char => Kind::Char {
            data: Data::from_u16(&ds.read_u16().map_err(err)?),
        },
        Class::Double => numeric(Data::from_f64(&ds.read_f64().map_err(err)?)),
        Class::Single => numeric(Data::from_f32(&ds.read_f32().map_err(err)?)),
        Class::Int8 => numeric(le(
            MiType::Int8,
            ds.read_i8().map_err(err)?.iter().map(|v| v.to_le_bytes()),
        )),
        Class::UInt8 => numeric(Data::from_u8(&ds.read_u8().map_err(err)?)),
        Class::Int16 => numeric(le(
            MiType::Int16,
            ds.read_i16().map_err(err)?.iter().map(|v| v.to_le_bytes()),
        )),
        Class::UInt16 => numeric(Data::from_u16(&ds.read_u16().map_err(err)?)),
        Class::Int32 => numeric(Data::from_i32(&ds.read_i32().map_err(err)?)),
        Class::UInt32 => numeric(Data::from_u32(&ds.read_u32().map_err(err)?)),
        Class::Int64 => numeric(le(
            MiType::Int64,
            ds.read_i64().map_err(err)?.iter().map(|v| v.to_le_bytes()),
        )),
        Class::UInt64 => numeric(le(
            MiType::UInt64,
            ds.read_u64().map_err(err)?.iter().map(|v| v.to_le_bytes()),
        )),
        Class::Struct => {
            return Err(MatError::corrupt(ctx, "a struct stored as a dataset"));
        }
        other => {
            return Err(MatError::Unsupported(format!(
                "{ctx}: {} in a v7.3 file",
                other.name()
            )));
        }
    };
    let numel: usize = dims.iter().product();
    let count = match &kind {
        Kind::Numeric { real, .. } => real.len(),
        Kind::Char { data } => data.len(),
        Kind::Cell(c) => c.len(),
        _ => numel,
    };
    if count != numel {
        return Err(MatError::corrupt(
            ctx,
            format!(
                "{count} values for a {} array",
                super::array::dims_text(&dims)
            ),
        ));
    }
    Ok(array(class, dims, kind, logical))
}

fn numeric(real: Data) -> Kind {
    Kind::Numeric { real, imag: None }
}

fn le<const N: usize>(mi: MiType, values: impl Iterator<Item = [u8; N]>) -> Data {
    Data {
        mi,
        le_bytes: bytes::Bytes::from(values.flatten().collect::<Vec<u8>>()),
    }
}

fn from_object(o: &Object, ctx: &str, depth: usize) -> Result<Array, MatError> {
    match o {
        Object::Dataset(ds) => from_dataset(ds, ctx, depth),
        Object::Group(g) => from_group(g, ctx, depth),
        _ => Err(MatError::Unsupported(format!(
            "{ctx}: a reference to an unknown kind of object"
        ))),
    }
}

fn from_group(g: &Group, ctx: &str, depth: usize) -> Result<Array, MatError> {
    if depth > MAX_DEPTH {
        return Err(MatError::corrupt(ctx, "arrays nested too deeply"));
    }
    let attrs = g.attrs().map_err(|e| h5(ctx, e))?;
    let class_name = text_attr(&attrs, "MATLAB_class").unwrap_or_else(|| "struct".into());
    if let Some(rows) = int_attr(&attrs, "MATLAB_sparse") {
        if !(0..=i32::MAX as i64).contains(&rows) {
            return Err(MatError::corrupt(
                ctx,
                format!("a sparse matrix of {rows} rows"),
            ));
        }
        return sparse(g, rows as usize, &class_name, ctx);
    }
    if class_name != "struct" {
        return Err(MatError::Unsupported(format!(
            "{ctx}: MATLAB class \"{class_name}\" in a v7.3 file is not supported"
        )));
    }
    // Field order: MATLAB_fields where it can be read, else the members' order.
    let mut fields: Vec<String> = match attrs.get("MATLAB_fields") {
        Some(AttrValue::VarLenAsciiCharArray(v)) | Some(AttrValue::StringArray(v)) => v.clone(),
        _ => Vec::new(),
    };
    let datasets = g.datasets().map_err(|e| h5(ctx, e))?;
    let groups = g.groups().map_err(|e| h5(ctx, e))?;
    if fields.is_empty() {
        fields = datasets.iter().chain(groups.iter()).cloned().collect();
        fields.sort();
    }
    // A struct array stores each field as a dataset of references, one per element.
    let is_array = !datasets.is_empty()
        && datasets.iter().all(|d| {
            g.dataset(d)
                .ok()
                .and_then(|ds| ds.attrs().ok())
                .is_some_and(|a| text_attr(&a, "MATLAB_class").is_none())
        })
        && groups.is_empty();
    if is_array {
        let mut columns: Vec<Vec<Array>> = Vec::new();
        let mut dims = vec![1, 1];
        for f in &fields {
            let ds = g.dataset(f).map_err(|e| h5(ctx, e))?;
            dims = dims_of(&ds.shape().map_err(|e| h5(ctx, e))?);
            let objects = ds.dereference().map_err(|e| h5(ctx, e))?;
            let mut col = Vec::with_capacity(objects.len());
            for (i, o) in objects.iter().enumerate() {
                col.push(from_object(o, &format!("{ctx}({}).{f}", i + 1), depth + 1)?);
            }
            columns.push(col);
        }
        let n: usize = dims.iter().product();
        if columns.iter().any(|c| c.len() != n) {
            return Err(MatError::corrupt(
                ctx,
                "struct array fields of different sizes",
            ));
        }
        let mut values = Vec::with_capacity(n * fields.len());
        for i in 0..n {
            for col in &columns {
                values.push(col[i].clone());
            }
        }
        return Ok(Array::struct_array("", dims, fields, values));
    }
    let mut values = Vec::with_capacity(fields.len());
    for f in &fields {
        let sub = format!("{ctx}.{f}");
        let v = if datasets.contains(f) {
            from_dataset(&g.dataset(f).map_err(|e| h5(&sub, e))?, &sub, depth + 1)?
        } else if groups.contains(f) {
            from_group(&g.group(f).map_err(|e| h5(&sub, e))?, &sub, depth + 1)?
        } else {
            return Err(MatError::corrupt(
                ctx,
                format!("field {f} is listed but not stored"),
            ));
        };
        values.push(v);
    }
    Ok(Array::struct_array("", vec![1, 1], fields, values))
}

fn sparse(g: &Group, rows: usize, class_name: &str, ctx: &str) -> Result<Array, MatError> {
    let err = |e| h5(ctx, e);
    let jc: Vec<i32> = g
        .dataset("jc")
        .map_err(err)?
        .read_u64()
        .map_err(err)?
        .iter()
        .map(|&v| v as i32)
        .collect();
    let (ir, real) = match (g.dataset("ir"), g.dataset("data")) {
        (Ok(ir), Ok(data)) => (
            ir.read_u64()
                .map_err(err)?
                .iter()
                .map(|&v| v as i32)
                .collect::<Vec<i32>>(),
            data.read_f64().map_err(err)?,
        ),
        _ => (Vec::new(), Vec::new()),
    };
    let consistent = !jc.is_empty()
        && jc[0] == 0
        && jc.windows(2).all(|w| w[0] <= w[1])
        && jc.last().is_some_and(|&n| n as usize == ir.len())
        && ir.len() == real.len()
        && ir.iter().all(|&r| r >= 0 && (r as usize) < rows);
    if !consistent {
        return Err(MatError::corrupt(
            ctx,
            "an inconsistent sparse matrix (data, ir and jc disagree)",
        ));
    }
    let logical = class_name == "logical";
    Ok(Array {
        name: String::new(),
        flags: Class::Sparse as u32 | if logical { 0x0200 } else { 0 },
        nzmax: ir.len().max(1) as u32,
        dims: vec![rows, jc.len().saturating_sub(1)],
        kind: Kind::Sparse {
            ir: Data::from_i32(&ir),
            jc: Data::from_i32(&jc),
            real: Data::from_f64(&real),
            imag: None,
        },
        zero_byte_empty: false,
    })
}
