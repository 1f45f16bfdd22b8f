//! Writer -> reader: what goes in comes out, in the documented layout.

use avavla_data::{Dataset, FeatureMap, LeRobotWriter, ReadOptions, WriterConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::common::*;

/// Purpose: every value, frame, image and task survives a write and a read, and the
/// meta files carry the documented keys. Fails on any lossy or misordered column.
#[test]
fn round_trip_keeps_values_frames_images_and_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let written = write_small(dir.path(), None);
    let ds = Dataset::open(dir.path(), &FeatureMap::default()).unwrap();

    assert_eq!(ds.tasks, written.tasks);
    assert_eq!(ds.episodes.len(), 3);
    assert_eq!((ds.state_dim, ds.action_dim), (8, 7));
    assert_eq!(ds.image_shapes, vec![(16, 16), (32, 24)]);
    assert_eq!(ds.num_frames(), 17);
    for (e, (ep, (task, frames))) in ds.episodes.iter().zip(&written.episodes).enumerate() {
        assert_eq!(ep.index, e as u64);
        assert_eq!(&ep.task, task);
        assert_eq!(ep.len(), frames.len());
        let t = written.tasks.iter().position(|x| x == task).unwrap();
        assert!(ep.task_indices.iter().all(|&i| i == t));
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(
                ep.state(k),
                f.state.as_slice(),
                "episode {e} frame {k} state"
            );
            assert_eq!(
                ep.action(k),
                f.action.as_slice(),
                "episode {e} frame {k} action"
            );
            assert!((ep.timestamps[k] - k as f32 / 10.0).abs() < 1e-6);
            for (c, cam) in written.cameras.iter().enumerate() {
                let img = ep.image(c, k).unwrap();
                assert_eq!((img.height, img.width), (cam.height, cam.width));
                assert_eq!(img.data, f.images[c], "episode {e} frame {k} camera {c}");
            }
        }
    }

    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["fps"], 10);
    assert_eq!(info["total_episodes"], 3);
    assert_eq!(info["total_frames"], 17);
    assert_eq!(info["total_tasks"], 2);
    assert_eq!(info["splits"]["train"], "0:3");
    assert!(info["video_path"].is_null());
    assert_eq!(
        info["data_path"],
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    );
    assert_eq!(info["features"][CAM_WRIST]["dtype"], "image");
    assert_eq!(
        info["features"][CAM_WRIST]["shape"],
        serde_json::json!([32, 24, 3])
    );
    assert_eq!(info["features"]["action"]["shape"], serde_json::json!([7]));

    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("meta/stats.json")).unwrap())
            .unwrap();
    for key in ["min", "max", "mean", "std", "count", "q01", "q99"] {
        assert!(stats["action"][key].is_array(), "stats.json action.{key}");
        assert!(
            stats["observation.state"][key].is_array(),
            "stats.json observation.state.{key}"
        );
    }
    assert_eq!(stats["action"]["count"], serde_json::json!([17]));
    assert_eq!(stats["action"]["q01"].as_array().unwrap().len(), 7);
    // lerobot's image statistics: shape (3, 1, 1), in [0, 1].
    assert_eq!(stats[CAM_MAIN]["mean"].as_array().unwrap().len(), 3);
    let m = stats[CAM_MAIN]["mean"][0][0][0].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&m));
    let max_action0 = written
        .episodes
        .iter()
        .flat_map(|(_, f)| f.iter().map(|r| r.action[0]))
        .fold(f32::MIN, f32::max);
    assert_eq!(
        stats["action"]["max"][0].as_f64().unwrap(),
        max_action0 as f64
    );
}

/// Purpose: the parquet schemas are the lerobot ones (column names and Arrow types), and
/// the episode table has its bookkeeping and per-episode stats columns.
#[test]
fn written_files_have_lerobot_columns_and_types() {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), None);
    let schema = |rel: &str| {
        let f = std::fs::File::open(dir.path().join(rel)).unwrap();
        ParquetRecordBatchReaderBuilder::try_new(f)
            .unwrap()
            .schema()
            .clone()
    };
    let ty = |s: &arrow::datatypes::Schema, c: &str| {
        avavla_data::lerobot::arrow_type_name(s.field_with_name(c).unwrap().data_type())
    };

    let data = schema("data/chunk-000/file-000.parquet");
    assert_eq!(ty(&data, CAM_MAIN), "struct<bytes: binary, path: string>");
    assert_eq!(ty(&data, "observation.state"), "fixed_size_list<float>[8]");
    assert_eq!(ty(&data, "action"), "fixed_size_list<float>[7]");
    assert_eq!(ty(&data, "timestamp"), "float");
    for c in ["frame_index", "episode_index", "index", "task_index"] {
        assert_eq!(ty(&data, c), "int64");
    }
    let tasks = schema("meta/tasks.parquet");
    assert_eq!(ty(&tasks, "task_index"), "int64");
    assert_eq!(ty(&tasks, "task"), "string");
    // pandas metadata so that lerobot's pd.read_parquet gets the task string as the index.
    let pandas = tasks.metadata().get("pandas").expect("pandas metadata");
    assert!(pandas.contains(r#""index_columns":["task"]"#), "{pandas}");
    let eps = schema("meta/episodes/chunk-000/file-000.parquet");
    assert_eq!(ty(&eps, "tasks"), "list<string>");
    for c in [
        "episode_index",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
    ] {
        assert_eq!(ty(&eps, c), "int64", "{c}");
    }
    assert_eq!(ty(&eps, "stats/action/q99"), "list<double>");
    assert_eq!(ty(&eps, "stats/observation.state/count"), "list<int64>");
}

/// Purpose: a new data file starts every `episodes_per_file` episodes, and the reader
/// follows each episode's data/chunk_index and data/file_index.
#[test]
fn data_files_split_every_n_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = WriterConfig::new(10.0, cameras(), 8, 7);
    cfg.episodes_per_file = 2;
    let written = write_small(dir.path(), Some(cfg));
    assert!(dir.path().join("data/chunk-000/file-000.parquet").is_file());
    assert!(dir.path().join("data/chunk-000/file-001.parquet").is_file());
    assert!(!dir.path().join("data/chunk-000/file-002.parquet").exists());
    let ds = Dataset::open(dir.path(), &FeatureMap::default()).unwrap();
    assert!(ds.episodes[1]
        .data_file()
        .ends_with("data/chunk-000/file-000.parquet"));
    assert!(ds.episodes[2]
        .data_file()
        .ends_with("data/chunk-000/file-001.parquet"));
    assert_eq!(
        ds.episodes[2].action(2),
        written.episodes[2].1[2].action.as_slice()
    );
    let img = ds.episodes[2].image(1, 0).unwrap();
    assert_eq!(img.data, written.episodes[2].1[0].images[1]);
}

/// Purpose: the feature map's camera order is the order images come back in, and
/// `images: false` reads no image column.
#[test]
fn feature_map_orders_cameras_and_images_can_be_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let written = write_small(dir.path(), None);
    let swapped = FeatureMap {
        cameras: vec![CAM_WRIST.into(), CAM_MAIN.into()],
        ..FeatureMap::default()
    };
    let ds = Dataset::open(dir.path(), &swapped).unwrap();
    assert_eq!(ds.image_shapes, vec![(32, 24), (16, 16)]);
    assert_eq!(
        ds.episodes[1].image(0, 4).unwrap().data,
        written.episodes[1].1[4].images[1]
    );

    let lean = Dataset::open_with(
        dir.path(),
        &FeatureMap::default(),
        &ReadOptions {
            images: false,
            ..ReadOptions::default()
        },
    )
    .unwrap();
    assert!(lean.episodes[0].png(0, 0).is_none());
    assert!(lean.episodes[0].image(0, 0).is_err());
    assert_eq!(lean.episodes[1].states, ds.episodes[1].states);
}

/// Purpose: a writer that never finished leaves no meta/info.json, and the reader refuses
/// the folder as unfinished; a rejected episode leaves the writer usable.
#[test]
fn unfinished_dataset_is_visibly_incomplete() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let cams = cameras();
    let mut w = LeRobotWriter::create(dir.path(), 10.0, &cams, 8, 7).unwrap();
    let mut bad = random_frames(&mut rng, &cams, 2, 8, 7);
    bad[1].images[0].pop();
    let err = w.add_episode("t", &bad).unwrap_err().to_string();
    assert!(err.contains("frame 1") && err.contains(CAM_MAIN), "{err}");
    w.add_episode("t", &random_frames(&mut rng, &cams, 2, 8, 7))
        .unwrap();
    drop(w);
    // The same in a writer that finishes: the rejected episode was not kept.
    let kept = tempfile::tempdir().unwrap();
    let mut w = LeRobotWriter::create(kept.path(), 10.0, &cams, 8, 7).unwrap();
    assert!(w.add_episode("t", &bad).is_err());
    w.add_episode("t", &random_frames(&mut rng, &cams, 2, 8, 7))
        .unwrap();
    assert_eq!(w.finish().unwrap().total_episodes, 1);
    assert!(!dir.path().join("meta/info.json").exists());
    let err = Dataset::open(dir.path(), &FeatureMap::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("meta/info.json") && err.contains("missing"),
        "{err}"
    );
    // And a finished dataset is not overwritten.
    let done = tempfile::tempdir().unwrap();
    write_small(done.path(), None);
    let err = LeRobotWriter::create(done.path(), 10.0, &cams, 8, 7)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("already exists"), "{err}");
}
