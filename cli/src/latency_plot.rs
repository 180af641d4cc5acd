//! Latency histograms as SVG (plotters, SVG backend only), so a person can see the tail.
//!
//! The latency axis is logarithmic (microseconds): tails span 100x the median, and a
//! linear axis would squash the body into one bar. The count axis is logarithmic too, so a
//! bin holding one slow call stays visible next to one holding thousands.

use crate::latency::LatencySummary;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Why a histogram was not written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// There were no samples to plot.
    #[error("no latency samples to plot for {title:?}")]
    NoSamples {
        /// The plot's title.
        title: String,
    },
    /// plotters failed while drawing into the in-memory SVG.
    #[error("cannot draw the histogram {title:?}: {message}")]
    Draw {
        /// The plot's title.
        title: String,
        /// plotters' message.
        message: String,
    },
    /// The SVG could not be written to its file.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        /// The file that was being written.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Size of the SVG in pixels.
const SIZE: (u32, u32) = (960, 540);
/// Upper bound on the number of logarithmic bins.
const MAX_BINS: usize = 80;
/// Where a latency of zero (e.g. a saturated difference) is drawn, in microseconds.
const ZERO_US: f64 = 0.01;

/// Writes a histogram of `samples` to `path` as SVG: a log-scaled latency axis in
/// microseconds, vertical lines at p50, p99, p99.9 (nearest rank, as [`LatencySummary`])
/// and at `deadline` when given, titled `title (n = N)`.
pub fn write_histogram_svg(
    path: &Path,
    title: &str,
    samples: &[Duration],
    deadline: Option<Duration>,
) -> Result<(), PlotError> {
    let mut sorted = samples.to_vec();
    let summary =
        LatencySummary::from_samples(&mut sorted, None).ok_or_else(|| PlotError::NoSamples {
            title: title.to_string(),
        })?;
    let us = |d: Duration| (d.as_secs_f64() * 1e6).max(ZERO_US);
    let values: Vec<f64> = sorted.iter().map(|&d| us(d)).collect();
    let bins = log_bins(&values);
    let title = format!("{title} (n = {})", summary.count);
    let mut markers = vec![
        ("p50", us(summary.p50), RGBColor(0, 128, 0)),
        ("p99", us(summary.p99), RGBColor(230, 120, 0)),
        ("p99.9", us(summary.p999), RGBColor(160, 0, 160)),
    ];
    if let Some(deadline) = deadline {
        markers.push(("deadline", us(deadline), RED));
    }
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        draw(&root, &title, &bins, &markers)
            .and_then(|()| root.present())
            .map_err(|e| PlotError::Draw {
                title: title.clone(),
                message: e.to_string(),
            })?;
    }
    std::fs::write(path, svg).map_err(|source| PlotError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// One histogram bin: `[low, high)` in microseconds and how many samples fell in it.
struct Bin {
    low: f64,
    high: f64,
    count: usize,
}

/// Bins sorted `values` (microseconds, all positive) into geometrically spaced bins
/// from the smallest to the largest value (about 2 * sqrt(n), at most [`MAX_BINS`]).
fn log_bins(values: &[f64]) -> Vec<Bin> {
    let low = values[0];
    let high = values[values.len() - 1].max(low * 1.01);
    let n = ((2.0 * (values.len() as f64).sqrt()).ceil() as usize).clamp(1, MAX_BINS);
    let ratio = (high / low).powf(1.0 / n as f64);
    let mut bins: Vec<Bin> = (0..n)
        .map(|i| Bin {
            low: low * ratio.powi(i as i32),
            high: low * ratio.powi(i as i32 + 1),
            count: 0,
        })
        .collect();
    for &v in values {
        let i = ((v / low).ln() / ratio.ln()).floor() as usize;
        bins[i.min(n - 1)].count += 1;
    }
    bins
}

/// The drawing error of the SVG backend.
type DrawError = DrawingAreaErrorKind<<SVGBackend<'static> as DrawingBackend>::ErrorType>;

/// Draws the bars and the marker lines (`(name, microseconds, colour)`) into `root`.
fn draw(
    root: &DrawingArea<SVGBackend<'_>, Shift>,
    title: &str,
    bins: &[Bin],
    markers: &[(&str, f64, RGBColor)],
) -> Result<(), DrawError> {
    root.fill(&WHITE)?;
    // The axis starts at a power of ten (plotters labels a log axis from its first one
    // on) and ends at the first 1, 2 or 5 times a power of ten past every value.
    let marked = markers.iter().map(|m| m.1);
    let x_low = bins[0]
        .low
        .min(marked.clone().fold(f64::INFINITY, f64::min));
    let x_high = bins[bins.len() - 1].high.max(marked.fold(0.0, f64::max));
    let x_low = decade_below(x_low);
    let x_high = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * decade_below(x_high * 1.1))
        .find(|&v| v >= x_high * 1.1)
        .unwrap_or(x_high * 1.1);
    let decades = (x_high / x_low).log10().round() as usize;
    // 1, 2 and 5 of each decade are labelled while they fit, else only the decades.
    let mantissas: &[f64] = if decades <= 5 {
        &[1.0, 2.0, 5.0]
    } else {
        &[1.0]
    };
    let top = bins.iter().map(|b| b.count).max().unwrap_or(1) as f64 * 2.0;
    // Bars start below a count of one, so a single call still shows as a bar.
    let floor = 0.5;
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .margin_right(36)
        .x_label_area_size(44)
        .y_label_area_size(60)
        .build_cartesian_2d((x_low..x_high).log_scale(), (floor..top).log_scale())?;
    let x_format = |v: &f64| {
        if is_round(*v, mantissas) {
            format_us(*v)
        } else {
            String::new()
        }
    };
    let y_format = |v: &f64| {
        if is_round(*v, &[1.0]) {
            format!("{v:.0}")
        } else {
            String::new()
        }
    };
    chart
        .configure_mesh()
        // Enough points that plotters adds the 2..9 of each decade (labelled by x_format).
        .x_labels(10 * (decades + 1))
        .x_desc("latency (us, log scale)")
        .y_desc("calls (log scale)")
        .x_label_formatter(&x_format)
        .y_label_formatter(&y_format)
        .bold_line_style(RGBColor(225, 225, 225))
        .max_light_lines(0)
        .draw()?;
    let bar = RGBColor(70, 110, 180).filled();
    chart.draw_series(
        bins.iter()
            .filter(|b| b.count > 0)
            .map(|b| Rectangle::new([(b.low, floor), (b.high, b.count as f64)], bar)),
    )?;
    for &(name, at, color) in markers {
        let style = color.stroke_width(2);
        let line = [(at, floor), (at, top)];
        // p99.9 is dashed: with few samples it is p99, which then shows through the gaps.
        let series = if name == "p99.9" {
            chart.draw_series(DashedLineSeries::new(line, 8, 6, style))?
        } else {
            chart.draw_series(LineSeries::new(line, style))?
        };
        series
            .label(format!("{name} {}", format_us(at)))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], style));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

/// The largest power of ten at or below `v` (> 0).
fn decade_below(v: f64) -> f64 {
    10f64.powf(v.log10().floor())
}

/// Whether `v` (> 0) is one of `mantissas` times a power of ten.
fn is_round(v: f64, mantissas: &[f64]) -> bool {
    let mantissa = v / decade_below(v * (1.0 + 1e-9));
    mantissas.iter().any(|m| (mantissa - m).abs() < 1e-6)
}

/// A latency in microseconds with as many decimals as its size needs.
fn format_us(v: f64) -> String {
    match v {
        v if v >= 100.0 => format!("{v:.0} us"),
        v if v >= 10.0 => format!("{v:.1} us"),
        v if v >= 1.0 => format!("{v:.2} us"),
        v => format!("{v:.3} us"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A body around 20 us with a tail to 2 ms, from a seeded generator (no timing).
    fn synthetic_samples() -> Vec<Duration> {
        let mut state = 7u64;
        (0..2000)
            .map(|i| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let jitter = (state >> 40) % 4000;
                let tail = if i % 250 == 0 { 1_900_000 } else { 0 };
                Duration::from_nanos(18_000 + jitter + tail)
            })
            .collect()
    }

    #[test]
    fn latency_plot_writes_an_svg() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("patch-null.svg");
        let samples = synthetic_samples();
        write_histogram_svg(
            &path,
            "patch-null 1 thread route 0",
            &samples,
            Some(Duration::from_micros(2000)),
        )
        .unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(!text.is_empty());
        assert!(text.contains("<svg"));
        assert!(text.contains("n = 2000"));
        assert!(text.contains("p99.9"));
        assert!(text.contains("deadline"));
    }

    #[test]
    fn bins_are_geometric_cover_every_sample_and_keep_the_tail() {
        let mut values: Vec<f64> = synthetic_samples()
            .iter()
            .map(|d| d.as_secs_f64() * 1e6)
            .collect();
        values.sort_by(f64::total_cmp);
        let bins = log_bins(&values);
        // about 2 sqrt(n) bins, capped
        assert_eq!(
            bins.len(),
            MAX_BINS.min((2.0 * 2000f64.sqrt()).ceil() as usize)
        );
        assert_eq!(bins.iter().map(|b| b.count).sum::<usize>(), values.len());
        assert!((bins[0].low - values[0]).abs() < 1e-9);
        assert!((bins[bins.len() - 1].high - values[values.len() - 1]).abs() < 1e-6);
        let ratio = bins[0].high / bins[0].low;
        for pair in bins.windows(2) {
            assert!((pair[0].high - pair[1].low).abs() < 1e-9, "contiguous bins");
            assert!(
                ((pair[1].high / pair[1].low) / ratio - 1.0).abs() < 1e-9,
                "equal log width"
            );
        }
        // The 8 calls of the 1.9 ms tail land in the top bins, not in the body's.
        let tail: usize = bins
            .iter()
            .filter(|b| b.low >= 1000.0)
            .map(|b| b.count)
            .sum();
        assert_eq!(tail, 8);
        // Each value is inside its bin (the last bin is closed).
        for &v in &values {
            let holder = bins
                .iter()
                .position(|b| v >= b.low - 1e-9 && v <= b.high + 1e-9)
                .unwrap();
            assert!(bins[holder].count > 0);
        }
    }

    #[test]
    fn latency_plot_handles_zero_equal_and_missing_samples() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flat.svg");
        let samples = [
            Duration::ZERO,
            Duration::from_micros(5),
            Duration::from_micros(5),
        ];
        write_histogram_svg(&path, "flat", &samples, None).unwrap();
        assert!(std::fs::read_to_string(&path).unwrap().contains("<svg"));
        let single = [Duration::from_micros(5)];
        write_histogram_svg(&path, "single", &single, None).unwrap();
        let err = write_histogram_svg(&path, "empty", &[], None).unwrap_err();
        assert!(matches!(err, PlotError::NoSamples { .. }));
    }
}
