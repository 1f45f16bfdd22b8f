//! Training windows: policy steps L_c apart, chunk targets padded with the last action and
//! masked, and a shuffle that is a pure function of (seed, epoch).

use avavla_data::{
    CameraSpec, Dataset, FeatureMap, FrameRecord, LeRobotWriter, Window, WindowConfig, WindowRef,
    WindowSampler,
};

/// Action of episode `e` at frame `f` encodes both, so a target from the wrong frame shows.
fn action(e: usize, f: usize) -> Vec<f32> {
    vec![e as f32 * 1000.0 + f as f32, -(f as f32)]
}

/// Episodes of 30 and 20 frames, one 4x4 camera whose pixel (0, 0) red holds the frame,
/// written to a new temporary folder (deleted when the returned guard drops).
/// The default window config with `allow_partial`.
fn partial() -> WindowConfig {
    WindowConfig {
        allow_partial: true,
        ..WindowConfig::default()
    }
}

fn windows_dataset() -> (tempfile::TempDir, Dataset) {
    let dir = tempfile::tempdir().unwrap();
    let cams = [CameraSpec::new("observation.images.image", 4, 4)];
    let mut w = LeRobotWriter::create(dir.path(), 10.0, &cams, 3, 2).unwrap();
    for (e, (len, task)) in [(30usize, "stack the cups"), (20, "wipe the table")]
        .into_iter()
        .enumerate()
    {
        let frames: Vec<FrameRecord> = (0..len)
            .map(|f| {
                let mut img = vec![0u8; 4 * 4 * 3];
                img[0] = f as u8;
                FrameRecord {
                    images: vec![img],
                    state: vec![f as f32, e as f32, 0.5],
                    action: action(e, f),
                }
            })
            .collect();
        w.add_episode(task, &frames).unwrap();
    }
    w.finish().unwrap();
    let map = FeatureMap {
        cameras: vec!["observation.images.image".into()],
        ..FeatureMap::default()
    };
    let ds = Dataset::open(dir.path(), &map).unwrap();
    (dir, ds)
}

/// The window of episode position `episode` starting at frame `start`.
fn load(s: &WindowSampler, episode: usize, start: usize) -> Window {
    s.load(WindowRef { episode, start }).unwrap()
}

/// Purpose: with full windows only, starts are exactly those where all T steps exist;
/// steps sit L_c frames apart; each target is the next L_c actions, padded at the end by
/// repeating the last action with mask false.
#[test]
fn full_windows_have_spaced_steps_and_padded_masked_targets() {
    let (_dir, ds) = windows_dataset();
    let s = WindowSampler::new(&ds, WindowConfig::default()).unwrap();
    // Episode 0: 30 frames, span (4 - 1) * 8 = 24 -> starts 0..=5; episode 1 (20) too short.
    let expect: Vec<WindowRef> = (0..=5)
        .map(|start| WindowRef { episode: 0, start })
        .collect();
    assert_eq!(s.windows(), expect.as_slice());

    let w = load(&s, 0, 5);
    assert_eq!(w.episode_index, 0);
    let frames: Vec<usize> = w.steps.iter().map(|st| st.frame).collect();
    assert_eq!(frames, vec![5, 13, 21, 29]);
    for st in &w.steps {
        assert!(st.valid);
        assert_eq!(st.instruction, "stack the cups");
        assert_eq!(st.state, vec![st.frame as f32, 0.0, 0.5]);
        assert_eq!(st.images.len(), 1);
        assert_eq!(
            st.images[0].data[0] as usize, st.frame,
            "image of the step's own frame"
        );
        assert_eq!(st.actions.len(), 8 * 2);
        assert_eq!(st.mask.len(), 8);
    }
    // Step at frame 21: actions 21..=28, all real.
    let st = &w.steps[2];
    for j in 0..8 {
        assert_eq!(&st.actions[j * 2..j * 2 + 2], action(0, 21 + j).as_slice());
    }
    assert!(st.mask.iter().all(|&m| m));
    // Step at frame 29 (the last): one real action, then 7 copies of it, masked.
    let st = &w.steps[3];
    assert_eq!(
        st.mask,
        vec![true, false, false, false, false, false, false, false]
    );
    for j in 0..8 {
        assert_eq!(&st.actions[j * 2..j * 2 + 2], action(0, 29).as_slice());
    }
    // Step at frame 13 of the window starting at 0 is 8 frames after the first.
    let w0 = load(&s, 0, 0);
    assert_eq!(
        w0.steps.iter().map(|st| st.frame).collect::<Vec<_>>(),
        vec![0, 8, 16, 24]
    );
    assert_eq!(
        w0.steps[3].mask,
        vec![true, true, true, true, true, true, false, false]
    );
    assert_eq!(&w0.steps[3].actions[14..16], action(0, 29).as_slice());
}

/// Purpose: with `allow_partial`, every frame starts a window, and steps past the end are
/// marked invalid with an all-false mask but keep the tensor shapes.
#[test]
fn partial_windows_mask_steps_past_the_end() {
    let (_dir, ds) = windows_dataset();
    let s = WindowSampler::new(&ds, partial()).unwrap();
    assert_eq!(s.len(), 30 + 20);
    let w = load(&s, 1, 10);
    assert_eq!(w.episode_index, 1);
    assert_eq!(
        w.steps.iter().map(|st| st.valid).collect::<Vec<_>>(),
        vec![true, true, false, false]
    );
    assert_eq!(w.steps[1].frame, 18);
    assert_eq!(
        w.steps[1].mask,
        vec![true, true, false, false, false, false, false, false]
    );
    for st in &w.steps[2..] {
        assert_eq!(st.frame, 19);
        assert!(st.mask.iter().all(|&m| !m));
        assert_eq!(st.actions.len(), 16);
        assert_eq!(st.instruction, "wipe the table");
    }
}

/// Purpose: `max_start` keeps only the windows starting at or before it, in every
/// episode, and composes with the stride.
#[test]
fn max_start_caps_where_windows_start() {
    let (_dir, ds) = windows_dataset();
    let cfg = |start_stride| WindowConfig {
        start_stride,
        max_start: Some(7),
        ..partial()
    };
    let starts = |s: &WindowSampler| {
        s.windows()
            .iter()
            .map(|w| (w.episode, w.start))
            .collect::<Vec<_>>()
    };
    let every = WindowSampler::new(&ds, cfg(1)).unwrap();
    let expected: Vec<(usize, usize)> = (0..2).flat_map(|e| (0..=7).map(move |s| (e, s))).collect();
    assert_eq!(starts(&every), expected);
    let strided = WindowSampler::new(&ds, cfg(3)).unwrap();
    assert_eq!(
        starts(&strided),
        vec![(0, 0), (0, 3), (0, 6), (1, 0), (1, 3), (1, 6)]
    );
}

/// Purpose: the epoch order is a permutation of all windows, repeats for the same (seed,
/// epoch), and changes with the epoch and the seed; batches cover it in order.
#[test]
fn shuffle_is_deterministic_per_seed_and_epoch() {
    let (_dir, ds) = windows_dataset();
    let cfg = |seed| WindowConfig { seed, ..partial() };
    let a = WindowSampler::new(&ds, cfg(42)).unwrap();
    let b = WindowSampler::new(&ds, cfg(42)).unwrap();
    let c = WindowSampler::new(&ds, cfg(43)).unwrap();
    assert_eq!(a.epoch_order(3), b.epoch_order(3));
    assert_ne!(a.epoch_order(3), a.epoch_order(4));
    assert_ne!(a.epoch_order(3), c.epoch_order(3));
    assert_ne!(a.epoch_order(0), a.windows());
    let mut sorted = a.epoch_order(3);
    sorted.sort();
    assert_eq!(sorted, a.windows());

    let batches = a.batches(3, 16, false).unwrap();
    assert_eq!(
        batches.iter().map(Vec::len).collect::<Vec<_>>(),
        vec![16, 16, 16, 2]
    );
    assert_eq!(batches.concat(), a.epoch_order(3));
    assert_eq!(a.batches(3, 16, true).unwrap().len(), 3);
    let loaded = a.load_batch(&batches[3]).unwrap();
    assert_eq!(loaded.len(), 2);
    assert!(a.batches(0, 0, false).is_err());
}

/// Purpose: the window config is strict about its keys like the feature map.
#[test]
fn window_config_rejects_unknown_keys() {
    let cfg: WindowConfig = serde_json::from_str(r#"{"steps": 2}"#).unwrap();
    assert_eq!((cfg.steps, cfg.chunk), (2, 8));
    let err = serde_json::from_str::<WindowConfig>(r#"{"step": 2}"#)
        .unwrap_err()
        .to_string();
    assert!(err.contains("unknown field `step`"), "{err}");
}
