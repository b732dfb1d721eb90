//! The frame codec of `BRIDGE.md`: a 4-byte little-endian length `N`, `N` bytes of UTF-8 JSON
//! (the header), then the raw little-endian C-order bytes of each array the header lists under
//! `"arrays"` (`{"name", "dtype": "f64" | "f32" | "u8", "shape"}`), in that order. Frames over
//! [`MAX_FRAME_BYTES`] are refused in both directions, before anything that size is allocated.

use std::io::{self, Read, Write};

use serde_json::{Map, Value};

use crate::array::{shape_numel, Array, Dtype};

/// 256 MiB: the largest frame either side accepts (length prefix, header and arrays together).
pub const MAX_FRAME_BYTES: u64 = 256 << 20;

/// One message: a JSON header (without its `"arrays"` list, which the codec writes and reads)
/// and the named arrays that follow it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frame {
    pub header: Map<String, Value>,
    pub arrays: Vec<(String, Array)>,
}

impl Frame {
    pub fn new(header: Map<String, Value>) -> Self {
        Self {
            header,
            arrays: Vec::new(),
        }
    }

    /// A request header `{"cmd": cmd}`.
    pub fn command(cmd: &str) -> Self {
        let mut header = Map::new();
        header.insert("cmd".into(), Value::from(cmd));
        Self::new(header)
    }

    pub fn with(mut self, key: &str, value: impl Into<Value>) -> Self {
        self.header.insert(key.into(), value.into());
        self
    }

    pub fn with_array(mut self, name: impl Into<String>, array: Array) -> Self {
        self.arrays.push((name.into(), array));
        self
    }

    pub fn array(&self, name: &str) -> Option<&Array> {
        self.arrays.iter().find(|(n, _)| n == name).map(|(_, a)| a)
    }
}

/// A frame that cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The stream ended cleanly, before the first byte of a frame.
    #[error("end of stream")]
    Eof,
    #[error("stream ended inside a frame: {what}")]
    Truncated { what: String },
    #[error("i/o error: {0}")]
    Io(#[from] io::Error),
    #[error("frame of {bytes} bytes is over the {MAX_FRAME_BYTES}-byte limit")]
    TooLarge { bytes: u128 },
    #[error("header is not valid JSON: {0}")]
    HeaderJson(serde_json::Error),
    #[error("header is not UTF-8: {0}")]
    HeaderUtf8(std::str::Utf8Error),
    #[error("header is not a JSON object")]
    HeaderNotObject,
    #[error("array entry {index}: {reason}")]
    BadArrayEntry { index: usize, reason: String },
    #[error("array `{name}` has dtype {dtype}; the protocol carries f64, f32 and u8")]
    UnsupportedDtype { name: String, dtype: String },
}

fn protocol_dtype(dtype: Dtype) -> bool {
    matches!(dtype, Dtype::F64 | Dtype::F32 | Dtype::U8)
}

/// The bytes of `frame` on the wire.
pub fn encode_frame(frame: &Frame) -> Result<Vec<u8>, FrameError> {
    let mut header = frame.header.clone();
    let mut entries = Vec::with_capacity(frame.arrays.len());
    let mut payload: u128 = 0;
    for (name, array) in &frame.arrays {
        if !protocol_dtype(array.dtype()) {
            return Err(FrameError::UnsupportedDtype {
                name: name.clone(),
                dtype: array.dtype().to_string(),
            });
        }
        let mut entry = Map::new();
        entry.insert("name".into(), Value::from(name.as_str()));
        entry.insert("dtype".into(), Value::from(array.dtype().name()));
        entry.insert("shape".into(), Value::from(array.shape().to_vec()));
        entries.push(Value::Object(entry));
        payload += (array.numel() as u128) * (array.dtype().itemsize() as u128);
    }
    if !entries.is_empty() {
        header.insert("arrays".into(), Value::Array(entries));
    } else {
        header.remove("arrays");
    }
    let json = serde_json::to_vec(&Value::Object(header)).map_err(FrameError::HeaderJson)?;
    let total = 4 + json.len() as u128 + payload;
    if total > u128::from(MAX_FRAME_BYTES) {
        return Err(FrameError::TooLarge { bytes: total });
    }
    let len = u32::try_from(json.len()).map_err(|_| FrameError::TooLarge { bytes: total })?;
    let mut out = Vec::with_capacity(total as usize);
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(&json);
    for (_, array) in &frame.arrays {
        out.extend_from_slice(&array.to_le_bytes());
    }
    Ok(out)
}

/// Writes `frame` and flushes.
pub fn write_frame(w: &mut impl Write, frame: &Frame) -> Result<(), FrameError> {
    let bytes = encode_frame(frame)?;
    w.write_all(&bytes)?;
    w.flush()?;
    Ok(())
}

/// Reads exactly `n` bytes, growing the buffer as they come (a lying length costs no memory).
fn read_n(r: &mut impl Read, n: u64, what: &str) -> Result<Vec<u8>, FrameError> {
    let mut buf = Vec::new();
    r.take(n).read_to_end(&mut buf)?;
    if (buf.len() as u64) < n {
        return Err(FrameError::Truncated {
            what: format!("{what}: {} of {n} bytes", buf.len()),
        });
    }
    Ok(buf)
}

struct Entry {
    name: String,
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: u64,
}

fn parse_entry(index: usize, value: &Value) -> Result<Entry, FrameError> {
    let bad = |reason: String| FrameError::BadArrayEntry { index, reason };
    let obj = value
        .as_object()
        .ok_or_else(|| bad("not an object".into()))?;
    let name = obj
        .get("name")
        .and_then(Value::as_str)
        .ok_or_else(|| bad("no string `name`".into()))?
        .to_owned();
    let dtype_name = obj
        .get("dtype")
        .and_then(Value::as_str)
        .ok_or_else(|| bad(format!("`{name}`: no string `dtype`")))?;
    let dtype = Dtype::from_name(dtype_name)
        .filter(|&d| protocol_dtype(d))
        .ok_or_else(|| FrameError::UnsupportedDtype {
            name: name.clone(),
            dtype: dtype_name.to_owned(),
        })?;
    let shape_json = obj
        .get("shape")
        .and_then(Value::as_array)
        .ok_or_else(|| bad(format!("`{name}`: no list `shape`")))?;
    let mut shape = Vec::with_capacity(shape_json.len().min(32));
    for d in shape_json {
        let d = d
            .as_u64()
            .and_then(|d| usize::try_from(d).ok())
            .ok_or_else(|| {
                bad(format!(
                    "`{name}`: shape {shape_json:?} is not a list of non-negative integers"
                ))
            })?;
        shape.push(d);
    }
    let bytes = shape_numel(&shape)
        .and_then(|n| n.checked_mul(dtype.itemsize()))
        .and_then(|b| u64::try_from(b).ok())
        .filter(|&b| b <= MAX_FRAME_BYTES)
        .ok_or(FrameError::TooLarge { bytes: u128::MAX })?;
    Ok(Entry {
        name,
        dtype,
        shape,
        bytes,
    })
}

/// Reads one frame. [`FrameError::Eof`] when the stream ends before its first byte.
pub fn read_frame(r: &mut impl Read) -> Result<Frame, FrameError> {
    let mut len = [0u8; 4];
    let mut got = 0;
    while got < 4 {
        match r.read(&mut len[got..]) {
            Ok(0) if got == 0 => return Err(FrameError::Eof),
            Ok(0) => {
                return Err(FrameError::Truncated {
                    what: format!("length prefix: {got} of 4 bytes"),
                })
            }
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.into()),
        }
    }
    let n = u64::from(u32::from_le_bytes(len));
    if 4 + n > MAX_FRAME_BYTES {
        return Err(FrameError::TooLarge {
            bytes: u128::from(4 + n),
        });
    }
    let json = read_n(r, n, "header")?;
    let text = std::str::from_utf8(&json).map_err(FrameError::HeaderUtf8)?;
    let mut header = match serde_json::from_str::<Value>(text).map_err(FrameError::HeaderJson)? {
        Value::Object(map) => map,
        _ => return Err(FrameError::HeaderNotObject),
    };
    let entries = match header.remove("arrays") {
        None | Some(Value::Null) => Vec::new(),
        Some(Value::Array(list)) => list
            .iter()
            .enumerate()
            .map(|(i, v)| parse_entry(i, v))
            .collect::<Result<Vec<_>, _>>()?,
        Some(_) => {
            return Err(FrameError::BadArrayEntry {
                index: 0,
                reason: "`arrays` is not a list".into(),
            })
        }
    };
    let total = entries
        .iter()
        .fold(u128::from(4 + n), |acc, e| acc + u128::from(e.bytes));
    if total > u128::from(MAX_FRAME_BYTES) {
        return Err(FrameError::TooLarge { bytes: total });
    }
    let mut arrays: Vec<(String, Array)> = Vec::with_capacity(entries.len());
    for (index, e) in entries.into_iter().enumerate() {
        if arrays.iter().any(|(name, _)| *name == e.name) {
            return Err(FrameError::BadArrayEntry {
                index,
                reason: format!("duplicate name `{}`", e.name),
            });
        }
        let bytes = read_n(r, e.bytes, &format!("array `{}`", e.name))?;
        let array = Array::from_le_bytes(e.dtype, e.shape, &bytes).map_err(|err| {
            FrameError::BadArrayEntry {
                index,
                reason: err.to_string(),
            }
        })?;
        arrays.push((e.name, array));
    }
    Ok(Frame { header, arrays })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> Frame {
        Frame::command("step")
            .with("slots", vec![0, 3])
            .with_array(
                "action",
                Array::from_f64(vec![2, 7], (0..14).map(|i| i as f64 * 0.25).collect()).unwrap(),
            )
            .with_array(
                "0/agentview_image",
                Array::from_u8(vec![2, 2, 3], (0..12).collect()).unwrap(),
            )
            .with_array(
                "0/object",
                Array::from_f32(vec![1, 2], vec![1.5, -2.0]).unwrap(),
            )
    }

    #[test]
    fn round_trip() {
        let f = frame();
        let bytes = encode_frame(&f).unwrap();
        let n = u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]) as usize;
        assert_eq!(bytes.len(), 4 + n + 14 * 8 + 12 + 2 * 4);
        let back = read_frame(&mut bytes.as_slice()).unwrap();
        assert_eq!(back, f);
        // Two frames back to back, then a clean end.
        let mut two = bytes.clone();
        two.extend_from_slice(&bytes);
        let mut r = two.as_slice();
        assert_eq!(read_frame(&mut r).unwrap(), f);
        assert_eq!(read_frame(&mut r).unwrap(), f);
        assert!(matches!(read_frame(&mut r), Err(FrameError::Eof)));
    }

    #[test]
    fn header_is_the_documented_json() {
        let bytes = encode_frame(&frame()).unwrap();
        let n = u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]) as usize;
        let header: Value = serde_json::from_slice(&bytes[4..4 + n]).unwrap();
        assert_eq!(header["cmd"], "step");
        assert_eq!(
            header["arrays"][0],
            serde_json::json!({"name": "action", "dtype": "f64", "shape": [2, 7]})
        );
        assert_eq!(header["arrays"][1]["dtype"], "u8");
        // The first f64 after the header is action[0, 1] = 0.25 at byte offset 8.
        assert_eq!(&bytes[4 + n + 8..4 + n + 16], &0.25f64.to_le_bytes());
    }

    #[test]
    fn truncated_frames_are_errors() {
        let bytes = encode_frame(&frame()).unwrap();
        for cut in [1, 3, 4, 10, bytes.len() - 1] {
            let err = read_frame(&mut &bytes[..cut]).unwrap_err();
            assert!(
                matches!(err, FrameError::Truncated { .. }),
                "cut {cut}: {err}"
            );
        }
    }

    #[test]
    fn oversized_frames_are_refused_without_allocating() {
        // A header length of 4 GiB - 1.
        let err = read_frame(&mut [0xff, 0xff, 0xff, 0xff, b'{'].as_slice()).unwrap_err();
        assert!(matches!(err, FrameError::TooLarge { .. }), "{err}");
        // A small header declaring a huge array.
        let json = br#"{"ok":true,"arrays":[{"name":"x","dtype":"f64","shape":[100000,100000]}]}"#;
        let mut bytes = (json.len() as u32).to_le_bytes().to_vec();
        bytes.extend_from_slice(json);
        assert!(matches!(
            read_frame(&mut bytes.as_slice()),
            Err(FrameError::TooLarge { .. })
        ));
        // An overflowing shape.
        let json = br#"{"arrays":[{"name":"x","dtype":"u8","shape":[18446744073709551615,3]}]}"#;
        let mut bytes = (json.len() as u32).to_le_bytes().to_vec();
        bytes.extend_from_slice(json);
        assert!(matches!(
            read_frame(&mut bytes.as_slice()),
            Err(FrameError::TooLarge { .. })
        ));
        // Encoding refuses too.
        let big = Array::from_u8(
            vec![MAX_FRAME_BYTES as usize],
            vec![0; MAX_FRAME_BYTES as usize],
        )
        .unwrap();
        assert!(matches!(
            encode_frame(&Frame::command("x").with_array("big", big)),
            Err(FrameError::TooLarge { .. })
        ));
    }

    fn raw(json: &[u8], payload: &[u8]) -> Vec<u8> {
        let mut bytes = (json.len() as u32).to_le_bytes().to_vec();
        bytes.extend_from_slice(json);
        bytes.extend_from_slice(payload);
        bytes
    }

    #[test]
    fn bad_headers_are_errors() {
        type Check = fn(&FrameError) -> bool;
        let cases: [(&[u8], Check); 7] = [
            (b"nope!", |e| matches!(e, FrameError::HeaderJson(_))),
            (b"[1,2]", |e| matches!(e, FrameError::HeaderNotObject)),
            (b"\xff\xfe{}", |e| matches!(e, FrameError::HeaderUtf8(_))),
            (br#"{"arrays":[{"name":"x","dtype":"i64","shape":[1]}]}"#, |e| matches!(e, FrameError::UnsupportedDtype { .. })),
            (br#"{"arrays":[{"name":"x","dtype":"f64","shape":[-1]}]}"#, |e| matches!(e, FrameError::BadArrayEntry { .. })),
            (br#"{"arrays":[{"dtype":"f64","shape":[1]}]}"#, |e| matches!(e, FrameError::BadArrayEntry { .. })),
            (br#"{"arrays":[{"name":"x","dtype":"u8","shape":[1]},{"name":"x","dtype":"u8","shape":[1]}]}"#, |e| {
                matches!(e, FrameError::BadArrayEntry { .. })
            }),
        ];
        for (json, check) in cases {
            let err = read_frame(&mut raw(json, &[0; 16]).as_slice()).unwrap_err();
            assert!(check(&err), "{}: {err}", String::from_utf8_lossy(json));
        }
        // i64 arrays are not part of the protocol.
        let f = Frame::command("x").with_array("i", Array::from_i64(vec![1], vec![1]).unwrap());
        assert!(matches!(
            encode_frame(&f),
            Err(FrameError::UnsupportedDtype { .. })
        ));
    }
}
