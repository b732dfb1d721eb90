//! A restricted unpickler: the pickle virtual machine of protocols 2–5 (the binary opcodes, as
//! Python's `pickle` module and `torch.save` write them), producing [`Value`]s and calling
//! nothing.
//!
//! Python's unpickler resolves every `GLOBAL` to an importable object and `REDUCE` calls it, so
//! a file can run any code. Here a global is first checked against [`ALLOWED`]; one that is not
//! there is refused with its module and name, before the next opcode is read. The allowed ones
//! are given a meaning of our own (a tensor from `_rebuild_tensor_v2`, a dict from
//! `OrderedDict`, OmegaConf's containers as plain [`Object`]s); none is ever called. The text
//! opcodes of protocols 0–1, extension codes (`EXT*`, which look globals up in a registry) and
//! out-of-band buffers are refused by name.
//!
//! Every length read from the file is checked against the bytes left before anything is
//! allocated, and the memo is a map (an index from the file allocates nothing).
use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

use crate::error::{Error, Result};
use crate::value::{Dtype, Object, StorageRef, TensorRef, Value};

/// What an allowed global stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    /// `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks[, metadata])`.
    RebuildTensor,
    /// `torch._utils._rebuild_parameter(tensor, requires_grad, hooks)`: the tensor.
    RebuildParameter,
    /// `collections.OrderedDict(...)` and `collections.defaultdict(factory)`: a dict.
    Dict,
    /// `_codecs.encode(text, "latin1")`: protocol 2's bytes.
    CodecsEncode,
    /// `dill._dill._load_type(name)`: a builtin type, named.
    DillLoadType,
    /// `copyreg._reconstructor(cls, base, state)`: an instance of `cls`.
    Reconstructor,
    /// `builtins.set` / `frozenset` (a list of items).
    Set,
    /// A class whose instances are read as plain data ([`Object`]).
    DataClass,
    /// A value only (a type token, a storage class): referring to it is harmless, calling it is
    /// refused.
    Token,
}

/// The allow-list: (module, name, role). A name `*` allows every name of the module in that role.
const ALLOWED: &[(&str, &str, Role)] = &[
    ("torch._utils", "_rebuild_tensor_v2", Role::RebuildTensor),
    ("torch._utils", "_rebuild_parameter", Role::RebuildParameter),
    ("collections", "OrderedDict", Role::Dict),
    ("collections", "defaultdict", Role::Dict),
    ("_codecs", "encode", Role::CodecsEncode),
    ("dill._dill", "_load_type", Role::DillLoadType),
    ("copyreg", "_reconstructor", Role::Reconstructor),
    ("builtins", "set", Role::Set),
    ("builtins", "frozenset", Role::Set),
    ("omegaconf.dictconfig", "DictConfig", Role::DataClass),
    ("omegaconf.listconfig", "ListConfig", Role::DataClass),
    ("omegaconf.nodes", "*", Role::DataClass),
    ("omegaconf.base", "ContainerMetadata", Role::DataClass),
    ("omegaconf.base", "Metadata", Role::DataClass),
    ("typing", "Any", Role::Token),
    ("builtins", "object", Role::Token),
    ("builtins", "dict", Role::Token),
    ("builtins", "list", Role::Token),
    ("builtins", "tuple", Role::Token),
    ("builtins", "str", Role::Token),
    ("builtins", "int", Role::Token),
    ("builtins", "float", Role::Token),
    ("builtins", "bool", Role::Token),
    ("builtins", "bytes", Role::Token),
    ("torch", "*Storage", Role::Token),
];

/// The builtin type names dill's `_load_type` may name.
const DILL_TYPES: &[&str] = &["dict", "list", "tuple", "set", "frozenset", "str", "int", "float", "bool", "bytes", "object", "NoneType", "type"];

fn role(module: &str, name: &str) -> Option<Role> {
    ALLOWED.iter().find_map(|&(m, n, r)| {
        let name_ok = match n.strip_prefix('*') {
            Some("") => true,
            Some(suffix) => name.ends_with(suffix) && name.chars().all(|c| c.is_ascii_alphanumeric()),
            None => n == name,
        };
        (m == module && name_ok).then_some(r)
    })
}

/// Unpickles `data` (one pickle, up to its `STOP`). `source` names it in errors.
///
/// # Errors
/// A global outside the allow-list, an unsupported opcode, a truncated or malformed stream.
pub fn unpickle(data: &[u8], source: &str) -> Result<Value> {
    Machine { data, pos: 0, source, stack: Vec::new(), marks: Vec::new(), memo: HashMap::new() }.run()
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    source: &'a str,
    stack: Vec<Value>,
    /// The stacks saved by `MARK`.
    marks: Vec<Vec<Value>>,
    memo: HashMap<u32, Value>,
}

impl Machine<'_> {
    fn err(&self, msg: impl Into<String>) -> Error {
        Error::Pickle { file: self.source.to_string(), offset: self.pos, msg: msg.into() }
    }

    fn take(&mut self, n: usize) -> Result<&[u8]> {
        let left = self.data.len() - self.pos;
        if n > left {
            return Err(self.err(format!("a length of {n} bytes, but only {left} are left in the stream")));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }

    fn le<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    /// A length field: checked to fit in the rest of the stream before use.
    fn len(&mut self, n: u64) -> Result<usize> {
        let left = (self.data.len() - self.pos) as u64;
        if n > left {
            return Err(self.err(format!("a length of {n} bytes, but only {left} are left in the stream")));
        }
        Ok(n as usize)
    }

    fn pop(&mut self) -> Result<Value> {
        self.stack.pop().ok_or_else(|| self.err("pop from an empty stack"))
    }

    fn top(&mut self) -> Result<&mut Value> {
        let e = self.err("an empty stack");
        self.stack.last_mut().ok_or(e)
    }

    /// The items pushed since the last `MARK`, and that mark removed.
    fn pop_mark(&mut self) -> Result<Vec<Value>> {
        let saved = self.marks.pop().ok_or_else(|| self.err("no MARK to pop to"))?;
        Ok(std::mem::replace(&mut self.stack, saved))
    }

    fn text(&mut self, n: usize) -> Result<Value> {
        let (file, offset) = (self.source.to_string(), self.pos);
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|e| Error::Pickle { file, offset, msg: format!("a string that is not UTF-8: {e}") })?;
        Ok(Value::Str(Rc::from(s)))
    }

    fn bytes(&mut self, n: usize) -> Result<Value> {
        Ok(Value::Bytes(Rc::new(self.take(n)?.to_vec())))
    }

    fn int_from_le(&mut self, b: &[u8]) -> Value {
        if b.is_empty() {
            return Value::Int(0);
        }
        if b.len() <= 8 {
            let neg = b[b.len() - 1] & 0x80 != 0;
            let mut a = [if neg { 0xff } else { 0 }; 8];
            a[..b.len()].copy_from_slice(b);
            return Value::Int(i64::from_le_bytes(a));
        }
        Value::BigInt(Rc::new(b.to_vec()))
    }

    fn global(&self, module: &str, name: &str) -> Result<Value> {
        match role(module, name) {
            Some(_) => Ok(Value::Global(Rc::new((module.to_string(), name.to_string())))),
            None => Err(Error::Refused { file: self.source.to_string(), module: module.to_string(), name: name.to_string() }),
        }
    }

    fn line(&mut self) -> Result<String> {
        let rest = &self.data[self.pos..];
        let end = rest.iter().position(|&c| c == b'\n').ok_or_else(|| self.err("GLOBAL without its newline"))?;
        let s = String::from_utf8(rest[..end].to_vec()).map_err(|_| self.err("a GLOBAL name that is not UTF-8"))?;
        self.pos += end + 1;
        Ok(s)
    }

    fn memo_get(&self, i: u32) -> Result<Value> {
        self.memo.get(&i).cloned().ok_or_else(|| self.err(format!("memo entry {i} was never stored")))
    }

    fn run(mut self) -> Result<Value> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if !(2..=5).contains(&proto) {
                        return Err(self.err(format!("pickle protocol {proto} (protocols 2 to 5 are read)")));
                    }
                }
                0x95 => {
                    // FRAME: a length hint only.
                    self.le::<8>()?;
                }
                b'.' => return self.pop(),
                b'(' => self.marks.push(std::mem::take(&mut self.stack)),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?.clone();
                    self.stack.push(v);
                }
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(self.le()?);
                    self.stack.push(Value::Int(v as i64));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.stack.push(Value::Int(v as i64));
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.le()?);
                    self.stack.push(Value::Int(v as i64));
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a { self.u8()? as i64 } else { i32::from_le_bytes(self.le()?) as i64 };
                    if n < 0 {
                        return Err(self.err("LONG4 with a negative length"));
                    }
                    let n = self.len(n as u64)?;
                    let b = self.take(n)?.to_vec();
                    let v = self.int_from_le(&b);
                    self.stack.push(v);
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.le()?);
                    self.stack.push(Value::Float(v));
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        b'X' => u32::from_le_bytes(self.le()?) as u64,
                        0x8c => self.u8()? as u64,
                        _ => u64::from_le_bytes(self.le()?),
                    };
                    let n = self.len(n)?;
                    let v = self.text(n)?;
                    self.stack.push(v);
                }
                b'B' | b'C' | 0x8e | 0x96 | b'T' | b'U' => {
                    let n = match op {
                        b'B' | b'T' => u32::from_le_bytes(self.le()?) as u64,
                        b'C' | b'U' => self.u8()? as u64,
                        _ => u64::from_le_bytes(self.le()?),
                    };
                    let n = self.len(n)?;
                    let v = self.bytes(n)?;
                    self.stack.push(v);
                }
                b']' => self.stack.push(Value::List(Rc::new(RefCell::new(Vec::new())))),
                b'}' => self.stack.push(Value::Dict(Rc::new(RefCell::new(Vec::new())))),
                b')' => self.stack.push(Value::Tuple(Rc::new(Vec::new()))),
                0x8f => self.stack.push(Value::Set(Rc::new(RefCell::new(Vec::new())))),
                b'a' => {
                    let v = self.pop()?;
                    self.extend_list(vec![v])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.extend_list(items)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?;
                }
                0x90 => {
                    let items = self.pop_mark()?;
                    match self.top()? {
                        Value::Set(s) => s.borrow_mut().extend(items),
                        other => {
                            let t = other.type_name();
                            return Err(self.err(format!("ADDITEMS on {t}")));
                        }
                    }
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Set(Rc::new(RefCell::new(items))));
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Tuple(Rc::new(items)));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err(self.err(format!("TUPLE{n} on a stack of {}", self.stack.len())));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.stack.push(Value::Tuple(Rc::new(items)));
                }
                b'q' | b'r' => {
                    let i = if op == b'q' { self.u8()? as u32 } else { u32::from_le_bytes(self.le()?) };
                    let v = self.top()?.clone();
                    self.memo.insert(i, v);
                }
                0x94 => {
                    let i = self.memo.len() as u32;
                    let v = self.top()?.clone();
                    self.memo.insert(i, v);
                }
                b'h' | b'j' => {
                    let i = if op == b'h' { self.u8()? as u32 } else { u32::from_le_bytes(self.le()?) };
                    let v = self.memo_get(i)?;
                    self.stack.push(v);
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let g = self.global(&module, &name)?;
                    self.stack.push(g);
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Some(m), Some(n)) = (module.as_str(), name.as_str()) else {
                        return Err(self.err("STACK_GLOBAL on values that are not strings"));
                    };
                    let g = self.global(m, n)?;
                    self.stack.push(g);
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let v = self.reduce(callable, args)?;
                    self.stack.push(v);
                }
                0x81 | 0x92 => {
                    let kwargs = if op == 0x92 { Some(self.pop()?) } else { None };
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let v = self.new_object(cls, args, kwargs)?;
                    self.stack.push(v);
                }
                b'b' => {
                    let state = self.pop()?;
                    self.build(state)?;
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.persistent(pid)?;
                    self.stack.push(v);
                }
                b'I' | b'L' | b'F' | b'S' | b'V' | b'g' | b'p' | b'l' | b'd' | b'i' | b'o' | b'P' => {
                    return Err(self.err(format!("opcode {:?} of the text protocols 0-1 is not read (protocols 2 to 5 are)", op as char)));
                }
                0x82..=0x84 => return Err(self.err("an EXT opcode (a global from copyreg's extension registry) is refused")),
                0x97 | 0x98 => return Err(self.err("out-of-band buffers (NEXT_BUFFER, READONLY_BUFFER) are not read")),
                other => return Err(self.err(format!("unknown opcode 0x{other:02x}"))),
            }
        }
    }

    fn extend_list(&mut self, items: Vec<Value>) -> Result<()> {
        match self.top()? {
            Value::List(l) => {
                l.borrow_mut().extend(items);
                Ok(())
            }
            other => {
                let t = other.type_name();
                Err(self.err(format!("APPEND on {t}")))
            }
        }
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<()> {
        if items.len() % 2 != 0 {
            return Err(self.err("SETITEMS with an odd number of items"));
        }
        let target = match self.top()? {
            Value::Dict(d) => d.clone(),
            // An object's dict state filled in place is not a thing pickle writes; refuse.
            other => {
                let t = other.type_name();
                return Err(self.err(format!("SETITEM on {t}")));
            }
        };
        let mut it = items.into_iter();
        let mut d = target.borrow_mut();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.push((k, v));
        }
        Ok(())
    }

    fn global_of(&self, v: &Value, what: &str) -> Result<(String, String, Role)> {
        match v {
            Value::Global(g) => {
                let r = role(&g.0, &g.1).ok_or_else(|| self.err("internal: a global outside the allow-list"))?;
                Ok((g.0.clone(), g.1.clone(), r))
            }
            other => Err(self.err(format!("{what} on {}, not a global", other.type_name()))),
        }
    }

    fn args_of(&self, args: Value, what: &str) -> Result<Vec<Value>> {
        match args {
            Value::Tuple(t) => Ok(t.as_ref().clone()),
            other => Err(self.err(format!("{what}'s arguments are {}, not a tuple", other.type_name()))),
        }
    }

    fn reduce(&mut self, callable: Value, args: Value) -> Result<Value> {
        let (module, name, role) = self.global_of(&callable, "REDUCE")?;
        let a = self.args_of(args, &format!("{module}.{name}"))?;
        let bad = |m: &Self, msg: String| Err(m.err(format!("{module}.{name}: {msg}")));
        match role {
            Role::RebuildTensor => {
                if a.len() < 4 {
                    return bad(self, format!("{} arguments, expected at least 4", a.len()));
                }
                let Value::Storage(storage) = &a[0] else { return bad(self, format!("its storage is {}", a[0].type_name())) };
                let offset = self.index(&a[1], "storage_offset")?;
                let shape = self.indices(&a[2], "size")?;
                let stride = self.indices(&a[3], "stride")?;
                if shape.len() != stride.len() {
                    return bad(self, format!("size has {} dimensions, stride {}", shape.len(), stride.len()));
                }
                Ok(Value::Tensor(Rc::new(TensorRef { storage: storage.clone(), offset, shape, stride })))
            }
            Role::RebuildParameter => match a.first() {
                Some(t @ Value::Tensor(_)) => Ok(t.clone()),
                _ => bad(self, "its first argument is not a tensor".into()),
            },
            Role::Dict => {
                let d = Rc::new(RefCell::new(Vec::new()));
                // OrderedDict(iterable of pairs): the pairs; defaultdict(factory): empty.
                if name == "OrderedDict" {
                    if let Some(Value::List(l)) = a.first() {
                        for pair in l.borrow().iter() {
                            match pair {
                                Value::Tuple(t) if t.len() == 2 => d.borrow_mut().push((t[0].clone(), t[1].clone())),
                                other => return bad(self, format!("an item {} that is not a (key, value) pair", other.type_name())),
                            }
                        }
                    }
                }
                Ok(Value::Dict(d))
            }
            Role::CodecsEncode => match (a.first(), a.get(1).and_then(Value::as_str)) {
                (Some(Value::Str(s)), Some("latin1" | "latin-1")) => {
                    let b: Option<Vec<u8>> = s.chars().map(|c| u8::try_from(c as u32).ok()).collect();
                    match b {
                        Some(b) => Ok(Value::Bytes(Rc::new(b))),
                        None => bad(self, "a character outside latin-1".into()),
                    }
                }
                _ => bad(self, "only encode(str, \"latin1\") is read".into()),
            },
            Role::DillLoadType => match a.first().and_then(Value::as_str) {
                Some(t) if DILL_TYPES.contains(&t) => Ok(Value::Global(Rc::new(("builtins".into(), t.into())))),
                Some(t) => Err(Error::Refused { file: self.source.to_string(), module: "dill._dill._load_type".into(), name: t.into() }),
                None => bad(self, "its argument is not a type name".into()),
            },
            Role::Reconstructor => {
                let cls = a.first().cloned().unwrap_or(Value::None);
                let (m, n, r) = self.global_of(&cls, "copyreg._reconstructor")?;
                if r != Role::DataClass {
                    return bad(self, format!("{m}.{n} is not a class read as data"));
                }
                Ok(self.object(m, n, a[1..].to_vec()))
            }
            Role::Set => {
                let items = match a.first() {
                    Some(Value::List(l)) => l.borrow().clone(),
                    Some(Value::Tuple(t)) => t.as_ref().clone(),
                    Some(Value::Set(s)) => s.borrow().clone(),
                    None => Vec::new(),
                    Some(other) => return bad(self, format!("an argument {}", other.type_name())),
                };
                Ok(Value::Set(Rc::new(RefCell::new(items))))
            }
            Role::DataClass => Ok(self.object(module, name, a)),
            Role::Token => bad(self, "is allowed as a value but not called".into()),
        }
    }

    fn new_object(&mut self, cls: Value, args: Value, kwargs: Option<Value>) -> Result<Value> {
        let (module, name, role) = self.global_of(&cls, "NEWOBJ")?;
        let mut a = self.args_of(args, &format!("{module}.{name}"))?;
        match role {
            Role::DataClass => {
                if let Some(k) = kwargs {
                    a.push(k);
                }
                Ok(self.object(module, name, a))
            }
            Role::Dict => Ok(Value::Dict(Rc::new(RefCell::new(Vec::new())))),
            Role::Set => Ok(Value::Set(Rc::new(RefCell::new(Vec::new())))),
            _ => Err(self.err(format!("{module}.{name}: NEWOBJ of a global that is not a class read as data"))),
        }
    }

    fn object(&self, module: String, name: String, args: Vec<Value>) -> Value {
        Value::Object(Rc::new(RefCell::new(Object { class: (module, name), args, state: None })))
    }

    fn build(&mut self, state: Value) -> Result<()> {
        match self.top()? {
            Value::Object(o) => {
                o.borrow_mut().state = Some(state);
                Ok(())
            }
            // An OrderedDict's BUILD (its __dict__, usually None or {}) changes no item.
            Value::Dict(_) => Ok(()),
            // A tensor's BUILD: `_rebuild_tensor_v2`'s metadata-free state (an empty dict or
            // an OrderedDict of hooks) changes no value.
            Value::Tensor(_) => Ok(()),
            other => {
                let t = other.type_name();
                Err(self.err(format!("BUILD on {t}")))
            }
        }
    }

    /// torch's persistent id `('storage', storage_type, key, location, numel)`.
    fn persistent(&mut self, pid: Value) -> Result<Value> {
        let Value::Tuple(t) = pid else { return Err(self.err(format!("a persistent id that is {}, not a tuple", pid.type_name()))) };
        if t.len() != 5 || t[0].as_str() != Some("storage") {
            return Err(self.err("a persistent id other than ('storage', type, key, location, numel)"));
        }
        let dtype = match &t[1] {
            Value::Global(g) if g.0 == "torch" => Dtype::from_storage_class(&g.1),
            _ => None,
        }
        .ok_or_else(|| self.err(format!("storage type {} is not a torch typed storage", t[1].type_name())))?;
        let key = t[2].as_str().ok_or_else(|| self.err("a storage key that is not a string"))?;
        if key.is_empty() || !key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(self.err(format!("storage key {key:?} is not a plain name")));
        }
        let numel = self.index(&t[4], "numel")?;
        Ok(Value::Storage(Rc::new(StorageRef { key: key.to_string(), dtype, numel })))
    }

    fn index(&self, v: &Value, what: &str) -> Result<usize> {
        match v.as_int() {
            Some(i) if i >= 0 => Ok(i as usize),
            _ => Err(self.err(format!("{what} is {}, not a non-negative int", v.type_name()))),
        }
    }

    fn indices(&self, v: &Value, what: &str) -> Result<Vec<usize>> {
        match v {
            Value::Tuple(t) => t.iter().map(|x| self.index(x, what)).collect(),
            other => Err(self.err(format!("{what} is {}, not a tuple", other.type_name()))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn allow_list_patterns() {
        assert_eq!(role("torch", "FloatStorage"), Some(Role::Token));
        assert_eq!(role("torch", "load"), None);
        assert_eq!(role("torch", "os.Storage"), None);
        assert_eq!(role("omegaconf.nodes", "AnyNode"), Some(Role::DataClass));
        assert_eq!(role("builtins", "eval"), None);
        assert_eq!(role("os", "system"), None);
    }
}
