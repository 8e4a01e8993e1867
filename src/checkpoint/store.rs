//! Named tensors from memory-mapped safetensors files and safely-read `.pt` files, kept in their
//! stored dtype until a backend uploads them.

use super::pt;
use super::random::{Init, RandomWeights};
use crate::dtype::DType;
use crate::ops::HostWeight;
use anyhow::{anyhow, bail, Context, Result};
use memmap2::Mmap;
use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Where a tensor's bytes live.
#[derive(Clone, Debug)]
enum Source {
    /// `(file index, byte offset, byte length)` in a memory map.
    Mapped(usize, usize, usize),
    /// Index into the owned buffers (tensors read from `.pt` files).
    Owned(usize),
}

#[derive(Clone, Debug)]
pub struct TensorInfo {
    pub dtype: DType,
    pub shape: Vec<usize>,
    source: Source,
    file: usize,
    /// Set once the values were found finite, so a tensor read twice is scanned once.
    finite: OnceLock<()>,
}

impl TensorInfo {
    fn new(dtype: DType, shape: Vec<usize>, source: Source, file: usize) -> Self {
        TensorInfo {
            dtype,
            shape,
            source,
            file,
            finite: OnceLock::new(),
        }
    }

    /// Element count (saturating: the readers refuse shapes whose byte count overflows).
    pub fn numel(&self) -> usize {
        self.shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .unwrap_or(usize::MAX)
    }

    /// Bytes held (a block-quantized matrix's scales and padding included).
    pub fn byte_len(&self) -> Option<usize> {
        match (self.dtype.is_quantized(), self.shape.as_slice()) {
            (true, &[r, c]) => r.checked_mul(self.dtype.row_bytes(c)),
            (true, _) => None,
            (false, _) => self.numel().checked_mul(self.dtype.size_bytes()),
        }
    }
}

#[derive(Default)]
pub struct WeightStore {
    /// Serve any requested tensor with invented values of the requested shape and dtype
    /// (`--random-weights`: real shapes without downloading a checkpoint).
    random: Option<RandomWeights>,
    maps: Vec<Mmap>,
    owned: Vec<Vec<u8>>,
    files: Vec<PathBuf>,
    tensors: HashMap<String, TensorInfo>,
    /// Quantize the float weights `tacfilm quantize` would ([`crate::checkpoint::quantize::quantizes`]) as
    /// they are read (`--random-weights PRESET:q8`: a quantized random-weights model without
    /// writing a checkpoint first).
    quantize: Option<DType>,
}

fn dtype_of(d: safetensors::Dtype, key: &str, file: &Path) -> Result<DType> {
    Ok(match d {
        safetensors::Dtype::F32 => DType::F32,
        safetensors::Dtype::F16 => DType::F16,
        safetensors::Dtype::BF16 => DType::BF16,
        other => bail!(
            "{}: tensor {key} has dtype {other:?}; only f32, f16 and bf16 are supported",
            file.display()
        ),
    })
}

/// A safetensors file's tensor shapes and its `__metadata__`, from the header alone (no tensor
/// is read).
pub fn safetensors_header_full(
    path: &Path,
) -> Result<(HashMap<String, Vec<usize>>, HashMap<String, String>)> {
    super::check_regular_file(path, super::MAX_SAFETENSORS_BYTES)?;
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    // SAFETY: read-only, and only the header is looked at.
    let map = unsafe { Mmap::map(&file) }.with_context(|| format!("mapping {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&map).map_err(|e| {
        anyhow!(
            "{}: not a valid safetensors file ({e}); truncated or corrupt?",
            path.display()
        )
    })?;
    let shapes = meta
        .tensors()
        .into_iter()
        .map(|(k, info)| (k, info.shape.clone()))
        .collect();
    Ok((shapes, meta.metadata().clone().unwrap_or_default()))
}

/// [`safetensors_header_full`]'s shapes.
pub fn safetensors_header(path: &Path) -> Result<HashMap<String, Vec<usize>>> {
    Ok(safetensors_header_full(path)?.0)
}

impl WeightStore {
    pub fn new() -> Self {
        Self::default()
    }

    /// Memory-map a safetensors file and register its tensors under `prefix`. The header and
    /// every tensor's byte range are validated now, so a truncated file fails here with its name.
    pub fn add_safetensors(&mut self, path: &Path, prefix: &str) -> Result<usize> {
        self.add_safetensors_mapped(path, &|name| Ok(format!("{prefix}{name}")))
    }

    /// [`WeightStore::add_safetensors`] with each key mapped by `rename` (which may refuse a
    /// key with an error naming it).
    pub fn add_safetensors_mapped(
        &mut self,
        path: &Path,
        rename: &dyn Fn(&str) -> Result<String>,
    ) -> Result<usize> {
        // Before opening: opening a FIFO blocks, and mapping a device is not reading a file.
        super::check_regular_file(path, super::MAX_SAFETENSORS_BYTES)?;
        let file =
            std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
        if !file.metadata().is_ok_and(|m| m.is_file()) {
            bail!("{}: not a regular file", path.display());
        }
        // SAFETY: the map is read-only and the file is not modified while we hold it (a
        // checkpoint is not rewritten under a running policy).
        let map =
            unsafe { Mmap::map(&file) }.with_context(|| format!("mapping {}", path.display()))?;
        let st = safetensors::SafeTensors::deserialize(&map).map_err(|e| {
            anyhow!(
                "{}: not a valid safetensors file ({e}); truncated or corrupt?",
                path.display()
            )
        })?;
        let base = map.as_ptr() as usize;
        let file_idx = self.files.len();
        let map_idx = self.maps.len();
        let mut n = 0;
        // Block-quantized weights are stored as data + scale pairs (crate::quant), joined here.
        let (_, header) = safetensors::SafeTensors::read_metadata(&map)
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        let quant = crate::checkpoint::quantize::file_entries(header.metadata().as_ref())
            .with_context(|| path.display().to_string())?;
        let parts: std::collections::HashSet<String> = quant
            .iter()
            .flat_map(|(x, d, _, _)| {
                let (a, b, _) = crate::checkpoint::quantize::file_names(*d, x);
                [a, b]
            })
            .collect();
        for (x, dtype, rows, cols) in &quant {
            let (dn, sn, _) = crate::checkpoint::quantize::file_names(*dtype, x);
            let get = |k: &str| {
                st.tensor(k)
                    .map_err(|e| anyhow!("{}: quantized {x}: {k}: {e}", path.display()))
            };
            let (d, s) = (get(&dn)?, get(&sn)?);
            let want = if *dtype == DType::Q8_0 {
                safetensors::Dtype::I8
            } else {
                safetensors::Dtype::U8
            };
            if d.dtype() != want || s.dtype() != safetensors::Dtype::F16 {
                bail!(
                    "{}: {dn} is {:?} and {sn} {:?}; {dtype} wants {want:?} and F16",
                    path.display(),
                    d.dtype(),
                    s.dtype()
                );
            }
            let bytes = crate::checkpoint::quantize::join(
                *dtype,
                *rows,
                *cols,
                (d.shape(), d.data()),
                (s.shape(), s.data()),
                &format!("{}: {x}", path.display()),
            )?;
            let key = rename(x).with_context(|| path.display().to_string())?;
            self.owned.push(bytes);
            self.tensors.insert(
                key,
                TensorInfo::new(
                    *dtype,
                    vec![*rows, *cols],
                    Source::Owned(self.owned.len() - 1),
                    file_idx,
                ),
            );
            n += 1;
        }
        for (name, view) in st.tensors() {
            if parts.contains(&name) {
                continue;
            }
            let dtype = dtype_of(view.dtype(), &name, path)?;
            let data = view.data();
            let off = data.as_ptr() as usize - base;
            let key = rename(&name).with_context(|| path.display().to_string())?;
            self.tensors.insert(
                key,
                TensorInfo::new(
                    dtype,
                    view.shape().to_vec(),
                    Source::Mapped(map_idx, off, data.len()),
                    file_idx,
                ),
            );
            n += 1;
        }
        drop(st);
        self.maps.push(map);
        self.files.push(path.to_path_buf());
        Ok(n)
    }

    /// Read a `.pt` state dict (never executing its pickle) and register its tensors under
    /// `prefix`, dropping DDP's `module.` prefix.
    pub fn add_pt(&mut self, path: &Path, prefix: &str) -> Result<usize> {
        self.add_pt_mapped(path, &|name| format!("{prefix}{name}"))
    }

    /// [`WeightStore::add_pt`] with each name (after dropping `module.`) mapped by `rename`.
    pub fn add_pt_mapped(&mut self, path: &Path, rename: &dyn Fn(&str) -> String) -> Result<usize> {
        let tensors = pt::read_pt(path)?;
        let file_idx = self.files.len();
        self.files.push(path.to_path_buf());
        let n = tensors.len();
        for (name, t) in tensors {
            let name = rename(name.strip_prefix("module.").unwrap_or(&name));
            self.owned.push(t.data);
            self.tensors.insert(
                name,
                TensorInfo::new(
                    t.dtype,
                    t.shape,
                    Source::Owned(self.owned.len() - 1),
                    file_idx,
                ),
            );
        }
        Ok(n)
    }

    /// `.pt` or `.safetensors`, by extension.
    pub fn add_file(&mut self, path: &Path, prefix: &str) -> Result<usize> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("safetensors") => self.add_safetensors(path, prefix),
            _ => self.add_pt(path, prefix),
        }
    }

    /// Register a host tensor (tests).
    pub fn insert(&mut self, name: &str, dtype: DType, shape: Vec<usize>, bytes: Vec<u8>) {
        self.owned.push(bytes);
        if self.files.is_empty() {
            self.files.push(PathBuf::from("<generated>"));
        }
        self.tensors.insert(
            name.to_string(),
            TensorInfo::new(dtype, shape, Source::Owned(self.owned.len() - 1), 0),
        );
    }

    /// A store that invents every tensor it is asked for, from `seed` and the tensor's name
    /// (see [`RandomWeights`]). Which optional parts it has is the model's declaration (see
    /// [`WeightStore::has`]).
    pub fn random(seed: u64, dtype: DType) -> Self {
        WeightStore {
            random: Some(RandomWeights::seeded(seed, dtype)),
            ..Default::default()
        }
    }

    /// A random store whose tensors are all zeros (calloc'd, never touched): for counting
    /// parameters and FLOPs without paying for random generation.
    pub fn shapes_only(dtype: DType) -> Self {
        WeightStore {
            random: Some(RandomWeights::zeros(dtype)),
            ..Default::default()
        }
    }

    pub fn is_random(&self) -> bool {
        self.random.is_some()
    }

    /// Whether the checkpoint holds the tensor `key`: how the model finds which of its
    /// optional parts (and which of a tensor's alternative names) a checkpoint has. A random
    /// store holds no tensors of its own and answers `generated`, the model's declaration of
    /// whether a generated checkpoint has that part.
    pub fn has(&self, key: &str, generated: bool) -> bool {
        // Tensors inserted into a random store (training's fresh adapters) are held for real.
        self.tensors.contains_key(key) || (self.random.is_some() && generated)
    }

    pub fn names(&self) -> impl Iterator<Item = &String> {
        self.tensors.keys()
    }

    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    pub fn info(&self, name: &str) -> Result<&TensorInfo> {
        anyhow::ensure!(
            self.random.is_none() || self.tensors.contains_key(name),
            "random-weights store has no stored tensor `{name}`"
        );
        self.tensors.get(name).ok_or_else(|| {
            let files: Vec<_> = self
                .files
                .iter()
                .map(|f| {
                    f.file_name()
                        .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
                })
                .collect();
            anyhow!("missing weight `{name}` (looked in {})", files.join(", "))
        })
    }

    /// The bytes tensor `name` takes in its stored dtype: what reading it for an upload costs
    /// (the load's progress counts these). A random store answers for the tensor of `shape`
    /// it would generate.
    pub fn tensor_bytes(&self, name: &str, shape: &[usize]) -> Result<u64> {
        let (numel, dtype) = match &self.random {
            Some(r) => (
                shape
                    .iter()
                    .try_fold(1usize, |a, &d| a.checked_mul(d))
                    .unwrap_or(usize::MAX),
                r.dtype(),
            ),
            None => {
                let t = self.info(name)?;
                (t.numel(), t.dtype)
            }
        };
        if dtype.is_quantized() && shape.len() == 2 {
            return Ok(dtype.bytes_for(shape[0], shape[1]) as u64);
        }
        Ok((numel as u64).saturating_mul(dtype.size_bytes() as u64))
    }

    fn bytes(&self, t: &TensorInfo) -> &[u8] {
        match t.source {
            Source::Mapped(m, off, len) => &self.maps[m][off..off + len],
            Source::Owned(i) => &self.owned[i],
        }
    }

    fn file_name(&self, t: &TensorInfo) -> String {
        self.files[t.file].display().to_string()
    }

    fn check_shape(&self, name: &str, t: &TensorInfo, want: &[usize]) -> Result<()> {
        if t.shape != want {
            bail!(
                "weight `{name}` in {} has shape {:?}, expected {:?} (does the config match the weights?)",
                self.file_name(t),
                t.shape,
                want
            );
        }
        let need = t.byte_len();
        if need != Some(self.bytes(t).len()) {
            bail!(
                "weight `{name}` in {}: {} bytes for shape {:?} {}",
                self.file_name(t),
                self.bytes(t).len(),
                t.shape,
                t.dtype
            );
        }
        Ok(())
    }

    /// Refuse NaN and ±Inf. They do not fail loudly downstream: a ReLU turns NaN into 0 and
    /// the policy emits a constant, plausible action chunk. Every accessor that hands weights
    /// to a backend (CPU or GPU upload) goes through here; the scan is parallel and reads
    /// only exponent bits, and each tensor is scanned once.
    fn check_finite(&self, name: &str, t: &TensorInfo) -> Result<()> {
        if t.finite.get().is_some() {
            return Ok(());
        }
        let bytes = self.bytes(t);
        if let Some(i) = t.dtype.first_non_finite(bytes) {
            let es = t.dtype.size_bytes();
            let v = t.dtype.decode(&bytes[i * es..(i + 1) * es])[0];
            let what = if v.is_nan() {
                "NaN"
            } else if v > 0.0 {
                "+Inf"
            } else {
                "-Inf"
            };
            bail!(
                "weight `{name}` in {} holds {what} at element {i} (shape {:?} {}): refusing a corrupt checkpoint",
                self.file_name(t),
                t.shape,
                t.dtype
            );
        }
        let _ = t.finite.set(());
        Ok(())
    }

    /// A matrix viewed as `[rows, cols]`: `shape` must be the stored shape (e.g. a conv kernel
    /// `[D, C, p, p]` viewed as `[D, C·p·p]`).
    pub fn matrix(
        &self,
        name: &str,
        shape: &[usize],
        rows: usize,
        cols: usize,
    ) -> Result<HostWeight<'_>> {
        if let Some(r) = self
            .random
            .as_ref()
            .filter(|_| !self.tensors.contains_key(name))
        {
            return Ok(self.maybe_quantize(name, shape, r.matrix(name, shape, rows, cols)));
        }
        let t = self.info(name)?;
        self.check_shape(name, t, shape)?;
        self.check_finite(name, t)?;
        debug_assert_eq!(rows * cols, t.numel());
        if !t.dtype.is_quantized() && self.quantize.is_some() {
            let w = HostWeight::new(t.dtype, rows, cols, Cow::Borrowed(self.bytes(t)))?;
            return Ok(self.maybe_quantize(name, shape, w));
        }
        if t.dtype.is_quantized() && t.shape != [rows, cols] {
            bail!(
                "weight `{name}` in {} is {} [{}, {}], quantized by rows: it cannot be viewed as [{rows}, {cols}]",
                self.file_name(t),
                t.dtype,
                t.shape[0],
                t.shape[1]
            );
        }
        HostWeight::new(t.dtype, rows, cols, Cow::Borrowed(self.bytes(t)))
    }

    /// Quantize eligible float weights to `dtype` as they are read (see the field's docs).
    pub fn quantize_on_load(&mut self, dtype: DType) -> Result<()> {
        anyhow::ensure!(
            dtype.is_quantized(),
            "quantize on load: {dtype} is not q8_0 or q4_0"
        );
        self.quantize = Some(dtype);
        Ok(())
    }

    /// The block-quantized dtype weights are quantized to as they are read, if any.
    pub fn quantized_on_load(&self) -> Option<DType> {
        self.quantize
    }

    /// `w` (tensor `name` of stored `shape`) quantized when the store quantizes on load.
    fn maybe_quantize<'s>(&self, name: &str, shape: &[usize], w: HostWeight<'s>) -> HostWeight<'s> {
        match self.quantize {
            Some(q)
                if !w.dtype.is_quantized()
                    && shape == [w.rows, w.cols]
                    && crate::checkpoint::quantize::quantizes(name, shape) =>
            {
                HostWeight::from_f32(q, w.rows, w.cols, &w.to_f32())
            }
            _ => w,
        }
    }

    /// A `Linear(in→out)` weight `[out, in]`.
    pub fn linear(&self, name: &str, out_dim: usize, in_dim: usize) -> Result<HostWeight<'_>> {
        self.matrix(name, &[out_dim, in_dim], out_dim, in_dim)
    }

    /// Any tensor of the given shape, widened to f32. `init` says how a random store draws it
    /// (a norm's weight, LayerScale, a bias); stored tensors are read as they are.
    pub fn f32s(&self, name: &str, shape: &[usize], init: Init) -> Result<Vec<f32>> {
        if let Some(r) = self
            .random
            .as_ref()
            .filter(|_| !self.tensors.contains_key(name))
        {
            return Ok(r.f32s(name, shape, init));
        }
        let t = self.info(name)?;
        self.check_shape(name, t, shape)?;
        self.check_finite(name, t)?;
        if t.dtype.is_quantized() {
            let mut v = vec![0.0; t.numel()];
            t.dtype.decode_rows_into(self.bytes(t), t.shape[1], &mut v);
            return Ok(v);
        }
        Ok(t.dtype.decode(self.bytes(t)))
    }

    /// Total bytes and element count per name prefix (for `inspect`).
    pub fn totals(&self, prefix: &str) -> (usize, usize) {
        self.tensors
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .fold((0, 0), |(b, n), (_, t)| {
                (
                    b.saturating_add(t.byte_len().unwrap_or(usize::MAX)),
                    n.saturating_add(t.numel()),
                )
            })
    }

    pub fn dtypes(&self, prefix: &str) -> Vec<DType> {
        let mut v: Vec<DType> = self
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .map(|(_, t)| t.dtype)
            .collect();
        v.sort_by_key(|d| d.name());
        v.dedup();
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_value(dtype: DType, at: usize, bits: u32) -> WeightStore {
        let es = dtype.size_bytes();
        let mut bytes = dtype.encode(&[0.5, -1.0, 2.0, 0.0, 3.0, 1e-3]);
        bytes[at * es..(at + 1) * es].copy_from_slice(&bits.to_le_bytes()[..es]);
        let mut s = WeightStore::new();
        s.insert("blk.0.fc.weight", dtype, vec![2, 3], bytes);
        s
    }

    #[test]
    fn non_finite_weights_are_refused_by_every_accessor() {
        let cases = [
            (DType::F32, f32::NAN.to_bits(), "NaN"),
            (DType::F32, f32::INFINITY.to_bits(), "+Inf"),
            (DType::F32, f32::NEG_INFINITY.to_bits(), "-Inf"),
            (DType::F32, 0x7f80_0001, "NaN"),
            (DType::F16, 0x7c00, "+Inf"),
            (DType::F16, 0xfe00, "NaN"),
            (DType::BF16, 0x7f80, "+Inf"),
            (DType::BF16, 0xff80, "-Inf"),
            (DType::BF16, 0x7fc1, "NaN"),
        ];
        for (dtype, bits, what) in cases {
            for at in [0, 4, 5] {
                let s = with_value(dtype, at, bits);
                let errs = [
                    s.linear("blk.0.fc.weight", 2, 3).map(|_| ()),
                    s.matrix("blk.0.fc.weight", &[2, 3], 1, 6).map(|_| ()),
                    s.f32s("blk.0.fc.weight", &[2, 3], Init::Small).map(|_| ()),
                ];
                for e in errs {
                    let e = e.expect_err("a non-finite weight was accepted").to_string();
                    assert!(
                        e.contains("`blk.0.fc.weight`")
                            && e.contains("<generated>")
                            && e.contains(what)
                            && e.contains(&format!("element {at}"))
                            && !e.contains('\n'),
                        "{dtype} {bits:#x}: {e}"
                    );
                }
            }
        }
    }

    #[test]
    fn finite_extremes_are_accepted() {
        for (dtype, bits) in [
            (DType::F32, f32::MAX.to_bits()),
            (DType::F32, f32::MIN.to_bits()),
            (DType::F32, 1),
            (DType::F32, 0x8000_0000),
            (DType::F16, 0x7bff),
            (DType::F16, 0xfbff),
            (DType::F16, 0x0001),
            (DType::BF16, 0x7f7f),
            (DType::BF16, 0xff7f),
            (DType::BF16, 0x0001),
        ] {
            let s = with_value(dtype, 2, bits);
            s.linear("blk.0.fc.weight", 2, 3).unwrap();
            s.f32s("blk.0.fc.weight", &[2, 3], Init::Small).unwrap();
        }
    }

    #[test]
    fn random_stores_are_not_checked() {
        for dtype in DType::ALL {
            for s in [
                WeightStore::random(7, dtype),
                WeightStore::shapes_only(dtype),
            ] {
                let w = s.linear("blk.0.fc.weight", 64, 32).unwrap();
                assert!(w.to_f32().iter().all(|v| v.is_finite()));
                s.f32s("blk.0.norm.weight", &[32], Init::Norm).unwrap();
            }
        }
    }

    /// `cargo test --release --lib finiteness_check_throughput -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn finiteness_check_throughput() {
        for dtype in DType::ALL {
            let n = (1usize << 30) / dtype.size_bytes();
            let bytes = dtype.encode(&vec![0.25f32; n]);
            let t = std::time::Instant::now();
            for _ in 0..3 {
                assert_eq!(dtype.first_non_finite(std::hint::black_box(&bytes)), None);
            }
            let s = t.elapsed().as_secs_f64() / 3.0;
            eprintln!(
                "{dtype}: 1 GiB checked in {:.1} ms ({:.1} GB/s)",
                s * 1e3,
                1.0737 / s
            );
        }
        // Through the store, on a mapped 1 GiB bf16 file (16 tensors of [4096, 8192]), next to
        // copying the same bytes once (the least an upload does).
        let dir = std::env::temp_dir().join(format!("tacfilm-finite-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("big.safetensors");
        let data = DType::BF16.encode(&vec![0.25f32; 4096 * 8192]);
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = (0..16)
            .map(|i| {
                let v = safetensors::tensor::TensorView::new(
                    safetensors::Dtype::BF16,
                    vec![4096, 8192],
                    &data,
                )
                .unwrap();
                (format!("w{i}"), v)
            })
            .collect();
        safetensors::serialize_to_file(views, None, &path).unwrap();
        let mut s = WeightStore::new();
        s.add_safetensors(&path, "").unwrap();
        let copy = |s: &WeightStore| {
            let t = std::time::Instant::now();
            let mut sum = 0usize;
            for i in 0..16 {
                let info = s.info(&format!("w{i}")).unwrap();
                sum += std::hint::black_box(s.bytes(info).to_vec()).len();
            }
            assert_eq!(sum, 1 << 30);
            t.elapsed().as_secs_f64() * 1e3
        };
        let check = |s: &WeightStore| {
            let t = std::time::Instant::now();
            for i in 0..16 {
                s.linear(&format!("w{i}"), 4096, 8192).unwrap();
            }
            t.elapsed().as_secs_f64() * 1e3
        };
        copy(&s); // page the file in
        let c = copy(&s);
        let first = check(&s);
        let again = check(&s);
        eprintln!(
            "store, 1 GiB bf16 mapped: copy {c:.1} ms, finiteness check {first:.1} ms (again: {again:.2} ms, cached)"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
