//! The values the interpreter builds: globals as inert markers, storages, tensors, and the
//! containers, torn down without recursion.

use std::cell::RefCell;
use std::rc::Rc;

use crate::dtype::DType;

/// Globals the interpreter recognises. They are markers only: nothing is ever imported.
#[derive(Clone, Debug)]
pub(in crate::checkpoint::pt) enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    RebuildParameterWithState,
    Storage(StorageKind),
    /// A class or function a released training checkpoint names for its non-tensor state
    /// (optimiser, scheduler, hyper-parameters): only accepted when reading such a file
    /// ([`Unpickler::released`]), never called; whatever it would build is [`Value::Opaque`].
    Opaque(Rc<str>),
    /// `collections.defaultdict` (optimiser state): read as a plain dict, factory ignored.
    DefaultDict,
}

#[derive(Clone, Debug)]
pub(in crate::checkpoint::pt) enum StorageKind {
    Float(DType),
    /// A torch storage class we do not load (e.g. `torch.LongStorage`), kept by name so the
    /// error can say which tensor needed it.
    Other(Rc<str>),
}

#[derive(Debug)]
pub(in crate::checkpoint::pt) struct StorageRef {
    pub(in crate::checkpoint::pt) kind: StorageKind,
    pub(in crate::checkpoint::pt) key: Rc<str>,
    pub(in crate::checkpoint::pt) numel: u64,
}

#[derive(Debug)]
pub(in crate::checkpoint::pt) struct TensorRef {
    pub(in crate::checkpoint::pt) storage: Rc<StorageRef>,
    pub(in crate::checkpoint::pt) offset: u64,
    pub(in crate::checkpoint::pt) shape: Vec<u64>,
    pub(in crate::checkpoint::pt) stride: Vec<u64>,
}

#[derive(Clone, Debug)]
pub(in crate::checkpoint::pt) enum Value {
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
    /// An object a released file describes but that is never constructed (its arguments and
    /// state are dropped); the flattening skips it like any non-tensor leaf.
    Opaque,
}

impl Value {
    pub(in crate::checkpoint::pt) fn kind(&self) -> &'static str {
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
            Value::Opaque => "an opaque object",
        }
    }
}

#[derive(Debug, Default)]
pub(in crate::checkpoint::pt) struct Items(pub(in crate::checkpoint::pt) Vec<Value>);

#[derive(Debug, Default)]
pub(in crate::checkpoint::pt) struct Pairs(pub(in crate::checkpoint::pt) Vec<(Value, Value)>);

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

pub(super) fn teardown(mut work: Vec<Value>) {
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
