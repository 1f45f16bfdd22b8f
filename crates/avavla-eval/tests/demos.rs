//! `sim demos` output round-trips through the LeRobot reader: same episodes, frames,
//! instructions, proprio, actions and pixels as the simulator recorded.

use avavla_data::{Dataset, FeatureMap};
use avavla_eval::demos::{write_demos, DEMO_SEED_BASE};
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
    let frames = write_demos(&suites, 9, &sim, &out, false).unwrap();
    let ds = Dataset::open(&out, &FeatureMap::default()).unwrap();
    assert_eq!(ds.episodes.len(), 9);
    assert_eq!(ds.num_frames(), frames);
    let tasks: Vec<_> = suites.iter().flat_map(|s| s.tasks()).collect();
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
