//! Hand-built MCAP pieces: records, chunks and whole files with the lengths a test chooses.

use super::*;

pub(crate) fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

pub(crate) fn xxh32(data: &[u8], seed: u32) -> u32 {
    const P1: u32 = 2_654_435_761;
    const P2: u32 = 2_246_822_519;
    const P3: u32 = 3_266_489_917;
    const P4: u32 = 668_265_263;
    const P5: u32 = 374_761_393;
    let rd = |i: usize| u32::from_le_bytes(data[i..i + 4].try_into().unwrap());
    let n = data.len();
    let mut i = 0;
    let mut h = if n >= 16 {
        let mut v = [
            seed.wrapping_add(P1).wrapping_add(P2),
            seed.wrapping_add(P2),
            seed,
            seed.wrapping_sub(P1),
        ];
        while i + 16 <= n {
            for x in v.iter_mut() {
                *x = x
                    .wrapping_add(rd(i).wrapping_mul(P2))
                    .rotate_left(13)
                    .wrapping_mul(P1);
                i += 4;
            }
        }
        v[0].rotate_left(1)
            .wrapping_add(v[1].rotate_left(7))
            .wrapping_add(v[2].rotate_left(12))
            .wrapping_add(v[3].rotate_left(18))
    } else {
        seed.wrapping_add(P5)
    };
    h = h.wrapping_add(n as u32);
    while i + 4 <= n {
        h = h
            .wrapping_add(rd(i).wrapping_mul(P3))
            .rotate_left(17)
            .wrapping_mul(P4);
        i += 4;
    }
    while i < n {
        h = h
            .wrapping_add((data[i] as u32).wrapping_mul(P5))
            .rotate_left(11)
            .wrapping_mul(P1);
        i += 1;
    }
    h ^= h >> 15;
    h = h.wrapping_mul(P2);
    h ^= h >> 13;
    h = h.wrapping_mul(P3);
    h ^= h >> 16;
    h
}

/// A zstd frame holding `data` as one raw (stored) block.
pub(crate) fn zstd_stored(data: &[u8]) -> Vec<u8> {
    assert!(data.len() < 256 + 65536);
    let mut f = vec![0x28, 0xB5, 0x2F, 0xFD];
    if data.len() < 256 {
        f.push(0x20); // single segment, 1-byte content size
        f.push(data.len() as u8);
    } else {
        f.push(0x60); // single segment, 2-byte content size (minus 256)
        f.extend_from_slice(&((data.len() - 256) as u16).to_le_bytes());
    }
    let block = ((data.len() as u32) << 3) | 1; // raw, last block
    f.extend_from_slice(&block.to_le_bytes()[..3]);
    f.extend_from_slice(data);
    f
}

/// An lz4 frame holding `data` as one uncompressed block.
pub(crate) fn lz4_stored(data: &[u8]) -> Vec<u8> {
    let mut f = vec![0x04, 0x22, 0x4D, 0x18];
    let (flg, bd) = (0x60u8, 0x40u8); // version 1, independent blocks; 64 KiB blocks
    f.extend_from_slice(&[flg, bd, (xxh32(&[flg, bd], 0) >> 8) as u8]);
    f.extend_from_slice(&(data.len() as u32 | 0x8000_0000).to_le_bytes());
    f.extend_from_slice(data);
    f.extend_from_slice(&0u32.to_le_bytes());
    f
}

pub(crate) fn record(op: u8, body: &[u8]) -> Vec<u8> {
    let mut r = vec![op];
    r.extend_from_slice(&(body.len() as u64).to_le_bytes());
    r.extend_from_slice(body);
    r
}

pub(crate) fn string(s: &[u8]) -> Vec<u8> {
    let mut v = (s.len() as u32).to_le_bytes().to_vec();
    v.extend_from_slice(s);
    v
}

pub(crate) fn header_record() -> Vec<u8> {
    let mut b = string(b"");
    b.extend(string(b"hostile"));
    record(0x01, &b)
}

pub(crate) fn schema_record(id: u16, name: &[u8]) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    b.extend(string(name));
    b.extend(string(b"jsonschema"));
    b.extend(string(b"{}"));
    record(0x03, &b)
}

pub(crate) fn channel_record(id: u16, schema: u16, topic: &[u8]) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    b.extend_from_slice(&schema.to_le_bytes());
    b.extend(string(topic));
    b.extend(string(b"json"));
    b.extend_from_slice(&0u32.to_le_bytes()); // empty metadata map
    record(0x04, &b)
}

pub(crate) fn message_record(channel: u16, t: u64, data: &[u8]) -> Vec<u8> {
    let mut b = channel.to_le_bytes().to_vec();
    b.extend_from_slice(&0u32.to_le_bytes());
    b.extend_from_slice(&t.to_le_bytes());
    b.extend_from_slice(&t.to_le_bytes());
    b.extend_from_slice(data);
    record(0x05, &b)
}

/// Schema, channel and one `/observation` message: what a chunk of a real log holds.
pub(crate) fn good_records() -> Vec<u8> {
    let mut r = schema_record(1, b"tacfilm.Observation");
    r.extend(channel_record(1, 1, b"/observation"));
    r.extend(message_record(1, T0, &serde_json::to_vec(&obs(0)).unwrap()));
    r
}

/// A chunk record over `records`; `uncompressed` overrides the declared uncompressed size.
pub(crate) fn chunk(compression: &str, records: &[u8], uncompressed: Option<u64>) -> Vec<u8> {
    let data = match compression {
        "" => records.to_vec(),
        "zstd" => zstd_stored(records),
        "lz4" => lz4_stored(records),
        _ => unreachable!(),
    };
    let mut b = T0.to_le_bytes().to_vec();
    b.extend_from_slice(&T0.to_le_bytes());
    b.extend_from_slice(&uncompressed.unwrap_or(records.len() as u64).to_le_bytes());
    b.extend_from_slice(&crc32(records).to_le_bytes());
    b.extend(string(compression.as_bytes()));
    b.extend_from_slice(&(data.len() as u64).to_le_bytes());
    b.extend(data);
    record(0x06, &b)
}

pub(crate) fn file(parts: &[Vec<u8>]) -> Vec<u8> {
    let mut f = mcap::MAGIC.to_vec();
    f.extend(header_record());
    for p in parts {
        f.extend_from_slice(p);
    }
    f
}

/// A record header claiming `len` bytes, followed by a little data.
pub(crate) fn claim(op: u8, len: u64) -> Vec<u8> {
    let mut r = vec![op];
    r.extend_from_slice(&len.to_le_bytes());
    r.extend_from_slice(&[0x5a; 40]);
    r
}

/// Files that read back as one observation: they check the hand-built chunks are valid, so
/// that the hostile variants below test what they say.
pub(crate) fn crafted_good() -> Vec<(&'static str, Vec<u8>)> {
    vec![
        ("plain_ok.mcap", file(&[chunk("", &good_records(), None)])),
        (
            "zstd_ok.mcap",
            file(&[chunk("zstd", &good_records(), None)]),
        ),
        ("lz4_ok.mcap", file(&[chunk("lz4", &good_records(), None)])),
    ]
}

/// Hand-built files with absurd length fields.
pub(crate) fn crafted_hostile() -> Vec<(&'static str, Vec<u8>)> {
    let huge_inner = |op: u8| {
        let mut r = schema_record(1, b"tacfilm.Observation");
        r.extend(channel_record(1, 1, b"/observation"));
        r.push(op);
        r.extend_from_slice(&7_000_000_000_000_000_000u64.to_le_bytes());
        r.extend_from_slice(&[0x11; 16]);
        r
    };
    let mut huge_string = 1u16.to_le_bytes().to_vec();
    huge_string.extend_from_slice(&u32::MAX.to_le_bytes());
    huge_string.extend_from_slice(b"tacfilm");
    let mut huge_map = string(b"episode");
    huge_map.extend_from_slice(&u32::MAX.to_le_bytes());
    huge_map.extend_from_slice(&[7; 12]);
    // An attachment whose body stops right after its data length: no room for the CRC.
    let mut short_attachment = 0u64.to_le_bytes().to_vec();
    short_attachment.extend_from_slice(&0u64.to_le_bytes());
    short_attachment.extend(string(b"a"));
    short_attachment.extend(string(b"b"));
    short_attachment.extend_from_slice(&0u64.to_le_bytes());
    let mut huge_attachment = 0u64.to_le_bytes().to_vec();
    huge_attachment.extend_from_slice(&0u64.to_le_bytes());
    huge_attachment.extend(string(b"a"));
    huge_attachment.extend(string(b"b"));
    huge_attachment.extend_from_slice(&u64::MAX.to_le_bytes());
    huge_attachment.extend_from_slice(&[0; 8]);
    let mut garbage = mcap::MAGIC.to_vec();
    let mut x = 0x2545_F491_4F6C_DD1Du64;
    for _ in 0..4096 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        garbage.push(x as u8);
    }
    vec![
        ("huge_chunk_len.mcap", file(&[claim(0x06, u64::MAX - 8)])),
        (
            "huge_record_len.mcap",
            file(&[claim(0x0C, 0x7fff_ffff_ffff_fff0)]),
        ),
        ("huge_max_len.mcap", file(&[claim(0x03, u64::MAX)])),
        (
            "huge_uncompressed_zstd.mcap",
            file(&[chunk(
                "zstd",
                &good_records(),
                Some(7_000_000_000_000_000_000),
            )]),
        ),
        (
            "huge_uncompressed_lz4.mcap",
            file(&[chunk("lz4", &good_records(), Some(u64::MAX))]),
        ),
        (
            "huge_uncompressed_plain.mcap",
            file(&[chunk("", &good_records(), Some(1 << 62))]),
        ),
        (
            "huge_inner_zstd.mcap",
            file(&[chunk("zstd", &huge_inner(0x05), None)]),
        ),
        (
            "huge_inner_lz4.mcap",
            file(&[chunk("lz4", &huge_inner(0x05), None)]),
        ),
        (
            "huge_inner_plain.mcap",
            file(&[chunk("", &huge_inner(0x04), None)]),
        ),
        (
            "huge_string.mcap",
            file(&[chunk("", &record(0x03, &huge_string), None)]),
        ),
        ("huge_map.mcap", file(&[record(0x0C, &huge_map)])),
        (
            "short_attachment.mcap",
            file(&[record(0x09, &short_attachment)]),
        ),
        (
            "huge_attachment.mcap",
            file(&[record(0x09, &huge_attachment)]),
        ),
        ("garbage.mcap", garbage),
        ("magic_only.mcap", mcap::MAGIC.to_vec()),
        ("empty.mcap", Vec::new()),
    ]
}
