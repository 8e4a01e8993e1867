//! Rewriting a log with a new label: every readable record copied, the label added, the
//! result checked before it replaces the original.

use super::*;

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
pub(super) struct ChannelUse {
    count: u64,
    max_sequence: Option<u32>,
}

pub(super) fn relabel_to(path: &Path, target: &Path, tmp: &Path, label: &Label) -> Result<()> {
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
pub(super) fn write_relabelled(buf: &[u8], defs: &Defs, label: &Label, tmp: &Path) -> Result<u64> {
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
pub(super) fn verify_rewrite(tmp: &Path, expected: u64) -> Result<()> {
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
