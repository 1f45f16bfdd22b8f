//! `sim demos` output round-trips through the LeRobot reader: same episodes, frames,
//! instructions, proprio, actions and pixels as the simulator recorded.

use avavla_data::{Dataset, FeatureMap};
use avavla_eval::demos::{task_cycle, write_demos, DEMO_SEED_BASE};
use avavla_sim::{record_expert_episode, SimConfig, Suite};

#[test]
fn demos_round_trip_through_the_reader() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let sim = SimConfig {
        image_size: 32,
        ..SimConfig::default()
    };
    let suites = [Suite::Mdp, Suite::Memory];
    let tasks = task_cycle(&suites, &[("press_button", 2)]).unwrap();
    let frames = write_demos(&tasks, 11, &sim, &out, false).unwrap();
    let ds = Dataset::open(&out, &FeatureMap::default()).unwrap();
    assert_eq!(ds.episodes.len(), 11);
    assert_eq!(ds.num_frames(), frames);
    // The cycle: every task in suite order, press_button twice in a row.
    let mut want_names: Vec<_> = suites
        .iter()
        .flat_map(|s| s.tasks())
        .map(|t| t.name)
        .collect();
    let press = want_names
        .iter()
        .position(|&n| n == "press_button")
        .unwrap();
    want_names.insert(press, "press_button");
    assert_eq!(tasks.iter().map(|t| t.name).collect::<Vec<_>>(), want_names);
    for (i, ep) in ds.episodes.iter().enumerate() {
        let want = record_expert_episode(&tasks[i % tasks.len()], DEMO_SEED_BASE + i as u64, &sim);
        assert_eq!(ep.task, want.instruction);
        assert_eq!(ep.len(), want.frames.len());
        for (f, frame) in want.frames.iter().enumerate() {
            assert_eq!(
                ep.state(f),
                &frame.proprio[..],
                "episode {i} frame {f} state"
            );
            assert_eq!(
                ep.action(f),
                &frame.action[..],
                "episode {i} frame {f} action"
            );
        }
        let images = ep.images_at(0).unwrap();
        for (cam, img) in images.iter().enumerate() {
            assert_eq!(
                img.data, want.frames[0].images[cam],
                "episode {i} camera {cam} pixels"
            );
        }
    }
}

#[test]
fn a_task_weight_must_name_a_selected_task_and_be_positive() {
    let err = task_cycle(&[Suite::Memory], &[("pick_place", 3)]).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("\"pick_place\"") && msg.contains("lit_button"),
        "{msg}"
    );
    let err = task_cycle(&[Suite::Mdp], &[("pick_place", 0)]).unwrap_err();
    assert!(err.to_string().contains("expected >= 1"), "{err}");
    let plain = task_cycle::<&str>(&[Suite::Mdp], &[]).unwrap();
    assert_eq!(plain, Suite::Mdp.tasks());
}
