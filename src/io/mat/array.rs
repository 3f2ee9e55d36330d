//! MAT level 5 arrays, keeping how they were stored.

use super::MatError;
use bytes::Bytes;

/// MATLAB array classes (the class byte of the array flags).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Class {
    Cell = 1,
    Struct = 2,
    Object = 3,
    Char = 4,
    Sparse = 5,
    Double = 6,
    Single = 7,
    Int8 = 8,
    UInt8 = 9,
    Int16 = 10,
    UInt16 = 11,
    Int32 = 12,
    UInt32 = 13,
    Int64 = 14,
    UInt64 = 15,
    Function = 16,
    Opaque = 17,
}

impl Class {
    pub fn from_u8(b: u8) -> Option<Class> {
        use Class::*;
        Some(match b {
            1 => Cell,
            2 => Struct,
            3 => Object,
            4 => Char,
            5 => Sparse,
            6 => Double,
            7 => Single,
            8 => Int8,
            9 => UInt8,
            10 => Int16,
            11 => UInt16,
            12 => Int32,
            13 => UInt32,
            14 => Int64,
            15 => UInt64,
            16 => Function,
            17 => Opaque,
            _ => return None,
        })
    }

    /// MATLAB's name for the class.
    pub fn name(self) -> &'static str {
        use Class::*;
        match self {
            Cell => "cell",
            Struct => "struct",
            Object => "object",
            Char => "char",
            Sparse => "sparse",
            Double => "double",
            Single => "single",
            Int8 => "int8",
            UInt8 => "uint8",
            Int16 => "int16",
            UInt16 => "uint16",
            Int32 => "int32",
            UInt32 => "uint32",
            Int64 => "int64",
            UInt64 => "uint64",
            Function => "function_handle",
            Opaque => "opaque",
        }
    }

    /// The natural on-disk type of a numeric class.
    pub fn mi_type(self) -> Option<MiType> {
        use Class::*;
        Some(match self {
            Double => MiType::Double,
            Single => MiType::Single,
            Int8 => MiType::Int8,
            UInt8 => MiType::UInt8,
            Int16 => MiType::Int16,
            UInt16 => MiType::UInt16,
            Int32 => MiType::Int32,
            UInt32 => MiType::UInt32,
            Int64 => MiType::Int64,
            UInt64 => MiType::UInt64,
            _ => return None,
        })
    }
}

/// Data element types.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum MiType {
    Int8 = 1,
    UInt8 = 2,
    Int16 = 3,
    UInt16 = 4,
    Int32 = 5,
    UInt32 = 6,
    Single = 7,
    Double = 9,
    Int64 = 12,
    UInt64 = 13,
    Matrix = 14,
    Compressed = 15,
    Utf8 = 16,
    Utf16 = 17,
    Utf32 = 18,
}

impl MiType {
    pub fn from_u32(v: u32) -> Option<MiType> {
        use MiType::*;
        Some(match v {
            1 => Int8,
            2 => UInt8,
            3 => Int16,
            4 => UInt16,
            5 => Int32,
            6 => UInt32,
            7 => Single,
            9 => Double,
            12 => Int64,
            13 => UInt64,
            14 => Matrix,
            15 => Compressed,
            16 => Utf8,
            17 => Utf16,
            18 => Utf32,
            _ => return None,
        })
    }

    /// Bytes per element (1 for the byte-oriented text types).
    pub fn size(self) -> usize {
        use MiType::*;
        match self {
            Int8 | UInt8 | Utf8 => 1,
            Int16 | UInt16 | Utf16 => 2,
            Int32 | UInt32 | Single | Utf32 => 4,
            Double | Int64 | UInt64 => 8,
            Matrix | Compressed => 1,
        }
    }

    pub fn name(self) -> &'static str {
        use MiType::*;
        match self {
            Int8 => "miINT8",
            UInt8 => "miUINT8",
            Int16 => "miINT16",
            UInt16 => "miUINT16",
            Int32 => "miINT32",
            UInt32 => "miUINT32",
            Single => "miSINGLE",
            Double => "miDOUBLE",
            Int64 => "miINT64",
            UInt64 => "miUINT64",
            Matrix => "miMATRIX",
            Compressed => "miCOMPRESSED",
            Utf8 => "miUTF8",
            Utf16 => "miUTF16",
            Utf32 => "miUTF32",
        }
    }
}

/// The contents of one data element, as stored: its type and its bytes in little-endian
/// order (big-endian files are converted on reading and back on writing).
#[derive(Clone, Debug, PartialEq)]
pub struct Data {
    pub mi: MiType,
    /// Shared with the file's buffer where the file is little-endian (no copy on reading).
    pub le_bytes: Bytes,
}

macro_rules! from_vec {
    ($name:ident, $t:ty, $mi:expr) => {
        pub fn $name(values: &[$t]) -> Data {
            let mut bytes = Vec::with_capacity(std::mem::size_of_val(values));
            for v in values {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            Data {
                mi: $mi,
                le_bytes: Bytes::from(bytes),
            }
        }
    };
}

impl Data {
    from_vec!(from_f64, f64, MiType::Double);
    from_vec!(from_f32, f32, MiType::Single);
    from_vec!(from_i32, i32, MiType::Int32);
    from_vec!(from_u16, u16, MiType::UInt16);
    from_vec!(from_u32, u32, MiType::UInt32);

    pub fn from_u8(values: &[u8]) -> Data {
        Data {
            mi: MiType::UInt8,
            le_bytes: Bytes::copy_from_slice(values),
        }
    }

    pub fn len(&self) -> usize {
        self.le_bytes.len() / self.mi.size()
    }

    pub fn is_empty(&self) -> bool {
        self.le_bytes.is_empty()
    }

    /// Every element widened to f64 (what MATLAB does with a double stored as miUINT8).
    pub fn to_f64(&self) -> Vec<f64> {
        let b = &self.le_bytes;
        macro_rules! conv {
            ($t:ty, $n:expr) => {
                b.chunks_exact($n)
                    .map(|c| <$t>::from_le_bytes(c.try_into().unwrap_or([0; $n])) as f64)
                    .collect()
            };
        }
        use MiType::*;
        match self.mi {
            Int8 => b.iter().map(|&x| x as i8 as f64).collect(),
            UInt8 | Utf8 => b.iter().map(|&x| x as f64).collect(),
            Int16 => conv!(i16, 2),
            UInt16 | Utf16 => conv!(u16, 2),
            Int32 => conv!(i32, 4),
            UInt32 | Utf32 => conv!(u32, 4),
            Single => conv!(f32, 4),
            Double => conv!(f64, 8),
            Int64 => conv!(i64, 8),
            UInt64 => conv!(u64, 8),
            Matrix | Compressed => Vec::new(),
        }
    }

    /// Every element as f32 (single data without conversion; other types through f64).
    pub fn to_f32(&self) -> Vec<f32> {
        match self.mi {
            MiType::Single => self
                .le_bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            _ => self.to_f64().into_iter().map(|v| v as f32).collect(),
        }
    }

    /// Elements as i64 (exact for every integer type; floats truncated).
    pub fn to_i64(&self) -> Vec<i64> {
        let b = &self.le_bytes;
        macro_rules! conv {
            ($t:ty, $n:expr) => {
                b.chunks_exact($n)
                    .map(|c| <$t>::from_le_bytes(c.try_into().unwrap_or([0; $n])) as i64)
                    .collect()
            };
        }
        use MiType::*;
        match self.mi {
            Int8 => b.iter().map(|&x| x as i8 as i64).collect(),
            UInt8 | Utf8 => b.iter().map(|&x| x as i64).collect(),
            Int16 => conv!(i16, 2),
            UInt16 | Utf16 => conv!(u16, 2),
            Int32 => conv!(i32, 4),
            UInt32 | Utf32 => conv!(u32, 4),
            Int64 => conv!(i64, 8),
            UInt64 => conv!(u64, 8),
            Single => conv!(f32, 4),
            Double => conv!(f64, 8),
            Matrix | Compressed => Vec::new(),
        }
    }
}

/// What an array holds.
#[derive(Clone, Debug, PartialEq)]
pub enum Kind {
    Numeric {
        real: Data,
        imag: Option<Data>,
    },
    Char {
        data: Data,
    },
    Cell(Vec<Array>),
    /// `values` are element-major: element 0's fields in order, then element 1's, ...
    Struct {
        field_name_len: u32,
        fields: Vec<String>,
        values: Vec<Array>,
    },
    Object {
        class_name: String,
        field_name_len: u32,
        fields: Vec<String>,
        values: Vec<Array>,
    },
    Sparse {
        ir: Data,
        jc: Data,
        real: Data,
        imag: Option<Data>,
    },
    /// Function handles and opaque objects: the element's contents after the array flags,
    /// kept byte for byte in the file's byte order.
    Raw {
        contents: Bytes,
        big_endian: bool,
    },
}

/// One MATLAB array.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    /// Empty inside cells and structs.
    pub name: String,
    /// The first word of the array flags: flag bits and class.
    pub flags: u32,
    /// The second word (nzmax for sparse arrays; kept as read for the others).
    pub nzmax: u32,
    pub dims: Vec<usize>,
    pub kind: Kind,
    /// Stored as a miMATRIX element of zero bytes (MATLAB's unassigned `[]`).
    pub zero_byte_empty: bool,
}

const FLAG_COMPLEX: u32 = 0x0800;
const FLAG_GLOBAL: u32 = 0x0400;
const FLAG_LOGICAL: u32 = 0x0200;

impl Array {
    pub fn class(&self) -> Option<Class> {
        Class::from_u8((self.flags & 0xff) as u8)
    }

    pub fn is_complex(&self) -> bool {
        self.flags & FLAG_COMPLEX != 0
    }

    pub fn is_logical(&self) -> bool {
        self.flags & FLAG_LOGICAL != 0
    }

    pub fn is_global(&self) -> bool {
        self.flags & FLAG_GLOBAL != 0
    }

    pub fn numel(&self) -> usize {
        self.dims.iter().product()
    }

    /// The class name shown to users: MATLAB's, with `logical` for logical uint8 arrays.
    pub fn class_name(&self) -> &'static str {
        match self.class() {
            Some(Class::UInt8) if self.is_logical() => "logical",
            Some(c) => c.name(),
            None => "unknown",
        }
    }

    fn with(name: &str, class: Class, dims: Vec<usize>, kind: Kind) -> Array {
        Array {
            name: name.to_owned(),
            flags: class as u32,
            nzmax: 0,
            dims,
            kind,
            zero_byte_empty: false,
        }
    }

    /// A real double array of the given dims (column-major values).
    pub fn double(name: &str, dims: Vec<usize>, values: &[f64]) -> Array {
        Self::with(
            name,
            Class::Double,
            dims,
            Kind::Numeric {
                real: Data::from_f64(values),
                imag: None,
            },
        )
    }

    /// A real single array.
    pub fn single(name: &str, dims: Vec<usize>, values: &[f32]) -> Array {
        Self::with(
            name,
            Class::Single,
            dims,
            Kind::Numeric {
                real: Data::from_f32(values),
                imag: None,
            },
        )
    }

    /// A uint8 array.
    pub fn uint8(name: &str, dims: Vec<usize>, values: &[u8]) -> Array {
        Self::with(
            name,
            Class::UInt8,
            dims,
            Kind::Numeric {
                real: Data::from_u8(values),
                imag: None,
            },
        )
    }

    /// A 1 x n char row (UTF-16 code units, as MATLAB stores text).
    pub fn text(name: &str, text: &str) -> Array {
        let units: Vec<u16> = text.encode_utf16().collect();
        let n = units.len();
        Self::with(
            name,
            Class::Char,
            vec![if n == 0 { 0 } else { 1 }, n],
            Kind::Char {
                data: Data::from_u16(&units),
            },
        )
    }

    /// A 1 x 1 struct with the given fields.
    pub fn struct_1x1(name: &str, fields: Vec<(String, Array)>) -> Array {
        let (names, mut values): (Vec<String>, Vec<Array>) = fields.into_iter().unzip();
        for v in values.iter_mut() {
            v.name.clear();
        }
        Self::with(
            name,
            Class::Struct,
            vec![1, 1],
            Kind::Struct {
                field_name_len: 0,
                fields: names,
                values,
            },
        )
    }

    /// A cell array (column-major cells).
    pub fn cell(name: &str, dims: Vec<usize>, mut cells: Vec<Array>) -> Array {
        for c in cells.iter_mut() {
            c.name.clear();
        }
        Self::with(name, Class::Cell, dims, Kind::Cell(cells))
    }

    /// A struct array: `values` element-major (element 0's fields, then element 1's, ...).
    pub fn struct_array(
        name: &str,
        dims: Vec<usize>,
        fields: Vec<String>,
        mut values: Vec<Array>,
    ) -> Array {
        for v in values.iter_mut() {
            v.name.clear();
        }
        Self::with(
            name,
            Class::Struct,
            dims,
            Kind::Struct {
                field_name_len: 0,
                fields,
                values,
            },
        )
    }

    /// A 0 x 0 double (`[]`).
    pub fn empty(name: &str) -> Array {
        Self::double(name, vec![0, 0], &[])
    }

    /// Field names of a struct or object.
    pub fn fields(&self) -> &[String] {
        match &self.kind {
            Kind::Struct { fields, .. } | Kind::Object { fields, .. } => fields,
            _ => &[],
        }
    }

    /// Field `name` of element `index` of a struct or object array.
    pub fn field_at(&self, index: usize, name: &str) -> Option<&Array> {
        match &self.kind {
            Kind::Struct { fields, values, .. } | Kind::Object { fields, values, .. } => {
                let f = fields.iter().position(|x| x == name)?;
                values.get(index * fields.len() + f)
            }
            _ => None,
        }
    }

    /// Field `name` of a 1 x 1 struct.
    pub fn field(&self, name: &str) -> Option<&Array> {
        self.field_at(0, name)
    }

    pub fn field_mut(&mut self, name: &str) -> Option<&mut Array> {
        match &mut self.kind {
            Kind::Struct { fields, values, .. } | Kind::Object { fields, values, .. } => {
                let f = fields.iter().position(|x| x == name)?;
                values.get_mut(f)
            }
            _ => None,
        }
    }

    /// Sets field `name` of a 1 x 1 struct, adding it at the end if it is new.
    pub fn set_field(&mut self, name: &str, mut value: Array) -> Result<(), MatError> {
        value.name.clear();
        if self.numel() != 1 {
            return Err(MatError::Unsupported(format!(
                "cannot set field {name} of a {} struct array",
                dims_text(&self.dims)
            )));
        }
        match &mut self.kind {
            Kind::Struct { fields, values, .. } => {
                match fields.iter().position(|x| x == name) {
                    Some(f) => values[f] = value,
                    None => {
                        fields.push(name.to_owned());
                        values.push(value);
                    }
                }
                Ok(())
            }
            _ => Err(MatError::Unsupported(format!(
                "{} is not a struct",
                self.name
            ))),
        }
    }

    /// Equal as MATLAB sees it (`isequaln`): class, dims, logical and complex flags, field
    /// names and order, values (NaN equal to NaN), text; how things were stored (narrower
    /// integer types, the char encoding, field name padding) does not matter.
    pub fn same_value(&self, other: &Array) -> bool {
        fn same_data(a: &Data, b: &Data) -> bool {
            let (x, y) = (a.to_f64(), b.to_f64());
            x.len() == y.len()
                && x.iter()
                    .zip(&y)
                    .all(|(p, q)| p == q || p.is_nan() && q.is_nan())
        }
        fn same_opt(a: &Option<Data>, b: &Option<Data>) -> bool {
            match (a, b) {
                (Some(x), Some(y)) => same_data(x, y),
                (None, None) => true,
                _ => false,
            }
        }
        if self.class() != other.class()
            || self.dims != other.dims
            || self.is_logical() != other.is_logical()
            || self.is_complex() != other.is_complex()
        {
            return false;
        }
        match (&self.kind, &other.kind) {
            (Kind::Numeric { real: a, imag: ai }, Kind::Numeric { real: b, imag: bi }) => {
                same_data(a, b) && same_opt(ai, bi)
            }
            (Kind::Char { data: a }, Kind::Char { data: b }) => {
                decode_chars(a).ok() == decode_chars(b).ok()
            }
            (Kind::Cell(a), Kind::Cell(b)) => {
                a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.same_value(y))
            }
            (
                Kind::Struct {
                    fields: fa,
                    values: va,
                    ..
                },
                Kind::Struct {
                    fields: fb,
                    values: vb,
                    ..
                },
            ) => {
                fa == fb && va.len() == vb.len() && va.iter().zip(vb).all(|(x, y)| x.same_value(y))
            }
            (
                Kind::Object {
                    class_name: ca,
                    fields: fa,
                    values: va,
                    ..
                },
                Kind::Object {
                    class_name: cb,
                    fields: fb,
                    values: vb,
                    ..
                },
            ) => {
                ca == cb
                    && fa == fb
                    && va.len() == vb.len()
                    && va.iter().zip(vb).all(|(x, y)| x.same_value(y))
            }
            (
                Kind::Sparse {
                    ir: a,
                    jc: b,
                    real: c,
                    imag: d,
                },
                Kind::Sparse {
                    ir: e,
                    jc: f,
                    real: g,
                    imag: h,
                },
            ) => same_data(a, e) && same_data(b, f) && same_data(c, g) && same_opt(d, h),
            (Kind::Raw { contents: a, .. }, Kind::Raw { contents: b, .. }) => a == b,
            _ => false,
        }
    }

    /// Numeric values widened to f64 (real part), column-major.
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        match &self.kind {
            Kind::Numeric { real, .. } => Some(real.to_f64()),
            _ => None,
        }
    }

    /// The text of a char array (rows joined with newlines), decoded from its storage type.
    pub fn to_text(&self) -> Option<String> {
        let Kind::Char { data } = &self.kind else {
            return None;
        };
        let units = decode_chars(data).ok()?;
        let rows = self.dims.first().copied().unwrap_or(0);
        if rows <= 1 {
            return Some(units.into_iter().collect());
        }
        let cols = units.len() / rows;
        let mut out = String::new();
        for r in 0..rows {
            if r > 0 {
                out.push('\n');
            }
            out.extend((0..cols).map(|c| units[c * rows + r]));
        }
        Some(out)
    }
}

/// Decodes char data to characters (one per MATLAB char element where possible).
pub(crate) fn decode_chars(data: &Data) -> Result<Vec<char>, String> {
    let b = &data.le_bytes;
    match data.mi {
        MiType::Utf8 => std::str::from_utf8(b)
            .map(|s| s.chars().collect())
            .map_err(|e| format!("invalid UTF-8 text: {e}")),
        MiType::UInt16 | MiType::Utf16 => {
            let u: Vec<u16> = b
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect();
            Ok(char::decode_utf16(u)
                .map(|c| c.unwrap_or('\u{fffd}'))
                .collect())
        }
        MiType::UInt32 | MiType::Utf32 | MiType::Int32 => Ok(b
            .chunks_exact(4)
            .map(|c| {
                char::from_u32(u32::from_le_bytes([c[0], c[1], c[2], c[3]])).unwrap_or('\u{fffd}')
            })
            .collect()),
        MiType::UInt8 | MiType::Int8 => Ok(b.iter().map(|&x| x as char).collect()),
        other => Err(format!("char data stored as {}", other.name())),
    }
}

pub(crate) fn dims_text(dims: &[usize]) -> String {
    dims.iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("x")
}
