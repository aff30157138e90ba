//! A PNG plot of jitter over time: one dot per paired frame (x: frame, y: jitter µs), with
//! the zero line and the ±p99 band, on a white canvas. Enough to see drift, bursts and load.
//!
//! Owns: rasterizing the points. Never: depends on a plotting stack.

use std::path::Path;

use crate::simulation::FrameTiming;

/// Why the plot was not written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The file could not be created.
    #[error("{path}")]
    Create {
        /// File.
        path: std::path::PathBuf,
        /// The OS's reason.
        #[source]
        source: std::io::Error,
    },
    /// Encoding or writing the PNG failed.
    #[error("writing the PNG")]
    Encode(#[from] png::EncodingError),
}

const W: usize = 1200;
const H: usize = 400;

/// Writes the plot of `timings` (jitter) to `path`.
pub fn write_jitter_plot(path: &Path, timings: &[FrameTiming], p99: f64) -> Result<(), PlotError> {
    let mut rgb = vec![255u8; W * H * 3];
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        if x < W && y < H {
            rgb[(y * W + x) * 3..(y * W + x) * 3 + 3].copy_from_slice(&c);
        }
    };
    let scale = timings
        .iter()
        .map(|t| t.jitter_us.abs())
        .fold(p99.max(1.0), f64::max)
        * 1.1;
    let y_of = |v: f64| ((H as f64 / 2.0) - v / scale * (H as f64 / 2.0 - 10.0)) as usize;
    for x in 0..W {
        put(x, y_of(0.0), [160, 160, 160]);
        put(x, y_of(p99), [230, 170, 170]);
        put(x, y_of(-p99), [230, 170, 170]);
    }
    let last = timings.last().map_or(1, |t| t.frame_id.max(1));
    for t in timings {
        let x = (t.frame_id as f64 / last as f64 * (W - 1) as f64) as usize;
        let y = y_of(t.jitter_us);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            put(x + dx, y + dy, [30, 80, 200]);
        }
    }
    let file = std::fs::File::create(path).map_err(|source| PlotError::Create {
        path: path.to_path_buf(),
        source,
    })?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), W as u32, H as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&rgb)?;
    Ok(writer.finish()?)
}
