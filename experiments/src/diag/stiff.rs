//! Diagnostic (not part of the suite): where the estimate's angular-velocity error lives along
//! the arm in a run. `cargo run --release -p rodloop-launcher --example stiff_diag -- KEY=VALUE…`
//! (EVERY=ticks between prints). Prints per estimator node |ω̂ − ω| (body frame: bending x, y,
//! twist z), with the truth read at the same arclength (the plant's edges must divide the estimator's).
use rodloop_runtime::closed_loop::SingleLoop;
use rodloop_shared::config::Config;

fn main() {
    let sets: Vec<String> = std::env::args().skip(1).collect();
    let config = match Config::load(None, &sets) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let every: u64 = std::env::var("EVERY")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(500);
    let n = config.estimator.nodes;
    if (config.rod.nodes - 1) % (n - 1) != 0 {
        eprintln!(
            "rod.nodes = {}: this diagnostic reads the truth at the estimator's nodes, so the \
             plant's edges must divide the estimator's ({} nodes); accepted: 1 + j·{}",
            config.rod.nodes,
            n,
            n - 1
        );
        std::process::exit(2);
    }
    let stride = (config.rod.nodes - 1) / (n - 1);
    let mut l = match SingleLoop::new(&config) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    for k in 0..=config.ticks() {
        if let Err(e) = l.blocks(k) {
            println!("tick {k}: {e}");
            return;
        }
        if k % every == 0 {
            let (e, t) = (&l.e, &l.t);
            let mut line = format!("{:6.3}", k as f64 * config.sim.dt);
            let mut worst = (0.0, 0, [0.0; 3]);
            for i in 1..n {
                let j = i * stride;
                // body-frame ω of each; compare in the estimate's body frame via world vectors
                let re = |c: usize| e.r[c][i];
                let rt = |c: usize| t.r[c][j];
                let we = [e.w[0][i], e.w[1][i], e.w[2][i]];
                let wt = [t.w[0][j], t.w[1][j], t.w[2][j]];
                // world = R ω (R row-major in r[3*row + col])
                let world = |r: &dyn Fn(usize) -> f64, w: [f64; 3]| {
                    [0, 1, 2].map(|a| (0..3).map(|b| r(3 * a + b) * w[b]).sum::<f64>())
                };
                let (ae, at) = (world(&re, we), world(&rt, wt));
                let d = [ae[0] - at[0], ae[1] - at[1], ae[2] - at[2]];
                // back into the estimate's body frame
                let db = [0, 1, 2].map(|b| (0..3).map(|a| re(3 * a + b) * d[a]).sum::<f64>());
                let norm = (db[0] * db[0] + db[1] * db[1] + db[2] * db[2]).sqrt();
                line.push_str(&format!(" {norm:6.1}"));
                if norm > worst.0 {
                    worst = (norm, i, db);
                }
            }
            println!(
                "{line} | worst node {} body ({:.1}, {:.1}, {:.1})",
                worst.1, worst.2[0], worst.2[1], worst.2[2]
            );
        }
        if k < config.ticks() {
            if let Err(e) = l.advance() {
                println!("tick {k}: {e}");
                return;
            }
        }
    }
}
