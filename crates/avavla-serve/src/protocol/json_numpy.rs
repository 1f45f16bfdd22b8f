//! json-numpy, the encoding OpenVLA-OFT's deploy server (`POST /act`) expects: an array is
//! `{"__numpy__": <base64 of the raw C-order bytes>, "dtype": "<f4", "shape": [..]}`
//! (numpy scalars are the same with shape `[]`). Plain nested JSON lists are accepted too.
//! OFT also takes a body `{"encoded": "<json string>"}` for clients without json-numpy:
//! the string is decoded as the real body, and [`ActBody::encoded`] tells the handler to
//! answer the same way (a JSON string holding the response), as OFT does.

use base64::Engine;

use super::{DType, NdArray, ProtocolError, Value};

/// A decoded `/act` body.
#[derive(Debug, Clone, PartialEq)]
pub struct ActBody {
    pub value: Value,
    /// The request came as `{"encoded": "..."}`.
    pub encoded: bool,
}

pub fn decode_body(bytes: &[u8]) -> Result<ActBody, ProtocolError> {
    let json: serde_json::Value = serde_json::from_slice(bytes)
        .map_err(|e| ProtocolError::new(format!("malformed JSON body: {e}")))?;
    if let serde_json::Value::Object(o) = &json {
        if let Some(enc) = o.get("encoded") {
            if o.len() != 1 {
                return Err(ProtocolError::new(
                    "a body with \"encoded\" must have no other fields",
                ));
            }
            let serde_json::Value::String(s) = enc else {
                return Err(ProtocolError::new("\"encoded\" must be a JSON string"));
            };
            let inner: serde_json::Value = serde_json::from_str(s)
                .map_err(|e| ProtocolError::new(format!("\"encoded\": malformed JSON: {e}")))?;
            return Ok(ActBody {
                value: decode(inner, "")?,
                encoded: true,
            });
        }
    }
    Ok(ActBody {
        value: decode(json, "")?,
        encoded: false,
    })
}

/// `path` locates errors in the document (`full_image: ...`).
pub fn decode(v: serde_json::Value, path: &str) -> Result<Value, ProtocolError> {
    Ok(match v {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Bool(b),
        serde_json::Value::Number(n) => {
            if let Some(i) = n.as_i64() {
                Value::Int(i as i128)
            } else if let Some(u) = n.as_u64() {
                Value::Int(u as i128)
            } else {
                Value::Float(n.as_f64().unwrap_or(f64::NAN))
            }
        }
        serde_json::Value::String(s) => Value::Str(s),
        serde_json::Value::Array(items) => super::decode_list(items, path, decode)?,
        serde_json::Value::Object(o) => {
            if o.contains_key("__numpy__") {
                return array(&o)
                    .map(Value::NdArray)
                    .map_err(|e| ProtocolError::at(path, e.0));
            }
            let mut out = Vec::with_capacity(o.len());
            for (k, v) in o {
                let v = decode(v, &super::child_path(path, &k))?;
                out.push((k, v));
            }
            Value::Map(out)
        }
    })
}

fn array(o: &serde_json::Map<String, serde_json::Value>) -> Result<NdArray, ProtocolError> {
    let data = match &o["__numpy__"] {
        serde_json::Value::String(s) => base64::engine::general_purpose::STANDARD
            .decode(s)
            .map_err(|e| ProtocolError::new(format!("\"__numpy__\" is not valid base64: {e}")))?,
        _ => return Err(ProtocolError::new("\"__numpy__\" must be a base64 string")),
    };
    let dtype = match o.get("dtype") {
        Some(serde_json::Value::String(s)) => s,
        Some(_) => return Err(ProtocolError::new("array dtype must be a string")),
        None => return Err(ProtocolError::new("array without a \"dtype\"")),
    };
    let (dtype, big) = DType::parse(dtype)?;
    let shape = match o.get("shape") {
        Some(serde_json::Value::Array(dims)) => {
            super::parse_shape(dims, serde_json::Value::as_u64)?
        }
        Some(_) => return Err(ProtocolError::new("array shape must be a list")),
        None => return Err(ProtocolError::new("array without a \"shape\"")),
    };
    NdArray::new(dtype, shape, data, big)
}

/// An array as json-numpy writes it.
pub fn encode_ndarray(a: &NdArray) -> serde_json::Value {
    serde_json::json!({
        "__numpy__": base64::engine::general_purpose::STANDARD.encode(a.data()),
        "dtype": a.dtype().numpy_str(),
        "shape": a.shape(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_encoded() {
        let a = NdArray::from_f32(vec![3], &[1.0, -2.0, 0.5]);
        let body = serde_json::json!({"state": encode_ndarray(&a), "instruction": "go"});
        let d = decode_body(body.to_string().as_bytes()).unwrap();
        assert!(!d.encoded);
        assert_eq!(d.value.lookup("state"), Some(&Value::NdArray(a.clone())));
        let wrapped = serde_json::json!({"encoded": body.to_string()});
        let d2 = decode_body(wrapped.to_string().as_bytes()).unwrap();
        assert!(d2.encoded);
        assert_eq!(d2.value, d.value);
    }

    #[test]
    fn bad_arrays() {
        let bad = serde_json::json!({"state": {"__numpy__": "!!", "dtype": "<f4", "shape": [1]}});
        let e = decode_body(bad.to_string().as_bytes()).unwrap_err();
        assert!(e.0.starts_with("state: "), "{e}");
        let short =
            serde_json::json!({"state": {"__numpy__": "AAAA", "dtype": "<f4", "shape": [2]}});
        assert!(decode_body(short.to_string().as_bytes())
            .unwrap_err()
            .0
            .contains("needs 8 bytes"));
        assert!(decode_body(b"{").is_err());
    }
}
