//! `quickstart --quick` end to end: every file is written and report.json holds every
//! field of the schema documented in docs/quickstart.md, with values that fit together (rates in
//! [0, 1] that are successes / episodes, intervals that contain their rate, the plan's
//! episode counts in the results, the trained steps in the training rows).

use serde_json::{Map, Value};

const VARIANTS: [&str; 4] = ["oft", "state_init", "ava", "full"];
const SUITES: [&str; 2] = ["mdp", "memory"];

fn object<'a>(v: &'a Value, what: &str) -> &'a Map<String, Value> {
    v.as_object()
        .unwrap_or_else(|| panic!("{what}: expected an object, found {v}"))
}

fn uint(v: &Value, what: &str) -> u64 {
    v.as_u64()
        .unwrap_or_else(|| panic!("{what}: expected an unsigned integer, found {v}"))
}

fn float(v: &Value, what: &str) -> f64 {
    v.as_f64()
        .filter(|x| x.is_finite())
        .unwrap_or_else(|| panic!("{what}: expected a finite number, found {v}"))
}

fn rate(v: &Value, what: &str) -> f64 {
    let r = float(v, what);
    assert!((0.0..=1.0).contains(&r), "{what} = {r} is not in [0, 1]");
    r
}

/// `obj` has exactly the keys `keys`.
fn assert_keys(obj: &Map<String, Value>, keys: &[&str], what: &str) {
    let mut have: Vec<&str> = obj.keys().map(String::as_str).collect();
    let mut want = keys.to_vec();
    have.sort_unstable();
    want.sort_unstable();
    assert_eq!(have, want, "{what}: keys");
}

/// `episodes`, `successes` and `rate = successes / episodes`; returns (episodes, successes).
fn check_counts(v: &Value, what: &str) -> (u64, u64) {
    let episodes = uint(&v["episodes"], &format!("{what}.episodes"));
    let successes = uint(&v["successes"], &format!("{what}.successes"));
    assert!(
        episodes > 0 && successes <= episodes,
        "{what}: {successes}/{episodes}"
    );
    let r = rate(&v["rate"], &format!("{what}.rate"));
    assert!(
        (r - successes as f64 / episodes as f64).abs() < 1e-12,
        "{what}: rate {r} is not {successes}/{episodes}"
    );
    (episodes, successes)
}

/// Where the policy looked: `steps` > 0 and two shares in [0, 1].
fn check_localisation(v: &Value, what: &str) {
    assert_keys(object(v, what), &["steps", "top", "random"], what);
    assert!(uint(&v["steps"], &format!("{what}.steps")) > 0);
    rate(&v["top"], &format!("{what}.top"));
    rate(&v["random"], &format!("{what}.random"));
}

/// The keys of a suite's or a task's result: `base`, the LLM attention's localisation
/// and, with omega (`ava`), omega's.
fn result_keys<'a>(base: &[&'a str], ava: bool) -> Vec<&'a str> {
    let mut keys = base.to_vec();
    keys.push("attention_localisation");
    if ava {
        keys.push("localisation");
    }
    keys
}

/// A suite's result: its counts are the sums over its tasks, each task ran
/// `episodes_per_task` episodes and carries a chance level, a 95 % interval around its
/// rate and where the policy looked (omega's too when `ava`).
fn check_suite(s: &Value, episodes_per_task: u64, ava: bool, what: &str) {
    let keys = result_keys(&["episodes", "successes", "rate", "tasks"], ava);
    assert_keys(object(s, what), &keys, what);
    let localised = keys.iter().skip(4);
    for key in localised.clone() {
        check_localisation(&s[key], &format!("{what}.{key}"));
    }
    let (episodes, successes) = check_counts(s, what);
    let tasks = object(&s["tasks"], &format!("{what}.tasks"));
    assert!(!tasks.is_empty(), "{what}: no tasks");
    let (mut n, mut k) = (0, 0);
    for (name, t) in tasks {
        let what = format!("{what}.tasks.{name}");
        let base = [
            "episodes",
            "successes",
            "wrong",
            "expert_l1_first",
            "expert_l1_later",
            "rate",
            "chance",
            "ci95",
        ];
        assert_keys(object(t, &what), &result_keys(&base, ava), &what);
        for key in localised.clone() {
            check_localisation(&t[key], &format!("{what}.{key}"));
        }
        let (tn, tk) = check_counts(t, &what);
        let wrong = t["wrong"]
            .as_u64()
            .unwrap_or_else(|| panic!("{what}.wrong: expected a count"));
        assert!(
            tk + wrong <= tn,
            "{what}: {tk} successes + {wrong} wrong > {tn} episodes"
        );
        for key in ["expert_l1_first", "expert_l1_later"] {
            let l1 = t[key]
                .as_f64()
                .unwrap_or_else(|| panic!("{what}.{key}: expected a number"));
            assert!(l1.is_finite() && l1 >= 0.0, "{what}.{key}: {l1}");
        }
        assert_eq!(tn, episodes_per_task, "{what}: episodes");
        let chance = rate(&t["chance"], &format!("{what}.chance"));
        assert!(chance > 0.0, "{what}: chance {chance}");
        let ci = t["ci95"]
            .as_array()
            .unwrap_or_else(|| panic!("{what}.ci95: expected an array"));
        assert_eq!(ci.len(), 2, "{what}.ci95: expected [low, high]");
        let (lo, hi) = (
            rate(&ci[0], &format!("{what}.ci95[0]")),
            rate(&ci[1], &format!("{what}.ci95[1]")),
        );
        let r = t["rate"].as_f64().unwrap();
        assert!(
            lo <= r && r <= hi && lo < hi,
            "{what}: rate {r} outside its interval [{lo}, {hi}]"
        );
        n += tn;
        k += tk;
    }
    assert_eq!((n, k), (episodes, successes), "{what}: task counts add up");
}

#[test]
fn quick_quickstart_writes_the_report_files_with_the_documented_schema() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qs");
    avavla_lab::quickstart::run(&out, true, 0, &candle_core::Device::Cpu).unwrap();
    for f in ["report.md", "report.json", "success_rates.png"]
        .into_iter()
        .map(String::from)
        .chain(VARIANTS.map(|v| format!("training_curves_{v}.png")))
    {
        assert!(out.join(&f).is_file(), "{f} missing");
    }
    for variant in ["ava", "full"] {
        for task in avavla_sim::Suite::Memory.tasks() {
            let strip = format!("omega_strips/{variant}/{}_omega_strip.png", task.name);
            assert!(out.join(&strip).is_file(), "{strip} missing");
        }
    }
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_keys(
        object(&report, "report"),
        &[
            "wall_seconds",
            "plan",
            "preset",
            "training",
            "variants",
            "prune_sweep",
            "seed",
            "kernel_threads",
            "host",
        ],
        "report",
    );
    assert_eq!(report["seed"].as_u64(), Some(0), "seed");
    assert!(float(&report["wall_seconds"], "wall_seconds") > 0.0);

    let plan = &report["plan"];
    let plan_keys = [
        "demo_episodes",
        "train_steps",
        "batch_size",
        "eval_episodes_per_task",
        "prune_episodes_per_task",
    ];
    let weights = object(&plan["demo_task_weights"], "plan.demo_task_weights");
    for (task, w) in weights {
        assert!(
            avavla_sim::task_by_name(task).is_some(),
            "plan.demo_task_weights: {task}"
        );
        assert!(uint(w, &format!("plan.demo_task_weights.{task}")) >= 1);
    }
    let all_keys: Vec<_> = plan_keys
        .iter()
        .chain(&["demo_task_weights"])
        .copied()
        .collect();
    assert_keys(object(plan, "plan"), &all_keys, "plan");
    for key in plan_keys {
        assert!(uint(&plan[key], &format!("plan.{key}")) > 0, "plan.{key}");
    }
    assert_eq!(
        plan,
        &serde_json::to_value(avavla_lab::ablation::Plan::new(true)).unwrap(),
        "plan: the --quick plan"
    );

    assert_eq!(
        report["preset"].as_str(),
        Some(avavla_lab::ablation::PRESET),
        "preset"
    );

    let training = object(&report["training"], "training");
    assert_keys(training, &VARIANTS, "training");
    for (variant, row) in training {
        let what = format!("training.{variant}");
        assert_keys(
            object(row, &what),
            &["final_loss", "final_l1", "steps", "seconds"],
            &what,
        );
        assert!(float(&row["final_loss"], &format!("{what}.final_loss")) >= 0.0);
        assert!(float(&row["final_l1"], &format!("{what}.final_l1")) >= 0.0);
        assert_eq!(
            uint(&row["steps"], &format!("{what}.steps")),
            uint(&plan["train_steps"], "plan.train_steps"),
            "{what}.steps"
        );
        assert!(float(&row["seconds"], &format!("{what}.seconds")) > 0.0);
    }

    let variants = object(&report["variants"], "variants");
    assert_keys(variants, &VARIANTS, "variants");
    let per_task = uint(&plan["eval_episodes_per_task"], "plan");
    for variant in VARIANTS {
        assert_keys(
            object(&variants[variant], variant),
            &SUITES,
            &format!("variants.{variant}"),
        );
        for suite in SUITES {
            check_suite(
                &variants[variant][suite],
                per_task,
                ["ava", "full"].contains(&variant),
                &format!("variants.{variant}.{suite}"),
            );
        }
    }

    let sweep = report["prune_sweep"]
        .as_array()
        .expect("prune_sweep: expected an array");
    let ratios: Vec<f64> = sweep
        .iter()
        .map(|r| float(&r["ratio"], "prune_sweep.ratio"))
        .collect();
    assert_eq!(ratios, [0.0, 0.5, 0.7, 0.9]);
    for (i, row) in sweep.iter().enumerate() {
        let what = format!("prune_sweep[{i}]");
        assert_keys(
            object(row, &what),
            &[
                "ratio",
                "memory_rate",
                "mdp_rate",
                "step_ms",
                "small_step_ms",
            ],
            &what,
        );
        assert!(float(&row["small_step_ms"], &format!("{what}.small_step_ms")) > 0.0);
        rate(&row["memory_rate"], &format!("{what}.memory_rate"));
        rate(&row["mdp_rate"], &format!("{what}.mdp_rate"));
        assert!(float(&row["step_ms"], &format!("{what}.step_ms")) > 0.0);
    }
    // The unpruned row is the full model's own evaluation.
    for suite in SUITES {
        assert_eq!(
            sweep[0][format!("{suite}_rate")].as_f64(),
            variants["full"][suite]["rate"].as_f64(),
            "prune_sweep[0].{suite}_rate"
        );
    }

    assert!(uint(&report["kernel_threads"], "kernel_threads") >= 1);

    let host = object(&report["host"], "host");
    assert_keys(host, &["cpu", "logical_cpus", "simd", "caches"], "host");
    assert!(host["cpu"].is_string(), "host.cpu");
    assert!(uint(&host["logical_cpus"], "host.logical_cpus") >= 1);
    assert!(
        host["simd"]
            .as_array()
            .is_some_and(|a| a.iter().all(Value::is_string)),
        "host.simd"
    );
    for cache in host["caches"].as_array().expect("host.caches is an array") {
        assert_keys(
            object(cache, "host.caches[]"),
            &["level", "kind", "size_kib", "ways"],
            "host.caches[]",
        );
        assert!(uint(&cache["size_kib"], "host.caches[].size_kib") > 0);
    }
}

/// The committed recipe (`configs/train/quickstart.toml`) parses, its grounding loss
/// names exactly the simulator's colours, and each variant's config differs from it only
/// in the base, the variant's switches and the plan's sizes.
#[test]
fn the_committed_recipe_names_the_simulator_colours_and_trains_every_variant() {
    use avavla_lab::ablation::{recipe, sim_colours, train_config, Plan, Variant};
    let recipe = recipe().unwrap();
    let colours: Vec<(String, [u8; 3])> = recipe
        .grounding
        .as_ref()
        .expect("the recipe has the grounding loss")
        .colours
        .clone()
        .into_iter()
        .collect();
    let mut sim: Vec<(String, [u8; 3])> = sim_colours()
        .into_iter()
        .map(|(w, c)| (w.to_string(), c))
        .collect();
    sim.sort();
    assert_eq!(colours, sim);
    let plan = Plan::new(false);
    assert_eq!(
        (plan.train_steps, plan.batch_size),
        (recipe.steps, recipe.batch_size)
    );
    let base = std::path::Path::new("base");
    for v in Variant::ALL {
        let mut cfg = train_config(&plan, base, v).unwrap();
        assert_eq!(cfg.model.use_ava, Some(v.use_ava()), "{}", v.name());
        assert_eq!(cfg.model.state_init, Some(v.state_init()), "{}", v.name());
        assert_eq!(cfg.model.init_checkpoint.as_deref(), Some(base));
        cfg.model = recipe.model.clone();
        assert_eq!(cfg, recipe, "{}", v.name());
    }
}
