//! The images of a log (`foxglove.CompressedImage` messages), read through the same bounded
//! scan as [`super::read_episode`]: a damaged, cut or hostile file gives the images of every
//! intact chunk and a [`ReadReport`], or one clear error naming the file, never a panic or an
//! allocation a length field asked for.
//!
//! Messages are taken the way the episode reader takes them: one inside a chunk whose CRC
//! matched must be a well-formed image message (an error otherwise: the writer wrote something
//! else); one that nothing vouches for (outside chunks, or in a chunk without a CRC) is skipped
//! and counted as damage when it does not parse. A message whose channel record only appears
//! later in the file (its own chunk was damaged, the summary repeats it) keeps its place in log
//! order.
//!
//! # Memory
//!
//! The file is held whole (its size, checked to be a regular file first), plus one decompressed
//! chunk at a time, plus the images kept: their encoded bytes are at most three quarters of the
//! base64 text they came from, and the text of all chunks together is bounded by the scan's
//! decompression budget. Decoding ([`decode_logged_image`]) is limited to
//! [`MAX_IMAGE_SIDE`] pixels a side.

use super::reader::{check_magic, guarded, read_log_file, scan, Defs, Item};
use super::ReadReport;
use anyhow::{Context, Result};
use base64::Engine as _;
use std::collections::BTreeMap;
use std::path::Path;

/// The schema every image topic is written with.
pub const IMAGE_SCHEMA: &str = "foxglove.CompressedImage";

/// The widest or tallest image a logged frame may decode to. Cameras and DIGIT frames are
/// far smaller; a header that claims more is refused before its pixels are allocated.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// One logged image as stored: its log time (for a sensor stream, the sensor's timestamp), the
/// source's `sequence` number when the log holds one, the format (`jpeg` or `png`) and the
/// encoded bytes (empty when read with [`ImageBytes::Drop`]).
#[derive(Clone, Debug)]
pub struct RawImage {
    pub t_ns: u64,
    pub seq: Option<u64>,
    pub format: String,
    pub bytes: Vec<u8>,
}

/// Whether [`read_log_images`] keeps each image's encoded bytes or only its time and sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageBytes {
    Keep,
    Drop,
}

/// The images of one log, by topic, each topic's in log order.
#[derive(Clone, Debug, Default)]
pub struct LogImages {
    pub topics: BTreeMap<String, Vec<RawImage>>,
    /// What the scan found, as [`super::Episode::report`] has it for the same file.
    pub report: ReadReport,
}

impl LogImages {
    /// The images on `topic` (none when the log has no such topic).
    pub fn on(&self, topic: &str) -> &[RawImage] {
        self.topics.get(topic).map_or(&[], |v| v.as_slice())
    }
}

/// Reads the image messages of `path` on `topics` (every image topic with `None`).
pub fn read_log_images(
    path: &Path,
    topics: Option<&[&str]>,
    bytes: ImageBytes,
) -> Result<LogImages> {
    guarded(path, || {
        let buf = read_log_file(path)?;
        check_magic(path, &buf)?;
        images_from_bytes(path, &buf, topics, bytes)
    })
}

/// A message kept for later: its place in the file, and what it held.
struct Pending {
    order: u64,
    topic: String,
    image: RawImage,
}

fn images_from_bytes(
    path: &Path,
    buf: &[u8],
    topics: Option<&[&str]>,
    bytes: ImageBytes,
) -> Result<LogImages> {
    let mut defs = Defs::default();
    let mut kept: Vec<Pending> = Vec::new();
    // Messages whose channel or schema was unknown when they came, with their data, until the
    // scan has seen every record (only a damaged file has any).
    let mut early: Vec<(u64, u16, u64, Vec<u8>)> = Vec::new();
    let mut order = 0u64;
    let mut skipped = 0u64;
    let mut failure: Option<anyhow::Error> = None;
    let wanted = |t: &str| topics.is_none_or(|w| w.contains(&t));
    let mut report = scan(buf, &mut |item| {
        if failure.is_some() {
            return;
        }
        match item {
            Item::Schema { .. } | Item::Channel { .. } => defs.learn(&item),
            Item::Message {
                header,
                data,
                checked,
            } => {
                order += 1;
                // A channel, or its schema, only readable later (the summary repeats both).
                let Some(ch) = defs
                    .channels
                    .get(&header.channel_id)
                    .filter(|c| defs.schema_known(c))
                else {
                    early.push((order, header.channel_id, header.log_time, data.to_vec()));
                    return;
                };
                if defs.schema_name(ch) != IMAGE_SCHEMA || !wanted(&ch.topic) {
                    return;
                }
                match image_message(data, bytes) {
                    Ok(image) => kept.push(Pending {
                        order,
                        topic: ch.topic.clone(),
                        image: RawImage {
                            t_ns: header.log_time,
                            ..image
                        },
                    }),
                    Err(_) if !checked => skipped += 1,
                    Err(e) => {
                        failure = Some(e.context(format!(
                            "{}: image on {} at {} ns",
                            path.display(),
                            ch.topic,
                            header.log_time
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
    let mut late = false;
    for (order, channel_id, t_ns, data) in early {
        let Some(ch) = defs.channels.get(&channel_id) else {
            continue; // an orphan: the episode reader's report counts it
        };
        if defs.schema_name(ch) != IMAGE_SCHEMA || !wanted(&ch.topic) {
            continue;
        }
        // Its channel's record was damaged where it should have been: nothing vouches for the
        // pairing, so a message that does not parse is damage, not an error.
        match image_message(&data, bytes) {
            Ok(image) => {
                late = true;
                kept.push(Pending {
                    order,
                    topic: ch.topic.clone(),
                    image: RawImage { t_ns, ..image },
                })
            }
            Err(_) => skipped += 1,
        }
    }
    if late {
        kept.sort_by_key(|p| p.order);
    }
    if skipped > 0 {
        report.problem_count += skipped;
        report
            .problems
            .push(format!("{skipped} unreadable image message(s) skipped"));
    }
    let mut out = LogImages {
        report,
        ..Default::default()
    };
    for p in kept {
        out.topics.entry(p.topic).or_default().push(p.image);
    }
    Ok(out)
}

/// The fields of a `foxglove.CompressedImage` message this project writes.
fn image_message(data: &[u8], bytes: ImageBytes) -> Result<RawImage> {
    #[derive(serde::Deserialize)]
    struct Msg<'a> {
        #[serde(default)]
        format: String,
        #[serde(borrow)]
        data: Option<std::borrow::Cow<'a, str>>,
        sequence: Option<u64>,
    }
    let m: Msg = serde_json::from_slice(data).context("not an image message")?;
    let b64 = m.data.context("an image message without data")?;
    let bytes = match bytes {
        ImageBytes::Keep => base64::engine::general_purpose::STANDARD
            .decode(b64.as_bytes())
            .context("its data is not base64")?,
        ImageBytes::Drop => Vec::new(),
    };
    Ok(RawImage {
        t_ns: 0,
        seq: m.sequence,
        format: m.format,
        bytes,
    })
}

/// Decodes one logged image to RGB, refusing a header that claims more than [`MAX_IMAGE_SIDE`]
/// pixels a side before allocating them. `what` names the image in the error.
/// The bytes [`decode_logged_image`] will return for `bytes` (width × height × 3), from the
/// image's header alone; `None` when the header does not say (the decode then fails).
pub fn decoded_image_bytes(bytes: &[u8]) -> Option<u64> {
    let (w, h) = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .ok()?
        .into_dimensions()
        .ok()?;
    Some(w as u64 * h as u64 * 3)
}

pub fn decode_logged_image(bytes: &[u8], what: &str) -> Result<image::RgbImage> {
    crate::preprocess::decode_rgb(bytes, MAX_IMAGE_SIDE, what)
}
