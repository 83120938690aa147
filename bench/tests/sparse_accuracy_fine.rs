//! Where the sparse covariance loses accuracy on a fine grid: at 41 estimator nodes (the 1 m
//! arm at the paper's ds), against the exact every-tick filter with the same Q > 0, the same
//! truth and the same measurements (`rodloop_bench::accuracy`), 0.5 s, seed 11. The implicit
//! Crank–Nicolson step over the k = 10 ticks between refreshes and the held, delayed gain keep
//! the exact filter's accuracy when the subspace has every node (φ = I); the default subspace
//! of 16 control nodes (`form::auto_control_nodes`, M/M_c = 40/15, spans of 2 and 3 fine
//! intervals) keeps the positions but loses the velocities and rates, which the reduced gain
//! K = ΦK_z does not correct off the hat subspace (docs/benchmarks.md#bench-riccati). Not a
//! timing test.
use rodloop_bench::accuracy::{self, Rmse, Span};
use rodloop_estimator::ekf::{CovarianceSteps, FilterSettings};
use rodloop_estimator::form::{auto_control_nodes, CovarianceKind};

const NODES: usize = 41;

fn sparse(control_nodes: usize, every: usize) -> FilterSettings {
    let mut s = accuracy::exact_settings(0.02);
    s.gain_delay = 1;
    s.gain_every = every;
    s.covariance_steps = CovarianceSteps::FewestStable;
    s.covariance = CovarianceKind::Subspace { control_nodes };
    s
}

fn worst(r: &Rmse) -> f64 {
    r.p.max(r.r).max(r.v).max(r.w)
}

#[test]
fn at_41_nodes_the_subspace_loses_accuracy_only_by_its_reduction() {
    let span = Span::seconds(0.5, 2e-4);
    let exact = accuracy::run(NODES, accuracy::exact_settings(0.02), span, 11).expect("exact");
    // every node a control node: the implicit step and the held gain alone
    let full = accuracy::run(NODES, sparse(NODES, 10), span, 11).expect("full subspace");
    let full = full.ratio(&exact);
    eprintln!("C {NODES} k 10: {full:?}");
    assert!(
        worst(&full) <= 1.05,
        "the full-resolution subspace within 5 % of the exact filter in p, R, v, ω: {full:?}"
    );
    // the default subspace keeps the positions within 5 %, not the velocities and rates
    let c = auto_control_nodes(NODES);
    assert_eq!(c, 16, "the default at 41 nodes");
    let reduced = accuracy::run(NODES, sparse(c, 10), span, 11).expect("default subspace");
    let reduced = reduced.ratio(&exact);
    eprintln!("C {c} k 10: {reduced:?}");
    assert!(reduced.p <= 1.05, "{reduced:?}");
    assert!(
        reduced.v > 1.2 && reduced.w > 1.2,
        "the reduction's loss (a fix of it turns this assertion around): {reduced:?}"
    );
}
