//! Typed values read from a document's nodes, with the dotted key of each problem: numbers,
//! matrices (`rows`/`cols`/`data` mappings, nested or flat lists), image sizes, plumb_bob
//! coefficients, and the validated camera built from them.

use super::document::Node;
use crate::config::error::InvalidValue;
use crate::geometry::camera::{Camera, Distortion};
use crate::geometry::math::{Mat3, Real};

/// A list of numbers found under a key, with its declared shape when the file gives one.
pub(super) struct Array {
    /// `(rows, cols)` from `rows`/`cols` or from nested lists.
    pub(super) shape: Option<(usize, usize)>,
    pub(super) data: Vec<f64>,
    /// The key the numbers themselves are under (`K1.data` for a matrix mapping).
    pub(super) data_key: String,
}

pub(super) fn number(n: &Node, key: &str) -> Result<f64, InvalidValue> {
    match n {
        Node::Num(x) if x.is_finite() => Ok(*x),
        Node::Num(x) => Err(InvalidValue::new(
            key,
            format!("{x} is not a finite number"),
        )),
        // cv::FileStorage writes `.Nan` / `.Inf`, which YAML 1.2 reads as strings.
        Node::Str(s)
            if matches!(
                s.to_ascii_lowercase().as_str(),
                ".nan" | ".inf" | "-.inf" | "+.inf"
            ) =>
        {
            Err(InvalidValue::new(
                key,
                format!("{s} is not a finite number"),
            ))
        }
        other => Err(InvalidValue::new(
            key,
            format!("expected a number, found {}", other.describe()),
        )),
    }
}

pub(super) fn count(n: &Node, key: &str) -> Result<usize, InvalidValue> {
    match n {
        Node::Num(x) if *x >= 0.0 && x.fract() == 0.0 && *x < 1e9 => Ok(*x as usize),
        other => Err(InvalidValue::new(
            key,
            format!(
                "expected a non-negative whole number, found {}",
                other.describe()
            ),
        )),
    }
}

pub(super) fn numbers(node: &Node, key: &str) -> Result<Array, InvalidValue> {
    match node {
        Node::Map(_) => {
            let Some((dk, data)) = node.get(&["data"]) else {
                return Err(InvalidValue::new(
                    format!("{key}.data"),
                    "missing: expected a matrix with rows, cols and data, or a list of numbers",
                ));
            };
            let data_key = format!("{key}.{dk}");
            let inner = numbers(data, &data_key)?;
            let dim = |name: &str| -> Result<Option<usize>, InvalidValue> {
                node.get(&[name])
                    .map(|(k, v)| count(v, &format!("{key}.{k}")))
                    .transpose()
            };
            let (rows, cols) = (dim("rows")?, dim("cols")?);
            // Multi-channel OpenCV matrices ("3d") hold `channels` numbers per element.
            let channels = match node.get(&["dt"]) {
                Some((_, Node::Str(dt))) => dt
                    .chars()
                    .take_while(|c| c.is_ascii_digit())
                    .collect::<String>()
                    .parse::<usize>()
                    .unwrap_or(1)
                    .max(1),
                _ => 1,
            };
            let shape = match (rows, cols) {
                (Some(r), Some(c)) => Some((r, c * channels)),
                _ => inner.shape,
            };
            Ok(Array {
                shape,
                data: inner.data,
                data_key,
            })
        }
        Node::Seq(items)
            if items.iter().all(|i| matches!(i, Node::Seq(_))) && !items.is_empty() =>
        {
            let mut data = Vec::new();
            let mut cols = None;
            for (r, row) in items.iter().enumerate() {
                let Node::Seq(row) = row else { continue };
                if *cols.get_or_insert(row.len()) != row.len() {
                    return Err(InvalidValue::new(
                        format!("{key}[{r}]"),
                        format!(
                            "rows of different lengths ({} and {})",
                            cols.unwrap_or(0),
                            row.len()
                        ),
                    ));
                }
                for (c, x) in row.iter().enumerate() {
                    data.push(number(x, &format!("{key}[{r}][{c}]"))?);
                }
            }
            Ok(Array {
                shape: Some((items.len(), cols.unwrap_or(0))),
                data,
                data_key: key.to_string(),
            })
        }
        Node::Seq(items) => {
            let data = items
                .iter()
                .enumerate()
                .map(|(i, x)| number(x, &format!("{key}[{i}]")))
                .collect::<Result<Vec<_>, _>>()?;
            Ok(Array {
                shape: None,
                data,
                data_key: key.to_string(),
            })
        }
        other => Err(InvalidValue::new(
            key,
            format!(
                "expected a matrix (rows, cols, data) or a list of numbers, found {}",
                other.describe()
            ),
        )),
    }
}

/// A `rows x cols` matrix, row-major. Vectors (one row or one column) may be given either way.
pub(super) fn matrix(
    node: &Node,
    key: &str,
    rows: usize,
    cols: usize,
) -> Result<Vec<f64>, InvalidValue> {
    let a = numbers(node, key)?;
    let n = rows * cols;
    if a.data.len() != n {
        return Err(InvalidValue::new(
            &a.data_key,
            format!("expected {n} numbers, got {}", a.data.len()),
        ));
    }
    if let Some((r, c)) = a.shape {
        let vector = (rows == 1 || cols == 1) && (r == 1 || c == 1);
        if r * c != n {
            return Err(InvalidValue::new(
                key,
                format!("rows {r} x cols {c} do not match its {n} numbers"),
            ));
        }
        if (r, c) != (rows, cols) && !vector {
            return Err(InvalidValue::new(
                key,
                format!("expected a {rows} x {cols} matrix, got {r} x {c}"),
            ));
        }
    }
    Ok(a.data)
}

pub(super) fn mat3(d: &[f64]) -> Mat3 {
    Mat3::from_fn(|i, j| d[3 * i + j])
}

pub(super) fn dimension(n: &Node, key: &str) -> Result<u32, InvalidValue> {
    match n {
        Node::Num(x) if *x >= 1.0 && x.fract() == 0.0 && *x <= u32::MAX as f64 => Ok(*x as u32),
        other => Err(InvalidValue::new(
            key,
            format!(
                "expected a positive whole number of pixels, found {}",
                other.describe()
            ),
        )),
    }
}

/// `[width, height]` or `{width, height}`.
pub(super) fn size_pair(key: &str, n: &Node) -> Result<(u32, u32), InvalidValue> {
    match n {
        Node::Seq(v) if v.len() == 2 => Ok((
            dimension(&v[0], &format!("{key}[0]"))?,
            dimension(&v[1], &format!("{key}[1]"))?,
        )),
        Node::Map(_) => {
            let w = n
                .get(&["width", "w"])
                .ok_or_else(|| InvalidValue::new(format!("{key}.width"), "missing"))?;
            let h = n
                .get(&["height", "h"])
                .ok_or_else(|| InvalidValue::new(format!("{key}.height"), "missing"))?;
            Ok((
                dimension(w.1, &format!("{key}.{}", w.0))?,
                dimension(h.1, &format!("{key}.{}", h.0))?,
            ))
        }
        other => Err(InvalidValue::new(
            key,
            format!("expected [width, height], found {}", other.describe()),
        )),
    }
}

/// Builds and validates a camera from K (row-major), plumb_bob coefficients and a size.
pub(super) fn build_camera(
    k: &[f64],
    k_key: &str,
    distortion: Distortion,
    (width, height): (u32, u32),
    size_key: &str,
    problems: &mut Vec<InvalidValue>,
) -> Option<Camera> {
    let before = problems.len();
    let (fx, skew, cx, fy, cy) = (k[0], k[1], k[2], k[4], k[5]);
    if k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || (k[8] - 1.0).abs() > 1e-12 {
        problems.push(InvalidValue::new(
            k_key,
            format!(
                "not a camera matrix [fx 0 cx; 0 fy cy; 0 0 1]: got [{}, {}, {}; {}, {}, {}; {}, {}, {}]",
                k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8]
            ),
        ));
    }
    for (name, f) in [("fx", fx), ("fy", fy)] {
        if !positive(f) {
            problems.push(InvalidValue::new(
                k_key,
                format!("focal length {name} = {f} must be positive"),
            ));
        }
    }
    if skew.abs() > 1e-9 * fx.abs().max(1.0) {
        problems.push(InvalidValue::new(
            k_key,
            format!("skew K[0][1] = {skew} is not supported (cameras have square pixel axes)"),
        ));
    }
    if !(0.0..=width as Real).contains(&cx) {
        problems.push(InvalidValue::new(
            k_key,
            format!(
                "principal point cx = {cx} is outside the image width {width} (is `{size_key}` right?)"
            ),
        ));
    }
    if !(0.0..=height as Real).contains(&cy) {
        problems.push(InvalidValue::new(
            k_key,
            format!(
                "principal point cy = {cy} is outside the image height {height} (is `{size_key}` right?)"
            ),
        ));
    }
    (problems.len() == before).then_some(Camera {
        width,
        height,
        fx,
        fy,
        cx,
        cy,
        distortion,
    })
}

const EXTRA_COEFFS: [&str; 9] = ["k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y"];

/// plumb_bob coefficients from a list of 4 or 5, or a longer OpenCV list whose extras are zero.
pub(super) fn plumb_bob(
    d: &[f64],
    key: &str,
    lengths: &[usize],
    fix: &str,
) -> Result<Distortion, InvalidValue> {
    if !lengths.contains(&d.len()) {
        let mut list = lengths.iter().map(|n| n.to_string()).collect::<Vec<_>>();
        let last = list.pop().unwrap_or_default();
        let list = if list.is_empty() {
            last
        } else {
            format!("{} or {last}", list.join(", "))
        };
        return Err(InvalidValue::new(
            key,
            format!(
                "expected {list} coefficients (k1, k2, p1, p2[, k3[, k4, ...]]), got {}",
                d.len()
            ),
        ));
    }
    if let Some((i, v)) = d.iter().enumerate().skip(5).find(|(_, v)| **v != 0.0) {
        let name = EXTRA_COEFFS.get(i - 5).copied().unwrap_or("?");
        return Err(InvalidValue::new(
            key,
            format!(
                "coefficient {name} = {v} is not zero: only k1, k2, p1, p2, k3 are supported \
                 ({fix})"
            ),
        ));
    }
    Ok(Distortion::from_slice(d))
}

/// `x > 0`, false for NaN.
pub(super) fn positive(x: f64) -> bool {
    x > 0.0
}
