use faer::linalg::matmul::matmul;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Mat, Par};
use std::time::Instant;
fn t(name: &str, f: &mut dyn FnMut()) {
    for _ in 0..100 {
        f();
    }
    let s = Instant::now();
    for _ in 0..2000 {
        f();
    }
    println!("{name}: {:.2} µs", s.elapsed().as_secs_f64() / 2000.0 * 1e6);
}
fn main() {
    let n = 240;
    let mut p = Mat::<f64>::from_fn(n, n, |i, j| ((i + 2 * j) % 7) as f64);
    let k = Mat::<f64>::from_fn(6, 18, |i, j| (i + j) as f64 * 0.01);
    let d = Mat::<f64>::from_fn(12, 12, |i, j| (i + j) as f64 * 0.01);
    let tmp = Mat::<f64>::from_fn(12, n, |i, j| (i + j) as f64 * 0.01);
    let mut out = Mat::<f64>::zeros(12, n);
    t("left 6x18 * 18x240", &mut || {
        let (q, mut v) = p.as_mut().split_at_row_mut(120);
        matmul(
            v.rb_mut().submatrix_mut(6, 0, 6, n),
            Accum::Add,
            k.as_ref(),
            q.rb().submatrix(0, 0, 18, n),
            1.0,
            Par::Seq,
        );
    });
    t("right 240x18 * (6x18)^T", &mut || {
        let (q, mut v) = p.as_mut().split_at_col_mut(120);
        matmul(
            v.rb_mut().submatrix_mut(0, 6, n, 6),
            Accum::Add,
            q.rb().submatrix(0, 0, n, 18),
            k.as_ref().transpose(),
            1.0,
            Par::Seq,
        );
    });
    t("drift 12x12 * 12x240", &mut || {
        matmul(
            out.as_mut(),
            Accum::Replace,
            d.as_ref(),
            tmp.as_ref(),
            1.0,
            Par::Seq,
        );
    });
    let w = Mat::<f64>::from_fn(n, 60, |i, j| ((i * 3 + j) % 5) as f64 * 0.01);
    t("P -= W W^T 240x60", &mut || {
        matmul(
            p.as_mut(),
            Accum::Add,
            w.as_ref(),
            w.as_ref().transpose(),
            -1.0,
            Par::Seq,
        );
    });
}
