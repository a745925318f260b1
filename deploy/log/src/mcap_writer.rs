//! A small MCAP writer, written from the MCAP specification (<https://mcap.dev/spec>, version 0),
//! so that every process, the lean robot agent included, can record its traffic without the
//! `mcap` crate (and its derive-macro tree). Reading stays with the `mcap` crate
//! (`kgrl-log-tools`), which also checks this writer's files in the tests below.
//!
//! What it writes, in the order of the specification:
//!
//! ```text
//! Magic Header
//!   ( Chunk[Schema* Channel* Message*] MessageIndex* | Metadata )*
//! DataEnd
//!   Schema* Channel* Statistics MetadataIndex* ChunkIndex*     ← summary section
//!   SummaryOffset*                                             ← summary offset section
//! Footer Magic
//! ```
//!
//! Chunks are uncompressed (compression `""`) and built in memory: a chunk reaches the file
//! whole, with its CRC, when it is closed ([`McapWriter::flush`], or when it grows past
//! `chunk_size`). Schema and Channel records go into the chunk that first needs them, so every
//! chunk can be read on its own (what a reader of a crashed recording's `.part` relies on), and
//! their copies are repeated in the summary. Metadata records close the open chunk and stand
//! outside it. Every integer is little-endian; strings are `u32` byte length + UTF-8; maps are a
//! `u32` byte length followed by their entries.

use std::collections::BTreeMap;
use std::io::{self, Write};

/// The 8 bytes that open and close every MCAP file.
pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

/// Why a record could not be written.
#[derive(Debug, thiserror::Error)]
pub enum McapWriteError {
    #[error("{0}")]
    Io(#[from] io::Error),
    #[error("more than {max} {what} in one file")]
    TooMany { what: &'static str, max: u64 },
    #[error("message on channel {0}, which was never added")]
    UnknownChannel(u16),
    #[error("channel refers to schema {0}, which was never added")]
    UnknownSchema(u16),
    #[error("a string or map of {0} bytes does not fit MCAP's u32 length")]
    TooLong(usize),
    #[error("the writer was finished")]
    Finished,
}

/// One message's header: what MCAP stores besides the payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MessageHeader {
    pub channel_id: u16,
    pub sequence: u32,
    /// Receive time, ns since the UNIX epoch.
    pub log_time: u64,
    /// The sender's time, ns since the UNIX epoch.
    pub publish_time: u64,
}

struct Schema {
    id: u16,
    record: Vec<u8>,
}

struct Channel {
    schema_id: u16,
    record: Vec<u8>,
}

/// The chunk being filled, in memory.
#[derive(Default)]
struct OpenChunk {
    records: Vec<u8>,
    start_time: u64,
    end_time: u64,
    messages: u64,
    /// channel → (log_time, offset of the message record inside `records`).
    index: BTreeMap<u16, Vec<(u64, u64)>>,
}

/// A file's totals, for the Statistics record.
#[derive(Default)]
struct Totals {
    messages: u64,
    metadata: u32,
    chunks: u32,
    start_time: Option<u64>,
    end_time: u64,
    per_channel: BTreeMap<u16, u64>,
}

/// `out`, counting the bytes written and the CRC-32 of all of them.
struct Counted<W> {
    out: W,
    position: u64,
    crc: crc32fast::Hasher,
}

impl<W: Write> Counted<W> {
    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.out.write_all(bytes)?;
        self.crc.update(bytes);
        self.position += bytes.len() as u64;
        Ok(())
    }
}

/// Writes an MCAP file to `W` (a `BufWriter<File>`, or a `Vec<u8>`): see the
/// [module docs](self).
pub struct McapWriter<W: Write> {
    out: Option<Counted<W>>,
    chunk_size: u64,
    chunk: OpenChunk,
    schemas: Vec<Schema>,
    channels: Vec<Channel>,
    /// Which schemas / channels the open chunk already holds.
    in_chunk: (Vec<u16>, Vec<u16>),
    totals: Totals,
    /// Chunk Index records, written into the summary.
    chunk_indexes: Vec<Vec<u8>>,
    /// Metadata Index records, written into the summary.
    metadata_indexes: Vec<Vec<u8>>,
}

impl<W: Write> McapWriter<W> {
    /// Writes the magic and the Header (`profile`, `library`) to `out`. A chunk is closed once
    /// its records pass `chunk_size` bytes (at least one message per chunk).
    pub fn new(out: W, profile: &str, library: &str, chunk_size: u64) -> Result<Self, McapWriteError> {
        let mut w = Self {
            out: Some(Counted { out, position: 0, crc: crc32fast::Hasher::new() }),
            chunk_size: chunk_size.max(1),
            chunk: OpenChunk::default(),
            schemas: Vec::new(),
            channels: Vec::new(),
            in_chunk: (Vec::new(), Vec::new()),
            totals: Totals::default(),
            chunk_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
        };
        let mut header = Vec::new();
        put_str(&mut header, profile)?;
        put_str(&mut header, library)?;
        let out = w.out()?;
        out.put(MAGIC)?;
        put_record(out, op::HEADER, &header)?;
        Ok(w)
    }

    fn out(&mut self) -> Result<&mut Counted<W>, McapWriteError> {
        self.out.as_mut().ok_or(McapWriteError::Finished)
    }

    /// Adds a schema (ids from 1; 0 means "no schema" in MCAP).
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> Result<u16, McapWriteError> {
        let id = u16::try_from(self.schemas.len() + 1)
            .map_err(|_| McapWriteError::TooMany { what: "schemas", max: u16::MAX as u64 })?;
        let mut body = Vec::new();
        body.extend_from_slice(&id.to_le_bytes());
        put_str(&mut body, name)?;
        put_str(&mut body, encoding)?;
        put_bytes_u32(&mut body, data)?;
        self.schemas.push(Schema { id, record: record(op::SCHEMA, &body) });
        Ok(id)
    }

    /// Adds a channel on `topic` with `schema_id` (0: none) and its metadata (ids from 0).
    pub fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u16, McapWriteError> {
        if schema_id != 0 && !self.schemas.iter().any(|s| s.id == schema_id) {
            return Err(McapWriteError::UnknownSchema(schema_id));
        }
        let id = u16::try_from(self.channels.len())
            .map_err(|_| McapWriteError::TooMany { what: "channels", max: u16::MAX as u64 + 1 })?;
        let mut body = Vec::new();
        body.extend_from_slice(&id.to_le_bytes());
        body.extend_from_slice(&schema_id.to_le_bytes());
        put_str(&mut body, topic)?;
        put_str(&mut body, message_encoding)?;
        put_map(&mut body, metadata)?;
        self.channels.push(Channel { schema_id, record: record(op::CHANNEL, &body) });
        Ok(id)
    }

    /// Writes one message into the open chunk (closing it first if it is full).
    pub fn write_message(&mut self, header: &MessageHeader, data: &[u8]) -> Result<(), McapWriteError> {
        self.out()?;
        let ch = self
            .channels
            .get(header.channel_id as usize)
            .ok_or(McapWriteError::UnknownChannel(header.channel_id))?;
        let schema_id = ch.schema_id;
        if self.chunk.records.len() as u64 >= self.chunk_size {
            self.close_chunk()?;
        }
        if schema_id != 0 && !self.in_chunk.0.contains(&schema_id) {
            let s = &self.schemas[schema_id as usize - 1];
            self.chunk.records.extend_from_slice(&s.record);
            self.in_chunk.0.push(schema_id);
        }
        if !self.in_chunk.1.contains(&header.channel_id) {
            self.chunk.records.extend_from_slice(&self.channels[header.channel_id as usize].record);
            self.in_chunk.1.push(header.channel_id);
        }
        let offset = self.chunk.records.len() as u64;
        let mut body = Vec::with_capacity(22 + data.len());
        body.extend_from_slice(&header.channel_id.to_le_bytes());
        body.extend_from_slice(&header.sequence.to_le_bytes());
        body.extend_from_slice(&header.log_time.to_le_bytes());
        body.extend_from_slice(&header.publish_time.to_le_bytes());
        body.extend_from_slice(data);
        self.chunk.records.push(op::MESSAGE);
        self.chunk.records.extend_from_slice(&(body.len() as u64).to_le_bytes());
        self.chunk.records.extend_from_slice(&body);
        let c = &mut self.chunk;
        if c.messages == 0 {
            (c.start_time, c.end_time) = (header.log_time, header.log_time);
        } else {
            c.start_time = c.start_time.min(header.log_time);
            c.end_time = c.end_time.max(header.log_time);
        }
        c.messages += 1;
        c.index.entry(header.channel_id).or_default().push((header.log_time, offset));
        let t = &mut self.totals;
        t.messages += 1;
        t.start_time = Some(t.start_time.map_or(header.log_time, |s| s.min(header.log_time)));
        t.end_time = t.end_time.max(header.log_time);
        *t.per_channel.entry(header.channel_id).or_default() += 1;
        Ok(())
    }

    /// Writes a Metadata record (outside any chunk: the open one is closed first).
    pub fn write_metadata(
        &mut self,
        name: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<(), McapWriteError> {
        self.close_chunk()?;
        let mut body = Vec::new();
        put_str(&mut body, name)?;
        put_map(&mut body, metadata)?;
        let out = self.out()?;
        let offset = out.position;
        put_record(out, op::METADATA, &body)?;
        let mut index = Vec::new();
        index.extend_from_slice(&offset.to_le_bytes());
        index.extend_from_slice(&(1 + 8 + body.len() as u64).to_le_bytes());
        put_str(&mut index, name)?;
        self.metadata_indexes.push(record(op::METADATA_INDEX, &index));
        self.totals.metadata += 1;
        Ok(())
    }

    /// Closes the open chunk (if it holds anything) and flushes `W`: everything written so far
    /// is in `W` as whole records.
    pub fn flush(&mut self) -> Result<(), McapWriteError> {
        self.close_chunk()?;
        self.out()?.out.flush()?;
        Ok(())
    }

    /// Writes the chunk and its message indexes, and keeps its chunk index for the summary.
    fn close_chunk(&mut self) -> Result<(), McapWriteError> {
        if self.chunk.records.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::take(&mut self.chunk);
        self.in_chunk.0.clear();
        self.in_chunk.1.clear();
        let mut body = Vec::with_capacity(40 + chunk.records.len());
        body.extend_from_slice(&chunk.start_time.to_le_bytes());
        body.extend_from_slice(&chunk.end_time.to_le_bytes());
        body.extend_from_slice(&(chunk.records.len() as u64).to_le_bytes());
        body.extend_from_slice(&crc32fast::hash(&chunk.records).to_le_bytes());
        put_str(&mut body, "")?; // compression: none
        body.extend_from_slice(&(chunk.records.len() as u64).to_le_bytes());
        body.extend_from_slice(&chunk.records);
        let out = self.out()?;
        let chunk_start = out.position;
        put_record(out, op::CHUNK, &body)?;
        let chunk_length = out.position - chunk_start;
        let mut index_offsets = Vec::new();
        let index_start = out.position;
        for (channel, entries) in &chunk.index {
            index_offsets.extend_from_slice(&channel.to_le_bytes());
            index_offsets.extend_from_slice(&out.position.to_le_bytes());
            let mut mi = Vec::with_capacity(6 + 16 * entries.len());
            mi.extend_from_slice(&channel.to_le_bytes());
            mi.extend_from_slice(&((16 * entries.len()) as u32).to_le_bytes());
            for (time, offset) in entries {
                mi.extend_from_slice(&time.to_le_bytes());
                mi.extend_from_slice(&offset.to_le_bytes());
            }
            put_record(out, op::MESSAGE_INDEX, &mi)?;
        }
        let index_length = out.position - index_start;
        let mut ci = Vec::new();
        ci.extend_from_slice(&chunk.start_time.to_le_bytes());
        ci.extend_from_slice(&chunk.end_time.to_le_bytes());
        ci.extend_from_slice(&chunk_start.to_le_bytes());
        ci.extend_from_slice(&chunk_length.to_le_bytes());
        ci.extend_from_slice(&(index_offsets.len() as u32).to_le_bytes());
        ci.extend_from_slice(&index_offsets);
        ci.extend_from_slice(&index_length.to_le_bytes());
        put_str(&mut ci, "")?;
        ci.extend_from_slice(&(chunk.records.len() as u64).to_le_bytes()); // compressed size
        ci.extend_from_slice(&(chunk.records.len() as u64).to_le_bytes()); // uncompressed size
        self.chunk_indexes.push(record(op::CHUNK_INDEX, &ci));
        self.totals.chunks = self.totals.chunks.saturating_add(1);
        Ok(())
    }

    /// Closes the open chunk, writes DataEnd, the summary, the summary offsets, the footer and
    /// the closing magic, flushes, and returns `W`.
    pub fn finish(mut self) -> Result<W, McapWriteError> {
        self.close_chunk()?;
        let data_crc = self.out()?.crc.clone().finalize();
        put_record(self.out()?, op::DATA_END, &data_crc.to_le_bytes())?;
        let summary_start = self.out()?.position;
        let mut out = self.out.take().ok_or(McapWriteError::Finished)?;
        // The summary's CRC covers the summary, the summary offsets and the footer's first fields.
        out.crc = crc32fast::Hasher::new();
        let mut offsets = Vec::new();
        let mut group = |out: &mut Counted<W>, opcode: u8, records: &[&[u8]]| -> io::Result<()> {
            if records.is_empty() {
                return Ok(());
            }
            let start = out.position;
            for r in records {
                out.put(r)?;
            }
            let mut o = vec![opcode];
            o.extend_from_slice(&start.to_le_bytes());
            o.extend_from_slice(&(out.position - start).to_le_bytes());
            offsets.push(record(op::SUMMARY_OFFSET, &o));
            Ok(())
        };
        let schemas: Vec<&[u8]> = self.schemas.iter().map(|s| s.record.as_slice()).collect();
        group(&mut out, op::SCHEMA, &schemas)?;
        let channels: Vec<&[u8]> = self.channels.iter().map(|c| c.record.as_slice()).collect();
        group(&mut out, op::CHANNEL, &channels)?;
        let stats = self.statistics();
        group(&mut out, op::STATISTICS, &[&stats])?;
        let metadata: Vec<&[u8]> = self.metadata_indexes.iter().map(Vec::as_slice).collect();
        group(&mut out, op::METADATA_INDEX, &metadata)?;
        let chunks: Vec<&[u8]> = self.chunk_indexes.iter().map(Vec::as_slice).collect();
        group(&mut out, op::CHUNK_INDEX, &chunks)?;
        let summary_offset_start = out.position;
        for o in &offsets {
            out.put(o)?;
        }
        let mut footer = Vec::with_capacity(1 + 8 + 20);
        footer.push(op::FOOTER);
        footer.extend_from_slice(&20u64.to_le_bytes());
        footer.extend_from_slice(&summary_start.to_le_bytes());
        footer.extend_from_slice(&summary_offset_start.to_le_bytes());
        out.put(&footer)?;
        let crc = out.crc.clone().finalize();
        out.put(&crc.to_le_bytes())?;
        out.put(MAGIC)?;
        out.out.flush()?;
        Ok(out.out)
    }

    fn statistics(&self) -> Vec<u8> {
        let t = &self.totals;
        let mut body = Vec::new();
        body.extend_from_slice(&t.messages.to_le_bytes());
        body.extend_from_slice(&(self.schemas.len() as u16).to_le_bytes());
        body.extend_from_slice(&(self.channels.len() as u32).to_le_bytes());
        body.extend_from_slice(&0u32.to_le_bytes()); // attachments
        body.extend_from_slice(&t.metadata.to_le_bytes());
        body.extend_from_slice(&t.chunks.to_le_bytes());
        body.extend_from_slice(&t.start_time.unwrap_or(0).to_le_bytes());
        body.extend_from_slice(&t.end_time.to_le_bytes());
        body.extend_from_slice(&((t.per_channel.len() * 10) as u32).to_le_bytes());
        for (channel, n) in &t.per_channel {
            body.extend_from_slice(&channel.to_le_bytes());
            body.extend_from_slice(&n.to_le_bytes());
        }
        record(op::STATISTICS, &body)
    }
}

fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
    let mut r = Vec::with_capacity(9 + body.len());
    r.push(opcode);
    r.extend_from_slice(&(body.len() as u64).to_le_bytes());
    r.extend_from_slice(body);
    r
}

fn put_record<W: Write>(out: &mut Counted<W>, opcode: u8, body: &[u8]) -> io::Result<()> {
    out.put(&[opcode])?;
    out.put(&(body.len() as u64).to_le_bytes())?;
    out.put(body)
}

fn len_u32(n: usize) -> Result<u32, McapWriteError> {
    u32::try_from(n).map_err(|_| McapWriteError::TooLong(n))
}

fn put_bytes_u32(out: &mut Vec<u8>, bytes: &[u8]) -> Result<(), McapWriteError> {
    out.extend_from_slice(&len_u32(bytes.len())?.to_le_bytes());
    out.extend_from_slice(bytes);
    Ok(())
}

fn put_str(out: &mut Vec<u8>, s: &str) -> Result<(), McapWriteError> {
    put_bytes_u32(out, s.as_bytes())
}

fn put_map(out: &mut Vec<u8>, map: &BTreeMap<String, String>) -> Result<(), McapWriteError> {
    let mut entries = Vec::new();
    for (k, v) in map {
        put_str(&mut entries, k)?;
        put_str(&mut entries, v)?;
    }
    put_bytes_u32(out, &entries)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
        pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    /// A file of four chunks (64-byte chunks: each of the first three messages fills one; the
    /// metadata record closes the second), three channels (one without a schema),
    /// read back by the `mcap` crate: messages, their headers, the summary, every index.
    #[test]
    fn the_mcap_crate_reads_what_this_writes() {
        let mut w = McapWriter::new(Vec::new(), "kgrl", "test", 64).unwrap();
        let s = w.add_schema("kgrl_protocol/X", "kgrl-postcard", b"8").unwrap();
        let a = w.add_channel(s, "p/a", "postcard", &meta(&[("process", "t")])).unwrap();
        let b = w.add_channel(s, "p/b", "postcard", &BTreeMap::new()).unwrap();
        let raw = w.add_channel(0, "p/raw", "", &BTreeMap::new()).unwrap();
        let msgs =
            [(a, 7u32, 100u64, 90u64, vec![1u8, 2, 3]), (b, 8, 50, 40, vec![]), (a, 9, 300, 1, vec![9; 70])];
        for (c, seq, t, p, d) in &msgs[..2] {
            w.write_message(
                &MessageHeader { channel_id: *c, sequence: *seq, log_time: *t, publish_time: *p },
                d,
            )
            .unwrap();
        }
        w.write_metadata("kgrl.recorder", &meta(&[("written", "3")])).unwrap();
        let (c, seq, t, p, d) = &msgs[2];
        w.write_message(&MessageHeader { channel_id: *c, sequence: *seq, log_time: *t, publish_time: *p }, d)
            .unwrap();
        w.write_message(
            &MessageHeader { channel_id: raw, sequence: 1, log_time: 400, publish_time: 400 },
            b"x",
        )
        .unwrap();
        assert!(matches!(
            w.write_message(&MessageHeader { channel_id: 9, sequence: 0, log_time: 0, publish_time: 0 }, b""),
            Err(McapWriteError::UnknownChannel(9))
        ));
        let bytes = w.finish().unwrap();
        assert!(bytes.starts_with(MAGIC) && bytes.ends_with(MAGIC));

        let read: Vec<_> = mcap::MessageStream::new(&bytes).unwrap().map(|m| m.unwrap()).collect();
        assert_eq!(read.len(), 4);
        for (m, (c, seq, t, p, d)) in read.iter().zip(&msgs) {
            assert_eq!((m.channel.id, m.sequence, m.log_time, m.publish_time), (*c, *seq, *t, *p));
            assert_eq!(m.data.as_ref(), d.as_slice());
            assert_eq!(m.channel.schema.as_ref().unwrap().name, "kgrl_protocol/X");
        }
        assert_eq!(read[0].channel.metadata["process"], "t");
        assert!(read[3].channel.schema.is_none());

        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        let stats = summary.stats.as_ref().unwrap();
        assert_eq!((stats.message_count, stats.schema_count, stats.channel_count), (4, 1, 3));
        assert_eq!((stats.metadata_count, stats.chunk_count), (1, 4));
        assert_eq!((stats.message_start_time, stats.message_end_time), (50, 400));
        assert_eq!(stats.channel_message_counts[&a], 2);
        assert_eq!(summary.chunk_indexes.len(), 4);
        // Every chunk, found through its index, holds the messages its message indexes name.
        let mut indexed = 0;
        for ci in &summary.chunk_indexes {
            let offsets = summary.read_message_indexes(&bytes, ci).unwrap();
            for (channel, entries) in offsets {
                for e in entries {
                    let m = summary.seek_message(&bytes, ci, &e).unwrap();
                    assert_eq!(m.channel.id, channel.id);
                    assert_eq!(m.log_time, e.log_time);
                    indexed += 1;
                }
            }
        }
        assert_eq!(indexed, 4);
        let mi = &summary.metadata_indexes[0];
        assert_eq!(mcap::read::metadata(&bytes, mi).unwrap().metadata["written"], "3");
        // The data section's and the summary's CRCs, checked by the crate's linear reader.
        let footer = mcap::read::footer(&bytes).unwrap();
        assert_ne!(footer.summary_crc, 0);
        assert_eq!(opcodes_checking_crcs(&bytes).unwrap().last(), Some(&op::FOOTER));
        let mut damaged = bytes.clone();
        // The summary's first record is the schema: opcode, length, id, then its name's length and
        // text. One letter of the name changed still parses, so only the CRC can catch it.
        damaged[footer.summary_start as usize + 1 + 8 + 2 + 4] ^= 0x20;
        assert!(
            matches!(opcodes_checking_crcs(&damaged), Err(mcap::McapError::BadSummaryCrc { .. })),
            "a damaged summary fails its CRC"
        );
    }

    /// The opcodes of every record, read with the data-section and summary CRCs checked.
    fn opcodes_checking_crcs(bytes: &[u8]) -> Result<Vec<u8>, mcap::McapError> {
        use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_validate_data_section_crc(true)
                .with_validate_summary_section_crc(true),
        );
        let (mut rest, mut opcodes) = (bytes, Vec::new());
        while let Some(event) = reader.next_event() {
            match event? {
                LinearReadEvent::ReadRequest(need) => {
                    let n = need.min(rest.len());
                    reader.insert(n).copy_from_slice(&rest[..n]);
                    reader.notify_read(n);
                    rest = &rest[n..];
                }
                LinearReadEvent::Record { opcode, data } => {
                    mcap::parse_record(opcode, data)?;
                    opcodes.push(opcode);
                }
            }
        }
        Ok(opcodes)
    }

    /// What was flushed is readable from the bytes so far (a crashed recording's `.part`).
    #[test]
    fn flushed_chunks_read_without_a_footer() {
        let mut w = McapWriter::new(Vec::new(), "kgrl", "test", 1 << 20).unwrap();
        let c = w.add_channel(0, "t", "", &BTreeMap::new()).unwrap();
        w.write_message(&MessageHeader { channel_id: c, sequence: 1, log_time: 5, publish_time: 5 }, b"a")
            .unwrap();
        w.flush().unwrap();
        let so_far = w.out.as_ref().unwrap().out.clone();
        let opts = mcap::read::Options::IgnoreEndMagic.into();
        let read: Vec<_> =
            mcap::MessageStream::new_with_options(&so_far, opts).unwrap().map(|m| m.unwrap()).collect();
        assert_eq!(read.len(), 1);
        assert_eq!(read[0].data.as_ref(), b"a");
    }
}
