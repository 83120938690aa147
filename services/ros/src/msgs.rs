//! The standard ROS 2 messages rodloop speaks, encoded as [`crate::cdr`] describes.
//!
//! Field order and types are those of the `.msg` definitions on the `jazzy` branches of
//! `ros2/common_interfaces` and `ros2/rcl_interfaces` (identical for Humble to Rolling for these
//! types); a ROS message is its fields in order, a nested message inline:
//!
//! | message | fields |
//! |---|---|
//! | `builtin_interfaces/Time` | `int32 sec`, `uint32 nanosec` |
//! | `std_msgs/Header` | `builtin_interfaces/Time stamp`, `string frame_id` |
//! | `geometry_msgs/Point` | `float64 x, y, z` |
//! | `geometry_msgs/Quaternion` | `float64 x, y, z, w` |
//! | `geometry_msgs/Pose` | `Point position`, `Quaternion orientation` |
//! | `geometry_msgs/PoseArray` | `std_msgs/Header header`, `Pose[] poses` |
//! | `geometry_msgs/PointStamped` | `std_msgs/Header header`, `Point point` |
//! | `geometry_msgs/PoseWithCovariance` | `Pose pose`, `float64[36] covariance` |
//! | `geometry_msgs/PoseWithCovarianceStamped` | `std_msgs/Header header`, `PoseWithCovariance pose` |
//! | `std_msgs/MultiArrayDimension` | `string label`, `uint32 size`, `uint32 stride` |
//! | `std_msgs/MultiArrayLayout` | `MultiArrayDimension[] dim`, `uint32 data_offset` |
//! | `std_msgs/Float64MultiArray` | `MultiArrayLayout layout`, `float64[] data` |
//! | `sensor_msgs/JointState` | `std_msgs/Header header`, `string[] name`, `float64[] position`, `float64[] velocity`, `float64[] effort` |
//!
//! Each encoder clears the caller's buffer and reserves an upper bound of the message's size,
//! so a buffer reused for one topic allocates only until it has grown to that topic's size.
//! [`decode_float64_multi_array`] reads an incoming setpoint within fixed bounds.

use crate::cdr::{CdrError, Reader, Writer};

/// `builtin_interfaces/msg/Time`: seconds and nanoseconds since the epoch of the stamp's clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds split as `builtin_interfaces/Time` holds them (`Time.msg`: "nanoseconds
    /// component, valid in the range [0, 1e9)", so the seconds are floored), the seconds
    /// saturated to `i32`.
    pub fn from_nanos(ns: i64) -> Time {
        let sec = ns.div_euclid(1_000_000_000);
        let nanosec = ns.rem_euclid(1_000_000_000) as u32;
        let sec = sec.clamp(i32::MIN.into(), i32::MAX.into()) as i32;
        Time { sec, nanosec }
    }
}

/// Upper bound of a `std_msgs/Header`'s bytes with its padding.
fn header_size(frame_id: &str) -> usize {
    8 + 3 + 4 + frame_id.len() + 1
}

fn header(w: &mut Writer, stamp: Time, frame_id: &str) -> Result<(), CdrError> {
    w.i32(stamp.sec);
    w.u32(stamp.nanosec);
    w.string(frame_id)
}

/// `geometry_msgs/msg/PoseArray`: `poses` as (position x, y, z; orientation x, y, z, w).
pub fn pose_array(
    buf: &mut Vec<u8>,
    stamp: Time,
    frame_id: &str,
    poses: impl IntoIterator<Item = ([f64; 3], [f64; 4])>,
) -> Result<(), CdrError> {
    let poses = poses.into_iter();
    let n = poses.size_hint().0;
    let mut w = Writer::new(buf, 4 + header_size(frame_id) + 3 + 4 + 4 + 56 * n);
    header(&mut w, stamp, frame_id)?;
    let at = w.count_placeholder();
    let mut count = 0;
    for (p, q) in poses {
        for x in p.into_iter().chain(q) {
            w.f64(x);
        }
        count += 1;
    }
    w.patch_count(at, "Pose[]", count)
}

/// `geometry_msgs/msg/PointStamped`.
pub fn point_stamped(
    buf: &mut Vec<u8>,
    stamp: Time,
    frame_id: &str,
    point: [f64; 3],
) -> Result<(), CdrError> {
    let mut w = Writer::new(buf, 4 + header_size(frame_id) + 7 + 24);
    header(&mut w, stamp, frame_id)?;
    for x in point {
        w.f64(x);
    }
    Ok(())
}

/// `geometry_msgs/msg/PoseWithCovarianceStamped`: the pose (position x, y, z; orientation x, y,
/// z, w) and its 6 × 6 covariance, row-major over (x, y, z, rotation about X, about Y, about Z)
/// as `PoseWithCovariance.msg` orders it (a fixed-size array: no length on the wire).
pub fn pose_with_covariance_stamped(
    buf: &mut Vec<u8>,
    stamp: Time,
    frame_id: &str,
    (position, orientation): ([f64; 3], [f64; 4]),
    covariance: &[f64; 36],
) -> Result<(), CdrError> {
    let mut w = Writer::new(buf, 4 + header_size(frame_id) + 7 + 56 + 288);
    header(&mut w, stamp, frame_id)?;
    for x in position.into_iter().chain(orientation) {
        w.f64(x);
    }
    for &x in covariance {
        w.f64(x);
    }
    Ok(())
}

/// `std_msgs/msg/Float64MultiArray`: `dims` as (label, size, stride), outermost first, as
/// `MultiArrayLayout.msg` describes them.
pub fn float64_multi_array(
    buf: &mut Vec<u8>,
    dims: &[(&str, u32, u32)],
    data_offset: u32,
    data: &[f64],
) -> Result<(), CdrError> {
    let labels: usize = dims.iter().map(|d| 3 + 4 + d.0.len() + 1 + 8).sum();
    let mut w = Writer::new(buf, 4 + 4 + labels + 4 + 4 + 4 + 8 * data.len());
    w.count("MultiArrayDimension[]", dims.len())?;
    for &(label, size, stride) in dims {
        w.string(label)?;
        w.u32(size);
        w.u32(stride);
    }
    w.u32(data_offset);
    w.f64_seq(data)
}

/// `sensor_msgs/msg/JointState`. `JointState.msg`: "All arrays in this message should have the
/// same size, or be empty"; a non-empty `position`, `velocity` or `effort` of another length
/// than `names` is refused.
pub fn joint_state(
    buf: &mut Vec<u8>,
    stamp: Time,
    frame_id: &str,
    names: &[&str],
    position: &[f64],
    velocity: &[f64],
    effort: &[f64],
) -> Result<(), CdrError> {
    if [position, velocity, effort]
        .iter()
        .any(|v| !v.is_empty() && v.len() != names.len())
    {
        return Err(CdrError::Invalid(
            "JointState: position, velocity and effort must each be empty or have one value per name",
        ));
    }
    let strings: usize = names.iter().map(|n| 3 + 4 + n.len() + 1).sum();
    let values = 3 * (4 + 4) + 8 * (position.len() + velocity.len() + effort.len());
    let mut w = Writer::new(buf, 4 + header_size(frame_id) + 3 + 4 + strings + values);
    header(&mut w, stamp, frame_id)?;
    w.string_seq(names)?;
    w.f64_seq(position)?;
    w.f64_seq(velocity)?;
    w.f64_seq(effort)
}

/// Most `data` elements [`decode_float64_multi_array`] accepts.
pub const MAX_ELEMENTS: usize = 4096;
/// Most layout dimensions it accepts.
pub const MAX_DIMS: usize = 64;
/// Longest dimension label it accepts, in bytes.
pub const MAX_LABEL: usize = 256;

/// A decoded `std_msgs/msg/Float64MultiArray`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MultiArray {
    /// (label, size, stride), outermost first.
    pub dims: Vec<(String, u32, u32)>,
    pub data_offset: u32,
    pub data: Vec<f64>,
}

/// Decodes a `std_msgs/msg/Float64MultiArray` payload (header included), refusing more than
/// [`MAX_DIMS`] dimensions, [`MAX_ELEMENTS`] values or labels over [`MAX_LABEL`] bytes, and any
/// payload that is truncated, not CDR little-endian or followed by more than padding. The
/// values are as sent: whether they are finite and fit the actuators is the caller's check.
pub fn decode_float64_multi_array(bytes: &[u8]) -> Result<MultiArray, CdrError> {
    let mut r = Reader::new(bytes)?;
    // a dimension is at least a 5-byte string and two u32
    let n = r.count("MultiArrayDimension[]", MAX_DIMS, 13)?;
    let mut dims = Vec::with_capacity(n);
    for _ in 0..n {
        let label = r.string("MultiArrayDimension.label", MAX_LABEL)?;
        let size = r.u32("MultiArrayDimension.size")?;
        let stride = r.u32("MultiArrayDimension.stride")?;
        dims.push((label.to_string(), size, stride));
    }
    let data_offset = r.u32("MultiArrayLayout.data_offset")?;
    let mut data = Vec::new();
    r.f64_seq("Float64MultiArray.data", MAX_ELEMENTS, &mut data)?;
    r.finish()?;
    Ok(MultiArray {
        dims,
        data_offset,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn hex(s: &str) -> Vec<u8> {
        let s: String = s.split_whitespace().collect();
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    /// The golden Float64MultiArray: 60 bytes, as rosbags' `serialize_cdr` writes it.
    const GOLDEN_F64MA: &str = "00010000 01000000 02000000 78000000 03000000 03000000 00000000 \
        03000000 00000000 000000000000f03f 0000000000000040 0000000000000840";

    #[test]
    fn float64_multi_array_matches_the_golden_vector() {
        let mut buf = Vec::new();
        float64_multi_array(&mut buf, &[("x", 3, 3)], 0, &[1.0, 2.0, 3.0]).unwrap();
        assert_eq!(buf.len(), 60);
        assert_eq!(buf, hex(GOLDEN_F64MA));
    }

    #[test]
    fn pose_array_matches_the_golden_vector() {
        let mut buf = Vec::new();
        let pose = ([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0]);
        pose_array(&mut buf, Time { sec: 1, nanosec: 2 }, "rod", [pose]).unwrap();
        let mut want = hex("00010000 01000000 02000000 04000000 726f6400 01000000 00000000");
        for x in [1.0f64, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0] {
            want.extend_from_slice(&x.to_le_bytes());
        }
        assert_eq!(buf.len(), 84);
        assert_eq!(buf, want);
    }

    #[test]
    fn an_81_pose_array_is_4572_bytes() {
        let mut buf = Vec::new();
        let poses = (0..81).map(|i| ([i as f64, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]));
        pose_array(&mut buf, Time::default(), "rod_base", poses).unwrap();
        assert_eq!(buf.len(), 4572);
        // header 4 + stamp 8 + string 4+9, padded to 24; count at body 24, poses from 32
        assert_eq!(&buf[4 + 24..4 + 28], &81u32.to_le_bytes());
        assert_eq!(&buf[4 + 32 + 56..4 + 32 + 64], &1.0f64.to_le_bytes());
    }

    #[test]
    fn pose_with_covariance_stamped_lays_out_its_fields() {
        let mut buf = Vec::new();
        let cov: [f64; 36] = std::array::from_fn(|i| i as f64);
        let pose = ([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0]);
        pose_with_covariance_stamped(&mut buf, Time { sec: 1, nanosec: 2 }, "rod", pose, &cov)
            .unwrap();
        // header 4, stamp 8, string 4 + 4 ("rod\0"): the pose's floats at body offset 16
        let mut want = hex("00010000 01000000 02000000 04000000 726f6400");
        for x in [1.0f64, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]
            .into_iter()
            .chain(cov)
        {
            want.extend_from_slice(&x.to_le_bytes());
        }
        assert_eq!(buf.len(), 4 + 16 + 56 + 288);
        assert_eq!(buf, want);
    }

    #[test]
    fn point_stamped_and_joint_state_lay_out_their_fields() {
        let mut buf = Vec::new();
        point_stamped(
            &mut buf,
            Time {
                sec: -1,
                nanosec: 5,
            },
            "",
            [1.5, 2.5, 3.5],
        )
        .unwrap();
        let mut want = hex("00010000 ffffffff 05000000 01000000 00 000000");
        for x in [1.5f64, 2.5, 3.5] {
            want.extend_from_slice(&x.to_le_bytes());
        }
        assert_eq!(buf, want);

        joint_state(
            &mut buf,
            Time { sec: 3, nanosec: 4 },
            "b",
            &["j0", "j1"],
            &[1.0, 2.0],
            &[],
            &[],
        )
        .unwrap();
        let mut want = hex("00010000 03000000 04000000 02000000 6200 0000 02000000 \
             03000000 6a3000 00 03000000 6a3100 00 02000000");
        for x in [1.0f64, 2.0] {
            want.extend_from_slice(&x.to_le_bytes());
        }
        want.extend_from_slice(&hex("00000000 00000000"));
        assert_eq!(buf, want);
        assert!(matches!(
            joint_state(&mut buf, Time::default(), "", &["a"], &[1.0, 2.0], &[], &[]),
            Err(CdrError::Invalid(_))
        ));
    }

    #[test]
    fn time_from_nanos_floors_the_seconds() {
        assert_eq!(
            Time::from_nanos(1_500_000_000),
            Time {
                sec: 1,
                nanosec: 500_000_000
            }
        );
        assert_eq!(
            Time::from_nanos(-1),
            Time {
                sec: -1,
                nanosec: 999_999_999
            }
        );
        assert_eq!(Time::from_nanos(i64::MAX).sec, i32::MAX);
    }

    #[test]
    fn the_decoder_reads_the_golden_vector() {
        let m = decode_float64_multi_array(&hex(GOLDEN_F64MA)).unwrap();
        assert_eq!(
            m,
            MultiArray {
                dims: vec![("x".into(), 3, 3)],
                data_offset: 0,
                data: vec![1.0, 2.0, 3.0],
            }
        );
    }

    #[test]
    fn the_decoder_refuses_every_truncation_and_a_wrong_header() {
        let golden = hex(GOLDEN_F64MA);
        for cut in 0..golden.len() {
            let e = decode_float64_multi_array(&golden[..cut]).expect_err("truncated");
            assert!(
                matches!(e, CdrError::NoHeader { .. } | CdrError::Truncated { .. }),
                "cut at {cut}: {e}"
            );
        }
        let mut be = golden.clone();
        be[1] = 0;
        assert!(matches!(
            decode_float64_multi_array(&be),
            Err(CdrError::Header { .. })
        ));
        let mut long = golden.clone();
        long.extend_from_slice(&[0; 4]);
        assert_eq!(
            decode_float64_multi_array(&long),
            Err(CdrError::Trailing { extra: 4 })
        );
        // up to 3 bytes of end padding are accepted
        long.truncate(golden.len() + 3);
        assert!(decode_float64_multi_array(&long).is_ok());
    }

    #[test]
    fn the_decoder_refuses_absurd_counts() {
        // u32::MAX dimensions
        let e = decode_float64_multi_array(&hex("00010000 ffffffff")).unwrap_err();
        assert!(matches!(e, CdrError::Count { max: MAX_DIMS, .. }), "{e}");
        // no dimensions, data_offset 0, 4097 values
        let e =
            decode_float64_multi_array(&hex("00010000 00000000 00000000 01100000")).unwrap_err();
        assert!(
            matches!(
                e,
                CdrError::Count {
                    max: MAX_ELEMENTS,
                    ..
                }
            ),
            "{e}"
        );
        // 4096 values announced, none there
        let e =
            decode_float64_multi_array(&hex("00010000 00000000 00000000 00100000")).unwrap_err();
        assert!(matches!(e, CdrError::Truncated { .. }), "{e}");
        // a label of 2^31 bytes
        let e = decode_float64_multi_array(&hex(
            "00010000 01000000 00000080 00000000 00000000 00000000",
        ))
        .unwrap_err();
        assert!(matches!(e, CdrError::Count { .. }), "{e}");
        // at the limits: 64 dimensions, 4096 values decode
        let dims: Vec<(String, u32, u32)> =
            (0..MAX_DIMS).map(|i| (format!("d{i}"), 1, 1)).collect();
        let refs: Vec<(&str, u32, u32)> = dims.iter().map(|d| (d.0.as_str(), d.1, d.2)).collect();
        let mut buf = Vec::new();
        float64_multi_array(&mut buf, &refs, 7, &[0.5; MAX_ELEMENTS]).unwrap();
        let m = decode_float64_multi_array(&buf).unwrap();
        assert_eq!(
            (m.dims, m.data_offset, m.data.len()),
            (dims, 7, MAX_ELEMENTS)
        );
    }

    proptest! {
        #[test]
        fn float64_multi_array_round_trips(
            dims in proptest::collection::vec(("[a-z_]{0,12}", any::<u32>(), any::<u32>()), 0..5),
            offset in any::<u32>(),
            data in proptest::collection::vec(any::<f64>(), 0..40),
        ) {
            let refs: Vec<(&str, u32, u32)> = dims.iter().map(|d| (d.0.as_str(), d.1, d.2)).collect();
            let mut buf = Vec::new();
            float64_multi_array(&mut buf, &refs, offset, &data).unwrap();
            let m = decode_float64_multi_array(&buf).unwrap();
            prop_assert_eq!(&m.dims, &dims);
            prop_assert_eq!(m.data_offset, offset);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            prop_assert_eq!(bits(&m.data), bits(&data));
        }

        /// Any bytes at all: an error or a value, never a panic.
        #[test]
        fn the_decoder_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let mut framed = vec![0, 1, 0, 0];
            framed.extend_from_slice(&bytes);
            let _ = decode_float64_multi_array(&bytes);
            let _ = decode_float64_multi_array(&framed);
        }

        /// Every string length puts the poses at the next multiple of 8 after the count.
        #[test]
        fn pose_array_pads_the_poses_to_8(frame in "[a-z_/]{0,20}", n in 0usize..4) {
            let mut buf = Vec::new();
            let poses = (0..n).map(|i| ([i as f64; 3], [0.25; 4]));
            pose_array(&mut buf, Time::default(), &frame, poses).unwrap();
            let string_end = 8 + 4 + frame.len() + 1;
            let count_at = string_end.div_ceil(4) * 4;
            let poses_at = (count_at + 4).div_ceil(8) * 8;
            let len = if n == 0 { count_at + 4 } else { poses_at + 56 * n };
            prop_assert_eq!(buf.len(), 4 + len);
            prop_assert_eq!(&buf[4 + count_at..4 + count_at + 4], &(n as u32).to_le_bytes());
        }
    }
}
