//! The link's names on the network and the run's contract: what both hosts of a split run must
//! agree on before a block crosses.
//!
//! Every key lies under `rodloop/<link.run>/`:
//!
//! | key | what |
//! |---|---|
//! | `rodloop/<run>/<topic>` (`measurement`, `truth`, `estimate`, `command`) | the topic's blocks, each in its wire encoding (`Block::encode`: the header and the grid's entries, little-endian — the bytes `run.mcap` records and the digests hash), with a 16-byte attachment: sequence number (u64 LE, from 1) and the run's contract (u64 LE) |
//! | `rodloop/<run>/host/<roles>/<host>/<contract>` | a liveliness token per host: the roles it runs (`driver`, `estimator+controller`), its name and its contract (16 hex digits); Zenoh withdraws it when the host's link ends, its connection closes or its lease runs out |
//! | `rodloop/<run>/end/<roles>` | one message when a host's side of the run ends: `done` (its run completed) or why it stopped |

use rodloop_shared::config::{Config, Role};
use rodloop_shared::transport::{layout_of, TopicName};

/// The key of `topic`'s blocks.
pub fn data(run: &str, topic: TopicName) -> String {
    format!("rodloop/{run}/{}", topic.block().to_lowercase())
}

/// The liveliness token of a host.
pub fn host_token(run: &str, roles: &str, host: &str, contract: u64) -> String {
    format!("rodloop/{run}/host/{roles}/{host}/{contract:016x}")
}

/// Every host token of the run.
pub fn host_tokens(run: &str) -> String {
    format!("rodloop/{run}/host/*/*/*")
}

/// A host token read back: (roles, host, contract).
pub fn parse_host_token(key: &str) -> Option<(String, String, u64)> {
    let mut parts = key.rsplitn(4, '/');
    let contract = u64::from_str_radix(parts.next()?, 16).ok()?;
    let host = parts.next()?.to_string();
    let roles = parts.next()?.to_string();
    Some((roles, host, contract))
}

/// The key of a host's end message.
pub fn end(run: &str, roles: &str) -> String {
    format!("rodloop/{run}/end/{roles}")
}

/// Every end message of the run.
pub fn ends(run: &str) -> String {
    format!("rodloop/{run}/end/*")
}

/// The roles of `config`'s run on this host, as the keys name them: `driver`,
/// `estimator+controller`.
pub fn roles_here(config: &Config) -> String {
    let here: Vec<&str> = config
        .roles()
        .filter(|r| config.runs_here(*r))
        .map(Role::name)
        .collect();
    here.join("+")
}

/// The roles of `config`'s run on the other host.
pub fn roles_there(config: &Config) -> String {
    let there: Vec<&str> = config
        .roles()
        .filter(|r| !config.runs_here(*r))
        .map(Role::name)
        .collect();
    there.join("+")
}

/// The run's contract: XXH3-64 of every topic's layout (grid, block version, sizes) and of the
/// configuration with what is each host's own set aside — `services.here`, `services.driver`
/// and `services.record` (which process drives the arm is the arm's host's business),
/// `services.critical_core`, `services.idle_poll`, `[output]`, `[link]` and `[ros]`. Everything the
/// loop computes with (the rod, the simulation, the sensor, the filter, the controller, the
/// safety limits) is in it: two hosts that agree on it compute the one run's blocks.
pub fn contract(config: &Config) -> u64 {
    let defaults = Config::default();
    let mut shared = config.clone();
    shared.services.here = defaults.services.here;
    shared.services.driver = defaults.services.driver;
    shared.services.record = defaults.services.record;
    shared.services.critical_core = defaults.services.critical_core;
    shared.services.idle_poll = defaults.services.idle_poll;
    shared.output = defaults.output;
    shared.link = defaults.link;
    shared.ros = defaults.ros;
    let mut text = toml::to_string(&shared).unwrap_or_default();
    for topic in TopicName::ALL {
        text.push_str(&layout_of(topic, config).describe());
        text.push('\n');
    }
    xxhash_rust::xxh3::xxh3_64(text.as_bytes())
}

/// The attachment of a block: its sequence number on its key (from 1) and the run's contract.
pub fn attachment(seq: u64, contract: u64) -> [u8; 16] {
    let mut a = [0u8; 16];
    a[..8].copy_from_slice(&seq.to_le_bytes());
    a[8..].copy_from_slice(&contract.to_le_bytes());
    a
}

/// An attachment read back: (sequence number, contract).
pub fn parse_attachment(bytes: &[u8]) -> Option<(u64, u64)> {
    let seq = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?);
    let contract = u64::from_le_bytes(bytes.get(8..16)?.try_into().ok()?);
    (bytes.len() == 16).then_some((seq, contract))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_host_token_reads_back() {
        let key = host_token("arm", "estimator+controller", "ws-1", 0xdead_beef);
        assert_eq!(
            key,
            "rodloop/arm/host/estimator+controller/ws-1/00000000deadbeef"
        );
        assert_eq!(
            parse_host_token(&key),
            Some(("estimator+controller".into(), "ws-1".into(), 0xdead_beef))
        );
        assert_eq!(parse_host_token("rodloop/arm/host/x/y/not-hex"), None);
    }

    #[test]
    fn the_contract_ignores_what_is_each_hosts_own_and_nothing_else() {
        let base = Config::default();
        let mut arm = base.clone();
        arm.services.here = vec![Role::Driver];
        arm.link.listen = vec!["tcp/0.0.0.0:7450".into()];
        arm.output.live = "127.0.0.1:8765".into();
        arm.services.critical_core = 1;
        assert_eq!(contract(&arm), contract(&base));
        let mut finer = base.clone();
        finer.rod.nodes = 41;
        assert_ne!(contract(&finer), contract(&base));
        let mut gains = base.clone();
        gains.control.k_p *= 2.0;
        assert_ne!(contract(&gains), contract(&base));
        let mut seed = base.clone();
        seed.sim.seed += 1;
        assert_ne!(contract(&seed), contract(&base));
    }

    #[test]
    fn an_attachment_reads_back_and_a_short_one_does_not() {
        let a = attachment(7, 0x0123_4567_89ab_cdef);
        assert_eq!(parse_attachment(&a), Some((7, 0x0123_4567_89ab_cdef)));
        assert_eq!(parse_attachment(&a[..15]), None);
    }
}
