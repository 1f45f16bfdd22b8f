//! Bad input: every error names the file and the field, and says what was expected.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, BinaryArray, Float64Builder, ListBuilder, RecordBatch, StructArray,
};
use arrow::datatypes::{Field, Float32Type, Int64Type, Schema};
use avavla_data::{Dataset, FeatureMap};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

use crate::common::*;

const DATA: &str = "data/chunk-000/file-000.parquet";

pub(crate) fn assert_has(msg: &str, parts: &[&str]) {
    eprintln!("error message: {msg}");
    for p in parts {
        assert!(msg.contains(p), "expected {p:?} in: {msg}");
    }
}

/// Opening `dir` with the default feature map fails, with every one of `parts` in the message.
pub(crate) fn assert_open_fails(dir: &Path, parts: &[&str]) {
    let msg = Dataset::open(dir, &FeatureMap::default())
        .unwrap_err()
        .to_string();
    assert_has(&msg, parts);
}

pub(crate) fn edit_info(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
}

/// Rewrites one parquet file as `f(all its rows)`.
fn rewrite_file(path: &Path, f: impl FnOnce(RecordBatch) -> RecordBatch) {
    let reader = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap())
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = reader.map(Result::unwrap).collect();
    let batch = f(arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap());
    let mut w = ArrowWriter::try_new(File::create(path).unwrap(), batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

/// Rewrites one parquet file with column `name` replaced by `f(column)`.
pub(crate) fn rewrite_column(path: &Path, name: &str, f: impl FnOnce(&ArrayRef) -> ArrayRef) {
    rewrite_file(path, |batch| {
        let i = batch.schema().index_of(name).unwrap();
        let mut cols = batch.columns().to_vec();
        cols[i] = f(&cols[i]);
        let mut fields: Vec<Field> = batch
            .schema()
            .fields()
            .iter()
            .map(|f| f.as_ref().clone())
            .collect();
        fields[i] = Field::new(name, cols[i].data_type().clone(), true);
        RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap()
    });
}

fn fresh() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), None);
    dir
}

/// A fresh dataset whose data file has column `name` replaced by `f(column)`.
fn fresh_with_data_column(name: &str, f: impl FnOnce(&ArrayRef) -> ArrayRef) -> tempfile::TempDir {
    let dir = fresh();
    rewrite_column(&dir.path().join(DATA), name, f);
    dir
}

/// Purpose: a folder without meta/info.json says so, naming the file.
#[test]
fn missing_info_json() {
    let dir = tempfile::tempdir().unwrap();
    assert_open_fails(dir.path(), &["meta/info.json", "missing"]);
}

/// Purpose: a data file that the episode table points to but that is gone is named, and
/// so are a missing task table and a missing episode table.
#[test]
fn missing_data_file_and_tables() {
    let dir = fresh();
    std::fs::remove_file(dir.path().join(DATA)).unwrap();
    assert_open_fails(dir.path(), &[DATA, "missing"]);

    let dir = fresh();
    std::fs::remove_file(dir.path().join("meta/tasks.parquet")).unwrap();
    assert_open_fails(dir.path(), &["meta/tasks.parquet", "missing"]);

    let dir = fresh();
    std::fs::remove_dir_all(dir.path().join("meta/episodes")).unwrap();
    assert_open_fails(
        dir.path(),
        &["meta/episodes/chunk-000/file-000.parquet", "missing"],
    );
}

/// Purpose: a truncated data file and random bytes in place of the task table are
/// reported as corrupt parquet, naming the file.
#[test]
fn corrupt_parquet_files() {
    let dir = fresh();
    let path = dir.path().join(DATA);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    assert_open_fails(dir.path(), &[DATA, "not a parquet file or corrupt"]);

    let dir = fresh();
    std::fs::write(
        dir.path().join("meta/tasks.parquet"),
        b"PAR1 this is not parquet at all, just text PAR1",
    )
    .unwrap();
    assert_open_fails(
        dir.path(),
        &["meta/tasks.parquet", "not a parquet file or corrupt"],
    );
}

/// Purpose: a feature whose shape in info.json differs from the column (state [9] vs the
/// stored [8]) names the data file, the column, and both types.
#[test]
fn feature_shape_differs_from_info() {
    let dir = fresh();
    edit_info(dir.path(), |v| {
        v["features"]["observation.state"]["shape"] = serde_json::json!([9])
    });
    assert_open_fails(
        dir.path(),
        &[
            DATA,
            "column \"observation.state\"",
            "expected fixed_size_list<float>[9]",
            "found fixed_size_list<float>[8]",
        ],
    );
    // An image shape that disagrees is caught at open too, with episode and frame.
    let dir = fresh();
    edit_info(dir.path(), |v| {
        v["features"][CAM_WRIST]["shape"] = serde_json::json!([24, 32, 3])
    });
    assert_open_fails(
        dir.path(),
        &[
            DATA,
            CAM_WRIST,
            "episode 0 frame 0",
            "expected a 24x32 image",
            "found 32x24",
        ],
    );
}

/// Purpose: a state column of doubles gets "expected fixed_size_list<float>[8], found
/// list<double>" with the file name.
#[test]
fn wrong_column_type() {
    let dir = fresh_with_data_column("observation.state", |col| {
        let l = col.as_fixed_size_list();
        let vals = l.values().as_primitive::<Float32Type>();
        let mut b = ListBuilder::new(Float64Builder::new());
        for i in 0..l.len() {
            for j in 0..8 {
                b.values().append_value(vals.value(i * 8 + j) as f64);
            }
            b.append(true);
        }
        Arc::new(b.finish())
    });
    assert_open_fails(dir.path(), &[DATA, "column \"observation.state\": expected fixed_size_list<float>[8] (or list<float>), found list<double>"]);
}

/// Purpose: an image cell that is not a PNG names the file, column, episode and frame.
#[test]
fn undecodable_png() {
    let dir = fresh_with_data_column(CAM_MAIN, |col| {
        let st = col.as_struct();
        let old = st.column_by_name("bytes").unwrap().as_binary::<i32>();
        let mut cells: Vec<Vec<u8>> = (0..old.len()).map(|i| old.value(i).to_vec()).collect();
        cells[7] = b"definitely not a png".to_vec(); // episode 1, frame 2
        let bytes = BinaryArray::from_iter_values(cells.iter());
        Arc::new(StructArray::new(
            st.fields().clone(),
            vec![Arc::new(bytes), st.column(1).clone()],
            None,
        ))
    });
    assert_open_fails(
        dir.path(),
        &[DATA, CAM_MAIN, "episode 1 frame 2", "not a PNG"],
    );
}

/// Purpose: missing keys and unsupported versions of info.json are named as such.
#[test]
fn info_json_missing_key_and_old_version() {
    let dir = fresh();
    edit_info(dir.path(), |v| {
        v.as_object_mut().unwrap().remove("features");
    });
    assert_open_fails(dir.path(), &["meta/info.json: missing key \"features\""]);

    let dir = fresh();
    edit_info(dir.path(), |v| v["codebase_version"] = "v2.0".into());
    assert_open_fails(
        dir.path(),
        &[
            "meta/info.json",
            "codebase_version",
            "v2.0",
            "not supported yet",
        ],
    );

    let dir = fresh();
    std::fs::write(dir.path().join("meta/info.json"), "{ not json").unwrap();
    assert_open_fails(dir.path(), &["meta/info.json", "invalid JSON"]);
}

/// Purpose: feature-map configs reject unknown keys, and a key missing from the dataset
/// is reported with the features there are.
#[test]
fn feature_map_errors() {
    let err = serde_json::from_str::<FeatureMap>(r#"{"camera": ["observation.images.image"]}"#)
        .unwrap_err()
        .to_string();
    assert_has(&err, &["unknown field `camera`"]);
    let map: FeatureMap = serde_json::from_str(r#"{"action": "actions"}"#).unwrap();
    assert_eq!(map.cameras, FeatureMap::default().cameras);

    let dir = fresh();
    let err = Dataset::open(dir.path(), &map).unwrap_err().to_string();
    assert_has(
        &err,
        &[
            "meta/info.json",
            "feature map action \"actions\"",
            "observation.state",
        ],
    );
}

/// Purpose: a data file whose rows disagree with the episode table (an episode's length)
/// names the file and the episode.
#[test]
fn episode_length_mismatch() {
    let dir = fresh_with_data_column("episode_index", |col| {
        let mut v: Vec<i64> = col.as_primitive::<Int64Type>().values().to_vec();
        v[4] = 1; // last frame of episode 0 now claims episode 1
        Arc::new(arrow::array::Int64Array::from(v))
    });
    assert_open_fails(
        dir.path(),
        &[DATA, "episode 0", "(its length in meta/episodes)"],
    );
}

/// Purpose: the reader does not rely on row order: rows stored in reverse come back in
/// frame order; a duplicated frame_index is reported.
#[test]
fn rows_are_ordered_by_frame_index() {
    let dir = fresh();
    let before = Dataset::open(dir.path(), &FeatureMap::default()).unwrap();
    rewrite_file(&dir.path().join(DATA), |batch| {
        let rev = arrow::array::UInt32Array::from_iter_values((0..batch.num_rows() as u32).rev());
        let cols = batch
            .columns()
            .iter()
            .map(|c| arrow::compute::take(c, &rev, None).unwrap())
            .collect();
        RecordBatch::try_new(batch.schema(), cols).unwrap()
    });
    let after = Dataset::open(dir.path(), &FeatureMap::default()).unwrap();
    for (a, b) in before.episodes.iter().zip(&after.episodes) {
        assert_eq!(a.states, b.states);
        assert_eq!(a.actions, b.actions);
        assert_eq!(a.timestamps, b.timestamps);
        assert_eq!(a.cameras, b.cameras);
    }

    rewrite_column(&dir.path().join(DATA), "frame_index", |col| {
        let mut v: Vec<i64> = col.as_primitive::<Int64Type>().values().to_vec();
        let i = v.iter().position(|&f| f == 3).unwrap();
        v[i] = 2;
        Arc::new(arrow::array::Int64Array::from(v))
    });
    assert_open_fails(dir.path(), &[DATA, "column \"frame_index\"", "each once"]);
}
