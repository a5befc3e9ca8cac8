//! Sensor configurations the tests change: the built-in Tip with other cameras.
#![allow(dead_code)]

use std::path::Path;

/// `config/tip.toml` with its inline `[cameras.*]` tables replaced by `cameras` (an import table).
pub fn tip_toml_with(cameras: &str) -> String {
    let tip =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/tip.toml"))
            .unwrap();
    let mut out = String::new();
    let (mut skipping, mut inserted) = (false, false);
    for line in tip.lines() {
        let header = line.trim_start().starts_with('[');
        if header {
            skipping = line.trim_start().starts_with("[cameras");
            if skipping && !inserted {
                out.push_str(cameras);
                out.push('\n');
                inserted = true;
            }
        }
        if !skipping {
            out.push_str(line);
            out.push('\n');
        }
    }
    assert!(inserted, "config/tip.toml has no [cameras.*] tables");
    out
}
