//! Paper Figs. 5-6: success across improvement rounds, one line per arm.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, VPos};

use crate::render::{self, Entry, Figure, Swatch};
use crate::style;
use crate::{Rate, Result};

/// Paper Figs. 5-6: one line with markers and interval whiskers per arm over the
/// rounds, arms in order of first appearance; each point of round 1 on is labelled
/// with the arm's paired difference to its previous round (points, interval, p). Only arms with rates in two or more
/// rounds are drawn, or every arm when none has. Arms sharing a round are spread a
/// little sideways so their whiskers do not overlap; the x axis has a tick per round.
/// Writes `out_stem.svg` and `out_stem.png`.
pub fn rounds_lines(rates: &[Rate], title: &str, confidence: f64, out_stem: &Path) -> Result<Vec<PathBuf>> {
    render::write_drawn(Lines::of(rates, title, confidence), out_stem)
}

/// [`rounds_lines`] as SVG text, written nowhere (the dashboard serves it).
pub fn rounds_lines_svg(rates: &[Rate], title: &str, confidence: f64) -> Result<String> {
    render::svg_drawn(Lines::of(rates, title, confidence), "fig5-rounds.svg")
}

/// Each arm's rates sorted by round, arms in order of first appearance; only arms
/// seen in 2+ rounds when there are any.
fn arms_to_draw(rates: &[Rate]) -> Vec<(&str, Vec<&Rate>)> {
    let mut arms: Vec<(&str, Vec<&Rate>)> = Vec::new();
    for rate in rates {
        match arms.iter_mut().find(|(arm, _)| *arm == rate.arm) {
            Some((_, points)) => points.push(rate),
            None => arms.push((&rate.arm, vec![rate])),
        }
    }
    for (_, points) in &mut arms {
        points.sort_by_key(|r| r.round);
    }
    let rounds = |points: &[&Rate]| {
        let mut seen: Vec<u32> = points.iter().map(|r| r.round).collect();
        seen.dedup();
        seen.len()
    };
    if arms.iter().any(|(_, points)| rounds(points) >= 2) {
        arms.retain(|(_, points)| rounds(points) >= 2);
    }
    arms
}

struct Lines<'a> {
    series: Vec<(&'a str, Vec<&'a Rate>)>,
    title: &'a str,
    confidence: f64,
}

impl<'a> Lines<'a> {
    /// `None` without rates.
    fn of(rates: &'a [Rate], title: &'a str, confidence: f64) -> Option<Lines<'a>> {
        let series = arms_to_draw(rates);
        (!series.is_empty()).then_some(Lines { series, title, confidence })
    }
}

impl Figure for Lines<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<(), DB> {
        let legend: Vec<Entry> = (self.series.iter().enumerate())
            .map(|(i, (arm, _))| Entry { swatch: Swatch::Marker(style::arm(i)), label: arm.to_string() })
            .collect();
        let body = render::frame(root, self.title, &legend)?;

        let all = self.series.iter().flat_map(|(_, points)| points.iter().map(|r| r.round));
        let (first, last) = all.fold((u32::MAX, 0), |(lo, hi), r| (lo.min(r), hi.max(r)));
        let x_axis =
            render::Ticked::new(f64::from(first) - 0.5..f64::from(last) + 0.5, (first..=last).map(f64::from));
        let mut chart = ChartBuilder::on(&body)
            .margin_left(20)
            .margin_right(30)
            .margin_bottom(10)
            .x_label_area_size(60)
            .y_label_area_size(90)
            .build_cartesian_2d(x_axis, render::percent_axis())?;
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .label_style(render::text(style::LABEL_SIZE))
            .axis_desc_style(render::text(style::DESC_SIZE))
            .x_label_formatter(&|x| format!("{}", x.round()))
            .y_label_formatter(&|y| format!("{y:.0}%"))
            .x_desc("round")
            .y_desc(format!("success rate ({} interval)", render::confidence_label(self.confidence)))
            .draw()?;

        // Sideways offsets: the arms together span at most 0.3 of a round.
        let m = self.series.len() as f64;
        let spread = (0.3 / m).min(0.08);
        for (i, (_, points)) in self.series.iter().enumerate() {
            let color = style::arm(i);
            let dx = (i as f64 - (m - 1.0) / 2.0) * spread;
            let xy: Vec<(f64, f64)> =
                points.iter().map(|r| (f64::from(r.round) + dx, render::pct_clamped(r.rate()))).collect();
            for (r, &(x, _)) in points.iter().zip(&xy) {
                let (lo, hi) = (render::pct_clamped(r.lo), render::pct_clamped(r.hi));
                chart.draw_series(render::whisker(x, lo, hi, 0.03, color))?;
            }
            chart.draw_series(LineSeries::new(xy.iter().copied(), color.stroke_width(3)))?;
            chart.draw_series(xy.iter().map(|&p| Circle::new(p, 7, color.filled())))?;
            let style = render::anchored(style::LABEL_SIZE - 4, HPos::Left, VPos::Center).color(&color);
            let labels = points.iter().zip(&xy).filter_map(|(r, &(x, y))| {
                r.vs_previous.map(|c| Text::new(c.label(), (x + 0.04, y), style.clone()))
            });
            chart.draw_series(labels)?;
        }
        Ok(())
    }
}
