//! Decoding of the Arrow columns of LeRobot parquet files, for the reader.
//!
//! [`read_parquet`] opens a file and reads only the wanted root columns; a [`Batch`] then
//! decodes them by name to plain values: integers as `i64`, float scalars as `f32`, vector
//! features frame-major, image structs as their PNG bytes, strings and lists of strings.
//! The Arrow types LeRobot, pyarrow and pandas write are all accepted (int32/uint ids,
//! double timestamps, `list` or `fixed_size_list` vectors, large and view variants). Every
//! error names the file and the column, and for a wrong type what was expected and found.

use std::fs::File;
use std::path::Path;

use arrow::array::{
    Array, ArrayAccessor, ArrayIter, ArrayRef, AsArray, GenericListArray, OffsetSizeTrait,
    RecordBatch,
};
use arrow::datatypes::{
    ArrowPrimitiveType, DataType, Fields, Float32Type, Float64Type, Int32Type, Int64Type,
    SchemaRef, UInt32Type, UInt64Type,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use super::arrow_type_name;
use crate::error::{arrow_error, missing_or_io, parquet_error};
use crate::error::{DataError, Result};

/// Opens `path` as a parquet file; `what` says in the error what a missing file is.
pub(super) fn open_parquet(
    path: &Path,
    what: &str,
) -> Result<ParquetRecordBatchReaderBuilder<File>> {
    let file = File::open(path).map_err(missing_or_io(path, what))?;
    ParquetRecordBatchReaderBuilder::try_new(file).map_err(parquet_error(path))
}

/// Opens a parquet file and reads the root columns `required` (all must exist) and those
/// of `optional` that exist. `check` sees the file's Arrow schema before anything is
/// decoded, so a wrong column type is reported without reading a whole file of images.
pub(super) fn read_parquet(
    path: &Path,
    required: &[&str],
    optional: &[&str],
    check: impl FnOnce(&SchemaRef) -> Result<()>,
) -> Result<(SchemaRef, Vec<RecordBatch>)> {
    let builder = open_parquet(path, "a parquet file the dataset refers to")?;
    let schema = builder.schema().clone();
    let roots = root_indices(path, &schema, required, optional)?;
    check(&schema)?;
    // Feature names contain dots, so dotted leaf paths would be ambiguous: select by root index.
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder
        .with_projection(mask)
        .with_batch_size(1024)
        .build()
        .map_err(parquet_error(path))?;
    let batches = reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(arrow_error(path))?;
    Ok((schema, batches))
}

/// The indices of the root columns to read: those of `optional` that exist, then those of
/// `required`, each of which must exist.
fn root_indices(
    path: &Path,
    schema: &SchemaRef,
    required: &[&str],
    optional: &[&str],
) -> Result<Vec<usize>> {
    let mut roots = Vec::with_capacity(required.len() + optional.len());
    roots.extend(
        optional
            .iter()
            .filter_map(|name| schema.index_of(name).ok()),
    );
    for name in required {
        let i = schema
            .index_of(name)
            .map_err(|_| missing_column(path, name, schema.fields()))?;
        roots.push(i);
    }
    Ok(roots)
}

/// The error for a column `name` that is not among `fields`, listing those there are.
fn missing_column(path: &Path, name: &str, fields: &Fields) -> DataError {
    DataError::MissingColumn {
        path: path.to_path_buf(),
        column: name.to_string(),
        present: fields
            .iter()
            .map(|f| f.name().as_str())
            .collect::<Vec<_>>()
            .join(", "),
    }
}

/// One record batch read from the parquet file `path`, decoded column by column by name.
#[derive(Clone, Copy)]
pub(super) struct Batch<'a> {
    path: &'a Path,
    batch: &'a RecordBatch,
}

impl<'a> Batch<'a> {
    pub(super) fn new(path: &'a Path, batch: &'a RecordBatch) -> Self {
        Batch { path, batch }
    }

    /// The file the batch was read from (for error messages).
    pub(super) fn path(&self) -> &'a Path {
        self.path
    }

    fn column(&self, name: &str) -> Result<&'a ArrayRef> {
        self.batch
            .column_by_name(name)
            .ok_or_else(|| missing_column(self.path, name, self.batch.schema().fields()))
    }

    /// An integer column as `i64` (LeRobot writes int64; int32/uint are accepted too).
    pub(super) fn ints(&self, name: &str) -> Result<Vec<i64>> {
        ints(self.path, name, self.column(name)?)
    }

    /// A float scalar column as `f32` (float; double accepted for timestamps).
    pub(super) fn floats(&self, name: &str) -> Result<Vec<f32>> {
        floats(self.path, name, self.column(name)?)
    }

    /// A float scalar column as `f64` (double; float accepted): times in a video file,
    /// which outgrow `f32`'s precision within a long packed file.
    pub(super) fn doubles(&self, name: &str) -> Result<Vec<f64>> {
        let (path, arr) = (self.path, self.column(name)?);
        no_nulls(path, name, arr)?;
        Ok(match arr.data_type() {
            DataType::Float64 => arr.as_primitive::<Float64Type>().values().to_vec(),
            DataType::Float32 => convert::<Float32Type, _>(arr, f64::from),
            other => return Err(type_error(path, name, "double", other)),
        })
    }

    /// A vector feature column of `dim` floats per row, frame-major.
    pub(super) fn vectors(&self, name: &str, dim: usize) -> Result<Vec<f32>> {
        vectors(self.path, name, self.column(name)?, dim)
    }

    /// The `bytes` child of an image struct column, per row (`None` where null).
    pub(super) fn image_bytes(&self, name: &str) -> Result<Vec<Option<Vec<u8>>>> {
        image_bytes(self.path, name, self.column(name)?)
    }

    /// A string column (string, large_string or string_view).
    pub(super) fn strings(&self, name: &str) -> Result<Vec<String>> {
        strings(self.path, name, self.column(name)?)
    }

    /// A `list<string>` column, per row.
    pub(super) fn string_lists(&self, name: &str) -> Result<Vec<Vec<String>>> {
        string_lists(self.path, name, self.column(name)?)
    }
}

fn no_nulls(path: &Path, name: &str, arr: &dyn Array) -> Result<()> {
    if arr.null_count() > 0 {
        return Err(DataError::invalid(
            path,
            format!("column \"{name}\""),
            "no null values",
            format!("{} nulls", arr.null_count()),
        ));
    }
    Ok(())
}

fn type_error(path: &Path, name: &str, expected: impl Into<String>, found: &DataType) -> DataError {
    DataError::ColumnType {
        path: path.to_path_buf(),
        column: name.to_string(),
        expected: expected.into(),
        found: arrow_type_name(found),
    }
}

/// The values of a primitive column of Arrow type `T`, each converted by `f`.
fn convert<T: ArrowPrimitiveType, U>(arr: &ArrayRef, f: impl Fn(T::Native) -> U) -> Vec<U> {
    arr.as_primitive::<T>()
        .values()
        .iter()
        .map(|&v| f(v))
        .collect()
}

fn ints(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<i64>> {
    no_nulls(path, name, arr)?;
    Ok(match arr.data_type() {
        DataType::Int64 => arr.as_primitive::<Int64Type>().values().to_vec(),
        DataType::Int32 => convert::<Int32Type, _>(arr, i64::from),
        DataType::UInt32 => convert::<UInt32Type, _>(arr, i64::from),
        DataType::UInt64 => arr
            .as_primitive::<UInt64Type>()
            .values()
            .iter()
            .map(|&v| {
                i64::try_from(v).map_err(|_| {
                    DataError::invalid(
                        path,
                        format!("column \"{name}\""),
                        "values below 2^63",
                        v.to_string(),
                    )
                })
            })
            .collect::<Result<_>>()?,
        other => return Err(type_error(path, name, "int64", other)),
    })
}

fn floats(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<f32>> {
    no_nulls(path, name, arr)?;
    Ok(match arr.data_type() {
        DataType::Float32 => arr.as_primitive::<Float32Type>().values().to_vec(),
        DataType::Float64 => convert::<Float64Type, _>(arr, |v| v as f32),
        other => return Err(type_error(path, name, "float", other)),
    })
}

/// Checks a vector feature's column type: `fixed_size_list<float>[dim]` or `list<float>`.
pub(super) fn check_vector_type(path: &Path, name: &str, dt: &DataType, dim: usize) -> Result<()> {
    let ok = match dt {
        DataType::FixedSizeList(f, n) => *f.data_type() == DataType::Float32 && *n as usize == dim,
        DataType::List(f) | DataType::LargeList(f) => *f.data_type() == DataType::Float32,
        _ => false,
    };
    if ok {
        Ok(())
    } else {
        Err(type_error(
            path,
            name,
            format!("fixed_size_list<float>[{dim}] (or list<float>)"),
            dt,
        ))
    }
}

fn vectors(path: &Path, name: &str, arr: &ArrayRef, dim: usize) -> Result<Vec<f32>> {
    check_vector_type(path, name, arr.data_type(), dim)?;
    no_nulls(path, name, arr)?;
    let mut out = Vec::with_capacity(arr.len() * dim);
    match arr.data_type() {
        DataType::FixedSizeList(..) => {
            let list = arr.as_fixed_size_list();
            no_nulls(path, name, list.values())?;
            let values = list.values().as_primitive::<Float32Type>().values();
            for i in 0..list.len() {
                let start = list.value_offset_at(i);
                out.extend_from_slice(&values[start..start + dim]);
            }
        }
        DataType::List(_) => list_rows(path, name, arr.as_list::<i32>(), dim, &mut out)?,
        DataType::LargeList(_) => list_rows(path, name, arr.as_list::<i64>(), dim, &mut out)?,
        _ => unreachable!("checked by check_vector_type"),
    }
    Ok(out)
}

/// Appends the rows of a `list<float>` column to `out`; every row must hold `dim` values.
fn list_rows<O: OffsetSizeTrait>(
    path: &Path,
    name: &str,
    list: &GenericListArray<O>,
    dim: usize,
    out: &mut Vec<f32>,
) -> Result<()> {
    no_nulls(path, name, list.values())?;
    let values = list.values().as_primitive::<Float32Type>().values();
    for (i, w) in list.value_offsets().windows(2).enumerate() {
        let (s, e) = (w[0].as_usize(), w[1].as_usize());
        if e - s != dim {
            return Err(DataError::invalid(
                path,
                format!("column \"{name}\" row {i}"),
                format!("{dim} values"),
                format!("{}", e - s),
            ));
        }
        out.extend_from_slice(&values[s..e]);
    }
    Ok(())
}

const IMAGE_TYPE: &str = "struct<bytes: binary, path: string>";

fn image_bytes(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<Option<Vec<u8>>>> {
    let Some(st) = arr.as_struct_opt() else {
        return Err(type_error(path, name, IMAGE_TYPE, arr.data_type()));
    };
    let Some(bytes) = st.column_by_name("bytes") else {
        return Err(type_error(path, name, IMAGE_TYPE, arr.data_type()));
    };
    let n = st.len();
    let valid = |i: usize| st.is_valid(i) && bytes.is_valid(i);
    Ok(match bytes.data_type() {
        DataType::Binary => binary_cells(n, valid, bytes.as_binary::<i32>()),
        DataType::LargeBinary => binary_cells(n, valid, bytes.as_binary::<i64>()),
        DataType::BinaryView => binary_cells(n, valid, bytes.as_binary_view()),
        _ => return Err(type_error(path, name, IMAGE_TYPE, arr.data_type())),
    })
}

/// The first `n` cells of a binary column, `None` where `valid` says the row is null.
fn binary_cells<'a>(
    n: usize,
    valid: impl Fn(usize) -> bool,
    cells: impl ArrayAccessor<Item = &'a [u8]>,
) -> Vec<Option<Vec<u8>>> {
    (0..n)
        .map(|i| valid(i).then(|| cells.value(i).to_vec()))
        .collect()
}

fn strings(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<String>> {
    no_nulls(path, name, arr)?;
    Ok(match arr.data_type() {
        DataType::Utf8 => owned_strings(arr.as_string::<i32>()),
        DataType::LargeUtf8 => owned_strings(arr.as_string::<i64>()),
        DataType::Utf8View => owned_strings(arr.as_string_view()),
        other => return Err(type_error(path, name, "string", other)),
    })
}

/// Every cell of a string column as an owned string (empty where null).
fn owned_strings<'a>(cells: impl ArrayAccessor<Item = &'a str>) -> Vec<String> {
    ArrayIter::new(cells)
        .map(|s| s.unwrap_or_default().to_string())
        .collect()
}

/// Whether `dt` is one of Arrow's string types.
pub(super) fn is_string(dt: &DataType) -> bool {
    matches!(
        dt,
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View
    )
}

fn string_lists(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<Vec<String>>> {
    no_nulls(path, name, arr)?;
    let (values, offsets) = match arr.data_type() {
        DataType::List(f) if is_string(f.data_type()) => list_parts(arr.as_list::<i32>()),
        DataType::LargeList(f) if is_string(f.data_type()) => list_parts(arr.as_list::<i64>()),
        other => return Err(type_error(path, name, "list<string>", other)),
    };
    let flat = strings(path, name, values)?;
    Ok(offsets
        .windows(2)
        .map(|w| flat[w[0]..w[1]].to_vec())
        .collect())
}

/// The child values of a list column and its offsets.
fn list_parts<O: OffsetSizeTrait>(list: &GenericListArray<O>) -> (&ArrayRef, Vec<usize>) {
    (
        list.values(),
        list.value_offsets().iter().map(|o| o.as_usize()).collect(),
    )
}
