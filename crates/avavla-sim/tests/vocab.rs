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
