//! The standard HdrHistogram percentile distribution text (`.hgrm`, as HdrHistogram's
//! `outputPercentileDistribution` writes it and its plotters read it), values in microseconds.

use hdrhistogram::Histogram;
use std::io::Write;

/// A latency histogram in nanoseconds, 1 ns to 100 s at 3 significant digits.
pub fn latency_histogram() -> Result<Histogram<u64>, String> {
    Histogram::new_with_bounds(1, 100_000_000_000, 3).map_err(|e| format!("histogram: {e}"))
}

/// Writes `h` (nanoseconds) as a percentile distribution in microseconds.
pub fn write_hgrm(h: &Histogram<u64>, w: &mut impl Write) -> std::io::Result<()> {
    writeln!(
        w,
        "{:>12} {:>14} {:>10} {:>14}\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    )?;
    let mut total = 0u64;
    for v in h.iter_quantiles(5) {
        total += v.count_since_last_iteration();
        let q = v.quantile_iterated_to();
        let value = v.value_iterated_to() as f64 / 1e3;
        if q < 1.0 {
            writeln!(
                w,
                "{value:>12.3} {q:>2.12} {total:>10} {:>14.2}",
                1.0 / (1.0 - q)
            )?;
        } else {
            writeln!(w, "{value:>12.3} {q:>2.12} {total:>10}")?;
        }
    }
    writeln!(
        w,
        "#[Mean    = {:>12.3}, StdDeviation   = {:>12.3}]",
        h.mean() / 1e3,
        h.stdev() / 1e3
    )?;
    writeln!(
        w,
        "#[Max     = {:>12.3}, Total count    = {:>12}]",
        h.max() as f64 / 1e3,
        h.len()
    )?;
    writeln!(
        w,
        "#[Buckets = {:>12}, SubBuckets     = {:>12}]",
        h.buckets(),
        h.distinct_values()
    )
}

/// A duration as a histogram value: nanoseconds, saturating (a u64 of ns is 584 years).
pub fn nanos(d: std::time::Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// p50, p99, p99.9 and max in microseconds, for summaries.
pub fn percentiles_us(h: &Histogram<u64>) -> serde_json::Value {
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
    serde_json::json!({
        "count": h.len(),
        "p50_us": us(0.5),
        "p99_us": us(0.99),
        "p999_us": us(0.999),
        "p9999_us": us(0.9999),
        "max_us": h.max() as f64 / 1e3,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_distribution_ends_at_the_max_with_every_count() {
        let mut h = latency_histogram().expect("valid bounds");
        for ns in 1..=10_000u64 {
            h.saturating_record(ns * 100); // 0.1 µs … 1 ms, uniform
        }
        let mut out = Vec::new();
        write_hgrm(&h, &mut out).expect("written");
        let text = String::from_utf8(out).expect("utf-8");
        let last = text
            .lines()
            .rfind(|l| !l.starts_with('#') && !l.trim().is_empty())
            .expect("rows");
        let cols: Vec<&str> = last.split_whitespace().collect();
        assert_eq!(cols[2], "10000", "{last}");
        let v: f64 = cols[0].parse().expect("value");
        assert!((v - 1000.0).abs() < 1.0, "{v}");
        // the median of a uniform 0.1..1000 µs is ≈ 500 µs
        let p = percentiles_us(&h);
        assert!((p["p50_us"].as_f64().expect("p50") - 500.0).abs() < 1.0);
    }
}
