//! Instructions use only the published vocabulary; suites parse and print.

use avavla_sim::{task_by_name, vocabulary, Env, SimConfig, Suite, TASKS};

#[test]
fn instruction_words_in_vocabulary() {
    let vocab = vocabulary();
    let cfg = SimConfig::default();
    let mut used = std::collections::BTreeSet::new();
    for task in TASKS.iter() {
        for seed in 0..40 {
            let env = Env::new(task, seed, &cfg);
            let text = env.instruction();
            assert_eq!(text, text.to_lowercase());
            for w in text.split_whitespace() {
                assert!(vocab.contains(&w), "{w:?} from {text:?} not in vocabulary");
                used.insert(w.to_string());
            }
        }
    }
    for seed in 0..40 {
        let text = avavla_sim::reach::reach_scene(seed, cfg.max_step).instruction;
        for w in text.split_whitespace() {
            assert!(vocab.contains(&w), "{w:?} from {text:?} not in vocabulary");
            used.insert(w.to_string());
        }
    }
    // And nothing in the vocabulary is dead weight.
    for w in &vocab {
        assert!(used.contains(*w), "{w} never used");
    }
}

#[test]
fn suites_parse_and_list_tasks() {
    for s in Suite::ALL {
        assert_eq!(s.to_string().parse::<Suite>().unwrap(), s);
        assert!(!s.tasks().is_empty());
        for t in s.tasks() {
            assert_eq!(t.suite, s);
            assert_eq!(task_by_name(t.name), Some(t));
            assert!(t.chance > 0.0 && t.chance <= 1.0);
        }
    }
    assert!("MEMORY".parse::<Suite>().is_ok());
    assert!("bogus".parse::<Suite>().is_err());
    assert!(Suite::Memory.tasks().len() >= 3);
    for t in Suite::Memory.tasks() {
        assert!((t.chance - 1.0 / t.num_candidates as f64).abs() < 1e-12);
    }
}

/// Reaching scenes: two to four objects apart from each other in different colours, the
/// instruction names the target's colour and kind, and its colour shows in the
/// third-person image (every object is in view).
#[test]
fn reach_scenes_name_one_visible_object() {
    use avavla_sim::reach::reach_scene;
    use avavla_sim::tasks::PALETTE;
    let cfg = SimConfig::default();
    let mut counts = [0usize; 5];
    for seed in 0..60 {
        let s = reach_scene(seed, cfg.max_step);
        let objs = &s.world.objects;
        counts[objs.len()] += 1;
        for (i, a) in objs.iter().enumerate() {
            for b in &objs[i + 1..] {
                assert!((a.pos[0] - b.pos[0]).hypot(a.pos[1] - b.pos[1]) >= 0.15);
                assert_ne!(a.color, b.color);
            }
        }
        let (word, rgb) = PALETTE
            .iter()
            .find(|(_, c)| *c == objs[s.target].color)
            .unwrap();
        assert!(
            s.instruction.starts_with(&format!("reach the {word} ")),
            "{}",
            s.instruction
        );
        let obs = avavla_sim::observe_world(&s.world, &cfg);
        // Some pixel of the third-person image has the target's hue (brightness aside).
        let chroma = |p: [f32; 3]| p.map(|v| v / (p[0] + p[1] + p[2]).max(1e-6));
        let want = chroma(*rgb);
        let seen = obs.images[0].chunks(3).any(|px| {
            let c = chroma([px[0] as f32, px[1] as f32, px[2] as f32]);
            (0..3).all(|k| (c[k] - want[k]).abs() < 0.03)
        });
        assert!(seen, "seed {seed}: {} not visible", s.instruction);
    }
    assert!(
        counts[2] > 0 && counts[3] > 0 && counts[4] > 0,
        "{counts:?}"
    );
}
