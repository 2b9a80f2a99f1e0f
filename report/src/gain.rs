//! The regime study's figure: PIP's paired gain over base against the share of base's
//! failures that idle, one point per sweep point with both intervals.

use std::path::{Path, PathBuf};

use flywheel_core::published::sweep::PointLine;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, VPos};

use crate::Result;
use crate::render::{self, Figure};
use crate::style;

/// Each point that has both numbers: x the share of base's failures that idle (with
/// its Wilson interval), y PIP minus base in points (with its paired interval), a
/// dashed line at no gain, each point labelled with its index. Writes `out_stem.svg`
/// and `out_stem.png`; an error when no point has both numbers yet.
pub fn gain_vs_idle(
    lines: &[PointLine],
    title: &str,
    confidence: f64,
    out_stem: &Path,
) -> Result<Vec<PathBuf>> {
    render::write_drawn(Gain::of(lines, title, confidence), out_stem)
}

/// A point of the figure, in percent and points.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Dot {
    index: u32,
    idle: (f64, f64, f64),
    gain: (f64, f64, f64),
}

struct Gain<'a> {
    dots: Vec<Dot>,
    title: &'a str,
    confidence: f64,
}

impl<'a> Gain<'a> {
    fn of(lines: &[PointLine], title: &'a str, confidence: f64) -> Option<Gain<'a>> {
        let dots: Vec<Dot> = lines
            .iter()
            .filter_map(|l| {
                let (idle, pip) = (l.failures_idle?, l.pip.as_ref()?);
                Some(Dot {
                    index: l.index,
                    idle: (100.0 * idle.share, 100.0 * idle.interval.lo, 100.0 * idle.interval.hi),
                    gain: (100.0 * pip.difference, 100.0 * pip.interval.lo, 100.0 * pip.interval.hi),
                })
            })
            .collect();
        (!dots.is_empty()).then_some(Gain { dots, title, confidence })
    }

    /// The y range: every interval, 0, and a margin, in steps of 10 points.
    fn y_range(&self) -> (f64, f64) {
        let lo = self.dots.iter().map(|d| d.gain.1).fold(0.0f64, f64::min);
        let hi = self.dots.iter().map(|d| d.gain.2).fold(0.0f64, f64::max);
        ((lo / 10.0).floor() * 10.0 - 5.0, (hi / 10.0).ceil() * 10.0 + 5.0)
    }
}

impl Figure for Gain<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<(), DB> {
        let body = render::frame(root, self.title, &[])?;
        let (lo, hi) = self.y_range();
        let y_ticks = (0..).map(|i| lo + 5.0 + 10.0 * f64::from(i)).take_while(|y| *y < hi);
        let mut chart = ChartBuilder::on(&body)
            .margin_left(20)
            .margin_right(40)
            .margin_bottom(10)
            .x_label_area_size(60)
            .y_label_area_size(90)
            .build_cartesian_2d(
                render::Ticked::new(-2.0..102.0, [0.0, 20.0, 40.0, 60.0, 80.0, 100.0]),
                render::Ticked::new(lo..hi, y_ticks),
            )?;
        let level = render::confidence_label(self.confidence);
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .label_style(render::text(style::LABEL_SIZE))
            .axis_desc_style(render::text(style::DESC_SIZE))
            .x_label_formatter(&|x| format!("{x:.0}%"))
            .y_label_formatter(&|y| format!("{y:+.0}"))
            .x_desc(format!("base failures that idle ({level} interval)"))
            .y_desc(format!("PIP - base, points ({level} paired)"))
            .draw()?;
        chart.draw_series(std::iter::once(DashedPathElement::new(
            vec![(-2.0, 0.0), (102.0, 0.0)],
            8,
            5,
            style::INK.stroke_width(1),
        )))?;
        let color = style::arm(1);
        let label = render::anchored(style::LABEL_SIZE - 2, HPos::Left, VPos::Bottom).color(&style::INK);
        for d in &self.dots {
            let (x, y) = (d.idle.0, d.gain.0);
            chart.draw_series(render::whisker(x, d.gain.1, d.gain.2, 0.8, color))?;
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(d.idle.1, y), (d.idle.2, y)],
                color.stroke_width(2),
            )))?;
            chart.draw_series(std::iter::once(Circle::new((x, y), 7, color.filled())))?;
            chart.draw_series(std::iter::once(Text::new(
                format!("p{}", d.index),
                (x + 1.0, y + 0.5),
                label.clone(),
            )))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use flywheel_core::published::sweep::Rate;
    use flywheel_core::results::Paired;
    use flywheel_core::stats::Interval;

    use super::*;

    fn line(index: u32, idle: Option<f64>, gain: Option<f64>) -> PointLine {
        let interval = |x: f64| Interval { lo: x - 0.1, hi: x + 0.1 };
        PointLine {
            index,
            values: vec![],
            experiment_id: String::new(),
            state: "done".into(),
            base: None,
            failures_idle: idle.map(|s| Rate { part: 1, of: 2, share: s, interval: interval(s) }),
            pip: gain.map(|g| Paired { trials: 10, difference: g, interval: interval(g), p_value: 1.0 }),
            filtered: None,
            pip_confirmed: None,
        }
    }

    /// Only points with both numbers are drawn; the y range holds every interval and 0.
    #[test]
    fn draws_the_points_that_have_both_numbers() {
        let lines = [line(0, Some(0.5), Some(0.2)), line(1, None, Some(0.1)), line(2, Some(0.1), Some(-0.3))];
        let gain = Gain::of(&lines, "t", 0.9).unwrap();
        assert_eq!(gain.dots.iter().map(|d| d.index).collect::<Vec<_>>(), vec![0, 2]);
        let (lo, hi) = gain.y_range();
        assert!(lo <= -40.0 && hi >= 30.0, "{lo} {hi}");
        assert!(Gain::of(&[line(0, None, None)], "t", 0.9).is_none());
        let dir = tempfile::tempdir().unwrap();
        let files = gain_vs_idle(&lines, "t", 0.9, &dir.path().join("gain")).unwrap_or_else(|e| match e {
            // Without a font the SVG is still written.
            crate::Error::Font { svg, .. } => vec![svg],
            other => panic!("{other}"),
        });
        let svg = std::fs::read_to_string(&files[0]).unwrap();
        assert!(
            svg.contains("p0") && svg.contains("p2") && !svg.contains(">p1<"),
            "the labels of the drawn points"
        );
    }
}
