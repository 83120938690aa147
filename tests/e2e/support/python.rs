//! The Python the end-to-end tests run the readers nobody here wrote (`view.rs`, `ros_wire.rs`)
//! and the Python driver (`python_driver.rs`) with: the packages of
//! `tests/python/requirements.txt`, pinned.
use std::path::{Path, PathBuf};
use std::process::Command;

pub fn python_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python")
}

/// A Python with the pinned readers: `RODLOOP_PYTHON` if set, else a virtual environment under
/// the target folder, made on first use from PyPI. `None` (the test says it skipped) only where
/// there is no python3 and this is not CI.
pub fn python() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("RODLOOP_PYTHON") {
        let p = PathBuf::from(p);
        assert!(
            p.is_file(),
            "RODLOOP_PYTHON = {} is not a file",
            p.display()
        );
        return Some(p);
    }
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pyvenv");
    let py = venv.join("bin").join("python");
    let ready = |py: &Path| {
        Command::new(py)
            .args([
                "-c",
                "import mcap, mcap_protobuf, iceoryx2, blake3, xxhash, zenoh, zenoh_ros_type, rosbags",
            ])
            .status()
            .is_ok_and(|s| s.success())
    };
    if py.is_file() && ready(&py) {
        return Some(py);
    }
    let made = Command::new("python3")
        .args(["-m", "venv", "--clear"])
        .arg(&venv)
        .status();
    match made {
        Ok(s) if s.success() => {}
        other => {
            let why = format!("python3 -m venv failed ({other:?})");
            assert!(std::env::var_os("CI").is_none(), "CI runs this test: {why}");
            eprintln!("SKIPPED: {why}; install python3 (with venv) to run this test");
            return None;
        }
    }
    let pip = Command::new(&py)
        .args(["-m", "pip", "install", "--quiet", "-r"])
        .arg(python_dir().join("requirements.txt"))
        .status()
        .expect("pip starts");
    assert!(
        pip.success(),
        "pip install -r tests/python/requirements.txt"
    );
    assert!(ready(&py), "the readers import after pip install");
    Some(py)
}

/// What `tests/python/SCRIPT RECORD` prints, as JSON (the files that include this module and
/// read no JSON leave it unused).
#[allow(dead_code)]
pub fn python_json(py: &Path, script: &str, record: &Path) -> serde_json::Value {
    let read = Command::new(py)
        .arg(python_dir().join(script))
        .arg(record)
        .output()
        .expect("python starts");
    assert!(
        read.status.success(),
        "{script}: {}",
        String::from_utf8_lossy(&read.stderr)
    );
    serde_json::from_slice(&read.stdout).expect("JSON")
}
