//! Reading episode logs back, complete, cut short or damaged, and rewriting them with a new label.
//!
//! # Damaged and hostile files
//!
//! Nothing in a log is trusted. [`scan`] walks the record framing itself (opcode `u8`, length
//! `u64` LE) and checks every length against the bytes that are actually there before anything
//! is allocated; the record types the metrics and [`relabel`] need are parsed here from those
//! bounded slices. The `mcap` crate only decompresses: it is handed one chunk at a time, whose
//! header was checked first, with a record length limit of the file size plus [`SLACK`], and the
//! total it may decompress per file is bounded ([`MAX_EXPANSION`]).
//!
//! A chunk whose CRC does not match, that does not decompress, or that declares a size no file of
//! this length can hold is skipped, and the scan goes on with the next record. Broken framing
//! (a length that runs past the end or does not match the record's contents) is passed over by
//! searching forward for the next offset where a record parses exactly. Schemas and channels are
//! taken from wherever they are readable, the summary section included, so the messages of the
//! chunks after a damaged one keep their channels. What remains (a panic in a dependency) is
//! caught and reported as an error for that file.
//!
//! Only regular files are read (a FIFO would block, a device may never end), and no more of one
//! than its size when opened.

use super::{
    topics, writer::schema_label, ActionRecord, ChunkRecord, EpisodeMeta, FilmRecord, Label,
    ObservationRecord, SafetyEvent, TactilePairRecord, TimingRecord, METADATA_NAME,
};
use anyhow::{anyhow, bail, Context, Result};
use mcap::records::{op, MessageHeader};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::de::DeserializeOwned;
use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::{BufWriter, Read};
use std::path::Path;

/// Everything the metrics and the plots need from one log. Each record comes with its log time
/// in ns, in file order.
#[derive(Debug, Clone, Default)]
pub struct Episode {
    pub meta: Option<EpisodeMeta>,
    /// The last `/episode/label` message in the file.
    pub label: Option<Label>,
    pub observations: Vec<(u64, ObservationRecord)>,
    pub actions: Vec<(u64, ActionRecord)>,
    pub chunks: Vec<(u64, ChunkRecord)>,
    pub films: Vec<(u64, FilmRecord)>,
    pub safety: Vec<(u64, SafetyEvent)>,
    pub timings: Vec<(u64, TimingRecord)>,
    /// `/tactile/pair`: the tactile frames the policy was given, per step (empty in older logs).
    pub tactile_pairs: Vec<(u64, TactilePairRecord)>,
    /// Every channel's topic, including those with no message read.
    pub topics: BTreeSet<String>,
    /// Messages per `foxglove.CompressedImage` topic (their data is not decoded).
    pub images: BTreeMap<String, usize>,
    /// The file ends with its footer and nothing in it was damaged: the writer finished.
    /// `false` after a crash or kill, and for a damaged file.
    pub complete: bool,
    /// What reading the file found: messages read, chunks skipped, damage.
    pub report: ReadReport,
}

/// How reading one log went, besides the records themselves.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadReport {
    /// Messages read whose channel is known.
    pub messages: u64,
    /// Messages read whose channel record was lost with a damaged part of the file. They are not
    /// in the [`Episode`]; [`relabel`] keeps them, on a placeholder channel.
    pub orphan_messages: u64,
    /// Chunks read whole.
    pub chunks: u64,
    /// Chunks skipped: CRC mismatch, undecodable data, unknown compression, or a declared size
    /// out of all proportion to the file.
    pub damaged_chunks: u64,
    /// Bytes passed over to find the next record after broken framing.
    pub skipped_bytes: u64,
    /// The file ends inside a record or without its footer and closing magic (an interrupted
    /// run; not counted as damage).
    pub truncated: bool,
    /// The footer record and the closing magic were read.
    pub footer: bool,
    /// Bytes after the closing magic.
    pub trailing_bytes: u64,
    /// How many problems were found, and the first few of them with their byte offsets.
    pub problem_count: u64,
    pub problems: Vec<String>,
}

impl ReadReport {
    /// Something in the file was damaged (a cut tail alone is not damage).
    pub fn damaged(&self) -> bool {
        self.problem_count > 0 || self.orphan_messages > 0
    }

    /// One line for the user: what was lost and the first problem.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if self.damaged_chunks > 0 {
            parts.push(format!("{} damaged chunk(s) skipped", self.damaged_chunks));
        }
        if self.skipped_bytes > 0 {
            parts.push(format!(
                "{} bytes of broken records skipped",
                self.skipped_bytes
            ));
        }
        if self.orphan_messages > 0 {
            parts.push(format!(
                "{} message(s) whose channel record was lost",
                self.orphan_messages
            ));
        }
        if self.trailing_bytes > 0 {
            parts.push(format!("{} bytes after the end", self.trailing_bytes));
        }
        if self.truncated {
            parts.push("no footer (cut short)".to_string());
        }
        let mut s = if parts.is_empty() {
            "no damage found".to_string()
        } else {
            parts.join(", ")
        };
        if let Some(p) = self.problems.first() {
            s.push_str(&format!("; first: {p}"));
        }
        s
    }

    fn problem(&mut self, offset: usize, what: impl std::fmt::Display) {
        self.problem_count += 1;
        if self.problems.len() < 8 {
            self.problems.push(format!("offset {offset}: {what}"));
        }
    }
}

/// Reads a log by scanning its records in order, which works with or without the summary and
/// footer: a file cut short (crash, `kill -9`, full disk) yields every record before the cut,
/// with [`Episode::complete`] `false`, and a damaged file yields every chunk that is intact (see
/// the module documentation). Errors when the file is not a regular file, not MCAP, or a message
/// in an intact chunk does not parse; the error names the file.
pub fn read_episode(path: &Path) -> Result<Episode> {
    guarded(path, || {
        let buf = read_log_file(path)?;
        episode_from_bytes(path, &buf)
    })
}

fn episode_from_bytes(path: &Path, buf: &[u8]) -> Result<Episode> {
    check_magic(path, buf)?;
    let mut defs = Defs::default();
    let (ep, late_channels) = collect_episode(path, buf, &mut defs, true)?;
    if !late_channels {
        return Ok(ep);
    }
    // Some messages came before the only readable record of their channel (its own chunk was
    // damaged; the summary repeats it): read again knowing every channel.
    Ok(collect_episode(path, buf, &mut defs, false)?.0)
}

/// One pass over the file. With `learn`, schemas and channels are added to `defs` as they come;
/// without, `defs` is taken as complete. Also returns whether a message's channel was unknown at
/// the time but defined later.
fn collect_episode(
    path: &Path,
    buf: &[u8],
    defs: &mut Defs,
    learn: bool,
) -> Result<(Episode, bool)> {
    let mut ep = Episode::default();
    let mut meta_from_record: Option<EpisodeMeta> = None;
    let mut unknown_channels = BTreeSet::new();
    let mut messages = 0u64;
    let mut orphans = 0u64;
    let mut unreadable = 0u64;
    let mut failure: Option<anyhow::Error> = None;
    let mut report = scan(buf, &mut |item| {
        if failure.is_some() {
            return;
        }
        match item {
            Item::Schema { .. } | Item::Channel { .. } if learn => defs.learn(&item),
            Item::Metadata { name, metadata } if name == METADATA_NAME => {
                meta_from_record = Some(EpisodeMeta::from_metadata_map(&metadata));
            }
            Item::Message {
                header,
                data,
                checked,
            } => {
                if !defs.accepts(header.channel_id, data, checked) {
                    unreadable += 1;
                    return;
                }
                let Some(ch) = defs.channels.get(&header.channel_id) else {
                    orphans += 1;
                    unknown_channels.insert(header.channel_id);
                    return;
                };
                let t = header.log_time;
                match take_message(&mut ep, defs.schema_name(ch), &ch.topic, data, t) {
                    Ok(()) => messages += 1,
                    // Nothing vouches for a message outside a checked chunk: skip it.
                    Err(_) if !checked => unreadable += 1,
                    Err(e) => {
                        failure = Some(e.context(format!(
                            "{}: message on {} at {t} ns",
                            path.display(),
                            ch.topic
                        )))
                    }
                }
            }
            _ => {}
        }
    });
    if let Some(e) = failure {
        return Err(e);
    }
    if unreadable > 0 {
        report.problem_count += unreadable;
        report.problems.push(format!(
            "{unreadable} unreadable message(s) outside CRC-checked chunks skipped"
        ));
    }
    let late = unknown_channels
        .iter()
        .any(|id| defs.channels.contains_key(id));
    if ep.meta.is_none() {
        ep.meta = meta_from_record;
    }
    ep.topics = defs.channels.values().map(|c| c.topic.clone()).collect();
    ep.report = ReadReport {
        messages,
        orphan_messages: orphans,
        ..report
    };
    ep.complete = ep.report.footer && !ep.report.truncated && !ep.report.damaged();
    Ok((ep, late))
}

fn take_message(ep: &mut Episode, schema: &str, topic: &str, data: &[u8], t: u64) -> Result<()> {
    if schema == "foxglove.CompressedImage" {
        *ep.images.entry(topic.to_string()).or_insert(0) += 1;
        return Ok(());
    }
    match topic {
        topics::EPISODE => ep.meta = Some(parse(data)?),
        topics::LABEL => ep.label = Some(parse(data)?),
        topics::OBSERVATION => ep.observations.push((t, parse(data)?)),
        topics::ACTION => ep.actions.push((t, parse(data)?)),
        topics::CHUNK => ep.chunks.push((t, parse(data)?)),
        topics::FILM => ep.films.push((t, parse(data)?)),
        topics::SAFETY => ep.safety.push((t, parse(data)?)),
        topics::TIMING => ep.timings.push((t, parse(data)?)),
        topics::TACTILE_PAIR => ep.tactile_pairs.push((t, parse(data)?)),
        // Derived views and anything added later: not needed here.
        _ => {}
    }
    Ok(())
}

fn is_json(data: &[u8]) -> bool {
    serde_json::from_slice::<serde::de::IgnoredAny>(data).is_ok()
}

fn parse<T: DeserializeOwned>(data: &[u8]) -> Result<T> {
    Ok(serde_json::from_slice(data)?)
}

/// Runs `f`, turning a panic into an error that names `path`: the last line of defence against
/// a dependency that panics on some input the checks here let through.
pub(super) fn guarded<T>(path: &Path, f: impl FnOnce() -> Result<T>) -> Result<T> {
    crate::guard::untrusted(&path.display(), f)
}

pub(super) fn check_magic(path: &Path, buf: &[u8]) -> Result<()> {
    if !buf.starts_with(mcap::MAGIC) {
        bail!(
            "{}: not an MCAP file (missing magic; {} bytes)",
            path.display(),
            buf.len()
        );
    }
    Ok(())
}

/// Reads a log whole. Refuses anything but a regular file, checked before opening (opening a
/// FIFO blocks until a writer comes) and again on the open handle, and reads no more than the
/// file's size when opened, so a file that keeps growing cannot make the read endless.
pub(crate) fn read_log_file(path: &Path) -> Result<Vec<u8>> {
    let what = || format!("reading {}", path.display());
    let md = std::fs::metadata(path).with_context(what)?;
    if !md.is_file() {
        bail!(
            "{}: not a regular file ({})",
            path.display(),
            file_kind(&md)
        );
    }
    let mut opts = std::fs::OpenOptions::new();
    opts.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        // In case the path was swapped for a FIFO since the check: do not wait for a writer.
        opts.custom_flags(libc::O_NONBLOCK);
    }
    let file = opts.open(path).with_context(what)?;
    let md = file.metadata().with_context(what)?;
    if !md.is_file() {
        bail!(
            "{}: not a regular file ({})",
            path.display(),
            file_kind(&md)
        );
    }
    let len = usize::try_from(md.len()).ok().with_context(|| {
        format!(
            "{}: {} bytes is too large to read",
            path.display(),
            md.len()
        )
    })?;
    let mut buf = Vec::new();
    buf.try_reserve_exact(len)
        .map_err(|_| anyhow!("{}: {len} bytes is too large to read", path.display()))?;
    file.take(len as u64)
        .read_to_end(&mut buf)
        .with_context(what)?;
    Ok(buf)
}

fn file_kind(md: &std::fs::Metadata) -> &'static str {
    let t = md.file_type();
    if t.is_dir() {
        return "a directory";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    "not a plain file"
}

/// Rewrites `path` with every schema, channel, message, metadata and attachment record that can
/// be read from it plus a new `/episode/label` message, which the reader then takes as the label
/// (the latest wins). The label's log time is the last message's, so it does not stretch the
/// timeline.
///
/// Messages whose channel record was lost with a damaged chunk are kept on a placeholder
/// channel `/recovered/channel-<id>` rather than dropped; messages outside CRC-checked chunks
/// that are not the JSON their channel declares are dropped as damage. The new file is written
/// next to the old one, synced, read back and checked to hold every message copied plus the
/// label, and only then renamed over the original; any failure leaves the original as it was. A
/// log without a footer, or a damaged one, comes out complete, holding what could be read.
pub fn relabel(path: &Path, label: &Label) -> Result<()> {
    // The temporary file goes next to the log itself, not next to a symlink to it.
    let target =
        std::fs::canonicalize(path).with_context(|| format!("reading {}", path.display()))?;
    let tmp = crate::files::temp_for(&target);
    let result = guarded(path, || relabel_to(path, &target, &tmp, label));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Per channel id: what [`relabel`] needs to know about its messages.
#[derive(Default)]
struct ChannelUse {
    count: u64,
    max_sequence: Option<u32>,
}

fn relabel_to(path: &Path, target: &Path, tmp: &Path, label: &Label) -> Result<()> {
    let buf = read_log_file(path)?;
    check_magic(path, &buf)?;
    // First every schema and channel, wherever it is readable; then the copy.
    let mut defs = Defs::default();
    scan(&buf, &mut |item| defs.learn(&item));
    let written = write_relabelled(&buf, &defs, label, tmp)
        .with_context(|| format!("{}: writing {}", path.display(), tmp.display()))?;
    verify_rewrite(tmp, written).with_context(|| {
        format!(
            "{}: the rewritten log did not read back whole; the original is kept",
            path.display()
        )
    })?;
    if let Ok(md) = std::fs::metadata(target) {
        let _ = std::fs::set_permissions(tmp, md.permissions());
    }
    crate::files::commit_temp(tmp, target)
        .with_context(|| format!("renaming {} to {}", tmp.display(), target.display()))
}

/// Writes the new log to `tmp` (synced) and returns how many messages it holds, the label's
/// included.
fn write_relabelled(buf: &[u8], defs: &Defs, label: &Label, tmp: &Path) -> Result<u64> {
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(tmp)
        .with_context(|| format!("creating {}", tmp.display()))?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .library(concat!("tacfilm ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(file))?;

    let mut schema_ids: Vec<&u16> = defs.schemas.keys().collect();
    schema_ids.sort();
    for id in schema_ids {
        let s = &defs.schemas[id];
        w.add_schema_with_id(*id, &s.name, &s.encoding, &s.data)?;
    }
    let mut used: BTreeSet<u16> = BTreeSet::new();
    let mut label_channel: Option<u16> = None;
    for (&id, c) in &defs.channels {
        let schema_id = if defs.schemas.contains_key(&c.schema_id) {
            c.schema_id
        } else {
            0
        };
        w.add_channel_with_id(id, schema_id, &c.topic, &c.encoding, &c.metadata)?;
        used.insert(id);
        if label_channel.is_none() && c.topic == topics::LABEL && c.encoding == "json" {
            label_channel = Some(id);
        }
    }

    let mut uses: BTreeMap<u16, ChannelUse> = BTreeMap::new();
    let mut last_time = 0u64;
    let mut failure: Option<anyhow::Error> = None;
    scan(buf, &mut |item| {
        if failure.is_some() {
            return;
        }
        let r = match item {
            Item::Message {
                header,
                data,
                checked,
            } => {
                if !defs.accepts(header.channel_id, data, checked) {
                    return;
                }
                let id = header.channel_id;
                if used.insert(id) {
                    // Its channel record was lost: keep the messages on a placeholder.
                    let mut metadata = BTreeMap::new();
                    metadata.insert(
                        "tacfilm.recovered".to_string(),
                        format!(
                            "channel {id}: its channel record was in a damaged part of the log"
                        ),
                    );
                    let encoding = if is_json(data) { "json" } else { "" };
                    let topic = format!("/recovered/channel-{id}");
                    if let Err(e) = w.add_channel_with_id(id, 0, &topic, encoding, &metadata) {
                        failure = Some(e.into());
                        return;
                    }
                }
                let u = uses.entry(id).or_default();
                u.count += 1;
                u.max_sequence = Some(
                    u.max_sequence
                        .map_or(header.sequence, |s| s.max(header.sequence)),
                );
                last_time = last_time.max(header.log_time);
                w.write_to_known_channel(&header, data)
            }
            Item::Metadata { name, metadata } => w.write_metadata(&mcap::records::Metadata {
                name: name.to_string(),
                metadata,
            }),
            Item::Attachment {
                log_time,
                create_time,
                name,
                media_type,
                data,
            } => w.attach(&mcap::Attachment {
                log_time,
                create_time,
                name: name.to_string(),
                media_type: media_type.to_string(),
                data: Cow::Borrowed(data),
            }),
            _ => Ok(()),
        };
        if let Err(e) = r {
            failure = Some(e.into());
        }
    });
    if let Some(e) = failure {
        return Err(e);
    }

    let channel = match label_channel {
        Some(id) => id,
        None => {
            let schema_id = w.add_schema(
                "tacfilm.Label",
                "jsonschema",
                &serde_json::to_vec(&schema_label())?,
            )?;
            let id = (0..=u16::MAX)
                .find(|i| !used.contains(i))
                .context("no free channel id")?;
            w.add_channel_with_id(id, schema_id, topics::LABEL, "json", &BTreeMap::new())?
        }
    };
    let header = MessageHeader {
        channel_id: channel,
        sequence: uses
            .get(&channel)
            .and_then(|u| u.max_sequence)
            .map_or(0, |s| s.wrapping_add(1)),
        log_time: last_time,
        publish_time: last_time,
    };
    w.write_to_known_channel(&header, &serde_json::to_vec(label)?)?;
    w.finish()?;
    let file = w.into_inner().into_inner().map_err(|e| e.into_error())?;
    file.sync_all()?;
    Ok(uses.values().map(|u| u.count).sum::<u64>() + 1)
}

/// Reads the rewritten file back: it must be undamaged, complete, and hold `expected` messages,
/// each on a known channel.
fn verify_rewrite(tmp: &Path, expected: u64) -> Result<()> {
    let buf = read_log_file(tmp)?;
    check_magic(tmp, &buf)?;
    let mut defs = Defs::default();
    let (mut known, mut unknown) = (0u64, 0u64);
    let report = scan(&buf, &mut |item| match item {
        Item::Schema { .. } | Item::Channel { .. } => defs.learn(&item),
        Item::Message { header, .. } => {
            if defs.channels.contains_key(&header.channel_id) {
                known += 1;
            } else {
                unknown += 1;
            }
        }
        _ => {}
    });
    if !report.footer || report.truncated || report.damaged() || unknown > 0 || known != expected {
        bail!(
            "{known} of {expected} messages read back ({unknown} without a channel; {})",
            report.describe()
        );
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Schemas and channels, from wherever in the file they could be read.

struct SchemaDef {
    name: String,
    encoding: String,
    data: Vec<u8>,
}

pub(super) struct ChannelDef {
    schema_id: u16,
    pub(super) topic: String,
    encoding: String,
    metadata: BTreeMap<String, String>,
}

#[derive(Default)]
pub(super) struct Defs {
    schemas: HashMap<u16, SchemaDef>,
    pub(super) channels: BTreeMap<u16, ChannelDef>,
}

impl Defs {
    /// The first readable record for an id wins (the data section comes before the summary).
    pub(super) fn learn(&mut self, item: &Item<'_>) {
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
    fn accepts(&self, channel_id: u16, data: &[u8], checked: bool) -> bool {
        checked
            || match self.channels.get(&channel_id) {
                Some(c) if c.encoding != "json" => true,
                _ => is_json(data),
            }
    }

    /// Whether the schema `c` names has been read (schema 0 means none, and is known).
    pub(super) fn schema_known(&self, c: &ChannelDef) -> bool {
        c.schema_id == 0 || self.schemas.contains_key(&c.schema_id)
    }

    pub(super) fn schema_name(&self, c: &ChannelDef) -> &str {
        self.schemas
            .get(&c.schema_id)
            .map_or("", |s| s.name.as_str())
    }
}

// ---------------------------------------------------------------------------------------------
// The bounded scan.

/// Slack over the file size for the largest record the decompressor may buffer.
const SLACK: usize = 1 << 20;
/// Decompressed bytes a scan allows per byte of file, on top of [`EXPANSION_FLOOR`]: far above
/// what the JSON logs compress to, far below what a decompression bomb asks for.
const MAX_EXPANSION: u64 = 256;
const EXPANSION_FLOOR: u64 = 256 << 20;

/// A record the readers use, borrowed from the file or from a decompressed chunk.
pub(super) enum Item<'a> {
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
struct Cur<'a>(&'a [u8]);

impl<'a> Cur<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if n > self.0.len() {
            return None;
        }
        let (head, tail) = self.0.split_at(n);
        self.0 = tail;
        Some(head)
    }
    fn arr<const N: usize>(&mut self) -> Option<[u8; N]> {
        self.take(N)?.try_into().ok()
    }
    fn u8(&mut self) -> Option<u8> {
        Some(self.arr::<1>()?[0])
    }
    fn u16(&mut self) -> Option<u16> {
        Some(u16::from_le_bytes(self.arr()?))
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.arr()?))
    }
    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.arr()?))
    }
    /// `u32` length, then that many bytes.
    fn bytes32(&mut self) -> Option<&'a [u8]> {
        let n = self.u32()? as usize;
        self.take(n)
    }
    /// `u64` length, then that many bytes.
    fn bytes64(&mut self) -> Option<&'a [u8]> {
        let n = usize::try_from(self.u64()?).ok()?;
        self.take(n)
    }
    fn str(&mut self) -> Option<&'a str> {
        std::str::from_utf8(self.bytes32()?).ok()
    }
    /// A `u32` byte length, then that many bytes holding fixed-size entries.
    fn table(&mut self, entry: usize) -> Option<()> {
        (self.bytes32()?.len() % entry == 0).then_some(())
    }
    fn map(&mut self) -> Option<BTreeMap<String, String>> {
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
struct ChunkBody<'a> {
    uncompressed_size: u64,
    uncompressed_crc: u32,
    compression: &'a str,
    data: &'a [u8],
    /// Bytes after the compressed records (none in files this crate writes).
    padding: usize,
}

fn chunk_body(body: &[u8]) -> Option<ChunkBody<'_>> {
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
fn parse_item(opcode: u8, body: &[u8]) -> Option<Item<'_>> {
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
fn fields_len(opcode: u8, body: &[u8]) -> Option<usize> {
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
fn frame(buf: &[u8], pos: usize) -> Option<(u8, &[u8], usize)> {
    let head = buf.get(pos..pos.checked_add(9)?)?;
    let len = usize::try_from(u64::from_le_bytes(head[1..9].try_into().ok()?)).ok()?;
    let end = pos.checked_add(9)?.checked_add(len)?;
    let body = buf.get(pos + 9..end)?;
    Some((head[0], body, end))
}

fn known_opcode(opcode: u8) -> bool {
    (op::HEADER..=op::DATA_END).contains(&opcode)
}

/// What may follow a record: the end of the file, (part of) the closing magic, or the start of
/// another record of a known type (whose length may run past a cut).
fn followed_well(buf: &[u8], next: usize) -> bool {
    let rest = &buf[next.min(buf.len())..];
    rest.is_empty()
        || (rest.len() <= mcap::MAGIC.len() && mcap::MAGIC.starts_with(rest))
        || rest.starts_with(mcap::MAGIC)
        || known_opcode(rest[0])
}

/// The record at `pos`, if it looks sound: a known type whose fields fill its body exactly, or
/// fit it and are followed by another record (an extended record from a newer writer), or a
/// private record (opcode ≥ 0x80) followed by another record.
fn sound(buf: &[u8], pos: usize) -> Option<(u8, &[u8], usize)> {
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
fn resync(buf: &[u8], from: usize) -> Option<usize> {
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
pub(super) fn scan(buf: &[u8], visit: &mut dyn FnMut(Item<'_>)) -> ReadReport {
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
fn chunk_records<'a>(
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
fn decompress(c: &ChunkBody<'_>, file_len: usize) -> Result<Vec<u8>, String> {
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
fn chunk_items(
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
fn crc32(data: &[u8]) -> u32 {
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

#[cfg(test)]
mod tests {
    use super::super::{EpisodeLog, FilmNorm};
    use super::*;
    use mcap::read::{ChunkFlattener, Options};
    use mcap::records::Record;
    use std::path::PathBuf;

    struct TempDir(PathBuf);
    impl TempDir {
        fn new(name: &str) -> Self {
            let p = std::env::temp_dir().join(format!("tacfilm-log-{name}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&p);
            std::fs::create_dir_all(&p).unwrap();
            TempDir(p)
        }
    }
    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    /// Equal up to a few ULP in every number. The file holds the shortest exact decimal of each
    /// f64, but serde_json parses floats best-effort (within an ULP or so) unless its
    /// `float_roundtrip` feature is on.
    fn assert_close<T: serde::Serialize + std::fmt::Debug>(a: &T, b: &T) {
        fn walk(a: &serde_json::Value, b: &serde_json::Value) -> bool {
            use serde_json::Value::*;
            match (a, b) {
                (Number(x), Number(y)) => {
                    let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                    x == y || (x - y).abs() <= 4.0 * f64::EPSILON * x.abs().max(y.abs())
                }
                (Array(x), Array(y)) => {
                    x.len() == y.len() && x.iter().zip(y).all(|(x, y)| walk(x, y))
                }
                (Object(x), Object(y)) => {
                    x.len() == y.len()
                        && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| walk(v, w)))
                }
                _ => a == b,
            }
        }
        let (va, vb) = (
            serde_json::to_value(a).unwrap(),
            serde_json::to_value(b).unwrap(),
        );
        assert!(walk(&va, &vb), "{a:?}\n!=\n{b:?}");
    }

    const T0: u64 = 1_700_000_000_000_000_000;
    const STEP_NS: u64 = 100_000_000; // 10 Hz

    fn meta() -> EpisodeMeta {
        let mut extra = BTreeMap::new();
        extra.insert("operator".into(), "kb".into());
        EpisodeMeta {
            task: "circle-peg-3mm".into(),
            method: "tacfilm".into(),
            prompt: "insert the circle peg".into(),
            checkpoint: "ckpt/tacfilm-80k".into(),
            checkpoint_hash: "sha256:00ff".into(),
            robot: "panda@172.16.0.2".into(),
            hz: 10.0,
            started_unix_ns: T0,
            extra,
        }
    }

    fn obs(step: u64) -> ObservationRecord {
        let s = step as f64;
        let mut ee = [0.0; 16];
        // 180° about x: the gripper pointing down.
        ee[0] = 1.0;
        ee[5] = -1.0;
        ee[10] = -1.0;
        ee[12] = 0.4;
        ee[13] = 0.01 * s;
        ee[14] = 0.3;
        ee[15] = 1.0;
        ObservationRecord {
            step,
            q: std::array::from_fn(|i| 0.1 * i as f64 + 0.001 * s),
            dq: [0.01; 7],
            ee_pose: ee,
            wrench: [3.0, 4.0, 0.1 * s, 0.1, 0.2, 0.3],
            gripper_width: 0.02,
            gripper_closed: true,
        }
    }

    fn action(step: u64) -> ActionRecord {
        ActionRecord {
            step,
            chunk: step / 8,
            index_in_chunk: (step % 8) as u32,
            action: vec![0.001, -0.002, 0.0, 0.0, 0.0, 0.01, 1.0],
            target_pose: obs(step).ee_pose,
            gripper: 1.0,
            held: step == 3,
        }
    }

    /// Writes `steps` control steps at 10 Hz with every topic; returns the log.
    fn write_steps(log: &mut EpisodeLog, steps: std::ops::Range<u64>) {
        for step in steps {
            let t = T0 + step * STEP_NS;
            log.observation(t, &obs(step)).unwrap();
            if step % 8 == 0 {
                log.chunk(
                    t,
                    &ChunkRecord {
                        chunk: step / 8,
                        step,
                        normalized: vec![vec![0.5, -0.5]; 8],
                        actions: vec![vec![0.001, 0.002]; 8],
                        inference_ms: 72.9,
                    },
                )
                .unwrap();
                log.film(
                    t,
                    &FilmRecord {
                        chunk: step / 8,
                        towers: vec![
                            vec![FilmNorm {
                                block: 0,
                                gamma_l2: 1.5,
                                beta_l2: 0.25,
                            }],
                            vec![FilmNorm {
                                block: 0,
                                gamma_l2: 2.5,
                                beta_l2: 0.5,
                            }],
                        ],
                    },
                )
                .unwrap();
            }
            log.action(t, &action(step)).unwrap();
            log.timing(
                t,
                &TimingRecord {
                    step,
                    period_ms: 100.0,
                    obs_to_cmd_ms: 3.5,
                    inference_ms: (step % 8 == 0).then_some(72.9),
                    missed_ticks: 0,
                },
            )
            .unwrap();
            log.image(
                "/camera/third_person",
                t,
                "camera",
                "jpeg",
                &[0xff, 0xd8, step as u8, 0xff, 0xd9],
            )
            .unwrap();
            log.image(
                "/digit",
                t,
                "digit",
                "png",
                &[0x89, b'P', b'N', b'G', step as u8],
            )
            .unwrap();
        }
    }

    #[test]
    fn round_trip_every_topic() {
        let dir = TempDir::new("roundtrip");
        let path = dir.0.join("ep.mcap");
        let mut log = EpisodeLog::create(&path, &meta()).unwrap();
        write_steps(&mut log, 0..20);
        log.safety(
            T0 + 3 * STEP_NS,
            &SafetyEvent {
                step: 3,
                kind: "hold".into(),
                reason: "force 31 N > 30 N".into(),
            },
        )
        .unwrap();
        let label = Label {
            success: true,
            direct: false,
            note: "recovered once".into(),
        };
        log.label(T0 + 20 * STEP_NS, &label).unwrap();
        log.finish().unwrap();

        let ep = read_episode(&path).unwrap();
        assert!(ep.complete);
        assert_eq!(ep.meta.as_ref(), Some(&meta()));
        assert_eq!(ep.label.as_ref(), Some(&label));
        assert_eq!(ep.observations.len(), 20);
        for (i, (t, o)) in ep.observations.iter().enumerate() {
            assert_eq!(*t, T0 + i as u64 * STEP_NS);
            assert_close(o, &obs(i as u64));
        }
        assert_eq!(ep.actions.len(), 20);
        for (i, (_, a)) in ep.actions.iter().enumerate() {
            assert_close(a, &action(i as u64));
        }
        assert_eq!(ep.chunks.len(), 3);
        assert_eq!(ep.chunks[1].1.step, 8);
        assert_eq!(ep.films.len(), 3);
        assert_eq!(ep.films[2].1.towers[1][0].gamma_l2, 2.5);
        assert_eq!(ep.timings.len(), 20);
        assert_eq!(ep.timings[8].1.inference_ms, Some(72.9));
        assert_eq!(ep.timings[9].1.inference_ms, None);
        assert_eq!(ep.safety.len(), 1);
        assert_eq!(ep.safety[0].1.kind, "hold");
        assert_eq!(ep.images.get("/camera/third_person"), Some(&20));
        assert_eq!(ep.images.get("/digit"), Some(&20));
        let want: BTreeSet<String> = [
            "/episode",
            "/observation",
            "/joint_states",
            "/ee_pose",
            "/wrench",
            "/action",
            "/chunk",
            "/film",
            "/timing",
            "/safety",
            "/episode/label",
            "/camera/third_person",
            "/digit",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        assert_eq!(ep.topics, want);

        // What other tools see: schema names, encodings, the metadata record, the derived
        // Foxglove messages.
        let buf = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&buf).unwrap().expect("summary");
        let schema_of = |topic: &str| {
            let c = summary
                .channels
                .values()
                .find(|c| c.topic == topic)
                .unwrap();
            assert_eq!(c.message_encoding, "json");
            let s = c.schema.as_ref().unwrap();
            assert_eq!(s.encoding, "jsonschema");
            s.name.clone()
        };
        assert_eq!(
            schema_of("/camera/third_person"),
            "foxglove.CompressedImage"
        );
        assert_eq!(schema_of("/digit"), "foxglove.CompressedImage");
        assert_eq!(schema_of("/ee_pose"), "foxglove.PoseInFrame");
        assert_eq!(schema_of("/joint_states"), "foxglove.JointStates");
        assert_eq!(schema_of("/observation"), "tacfilm.Observation");
        assert_eq!(
            summary
                .chunk_indexes
                .first()
                .map(|c| c.compression.as_str()),
            Some("zstd")
        );
        let md = &summary.metadata_indexes;
        assert_eq!(md.len(), 1);
        assert_eq!(md[0].name, "episode");
        let rec = mcap::read::metadata(&buf, &md[0]).unwrap();
        assert_eq!(
            rec.metadata.get("task").map(String::as_str),
            Some("circle-peg-3mm")
        );
        assert_eq!(
            rec.metadata.get("extra.operator").map(String::as_str),
            Some("kb")
        );

        let mut seen_image = false;
        let mut seen_pose = false;
        let mut seen_joints = false;
        let mut seen_wrench = false;
        for m in mcap::MessageStream::new(&buf).unwrap() {
            let m = m.unwrap();
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            match m.channel.topic.as_str() {
                "/digit" if !seen_image => {
                    use base64::Engine as _;
                    let bytes = base64::engine::general_purpose::STANDARD
                        .decode(v["data"].as_str().unwrap())
                        .unwrap();
                    assert_eq!(bytes, vec![0x89, b'P', b'N', b'G', 0]);
                    assert_eq!(v["format"], "png");
                    assert_eq!(v["frame_id"], "digit");
                    assert_eq!(v["timestamp"]["sec"], T0 / 1_000_000_000);
                    seen_image = true;
                }
                "/ee_pose" if !seen_pose => {
                    assert_eq!(v["frame_id"], "base");
                    assert_eq!(v["pose"]["position"]["x"], 0.4);
                    assert_eq!(v["pose"]["orientation"]["x"], 1.0);
                    assert_eq!(v["pose"]["orientation"]["w"], 0.0);
                    seen_pose = true;
                }
                "/joint_states" if !seen_joints => {
                    let j = v["joints"].as_array().unwrap();
                    assert_eq!(j.len(), 9);
                    assert_eq!(j[0]["name"], "panda_joint1");
                    assert!((j[6]["position"].as_f64().unwrap() - 0.6).abs() < 1e-12);
                    assert_eq!(j[8]["name"], "panda_finger_joint2");
                    assert_eq!(j[8]["position"], 0.01);
                    seen_joints = true;
                }
                "/wrench" if !seen_wrench => {
                    assert_eq!(v["magnitude"], 5.0);
                    assert_eq!(v["torque"][2], 0.3);
                    seen_wrench = true;
                }
                _ => {}
            }
        }
        assert!(seen_image && seen_pose && seen_joints && seen_wrench);
    }

    #[test]
    fn killed_writer_loses_at_most_the_last_second() {
        let dir = TempDir::new("killed");
        let path = dir.0.join("ep.mcap");
        let mut log = EpisodeLog::create(&path, &meta()).unwrap();
        write_steps(&mut log, 0..50); // 5 s at 10 Hz
                                      // What a kill -9 now would leave: the bytes up to the last flush.
        let at_kill = std::fs::read(&path).unwrap();
        log.finish().unwrap();
        let full = std::fs::read(&path).unwrap();
        // The writer only appends, so the killed file is a prefix of the finished one, and
        // the next bytes it would have written are those that follow.
        assert!(full.starts_with(&at_kill));
        assert!(full.len() > at_kill.len() + 100);

        let last_t = T0 + 49 * STEP_NS;
        for extra in [0usize, 1, 17, 100] {
            let cut = &full[..at_kill.len() + extra];
            let p = dir.0.join(format!("cut{extra}.mcap"));
            std::fs::write(&p, cut).unwrap();
            let ep = read_episode(&p).unwrap();
            assert!(!ep.complete);
            assert_eq!(ep.meta.as_ref(), Some(&meta()));
            assert!(ep.label.is_none());
            // Every observation, action and timing older than a second before the kill is there,
            // in order and intact.
            let n_obs = ep.observations.len() as u64;
            // Flushes at t = 1, 2, 3, 4 s: steps 0..=40 are on disk, 41..=49 were pending.
            assert!((40..=50).contains(&n_obs), "{n_obs} observations kept");
            for (i, (t, o)) in ep.observations.iter().enumerate() {
                assert_eq!(*t, T0 + i as u64 * STEP_NS);
                assert_close(o, &obs(i as u64));
            }
            for (name, times) in [
                (
                    "observation",
                    ep.observations.iter().map(|x| x.0).collect::<Vec<_>>(),
                ),
                ("action", ep.actions.iter().map(|x| x.0).collect()),
                ("timing", ep.timings.iter().map(|x| x.0).collect()),
            ] {
                let kept_until = times.last().copied().unwrap_or(0);
                assert!(
                    kept_until + FLUSH_NS >= last_t,
                    "{name}: last kept at {} s, killed at {} s",
                    (kept_until.saturating_sub(T0)) as f64 * 1e-9,
                    (last_t - T0) as f64 * 1e-9
                );
            }
            let n_img = ep.images.get("/digit").copied().unwrap_or(0) as u64;
            assert!(n_img + 10 >= 50, "{n_img} images kept");
        }

        // Any cut at all reads without error and keeps a prefix that grows with the cut.
        let mut last_count = 0;
        let step = (full.len() / 300).max(1);
        for len in (mcap::MAGIC.len()..full.len())
            .step_by(step)
            .chain([full.len() - 1])
        {
            let p = dir.0.join("any.mcap");
            std::fs::write(&p, &full[..len]).unwrap();
            let ep = read_episode(&p).unwrap_or_else(|e| panic!("cut at {len}: {e:#}"));
            assert!(!ep.complete, "cut at {len}");
            assert!(ep.observations.len() >= last_count, "cut at {len}");
            last_count = ep.observations.len();
        }
        assert_eq!(last_count, 50);
        std::fs::write(dir.0.join("empty.mcap"), b"").unwrap();
        assert!(read_episode(&dir.0.join("empty.mcap")).is_err());
    }

    const FLUSH_NS: u64 = super::super::writer::FLUSH_INTERVAL_NS;

    #[test]
    fn relabel_adds_the_latest_label() {
        let dir = TempDir::new("relabel");
        let path = dir.0.join("ep.mcap");
        let mut log = EpisodeLog::create(&path, &meta()).unwrap();
        write_steps(&mut log, 0..12);
        log.label(
            T0 + 12 * STEP_NS,
            &Label {
                success: false,
                direct: false,
                note: "typo".into(),
            },
        )
        .unwrap();
        log.finish().unwrap();
        let before = read_episode(&path).unwrap();

        let fixed = Label {
            success: true,
            direct: true,
            note: "first try".into(),
        };
        relabel(&path, &fixed).unwrap();
        let after = read_episode(&path).unwrap();
        assert!(after.complete);
        assert_eq!(after.label.as_ref(), Some(&fixed));
        assert_eq!(after.meta, before.meta);
        assert_eq!(after.observations, before.observations);
        assert_eq!(after.actions, before.actions);
        assert_eq!(after.chunks, before.chunks);
        assert_eq!(after.films, before.films);
        assert_eq!(after.timings, before.timings);
        assert_eq!(after.images, before.images);
        assert_eq!(after.topics, before.topics);
        // Both labels are kept, in order; the metadata record survives.
        let buf = std::fs::read(&path).unwrap();
        let labels: Vec<(u64, u32, Label)> = mcap::MessageStream::new(&buf)
            .unwrap()
            .map(|m| m.unwrap())
            .filter(|m| m.channel.topic == topics::LABEL)
            .map(|m| {
                (
                    m.log_time,
                    m.sequence,
                    serde_json::from_slice(&m.data).unwrap(),
                )
            })
            .collect();
        assert_eq!(labels.len(), 2);
        assert!(!labels[0].2.success);
        assert_eq!(labels[1], (T0 + 12 * STEP_NS, 1, fixed.clone()));
        let summary = mcap::Summary::read(&buf).unwrap().unwrap();
        assert_eq!(summary.metadata_indexes.len(), 1);
        // No temp file left behind.
        assert_eq!(std::fs::read_dir(&dir.0).unwrap().count(), 1);

        // A log that never got a label (and lost its footer) gets a label channel and comes
        // out complete.
        let p2 = dir.0.join("killed.mcap");
        let mut log = EpisodeLog::create(&p2, &meta()).unwrap();
        write_steps(&mut log, 0..25);
        let at_kill = std::fs::read(&p2).unwrap();
        log.finish().unwrap();
        std::fs::write(&p2, &at_kill).unwrap();
        let killed = read_episode(&p2).unwrap();
        assert!(!killed.complete && killed.label.is_none());
        let fail = Label {
            success: false,
            direct: false,
            note: String::new(),
        };
        relabel(&p2, &fail).unwrap();
        let ep = read_episode(&p2).unwrap();
        assert!(ep.complete);
        assert_eq!(ep.label, Some(fail));
        assert_eq!(ep.observations, killed.observations);
        assert!(ep.topics.contains(topics::LABEL));
        let stats = mcap::Summary::read(&std::fs::read(&p2).unwrap())
            .unwrap()
            .unwrap()
            .stats
            .unwrap();
        assert_eq!(stats.message_count, count_messages(&at_kill) + 1);
    }

    #[test]
    fn crc32_is_the_ieee_one() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn scan_bounds_lengths_and_resyncs() {
        // A record claiming u64::MAX bytes, then a metadata record: the claim is skipped as
        // broken framing and the metadata is found.
        let mut buf = mcap::MAGIC.to_vec();
        buf.push(op::CHUNK);
        buf.extend_from_slice(&u64::MAX.to_le_bytes());
        let mut body = Vec::new();
        body.extend_from_slice(&7u32.to_le_bytes());
        body.extend_from_slice(METADATA_NAME.as_bytes());
        body.extend_from_slice(&0u32.to_le_bytes());
        buf.push(op::METADATA);
        buf.extend_from_slice(&(body.len() as u64).to_le_bytes());
        buf.extend_from_slice(&body);
        let mut names = Vec::new();
        let r = scan(&buf, &mut |item| {
            if let Item::Metadata { name, .. } = item {
                names.push(name.to_string());
            }
        });
        assert_eq!(names, [METADATA_NAME]);
        assert_eq!(r.skipped_bytes, 9);
        assert!(r.damaged() && r.truncated && !r.footer);
    }

    fn count_messages(buf: &[u8]) -> u64 {
        ChunkFlattener::new_with_options(buf, Options::IgnoreEndMagic.into())
            .unwrap()
            .map_while(|r| r.ok())
            .filter(|r| matches!(r, Record::Message { .. }))
            .count() as u64
    }
}
