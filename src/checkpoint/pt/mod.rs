//! Reader for PyTorch `.pt` checkpoints (the zip format `torch.save` has written since 1.6)
//! that never executes anything.
//!
//! A `.pt` file is a zip archive holding a pickle (`<prefix>/data.pkl`) plus one raw entry per
//! tensor storage (`<prefix>/data/<key>`). Unpickling with Python imports and calls whatever
//! globals the pickle names, so a hostile checkpoint can run arbitrary code. This module is a
//! small pickle *interpreter* instead: it understands the opcodes `torch.save` emits for
//! tensors and plain containers, resolves only a fixed whitelist of globals to inert markers
//! (nothing is imported or called), and refuses everything else with an error naming the
//! global or opcode.
//!
//! Whitelisted globals: `collections.OrderedDict` (called with no arguments),
//! `torch._utils._rebuild_tensor_v2`, `torch._utils._rebuild_parameter`,
//! `torch._utils._rebuild_parameter_with_state`, and the storage classes `torch.*Storage`
//! (only `FloatStorage`, `HalfStorage` and `BFloat16Storage` can produce a tensor; the others
//! are recognised so the error can name the tensor and its dtype).
//!
//! The zip layer is in `archive`, the interpreter in `pickle`, and the storages and their
//! strided views in `tensor`; this file holds the entry points and puts the tensors together.

mod archive;
mod pickle;
mod tensor;

use std::collections::{BTreeMap, HashMap};
use std::io::Cursor;
use std::path::Path;
use std::rc::Rc;

use anyhow::{anyhow, Result};

use crate::dtype::DType;

use archive::{read_entry, InflateBudget, MAX_PICKLE_BYTES};
use pickle::{TensorRef, Unpickler, Value};
use tensor::{materialize, Storages};

/// One tensor of a state dict, materialised as contiguous little-endian bytes in C order.
#[derive(Clone, Debug, PartialEq)]
pub struct PtTensor {
    pub dtype: DType,
    pub shape: Vec<usize>,
    /// Exactly `shape.iter().product() * dtype.size_bytes()` bytes.
    pub data: Vec<u8>,
}

impl PtTensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// The values widened to f32 (exact for every supported dtype).
    pub fn to_f32(&self) -> Vec<f32> {
        self.dtype.decode(&self.data)
    }
}

/// Read every tensor of a `torch.save`'d state dict. Nested dicts are flattened with `.` joins
/// (`{"model": {"fc1.weight": t}}` becomes `model.fc1.weight`); lists and tuples holding
/// tensors are flattened by index (`layers.0`). Non-tensor leaves (ints, floats, strings,
/// bools, None) are skipped.
pub fn read_pt(path: &Path) -> Result<BTreeMap<String, PtTensor>> {
    let what = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    let cannot = |e: &dyn std::fmt::Display| anyhow!("{what}: cannot read {}: {e}", path.display());
    // A FIFO would block the open and a device would read forever: refuse both first.
    super::check_regular_file(path, super::MAX_PT_BYTES).map_err(|e| cannot(&e))?;
    let file = std::fs::File::open(path).map_err(|e| cannot(&e))?;
    // Mapped, not read: the storages of a stored (uncompressed) archive are used in place.
    // SAFETY: read-only, and a checkpoint is not rewritten under a running policy.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| cannot(&e))?;
    read_pt_bytes(&map, &what)
}

/// [`read_pt`] on an in-memory file; `what` names it in errors.
pub fn read_pt_bytes(bytes: &[u8], what: &str) -> Result<BTreeMap<String, PtTensor>> {
    // Messages from the zip crate could in principle carry newlines; errors stay one line.
    read_archive(bytes, false, &|_| true)
        .map(|(t, _)| t)
        .map_err(|msg| anyhow!("{what}: {}", msg.replace(['\n', '\r'], " ")))
}

/// A released training checkpoint read as [`read_pt`] does, except that its non-tensor
/// objects (optimiser, scheduler, hyper-parameters) are skipped as opaque values instead of
/// refused: the globals of `pickle::opaque_allowed` are accepted as inert markers, nothing is
/// constructed, and every other global is still refused by name. Only tensors whose flattened
/// name passes `keep` are read. Returns the tensors and the opaque globals the file named.
pub fn read_pt_released(
    path: &Path,
    keep: &dyn Fn(&str) -> bool,
) -> Result<(BTreeMap<String, PtTensor>, Vec<String>)> {
    let what = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    let cannot = |e: &dyn std::fmt::Display| anyhow!("{what}: cannot read {}: {e}", path.display());
    super::check_regular_file(path, super::MAX_PT_BYTES).map_err(|e| cannot(&e))?;
    let file = std::fs::File::open(path).map_err(|e| cannot(&e))?;
    // SAFETY: read-only, and a checkpoint is not rewritten while it is converted.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| cannot(&e))?;
    read_released_bytes(&map, &what, keep)
}

/// [`read_pt_released`] on an in-memory file.
pub fn read_released_bytes(
    bytes: &[u8],
    what: &str,
    keep: &dyn Fn(&str) -> bool,
) -> Result<(BTreeMap<String, PtTensor>, Vec<String>)> {
    read_archive(bytes, true, keep)
        .map_err(|msg| anyhow!("{what}: {}", msg.replace(['\n', '\r'], " ")))
}

type Res<T> = std::result::Result<T, String>;

const NOT_ZIP: &str = "not a PyTorch zip archive (legacy or truncated file)";
/// Nesting of dicts/lists below the root that we are willing to walk.
const MAX_DEPTH: usize = 64;
/// Values visited while flattening. Containers can be shared through the memo, so a tiny
/// pickle can describe an exponentially large tree; this bounds the walk.
const MAX_VISITS: usize = 1 << 22;
/// Longest tensor name, and the most bytes all names may add up to (real ones are < 200 each).
const MAX_NAME_BYTES: usize = 4096;
const MAX_TOTAL_NAME_BYTES: u64 = 64 << 20;
/// Bytes of keys and names the walk may build. Visits alone do not bound the work: a few
/// kilobytes of memo-shared dicts with long keys build gigabytes of names.
const MAX_NAME_WORK: u64 = 256 << 20;

fn read_archive(
    bytes: &[u8],
    released: bool,
    keep: &dyn Fn(&str) -> bool,
) -> Res<(BTreeMap<String, PtTensor>, Vec<String>)> {
    let mut zip = zip::ZipArchive::new(Cursor::new(bytes)).map_err(|_| NOT_ZIP.to_string())?;
    // Tensors are copied out of the archive: up to its size, before anything inflates.
    let memory = crate::memory::MemoryBudget::current().map_err(|e| e.to_string())?;
    memory
        .check("reading this archive's tensors", bytes.len() as u64)
        .map_err(|e| e.to_string())?;
    let mut budget = InflateBudget::new(bytes.len(), memory);

    // The top-level folder is named after whatever the file was called when saved, so find
    // data.pkl by suffix; prefer the shallowest one if an archive somehow holds several.
    let pkl_name = zip
        .file_names()
        .filter(|n| *n == "data.pkl" || n.ends_with("/data.pkl"))
        .min_by_key(|n| (n.matches('/').count(), n.to_string()))
        .map(str::to_string)
        .ok_or_else(|| "zip archive has no data.pkl: not a torch.save checkpoint".to_string())?;
    let prefix = pkl_name[..pkl_name.len() - "data.pkl".len()].to_string();

    // Torch before 1.10 wrote no byteorder entry; those files are little-endian.
    let byteorder_name = format!("{prefix}byteorder");
    if zip.index_for_name(&byteorder_name).is_some() {
        let order = read_entry(&mut zip, &byteorder_name, 64, &mut budget)?;
        match String::from_utf8_lossy(&order).trim() {
            "little" => {}
            "big" => return Err("checkpoint was saved on a big-endian machine; only little-endian files are supported".into()),
            other => return Err(format!("unrecognised byteorder entry {other:?}")),
        }
    }

    let pickle = read_entry(&mut zip, &pkl_name, MAX_PICKLE_BYTES, &mut budget)?;
    let mut unpickler = if released {
        Unpickler::released(&pickle)
    } else {
        Unpickler::new(&pickle)
    };
    let root = unpickler.run()?;

    let mut named = Vec::new();
    match &root {
        Value::Dict(_) | Value::List(_) | Value::Tuple(_) => {
            let mut w = Walk::new(&mut named);
            w.released = released;
            w.visit(&root, 0)?;
        }
        Value::Tensor(_) => return Err("the pickle holds a single tensor, not a state dict".into()),
        other => {
            return Err(format!(
                "the pickle holds {}, not a state dict",
                other.kind()
            ))
        }
    }

    let mut storages = Storages {
        zip,
        bytes,
        prefix,
        cache: HashMap::new(),
        total_bytes: 0,
        budget,
    };
    let mut out = BTreeMap::new();
    let mut out_bytes = 0u64;
    for (name, tensor) in named {
        if !keep(&name) {
            continue;
        }
        let t = materialize(&name, &tensor, &mut storages, &mut out_bytes)?;
        if out.insert(name.clone(), t).is_some() {
            return Err(format!("two tensors are both named `{name}`"));
        }
    }
    let opaque = std::mem::take(&mut unpickler.opaque).into_iter().collect();
    drop(unpickler);
    Ok((out, opaque))
}

fn key_string(k: &Value, prefix: &str) -> Res<String> {
    match k {
        Value::Str(s) => Ok(s.to_string()),
        Value::Int(i) => Ok(i.to_string()),
        Value::Bool(b) => Ok(if *b { "True" } else { "False" }.to_string()),
        Value::None => Ok("None".to_string()),
        other => Err(format!(
            "dict key of type {} under `{}` cannot name a tensor",
            other.kind(),
            if prefix.is_empty() {
                "<root>".to_string()
            } else {
                short(prefix)
            }
        )),
    }
}

/// The start of a possibly huge name, for error messages.
fn short(name: &str) -> String {
    const KEEP: usize = 80;
    if name.len() <= KEEP {
        return name.to_string();
    }
    let mut end = KEEP;
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}...", &name[..end])
}

/// Flattening of the pickled containers into named tensors. The name is built in one buffer
/// (a key is appended on the way down and cut off on the way up), and everything the walk does
/// is bounded: visits, depth, the bytes of keys and names it builds, and the names it emits.
struct Walk<'a> {
    path: String,
    visits: usize,
    work: u64,
    name_bytes: u64,
    out: &'a mut Vec<(String, Rc<TensorRef>)>,
    /// A released checkpoint: entries whose key cannot name a tensor (an opaque object, a
    /// tuple) are skipped rather than refused.
    released: bool,
}

impl<'a> Walk<'a> {
    fn new(out: &'a mut Vec<(String, Rc<TensorRef>)>) -> Self {
        Walk {
            path: String::new(),
            visits: 0,
            work: 0,
            name_bytes: 0,
            out,
            released: false,
        }
    }

    fn spend(&mut self, bytes: usize) -> Res<()> {
        // +1: an empty key still costs a step.
        self.work += bytes as u64 + 1;
        if self.work > MAX_NAME_WORK {
            return Err(format!(
                "building the tensor names takes more than {MAX_NAME_WORK} bytes (containers shared through the memo, or very long keys): refusing"
            ));
        }
        Ok(())
    }

    fn visit(&mut self, v: &Value, depth: usize) -> Res<()> {
        self.visits += 1;
        if self.visits > MAX_VISITS {
            return Err(format!(
                "the pickle describes more than {MAX_VISITS} values (shared containers?): refusing"
            ));
        }
        if depth > MAX_DEPTH {
            return Err(format!(
                "containers nested more than {MAX_DEPTH} deep under `{}` (or a reference cycle)",
                short(&self.path)
            ));
        }
        match v {
            Value::Tensor(t) => {
                if self.path.len() > MAX_NAME_BYTES {
                    return Err(format!(
                        "a tensor name is longer than {MAX_NAME_BYTES} bytes (`{}`, {} bytes): refusing",
                        short(&self.path),
                        self.path.len()
                    ));
                }
                self.spend(self.path.len())?;
                self.name_bytes += self.path.len() as u64;
                if self.name_bytes > MAX_TOTAL_NAME_BYTES {
                    return Err(format!(
                        "the tensor names add up to more than {MAX_TOTAL_NAME_BYTES} bytes ({} tensors so far; containers shared through the memo?): refusing",
                        self.out.len()
                    ));
                }
                self.out.push((self.path.clone(), t.clone()));
            }
            Value::Dict(d) => {
                let d = d.try_borrow().map_err(|_| "dict is busy".to_string())?;
                // A later SETITEM for the same key replaces the earlier value, as in Python.
                let mut entries: BTreeMap<String, &Value> = BTreeMap::new();
                for (k, v) in &d.0 {
                    let k = match key_string(k, &self.path) {
                        Ok(k) => k,
                        Err(_) if self.released => continue,
                        Err(e) => return Err(e),
                    };
                    self.spend(k.len())?;
                    entries.insert(k, v);
                }
                for (k, v) in entries {
                    self.child(&k, v, depth)?;
                }
            }
            Value::List(l) => {
                let l = l.try_borrow().map_err(|_| "list is busy".to_string())?;
                for (i, v) in l.0.iter().enumerate() {
                    self.child(&i.to_string(), v, depth)?;
                }
            }
            Value::Tuple(t) => {
                for (i, v) in t.0.iter().enumerate() {
                    self.child(&i.to_string(), v, depth)?;
                }
            }
            // Storages only appear inside tensors; anything else is a non-tensor leaf.
            _ => {}
        }
        Ok(())
    }

    fn child(&mut self, key: &str, v: &Value, depth: usize) -> Res<()> {
        // Leaves that cannot hold a tensor cost nothing: no name is built for them.
        if !matches!(
            v,
            Value::Tensor(_) | Value::Dict(_) | Value::List(_) | Value::Tuple(_)
        ) {
            return Ok(());
        }
        self.spend(key.len())?;
        let len = self.path.len();
        if len > 0 {
            self.path.push('.');
        }
        self.path.push_str(key);
        let r = self.visit(v, depth + 1);
        self.path.truncate(len);
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    /// Hand-assembles protocol-2 pickles the way torch.save lays them out.
    pub(super) struct P(pub(super) Vec<u8>);

    impl P {
        pub(super) fn new() -> Self {
            P(vec![0x80, 2])
        }
        pub(super) fn op(&mut self, b: u8) -> &mut Self {
            self.0.push(b);
            self
        }
        pub(super) fn raw(&mut self, b: &[u8]) -> &mut Self {
            self.0.extend_from_slice(b);
            self
        }
        pub(super) fn global(&mut self, module: &str, name: &str) -> &mut Self {
            self.op(b'c')
                .raw(module.as_bytes())
                .op(b'\n')
                .raw(name.as_bytes())
                .op(b'\n')
        }
        pub(super) fn stack_global(&mut self, module: &str, name: &str) -> &mut Self {
            self.short_str(module).short_str(name).op(0x93)
        }
        pub(super) fn str(&mut self, s: &str) -> &mut Self {
            self.op(b'X')
                .raw(&(s.len() as u32).to_le_bytes())
                .raw(s.as_bytes())
        }
        pub(super) fn short_str(&mut self, s: &str) -> &mut Self {
            self.op(0x8c).op(s.len() as u8).raw(s.as_bytes())
        }
        pub(super) fn int(&mut self, v: i32) -> &mut Self {
            self.op(b'J').raw(&v.to_le_bytes())
        }
        /// BININT where it fits, else an 8-byte LONG1 (how pickle writes big ints).
        pub(super) fn long(&mut self, v: i64) -> &mut Self {
            match i32::try_from(v) {
                Ok(v) => self.int(v),
                Err(_) => self.op(0x8a).op(8).raw(&v.to_le_bytes()),
            }
        }
        pub(super) fn ints(&mut self, v: &[i64]) -> &mut Self {
            self.op(b'(');
            for &x in v {
                self.long(x);
            }
            self.op(b't')
        }
        pub(super) fn ordered_dict(&mut self) -> &mut Self {
            self.global("collections", "OrderedDict").op(b')').op(b'R')
        }
        #[allow(clippy::too_many_arguments)]
        pub(super) fn tensor(
            &mut self,
            class: &str,
            key: &str,
            storage_numel: i64,
            offset: i64,
            shape: &[i64],
            stride: &[i64],
        ) -> &mut Self {
            self.global("torch._utils", "_rebuild_tensor_v2").op(b'(');
            self.op(b'(')
                .str("storage")
                .global("torch", class)
                .str(key)
                .str("cpu")
                .long(storage_numel)
                .op(b't')
                .op(b'Q');
            self.long(offset)
                .ints(shape)
                .ints(stride)
                .op(0x89)
                .ordered_dict()
                .op(b't')
                .op(b'R')
        }
        pub(super) fn stop(&mut self) -> Vec<u8> {
            self.op(b'.');
            self.0.clone()
        }
    }

    pub(super) fn zip_pt(pickle: &[u8], storages: &[(&str, Vec<u8>)]) -> Vec<u8> {
        zip_pt_with(pickle, storages, "little")
    }

    fn zip_pt_with(pickle: &[u8], storages: &[(&str, Vec<u8>)], byteorder: &str) -> Vec<u8> {
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        let mut put = |name: &str, data: &[u8]| {
            w.start_file(format!("archive/{name}"), opts).unwrap();
            w.write_all(data).unwrap();
        };
        put("data.pkl", pickle);
        put("byteorder", byteorder.as_bytes());
        for (k, v) in storages {
            put(&format!("data/{k}"), v);
        }
        put("version", b"3\n");
        put(".format_version", b"1");
        w.finish().unwrap().into_inner()
    }

    pub(super) fn f32s(v: &[f32]) -> Vec<u8> {
        DType::F32.encode(v)
    }

    pub(super) fn err(bytes: &[u8]) -> String {
        let e = match read_pt_bytes(bytes, "head.pt") {
            // Not the map itself: a hostile file can name gigabytes of tensors.
            Ok(m) => panic!("accepted, {} tensors", m.len()),
            Err(e) => e.to_string(),
        };
        assert!(e.starts_with("head.pt: "), "{e}");
        assert!(!e.contains('\n'), "{e}");
        e
    }

    /// {"fc.weight": f32 [2,3], "fc.bias": bf16 [3]}
    pub(super) fn basic_file() -> Vec<u8> {
        let mut p = P::new();
        p.ordered_dict().op(b'(');
        p.str("fc.weight")
            .tensor("FloatStorage", "0", 6, 0, &[2, 3], &[3, 1]);
        p.str("fc.bias")
            .tensor("BFloat16Storage", "1", 3, 0, &[3], &[1]);
        let pkl = p.op(b'u').stop();
        zip_pt(
            &pkl,
            &[
                ("0", f32s(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.5])),
                ("1", DType::BF16.encode(&[0.5, -1.25, 3.0])),
            ],
        )
    }

    #[test]
    fn reads_f32_and_bf16() {
        let m = read_pt_bytes(&basic_file(), "head.pt").unwrap();
        assert_eq!(m.len(), 2);
        let w = &m["fc.weight"];
        assert_eq!((w.dtype, w.shape.clone()), (DType::F32, vec![2, 3]));
        assert_eq!(w.to_f32(), [1.0, 2.0, 3.0, 4.0, 5.0, 6.5]);
        let b = &m["fc.bias"];
        assert_eq!((b.dtype, b.shape.clone()), (DType::BF16, vec![3]));
        assert_eq!(b.data.len(), 6);
        assert_eq!(b.to_f32(), [0.5, -1.25, 3.0]);
    }

    #[test]
    fn truncated_archive_is_an_error() {
        let file = basic_file();
        let e = err(&file[..file.len() / 2]);
        assert!(e.contains("not a PyTorch zip archive"), "{e}");
        let e = err(b"\x80\x02}q\x00.");
        assert!(e.contains("not a PyTorch zip archive"), "{e}");
        err(b"");
    }

    #[test]
    fn big_endian_is_rejected() {
        let mut p = P::new();
        p.ordered_dict();
        let e = err(&zip_pt_with(&p.stop(), &[], "big"));
        assert!(e.contains("big-endian"), "{e}");
    }

    #[test]
    fn nested_dicts_are_flattened_and_leaves_skipped() {
        let mut p = P::new();
        p.op(b'}').op(b'q').op(0).op(b'(');
        p.str("model").ordered_dict().op(b'(');
        p.str("fc1.weight")
            .tensor("HalfStorage", "0", 2, 0, &[2], &[1]);
        p.op(b'u');
        p.str("step").int(5);
        p.str("lr").op(b'G').raw(&0.1f64.to_be_bytes());
        p.str("name").op(b'U').op(3).raw(b"oft");
        p.str("flag").op(0x88);
        p.str("none").op(b'N');
        p.str("big").op(0x8a).op(9).raw(&[0xff; 9]);
        p.str("heads").op(b']').op(b'(');
        p.tensor("FloatStorage", "1", 1, 0, &[1], &[1]);
        p.op(b'e');
        let file = zip_pt(
            &p.op(b'u').stop(),
            &[("0", DType::F16.encode(&[1.0, -2.0])), ("1", f32s(&[7.0]))],
        );
        let m = read_pt_bytes(&file, "head.pt").unwrap();
        assert_eq!(
            m.keys().collect::<Vec<_>>(),
            ["heads.0", "model.fc1.weight"]
        );
        assert_eq!(m["model.fc1.weight"].dtype, DType::F16);
        assert_eq!(m["model.fc1.weight"].to_f32(), [1.0, -2.0]);
        assert_eq!(m["heads.0"].to_f32(), [7.0]);
    }

    #[test]
    fn cycles_and_deep_nesting_fail_cleanly() {
        // A list appended to itself.
        let mut p = P::new();
        p.op(b']').op(b'q').op(0).op(b'h').op(0).op(b'a');
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(e.contains("nested more than"), "{e}");
        // A million nested lists: must neither overflow the stack nor hang.
        let mut p = P::new();
        let n = 1_000_000;
        for _ in 0..n {
            p.op(b']');
        }
        for _ in 0..n - 1 {
            p.op(b'a');
        }
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(e.contains("nested more than"), "{e}");
        // Exponential sharing: each dict holds the previous one twice.
        let mut p = P::new();
        p.op(b'}').op(b'q').op(0);
        for i in 1..60u8 {
            p.op(b'}')
                .op(b'(')
                .str("a")
                .op(b'h')
                .op(i - 1)
                .str("b")
                .op(b'h')
                .op(i - 1)
                .op(b'u')
                .op(b'q')
                .op(i);
        }
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(e.contains("refusing") || e.contains("nested"), "{e}");
    }

    /// Small xorshift so the mutations are the same on every run.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next() % n.max(1) as u64) as usize
        }
    }

    fn mutate(rng: &mut Rng, src: &[u8]) -> Vec<u8> {
        let mut b = src.to_vec();
        match rng.below(3) {
            0 => b.truncate(rng.below(b.len())),
            1 => {
                for _ in 0..1 + rng.below(8) {
                    let i = rng.below(b.len());
                    b[i] ^= 1 << rng.below(8);
                }
            }
            _ => {
                for _ in 0..1 + rng.below(4) {
                    let i = rng.below(b.len());
                    b[i] = rng.next() as u8;
                }
                b.truncate(b.len() - rng.below(b.len() / 4));
            }
        }
        b
    }

    fn nested_pickle_and_storages() -> (Vec<u8>, Vec<(&'static str, Vec<u8>)>) {
        let mut p = P::new();
        p.op(b'}').op(b'q').op(0).op(b'(');
        p.str("model").ordered_dict().op(b'q').op(1).op(b'(');
        p.str("a")
            .tensor("FloatStorage", "0", 6, 1, &[2, 2], &[3, 1]);
        p.str("b").tensor("BFloat16Storage", "1", 3, 0, &[3], &[1]);
        p.op(b'u')
            .str("step")
            .int(3)
            .str("l")
            .op(b']')
            .op(b'h')
            .op(1)
            .op(b'a');
        let pkl = p.op(b'u').stop();
        (
            pkl,
            vec![
                ("0", f32s(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0])),
                ("1", DType::BF16.encode(&[1.0, 2.0, 3.0])),
            ],
        )
    }

    #[test]
    fn mutated_files_never_panic() {
        let (pkl, storages) = nested_pickle_and_storages();
        let file = zip_pt(&pkl, &storages);
        let m = read_pt_bytes(&file, "x.pt").unwrap();
        assert_eq!(
            m.keys().collect::<Vec<_>>(),
            ["l.0.a", "l.0.b", "model.a", "model.b"]
        );
        assert_eq!(m["model.a"].to_f32(), [1.0, 2.0, 4.0, 5.0]);
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        let mut oks = 0;
        for _ in 0..200 {
            // Whole-file mutations mostly exercise the zip layer...
            if read_pt_bytes(&mutate(&mut rng, &file), "x.pt").is_ok() {
                oks += 1;
            }
            // ...so also mutate the pickle inside an intact archive, and the storages.
            if read_pt_bytes(&zip_pt(&mutate(&mut rng, &pkl), &storages), "x.pt").is_ok() {
                oks += 1;
            }
            let short: Vec<_> = storages
                .iter()
                .map(|(k, v)| (*k, mutate(&mut rng, v)))
                .collect();
            let _ = read_pt_bytes(&zip_pt(&pkl, &short), "x.pt");
        }
        eprintln!("{oks} of 400 mutated files still parsed");
    }

    #[test]
    fn torch_written_fixtures() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pt");
        let json = dir.join("sample.json");
        if !json.exists() {
            eprintln!(
                "skipping: {} not found (generate with tools/make_pt_samples.py)",
                json.display()
            );
            return;
        }
        let expected: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        let files = expected.as_object().unwrap();
        assert!(!files.is_empty());
        for (file, tensors) in files {
            let got = read_pt(&dir.join(file)).unwrap_or_else(|e| panic!("{e:#}"));
            let tensors = tensors.as_object().unwrap();
            assert_eq!(
                got.keys().collect::<Vec<_>>(),
                tensors.keys().collect::<Vec<_>>(),
                "{file}"
            );
            for (name, want) in tensors {
                let t = &got[name];
                assert_eq!(
                    t.dtype.name(),
                    want["dtype"].as_str().unwrap(),
                    "{file} {name}"
                );
                let shape: Vec<usize> = want["shape"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|d| d.as_u64().unwrap() as usize)
                    .collect();
                assert_eq!(t.shape, shape, "{file} {name}");
                let hex: String = t.data.iter().map(|b| format!("{b:02x}")).collect();
                assert_eq!(hex, want["hex"].as_str().unwrap(), "{file} {name}");
                let values: Vec<f64> = want["values"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                let got_values: Vec<f64> = t.to_f32().iter().map(|&v| v as f64).collect();
                assert_eq!(got_values, values, "{file} {name}");
            }
        }
    }

    #[test]
    fn overlong_names_are_refused() {
        let long = "k".repeat(5000);
        let mut p = P::new();
        p.ordered_dict().op(b'(');
        p.str(&long).tensor("FloatStorage", "0", 1, 0, &[1], &[1]);
        let file = zip_pt(&p.op(b'u').stop(), &[("0", f32s(&[1.0]))]);
        let e = err(&file);
        assert!(e.contains("longer than") && e.len() < 600, "{e}");
        // Short keys nested into a long name are refused the same way.
        let mut p = P::new();
        p.op(b'}').op(b'q').op(0).op(b'(');
        p.str("w").tensor("FloatStorage", "0", 1, 0, &[1], &[1]);
        p.op(b'u');
        for i in 1..60u8 {
            p.op(b'}')
                .op(b'(')
                .str(&"n".repeat(100))
                .op(b'h')
                .op(i - 1)
                .op(b'u')
                .op(b'q')
                .op(i);
        }
        let e = err(&zip_pt(&p.stop(), &[("0", f32s(&[1.0]))]));
        assert!(e.contains("longer than"), "{e}");
    }

    /// Three levels of 64 keys of 1 KiB, each level sharing the one below through the memo:
    /// 70 KB of pickle naming 262144 tensors with 3 KiB names (800 MB of names).
    #[test]
    fn shared_subtrees_cannot_blow_up_names() {
        let key = |i: u8| format!("{i:03}{}", "k".repeat(1021));
        let mut p = P::new();
        for i in 0..64u8 {
            p.str(&key(i)).op(b'q').op(i).op(b'0');
        }
        p.op(b'}').op(b'q').op(100).op(b'(');
        for i in 0..64u8 {
            p.op(b'h')
                .op(i)
                .tensor("FloatStorage", "0", 1, 0, &[1], &[1]);
        }
        p.op(b'u');
        for level in 0..2u8 {
            p.op(b'}').op(b'q').op(101 + level).op(b'(');
            for i in 0..64u8 {
                p.op(b'h').op(i).op(b'h').op(100 + level);
            }
            p.op(b'u');
        }
        let pkl = p.stop();
        assert!(pkl.len() < 100_000, "{}", pkl.len());
        let t = std::time::Instant::now();
        let e = err(&zip_pt(&pkl, &[("0", f32s(&[1.0]))]));
        assert!(e.contains("refusing"), "{e}");
        assert!(t.elapsed().as_secs_f64() < 2.0, "{:?}", t.elapsed());
    }

    /// Each dict holds the previous one under two 1 KiB keys: 2^22 visits with names of up
    /// to 22 KiB, and no tensor at the bottom to stop at.
    #[test]
    fn exponential_sharing_with_long_keys_is_refused_quickly() {
        let mut p = P::new();
        p.op(b'}').op(b'q').op(0);
        for i in 1..23u8 {
            p.op(b'}')
                .op(b'(')
                .str(&"a".repeat(1000))
                .op(b'h')
                .op(i - 1)
                .str(&"b".repeat(1000))
                .op(b'h')
                .op(i - 1)
                .op(b'u')
                .op(b'q')
                .op(i);
        }
        let t = std::time::Instant::now();
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(e.contains("refusing"), "{e}");
        assert!(t.elapsed().as_secs_f64() < 2.0, "{:?}", t.elapsed());
    }
}
