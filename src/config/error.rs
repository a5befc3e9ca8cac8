//! Configuration errors that say which file, which key, and why.

use std::fmt;
use std::path::PathBuf;

/// One bad value: the dotted key path and the reason.
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    pub key: String,
    pub reason: String,
}

impl Problem {
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            reason: reason.into(),
        }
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
        problems: Vec<Problem>,
    },
}

struct Invalid<'a>(&'a PathBuf, &'a [Problem]);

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
    /// Reads a configuration file's text; an I/O failure names the file.
    pub fn read_text(path: &std::path::Path) -> Result<String, ConfigError> {
        std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            file: path.to_path_buf(),
            source,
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
        if let Some(span) = e.span() {
            let start = span.start.min(text.len());
            let line_no = text[..start].matches('\n').count() + 1;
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
            problems: vec![Problem::new(key, reason)],
        }
    }
}
