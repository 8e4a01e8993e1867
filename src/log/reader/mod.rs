//! Reading episode logs back, complete, cut short or damaged, and rewriting them with a new label.
//!
//! # Damaged and hostile files
//!
//! Nothing in a log is trusted. [`scan`] walks the record framing itself (opcode `u8`, length
//! `u64` LE) and checks every length against the bytes that are actually there before anything
//! is allocated; the record types the metrics and [`relabel`] need are parsed here from those
//! bounded slices. The `mcap` crate only decompresses: it is handed one chunk at a time, whose
//! header was checked first, with a record length limit of the file size plus [`scan::SLACK`], and the
//! total it may decompress per file is bounded ([`scan::MAX_EXPANSION`]).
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

mod relabel;
mod scan;
#[cfg(test)]
mod tests;

pub use relabel::relabel;
pub(super) use scan::{scan, Defs, Item};
