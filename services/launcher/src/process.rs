//! What the three role processes share: their command line, pinning, the "is my launcher still
//! there" check, and the one-line error and exit code a failing process leaves.

use rodloop_shared::config::Config;
use std::path::PathBuf;
use std::time::Duration;

/// How long a role waits for the block it needs before it calls its peer gone. Generous: in
/// lockstep the slowest role (the filter at 81 nodes: ~15 ms a tick) sets the pace.
pub const PEER_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a publisher waits at start-up for its subscribers.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);

#[derive(clap::Parser, Debug)]
pub struct ProcessArgs {
    /// The run's configuration (the launcher writes it to DIR/config.toml).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The run's iceoryx2 prefix (every peer of one run uses the same).
    #[arg(long)]
    pub prefix: String,
    /// Pin this process to this CPU.
    #[arg(long)]
    pub core: Option<usize>,
    /// The run's output folder (latency histograms go there).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The driver ticks on the wall clock at 1/dt (late commands are counted deadline misses).
    #[arg(long)]
    pub realtime: bool,
}

impl ProcessArgs {
    pub fn load(&self) -> Result<Config, String> {
        Config::load(Some(&self.config), &[]).map_err(|e| e.to_string())
    }
}

/// Pins the calling thread to CPU `core` (built directly: `get_core_ids()` would only list the
/// cores of the current mask, API-NOTES.md).
pub fn pin(core: Option<usize>) {
    if let Some(id) = core {
        let _ = core_affinity::set_for_current(core_affinity::CoreId { id });
    }
}

/// `Some(why)` once the process that started this one is gone (re-parented), so that a role
/// never outlives its launcher by more than a wait slice.
pub fn orphaned(parent: u32) -> Option<String> {
    (std::os::unix::process::parent_id() != parent).then(|| "the launcher is gone".to_string())
}

/// Writes a latency histogram (nanoseconds) to `DIR/<name>.hgrm` in microseconds.
pub fn write_histogram(
    dir: &std::path::Path,
    name: &str,
    h: &hdrhistogram::Histogram<u64>,
) -> Result<(), String> {
    let path = dir.join(format!("{name}.hgrm"));
    let mut w = std::io::BufWriter::new(
        std::fs::File::create(&path).map_err(|e| format!("{}: {e}", path.display()))?,
    );
    rodloop_bench::hgrm::write_hgrm(h, &mut w)
        .and_then(|()| std::io::Write::flush(&mut w))
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// Runs a role's `main`: an error is one line on stderr (`<role>: error: ...`) and exit code 1.
pub fn exit_with(role: &str, result: Result<(), String>) -> ! {
    match result {
        Ok(()) => std::process::exit(0),
        Err(e) => {
            eprintln!("{role}: error: {e}");
            std::process::exit(1)
        }
    }
}
