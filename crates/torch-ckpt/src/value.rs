//! The values a restricted unpickling produces: Python's plain data, and what torch's and
//! OmegaConf's allowed globals stand for, never a live object.
//!
//! Containers are shared (`Rc<RefCell<…>>`) because pickle's memo hands out the same object
//! again and later opcodes fill it in place (an empty dict is memoized, then `SETITEMS` fills
//! it); a copy would leave the memo's version empty.
use std::cell::RefCell;
use std::rc::Rc;

/// A shared, mutable container.
pub type Shared<T> = Rc<RefCell<T>>;

/// The element type of a storage, from its torch class (`torch.FloatStorage` → F32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl Dtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::F64 | Dtype::I64 => 8,
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::F16 | Dtype::BF16 | Dtype::I16 => 2,
            Dtype::I8 | Dtype::U8 | Dtype::Bool => 1,
        }
    }

    /// The dtype of a typed storage class of module `torch`, if it is one.
    pub fn from_storage_class(name: &str) -> Option<Self> {
        Some(match name {
            "DoubleStorage" => Dtype::F64,
            "FloatStorage" => Dtype::F32,
            "HalfStorage" => Dtype::F16,
            "BFloat16Storage" => Dtype::BF16,
            "LongStorage" => Dtype::I64,
            "IntStorage" => Dtype::I32,
            "ShortStorage" => Dtype::I16,
            "CharStorage" => Dtype::I8,
            "ByteStorage" => Dtype::U8,
            "BoolStorage" => Dtype::Bool,
            _ => return None,
        })
    }
}

/// A storage of the archive (`data/<key>`), as a persistent id names it.
#[derive(Debug, Clone, PartialEq)]
pub struct StorageRef {
    pub key: String,
    pub dtype: Dtype,
    /// Elements, as the pickle states it (checked against the entry's size when read).
    pub numel: usize,
}

/// A tensor: a strided view of a storage (`torch._utils._rebuild_tensor_v2`).
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    pub storage: Rc<StorageRef>,
    /// In elements.
    pub offset: usize,
    pub shape: Vec<usize>,
    /// In elements.
    pub stride: Vec<usize>,
}

/// An instance of an allowed data class (OmegaConf's containers and nodes): what would have been
/// passed to its constructor, and the state `BUILD` would have set. Nothing is constructed.
#[derive(Debug, Clone)]
pub struct Object {
    /// (module, name) of the class.
    pub class: (String, String),
    pub args: Vec<Value>,
    pub state: Option<Value>,
}

/// One unpickled value.
#[derive(Debug, Clone)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// A Python int outside i64: its little-endian two's-complement bytes.
    BigInt(Rc<Vec<u8>>),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<Vec<u8>>),
    List(Shared<Vec<Value>>),
    Tuple(Rc<Vec<Value>>),
    /// Insertion order kept (Python dicts are ordered).
    Dict(Shared<Vec<(Value, Value)>>),
    Set(Shared<Vec<Value>>),
    /// An allowed global named as a value (a class or a type token such as `typing.Any`): never
    /// called.
    Global(Rc<(String, String)>),
    Object(Shared<Object>),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
}

impl Value {
    /// The Python type's name, for messages.
    pub fn type_name(&self) -> String {
        match self {
            Value::None => "None".into(),
            Value::Bool(_) => "bool".into(),
            Value::Int(_) | Value::BigInt(_) => "int".into(),
            Value::Float(_) => "float".into(),
            Value::Str(_) => "str".into(),
            Value::Bytes(_) => "bytes".into(),
            Value::List(_) => "list".into(),
            Value::Tuple(_) => "tuple".into(),
            Value::Dict(_) => "dict".into(),
            Value::Set(_) => "set".into(),
            Value::Global(g) => format!("the global {}.{}", g.0, g.1),
            Value::Object(o) => {
                let o = o.borrow();
                format!("{}.{}", o.class.0, o.class.1)
            }
            Value::Storage(_) => "a storage".into(),
            Value::Tensor(_) => "a tensor".into(),
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }

    /// The value under string key `key` of a dict (None for another type or a missing key); the
    /// last one where the pickle set a key twice, as Python's dict keeps.
    pub fn get(&self, key: &str) -> Option<Value> {
        match self {
            Value::Dict(d) => d.borrow().iter().rev().find(|(k, _)| k.as_str() == Some(key)).map(|(_, v)| v.clone()),
            _ => None,
        }
    }

    /// A dict's entries (a copy of the list of pairs; the values stay shared).
    pub fn dict_items(&self) -> Option<Vec<(Value, Value)>> {
        match self {
            Value::Dict(d) => Some(d.borrow().clone()),
            _ => None,
        }
    }
}
