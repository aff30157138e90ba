//! Moving-object detection on the event count image (the classical backend's first step):
//! the image is cut into square cells, a cell is active when it holds clearly more events than
//! background noise explains, active cells are closed by one cell and grouped by 8-connected
//! components, and each component large enough becomes a box.
//!
//! Owns: detection from event density. Never: identities over time (`tracking.rs`).

use serde::Deserialize;

/// An axis-aligned box in pixels: left, top, width, height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundingBox {
    /// Left, px.
    pub x: f32,
    /// Top, px.
    pub y: f32,
    /// Width, px.
    pub w: f32,
    /// Height, px.
    pub h: f32,
}

impl BoundingBox {
    /// Intersection over union.
    pub fn iou(&self, other: &BoundingBox) -> f32 {
        let x0 = self.x.max(other.x);
        let y0 = self.y.max(other.y);
        let x1 = (self.x + self.w).min(other.x + other.w);
        let y1 = (self.y + self.h).min(other.y + other.h);
        let inter = (x1 - x0).max(0.0) * (y1 - y0).max(0.0);
        let union = self.w * self.h + other.w * other.h - inter;
        if union <= 0.0 {
            0.0
        } else {
            inter / union
        }
    }

    /// Centre.
    pub fn centre(&self) -> (f32, f32) {
        (self.x + self.w / 2.0, self.y + self.h / 2.0)
    }
}

/// A detection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Its box.
    pub bbox: BoundingBox,
    /// Events in it.
    pub events: u32,
    /// Share of its cells that are active, 0..1.
    pub score: f32,
    /// Cut out of a larger blob by the tracker (never starts a track of its own).
    pub split: bool,
}

/// Knobs of the detector (`[tracker]` keys).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectorConfig {
    /// Cell side as a fraction of the image width (1/160 = 8 px at 1280).
    pub cell_fraction: f32,
    /// A cell is active with at least this many events …
    pub min_cell_events: u32,
    /// … and this many times the mean events per cell of the frame.
    pub density_factor: f32,
    /// Fewest active cells in an object.
    pub min_cells: usize,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            cell_fraction: 1.0 / 160.0,
            min_cell_events: 3,
            density_factor: 4.0,
            min_cells: 6,
        }
    }
}

/// Detects moving objects in an event `counts` image of `width`×`height`.
pub fn detect(
    counts: &[u16],
    width: usize,
    height: usize,
    config: &DetectorConfig,
) -> Vec<Detection> {
    if counts.len() != width * height || width == 0 || height == 0 {
        return Vec::new();
    }
    let cell = ((width as f32 * config.cell_fraction).round() as usize).max(2);
    let (cw, ch) = (width.div_ceil(cell), height.div_ceil(cell));
    let mut sums = vec![0u32; cw * ch];
    for y in 0..height {
        let row = &counts[y * width..(y + 1) * width];
        let crow = &mut sums[(y / cell) * cw..(y / cell + 1) * cw];
        // One slice per cell: no division per pixel, and a sum the compiler vectorizes.
        for (sum, chunk) in crow.iter_mut().zip(row.chunks(cell)) {
            *sum += chunk.iter().map(|&c| c as u32).sum::<u32>();
        }
    }
    let mean = sums.iter().map(|&s| s as f64).sum::<f64>() / sums.len() as f64;
    let threshold = (config.min_cell_events as f64).max(mean * config.density_factor as f64);
    let active: Vec<bool> = sums.iter().map(|&s| s as f64 >= threshold).collect();
    // Closing by one cell joins the fragments of one textured object.
    let at = |v: &[bool], x: i64, y: i64| {
        x >= 0
            && y >= 0
            && (x as usize) < cw
            && (y as usize) < ch
            && v[y as usize * cw + x as usize]
    };
    let mut dilated = vec![false; cw * ch];
    for y in 0..ch as i64 {
        for x in 0..cw as i64 {
            dilated[y as usize * cw + x as usize] =
                (-1..=1).any(|dy| (-1..=1).any(|dx| at(&active, x + dx, y + dy)));
        }
    }
    let mut closed = vec![false; cw * ch];
    for y in 0..ch as i64 {
        for x in 0..cw as i64 {
            closed[y as usize * cw + x as usize] = (-1..=1).all(|dy| {
                (-1..=1).all(|dx| {
                    let (xx, yy) = (x + dx, y + dy);
                    !(xx >= 0 && yy >= 0 && (xx as usize) < cw && (yy as usize) < ch)
                        || dilated[yy as usize * cw + xx as usize]
                })
            });
        }
    }
    // 8-connected components of the closed mask.
    let mut label = vec![0u32; cw * ch];
    let mut detections = Vec::new();
    let mut stack = Vec::new();
    let mut next = 0u32;
    for start in 0..cw * ch {
        if !closed[start] || label[start] != 0 {
            continue;
        }
        next += 1;
        label[start] = next;
        stack.push(start);
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
        let (mut cells, mut active_cells, mut events) = (0usize, 0usize, 0u32);
        while let Some(i) = stack.pop() {
            let (x, y) = (i % cw, i / cw);
            cells += 1;
            if active[i] {
                active_cells += 1;
                events += sums[i];
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                    if xx < 0 || yy < 0 || xx as usize >= cw || yy as usize >= ch {
                        continue;
                    }
                    let j = yy as usize * cw + xx as usize;
                    if closed[j] && label[j] == 0 {
                        label[j] = next;
                        stack.push(j);
                    }
                }
            }
        }
        if active_cells < config.min_cells || x0 == usize::MAX {
            continue;
        }
        let bbox = BoundingBox {
            x: (x0 * cell) as f32,
            y: (y0 * cell) as f32,
            w: (((x1 + 1) * cell).min(width) - x0 * cell) as f32,
            h: (((y1 + 1) * cell).min(height) - y0 * cell) as f32,
        };
        detections.push(Detection {
            bbox,
            events,
            score: active_cells as f32 / cells.max(1) as f32,
            split: false,
        });
    }
    detections
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_blobs_and_noise_give_two_boxes() {
        let (w, h) = (320, 180);
        let mut counts = vec![0u16; w * h];
        let mut s = 7u64;
        for _ in 0..400 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            counts[(s >> 33) as usize % (w * h)] += 1;
        }
        for (x0, y0, bw, bh) in [(40usize, 30usize, 20usize, 50usize), (200, 60, 30, 70)] {
            for y in y0..y0 + bh {
                for x in x0..x0 + bw {
                    if (x + y) % 3 != 0 {
                        counts[y * w + x] += 2;
                    }
                }
            }
        }
        let found = detect(&counts, w, h, &DetectorConfig::default());
        assert_eq!(found.len(), 2, "{found:?}");
        let truth = [
            BoundingBox {
                x: 40.0,
                y: 30.0,
                w: 20.0,
                h: 50.0,
            },
            BoundingBox {
                x: 200.0,
                y: 60.0,
                w: 30.0,
                h: 70.0,
            },
        ];
        for t in &truth {
            assert!(
                found.iter().any(|d| d.bbox.iou(t) > 0.8),
                "{t:?} not found in {found:?}"
            );
        }
    }

    #[test]
    fn iou_of_known_boxes() {
        let a = BoundingBox {
            x: 0.0,
            y: 0.0,
            w: 10.0,
            h: 10.0,
        };
        let b = BoundingBox {
            x: 5.0,
            y: 0.0,
            w: 10.0,
            h: 10.0,
        };
        assert!((a.iou(&b) - 50.0 / 150.0).abs() < 1e-6);
        assert_eq!(a.iou(&BoundingBox { x: 20.0, ..a }), 0.0);
    }
}
