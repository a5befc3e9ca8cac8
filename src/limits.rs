//! What every reader accepts: the caps on file sizes and on the sizes that scale memory, and the
//! one file reader that enforces them.
//!
//! Each cap is checked before anything is allocated for it: a configuration asking for a
//! million-pixel-wide camera, a billion frames or a marker grid of 1e-6 mm pitch is refused at
//! validation with its key, never tried. Files are read through [`read`] / [`read_to_string`],
//! which refuse what is not a regular file (a directory, a device such as `/dev/zero`, a FIFO, a
//! socket) with a message saying what it is, and refuse a file larger than its cap before reading
//! it. Streams (the CSV tools' input, `-` for standard input) go through [`open_stream`], which
//! also takes pipes. README ("Limits of the inputs") lists every cap.
//!
//! It also words what the deserialisers say of a bad value, for every reader alike: the key path
//! of a JSON error ([`json_from_str`]) and Rust's type names in words ([`plain_types`]).

use std::io::{self, Read};
use std::path::Path;

/// Largest camera image side (px), for inline, imported and V4L2 cameras, recordings and the
/// simulator alike (with [`MAX_IMAGE_PIXELS`] in all).
pub const MAX_IMAGE_SIDE: u32 = 4096;
/// Largest camera image (pixels, width x height): 2048 x 1536 (3.1 MP; 1080p fits). The daemon on
/// the simulated sensor, the most memory per pixel (renderer, undistortion tables, detectors,
/// queued frames), peaks at 0.7 GB there (BENCHMARKS.md, "Bounded inputs"); 4096 x 2160 took
/// 1.9 GB.
pub const MAX_IMAGE_PIXELS: u64 = 2048 * 1536;
/// Largest focal length (px): a 0.1 degree field of view on the largest image.
pub const MAX_FOCAL_PX: f64 = 1e7;
/// Largest |coefficient| of the plumb_bob distortion model: real lenses stay within a few units.
pub const MAX_DISTORTION: f64 = 1e3;
/// Largest length in a sensor's geometry (mm): shapes, values, translations, marker positions.
pub const MAX_LENGTH_MM: f64 = 1e4;
/// Refractive indices lie in [1, MAX_INDEX] (diamond is 2.42).
pub const MAX_INDEX: f64 = 3.0;
/// Most markers a layout may give (Tip has 357).
pub const MAX_MARKERS: usize = 10_000;
/// Smallest marker pitch (mm): markers are painted dots, a few tenths of a millimetre at least.
pub const MIN_PITCH_MM: f64 = 0.05;
/// Most refracting surfaces, patches of one surface, and clips of one shape.
pub const MAX_SURFACES: usize = 16;
/// Most named geometry values of a configuration, and calibration parameters.
pub const MAX_VALUES: usize = 256;
pub const MAX_PARAMETERS: usize = 64;
/// Most squares along a checkerboard side.
pub const MAX_BOARD_SQUARES: u32 = 64;

/// Most frames of a recording (about nine hours at 30 fps).
pub const MAX_RECORDING_FRAMES: usize = 1_000_000;
/// Largest time stamp of a recorded frame (s): seconds from the recording's start, or from the
/// Unix epoch as a recorder that writes system times gives them (1e10 s is the year 2286).
pub const MAX_FRAME_STAMP_S: f64 = 1e10;
/// Largest step between consecutive frames' time stamps (s): a real-time replay waits that long
/// for the next frame, so a larger step (a stamp typed in the wrong unit) would stall it silently.
pub const MAX_FRAME_GAP_S: f64 = 3600.0;
/// Most frames the daemon's simulated source scripts (rest and press each), and rest frames a
/// start-up averages.
pub const MAX_SCRIPT_FRAMES: usize = 100_000;
pub const MAX_REST_FRAMES: usize = 512;

/// Cap on a configuration or calibration file: TOML, JSON or an imported YAML (ours are 2-10 kB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;
/// Cap on a recording's manifest (it lists every frame, about 40 bytes each).
pub const MAX_MANIFEST_BYTES: u64 = 64 << 20;
/// Cap on one frame's truth file.
pub const MAX_TRUTH_BYTES: u64 = 16 << 20;
/// Cap on a line of CSV input (a row is some tens of bytes).
pub const MAX_CSV_LINE_BYTES: usize = 4096;
/// Largest |value| in CSV input: pixels and millimetres alike, well beyond any image or gel.
pub const MAX_CSV_VALUE: f64 = 1e6;

/// Cap on a frame's PNG file of `pixels` pixels: the raw size of 16-bit RGBA (8 bytes a pixel,
/// more than any PNG encoder needs for real data) plus 1 MiB of headers and metadata.
pub fn png_file_cap(pixels: u64) -> u64 {
    pixels.saturating_mul(8).saturating_add(1 << 20)
}

/// Parses JSON (a manifest, a truth file, a calibration file, a harness file) into `T`; an error
/// names the key path where it arose, `frames[3].stamp_s: invalid type: string "x", expected a
/// number at line 18 column 17`, where serde_json alone gives only the line and column.
pub fn json_from_str<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, String> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        // `?` is a segment the deserialiser had not named yet (a file cut off inside it).
        let path = e.path().to_string();
        let path = path.trim_end_matches(".?");
        let why = plain_types(&e.into_inner().to_string());
        match path {
            "" | "." | "?" => why,
            _ => format!("{path}: {why}"),
        }
    })
}

/// A deserialiser's Rust type names said as a user reads them (`expected usize`: a whole number
/// of at least 0).
pub fn plain_types(message: &str) -> String {
    const NAMES: [(&str, &str); 8] = [
        ("expected usize", "expected a whole number of at least 0"),
        ("expected u64", "expected a whole number of at least 0"),
        (
            "expected u32",
            "expected a whole number from 0 to 4294967295",
        ),
        ("expected u16", "expected a whole number from 0 to 65535"),
        ("expected u8", "expected a whole number from 0 to 255"),
        ("expected i64", "expected a whole number"),
        (
            "expected i32",
            "expected a whole number from -2147483648 to 2147483647",
        ),
        ("expected f64", "expected a number"),
    ];
    let mut out = message.to_string();
    for (rust, plain) in NAMES {
        // Whole words only: `expected u8` is not the start of `expected u80`.
        let mut from = 0;
        while let Some(k) = out[from..].find(rust).map(|k| k + from) {
            let end = k + rust.len();
            if out[end..].starts_with(|c: char| c.is_ascii_alphanumeric()) {
                from = end;
                continue;
            }
            out.replace_range(k..end, plain);
            from = k + plain.len();
        }
    }
    out
}

/// Formats a byte count as a person reads it: `1 MiB`, `64 MiB`, `512 kiB`.
pub fn bytes_text(n: u64) -> String {
    match n {
        n if n >= 1 << 20 && n % (1 << 20) == 0 => format!("{} MiB", n >> 20),
        n if n >= 1 << 10 && n % (1 << 10) == 0 => format!("{} kiB", n >> 10),
        n => format!("{n} bytes"),
    }
}

/// What a path is when it is not a regular file, for a message: "a directory", "a character
/// device", ...; `None` for a regular file.
fn special_kind(ft: &std::fs::FileType) -> Option<&'static str> {
    use std::os::unix::fs::FileTypeExt;
    if ft.is_file() {
        None
    } else if ft.is_dir() {
        Some("a directory")
    } else if ft.is_char_device() {
        Some("a character device")
    } else if ft.is_block_device() {
        Some("a block device")
    } else if ft.is_fifo() {
        Some("a FIFO (named pipe)")
    } else if ft.is_socket() {
        Some("a socket")
    } else {
        Some("not a regular file")
    }
}

/// Why `path` cannot be found, for a message: "no such file", or that it is a symbolic link to
/// something that does not exist.
pub fn missing_text(path: &Path) -> String {
    match std::fs::read_link(path) {
        Ok(target) => format!(
            "a symbolic link to {}, which does not exist",
            target.display()
        ),
        Err(_) => "no such file".into(),
    }
}

/// Why `path` is not a readable regular file, for a message ("file is missing", "is a
/// directory, not a regular file", "is a symbolic link to X, which does not exist", the error of
/// a link loop), or `None` when it is one.
pub fn not_a_file(path: &Path) -> Option<String> {
    match std::fs::metadata(path) {
        Ok(m) => special_kind(&m.file_type()).map(|k| format!("is {k}, not a regular file")),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Some(match std::fs::read_link(path) {
            Ok(_) => format!("is {}", missing_text(path)),
            Err(_) => "file is missing".into(),
        }),
        Err(e) => Some(format!("cannot read: {e}")),
    }
}

/// Opens `path` for reading if it is a regular file (following symbolic links), refusing
/// anything else with an error that says what it is. Opened non-blocking and checked again on
/// the open file, so a FIFO swapped in meanwhile cannot block the reader.
fn open_regular(path: &Path, allow_fifo: bool) -> io::Result<std::fs::File> {
    use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
    let refuse = |kind: &str| {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("is {kind}, not a regular file"),
        )
    };
    let check = |ft: std::fs::FileType| match special_kind(&ft) {
        Some(_) if allow_fifo && ft.is_fifo() => Ok(()),
        Some(kind) => Err(refuse(kind)),
        None => Ok(()),
    };
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            return Err(io::Error::new(io::ErrorKind::NotFound, missing_text(path)))
        }
        Err(e) => return Err(e),
    };
    check(meta.file_type())?;
    let mut opts = std::fs::OpenOptions::new();
    opts.read(true);
    if !(allow_fifo && meta.file_type().is_fifo()) {
        opts.custom_flags(libc::O_NONBLOCK);
    }
    let f = opts.open(path)?;
    check(f.metadata()?.file_type())?;
    Ok(f)
}

/// Reads a regular file of at most `cap` bytes. Errors: `NotFound` (saying whether a dangling
/// link), `InvalidInput` for a special file, `FileTooLarge` above the cap.
pub fn read(path: &Path, cap: u64) -> io::Result<Vec<u8>> {
    let f = open_regular(path, false)?;
    let too_large = || {
        io::Error::new(
            io::ErrorKind::FileTooLarge,
            format!("larger than the {} this file may have", bytes_text(cap)),
        )
    };
    let len = f.metadata()?.len();
    if len > cap {
        return Err(too_large());
    }
    let mut out = Vec::with_capacity(len as usize);
    // Read one byte past the cap: a file that grew since its size was taken is caught too.
    f.take(cap + 1).read_to_end(&mut out)?;
    if out.len() as u64 > cap {
        return Err(too_large());
    }
    Ok(out)
}

/// [`read`] as UTF-8 text.
pub fn read_to_string(path: &Path, cap: u64) -> io::Result<String> {
    String::from_utf8(read(path, cap)?).map_err(|e| {
        io::Error::new(
            io::ErrorKind::InvalidData,
            format!(
                "not UTF-8 text (byte {} is not valid UTF-8)",
                e.utf8_error().valid_up_to()
            ),
        )
    })
}

/// A stream to read: standard input for `-`, else a regular file or a pipe (a FIFO, `<(...)`),
/// never a device or a directory. Its reader caps its lines at [`MAX_CSV_LINE_BYTES`]
/// (`cli::csv`, which streams the CSV tools' input).
pub fn open_stream(path: &Path) -> io::Result<Box<dyn Read>> {
    Ok(if path == Path::new("-") {
        Box::new(io::stdin().lock())
    } else {
        Box::new(open_regular(path, true)?)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir() -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("gelstereo-limits-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// JSON errors name the key path without the deserialiser's placeholders and type names.
    #[test]
    fn json_errors_name_the_key_in_words() {
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct File {
            parameters: Vec<Entry>,
        }
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct Entry {
            name: String,
            count: usize,
        }
        let e =
            json_from_str::<File>(r#"{"parameters": [{"name": "mu1", "count": -2}]}"#).unwrap_err();
        assert!(
            e.starts_with(
                "parameters[0].count: invalid value: integer `-2`, expected a whole \
                 number of at least 0"
            ),
            "{e}"
        );
        // Cut off where the next key would be named.
        let e = json_from_str::<File>(r#"{"parameters": [{"name": "mu1", "#).unwrap_err();
        assert!(e.starts_with("parameters[0]: EOF while parsing"), "{e}");
        assert_eq!(
            plain_types("expected u80, expected u8"),
            "expected u80, expected a whole number from 0 to 255"
        );
    }

    #[test]
    fn special_files_are_refused_by_what_they_are() {
        let d = dir();
        let e = read(Path::new("/dev/zero"), 100).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        assert!(e.to_string().contains("a character device"), "{e}");
        let e = read(&d, 100).unwrap_err();
        assert!(e.to_string().contains("a directory"), "{e}");
        let fifo = d.join("fifo");
        let _ = std::fs::remove_file(&fifo);
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo on a NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        // No writer: a blocking open would hang here.
        let e = read(&fifo, 100).unwrap_err();
        assert!(e.to_string().contains("FIFO"), "{e}");
        let link = d.join("dangling");
        let _ = std::fs::remove_file(&link);
        std::os::unix::fs::symlink(d.join("nowhere"), &link).unwrap();
        let e = read(&link, 100).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::NotFound);
        assert!(e.to_string().contains("symbolic link"), "{e}");
        let loop_ = d.join("loop");
        let _ = std::fs::remove_file(&loop_);
        std::os::unix::fs::symlink(&loop_, &loop_).unwrap();
        assert!(read(&loop_, 100).is_err());
        assert!(open_stream(Path::new("/dev/zero")).is_err());
    }

    #[test]
    fn files_above_their_cap_are_refused_before_reading() {
        let p = dir().join("big.txt");
        std::fs::write(&p, "x".repeat(2000)).unwrap();
        assert_eq!(read_to_string(&p, 2000).unwrap().len(), 2000);
        let e = read(&p, 1024).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::FileTooLarge);
        assert!(e.to_string().contains("1 kiB"), "{e}");
    }
}
