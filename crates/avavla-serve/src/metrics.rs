//! Server metrics and their Prometheus text exposition (`GET /metrics`, format 0.0.4).
//! Written by hand: a handful of counters and fixed-bucket histograms behind short-held
//! mutexes is all a server with one model worker needs, and it keeps the dependency tree
//! small. Families: `avavla_requests_total{endpoint,status}`,
//! `avavla_request_duration_seconds{endpoint}` (histogram), `avavla_active_sessions`,
//! `avavla_batch_size` (histogram), `avavla_inference_duration_seconds` (histogram, one
//! observation per model call), `avavla_errors_total{kind}`.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Mutex;

const LATENCY_BUCKETS: &[f64] = &[
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];

#[derive(Debug, Clone)]
struct Histogram {
    bounds: &'static [f64],
    /// Non-cumulative counts per bucket; the last slot is +Inf.
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            counts: vec![0; bounds.len() + 1],
            sum: 0.0,
            count: 0,
        }
    }

    fn observe(&mut self, v: f64) {
        let i = self
            .bounds
            .iter()
            .position(|&b| v <= b)
            .unwrap_or(self.bounds.len());
        self.counts[i] += 1;
        self.sum += v;
        self.count += 1;
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let mut cum = 0;
        let sep = if labels.is_empty() { "" } else { "," };
        for (i, b) in self.bounds.iter().enumerate() {
            cum += self.counts[i];
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {cum}");
        }
        cum += self.counts[self.bounds.len()];
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {cum}");
        let braces = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{labels}}}")
        };
        let _ = writeln!(out, "{name}_sum{braces} {}", self.sum);
        let _ = writeln!(out, "{name}_count{braces} {}", self.count);
    }
}

/// All server metrics; shared behind an `Arc`.
#[derive(Debug)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(&'static str, &'static str), u64>>,
    latency: Mutex<BTreeMap<&'static str, Histogram>>,
    errors: Mutex<BTreeMap<&'static str, u64>>,
    batch_size: Mutex<Histogram>,
    inference: Mutex<Histogram>,
    active_sessions: AtomicI64,
}

impl Default for Metrics {
    fn default() -> Self {
        Self {
            requests: Mutex::default(),
            latency: Mutex::default(),
            errors: Mutex::default(),
            batch_size: Mutex::new(Histogram::new(BATCH_BUCKETS)),
            inference: Mutex::new(Histogram::new(LATENCY_BUCKETS)),
            active_sessions: AtomicI64::new(0),
        }
    }
}

/// A poisoned metrics mutex only means another thread panicked mid-update of a counter;
/// the numbers are still usable, so never propagate the poison.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Metrics {
    /// One finished request of `endpoint` ("ws" or "act") with `status` ("ok" / "error").
    pub fn request(&self, endpoint: &'static str, status: &'static str, seconds: f64) {
        *lock(&self.requests).entry((endpoint, status)).or_default() += 1;
        lock(&self.latency)
            .entry(endpoint)
            .or_insert_with(|| Histogram::new(LATENCY_BUCKETS))
            .observe(seconds);
    }

    pub fn error(&self, kind: &'static str) {
        *lock(&self.errors).entry(kind).or_default() += 1;
    }

    pub fn batch(&self, size: usize, seconds: f64) {
        lock(&self.batch_size).observe(size as f64);
        lock(&self.inference).observe(seconds);
    }

    pub fn session_opened(&self) {
        self.active_sessions.fetch_add(1, Ordering::Relaxed);
    }

    pub fn session_closed(&self) {
        self.active_sessions.fetch_sub(1, Ordering::Relaxed);
    }

    pub fn active_sessions(&self) -> i64 {
        self.active_sessions.load(Ordering::Relaxed)
    }

    /// (number of model calls, number of episodes stepped in them).
    pub fn batch_totals(&self) -> (u64, u64) {
        let h = lock(&self.batch_size);
        (h.count, h.sum as u64)
    }

    pub fn render(&self) -> String {
        let mut out = String::new();
        out.push_str("# HELP avavla_requests_total Requests answered, by endpoint and status.\n");
        out.push_str("# TYPE avavla_requests_total counter\n");
        for ((endpoint, status), n) in lock(&self.requests).iter() {
            let _ = writeln!(
                out,
                "avavla_requests_total{{endpoint=\"{endpoint}\",status=\"{status}\"}} {n}"
            );
        }
        out.push_str("# HELP avavla_request_duration_seconds Time from receiving a request to having its reply.\n");
        out.push_str("# TYPE avavla_request_duration_seconds histogram\n");
        for (endpoint, h) in lock(&self.latency).iter() {
            h.render(
                &mut out,
                "avavla_request_duration_seconds",
                &format!("endpoint=\"{endpoint}\""),
            );
        }
        out.push_str("# HELP avavla_active_sessions Open websocket sessions.\n");
        out.push_str("# TYPE avavla_active_sessions gauge\n");
        let _ = writeln!(out, "avavla_active_sessions {}", self.active_sessions());
        out.push_str("# HELP avavla_batch_size Episodes stepped together per model call.\n");
        out.push_str("# TYPE avavla_batch_size histogram\n");
        lock(&self.batch_size).render(&mut out, "avavla_batch_size", "");
        out.push_str(
            "# HELP avavla_inference_duration_seconds Duration of one batched model call.\n",
        );
        out.push_str("# TYPE avavla_inference_duration_seconds histogram\n");
        lock(&self.inference).render(&mut out, "avavla_inference_duration_seconds", "");
        out.push_str("# HELP avavla_errors_total Failed requests, by kind.\n");
        out.push_str("# TYPE avavla_errors_total counter\n");
        for (kind, n) in lock(&self.errors).iter() {
            let _ = writeln!(out, "avavla_errors_total{{kind=\"{kind}\"}} {n}");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposition() {
        let m = Metrics::default();
        m.request("ws", "ok", 0.003);
        m.request("ws", "ok", 0.2);
        m.error("decode");
        m.batch(3, 0.01);
        m.session_opened();
        let text = m.render();
        assert!(
            text.contains("avavla_requests_total{endpoint=\"ws\",status=\"ok\"} 2"),
            "{text}"
        );
        assert!(
            text.contains("avavla_request_duration_seconds_bucket{endpoint=\"ws\",le=\"0.005\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("avavla_request_duration_seconds_bucket{endpoint=\"ws\",le=\"+Inf\"} 2"),
            "{text}"
        );
        assert!(
            text.contains("avavla_batch_size_bucket{le=\"2\"} 0"),
            "{text}"
        );
        assert!(
            text.contains("avavla_batch_size_bucket{le=\"4\"} 1"),
            "{text}"
        );
        assert!(text.contains("avavla_active_sessions 1"), "{text}");
        assert!(
            text.contains("avavla_errors_total{kind=\"decode\"} 1"),
            "{text}"
        );
        assert_eq!(m.batch_totals(), (1, 3));
    }
}
