//! Hand-written SVG plots (no plotting dependency): box plots of error by group and method on a
//! logarithmic axis (errors of TTM and of a calibrated model differ a hundredfold), and pictures
//! of the reconstructed points coloured by their error.

use std::fmt::Write;

/// A qualitative palette for methods (colour-blind friendly, Okabe-Ito).
pub const PALETTE: [&str; 8] = [
    "#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442", "#000000",
];

/// The colour of the `k`-th method: the palette, then colours of their own (golden-angle hues at
/// three lightnesses), so that a full evaluation (TTM, CPAM, three UMMRs, two MBSCs, the oracle
/// and any `--calibration`) never gives two methods the same colour.
pub fn method_colour(k: usize) -> String {
    if let Some(c) = PALETTE.get(k) {
        return c.to_string();
    }
    let j = k - PALETTE.len();
    // Offset from the palette's hues (~200 deg is its blue) so the first extras stand apart.
    let hue = (20.0 + 137.508 * j as f64) % 360.0;
    let light = [0.45, 0.30, 0.60][j % 3];
    let (r, g, b) = hsl_to_rgb(hue, 0.70, light);
    format!("#{r:02X}{g:02X}{b:02X}")
}

fn hsl_to_rgb(h: f64, s: f64, l: f64) -> (u8, u8, u8) {
    let c = (1.0 - (2.0 * l - 1.0).abs()) * s;
    let hp = h / 60.0;
    let x = c * (1.0 - (hp % 2.0 - 1.0).abs());
    let (r, g, b) = match hp as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = l - c / 2.0;
    let to = |v: f64| ((v + m) * 255.0).round().clamp(0.0, 255.0) as u8;
    (to(r), to(g), to(b))
}

/// Quantile of sorted data (linear interpolation).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let p = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (i, f) = (p.floor() as usize, p.fract());
    let j = (i + 1).min(sorted.len() - 1);
    sorted[i] * (1.0 - f) + sorted[j] * f
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// Log-scale axis from the data's range, snapped to powers of ten.
fn log_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| *v > 0.0 && v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (-3.0, 1.0);
    }
    (
        lo.log10().floor(),
        hi.log10().ceil().max(lo.log10().floor() + 1.0),
    )
}

/// Box plots: for each group (x axis), one box per series: the box spans the quartiles with the
/// median marked, whiskers reach the 5th and 95th percentiles, the dot is the mean.
/// `data[group][series]` holds that cell's errors (mm).
pub fn box_plot(
    title: &str,
    groups: &[String],
    series: &[String],
    data: &[Vec<Vec<f64>>],
) -> String {
    let (w, h) = (960.0, 460.0);
    let (left, right, top, bottom) = (70.0, 170.0, 40.0, 60.0);
    let pw = w - left - right;
    let ph = h - top - bottom;
    let (e0, e1) = log_range(data.iter().flatten().flatten().copied());
    let y = |v: f64| top + ph * (1.0 - (v.max(1e-12).log10() - e0) / (e1 - e0));
    let mut s = String::new();
    let _ = write!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" \
         font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" \
         fill=\"white\"/>\n<text x=\"{}\" y=\"22\" font-size=\"15\" text-anchor=\"middle\">{}</text>\n",
        left + pw / 2.0,
        esc(title)
    );
    // Axis with a line per decade.
    for e in (e0 as i32)..=(e1 as i32) {
        let v = 10f64.powi(e);
        let yy = y(v);
        let _ = writeln!(
            s,
            "<line x1=\"{left}\" x2=\"{}\" y1=\"{yy:.1}\" y2=\"{yy:.1}\" stroke=\"#ddd\"/>\
             <text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>",
            left + pw,
            left - 6.0,
            yy + 4.0,
            if e >= 0 {
                format!("{v:.0}")
            } else {
                format!("{v:.*}", (-e) as usize)
            }
        );
    }
    let _ = writeln!(
        s,
        "<text transform=\"translate(18 {:.1}) rotate(-90)\" text-anchor=\"middle\">error (mm, log scale)</text>",
        top + ph / 2.0
    );
    let gw = pw / groups.len().max(1) as f64;
    let bw = (gw * 0.8 / series.len().max(1) as f64).min(28.0);
    for (g, label) in groups.iter().enumerate() {
        let gx = left + gw * g as f64 + gw / 2.0;
        let _ = writeln!(
            s,
            "<text x=\"{gx:.1}\" y=\"{}\" text-anchor=\"middle\">{}</text>",
            top + ph + 18.0,
            esc(label)
        );
        for (k, _) in series.iter().enumerate() {
            let Some(cell) = data.get(g).and_then(|d| d.get(k)) else {
                continue;
            };
            if cell.is_empty() {
                continue;
            }
            let mut v = cell.clone();
            v.sort_by(f64::total_cmp);
            let x = gx - bw * series.len() as f64 / 2.0 + bw * (k as f64 + 0.5);
            let c = method_colour(k);
            let (q05, q25, q50, q75, q95) = (
                quantile(&v, 0.05),
                quantile(&v, 0.25),
                quantile(&v, 0.5),
                quantile(&v, 0.75),
                quantile(&v, 0.95),
            );
            let m = v.iter().sum::<f64>() / v.len() as f64;
            let half = bw * 0.4;
            let _ = writeln!(
                s,
                "<line x1=\"{x:.1}\" x2=\"{x:.1}\" y1=\"{:.1}\" y2=\"{:.1}\" stroke=\"{c}\"/>\
                 <rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{c}\" \
                 fill-opacity=\"0.35\" stroke=\"{c}\"/>\
                 <line x1=\"{:.1}\" x2=\"{:.1}\" y1=\"{:.1}\" y2=\"{:.1}\" stroke=\"{c}\" stroke-width=\"2\"/>\
                 <circle cx=\"{x:.1}\" cy=\"{:.1}\" r=\"2.5\" fill=\"{c}\"/>",
                y(q05),
                y(q95),
                x - half,
                y(q75),
                2.0 * half,
                (y(q25) - y(q75)).max(0.5),
                x - half,
                x + half,
                y(q50),
                y(q50),
                y(m)
            );
        }
    }
    let _ = writeln!(
        s,
        "<rect x=\"{left}\" y=\"{top}\" width=\"{pw}\" height=\"{ph}\" fill=\"none\" stroke=\"#333\"/>"
    );
    for (k, name) in series.iter().enumerate() {
        let yy = top + 14.0 + 18.0 * k as f64;
        let _ = writeln!(
            s,
            "<rect x=\"{}\" y=\"{:.1}\" width=\"12\" height=\"12\" fill=\"{}\"/>\
             <text x=\"{}\" y=\"{:.1}\">{}</text>",
            left + pw + 14.0,
            yy - 10.0,
            method_colour(k),
            left + pw + 32.0,
            yy,
            esc(name)
        );
    }
    let _ = writeln!(
        s,
        "<text x=\"{}\" y=\"{}\" font-size=\"11\" fill=\"#555\">box: quartiles and median; \
         whiskers: 5th-95th percentile; dot: mean</text>\n</svg>",
        left,
        h - 12.0
    );
    s
}

/// A colour for t in [0, 1] on a perceptually ordered ramp (blue, teal, yellow, red).
pub fn ramp(t: f64) -> String {
    const STOPS: [(f64, [f64; 3]); 4] = [
        (0.0, [48.0, 18.0, 160.0]),
        (0.35, [33.0, 145.0, 140.0]),
        (0.7, [240.0, 220.0, 50.0]),
        (1.0, [200.0, 30.0, 30.0]),
    ];
    let t = t.clamp(0.0, 1.0);
    let k = STOPS.iter().rposition(|s| s.0 <= t).unwrap_or(0).min(2);
    let (a, b) = (STOPS[k], STOPS[k + 1]);
    let f = (t - a.0) / (b.0 - a.0);
    let c: Vec<u8> = (0..3)
        .map(|i| (a.1[i] + f * (b.1[i] - a.1[i])).round() as u8)
        .collect();
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

/// One panel per series of reconstructed points in a plane view (the caller picks the two
/// coordinates, mm; the second grows downwards), each point coloured by its error on one shared
/// logarithmic scale. `panels[k]` lists (horizontal, vertical, error) of series k.
pub fn error_picture(title: &str, names: &[String], panels: &[Vec<(f64, f64, f64)>]) -> String {
    let cols = names.len().clamp(1, 3);
    let rows = names.len().div_ceil(cols).max(1);
    let (pw, ph) = (300.0, 260.0);
    let (w, h) = (pw * cols as f64 + 90.0, ph * rows as f64 + 50.0);
    let (e0, e1) = log_range(panels.iter().flatten().map(|p| p.2));
    let t = |e: f64| (e.max(1e-12).log10() - e0) / (e1 - e0);
    let all: Vec<&(f64, f64, f64)> = panels.iter().flatten().collect();
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for p in &all {
        x0 = x0.min(p.0);
        x1 = x1.max(p.0);
        y0 = y0.min(p.1);
        y1 = y1.max(p.1);
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let span = (x1 - x0).max(y1 - y0).max(1e-6);
    let mut s = String::new();
    let _ = write!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" \
         font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" \
         fill=\"white\"/>\n<text x=\"{}\" y=\"22\" font-size=\"15\" text-anchor=\"middle\">{}</text>\n",
        w / 2.0 - 45.0,
        esc(title)
    );
    for (k, name) in names.iter().enumerate() {
        let (cx, cy) = ((k % cols) as f64 * pw + 10.0, (k / cols) as f64 * ph + 40.0);
        let inner = pw - 40.0;
        let _ = writeln!(
            s,
            "<rect x=\"{cx}\" y=\"{cy}\" width=\"{}\" height=\"{}\" fill=\"#fafafa\" stroke=\"#ccc\"/>\
             <text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{}</text>",
            pw - 20.0,
            ph - 20.0,
            cx + (pw - 20.0) / 2.0,
            cy + 16.0,
            esc(name)
        );
        for &(x, y, e) in panels.get(k).map_or(&[][..], |v| &v[..]) {
            let px = cx + 10.0 + (x - x0) / span * inner;
            let py = cy + 26.0 + (y - y0) / span * (ph - 60.0).min(inner);
            let _ = write!(
                s,
                "<circle cx=\"{px:.1}\" cy=\"{py:.1}\" r=\"3\" fill=\"{}\"/>",
                ramp(t(e))
            );
        }
        s.push('\n');
    }
    // Colour bar.
    let (bx, by, bh) = (w - 70.0, 50.0, h - 100.0);
    for i in 0..50 {
        let f = i as f64 / 49.0;
        let _ = write!(
            s,
            "<rect x=\"{bx}\" y=\"{:.1}\" width=\"14\" height=\"{:.1}\" fill=\"{}\"/>",
            by + bh * (1.0 - f) - bh / 50.0,
            bh / 50.0 + 0.5,
            ramp(f)
        );
    }
    for e in (e0 as i32)..=(e1 as i32) {
        let f = (e as f64 - e0) / (e1 - e0);
        let v = 10f64.powi(e);
        let _ = write!(
            s,
            "<text x=\"{}\" y=\"{:.1}\">{}</text>",
            bx + 18.0,
            by + bh * (1.0 - f) + 4.0,
            if e >= 0 {
                format!("{v:.0}")
            } else {
                format!("{v:.*}", (-e) as usize)
            }
        );
    }
    let _ = writeln!(
        s,
        "\n<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">error (mm)</text>\n</svg>",
        bx + 7.0,
        by - 10.0
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(quantile(&v, 0.5), 3.0);
        assert_eq!(quantile(&v, 0.25), 2.0);
        assert!((quantile(&v, 0.1) - 1.4).abs() < 1e-12);
    }

    #[test]
    fn plots_are_well_formed_svg() {
        let g = vec!["0.0".to_string(), "1.0".to_string()];
        let m = vec!["a".to_string(), "b<c".to_string()];
        let d = vec![
            vec![vec![0.01, 0.02, 0.03], vec![1.0, 2.0]],
            vec![vec![], vec![0.5]],
        ];
        let s = box_plot("t", &g, &m, &d);
        assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"));
        assert!(s.contains("b&lt;c") && s.matches("<rect").count() >= 4);
        let p = error_picture("p", &m, &[vec![(0.0, 0.0, 0.01)], vec![(1.0, 1.0, 1.0)]]);
        assert!(p.contains("<circle") && p.trim_end().ends_with("</svg>"));
        assert_eq!(ramp(0.0), "#3012a0");
    }
}
