//! The pickle interpreter: the opcodes `torch.save` writes, the whitelist of globals (inert
//! markers; nothing is imported or called), the values it builds, and the limits on them.

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

use crate::dtype::DType;

use super::Res;

/// Values the interpreter may push (about 30 per tensor in a state dict). Each costs a few
/// dozen bytes, and one pickle byte can push one, so this bounds memory, not the file size.
const MAX_PUSHES: u64 = 1 << 23;

mod value;

pub(super) use value::*;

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

/// Globals a released training checkpoint may name for what is not a tensor: the optimiser
/// and scheduler objects a trainer pickles whole (PyTorch's `torch.optim` classes, Sparsh's own
/// schedulers in `tactile_ssl`, `functools.partial` around them, `collections.defaultdict` for
/// optimiser state), hyper-parameter containers (omegaconf's DictConfig/ListConfig and their
/// nodes, Lightning's AttributeDict, `argparse.Namespace`, `pathlib` paths, `typing.Any`), the
/// builtin types that appear as constructor arguments, numpy scalars and arrays (and the
/// `_codecs.encode` protocol 2 uses for their bytes), and torch's dtype/device/Size values.
/// All are data types or pure constructors; none is called here. Anything else, and in
/// particular everything that runs code (`builtins.eval`, `getattr`, `__import__`, `os`,
/// `posix`, `subprocess`, ...), is still refused by name.
fn opaque_allowed(module: &str, name: &str) -> bool {
    let class_like = |n: &str| {
        n.chars().next().is_some_and(|c| c.is_ascii_uppercase())
            && n.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_')
    };
    let dotted_ident = |m: &str| {
        m.split('.')
            .all(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_'))
    };
    if !dotted_ident(module) {
        return false;
    }
    match (module, name) {
        ("functools", "partial") | ("argparse", "Namespace") | ("typing", "Any") => true,
        ("_codecs", "encode") => true,
        ("pathlib", "Path" | "PosixPath" | "WindowsPath" | "PurePosixPath" | "PureWindowsPath") => {
            true
        }
        (
            "builtins" | "__builtin__",
            "dict" | "list" | "tuple" | "set" | "frozenset" | "int" | "float" | "str" | "bool"
            | "bytes" | "bytearray" | "complex" | "slice" | "range" | "object",
        ) => true,
        (
            "numpy" | "numpy.core.multiarray" | "numpy._core.multiarray",
            "dtype" | "ndarray" | "scalar" | "_reconstruct",
        ) => true,
        ("torch", "Size" | "device" | "dtype" | "strided") => true,
        ("torch", n) => matches!(
            n,
            "float32"
                | "float"
                | "float64"
                | "double"
                | "float16"
                | "half"
                | "bfloat16"
                | "int64"
                | "long"
                | "int32"
                | "int"
                | "int16"
                | "int8"
                | "uint8"
                | "bool"
        ),
        (m, n) if m == "torch.optim" || m.starts_with("torch.optim.") => class_like(n),
        (m, n) if m == "omegaconf" || m.starts_with("omegaconf.") => class_like(n),
        (m, n) if m == "tactile_ssl" || m.starts_with("tactile_ssl.") => class_like(n),
        (
            "pytorch_lightning.utilities.parsing"
            | "lightning.pytorch.utilities.parsing"
            | "lightning.fabric.utilities.data"
            | "lightning_fabric.utilities.data",
            "AttributeDict",
        ) => true,
        _ => false,
    }
}

/// Map a global to its marker, or refuse it. Only names are compared; nothing is resolved.
/// `released`: also accept [`opaque_allowed`]'s globals, as inert markers.
fn resolve_global(module: &str, name: &str, released: bool) -> Res<Global> {
    if released && (module, name) == ("collections", "defaultdict") {
        return Ok(Global::DefaultDict);
    }
    let refused = |extra: &str| {
        format!(
            "refusing to unpickle global `{}.{}`: only tensor storage and container types are allowed{extra}",
            module.escape_debug(),
            name.escape_debug()
        )
    };
    let g =
        match (module, name) {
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
            _ if released && opaque_allowed(module, name) => {
                Global::Opaque(format!("{module}.{name}").into())
            }
            _ if released => return Err(refused(
                " (and the optimiser, scheduler and hyper-parameter types of training checkpoints)",
            )),
            _ => return Err(refused("")),
        };
    Ok(g)
}

pub(super) struct Unpickler<'p> {
    data: &'p [u8],
    pos: usize,
    stack: Vec<Value>,
    /// Stack heights at each open MARK; pops may not reach below the innermost one.
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
    /// Values pushed so far, bounded by [`MAX_PUSHES`].
    pushes: u64,
    /// Reading a released training checkpoint: [`opaque_allowed`]'s globals become inert
    /// markers and the objects they would build [`Value::Opaque`].
    released: bool,
    /// The opaque globals met, for the caller to report.
    pub(super) opaque: std::collections::BTreeSet<String>,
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
    pub(super) fn new(data: &'p [u8]) -> Self {
        Unpickler {
            data,
            pos: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            pushes: 0,
            released: false,
            opaque: Default::default(),
        }
    }

    /// An interpreter for a released training checkpoint (see [`opaque_allowed`]).
    pub(super) fn released(data: &'p [u8]) -> Self {
        let mut u = Self::new(data);
        u.released = true;
        u
    }

    fn global(&mut self, module: &str, name: &str) -> Res<Value> {
        let g = resolve_global(module, name, self.released)?;
        if let Global::Opaque(n) = &g {
            self.opaque.insert(n.to_string());
        }
        Ok(Value::Global(g))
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
        if self.released && matches!(target, Value::Opaque) {
            return Ok(());
        }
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
        if self.released && matches!(target, Value::Opaque) {
            return Ok(());
        }
        let Value::List(list) = target else {
            return Err(self.malformed(&format!("APPEND(S) on {}", target.kind())));
        };
        let mut l = list
            .try_borrow_mut()
            .map_err(|_| self.malformed("list is busy"))?;
        l.0.extend(items);
        Ok(())
    }

    pub(super) fn run(&mut self) -> Res<Value> {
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
                    let g = self.global(module, name)?;
                    self.push(g);
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Value::Str(module), Value::Str(name)) = (&module, &name) else {
                        return Err(self.malformed("STACK_GLOBAL needs two strings"));
                    };
                    let g = self.global(module, name)?;
                    self.push(g);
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
                // NEWOBJ / NEWOBJ_EX: `cls.__new__(cls, *args)`; only ever an opaque object.
                0x81 | 0x92 if self.released => {
                    if op == 0x92 {
                        self.pop()?;
                    }
                    let _args = self.pop()?;
                    let cls = self.pop()?;
                    match cls {
                        Value::Global(Global::Opaque(_)) => self.push(Value::Opaque),
                        Value::Global(Global::DefaultDict) => self.push(Value::Dict(Rc::default())),
                        other => {
                            self.pos = at;
                            return Err(self.malformed(&format!(
                                "NEWOBJ of {} is not supported",
                                other.kind()
                            )));
                        }
                    }
                }
                // Sets (of hyper-parameter values) are opaque leaves.
                0x8f if self.released => self.push(Value::Opaque),
                0x90 if self.released => {
                    self.pop_mark()?;
                    if !matches!(self.top()?, Value::Opaque) {
                        return Err(self.malformed("ADDITEMS on something that is not a set"));
                    }
                }
                0x91 if self.released => {
                    self.pop_mark()?;
                    self.push(Value::Opaque);
                }
                b'b' => {
                    // torch.save's state dicts carry `_metadata` (per-module version numbers)
                    // as instance state of the OrderedDict: it names no tensors, so drop it.
                    // An opaque object's state is dropped with it.
                    let _state = self.pop()?;
                    let target = self.top()?;
                    if !(matches!(target, Value::Dict(_))
                        || self.released && matches!(target, Value::Opaque))
                    {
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
            // Never called: the object it would build is opaque.
            Global::Opaque(_) => Ok(Value::Opaque),
            Global::DefaultDict => Ok(Value::Dict(Rc::default())),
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
                    // PyTorch has no block-quantized storage: never made by the reader.
                    StorageKind::Float(DType::Q8_0 | DType::Q4_0) => "a block-quantized storage",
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

#[cfg(test)]
mod tests;
