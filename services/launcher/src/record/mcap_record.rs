//! `run.mcap` — every block of every topic, as the run goes — and the digests that prove two
//! runs identical.

use super::TOPICS;
use rodloop_plant::scenario::RunError;
use rodloop_shared::config::Config;
use serde_json::json;
use std::path::Path;

/// Per-topic digests of every block in tick order, and one over all of them.
pub struct Digests {
    hashers: [blake3::Hasher; 4],
    blocks: [u64; 4],
    /// Encodings not yet fed to their hasher. BLAKE3 hashes a stream the same however it is
    /// cut, but a block of 0.5–3 kB fed on its own goes through the one-block-at-a-time
    /// compression (≈ 20 % of a plant-only run's time, measured); fed 64 kB at a time, 16
    /// chunks are compressed at once (AVX-512). The digest is the same bytes' either way.
    pending: [Vec<u8>; 4],
}

/// The bytes a topic's encodings are gathered to before they are hashed.
const DIGEST_BATCH: usize = 64 * 1024;

impl Default for Digests {
    fn default() -> Self {
        Digests {
            hashers: std::array::from_fn(|_| blake3::Hasher::new()),
            blocks: [0; 4],
            pending: std::array::from_fn(|_| Vec::with_capacity(DIGEST_BATCH + 16 * 1024)),
        }
    }
}

impl Digests {
    /// Folds one block's encoding into its topic's digest.
    pub fn absorb(&mut self, topic: usize, encoded: &[u8]) {
        let pending = &mut self.pending[topic];
        pending.extend_from_slice(encoded);
        if pending.len() >= DIGEST_BATCH {
            self.hashers[topic].update(pending);
            pending.clear();
        }
        self.blocks[topic] += 1;
    }

    /// (the digest over all topics, per-topic {digest, blocks}).
    pub fn json(&self) -> (String, serde_json::Value) {
        let mut all = blake3::Hasher::new();
        let mut per = serde_json::Map::new();
        for (k, name) in TOPICS.iter().enumerate() {
            let mut h = self.hashers[k].clone();
            h.update(&self.pending[k]);
            let d = h.finalize();
            all.update(d.as_bytes());
            per.insert(
                name.to_string(),
                json!({ "digest": d.to_hex().to_string(), "blocks": self.blocks[k] }),
            );
        }
        (all.finalize().to_hex().to_string(), per.into())
    }
}

/// `run.mcap`: one channel per topic holding its blocks (their encoding, see
/// [`Block::encode`]) stamped with the block's simulated time — every Measurement, the other
/// topics every `output.record_every` ticks — the view channels (see [`super::view`]), the
/// configuration as metadata; chunks zstd-compressed and written as the run goes, so a crashed
/// run leaves everything up to its last closed chunk.
pub struct RunRecord {
    writer: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    channels: [u16; 4],
    sequence: [u32; 4],
    /// The scene, errors and tip channels.
    views: [u16; 3],
    view_sequence: u32,
}

/// The zstd level of the record's chunks. Measured on the 10 s run's blocks: level 1 gives
/// 1.14×, 3 gives 1.16×, 9 1.16× (noisy doubles barely compress): the fastest level, since in a
/// single-process run the recorder is on the critical path.
const ZSTD_LEVEL: u32 = 1;

/// The message encoding of the record's channels.
pub const BLOCK_ENCODING: &str = "rodloop-block-v2";

impl RunRecord {
    pub fn create(out: &Path, config: &Config) -> Result<RunRecord, RunError> {
        let path = out.join("run.mcap");
        let fail = |e: &dyn std::fmt::Display| RunError::Output {
            path: path.clone(),
            reason: e.to_string(),
        };
        let file = std::fs::File::create(&path).map_err(|e| fail(&e))?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(ZSTD_LEVEL)
            // compressed on the recorder's thread: no worker threads to compete with the roles
            .compression_threads(0)
            .profile("rodloop")
            .create(std::io::BufWriter::new(file))
            .map_err(|e| fail(&e))?;
        let mut channels = [0u16; 4];
        let names = [
            "rodloop::Measurement::v2",
            "rodloop::Truth::v2",
            "rodloop::Estimate::v2",
            "rodloop::Command::v2",
        ];
        use rodloop_shared::blocks::Layout;
        let layouts = [
            Layout::sensor(config),
            Layout::plant(config),
            Layout::model(config),
            Layout::model(config),
        ];
        for (k, topic) in TOPICS.iter().enumerate() {
            let n = layouts[k].nodes();
            let description = format!(
                "header (tick u64, capture u64, time f64, nodes u32, version u32, layout u64, \
                 ds f64), then {} columns of {n} f64, little-endian, in the field order of {} \
                 (shared/src/blocks.rs)",
                [4, 18, 24, 12][k],
                names[k]
            );
            let schema = writer
                .add_schema(names[k], BLOCK_ENCODING, description.as_bytes())
                .map_err(|e| fail(&e))?;
            let mut meta = std::collections::BTreeMap::new();
            meta.insert("nodes".to_string(), n.to_string());
            meta.insert("layout".to_string(), format!("{:016x}", layouts[k].hash()));
            // the ticks between two recorded blocks of this topic (Measurement: every frame)
            let every = if k == 0 {
                config.frame_every()
            } else {
                config.output.record_every
            };
            meta.insert("every_ticks".to_string(), every.to_string());
            channels[k] = writer
                .add_channel(schema, &format!("/rodloop/{topic}"), BLOCK_ENCODING, &meta)
                .map_err(|e| fail(&e))?;
        }
        let mut views = [0u16; 3];
        for (v, (topic, name, encoding, data, message_encoding)) in
            super::view::channels().into_iter().enumerate()
        {
            let schema = writer
                .add_schema(&name, &encoding, &data)
                .map_err(|e| fail(&e))?;
            views[v] = writer
                .add_channel(schema, topic, message_encoding, &Default::default())
                .map_err(|e| fail(&e))?;
        }
        let mut meta = std::collections::BTreeMap::new();
        meta.insert(
            "toml".to_string(),
            toml::to_string(config).map_err(|e| fail(&e))?,
        );
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "config".to_string(),
                metadata: meta,
            })
            .map_err(|e| fail(&e))?;
        Ok(RunRecord {
            writer,
            channels,
            sequence: [0; 4],
            views,
            view_sequence: 0,
        })
    }

    /// One view frame: the scene, errors and tip messages of time `time`.
    pub(super) fn view(&mut self, time: f64, messages: [&[u8]; 3]) -> Result<(), String> {
        let t = (time * 1e9).round() as u64;
        for (channel, data) in self.views.iter().zip(messages) {
            let header = mcap::records::MessageHeader {
                channel_id: *channel,
                sequence: self.view_sequence,
                log_time: t,
                publish_time: t,
            };
            self.writer
                .write_to_known_channel(&header, data)
                .map_err(|e| format!("run.mcap: {e}"))?;
        }
        self.view_sequence = self.view_sequence.wrapping_add(1);
        Ok(())
    }

    pub(super) fn write(&mut self, topic: usize, time: f64, encoded: &[u8]) -> Result<(), String> {
        // simulated time in ns: the record of a run is as deterministic as its blocks
        let t = (time * 1e9).round() as u64;
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[topic],
            sequence: self.sequence[topic],
            log_time: t,
            publish_time: t,
        };
        self.sequence[topic] = self.sequence[topic].wrapping_add(1);
        self.writer
            .write_to_known_channel(&header, encoded)
            .map_err(|e| format!("run.mcap: {e}"))
    }

    /// Closes the chunk and hands it to the kernel: a reader gets every block up to here even
    /// if this process is killed next.
    pub(super) fn flush(&mut self) -> Result<(), String> {
        self.writer.flush().map_err(|e| format!("run.mcap: {e}"))
    }

    pub(super) fn finish(mut self) -> Result<(), String> {
        self.writer
            .finish()
            .map(|_| ())
            .map_err(|e| format!("run.mcap: {e}"))
    }
}
