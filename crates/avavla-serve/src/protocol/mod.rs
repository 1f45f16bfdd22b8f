//! Wire formats: the decoded request [`Value`] both endpoints share, and the numpy array
//! type [`NdArray`] that msgpack-numpy (openpi, [`msgpack_numpy`]) and json-numpy
//! (OpenVLA-OFT, [`json_numpy`]) carry. Decoders turn bytes into a [`Value`] tree and never
//! interpret observation keys; that happens in [`crate::observation`], so the mapping and
//! its error messages are the same for both protocols. Arrays keep numpy's raw C-order
//! bytes (normalised to little-endian) with a parsed dtype, and convert to `u8` / `f64`
//! only when the observation code asks, so a 224x224x3 uint8 image is never widened.

pub mod json_numpy;
pub mod msgpack_numpy;

use std::borrow::Cow;
use std::fmt;

/// A decoding failure: the message says what was wrong and where in the document.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct ProtocolError(pub String);

impl ProtocolError {
    pub fn new(msg: impl Into<String>) -> Self {
        Self(msg.into())
    }

    /// `msg` prefixed with the `path` in the document it is about (`observation/image:
    /// ...`); at the top level (`path` empty) `msg` alone.
    pub(crate) fn at(path: &str, msg: impl Into<String>) -> Self {
        let msg = msg.into();
        if path.is_empty() {
            Self(msg)
        } else {
            Self(format!("{path}: {msg}"))
        }
    }
}

/// Element types of numpy arrays that can carry observations (numpy's `dtype.kind` +
/// itemsize). Strings, objects, complex and void are rejected at decode time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    Bool,
    U8,
    U16,
    U32,
    U64,
    I8,
    I16,
    I32,
    I64,
    F16,
    F32,
    F64,
}

impl DType {
    /// Parses a numpy dtype string (`dtype.str`, e.g. `"<f4"`, `"|u1"`, `">i2"`, `"=f8"`),
    /// also numpy's plain names (`"float32"`, `"uint8"`). The bool says whether the data is
    /// big-endian.
    pub fn parse(s: &str) -> Result<(DType, bool), ProtocolError> {
        let named = match s {
            "bool" => Some(DType::Bool),
            "uint8" => Some(DType::U8),
            "uint16" => Some(DType::U16),
            "uint32" => Some(DType::U32),
            "uint64" => Some(DType::U64),
            "int8" => Some(DType::I8),
            "int16" => Some(DType::I16),
            "int32" => Some(DType::I32),
            "int64" => Some(DType::I64),
            "float16" => Some(DType::F16),
            "float32" => Some(DType::F32),
            "float64" => Some(DType::F64),
            _ => None,
        };
        if let Some(d) = named {
            return Ok((d, false));
        }
        let unsupported = || {
            ProtocolError::new(format!(
                "dtype {s:?} is not supported (use a bool, integer or float dtype)"
            ))
        };
        let mut chars = s.chars();
        let (big, rest) = match chars.next() {
            Some('<') | Some('|') | Some('=') => (false, chars.as_str()),
            Some('>') => (true, chars.as_str()),
            _ => (false, s),
        };
        let d = match rest {
            "b1" | "?" => DType::Bool,
            "u1" => DType::U8,
            "u2" => DType::U16,
            "u4" => DType::U32,
            "u8" => DType::U64,
            "i1" => DType::I8,
            "i2" => DType::I16,
            "i4" => DType::I32,
            "i8" => DType::I64,
            "f2" => DType::F16,
            "f4" => DType::F32,
            "f8" => DType::F64,
            _ => return Err(unsupported()),
        };
        Ok((d, big))
    }

    pub fn itemsize(self) -> usize {
        match self {
            DType::Bool | DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 | DType::F16 => 2,
            DType::U32 | DType::I32 | DType::F32 => 4,
            DType::U64 | DType::I64 | DType::F64 => 8,
        }
    }

    /// numpy's little-endian `dtype.str`, what this server writes back.
    pub fn numpy_str(self) -> &'static str {
        match self {
            DType::Bool => "|b1",
            DType::U8 => "|u1",
            DType::U16 => "<u2",
            DType::U32 => "<u4",
            DType::U64 => "<u8",
            DType::I8 => "|i1",
            DType::I16 => "<i2",
            DType::I32 => "<i4",
            DType::I64 => "<i8",
            DType::F16 => "<f2",
            DType::F32 => "<f4",
            DType::F64 => "<f8",
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, DType::F16 | DType::F32 | DType::F64)
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = match self {
            DType::Bool => "bool",
            DType::U8 => "uint8",
            DType::U16 => "uint16",
            DType::U32 => "uint32",
            DType::U64 => "uint64",
            DType::I8 => "int8",
            DType::I16 => "int16",
            DType::I32 => "int32",
            DType::I64 => "int64",
            DType::F16 => "float16",
            DType::F32 => "float32",
            DType::F64 => "float64",
        };
        f.write_str(name)
    }
}

/// A numpy array: dtype, shape and C-order little-endian bytes whose length matches.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    dtype: DType,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl NdArray {
    /// Checks that `data` holds exactly `prod(shape)` items; `big_endian` data is swapped
    /// to little-endian here so that every later reader can assume one byte order.
    pub fn new(
        dtype: DType,
        shape: Vec<usize>,
        mut data: Vec<u8>,
        big_endian: bool,
    ) -> Result<Self, ProtocolError> {
        let count = shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| ProtocolError::new(format!("shape {shape:?} overflows")))?;
        let want = count
            .checked_mul(dtype.itemsize())
            .ok_or_else(|| ProtocolError::new(format!("shape {shape:?} overflows")))?;
        if data.len() != want {
            return Err(ProtocolError::new(format!(
                "array of dtype {dtype} and shape {} needs {want} bytes of data, found {}",
                shape_str(&shape),
                data.len()
            )));
        }
        if big_endian && dtype.itemsize() > 1 {
            for item in data.chunks_exact_mut(dtype.itemsize()) {
                item.reverse();
            }
        }
        Ok(Self { dtype, shape, data })
    }

    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Self {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self {
            dtype: DType::F32,
            shape,
            data,
        }
    }

    pub fn from_f64(shape: Vec<usize>, values: &[f64]) -> Self {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self {
            dtype: DType::F64,
            shape,
            data,
        }
    }

    fn from_i64(shape: Vec<usize>, values: &[i64]) -> Self {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self {
            dtype: DType::I64,
            shape,
            data,
        }
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Little-endian raw bytes, C order.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.itemsize()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every element as f64 (exact for every dtype but 64-bit integers beyond 2^53).
    pub fn to_f64(&self) -> Vec<f64> {
        let d = &self.data;
        macro_rules! conv {
            ($t:ty, $n:expr) => {
                d.chunks_exact($n)
                    .map(|c| <$t>::from_le_bytes(c.try_into().expect("chunk size")) as f64)
                    .collect()
            };
        }
        match self.dtype {
            DType::Bool => d.iter().map(|&b| (b != 0) as u8 as f64).collect(),
            DType::U8 => d.iter().map(|&b| b as f64).collect(),
            DType::I8 => d.iter().map(|&b| b as i8 as f64).collect(),
            DType::U16 => conv!(u16, 2),
            DType::I16 => conv!(i16, 2),
            DType::U32 => conv!(u32, 4),
            DType::I32 => conv!(i32, 4),
            DType::U64 => conv!(u64, 8),
            DType::I64 => conv!(i64, 8),
            DType::F16 => d
                .chunks_exact(2)
                .map(|c| f16_to_f64(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            DType::F32 => conv!(f32, 4),
            DType::F64 => conv!(f64, 8),
        }
    }
}

/// IEEE 754 half precision to f64 (numpy's float16), without pulling in a crate for it.
fn f16_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f64;
    match exp {
        0 => sign * frac * 2f64.powi(-24),
        0x1f if frac == 0.0 => sign * f64::INFINITY,
        0x1f => f64::NAN,
        _ => sign * (1.0 + frac / 1024.0) * 2f64.powi(exp - 15),
    }
}

/// Array dimensions from a decoded list (JSON or msgpack), each a non-negative integer.
pub fn parse_shape<T: fmt::Display>(
    dims: &[T],
    as_u64: impl Fn(&T) -> Option<u64>,
) -> Result<Vec<usize>, ProtocolError> {
    dims.iter()
        .map(|d| {
            as_u64(d)
                .and_then(|x| usize::try_from(x).ok())
                .ok_or_else(|| {
                    ProtocolError::new(format!(
                        "array shape entries must be non-negative integers, found {d}"
                    ))
                })
        })
        .collect()
}

/// A decoded list: each item decoded by `decode` with the error path `path[i]`.
pub(crate) fn decode_list<T>(
    items: Vec<T>,
    path: &str,
    decode: impl Fn(T, &str) -> Result<Value, ProtocolError>,
) -> Result<Value, ProtocolError> {
    let values = items
        .into_iter()
        .enumerate()
        .map(|(i, x)| decode(x, &format!("{path}[{i}]")))
        .collect::<Result<_, _>>()?;
    Ok(Value::Array(values))
}

/// The error path of `key` inside the map at `path` ("" at the top level).
pub(crate) fn child_path(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}/{key}")
    }
}

/// `(224, 224, 3)`, the way numpy prints a shape.
pub fn shape_str(shape: &[usize]) -> String {
    match shape {
        [] => "()".to_string(),
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// A decoded request document, the common ground of msgpack and JSON.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Nil,
    Bool(bool),
    /// i128 holds every msgpack and JSON integer, u64 and i64 alike.
    Int(i128),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Array(Vec<Value>),
    /// Key order is kept (OFT picks wrist images in the client's key order).
    Map(Vec<(String, Value)>),
    NdArray(NdArray),
}

impl Value {
    /// Looks `key` up in a map: the literal key first (openpi's flat `observation/image`),
    /// then as a `/`-separated path into nested maps (`{"observation": {"image": ..}}`).
    pub fn lookup(&self, key: &str) -> Option<&Value> {
        let Value::Map(entries) = self else {
            return None;
        };
        if let Some((_, v)) = entries.iter().find(|(k, _)| k == key) {
            return Some(v);
        }
        let (head, tail) = key.split_once('/')?;
        entries
            .iter()
            .find(|(k, _)| k == head)
            .and_then(|(_, v)| v.lookup(tail))
    }

    pub fn keys(&self) -> Vec<&str> {
        match self {
            Value::Map(entries) => entries.iter().map(|(k, _)| k.as_str()).collect(),
            _ => Vec::new(),
        }
    }

    /// "a str", "an int", ...: for messages like `prompt: expected a str, found an int`.
    pub fn kind(&self) -> String {
        match self {
            Value::Nil => "nil".into(),
            Value::Bool(_) => "a bool".into(),
            Value::Int(_) => "an int".into(),
            Value::Float(_) => "a float".into(),
            Value::Str(_) => "a str".into(),
            Value::Bytes(_) => "bytes".into(),
            Value::Array(_) => "a list".into(),
            Value::Map(_) => "a map".into(),
            Value::NdArray(a) => format!(
                "an array of dtype {} and shape {}",
                a.dtype,
                shape_str(&a.shape)
            ),
        }
    }

    /// The value as an array: numpy arrays as they are, numbers as 0-d arrays and nested
    /// lists of numbers (plain JSON / msgpack) as int64 (all integers) or float64 arrays.
    pub fn to_ndarray(&self) -> Result<Cow<'_, NdArray>, ProtocolError> {
        match self {
            Value::NdArray(a) => Ok(Cow::Borrowed(a)),
            Value::Int(_) | Value::Float(_) | Value::Bool(_) | Value::Array(_) => {
                let mut shape = Vec::new();
                infer_shape(self, 0, &mut shape)?;
                let mut ints = Vec::new();
                let mut floats = Vec::new();
                let mut all_int = true;
                flatten(self, &shape, 0, &mut ints, &mut floats, &mut all_int)?;
                Ok(Cow::Owned(if all_int {
                    NdArray::from_i64(shape, &ints)
                } else {
                    NdArray::from_f64(shape, &floats)
                }))
            }
            other => Err(ProtocolError::new(format!(
                "expected an array or a list of numbers, found {}",
                other.kind()
            ))),
        }
    }
}

/// Nesting beyond this is not an observation; the bound also keeps recursion shallow.
const MAX_LIST_DEPTH: usize = 8;

fn infer_shape(v: &Value, depth: usize, shape: &mut Vec<usize>) -> Result<(), ProtocolError> {
    if depth > MAX_LIST_DEPTH {
        return Err(ProtocolError::new("nested lists deeper than 8 levels"));
    }
    if let Value::Array(items) = v {
        shape.push(items.len());
        if let Some(first) = items.first() {
            infer_shape(first, depth + 1, shape)?;
        }
    }
    Ok(())
}

fn flatten(
    v: &Value,
    shape: &[usize],
    depth: usize,
    ints: &mut Vec<i64>,
    floats: &mut Vec<f64>,
    all_int: &mut bool,
) -> Result<(), ProtocolError> {
    let ragged = || {
        ProtocolError::new(format!(
            "ragged nested list: not every row has the shape {}",
            shape_str(shape)
        ))
    };
    match v {
        Value::Array(items) => {
            if depth >= shape.len() || items.len() != shape[depth] {
                return Err(ragged());
            }
            for item in items {
                flatten(item, shape, depth + 1, ints, floats, all_int)?;
            }
        }
        _ if depth != shape.len() => return Err(ragged()),
        Value::Int(i) => {
            let x = i64::try_from(*i)
                .map_err(|_| ProtocolError::new(format!("integer {i} out of range")))?;
            ints.push(x);
            floats.push(x as f64);
        }
        Value::Bool(b) => {
            ints.push(*b as i64);
            floats.push(*b as u8 as f64);
        }
        Value::Float(f) => {
            *all_int = false;
            floats.push(*f);
        }
        other => {
            return Err(ProtocolError::new(format!(
                "expected a number in the list, found {}",
                other.kind()
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtype_strings() {
        assert_eq!(DType::parse("<f4").unwrap(), (DType::F32, false));
        assert_eq!(DType::parse("|u1").unwrap(), (DType::U8, false));
        assert_eq!(DType::parse(">f8").unwrap(), (DType::F64, true));
        assert_eq!(DType::parse("float64").unwrap(), (DType::F64, false));
        assert!(DType::parse("<U5").is_err());
        assert!(DType::parse("|O").is_err());
    }

    #[test]
    fn big_endian_is_swapped() {
        let a = NdArray::new(DType::F32, vec![1], 1.5f32.to_be_bytes().to_vec(), true).unwrap();
        assert_eq!(a.to_f64(), vec![1.5]);
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let e = NdArray::new(DType::F32, vec![2, 3], vec![0; 20], false).unwrap_err();
        assert!(e.0.contains("needs 24 bytes"), "{e}");
        assert!(NdArray::new(DType::F64, vec![usize::MAX, 4], vec![], false).is_err());
    }

    #[test]
    fn half_floats() {
        assert_eq!(f16_to_f64(0x3c00), 1.0);
        assert_eq!(f16_to_f64(0xc000), -2.0);
        assert_eq!(f16_to_f64(0x3800), 0.5);
        assert!(f16_to_f64(0x7e00).is_nan());
    }

    #[test]
    fn nested_lists() {
        let v = Value::Array(vec![
            Value::Array(vec![Value::Int(1), Value::Int(2)]),
            Value::Array(vec![Value::Int(3), Value::Float(4.5)]),
        ]);
        let a = v.to_ndarray().unwrap();
        assert_eq!(a.shape(), &[2, 2]);
        assert_eq!(a.dtype(), DType::F64);
        assert_eq!(a.to_f64(), vec![1.0, 2.0, 3.0, 4.5]);
        let ragged = Value::Array(vec![Value::Array(vec![Value::Int(1)]), Value::Int(2)]);
        assert!(ragged.to_ndarray().is_err());
    }

    #[test]
    fn lookup_flat_then_nested() {
        let inner = Value::Map(vec![("image".into(), Value::Int(1))]);
        let v = Value::Map(vec![
            ("observation".into(), inner),
            ("observation/state".into(), Value::Int(2)),
        ]);
        assert_eq!(v.lookup("observation/image"), Some(&Value::Int(1)));
        assert_eq!(v.lookup("observation/state"), Some(&Value::Int(2)));
        assert_eq!(v.lookup("observation/wrist"), None);
    }
}
