//! The zip layer of a `.pt` file: the bounds on what its members may hold or inflate to,
//! and reading one member through the zip reader (which checks its CRC).

use std::io::{Cursor, Read};

use super::Res;

/// data.pkl of a state dict is a few hundred bytes per tensor; anything near this is not one.
pub(super) const MAX_PICKLE_BYTES: u64 = 64 << 20;
/// Compressed members may inflate to at most this many times the archive's size (plus the
/// slack) in total. torch.save stores members uncompressed; weights deflate by ~1.1x, while a
/// deflate bomb reaches 1000x.
const MAX_INFLATE_RATIO: u64 = 32;
const INFLATE_SLACK: u64 = 64 << 20;

/// Bytes that compressed zip members may still inflate to: the lesser of a multiple of the
/// archive's size and the memory budget left after the archive's own bytes ([`crate::memory`]).
pub(super) struct InflateBudget {
    left: u64,
    total: u64,
    /// The memory budget, when it is what sets `total`.
    memory: Option<crate::memory::MemoryBudget>,
}

impl InflateBudget {
    pub(super) fn new(archive_len: usize, memory: crate::memory::MemoryBudget) -> Self {
        let ratio = (archive_len as u64)
            .saturating_mul(MAX_INFLATE_RATIO)
            .saturating_add(INFLATE_SLACK);
        let room = memory.bytes.saturating_sub(archive_len as u64);
        let (total, memory) = if room < ratio {
            (room, Some(memory))
        } else {
            (ratio, None)
        };
        InflateBudget {
            left: total,
            total,
            memory,
        }
    }

    /// Refuse `declared` bytes if over budget, before inflating anything.
    pub(super) fn reserve(&mut self, name: &str, declared: u64) -> Res<()> {
        if declared > self.left {
            return Err(match self.memory {
                Some(m) => format!(
                    "{name} would inflate to {declared} bytes, past the {} bytes the memory \
                     budget leaves for compressed members ({m}; {} sets it)",
                    self.total,
                    crate::memory::BUDGET_ENV
                ),
                None => format!(
                    "{name} would inflate to {declared} bytes, past the {} bytes compressed \
                     members of this file may inflate to in all ({MAX_INFLATE_RATIO}x its size \
                     + {INFLATE_SLACK}): refusing a zip bomb",
                    self.total
                ),
            });
        }
        self.left -= declared;
        Ok(())
    }
}

/// Inflate a compressed member of `declared` size (already reserved), counting the bytes that
/// actually come out: a size field can lie.
pub(super) fn inflate(f: &mut impl Read, name: &str, declared: u64) -> Res<Vec<u8>> {
    let mut buf = Vec::new();
    buf.try_reserve_exact(usize::try_from(declared).map_err(|_| format!("{name}: too large"))?)
        .map_err(|_| format!("{name}: cannot allocate {declared} bytes"))?;
    f.take(declared.saturating_add(1))
        .read_to_end(&mut buf)
        .map_err(|e| format!("cannot read {name}: {e}"))?;
    if buf.len() as u64 > declared {
        return Err(format!(
            "{name} inflates to more than its declared {declared} bytes: refusing a corrupt or hostile zip"
        ));
    }
    Ok(buf)
}

pub(super) fn read_entry(
    zip: &mut zip::ZipArchive<Cursor<&[u8]>>,
    name: &str,
    limit: u64,
    budget: &mut InflateBudget,
) -> Res<Vec<u8>> {
    let mut f = zip
        .by_name(name)
        .map_err(|e| format!("cannot open {name}: {e}"))?;
    if f.size() > limit {
        return Err(format!(
            "{name} is {} bytes, more than the {limit} allowed",
            f.size()
        ));
    }
    if f.compression() != zip::CompressionMethod::Stored {
        budget.reserve(name, f.size())?;
    }
    // Read through the zip's reader, which checks the CRC; `inflate` counts what comes out.
    let size = f.size();
    inflate(&mut f, name, size)
}

#[cfg(test)]
mod tests {
    use super::super::read_pt_bytes;
    use super::super::tests::{basic_file, err, P};
    use std::io::{Cursor, Write};

    /// Byte offset of the zip header with `sig` whose name (at `name_at`) is `name`.
    fn header_of(file: &[u8], sig: &[u8; 4], name_at: usize, name: &str) -> usize {
        (0..file.len() - name_at - name.len())
            .find(|&i| {
                &file[i..i + 4] == sig
                    && &file[i + name_at..i + name_at + name.len()] == name.as_bytes()
            })
            .unwrap_or_else(|| panic!("no header for {name}"))
    }

    fn local_header(file: &[u8], name: &str) -> usize {
        header_of(file, b"PK\x03\x04", 30, name)
    }

    fn central_header(file: &[u8], name: &str) -> usize {
        header_of(file, b"PK\x01\x02", 46, name)
    }

    /// 1 GiB of zeros deflated to about 1 MB, as storage "0" of `n` f32 elements.
    fn deflate_bomb(numel: i64) -> Vec<u8> {
        static BOMB: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
        let entry = BOMB.get_or_init(|| {
            let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
            let opts = zip::write::SimpleFileOptions::default()
                .compression_method(zip::CompressionMethod::Deflated)
                .compression_level(Some(1));
            w.start_file("archive/data/0", opts).unwrap();
            let zeros = vec![0u8; 1 << 20];
            for _ in 0..1024 {
                w.write_all(&zeros).unwrap();
            }
            w.finish().unwrap().into_inner()
        });
        let mut p = P::new();
        p.ordered_dict().op(b'(');
        p.str("w")
            .tensor("FloatStorage", "0", numel, 0, &[numel], &[1]);
        let pkl = p.op(b'u').stop();
        // Copy the deflated entry into an archive with the pickle.
        let mut src = zip::ZipArchive::new(Cursor::new(entry.as_slice())).unwrap();
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        w.start_file("archive/data.pkl", opts).unwrap();
        w.write_all(&pkl).unwrap();
        w.raw_copy_file(src.by_index_raw(0).unwrap()).unwrap();
        w.finish().unwrap().into_inner()
    }

    #[test]
    fn deflate_bombs_are_refused() {
        let file = deflate_bomb(1 << 28);
        assert!(file.len() < 8 << 20, "{}", file.len());
        let t = std::time::Instant::now();
        let e = err(&file);
        assert!(e.contains("data/0") && e.contains("inflate"), "{e}");
        assert!(t.elapsed().as_secs_f64() < 1.0, "{:?}", t.elapsed());
    }

    #[test]
    fn lying_declared_sizes_are_refused() {
        // The zip says 4096 bytes, the pickle 1 GiB: the entry's size must match the pickle's.
        let mut file = deflate_bomb(1 << 28);
        let c = central_header(&file, "archive/data/0");
        let l = local_header(&file, "archive/data/0");
        file[c + 24..c + 28].copy_from_slice(&4096u32.to_le_bytes());
        file[l + 22..l + 26].copy_from_slice(&4096u32.to_le_bytes());
        let t = std::time::Instant::now();
        let e = err(&file);
        assert!(e.contains("data/0") && e.contains("4096"), "{e}");
        assert!(t.elapsed().as_secs_f64() < 1.0, "{:?}", t.elapsed());
        // Both say 4096 bytes but the entry inflates to 1 GiB: counted, not trusted.
        let mut file = deflate_bomb(1024);
        let c = central_header(&file, "archive/data/0");
        let l = local_header(&file, "archive/data/0");
        file[c + 24..c + 28].copy_from_slice(&4096u32.to_le_bytes());
        file[l + 22..l + 26].copy_from_slice(&4096u32.to_le_bytes());
        let e = err(&file);
        assert!(e.contains("data/0") && e.contains("more than"), "{e}");
    }

    #[test]
    fn lying_local_headers_and_corrupt_storages_are_refused() {
        let file = basic_file();
        let l = local_header(&file, "archive/data/0");
        // A longer extra field in the local header moves the data start by 4 bytes.
        let mut f = file.clone();
        let extra = u16::from_le_bytes([f[l + 28], f[l + 29]]) + 4;
        f[l + 28..l + 30].copy_from_slice(&extra.to_le_bytes());
        let e = err(&f);
        assert!(e.contains("data/0") && e.contains("checksum"), "{e}");
        // A flipped bit in the stored bytes.
        let m = read_pt_bytes(&file, "head.pt").unwrap();
        assert_eq!(m["fc.weight"].to_f32()[0], 1.0);
        let mut f = file.clone();
        let at =
            l + 30 + "archive/data/0".len() + u16::from_le_bytes([f[l + 28], f[l + 29]]) as usize;
        f[at + 1] ^= 0x10;
        let e = err(&f);
        assert!(e.contains("data/0") && e.contains("checksum"), "{e}");
        // A local header that is not one.
        let mut f = file.clone();
        f[l + 1] = b'X';
        let e = err(&f);
        assert!(e.contains("data/0"), "{e}");
    }
}
