//! The plots' font: the demo's and the benchmarks' PNGs label their axes
//! with the first usual system TrueType font found.

/// Where the plots look for a TrueType font, in order.
pub const PLOT_FONTS: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

/// Registers the first of a few usual system TrueType fonts as plotters'
/// `sans-serif`, for the PNG plots of the demo and the benchmarks; false
/// when none is found (the plots are then drawn without text).
#[must_use]
pub fn register_plot_font() -> bool {
    use plotters::style::FontStyle;
    for path in PLOT_FONTS {
        if let Ok(bytes) = std::fs::read(path) {
            let leaked: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, leaked).is_ok() {
                return true;
            }
        }
    }
    false
}
