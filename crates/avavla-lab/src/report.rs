//! The quickstart's output files: `report.json` (schema in docs/quickstart.md), `report.md` (the
//! ablation table, per-task rates with intervals and chance, the prune sweep) and
//! `success_rates.png` (grouped bars per variant and suite), and the [`Report`] they show.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use avavla_train::plot::{register_font, FONT};
use plotters::prelude::*;
use serde::Serialize;

use crate::ablation::{Plan, Variant};
use avavla_eval::closed_loop::{Localisation, SuiteResult};
use avavla_model::host::Host;

#[derive(Debug, Clone, Serialize)]
pub struct PruneRow {
    pub ratio: f64,
    pub memory_rate: f64,
    pub mdp_rate: f64,
    pub step_ms: f64,
    /// The same pruning's step time on the `small` preset (random weights): where the
    /// visual tokens are most of the sequence.
    pub small_step_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainingRow {
    pub final_loss: f64,
    pub final_l1: f64,
    pub steps: usize,
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub wall_seconds: f64,
    pub plan: Plan,
    pub preset: String,
    pub training: BTreeMap<String, TrainingRow>,
    pub variants: BTreeMap<String, BTreeMap<String, SuiteResult>>,
    pub prune_sweep: Vec<PruneRow>,
    /// The training seed every variant used (init of the parts the base lacks, window
    /// order).
    pub seed: u64,
    /// Threads of candle's kernels during the run (the prune sweep's `step_ms` is a
    /// latency on this many threads).
    pub kernel_threads: usize,
    /// The CPU it ran on: training is deterministic per binary and host kind, not across
    /// hosts (`avavla_model::host`), so two reports' rates compare bit for bit only when
    /// their hosts match.
    pub host: Host,
}

const SUITES: [&str; 2] = ["mdp", "memory"];

pub fn write(out: &Path, report: &Report) -> anyhow::Result<()> {
    let json = out.join("report.json");
    std::fs::write(&json, serde_json::to_string_pretty(report)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let md = out.join("report.md");
    std::fs::write(&md, markdown(report)).with_context(|| format!("writing {}", md.display()))?;
    success_bars(&out.join("success_rates.png"), report)
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

/// ` (pick_place x3 per round of the others)`: the tasks weighted in the demonstrations,
/// if any.
fn demo_mix(plan: &Plan) -> String {
    if plan.demo_task_weights.is_empty() {
        return String::new();
    }
    let parts: Vec<_> = plan
        .demo_task_weights
        .iter()
        .map(|(t, w)| format!("{t} x{w}"))
        .collect();
    format!(" ({} per round of the others)", parts.join(", "))
}

/// `report.md`: the ablation table, the per-task tables and the prune sweep.
pub fn markdown(r: &Report) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# avavla quickstart report\n");
    let _ = writeln!(
        s,
        "Preset `{}`; {} demonstration episodes{}; every variant trained {} steps at batch {} \
         on the same windows; {} evaluation episodes per task (prune sweep: {}). Wall time {:.0} s \
         on {} ({} kernel threads).\n",
        r.preset,
        r.plan.demo_episodes,
        demo_mix(&r.plan),
        r.plan.train_steps,
        r.plan.batch_size,
        r.plan.eval_episodes_per_task,
        r.plan.prune_episodes_per_task,
        r.wall_seconds,
        r.host.summary(),
        r.kernel_threads
    );
    let _ = writeln!(s, "## Success rate (%)\n");
    let _ = writeln!(
        s,
        "| variant | use_ava | state_init | mdp | memory | final L1 | train s |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for variant in Variant::ALL {
        let (name, ava, init) = (variant.name(), variant.use_ava(), variant.state_init());
        let v = &r.variants[name];
        let t = &r.training[name];
        let _ = writeln!(
            s,
            "| {name} | {ava} | {init} | {} | {} | {:.4} | {:.0} |",
            pct(v["mdp"].rate),
            pct(v["memory"].rate),
            t.final_l1,
            t.seconds
        );
    }
    for suite in SUITES {
        per_task_table(&mut s, r, suite);
    }
    localisation_table(&mut s, r);
    let _ = writeln!(s, "\n## Token pruning of the full model\n");
    let _ = writeln!(
        s,
        "| pruned | memory % | mdp % | step ms | `small` preset step ms |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|");
    for p in &r.prune_sweep {
        let _ = writeln!(
            s,
            "| {:.0} % | {} | {} | {:.2} | {:.1} |",
            100.0 * p.ratio,
            pct(p.memory_rate),
            pct(p.mdp_rate),
            p.step_ms,
            p.small_step_ms
        );
    }
    let _ = writeln!(
        s,
        "\nFiles: `success_rates.png`, `training_curves_<variant>.png`, \
         `omega_strips/<variant>/<task>_omega_strip.png` (ava and full, first episode of each \
         memory task; blue = omega below 1, red = above)."
    );
    s
}

/// Where omega and the LLM's attention look, per variant and suite.
fn localisation_table(s: &mut String, r: &Report) {
    let _ = writeln!(
        s,
        "\n## Where the policy looks (share of the top 30 % visual tokens on task-relevant \
         pixels, %; random choice in brackets)\n"
    );
    let _ = writeln!(s, "| variant | suite | omega | LLM attention |");
    let _ = writeln!(s, "|---|---|---|---|");
    let cell = |l: Option<&Localisation>| {
        l.map_or("-".to_string(), |l| {
            format!("{} [{}]", pct(l.top), pct(l.random))
        })
    };
    for name in Variant::ALL.map(Variant::name) {
        for suite in SUITES {
            let v = &r.variants[name][suite];
            let _ = writeln!(
                s,
                "| {name} | {suite} | {} | {} |",
                cell(v.localisation.as_ref()),
                cell(v.attention_localisation.as_ref())
            );
        }
    }
}

/// The per-task table of `suite`: every variant's rate with its interval and wrong choices.
fn per_task_table(s: &mut String, r: &Report, suite: &str) {
    let _ = writeln!(
        s,
        "\n## Per task: {suite} (rate %, 95 % interval, wrong choices; chance %)\n"
    );
    let tasks: Vec<&String> = r.variants["full"][suite].tasks.keys().collect();
    let _ = writeln!(
        s,
        "| task | chance | {} |",
        Variant::ALL.map(Variant::name).join(" | ")
    );
    let _ = writeln!(s, "|---|---|{}", "---|".repeat(Variant::ALL.len()));
    for task in tasks {
        let chance = r.variants["full"][suite].tasks[task].chance;
        let cells: Vec<String> = Variant::ALL
            .iter()
            .map(|v| {
                let t = &r.variants[v.name()][suite].tasks[task];
                format!(
                    "{} [{}, {}] w{}",
                    pct(t.rate),
                    pct(t.ci95[0]),
                    pct(t.ci95[1]),
                    t.wrong
                )
            })
            .collect();
        let _ = writeln!(s, "| {task} | {} | {} |", pct(chance), cells.join(" | "));
    }
}

fn success_bars(path: &Path, r: &Report) -> anyhow::Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let n = Variant::ALL.len();
    let mut chart = ChartBuilder::on(&root)
        .caption("closed-loop success rate", (FONT, 26))
        .margin(20)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..(n as f64), -8f64..100f64)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .disable_x_axis()
        .y_desc("success %")
        .draw()?;
    // Variant names under their bar pairs (plotters' own x labels land between groups).
    chart.draw_series(
        Variant::ALL
            .iter()
            .enumerate()
            .map(|(i, v)| Text::new(v.name(), (i as f64 + 0.35, -2.0), (FONT, 18))),
    )?;
    let colours = [RGBColor(70, 130, 180), RGBColor(220, 90, 60)];
    for (k, suite) in SUITES.iter().enumerate() {
        let colour = colours[k];
        chart
            .draw_series(Variant::ALL.iter().enumerate().map(|(i, v)| {
                let rate = 100.0 * r.variants[v.name()][*suite].rate;
                let x0 = i as f64 + 0.15 + 0.35 * k as f64;
                Rectangle::new([(x0, 0.0), (x0 + 0.33, rate)], colour.filled())
            }))?
            .label(*suite)
            .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 12, y + 6)], colour.filled()));
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()?;
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
