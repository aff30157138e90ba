//! Moving-object detection on the event count image (the classical backend's first step):
//! the image is cut into square cells, a cell is active when it holds clearly more events than
//! background noise explains, active cells closer than `join_cells` empty cells belong to one
//! object (a textured person fires only where its texture has edges, so its events come in
//! fragments), and each group large enough becomes a box, tightened to the pixel rows and
//! columns that hold its events (cells alone would round small, far people to a cell).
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
    /// Area the two boxes share, px².
    pub fn intersection(&self, other: &BoundingBox) -> f32 {
        let x0 = self.x.max(other.x);
        let y0 = self.y.max(other.y);
        let x1 = (self.x + self.w).min(other.x + other.w);
        let y1 = (self.y + self.h).min(other.y + other.h);
        (x1 - x0).max(0.0) * (y1 - y0).max(0.0)
    }

    /// The smallest box holding both.
    pub fn enclosing(&self, other: &BoundingBox) -> BoundingBox {
        let x0 = self.x.min(other.x);
        let y0 = self.y.min(other.y);
        BoundingBox {
            x: x0,
            y: y0,
            w: (self.x + self.w).max(other.x + other.w) - x0,
            h: (self.y + self.h).max(other.y + other.h) - y0,
        }
    }

    /// Intersection over union.
    pub fn iou(&self, other: &BoundingBox) -> f32 {
        let inter = self.intersection(other);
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
    /// The colours of what it shows in the RGB frame, where the RGB check measured them.
    pub appearance: Option<Appearance>,
}

/// Bins per colour channel of an [`Appearance`].
pub const APPEARANCE_LEVELS: usize = 4;
const APPEARANCE_BINS: usize = APPEARANCE_LEVELS * APPEARANCE_LEVELS * APPEARANCE_LEVELS;

/// What a person looks like: the normalized histogram of the RGB colours of their foreground
/// pixels, 4 levels a channel (clothes differ in colour far more than a person's look moves
/// between frames; finer bins would split one shirt's noise and shading).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Appearance(pub [f32; APPEARANCE_BINS]);

impl Appearance {
    /// The histogram of `pixels` (RGB triplets); None for none.
    pub fn of(pixels: impl Iterator<Item = [u8; 3]>) -> Option<Self> {
        let mut bins = [0f32; APPEARANCE_BINS];
        let mut n = 0usize;
        let level = |v: u8| v as usize * APPEARANCE_LEVELS / 256;
        for [r, g, b] in pixels {
            bins[(level(r) * APPEARANCE_LEVELS + level(g)) * APPEARANCE_LEVELS + level(b)] += 1.0;
            n += 1;
        }
        if n == 0 {
            return None;
        }
        bins.iter_mut().for_each(|v| *v /= n as f32);
        Some(Self(bins))
    }

    /// The Bhattacharyya coefficient of two histograms: 1 for the same colours, 0 for none
    /// shared.
    pub fn similarity(&self, other: &Appearance) -> f32 {
        self.0
            .iter()
            .zip(&other.0)
            .map(|(a, b)| (a * b).sqrt())
            .sum()
    }

    /// `self` moved a share `rate` of the way to `other` (a track's look, updated as it goes).
    pub fn blend(&mut self, other: &Appearance, rate: f32) {
        for (a, b) in self.0.iter_mut().zip(&other.0) {
            *a += rate * (b - *a);
        }
    }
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
    /// Active cells separated by at most this many empty cells are one object.
    pub join_cells: usize,
    /// A blob is cut where its column (or row) profile falls below this share of the lower of
    /// the humps on either side.
    pub valley_ratio: f32,
    /// Share of an object's events trimmed from each side when its box is tightened to pixels
    /// (drops the isolated noise events that a cell box would include).
    pub trim_fraction: f32,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            cell_fraction: 1.0 / 160.0,
            min_cell_events: 3,
            density_factor: 4.0,
            min_cells: 6,
            join_cells: 2,
            valley_ratio: 0.05,
            trim_fraction: 0.02,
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
    detect_with_scale(counts, width, height, config, None)
}

/// How tall a person standing at an image point is, px: from the box↔floor registration,
/// when the box has one ([`PersonScale`]).
pub trait PersonHeight {
    /// Height in pixels of a person whose feet are at (`x`, `y`) of the event image; None
    /// where that pixel's ray does not meet the floor.
    fn height_px(&self, x: f32, y: f32) -> Option<f32>;
}

/// [`detect`], cutting blobs taller than one person standing where the blob's bottom is
/// (one person in front of another: the far one's body shows above the near one's head).
pub fn detect_with_scale(
    counts: &[u16],
    width: usize,
    height: usize,
    config: &DetectorConfig,
    scale: Option<&dyn PersonHeight>,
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
    // Dilating by `join_cells` joins fragments whose gap is at most 2 × join_cells cells;
    // boxes are then taken from the active cells only, so the dilation does not grow them.
    let reach = config.join_cells as i64;
    let mut joined = vec![false; cw * ch];
    for y in 0..ch as i64 {
        for x in 0..cw as i64 {
            if !active[y as usize * cw + x as usize] {
                continue;
            }
            for yy in (y - reach).max(0)..=(y + reach).min(ch as i64 - 1) {
                for xx in (x - reach).max(0)..=(x + reach).min(cw as i64 - 1) {
                    joined[yy as usize * cw + xx as usize] = true;
                }
            }
        }
    }
    // 8-connected components of the joined mask.
    let mut label = vec![false; cw * ch];
    let mut detections = Vec::new();
    let mut stack = Vec::new();
    for start in 0..cw * ch {
        if !joined[start] || label[start] {
            continue;
        }
        label[start] = true;
        stack.push(start);
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
        let (mut cells, mut active_cells) = (0usize, 0usize);
        while let Some(i) = stack.pop() {
            let (x, y) = (i % cw, i / cw);
            cells += 1;
            if active[i] {
                active_cells += 1;
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
            for yy in y.saturating_sub(1)..=(y + 1).min(ch - 1) {
                for xx in x.saturating_sub(1)..=(x + 1).min(cw - 1) {
                    let j = yy * cw + xx;
                    if joined[j] && !label[j] {
                        label[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if active_cells < config.min_cells || x0 == usize::MAX {
            continue;
        }
        let cell_box = PixelRect {
            x0: x0 * cell,
            y0: y0 * cell,
            x1: ((x1 + 1) * cell).min(width),
            y1: ((y1 + 1) * cell).min(height),
        };
        let score = active_cells as f32 / cells.max(1) as f32;
        let sums = RectSums::new(counts, width, cell_box);
        let mut pieces = Vec::new();
        split_at_valleys(&sums, width, cell_box, config, scale, 3, &mut pieces);
        for rect in pieces {
            let (bbox, events) = tighten(&sums, &rect, config.trim_fraction);
            if bbox.w >= 2.0 && bbox.h >= 2.0 {
                detections.push(Detection {
                    bbox,
                    events,
                    score,
                    split: false,
                    appearance: None,
                });
            }
        }
    }
    detections
}

/// Half-open pixel rectangle.
#[derive(Debug, Clone, Copy)]
struct PixelRect {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
}

impl PixelRect {
    fn cut_columns(self, x: usize) -> (PixelRect, PixelRect) {
        (PixelRect { x1: x, ..self }, PixelRect { x0: x, ..self })
    }

    fn cut_rows(self, y: usize) -> (PixelRect, PixelRect) {
        (PixelRect { y1: y, ..self }, PixelRect { y0: y, ..self })
    }
}

/// Running sums over one component's box, read once: every row or column profile of a
/// rectangle inside it then costs its side, not its area (the valley search cuts a merged
/// blob several times).
struct RectSums {
    area: PixelRect,
    /// Per column, sums down the rows: (h + 1) × w.
    down: Vec<u32>,
    /// Per row, sums along the columns: h × (w + 1).
    along: Vec<u32>,
}

impl RectSums {
    fn new(counts: &[u16], width: usize, area: PixelRect) -> Self {
        let (w, h) = (area.x1 - area.x0, area.y1 - area.y0);
        let mut down = vec![0u32; (h + 1) * w];
        let mut along = vec![0u32; h * (w + 1)];
        for y in 0..h {
            let line = &counts[(area.y0 + y) * width + area.x0..(area.y0 + y) * width + area.x1];
            let mut acc = 0u32;
            for (x, &c) in line.iter().enumerate() {
                acc += c as u32;
                along[y * (w + 1) + x + 1] = acc;
                down[(y + 1) * w + x] = down[y * w + x] + c as u32;
            }
        }
        Self { area, down, along }
    }

    /// Row and column sums inside `rect` (which lies inside the area).
    fn profiles(&self, rect: &PixelRect) -> (Vec<u32>, Vec<u32>) {
        let w = self.area.x1 - self.area.x0;
        let (x0, x1) = (rect.x0 - self.area.x0, rect.x1 - self.area.x0);
        let (y0, y1) = (rect.y0 - self.area.y0, rect.y1 - self.area.y0);
        let columns = (x0..x1)
            .map(|x| self.down[y1 * w + x] - self.down[y0 * w + x])
            .collect();
        let rows = (y0..y1)
            .map(|y| self.along[y * (w + 1) + x1] - self.along[y * (w + 1) + x0])
            .collect();
        (rows, columns)
    }
}

/// Where two people stand side by side (or one behind the other) in the image, their events
/// form one blob whose column (or row) profile has a deep valley between two humps: the blob
/// is cut there, and each side again, up to `depth` times. Rows need sides twice as long
/// (people are taller than wide). Measured on the synthetic venues, cutting rows as well
/// raises recall in the crowded office from 0.27 to 0.37 and costs nothing elsewhere.
fn split_at_valleys(
    sums: &RectSums,
    width: usize,
    rect: PixelRect,
    config: &DetectorConfig,
    scale: Option<&dyn PersonHeight>,
    depth: u32,
    out: &mut Vec<PixelRect>,
) {
    let (rows, columns) = sums.profiles(&rect);
    if depth > 0 {
        // A side narrower than three cells is a limb or texture, not a person.
        let min_side = (width as f32 * config.cell_fraction * 3.0).round().max(3.0) as usize;
        let cut = deepest_valley(&columns, min_side, config.valley_ratio)
            .map(|at| rect.cut_columns(rect.x0 + at))
            .or_else(|| {
                deepest_valley(&rows, min_side * 2, config.valley_ratio)
                    .map(|at| rect.cut_rows(rect.y0 + at))
            });
        // A blob much taller than a person standing at its bottom row holds the near person
        // and, above their head, someone farther away: cut just above the near one's head.
        let cut = cut.or_else(|| {
            let (bbox, _) = tighten(sums, &rect, config.trim_fraction);
            let bottom = bbox.y + bbox.h;
            let expected = scale?.height_px(bbox.x + bbox.w / 2.0, bottom)?;
            if bbox.h <= MERGED_HEIGHT * expected {
                return None;
            }
            let at = (bottom - expected * HEAD_ROOM).round().max(0.0) as usize;
            (at >= rect.y0 + min_side && at + min_side <= rect.y1).then(|| rect.cut_rows(at))
        });
        if let Some((first, second)) = cut {
            split_at_valleys(sums, width, first, config, scale, depth - 1, out);
            split_at_valleys(sums, width, second, config, scale, depth - 1, out);
            return;
        }
    }
    out.push(rect);
}

/// A blob this many times a standing person's height holds more than one person: the
/// tallest adults are 1.1× the 1.75 m of [`PersonScale`], a raised arm adds 0.2×.
const MERGED_HEIGHT: f32 = 1.35;
/// Where the cut goes above the near person's expected head, as a share of their height
/// (their own height may be up to 1.1× the expected).
const HEAD_ROOM: f32 = 1.1;

/// Index of the deepest valley of the smoothed `profile` that is below `valley_ratio` × the
/// lower of the two humps around it, with at least `min_side` entries on each side.
fn deepest_valley(profile: &[u32], min_side: usize, valley_ratio: f32) -> Option<usize> {
    let n = profile.len();
    if n < 2 * min_side + 1 {
        return None;
    }
    // Three-tap box smoothing: one empty column inside a person is texture, not a gap.
    let smooth: Vec<u32> = (0..n)
        .map(|i| profile[i.saturating_sub(1)] + profile[i] + profile[(i + 1).min(n - 1)])
        .collect();
    // Highest hump left of and right of each entry, in one pass each.
    let mut left_max = vec![0u32; n];
    let mut right_max = vec![0u32; n];
    for i in 1..n {
        left_max[i] = left_max[i - 1].max(smooth[i - 1]);
    }
    for i in (0..n - 1).rev() {
        right_max[i] = right_max[i + 1].max(smooth[i + 1]);
    }
    let mut best: Option<(usize, f32)> = None;
    for v in min_side..n - min_side {
        let (left, right) = (left_max[v], right_max[v]);
        let hump = left.min(right) as f32;
        let depth = smooth[v] as f32 / hump.max(1.0);
        if hump > 0.0 && depth <= valley_ratio && best.is_none_or(|(_, d)| depth < d) {
            best = Some((v, depth));
        }
    }
    best.map(|(v, _)| v)
}

/// The box inside `rect` that keeps all but `trim` of its events on each side, and the events
/// inside `rect`.
fn tighten(sums: &RectSums, rect: &PixelRect, trim: f32) -> (BoundingBox, u32) {
    let (rows, columns) = sums.profiles(rect);
    let total: u32 = rows.iter().sum();
    let cut = (total as f32 * trim).floor() as u32;
    let span = |sums: &[u32]| {
        let (mut low, mut acc) = (0usize, 0u32);
        while low + 1 < sums.len() && acc + sums[low] <= cut {
            acc += sums[low];
            low += 1;
        }
        let (mut high, mut acc) = (sums.len() - 1, 0u32);
        while high > low && acc + sums[high] <= cut {
            acc += sums[high];
            high -= 1;
        }
        (low, high + 1)
    };
    let (cx0, cx1) = span(&columns);
    let (ry0, ry1) = span(&rows);
    (
        BoundingBox {
            x: (rect.x0 + cx0) as f32,
            y: (rect.y0 + ry0) as f32,
            w: (cx1 - cx0) as f32,
            h: (ry1 - ry0) as f32,
        },
        total,
    )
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

    fn image_with(blobs: &[(usize, usize, usize, usize)]) -> (Vec<u16>, usize, usize) {
        let (w, h) = (320, 180);
        let mut counts = vec![0u16; w * h];
        for &(x0, y0, bw, bh) in blobs {
            for y in y0..y0 + bh {
                for x in x0..x0 + bw {
                    counts[y * w + x] = 2;
                }
            }
        }
        (counts, w, h)
    }

    /// A person is 50 px tall wherever they stand (a stand-in for the floor projection).
    struct FiftyPixels;
    impl PersonHeight for FiftyPixels {
        fn height_px(&self, _x: f32, _y: f32) -> Option<f32> {
            Some(50.0)
        }
    }

    #[test]
    fn a_blob_taller_than_a_person_is_cut_above_the_near_ones_head() {
        // A near person (14 × 50) and, above their head, the upper body of someone farther
        // away (12 × 30): one blob of events, 78 px tall.
        let (counts, w, h) = image_with(&[(100, 100, 14, 50), (101, 72, 12, 30)]);
        let config = DetectorConfig::default();
        let whole = detect(&counts, w, h, &config);
        assert_eq!(whole.len(), 1, "{whole:?}");
        let cut = detect_with_scale(&counts, w, h, &config, Some(&FiftyPixels));
        assert_eq!(cut.len(), 2, "{cut:?}");
        let near = cut
            .iter()
            .max_by(|a, b| a.bbox.y.total_cmp(&b.bbox.y))
            .unwrap();
        let far = cut
            .iter()
            .min_by(|a, b| a.bbox.y.total_cmp(&b.bbox.y))
            .unwrap();
        assert!((near.bbox.y + near.bbox.h - 150.0).abs() <= 1.0, "{near:?}");
        assert!(near.bbox.h >= 48.0 && near.bbox.h <= 56.0, "{near:?}");
        assert!((far.bbox.y - 72.0).abs() <= 1.0, "{far:?}");
        // One person alone, as tall as expected, is left whole.
        let (counts, w, h) = image_with(&[(100, 100, 14, 50)]);
        assert_eq!(
            detect_with_scale(&counts, w, h, &config, Some(&FiftyPixels)).len(),
            1
        );
    }

    #[test]
    fn boxes_are_tight_to_the_pixels_not_rounded_to_cells() {
        let (counts, w, h) = image_with(&[(41, 31, 19, 49)]);
        let found = detect(&counts, w, h, &DetectorConfig::default());
        assert_eq!(found.len(), 1, "{found:?}");
        assert_eq!(
            found[0].bbox,
            BoundingBox {
                x: 41.0,
                y: 31.0,
                w: 19.0,
                h: 49.0
            }
        );
        assert_eq!(found[0].events, 19 * 49 * 2);
    }

    #[test]
    fn fragments_of_one_person_join_and_neighbours_are_cut_at_the_valley() {
        // One person whose texture fires in three bands with 1-px gaps: one object.
        let (counts, w, h) = image_with(&[(40, 30, 14, 12), (40, 43, 14, 12), (40, 56, 14, 12)]);
        let found = detect(&counts, w, h, &DetectorConfig::default());
        assert_eq!(found.len(), 1, "{found:?}");
        assert_eq!(found[0].bbox.h, 38.0);
        // Two people 4 px apart: the dilation joins them, the column valley separates them.
        let (counts, w, h) = image_with(&[(100, 40, 12, 40), (116, 42, 12, 40)]);
        let mut found = detect(&counts, w, h, &DetectorConfig::default());
        found.sort_by(|a, b| a.bbox.x.total_cmp(&b.bbox.x));
        assert_eq!(found.len(), 2, "{found:?}");
        assert_eq!((found[0].bbox.x, found[0].bbox.w), (100.0, 12.0));
        assert_eq!((found[1].bbox.x, found[1].bbox.w), (116.0, 12.0));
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
