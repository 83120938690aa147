//! The live view (`output.live`): the record's view channels served over the Foxglove WebSocket
//! protocol while the run goes, by the Foxglove SDK's server. The recorder only hands each frame
//! to the SDK's per-client queues (a slow client loses the oldest frames, it never holds the
//! recorder back); the server runs on a tokio runtime of its own — one worker thread, pinned to
//! the recorder's core ([`crate::recorder_core`]), never the critical path's unless the
//! recorder shares it too.

use foxglove::websocket::Capability;
use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};
use rodloop_report::RunError;
use std::sync::Arc;

pub struct Live {
    server: foxglove::WebSocketServerHandle,
    runtime: tokio::runtime::Runtime,
    channels: Vec<Arc<RawChannel>>,
    /// The context the channels and the server share: this run's, not the SDK's global one.
    _context: Arc<Context>,
}

impl Live {
    /// Starts serving on `address` (IP:PORT, checked by the configuration), the server's
    /// threads on CPU `core`.
    pub fn start(address: &str, core: usize) -> Result<Live, RunError> {
        let fail = |reason: String| RunError::Output {
            path: std::path::PathBuf::from(format!("output.live = {address}")),
            reason,
        };
        let addr: std::net::SocketAddr = address
            .parse()
            .map_err(|e| fail(format!("not an address: {e}")))?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .max_blocking_threads(1)
            .thread_name("rodloop-live")
            .on_thread_start(move || {
                let _ = rodloop_telemetry::pinning::pin_to(core);
            })
            .enable_all()
            .build()
            .map_err(|e| fail(format!("cannot start its runtime: {e}")))?;
        let context = Context::new();
        let channels = super::view::channels()
            .into_iter()
            .map(|(topic, name, encoding, data, message_encoding)| {
                ChannelBuilder::new(topic)
                    .message_encoding(message_encoding)
                    .schema(Schema::new(name, encoding, data))
                    .context(&context)
                    .build_raw()
                    .map_err(|e| fail(e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        // started inside this runtime's context, the server spawns its tasks on it (and not on
        // the SDK's default runtime, a worker per core)
        let server = {
            let _inside = runtime.enter();
            WebSocketServer::new()
                .name("rodloop")
                .bind(addr.ip().to_string(), addr.port())
                // the clients' clock is the run's simulated time
                .capabilities([Capability::Time])
                .context(&context)
                .start_blocking()
                .map_err(|e| fail(format!("cannot serve: {e}")))?
        };
        Ok(Live {
            server,
            runtime,
            channels,
            _context: context,
        })
    }

    /// One view frame (scene, errors, tip) of simulated time `time`, to every client.
    pub fn send(&self, time: f64, messages: [&[u8]; 3]) {
        let t = (time * 1e9).round() as u64;
        for (channel, data) in self.channels.iter().zip(messages) {
            channel.log_with_meta(data, PartialMetadata { log_time: Some(t) });
        }
        self.server.broadcast_time(t);
    }

    /// The port served on (the one asked for, or the one chosen for port 0).
    pub fn port(&self) -> u16 {
        self.server.port()
    }

    /// Stops the server (its clients see the connection close).
    pub fn stop(self) {
        self.server.stop().wait_blocking();
        self.runtime
            .shutdown_timeout(std::time::Duration::from_secs(1));
    }
}
