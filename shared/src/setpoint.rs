//! A setpoint of the desired motion — its offset, amplitude and period from a tick on — as an
//! input of the run: the launcher stamps each one it takes (from the ROS 2 topic
//! `/rodloop/setpoint`, or from the record a replay plays) with the tick it applies from,
//! [`LEAD_TICKS`] after its recorder's tick, records it in `run.mcap` and hands it to the
//! controller on the service `rodloop/setpoint`. The controller changes its motion from that
//! tick on, so the record says what the arm was asked for and a replay of it asks the same.
//!
//! Why 512 ticks ahead: the loop runs at most the recorder's 256-block buffers ahead of the
//! recorder (in lockstep the recorder paces it; in real time a recorder that far behind ends
//! the run), so a tick 512 after the recorder's is one the controller has not reached; the
//! controller stops the run with one line should one come late all the same.

use crate::config::Range;
use crate::transport::{ipc_err, service_name, Ipc, TransportError};
use iceoryx2::prelude::*;

/// The ticks between the recorder's tick when a setpoint is taken and the tick it applies from.
pub const LEAD_TICKS: u64 = 512;

/// The fewest ticks between two setpoints' ticks: at most [`LEAD_TICKS`] / this many wait in
/// the controller at once (its queue's room, `Retargets::CAPACITY`).
pub const SPACING_TICKS: u64 = 8;

/// The service the launcher hands setpoints to the controller (and the ROS 2 role) on.
pub const SERVICE: &str = "rodloop/setpoint";

/// How many setpoints a subscriber's buffer holds: all that can wait at once.
const BUFFER: usize = (LEAD_TICKS / SPACING_TICKS) as usize;

/// One setpoint, stamped.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("rodloop::Setpoint::v1")]
pub struct Setpoint {
    /// The tick it applies from: the motion changes at the time tick·dt.
    pub tick: u64,
    /// The recorder's tick when the launcher took it.
    pub stamped: u64,
    /// Its number in the run, from 0.
    pub seq: u64,
    /// Offset (1/m), amplitude (1/m), period (s) of the desired curvature.
    pub values: [f64; 3],
}

/// Why a setpoint is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SetpointError {
    #[error("has {0} values; accepted: 3, [offset (1/m), amplitude (1/m), period (s)]")]
    Count(usize),
    #[error("{name} = {value} is outside {key}'s range, {range}")]
    Range {
        name: &'static str,
        key: &'static str,
        value: f64,
        range: String,
    },
}

/// A setpoint's check: `[offset, amplitude, period]`, finite and within `control.offset`,
/// `control.amplitude` and `control.period`'s ranges (what a configuration accepts).
pub fn check(data: &[f64]) -> Result<[f64; 3], SetpointError> {
    let &[offset, amplitude, period] = data else {
        return Err(SetpointError::Count(data.len()));
    };
    for (key, x) in [
        ("control.offset", offset),
        ("control.amplitude", amplitude),
        ("control.period", period),
    ] {
        // every key above has a range in the configuration's table
        let inside = Range::of(key)
            .is_some_and(|r| x.is_finite() && x <= r.hi && (x > r.lo || (!r.above && x == r.lo)));
        if !inside {
            return Err(SetpointError::Range {
                name: key.trim_start_matches("control."),
                key,
                value: x,
                range: Range::of(key).map_or(String::new(), |r| r.describe()),
            });
        }
    }
    Ok([offset, amplitude, period])
}

type Service = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, Setpoint, ()>;

/// The launcher's end: the service, made before any role starts, with its one publisher.
pub struct SetpointSender {
    _service: Service,
    publisher: iceoryx2::port::publisher::Publisher<Ipc, Setpoint, ()>,
}

/// A role's end (the controller, the ROS 2 role): the setpoints in the order they were sent.
pub struct SetpointReceiver {
    _service: Service,
    subscriber: iceoryx2::port::subscriber::Subscriber<Ipc, Setpoint, ()>,
}

impl SetpointSender {
    /// The service with its one publisher: no other process can send setpoints into the run.
    pub fn create(node: &Node<Ipc>) -> Result<SetpointSender, TransportError> {
        let service = node
            .service_builder(&service_name(SERVICE)?)
            .publish_subscribe::<Setpoint>()
            .max_publishers(1)
            .max_subscribers(4)
            .history_size(0)
            .subscriber_max_buffer_size(BUFFER)
            // a subscriber that never reads loses its own oldest setpoints and holds up no one;
            // the controller reads every tick, and no more than BUFFER can wait for it
            .enable_safe_overflow(true)
            .create()
            .map_err(|e| ipc_err(format!("service `{SERVICE}`"), e))?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(|e| ipc_err(format!("publisher of `{SERVICE}`"), e))?;
        Ok(SetpointSender {
            _service: service,
            publisher,
        })
    }

    pub fn send(&self, s: &Setpoint) -> Result<(), TransportError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| ipc_err(format!("loan on `{SERVICE}`"), e))?;
        sample
            .write_payload(*s)
            .send()
            .map(|_| ())
            .map_err(|e| ipc_err(format!("send on `{SERVICE}`"), e))
    }
}

impl SetpointReceiver {
    pub fn open(node: &Node<Ipc>) -> Result<SetpointReceiver, TransportError> {
        let service = node
            .service_builder(&service_name(SERVICE)?)
            .publish_subscribe::<Setpoint>()
            .open()
            .map_err(|e| ipc_err(format!("service `{SERVICE}`"), e))?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_err(format!("subscriber of `{SERVICE}`"), e))?;
        Ok(SetpointReceiver {
            _service: service,
            subscriber,
        })
    }

    /// The next setpoint sent, if one is waiting (no wait).
    pub fn try_next(&self) -> Result<Option<Setpoint>, TransportError> {
        self.subscriber
            .receive()
            .map(|s| s.map(|s| *s.payload()))
            .map_err(|e| ipc_err(format!("receive on `{SERVICE}`"), e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The ranges are the configuration's: a value `--set control.…` refuses is refused here.
    #[test]
    fn a_setpoint_is_checked_against_the_configurations_ranges() {
        assert_eq!(check(&[0.5, 1.0, 2.0]), Ok([0.5, 1.0, 2.0]));
        assert_eq!(check(&[0.5, 1.0]), Err(SetpointError::Count(2)));
        for (bad, key) in [
            ([f64::NAN, 1.0, 2.0], "control.offset"),
            ([0.0, 1.0, 0.0], "control.period"),
            ([0.0, 1e4, 1.0], "control.amplitude"),
        ] {
            let e = check(&bad).expect_err("out of range");
            let set = format!(
                "{key}={}",
                bad[["control.offset", "control.amplitude", "control.period"]
                    .iter()
                    .position(|k| *k == key)
                    .unwrap_or(0)]
            );
            assert!(
                crate::config::Config::load(None, std::slice::from_ref(&set)).is_err(),
                "{set} is accepted by the configuration"
            );
            assert!(e.to_string().contains(key), "{e}");
        }
    }
}
