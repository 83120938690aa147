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
