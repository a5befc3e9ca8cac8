//! Numeric CSV for `reconstruct` and `project`, streamed: the input is read a block at a time,
//! each block's rows are parsed, computed and formatted in parallel chunks, and the chunks are
//! written in order before the next block is read. Memory stays bounded by the block size
//! whatever the input's length, and a line longer than [`MAX_LINE`] is an error (so a file
//! without newlines, a binary file or an endless pipe, cannot grow the buffer). The input is
//! opened by [`limits::open_stream`]: `-` for standard input, a regular file or a pipe, never a
//! device or a directory.
//!
//! Rows are as [`read_rows`] describes; numbers are written by [`push_fixed`], which gives the
//! same text as `format!("{x:.N}")` several times faster.

use super::{CliResult, Failure};
use crate::limits::{self, MAX_CSV_VALUE};
use anyhow::anyhow;
use rayon::prelude::*;
use std::io::{Read, Write};
use std::path::Path;

/// The longest line accepted, in bytes.
pub const MAX_LINE: usize = limits::MAX_CSV_LINE_BYTES;
/// A UTF-8 byte order mark, which some spreadsheets write at a file's start.
const BOM: &[u8] = b"\xef\xbb\xbf";
/// Input bytes read per block: about 20,000-40,000 rows.
const BLOCK: usize = 1 << 20;
/// Lines per parallel task within a block.
const CHUNK_LINES: usize = 2048;

/// One input line: nothing (blank, a comment or the header), a row with empty fields (a point
/// `project` found no pixel for: it stays a row, so rows stay aligned through a chain of commands),
/// or `N` finite numbers within [`MAX_CSV_VALUE`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Row<const N: usize> {
    Skip,
    Empty,
    Values([f64; N]),
}

/// Parses one line (`first` for the file's first line that is neither blank nor a comment,
/// which is a header if it is `N` names: fields that begin with a letter, `_` or a quote and
/// are no number). Any other line, the first included, must be a row: a first line of numbers
/// with a typo is an error, not a header. An error is its message without the file and line.
pub fn parse_line<const N: usize>(line: &str, first: bool) -> Result<Row<N>, String> {
    let t = line.trim();
    if is_blank_or_comment(t) {
        return Ok(Row::Skip);
    }
    let is_name = |f: &str| {
        f.starts_with(|c: char| c.is_alphabetic() || c == '_' || c == '"')
            && f.parse::<f64>().is_err()
    };
    if first && t.split(',').count() == N && t.split(',').map(str::trim).all(is_name) {
        return Ok(Row::Skip);
    }
    let mut fields = [""; N];
    let mut count = 0;
    let mut any_empty = false;
    for f in t.split(',') {
        let f = f.trim();
        if count < N {
            fields[count] = f;
        }
        any_empty |= f.is_empty();
        count += 1;
    }
    if count == N && any_empty {
        if let Some(bad) = fields
            .iter()
            .find(|f| !f.is_empty() && f.parse::<f64>().is_err())
        {
            return Err(format!("not a number: `{bad}`"));
        }
        return Ok(Row::Empty);
    }
    // The count before the numbers: a line of another separator is one unparsable field.
    if count != N {
        return Err(format!(
            "expected {N} comma-separated columns, found {count} in `{t}`"
        ));
    }
    let mut values = [0.0; N];
    if let Err(e) = fields
        .iter()
        .zip(&mut values)
        .try_for_each(|(f, v)| f.parse::<f64>().map(|x| *v = x))
    {
        return Err(format!("not a number ({e}) in `{t}`"));
    }
    // NaN fails the comparison, as infinity does.
    if !values.iter().all(|x| x.abs() <= MAX_CSV_VALUE) {
        return Err(format!(
            "values must be finite numbers within +-{MAX_CSV_VALUE}"
        ));
    }
    Ok(Row::Values(values))
}

/// A line (trimmed) that is no row: blank, or a `#` comment.
fn is_blank_or_comment(t: &str) -> bool {
    t.is_empty() || t.starts_with('#')
}

/// An opened CSV input and its name for messages.
pub struct Input {
    name: String,
    reader: Box<dyn Read>,
}

/// Opens `path` for [`stream`] ([`limits::open_stream`]; `-` is standard input), before anything
/// is written, so that an input that cannot be read leaves no output behind.
pub fn open(path: &Path) -> CliResult<Input> {
    let name = path.display().to_string();
    let reader = limits::open_stream(path)
        .map_err(|e| Failure::usage(anyhow!("{name}: cannot open: {e}")))?;
    Ok(Input { name, reader })
}

/// Streams a numeric CSV of `N` columns from `input` ([`open`]) through `map`, writing its text
/// to `w`.
///
/// The file's first line that is neither blank nor a `#` comment may be a header
/// ([`parse_line`]); blank lines and comments are skipped, and a UTF-8 byte order mark at the
/// start is ignored. `map` turns a chunk of rows into text appended to its buffer and returns
/// a count for the caller (rows without a result, say); it runs on all cores, chunks in any
/// order, while the text is written in the input's order. Returns the number of rows and the sum
/// of the counts. An error names the file and line; the rows before it have been written.
pub fn stream<const N: usize, W: Write + ?Sized>(
    input: Input,
    w: &mut W,
    map: impl Fn(&[Row<N>], &mut Vec<u8>) -> usize + Sync,
) -> CliResult<(usize, usize)> {
    let Input {
        name,
        reader: mut input,
    } = input;
    // buf[..filled] is read and not yet processed; it starts with a whole line.
    let mut buf = vec![0u8; BLOCK + MAX_LINE];
    let mut filled = 0;
    let mut line_no = 0usize; // lines before the block
    let (mut rows_total, mut counted) = (0usize, 0usize);
    let mut eof = false;
    let mut outs: Vec<Vec<u8>> = Vec::new();
    // The number of the line that may be a header, once the lines before it are known to be
    // blank or comments (found in order, before a block's chunks run in parallel).
    let mut header_line: Option<usize> = None;
    while !eof || filled > 0 {
        while !eof && filled < BLOCK {
            match input.read(&mut buf[filled..]) {
                Ok(0) => eof = true,
                Ok(k) => filled += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(Failure::usage(anyhow!(
                        "{name}:{}: cannot read: {e}",
                        line_no + 1
                    )))
                }
            }
        }
        // A byte order mark at the file's start is no part of its first line.
        if line_no == 0 && buf[..filled].starts_with(BOM) {
            buf.copy_within(BOM.len()..filled, 0);
            filled -= BOM.len();
        }
        // The block ends at its last newline; the partial line after it waits for more input.
        let end = match buf[..filled].iter().rposition(|&b| b == b'\n') {
            Some(i) => i + 1,
            None if eof => filled,
            None => 0,
        };
        let block = &buf[..end];
        let newlines = block.iter().filter(|&&b| b == b'\n').count();
        if header_line.is_none() {
            for (k, line) in block.split(|&b| b == b'\n').enumerate() {
                if !is_blank_or_comment(String::from_utf8_lossy(line).trim()) {
                    header_line = Some(line_no + k + 1);
                    break;
                }
            }
        }
        if filled - end > MAX_LINE {
            return Err(Failure::usage(anyhow!(
                "{name}:{}: line longer than {MAX_LINE} bytes",
                line_no + newlines + 1
            )));
        }
        // Chunks of whole lines, each with the number of the line before it.
        let mut chunks: Vec<(usize, &[u8])> = Vec::new();
        let (mut start, mut lines) = (0, 0);
        for (i, &b) in block.iter().enumerate() {
            if b == b'\n' {
                lines += 1;
                if lines % CHUNK_LINES == 0 {
                    chunks.push((line_no + lines - CHUNK_LINES, &block[start..i]));
                    start = i + 1;
                }
            }
        }
        if start < block.len() {
            let text = &block[start..];
            let text = text.strip_suffix(b"\n").unwrap_or(text);
            chunks.push((line_no + lines - lines % CHUNK_LINES, text));
        }
        outs.resize_with(chunks.len(), Vec::new);
        // Per chunk: the count of its rows, and the first error in it (after which it stops).
        let results: Vec<(usize, usize, Option<String>)> = chunks
            .par_iter()
            .zip(outs.par_iter_mut())
            .map(|(&(before, text), out)| {
                out.clear();
                let mut rows = Vec::with_capacity(CHUNK_LINES);
                let mut error = None;
                for (k, line) in text.split(|&b| b == b'\n').enumerate() {
                    let n = before + k + 1;
                    let parsed = if line.len() > MAX_LINE {
                        Err(format!("line longer than {MAX_LINE} bytes"))
                    } else {
                        std::str::from_utf8(line)
                            .map_err(|_| "cannot read: not UTF-8 text".to_string())
                            .and_then(|l| parse_line::<N>(l, Some(n) == header_line))
                    };
                    match parsed {
                        Ok(Row::Skip) => {}
                        Ok(r) => rows.push(r),
                        Err(e) => {
                            error = Some(format!("{name}:{n}: {e}"));
                            break;
                        }
                    }
                }
                (rows.len(), map(&rows, out), error)
            })
            .collect();
        for ((n, count, error), out) in results.into_iter().zip(&outs) {
            // The rows before a bad line are written, as a stream must.
            w.write_all(out)?;
            rows_total += n;
            counted += count;
            if let Some(e) = error {
                w.flush()?;
                return Err(Failure::usage(anyhow!("{e}")));
            }
        }
        line_no += newlines + usize::from(end > 0 && buf[end - 1] != b'\n');
        buf.copy_within(end..filled, 0);
        filled -= end;
    }
    Ok((rows_total, counted))
}

/// Appends `x` with `digits` decimals (at most 9), the same text as `format!("{x:.digits$}")`:
/// the value scaled and rounded in integers, except where that could round differently from the
/// exact decimal expansion (a scaled fraction within 1% of one half, huge or non-finite values),
/// which go to the standard formatter.
pub fn push_fixed(out: &mut Vec<u8>, x: f64, digits: usize) {
    debug_assert!(digits <= 9);
    let scale = [1.0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9][digits];
    let s = x.abs() * scale;
    // Below 1e13 the scaled value's rounding error is under 2e-3, so a fraction more than 1e-2
    // from one half rounds as the exact value does.
    if s.is_nan() || s >= 1e13 {
        write!(out, "{x:.digits$}").expect("writing to a Vec");
        return;
    }
    // Truncation is the floor of a non-negative value (and quicker than floor(), a libm call
    // without SSE4.1).
    let fl = s as u64;
    let frac = s - fl as f64;
    if (frac - 0.5).abs() < 1e-2 {
        write!(out, "{x:.digits$}").expect("writing to a Vec");
        return;
    }
    let r = fl + u64::from(frac > 0.5);
    let p = 10u64.pow(digits as u32);
    if x.is_sign_negative() {
        out.push(b'-');
    }
    push_digits(out, r / p, 1);
    if digits > 0 {
        out.push(b'.');
        push_digits(out, r % p, digits);
    }
}

/// "00" to "99".
const PAIRS: &[u8; 200] = b"0001020304050607080910111213141516171819\
2021222324252627282930313233343536373839404142434445464748495051525354555657585960616263646566\
676869707172737475767778798081828384858687888990919293949596979899";

/// Appends `v` in decimal with at least `width` digits (zeros in front), two digits at a time.
fn push_digits(out: &mut Vec<u8>, mut v: u64, width: usize) {
    let mut tmp = [b'0'; 20];
    let mut i = tmp.len();
    while v >= 100 {
        let d = (v % 100) as usize * 2;
        v /= 100;
        i -= 2;
        tmp[i..i + 2].copy_from_slice(&PAIRS[d..d + 2]);
    }
    if v >= 10 {
        i -= 2;
        tmp[i..i + 2].copy_from_slice(&PAIRS[v as usize * 2..v as usize * 2 + 2]);
    } else {
        i -= 1;
        tmp[i] = b'0' + v as u8;
    }
    let start = i.min(tmp.len() - width);
    out.extend_from_slice(&tmp[start..]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_text_matches_the_standard_formatter() {
        let mut rng = crate::geometry::Rng::new(7);
        let mut cases: Vec<f64> = vec![
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.5,
            1.5,
            2.5,
            1e-7,
            -1e-7,
            0.0000005,
            0.0000015,
            1.0000005,
            -2.0000025,
            123.4567895,
            9.9999995,
            0.9999999,
            1e12,
            1e13,
            1e17,
            4.5e-10,
            5e-10,
            f64::NAN,
            f64::INFINITY,
            -f64::INFINITY,
            f64::MAX,
            f64::MIN_POSITIVE,
        ];
        for _ in 0..200_000 {
            let e = rng.range(-12.0, 6.0);
            let sign = if rng.below(2) == 0 { 1.0 } else { -1.0 };
            cases.push(sign * 10f64.powf(e) * rng.range(1.0, 10.0));
            // Exactly half-way values in binary: k / 2^m.
            cases.push(sign * rng.below(1 << 20) as f64 / (1u64 << rng.below(30)) as f64);
        }
        let mut out = Vec::new();
        for &x in &cases {
            for digits in [0, 1, 6, 9] {
                out.clear();
                push_fixed(&mut out, x, digits);
                assert_eq!(
                    std::str::from_utf8(&out).unwrap(),
                    format!("{x:.digits$}"),
                    "{x:e} to {digits} digits"
                );
            }
        }
    }

    #[test]
    fn lines_parse_as_the_tools_document() {
        assert_eq!(parse_line::<2>("ul,vl", true), Ok(Row::Skip));
        assert_eq!(
            parse_line::<2>(" 1.5 , -2 \r", true),
            Ok(Row::Values([1.5, -2.0]))
        );
        assert_eq!(parse_line::<2>("# note", false), Ok(Row::Skip));
        assert_eq!(parse_line::<2>("   ", false), Ok(Row::Skip));
        assert_eq!(parse_line::<2>(",", false), Ok(Row::Empty));
        assert_eq!(parse_line::<2>("1,", false), Ok(Row::Empty));
        assert_eq!(
            parse_line::<2>("x,", false),
            Err("not a number: `x`".to_string())
        );
        assert!(parse_line::<2>("1,abc", false)
            .unwrap_err()
            .starts_with("not a number ("));
        assert_eq!(
            parse_line::<2>("1,2,3", false),
            Err("expected 2 comma-separated columns, found 3 in `1,2,3`".to_string())
        );
        assert_eq!(
            parse_line::<2>("1;2", false),
            Err("expected 2 comma-separated columns, found 1 in `1;2`".to_string())
        );
        for bad in ["1,inf", "1,NaN", "1e300,2", "1,-1000000.5"] {
            assert_eq!(
                parse_line::<2>(bad, false),
                Err("values must be finite numbers within +-1000000".to_string()),
                "{bad}"
            );
        }
        assert_eq!(
            parse_line::<2>("1000000,-1e6", false),
            Ok(Row::Values([1e6, -1e6]))
        );
    }

    fn run(text: &[u8]) -> (CliResult<(usize, usize)>, String) {
        let dir = std::env::temp_dir().join(format!("gelstereo-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // One file per call: the tests run on several threads at once.
        static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let k = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p = dir.join(format!("{k}.csv"));
        std::fs::write(&p, text).unwrap();
        let mut out = Vec::new();
        let r = stream::<2, _>(open(&p).unwrap(), &mut out, |rows, o| {
            let mut empty = 0;
            for r in rows {
                match r {
                    Row::Values([a, b]) => writeln!(o, "{}", a + b).unwrap(),
                    _ => {
                        empty += 1;
                        o.extend_from_slice(b"-\n")
                    }
                }
            }
            empty
        });
        let _ = std::fs::remove_file(&p);
        (r, String::from_utf8(out).unwrap())
    }

    #[test]
    fn rows_stream_in_order_across_blocks_and_chunks() {
        let mut text = String::from("a,b\n");
        let mut want = String::new();
        for k in 0..300_000 {
            if k % 1000 == 7 {
                text += ",\n";
                want += "-\n";
            } else {
                text += &format!("{k},1\n");
                want += &format!("{}\n", k + 1);
            }
            if k % 777 == 0 {
                text += "\n# comment\n";
            }
        }
        text += "5,5"; // no final newline
        want += "10\n";
        assert!(text.len() > 2 * BLOCK);
        let (r, out) = run(text.as_bytes());
        assert_eq!(r.unwrap(), (300_001, 300));
        assert!(out == want, "output differs");
    }

    #[test]
    fn errors_name_the_line_even_in_a_later_block() {
        let mut text = String::from("a,b\n");
        for _ in 0..100_000 {
            text += "1,2\n";
        }
        text += "1,zz\n";
        let (r, out) = run(text.as_bytes());
        let e = format!("{:#}", r.unwrap_err().error);
        assert!(e.contains(":100002: not a number"), "{e}");
        assert_eq!(
            out.lines().count(),
            100_000,
            "the rows before the bad line are written"
        );
        let (r, _) = run(&[b'7'; 3 * MAX_LINE]);
        let e = format!("{:#}", r.unwrap_err().error);
        assert!(e.contains(":1: line longer than 4096 bytes"), "{e}");
        let (r, _) = run(b"1,2\n\xff\xfe,3\n");
        let e = format!("{:#}", r.unwrap_err().error);
        assert!(e.contains(":2: cannot read: not UTF-8"), "{e}");
        // Only the first line may be a header.
        let (r, _) = run(b"1,2\nx,y\n");
        let e = format!("{:#}", r.unwrap_err().error);
        assert!(e.contains(":2: not a number"), "{e}");
    }

    /// The first line with content is a header only if it is two names: a first row of numbers
    /// with a typo in it is an error on line 1, never a header dropped without a word; a header
    /// may follow comments and blank lines, and a byte order mark.
    #[test]
    fn a_header_is_names_and_a_bad_first_row_is_an_error() {
        for (text, line) in [
            (&b"0,2x8\n1,2\n"[..], ":1: not a number"),
            (
                b"0,2,\n1,2\n",
                ":1: expected 2 comma-separated columns, found 3",
            ),
            (b"0;2\n", ":1: expected 2 comma-separated columns, found 1"),
            (b"0,2 # c\n", ":1: not a number"),
            (
                b"x,y,z\n1,2\n",
                ":1: expected 2 comma-separated columns, found 3",
            ),
            (b"\xef\xbb\xbf0,2x\n", ":1: not a number"),
            (b"# note\n\n1,2\nx,y\n", ":4: not a number"),
            (b"1.2.3,4..5\n", ":1: not a number"),
            (b"inf,nan\n", ":1: values must be finite"),
        ] {
            let (r, _) = run(text);
            let e = format!("{:#}", r.unwrap_err().error);
            assert!(e.contains(line), "{:?}: {e}", String::from_utf8_lossy(text));
        }
        // The first line with content in a later block: after more than a block of comments.
        let mut late = "# a comment to fill the first block\n"
            .repeat(BLOCK / 30)
            .into_bytes();
        late.extend_from_slice(b"\"ul\",\"vl\"\n1,2\n");
        assert!(late.len() > BLOCK);
        for text in [
            &b"# exported\n\nul,vl\n1,2\n"[..],
            b"\xef\xbb\xbful,vl\n1,2\n",
            b"\xef\xbb\xbf1,2\n",
            b"\n\n1,2\n",
            b"_u, v (px)\r\n1,2\r\n",
            &late,
        ] {
            let (r, out) = run(text);
            assert_eq!(r.unwrap(), (1, 0), "{:?}", String::from_utf8_lossy(text));
            assert_eq!(out, "3\n");
        }
    }
}
