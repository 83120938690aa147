//! `run.mcap` — every block of every topic, as the run goes — and the digests that prove two
//! runs identical.

use super::TOPICS;
use rodloop_report::{io_reason, summary, RunError};
use rodloop_shared::blocks::{Block, Command, Estimate, Measurement, Truth, VERSION};
use rodloop_shared::config::{Compression, Config};
use rodloop_shared::setpoint::Setpoint;
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};

/// Per-topic digests of every block in tick order, and one over all of them.
///
/// The hashing runs on a thread of its own: on the loop's thread it would be a large share of
/// a plant-only run's time (docs/decisions/0009-record-off-the-loop.md), work that need not
/// wait for the next tick. The loop gathers each topic's encodings into a batch and hands full
/// batches to the thread, which hashes them in the order they were handed over and returns the
/// emptied buffer: a fixed set of buffers goes round, so nothing is allocated once the run
/// starts.
/// XXH3 hashes a stream the same however it is cut, so the digest is the same bytes'
/// digest as hashing each block on the spot.
///
/// The hash is XXH3-128 (Collet, xxHash; `xxhash-rust`'s streaming form), not a cryptographic
/// one: a digest answers "are these two runs' blocks the same bits?", for runs nobody forges.
/// A cryptographic hash (BLAKE3) would cost a plant-only run about as much as its simulator;
/// XXH3-128 is several times faster (docs/decisions/0009-record-off-the-loop.md).
pub struct Digests {
    blocks: [u64; 4],
    /// Encodings not yet handed to the hashing thread (each hand-over wakes it).
    pending: [Vec<u8>; 4],
    full: Option<std::sync::mpsc::SyncSender<(usize, Vec<u8>)>>,
    empty: std::sync::mpsc::Receiver<Vec<u8>>,
    hashing: Option<std::thread::JoinHandle<[Hasher; 4]>>,
    /// The hashers, when this thread hashes: no thread could be started, or it is done.
    hashers: Option<[Hasher; 4]>,
    /// The thread stopped before it was done: the digests are not the blocks'.
    lost: bool,
}

/// The bytes a topic's encodings are gathered to before they are hashed (each hand-over wakes
/// the hashing thread: as few as the memory allows, see rodloop-runtime's `closed_loop::BATCH`).
const DIGEST_BATCH: usize = 512 * 1024;
/// A batch's capacity: the batch and the largest block (Estimate, whose encoding at 161 nodes
/// is no larger than the block itself).
const BATCH_CAPACITY: usize = DIGEST_BATCH + size_of::<Estimate>();
/// Buffers in flight besides the four being gathered: how far the hashing may lag.
const SPARE_BATCHES: usize = 4;

/// A topic's digest being taken.
pub type Hasher = xxhash_rust::xxh3::Xxh3;

pub fn hashers() -> [Hasher; 4] {
    std::array::from_fn(|_| Hasher::new())
}

/// A digest as `summary.json` writes it: the 128-bit XXH3 value in hex, most significant
/// digit first (the canonical form, as `xxhsum -H2` and Python's `xxhash` print it).
fn hex(d: u128) -> String {
    format!("{d:032x}")
}

impl Default for Digests {
    fn default() -> Self {
        let (full, to_hash) = std::sync::mpsc::sync_channel::<(usize, Vec<u8>)>(SPARE_BATCHES);
        let (emptied, empty) = std::sync::mpsc::sync_channel::<Vec<u8>>(SPARE_BATCHES + 4);
        for _ in 0..SPARE_BATCHES {
            // the channel has room for every spare: this neither blocks nor fails
            let _ = emptied.send(Vec::with_capacity(BATCH_CAPACITY));
        }
        let hashing = std::thread::Builder::new()
            .name("digests".into())
            .spawn(move || {
                let mut h = hashers();
                for (topic, mut batch) in to_hash {
                    h[topic].update(&batch);
                    batch.clear();
                    // the loop's end may be gone already (it is done): the buffer goes then
                    let _ = emptied.send(batch);
                }
                h
            })
            .ok();
        Digests {
            blocks: [0; 4],
            pending: std::array::from_fn(|_| Vec::with_capacity(BATCH_CAPACITY)),
            hashers: hashing.is_none().then(hashers),
            full: Some(full),
            empty,
            hashing,
            lost: false,
        }
    }
}

impl Digests {
    /// Digests whose blocks are hashed elsewhere: the single-process run's loop lays each
    /// topic's encodings end to end and a thread of its own hashes them where they lie
    /// (rodloop-runtime's `closed_loop::Behind`: no copy into a batch of the topic's own), then
    /// hands the hashers over ([`Digests::hashed`]). Until then these count the blocks
    /// ([`Digests::count`]); digests never handed over are reported lost.
    pub fn elsewhere() -> Digests {
        let (_, empty) = std::sync::mpsc::sync_channel::<Vec<u8>>(0);
        Digests {
            blocks: [0; 4],
            pending: Default::default(),
            full: None,
            empty,
            hashing: None,
            hashers: None,
            lost: false,
        }
    }

    /// One more block of `topic`, hashed elsewhere.
    pub fn count(&mut self, topic: usize) {
        self.blocks[topic] += 1;
    }

    /// The hashers of [`Digests::elsewhere`], each fed its topic's counted blocks.
    pub fn hashed(&mut self, h: [Hasher; 4]) {
        self.hashers = Some(h);
    }

    /// Appends one block's encoding (`encode` writes it) to its topic's batch, and returns
    /// those bytes; call [`Digests::hand_over`] once done with them.
    pub fn gather(&mut self, topic: usize, encode: impl FnOnce(&mut Vec<u8>)) -> &[u8] {
        let at = self.pending[topic].len();
        encode(&mut self.pending[topic]);
        self.blocks[topic] += 1;
        &self.pending[topic][at..]
    }

    /// Hands the topic's batch to be hashed once it is full.
    pub fn hand_over(&mut self, topic: usize) {
        if self.pending[topic].len() < DIGEST_BATCH {
            return;
        }
        if let Some(h) = self.hashers.as_mut() {
            h[topic].update(&self.pending[topic]);
            self.pending[topic].clear();
            return;
        }
        // waits only when the thread is SPARE_BATCHES batches behind
        let handed = match (&self.full, self.empty.recv()) {
            (Some(full), Ok(mut spare)) => {
                std::mem::swap(&mut spare, &mut self.pending[topic]);
                full.send((topic, spare)).is_ok()
            }
            _ => false,
        };
        if !handed {
            self.lost = true;
            self.pending[topic].clear();
        }
    }

    /// Waits for the hashing thread to hash what it was handed.
    fn settle(&mut self) {
        self.full = None;
        if let Some(thread) = self.hashing.take() {
            match thread.join() {
                Ok(h) => self.hashers = Some(h),
                Err(_) => self.lost = true,
            }
        }
    }

    /// (the digest over all topics, per-topic {digest, blocks}); the hashing is done once
    /// this returns.
    pub fn report(&mut self) -> (String, summary::Digests) {
        self.settle();
        let lost = "lost: the hashing thread stopped".to_string();
        let hashers = match (&self.hashers, self.lost) {
            (Some(h), false) => h,
            _ => return (lost.clone(), summary::Digests::Lost { error: lost }),
        };
        // the run's digest: XXH3-128 of the topics' digests in topic order, each as its 16
        // canonical (big-endian) bytes
        let mut all = Hasher::new();
        let per: [summary::TopicDigest; 4] = std::array::from_fn(|k| {
            let mut h = hashers[k].clone();
            h.update(&self.pending[k]);
            let d = h.digest128();
            all.update(&d.to_be_bytes());
            summary::TopicDigest {
                digest: hex(d),
                blocks: self.blocks[k],
            }
        });
        let [measurement, truth, estimate, command] = per;
        let digests = summary::Digests::Topics {
            measurement,
            truth,
            estimate,
            command,
        };
        (hex(all.digest128()), digests)
    }
}

/// `run.mcap`: one channel per topic holding its blocks (their encoding, see
/// [`Block::encode`]) stamped with the block's simulated time — every Measurement, the other
/// topics every `output.record_every` ticks — the view channels (see [`super::view`]), the
/// configuration as metadata; chunks written as the run goes, so a crashed run leaves
/// everything up to its last closed chunk. A record whose writes fail (a full disk) is cut
/// there to its last complete record and closed with a data end and a footer
/// ([`RunRecord::end_early`]): an MCAP file without a summary, which every reader reads whole.
pub struct RunRecord {
    writer: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    /// The record's full path, as its errors name it.
    path: PathBuf,
    /// The file, for its length at each flush (the writer owns the same open file).
    file: std::fs::File,
    /// A byte the file holds every record before, whole: where the last flush left it.
    flushed: u64,
    /// A write failed: the writer's state is not the file's.
    broken: bool,
    channels: [u16; 4],
    sequence: [u32; 4],
    /// The scene, errors and tip channels.
    views: [u16; 3],
    view_sequence: u32,
    /// The setpoints of the motion ([`rodloop_shared::setpoint`]): JSON, one message each.
    setpoints: u16,
    setpoint_sequence: u32,
}

/// The topic of the run's setpoints in the record.
pub const SETPOINT_TOPIC: &str = "/rodloop/setpoint";

/// The JSON schema of a recorded setpoint.
const SETPOINT_SCHEMA: &str = r#"{
  "title": "rodloop.Setpoint",
  "description": "A setpoint of the desired motion, an input of the run: from tick `tick` (time `time` = tick·dt) on, the desired curvature's offset, amplitude and period are these; the launcher took it at tick `stamped`.",
  "type": "object",
  "properties": {
    "tick": { "type": "integer" },
    "time": { "type": "number" },
    "stamped": { "type": "integer" },
    "seq": { "type": "integer" },
    "offset": { "type": "number", "description": "1/m" },
    "amplitude": { "type": "number", "description": "1/m" },
    "period": { "type": "number", "description": "s" }
  },
  "required": ["tick", "stamped", "seq", "offset", "amplitude", "period"]
}"#;

/// The zstd level of the record's chunks with `output.compression = "zstd"`: the fastest, as
/// higher levels barely compress noisy doubles further; compressed inline, as zstd's own worker
/// thread is slower on two cores. The default is "none": zstd doubles the record's cost for a
/// record a fifth smaller (docs/decisions/0009-record-off-the-loop.md).
const ZSTD_LEVEL: u32 = 1;

/// The message encoding of the record's channels.
pub const BLOCK_ENCODING: &str = "rodloop-block-v3";

impl RunRecord {
    /// The record's file, its schemas and channels, and the configuration as metadata. Long
    /// because each channel's schema, metadata and id are declared in the order the readers
    /// list them: one body, one table.
    pub fn create(out: &Path, config: &Config) -> Result<RunRecord, RunError> {
        let path =
            std::path::absolute(out.join("run.mcap")).unwrap_or_else(|_| out.join("run.mcap"));
        let fail = |e: &dyn std::fmt::Display| RunError::Output {
            path: path.clone(),
            reason: e.to_string(),
        };
        let file = std::fs::File::create(&path).map_err(|e| fail(&e))?;
        let held = file.try_clone().map_err(|e| fail(&e))?;
        let compression = match config.output.compression {
            Compression::None => None,
            Compression::Zstd => Some(mcap::Compression::Zstd),
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(compression)
            .compression_level(ZSTD_LEVEL)
            // compressed on the recorder's thread: no worker threads to compete with the roles
            .compression_threads(0)
            .profile("rodloop")
            .create(std::io::BufWriter::new(file))
            .map_err(|e| fail(&e))?;
        let mut channels = [0u16; 4];
        // the blocks' iceoryx2 type names (`block_layout` tests them against the same form)
        let names = ["Measurement", "Truth", "Estimate", "Command"]
            .map(|b| format!("rodloop::{b}::v{VERSION}"));
        let columns = [
            Measurement::COLUMNS,
            Truth::COLUMNS,
            Estimate::COLUMNS,
            Command::COLUMNS,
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
                columns[k], names[k]
            );
            let schema = writer
                .add_schema(&names[k], BLOCK_ENCODING, description.as_bytes())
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
        let schema = writer
            .add_schema("rodloop.Setpoint", "jsonschema", SETPOINT_SCHEMA.as_bytes())
            .map_err(|e| fail(&e))?;
        let setpoints = writer
            .add_channel(schema, SETPOINT_TOPIC, "json", &Default::default())
            .map_err(|e| fail(&e))?;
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
            path,
            file: held,
            // the magic's end: the first record's start
            flushed: 8,
            broken: false,
            channels,
            sequence: [0; 4],
            views,
            view_sequence: 0,
            setpoints,
            setpoint_sequence: 0,
        })
    }

    /// A setpoint, at the time the launcher took it (`stamped`·dt).
    pub(super) fn setpoint(&mut self, s: &Setpoint, dt: f64) -> Result<(), RunError> {
        let message = serde_json::json!({
            "tick": s.tick,
            "time": s.tick as f64 * dt,
            "stamped": s.stamped,
            "seq": s.seq,
            "offset": s.values[0],
            "amplitude": s.values[1],
            "period": s.values[2],
        })
        .to_string();
        let t = (s.stamped as f64 * dt * 1e9).round() as u64;
        let header = mcap::records::MessageHeader {
            channel_id: self.setpoints,
            sequence: self.setpoint_sequence,
            log_time: t,
            publish_time: t,
        };
        self.setpoint_sequence = self.setpoint_sequence.wrapping_add(1);
        self.writer
            .write_to_known_channel(&header, message.as_bytes())
            .map_err(|e| self.failed(e))
    }

    /// One view frame: the scene, errors and tip messages of time `time`.
    pub(super) fn view(&mut self, time: f64, messages: [&[u8]; 3]) -> Result<(), RunError> {
        let t = (time * 1e9).round() as u64;
        let views = self.views;
        for (channel, data) in views.iter().zip(messages) {
            let header = mcap::records::MessageHeader {
                channel_id: *channel,
                sequence: self.view_sequence,
                log_time: t,
                publish_time: t,
            };
            self.writer
                .write_to_known_channel(&header, data)
                .map_err(|e| self.failed(e))?;
        }
        self.view_sequence = self.view_sequence.wrapping_add(1);
        Ok(())
    }

    pub(super) fn write(
        &mut self,
        topic: usize,
        time: f64,
        encoded: &[u8],
    ) -> Result<(), RunError> {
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
            .map_err(|e| self.failed(e))
    }

    /// Closes the chunk and hands it to the kernel: a reader gets every block up to here even
    /// if this process is killed next.
    pub(super) fn flush(&mut self) -> Result<(), RunError> {
        self.writer.flush().map_err(|e| self.failed(e))?;
        // the writer appends at the end once a chunk is closed: the file's offset is its length
        if let Ok(at) = self.file.stream_position() {
            self.flushed = at;
        }
        Ok(())
    }

    /// Writes the last chunk and the summary: the record is whole. On an error the record is
    /// for [`RunRecord::end_early`].
    pub(super) fn close(&mut self) -> Result<(), RunError> {
        self.writer.finish().map(|_| ()).map_err(|e| self.failed(e))
    }

    /// A write of the record that failed, as the run's error: the file's full path and the
    /// system's reason (the mcap crate's own words drop the I/O error's).
    fn failed(&mut self, e: mcap::McapError) -> RunError {
        self.broken = true;
        let reason = match &e {
            mcap::McapError::Io(io) => io_reason(io),
            other => other.to_string(),
        };
        RunError::Write {
            path: self.path.clone(),
            reason: format!("cannot write it: {reason}"),
        }
    }

    /// Ends a record whose writes failed (or whose run's other files did): finished whole if
    /// the writer still can; else cut to its last complete record and closed with a data end
    /// (CRC 0: not computed) and a footer without a summary (mcap.dev/spec: the summary is
    /// optional), so that every MCAP reader reads it to its end. Says what the file holds.
    pub(super) fn end_early(mut self) -> String {
        // after a failed write the writer may think itself finished where the file is not
        if !self.broken && self.writer.finish().is_ok() {
            return "run.mcap is complete to there".into();
        }
        let RunRecord {
            writer,
            path,
            flushed: from,
            ..
        } = self;
        // the writer and its buffer go first, neither finishing its chunk nor flushing: a
        // chunk closed over writes that failed would hold records the file does not, and
        // nothing of theirs may land after the cut
        let (file, _unwritten) = writer.into_inner().into_parts();
        drop(file);
        let cut = (|| -> std::io::Result<u64> {
            let mut file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .open(&path)?;
            let end = rodloop_replay::scan::complete_end(&mut file, from)?;
            file.set_len(end)?;
            file.seek(std::io::SeekFrom::Start(end))?;
            let mut tail = Vec::with_capacity(50);
            // data end: opcode 0x0f, length 4, data section CRC 0
            tail.push(0x0f);
            tail.extend_from_slice(&4u64.to_le_bytes());
            tail.extend_from_slice(&0u32.to_le_bytes());
            // footer: opcode 0x02, length 20, no summary (start 0, offsets 0, CRC 0)
            tail.push(0x02);
            tail.extend_from_slice(&20u64.to_le_bytes());
            tail.extend_from_slice(&[0u8; 20]);
            tail.extend_from_slice(&rodloop_replay::scan::MAGIC);
            if file
                .write_all(&tail)
                .and_then(|_| file.sync_data())
                .is_err()
            {
                // no room even for the footer: the file ends at a record's end, which a reader
                // that scans (both replays, the PyPI reader's stream) reads to there
                file.set_len(end)?;
            }
            Ok(end)
        })();
        match cut {
            Ok(end) => format!("run.mcap is kept to its last complete chunk ({end} bytes)"),
            Err(e) => format!(
                "run.mcap could not be cut to its last complete chunk: {}",
                io_reason(&e)
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The threaded, batched digest of a topic is XXH3-128 of all its blocks' bytes laid end to
    /// end (the crate's one-shot hash), for streams of many batches, through the buffers'
    /// round trip, with topics interleaved. (`tests/e2e/view.rs` holds a whole run's digests
    /// to Python's `xxhash` over the record.)
    #[test]
    fn the_digests_are_xxh3_of_each_topics_bytes_end_to_end() {
        let mut d = Digests::default();
        let mut whole: [Vec<u8>; 4] = Default::default();
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        // ≈ 1 070 bytes a tick per topic: more batches than go round (SPARE_BATCHES in flight)
        let ticks = (8 * DIGEST_BATCH / 1000) as u64;
        for k in 0..ticks {
            for topic in 0..4 {
                if (k + topic as u64).is_multiple_of(3) {
                    continue; // topics do not all have a block every tick
                }
                let len = 100 + (k as usize * 37 + topic * 911) % 3000;
                let block: Vec<u8> = (0..len)
                    .map(|_| {
                        x ^= x << 13;
                        x ^= x >> 7;
                        x ^= x << 17;
                        x as u8
                    })
                    .collect();
                let got = d
                    .gather(topic, |out| out.extend_from_slice(&block))
                    .to_vec();
                assert_eq!(got, block, "gather returns the block's bytes");
                d.hand_over(topic);
                whole[topic].extend_from_slice(&block);
            }
        }
        assert!(
            whole[0].len() > (SPARE_BATCHES + 2) * DIGEST_BATCH,
            "many batches went round"
        );
        let (all, per) = d.report();
        let mut over = Vec::new();
        for (topic, name) in TOPICS.iter().enumerate() {
            let expected = xxhash_rust::xxh3::xxh3_128(&whole[topic]);
            let digest = per.topic(name).map(|t| t.digest.clone());
            assert_eq!(digest, Some(format!("{expected:032x}")), "{name}");
            over.extend_from_slice(&expected.to_be_bytes());
        }
        let over = xxhash_rust::xxh3::xxh3_128(&over);
        assert_eq!(all, format!("{over:032x}"));
    }
}
