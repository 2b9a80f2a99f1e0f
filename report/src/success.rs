//! Paper Fig. 3: success per arm as bars with interval whiskers.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, VPos};

use crate::render::{self, Figure};
use crate::style::{self, INK};
use crate::{Rate, Result};

/// Paper Fig. 3: one bar per arm, in the order arms first appear in `rates`, showing
/// the arm's earliest round (round 0 in the paper's protocol; a later one is named
/// under the bar), with whiskers from `lo` to `hi` and the percentage written above.
/// `confidence` (e.g. 0.95) labels the axis. Writes `out_stem.svg` and `out_stem.png`.
pub fn success_bars(rates: &[Rate], title: &str, confidence: f64, out_stem: &Path) -> Result<Vec<PathBuf>> {
    render::write_drawn(Bars::of(rates, title, confidence), out_stem)
}

/// [`success_bars`] as SVG text, written nowhere (the dashboard serves it).
pub fn success_bars_svg(rates: &[Rate], title: &str, confidence: f64) -> Result<String> {
    render::svg_drawn(Bars::of(rates, title, confidence), "fig3-success.svg")
}

/// Each arm's rate in its earliest round, arms in order of first appearance.
fn earliest_per_arm(rates: &[Rate]) -> Vec<&Rate> {
    let mut bars: Vec<&Rate> = Vec::new();
    for rate in rates {
        match bars.iter_mut().find(|b| b.arm == rate.arm) {
            Some(bar) if rate.round < bar.round => *bar = rate,
            Some(_) => {}
            None => bars.push(rate),
        }
    }
    bars
}

struct Bars<'a> {
    bars: Vec<&'a Rate>,
    title: &'a str,
    confidence: f64,
}

impl<'a> Bars<'a> {
    /// `None` without rates.
    fn of(rates: &'a [Rate], title: &'a str, confidence: f64) -> Option<Bars<'a>> {
        let bars = earliest_per_arm(rates);
        (!bars.is_empty()).then_some(Bars { bars, title, confidence })
    }
}

impl Figure for Bars<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<(), DB> {
        let body = render::frame(root, self.title, &[])?;
        let n = self.bars.len();
        let names: Vec<String> = self
            .bars
            .iter()
            .map(|b| if b.round == 0 { b.arm.clone() } else { format!("{} (round {})", b.arm, b.round) })
            .collect();
        let x_axis = render::Ticked::new(-0.5..n as f64 - 0.5, (0..n).map(|i| i as f64));
        let mut chart = ChartBuilder::on(&body)
            .margin_left(20)
            .margin_right(30)
            .margin_bottom(10)
            .x_label_area_size(44)
            .y_label_area_size(90)
            .build_cartesian_2d(x_axis, render::percent_axis())?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(TRANSPARENT)
            .label_style(render::text(style::LABEL_SIZE))
            .axis_desc_style(render::text(style::DESC_SIZE))
            .x_label_formatter(&|x| names.get(x.round() as usize).cloned().unwrap_or_default())
            .y_label_formatter(&|y| format!("{y:.0}%"))
            .y_desc(format!("success rate ({} interval)", render::confidence_label(self.confidence)))
            .draw()?;

        // Half a bar's width in chart units; a lone bar would be fat at the usual width.
        let half = if n == 1 { 0.2 } else { 0.35 };
        for (i, bar) in self.bars.iter().enumerate() {
            let x = i as f64;
            let rate = bar.rate();
            let (lo, hi) = (render::pct_clamped(bar.lo), render::pct_clamped(bar.hi));
            let top = render::pct_clamped(rate);
            chart.draw_series(std::iter::once(Rectangle::new(
                [(x - half, 0.0), (x + half, top)],
                style::arm(i).filled(),
            )))?;
            chart.draw_series(render::whisker(x, lo, hi, half * 0.25, INK))?;
            let label = render::anchored(style::VALUE_SIZE, HPos::Center, VPos::Bottom);
            chart.draw_series(std::iter::once(
                EmptyElement::at((x, top.max(hi))) + Text::new(render::percent(rate), (0, -6), label),
            ))?;
        }
        Ok(())
    }
}
