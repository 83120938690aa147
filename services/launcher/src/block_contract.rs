//! `rodloop blocks`: the block contract as JSON, for peers in other languages — every block's
//! iceoryx2 type name, size, alignment and fields (`rodloop_shared::block_layout`), the layout
//! hash and `rodloop.contract` attribute of a grid, and the service of each topic. The Python
//! mirror is tested against it (`tests/e2e/python_driver.rs`).

use rodloop_shared::block_layout::layouts;
use rodloop_shared::blocks::{layout_hash, CAPACITY, VERSION};
use rodloop_shared::config::MAX_NODES;
use rodloop_shared::transport::{contract, TopicName};

#[derive(clap::Args)]
pub struct BlocksArgs {
    /// The grid (nodes, base included) whose layout hash and contract attribute to print.
    #[arg(long, default_value_t = 21, value_parser = clap::value_parser!(u32).range(3..=MAX_NODES as i64))]
    pub nodes: u32,
}

/// The contract of a run with `nodes` grid nodes.
pub fn json(nodes: usize) -> serde_json::Value {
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
        "layout_hash": format!("{:016x}", layout_hash(nodes)),
        "contract": contract(nodes),
        "services": services,
        "blocks": layouts(),
    })
}
