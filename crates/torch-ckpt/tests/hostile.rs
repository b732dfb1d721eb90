//! Hostile checkpoints: pickles that would run code in Python's unpickler, or claim lengths the
//! file does not hold, are refused with a message naming what was refused, and nothing runs.
//! Also: a well-formed archive with a tensor and an OmegaConf-style config reads back exactly,
//! and views outside their storage are refused.
//!
//! The pickles are written opcode by opcode (protocol 2, as torch.save writes them), each with
//! the gadget a real attack uses: `touch <marker>` through `os.system`, so a test would see the
//! marker file if anything ran.
use std::io::Write;
use std::path::Path;

use diffpolicy_torch_ckpt::{unpickle, Dtype, Error, TorchCheckpoint, Value};

/// A pickle: PROTO 2, the body, STOP.
fn pickle(body: &[u8]) -> Vec<u8> {
    let mut p = vec![0x80, 2];
    p.extend_from_slice(body);
    p.push(b'.');
    p
}

fn s(text: &str) -> Vec<u8> {
    // BINUNICODE
    let mut v = vec![b'X'];
    v.extend_from_slice(&(text.len() as u32).to_le_bytes());
    v.extend_from_slice(text.as_bytes());
    v
}

fn global(module: &str, name: &str) -> Vec<u8> {
    format!("c{module}\n{name}\n").into_bytes()
}

/// `callable(*args)` with one string argument: GLOBAL, arg, TUPLE1, REDUCE.
fn call1(module: &str, name: &str, arg: &str) -> Vec<u8> {
    let mut v = global(module, name);
    v.extend(s(arg));
    v.push(0x85);
    v.push(b'R');
    v
}

/// A torch.save-like archive holding `data.pkl` and the given storages.
fn archive(dir: &Path, pkl: &[u8], storages: &[(&str, Vec<u8>)]) -> std::path::PathBuf {
    let path = dir.join("ck.ckpt");
    let mut z = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", opts).unwrap();
    z.write_all(pkl).unwrap();
    z.start_file("archive/byteorder", opts).unwrap();
    z.write_all(b"little").unwrap();
    for (k, b) in storages {
        z.start_file(format!("archive/data/{k}"), opts).unwrap();
        z.write_all(b).unwrap();
    }
    z.finish().unwrap();
    path
}

/// Opens an archive holding `pkl`, expecting a refusal; the payloads would `touch MARKER` in the
/// working folder (the crate's), which must not exist afterwards.
fn refused(pkl: &[u8]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let marker = std::env::current_dir().unwrap().join("MARKER");
    let path = archive(dir.path(), pkl, &[]);
    let e = match TorchCheckpoint::open(&path) {
        Ok(_) => panic!("a hostile pickle was accepted"),
        Err(e) => e,
    };
    assert!(!marker.exists(), "something ran");
    let msg = e.to_string();
    assert!(msg.contains("ck.ckpt"), "the message names the file: {msg}");
    msg
}

#[test]
fn os_system_is_refused_by_name() {
    let msg = refused(&pickle(&call1("os", "system", "touch MARKER")));
    assert!(msg.contains("`os.system`") && msg.contains("nothing was run"), "{msg}");
    // posix.system is what `os.system` pickles as on Linux.
    let msg = refused(&pickle(&call1("posix", "system", "touch MARKER")));
    assert!(msg.contains("`posix.system`"), "{msg}");
}

#[test]
fn eval_and_popen_are_refused() {
    let msg = refused(&pickle(&call1("builtins", "eval", "__import__('os').system('touch MARKER')")));
    assert!(msg.contains("`builtins.eval`"), "{msg}");
    // subprocess.Popen(["touch", MARKER])
    let mut body = global("subprocess", "Popen");
    body.push(b']');
    body.push(b'(');
    body.extend(s("touch"));
    body.extend(s("MARKER"));
    body.push(b'e');
    body.push(0x85);
    body.push(b'R');
    let msg = refused(&pickle(&body));
    assert!(msg.contains("`subprocess.Popen`"), "{msg}");
    // The same through STACK_GLOBAL (protocol 4's form).
    let mut body = s("subprocess");
    body.extend(s("Popen"));
    body.push(0x93);
    let msg = refused(&pickle(&body));
    assert!(msg.contains("`subprocess.Popen`"), "{msg}");
}

#[test]
fn nested_reduce_is_refused_at_its_first_global() {
    // getattr(__import__("os"), "system")("touch MARKER")
    let mut body = global("builtins", "getattr");
    body.extend(call1("builtins", "__import__", "os"));
    body.extend(s("system"));
    body.push(0x86);
    body.push(b'R');
    body.extend(s("touch MARKER"));
    body.push(0x85);
    body.push(b'R');
    let msg = refused(&pickle(&body));
    assert!(msg.contains("`builtins.getattr`"), "{msg}");
    // An allowed function whose argument is a call of a refused one.
    let mut body = global("collections", "OrderedDict");
    body.extend(call1("os", "system", "touch MARKER"));
    body.push(0x85);
    body.push(b'R');
    let msg = refused(&pickle(&body));
    assert!(msg.contains("`os.system`"), "{msg}");
}

#[test]
fn a_global_hidden_in_a_dict_key_is_refused() {
    // {"cfg": {os.system("touch MARKER"): 1}}
    let mut body = vec![b'}'];
    body.extend(s("cfg"));
    body.push(b'}');
    body.extend(call1("os", "system", "touch MARKER"));
    body.push(b'K');
    body.push(1);
    body.push(b's');
    body.push(b's');
    let msg = refused(&pickle(&body));
    assert!(msg.contains("`os.system`"), "{msg}");
}

#[test]
fn calling_an_allowed_type_token_is_refused() {
    // typing.Any may appear as a value (OmegaConf metadata) but not be called.
    let msg = refused(&pickle(&call1("typing", "Any", "x")));
    assert!(msg.contains("typing.Any") && msg.contains("not called"), "{msg}");
    // dill's _load_type only answers builtin type names.
    let msg = refused(&pickle(&call1("dill._dill", "_load_type", "FunctionType")));
    assert!(msg.contains("FunctionType"), "{msg}");
}

#[test]
fn huge_lengths_are_refused_before_allocating() {
    // LONG4 claiming 2 GB, BINBYTES8 claiming 2^62 bytes, BINUNICODE claiming 4 GB.
    let mut long4 = vec![0x8b];
    long4.extend_from_slice(&i32::MAX.to_le_bytes());
    let mut bytes8 = vec![0x8e];
    bytes8.extend_from_slice(&(1u64 << 62).to_le_bytes());
    let mut uni = vec![b'X'];
    uni.extend_from_slice(&u32::MAX.to_le_bytes());
    for body in [long4, bytes8, uni] {
        let msg = refused(&pickle(&body));
        assert!(msg.contains("only") && msg.contains("left in the stream"), "{msg}");
    }
    // A memo index from the file allocates nothing: LONG_BINGET 0xffffffff.
    let msg = refused(&pickle(&[b'j', 0xff, 0xff, 0xff, 0xff]));
    assert!(msg.contains("never stored"), "{msg}");
}

#[test]
fn text_protocol_and_ext_opcodes_are_refused() {
    // INST (protocol 0's call) and EXT1 (the copyreg registry).
    let msg = refused(b"(ios\nsystem\nS'touch MARKER'\no.");
    assert!(msg.contains("text protocols"), "{msg}");
    let msg = refused(&pickle(&[0x82, 1]));
    assert!(msg.contains("EXT"), "{msg}");
}

#[test]
fn truncated_and_garbled_streams_are_errors() {
    for bad in [&b"\x80\x02"[..], b"\x80\x02}X\x05\x00\x00\x00ab", b"\x80\x02s.", b"\x80\x09}.", b"\x80\x02\xff."] {
        let e = unpickle(bad, "test.pkl").unwrap_err();
        assert!(matches!(e, Error::Pickle { .. }), "{e}");
    }
}

/// The well-formed case: an OrderedDict state dict with one float tensor (a transposed view, to
/// exercise strides) and an OmegaConf-like config object, as diffusion_policy's checkpoints hold.
#[test]
fn a_checkpoint_reads_back_exactly() {
    let values: Vec<f32> = (0..6).map(|i| i as f32 * 0.5 - 1.0).collect();
    let storage: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut body = vec![b'}'];
    // "state_dict": OrderedDict([("w", _rebuild_tensor_v2(storage, 0, (3, 2), (1, 3), False, OrderedDict()))])
    body.extend(s("state_dict"));
    body.extend(global("collections", "OrderedDict"));
    body.push(b')');
    body.push(b'R');
    body.extend(s("w"));
    body.extend(global("torch._utils", "_rebuild_tensor_v2"));
    body.push(b'(');
    // persistent id ('storage', torch.FloatStorage, '0', 'cpu', 6)
    body.push(b'(');
    body.extend(s("storage"));
    body.extend(global("torch", "FloatStorage"));
    body.extend(s("0"));
    body.extend(s("cpu"));
    body.extend([b'K', 6]);
    body.push(b't');
    body.push(b'Q');
    body.extend([b'K', 0]);
    body.extend([b'K', 3, b'K', 2, 0x86]);
    body.extend([b'K', 1, b'K', 3, 0x86]);
    body.push(0x89);
    body.extend(global("collections", "OrderedDict"));
    body.push(b')');
    body.push(b'R');
    body.push(b't');
    body.push(b'R');
    body.push(b's');
    body.push(b's');
    // "cfg": DictConfig with state {"_content": {"lr": 0.5}}
    body.extend(s("cfg"));
    body.extend(global("omegaconf.dictconfig", "DictConfig"));
    body.push(b')');
    body.push(0x81);
    body.push(b'}');
    body.extend(s("_content"));
    body.push(b'}');
    body.extend(s("lr"));
    body.push(b'G');
    body.extend(0.5f64.to_be_bytes());
    body.push(b's');
    body.push(b's');
    body.push(b'b');
    body.push(b's');
    let dir = tempfile::tempdir().unwrap();
    let path = archive(dir.path(), &pickle(&body), &[("0", storage.clone())]);
    let mut ck = TorchCheckpoint::open(&path).unwrap();
    let sd = ck.root().get("state_dict").unwrap();
    let Some(Value::Tensor(t)) = sd.get("w") else { panic!("no tensor: {sd:?}") };
    let data = ck.tensor(&t).unwrap();
    assert_eq!((data.dtype, data.shape.clone()), (Dtype::F32, vec![3, 2]));
    let got: Vec<f32> = data.data.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
    // w[i][j] = storage[i + 3j].
    assert_eq!(got, [values[0], values[3], values[1], values[4], values[2], values[5]]);
    let Some(Value::Object(cfg)) = ck.root().get("cfg") else { panic!("no cfg") };
    let lr = cfg.borrow().state.as_ref().and_then(|s| s.get("_content")).and_then(|c| c.get("lr"));
    assert!(matches!(lr, Some(Value::Float(v)) if v == 0.5));

    // The same view reaching past the storage (stride 4 instead of 3), and a short storage.
    let mut t2 = (*t).clone();
    t2.stride = vec![1, 4];
    let e = ck.tensor(&t2).unwrap_err().to_string();
    assert!(e.contains("reaches element"), "{e}");
    let path = archive(dir.path(), &pickle(&body), &[("0", storage[..20].to_vec())]);
    let mut ck = TorchCheckpoint::open(&path).unwrap();
    let Some(Value::Tensor(t)) = ck.root().get("state_dict").unwrap().get("w") else { panic!() };
    let e = ck.tensor(&t).unwrap_err().to_string();
    assert!(e.contains("20 bytes"), "{e}");
}

#[test]
fn not_an_archive_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("legacy.ckpt");
    std::fs::write(&p, pickle(b"N")).unwrap();
    let e = TorchCheckpoint::open(&p).err().unwrap().to_string();
    assert!(e.contains("legacy.ckpt") && e.contains("not a torch.save zip archive"), "{e}");
}
