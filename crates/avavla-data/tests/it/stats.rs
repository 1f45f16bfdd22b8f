//! Quantiles against a plain reference, the statistics file layout, and q01/q99
//! normalisation round trips.

use avavla_data::stats::{default_action_mask, quantile_sorted};
use avavla_data::{DatasetStatistics, FeatureStats};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// numpy's default quantile written out plainly: sort, position (n - 1) q, interpolate.
fn naive_quantile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let pos = (v.len() as f64 - 1.0) * q;
    let below = pos.floor() as usize;
    let above = pos.ceil() as usize;
    v[below] + (v[above] - v[below]) * (pos - below as f64)
}

/// Purpose: quantile_sorted agrees with the plain reference on random data of several
/// sizes, and with values numpy itself printed.
#[test]
fn quantiles_match_numpy_linear_interpolation() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for n in [1usize, 2, 3, 7, 100, 1001] {
        let values: Vec<f64> = (0..n).map(|_| rng.random_range(-50.0..50.0)).collect();
        let mut sorted = values.clone();
        sorted.sort_by(f64::total_cmp);
        for q in [0.0, 0.01, 0.1, 0.25, 0.5, 0.77, 0.99, 1.0] {
            let (got, want) = (quantile_sorted(&sorted, q), naive_quantile(&values, q));
            assert!((got - want).abs() < 1e-6, "n {n} q {q}: {got} vs {want}");
        }
    }
    // np.quantile([1,2,3,4], 0.01) = 1.03; np.quantile([3,1,2], 0.99) = 2.98;
    // np.quantile([0.5, -2, 7.25, 3, 3], [.01, .25, .5, .99]) = [-1.9, 0.5, 3, 7.08].
    assert!((quantile_sorted(&[1.0, 2.0, 3.0, 4.0], 0.01) - 1.03).abs() < 1e-12);
    assert!((quantile_sorted(&[1.0, 2.0, 3.0], 0.99) - 2.98).abs() < 1e-12);
    let s = [-2.0, 0.5, 3.0, 3.0, 7.25];
    for (q, want) in [(0.01, -1.9), (0.25, 0.5), (0.5, 3.0), (0.99, 7.08)] {
        assert!((quantile_sorted(&s, q) - want).abs() < 1e-12, "q {q}");
    }
}

/// Purpose: per-dimension statistics are computed per column (not over the flat array)
/// and match plain computations.
#[test]
fn feature_stats_are_per_dimension() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let dim = 3;
    let rows = 500;
    let values: Vec<f32> = (0..rows * dim)
        .map(|i| rng.random_range(0.0f32..1.0) * (i % dim + 1) as f32 * 10.0)
        .collect();
    let s = FeatureStats::compute(&values, dim, None).unwrap();
    for d in 0..dim {
        let col: Vec<f64> = values
            .iter()
            .skip(d)
            .step_by(dim)
            .map(|&v| v as f64)
            .collect();
        let mean = col.iter().sum::<f64>() / rows as f64;
        let std = (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / rows as f64).sqrt();
        assert!((s.mean[d] - mean).abs() < 1e-9);
        assert!((s.std[d] - std).abs() < 1e-9);
        assert_eq!(s.min[d], col.iter().cloned().fold(f64::MAX, f64::min));
        assert_eq!(s.max[d], col.iter().cloned().fold(f64::MIN, f64::max));
        assert!((s.q01[d] - naive_quantile(&col, 0.01)).abs() < 1e-6);
        assert!((s.q99[d] - naive_quantile(&col, 0.99)).abs() < 1e-6);
    }
    assert_eq!(s.mask, vec![true; 3]);
    assert!(FeatureStats::compute(&[1.0, f32::NAN], 1, None).is_err());
    assert!(FeatureStats::compute(&[1.0, 2.0, 3.0], 2, None).is_err());
}

/// Purpose: normalise then unnormalise returns values inside [q01, q99] within 1e-5;
/// masked dimensions pass through untouched; values outside clip to [-1, 1].
#[test]
fn normalise_round_trip_and_mask() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let dim = 7;
    let values: Vec<f32> = (0..2000 * dim)
        .map(|_| rng.random_range(-3.0f32..3.0))
        .collect();
    let s = FeatureStats::compute(&values, dim, Some(default_action_mask(dim))).unwrap();
    assert_eq!(s.mask, vec![true, true, true, true, true, true, false]);
    let inside: Vec<f32> = (0..200 * dim)
        .map(|i| {
            let d = i % dim;
            let t = rng.random_range(0.0..=1.0);
            (s.q01[d] + t * (s.q99[d] - s.q01[d])) as f32
        })
        .collect();
    let mut x = inside.clone();
    s.normalize(&mut x).unwrap();
    for (i, v) in x.iter().enumerate() {
        if i % dim == dim - 1 {
            assert_eq!(*v, inside[i], "masked dimension unchanged");
        } else {
            assert!((-1.0..=1.0).contains(v));
        }
    }
    s.unnormalize(&mut x).unwrap();
    for (a, b) in x.iter().zip(&inside) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
    // Explicit formula at a point, and clipping outside the bounds.
    let mut p = vec![0.0f32; dim];
    p[0] = s.q99[0] as f32 + 10.0;
    p[1] = s.q01[1] as f32 - 10.0;
    p[2] = ((s.q01[2] + s.q99[2]) / 2.0) as f32;
    p[6] = 5.0;
    s.normalize(&mut p).unwrap();
    assert_eq!((p[0], p[1], p[6]), (1.0, -1.0, 5.0));
    let want = 2.0 * ((s.q01[2] + s.q99[2]) / 2.0 - s.q01[2]) / (s.q99[2] - s.q01[2] + 1e-8) - 1.0;
    assert!((p[2] as f64 - want).abs() < 1e-6);
    assert!(s.normalize(&mut [0.0; 5]).is_err());
}

/// The statistics of the small test dataset (written under `dir`) under `key`.
fn small_statistics(dir: &std::path::Path, key: &str) -> DatasetStatistics {
    let ds_dir = dir.join("ds");
    crate::common::write_small(&ds_dir, None);
    let ds = avavla_data::Dataset::open(&ds_dir, &avavla_data::FeatureMap::default()).unwrap();
    DatasetStatistics::from_dataset(&ds, key, None).unwrap()
}

/// Purpose: dataset_statistics.json has OpenVLA's layout, survives save/load, and a file
/// without masks (as OpenVLA's proprio) loads with all-true masks.
#[test]
fn dataset_statistics_layout_and_file_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let stats = small_statistics(dir.path(), "my_task_set");
    let e = stats.get("my_task_set").unwrap();
    assert_eq!((e.num_transitions, e.num_trajectories), (17, 3));
    assert_eq!(e.action.dim(), 7);
    assert_eq!(e.proprio.dim(), 8);
    assert_eq!(e.action.mask.last(), Some(&false));
    assert!(e.proprio.mask.iter().all(|&m| m));
    let err = stats.get("libero_spatial").unwrap_err().to_string();
    assert!(
        err.contains("libero_spatial") && err.contains("my_task_set"),
        "{err}"
    );

    let path = dir.path().join("out/dataset_statistics.json");
    stats.save(&path).unwrap();
    assert!(!dir.path().join("out/dataset_statistics.json.tmp").exists());
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for k in ["mean", "std", "max", "min", "q01", "q99", "mask"] {
        assert!(v["my_task_set"]["action"][k].is_array(), "action.{k}");
        assert!(v["my_task_set"]["proprio"][k].is_array(), "proprio.{k}");
    }
    assert_eq!(v["my_task_set"]["num_transitions"], 17);
    assert_eq!(v["my_task_set"]["num_trajectories"], 3);
    assert_eq!(DatasetStatistics::load(&path).unwrap(), stats);

    let openvla = r#"{"bridge": {"action": {"mean": [0, 0], "std": [1, 1], "max": [1, 1], "min": [-1, -1],
        "q01": [-0.5, -0.9], "q99": [0.5, 0.9], "mask": [true, false]},
        "proprio": {"mean": [0], "std": [0], "max": [0], "min": [0], "q01": [0], "q99": [0]},
        "num_transitions": 10, "num_trajectories": 1}}"#;
    std::fs::write(&path, openvla).unwrap();
    let loaded = DatasetStatistics::load(&path).unwrap();
    assert_eq!(loaded.get("bridge").unwrap().proprio.mask, vec![true]);
    std::fs::write(
        &path,
        openvla.replace("\"q99\": [0.5, 0.9]", "\"q99\": [0.5]"),
    )
    .unwrap();
    let err = DatasetStatistics::load(&path).unwrap_err().to_string();
    assert!(
        err.contains("dataset_statistics.json") && err.contains("bridge.action.q99"),
        "{err}"
    );
}

/// Purpose: an OpenVLA-OFT statistics file whose entries hold only what OFT's normalisation
/// reads (`q01`, `q99`, `mask`; no `mean`, `std`, `max`, `min`, `num_transitions`) loads,
/// normalises as the full file does, saves back without inventing the missing fields, and a
/// present optional field of the wrong length is still named.
#[test]
fn quantile_only_statistics_load_and_normalise() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("dataset_statistics.json");
    let minimal = r#"{"libero": {"action": {"q01": [-0.5, -0.9], "q99": [0.5, 0.9], "mask": [true, false]},
        "proprio": {"q01": [0, 1], "q99": [2, 3]}}}"#;
    std::fs::write(&path, minimal).unwrap();
    let stats = DatasetStatistics::load(&path).unwrap();
    let entry = stats.get("libero").unwrap();
    assert!(entry.action.mean.is_empty() && entry.num_transitions == 0);
    assert_eq!(entry.proprio.mask, vec![true, true]);
    let full = FeatureStats {
        mean: vec![0.0; 2],
        std: vec![1.0; 2],
        max: vec![1.0; 2],
        min: vec![-1.0; 2],
        ..entry.action.clone()
    };
    let (mut a, mut b) = (vec![0.25f32, 0.7], vec![0.25f32, 0.7]);
    entry.action.normalize(&mut a).unwrap();
    full.normalize(&mut b).unwrap();
    assert_eq!(a, b);
    assert!((a[0] - 0.5).abs() < 1e-6, "{a:?}");
    assert_eq!(a[1], 0.7, "the masked gripper is left alone");
    stats.save(&path).unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(v["libero"]["action"].get("mean").is_none(), "{v}");
    assert_eq!(DatasetStatistics::load(&path).unwrap(), stats);
    std::fs::write(
        &path,
        minimal.replace(r#""q01": [0, 1]"#, r#""std": [1], "q01": [0, 1]"#),
    )
    .unwrap();
    let err = DatasetStatistics::load(&path).unwrap_err().to_string();
    assert!(
        err.contains("libero.proprio.std") && err.contains("2 entries"),
        "{err}"
    );
}

/// `select`: the named key, or the only one; otherwise an error naming the keys.
#[test]
fn selecting_the_entry_a_policy_runs_with() {
    let dir = tempfile::tempdir().unwrap();
    let one = small_statistics(dir.path(), "a");
    assert_eq!(one.select(None).unwrap(), one.get("a").unwrap());
    let mut two = one.clone();
    two.0.insert("b".into(), one.get("a").unwrap().clone());
    assert_eq!(two.select(Some("b")).unwrap(), two.get("b").unwrap());
    let err = two.select(None).unwrap_err().to_string();
    assert!(
        err.contains("has 2 entries (a, b); choose one with --unnorm-key"),
        "{err}"
    );
    let err = two.select(Some("c")).unwrap_err().to_string();
    assert!(
        err.contains("\"c\" is not in dataset_statistics.json (keys: a, b)"),
        "{err}"
    );
}

/// `for_checkpoint`: the directory's `dataset_statistics.json`, else its HF
/// `config.json`'s `norm_stats` (OpenVLA-OFT's fallback), else nothing; a malformed
/// `norm_stats` is named.
#[test]
fn a_checkpoint_falls_back_to_the_norm_stats_of_its_config_json() {
    let dir = tempfile::tempdir().unwrap();
    let stats = small_statistics(dir.path(), "libero_spatial");
    let ckpt = dir.path().join("ckpt");
    std::fs::create_dir(&ckpt).unwrap();
    assert!(DatasetStatistics::for_checkpoint(&ckpt).unwrap().is_none());

    let config = ckpt.join("config.json");
    std::fs::write(&config, r#"{"model_type": "openvla"}"#).unwrap();
    assert!(DatasetStatistics::for_checkpoint(&ckpt).unwrap().is_none());
    let doc = serde_json::json!({"model_type": "openvla", "norm_stats": &stats});
    std::fs::write(&config, doc.to_string()).unwrap();
    let (found, path) = DatasetStatistics::for_checkpoint(&ckpt).unwrap().unwrap();
    assert_eq!((found, path), (stats.clone(), config.clone()));

    let mut other = stats.clone();
    let entry = other.0.remove("libero_spatial").unwrap();
    other.0.insert("mine".into(), entry);
    other.save(ckpt.join("dataset_statistics.json")).unwrap();
    let (found, path) = DatasetStatistics::for_checkpoint(&ckpt).unwrap().unwrap();
    assert_eq!(found, other, "dataset_statistics.json comes first");
    assert!(path.ends_with("dataset_statistics.json"));

    std::fs::remove_file(ckpt.join("dataset_statistics.json")).unwrap();
    std::fs::write(
        &config,
        r#"{"norm_stats": {"bridge_orig": {"action": {"q01": [0]}}}}"#,
    )
    .unwrap();
    let err = DatasetStatistics::for_checkpoint(&ckpt)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("config.json") && err.contains("norm_stats"),
        "{err}"
    );
}
