//! Writing a safetensors file: atomically, and the same tensors and metadata always as the
//! same bytes.
//!
//! The `safetensors` crate keeps a file's `__metadata__` in a `HashMap` and writes it in that
//! map's order, which is seeded afresh in every process: two runs that computed the same
//! training state wrote different files (`step` before `seed`, or after). The map is rewritten
//! in key order once the file is written, in place: the same entries, the same escaping (both
//! are serde_json's), so the same length, and every tensor's offset stays where it was.

use anyhow::{anyhow, bail, ensure, Context, Result};
use safetensors::tensor::TensorView;
use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

/// Writes `tensors` and `metadata` to `path` as safetensors, atomically (through
/// [`crate::files::commit_temp`]), the metadata in key order.
pub fn write_safetensors(
    path: &Path,
    tensors: Vec<(String, TensorView<'_>)>,
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let tmp = crate::files::temp_for(path);
    let written = safetensors::serialize_to_file(tensors, metadata, &tmp)
        .map_err(|e| anyhow!("writing {}: {e}", path.display()))
        .and_then(|()| sort_metadata_in_place(&tmp));
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    crate::files::commit_temp(&tmp, path)
}

/// The header as safetensors writes it opens with the metadata object, when there is one.
const METADATA_OPENING: &[u8] = b"{\"__metadata__\":";

/// Rewrites the `__metadata__` object of the safetensors file at `path` in key order.
fn sort_metadata_in_place(path: &Path) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .with_context(|| format!("reopening {}", path.display()))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)?;
    let header_len = usize::try_from(u64::from_le_bytes(len))?;
    let mut header = vec![0u8; header_len];
    f.read_exact(&mut header)?;
    let Some(object) = header.strip_prefix(METADATA_OPENING) else {
        return Ok(());
    };
    let mut objects =
        serde_json::Deserializer::from_slice(object).into_iter::<HashMap<String, String>>();
    let map = match objects.next() {
        Some(Ok(m)) => m,
        _ => bail!("{}: its metadata is not a map of strings", path.display()),
    };
    let written_len = objects.byte_offset();
    let sorted = serde_json::to_vec(&map.into_iter().collect::<BTreeMap<_, _>>())?;
    ensure!(
        sorted.len() == written_len,
        "{}: the metadata in key order is {} bytes, as written {written_len}",
        path.display(),
        sorted.len()
    );
    f.seek(SeekFrom::Start((8 + METADATA_OPENING.len()) as u64))?;
    f.write_all(&sorted)
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::Dtype;

    /// Many keys, so that a HashMap's order is all but certain to differ from the sorted one.
    fn metadata() -> HashMap<String, String> {
        (0..40)
            .map(|i| (format!("key.{i}"), format!("value \"{i}\"\n\u{e9}")))
            .collect()
    }

    #[test]
    fn the_same_content_is_the_same_bytes_and_reads_back() {
        let dir = std::env::temp_dir().join(format!("tacfilm-st-write-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let data: Vec<u8> = (0..24u8).collect();
        let write = |name: &str| {
            let view = TensorView::new(Dtype::F32, vec![2, 3], &data).unwrap();
            let p = dir.join(name);
            write_safetensors(&p, vec![("w".into(), view)], Some(metadata())).unwrap();
            std::fs::read(p).unwrap()
        };
        let a = write("a.safetensors");
        // A fresh HashMap per call: a different iteration order within one process too.
        let b = write("b.safetensors");
        assert_eq!(a, b);
        let (_, meta) = safetensors::SafeTensors::read_metadata(&a).unwrap();
        assert_eq!(meta.metadata().clone().unwrap(), metadata());
        let st = safetensors::SafeTensors::deserialize(&a).unwrap();
        assert_eq!(st.tensor("w").unwrap().data(), &data[..]);
        let header_len = u64::from_le_bytes(a[..8].try_into().unwrap()) as usize;
        let header = std::str::from_utf8(&a[8..8 + header_len]).unwrap();
        let keys: Vec<usize> = (0..40)
            .map(|i| header.find(&format!("\"key.{i}\"")).unwrap())
            .collect();
        let mut sorted_names: Vec<String> = (0..40).map(|i| format!("key.{i}")).collect();
        sorted_names.sort();
        let mut by_position: Vec<(usize, String)> = keys
            .iter()
            .enumerate()
            .map(|(i, &p)| (p, format!("key.{i}")))
            .collect();
        by_position.sort();
        let in_file: Vec<String> = by_position.into_iter().map(|(_, n)| n).collect();
        assert_eq!(in_file, sorted_names);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_file_without_metadata_is_left_as_written() {
        let dir = std::env::temp_dir().join(format!("tacfilm-st-plain-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let data = [0u8; 8];
        let view = TensorView::new(Dtype::F32, vec![2], &data).unwrap();
        let p = dir.join("plain.safetensors");
        write_safetensors(&p, vec![("x".into(), view.clone())], None).unwrap();
        let expected = safetensors::serialize(vec![("x".to_string(), view)], None).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), expected);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
