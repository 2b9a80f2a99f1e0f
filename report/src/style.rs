//! Sizes and colours shared by the figures.

use plotters::style::RGBColor;

/// Pixel size of every figure (the SVG's size too).
pub(crate) const SIZE: (u32, u32) = (1000, 600);

pub(crate) const TITLE_SIZE: u32 = 28;
pub(crate) const LABEL_SIZE: u32 = 20;
pub(crate) const DESC_SIZE: u32 = 22;
pub(crate) const VALUE_SIZE: u32 = 20;

/// The arms' colours, in order: Okabe and Ito's palette, safe for colour blindness,
/// without its yellow (too pale on white).
const ARMS: [RGBColor; 7] = [
    RGBColor(0x00, 0x72, 0xB2),
    RGBColor(0xE6, 0x9F, 0x00),
    RGBColor(0x00, 0x9E, 0x73),
    RGBColor(0xCC, 0x79, 0xA7),
    RGBColor(0x56, 0xB4, 0xE9),
    RGBColor(0xD5, 0x5E, 0x00),
    RGBColor(0x00, 0x00, 0x00),
];

/// The colour of the `i`th arm.
pub(crate) fn arm(i: usize) -> RGBColor {
    ARMS[i % ARMS.len()]
}

/// Whiskers, the epsilon line, text.
pub(crate) const INK: RGBColor = RGBColor(0x20, 0x20, 0x20);
/// Fig. 2's motion line.
pub(crate) const MOTION: RGBColor = RGBColor(0x00, 0x72, 0xB2);
/// Fig. 2's perturbed steps.
pub(crate) const PERTURBED: RGBColor = RGBColor(0xD5, 0x5E, 0x00);
/// Fig. 2's idle segments (drawn with [`IDLE_ALPHA`]); no other element uses it.
pub(crate) const IDLE: RGBColor = RGBColor(0xF2, 0xC1, 0x4E);
pub(crate) const IDLE_ALPHA: f64 = 0.35;

/// How the SVG backend writes a colour (`fill="#RRGGBB"`).
#[cfg(test)]
pub(crate) fn svg_hex(c: RGBColor) -> String {
    format!("#{:02X}{:02X}{:02X}", c.0, c.1, c.2)
}
