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

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::io::{Cursor, Read};
use std::path::Path;
use std::rc::Rc;

use anyhow::{anyhow, Result};

use crate::dtype::DType;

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
    read_archive(bytes).map_err(|msg| anyhow!("{what}: {}", msg.replace(['\n', '\r'], " ")))
}

type Res<T> = std::result::Result<T, String>;

const NOT_ZIP: &str = "not a PyTorch zip archive (legacy or truncated file)";
/// data.pkl of a state dict is a few hundred bytes per tensor; anything near this is not one.
const MAX_PICKLE_BYTES: u64 = 64 << 20;
/// Values the interpreter may push (about 30 per tensor in a state dict). Each costs a few
/// dozen bytes, and one pickle byte can push one, so this bounds memory, not the file size.
const MAX_PUSHES: u64 = 1 << 23;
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
/// Shared storages and stride-0 (expanded) views let the output exceed the bytes in the file.
/// Legitimate checkpoints stay far below this factor (tied weights: 2x); a corrupted shape
/// does not.
const MAX_AMPLIFICATION: u64 = 4;
const AMPLIFICATION_SLACK: u64 = 64 << 20;
/// Compressed members may inflate to at most this many times the archive's size (plus the
/// slack) in total. torch.save stores members uncompressed; weights deflate by ~1.1x, while a
/// deflate bomb reaches 1000x.
const MAX_INFLATE_RATIO: u64 = 32;
const INFLATE_SLACK: u64 = 64 << 20;

/// Bytes that compressed zip members may still inflate to.
struct InflateBudget {
    left: u64,
    total: u64,
}

impl InflateBudget {
    fn new(archive_len: usize) -> Self {
        let total = (archive_len as u64)
            .saturating_mul(MAX_INFLATE_RATIO)
            .saturating_add(INFLATE_SLACK);
        InflateBudget { left: total, total }
    }

    /// Refuse `declared` bytes if over budget, before inflating anything.
    fn reserve(&mut self, name: &str, declared: u64) -> Res<()> {
        if declared > self.left {
            return Err(format!(
                "{name} would inflate to {declared} bytes, past the {} bytes compressed members of this file may inflate to in all ({MAX_INFLATE_RATIO}x its size + {INFLATE_SLACK}): refusing a zip bomb",
                self.total
            ));
        }
        self.left -= declared;
        Ok(())
    }
}

/// Inflate a compressed member of `declared` size (already reserved), counting the bytes that
/// actually come out: a size field can lie.
fn inflate(f: &mut impl Read, name: &str, declared: u64) -> Res<Vec<u8>> {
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

// ---------------------------------------------------------------------------------------------
// Archive

fn read_archive(bytes: &[u8]) -> Res<BTreeMap<String, PtTensor>> {
    let mut zip = zip::ZipArchive::new(Cursor::new(bytes)).map_err(|_| NOT_ZIP.to_string())?;
    let mut budget = InflateBudget::new(bytes.len());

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
    let mut unpickler = Unpickler::new(&pickle);
    let root = unpickler.run()?;

    let mut named = Vec::new();
    match &root {
        Value::Dict(_) | Value::List(_) | Value::Tuple(_) => {
            Walk::new(&mut named).visit(&root, 0)?;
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
        let t = materialize(&name, &tensor, &mut storages, &mut out_bytes)?;
        if out.insert(name.clone(), t).is_some() {
            return Err(format!("two tensors are both named `{name}`"));
        }
    }
    drop(unpickler);
    Ok(out)
}

fn read_entry(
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

enum StorageData {
    /// Stored (uncompressed) entry: a byte range of the archive itself, no copy.
    Range(usize, usize),
    /// Compressed entry, inflated once.
    Owned(Vec<u8>),
}

struct Storages<'a> {
    zip: zip::ZipArchive<Cursor<&'a [u8]>>,
    bytes: &'a [u8],
    prefix: String,
    cache: HashMap<String, StorageData>,
    /// Sum of the sizes of every distinct storage loaded so far.
    total_bytes: u64,
    budget: InflateBudget,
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

// ---------------------------------------------------------------------------------------------
// Values

/// Globals the interpreter recognises. They are markers only: nothing is ever imported.
#[derive(Clone, Debug)]
enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    RebuildParameterWithState,
    Storage(StorageKind),
}

#[derive(Clone, Debug)]
enum StorageKind {
    Float(DType),
    /// A torch storage class we do not load (e.g. `torch.LongStorage`), kept by name so the
    /// error can say which tensor needed it.
    Other(Rc<str>),
}

#[derive(Debug)]
struct StorageRef {
    kind: StorageKind,
    key: Rc<str>,
    numel: u64,
}

#[derive(Debug)]
struct TensorRef {
    storage: Rc<StorageRef>,
    offset: u64,
    shape: Vec<u64>,
    stride: Vec<u64>,
}

#[derive(Clone, Debug)]
enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer outside i64 (LONG1/LONG4); only ever a skipped leaf.
    BigInt,
    /// Floats and byte strings are only ever skipped leaves, so their values are not kept.
    Float,
    Str(Rc<str>),
    Bytes,
    Tuple(Rc<Items>),
    List(Rc<RefCell<Items>>),
    Dict(Rc<RefCell<Pairs>>),
    Global(Global),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
}

impl Value {
    fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "a bool",
            Value::Int(_) | Value::BigInt => "an int",
            Value::Float => "a float",
            Value::Str(_) => "a string",
            Value::Bytes => "bytes",
            Value::Tuple(_) => "a tuple",
            Value::List(_) => "a list",
            Value::Dict(_) => "a dict",
            Value::Global(_) => "a class or function",
            Value::Storage(_) => "a storage",
            Value::Tensor(_) => "a tensor",
        }
    }
}

#[derive(Debug, Default)]
struct Items(Vec<Value>);

#[derive(Debug, Default)]
struct Pairs(Vec<(Value, Value)>);

// Deeply nested containers would otherwise be dropped recursively, and a pickle can nest
// millions deep in a few megabytes: tear them down with an explicit work list instead.
impl Drop for Items {
    fn drop(&mut self) {
        teardown(std::mem::take(&mut self.0));
    }
}

impl Drop for Pairs {
    fn drop(&mut self) {
        let mut work = Vec::with_capacity(self.0.len() * 2);
        for (k, v) in self.0.drain(..) {
            work.push(k);
            work.push(v);
        }
        teardown(work);
    }
}

fn teardown(mut work: Vec<Value>) {
    while let Some(v) = work.pop() {
        match v {
            Value::Tuple(rc) => {
                if let Ok(mut items) = Rc::try_unwrap(rc) {
                    work.append(&mut items.0);
                }
            }
            Value::List(rc) => {
                if let Ok(cell) = Rc::try_unwrap(rc) {
                    work.append(&mut cell.into_inner().0);
                }
            }
            Value::Dict(rc) => {
                if let Ok(cell) = Rc::try_unwrap(rc) {
                    for (k, v) in cell.into_inner().0.drain(..) {
                        work.push(k);
                        work.push(v);
                    }
                }
            }
            _ => {}
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Pickle interpreter

fn opcode_name(op: u8) -> Option<&'static str> {
    Some(match op {
        b'(' => "MARK",
        b'.' => "STOP",
        b'0' => "POP",
        b'1' => "POP_MARK",
        b'2' => "DUP",
        b'F' => "FLOAT",
        b'I' => "INT",
        b'J' => "BININT",
        b'K' => "BININT1",
        b'L' => "LONG",
        b'M' => "BININT2",
        b'N' => "NONE",
        b'P' => "PERSID",
        b'Q' => "BINPERSID",
        b'R' => "REDUCE",
        b'S' => "STRING",
        b'T' => "BINSTRING",
        b'U' => "SHORT_BINSTRING",
        b'V' => "UNICODE",
        b'X' => "BINUNICODE",
        b'a' => "APPEND",
        b'b' => "BUILD",
        b'c' => "GLOBAL",
        b'd' => "DICT",
        b'}' => "EMPTY_DICT",
        b'e' => "APPENDS",
        b'g' => "GET",
        b'h' => "BINGET",
        b'i' => "INST",
        b'j' => "LONG_BINGET",
        b'l' => "LIST",
        b']' => "EMPTY_LIST",
        b'o' => "OBJ",
        b'p' => "PUT",
        b'q' => "BINPUT",
        b'r' => "LONG_BINPUT",
        b's' => "SETITEM",
        b't' => "TUPLE",
        b')' => "EMPTY_TUPLE",
        b'u' => "SETITEMS",
        b'G' => "BINFLOAT",
        b'B' => "BINBYTES",
        b'C' => "SHORT_BINBYTES",
        0x80 => "PROTO",
        0x81 => "NEWOBJ",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        0x85 => "TUPLE1",
        0x86 => "TUPLE2",
        0x87 => "TUPLE3",
        0x88 => "NEWTRUE",
        0x89 => "NEWFALSE",
        0x8a => "LONG1",
        0x8b => "LONG4",
        0x8c => "SHORT_BINUNICODE",
        0x8d => "BINUNICODE8",
        0x8e => "BINBYTES8",
        0x8f => "EMPTY_SET",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        0x92 => "NEWOBJ_EX",
        0x93 => "STACK_GLOBAL",
        0x94 => "MEMOIZE",
        0x95 => "FRAME",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        _ => return None,
    })
}

fn unsupported_opcode(op: u8) -> String {
    match opcode_name(op) {
        Some(name) => format!("unsupported pickle opcode 0x{op:02x} ({name})"),
        None => format!("unknown pickle opcode 0x{op:02x}"),
    }
}

/// Map a global to its marker, or refuse it. Only names are compared; nothing is resolved.
fn resolve_global(module: &str, name: &str) -> Res<Global> {
    let g = match (module, name) {
        ("collections", "OrderedDict") => Global::OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
        ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
        ("torch._utils", "_rebuild_parameter_with_state") => Global::RebuildParameterWithState,
        ("torch", "FloatStorage") => Global::Storage(StorageKind::Float(DType::F32)),
        ("torch", "HalfStorage") => Global::Storage(StorageKind::Float(DType::F16)),
        ("torch", "BFloat16Storage") => Global::Storage(StorageKind::Float(DType::BF16)),
        ("torch", n)
            if n.len() > "Storage".len()
                && n.ends_with("Storage")
                && n.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_') =>
        {
            Global::Storage(StorageKind::Other(format!("torch.{n}").into()))
        }
        _ => {
            return Err(format!(
                "refusing to unpickle global `{}.{}`: only tensor storage and container types are allowed",
                module.escape_debug(),
                name.escape_debug()
            ))
        }
    };
    Ok(g)
}

struct Unpickler<'p> {
    data: &'p [u8],
    pos: usize,
    stack: Vec<Value>,
    /// Stack heights at each open MARK; pops may not reach below the innermost one.
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
    /// Values pushed so far, bounded by [`MAX_PUSHES`].
    pushes: u64,
}

// Mutable containers reach each other only through the memo, so emptying every memoised
// container breaks any reference cycle a hostile pickle built (which Rc alone would leak).
impl Drop for Unpickler<'_> {
    fn drop(&mut self) {
        for (_, v) in self.memo.drain() {
            match v {
                Value::List(rc) => {
                    if let Ok(mut items) = rc.try_borrow_mut() {
                        let taken = std::mem::take(&mut items.0);
                        drop(items);
                        teardown(taken);
                    }
                }
                Value::Dict(rc) => {
                    if let Ok(mut pairs) = rc.try_borrow_mut() {
                        let taken = std::mem::take(&mut pairs.0);
                        drop(pairs);
                        drop(Pairs(taken));
                    }
                }
                _ => {}
            }
        }
    }
}

impl<'p> Unpickler<'p> {
    fn new(data: &'p [u8]) -> Self {
        Unpickler {
            data,
            pos: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            pushes: 0,
        }
    }

    fn malformed(&self, what: &str) -> String {
        format!("malformed pickle at byte {}: {what}", self.pos)
    }

    fn take(&mut self, n: usize) -> Res<&'p [u8]> {
        let data = self.data;
        match self.pos.checked_add(n) {
            Some(end) if end <= data.len() => {
                let s = &data[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            _ => Err("pickle ends in the middle of an opcode (truncated data.pkl)".into()),
        }
    }

    fn u8(&mut self) -> Res<u8> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Res<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Res<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Res<u64> {
        let b = self.take(8)?;
        Ok(u64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
    }

    fn len_u64(&mut self) -> Res<usize> {
        let n = self.u64()?;
        usize::try_from(n).map_err(|_| self.malformed("length does not fit in memory"))
    }

    fn line(&mut self) -> Res<&'p str> {
        let rest = &self.data[self.pos..];
        let n = rest.iter().position(|&b| b == b'\n').ok_or_else(|| {
            "pickle ends in the middle of a GLOBAL name (truncated data.pkl)".to_string()
        })?;
        let s = std::str::from_utf8(&rest[..n])
            .map_err(|_| self.malformed("GLOBAL name is not UTF-8"))?;
        self.pos += n + 1;
        Ok(s)
    }

    fn text(&mut self, n: usize) -> Res<Value> {
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|_| self.malformed("string is not valid UTF-8"))?;
        Ok(Value::Str(s.into()))
    }

    fn bytes(&mut self, n: usize) -> Res<Value> {
        self.take(n)?;
        Ok(Value::Bytes)
    }

    /// Two's-complement little-endian integer of LONG1/LONG4.
    fn long(&mut self, n: usize) -> Res<Value> {
        let b = self.take(n)?;
        if n == 0 {
            return Ok(Value::Int(0));
        }
        if n > 8 {
            return Ok(Value::BigInt);
        }
        let fill = if b[n - 1] & 0x80 != 0 { 0xff } else { 0 };
        let mut full = [fill; 8];
        full[..n].copy_from_slice(b);
        Ok(Value::Int(i64::from_le_bytes(full)))
    }

    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn pop(&mut self) -> Res<Value> {
        if self.stack.len() <= self.floor() {
            return Err(self.malformed("stack underflow"));
        }
        self.stack
            .pop()
            .ok_or_else(|| self.malformed("stack underflow"))
    }

    fn top(&self) -> Res<&Value> {
        if self.stack.len() <= self.floor() {
            return Err(self.malformed("stack underflow"));
        }
        self.stack
            .last()
            .ok_or_else(|| self.malformed("stack underflow"))
    }

    fn pop_mark(&mut self) -> Res<Vec<Value>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.malformed("no MARK on the stack"))?;
        Ok(self.stack.split_off(m.min(self.stack.len())))
    }

    fn push(&mut self, v: Value) {
        self.pushes += 1;
        self.stack.push(v);
    }

    fn memo_put(&mut self, idx: u32) -> Res<()> {
        let v = self.top()?.clone();
        self.memo.insert(idx, v);
        Ok(())
    }

    fn memo_get(&mut self, idx: u32) -> Res<()> {
        let v = self
            .memo
            .get(&idx)
            .cloned()
            .ok_or_else(|| self.malformed(&format!("memo entry {idx} was never stored")))?;
        self.push(v);
        Ok(())
    }

    fn tuple(&mut self, items: Vec<Value>) {
        self.push(Value::Tuple(Rc::new(Items(items))));
    }

    fn set_items(&mut self, mut flat: Vec<Value>) -> Res<()> {
        if !flat.len().is_multiple_of(2) {
            return Err(self.malformed("SETITEMS with an odd number of items"));
        }
        let target = self.top()?.clone();
        let Value::Dict(dict) = target else {
            return Err(self.malformed(&format!("SETITEM(S) on {}", target.kind())));
        };
        let mut pairs = Vec::with_capacity(flat.len() / 2);
        let mut it = flat.drain(..);
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            pairs.push((k, v));
        }
        drop(it);
        let mut d = dict
            .try_borrow_mut()
            .map_err(|_| self.malformed("dict is busy"))?;
        d.0.extend(pairs);
        Ok(())
    }

    fn append_items(&mut self, items: Vec<Value>) -> Res<()> {
        let target = self.top()?.clone();
        let Value::List(list) = target else {
            return Err(self.malformed(&format!("APPEND(S) on {}", target.kind())));
        };
        let mut l = list
            .try_borrow_mut()
            .map_err(|_| self.malformed("list is busy"))?;
        l.0.extend(items);
        Ok(())
    }

    fn run(&mut self) -> Res<Value> {
        loop {
            if self.pushes > MAX_PUSHES {
                return Err(format!(
                    "the pickle builds more than {MAX_PUSHES} values: refusing (a state dict needs a few dozen per tensor)"
                ));
            }
            let at = self.pos;
            let Some(&op) = self.data.get(self.pos) else {
                return Err("pickle ends without STOP (truncated data.pkl)".into());
            };
            self.pos += 1;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(format!("unsupported pickle protocol {proto}"));
                    }
                }
                // Framing only groups opcodes for buffered reads; the content is the same.
                0x95 => {
                    self.u64()?;
                }
                b'.' => return self.pop(),
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.push(Value::Global(resolve_global(module, name)?));
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Value::Str(module), Value::Str(name)) = (&module, &name) else {
                        return Err(self.malformed("STACK_GLOBAL needs two strings"));
                    };
                    self.push(Value::Global(resolve_global(module, name)?));
                }
                b'q' => {
                    let i = self.u8()? as u32;
                    self.memo_put(i)?;
                }
                b'r' => {
                    let i = self.u32()?;
                    self.memo_put(i)?;
                }
                0x94 => {
                    let i = u32::try_from(self.memo.len())
                        .map_err(|_| self.malformed("memo is full"))?;
                    self.memo_put(i)?;
                }
                b'h' => {
                    let i = self.u8()? as u32;
                    self.memo_get(i)?;
                }
                b'j' => {
                    let i = self.u32()?;
                    self.memo_get(i)?;
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b')' => self.tuple(Vec::new()),
                b't' => {
                    let items = self.pop_mark()?;
                    self.tuple(items);
                }
                0x85 => {
                    let a = self.pop()?;
                    self.tuple(vec![a]);
                }
                0x86 => {
                    let b = self.pop()?;
                    let a = self.pop()?;
                    self.tuple(vec![a, b]);
                }
                0x87 => {
                    let c = self.pop()?;
                    let b = self.pop()?;
                    let a = self.pop()?;
                    self.tuple(vec![a, b, c]);
                }
                b'}' => self.push(Value::Dict(Rc::default())),
                b']' => self.push(Value::List(Rc::default())),
                b'd' => {
                    let flat = self.pop_mark()?;
                    self.push(Value::Dict(Rc::default()));
                    self.set_items(flat)?;
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(Rc::new(RefCell::new(Items(items)))));
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?;
                }
                b'u' => {
                    let flat = self.pop_mark()?;
                    self.set_items(flat)?;
                }
                b'a' => {
                    let v = self.pop()?;
                    self.append_items(vec![v])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.append_items(items)?;
                }
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(v as i64));
                }
                b'M' => {
                    let v = self.u16()?;
                    self.push(Value::Int(v as i64));
                }
                b'J' => {
                    let v = self.u32()? as i32;
                    self.push(Value::Int(v as i64));
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let v = self.long(n)?;
                    self.push(v);
                }
                0x8b => {
                    let n = self.u32()? as i32;
                    let n =
                        usize::try_from(n).map_err(|_| self.malformed("negative LONG4 length"))?;
                    let v = self.long(n)?;
                    self.push(v);
                }
                b'G' => {
                    self.take(8)?;
                    self.push(Value::Float);
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let v = self.text(n)?;
                    self.push(v);
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let v = self.text(n)?;
                    self.push(v);
                }
                0x8d => {
                    let n = self.len_u64()?;
                    let v = self.text(n)?;
                    self.push(v);
                }
                // Protocol <= 2 byte strings; torch.load decodes them as UTF-8 too.
                b'U' => {
                    let n = self.u8()? as usize;
                    let v = self.text(n)?;
                    self.push(v);
                }
                b'T' => {
                    let n = self.u32()? as i32;
                    let n = usize::try_from(n)
                        .map_err(|_| self.malformed("negative BINSTRING length"))?;
                    let v = self.text(n)?;
                    self.push(v);
                }
                b'C' => {
                    let n = self.u8()? as usize;
                    let v = self.bytes(n)?;
                    self.push(v);
                }
                b'B' => {
                    let n = self.u32()? as usize;
                    let v = self.bytes(n)?;
                    self.push(v);
                }
                0x8e => {
                    let n = self.len_u64()?;
                    let v = self.bytes(n)?;
                    self.push(v);
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let storage = self.persistent_load(&pid)?;
                    self.push(Value::Storage(Rc::new(storage)));
                }
                b'R' => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let v = self.reduce(&func, &args)?;
                    self.push(v);
                }
                b'b' => {
                    // torch.save's state dicts carry `_metadata` (per-module version numbers)
                    // as instance state of the OrderedDict: it names no tensors, so drop it.
                    let _state = self.pop()?;
                    let target = self.top()?;
                    if !matches!(target, Value::Dict(_)) {
                        return Err(
                            self.malformed(&format!("BUILD on {} is not supported", target.kind()))
                        );
                    }
                }
                other => {
                    self.pos = at;
                    return Err(unsupported_opcode(other));
                }
            }
        }
    }

    /// `('storage', storage_class, key, location, numel)`, as written by torch.save.
    fn persistent_load(&self, pid: &Value) -> Res<StorageRef> {
        let bad = |why: &str| {
            self.malformed(&format!(
                "persistent id is not a torch storage reference: {why}"
            ))
        };
        let Value::Tuple(t) = pid else {
            return Err(bad(pid.kind()));
        };
        let [tag, class, key, location, numel] = t.0.as_slice() else {
            return Err(bad(&format!("tuple of {} items", t.0.len())));
        };
        if !matches!(tag, Value::Str(s) if &**s == "storage") {
            return Err(bad("first item is not 'storage'"));
        }
        let Value::Global(Global::Storage(kind)) = class else {
            return Err(bad("second item is not a storage class"));
        };
        let Value::Str(key) = key else {
            return Err(bad("key is not a string"));
        };
        // The device the storage lived on ('cpu', 'cuda:0', ...) does not affect the bytes.
        if !matches!(location, Value::Str(_)) {
            return Err(bad("location is not a string"));
        }
        let numel = match numel {
            Value::Int(n) if *n >= 0 => *n as u64,
            _ => return Err(bad("element count is not a non-negative int")),
        };
        Ok(StorageRef {
            kind: kind.clone(),
            key: key.clone(),
            numel,
        })
    }

    fn reduce(&self, func: &Value, args: &Value) -> Res<Value> {
        let Value::Tuple(args) = args else {
            return Err(self.malformed(&format!(
                "REDUCE arguments are {}, not a tuple",
                args.kind()
            )));
        };
        let args = args.0.as_slice();
        let Value::Global(g) = func else {
            return Err(self.malformed(&format!("REDUCE calls {}", func.kind())));
        };
        match g {
            Global::OrderedDict => {
                if !args.is_empty() {
                    return Err(self.malformed("collections.OrderedDict called with arguments"));
                }
                Ok(Value::Dict(Rc::default()))
            }
            Global::RebuildTensorV2 => {
                // (storage, storage_offset, size, stride, requires_grad, backward_hooks[, metadata])
                if args.len() != 6 && args.len() != 7 {
                    return Err(self.malformed(&format!(
                        "_rebuild_tensor_v2 takes 6 or 7 arguments, got {}",
                        args.len()
                    )));
                }
                let Value::Storage(storage) = &args[0] else {
                    return Err(
                        self.malformed("_rebuild_tensor_v2: first argument is not a storage")
                    );
                };
                let offset = self.non_negative(&args[1], "storage offset")?;
                let shape = self.int_tuple(&args[2], "size")?;
                let stride = self.int_tuple(&args[3], "stride")?;
                if shape.len() != stride.len() {
                    return Err(self.malformed(&format!(
                        "_rebuild_tensor_v2: size has {} dims but stride has {}",
                        shape.len(),
                        stride.len()
                    )));
                }
                Ok(Value::Tensor(Rc::new(TensorRef {
                    storage: storage.clone(),
                    offset,
                    shape,
                    stride,
                })))
            }
            // (data, requires_grad, backward_hooks[, state]): a Parameter is its tensor here.
            Global::RebuildParameter | Global::RebuildParameterWithState => {
                let want = if matches!(g, Global::RebuildParameter) {
                    3
                } else {
                    4
                };
                if args.len() != want {
                    return Err(self.malformed(&format!(
                        "_rebuild_parameter takes {want} arguments, got {}",
                        args.len()
                    )));
                }
                match &args[0] {
                    Value::Tensor(t) => Ok(Value::Tensor(t.clone())),
                    other => {
                        Err(self.malformed(&format!("_rebuild_parameter of {}", other.kind())))
                    }
                }
            }
            Global::Storage(kind) => {
                let name = match kind {
                    StorageKind::Float(DType::F32) => "torch.FloatStorage",
                    StorageKind::Float(DType::F16) => "torch.HalfStorage",
                    StorageKind::Float(DType::BF16) => "torch.BFloat16Storage",
                    StorageKind::Other(n) => n,
                };
                Err(format!(
                    "refusing to call {name}: storages are only loaded by reference"
                ))
            }
        }
    }

    fn non_negative(&self, v: &Value, what: &str) -> Res<u64> {
        match v {
            Value::Int(n) if *n >= 0 => Ok(*n as u64),
            Value::Int(n) => Err(self.malformed(&format!("negative tensor {what} {n}"))),
            other => Err(self.malformed(&format!("tensor {what} is {}, not an int", other.kind()))),
        }
    }

    fn int_tuple(&self, v: &Value, what: &str) -> Res<Vec<u64>> {
        let Value::Tuple(t) = v else {
            return Err(self.malformed(&format!("tensor {what} is {}, not a tuple", v.kind())));
        };
        t.0.iter().map(|x| self.non_negative(x, what)).collect()
    }
}

// ---------------------------------------------------------------------------------------------
// Flattening and materialisation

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
}

impl<'a> Walk<'a> {
    fn new(out: &'a mut Vec<(String, Rc<TensorRef>)>) -> Self {
        Walk {
            path: String::new(),
            visits: 0,
            work: 0,
            name_bytes: 0,
            out,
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
                    let k = key_string(k, &self.path)?;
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

fn materialize(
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

// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    /// Hand-assembles protocol-2 pickles the way torch.save lays them out.
    struct P(Vec<u8>);

    impl P {
        fn new() -> Self {
            P(vec![0x80, 2])
        }
        fn op(&mut self, b: u8) -> &mut Self {
            self.0.push(b);
            self
        }
        fn raw(&mut self, b: &[u8]) -> &mut Self {
            self.0.extend_from_slice(b);
            self
        }
        fn global(&mut self, module: &str, name: &str) -> &mut Self {
            self.op(b'c')
                .raw(module.as_bytes())
                .op(b'\n')
                .raw(name.as_bytes())
                .op(b'\n')
        }
        fn stack_global(&mut self, module: &str, name: &str) -> &mut Self {
            self.short_str(module).short_str(name).op(0x93)
        }
        fn str(&mut self, s: &str) -> &mut Self {
            self.op(b'X')
                .raw(&(s.len() as u32).to_le_bytes())
                .raw(s.as_bytes())
        }
        fn short_str(&mut self, s: &str) -> &mut Self {
            self.op(0x8c).op(s.len() as u8).raw(s.as_bytes())
        }
        fn int(&mut self, v: i32) -> &mut Self {
            self.op(b'J').raw(&v.to_le_bytes())
        }
        /// BININT where it fits, else an 8-byte LONG1 (how pickle writes big ints).
        fn long(&mut self, v: i64) -> &mut Self {
            match i32::try_from(v) {
                Ok(v) => self.int(v),
                Err(_) => self.op(0x8a).op(8).raw(&v.to_le_bytes()),
            }
        }
        fn ints(&mut self, v: &[i64]) -> &mut Self {
            self.op(b'(');
            for &x in v {
                self.long(x);
            }
            self.op(b't')
        }
        fn ordered_dict(&mut self) -> &mut Self {
            self.global("collections", "OrderedDict").op(b')').op(b'R')
        }
        #[allow(clippy::too_many_arguments)]
        fn tensor(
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
        fn stop(&mut self) -> Vec<u8> {
            self.op(b'.');
            self.0.clone()
        }
    }

    fn zip_pt(pickle: &[u8], storages: &[(&str, Vec<u8>)]) -> Vec<u8> {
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

    fn f32s(v: &[f32]) -> Vec<u8> {
        DType::F32.encode(v)
    }

    fn err(bytes: &[u8]) -> String {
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
    fn basic_file() -> Vec<u8> {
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
    fn refuses_posix_system() {
        let mut p = P::new();
        p.global("posix", "system")
            .str("touch /tmp/tacfilm-pwned")
            .op(0x85)
            .op(b'R');
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(
            e.contains("refusing to unpickle global `posix.system`"),
            "{e}"
        );
    }

    #[test]
    fn refuses_other_globals() {
        for (m, n) in [
            ("builtins", "eval"),
            ("__builtin__", "getattr"),
            ("numpy.core.multiarray", "_reconstruct"),
            ("torch", "load"),
        ] {
            let mut p = P::new();
            p.global(m, n);
            let e = err(&zip_pt(&p.stop(), &[]));
            assert!(e.contains(&format!("`{m}.{n}`")), "{e}");
        }
    }

    #[test]
    fn refuses_builtins_eval_via_stack_global() {
        let mut p = P::new();
        p.0[1] = 4;
        p.stack_global("builtins", "eval")
            .op(0x94)
            .short_str("1+1")
            .op(0x85)
            .op(b'R');
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(
            e.contains("refusing to unpickle global `builtins.eval`"),
            "{e}"
        );
    }

    #[test]
    fn refuses_unsupported_opcodes() {
        let mut p = P::new();
        p.global("collections", "OrderedDict").op(b')').op(0x81); // NEWOBJ
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(
            e.ends_with("unsupported pickle opcode 0x81 (NEWOBJ)"),
            "{e}"
        );
        let e = err(&zip_pt(&[0x80, 2, 0xf0, b'.'], &[]));
        assert!(e.contains("unknown pickle opcode 0xf0"), "{e}");
        // Calling a storage class is not something torch.save writes.
        let mut p = P::new();
        p.global("torch", "FloatStorage").op(b')').op(b'R');
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(e.contains("refusing to call torch.FloatStorage"), "{e}");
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
    fn protocol4_parameters_memo_and_metadata() {
        // What torch.save(module.state_dict(), pickle_protocol=4) writes for a Parameter,
        // including the `_metadata` BUILD and a tensor shared through the memo.
        let mut p = P::new();
        p.0[1] = 4;
        p.op(0x95).raw(&0u64.to_le_bytes());
        p.stack_global("collections", "OrderedDict")
            .op(0x94)
            .op(b')')
            .op(b'R')
            .op(0x94)
            .op(b'(');
        p.short_str("module.w").op(0x94);
        p.stack_global("torch._utils", "_rebuild_parameter")
            .op(0x94);
        p.tensor("FloatStorage", "0", 2, 0, &[2], &[1]).op(0x94);
        p.op(0x88)
            .ordered_dict()
            .op(0x87)
            .op(b'R')
            .op(b'r')
            .raw(&100u32.to_le_bytes());
        p.short_str("tied").op(b'j').raw(&100u32.to_le_bytes());
        p.op(b'u');
        p.op(b'}')
            .short_str("_metadata")
            .ordered_dict()
            .short_str("")
            .op(b'}')
            .short_str("version")
            .op(b'K')
            .op(1);
        p.op(b's').op(b's').op(b's').op(b'b');
        let file = zip_pt(&p.stop(), &[("0", f32s(&[3.0, 4.0]))]);
        let m = read_pt_bytes(&file, "head.pt").unwrap();
        assert_eq!(m.keys().collect::<Vec<_>>(), ["module.w", "tied"]);
        assert_eq!(m["module.w"].to_f32(), [3.0, 4.0]);
        assert_eq!(m["tied"], m["module.w"]);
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

    #[test]
    fn value_floods_are_refused() {
        let mut p = P::new();
        p.raw(&vec![b'N'; 1 << 24]);
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(e.contains("values"), "{e}");
    }
}
