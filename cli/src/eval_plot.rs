//! `evsbox eval --plot FILE.png`: mean APE and AOE over the sessions, one line per method (and
//! per swept setting: `cvpo α=1.5`), a row of two panels per scene — the paper's degradation
//! over weeks and months, drawn.
//!
//! Owns: drawing evaluation rows into a PNG (plotters on a pixel buffer, encoded by `png`,
//! written atomically). Never: computing the figures; they are `eval_localization`'s rows.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::eval_localization::Row;

/// Why the plot was not written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// No row had an error to draw.
    #[error("nothing to plot: no method localized a query in any session")]
    Empty,
    /// No font for the labels.
    #[error("no font for the plot's labels at {tried:?}: install fonts-dejavu-core (deploy/prereqs.sh does)")]
    NoFont {
        /// The files looked for.
        tried: Vec<PathBuf>,
    },
    /// Plotters refused a drawing step.
    #[error("drawing the plot: {0}")]
    Draw(String),
    /// Encoding the PNG failed.
    #[error("encoding the plot")]
    Encode(#[from] png::EncodingError),
    /// The file could not be written.
    #[error("writing {path}")]
    Write {
        /// File.
        path: PathBuf,
        /// The OS's reason.
        #[source]
        source: std::io::Error,
    },
}

/// Where Debian, Fedora and Arch keep a sans-serif TrueType font.
const FONT_FILES: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

const PANEL_W: u32 = 700;
const PANEL_H: u32 = 420;

/// Registers the first font found as plotters' "sans-serif", once per process.
fn register_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        FONT_FILES.iter().any(|file| {
            std::fs::read(file).ok().is_some_and(|bytes| {
                // Plotters keeps the bytes for the process's life.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
        })
    });
    if ok {
        Ok(())
    } else {
        Err(PlotError::NoFont {
            tried: FONT_FILES.iter().map(PathBuf::from).collect(),
        })
    }
}

/// The values in first-seen order, each once.
fn in_order<'a>(values: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for v in values {
        if !out.contains(&v) {
            out.push(v);
        }
    }
    out
}

fn draw_error(e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// Draws `rows` into `path` (PNG, two panels per scene: APE in m, AOE in degrees).
pub fn write_plot(path: &Path, rows: &[Row]) -> Result<(), PlotError> {
    let scored: Vec<&Row> = rows.iter().filter(|r| r.ape_m.is_some()).collect();
    if scored.is_empty() {
        return Err(PlotError::Empty);
    }
    register_font()?;
    let scenes = in_order(scored.iter().map(|r| r.scene.as_str()));
    let labels: Vec<String> = {
        let all: Vec<String> = scored.iter().map(|r| r.label()).collect();
        in_order(all.iter().map(String::as_str))
            .into_iter()
            .map(str::to_string)
            .collect()
    };
    let (width, height) = (2 * PANEL_W, PANEL_H * scenes.len() as u32);
    let mut pixels = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_error)?;
        let panels = root.split_evenly((scenes.len(), 2));
        for (s, scene) in scenes.iter().enumerate() {
            let of_scene: Vec<&Row> = scored
                .iter()
                .copied()
                .filter(|r| r.scene == *scene)
                .collect();
            let sessions = in_order(of_scene.iter().map(|r| r.session.as_str()));
            let value = |r: &Row, k: usize| if k == 0 { r.ape_m } else { r.aoe_deg };
            for (k, (name, unit)) in [("APE", "m"), ("AOE", "degrees")].iter().enumerate() {
                let top = of_scene
                    .iter()
                    .filter_map(|r| value(r, k))
                    .fold(0.0f64, f64::max)
                    .max(1e-3)
                    // Head room for the legend in the upper left.
                    * 1.45;
                let last = sessions.len().saturating_sub(1) as f64;
                let mut chart = ChartBuilder::on(&panels[s * 2 + k])
                    .caption(format!("{scene}: mean {name}"), ("sans-serif", 22))
                    .margin(12)
                    .x_label_area_size(36)
                    .y_label_area_size(60)
                    .build_cartesian_2d(-0.3f64..last + 0.3, 0f64..top)
                    .map_err(draw_error)?;
                let session_at = |x: &f64| {
                    let i = x.round();
                    if (x - i).abs() < 0.05 && i >= 0.0 {
                        sessions.get(i as usize).copied().unwrap_or("").to_string()
                    } else {
                        String::new()
                    }
                };
                chart
                    .configure_mesh()
                    .x_labels(sessions.len().max(2) * 2 + 1)
                    .x_label_formatter(&session_at)
                    .y_desc(*unit)
                    .label_style(("sans-serif", 15))
                    .draw()
                    .map_err(draw_error)?;
                for (l, label) in labels.iter().enumerate() {
                    let points: Vec<(f64, f64)> = of_scene
                        .iter()
                        .filter(|r| r.label() == *label)
                        .filter_map(|r| {
                            let x = sessions.iter().position(|s| *s == r.session)?;
                            Some((x as f64, value(r, k)?))
                        })
                        .collect();
                    if points.is_empty() {
                        continue;
                    }
                    let color = Palette99::pick(l).to_rgba();
                    chart
                        .draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))
                        .map_err(draw_error)?
                        .label(label.as_str())
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                        });
                    chart
                        .draw_series(points.iter().map(|p| Circle::new(*p, 4, color.filled())))
                        .map_err(draw_error)?;
                }
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperLeft)
                    .label_font(("sans-serif", 15))
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .draw()
                    .map_err(draw_error)?;
            }
        }
        root.present().map_err(draw_error)?;
    }
    let mut png_bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut png_bytes, width, height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header()?;
        writer.write_image_data(&pixels)?;
        writer.finish()?;
    }
    evsbox_dataset::durable::write_atomic(path, &png_bytes).map_err(|source| PlotError::Write {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(scene: &str, session: &str, method: &str, ape: Option<f64>) -> Row {
        crate::eval_localization::row_for_tests(
            scene,
            session,
            method,
            ape,
            ape.unwrap_or(0.0) * 20.0,
        )
    }

    #[test]
    fn each_method_is_drawn_in_its_own_colour_over_the_sessions() {
        let rows = vec![
            row("office", "week1", "static", Some(0.05)),
            row("office", "week1", "cvpo", Some(0.04)),
            row("office", "month3", "static", Some(0.40)),
            row("office", "month3", "cvpo", Some(0.20)),
            row("atrium", "week1", "static", Some(0.10)),
            row("atrium", "month3", "static", None),
        ];
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("plot.png");
        write_plot(&path, &rows).unwrap();
        let (w, h, _, pixels) = evsbox_dataset::frames::read_png(&path).unwrap();
        assert_eq!((w, h), (2 * PANEL_W, 2 * PANEL_H));
        // Both methods' colours are on the canvas, and the atrium row holds ink too.
        let count = |c: RGBAColor| {
            pixels
                .chunks_exact(3)
                .filter(|p| p[0] == c.0 && p[1] == c.1 && p[2] == c.2)
                .count()
        };
        let (static_colour, cvpo_colour) =
            (Palette99::pick(0).to_rgba(), Palette99::pick(1).to_rgba());
        assert!(count(static_colour) > 200, "{}", count(static_colour));
        assert!(count(cvpo_colour) > 200, "{}", count(cvpo_colour));
        let lower_half_ink = pixels[pixels.len() / 2..]
            .chunks_exact(3)
            .filter(|p| p != &[255, 255, 255])
            .count();
        assert!(lower_half_ink > 1000, "{lower_half_ink}");
        // Nothing scored: no file, a reason.
        let empty = vec![row("office", "week1", "static", None)];
        let none = dir.path().join("none.png");
        assert!(matches!(write_plot(&none, &empty), Err(PlotError::Empty)));
        assert!(!none.exists());
    }
}
