//! The filter's diagnostics, each a `rodloop diag` subcommand: [`closed`] (the covariance in the
//! closed loop and its tick map's spectral radius), [`held_gain`] (the error map of a gain held
//! over the next tick) and [`stiff`] (the estimate's angular-velocity error along the arm).
//! Each runs the loop single-process and prints its lines to stdout as it goes.
use std::io::Write;

pub mod closed;
pub mod held_gain;
pub mod stiff;

/// Why a diagnostic stopped early: an input it cannot take (its one line), or stdout failing.
enum Stop {
    Input(String),
    Output(std::io::Error),
}

impl From<String> for Stop {
    fn from(e: String) -> Stop {
        Stop::Input(e)
    }
}

impl From<std::io::Error> for Stop {
    fn from(e: std::io::Error) -> Stop {
        Stop::Output(e)
    }
}

/// Runs `body` on stdout: its input error as the one line, a reader that went away (`| head`)
/// as a quiet end, any other write error named.
fn on_stdout(body: impl FnOnce(&mut dyn Write) -> Result<(), Stop>) -> Result<(), String> {
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    match body(&mut out).and_then(|()| out.flush().map_err(Stop::Output)) {
        Ok(()) => Ok(()),
        Err(Stop::Input(e)) => Err(e),
        Err(Stop::Output(e)) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        Err(Stop::Output(e)) => Err(format!("cannot write to stdout: {e}")),
    }
}

/// The largest modulus of a square matrix's eigenvalues: the spectral radius of a tick map.
fn radius(m: &nalgebra::DMatrix<f64>) -> f64 {
    m.clone()
        .complex_eigenvalues()
        .iter()
        .map(|c| c.norm())
        .fold(0.0, f64::max)
}
