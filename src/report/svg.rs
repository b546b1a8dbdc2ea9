//! Hand-written SVG line plots: several series, axes with "nice" ticks and
//! labels, an optional shaded horizontal band and optional point markers.
//! Non-finite values break a line. Long series are reduced to the minimum
//! and maximum per pixel column so that peaks survive and files stay small.
//!
//! Layer: presentation (below `report::html` and `uncertainty::plot`'s
//! callers). Imports nothing of the crate: plain SVG drawing.

use std::fmt::Write;

/// Colours cycled through for series without their own.
const PALETTE: [&str; 6] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf"];

/// One line.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// CSS colour; `None` takes the next palette colour.
    pub color: Option<String>,
}

/// Shaded horizontal band `lo..hi` in data units (e.g. acceptable error).
#[derive(Debug, Clone, PartialEq)]
pub struct Shade {
    pub lo: f64,
    pub hi: f64,
    pub label: String,
}

/// A point marker with a tooltip.
#[derive(Debug, Clone, PartialEq)]
pub struct Marker {
    pub x: f64,
    pub y: f64,
    pub label: String,
}

/// A line plot; build with [`LinePlot::new`] and fill the public fields.
#[derive(Debug, Clone, PartialEq)]
pub struct LinePlot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Pixels.
    pub width: f64,
    pub height: f64,
    pub series: Vec<Series>,
    pub shade: Option<Shade>,
    pub markers: Vec<Marker>,
}

const LEFT: f64 = 64.0;
const RIGHT: f64 = 16.0;
const TOP: f64 = 30.0;
const BOTTOM: f64 = 46.0;

impl LinePlot {
    /// An empty 800 x 300 plot.
    pub fn new(title: &str, x_label: &str, y_label: &str) -> LinePlot {
        LinePlot {
            title: title.to_string(),
            x_label: x_label.to_string(),
            y_label: y_label.to_string(),
            width: 800.0,
            height: 300.0,
            series: Vec::new(),
            shade: None,
            markers: Vec::new(),
        }
    }

    /// Data ranges covering all series, the shade and markers (padded when
    /// flat; `(0, 1)` when there is no data).
    fn ranges(&self) -> ((f64, f64), (f64, f64)) {
        let mut xr = (f64::INFINITY, f64::NEG_INFINITY);
        let mut yr = xr;
        let points = self
            .series
            .iter()
            .flat_map(|s| s.x.iter().copied().zip(s.y.iter().copied()))
            .chain(self.markers.iter().map(|m| (m.x, m.y)));
        for (x, y) in points {
            if x.is_finite() && y.is_finite() {
                xr = (xr.0.min(x), xr.1.max(x));
                yr = (yr.0.min(y), yr.1.max(y));
            }
        }
        if let (Some(sh), true) = (&self.shade, xr.0.is_finite()) {
            for y in [sh.lo, sh.hi].into_iter().filter(|v| v.is_finite()) {
                yr = (yr.0.min(y), yr.1.max(y));
            }
        }
        let fix = |r: (f64, f64)| {
            if !r.0.is_finite() {
                (0.0, 1.0)
            } else if r.1 - r.0 <= 0.0 {
                (r.0 - 1.0, r.1 + 1.0)
            } else {
                r
            }
        };
        (fix(xr), fix(yr))
    }

    /// The SVG document.
    pub fn to_svg(&self) -> String {
        let (xr, yr) = self.ranges();
        let xt = nice_ticks(xr.0, xr.1, 8);
        let yt = nice_ticks(yr.0, yr.1, 6);
        // axes span the outer ticks so every tick is on the plot
        let x0 = xt.first().copied().unwrap_or(xr.0).min(xr.0);
        let x1 = xt.last().copied().unwrap_or(xr.1).max(xr.1);
        let y0 = yt.first().copied().unwrap_or(yr.0).min(yr.0);
        let y1 = yt.last().copied().unwrap_or(yr.1).max(yr.1);
        let map = Mapping {
            x0,
            x1,
            y0,
            y1,
            px0: LEFT,
            px1: self.width - RIGHT,
            py0: self.height - BOTTOM,
            py1: TOP,
        };
        let mut s = String::new();
        // writing into a String cannot fail
        let _ = write!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="11">"#,
            w = self.width,
            h = self.height
        );
        let _ = write!(
            s,
            r#"<rect x="0" y="0" width="{}" height="{}" fill="white"/>"#,
            self.width, self.height
        );
        if let Some(sh) = &self.shade {
            let (a, b) = (map.py(sh.hi.max(sh.lo)), map.py(sh.hi.min(sh.lo)));
            let _ = write!(
                s,
                r##"<rect class="shade" x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="#2ca02c" fill-opacity="0.15"><title>{}</title></rect>"##,
                map.px0,
                a,
                map.px1 - map.px0,
                b - a,
                escape(&sh.label)
            );
        }
        self.axes(&mut s, &map, &xt, &yt);
        let mut palette = PALETTE.iter().cycle();
        let mut legend = Vec::new();
        for series in &self.series {
            let color = match &series.color {
                Some(c) => c.clone(),
                None => palette.next().map_or("black", |c| c).to_string(),
            };
            let d = path_data(series, &map, (map.px1 - map.px0).max(1.0) as usize);
            let _ = write!(
                s,
                r#"<path class="series" d="{d}" fill="none" stroke="{}" stroke-width="1.2"><title>{}</title></path>"#,
                escape(&color),
                escape(&series.label)
            );
            legend.push((series.label.clone(), color));
        }
        for m in &self.markers {
            if m.x.is_finite() && m.y.is_finite() {
                let _ = write!(
                    s,
                    r#"<circle class="marker" cx="{:.1}" cy="{:.1}" r="3" fill="none" stroke="black"><title>{}</title></circle>"#,
                    map.px(m.x),
                    map.py(m.y),
                    escape(&m.label)
                );
            }
        }
        let mut lx = map.px0 + 8.0;
        for (label, color) in legend {
            let _ = write!(
                s,
                r#"<line x1="{lx:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{}" stroke-width="2"/><text x="{:.1}" y="{:.1}">{}</text>"#,
                lx + 16.0,
                escape(&color),
                lx + 20.0,
                TOP + 14.0,
                escape(&label),
                y = TOP + 10.0
            );
            lx += 28.0 + 6.5 * label.chars().count() as f64;
        }
        s.push_str("</svg>");
        s
    }

    fn axes(&self, s: &mut String, map: &Mapping, xt: &[f64], yt: &[f64]) {
        let _ = write!(
            s,
            r#"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="black"/>"#,
            map.px0,
            map.py1,
            map.px1 - map.px0,
            map.py0 - map.py1
        );
        let xs = tick_step(xt);
        let ys = tick_step(yt);
        for &t in xt {
            let x = map.px(t);
            let _ = write!(
                s,
                r##"<line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="#ddd"/><line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="black"/><text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
                map.py0,
                map.py1,
                map.py0,
                map.py0 + 5.0,
                map.py0 + 17.0,
                tick_label(t, xs)
            );
        }
        for &t in yt {
            let y = map.py(t);
            let _ = write!(
                s,
                r##"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#ddd"/><line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="black"/><text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
                map.px0,
                map.px1,
                map.px0 - 5.0,
                map.px0,
                map.px0 - 8.0,
                y + 4.0,
                tick_label(t, ys)
            );
        }
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="13">{}</text>"#,
            0.5 * (map.px0 + map.px1),
            TOP - 10.0,
            escape(&self.title)
        );
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            0.5 * (map.px0 + map.px1),
            self.height - 8.0,
            escape(&self.x_label)
        );
        let cy = 0.5 * (map.py0 + map.py1);
        let _ = write!(
            s,
            r#"<text x="14" y="{cy:.1}" text-anchor="middle" transform="rotate(-90 14 {cy:.1})">{}</text>"#,
            escape(&self.y_label)
        );
    }
}

/// Data-to-pixel mapping (y grows downwards in pixels).
struct Mapping {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    px0: f64,
    px1: f64,
    py0: f64,
    py1: f64,
}

impl Mapping {
    fn px(&self, x: f64) -> f64 {
        self.px0 + (x - self.x0) / (self.x1 - self.x0) * (self.px1 - self.px0)
    }
    fn py(&self, y: f64) -> f64 {
        self.py0 + (y - self.y0) / (self.y1 - self.y0) * (self.py1 - self.py0)
    }
}

/// Path data of one series; a non-finite point starts a new sub-path. With
/// more than four points per pixel column, each column keeps its first,
/// lowest, highest and last point in order.
fn path_data(series: &Series, map: &Mapping, columns: usize) -> String {
    let pts: Vec<(f64, f64)> = series.x.iter().zip(&series.y).map(|(x, y)| (*x, *y)).collect();
    let reduce = pts.len() > 4 * columns;
    let mut d = String::new();
    let mut pen_down = false;
    let emit = |d: &mut String, p: (f64, f64), pen_down: &mut bool| {
        let cmd = if *pen_down { 'L' } else { 'M' };
        let _ = write!(d, "{cmd}{:.1},{:.1}", map.px(p.0), map.py(p.1));
        *pen_down = true;
    };
    let mut i = 0;
    while i < pts.len() {
        let p = pts[i];
        if !(p.0.is_finite() && p.1.is_finite()) {
            pen_down = false;
            i += 1;
            continue;
        }
        if !reduce {
            emit(&mut d, p, &mut pen_down);
            i += 1;
            continue;
        }
        // one pixel column of finite points
        let col = map.px(p.0).floor();
        let mut j = i;
        while j < pts.len() && pts[j].0.is_finite() && pts[j].1.is_finite() && map.px(pts[j].0).floor() == col {
            j += 1;
        }
        let run = &pts[i..j];
        let lo = run
            .iter()
            .enumerate()
            .min_by(|a, b| a.1 .1.total_cmp(&b.1 .1))
            .map_or(0, |(k, _)| k);
        let hi = run
            .iter()
            .enumerate()
            .max_by(|a, b| a.1 .1.total_cmp(&b.1 .1))
            .map_or(0, |(k, _)| k);
        let mut keep = vec![0, lo, hi, run.len() - 1];
        keep.sort_unstable();
        keep.dedup();
        for k in keep {
            emit(&mut d, run[k], &mut pen_down);
        }
        i = j;
    }
    d
}

/// About `target` ticks at 1, 2 or 5 times a power of ten, inside `lo..hi`
/// widened to the enclosing ticks.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo || target == 0 {
        return Vec::new();
    }
    let raw = (hi - lo) / target as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).floor() as i64;
    let last = (hi / step).ceil() as i64;
    (first..=last)
        .map(|k| {
            let v = k as f64 * step;
            // avoid "-0" and 0.30000000000000004 in labels
            if v.abs() < 1e-12 * step {
                0.0
            } else {
                v
            }
        })
        .collect()
}

fn tick_step(ticks: &[f64]) -> f64 {
    if ticks.len() > 1 {
        ticks[1] - ticks[0]
    } else {
        1.0
    }
}

/// A tick value with as many decimals as its step needs.
fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil().max(0.0) as usize
    };
    format!("{v:.decimals$}")
}

/// Escapes text for XML content and attributes.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '&' => out.push_str("&amp;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            _ => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice() {
        assert_eq!(nice_ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert_eq!(nice_ticks(-3.2, 4.9, 5), vec![-4.0, -2.0, 0.0, 2.0, 4.0, 6.0]);
        assert_eq!(nice_ticks(-3.2, 4.9, 4), vec![-5.0, 0.0, 5.0]);
        let t = nice_ticks(8000.0, 10000.0, 8);
        assert_eq!((t[0], t[1], *t.last().unwrap()), (8000.0, 8500.0, 10000.0));
        let small = nice_ticks(0.0, 0.3, 3);
        assert_eq!(small.len(), 4);
        assert_eq!(tick_label(small[3], small[1] - small[0]), "0.3");
        assert!(nice_ticks(1.0, 1.0, 5).is_empty());
        assert_eq!(tick_label(-0.5, 0.5), "-0.5");
    }

    #[test]
    fn points_land_where_the_axes_say() {
        let mut p = LinePlot::new("t", "x [m]", "y <mm>");
        p.width = 264.0; // plot area 64..248
        p.height = 176.0; // plot area 30..130
        p.series.push(Series {
            label: "a&b".into(),
            x: vec![0.0, 5.0, f64::NAN, 8.0, 10.0],
            y: vec![0.0, 10.0, 1.0, 2.0, 5.0],
            color: None,
        });
        p.markers.push(Marker {
            x: 5.0,
            y: 10.0,
            label: "peak".into(),
        });
        p.shade = Some(Shade {
            lo: -2.0,
            hi: 2.0,
            label: "acceptable".into(),
        });
        let svg = p.to_svg();
        // y range -2..10 -> ticks -2..10 step 2; x ticks 0..10
        // (5, 10) -> px 64 + 0.5 * 184 = 156, py 30
        assert!(svg.contains("M64.0,113.3L156.0,30.0M211.2,96.7L248.0,71.7"), "{svg}");
        assert!(svg.contains(r#"cx="156.0" cy="30.0""#));
        // shade from y=2 (96.7) to y=-2 (130)
        assert!(svg.contains(r#"y="96.7" width="184.0" height="33.3""#), "{svg}");
        assert!(svg.contains("y &lt;mm&gt;") && svg.contains("a&amp;b"));
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>"));
        assert_eq!(svg.matches("<text").count(), svg.matches("</text>").count());
    }

    #[test]
    fn long_series_keep_their_peaks() {
        let n = 100_000;
        let x: Vec<f64> = (0..n).map(|i| i as f64).collect();
        let mut y = vec![0.0; n];
        y[54_321] = 7.0;
        y[12_345] = -3.0;
        let mut p = LinePlot::new("", "", "");
        p.series.push(Series {
            label: "s".into(),
            x,
            y,
            color: Some("red".into()),
        });
        let svg = p.to_svg();
        assert!(svg.len() < 100_000, "{} bytes", svg.len());
        // the plot spans y -4..8 (ticks of 2): 7 and -3 must be drawn
        let py = |v: f64| 254.0 + (v + 4.0) / 12.0 * (30.0 - 254.0);
        assert!(svg.contains(&format!(",{:.1}", py(7.0))));
        assert!(svg.contains(&format!(",{:.1}", py(-3.0))));
    }
}
