//! The link's Zenoh peer: one with the endpoints `[link]` gives and nothing found by
//! itself, whose losses are noticed within `safety.peer_deadline_ms`, and whose sends never
//! wait long for a full queue.
//!
//! Each setting below is a key of Zenoh's configuration (`DEFAULT_CONFIG.json5` of the zenoh
//! 1.10 sources documents every one).

use rodloop_shared::config::Config;
use zenoh::Wait;

/// A Zenoh peer, as the link and the ros role open one.
pub type Peer = zenoh::Session;

/// Why a Zenoh peer of the link (or of the ROS 2 role) could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LinkError {
    /// Zenoh refused a setting (a bad endpoint, most often).
    #[error("the {who}'s Zenoh setting {key} = {value}: {reason}")]
    Setting {
        who: &'static str,
        key: &'static str,
        value: String,
        reason: String,
    },
    /// The peer could not open: a port taken, an endpoint that does not resolve.
    #[error(
        "cannot open the {who}'s Zenoh peer (listen {listen:?}, connect {connect:?}): {reason}"
    )]
    Open {
        who: &'static str,
        listen: Vec<String>,
        connect: Vec<String>,
        reason: String,
    },
}

/// Zenoh's default configuration with `settings` (key, JSON5 value) on it, for `who` (the
/// link, the ros role).
pub fn configured(
    who: &'static str,
    settings: &[(&'static str, String)],
) -> Result<zenoh::Config, LinkError> {
    let mut z = zenoh::Config::default();
    for (key, value) in settings {
        z.insert_json5(key, value).map_err(|e| LinkError::Setting {
            who,
            key,
            value: value.clone(),
            reason: e.to_string(),
        })?;
    }
    Ok(z)
}

/// Opens a peer of `config`, for `who`, listening on `listen` and reaching for `connect`.
pub fn open_with(
    who: &'static str,
    z: zenoh::Config,
    listen: &[String],
    connect: &[String],
) -> Result<Peer, LinkError> {
    zenoh::open(z).wait().map_err(|e| LinkError::Open {
        who,
        listen: listen.to_vec(),
        connect: connect.to_vec(),
        reason: e.to_string(),
    })
}

/// A list of endpoints as JSON5.
pub fn endpoints(v: &[String]) -> String {
    serde_json::to_string(v).unwrap_or_else(|_| "[]".into())
}

/// Zenoh's configuration for this host's side of `config`'s split run.
pub fn zenoh_config(config: &Config) -> Result<zenoh::Config, LinkError> {
    let l = &config.link;
    let json = endpoints;
    // the lease: a peer that sends nothing (not even the keep-alives, four a lease) for this
    // long is gone, and its token with it. At least 100 ms: four keep-alives of
    // 25 ms each are still few on a loaded host.
    let lease_ms = config.safety.peer_deadline_ms.max(100.0).round() as u64;
    let settings: [(&str, String); 11] = [
        ("mode", "\"peer\"".into()),
        ("listen/endpoints", json(&l.listen)),
        ("connect/endpoints", json(&l.connect)),
        // a host started before its peer keeps trying: every 100 ms, then every 500 ms
        (
            "connect/retry",
            "{period_init_ms: 100, period_max_ms: 500, period_increase_factor: 2}".into(),
        ),
        // multicast scouting would find (and join) any Zenoh peer on the LAN: off unless asked
        (
            "scouting/multicast/enabled",
            (if l.multicast { "true" } else { "false" }).into(),
        ),
        // the peers of a split run are the two hosts: none learns of others through the other
        ("scouting/gossip/enabled", "false".into()),
        ("transport/link/tx/lease", lease_ms.to_string()),
        // a send that finds the queue full waits at most 50 µs before it drops the block (the
        // default, 1 ms, is five ticks): only in a --realtime run, whose blocks may drop
        (
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
            "50".into(),
        ),
        // Zenoh's shared memory is for processes of one host, which iceoryx2 serves here
        ("transport/shared_memory/enabled", "false".into()),
        // room for a burst of blocks while Zenoh's sending thread waits for its core: 16
        // batches (the most it takes) at the loop's priority and the recorder's, not 2
        ("transport/link/tx/queue/size/real_time", "16".into()),
        ("transport/link/tx/queue/size/data", "16".into()),
    ];
    configured("link", &settings)
}

/// The link's peer, opened: it listens where `link.listen` says (a port taken is an error) and
/// reaches for `link.connect` in the background.
pub fn open(config: &Config) -> Result<Peer, LinkError> {
    let z = zenoh_config(config)?;
    open_with("link", z, &config.link.listen, &config.link.connect)
}
