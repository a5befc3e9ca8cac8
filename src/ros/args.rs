//! The `--ros-args` part of the command line, as `ros2 launch` and `ros2 run` pass it.
//!
//! Everything rcl understands is either honoured or refused by name (never ignored):
//! - `-r __node:=NAME` (or `__name:=`), `-r __ns:=/NAMESPACE`: the node's name and namespace;
//! - `-r FROM:=TO`: topic and service remaps, resolved against the node's names by
//!   [`NodeNames::resolve_remaps`] (a rule that matches none of them is an error there);
//! - `-p NAME:=VALUE` (value as YAML) and `--params-file FILE`: parameters, applied above the
//!   daemon's TOML file by [`super::params`];
//! - `--log-level [LOGGER:=]LEVEL`, `--enable-/--disable-rosout-logs`,
//!   `--enable-/--disable-stdout-logs`, `--disable-external-lib-logs`: logging.
//!
//! What cannot be honoured (`-e`/`--enclave`: no DDS security here; `--log-config-file`,
//! `--log-file-name` and `--enable-external-lib-logs`: no log files are written) is an error
//! naming the argument. A `NODE:` prefix limits a rule to that node; a prefix naming another
//! node is an error, since this process has one node. Arguments outside a
//! `--ros-args ... [--]` section are not ours and are skipped.

use std::path::PathBuf;

/// A malformed or unsupported `--ros-args` section: which argument and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--ros-args: {}{arg:?}: {reason}", position(*.index))]
pub struct RosArgsError {
    /// Where a malformed argument stands, counted from the first `--ros-args` (its first
    /// argument is 1, as a user counts them); `None` for a well-formed rule refused later (a
    /// remap or name rule this node cannot honour), which the message names by its text.
    pub index: Option<usize>,
    pub arg: String,
    pub reason: String,
}

fn position(index: Option<usize>) -> String {
    index.map_or_else(String::new, |i| format!("argument {i} after --ros-args, "))
}

/// One `-r FROM:=TO` rule for a topic or service, as given (not yet resolved).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Remap {
    /// The `NODE:` prefix, if any.
    pub node: Option<String>,
    pub from: String,
    pub to: String,
    /// The rule as written, for messages.
    pub rule: String,
}

/// One `-p [NODE:]NAME:=VALUE`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamArg {
    pub node: Option<String>,
    pub name: String,
    /// The value as written (YAML).
    pub value: String,
}

/// A log level as rcl names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum LogLevel {
    Debug,
    Info,
    Warn,
    Error,
    Fatal,
}

impl LogLevel {
    pub fn parse(s: &str) -> Option<LogLevel> {
        Some(match s.to_ascii_lowercase().as_str() {
            "debug" => LogLevel::Debug,
            "info" => LogLevel::Info,
            "warn" | "warning" => LogLevel::Warn,
            "error" => LogLevel::Error,
            "fatal" => LogLevel::Fatal,
            _ => return None,
        })
    }

    /// The `tracing` filter level (tracing has no "fatal": it is an error).
    pub fn tracing(self) -> &'static str {
        match self {
            LogLevel::Debug => "debug",
            LogLevel::Info => "info",
            LogLevel::Warn => "warn",
            LogLevel::Error | LogLevel::Fatal => "error",
        }
    }
}

/// What the `--ros-args` sections of a command line say.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RosArgs {
    /// `-r __node:=NAME`.
    pub node: Option<String>,
    /// `-r __ns:=/NAMESPACE`, normalised to an absolute name without a trailing slash.
    pub namespace: Option<String>,
    /// `--log-level LEVEL` (or `LOGGER:=LEVEL` for the node's own logger), the last one given.
    pub log_level: Option<LogLevel>,
    /// `--log-level LOGGER:=LEVEL` rules, checked against the node's logger name later.
    pub logger_levels: Vec<(String, LogLevel)>,
    /// `--params-file FILE`, in order.
    pub params_files: Vec<PathBuf>,
    /// `-p NAME:=VALUE`, in order.
    pub params: Vec<ParamArg>,
    /// `-r FROM:=TO` for topics and services, in order.
    pub remaps: Vec<Remap>,
    /// `--enable-/--disable-rosout-logs` (default: enabled).
    pub rosout: Option<bool>,
    /// `--enable-/--disable-stdout-logs` (default: enabled).
    pub stdout: Option<bool>,
    /// `NODE:` prefixes of `__node`/`__ns` rules: each must name this node.
    pub name_rule_nodes: Vec<String>,
}

impl RosArgs {
    /// Parses every `--ros-args` section of `args` (a whole command line or its tail). A section
    /// ends at `--` or at the end; a later `--ros-args` opens another one.
    pub fn parse(args: &[String]) -> Result<RosArgs, RosArgsError> {
        let mut out = RosArgs::default();
        let mut inside = false;
        let mut i = 0;
        // Positions in errors count from here (nothing is malformed before it).
        let first = args.iter().position(|a| a == "--ros-args").unwrap_or(0);
        while i < args.len() {
            let arg = args[i].as_str();
            if arg == "--ros-args" {
                inside = true;
                i += 1;
                continue;
            }
            if !inside {
                i += 1;
                continue;
            }
            if arg == "--" {
                inside = false;
                i += 1;
                continue;
            }
            let err = |index: usize, reason: String| RosArgsError {
                index: Some(index - first),
                arg: args[index].clone(),
                reason,
            };
            let value = |i: usize| -> Result<&str, RosArgsError> {
                match args.get(i + 1).map(String::as_str) {
                    Some(v) if v != "--" && v != "--ros-args" => Ok(v),
                    _ => Err(err(i, "missing value".into())),
                }
            };
            match arg {
                "-r" | "--remap" => {
                    let v = value(i)?;
                    out.remap(v).map_err(|reason| err(i + 1, reason))?;
                    i += 2;
                }
                "-p" | "--param" => {
                    let v = value(i)?;
                    let (name, val) = v
                        .split_once(":=")
                        .ok_or_else(|| err(i + 1, "expected NAME:=VALUE".into()))?;
                    let (node, name) = split_node(name);
                    if name.is_empty() {
                        return Err(err(i + 1, "empty parameter name".into()));
                    }
                    out.params.push(ParamArg {
                        node,
                        name: name.into(),
                        value: val.into(),
                    });
                    i += 2;
                }
                "--params-file" => {
                    out.params_files.push(value(i)?.into());
                    i += 2;
                }
                "--log-level" => {
                    let v = value(i)?;
                    let bad = |l: &str| {
                        err(
                            i + 1,
                            format!(
                                "unknown log level {l:?} (expected debug, info, warn, error or fatal)"
                            ),
                        )
                    };
                    match v.split_once(":=") {
                        Some((logger, level)) => {
                            let l = LogLevel::parse(level).ok_or_else(|| bad(level))?;
                            out.logger_levels.push((logger.into(), l));
                        }
                        None => out.log_level = Some(LogLevel::parse(v).ok_or_else(|| bad(v))?),
                    }
                    i += 2;
                }
                "--enable-rosout-logs" | "--disable-rosout-logs" => {
                    out.rosout = Some(arg.starts_with("--enable"));
                    i += 1;
                }
                "--enable-stdout-logs" | "--disable-stdout-logs" => {
                    out.stdout = Some(arg.starts_with("--enable"));
                    i += 1;
                }
                // No log file is written, so disabling it is what already happens.
                "--disable-external-lib-logs" => i += 1,
                "--enable-external-lib-logs" | "--log-config-file" | "--log-file-name" => {
                    return Err(err(
                        i,
                        "not supported: gelstereo logs to stderr (journald under systemd) and \
                         /rosout, and writes no log file"
                            .into(),
                    ))
                }
                "-e" | "--enclave" => {
                    return Err(err(
                        i,
                        "not supported: this node runs without DDS security (SROS2)".into(),
                    ))
                }
                _ => return Err(err(i, "unknown ROS argument".into())),
            }
        }
        Ok(out)
    }

    /// One `-r [NODE:]FROM:=TO` rule.
    fn remap(&mut self, rule: &str) -> Result<(), String> {
        let (from, to) = rule
            .split_once(":=")
            .ok_or_else(|| "expected FROM:=TO".to_string())?;
        let (node, from) = split_node(from);
        match from {
            "__node" | "__name" => {
                check_token(to).map_err(|e| format!("node name {to:?}: {e}"))?;
                self.name_rule_nodes.extend(node);
                self.node = Some(to.into());
            }
            "__ns" => {
                self.name_rule_nodes.extend(node);
                self.namespace = Some(normalise_namespace(to)?)
            }
            _ if from.starts_with("__") => {
                return Err(format!(
                    "{from}: not a remap rule this node knows (__node, __ns)"
                ))
            }
            _ => {
                if from.is_empty() || to.is_empty() {
                    return Err("expected FROM:=TO with both names".into());
                }
                self.remaps.push(Remap {
                    node,
                    from: from.into(),
                    to: to.into(),
                    rule: rule.into(),
                })
            }
        }
        Ok(())
    }
}

/// `node:rest` to (Some(node), rest); a name without a node prefix (or starting with `~`/`/`
/// before any `:`) is returned whole.
fn split_node(s: &str) -> (Option<String>, &str) {
    match s.split_once(':') {
        Some((node, rest)) if !node.is_empty() && !node.contains(['/', '~']) => {
            (Some(node.to_string()), rest)
        }
        _ => (None, s),
    }
}

/// A ROS name token: a letter or underscore, then letters, digits and single underscores.
pub fn check_token(t: &str) -> Result<(), String> {
    let mut chars = t.chars();
    match chars.next() {
        None => return Err("empty".into()),
        Some(c) if !(c.is_ascii_alphabetic() || c == '_') => {
            return Err(format!("must start with a letter or '_', not {c:?}"))
        }
        _ => {}
    }
    if let Some(c) = chars.find(|c| !(c.is_ascii_alphanumeric() || *c == '_')) {
        return Err(format!(
            "{c:?} is not allowed (letters, digits and '_' only)"
        ));
    }
    if t.contains("__") {
        return Err("'__' is not allowed".into());
    }
    Ok(())
}

/// A namespace made absolute, without a trailing slash (`"/"` for the root), every token checked.
pub fn normalise_namespace(ns: &str) -> Result<String, String> {
    let trimmed = ns.trim_matches('/');
    if trimmed.is_empty() {
        return Ok("/".into());
    }
    for tok in trimmed.split('/') {
        check_token(tok).map_err(|e| format!("namespace {ns:?}: token {tok:?}: {e}"))?;
    }
    Ok(format!("/{trimmed}"))
}

/// The resolved names of the node: configuration overridden by `--ros-args`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NodeNames {
    pub node: String,
    /// Absolute, no trailing slash (`/` for the root).
    pub namespace: String,
}

impl NodeNames {
    pub fn resolve(cfg: &super::RosConfig, args: &RosArgs) -> Result<NodeNames, super::RosError> {
        let bad = |key: &str, reason: String| super::RosError::Config {
            key: key.into(),
            reason,
        };
        for n in &args.name_rule_nodes {
            if *n != cfg.node {
                return Err(super::RosError::Args(RosArgsError {
                    index: None,
                    arg: format!("{n}:__node / {n}:__ns"),
                    reason: format!(
                        "the rule is for node {n:?}, and this process's node is {:?}",
                        cfg.node
                    ),
                }));
            }
        }
        let node = args.node.clone().unwrap_or_else(|| cfg.node.clone());
        check_token(&node).map_err(|reason| bad("ros.node", reason))?;
        let namespace = match &args.namespace {
            Some(ns) => ns.clone(),
            None => normalise_namespace(&cfg.namespace).map_err(|r| bad("ros.namespace", r))?,
        };
        Ok(NodeNames { node, namespace })
    }

    /// The node's private namespace, where `~/name` lives.
    pub fn private(&self) -> String {
        if self.namespace == "/" {
            format!("/{}", self.node)
        } else {
            format!("{}/{}", self.namespace, self.node)
        }
    }

    /// The fully qualified name of `~/name`.
    pub fn private_name(&self, name: &str) -> String {
        format!("{}/{name}", self.private())
    }

    /// The fully qualified node name (`/ns/node`).
    pub fn fully_qualified(&self) -> String {
        self.private()
    }

    /// rcl's logger name of the node: namespace tokens and node joined by dots (`hand.thumb`).
    pub fn logger_name(&self) -> String {
        self.tokens().join(".")
    }

    /// The prefix of the default tf frame ids: namespace tokens and node joined by `_`
    /// (`gelstereo` for the default node, `hand_thumb` for `/hand/thumb`), so that two sensors
    /// never share a frame.
    pub fn frame_prefix(&self) -> String {
        self.tokens().join("_")
    }

    fn tokens(&self) -> Vec<&str> {
        self.namespace
            .split('/')
            .filter(|t| !t.is_empty())
            .chain(std::iter::once(self.node.as_str()))
            .collect()
    }

    /// A topic or service name as rcl expands it: absolute as is, `~` and `~/x` in the
    /// private namespace, anything else relative to the node's namespace.
    pub fn expand(&self, name: &str) -> String {
        if name.starts_with('/') {
            name.trim_end_matches('/').to_string()
        } else if name == "~" {
            self.private()
        } else if let Some(rest) = name.strip_prefix("~/") {
            self.private_name(rest)
        } else if self.namespace == "/" {
            format!("/{name}")
        } else {
            format!("{}/{name}", self.namespace)
        }
    }

    /// The final names of this node's topics and services (`names`, as the node declares them:
    /// `~/markers`, `/diagnostics`) after the `-r FROM:=TO` rules of `args`: the first rule
    /// whose FROM expands to a name's expansion renames it, as in rcl; in addition a relative
    /// FROM also matches the private name of that spelling (`markers` is `~/markers`), since
    /// this node's topics are private. A rule that renames none of them, or is meant for
    /// another node, is an error naming it.
    pub fn resolve_remaps(
        &self,
        args: &RosArgs,
        names: &[&str],
    ) -> Result<Vec<String>, RosArgsError> {
        let full: Vec<String> = names.iter().map(|n| self.expand(n)).collect();
        let mut out = full.clone();
        let mut renamed = vec![false; names.len()];
        for r in &args.remaps {
            let refuse = |reason: String| RosArgsError {
                index: None,
                arg: format!("-r {}", r.rule),
                reason,
            };
            if let Some(n) = &r.node {
                if *n != self.node {
                    return Err(refuse(format!(
                        "the rule is for node {n:?}, and this process's node is {:?}",
                        self.node
                    )));
                }
            }
            let from = self.expand(&r.from);
            let private_from =
                (!r.from.starts_with(['/', '~'])).then(|| self.private_name(&r.from));
            let to = self.expand(&r.to);
            crate::ros::args::check_name(&to).map_err(|e| refuse(format!("{to:?}: {e}")))?;
            let mut matched = false;
            for (k, f) in full.iter().enumerate() {
                if *f == from || private_from.as_deref() == Some(f.as_str()) {
                    matched = true;
                    if !renamed[k] {
                        out[k] = to.clone();
                        renamed[k] = true;
                    }
                }
            }
            if !matched {
                return Err(refuse(format!(
                    "no topic or service of this node is named {:?} (its names: {})",
                    r.from,
                    full.join(", ")
                )));
            }
        }
        Ok(out)
    }
}

/// The node's topics and services, fully qualified, after the `-r FROM:=TO` rules
/// ([`NodeNames::topics`]); the MCAP recorder records under the same names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Topics {
    pub markers: String,
    pub diagnostics: String,
    pub tf_static: String,
    pub left_image: String,
    pub left_info: String,
    pub right_image: String,
    pub right_info: String,
    pub markers_image: String,
    pub recalibrate: String,
    pub reset_reference: String,
}

impl Topics {
    /// The names as the node declares them, before remapping, in the order of the fields.
    pub const DECLARED: [&'static str; 10] = [
        "~/markers",
        "/diagnostics",
        "/tf_static",
        "~/left/image_raw",
        "~/left/camera_info",
        "~/right/image_raw",
        "~/right/camera_info",
        "~/markers/image",
        "~/recalibrate",
        "~/reset_reference",
    ];
}

impl NodeNames {
    /// This node's [`Topics`] under the remaps of `args` (an error names a rule that renames
    /// nothing, [`NodeNames::resolve_remaps`]).
    pub fn topics(&self, args: &RosArgs) -> Result<Topics, RosArgsError> {
        let [markers, diagnostics, tf_static, left_image, left_info, right_image, right_info, markers_image, recalibrate, reset_reference] =
            <[String; 10]>::try_from(self.resolve_remaps(args, &Topics::DECLARED)?)
                .unwrap_or_else(|_| unreachable!("one name per declared name"));
        Ok(Topics {
            markers,
            diagnostics,
            tf_static,
            left_image,
            left_info,
            right_image,
            right_info,
            markers_image,
            recalibrate,
            reset_reference,
        })
    }
}

/// A fully qualified topic or service name: `/` then tokens separated by single `/`.
pub fn check_name(name: &str) -> Result<(), String> {
    let rest = name
        .strip_prefix('/')
        .ok_or_else(|| "not an absolute name".to_string())?;
    if rest.is_empty() {
        return Err("empty name".into());
    }
    for tok in rest.split('/') {
        if tok.is_empty() {
            return Err("empty token ('//')".into());
        }
        if let Some(c) = tok
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '_'))
        {
            return Err(format!(
                "{c:?} is not allowed (letters, digits, '_' and '/')"
            ));
        }
        if tok.starts_with(|c: char| c.is_ascii_digit()) {
            return Err(format!("token {tok:?} starts with a digit"));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(s: &str) -> Vec<String> {
        s.split_whitespace().map(String::from).collect()
    }

    #[test]
    fn launch_style_remaps_override_node_and_namespace() {
        let a = RosArgs::parse(&args(
            "gelstereo run --config x.toml --ros-args -r __node:=left_tip -r __ns:=/hand/index --params-file /tmp/p.yaml",
        ))
        .unwrap();
        assert_eq!(a.node.as_deref(), Some("left_tip"));
        assert_eq!(a.namespace.as_deref(), Some("/hand/index"));
        assert_eq!(a.params_files, [PathBuf::from("/tmp/p.yaml")]);
    }

    #[test]
    fn long_forms_node_prefix_and_relative_namespace() {
        let a = RosArgs::parse(&args(
            "--ros-args --remap gelstereo:__name:=tip --remap __ns:=hand/ --log-level debug -p rate:=30 --enable-rosout-logs",
        ))
        .unwrap();
        assert_eq!(a.node.as_deref(), Some("tip"));
        assert_eq!(a.namespace.as_deref(), Some("/hand"));
        assert_eq!(a.log_level, Some(LogLevel::Debug));
        assert_eq!(a.name_rule_nodes, ["gelstereo"]);
        assert_eq!(
            a.params,
            [ParamArg {
                node: None,
                name: "rate".into(),
                value: "30".into()
            }]
        );
        assert_eq!(a.rosout, Some(true));
    }

    #[test]
    fn sections_end_at_double_dash_and_reopen() {
        // After `--` the arguments are the program's again: `-r` there is not a remap.
        let a = RosArgs::parse(&args(
            "--ros-args -r __ns:=/a -- -r __node:=nope --ros-args -r __node:=yes",
        ))
        .unwrap();
        assert_eq!(a.namespace.as_deref(), Some("/a"));
        assert_eq!(a.node.as_deref(), Some("yes"));
        assert_eq!(
            RosArgs::parse(&args("run -r __node:=x")).unwrap(),
            RosArgs::default()
        );
    }

    #[test]
    fn topic_remaps_resolve_against_the_node_names() {
        let a = RosArgs::parse(&args(
            "--ros-args -r __ns:=/hand -r __node:=thumb -r markers:=/hand/thumb/points \
             -r /diagnostics:=/diag -r thumb:~/recalibrate:=recal",
        ))
        .unwrap();
        let cfg = crate::ros::RosConfig::default();
        let n = NodeNames::resolve(&cfg, &a).unwrap();
        let names = ["~/markers", "/diagnostics", "~/recalibrate", "/tf_static"];
        assert_eq!(
            n.resolve_remaps(&a, &names).unwrap(),
            ["/hand/thumb/points", "/diag", "/hand/recal", "/tf_static"]
        );
        // A rule that renames nothing, or is for another node, is refused by name.
        let a = RosArgs::parse(&args("--ros-args -r markerz:=/x")).unwrap();
        let e = n.resolve_remaps(&a, &names).unwrap_err();
        assert!(
            e.to_string().contains("markerz") && e.reason.contains("no topic"),
            "{e}"
        );
        let a = RosArgs::parse(&args("--ros-args -r other:markers:=/x")).unwrap();
        assert!(n
            .resolve_remaps(&a, &names)
            .unwrap_err()
            .reason
            .contains("other"));
        let a = RosArgs::parse(&args("--ros-args -r markers:=/bad//name")).unwrap();
        assert!(n.resolve_remaps(&a, &names).is_err());
        assert_eq!(
            (n.logger_name(), n.frame_prefix()),
            ("hand.thumb".into(), "hand_thumb".into())
        );
        let root = RosArgs::parse(&args("--ros-args -r __ns:=/")).unwrap();
        assert_eq!(root.namespace.as_deref(), Some("/"));
        assert_eq!(
            NodeNames::resolve(&cfg, &root).unwrap().frame_prefix(),
            "gelstereo"
        );
    }

    #[test]
    fn unsupported_arguments_are_refused_by_name() {
        for a in [
            "-e /enclave",
            "--log-config-file x.conf",
            "--enable-external-lib-logs",
        ] {
            let e = RosArgs::parse(&args(&format!("--ros-args {a}"))).unwrap_err();
            assert!(e.reason.contains("not supported"), "{a}: {e}");
        }
        let e = RosArgs::parse(&args("--ros-args --log-level loud")).unwrap_err();
        assert!(e.reason.contains("loud"), "{e}");
        let a = RosArgs::parse(&args("--ros-args --log-level warn --disable-stdout-logs")).unwrap();
        assert_eq!((a.log_level, a.stdout), (Some(LogLevel::Warn), Some(false)));
        let e = RosArgs::parse(&args("--ros-args -r __frob:=x")).unwrap_err();
        assert!(e.reason.contains("__frob"), "{e}");
    }

    #[test]
    fn malformed_arguments_name_the_argument_and_reason() {
        let e = RosArgs::parse(&args("x --ros-args -r")).unwrap_err();
        assert_eq!((e.index, e.reason.as_str()), (Some(1), "missing value"));
        assert!(
            e.to_string()
                .starts_with("--ros-args: argument 1 after --ros-args, \"-r\""),
            "{e}"
        );
        let e = RosArgs::parse(&args("--ros-args -r __ns")).unwrap_err();
        assert_eq!(e.index, Some(2));
        assert!(e.reason.contains("FROM:=TO"), "{e}");
        let e = RosArgs::parse(&args("--ros-args -r __node:=9lives")).unwrap_err();
        assert!(e.to_string().contains("node name"), "{e}");
        let e = RosArgs::parse(&args("--ros-args -r __ns:=/a//b")).unwrap_err();
        assert!(e.reason.contains("namespace"), "{e}");
        let e = RosArgs::parse(&args("--ros-args --frobnicate")).unwrap_err();
        assert!(e.reason.contains("unknown"), "{e}");
        let e = RosArgs::parse(&args("--ros-args --log-level --")).unwrap_err();
        assert_eq!(e.reason, "missing value");
        assert!(RosArgs::parse(&args("--ros-args -p novalue")).is_err());
    }
}
