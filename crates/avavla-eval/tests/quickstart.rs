//! `quickstart --quick` end to end: every file is written and report.json follows the
//! schema documented in the README.

use serde_json::Value;

fn rate_ok(v: &Value) -> bool {
    v.as_f64().is_some_and(|r| (0.0..=1.0).contains(&r))
}

fn check_suite(s: &Value, what: &str) {
    let episodes = s["episodes"]
        .as_u64()
        .unwrap_or_else(|| panic!("{what}.episodes"));
    let successes = s["successes"]
        .as_u64()
        .unwrap_or_else(|| panic!("{what}.successes"));
    assert!(
        successes <= episodes && episodes > 0,
        "{what}: {successes}/{episodes}"
    );
    assert!(rate_ok(&s["rate"]), "{what}.rate");
    let tasks = s["tasks"]
        .as_object()
        .unwrap_or_else(|| panic!("{what}.tasks"));
    assert!(!tasks.is_empty());
    let mut sum = 0;
    for (name, t) in tasks {
        for key in ["episodes", "successes"] {
            assert!(t[key].as_u64().is_some(), "{what}.tasks.{name}.{key}");
        }
        assert!(
            rate_ok(&t["rate"]) && rate_ok(&t["chance"]),
            "{what}.tasks.{name}"
        );
        sum += t["episodes"].as_u64().unwrap();
    }
    assert_eq!(sum, episodes, "{what}: task episodes add up");
}

#[test]
fn quick_quickstart_writes_the_report_files_with_the_documented_schema() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qs");
    avavla_eval::quickstart::run(&out, true).unwrap();
    for f in [
        "report.md",
        "report.json",
        "success_rates.png",
        "training_curves_full.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert!(out
        .join("omega_strips/lit_button_omega_strip.png")
        .is_file());
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(report["wall_seconds"].as_f64().unwrap() > 0.0);
    for variant in ["oft", "state_init", "ava", "full"] {
        for suite in ["mdp", "memory"] {
            check_suite(
                &report["variants"][variant][suite],
                &format!("{variant}.{suite}"),
            );
        }
    }
    let sweep = report["prune_sweep"].as_array().unwrap();
    let ratios: Vec<f64> = sweep.iter().map(|r| r["ratio"].as_f64().unwrap()).collect();
    assert_eq!(ratios, [0.0, 0.5, 0.7, 0.9]);
    for row in sweep {
        assert!(rate_ok(&row["memory_rate"]) && rate_ok(&row["mdp_rate"]));
        assert!(row["step_ms"].as_f64().unwrap() > 0.0);
    }
    assert!(report["kernel_threads"].as_u64().unwrap() >= 1);
}
