//! The per-feature statistics of LeRobot's `meta/stats.json` and of the `stats/<feature>/...`
//! columns of `meta/episodes`, as lerobot 0.6 records them: min, max, mean, std, count and
//! the [`QUANTILES`], per dimension of a vector feature and per channel of a camera.

use serde_json::{json, Map, Value};

/// The `q`-quantile (`0 <= q <= 1`) of ascending `sorted` values, with numpy's default
/// linear interpolation. Returns NaN for an empty slice.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let h = (sorted.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let t = h - lo as f64;
    let (a, b) = (sorted[lo], sorted[hi]);
    // numpy's _lerp: interpolate from the nearer end, which keeps q = 1 exact.
    if t >= 0.5 {
        b - (b - a) * (1.0 - t)
    } else {
        a + (b - a) * t
    }
}

/// Per-channel pixel statistics of one camera; u8 values make exact quantiles cheap
/// through a 256-bin histogram.
#[derive(Clone)]
pub(crate) struct PixelStats {
    hist: [[u64; 256]; 3],
    sum: [f64; 3],
    sum_sq: [f64; 3],
}

impl Default for PixelStats {
    fn default() -> Self {
        PixelStats {
            hist: [[0; 256]; 3],
            sum: [0.0; 3],
            sum_sq: [0.0; 3],
        }
    }
}

impl PixelStats {
    /// Adds the pixels of one HWC RGB image.
    pub(crate) fn add(&mut self, hwc: &[u8]) {
        for px in hwc.chunks_exact(3) {
            for (c, &v) in px.iter().enumerate() {
                self.hist[c][v as usize] += 1;
                let f = v as f64 / 255.0;
                self.sum[c] += f;
                self.sum_sq[c] += f * f;
            }
        }
    }

    /// The k-th smallest value (0-based) of channel `c`, scaled to [0, 1].
    fn order_stat(&self, c: usize, k: u64) -> f64 {
        let mut seen = 0;
        for (v, &n) in self.hist[c].iter().enumerate() {
            seen += n;
            if seen > k {
                return v as f64 / 255.0;
            }
        }
        1.0
    }

    fn quantile(&self, c: usize, q: f64) -> f64 {
        let n: u64 = self.hist[c].iter().sum();
        if n == 0 {
            return f64::NAN;
        }
        let h = (n - 1) as f64 * q;
        let lo = h.floor() as u64;
        let (a, b) = (
            self.order_stat(c, lo),
            self.order_stat(c, (lo + 1).min(n - 1)),
        );
        a + (b - a) * (h - lo as f64)
    }

    /// lerobot's image stats layout: each statistic has shape (3, 1, 1), values in [0, 1].
    pub(crate) fn to_json(&self) -> Value {
        let n: u64 = self.hist[0].iter().sum();
        let per_channel = |f: &dyn Fn(usize) -> f64| {
            Value::from((0..3).map(|c| json!([[f(c)]])).collect::<Vec<_>>())
        };
        let nf = n.max(1) as f64;
        let mut obj = Map::new();
        obj.insert("min".into(), per_channel(&|c| self.quantile(c, 0.0)));
        obj.insert("max".into(), per_channel(&|c| self.quantile(c, 1.0)));
        obj.insert("mean".into(), per_channel(&|c| self.sum[c] / nf));
        obj.insert(
            "std".into(),
            per_channel(&|c| {
                let m = self.sum[c] / nf;
                (self.sum_sq[c] / nf - m * m).max(0.0).sqrt()
            }),
        );
        obj.insert("count".into(), json!([n]));
        for (name, q) in QUANTILES {
            obj.insert(name.into(), per_channel(&|c| self.quantile(c, q)));
        }
        Value::Object(obj)
    }
}

/// The quantiles lerobot 0.6 records per feature.
const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// min/max/mean/std/count/quantiles of a vector feature, per dimension.
#[derive(Clone)]
pub(crate) struct VectorStats {
    /// Number of rows the statistics are over.
    pub(crate) count: u64,
    /// `(name, one value per dimension)`: min, max, mean, std, then the [`QUANTILES`].
    pub(crate) stats: Vec<(&'static str, Vec<f64>)>,
}

impl VectorStats {
    /// Statistics over `values`, `dim` numbers per row, rows back to back.
    pub(crate) fn compute(values: &[f64], dim: usize) -> VectorStats {
        let rows = values.len().checked_div(dim).unwrap_or(0);
        let mut out: Vec<(&'static str, Vec<f64>)> = ["min", "max", "mean", "std"]
            .iter()
            .map(|n| (*n, Vec::new()))
            .collect();
        out.extend(QUANTILES.iter().map(|(n, _)| (*n, Vec::new())));
        let mut col = Vec::with_capacity(rows);
        for d in 0..dim {
            col.clear();
            col.extend(values.iter().skip(d).step_by(dim).copied());
            let n = col.len().max(1) as f64;
            let mean = col.iter().sum::<f64>() / n;
            let std = (col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n).sqrt();
            col.sort_by(f64::total_cmp);
            out[0].1.push(col.first().copied().unwrap_or(f64::NAN));
            out[1].1.push(col.last().copied().unwrap_or(f64::NAN));
            out[2].1.push(mean);
            out[3].1.push(std);
            for (i, (_, q)) in QUANTILES.iter().enumerate() {
                out[4 + i].1.push(quantile_sorted(&col, *q));
            }
        }
        VectorStats {
            count: rows as u64,
            stats: out,
        }
    }

    /// The feature's entry of `meta/stats.json`.
    pub(crate) fn to_json(&self) -> Value {
        let mut obj: Map<String, Value> = self
            .stats
            .iter()
            .map(|(n, v)| (n.to_string(), json!(v)))
            .collect();
        obj.insert("count".into(), json!([self.count]));
        Value::Object(obj)
    }
}
