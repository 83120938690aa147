//! ROS 2 over Zenoh in rmw_zenoh's wire format, without Zenoh: the bytes and strings a bridge
//! needs so that ROS 2 nodes on `rmw_zenoh_cpp` receive rodloop's state and send it setpoints
//! (`ros2 topic list/info/echo`, RViz) with no ROS installation on rodloop's side.
//!
//! A ROS 2 topic on rmw_zenoh is three things on a Zenoh session, each built here:
//!
//! 1. **Samples** put on a data key ([`graph::data_key`]:
//!    `<domain>/<topic>/<dds type name>/<type hash>`), whose payload is the message in XCDR1
//!    little-endian with the encapsulation header `00 01 00 00` ([`cdr`], [`msgs`]) and whose
//!    attachment is 33 bytes — sequence number, source timestamp, the publisher's GID
//!    ([`graph::attachment`]). rmw_zenoh subscriptions drop a sample without the attachment;
//!    a key whose type hash differs from the subscriber's matches nothing.
//! 2. **Liveliness tokens** under `@ros2_lv/` for the node (`NN`) and each publisher (`MP`) or
//!    subscription (`MS`) ([`graph::node_token`], [`graph::entity_token`]): what the ROS graph
//!    (and `ros2 topic list`) is built from. A token carries the QoS as a compact chunk
//!    ([`graph::Qos`]); the GID is the XXH3-128 of the token ([`graph::gid`]).
//! 3. **The distro**: Humble's rmw_zenoh writes `TypeHashNotSupported` where Jazzy and later
//!    write the type's RIHS01 hash (REP-2016), so the distro is a setting ([`graph::Distro`]).
//!
//! Every format names its source where it is built: rmw_zenoh's sources at its release tags in
//! `ros2-gbp/rmw_zenoh-release` (Humble `release/humble/rmw_zenoh_cpp/0.1.9-1`, Jazzy
//! `release/jazzy/rmw_zenoh_cpp/0.2.10-1`; Kilted, Lyrical and Rolling keep the same key,
//! token and attachment format), rmw_zenoh's `docs/design.md`, REP-2016, and the OMG CDR
//! specification. The message definitions are those of `ros2/common_interfaces` and
//! `ros2/rcl_interfaces`; `tests/fixtures/ros_msgs/` holds them for the tests.
//!
//! The encoders write into a caller's reusable `Vec<u8>` and allocate only while it grows; the
//! key and token builders allocate and run once per topic at start-up. Input from the network
//! goes through [`cdr::Reader`], which bounds every count and never panics.
//!
//! The crate depends on no other rodloop crate and on no Zenoh: the bridge that owns the Zenoh
//! session calls it. Tests check it against independent implementations: `tests/e2e/ros_wire.rs`
//! decodes its messages with rosbags and with zenoh-ros-type (pycdr2), re-encodes them with
//! both, and recomputes the type hashes, keys and tokens with zenoh-ros2-sdk.

pub mod cdr;
pub mod graph;
pub mod msgs;

pub use cdr::CdrError;
pub use graph::{Distro, EntityKind, NameError, Qos, RosType};
pub use msgs::{MultiArray, Time};
