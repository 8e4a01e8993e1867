//! Named tensors from memory-mapped safetensors files and safely-read `.pt` files, kept in their
//! stored dtype until a backend uploads them.

use super::pt;
use crate::dtype::DType;
use crate::ops::HostWeight;
use anyhow::{anyhow, bail, Context, Result};
use memmap2::Mmap;
use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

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
}

impl TensorInfo {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

#[derive(Default)]
pub struct WeightStore {
    /// Serve any requested tensor with seeded random values of the requested shape and dtype
    /// (`--random-weights`: real shapes without downloading a checkpoint).
    random: Option<(u64, DType)>,
    maps: Vec<Mmap>,
    owned: Vec<Vec<u8>>,
    files: Vec<PathBuf>,
    tensors: HashMap<String, TensorInfo>,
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

impl WeightStore {
    pub fn new() -> Self {
        Self::default()
    }

    /// Memory-map a safetensors file and register its tensors under `prefix`. The header and
    /// every tensor's byte range are validated now, so a truncated file fails here with its name.
    pub fn add_safetensors(&mut self, path: &Path, prefix: &str) -> Result<usize> {
        let file =
            std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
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
        for (name, view) in st.tensors() {
            let dtype = dtype_of(view.dtype(), &name, path)?;
            let data = view.data();
            let off = data.as_ptr() as usize - base;
            let key = format!("{prefix}{name}");
            self.tensors.insert(
                key,
                TensorInfo {
                    dtype,
                    shape: view.shape().to_vec(),
                    source: Source::Mapped(map_idx, off, data.len()),
                    file: file_idx,
                },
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
                TensorInfo {
                    dtype: t.dtype,
                    shape: t.shape,
                    source: Source::Owned(self.owned.len() - 1),
                    file: file_idx,
                },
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

    /// Register a host tensor (random weights, tests).
    pub fn insert(&mut self, name: &str, dtype: DType, shape: Vec<usize>, bytes: Vec<u8>) {
        self.owned.push(bytes);
        if self.files.is_empty() {
            self.files.push(PathBuf::from("<generated>"));
        }
        self.tensors.insert(
            name.to_string(),
            TensorInfo {
                dtype,
                shape,
                source: Source::Owned(self.owned.len() - 1),
                file: 0,
            },
        );
    }

    /// A store that invents every tensor it is asked for (see `random`). Optional parts are
    /// present, and the action head has OFT's two residual blocks.
    pub fn random(seed: u64, dtype: DType) -> Self {
        WeightStore {
            random: Some((seed, dtype)),
            ..Default::default()
        }
    }

    /// A random store whose tensors are all zeros (calloc'd, never touched): for counting
    /// parameters and FLOPs without paying for random generation.
    pub fn shapes_only(dtype: DType) -> Self {
        WeightStore {
            random: Some((u64::MAX, dtype)),
            ..Default::default()
        }
    }

    pub fn is_random(&self) -> bool {
        self.random.is_some()
    }

    pub fn contains(&self, name: &str) -> bool {
        if self.random.is_some() {
            return !name.contains("mlp_resnet_blocks.")
                || name.contains("mlp_resnet_blocks.0.")
                || name.contains("mlp_resnet_blocks.1.");
        }
        self.tensors.contains_key(name)
    }

    /// Seeded values for a random-weights tensor: matrices U(±1/√fan_in), norm weights ≈ 1,
    /// LayerScale ≈ 0.1, everything else small.
    fn invent(&self, name: &str, shape: &[usize]) -> Vec<f32> {
        let (seed, _) = self.random.expect("random store");
        let h = name.bytes().fold(seed ^ 0xcbf2_9ce4_8422_2325, |h, b| {
            (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
        });
        let mut rng = crate::rng::SplitMix64::new(h);
        let n: usize = shape.iter().product();
        let fan_in = if shape.len() >= 2 {
            shape[1..].iter().product::<usize>()
        } else {
            1
        };
        if shape.len() >= 2 && name.ends_with("weight") {
            // Large matrices in parallel blocks, each seeded from the name and block index.
            use rayon::prelude::*;
            const BLOCK: usize = 1 << 20;
            let scale = 1.0 / (fan_in as f32).sqrt();
            let mut out = vec![0.0f32; n];
            out.par_chunks_mut(BLOCK).enumerate().for_each(|(i, c)| {
                let mut r = crate::rng::SplitMix64::new(h ^ (i as u64).wrapping_mul(0x9E37_79B9));
                for v in c.iter_mut() {
                    *v = r.uniform() * scale;
                }
            });
            out
        } else if name.ends_with("norm.weight")
            || name.contains("norm1.weight")
            || name.contains("norm2.weight")
            || name.contains("layernorm.weight")
            || name.contains("layer_norm") && name.ends_with("weight")
            || name.contains("ffn.0.weight")
            || name.contains("norm_") && name.ends_with("weight")
        {
            rng.vec(n, 0.1).into_iter().map(|v| 1.0 + v).collect()
        } else if name.contains(".ls1.") || name.contains(".ls2.") {
            rng.vec(n, 0.05).into_iter().map(|v| 0.1 + v).collect()
        } else {
            rng.vec(n, 0.02)
        }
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
            self.random.is_none(),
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
        let need = t.numel() * t.dtype.size_bytes();
        if self.bytes(t).len() != need {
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

    /// A matrix viewed as `[rows, cols]`: `shape` must be the stored shape (e.g. a conv kernel
    /// `[D, C, p, p]` viewed as `[D, C·p·p]`).
    pub fn matrix(
        &self,
        name: &str,
        shape: &[usize],
        rows: usize,
        cols: usize,
    ) -> Result<HostWeight<'_>> {
        if let Some((seed, dtype)) = self.random {
            if seed == u64::MAX {
                return HostWeight::new(
                    dtype,
                    rows,
                    cols,
                    Cow::Owned(vec![0u8; rows * cols * dtype.size_bytes()]),
                );
            }
            return Ok(HostWeight::from_f32(
                dtype,
                rows,
                cols,
                &self.invent(name, shape),
            ));
        }
        let t = self.info(name)?;
        self.check_shape(name, t, shape)?;
        debug_assert_eq!(rows * cols, t.numel());
        HostWeight::new(t.dtype, rows, cols, Cow::Borrowed(self.bytes(t)))
    }

    /// A `Linear(in→out)` weight `[out, in]`.
    pub fn linear(&self, name: &str, out_dim: usize, in_dim: usize) -> Result<HostWeight<'_>> {
        self.matrix(name, &[out_dim, in_dim], out_dim, in_dim)
    }

    /// Any tensor of the given shape, widened to f32.
    pub fn f32s(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        if let Some((seed, dtype)) = self.random {
            if seed == u64::MAX {
                return Ok(vec![0.0; shape.iter().product()]);
            }
            return Ok(self
                .invent(name, shape)
                .into_iter()
                .map(|v| dtype.round_trip(v))
                .collect());
        }
        let t = self.info(name)?;
        self.check_shape(name, t, shape)?;
        Ok(t.dtype.decode(self.bytes(t)))
    }

    /// Total bytes and element count per name prefix (for `inspect`).
    pub fn totals(&self, prefix: &str) -> (usize, usize) {
        self.tensors
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .fold((0, 0), |(b, n), (_, t)| {
                (b + t.numel() * t.dtype.size_bytes(), n + t.numel())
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
