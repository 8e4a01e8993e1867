//! Tensor storages (the `data/<key>` members, used in place where stored uncompressed) and
//! the materialisation of a tensor's dtype, shape, strides and offset into contiguous bytes.

use std::collections::HashMap;
use std::io::{Cursor, Read};

use super::archive::{inflate, InflateBudget};
use super::pickle::{StorageKind, TensorRef};
use super::{PtTensor, Res};

/// Shared storages and stride-0 (expanded) views let the output exceed the bytes in the file.
/// Legitimate checkpoints stay far below this factor (tied weights: 2x); a corrupted shape
/// does not.
const MAX_AMPLIFICATION: u64 = 4;
const AMPLIFICATION_SLACK: u64 = 64 << 20;

pub(super) enum StorageData {
    /// Stored (uncompressed) entry: a byte range of the archive itself, no copy.
    Range(usize, usize),
    /// Compressed entry, inflated once.
    Owned(Vec<u8>),
}

pub(super) struct Storages<'a> {
    pub(super) zip: zip::ZipArchive<Cursor<&'a [u8]>>,
    pub(super) bytes: &'a [u8],
    pub(super) prefix: String,
    pub(super) cache: HashMap<String, StorageData>,
    /// Sum of the sizes of every distinct storage loaded so far.
    pub(super) total_bytes: u64,
    pub(super) budget: InflateBudget,
}

impl<'a> Storages<'a> {
    /// The raw bytes of storage `key`, which the pickle says are `expected` bytes long, and
    /// the size of all storages loaded so far.
    fn get(&mut self, key: &str, expected: u64) -> Res<(&[u8], u64)> {
        if !self.cache.contains_key(key) {
            let data = self.load(key, expected)?;
            self.total_bytes += match &data {
                StorageData::Range(a, b) => (b - a) as u64,
                StorageData::Owned(v) => v.len() as u64,
            };
            self.cache.insert(key.to_string(), data);
        }
        let data: &[u8] = match &self.cache[key] {
            StorageData::Range(a, b) => &self.bytes[*a..*b],
            StorageData::Owned(v) => v,
        };
        Ok((data, self.total_bytes))
    }

    fn load(&mut self, key: &str, expected: u64) -> Res<StorageData> {
        let name = format!("{}data/{key}", self.prefix);
        let mut f = match self.zip.by_name(&name) {
            Ok(f) => f,
            Err(zip::result::ZipError::FileNotFound) => {
                return Err(format!("tensor storage data/{key} is missing"))
            }
            Err(e) => return Err(format!("cannot open tensor storage data/{key}: {e}")),
        };
        let what = format!("tensor storage data/{key}");
        if f.compression() == zip::CompressionMethod::Stored
            && !f.encrypted()
            && f.compressed_size() == f.size()
        {
            let start = usize::try_from(f.data_start()).ok();
            let len = usize::try_from(f.size()).ok();
            let (start, end) = match (start, len) {
                (Some(start), Some(len))
                    if start
                        .checked_add(len)
                        .is_some_and(|end| end <= self.bytes.len()) =>
                {
                    (start, start + len)
                }
                _ => return Err(format!("{what} runs past the end of the file (truncated?)")),
            };
            // The bytes are used in place, but read once through the zip's reader so the CRC
            // is checked: a local header that lies about where the data starts, or a flipped
            // bit, is caught here instead of becoming wrong weights.
            let mut sink = vec![0u8; 1 << 16];
            loop {
                match f.read(&mut sink) {
                    Ok(0) => break,
                    Ok(_) => {}
                    Err(e) => {
                        return Err(format!(
                        "{what} fails its checksum ({e}): corrupt file, or a zip header that lies"
                    ))
                    }
                }
            }
            Ok(StorageData::Range(start, end))
        } else {
            // The exact length is known from the pickle; refuse a different size before
            // inflating anything, and count what actually comes out.
            if f.size() != expected {
                return Err(format!(
                    "storage data/{key} has {} bytes but the tensor needs {expected}",
                    f.size()
                ));
            }
            self.budget.reserve(&what, expected)?;
            inflate(&mut f, &what, expected).map(StorageData::Owned)
        }
    }
}

pub(super) fn materialize(
    name: &str,
    t: &TensorRef,
    storages: &mut Storages,
    out_bytes: &mut u64,
) -> Res<PtTensor> {
    let s = &t.storage;
    let dtype = match &s.kind {
        StorageKind::Float(d) => *d,
        StorageKind::Other(n) => {
            return Err(format!(
                "tensor `{name}` has unsupported dtype {n}: only float32, float16 and bfloat16 tensors are supported"
            ))
        }
    };
    let es = dtype.size_bytes();
    let key = &*s.key;
    let overflow = || format!("tensor `{name}`: size overflows");
    let expected = s.numel.checked_mul(es as u64).ok_or_else(overflow)?;
    let (src, storage_total) = storages.get(key, expected)?;
    if src.len() as u64 != expected {
        return Err(format!(
            "storage data/{key} has {} bytes but the tensor needs {expected} ({} {} elements)",
            src.len(),
            s.numel,
            dtype.name()
        ));
    }

    let shape: Vec<usize> = t
        .shape
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| overflow()))
        .collect::<Res<_>>()?;
    let numel = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(overflow)?;
    let nbytes = numel.checked_mul(es).ok_or_else(overflow)?;
    if numel == 0 {
        return Ok(PtTensor {
            dtype,
            shape,
            data: Vec::new(),
        });
    }

    // Size-1 dims never move the address, so drop them (their strides can be anything).
    let dims: Vec<(u64, u64)> = t
        .shape
        .iter()
        .zip(&t.stride)
        .filter(|(&n, _)| n != 1)
        .map(|(&n, &st)| (n, st))
        .collect();
    let last = dims
        .iter()
        .try_fold(t.offset, |a, &(n, st)| {
            (n - 1).checked_mul(st).and_then(|x| a.checked_add(x))
        })
        .ok_or_else(overflow)?;
    if last >= s.numel {
        let need = last.saturating_add(1).saturating_mul(es as u64);
        return Err(format!(
            "storage data/{key} has {} bytes but the tensor `{name}` needs {need}",
            src.len()
        ));
    }
    // Every address below is at most `last` < storage numel, so plain usize arithmetic is safe.
    let offset = t.offset as usize;
    let dims: Vec<(usize, usize)> = dims
        .iter()
        .map(|&(n, st)| (n as usize, st as usize))
        .collect();

    // Bound the copies before making this one: shared storages and stride-0 views let a small
    // file describe far more tensor bytes than it holds.
    *out_bytes = out_bytes.saturating_add(nbytes as u64);
    let limit = storage_total
        .saturating_mul(MAX_AMPLIFICATION)
        .saturating_add(AMPLIFICATION_SLACK);
    if *out_bytes > limit {
        return Err(format!(
            "tensors add up to {} bytes (at `{name}`) from {} bytes of storage (more than {MAX_AMPLIFICATION}x): refusing a corrupted or hostile file",
            *out_bytes, storage_total
        ));
    }
    let mut data = Vec::new();
    data.try_reserve_exact(nbytes)
        .map_err(|_| format!("tensor `{name}`: cannot allocate {nbytes} bytes"))?;

    let mut expect_stride = 1usize;
    let contiguous = dims.iter().rev().all(|&(n, st)| {
        let ok = st == expect_stride;
        expect_stride *= n;
        ok
    });
    if contiguous {
        data.extend_from_slice(&src[offset * es..(offset + numel) * es]);
    } else {
        // Walk every index but the innermost; copy the innermost run in one go when it is dense.
        let (inner_n, inner_st) = dims[dims.len() - 1];
        let outer = &dims[..dims.len() - 1];
        let mut idx = vec![0usize; outer.len()];
        let mut base = offset;
        for _ in 0..numel / inner_n {
            if inner_st == 1 {
                data.extend_from_slice(&src[base * es..(base + inner_n) * es]);
            } else {
                for j in 0..inner_n {
                    let e = (base + j * inner_st) * es;
                    data.extend_from_slice(&src[e..e + es]);
                }
            }
            for d in (0..outer.len()).rev() {
                idx[d] += 1;
                base += outer[d].1;
                if idx[d] < outer[d].0 {
                    break;
                }
                base -= outer[d].1 * outer[d].0;
                idx[d] = 0;
            }
        }
    }
    debug_assert_eq!(data.len(), nbytes);
    Ok(PtTensor { dtype, shape, data })
}

#[cfg(test)]
mod tests {
    use super::super::read_pt_bytes;
    use super::super::tests::{err, f32s, zip_pt, P};

    #[test]
    fn gathers_non_contiguous_views() {
        let mut p = P::new();
        p.ordered_dict().op(b'(');
        // Every other element starting at 1, plus a transpose, plus a 0-d element, all sharing
        // storage "0".
        p.str("strided")
            .tensor("FloatStorage", "0", 6, 1, &[2], &[2]);
        p.str("transposed")
            .tensor("FloatStorage", "0", 6, 0, &[3, 2], &[1, 3]);
        p.str("scalar").tensor("FloatStorage", "0", 6, 4, &[], &[]);
        p.str("rows")
            .tensor("FloatStorage", "0", 6, 3, &[1, 3], &[99, 1]);
        p.str("expanded")
            .tensor("FloatStorage", "0", 6, 2, &[2, 2], &[0, 1]);
        p.str("empty")
            .tensor("FloatStorage", "0", 6, 0, &[0, 5], &[5, 1]);
        let pkl = p.op(b'u').stop();
        let file = zip_pt(&pkl, &[("0", f32s(&[10.0, 11.0, 12.0, 13.0, 14.0, 15.0]))]);
        let m = read_pt_bytes(&file, "head.pt").unwrap();
        assert_eq!(m["strided"].to_f32(), [11.0, 13.0]);
        // storage viewed as [[10,11,12],[13,14,15]], transposed -> [[10,13],[11,14],[12,15]]
        assert_eq!(m["transposed"].shape, [3, 2]);
        assert_eq!(
            m["transposed"].to_f32(),
            [10.0, 13.0, 11.0, 14.0, 12.0, 15.0]
        );
        assert_eq!(m["scalar"].shape, Vec::<usize>::new());
        assert_eq!(m["scalar"].to_f32(), [14.0]);
        assert_eq!(m["rows"].to_f32(), [13.0, 14.0, 15.0]);
        assert_eq!(m["expanded"].to_f32(), [12.0, 13.0, 12.0, 13.0]);
        assert_eq!(m["empty"].shape, [0, 5]);
        assert!(m["empty"].data.is_empty());
    }

    #[test]
    fn missing_storage_is_an_error() {
        let mut p = P::new();
        p.ordered_dict().op(b'(');
        p.str("a").tensor("FloatStorage", "0", 1, 0, &[1], &[1]);
        p.str("b").tensor("FloatStorage", "3", 1, 0, &[1], &[1]);
        let file = zip_pt(&p.op(b'u').stop(), &[("0", f32s(&[1.0]))]);
        assert_eq!(err(&file), "head.pt: tensor storage data/3 is missing");
    }

    #[test]
    fn storage_size_and_bounds_are_checked() {
        let mut p = P::new();
        p.ordered_dict()
            .op(b'(')
            .str("a")
            .tensor("FloatStorage", "0", 4, 0, &[4], &[1]);
        let file = zip_pt(&p.op(b'u').stop(), &[("0", vec![0; 12])]);
        let e = err(&file);
        assert!(
            e.starts_with("head.pt: storage data/0 has 12 bytes but the tensor needs 16"),
            "{e}"
        );

        let mut p = P::new();
        p.ordered_dict()
            .op(b'(')
            .str("a")
            .tensor("FloatStorage", "0", 4, 2, &[2], &[2]);
        let file = zip_pt(&p.op(b'u').stop(), &[("0", vec![0; 16])]);
        let e = err(&file);
        assert!(
            e.contains("storage data/0 has 16 bytes but the tensor `a` needs 20"),
            "{e}"
        );
    }

    #[test]
    fn unsupported_dtype_names_tensor_and_storage() {
        let mut p = P::new();
        p.ordered_dict()
            .op(b'(')
            .str("bn.num_batches_tracked")
            .tensor("LongStorage", "0", 1, 0, &[], &[]);
        let file = zip_pt(&p.op(b'u').stop(), &[("0", vec![0; 8])]);
        let e = err(&file);
        assert!(
            e.contains("`bn.num_batches_tracked`") && e.contains("torch.LongStorage"),
            "{e}"
        );
    }

    #[test]
    fn huge_shapes_strides_offsets_and_counts_are_refused() {
        let big = 1i64 << 62;
        // (storage numel, offset, shape, stride, expected error)
        type Case<'a> = (i64, i64, &'a [i64], &'a [i64], &'a str);
        let cases: [Case; 7] = [
            (4, 0, &[big, 8], &[8, 1], "overflows"),
            (4, 0, &[2, 2], &[i64::MAX, 1], "needs"),
            (4, big, &[1], &[1], "needs"),
            (4, 4, &[1], &[1], "needs"),
            (4, 3, &[2], &[1], "needs"),
            (big, 0, &[1], &[1], "overflows"),
            (
                i64::MAX,
                0,
                &[i64::MAX, i64::MAX, 0],
                &[1, 1, 1],
                "overflows",
            ),
        ];
        for (numel, offset, shape, stride, want) in cases {
            let mut p = P::new();
            p.ordered_dict().op(b'(');
            p.str("blk.w")
                .tensor("FloatStorage", "0", numel, offset, shape, stride);
            let file = zip_pt(&p.op(b'u').stop(), &[("0", f32s(&[1.0, 2.0, 3.0, 4.0]))]);
            let e = err(&file);
            assert!(
                e.contains(want) && e.contains("`blk.w`"),
                "{shape:?} {stride:?} {offset}: {e}"
            );
        }
    }
}
