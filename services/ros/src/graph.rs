//! Where a sample goes and how the ROS graph sees its sender: rmw_zenoh's data keys, liveliness
//! tokens, QoS chunk, GIDs and sample attachment.
//!
//! Sources, all in `ros2-gbp/rmw_zenoh-release` at `release/jazzy/rmw_zenoh_cpp/0.2.10-1`
//! (Humble `release/humble/rmw_zenoh_cpp/0.1.9-1` differs only in the type-hash segment),
//! files under `src/detail/`, and rmw_zenoh's `docs/design.md`:
//!
//! * **Data key** — `liveliness_utils.cpp`, `TopicInfo::TopicInfo`:
//!   `<domain_id>/<fq topic, one leading and one trailing '/' stripped>/<type name>/<type hash>`,
//!   e.g. `0/rodloop/estimate/geometry_msgs::msg::dds_::PoseArray_/RIHS01_af0c…4aa0`.
//! * **Type name** — `type_support_common.cpp`, `_create_type_name`:
//!   `<package>::msg::dds_::<Name>_`.
//! * **Type hash** — Humble writes the literal `TypeHashNotSupported` (`rmw_publisher_data.cpp`
//!   at the Humble tag); Jazzy and later `rosidl_stringify_type_hash()`, i.e. `RIHS01_` and the
//!   SHA-256 of the type description in hex (REP-2016, "Type Description Distribution"). The
//!   hashes of these standard types are the same from Jazzy through Kilted, Lyrical and
//!   Rolling, so [`Distro::Jazzy`] stands for all of them.
//! * **Liveliness tokens** — `liveliness_utils.cpp`, `Entity::Entity` and `KeyexprIndex`: the
//!   segments `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/
//!   <node name>` and, for a publisher (`MP`) or subscription (`MS`),
//!   `/<topic>/<type name>/<type hash>/<qos>`; a node's token (`NN`) repeats the node id as its
//!   entity id. Enclave, namespace, node name, topic, type name and hash are mangled
//!   (`mangle_name`: every `/` becomes `%`), so the default enclave `/` is `%` and the
//!   namespace `/rodloop` is `%rodloop`. The zid is the Zenoh peer's id as Zenoh prints it.
//! * **QoS chunk** — `liveliness_utils.cpp`, `qos_to_keyexpr`:
//!   `rel:dur:hist,depth:deadline_s,deadline_ns:lifespan_s,lifespan_ns:liv,lease_s,lease_ns`,
//!   each value left empty where it equals rmw_zenoh's default (`qos.cpp`: RELIABLE, VOLATILE,
//!   KEEP_LAST, depth 42, infinite deadline, lifespan and lease, AUTOMATIC liveliness); values
//!   are the rmw enums (`rmw/types.h`: RELIABLE 1, BEST_EFFORT 2, TRANSIENT_LOCAL 1,
//!   VOLATILE 2, KEEP_LAST 1, KEEP_ALL 2, AUTOMATIC 1, MANUAL_BY_TOPIC 3).
//! * **GID** — `liveliness_utils.cpp`, `Entity::Entity`: XXH3-128 of the token string, its low
//!   64 bits then its high 64 bits, each in host (little-endian) order.
//! * **Attachment** — `attachment_helpers.cpp`, `AttachmentData::serialize_to_zbytes`: a
//!   `zenoh::ext::Serializer` writes `int64 sequence_number`, `int64 source_timestamp` and the
//!   `std::array<uint8_t, 16>` GID; zenoh-ext writes a fixed-size array as a VarInt length
//!   (one byte, `0x10`) and its elements (`zenoh-ext/src/serialization.rs`,
//!   `impl Serialize for [T; N]`), so 33 bytes. An rmw_zenoh subscription drops a sample
//!   without one (`rmw_subscription_data.cpp`: "Unable to obtain attachment"). The sequence
//!   starts at 1; the timestamp is the publisher's system time in nanoseconds.
//!
//! Names are checked before they go into a key or token, by the character rules of rmw's
//! `rmw_validate_full_topic_name`, `rmw_validate_namespace` and `rmw_validate_node_name`
//! (`ros2/rmw`, `rmw/src/validate_*.c`; their length limits are not checked): letters, digits
//! and `_`, segments that do not start with a digit, an absolute name with no empty segment
//! and no trailing `/`. Such a name, mangled, is also a valid Zenoh key expression chunk.

use std::fmt;
use std::str::FromStr;
use thiserror::Error;

/// The ROS 2 distribution on the other side: it decides the type-hash segment of keys and
/// tokens (a key with the other distro's hash matches nothing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Distro {
    /// Humble (rmw_zenoh 0.1.x): no type hashes.
    Humble,
    /// Jazzy, Kilted, Lyrical and Rolling: RIHS01 hashes, identical across them for these types.
    Jazzy,
}

impl Distro {
    pub fn name(self) -> &'static str {
        match self {
            Distro::Humble => "humble",
            Distro::Jazzy => "jazzy",
        }
    }
}

impl FromStr for Distro {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "humble" => Ok(Distro::Humble),
            "jazzy" | "kilted" | "lyrical" | "rolling" => Ok(Distro::Jazzy),
            _ => Err(format!(
                "ROS distro {s:?} is not one of humble, jazzy, kilted, lyrical, rolling"
            )),
        }
    }
}

/// What rmw_zenoh Humble writes where later distros write the type hash.
pub const TYPE_HASH_NOT_SUPPORTED: &str = "TypeHashNotSupported";

/// A ROS 2 message type rodloop publishes or subscribes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RosType {
    /// `geometry_msgs`
    pub package: &'static str,
    /// `PoseArray`
    pub name: &'static str,
    ros_name: &'static str,
    dds_name: &'static str,
    rihs01: &'static str,
}

impl RosType {
    /// RIHS01 values: REP-2016's hash of each type's description as generated from the `.msg`
    /// files of the `jazzy` branches of `ros2/common_interfaces` and `ros2/rcl_interfaces`
    /// (the same on `rolling`); `tests/e2e/ros_wire.rs` recomputes them from those files with
    /// zenoh-ros2-sdk's and rosbags' REP-2016 implementations.
    pub const POSE_ARRAY: RosType = RosType {
        package: "geometry_msgs",
        name: "PoseArray",
        ros_name: "geometry_msgs/msg/PoseArray",
        dds_name: "geometry_msgs::msg::dds_::PoseArray_",
        rihs01: "RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0",
    };
    pub const POINT_STAMPED: RosType = RosType {
        package: "geometry_msgs",
        name: "PointStamped",
        ros_name: "geometry_msgs/msg/PointStamped",
        dds_name: "geometry_msgs::msg::dds_::PointStamped_",
        rihs01: "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897",
    };
    /// Computed from the fixtures with zenoh-ros2-sdk's and rosbags' REP-2016 code, and the
    /// same as rosbags' own `ros2_jazzy` type store gives.
    pub const POSE_WITH_COVARIANCE_STAMPED: RosType = RosType {
        package: "geometry_msgs",
        name: "PoseWithCovarianceStamped",
        ros_name: "geometry_msgs/msg/PoseWithCovarianceStamped",
        dds_name: "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_",
        rihs01: "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    };
    pub const FLOAT64_MULTI_ARRAY: RosType = RosType {
        package: "std_msgs",
        name: "Float64MultiArray",
        ros_name: "std_msgs/msg/Float64MultiArray",
        dds_name: "std_msgs::msg::dds_::Float64MultiArray_",
        rihs01: "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f",
    };
    pub const JOINT_STATE: RosType = RosType {
        package: "sensor_msgs",
        name: "JointState",
        ros_name: "sensor_msgs/msg/JointState",
        dds_name: "sensor_msgs::msg::dds_::JointState_",
        rihs01: "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    };

    /// Every type this crate knows.
    pub const ALL: [RosType; 5] = [
        RosType::POSE_ARRAY,
        RosType::POINT_STAMPED,
        RosType::FLOAT64_MULTI_ARRAY,
        RosType::JOINT_STATE,
        RosType::POSE_WITH_COVARIANCE_STAMPED,
    ];

    /// `geometry_msgs/msg/PoseArray`: the name ROS tools show.
    pub fn ros_name(&self) -> &'static str {
        self.ros_name
    }

    /// `geometry_msgs::msg::dds_::PoseArray_`: the name in keys and tokens
    /// (`_create_type_name`).
    pub fn dds_name(&self) -> &'static str {
        self.dds_name
    }

    /// The type-hash segment for `distro`.
    pub fn hash(&self, distro: Distro) -> &'static str {
        match distro {
            Distro::Humble => TYPE_HASH_NOT_SUPPORTED,
            Distro::Jazzy => self.rihs01,
        }
    }
}

/// A name that cannot go into a key or token: which name, and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{what} {name:?} {why} (accepted: {accepted})")]
pub struct NameError {
    pub what: &'static str,
    pub name: String,
    pub why: &'static str,
    pub accepted: &'static str,
}

const ABSOLUTE: &str =
    "'/' then segments of letters, digits and '_' joined by '/', none starting with a digit";

/// Checks an absolute ROS name (a fully-qualified topic, or a namespace where `root_ok`).
fn check_absolute(what: &'static str, name: &str, root_ok: bool) -> Result<(), NameError> {
    let err = |why| NameError {
        what,
        name: name.to_string(),
        why,
        accepted: ABSOLUTE,
    };
    let Some(rest) = name.strip_prefix('/') else {
        return Err(err("does not start with '/'"));
    };
    if rest.is_empty() {
        return if root_ok {
            Ok(())
        } else {
            Err(err("is only '/'"))
        };
    }
    for segment in rest.split('/') {
        check_segment(segment).map_err(err)?;
    }
    Ok(())
}

fn check_segment(segment: &str) -> Result<(), &'static str> {
    match segment.as_bytes().first() {
        None => Err("has an empty segment ('//' or a trailing '/')"),
        Some(c) if c.is_ascii_digit() => Err("has a segment starting with a digit"),
        _ if !segment
            .bytes()
            .all(|c| c.is_ascii_alphanumeric() || c == b'_') =>
        {
            Err("has a character other than a letter, digit, '_' or '/'")
        }
        _ => Ok(()),
    }
}

fn check_node_name(name: &str) -> Result<(), NameError> {
    check_segment(name).map_err(|why| NameError {
        what: "node name",
        name: name.to_string(),
        why,
        accepted: "letters, digits and '_', not starting with a digit",
    })
}

fn check_zid(zid: &str) -> Result<(), NameError> {
    if zid.is_empty()
        || !zid
            .bytes()
            .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase())
    {
        return Err(NameError {
            what: "Zenoh peer id",
            name: zid.to_string(),
            why: "is not a peer id as Zenoh prints it",
            accepted: "lowercase hexadecimal digits",
        });
    }
    Ok(())
}

/// `strip_slashes` of `liveliness_utils.cpp`: one leading and one trailing `/` removed.
fn strip_slashes(name: &str) -> &str {
    let name = name.strip_prefix('/').unwrap_or(name);
    name.strip_suffix('/').unwrap_or(name)
}

/// `mangle_name` of `liveliness_utils.cpp`: every `/` replaced by `%`.
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// The key expression samples of `fq_topic` are put on (`TopicInfo::TopicInfo`).
pub fn data_key(
    domain_id: u32,
    fq_topic: &str,
    ty: RosType,
    distro: Distro,
) -> Result<String, NameError> {
    check_absolute("topic", fq_topic, false)?;
    Ok(format!(
        "{domain_id}/{}/{}/{}",
        strip_slashes(fq_topic),
        ty.dds_name(),
        ty.hash(distro)
    ))
}

/// A duration as rmw holds it (`rmw_time_t`: unsigned seconds and nanoseconds).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RmwDuration {
    pub sec: u64,
    pub nsec: u64,
}

impl RmwDuration {
    /// `RMW_DURATION_INFINITE` (`rmw/time.h`): {9223372036, 854775807}, i64::MAX ns.
    pub const INFINITE: RmwDuration = RmwDuration {
        sec: 9_223_372_036,
        nsec: 854_775_807,
    };
}

/// The QoS a token advertises (module docs: the chunk's format). [`Qos::default`] is
/// rmw_zenoh's default profile, which encodes as all-empty fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// BEST_EFFORT rather than RELIABLE.
    pub best_effort: bool,
    /// TRANSIENT_LOCAL rather than VOLATILE.
    pub transient_local: bool,
    /// KEEP_ALL rather than KEEP_LAST.
    pub keep_all: bool,
    /// History depth (KEEP_LAST).
    pub depth: usize,
    pub deadline: RmwDuration,
    pub lifespan: RmwDuration,
    /// MANUAL_BY_TOPIC rather than AUTOMATIC liveliness.
    pub manual_by_topic: bool,
    pub lease: RmwDuration,
}

impl Default for Qos {
    /// `qos.cpp`'s `RMW_ZENOH_DEFAULT_*`.
    fn default() -> Self {
        Qos {
            best_effort: false,
            transient_local: false,
            keep_all: false,
            depth: 42,
            deadline: RmwDuration::INFINITE,
            lifespan: RmwDuration::INFINITE,
            manual_by_topic: false,
            lease: RmwDuration::INFINITE,
        }
    }
}

impl Qos {
    /// BEST_EFFORT, KEEP_LAST `depth`, the rest default: latest-value streams.
    pub fn best_effort(depth: usize) -> Qos {
        Qos {
            best_effort: true,
            depth,
            ..Qos::default()
        }
    }

    /// RELIABLE, KEEP_LAST `depth`, the rest default.
    pub fn reliable(depth: usize) -> Qos {
        Qos {
            depth,
            ..Qos::default()
        }
    }
}

impl fmt::Display for Qos {
    /// `qos_to_keyexpr`: each field compared with the default and written only if it differs.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let d = Qos::default();
        let field = |differs: bool, v: u64| {
            if differs {
                v.to_string()
            } else {
                String::new()
            }
        };
        let rel = field(
            self.best_effort != d.best_effort,
            if self.best_effort { 2 } else { 1 },
        );
        let dur = field(
            self.transient_local != d.transient_local,
            if self.transient_local { 1 } else { 2 },
        );
        let hist = field(
            self.keep_all != d.keep_all,
            if self.keep_all { 2 } else { 1 },
        );
        let depth = field(self.depth != d.depth, self.depth as u64);
        let pair = |v: RmwDuration, dv: RmwDuration| {
            format!(
                "{},{}",
                field(v.sec != dv.sec, v.sec),
                field(v.nsec != dv.nsec, v.nsec)
            )
        };
        let liv = field(
            self.manual_by_topic != d.manual_by_topic,
            if self.manual_by_topic { 3 } else { 1 },
        );
        write!(
            f,
            "{rel}:{dur}:{hist},{depth}:{}:{}:{liv},{}",
            pair(self.deadline, d.deadline),
            pair(self.lifespan, d.lifespan),
            pair(self.lease, d.lease)
        )
    }
}

impl Qos {
    /// The token's QoS chunk, e.g. `2::,1:,:,:,,` for [`Qos::best_effort`]`(1)`.
    pub fn to_keyexpr(&self) -> String {
        self.to_string()
    }
}

/// A publisher or subscription token's kind segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    Publisher,
    Subscription,
}

impl EntityKind {
    pub fn segment(self) -> &'static str {
        match self {
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
        }
    }
}

/// The liveliness token of a node (`NN`): `@ros2_lv/<d>/<zid>/<nid>/<nid>/NN/%/<ns>/<name>`.
pub fn node_token(
    domain_id: u32,
    zid: &str,
    node_id: u32,
    namespace: &str,
    node_name: &str,
) -> Result<String, NameError> {
    check_zid(zid)?;
    check_absolute("namespace", namespace, true)?;
    check_node_name(node_name)?;
    Ok(format!(
        "@ros2_lv/{domain_id}/{zid}/{node_id}/{node_id}/NN/%/{}/{}",
        mangle(namespace),
        mangle(node_name)
    ))
}

/// The liveliness token of a publisher (`MP`) or subscription (`MS`) of `node_id`'s node.
// the arguments are the token's segments, in their order
#[allow(clippy::too_many_arguments)]
pub fn entity_token(
    kind: EntityKind,
    domain_id: u32,
    zid: &str,
    node_id: u32,
    entity_id: u32,
    namespace: &str,
    node_name: &str,
    fq_topic: &str,
    ty: RosType,
    distro: Distro,
    qos: &Qos,
) -> Result<String, NameError> {
    check_zid(zid)?;
    check_absolute("namespace", namespace, true)?;
    check_node_name(node_name)?;
    check_absolute("topic", fq_topic, false)?;
    Ok(format!(
        "@ros2_lv/{domain_id}/{zid}/{node_id}/{entity_id}/{}/%/{}/{}/{}/{}/{}/{qos}",
        kind.segment(),
        mangle(namespace),
        mangle(node_name),
        mangle(fq_topic),
        mangle(ty.dds_name()),
        mangle(ty.hash(distro)),
    ))
}

/// rmw_zenoh's GID of the entity whose token is `token`: XXH3-128 of the token's bytes, low
/// 64 bits little-endian then high 64 bits little-endian (`Entity::Entity`).
pub fn gid(token: &str) -> [u8; 16] {
    let h = xxhash_rust::xxh3::xxh3_128(token.as_bytes());
    let mut g = [0; 16];
    g[..8].copy_from_slice(&(h as u64).to_le_bytes());
    g[8..].copy_from_slice(&((h >> 64) as u64).to_le_bytes());
    g
}

/// Bytes of a sample's attachment.
pub const ATTACHMENT_LEN: usize = 33;

/// The attachment every sample carries: `seq` i64 LE, `t_ns` i64 LE, `0x10` (the GID's
/// length as zenoh-ext's VarInt), the 16-byte GID.
pub fn attachment(seq: i64, t_ns: i64, gid: [u8; 16]) -> [u8; ATTACHMENT_LEN] {
    let mut a = [0; ATTACHMENT_LEN];
    a[..8].copy_from_slice(&seq.to_le_bytes());
    a[8..16].copy_from_slice(&t_ns.to_le_bytes());
    a[16] = 16;
    a[17..].copy_from_slice(&gid);
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    const ZID: &str = "1f2e3d4c5b6a79880f1e2d3c4b5a6978";

    #[test]
    fn the_data_key_is_domain_topic_type_and_hash() {
        assert_eq!(
            data_key(0, "/rodloop/estimate", RosType::POSE_ARRAY, Distro::Jazzy).unwrap(),
            "0/rodloop/estimate/geometry_msgs::msg::dds_::PoseArray_/\
             RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0"
        );
        assert_eq!(
            data_key(
                7,
                "/rod/state",
                RosType::FLOAT64_MULTI_ARRAY,
                Distro::Humble
            )
            .unwrap(),
            "7/rod/state/std_msgs::msg::dds_::Float64MultiArray_/TypeHashNotSupported"
        );
        for bad in [
            "rod/state",
            "/",
            "/rod/",
            "/rod//state",
            "/rod/1state",
            "/rod/st*te",
            "",
        ] {
            assert!(
                data_key(0, bad, RosType::POSE_ARRAY, Distro::Jazzy).is_err(),
                "{bad:?}"
            );
        }
        let e = data_key(0, "/a//b", RosType::POSE_ARRAY, Distro::Jazzy).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!("topic \"/a//b\" has an empty segment ('//' or a trailing '/') (accepted: {ABSOLUTE})")
        );
    }

    #[test]
    fn strip_slashes_takes_one_from_each_end() {
        assert_eq!(strip_slashes("/a/b/"), "a/b");
        assert_eq!(strip_slashes("a"), "a");
        assert_eq!(strip_slashes(""), "");
    }

    #[test]
    fn type_names_follow_create_type_name() {
        for t in RosType::ALL {
            assert_eq!(
                t.dds_name(),
                format!("{}::msg::dds_::{}_", t.package, t.name)
            );
            assert_eq!(t.ros_name(), format!("{}/msg/{}", t.package, t.name));
            let h = t.hash(Distro::Jazzy);
            assert!(h.len() == 7 + 64 && h.starts_with("RIHS01_"), "{h}");
            assert!(h[7..]
                .bytes()
                .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase()));
            assert_eq!(t.hash(Distro::Humble), "TypeHashNotSupported");
        }
    }

    #[test]
    fn distros_parse_and_later_ones_are_jazzy() {
        assert_eq!("humble".parse(), Ok(Distro::Humble));
        for d in ["jazzy", "kilted", "lyrical", "rolling"] {
            assert_eq!(d.parse(), Ok(Distro::Jazzy));
        }
        assert!("iron"
            .parse::<Distro>()
            .unwrap_err()
            .contains("humble, jazzy"));
    }

    #[test]
    fn qos_chunks_match_rmw_zenoh_examples() {
        assert_eq!(Qos::default().to_keyexpr(), "::,:,:,:,,");
        assert_eq!(Qos::reliable(10).to_keyexpr(), "::,10:,:,:,,");
        assert_eq!(Qos::reliable(1).to_keyexpr(), "::,1:,:,:,,");
        assert_eq!(Qos::best_effort(1).to_keyexpr(), "2::,1:,:,:,,");
        assert_eq!(Qos::best_effort(5).to_keyexpr(), "2::,5:,:,:,,");
        let all = Qos {
            best_effort: true,
            transient_local: true,
            keep_all: true,
            depth: 42,
            deadline: RmwDuration {
                sec: 1,
                nsec: 854_775_807,
            },
            lifespan: RmwDuration {
                sec: 9_223_372_036,
                nsec: 5,
            },
            manual_by_topic: true,
            lease: RmwDuration { sec: 2, nsec: 3 },
        };
        assert_eq!(all.to_keyexpr(), "2:1:2,:1,:,5:3,2,3");
    }

    #[test]
    fn tokens_have_rmw_zenohs_segments() {
        assert_eq!(
            node_token(0, ZID, 0, "/rodloop", "rodloop_bridge").unwrap(),
            format!("@ros2_lv/0/{ZID}/0/0/NN/%/%rodloop/rodloop_bridge")
        );
        assert_eq!(
            node_token(3, ZID, 2, "/", "n").unwrap(),
            format!("@ros2_lv/3/{ZID}/2/2/NN/%/%/n")
        );
        assert_eq!(
            entity_token(
                EntityKind::Publisher,
                0,
                ZID,
                0,
                1,
                "/rodloop",
                "rodloop_bridge",
                "/rodloop/rod/poses",
                RosType::POSE_ARRAY,
                Distro::Jazzy,
                &Qos::best_effort(1),
            )
            .unwrap(),
            format!(
                "@ros2_lv/0/{ZID}/0/1/MP/%/%rodloop/rodloop_bridge/%rodloop%rod%poses/\
                 geometry_msgs::msg::dds_::PoseArray_/\
                 RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0/2::,1:,:,:,,"
            )
        );
        assert_eq!(
            entity_token(
                EntityKind::Subscription,
                0,
                ZID,
                0,
                2,
                "/",
                "b",
                "/sp",
                RosType::FLOAT64_MULTI_ARRAY,
                Distro::Humble,
                &Qos::reliable(1),
            )
            .unwrap(),
            format!(
                "@ros2_lv/0/{ZID}/0/2/MS/%/%/b/%sp/std_msgs::msg::dds_::Float64MultiArray_/\
                 TypeHashNotSupported/::,1:,:,:,,"
            )
        );
        assert!(node_token(0, "", 0, "/", "n").is_err());
        assert!(node_token(0, "ABC", 0, "/", "n").is_err());
        assert!(node_token(0, ZID, 0, "rodloop", "n").is_err());
        assert!(node_token(0, ZID, 0, "/rodloop/", "n").is_err());
        assert!(node_token(0, ZID, 0, "/", "a/b").is_err());
        assert!(node_token(0, ZID, 0, "/", "").is_err());
    }

    #[test]
    fn the_gid_is_xxh3_128_low_half_first() {
        // XXH3-128 of "" is 99aa06d3014798d86001c324468d497f (the xxHash reference's
        // XXH128("", 0) = 0x99aa06d3014798d8_6001c324468d497f, high 64 bits first)
        let g = gid("");
        assert_eq!(&g[..8], &0x6001c324468d497fu64.to_le_bytes());
        assert_eq!(&g[8..], &0x99aa06d3014798d8u64.to_le_bytes());
        assert_ne!(gid("a"), gid("b"));
    }

    #[test]
    fn the_attachment_is_seq_time_length_gid() {
        let g: [u8; 16] = std::array::from_fn(|i| i as u8 + 0xa0);
        let a = attachment(1, -2, g);
        assert_eq!(a.len(), 33);
        assert_eq!(&a[..8], &[1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(&a[8..16], &[0xfe, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff]);
        assert_eq!(a[16], 0x10);
        assert_eq!(&a[17..], &g);
    }
}
