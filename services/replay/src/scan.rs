//! A run record read as the MCAP specification lays it out (mcap.dev/spec): the magic, then
//! records — an opcode byte, a little-endian u64 length, the body — from the file's start, each
//! chunk's records unpacked and its CRC checked, the data section's CRC checked at its end.
//! A record cut short (its run was killed, or its disk filled) has no data end and no footer:
//! it is read up to its last complete record, and [`End::Cut`] says where it ends. A record
//! that ends with its footer is complete, so a record inside it that runs past the end is a
//! corruption, not a cut.
//!
//! A scan checks every CRC the file has: the chunks' (of their uncompressed records) and the
//! data section's (of every byte before the data end record); MCAP has no CRC of its own for a
//! message, which the chunk's covers. A CRC of 0 is "not computed", as the specification says.

use mcap::records::Record;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

/// The 8 bytes that open and close an MCAP file.
pub const MAGIC: [u8; 8] = [0x89, b'M', b'C', b'A', b'P', b'0', b'\r', b'\n'];
/// The opcodes a scan tells apart (the specification's).
const OP_FOOTER: u8 = 0x02;
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0f;
/// The records a scan hands on: schema, channel, message.
const VISITED: [u8; 3] = [0x03, 0x04, 0x05];
/// A chunk whose writer never came back to fill its length in (the Rust writer's placeholder).
const UNFINISHED: u64 = u64::MAX;
/// The footer record with the closing magic: opcode, length 20, summary start, summary offset
/// start, summary CRC, magic.
const FOOTER_BYTES: u64 = 1 + 8 + 20 + 8;
/// The largest uncompressed chunk a scan unpacks: the writer's chunks are under a MiB, and a
/// corrupted size must not make it allocate without bound.
const MAX_CHUNK: u64 = 1 << 30;

/// How a scanned record ends.
#[derive(Debug, Clone, PartialEq)]
pub enum End {
    /// With its data end and footer: the whole record.
    Complete,
    /// Without them: read to its last complete record, which ends at byte `at`.
    Cut { at: u64, why: String },
}

/// Reads the MCAP file at `path` from its start and hands `visit` its schema, channel and
/// message records in file order (a chunk's in place of the chunk, after its CRC is checked;
/// the other records are only counted into the data section's CRC). The error is one line for
/// a user: the file cannot be read, is no MCAP file, or is corrupted (which chunk, where), or
/// what `visit` refused.
pub fn scan(
    path: &Path,
    visit: &mut dyn FnMut(Record<'_>) -> Result<(), String>,
) -> Result<End, String> {
    let file = File::open(path).map_err(|e| e.to_string())?;
    let len = file.metadata().map_err(|e| e.to_string())?.len();
    let complete = ends_with_footer(&file, len).map_err(|e| e.to_string())?;
    let mut r = BufReader::with_capacity(1 << 20, file);
    let mut magic = [0u8; 8];
    if len < 8 || r.read_exact(&mut magic).is_err() || magic != MAGIC {
        return Err(
            "not a run record: not an MCAP file (it does not begin with the MCAP magic)".into(),
        );
    }
    let mut data_crc = crc32fast::Hasher::new();
    data_crc.update(&magic);
    let (mut body, mut plain) = (Vec::new(), Vec::new());
    let (mut at, mut chunk) = (8u64, 0u64);
    loop {
        let cut = |why: String| match complete {
            true => Err(format!(
                "corrupted: {why} at byte {at}, in a record that ends with its footer"
            )),
            false => Ok(End::Cut { at, why }),
        };
        let left = len - at;
        if left == 0 {
            return cut("it ends without its data end and footer (cut short)".into());
        }
        if left < 9 {
            return cut("a record's opcode and length are cut short".into());
        }
        let mut head = [0u8; 9];
        r.read_exact(&mut head).map_err(|e| e.to_string())?;
        let op = head[0];
        let n = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
        if op == OP_CHUNK && n == UNFINISHED {
            return cut(format!("chunk {chunk} was never finished"));
        }
        if n > left - 9 {
            return cut(format!(
                "a record (opcode {op:#04x}) of {n} bytes runs past the end of the file"
            ));
        }
        if op == OP_DATA_END {
            return data_end(&mut r, at, n, data_crc.finalize(), len);
        }
        body.clear();
        body.resize(n as usize, 0);
        r.read_exact(&mut body).map_err(|e| e.to_string())?;
        data_crc.update(&head);
        data_crc.update(&body);
        if op == OP_CHUNK {
            let records = unpack_chunk(&body, &mut plain)
                .map_err(|why| format!("corrupted: chunk {chunk} (at byte {at}): {why}"))?;
            for_each_record(records, |op, rec| {
                if !VISITED.contains(&op) {
                    return Ok(());
                }
                let record = mcap::parse_record(op, rec).map_err(|e| {
                    format!("corrupted: chunk {chunk} (at byte {at}): a record in it: {e}")
                })?;
                visit(record)
            })?;
            chunk += 1;
        } else if VISITED.contains(&op) {
            let record = mcap::parse_record(op, &body)
                .map_err(|e| format!("corrupted: the record at byte {at}: {e}"))?;
            visit(record)?;
        }
        at += 9 + n;
    }
}

/// The data end record at `at` (its body `n` bytes), checked against `computed`, the CRC of
/// every byte before it; then the summary section's CRC, from the footer.
fn data_end(
    r: &mut BufReader<File>,
    at: u64,
    n: u64,
    computed: u32,
    len: u64,
) -> Result<End, String> {
    let mut crc = [0u8; 4];
    if n < 4 {
        return Err(format!(
            "corrupted: the data end record at byte {at} is {n} bytes"
        ));
    }
    r.read_exact(&mut crc).map_err(|e| e.to_string())?;
    let saved = u32::from_le_bytes(crc);
    if saved != 0 && saved != computed {
        return Err(format!(
            "corrupted: the data section's CRC is {computed:08x}, its data end record (at byte {at}) says {saved:08x}"
        ));
    }
    // the summary section: from its start up to the footer's CRC field
    let file = r.get_mut();
    if len < FOOTER_BYTES {
        return Ok(End::Complete);
    }
    let footer = len - FOOTER_BYTES;
    let mut fields = [0u8; 20];
    file.seek(SeekFrom::Start(footer + 9))
        .and_then(|_| file.read_exact(&mut fields))
        .map_err(|e| e.to_string())?;
    let start = u64::from_le_bytes(fields[..8].try_into().expect("8 bytes"));
    let saved = u32::from_le_bytes(fields[16..].try_into().expect("4 bytes"));
    if start == 0 || saved == 0 {
        return Ok(End::Complete);
    }
    if start > footer {
        return Err(format!(
            "corrupted: the footer's summary start {start} is past the footer (byte {footer})"
        ));
    }
    let mut h = crc32fast::Hasher::new();
    file.seek(SeekFrom::Start(start))
        .map_err(|e| e.to_string())?;
    let mut summary = file.take(len - 12 - start);
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let got = summary.read(&mut buf).map_err(|e| e.to_string())?;
        if got == 0 {
            break;
        }
        h.update(&buf[..got]);
    }
    let computed = h.finalize();
    if computed != saved {
        return Err(format!(
            "corrupted: the summary section's CRC is {computed:08x}, its footer says {saved:08x}"
        ));
    }
    Ok(End::Complete)
}

/// Whether the file ends with a footer record and the magic: the writer finished it.
fn ends_with_footer(file: &File, len: u64) -> std::io::Result<bool> {
    if len < 8 + FOOTER_BYTES {
        return Ok(false);
    }
    let mut tail = [0u8; FOOTER_BYTES as usize];
    let mut f = file;
    f.seek(SeekFrom::Start(len - FOOTER_BYTES))?;
    f.read_exact(&mut tail)?;
    f.seek(SeekFrom::Start(0))?;
    Ok(tail[0] == OP_FOOTER
        && u64::from_le_bytes(tail[1..9].try_into().expect("8 bytes")) == 20
        && tail[29..] == MAGIC)
}

/// A chunk's body — message start and end times, uncompressed size and CRC, compression,
/// the records' length and bytes — unpacked: its records, uncompressed (into `plain` when they
/// were compressed), their CRC checked.
fn unpack_chunk<'a>(body: &'a [u8], plain: &'a mut Vec<u8>) -> Result<&'a [u8], String> {
    let short = || "its header is cut short".to_string();
    let u64_at = |at: usize| -> Result<u64, String> {
        body.get(at..at + 8)
            .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
            .ok_or_else(short)
    };
    let size = u64_at(16)?;
    let crc = body
        .get(24..28)
        .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")))
        .ok_or_else(short)?;
    let name_len = body
        .get(28..32)
        .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize)
        .ok_or_else(short)?;
    let name = body.get(32..32 + name_len).ok_or_else(short)?;
    let at = 32 + name_len;
    let records_len = u64_at(at)?;
    let records = usize::try_from(records_len)
        .ok()
        .and_then(|n| body.get(at + 8..at + 8 + n))
        .ok_or_else(|| format!("its records' length {records_len} runs past the chunk"))?;
    if size > MAX_CHUNK {
        return Err(format!("its uncompressed size {size} is not a chunk's"));
    }
    let records: &[u8] = match name {
        b"" => records,
        b"zstd" => {
            plain.clear();
            plain.reserve(size as usize);
            zstd::stream::copy_decode(records, &mut *plain)
                .map_err(|e| format!("its zstd data does not decompress: {e}"))?;
            plain
        }
        other => {
            return Err(format!(
                "its compression `{}` is not one rodloop writes (\"\" or \"zstd\")",
                String::from_utf8_lossy(other)
            ))
        }
    };
    if records.len() as u64 != size {
        return Err(format!(
            "its records are {} bytes uncompressed where its header says {size}",
            records.len()
        ));
    }
    let computed = crc32fast::hash(records);
    if crc != 0 && crc != computed {
        return Err(format!(
            "its CRC is {computed:08x} where its header says {crc:08x}"
        ));
    }
    Ok(records)
}

/// Each record (opcode, body) of a chunk's records, in order.
fn for_each_record(
    mut records: &[u8],
    mut each: impl FnMut(u8, &[u8]) -> Result<(), String>,
) -> Result<(), String> {
    while !records.is_empty() {
        let head = records
            .get(..9)
            .ok_or("corrupted: a record in a chunk is cut short")?;
        let n = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
        let body = usize::try_from(n)
            .ok()
            .and_then(|n| records.get(9..9 + n))
            .ok_or("corrupted: a record in a chunk runs past the chunk")?;
        each(head[0], body)?;
        records = &records[9 + body.len()..];
    }
    Ok(())
}

/// The end of the last complete record at or after `from` (a record's start) in an MCAP file
/// its writer left unfinished, before any data end: where the file can be cut so that it holds
/// only whole records. Only the records' opcodes and lengths are read.
pub fn complete_end(file: &mut File, from: u64) -> std::io::Result<u64> {
    let len = file.metadata()?.len();
    let mut at = from;
    loop {
        if len.saturating_sub(at) < 9 {
            return Ok(at);
        }
        let mut head = [0u8; 9];
        file.seek(SeekFrom::Start(at))?;
        file.read_exact(&mut head)?;
        let n = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
        let unfinished = head[0] == OP_CHUNK && n == UNFINISHED;
        if unfinished || head[0] == OP_DATA_END || n > len - at - 9 {
            return Ok(at);
        }
        at += 9 + n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A record of two chunks, written by the mcap crate: every message read back, the whole
    /// record `Complete`; cut anywhere it reads to its last complete record and says `Cut`;
    /// one byte changed inside a chunk is refused naming that chunk.
    #[test]
    fn a_scan_reads_whole_cut_and_corrupted_records_as_the_spec_says() {
        let dir = std::env::temp_dir().join(format!("rodloop-scan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("a folder");
        let path = dir.join("a.mcap");
        let file = std::io::BufWriter::new(File::create(&path).expect("created"));
        let mut w = mcap::WriteOptions::new()
            .compression(None)
            .chunk_size(Some(4096))
            .create(file)
            .expect("writer");
        let channel = w
            .add_channel(0, "/x", "raw", &Default::default())
            .expect("channel");
        for k in 0..100u32 {
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: k,
                log_time: k as u64,
                publish_time: k as u64,
            };
            w.write_to_known_channel(&header, &[k as u8; 100])
                .expect("written");
        }
        w.finish().expect("finished");
        drop(w);
        let bytes = std::fs::read(&path).expect("read");
        let count = |p: &Path| {
            let mut n = 0u32;
            let end = scan(p, &mut |r| {
                if let Record::Message { header, data } = r {
                    assert_eq!(header.sequence, n);
                    assert_eq!(data[0], n as u8);
                    n += 1;
                }
                Ok(())
            });
            (n, end)
        };
        assert_eq!(count(&path), (100, Ok(End::Complete)));
        // cut in the middle of the data: fewer messages, a cut, never an error
        let cut = dir.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("written");
        let (n, end) = count(&cut);
        assert!(n > 0 && n < 100, "{n} messages of a cut record");
        assert!(matches!(end, Ok(End::Cut { .. })), "{end:?}");
        // a byte of the first chunk's records changed
        let mut chunk = 8;
        while bytes[chunk] != OP_CHUNK {
            let n = u64::from_le_bytes(bytes[chunk + 1..chunk + 9].try_into().expect("8"));
            chunk += 9 + n as usize;
        }
        let mut bad = bytes.clone();
        bad[chunk + 200] ^= 1;
        let corrupt = dir.join("bad.mcap");
        std::fs::write(&corrupt, &bad).expect("written");
        let (_, end) = count(&corrupt);
        let why = end.expect_err("refused");
        assert!(why.contains("chunk 0") && why.contains("CRC"), "{why}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
