//! The report's charts, drawn by plotters into SVG strings (no fonts needed: SVG text is
//! laid out by the browser). Each chart comes back wrapped in a `<figure>` that names it
//! and says how many data marks it holds, which the browser test checks.

use plotters::prelude::*;

use super::series::Point;

/// Width and height of a chart, px.
pub const SMALL: (u32, u32) = (360, 220);
/// Width and height of a wide chart, px.
pub const WIDE: (u32, u32) = (560, 240);

const GREY: RGBColor = RGBColor(110, 110, 110);

/// A figure with its data-mark count, for the page and its test.
fn figure(name: &str, title: &str, marks: usize, svg: &str) -> String {
    format!(
        "<figure class=\"plot\" data-plot=\"{}\" data-marks=\"{marks}\"><figcaption>{}</figcaption>{svg}</figure>\n",
        super::escape(name),
        super::escape(title)
    )
}

/// A histogram of fixed bins over [lo, hi).
pub fn histogram(name: &str, title: &str, lo: f64, hi: f64, counts: &[u64]) -> String {
    let mut svg = String::new();
    let top = counts.iter().copied().max().unwrap_or(0).max(1) as f64 * 1.05;
    let (lo, hi) = if hi > lo {
        (lo, hi)
    } else {
        (lo - 0.5, lo + 0.5)
    };
    let step = (hi - lo) / counts.len().max(1) as f64;
    let marks = counts.iter().filter(|c| **c > 0).count();
    {
        let root = SVGBackend::with_string(&mut svg, SMALL).into_drawing_area();
        let _ = root.fill(&WHITE);
        let chart = ChartBuilder::on(&root)
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(44)
            .build_cartesian_2d(lo..hi, 0.0..top);
        if let Ok(mut chart) = chart {
            let _ = chart
                .configure_mesh()
                .disable_x_mesh()
                .y_desc("frames")
                .label_style(("sans-serif", 11))
                .draw();
            let _ = chart.draw_series(counts.iter().enumerate().filter(|(_, c)| **c > 0).map(
                |(i, c)| {
                    let x0 = lo + i as f64 * step;
                    Rectangle::new([(x0, 0.0), (x0 + step, *c as f64)], BLUE.mix(0.7).filled())
                },
            ));
        }
        let _ = root.present();
    }
    figure(name, title, marks, &svg)
}

/// One line of a time chart: its name, colour and value of a point (NaN: no value).
pub type Line<'a> = (&'a str, RGBColor, &'a dyn Fn(&Point) -> f64);

/// Lines over time, the x axis the points' t, with a legend.
pub fn over_time(
    name: &str,
    title: &str,
    points: &[Point],
    lines: &[Line<'_>],
    y: (f64, f64),
) -> String {
    let mut svg = String::new();
    let t_end = points
        .last()
        .map_or(1.0, |p| p.t)
        .max(points.first().map_or(0.0, |p| p.t) + 1e-3);
    let t0 = points.first().map_or(0.0, |p| p.t);
    let mut marks = 0;
    {
        let root = SVGBackend::with_string(&mut svg, SMALL).into_drawing_area();
        let _ = root.fill(&WHITE);
        let chart = ChartBuilder::on(&root)
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(40)
            .build_cartesian_2d(t0..t_end, y.0..y.1);
        if let Ok(mut chart) = chart {
            let _ = chart
                .configure_mesh()
                .x_desc("s")
                .label_style(("sans-serif", 11))
                .draw();
            for (label, color, value) in lines {
                // A line breaks where the value is missing.
                let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
                for p in points {
                    let v = value(p);
                    if v.is_finite() {
                        if let Some(r) = runs.last_mut() {
                            r.push((p.t, v.clamp(y.0, y.1)));
                        }
                    } else if runs.last().is_some_and(|r| !r.is_empty()) {
                        runs.push(Vec::new());
                    }
                }
                let color = *color;
                let mut first = true;
                for run in runs.into_iter().filter(|r| !r.is_empty()) {
                    marks += 1;
                    if let Ok(s) = chart.draw_series(LineSeries::new(run, color.stroke_width(2)))
                        && first
                    {
                        s.label(*label).legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 14, y)], color.stroke_width(2))
                        });
                        first = false;
                    }
                }
            }
            let _ = chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(GREY)
                .label_font(("sans-serif", 10))
                .position(SeriesLabelPosition::UpperRight)
                .draw();
        }
        let _ = root.present();
    }
    figure(name, title, marks, &svg)
}

/// Points coloured by a value (viridis, `lo` to `hi`), with axis names.
pub fn scatter(
    name: &str,
    title: &str,
    xy: &[(f64, f64, f64)],
    axes: (&str, &str),
    color_range: (f64, f64),
) -> String {
    let mut svg = String::new();
    let span = |f: fn(&(f64, f64, f64)) -> f64| {
        let lo = xy.iter().map(f).fold(f64::INFINITY, f64::min);
        let hi = xy.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
        if lo.is_finite() && hi > lo {
            let pad = (hi - lo) * 0.04;
            (lo - pad, hi + pad)
        } else if lo.is_finite() {
            (lo - 1.0, lo + 1.0)
        } else {
            (0.0, 1.0)
        }
    };
    let (x, y) = (span(|p| p.0), span(|p| p.1));
    let (clo, chi) = color_range;
    {
        let root = SVGBackend::with_string(&mut svg, WIDE).into_drawing_area();
        let _ = root.fill(&WHITE);
        let chart = ChartBuilder::on(&root)
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(44)
            .build_cartesian_2d(x.0..x.1, y.0..y.1);
        if let Ok(mut chart) = chart {
            let _ = chart
                .configure_mesh()
                .x_desc(axes.0)
                .y_desc(axes.1)
                .label_style(("sans-serif", 11))
                .draw();
            let _ = chart.draw_series(xy.iter().map(|&(px, py, v)| {
                let c = ViridisRGB::get_color_normalized(v, clo, chi.max(clo + 1e-9));
                Circle::new((px, py), 2, c.mix(0.8).filled())
            }));
        }
        let _ = root.present();
    }
    figure(name, title, xy.len(), &svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charts_hold_their_marks() {
        let h = histogram("h", "a histogram", -1.0, 1.0, &[0, 3, 5, 0, 1]);
        assert!(h.matches("<rect").count() >= 4, "{h}");
        assert!(h.contains("data-marks=\"3\""));
        let pts: Vec<Point> = (0..10)
            .map(|i| Point {
                t: f64::from(i),
                probability: f64::from(i) / 10.0,
                distance: if i == 5 { f64::NAN } else { 3.0 },
                ..Point::default()
            })
            .collect();
        let t = over_time(
            "t",
            "over time",
            &pts,
            &[
                ("P_t", RED, &|p: &Point| p.probability),
                ("d", BLUE, &|p: &Point| p.distance),
            ],
            (0.0, 5.0),
        );
        // One run of P_t, the distance broken in two at the missing frame.
        assert!(t.contains("data-marks=\"3\""), "{t}");
        assert!(t.contains("<polyline"), "{t}");
        let s = scatter(
            "s",
            "s",
            &[(0.0, 1.0, 0.5), (1.0, 2.0, -1.0)],
            ("x", "y"),
            (-1.0, 1.0),
        );
        assert_eq!(s.matches("<circle").count(), 2, "{s}");
    }
}
