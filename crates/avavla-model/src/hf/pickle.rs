//! PyTorch state dicts (`torch.save`'s zip of a pickle and raw storages), read without
//! running any pickle code, and written ([`write_state_dict`]) in the layout torch 2.x
//! writes, naming only [`ALLOWED_GLOBALS`].
//!
//! candle's pickle reader interprets the opcodes into a tree of objects and never calls
//! anything, but it skips entries it does not understand in silence. Here the tree is
//! checked first: every global it names must be one of the few a state dict of tensors
//! needs ([`ALLOWED_GLOBALS`]), the top level must be a dict of names to tensors (plus the
//! `_metadata` that `state_dict()` attaches), and only then are the tensors read. A pickle
//! that names anything else (`posix.system`, `builtins.eval`, ...) is refused with the
//! file and the global named.

use std::io::{BufReader, Read, Write};
use std::path::Path;

use candle_core::pickle::{Object, PthTensors, Stack, TensorInfo};
use candle_core::{DType, Tensor};
use safetensors::View;

use crate::error::{ModelError, Result};

/// The globals a pickled state dict of plain tensors refers to (torch 2.x, protocol 2).
pub const ALLOWED_GLOBALS: &[(&str, &str)] = &[
    ("collections", "OrderedDict"),
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_parameter"),
    ("torch", "FloatStorage"),
    ("torch", "BFloat16Storage"),
    ("torch", "HalfStorage"),
    ("torch", "DoubleStorage"),
    ("torch", "LongStorage"),
    ("torch", "ByteStorage"),
];

/// The entry `state_dict()` adds beside the tensors (per-module version numbers).
const METADATA_KEY: &str = "_metadata";

fn refuse(path: &Path, message: impl Into<String>) -> ModelError {
    ModelError::Checkpoint {
        dir: path.to_path_buf(),
        message: message.into(),
    }
}

/// The largest `data.pkl` read: a state dict's pickle holds names and shapes only (the 7B
/// action head's is a few kB); anything far larger is not one.
const MAX_PICKLE_BYTES: u64 = 64 << 20;
/// The deepest nesting walked: a state dict is a dict of tensor records a few levels deep.
const MAX_DEPTH: usize = 64;

type Zip = zip::ZipArchive<BufReader<std::fs::File>>;

fn open_zip(path: &Path) -> Result<Zip> {
    let file = std::fs::File::open(path).map_err(|e| ModelError::io(path, e))?;
    zip::ZipArchive::new(BufReader::new(file))
        .map_err(|e| refuse(path, format!("not a PyTorch zip file: {e}")))
}

/// The pickle inside the zip (`<archive>/data.pkl`), parsed into candle's object tree.
fn parse_pickle(path: &Path, zip: &mut Zip) -> Result<Object> {
    let names: Vec<String> = zip
        .file_names()
        .filter_map(|n| n.ok().map(|n| n.into_owned()))
        .filter(|n| n.ends_with("/data.pkl") || n == "data.pkl")
        .collect();
    let [name] = names.as_slice() else {
        return Err(refuse(
            path,
            format!("expected one data.pkl in the zip, found {}", names.len()),
        ));
    };
    let mut bytes = Vec::new();
    zip.by_name(name)
        .and_then(|f| {
            if f.size() > MAX_PICKLE_BYTES {
                return Err(zip::result::ZipError::InvalidArchive(
                    "data.pkl is too large for a state dict".into(),
                ));
            }
            Ok(f.take(MAX_PICKLE_BYTES).read_to_end(&mut bytes)?)
        })
        .map_err(|e| refuse(path, format!("{name}: {e}")))?;
    let mut stack = Stack::empty();
    stack
        .read_loop(&mut bytes.as_slice())
        .and_then(|_| stack.finalize())
        .map_err(|e| refuse(path, format!("{name}: not a readable pickle: {e}")))
}

/// Every global (module, name) the tree refers to; `false` when it nests deeper than
/// [`MAX_DEPTH`].
fn globals(obj: &Object, depth: usize, out: &mut Vec<(String, String)>) -> bool {
    if depth > MAX_DEPTH {
        return false;
    }
    let mut walk = |o: &Object| globals(o, depth + 1, out);
    match obj {
        Object::Class {
            module_name,
            class_name,
        } => {
            out.push((module_name.clone(), class_name.clone()));
            true
        }
        Object::Tuple(v) | Object::List(v) => v.iter().all(walk),
        Object::Dict(kv) => kv.iter().all(|(k, v)| walk(k) && walk(v)),
        Object::Reduce { callable, args } | Object::Build { callable, args } => {
            walk(callable) && walk(args)
        }
        Object::PersistentLoad(o) => walk(o),
        _ => true,
    }
}

/// The tensor names of a checked state dict, in the order of candle's object tree.
fn tensor_names(path: &Path, obj: Object) -> Result<Vec<String>> {
    let mut found = Vec::new();
    if !globals(&obj, 0, &mut found) {
        return Err(refuse(
            path,
            format!("the pickle nests deeper than {MAX_DEPTH} levels: not a state dict"),
        ));
    }
    if let Some((m, c)) = found
        .iter()
        .find(|(m, c)| !ALLOWED_GLOBALS.contains(&(m.as_str(), c.as_str())))
    {
        return Err(refuse(
            path,
            format!("the pickle imports {m}.{c}, which a state dict of tensors never does: refused, nothing was run"),
        ));
    }
    let Object::Dict(entries) = obj else {
        return Err(refuse(
            path,
            "the pickle is not a state dict (a dict of tensors)",
        ));
    };
    let dir = Path::new("");
    let mut names = Vec::new();
    for (key, value) in entries {
        let Object::Unicode(name) = key.clone() else {
            return Err(refuse(
                path,
                format!("state dict key {key:?} is not a string"),
            ));
        };
        if name == METADATA_KEY {
            continue;
        }
        match value.into_tensor_info(key, dir) {
            Ok(Some(_)) => names.push(name),
            _ => return Err(refuse(path, format!("entry {name} is not a tensor"))),
        }
    }
    Ok(names)
}

/// Checks that the storage entry holds every byte the tensor's layout reads, before
/// anything is allocated for it.
fn check_storage(path: &Path, zip: &mut Zip, name: &str, info: &TensorInfo) -> Result<()> {
    let need = info.layout.start_offset() as u64
        + (info.layout.shape().elem_count() * info.dtype.size_in_bytes()) as u64;
    let have = zip
        .by_name(&info.path)
        .map(|f| f.size())
        .map_err(|e| refuse(path, format!("tensor {name}: storage {}: {e}", info.path)))?;
    if need > have {
        return Err(refuse(
            path,
            format!(
                "tensor {name}: shape {:?} needs {need} bytes, its storage {} has {have}",
                info.layout.dims(),
                info.path
            ),
        ));
    }
    Ok(())
}

/// The tensors of a `torch.save`d state dict (in the order candle's pickle reader gives a
/// dict's entries, which is not the file's), with their dtypes as stored.
pub fn read_state_dict(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let mut zip = open_zip(path)?;
    let names = tensor_names(path, parse_pickle(path, &mut zip)?)?;
    let pth = PthTensors::new(path, None).map_err(|e| refuse(path, e.to_string()))?;
    names
        .into_iter()
        .map(|name| {
            let info = pth
                .tensor_infos()
                .get(&name)
                .ok_or_else(|| refuse(path, format!("tensor {name}: not found")))?;
            check_storage(path, &mut zip, &name, info)?;
            match pth.get(&name) {
                Ok(Some(t)) => Ok((name, t)),
                Ok(None) => Err(refuse(path, format!("tensor {name}: not found"))),
                Err(e) => Err(refuse(path, format!("tensor {name}: {e}"))),
            }
        })
        .collect()
}

/// The storage class `torch.save` names for a dtype (one of [`ALLOWED_GLOBALS`]).
fn storage_class(dtype: DType) -> Option<&'static str> {
    match dtype {
        DType::F32 => Some("FloatStorage"),
        DType::BF16 => Some("BFloat16Storage"),
        DType::F16 => Some("HalfStorage"),
        DType::F64 => Some("DoubleStorage"),
        DType::I64 => Some("LongStorage"),
        _ => None,
    }
}

/// The opcodes of pickle protocol 2 that a state dict of tensors needs, as CPython's
/// `pickle` writes them (without the memo: every global is written out each time, which
/// any unpickler reads the same).
struct Pickler(Vec<u8>);

impl Pickler {
    const PROTO: u8 = 0x80;
    const GLOBAL: u8 = b'c';
    const MARK: u8 = b'(';
    const TUPLE: u8 = b't';
    const EMPTY_TUPLE: u8 = b')';
    const REDUCE: u8 = b'R';
    const SETITEMS: u8 = b'u';
    const BINPERSID: u8 = b'Q';
    const BINUNICODE: u8 = b'X';
    const BININT1: u8 = b'K';
    const BININT2: u8 = b'M';
    const BININT: u8 = b'J';
    const LONG1: u8 = 0x8a;
    const NEWFALSE: u8 = 0x89;
    const STOP: u8 = b'.';

    fn global(&mut self, module: &str, name: &str) {
        debug_assert!(ALLOWED_GLOBALS.contains(&(module, name)));
        self.0.push(Self::GLOBAL);
        self.0
            .extend_from_slice(format!("{module}\n{name}\n").as_bytes());
    }

    fn str(&mut self, s: &str) {
        self.0.push(Self::BINUNICODE);
        self.0.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.0.extend_from_slice(s.as_bytes());
    }

    fn int(&mut self, n: usize) {
        if let Ok(n) = u8::try_from(n) {
            self.0.extend_from_slice(&[Self::BININT1, n]);
        } else if let Ok(n) = u16::try_from(n) {
            self.0.push(Self::BININT2);
            self.0.extend_from_slice(&n.to_le_bytes());
        } else if let Ok(n) = i32::try_from(n) {
            self.0.push(Self::BININT);
            self.0.extend_from_slice(&n.to_le_bytes());
        } else {
            // Two's complement, little-endian, 8 bytes (the top bit of a usize below 2^63
            // is clear, so the value stays positive).
            self.0.extend_from_slice(&[Self::LONG1, 8]);
            self.0.extend_from_slice(&(n as u64).to_le_bytes());
        }
    }

    fn tuple_of_ints(&mut self, v: &[usize]) {
        if v.is_empty() {
            self.0.push(Self::EMPTY_TUPLE);
            return;
        }
        self.0.push(Self::MARK);
        v.iter().for_each(|&n| self.int(n));
        self.0.push(Self::TUPLE);
    }

    /// `collections.OrderedDict()`.
    fn empty_ordered_dict(&mut self) {
        self.global("collections", "OrderedDict");
        self.0.extend_from_slice(&[Self::EMPTY_TUPLE, Self::REDUCE]);
    }

    /// `torch._utils._rebuild_tensor_v2(storage, 0, size, stride, False, OrderedDict())`,
    /// the storage being the persistent id `("storage", class, key, "cpu", numel)`.
    fn tensor(&mut self, class: &str, key: &str, dims: &[usize]) {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.0.extend_from_slice(&[Self::MARK, Self::MARK]);
        self.str("storage");
        self.global("torch", class);
        self.str(key);
        self.str("cpu");
        self.int(dims.iter().product());
        self.0.extend_from_slice(&[Self::TUPLE, Self::BINPERSID]);
        self.int(0);
        self.tuple_of_ints(dims);
        // Row-major (contiguous) strides.
        let mut strides = vec![1; dims.len()];
        for i in (0..dims.len().saturating_sub(1)).rev() {
            strides[i] = strides[i + 1] * dims[i + 1];
        }
        self.tuple_of_ints(&strides);
        self.0.push(Self::NEWFALSE);
        self.empty_ordered_dict();
        self.0.extend_from_slice(&[Self::TUPLE, Self::REDUCE]);
    }
}

/// The pickle of an `OrderedDict` of `(name, storage class, dims)`, storage `i` under key
/// `"i"`: what `torch.save(state_dict)` writes, less the `_metadata` attribute (module
/// versions, which `load_state_dict` does without).
fn state_dict_pickle(entries: &[(&str, &str, &[usize])]) -> Vec<u8> {
    let mut p = Pickler(vec![Pickler::PROTO, 2]);
    p.empty_ordered_dict();
    p.0.push(Pickler::MARK);
    for (i, (name, class, dims)) in entries.iter().enumerate() {
        p.str(name);
        p.tensor(class, &i.to_string(), dims);
    }
    p.0.extend_from_slice(&[Pickler::SETITEMS, Pickler::STOP]);
    p.0
}

/// Writes `tensors` as `torch.save` (torch 2.x) writes a state dict: a zip of stored
/// (uncompressed) entries under a folder named after the file, `data.pkl`,
/// `.format_version`, `.storage_alignment`, `byteorder`, one `data/{i}` per tensor (its
/// little-endian bytes, 64-byte aligned as torch aligns them) and `version`. (torch also
/// writes a random `.data/serialization_id`, which its reader does not need.)
pub fn write_state_dict(path: &Path, tensors: &[(String, Tensor)]) -> Result<()> {
    let archive = path
        .file_stem()
        .map_or("archive".to_string(), |s| s.to_string_lossy().into_owned());
    let mut entries = Vec::new();
    for (name, t) in tensors {
        let class = storage_class(t.dtype()).ok_or_else(|| {
            refuse(
                path,
                format!("tensor {name}: dtype {:?} is not written", t.dtype()),
            )
        })?;
        entries.push((name.as_str(), class, t.dims()));
    }
    let pickle = state_dict_pickle(&entries);
    let file = std::fs::File::create(path).map_err(|e| ModelError::io(path, e))?;
    let mut zip = zip::ZipWriter::new(std::io::BufWriter::new(file));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .with_alignment(64);
    let write = || -> std::result::Result<(), zip::result::ZipError> {
        let mut put = |name: String, bytes: &[u8]| {
            zip.start_file(format!("{archive}/{name}"), opts)?;
            zip.write_all(bytes).map_err(zip::result::ZipError::from)
        };
        put("data.pkl".into(), &pickle)?;
        put(".format_version".into(), b"1")?;
        put(".storage_alignment".into(), b"64")?;
        put("byteorder".into(), b"little")?;
        for (i, (_, t)) in tensors.iter().enumerate() {
            let t = t.contiguous().map_err(std::io::Error::other)?;
            put(format!("data/{i}"), &t.data())?;
        }
        put("version".into(), b"3\n")?;
        zip.finish().map(|_| ())
    };
    write().map_err(|e| refuse(path, format!("writing the zip: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use std::collections::HashMap;

    /// Every integer width of the pickle (BININT1, BININT2, BININT), a scalar, and each dtype
    /// written, read back bit for bit by the checked reader in the order written.
    #[test]
    fn written_state_dicts_read_back_exactly() {
        let dev = Device::Cpu;
        let ramp = |n: usize| Tensor::arange(0f32, n as f32, &dev).unwrap() * 0.37;
        let tensors = vec![
            (
                "module.b.weight".to_string(),
                ramp(6).unwrap().reshape((2, 3)).unwrap(),
            ),
            (
                "module.a.wide".to_string(),
                ramp(70_000).unwrap().reshape((1, 70_000)).unwrap(),
            ),
            (
                "module.c.scalar".to_string(),
                Tensor::new(1.5f32, &dev).unwrap(),
            ),
            (
                "module.d.bf16".to_string(),
                ramp(300).unwrap().to_dtype(DType::BF16).unwrap(),
            ),
            (
                "module.e.f16".to_string(),
                ramp(5).unwrap().to_dtype(DType::F16).unwrap(),
            ),
            (
                "module.f.position_ids".to_string(),
                Tensor::new(&[3i64, -4, 1 << 40], &dev).unwrap(),
            ),
        ];
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("x--1_checkpoint.pt");
        write_state_dict(&path, &tensors).unwrap();
        // (candle's reader gives a dict's entries in reverse; torch.load keeps the order written.)
        let back: HashMap<String, Tensor> = read_state_dict(&path).unwrap().into_iter().collect();
        assert_eq!(back.len(), tensors.len());
        for (name, want) in &tensors {
            let got = &back[name];
            assert_eq!(
                (got.dtype(), got.dims()),
                (want.dtype(), want.dims()),
                "{name}"
            );
            let bytes = |t: &Tensor| t.data().into_owned();
            assert_eq!(bytes(got), bytes(want), "{name}");
        }
        // The layout torch 2.x writes: one folder named after the file, storages aligned.
        let mut zip = open_zip(&path).unwrap();
        let names: Vec<String> = zip.file_names().map(|n| n.unwrap().into_owned()).collect();
        assert_eq!(names[0], "x--1_checkpoint/data.pkl");
        assert!(names.contains(&"x--1_checkpoint/version".to_string()));
        for i in 0..tensors.len() {
            let entry = zip.by_name(&format!("x--1_checkpoint/data/{i}")).unwrap();
            assert_eq!(
                entry.data_start().unwrap() % 64,
                0,
                "data/{i} is not aligned"
            );
        }
    }

    #[test]
    fn integer_tensors_are_not_written() {
        let t = Tensor::new(&[1u32, 2], &Device::Cpu).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let e = write_state_dict(&tmp.path().join("x.pt"), &[("k".into(), t)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("tensor k: dtype U32 is not written"), "{e}");
    }
}
