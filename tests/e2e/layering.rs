//! The crates' one-way dependencies (docs/architecture.md), read from `cargo metadata`, dev-
//! dependencies included: each crate depends only on crates of lower layers, and the role
//! crates — plant, estimator, controller, replay — on none of each other: they meet only
//! through the contract.
use std::collections::BTreeMap;
use std::process::Command;

/// The layers, lowest first: a crate may depend on crates of lower layers only.
const LAYERS: &[&[&str]] = &[
    &["rodloop-telemetry", "rodloop-ros"],
    &["rodloop-shared"],
    &[
        "rodloop-plant",
        "rodloop-estimator",
        "rodloop-controller",
        "rodloop-replay",
    ],
    &["rodloop-report"],
    &["rodloop-recorder"],
    &["rodloop-runtime"],
    &["rodloop-supervisor", "rodloop-experiments", "rodloop-link"],
    &["rodloop-bench"],
    &["rodloop"],
    &["rodloop-tests"],
];

fn layer_of(name: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&name))
}

/// Each workspace crate's rodloop dependencies (normal, dev and build alike).
fn workspace_dependencies() -> BTreeMap<String, Vec<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--no-deps",
            "--format-version",
            "1",
            "--offline",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).expect("metadata is JSON");
    let mut deps = BTreeMap::new();
    for p in meta["packages"].as_array().expect("packages") {
        let name = p["name"].as_str().expect("a name").to_string();
        let on: Vec<String> = p["dependencies"]
            .as_array()
            .expect("dependencies")
            .iter()
            .filter_map(|d| d["name"].as_str())
            .filter(|d| *d == "rodloop" || d.starts_with("rodloop-"))
            .map(String::from)
            .collect();
        deps.insert(name, on);
    }
    deps
}

/// What breaks the layering in `deps`: a crate in no layer, or a dependency on its own layer
/// or a higher one.
fn violations(deps: &BTreeMap<String, Vec<String>>) -> Vec<String> {
    let mut wrong = Vec::new();
    for (name, on) in deps {
        let Some(mine) = layer_of(name) else {
            wrong.push(format!("{name} is in no layer of tests/e2e/layering.rs"));
            continue;
        };
        for d in on {
            match layer_of(d) {
                Some(theirs) if theirs < mine => {}
                _ => wrong.push(format!("{name} depends on {d}")),
            }
        }
    }
    wrong
}

#[test]
fn every_crate_depends_only_on_lower_layers() {
    let deps = workspace_dependencies();
    let wrong = violations(&deps);
    assert!(wrong.is_empty(), "layering broken: {}", wrong.join("; "));
    assert_eq!(
        deps.len(),
        LAYERS.iter().map(|l| l.len()).sum::<usize>(),
        "every crate of the layers is in the workspace"
    );
}

/// The check has teeth: a role that used another role, the contract that used a role, and a
/// crate nobody placed are each caught.
#[test]
fn a_dependency_against_the_layers_is_caught() {
    let deps = BTreeMap::from([
        (
            "rodloop-estimator".to_string(),
            vec!["rodloop-plant".to_string()],
        ),
        (
            "rodloop-shared".to_string(),
            vec!["rodloop-controller".to_string()],
        ),
        ("rodloop-gadget".to_string(), vec![]),
        (
            "rodloop-runtime".to_string(),
            vec!["rodloop-shared".to_string()],
        ),
    ]);
    let wrong = violations(&deps);
    assert_eq!(wrong.len(), 3, "{wrong:?}");
    assert!(wrong
        .iter()
        .any(|w| w == "rodloop-estimator depends on rodloop-plant"));
    assert!(wrong
        .iter()
        .any(|w| w == "rodloop-shared depends on rodloop-controller"));
}
