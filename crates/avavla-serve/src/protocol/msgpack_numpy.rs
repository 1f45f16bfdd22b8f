//! msgpack-numpy exactly as `openpi_client.msgpack_numpy` writes and reads it. An array is
//! a map with msgpack BIN keys `{b"__ndarray__": true, b"data": <bin>, b"dtype": str,
//! b"shape": [..]}` and a numpy scalar is `{b"__npgeneric__": true, b"data": x, b"dtype":
//! str}`; ordinary keys are str. Decoding accepts str spellings of the marker keys as well
//! (other msgpack-numpy writers use them), but encoding always uses BIN keys because the
//! openpi client recognises an array only by the bytes key `b"__ndarray__"`. Decoding is
//! bounded: nesting depth is capped and rmpv never preallocates more than it has read, so
//! a hostile length prefix cannot make the server allocate gigabytes.

use std::io::Cursor;

use rmpv::Value as Mp;

use super::{DType, NdArray, ProtocolError, Value};

/// Observations are a few levels deep; anything deeper is rejected before recursion can
/// become a problem.
const MAX_DEPTH: usize = 32;

/// Decodes one msgpack document (the whole frame; trailing bytes are an error).
pub fn decode(bytes: &[u8]) -> Result<Value, ProtocolError> {
    let mut cur = Cursor::new(bytes);
    let v = rmpv::decode::read_value_with_max_depth(&mut cur, MAX_DEPTH)
        .map_err(|e| ProtocolError::new(format!("malformed msgpack: {e}")))?;
    let used = cur.position() as usize;
    if used != bytes.len() {
        return Err(ProtocolError::new(format!(
            "malformed msgpack: {} trailing bytes after the first value ({used} bytes)",
            bytes.len() - used
        )));
    }
    convert(v, "")
}

fn key_str(k: &Mp) -> Option<&str> {
    match k {
        Mp::String(s) => s.as_str(),
        Mp::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn map_get<'a>(entries: &'a [(Mp, Mp)], key: &str) -> Option<&'a Mp> {
    entries
        .iter()
        .find(|(k, _)| key_str(k) == Some(key))
        .map(|(_, v)| v)
}

/// `path` is where in the document we are, for error messages (`observation/image: ...`).
fn convert(v: Mp, path: &str) -> Result<Value, ProtocolError> {
    let at = |msg: String| ProtocolError::at(path, msg);
    Ok(match v {
        Mp::Nil => Value::Nil,
        Mp::Boolean(b) => Value::Bool(b),
        Mp::Integer(i) => match (i.as_i64(), i.as_u64()) {
            (Some(x), _) => Value::Int(x as i128),
            (None, Some(x)) => Value::Int(x as i128),
            (None, None) => return Err(at("integer out of range".into())),
        },
        Mp::F32(f) => Value::Float(f as f64),
        Mp::F64(f) => Value::Float(f),
        Mp::String(s) => match s.into_str() {
            Some(s) => Value::Str(s),
            None => return Err(at("string is not valid UTF-8".into())),
        },
        Mp::Binary(b) => Value::Bytes(b),
        Mp::Array(items) => super::decode_list(items, path, convert)?,
        Mp::Map(entries) => {
            if map_get(&entries, "__ndarray__").is_some() {
                return ndarray(entries).map(Value::NdArray).map_err(|e| at(e.0));
            }
            if map_get(&entries, "__npgeneric__").is_some() {
                return npgeneric(&entries).map_err(|e| at(e.0));
            }
            let mut out = Vec::with_capacity(entries.len());
            for (k, v) in entries {
                let Some(key) = key_str(&k).map(str::to_string) else {
                    return Err(at(format!("map keys must be strings, found {k}")));
                };
                let v = convert(v, &super::child_path(path, &key))?;
                out.push((key, v));
            }
            Value::Map(out)
        }
        Mp::Ext(t, _) => return Err(at(format!("msgpack extension type {t} is not supported"))),
    })
}

fn dtype_of(entries: &[(Mp, Mp)]) -> Result<(DType, bool), ProtocolError> {
    let d =
        map_get(entries, "dtype").ok_or_else(|| ProtocolError::new("array without a \"dtype\""))?;
    let s = key_str(d)
        .ok_or_else(|| ProtocolError::new(format!("array dtype must be a string, found {d}")))?;
    DType::parse(s)
}

fn ndarray(entries: Vec<(Mp, Mp)>) -> Result<NdArray, ProtocolError> {
    let (dtype, big) = dtype_of(&entries)?;
    let shape = match map_get(&entries, "shape") {
        Some(Mp::Array(dims)) => super::parse_shape(dims, Mp::as_u64)?,
        Some(other) => {
            return Err(ProtocolError::new(format!(
                "array shape must be a list, found {other}"
            )))
        }
        None => return Err(ProtocolError::new("array without a \"shape\"")),
    };
    let data = entries
        .into_iter()
        .find(|(k, _)| key_str(k) == Some("data"))
        .map(|(_, v)| v)
        .ok_or_else(|| ProtocolError::new("array without \"data\""))?;
    let Mp::Binary(bytes) = data else {
        return Err(ProtocolError::new(
            "array data must be msgpack bin (numpy tobytes())",
        ));
    };
    NdArray::new(dtype, shape, bytes, big)
}

fn npgeneric(entries: &[(Mp, Mp)]) -> Result<Value, ProtocolError> {
    let (dtype, _) = dtype_of(entries)?;
    let data = map_get(entries, "data")
        .ok_or_else(|| ProtocolError::new("numpy scalar without \"data\""))?;
    let v = match data {
        Mp::Boolean(b) => Value::Bool(*b),
        Mp::Integer(i) => match (i.as_i64(), i.as_u64()) {
            (Some(x), _) => Value::Int(x as i128),
            (_, Some(x)) => Value::Int(x as i128),
            _ => return Err(ProtocolError::new("numpy scalar out of range")),
        },
        Mp::F32(f) => Value::Float(*f as f64),
        Mp::F64(f) => Value::Float(*f),
        other => {
            return Err(ProtocolError::new(format!(
                "numpy scalar data must be a number or bool, found {other}"
            )))
        }
    };
    Ok(match (dtype, v) {
        (DType::Bool, Value::Int(i)) => Value::Bool(i != 0),
        (d, Value::Int(i)) if d.is_float() => Value::Float(i as f64),
        (_, v) => v,
    })
}

/// An array as openpi encodes it (BIN marker keys, str dtype, list shape).
pub fn ndarray_value(a: &NdArray) -> Mp {
    let bin = |s: &str| Mp::Binary(s.as_bytes().to_vec());
    Mp::Map(vec![
        (bin("__ndarray__"), Mp::Boolean(true)),
        (bin("data"), Mp::Binary(a.data().to_vec())),
        (bin("dtype"), Mp::from(a.dtype().numpy_str())),
        (
            bin("shape"),
            Mp::Array(a.shape().iter().map(|&d| Mp::from(d as u64)).collect()),
        ),
    ])
}

/// A map with str keys, the shape of every openpi response.
pub fn str_map(entries: Vec<(&str, Mp)>) -> Mp {
    Mp::Map(entries.into_iter().map(|(k, v)| (Mp::from(k), v)).collect())
}

pub fn encode(v: &Mp) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing msgpack into a Vec cannot fail");
    out
}

/// JSON (the server metadata) as msgpack with str keys.
pub fn from_json(v: &serde_json::Value) -> Mp {
    match v {
        serde_json::Value::Null => Mp::Nil,
        serde_json::Value::Bool(b) => Mp::Boolean(*b),
        serde_json::Value::Number(n) => {
            if let Some(u) = n.as_u64() {
                Mp::from(u)
            } else if let Some(i) = n.as_i64() {
                Mp::from(i)
            } else {
                Mp::F64(n.as_f64().unwrap_or(f64::NAN))
            }
        }
        serde_json::Value::String(s) => Mp::from(s.as_str()),
        serde_json::Value::Array(a) => Mp::Array(a.iter().map(from_json).collect()),
        serde_json::Value::Object(o) => Mp::Map(
            o.iter()
                .map(|(k, v)| (Mp::from(k.as_str()), from_json(v)))
                .collect(),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bin(s: &str) -> Mp {
        Mp::Binary(s.as_bytes().to_vec())
    }

    #[test]
    fn roundtrip_array() {
        let a = NdArray::from_f32(vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let doc = str_map(vec![("x", ndarray_value(&a))]);
        let v = decode(&encode(&doc)).unwrap();
        assert_eq!(v.lookup("x"), Some(&Value::NdArray(a)));
    }

    #[test]
    fn npgeneric_scalars() {
        let s = Mp::Map(vec![
            (bin("__npgeneric__"), Mp::Boolean(true)),
            (bin("data"), Mp::Boolean(true)),
            (bin("dtype"), Mp::from("|b1")),
        ]);
        assert_eq!(decode(&encode(&s)).unwrap(), Value::Bool(true));
        let f = Mp::Map(vec![
            (bin("__npgeneric__"), Mp::Boolean(true)),
            (bin("data"), Mp::from(3u64)),
            (bin("dtype"), Mp::from("<f8")),
        ]);
        assert_eq!(decode(&encode(&f)).unwrap(), Value::Float(3.0));
    }

    #[test]
    fn errors_name_the_path() {
        let bad = Mp::Map(vec![
            (bin("__ndarray__"), Mp::Boolean(true)),
            (bin("data"), Mp::Binary(vec![0; 3])),
            (bin("dtype"), Mp::from("<f4")),
            (bin("shape"), Mp::Array(vec![Mp::from(1u64)])),
        ]);
        let doc = str_map(vec![("observation/state", bad)]);
        let e = decode(&encode(&doc)).unwrap_err();
        assert!(e.0.starts_with("observation/state: "), "{e}");
        assert!(e.0.contains("needs 4 bytes"), "{e}");
    }

    #[test]
    fn truncated_and_trailing() {
        let doc = encode(&str_map(vec![("a", Mp::from("hello"))]));
        assert!(decode(&doc[..doc.len() - 1]).is_err());
        let mut long = doc.clone();
        long.push(0);
        assert!(decode(&long).unwrap_err().0.contains("trailing"));
        // A bin32 header claiming 4 GiB must fail cleanly, not allocate it.
        assert!(decode(&[0xc6, 0xff, 0xff, 0xff, 0xff, 1, 2]).is_err());
        // Deep nesting is refused.
        let deep = vec![0x91u8; 10_000];
        assert!(decode(&deep).is_err());
    }
}
