//! Paper Fig. 2: one episode's joint motion, its idle segments and perturbed steps.

use std::path::{Path, PathBuf};

use flywheel_core::episode::{EndReason, Episode};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::render::{self, Entry, Figure, Swatch};
use crate::style::{self, INK, MOTION, PERTURBED};
use crate::{Result, Trace};

/// Paper Fig. 2: the l2 norm of the change in joint positions between consecutive
/// steps over time (seconds at the episode's control rate; steps when it has none),
/// the idle segments of `episode.meta.idle_segments` shaded, perturbed steps marked
/// with a point and a tick on the time axis, `epsilon` as a dashed line, and the
/// outcome in the title. Writes `out_stem.svg` and `out_stem.png`.
pub fn joint_motion(trace: &Trace, epsilon: Option<f64>, out_stem: &Path) -> Result<Vec<PathBuf>> {
    let epsilon = epsilon.filter(|e| e.is_finite());
    render::write(&Motion { episode: trace.episode, title: title(trace), epsilon }, out_stem)
}

fn title(trace: &Trace) -> String {
    let meta = &trace.episode.meta;
    let outcome = match &meta.end {
        _ if meta.success => "success".to_string(),
        EndReason::Success => "failure".to_string(),
        EndReason::MaxSteps => "failure (out of steps)".to_string(),
        EndReason::ScriptEnded => "failure (script ended)".to_string(),
        EndReason::Unstable(_) => "failure (simulation unstable)".to_string(),
        EndReason::BadAction(_) => "failure (bad action)".to_string(),
    };
    format!("{}: {outcome}", trace.label)
}

struct Motion<'a> {
    episode: &'a Episode,
    title: String,
    epsilon: Option<f64>,
}

impl Motion<'_> {
    /// Seconds per control step, or `None` to plot against steps.
    fn seconds_per_step(&self) -> Option<f64> {
        let hz = self.episode.meta.control_hz;
        (hz.is_finite() && hz > 0.0).then(|| 1.0 / hz)
    }

    fn time(&self, step: u32) -> f64 {
        f64::from(step) * self.seconds_per_step().unwrap_or(1.0)
    }

    /// `(time, |q_i - q_(i-1)|)` for every step after the first, finite values only.
    fn motion(&self) -> Vec<(f64, f64)> {
        (self.episode.steps.windows(2))
            .map(|w| (self.time(w[1].step), flywheel_core::dataset::l2(&w[1].joints, &w[0].joints)))
            .filter(|(_, m)| m.is_finite())
            .collect()
    }
}

impl Figure for Motion<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<(), DB> {
        let motion = self.motion();
        let segments = &self.episode.meta.idle_segments;
        let perturbed: Vec<(f64, f64)> = (self.episode.steps.iter().enumerate())
            .filter(|(_, s)| s.perturbed)
            .map(|(i, s)| {
                let m = i
                    .checked_sub(1)
                    .map(|p| flywheel_core::dataset::l2(&s.joints, &self.episode.steps[p].joints));
                (self.time(s.step), m.filter(|m| m.is_finite()).unwrap_or(0.0))
            })
            .collect();

        let mut legend = vec![Entry { swatch: Swatch::Line(MOTION), label: "joint motion".to_string() }];
        if !segments.is_empty() {
            legend.push(Entry {
                swatch: Swatch::Fill(style::IDLE, style::IDLE_ALPHA),
                label: "idle".to_string(),
            });
        }
        if !perturbed.is_empty() {
            legend.push(Entry { swatch: Swatch::Marker(PERTURBED), label: "perturbed".to_string() });
        }
        if let Some(e) = self.epsilon {
            legend.push(Entry { swatch: Swatch::Dashed(INK), label: format!("ε = {e}") });
        }
        let body = render::frame(root, &self.title, &legend)?;

        let last_step = self.episode.steps.last().map_or(0, |s| s.step);
        let x_end = self.time(last_step.max(1));
        let top = motion.iter().map(|&(_, m)| m).chain(self.epsilon).fold(0.0_f64, f64::max);
        let y_end = if top > 0.0 { top * 1.12 } else { 1.0 };
        let mut chart = ChartBuilder::on(&body)
            .margin_left(20)
            .margin_right(30)
            .margin_bottom(10)
            .x_label_area_size(60)
            .y_label_area_size(100)
            .build_cartesian_2d(0.0..x_end, 0.0..y_end)?;
        // Enough decimals to tell the ticks apart (about five over the axis).
        let decimals = (1.0 - y_end.log10().floor()).max(0.0) as usize;
        let x_desc = if self.seconds_per_step().is_some() { "time (s)" } else { "step" };
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .label_style(render::text(style::LABEL_SIZE))
            .axis_desc_style(render::text(style::DESC_SIZE))
            .y_label_formatter(&|y| format!("{y:.decimals$}"))
            .x_desc(x_desc)
            .y_desc("|Δq| per step (l2)")
            .draw()?;

        let shade = style::IDLE.mix(style::IDLE_ALPHA).filled();
        chart.draw_series(segments.iter().map(|s| {
            let (a, b) = (self.time(s.start).clamp(0.0, x_end), self.time(s.end).clamp(0.0, x_end));
            Rectangle::new([(a, 0.0), (b, y_end)], shade)
        }))?;
        if let Some(e) = self.epsilon.filter(|&e| e >= 0.0 && e <= y_end) {
            chart.draw_series(DashedLineSeries::new([(0.0, e), (x_end, e)], 10, 6, INK.stroke_width(2)))?;
        }
        chart.draw_series(LineSeries::new(motion, MOTION.stroke_width(2)))?;
        chart.draw_series(perturbed.iter().map(|&(t, _)| {
            EmptyElement::at((t, 0.0)) + PathElement::new(vec![(0, 0), (0, -20)], PERTURBED.stroke_width(3))
        }))?;
        chart.draw_series(perturbed.iter().map(|&p| Circle::new(p, 4, PERTURBED.filled())))?;
        Ok(())
    }
}
