//! The sparse covariance (the reduced error subspace with its implicit step) against the exact
//! every-tick filter with the same Q > 0, the same truth and the same measurements
//! (`rodloop_bench::accuracy`): the default form's position RMSE within 5 % of the exact
//! filter's at 21 nodes (docs/decisions/0001-reduced-error-subspace.md). Not a timing test: the
//! cost is `bench riccati`'s to measure. `RODLOOP_SPARSE=C:K,...` adds other control-node
//! counts and intervals to print.
use rodloop_bench::accuracy::{self, Span};
use rodloop_estimator::ekf::{CovarianceSteps, FilterSettings};
use rodloop_estimator::form::{auto_control_nodes, CovarianceKind};
use rodloop_shared::config::{Config, CovarianceStructure};

fn sparse(control_nodes: usize, every: usize) -> FilterSettings {
    sparse_delayed(control_nodes, every, 1)
}

fn sparse_delayed(control_nodes: usize, every: usize, delay: usize) -> FilterSettings {
    let mut s = accuracy::exact_settings(0.02);
    s.gain_delay = delay;
    s.gain_every = every;
    s.covariance_steps = CovarianceSteps::FewestStable;
    s.covariance = CovarianceKind::Subspace { control_nodes };
    s
}

/// The default sparse form (C = 70 % of the nodes, at most 16; the default gain interval)
/// against the exact filter with the same Q > 0 on `nodes` nodes, 0.5 s, seed 11: both RMSEs,
/// after asserting the position ratio within `within`.
fn default_against_exact(nodes: usize, within: f64) -> (accuracy::Rmse, accuracy::Rmse) {
    let config = Config::default();
    let every = config.estimator.gain_every as usize;
    let span = Span::seconds(0.5, config.sim.dt);
    let exact = accuracy::run(nodes, accuracy::exact_settings(0.02), span, 11).expect("exact");
    let c = auto_control_nodes(nodes);
    let got = accuracy::run(nodes, sparse(c, every), span, 11).expect("sparse");
    let ratio = got.ratio(&exact);
    eprintln!("{nodes} nodes: exact {exact:?}\nsparse C {c} k {every}: {got:?}\nratio {ratio:?}");
    assert!(
        ratio.p <= within,
        "{nodes} nodes: position RMSE {:.4} × the exact filter's",
        ratio.p
    );
    (exact, got)
}

#[test]
fn the_default_sparse_covariance_is_within_five_percent_of_the_exact_filter_at_21_nodes() {
    let config = Config::default();
    assert_eq!(
        config.estimator.covariance,
        CovarianceStructure::Sparse,
        "the default form"
    );
    let nodes = config.rod.nodes;
    let (exact, got) = default_against_exact(nodes, 1.05);
    // and it is a different filter, not the exact one by accident
    assert!(got != exact);
    // C:K or C:K:D (D the gain delay, default 1), e.g. RODLOOP_SPARSE=15:10:11,15:20
    let span = Span::seconds(0.5, config.sim.dt);
    let extra = std::env::var("RODLOOP_SPARSE").unwrap_or_default();
    for item in extra.split(',').filter(|s| !s.is_empty()) {
        let parts: Vec<usize> = item.split(':').filter_map(|p| p.parse().ok()).collect();
        let (c, k, d) = match parts[..] {
            [c, k] => (c, k, 1),
            [c, k, d] => (c, k, d),
            _ => continue,
        };
        let got = accuracy::run(nodes, sparse_delayed(c, k, d), span, 11).expect("sparse");
        eprintln!("C {c} k {k} delay {d}: ratio {:?}", got.ratio(&exact));
    }
}

#[test]
fn every_second_node_is_not_enough_at_21_nodes() {
    // the yardstick can fail: the subspace of 11 control nodes loses > 5 %
    let span = Span::seconds(0.5, 2e-4);
    let exact = accuracy::run(21, accuracy::exact_settings(0.02), span, 11).expect("exact");
    let got = accuracy::run(21, sparse(11, 10), span, 11).expect("sparse");
    assert!(got.ratio(&exact).p > 1.05, "{:?}", got.ratio(&exact));
}

/// The finer grids: position within 5 % at 41 nodes and 10 % at 81
/// (docs/decisions/0001-reduced-error-subspace.md).
#[test]
fn the_default_sparse_covariance_is_within_five_percent_at_41_nodes() {
    default_against_exact(41, 1.05);
}

/// Ignored in the suite: the exact reference costs ≈ 25 ms a tick at 81 nodes, ≈ 100 s in all
/// (`cargo test --release -p rodloop-bench --test sparse_accuracy -- --ignored --nocapture`).
#[test]
#[ignore]
fn the_default_sparse_covariance_is_within_ten_percent_at_81_nodes() {
    default_against_exact(81, 1.10);
}
