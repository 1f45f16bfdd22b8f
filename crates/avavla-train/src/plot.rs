//! The training-curves PNG: four panels over the optimiser step, drawn with plotters'
//! bitmap backend from the metrics records.
//!
//! Panels: L_total and L1 (log scale, the quantities that fall by orders of magnitude);
//! L_omega and the mean omega against its target's scale (AVA runs; a note otherwise);
//! the learning rate (warm-up and cosine); the gradient norm before clipping with the
//! softmax temperature tau of AVA runs (log scale, both are O(0.1 - 10)).

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::metrics::Metrics;

type PlotResult<T = ()> = Result<T, Box<dyn std::error::Error>>;

/// The font every plot of the project draws its text with: DejaVu Sans, embedded in the
/// binary (`assets/fonts/`, its licence beside it), so that plotting needs neither
/// fontconfig to build nor any font installed to run.
pub const FONT: &str = "sans-serif";

/// Registers [`FONT`] with plotters, once; every function that draws text calls it first.
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let bytes = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");
        if plotters::style::register_font(FONT, FontStyle::Normal, bytes).is_err() {
            unreachable!("the embedded DejaVu Sans is a valid TrueType font");
        }
    });
}

/// One named curve of (step, value) points.
struct Curve<'a> {
    label: &'a str,
    color: RGBColor,
    points: Vec<(f64, f64)>,
}

fn curve<'a>(
    records: &[Metrics],
    label: &'a str,
    color: RGBColor,
    value: impl Fn(&Metrics) -> Option<f64>,
) -> Curve<'a> {
    Curve {
        label,
        color,
        points: records
            .iter()
            .filter_map(|m| value(m).map(|v| (m.step as f64, v)))
            .filter(|(_, v)| v.is_finite())
            .collect(),
    }
}

/// Draws `OUT/training_curves.png` from `records` (nothing to draw is not an error: the
/// panels are then empty).
pub fn training_curves(records: &[Metrics], title: &str, path: &Path) -> PlotResult {
    register_font();
    let root = BitMapBackend::new(path, (1400, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(&format!("training {title}"), (FONT, 28))?;
    let panels = root.split_evenly((2, 2));
    let steps = (
        records.first().map_or(0.0, |m| m.step as f64),
        records.last().map_or(1.0, |m| m.step as f64),
    );
    let ava = records.iter().any(|m| m.omega_mean.is_some());
    panel(
        &panels[0],
        "loss (L_total) and L1",
        steps,
        true,
        &[
            curve(records, "L_total", RED, |m| Some(m.loss)),
            curve(records, "L1", BLUE, |m| Some(m.l1)),
        ],
    )?;
    if ava {
        panel(
            &panels[1],
            "AVA: L_omega and mean omega",
            steps,
            false,
            &[
                curve(records, "L_omega", RED, |m| m.l_omega),
                curve(records, "mean omega", GREEN, |m| m.omega_mean),
            ],
        )?;
    } else {
        panels[1].draw(&Text::new(
            "no AVA module (OFT baseline): no omega",
            (60, 200),
            (FONT, 20),
        ))?;
    }
    panel(
        &panels[2],
        "learning rate",
        steps,
        false,
        &[curve(records, "lr", MAGENTA, |m| Some(m.lr))],
    )?;
    panel(
        &panels[3],
        if ava {
            "grad norm (before clipping) and tau"
        } else {
            "grad norm (before clipping)"
        },
        steps,
        true,
        &[
            curve(records, "grad norm", BLACK, |m| Some(m.grad_norm)),
            // tau only matters with the AVA score head.
            curve(records, "tau", CYAN, |m| m.omega_mean.map(|_| m.tau)),
        ],
    )?;
    root.present()?;
    Ok(())
}

fn panel(
    area: &DrawingArea<BitMapBackend, Shift>,
    caption: &str,
    (x0, x1): (f64, f64),
    log_y: bool,
    curves: &[Curve],
) -> PlotResult {
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    // A log axis is drawn as a linear axis over log10(value): plotters' own log axis only
    // labels powers of ten, which leaves a curve spanning one decade with one label.
    let curves: Vec<Curve> = curves
        .iter()
        .map(|c| Curve {
            label: c.label,
            color: c.color,
            points: if log_y {
                c.points
                    .iter()
                    .filter(|p| p.1 > 0.0)
                    .map(|&(x, y)| (x, y.log10()))
                    .collect()
            } else {
                c.points.clone()
            },
        })
        .collect();
    let values = curves.iter().flat_map(|c| c.points.iter().map(|p| p.1));
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
    let pad = ((hi - lo) * 0.08).max(if log_y { 0.05 } else { 1e-9 });
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(80)
        .build_cartesian_2d(x0..x1, (lo - pad)..(hi + pad))?;
    let y_label = |v: &f64| {
        if log_y {
            number(10f64.powf(*v))
        } else {
            number(*v)
        }
    };
    chart
        .configure_mesh()
        .x_desc("step")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_labels(8)
        .y_label_formatter(&y_label)
        .y_desc(if log_y { "log scale" } else { "" })
        .light_line_style(RGBColor(240, 240, 240))
        .label_style((FONT, 14))
        .draw()?;
    draw_curves(&mut chart, &curves)
}

/// A compact axis label with 2 significant digits: plain decimals in [0.001, 10^4),
/// scientific notation otherwise.
fn number(v: f64) -> String {
    let a = v.abs();
    if a < 1e-12 {
        "0".to_string()
    } else if (1e-3..1e4).contains(&a) {
        let decimals = (1 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{v:.decimals$}");
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    } else {
        format!("{v:.1e}")
    }
}

fn draw_curves<'a, DB, CT>(chart: &mut ChartContext<'a, DB, CT>, curves: &[Curve]) -> PlotResult
where
    DB: DrawingBackend + 'a,
    DB::ErrorType: 'static,
    CT: CoordTranslate<From = (f64, f64)>,
{
    for c in curves.iter().filter(|c| !c.points.is_empty()) {
        let color = c.color;
        chart
            .draw_series(LineSeries::new(
                c.points.iter().copied(),
                color.stroke_width(2),
            ))?
            .label(c.label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 16))
        .position(SeriesLabelPosition::UpperRight)
        .draw()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Purpose: text draws with the embedded font on a machine without fonts or fontconfig
    /// (the bare-machine build): a label inked into a white bitmap changes its pixels.
    #[test]
    fn the_embedded_font_draws_text() {
        register_font();
        let (w, h) = (120u32, 40u32);
        let mut buffer = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
            root.draw(&Text::new("L1 0.03", (4, 8), (FONT, 20).into_font()))
                .unwrap();
            root.present().unwrap();
        }
        let inked = buffer.iter().filter(|&&v| v < 128).count();
        assert!(inked > 50, "{inked} dark bytes");
    }
}
