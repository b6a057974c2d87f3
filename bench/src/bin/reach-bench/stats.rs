//! Latency series and their percentiles, from an HDR histogram (3
//! significant digits, 1 ns to 10 s).

use hdrhistogram::Histogram;

/// One measured quantity: its name and every sample, ns.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub values_ns: Vec<u64>,
}

/// Percentiles of a series, µs.
#[derive(Debug, Clone, Copy, Default)]
pub struct Summary {
    pub count: u64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

impl Series {
    pub fn new(name: &str) -> Self {
        Self {
            name: name.to_string(),
            values_ns: Vec::new(),
        }
    }

    /// Adds a sample; a negative one (clock skew between stamps taken on
    /// different cores is below 1 µs, so this means a bug) is clamped to 0.
    pub fn push(&mut self, ns: i64) {
        self.values_ns.push(ns.max(0) as u64);
    }

    pub fn summary(&self) -> Summary {
        let mut h =
            Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).expect("histogram bounds");
        for v in &self.values_ns {
            h.saturating_record((*v).max(1));
        }
        let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
        Summary {
            count: h.len(),
            p50: us(0.5),
            p90: us(0.9),
            p99: us(0.99),
            p999: us(0.999),
            max: h.max() as f64 / 1e3,
        }
    }

    pub fn json(&self) -> serde_json::Value {
        let s = self.summary();
        serde_json::json!({
            "count": s.count, "p50_us": s.p50, "p90_us": s.p90, "p99_us": s.p99,
            "p99_9_us": s.p999, "max_us": s.max,
        })
    }

    pub fn row(&self) -> String {
        let s = self.summary();
        format!(
            "| {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            self.name, s.count, s.p50, s.p90, s.p99, s.p999, s.max
        )
    }
}

/// The header of a table of [`Series::row`]s.
pub const TABLE_HEADER: &str =
    "| series | n | p50 µs | p90 µs | p99 µs | p99.9 µs | max µs |\n|---|---|---|---|---|---|---|";
