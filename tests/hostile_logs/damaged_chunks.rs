//! A damaged chunk costs that chunk only: every message of every chunk the damage did not
//! touch is kept, in every reader.

use super::*;

/// (topic, log time) of every message in chunk `rec` of the undamaged file `full`.
pub(crate) fn chunk_messages(full: &[u8], rec: &Rec) -> Vec<(String, u64)> {
    let mut topics = std::collections::HashMap::new();
    for r in mcap::read::ChunkFlattener::new_with_options(
        full,
        mcap::read::Options::IgnoreEndMagic.into(),
    )
    .unwrap()
    .map_while(|r| r.ok())
    {
        if let mcap::records::Record::Channel(c) = r {
            topics.insert(c.id, c.topic);
        }
    }
    let mcap::records::Record::Chunk { header, data } =
        mcap::parse_record(0x06, &full[rec.start + 9..rec.end]).unwrap()
    else {
        unreachable!()
    };
    mcap::read::ChunkReader::new(header, &data)
        .unwrap()
        .map(|r| r.unwrap())
        .filter_map(|r| match r {
            mcap::records::Record::Message { header, .. } => {
                Some((topics[&header.channel_id].clone(), header.log_time))
            }
            _ => None,
        })
        .collect()
}

/// The `mcap` crate decodes the chunk record `rec` and finds its CRC right.
pub(crate) fn chunk_is_intact(rec: &[u8]) -> bool {
    let Ok(mcap::records::Record::Chunk { header, data }) = mcap::parse_record(0x06, &rec[9..])
    else {
        return false;
    };
    mcap::read::ChunkReader::new(header, &data).is_ok_and(|r| r.into_iter().all(|r| r.is_ok()))
}

pub(crate) fn chunk_recs(recs: &[Rec]) -> Vec<&Rec> {
    recs.iter().filter(|r| r.op == 0x06).collect()
}

/// One flipped byte inside the first chunk with observations: `read_episode` keeps every
/// observation of the other chunks, and `tacfilm label` rewrites a complete log that keeps every
/// message of every undamaged chunk, says the log was damaged, and is read by the `mcap` crate
/// without error. Checked on a complete log (channels also in the summary) and a killed one
/// (a later chunk is damaged, so the channels' own chunk survives).
#[test]
pub(crate) fn a_flipped_byte_costs_only_its_chunk() {
    let dir = TempDir::new("flip");
    for finish in [true, false] {
        let path = dir.0.join(format!("ep-{finish}.mcap"));
        let full = write_log(&path, "m", 40, finish);
        let full_ep = read_episode(&path).unwrap();
        assert_eq!(full_ep.observations.len(), 40);
        let recs = records(&full);
        let chunks = chunk_recs(&recs);
        assert!(chunks.len() >= 10, "{} chunks", chunks.len());
        // chunks[0] holds only /episode; chunks[1] defines the other channels.
        let victim = if finish { chunks[1] } else { chunks[2] };
        let at = (victim.start + victim.end) / 2;
        let mut bad = full.clone();
        bad[at] ^= 0x10;
        std::fs::write(&path, &bad).unwrap();

        let ep = read_episode(&path).unwrap();
        assert!(!ep.complete);
        // What the damaged chunk held, per topic; everything else is there, in order.
        let lost = chunk_messages(&full, victim);
        assert!(lost.len() >= 20, "{} messages in the chunk", lost.len());
        let lost_on = |topic: &str| lost.iter().filter(|(t, _)| t == topic).count();
        let lost_obs: Vec<u64> = lost
            .iter()
            .filter(|(t, _)| t == "/observation")
            .map(|(_, time)| *time)
            .collect();
        assert!(!lost_obs.is_empty());
        let want: Vec<_> = full_ep
            .observations
            .iter()
            .filter(|(t, _)| !lost_obs.contains(t))
            .cloned()
            .collect();
        assert_eq!(ep.observations, want, "finish={finish}");
        assert_eq!(ep.actions.len(), 40 - lost_on("/action"));
        assert_eq!(ep.timings.len(), 40 - lost_on("/timing"));
        assert_eq!(ep.images.get("/digit"), Some(&(40 - lost_on("/digit"))));
        assert_eq!(ep.meta, full_ep.meta);

        let out = tacfilm(&["label", path.to_str().unwrap(), "--direct"], 60);
        assert_no_crash(&out, "label");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{stderr}");
        assert!(stderr.contains("damaged"), "{stderr}");
        let after = std::fs::read(&path).unwrap();
        let n = strict_message_count(&after);
        let want_n = undamaged_messages(&recs, at..at + 1) + 1;
        assert!(
            n >= want_n,
            "finish={finish}: {n} messages kept, {want_n} recoverable"
        );
        let ep2 = read_episode(&path).unwrap();
        assert!(ep2.complete);
        assert_eq!(ep2.observations, ep.observations);
        assert!(ep2.label.unwrap().direct);
        // No temp file left behind.
        let names: Vec<_> = std::fs::read_dir(&dir.0).unwrap().collect();
        assert_eq!(names.len(), 1, "{names:?}");
        std::fs::remove_file(&path).unwrap();
    }
}

/// Deterministic damage of every kind at many places (bit flips, 8 bytes of 0xff over a length,
/// zeroed runs, truncations, appended garbage), on a complete and a killed log: reading never
/// panics, and relabelling either refuses without touching the file (only when the leading
/// magic is hit) or writes a log the `mcap` crate reads whole that holds at least every message
/// of every chunk the damage did not touch, plus the label.
#[test]
pub(crate) fn relabel_keeps_every_undamaged_chunk_under_random_damage() {
    let dir = TempDir::new("fuzz");
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    let mut rnd = move |n: usize| {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x % n as u64) as usize
    };
    let mut cases = 0;
    for finish in [true, false] {
        let src = dir.0.join(format!("src-{finish}.mcap"));
        let full = write_log(&src, "m", 40, finish);
        let recs = records(&full);
        let n = full.len();
        // Places worth hitting: every record's opcode, length and first body bytes, plus
        // random offsets.
        let mut spots: Vec<usize> = Vec::new();
        for r in &recs {
            spots.extend([r.start, r.start + 1, r.start + 5, r.start + 8, r.start + 9]);
            spots.extend([r.start + 30, r.start + 40, (r.start + r.end) / 2, r.end - 1]);
        }
        for _ in 0..40 {
            spots.push(8 + rnd(n - 8));
        }
        spots.retain(|&s| s < n);
        let mut muts: Vec<(String, Vec<u8>, std::ops::Range<usize>)> = Vec::new();
        for (i, &s) in spots.iter().enumerate() {
            let mut b = full.clone();
            b[s] ^= 1 << (i % 8);
            muts.push((format!("flip@{s}"), b, s..s + 1));
        }
        for r in recs.iter().step_by(2) {
            let mut b = full.clone();
            let end = (r.start + 9).min(n);
            b[r.start + 1..end].fill(0xff);
            muts.push((format!("len-ff@{}", r.start), b, r.start..end));
        }
        for _ in 0..10 {
            let s = 8 + rnd(n - 72);
            let mut b = full.clone();
            b[s..s + 64].fill(0);
            muts.push((format!("zero@{s}"), b, s..s + 64));
        }
        for _ in 0..15 {
            let cut = rnd(n);
            muts.push((format!("cut@{cut}"), full[..cut].to_vec(), cut..usize::MAX));
        }
        for k in [1usize, 9, 100, 5000] {
            let mut b = full.clone();
            for _ in 0..k {
                b.push(rnd(256) as u8);
            }
            muts.push((format!("append{k}"), b, n..usize::MAX));
        }

        for (what, bytes, damage) in muts {
            cases += 1;
            let p = dir.0.join("victim.mcap");
            std::fs::write(&p, &bytes).unwrap();
            let what = format!("finish={finish} {what}");
            if std::env::var("HOSTILE_DUMP").is_ok_and(|w| what.ends_with(&w)) {
                std::fs::write("/tmp/hostile_dump.mcap", &bytes).unwrap();
                std::fs::write("/tmp/hostile_orig.mcap", &full).unwrap();
            }
            let read = std::panic::catch_unwind(|| read_episode(&p))
                .unwrap_or_else(|_| panic!("{what}: read_episode panicked"));
            let r = std::panic::catch_unwind(|| relabel(&p, &Label::default()))
                .unwrap_or_else(|_| panic!("{what}: relabel panicked"));
            match r {
                Ok(()) => {
                    let after = std::fs::read(&p).unwrap();
                    let got = strict_message_count(&after);
                    let want = undamaged_messages(&recs, damage.clone()) + 1;
                    assert!(
                        got >= want,
                        "{what}: {got} messages kept, {want} recoverable"
                    );
                    let ep = read_episode(&p).unwrap_or_else(|e| panic!("{what}: {e:#}"));
                    assert!(ep.complete, "{what}");
                    if let Ok(before) = read {
                        assert_eq!(ep.observations, before.observations, "{what}");
                    }
                }
                Err(e) => {
                    assert!(damage.start < 8, "{what}: relabel refused: {e:#}");
                    assert_eq!(
                        std::fs::read(&p).unwrap(),
                        bytes,
                        "{what}: changed on error"
                    );
                }
            }
        }
    }
    assert!(cases > 300, "{cases} cases");
}

/// A log written with lz4 chunks (and one with uncompressed chunks) by the `mcap` crate itself:
/// a flipped byte in one chunk costs that chunk only.
#[test]
pub(crate) fn lz4_and_uncompressed_chunks_recover_per_chunk() {
    let dir = TempDir::new("lz4");
    for compression in [Some(mcap::Compression::Lz4), None] {
        let path = dir.0.join("x.mcap");
        let _ = std::fs::remove_file(&path);
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(2048))
            .create(std::io::BufWriter::new(
                std::fs::File::create(&path).unwrap(),
            ))
            .unwrap();
        let s = w
            .add_schema("tacfilm.Observation", "jsonschema", b"{}")
            .unwrap();
        let c = w
            .add_channel(s, "/observation", "json", &Default::default())
            .unwrap();
        for step in 0..200u64 {
            let header = mcap::records::MessageHeader {
                channel_id: c,
                sequence: step as u32,
                log_time: T0 + step * STEP_NS,
                publish_time: T0 + step * STEP_NS,
            };
            w.write_to_known_channel(&header, &serde_json::to_vec(&obs(step)).unwrap())
                .unwrap();
        }
        w.finish().unwrap();
        drop(w);
        let full = std::fs::read(&path).unwrap();
        let recs = records(&full);
        let chunks = chunk_recs(&recs);
        assert!(
            chunks.len() >= 5,
            "{compression:?}: {} chunks",
            chunks.len()
        );
        let victim = chunks[0];
        // A flip that the chunk's CRC catches (in repetitive data a flipped lz4 match offset
        // can decode to the very same bytes).
        let bad = (victim.start + 80..victim.end)
            .map(|at| {
                let mut bad = full.clone();
                bad[at] ^= 0x04;
                bad
            })
            .find(|bad| !chunk_is_intact(&bad[victim.start..victim.end]))
            .unwrap();
        std::fs::write(&path, &bad).unwrap();
        let ep = read_episode(&path).unwrap();
        assert_eq!(
            ep.observations.len(),
            200 - victim.messages,
            "{compression:?}"
        );
        relabel(&path, &Label::default()).unwrap();
        let got = strict_message_count(&std::fs::read(&path).unwrap());
        assert_eq!(got, 200 - victim.messages + 1, "{compression:?}");
    }
}
