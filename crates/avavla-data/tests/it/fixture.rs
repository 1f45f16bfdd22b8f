//! The Python-made fixture (tests/fixtures/make_lerobot_fixture.py, pyarrow + Pillow), laid
//! out and typed as lerobot 0.6.1 writes image datasets, read by the Rust reader.

use std::path::PathBuf;

use avavla_data::{Dataset, FeatureMap};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_v30_tiny")
}

/// Purpose: files we did not write ourselves (pyarrow's `fixed_size_list<element: float>`,
/// the pandas-index task table, row groups cut mid-episode, PIL's PNGs) read back to the
/// values the script documents.
#[test]
fn reads_python_written_lerobot_v30_fixture() {
    let ds = Dataset::open(fixture(), &FeatureMap::default()).unwrap();
    assert_eq!(ds.info.robot_type.as_deref(), Some("panda"));
    assert_eq!(ds.info.fps, 10.0);
    assert_eq!(
        ds.tasks,
        vec!["put the bowl on the plate", "open the drawer"]
    );
    assert_eq!(ds.episodes.len(), 2);
    let episode_task = [1usize, 0];
    for (e, ep) in ds.episodes.iter().enumerate() {
        assert_eq!(ep.len(), 5);
        assert_eq!(ep.task, ds.tasks[episode_task[e]]);
        assert!(ep.task_indices.iter().all(|&t| t == episode_task[e]));
        for f in 0..5 {
            for d in 0..8 {
                let want = e as f32 + 0.1 * f as f32 + 0.01 * d as f32;
                assert!((ep.state(f)[d] - want).abs() < 1e-6, "state e{e} f{f} d{d}");
            }
            for d in 0..7 {
                let want = -(e as f32 + 0.1 * f as f32) - 0.01 * d as f32;
                assert!(
                    (ep.action(f)[d] - want).abs() < 1e-6,
                    "action e{e} f{f} d{d}"
                );
            }
            assert!((ep.timestamps[f] - f as f32 / 10.0).abs() < 1e-6);
            for cam in 0..2 {
                let img = ep.image(cam, f).unwrap();
                assert_eq!((img.height, img.width), (8, 8));
                for y in 0..8 {
                    for x in 0..8 {
                        for c in 0..3 {
                            let want = (40 * cam + 20 * e + 3 * f + 5 * y + 7 * x + 11 * c) % 256;
                            assert_eq!(img.data[(y * 8 + x) * 3 + c] as usize, want);
                        }
                    }
                }
            }
        }
    }
}

/// Purpose: the documented lerobot/libero key names are checked against the dataset; the
/// fixture has no `image2`, and the error says which key and what there is.
#[test]
fn libero_feature_map_on_fixture_names_missing_key() {
    let libero = FeatureMap {
        cameras: vec![
            "observation.images.image".into(),
            "observation.images.image2".into(),
        ],
        ..FeatureMap::default()
    };
    let err = Dataset::open(fixture(), &libero).unwrap_err().to_string();
    assert!(err.contains("meta/info.json"), "{err}");
    assert!(err.contains("\"observation.images.image2\""), "{err}");
    assert!(err.contains("observation.images.wrist_image"), "{err}");
}
