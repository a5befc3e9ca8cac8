//! The document model every reader shares: a YAML or JSON file parsed into a small tree
//! ([`Node`]), the loaded file with its path for messages ([`Doc`]), and syntax errors that name
//! the enclosing top-level key.

use super::opencv::K_NAMES;
use super::ImportError;
use crate::config::error::InvalidValue;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug)]
pub(super) enum Node {
    Null,
    Bool(bool),
    Num(f64),
    Str(String),
    Seq(Vec<Node>),
    Map(Vec<(String, Node)>),
}

impl Node {
    pub(super) fn describe(&self) -> String {
        match self {
            Node::Null => "nothing".into(),
            Node::Bool(b) => format!("`{b}`"),
            Node::Num(x) => format!("the number {x}"),
            Node::Str(s) => format!("the string `{s}`"),
            Node::Seq(v) => format!("a list of {}", v.len()),
            Node::Map(_) => "a mapping".into(),
        }
    }

    pub(super) fn get(&self, names: &[&str]) -> Option<(&str, &Node)> {
        let Node::Map(entries) = self else {
            return None;
        };
        for n in names {
            if let Some((k, v)) = entries.iter().find(|(k, _)| k == n) {
                return Some((k, v));
            }
        }
        for n in names {
            if let Some((k, v)) = entries.iter().find(|(k, _)| k.eq_ignore_ascii_case(n)) {
                return Some((k, v));
            }
        }
        None
    }

    fn from_yaml(v: serde_yaml_ng::Value) -> Node {
        use serde_yaml_ng::Value as V;
        match v {
            V::Null => Node::Null,
            V::Bool(b) => Node::Bool(b),
            V::Number(n) => Node::Num(n.as_f64().unwrap_or(f64::NAN)),
            V::String(s) => Node::Str(s),
            V::Sequence(s) => Node::Seq(s.into_iter().map(Node::from_yaml).collect()),
            V::Mapping(m) => Node::Map(
                m.into_iter()
                    .map(|(k, v)| (yaml_key(k), Node::from_yaml(v)))
                    .collect(),
            ),
            // `!!opencv-matrix` and any other tag: the tag carries nothing we need.
            V::Tagged(t) => Node::from_yaml(t.value),
        }
    }

    fn from_json(v: serde_json::Value) -> Node {
        use serde_json::Value as V;
        match v {
            V::Null => Node::Null,
            V::Bool(b) => Node::Bool(b),
            V::Number(n) => Node::Num(n.as_f64().unwrap_or(f64::NAN)),
            V::String(s) => Node::Str(s),
            V::Array(a) => Node::Seq(a.into_iter().map(Node::from_json).collect()),
            V::Object(o) => Node::Map(
                o.into_iter()
                    .map(|(k, v)| (k, Node::from_json(v)))
                    .collect(),
            ),
        }
    }
}

fn yaml_key(k: serde_yaml_ng::Value) -> String {
    use serde_yaml_ng::Value as V;
    match k {
        V::String(s) => s,
        V::Number(n) => n.to_string(),
        V::Bool(b) => b.to_string(),
        V::Tagged(t) => yaml_key(t.value),
        other => format!("{other:?}"),
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
pub(super) enum Format {
    OpenCv,
    Kalibr,
    Ros,
}

/// A loaded file: its path (for messages) and its top-level mapping.
pub(super) struct Doc {
    pub(super) file: PathBuf,
    root: Node,
}

impl Doc {
    pub(super) fn load(path: &Path) -> Result<Doc, ImportError> {
        let text = crate::limits::read_to_string(path, crate::limits::MAX_CONFIG_BYTES).map_err(
            |source| ImportError::Read {
                file: path.to_path_buf(),
                source,
            },
        )?;
        Self::parse(path, &text)
    }

    pub(super) fn parse(path: &Path, text: &str) -> Result<Doc, ImportError> {
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let root = match text.trim_start().chars().next() {
            None => return Err(ImportError::bad(path, "the file is empty")),
            Some('{') => parse_json(path, text)?,
            Some('<') => {
                return Err(ImportError::bad(
                    path,
                    "XML is not supported: save the OpenCV FileStorage as .yaml or .json",
                ))
            }
            Some(_) => parse_yaml(path, text)?,
        };
        match root {
            Node::Map(_) => Ok(Doc {
                file: path.to_path_buf(),
                root,
            }),
            Node::Null => Err(ImportError::bad(path, "the file holds no values")),
            other => Err(ImportError::bad(
                path,
                format!(
                    "expected a mapping of keys at the top level, found {}",
                    other.describe()
                ),
            )),
        }
    }

    pub(super) fn find(&self, names: &[&str]) -> Option<(&str, &Node)> {
        self.root.get(names)
    }

    /// The key as the file spells it, or the first name.
    pub(super) fn key_as_written(&self, default: &str, names: &[&str]) -> String {
        self.find(names)
            .map(|(k, _)| k.to_string())
            .unwrap_or_else(|| default.to_string())
    }

    pub(super) fn problems(&self, problems: Vec<InvalidValue>) -> ImportError {
        ImportError::Invalid {
            file: self.file.clone(),
            problems,
        }
    }

    /// The scale to mm named by a `unit` key (`mm` or `m`), if the file has one.
    pub(super) fn unit_key(&self) -> Result<Option<f64>, ImportError> {
        match self.find(&["unit", "units"]) {
            None => Ok(None),
            Some((_, Node::Str(s))) if s == "mm" || s == "millimetres" || s == "millimeters" => {
                Ok(Some(1.0))
            }
            Some((_, Node::Str(s))) if s == "m" || s == "metres" || s == "meters" => {
                Ok(Some(1000.0))
            }
            Some((k, other)) => Err(ImportError::invalid(
                &self.file,
                k,
                format!("expected `mm` or `m`, found {}", other.describe()),
            )),
        }
    }

    /// A hint when the file looks like one of the other formats.
    pub(super) fn format_hint(&self, expected: Format) -> &'static str {
        let looks = [
            (Format::Kalibr, self.find(&["cam0", "cam1"]).is_some()),
            (Format::Ros, self.find(&["camera_matrix"]).is_some()),
            (
                Format::OpenCv,
                self.find(&K_NAMES[0]).is_some() || self.find(&K_NAMES[1]).is_some(),
            ),
        ];
        match looks.iter().find(|(f, yes)| *yes && *f != expected) {
            Some((Format::Kalibr, _)) => {
                " (this looks like a Kalibr camchain: use import = \"kalibr\")"
            }
            Some((Format::Ros, _)) => {
                " (this looks like a ROS camera_info file: use import = \"ros\")"
            }
            Some((Format::OpenCv, _)) => {
                " (this looks like an OpenCV stereo file: use import = \"opencv\")"
            }
            None => "",
        }
    }
}

fn parse_json(path: &Path, text: &str) -> Result<Node, ImportError> {
    match serde_json::from_str::<serde_json::Value>(text) {
        Ok(v) => Ok(Node::from_json(v)),
        Err(e) => {
            let truncated = e.classify() == serde_json::error::Category::Eof;
            Err(syntax_error(
                path,
                text,
                "JSON",
                Some(e.line()),
                &e.to_string(),
                truncated,
            ))
        }
    }
}

fn parse_yaml(path: &Path, text: &str) -> Result<Node, ImportError> {
    use serde::Deserialize;
    // cv::FileStorage writes a `%YAML:1.0` directive that YAML 1.2 parsers reject. Blank `%YAML`
    // lines before the first document (keeping the line count, so error positions stay right).
    let mut cleaned = String::with_capacity(text.len());
    let mut in_header = true;
    for line in text.split_inclusive('\n') {
        if in_header && line.starts_with("%YAML") {
            cleaned.push_str(if line.ends_with('\n') { "\n" } else { "" });
            continue;
        }
        let t = line.trim();
        if !(t.is_empty() || t.starts_with('#')) {
            in_header = false;
        }
        cleaned.push_str(line);
    }
    // cv::FileStorage may write several documents ("streams"); OpenCV looks keys up in all of
    // them in order, so merge their top-level keys, earlier documents first.
    let mut merged: Option<Node> = None;
    for de in serde_yaml_ng::Deserializer::from_str(&cleaned) {
        let value = serde_yaml_ng::Value::deserialize(de).map_err(|e| {
            let loc = e.location();
            // At the end of the text: the file stops in the middle of a value.
            let truncated = loc.as_ref().is_some_and(|l| {
                cleaned
                    .get(l.index()..)
                    .is_some_and(|r| r.trim().is_empty())
            });
            syntax_error(
                path,
                &cleaned,
                "YAML",
                loc.map(|l| l.line()),
                &e.to_string(),
                truncated,
            )
        })?;
        let node = Node::from_yaml(value);
        merged = Some(match (merged, node) {
            (None, n) => n,
            (Some(Node::Map(mut a)), Node::Map(b)) => {
                for (k, v) in b {
                    if !a.iter().any(|(ka, _)| *ka == k) {
                        a.push((k, v));
                    }
                }
                Node::Map(a)
            }
            (Some(Node::Null), n) => n,
            (Some(a), _) => a,
        });
    }
    Ok(merged.unwrap_or(Node::Null))
}

/// A syntax error, naming the top-level key it falls in when that can be told from the text.
fn syntax_error(
    path: &Path,
    text: &str,
    what: &str,
    line: Option<usize>,
    message: &str,
    truncated: bool,
) -> ImportError {
    let key = line.and_then(|l| enclosing_key(text, l));
    let hint = if truncated {
        " (the file ends early: is it truncated?)"
    } else {
        ""
    };
    ImportError::Syntax {
        file: path.to_path_buf(),
        key,
        message: format!("not valid {what}: {message}{hint}"),
    }
}

/// The outermost key whose line is at or before `line` (1-based): the top-level entry a syntax
/// error falls in.
fn enclosing_key(text: &str, line: usize) -> Option<String> {
    let key_of = |l: &str| -> Option<(usize, String)> {
        let indent = l.len() - l.trim_start().len();
        let t = l.trim_start();
        let t = t.strip_prefix("- ").unwrap_or(t);
        let (name, rest) = if let Some(q) = t.strip_prefix('"') {
            let end = q.find('"')?;
            (&q[..end], q[end + 1..].trim_start())
        } else {
            let end = t.find(':')?;
            (&t[..end], &t[end..])
        };
        let ok = rest.starts_with(':')
            && !name.is_empty()
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == ' ');
        ok.then(|| (indent, name.to_string()))
    };
    let keys: Vec<(usize, usize, String)> = text
        .lines()
        .enumerate()
        .filter_map(|(i, l)| key_of(l).map(|(ind, k)| (i + 1, ind, k)))
        .collect();
    let top = keys.iter().map(|k| k.1).min()?;
    keys.iter()
        .rev()
        .find(|(l, ind, _)| *l <= line && *ind == top)
        .map(|(_, _, k)| k.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn syntax_errors_name_the_enclosing_top_level_key() {
        let text = "%YAML:1.0\n---\nK1: !!opencv-matrix\n   rows: 3\n   data: [ 1., 2.,\n";
        let e = Doc::parse(Path::new("s.yaml"), text).err().unwrap();
        assert_eq!(e.key(), Some("K1"), "{e}");
        assert!(e.to_string().contains("truncated"), "{e}");
        let json = "{\n    \"K1\": {\n        \"data\": [ 1.0, 2.0,\n";
        let e = Doc::parse(Path::new("s.json"), json).err().unwrap();
        assert_eq!(e.key(), Some("K1"), "{e}");
    }
}
