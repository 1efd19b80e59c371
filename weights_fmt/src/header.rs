//! A strict, linear-time, non-recursive parser for the safetensors JSON header.
//!
//! The header is one JSON object mapping tensor names to
//! `{"dtype": str, "shape": [uint...], "data_offsets": [uint, uint]}`, plus an optional
//! `"__metadata__": {str: str}`. This parser accepts exactly that schema and nothing else:
//! no nesting beyond it (so no recursion and no stack to exhaust), no duplicate keys, no
//! unknown fields in a tensor entry, only non-negative integers without sign, fraction,
//! exponent or leading zeros that fit in 64 bits. Whitespace (the writers' space padding
//! included) is allowed around every token. Each entry is validated against the [`Limits`]
//! and the data-section length as soon as it is parsed, so nothing is allocated for an entry
//! beyond the bounded shape vector and its name, which the header bytes themselves bound.

use std::collections::{BTreeMap, HashMap};

use crate::{Dtype, Limits, WeightErrorKind};

/// One validated tensor entry (offsets relative to the data section).
#[derive(Debug)]
pub(crate) struct Entry {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub begin: usize,
    pub end: usize,
}

/// The parsed header, entries in header order.
#[derive(Debug)]
pub(crate) struct Header {
    pub entries: Vec<Entry>,
    pub metadata: BTreeMap<String, String>,
}

/// A parse failure: the tensor concerned (if known) and what went wrong.
#[derive(Debug)]
pub(crate) struct Fail {
    pub tensor: Option<String>,
    pub kind: WeightErrorKind,
}

type R<T> = Result<T, Fail>;

const METADATA_KEY: &str = "__metadata__";

struct Parser<'h> {
    b: &'h [u8],
    i: usize,
    /// Name of the tensor entry being parsed, for error messages.
    tensor: Option<String>,
}

/// Parses and validates `header` for a data section of `data_len` bytes.
pub(crate) fn parse(header: &[u8], limits: &Limits, data_len: usize) -> R<Header> {
    let mut p = Parser {
        b: header,
        i: 0,
        tensor: None,
    };
    let mut entries: Vec<Entry> = Vec::new();
    let mut seen: HashMap<String, ()> = HashMap::new();
    let mut metadata: Option<BTreeMap<String, String>> = None;

    p.ws();
    p.expect(b'{', "expected '{' at the start of the header")?;
    p.ws();
    if p.peek() == Some(b'}') {
        p.i += 1;
    } else {
        loop {
            p.ws();
            let key_off = p.i;
            let key = p.string()?;
            p.ws();
            p.expect(b':', "expected ':' after key")?;
            p.ws();
            if key == METADATA_KEY {
                if metadata.is_some() {
                    return p.json_at(key_off, "duplicate key \"__metadata__\"");
                }
                metadata = Some(p.metadata()?);
            } else {
                if seen.contains_key(&key) {
                    return p.json_at(key_off, format!("duplicate key {key:?}"));
                }
                if entries.len() >= limits.max_tensors {
                    return Err(Fail {
                        tensor: Some(key),
                        kind: WeightErrorKind::TooManyTensors {
                            count: entries.len() + 1,
                            limit: limits.max_tensors,
                        },
                    });
                }
                p.tensor = Some(key.clone());
                let entry = p.entry(key.clone(), limits, data_len)?;
                p.tensor = None;
                seen.insert(key, ());
                entries.push(entry);
            }
            p.ws();
            match p.bump() {
                Some(b',') => {
                    p.ws();
                    if p.peek() == Some(b'}') {
                        return p.json("trailing comma before '}'");
                    }
                }
                Some(b'}') => break,
                _ => return p.json_at(p.i.saturating_sub(1), "expected ',' or '}'"),
            }
        }
    }
    p.ws();
    if p.i != p.b.len() {
        return p.json("unexpected characters after the header object");
    }
    Ok(Header {
        entries,
        metadata: metadata.unwrap_or_default(),
    })
}

impl Parser<'_> {
    fn peek(&self) -> Option<u8> {
        self.b.get(self.i).copied()
    }

    fn bump(&mut self) -> Option<u8> {
        let c = self.peek()?;
        self.i += 1;
        Some(c)
    }

    fn ws(&mut self) {
        while let Some(b' ' | b'\t' | b'\n' | b'\r') = self.peek() {
            self.i += 1;
        }
    }

    fn json_at<T>(&self, offset: usize, msg: impl Into<String>) -> R<T> {
        Err(Fail {
            tensor: self.tensor.clone(),
            kind: WeightErrorKind::BadJson {
                offset,
                msg: msg.into(),
            },
        })
    }

    fn json<T>(&self, msg: impl Into<String>) -> R<T> {
        self.json_at(self.i, msg)
    }

    fn entry_err<T>(&self, kind: WeightErrorKind) -> R<T> {
        Err(Fail {
            tensor: self.tensor.clone(),
            kind,
        })
    }

    fn bad_entry<T>(&self, msg: impl Into<String>) -> R<T> {
        self.entry_err(WeightErrorKind::BadEntry { msg: msg.into() })
    }

    fn expect(&mut self, c: u8, msg: &str) -> R<()> {
        if self.peek() == Some(c) {
            self.i += 1;
            Ok(())
        } else {
            self.json(self.describe(msg))
        }
    }

    /// `msg` plus what was actually found at the cursor.
    fn describe(&self, msg: &str) -> String {
        match self.peek() {
            None => format!("{msg}, found end of header"),
            Some(c @ (b'{' | b'[')) => {
                format!(
                    "{msg}, found '{}' (nested value not allowed here)",
                    c as char
                )
            }
            Some(c) if c.is_ascii_graphic() => format!("{msg}, found '{}'", c as char),
            Some(c) => format!("{msg}, found byte 0x{c:02x}"),
        }
    }

    /// A JSON string, escapes decoded, validated as UTF-8.
    fn string(&mut self) -> R<String> {
        let start = self.i;
        if self.peek() != Some(b'"') {
            return self.json(self.describe("expected a string"));
        }
        self.i += 1;
        let mut out: Vec<u8> = Vec::new();
        loop {
            // Copy the run of plain bytes in one go.
            let run_start = self.i;
            while let Some(c) = self.peek() {
                if c == b'"' || c == b'\\' || c < 0x20 {
                    break;
                }
                self.i += 1;
            }
            out.extend_from_slice(&self.b[run_start..self.i]);
            match self.bump() {
                None => return self.json_at(start, "unterminated string"),
                Some(b'"') => break,
                Some(b'\\') => self.escape(&mut out)?,
                Some(_) => {
                    return self.json_at(self.i - 1, "unescaped control character in string")
                }
            }
        }
        String::from_utf8(out).or_else(|_| self.json_at(start, "string is not valid UTF-8"))
    }

    fn escape(&mut self, out: &mut Vec<u8>) -> R<()> {
        let at = self.i - 1;
        let c = match self.bump() {
            Some(b'"') => '"',
            Some(b'\\') => '\\',
            Some(b'/') => '/',
            Some(b'b') => '\u{8}',
            Some(b'f') => '\u{c}',
            Some(b'n') => '\n',
            Some(b'r') => '\r',
            Some(b't') => '\t',
            Some(b'u') => {
                let hi = self.hex4(at)?;
                let code = match hi {
                    0xD800..=0xDBFF => {
                        if self.b.get(self.i..self.i + 2) != Some(b"\\u") {
                            return self.json_at(at, "unpaired high surrogate in \\u escape");
                        }
                        self.i += 2;
                        let lo = self.hex4(at)?;
                        if !(0xDC00..=0xDFFF).contains(&lo) {
                            return self.json_at(at, "high surrogate not followed by a low one");
                        }
                        0x10000 + ((hi - 0xD800) << 10) + (lo - 0xDC00)
                    }
                    0xDC00..=0xDFFF => {
                        return self.json_at(at, "unpaired low surrogate in \\u escape")
                    }
                    _ => hi,
                };
                match char::from_u32(code) {
                    Some(c) => c,
                    None => return self.json_at(at, "invalid \\u escape"),
                }
            }
            _ => return self.json_at(at, "invalid escape sequence"),
        };
        let mut buf = [0u8; 4];
        out.extend_from_slice(c.encode_utf8(&mut buf).as_bytes());
        Ok(())
    }

    fn hex4(&mut self, at: usize) -> R<u32> {
        let mut v = 0u32;
        for _ in 0..4 {
            let d = match self.bump() {
                Some(c @ b'0'..=b'9') => c - b'0',
                Some(c @ b'a'..=b'f') => c - b'a' + 10,
                Some(c @ b'A'..=b'F') => c - b'A' + 10,
                _ => return self.json_at(at, "\\u escape needs 4 hex digits"),
            };
            v = (v << 4) | u32::from(d);
        }
        Ok(v)
    }

    /// A non-negative JSON integer that fits in u64.
    fn uint(&mut self) -> R<u64> {
        let start = self.i;
        match self.peek() {
            Some(b'-') => return self.json("negative numbers are not allowed"),
            Some(b'0'..=b'9') => {}
            _ => return self.json(self.describe("expected a non-negative integer")),
        }
        let mut v: u64 = 0;
        while let Some(c @ b'0'..=b'9') = self.peek() {
            if self.i > start && v == 0 {
                return self.json_at(start, "leading zeros are not allowed");
            }
            v = match v
                .checked_mul(10)
                .and_then(|v| v.checked_add(u64::from(c - b'0')))
            {
                Some(v) => v,
                None => return self.json_at(start, "integer does not fit in 64 bits"),
            };
            self.i += 1;
        }
        if let Some(b'.' | b'e' | b'E') = self.peek() {
            return self.json_at(start, "only integers are allowed");
        }
        Ok(v)
    }

    /// `[uint, ...]`: pushes at most `keep` values into `out`, returns the element count.
    fn uint_array(&mut self, keep: usize, out: &mut Vec<u64>) -> R<usize> {
        self.expect(b'[', "expected '['")?;
        self.ws();
        let mut n = 0usize;
        if self.peek() == Some(b']') {
            self.i += 1;
            return Ok(0);
        }
        loop {
            self.ws();
            let v = self.uint()?;
            if n < keep {
                out.push(v);
            }
            n += 1;
            self.ws();
            match self.bump() {
                Some(b',') => {
                    self.ws();
                    if self.peek() == Some(b']') {
                        return self.json("trailing comma before ']'");
                    }
                }
                Some(b']') => return Ok(n),
                _ => return self.json_at(self.i.saturating_sub(1), "expected ',' or ']'"),
            }
        }
    }

    /// `{"key": "value", ...}` for `__metadata__`.
    fn metadata(&mut self) -> R<BTreeMap<String, String>> {
        let mut map = BTreeMap::new();
        self.expect(b'{', "expected '{' for __metadata__")?;
        self.ws();
        if self.peek() == Some(b'}') {
            self.i += 1;
            return Ok(map);
        }
        loop {
            self.ws();
            let key_off = self.i;
            let key = self.string()?;
            self.ws();
            self.expect(b':', "expected ':' after key")?;
            self.ws();
            let value = self.string()?;
            if map.contains_key(&key) {
                return self.json_at(key_off, format!("duplicate __metadata__ key {key:?}"));
            }
            map.insert(key, value);
            self.ws();
            match self.bump() {
                Some(b',') => {
                    self.ws();
                    if self.peek() == Some(b'}') {
                        return self.json("trailing comma before '}'");
                    }
                }
                Some(b'}') => return Ok(map),
                _ => return self.json_at(self.i.saturating_sub(1), "expected ',' or '}'"),
            }
        }
    }

    /// One tensor entry, validated against `limits` and the data-section length.
    fn entry(&mut self, name: String, limits: &Limits, data_len: usize) -> R<Entry> {
        let mut dtype: Option<Dtype> = None;
        let mut shape: Option<Vec<usize>> = None;
        let mut offsets: Option<(u64, u64)> = None;

        self.expect(b'{', "expected '{' for a tensor entry")?;
        self.ws();
        if self.peek() == Some(b'}') {
            return self.bad_entry("empty tensor entry (needs dtype, shape, data_offsets)");
        }
        loop {
            self.ws();
            let key_off = self.i;
            let key = self.string()?;
            self.ws();
            self.expect(b':', "expected ':' after key")?;
            self.ws();
            match key.as_str() {
                "dtype" => {
                    if dtype.is_some() {
                        return self.json_at(key_off, "duplicate key \"dtype\"");
                    }
                    let s = self.string()?;
                    match Dtype::parse(&s) {
                        Some(d) => dtype = Some(d),
                        None => return self.entry_err(WeightErrorKind::UnknownDtype(s)),
                    }
                }
                "shape" => {
                    if shape.is_some() {
                        return self.json_at(key_off, "duplicate key \"shape\"");
                    }
                    let mut dims = Vec::new();
                    let rank = self.uint_array(limits.max_rank, &mut dims)?;
                    if rank > limits.max_rank {
                        return self.entry_err(WeightErrorKind::RankTooLarge {
                            rank,
                            limit: limits.max_rank,
                        });
                    }
                    let mut s = Vec::with_capacity(dims.len());
                    for d in dims {
                        match usize::try_from(d) {
                            Ok(d) => s.push(d),
                            Err(_) => return self.entry_err(WeightErrorKind::SizeOverflow),
                        }
                    }
                    shape = Some(s);
                }
                "data_offsets" => {
                    if offsets.is_some() {
                        return self.json_at(key_off, "duplicate key \"data_offsets\"");
                    }
                    let mut v = Vec::with_capacity(2);
                    let n = self.uint_array(2, &mut v)?;
                    match (n, v.as_slice()) {
                        (2, &[a, b]) => offsets = Some((a, b)),
                        _ => {
                            return self
                                .bad_entry(format!("data_offsets has {n} elements, expected 2"))
                        }
                    }
                }
                _ => return self.bad_entry(format!("unknown field {key:?} in tensor entry")),
            }
            self.ws();
            match self.bump() {
                Some(b',') => {
                    self.ws();
                    if self.peek() == Some(b'}') {
                        return self.json("trailing comma before '}'");
                    }
                }
                Some(b'}') => break,
                _ => return self.json_at(self.i.saturating_sub(1), "expected ',' or '}'"),
            }
        }
        let Some(dtype) = dtype else {
            return self.bad_entry("missing field \"dtype\"");
        };
        let Some(shape) = shape else {
            return self.bad_entry("missing field \"shape\"");
        };
        let Some((begin, end)) = offsets else {
            return self.bad_entry("missing field \"data_offsets\"");
        };

        // Size: element count times dtype size, checked.
        let bytes = shape
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64))
            .and_then(|n| n.checked_mul(dtype.size() as u64));
        let Some(bytes) = bytes else {
            return self.entry_err(WeightErrorKind::SizeOverflow);
        };
        if usize::try_from(bytes).is_err() {
            return self.entry_err(WeightErrorKind::SizeOverflow);
        }
        if bytes > limits.max_tensor_bytes {
            return self.entry_err(WeightErrorKind::TensorTooLarge {
                bytes,
                limit: limits.max_tensor_bytes,
            });
        }
        if begin > end {
            return self.bad_entry(format!("data_offsets [{begin}, {end}] has begin > end"));
        }
        let data_len64 = data_len as u64;
        if end > data_len64 {
            return self.entry_err(WeightErrorKind::OffsetOutOfRange {
                end,
                data_len: data_len64,
            });
        }
        if end - begin != bytes {
            return self.entry_err(WeightErrorKind::LengthMismatch {
                expected: bytes,
                found: end - begin,
            });
        }
        // end <= data_len <= usize::MAX, so these cannot truncate.
        Ok(Entry {
            name,
            dtype,
            shape,
            begin: begin as usize,
            end: end as usize,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ok(h: &str, data_len: usize) -> Header {
        match parse(h.as_bytes(), &Limits::default(), data_len) {
            Ok(h) => h,
            Err(e) => panic!("{h}: {e:?}"),
        }
    }

    fn json_err(h: &str) -> String {
        match parse(h.as_bytes(), &Limits::default(), 1 << 20) {
            Err(Fail {
                kind: WeightErrorKind::BadJson { msg, .. },
                ..
            }) => msg,
            other => panic!("{h}: expected BadJson, got {other:?}"),
        }
    }

    #[test]
    fn accepts_the_schema() {
        let h = ok(
            r#" {"a":{"dtype":"F32","shape":[2,3],"data_offsets":[0,24]},
                "__metadata__":{"arch":"resnet","x":"\u00e9\ud83d\ude00\"\\\/\n"},
                "b":{"data_offsets":[24,24],"shape":[0],"dtype":"I8"}}    "#,
            24,
        );
        assert_eq!(h.entries.len(), 2);
        assert_eq!(h.entries[0].shape, vec![2, 3]);
        assert_eq!(h.metadata["arch"], "resnet");
        assert_eq!(h.metadata["x"], "\u{e9}\u{1F600}\"\\/\n");
        assert!(ok("{}", 0).entries.is_empty());
        let h = ok(
            r#"{"s":{"dtype":"F64","shape":[],"data_offsets":[0,8]}}"#,
            8,
        );
        assert!(h.entries[0].shape.is_empty());
    }

    #[test]
    fn rejects_malformed_json() {
        for (h, needle) in [
            ("", "expected '{'"),
            ("[]", "expected '{'"),
            (r#"{"a"#, "unterminated"),
            (
                r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},}"#,
                "trailing comma",
            ),
            (
                r#"{"a":{"dtype":"F32","shape":[1,],"data_offsets":[0,4]}}"#,
                "trailing comma",
            ),
            (
                r#"{"a":{"dtype":F32,"shape":[1],"data_offsets":[0,4]}}"#,
                "expected a string",
            ),
            (
                r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}} x"#,
                "after the header",
            ),
            (
                r#"{"a":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}}"#,
                "negative",
            ),
            (
                r#"{"a":{"dtype":"F32","shape":[1.0],"data_offsets":[0,4]}}"#,
                "only integers",
            ),
            (
                r#"{"a":{"dtype":"F32","shape":[1e2],"data_offsets":[0,4]}}"#,
                "only integers",
            ),
            (
                r#"{"a":{"dtype":"F32","shape":[01],"data_offsets":[0,4]}}"#,
                "leading zeros",
            ),
            (
                r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,18446744073709551616]}}"#,
                "64 bits",
            ),
            (
                r#"{"a":{"dtype":"F32","shape":[[1]],"data_offsets":[0,4]}}"#,
                "nested",
            ),
            (
                r#"{"a":{"dtype":{"x":1},"shape":[1],"data_offsets":[0,4]}}"#,
                "nested",
            ),
            (r#"{"__metadata__":{"k":{"v":"w"}}}"#, "nested"),
            (r#"{"__metadata__":{"k":1}}"#, "expected a string"),
            (r#"{"__metadata__":{"k":"a","k":"b"}}"#, "duplicate"),
            (r#"{"__metadata__":{},"__metadata__":{}}"#, "duplicate"),
            (
                r#"{"a":{"dtype":"F32","dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
                "duplicate",
            ),
            (r#"{"a\q":{}}"#, "invalid escape"),
            (r#"{"\ud800":{}}"#, "unpaired high"),
            (r#"{"\udc00":{}}"#, "unpaired low"),
            (r#"{"\u12":{}}"#, "hex digits"),
            ("{\"a\nb\":{}}", "control character"),
            ("{\"\u{0}\":{}}", "control character"),
            (r#"{"a" {}}"#, "expected ':'"),
            (
                r#"{"a":{"dtype":"F32"  "shape":[1]}}"#,
                "expected ',' or '}'",
            ),
        ] {
            let msg = json_err(h);
            assert!(msg.contains(needle), "{h}: {msg:?} lacks {needle:?}");
        }
        // Invalid UTF-8 inside a string.
        match parse(b"{\"\xff\":{}}", &Limits::default(), 0) {
            Err(Fail {
                kind: WeightErrorKind::BadJson { msg, offset },
                ..
            }) => {
                assert!(msg.contains("UTF-8"));
                assert_eq!(offset, 1);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn duplicate_tensor_key_is_rejected() {
        let h = r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"a":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#;
        assert!(json_err(h).contains("duplicate key \"a\""));
    }

    #[test]
    fn deep_nesting_is_rejected_without_recursion() {
        let deep = format!("{{\"a\":{}", "[".repeat(1_000_000));
        assert!(json_err(&deep).contains("nested"));
        let deep = "{".repeat(1_000_000);
        assert!(!json_err(&deep).is_empty());
    }

    #[test]
    fn entry_errors() {
        let kind =
            |h: &str, data_len: usize| match parse(h.as_bytes(), &Limits::default(), data_len) {
                Err(Fail { tensor, kind }) => {
                    assert_eq!(tensor.as_deref(), Some("a"), "{h}");
                    kind
                }
                Ok(_) => panic!("{h}: accepted"),
            };
        use WeightErrorKind as K;
        assert!(matches!(kind(r#"{"a":{}}"#, 0), K::BadEntry { .. }));
        assert!(matches!(
            kind(r#"{"a":{"dtype":"F32","shape":[1]}}"#, 4),
            K::BadEntry { .. }
        ));
        assert!(matches!(
            kind(
                r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4],"x":1}}"#,
                4
            ),
            K::BadEntry { .. }
        ));
        assert!(matches!(
            kind(
                r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4,8]}}"#,
                8
            ),
            K::BadEntry { .. }
        ));
        assert!(matches!(
            kind(
                r#"{"a":{"dtype":"F32","shape":[0],"data_offsets":[4,0]}}"#,
                8
            ),
            K::BadEntry { .. }
        ));
        assert_eq!(
            kind(
                r#"{"a":{"dtype":"F8_E4M3","shape":[1],"data_offsets":[0,1]}}"#,
                1
            ),
            K::UnknownDtype("F8_E4M3".into())
        );
        assert_eq!(
            kind(
                r#"{"a":{"dtype":"F32","shape":[1,1,1,1,1,1,1,1,1],"data_offsets":[0,4]}}"#,
                4
            ),
            K::RankTooLarge { rank: 9, limit: 8 }
        );
        assert_eq!(
            kind(
                r#"{"a":{"dtype":"F32","shape":[1099511627776,1099511627776],"data_offsets":[0,4]}}"#,
                4
            ),
            K::SizeOverflow
        );
        assert_eq!(
            kind(
                r#"{"a":{"dtype":"F32","shape":[1073741825],"data_offsets":[0,4]}}"#,
                4
            ),
            K::TensorTooLarge {
                bytes: 4294967300,
                limit: 4 << 30
            }
        );
        assert_eq!(
            kind(
                r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
                4
            ),
            K::OffsetOutOfRange {
                end: 8,
                data_len: 4
            }
        );
        assert_eq!(
            kind(
                r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,4]}}"#,
                4
            ),
            K::LengthMismatch {
                expected: 8,
                found: 4
            }
        );
    }

    #[test]
    fn tensor_limit_is_checked_while_parsing() {
        let limits = Limits {
            max_tensors: 1,
            ..Limits::default()
        };
        let h = r#"{"a":{"dtype":"U8","shape":[1],"data_offsets":[0,1]},"b":{"dtype":"U8","shape":[1],"data_offsets":[1,2]}, garbage"#;
        match parse(h.as_bytes(), &limits, 2) {
            Err(Fail {
                kind: WeightErrorKind::TooManyTensors { count: 2, limit: 1 },
                tensor,
            }) => assert_eq!(tensor.as_deref(), Some("b")),
            other => panic!("{other:?}"),
        }
    }
}
