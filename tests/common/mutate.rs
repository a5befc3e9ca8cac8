//! A mutation fuzzer's operators over the text and bytes our readers take: numbers replaced by
//! boundary values (0, -1, huge, NaN, infinities, integer limits), strings by special paths and
//! names, lines deleted, duplicated or truncated, snippets inserted, bytes flipped, keys of the
//! parsed document deleted, retyped or grown. An [`Op`] is three plain numbers so that proptest
//! can generate and shrink a list of them; each is resolved against the text when applied.
#![allow(dead_code)]

use proptest::prelude::*;

/// The syntax of a text, which decides how a boundary value is spelled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Syntax {
    Toml,
    Json,
    Yaml,
    Csv,
}

/// One mutation: which operator (`kind`), where (`at`, reduced modulo the places there are), and
/// with what (`pick`, an index into the operator's list of values).
#[derive(Clone, Copy, Debug)]
pub struct Op {
    pub kind: u8,
    pub at: u32,
    pub pick: u32,
}

/// Lists of 0 to `max` operators (none: the seed itself, whose acceptance drives the code behind
/// the reader).
pub fn ops(max: usize) -> impl Strategy<Value = Vec<Op>> {
    proptest::collection::vec(
        (any::<u8>(), any::<u32>(), any::<u32>()).prop_map(|(kind, at, pick)| Op {
            kind,
            at,
            pick,
        }),
        0..=max,
    )
}

/// Boundary values of every number a reader takes.
const NUMBERS: &[&str] = &[
    "0",
    "-1",
    "1",
    "-0.0",
    "0.5",
    "1e-6",
    "1e-300",
    "3",
    "255",
    "4097",
    "48000",
    "1000000",
    "1000000000",
    "4294967296",
    "2147483647",
    "9223372036854775807",
    "-9223372036854775808",
    "18446744073709551615",
    "1e20",
    "1e300",
    "-1e300",
];

fn non_finite(syntax: Syntax) -> &'static [&'static str] {
    match syntax {
        Syntax::Toml => &["nan", "inf", "-inf", "+nan"],
        Syntax::Json => &["1e999", "-1e999", "NaN", "Infinity"],
        Syntax::Yaml => &[".nan", ".inf", "-.inf", "1e999"],
        Syntax::Csv => &["nan", "inf", "-inf", "NaN", "1e999"],
    }
}

/// Strings: special files, paths that climb or hide, names of other modes, the empty one.
const STRINGS: &[&str] = &[
    "",
    "/dev/zero",
    "/dev/null",
    "/dev/stdin",
    "/proc/self/mem",
    "/",
    ".",
    "..",
    "../../etc/passwd",
    ".hidden",
    "a/b",
    "nan",
    "tip",
    "palm1",
    "biotip",
    "custom",
    "replay",
    "v4l2",
    "sim",
    "fast",
    "opencv",
    "ros",
    "kalibr",
    "m",
    "best_effort",
    "transient_local",
    "last_good",
    "nominal",
    "grid",
    "dome",
    "list",
    "sphere",
    "patches",
    "quadric",
    "mu1",
    "d_xy",
    "\u{feff}",
    "é\u{0}x",
];

/// Snippets that reach the corners a single value change does not.
fn snippets(syntax: Syntax) -> &'static [&'static str] {
    match syntax {
        Syntax::Toml => &[
            "[extra]\nx = 1",
            "pitch = 1e-6",
            "half_extent = [inf, 8.0]",
            "half_extent = [1e6, 1e6]",
            "reference_radius = inf",
            "width = 1000000000",
            "height = 48000",
            "clouds = 9223372036854775807",
            "press_frames = 1000000000",
            "service_timeout_s = 1e20",
            "depth = 100000",
            "import = \"opencv\"\nfile = \"/dev/zero\"",
            "[source]\nkind = \"replay\"\npath = \"/dev/zero\"",
            "[calibration.shell_deviation]\nbound = 0.1",
            "a = [[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]",
            "x = \"\\u0000\"",
        ],
        Syntax::Json => &[
            "\"values\": {},",
            "\"extra\": [1, 2, {\"a\": null}],",
            "\"std\": -1,",
            "\"frames\": [],",
            "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[",
            "\"image\": {\"width\": 1000000000, \"height\": 1000000000},",
        ],
        Syntax::Yaml => &[
            "a: &a [1, 1, 1, 1, 1, 1, 1, 1]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a]\nc: &c [*b, *b, *b, *b, *b, *b, *b, *b]\nd: [*c, *c, *c, *c, *c, *c, *c, *c]",
            "image_width: 1000000000",
            "K: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [ 1e300, 0, 1, 0, 1e300, 1, 0, 0, 1 ]",
            "data: [",
            "%YAML:1.0",
            "---",
            "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[",
        ],
        Syntax::Csv => &[
            "ul,vl,ur,vr",
            ",,,",
            "1,2,3",
            "1,2,3,4,5",
            "#,comment",
            "1e300,0,0,0",
            "\u{0}\u{1}\u{2}",
        ],
    }
}

/// Byte offsets of the number tokens of `text` (not parts of names).
fn numbers(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let starts =
            b[i].is_ascii_digit() || (b[i] == b'-' && b.get(i + 1).is_some_and(u8::is_ascii_digit));
        let after_name =
            i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_' || b[i - 1] == b'.');
        if !starts || after_name {
            i += 1;
            continue;
        }
        let s = i;
        i += 1;
        while i < b.len()
            && (b[i].is_ascii_digit() || matches!(b[i], b'.' | b'e' | b'E' | b'+' | b'-' | b'_'))
        {
            i += 1;
        }
        out.push((s, i));
    }
    out
}

/// Byte ranges of the double-quoted strings of `text` (the contents, without the quotes).
fn strings(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if b[i] != b'"' {
            i += 1;
            continue;
        }
        let s = i + 1;
        i += 1;
        while i < b.len() && b[i] != b'"' && b[i] != b'\n' {
            if b[i] == b'\\' {
                i += 1;
            }
            i += 1;
        }
        if i < b.len() && b[i] == b'"' {
            out.push((s, i));
        }
        i += 1;
    }
    out
}

fn pick<'a>(list: &[&'a str], k: u32) -> &'a str {
    list[k as usize % list.len()]
}

/// Replaces `range` of `text` (byte offsets on char boundaries) with `with`.
fn splice(text: &mut String, (s, e): (usize, usize), with: &str) {
    if text.is_char_boundary(s) && text.is_char_boundary(e) {
        text.replace_range(s..e, with);
    }
}

/// Applies one operator to a text.
pub fn mutate_text(text: &mut String, op: Op, syntax: Syntax) {
    let lines: Vec<(usize, usize)> = {
        let mut v = Vec::new();
        let mut s = 0;
        for (i, c) in text.char_indices() {
            if c == '\n' {
                v.push((s, i + 1));
                s = i + 1;
            }
        }
        if s < text.len() {
            v.push((s, text.len()));
        }
        v
    };
    match op.kind % 10 {
        0 | 1 => {
            let nums = numbers(text);
            if nums.is_empty() {
                return;
            }
            let r = nums[op.at as usize % nums.len()];
            let extra = non_finite(syntax);
            let v = if op.kind % 10 == 1 {
                pick(extra, op.pick)
            } else {
                pick(NUMBERS, op.pick)
            };
            splice(text, r, v);
        }
        2 => {
            let ss = strings(text);
            if ss.is_empty() {
                return;
            }
            let r = ss[op.at as usize % ss.len()];
            let long;
            let v = if op.pick % 50 == 49 {
                long = "x".repeat(100_000);
                long.as_str()
            } else {
                pick(STRINGS, op.pick)
            };
            splice(text, r, v);
        }
        3 if !lines.is_empty() => {
            let r = lines[op.at as usize % lines.len()];
            splice(text, r, "");
        }
        4 if !lines.is_empty() => {
            let r = lines[op.at as usize % lines.len()];
            let line = text[r.0..r.1].to_string();
            let copies = 1 + op.pick as usize % 3;
            text.insert_str(r.1, &line.repeat(copies));
        }
        5 => {
            let at = (op.at as usize) % (text.len() + 1);
            let mut at = at;
            while !text.is_char_boundary(at) {
                at -= 1;
            }
            text.truncate(at);
        }
        6 => {
            let at = if lines.is_empty() {
                0
            } else {
                lines[op.at as usize % lines.len()].0
            };
            let snippet = format!("{}\n", pick(snippets(syntax), op.pick));
            text.insert_str(at, &snippet);
        }
        7 => {
            // A byte of the text replaced; invalid UTF-8 is repaired so the text stays a String
            // (byte-level damage is what the binary fuzz's raw files are for).
            let mut bytes = std::mem::take(text).into_bytes();
            if !bytes.is_empty() {
                let i = op.at as usize % bytes.len();
                bytes[i] = op.pick as u8;
            }
            *text = String::from_utf8_lossy(&bytes).into_owned();
        }
        8 => structural(text, op, syntax),
        _ => {
            // A number scaled by a power of ten: plausible magnitudes a boundary list misses.
            let nums = numbers(text);
            if nums.is_empty() {
                return;
            }
            let r = nums[op.at as usize % nums.len()];
            if let Ok(x) = text[r.0..r.1].replace('_', "").parse::<f64>() {
                let k = (op.pick % 13) as i32 - 6;
                let v = x * 10f64.powi(k);
                let s = if syntax == Syntax::Json && !v.is_finite() {
                    "1e999".to_string()
                } else {
                    format!("{v:?}")
                };
                splice(text, r, &s);
            }
        }
    }
}

/// A change of the parsed document: a key deleted, a value retyped, an array grown.
fn structural(text: &mut String, op: Op, syntax: Syntax) {
    match syntax {
        Syntax::Toml => {
            let Ok(mut doc) = text.parse::<toml::Table>() else {
                return;
            };
            let mut paths = Vec::new();
            toml_paths(
                &toml::Value::Table(doc.clone()),
                &mut Vec::new(),
                &mut paths,
            );
            if paths.is_empty() {
                return;
            }
            let path = paths[op.at as usize % paths.len()].clone();
            let mut v = toml::Value::Table(std::mem::take(&mut doc));
            toml_edit_at(&mut v, &path, op.pick);
            if let toml::Value::Table(t) = v {
                if let Ok(s) = toml::to_string(&t) {
                    *text = s;
                }
            }
        }
        Syntax::Json => {
            let Ok(mut v) = serde_json::from_str::<serde_json::Value>(text) else {
                return;
            };
            let mut paths = Vec::new();
            json_paths(&v, &mut Vec::new(), &mut paths);
            if paths.is_empty() {
                return;
            }
            let path = paths[op.at as usize % paths.len()].clone();
            json_edit_at(&mut v, &path, op.pick);
            if let Ok(s) = serde_json::to_string_pretty(&v) {
                *text = s;
            }
        }
        _ => mutate_text(text, Op { kind: 0, ..op }, syntax),
    }
}

fn toml_paths(v: &toml::Value, at: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    match v {
        toml::Value::Table(t) => {
            for (k, x) in t {
                at.push(k.clone());
                out.push(at.clone());
                toml_paths(x, at, out);
                at.pop();
            }
        }
        toml::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                at.push(i.to_string());
                out.push(at.clone());
                toml_paths(x, at, out);
                at.pop();
            }
        }
        _ => {}
    }
}

fn toml_edit_at(root: &mut toml::Value, path: &[String], pick: u32) {
    let (last, parent) = path.split_last().expect("non-empty path");
    let mut cur = root;
    for k in parent {
        cur = match cur {
            toml::Value::Table(t) => match t.get_mut(k) {
                Some(x) => x,
                None => return,
            },
            toml::Value::Array(a) => match k.parse::<usize>().ok().and_then(|i| a.get_mut(i)) {
                Some(x) => x,
                None => return,
            },
            _ => return,
        };
    }
    let replacement = |old: &toml::Value| -> Option<toml::Value> {
        Some(match pick % 7 {
            0 => return None, // delete
            1 => toml::Value::String("x".into()),
            2 => toml::Value::Boolean(true),
            3 => toml::Value::Array(vec![old.clone(); 1 + (pick as usize / 7) % 40]),
            4 => toml::Value::Table(Default::default()),
            5 => toml::Value::Integer(i64::MAX),
            _ => toml::Value::Float(f64::NAN),
        })
    };
    match cur {
        toml::Value::Table(t) => {
            if let Some(old) = t.get(last).cloned() {
                match replacement(&old) {
                    Some(v) => {
                        t.insert(last.clone(), v);
                    }
                    None => {
                        t.remove(last);
                    }
                }
            }
        }
        toml::Value::Array(a) => {
            if let Some(i) = last.parse::<usize>().ok().filter(|&i| i < a.len()) {
                match replacement(&a[i]) {
                    Some(v) => a[i] = v,
                    None => {
                        a.remove(i);
                    }
                }
            }
        }
        _ => {}
    }
}

fn json_paths(v: &serde_json::Value, at: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    match v {
        serde_json::Value::Object(o) => {
            for (k, x) in o {
                at.push(k.clone());
                out.push(at.clone());
                json_paths(x, at, out);
                at.pop();
            }
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate().take(8) {
                at.push(i.to_string());
                out.push(at.clone());
                json_paths(x, at, out);
                at.pop();
            }
        }
        _ => {}
    }
}

fn json_edit_at(root: &mut serde_json::Value, path: &[String], pick: u32) {
    use serde_json::Value as J;
    let (last, parent) = path.split_last().expect("non-empty path");
    let mut cur = root;
    for k in parent {
        cur = match cur {
            J::Object(o) => match o.get_mut(k) {
                Some(x) => x,
                None => return,
            },
            J::Array(a) => match k.parse::<usize>().ok().and_then(|i| a.get_mut(i)) {
                Some(x) => x,
                None => return,
            },
            _ => return,
        };
    }
    let replacement = |old: &J| -> Option<J> {
        Some(match pick % 8 {
            0 => return None,
            1 => J::String("x".into()),
            2 => J::Bool(true),
            3 => J::Array(vec![old.clone(); 1 + (pick as usize / 8) % 40]),
            4 => J::Object(Default::default()),
            5 => J::Null,
            6 => serde_json::json!(-1),
            _ => serde_json::json!(1e300),
        })
    };
    match cur {
        J::Object(o) => {
            if let Some(old) = o.get(last).cloned() {
                match replacement(&old) {
                    Some(v) => {
                        o.insert(last.clone(), v);
                    }
                    None => {
                        o.remove(last);
                    }
                }
            }
        }
        J::Array(a) => {
            if let Some(i) = last.parse::<usize>().ok().filter(|&i| i < a.len()) {
                match replacement(&a[i]) {
                    Some(v) => a[i] = v,
                    None => {
                        a.remove(i);
                    }
                }
            }
        }
        _ => {}
    }
}

/// Applies one operator to binary data (a PNG): bytes flipped, cut, inserted, and the big-endian
/// 32-bit fields of a header (a PNG's width and height at 16 and 20) set to boundary values.
pub fn mutate_bytes(bytes: &mut Vec<u8>, op: Op) {
    if bytes.is_empty() {
        bytes.push(op.pick as u8);
        return;
    }
    let n = bytes.len();
    let at = op.at as usize % n;
    match op.kind % 6 {
        0 => bytes[at] ^= 1 << (op.pick % 8),
        1 => bytes[at] = op.pick as u8,
        2 => bytes.truncate(at),
        3 => {
            let junk: Vec<u8> = (0..1 + op.pick % 64)
                .map(|k| (k * 37 + op.pick) as u8)
                .collect();
            bytes.splice(at..at, junk);
        }
        4 => {
            // The PNG header's width or height (or any 32-bit word) set to a boundary value.
            const WORDS: [u32; 8] = [0, 1, 641, 4097, 48_000, 1_000_000, 1 << 30, u32::MAX];
            let field = [16usize, 20, at & !3][op.at as usize % 3];
            if field + 4 <= n {
                bytes[field..field + 4]
                    .copy_from_slice(&WORDS[op.pick as usize % WORDS.len()].to_be_bytes());
            }
        }
        _ => {
            let len = (1 + op.pick as usize % 256).min(n - at);
            let chunk = bytes[at..at + len].to_vec();
            bytes.splice(at..at, chunk);
        }
    }
}

/// Recomputes the CRC of every chunk of a PNG (after the 8-byte signature), so that mutated
/// headers and data reach the decoder instead of stopping at its checksum test.
pub fn fix_png_crcs(bytes: &mut [u8]) {
    let mut at = 8;
    while at + 12 <= bytes.len() {
        let len = u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
        let end = at + 8 + len;
        if end + 4 > bytes.len() {
            break;
        }
        let crc = crc32(&bytes[at + 4..end]);
        bytes[end..end + 4].copy_from_slice(&crc.to_be_bytes());
        at = end + 4;
    }
}

/// CRC-32 (IEEE 802.3), as PNG chunks carry it.
fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in data {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}
