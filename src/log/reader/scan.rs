//! The bounded scan: record framing walked by hand, every length checked against the bytes
//! present, chunks decompressed within a budget, damage skipped (see [`super`]).

use super::*;

// ---------------------------------------------------------------------------------------------
// Schemas and channels, from wherever in the file they could be read.

pub(in crate::log) struct SchemaDef {
    pub(in crate::log) name: String,
    pub(in crate::log) encoding: String,
    pub(in crate::log) data: Vec<u8>,
}

pub(in crate::log) struct ChannelDef {
    pub(in crate::log) schema_id: u16,
    pub(in crate::log) topic: String,
    pub(in crate::log) encoding: String,
    pub(in crate::log) metadata: BTreeMap<String, String>,
}

#[derive(Default)]
pub(in crate::log) struct Defs {
    pub(in crate::log) schemas: HashMap<u16, SchemaDef>,
    pub(in crate::log) channels: BTreeMap<u16, ChannelDef>,
}

impl Defs {
    /// The first readable record for an id wins (the data section comes before the summary).
    pub(in crate::log) fn learn(&mut self, item: &Item<'_>) {
        match item {
            Item::Schema {
                id,
                name,
                encoding,
                data,
            } if *id != 0 => {
                self.schemas.entry(*id).or_insert_with(|| SchemaDef {
                    name: name.to_string(),
                    encoding: encoding.to_string(),
                    data: data.to_vec(),
                });
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                encoding,
                metadata,
            } => {
                self.channels.entry(*id).or_insert_with(|| ChannelDef {
                    schema_id: *schema_id,
                    topic: topic.to_string(),
                    encoding: encoding.to_string(),
                    metadata: metadata.clone(),
                });
            }
            _ => {}
        }
    }

    /// Whether a message is taken. One from a chunk whose CRC matched always is. Any other (outside
    /// chunks, or in a chunk without a CRC) only if its data is JSON where its channel says JSON
    /// or has no readable channel: nothing else vouches for it.
    pub(in crate::log) fn accepts(&self, channel_id: u16, data: &[u8], checked: bool) -> bool {
        checked
            || match self.channels.get(&channel_id) {
                Some(c) if c.encoding != "json" => true,
                _ => is_json(data),
            }
    }

    /// Whether the schema `c` names has been read (schema 0 means none, and is known).
    pub(in crate::log) fn schema_known(&self, c: &ChannelDef) -> bool {
        c.schema_id == 0 || self.schemas.contains_key(&c.schema_id)
    }

    pub(in crate::log) fn schema_name(&self, c: &ChannelDef) -> &str {
        self.schemas
            .get(&c.schema_id)
            .map_or("", |s| s.name.as_str())
    }
}

// ---------------------------------------------------------------------------------------------
// The bounded scan.

/// Slack over the file size for the largest record the decompressor may buffer.
pub(in crate::log) const SLACK: usize = 1 << 20;
/// Decompressed bytes a scan allows per byte of file, on top of [`EXPANSION_FLOOR`]: far above
/// what the JSON logs compress to, far below what a decompression bomb asks for.
pub(in crate::log) const MAX_EXPANSION: u64 = 256;
pub(in crate::log) const EXPANSION_FLOOR: u64 = 256 << 20;

/// A record the readers use, borrowed from the file or from a decompressed chunk.
pub(in crate::log) enum Item<'a> {
    Schema {
        id: u16,
        name: &'a str,
        encoding: &'a str,
        data: &'a [u8],
    },
    Channel {
        id: u16,
        schema_id: u16,
        topic: &'a str,
        encoding: &'a str,
        metadata: BTreeMap<String, String>,
    },
    Message {
        header: MessageHeader,
        data: &'a [u8],
        /// It came from a chunk whose CRC matched.
        checked: bool,
    },
    Metadata {
        name: &'a str,
        metadata: BTreeMap<String, String>,
    },
    Attachment {
        log_time: u64,
        create_time: u64,
        name: &'a str,
        media_type: &'a str,
        data: &'a [u8],
    },
}

/// A cursor over a bounded slice; every read checks the bytes are there.
pub(in crate::log) struct Cur<'a>(&'a [u8]);

impl<'a> Cur<'a> {
    pub(in crate::log) fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if n > self.0.len() {
            return None;
        }
        let (head, tail) = self.0.split_at(n);
        self.0 = tail;
        Some(head)
    }
    pub(in crate::log) fn arr<const N: usize>(&mut self) -> Option<[u8; N]> {
        self.take(N)?.try_into().ok()
    }
    pub(in crate::log) fn u8(&mut self) -> Option<u8> {
        Some(self.arr::<1>()?[0])
    }
    pub(in crate::log) fn u16(&mut self) -> Option<u16> {
        Some(u16::from_le_bytes(self.arr()?))
    }
    pub(in crate::log) fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.arr()?))
    }
    pub(in crate::log) fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.arr()?))
    }
    /// `u32` length, then that many bytes.
    pub(in crate::log) fn bytes32(&mut self) -> Option<&'a [u8]> {
        let n = self.u32()? as usize;
        self.take(n)
    }
    /// `u64` length, then that many bytes.
    pub(in crate::log) fn bytes64(&mut self) -> Option<&'a [u8]> {
        let n = usize::try_from(self.u64()?).ok()?;
        self.take(n)
    }
    pub(in crate::log) fn str(&mut self) -> Option<&'a str> {
        std::str::from_utf8(self.bytes32()?).ok()
    }
    /// A `u32` byte length, then that many bytes holding fixed-size entries.
    pub(in crate::log) fn table(&mut self, entry: usize) -> Option<()> {
        (self.bytes32()?.len() % entry == 0).then_some(())
    }
    pub(in crate::log) fn map(&mut self) -> Option<BTreeMap<String, String>> {
        let mut c = Cur(self.bytes32()?);
        let mut m = BTreeMap::new();
        while !c.0.is_empty() {
            let k = c.str()?;
            let v = c.str()?;
            m.insert(k.to_string(), v.to_string());
        }
        Some(m)
    }
}

/// The header of a chunk record and its compressed records.
pub(in crate::log) struct ChunkBody<'a> {
    pub(in crate::log) uncompressed_size: u64,
    pub(in crate::log) uncompressed_crc: u32,
    pub(in crate::log) compression: &'a str,
    pub(in crate::log) data: &'a [u8],
    /// Bytes after the compressed records (none in files this crate writes).
    pub(in crate::log) padding: usize,
}

pub(in crate::log) fn chunk_body(body: &[u8]) -> Option<ChunkBody<'_>> {
    let mut c = Cur(body);
    let _start = c.u64()?;
    let _end = c.u64()?;
    let uncompressed_size = c.u64()?;
    let uncompressed_crc = c.u32()?;
    let compression = c.str()?;
    let data = c.bytes64()?;
    Some(ChunkBody {
        uncompressed_size,
        uncompressed_crc,
        compression,
        data,
        padding: c.0.len(),
    })
}

/// Parses a record the readers use. `None` when its fields do not fit its body.
pub(in crate::log) fn parse_item(opcode: u8, body: &[u8]) -> Option<Item<'_>> {
    let mut c = Cur(body);
    Some(match opcode {
        op::SCHEMA => Item::Schema {
            id: c.u16()?,
            name: c.str()?,
            encoding: c.str()?,
            data: c.bytes32()?,
        },
        op::CHANNEL => Item::Channel {
            id: c.u16()?,
            schema_id: c.u16()?,
            topic: c.str()?,
            encoding: c.str()?,
            metadata: c.map()?,
        },
        op::MESSAGE => {
            let header = MessageHeader {
                channel_id: c.u16()?,
                sequence: c.u32()?,
                log_time: c.u64()?,
                publish_time: c.u64()?,
            };
            Item::Message {
                header,
                data: c.0,
                checked: false,
            }
        }
        op::METADATA => Item::Metadata {
            name: c.str()?,
            metadata: c.map()?,
        },
        op::ATTACHMENT => {
            let item = Item::Attachment {
                log_time: c.u64()?,
                create_time: c.u64()?,
                name: c.str()?,
                media_type: c.str()?,
                data: c.bytes64()?,
            };
            let covered = body.len() - c.0.len();
            let crc = c.u32()?;
            if crc != 0 && crc32(&body[..covered]) != crc {
                return None;
            }
            item
        }
        _ => return None,
    })
}

/// How many bytes the fields of a record of type `opcode` take in `body` (a message's data is the
/// rest of its body), or `None` when they do not fit or `opcode` is not a known record type.
pub(in crate::log) fn fields_len(opcode: u8, body: &[u8]) -> Option<usize> {
    let mut c = Cur(body);
    match opcode {
        op::HEADER => {
            c.str()?;
            c.str()?;
        }
        op::FOOTER => {
            c.u64()?;
            c.u64()?;
            c.u32()?;
        }
        op::SCHEMA | op::CHANNEL | op::METADATA | op::ATTACHMENT => {
            // Parsed twice for the remainder's length: these records are small or rare.
            parse_item(opcode, body)?;
            match opcode {
                op::SCHEMA => {
                    c.u16()?;
                    c.str()?;
                    c.str()?;
                    c.bytes32()?;
                }
                op::CHANNEL => {
                    c.u16()?;
                    c.u16()?;
                    c.str()?;
                    c.str()?;
                    c.bytes32()?;
                }
                op::METADATA => {
                    c.str()?;
                    c.bytes32()?;
                }
                _ => {
                    c.u64()?;
                    c.u64()?;
                    c.str()?;
                    c.str()?;
                    c.bytes64()?;
                    c.u32()?;
                }
            }
        }
        op::MESSAGE => {
            parse_item(opcode, body)?;
            return Some(body.len());
        }
        op::CHUNK => {
            let b = chunk_body(body)?;
            return Some(body.len() - b.padding);
        }
        op::MESSAGE_INDEX => {
            c.u16()?;
            c.table(16)?;
        }
        op::CHUNK_INDEX => {
            for _ in 0..4 {
                c.u64()?;
            }
            c.table(10)?;
            c.u64()?;
            c.str()?;
            c.u64()?;
            c.u64()?;
        }
        op::ATTACHMENT_INDEX => {
            for _ in 0..5 {
                c.u64()?;
            }
            c.str()?;
            c.str()?;
        }
        op::STATISTICS => {
            c.u64()?;
            c.u16()?;
            for _ in 0..4 {
                c.u32()?;
            }
            c.u64()?;
            c.u64()?;
            c.table(10)?;
        }
        op::METADATA_INDEX => {
            c.u64()?;
            c.u64()?;
            c.str()?;
        }
        op::SUMMARY_OFFSET => {
            c.u8()?;
            c.u64()?;
            c.u64()?;
        }
        op::DATA_END => {
            c.u32()?;
        }
        _ => return None,
    }
    Some(body.len() - c.0.len())
}

/// The record at `pos` of `buf` if its length fits: (opcode, body, offset after it).
pub(in crate::log) fn frame(buf: &[u8], pos: usize) -> Option<(u8, &[u8], usize)> {
    let head = buf.get(pos..pos.checked_add(9)?)?;
    let len = usize::try_from(u64::from_le_bytes(head[1..9].try_into().ok()?)).ok()?;
    let end = pos.checked_add(9)?.checked_add(len)?;
    let body = buf.get(pos + 9..end)?;
    Some((head[0], body, end))
}

pub(in crate::log) fn known_opcode(opcode: u8) -> bool {
    (op::HEADER..=op::DATA_END).contains(&opcode)
}

/// What may follow a record: the end of the file, (part of) the closing magic, or the start of
/// another record of a known type (whose length may run past a cut).
pub(in crate::log) fn followed_well(buf: &[u8], next: usize) -> bool {
    let rest = &buf[next.min(buf.len())..];
    rest.is_empty()
        || (rest.len() <= mcap::MAGIC.len() && mcap::MAGIC.starts_with(rest))
        || rest.starts_with(mcap::MAGIC)
        || known_opcode(rest[0])
}

/// The record at `pos`, if it looks sound: a known type whose fields fill its body exactly, or
/// fit it and are followed by another record (an extended record from a newer writer), or a
/// private record (opcode ≥ 0x80) followed by another record.
pub(in crate::log) fn sound(buf: &[u8], pos: usize) -> Option<(u8, &[u8], usize)> {
    let (opcode, body, next) = frame(buf, pos)?;
    if opcode >= 0x80 {
        return followed_well(buf, next).then_some((opcode, body, next));
    }
    let used = fields_len(opcode, body)?;
    (used == body.len() || followed_well(buf, next)).then_some((opcode, body, next))
}

/// The next offset from `from` where a record starts again after broken framing: one that is
/// sound, fills its body exactly and is followed by another record. Top-level messages and
/// private records are not taken (too easy to match by chance).
pub(in crate::log) fn resync(buf: &[u8], from: usize) -> Option<usize> {
    (from..buf.len()).find(|&q| {
        let opcode = buf[q];
        if !known_opcode(opcode) || opcode == op::MESSAGE {
            return false;
        }
        let Some((_, body, next)) = frame(buf, q) else {
            return false;
        };
        fields_len(opcode, body) == Some(body.len()) && followed_well(buf, next)
    })
}

/// Walks the records of `buf` (which starts with the magic) and hands `visit` every schema,
/// channel, message, metadata and attachment record it can read, from the data section, from
/// intact chunks and from the summary, in file order. Never reads out of bounds, never allocates
/// from a length field more than the file size plus [`SLACK`], always ends.
pub(in crate::log) fn scan(buf: &[u8], visit: &mut dyn FnMut(Item<'_>)) -> ReadReport {
    let n = buf.len();
    let mut r = ReadReport::default();
    let mut budget = EXPANSION_FLOOR.saturating_add(MAX_EXPANSION.saturating_mul(n as u64));
    let mut pos = mcap::MAGIC.len().min(n);
    loop {
        if pos >= n {
            r.truncated = true;
            break;
        }
        let Some((opcode, body, next)) = sound(buf, pos) else {
            match resync(buf, pos + 1) {
                Some(q) => {
                    r.problem(pos, format!("broken record; {} bytes skipped", q - pos));
                    r.skipped_bytes += (q - pos) as u64;
                    pos = q;
                    continue;
                }
                None => {
                    // Nothing readable follows. A record of a known type that runs past the end
                    // (or a partial record header, or part of the closing magic) is the cut
                    // tail of an interrupted run; anything else is damage.
                    let rest = &buf[pos..];
                    let cut = (rest.len() < 9
                        && (known_opcode(rest[0]) || mcap::MAGIC.starts_with(rest)))
                        || (known_opcode(rest[0]) && frame(buf, pos).is_none());
                    if !cut {
                        r.problem(pos, format!("{} unreadable bytes at the end", rest.len()));
                        r.skipped_bytes += rest.len() as u64;
                    }
                    r.truncated = true;
                    break;
                }
            }
        };
        match opcode {
            op::CHUNK => {
                // `sound` checked the header fits.
                if let Some(c) = chunk_body(body) {
                    match chunk_records(&c, n, &mut budget) {
                        Ok(records) => {
                            r.chunks += 1;
                            let checked = c.uncompressed_crc != 0;
                            if let Err(e) = chunk_items(&records, checked, visit) {
                                r.problem(pos, e);
                            }
                        }
                        Err(e) => {
                            r.damaged_chunks += 1;
                            r.problem(pos, format!("chunk skipped: {e}"));
                        }
                    }
                }
            }
            op::SCHEMA | op::CHANNEL | op::MESSAGE | op::METADATA | op::ATTACHMENT => {
                if let Some(item) = parse_item(opcode, body) {
                    visit(item);
                }
            }
            op::FOOTER => {
                let rest = &buf[next..];
                if rest.starts_with(mcap::MAGIC) {
                    r.footer = true;
                    r.trailing_bytes = (rest.len() - mcap::MAGIC.len()) as u64;
                    if r.trailing_bytes > 0 {
                        r.problem(
                            next + mcap::MAGIC.len(),
                            format!("{} bytes after the end magic", r.trailing_bytes),
                        );
                    }
                    break;
                }
                if mcap::MAGIC.starts_with(rest) {
                    // Cut inside the closing magic.
                    r.truncated = true;
                    break;
                }
                r.problem(pos, "footer not followed by the end magic");
            }
            _ => {}
        }
        pos = next;
    }
    r
}

/// The records of a chunk, decompressed and checked against its CRC. Errors (the chunk is
/// skipped) on a CRC mismatch, undecodable data, an unknown compression, or a declared size larger
/// than what is left of this file's decompression budget.
pub(in crate::log) fn chunk_records<'a>(
    c: &ChunkBody<'a>,
    file_len: usize,
    budget: &mut u64,
) -> Result<Cow<'a, [u8]>, String> {
    let records: Cow<'a, [u8]> = match c.compression {
        "" => Cow::Borrowed(c.data),
        "zstd" | "lz4" => {
            if c.uncompressed_size > *budget {
                return Err(format!(
                    "declares {} bytes uncompressed, out of proportion to a {file_len}-byte file",
                    c.uncompressed_size
                ));
            }
            *budget -= c.uncompressed_size;
            Cow::Owned(decompress(c, file_len)?)
        }
        other => return Err(format!("unsupported compression {other:?}")),
    };
    if records.len() as u64 != c.uncompressed_size {
        return Err(format!(
            "{} bytes of records, {} declared",
            records.len(),
            c.uncompressed_size
        ));
    }
    if c.uncompressed_crc != 0 {
        let crc = crc32(&records);
        if crc != c.uncompressed_crc {
            return Err(format!(
                "CRC {crc:08x}, {:08x} recorded",
                c.uncompressed_crc
            ));
        }
    }
    Ok(records)
}

/// Decompresses one chunk with the `mcap` crate's streaming reader, fed a chunk record rebuilt
/// from the checked header, with every length it allocates for limited to the file size plus
/// [`SLACK`]. Returns the chunk's records as they were before compression.
pub(in crate::log) fn decompress(c: &ChunkBody<'_>, file_len: usize) -> Result<Vec<u8>, String> {
    let mut header = Vec::with_capacity(64 + c.compression.len());
    header.extend_from_slice(&[0u8; 16]); // message start and end times: unused here
    header.extend_from_slice(&c.uncompressed_size.to_le_bytes());
    header.extend_from_slice(&c.uncompressed_crc.to_le_bytes());
    header.extend_from_slice(&(c.compression.len() as u32).to_le_bytes());
    header.extend_from_slice(c.compression.as_bytes());
    header.extend_from_slice(&(c.data.len() as u64).to_le_bytes());
    let mut prefix = vec![op::CHUNK];
    prefix.extend_from_slice(&((header.len() + c.data.len()) as u64).to_le_bytes());
    prefix.extend_from_slice(&header);
    let mut input: [&[u8]; 2] = [&prefix, c.data];

    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_emit_chunks(false)
            .with_record_length_limit(file_len.saturating_add(SLACK)),
    );
    let mut out = Vec::new();
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| e.to_string())? {
            LinearReadEvent::ReadRequest(want) => {
                let src = if input[0].is_empty() {
                    &mut input[1]
                } else {
                    &mut input[0]
                };
                let k = want.min(src.len());
                reader.insert(k)[..k].copy_from_slice(&src[..k]);
                reader.notify_read(k);
                *src = &src[k..];
            }
            LinearReadEvent::Record { opcode, data } => {
                if (out.len() + 9 + data.len()) as u64 > c.uncompressed_size {
                    return Err("records run past the declared size".to_string());
                }
                out.push(opcode);
                out.extend_from_slice(&(data.len() as u64).to_le_bytes());
                out.extend_from_slice(data);
            }
        }
    }
    Ok(out)
}

/// Hands `visit` the schemas, channels and messages of a chunk's records. Errors when the
/// records do not tile the chunk (what came before the break is kept).
pub(in crate::log) fn chunk_items(
    records: &[u8],
    checked: bool,
    visit: &mut dyn FnMut(Item<'_>),
) -> Result<(), String> {
    let mut pos = 0;
    while pos < records.len() {
        let Some((opcode, body, next)) = frame(records, pos) else {
            return Err(format!(
                "chunk records broken at {pos} of {}",
                records.len()
            ));
        };
        if matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
            match parse_item(opcode, body) {
                Some(Item::Message { header, data, .. }) => visit(Item::Message {
                    header,
                    data,
                    checked,
                }),
                Some(item) => visit(item),
                None => return Err(format!("unreadable record in chunk at {pos}")),
            }
        }
        pos = next;
    }
    Ok(())
}

/// CRC-32 (IEEE), as MCAP uses for chunks and attachments.
pub(in crate::log) fn crc32(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut c = !0u32;
    for &b in data {
        c = TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}
