//! `rodloop blocks`: the block contract as JSON, for peers in other languages — every block's
//! iceoryx2 type name, size, alignment and fields (`rodloop_shared::block_layout`), the layout
//! hash and `rodloop.contract` attribute of a grid, and the service of each topic. The Python
//! mirror is tested against it (`tests/e2e/python_driver.rs`).

use rodloop_shared::block_layout::layouts;
use rodloop_shared::blocks::{Layout, CAPACITY, VERSION};
use rodloop_shared::config::MAX_NODES;
use rodloop_shared::transport::TopicName;

#[derive(clap::Args)]
pub struct BlocksArgs {
    /// The grid (nodes, base included) whose layout hash and contract attribute to print.
    #[arg(long, default_value_t = 21, value_parser = clap::value_parser!(u32).range(3..=MAX_NODES as i64))]
    pub nodes: u32,
    /// A run's configuration (TOML): print the four topics' grids, layout hashes, contract
    /// attributes and loop ports as that run has them, instead of a default grid's.
    #[arg(long, value_name = "FILE", conflicts_with = "nodes")]
    pub config: Option<std::path::PathBuf>,
    /// Override one key after the file (as `rodloop run --set`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// What `rodloop blocks` prints for its arguments: a configuration's topics (`--config`,
/// `--set`), or the default arm's grid of `--nodes`.
pub fn for_args(args: &BlocksArgs) -> Result<serde_json::Value, String> {
    if args.config.is_none() && args.set.is_empty() {
        return Ok(json(args.nodes as usize));
    }
    let config = rodloop_shared::config::Config::load(args.config.as_deref(), &args.set)
        .map_err(|e| e.to_string())?;
    Ok(for_config(&config))
}

/// The contract of `config`'s run: each topic's service, grid, layout hash, contract attribute
/// and loop ports (the subscriber and listener counts a publisher waits for), and the blocks.
pub fn for_config(config: &rodloop_shared::config::Config) -> serde_json::Value {
    use rodloop_shared::transport::loop_ports;
    let topic = |t: TopicName| {
        let layout = rodloop_shared::transport::layout_of(t, config);
        let ports = loop_ports(t, config);
        serde_json::json!({
            "service": t.service(),
            "observer_service": rodloop_shared::transport::Observed::<rodloop_shared::blocks::Command>::service_name(t),
            "block": t.block(),
            "publisher": t.publisher(),
            "nodes": layout.nodes(),
            "ds": layout.ds(),
            "layout_hash": format!("{:016x}", layout.hash()),
            "contract": layout.describe(),
            "subscribers": ports.subscribers,
            "listeners": ports.listeners,
        })
    };
    serde_json::json!({
        "version": VERSION,
        "capacity": CAPACITY,
        "markers": config.marker_arclengths(),
        "topics": [
            topic(TopicName::Measurement),
            topic(TopicName::Truth),
            topic(TopicName::Estimate),
            topic(TopicName::Command),
        ],
        "blocks": layouts(),
    })
}

/// The contract of a run with `nodes` grid nodes on the default 0.5 m arm: the node grid's
/// (Truth, Estimate, Command) and that of markers at its free nodes (Measurement).
pub fn json(nodes: usize) -> serde_json::Value {
    let grid = Layout::grid(nodes, 0.5 / (nodes as f64 - 1.0));
    let markers: Vec<f64> = (1..nodes).map(|i| i as f64 * grid.ds()).collect();
    let sensor = Layout::markers(&markers);
    let services: serde_json::Map<String, serde_json::Value> = [
        TopicName::Measurement,
        TopicName::Truth,
        TopicName::Estimate,
        TopicName::Command,
    ]
    .into_iter()
    .map(|t| (t.block().to_string(), t.service().into()))
    .collect();
    serde_json::json!({
        "version": VERSION,
        "capacity": CAPACITY,
        "nodes": nodes,
        "ds": grid.ds(),
        "layout_hash": format!("{:016x}", grid.hash()),
        "contract": grid.describe(),
        "markers": markers,
        "markers_layout_hash": format!("{:016x}", sensor.hash()),
        "markers_contract": sensor.describe(),
        "services": services,
        "blocks": layouts(),
    })
}
