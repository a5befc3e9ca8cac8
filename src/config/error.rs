//! Configuration errors that say which file, which key, and why.

use std::fmt;
use std::path::PathBuf;

/// One bad value: the dotted key path and the reason.
#[derive(Clone, Debug, PartialEq)]
pub struct InvalidValue {
    pub key: String,
    pub reason: String,
}

impl InvalidValue {
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            reason: reason.into(),
        }
    }

    /// `v` must be finite and in `[lo, hi]` (`unit` after the range in the message, may be empty).
    pub fn range(key: impl Into<String>, v: f64, lo: f64, hi: f64, unit: &str) -> Option<Self> {
        (!(v >= lo && v <= hi)).then(|| Self::new(key, out_of(v, &format!("{lo} to {hi}"), unit)))
    }

    /// `v` must be finite, above 0 and at most `hi`.
    pub fn positive(key: impl Into<String>, v: f64, hi: f64, unit: &str) -> Option<Self> {
        (!(v > 0.0 && v <= hi))
            .then(|| Self::new(key, out_of(v, &format!("above 0, at most {hi}"), unit)))
    }

    /// A count must be in `[lo, hi]`.
    pub fn count(key: impl Into<String>, n: usize, lo: usize, hi: usize) -> Option<Self> {
        (!(lo..=hi).contains(&n)).then(|| Self::new(key, format!("{n} is outside {lo} to {hi}")))
    }
}

/// "`v` is outside `range` unit", or that it is not a number at all.
fn out_of(v: f64, range: &str, unit: &str) -> String {
    let unit = if unit.is_empty() {
        String::new()
    } else {
        format!(" {unit}")
    };
    // `{:?}`: shortest round-trip digits, exponents for the huge and the tiny (1e20, 1e-6).
    if v.is_finite() {
        format!("{v:?} is outside {range}{unit}")
    } else {
        format!("{v:?} is not a finite number (expected {range}{unit})")
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{}: cannot read: {source}", file.display())]
    Read {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}", file.display())]
    Parse { file: PathBuf, message: String },
    #[error("{}", Invalid(file, problems))]
    Invalid {
        file: PathBuf,
        problems: Vec<InvalidValue>,
    },
}

struct Invalid<'a>(&'a PathBuf, &'a [InvalidValue]);

impl fmt::Display for Invalid<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.1.len();
        // One problem is one line: the file, the key and the reason, nothing repeated.
        if let [p] = self.1 {
            return write!(f, "{}: {}: {}", self.0.display(), p.key, p.reason);
        }
        write!(
            f,
            "{}: {} invalid value{}",
            self.0.display(),
            n,
            if n == 1 { "" } else { "s" }
        )?;
        for p in self.1 {
            write!(f, "\n  {}: {}: {}", self.0.display(), p.key, p.reason)?;
        }
        Ok(())
    }
}

impl ConfigError {
    /// Reads a configuration file's text (a regular file of at most
    /// [`crate::limits::MAX_CONFIG_BYTES`]); an I/O failure names the file.
    pub fn read_text(path: &std::path::Path) -> Result<String, ConfigError> {
        crate::limits::read_to_string(path, crate::limits::MAX_CONFIG_BYTES).map_err(|source| {
            ConfigError::Read {
                file: path.to_path_buf(),
                source,
            }
        })
    }

    /// A TOML error as one line: file, line, the key the bad value belongs to, and why (the
    /// TOML crate draws the line with a caret over several lines).
    pub fn toml(path: &std::path::Path, text: &str, e: &toml::de::Error) -> Self {
        let mut message = e
            .message()
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect::<Vec<_>>()
            .join(": ");
        message = crate::limits::plain_types(&message);
        if let Some(span) = e.span() {
            let start = span.start.min(text.len());
            let mut line_no = text[..start].matches('\n').count() + 1;
            // A table read as a tagged enum (`[markers]`) reports its unknown keys at its header:
            // the key's own line is the one to show.
            let at_header = text
                .lines()
                .nth(line_no - 1)
                .is_some_and(|l| l.trim_start().starts_with('['));
            if let Some(unknown) = Some(e.message())
                .filter(|_| at_header)
                .and_then(|m| m.strip_prefix("unknown field `"))
                .and_then(|m| m.split_once('`'))
                .map(|(k, _)| k)
            {
                let key_of = |l: &str| l.split_once('=').map(|(k, _)| k.trim().to_string());
                if let Some(k) = text
                    .lines()
                    .enumerate()
                    .skip(line_no)
                    .take_while(|(_, l)| !l.trim_start().starts_with('['))
                    .find(|(_, l)| key_of(l).as_deref() == Some(unknown))
                    .map(|(k, _)| k)
                {
                    line_no = k + 1;
                }
            }
            let line = text.lines().nth(line_no - 1).unwrap_or("");
            let key = line
                .split_once('=')
                .map(|(k, _)| k.trim())
                .filter(|k| !k.is_empty() && !k.starts_with('['));
            message = match key {
                Some(k) => format!("line {line_no}: {k}: {message}"),
                None => format!("line {line_no}: {message}"),
            };
        }
        ConfigError::Parse {
            file: path.to_path_buf(),
            message,
        }
    }

    pub fn invalid(file: impl Into<PathBuf>, key: &str, reason: impl Into<String>) -> Self {
        ConfigError::Invalid {
            file: file.into(),
            problems: vec![InvalidValue::new(key, reason)],
        }
    }
}
