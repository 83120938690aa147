//! The link's Zenoh peer: one with the endpoints `[link]` gives and nothing found by
//! itself, whose losses are noticed within `safety.peer_deadline_ms`, and whose sends never
//! wait long for a full queue.
//!
//! Each setting below is a key of Zenoh's configuration (`DEFAULT_CONFIG.json5` of the zenoh
//! 1.10 sources documents every one).

use rodloop_shared::config::Config;
use zenoh::Wait;

/// A Zenoh peer (what Zenoh's API calls a session).
pub type Peer = zenoh::Session;

/// Zenoh's configuration for this host's side of `config`'s split run.
pub fn zenoh_config(config: &Config) -> Result<zenoh::Config, String> {
    let l = &config.link;
    let mut z = zenoh::Config::default();
    let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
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
    for (key, value) in settings {
        z.insert_json5(key, &value)
            .map_err(|e| format!("the link's Zenoh setting {key} = {value}: {e}"))?;
    }
    Ok(z)
}

/// The link's peer, opened: it listens where `link.listen` says (a port taken is an error) and
/// reaches for `link.connect` in the background.
pub fn open(config: &Config) -> Result<Peer, String> {
    let z = zenoh_config(config)?;
    zenoh::open(z).wait().map_err(|e| {
        format!(
            "cannot open the link (listen {:?}, connect {:?}): {e}",
            config.link.listen, config.link.connect
        )
    })
}
