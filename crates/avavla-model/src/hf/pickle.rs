//! PyTorch state dicts (`torch.save`'s zip of a pickle and raw storages), read without
//! running any pickle code.
//!
//! candle's pickle reader interprets the opcodes into a tree of objects and never calls
//! anything, but it skips entries it does not understand in silence. Here the tree is
//! checked first: every global it names must be one of the few a state dict of tensors
//! needs ([`ALLOWED_GLOBALS`]), the top level must be a dict of names to tensors (plus the
//! `_metadata` that `state_dict()` attaches), and only then are the tensors read. A pickle
//! that names anything else (`posix.system`, `builtins.eval`, ...) is refused with the
//! file and the global named.

use std::io::{BufReader, Read};
use std::path::Path;

use candle_core::pickle::{Object, PthTensors, Stack, TensorInfo};
use candle_core::Tensor;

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

/// The tensor names of a checked state dict, in file order.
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

/// The tensors of a `torch.save`d state dict, in file order, with their dtypes as stored.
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
