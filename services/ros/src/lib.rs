//! ROS 2 over Zenoh in rmw_zenoh's wire format, without Zenoh: the bytes and strings a bridge
//! needs so that ROS 2 nodes on `rmw_zenoh_cpp` receive rodloop's state and send it setpoints
//! (`ros2 topic list/info/echo`, RViz) with no ROS installation on rodloop's side.
//!
//! A ROS 2 topic on rmw_zenoh is three things on a Zenoh peer, each built here:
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
//! A publisher's start-up and one sample, as a bridge strings them together (the Zenoh calls
//! are the bridge's):
//!
//! ```
//! use rodloop_ros::{graph, msgs, Distro, EntityKind, Qos, RosType, Time};
//!
//! let (zid, topic) = ("9a1f", "/rodloop/rod/poses"); // zid: the peer's, as Zenoh prints it
//! let (ty, distro) = (RosType::POSE_ARRAY, Distro::Jazzy);
//! let node = graph::node_token(0, zid, 0, "/rodloop", "rodloop_bridge")?;
//! let qos = Qos::best_effort(1);
//! let token = graph::entity_token(
//!     EntityKind::Publisher, 0, zid, 0, 1, "/rodloop", "rodloop_bridge", topic, ty, distro, &qos,
//! )?;
//! let key = graph::data_key(0, topic, ty, distro)?;
//! let gid = graph::gid(&token);
//! // declare the `node` and `token` liveliness tokens, a publisher on `key`; then per sample:
//! let (seq, t_ns) = (1, 1_766_650_000_000_000_000);
//! let mut payload = Vec::new(); // reused from sample to sample
//! let poses = [([0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 1.0])];
//! msgs::pose_array(&mut payload, Time::from_nanos(t_ns), "rod_base", poses)?;
//! let attachment = graph::attachment(seq, t_ns, gid);
//! // publisher.put(&payload).attachment(attachment)
//! assert_eq!(key, "0/rodloop/rod/poses/geometry_msgs::msg::dds_::PoseArray_/\
//!                  RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0");
//! assert_eq!(node, "@ros2_lv/0/9a1f/0/0/NN/%/%rodloop/rodloop_bridge");
//! assert_eq!((payload.len(), attachment.len()), (92, 33));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! The crate depends on no other rodloop crate and on no Zenoh: the bridge that owns the Zenoh
//! peer calls it. Tests check it against independent implementations: `tests/e2e/ros_wire.rs`
//! decodes its messages with rosbags and with zenoh-ros-type (pycdr2), re-encodes them with
//! both, and recomputes the type hashes, keys and tokens with zenoh-ros2-sdk.

pub mod cdr;
pub mod graph;
pub mod msgs;

pub use cdr::CdrError;
pub use graph::{Distro, EntityKind, NameError, Qos, RosType};
pub use msgs::{MultiArray, Time};
