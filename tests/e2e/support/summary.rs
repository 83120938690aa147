//! A run's `summary.json`, read through its type (`rodloop_report::summary::Summary`): the
//! tests name its fields, not strings.
use rodloop_report::summary::Summary;
use std::path::Path;

/// `dir/summary.json`; panics, saying why, if it is missing or does not read.
pub fn summary(dir: &Path) -> Summary {
    Summary::read(dir).unwrap_or_else(|e| panic!("summary.json: {e}"))
}
