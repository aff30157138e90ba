//! The RGB check of the classical backend: the box's RGB camera is stationary, so a running
//! per-pixel background (mean and variance of the gray level) tells which RGB pixels show
//! something that is not the venue. An event blob is confirmed when the RGB pixels behind its
//! box hold enough foreground: event bursts that nothing visible explains (sensor noise
//! bursts, flicker the RGB exposure averages out) never become tracks. The same foreground
//! says what an event box is part of (a person whose limbs alone fired: `complete`) and what
//! colours it wears (`appearance`).
//!
//! Owns: the background model and the event-box ↔ RGB-box mapping. Never: detection, or
//! storing any image of a person (a colour histogram is all that leaves it).

use nalgebra::Point2;

use evsbox_vision::calibration::{scale_camera, CalibrationSet};

use crate::detect::{Appearance, BoundingBox};

/// Knobs (`[tracker]` keys).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConfirmSettings {
    /// Least share of foreground pixels in a detection's RGB box.
    pub min_foreground: f32,
    /// Frames before the background is trusted (until then every detection passes).
    pub warm_up_frames: u32,
    /// A pixel is foreground beyond this many standard deviations from its mean.
    pub sigmas: f32,
    /// Learning rate of background pixels.
    pub learning_rate: f32,
    /// Grow each detection to the RGB foreground it is part of ([`RgbConfirm::complete`]).
    pub complete_boxes: bool,
    /// Measure each detection's colours ([`RgbConfirm::appearance`]), by which the tracker
    /// brings lost tracks back.
    pub appearance: bool,
}

impl Default for ConfirmSettings {
    fn default() -> Self {
        Self {
            min_foreground: 0.05,
            warm_up_frames: 10,
            sigmas: 3.0,
            learning_rate: 0.05,
            complete_boxes: true,
            appearance: true,
        }
    }
}

/// Smallest standard deviation of a background pixel, gray levels (sensor noise floor).
const MIN_SIGMA: f32 = 4.0;
/// Foreground pixels still learn, slowly: a parked object becomes background in ~30 s.
const FOREGROUND_RATE: f32 = 0.001;
/// Frames (1 s at 30 Hz) within which a foreground pixel must have changed to count as part of
/// someone (see [`RgbConfirm::lively`]).
const LIVELY_FRAMES: u8 = 30;
/// Fewest foreground pixels whose colours say what someone wears (4 levels a channel, 64 bins).
const MIN_APPEARANCE_PIXELS: usize = 20;

/// How event boxes map into the RGB plane.
#[derive(Debug, Clone)]
pub enum BoxMapping {
    /// With the calibration: box corners through the event camera's rays, the event↔RGB
    /// extrinsics at `depth_m`, into the RGB camera.
    Calibrated {
        /// The box's calibration (full-size cameras).
        calibration: Box<CalibrationSet>,
        /// Depth the corners are placed at, m (the parallax of a few cm is a pixel or two
        /// beyond a few metres; the margin covers the rest).
        depth_m: f64,
    },
    /// Without: the two cameras are taken to share their field of view (image fractions).
    SameView,
}

impl BoxMapping {
    /// The rectangle (x0, y0, x1, y1) of the RGB image of `rgb_size` that shows what the event
    /// box shows (not clamped; x0 > x1 when no corner projects).
    pub fn map_box(
        &self,
        bbox: &BoundingBox,
        event_size: (usize, usize),
        rgb_size: (usize, usize),
    ) -> (f64, f64, f64, f64) {
        let (rw, rh) = rgb_size;
        let corners = [
            (bbox.x, bbox.y),
            (bbox.x + bbox.w, bbox.y),
            (bbox.x, bbox.y + bbox.h),
            (bbox.x + bbox.w, bbox.y + bbox.h),
        ];
        let mapped: Vec<(f64, f64)> = match self {
            BoxMapping::SameView => corners
                .iter()
                .map(|&(x, y)| {
                    (
                        x as f64 / event_size.0 as f64 * rw as f64,
                        y as f64 / event_size.1 as f64 * rh as f64,
                    )
                })
                .collect(),
            BoxMapping::Calibrated {
                calibration,
                depth_m,
            } => {
                let event = scale_camera(
                    &calibration.event,
                    (event_size.0 as u32, event_size.1 as u32),
                );
                let rgb = scale_camera(&calibration.rgb, (rw as u32, rh as u32));
                let rgb_from_event = calibration.event_from_rgb.inverse();
                corners
                    .iter()
                    .filter_map(|&(x, y)| {
                        let ray = event.ray(&Point2::new(x as f64, y as f64));
                        let p = rgb_from_event * nalgebra::Point3::from(ray / ray.z * *depth_m);
                        rgb.project(&p).map(|q| (q.x, q.y))
                    })
                    .collect()
            }
        };
        bounds(&mapped)
    }

    /// The event box that shows what the RGB rectangle (x0, y0, x1, y1) of an image of
    /// `rgb_size` shows: [`BoxMapping::map_box`] the other way. None where no corner projects.
    pub fn unmap_box(
        &self,
        rect: (f64, f64, f64, f64),
        event_size: (usize, usize),
        rgb_size: (usize, usize),
    ) -> Option<BoundingBox> {
        let (x0, y0, x1, y1) = rect;
        let corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)];
        let (ew, eh) = (event_size.0 as f64, event_size.1 as f64);
        let mapped: Vec<(f64, f64)> = match self {
            BoxMapping::SameView => corners
                .iter()
                .map(|&(x, y)| (x / rgb_size.0 as f64 * ew, y / rgb_size.1 as f64 * eh))
                .collect(),
            BoxMapping::Calibrated {
                calibration,
                depth_m,
            } => {
                let event = scale_camera(&calibration.event, (ew as u32, eh as u32));
                let rgb = scale_camera(&calibration.rgb, (rgb_size.0 as u32, rgb_size.1 as u32));
                corners
                    .iter()
                    .filter_map(|&(x, y)| {
                        let ray = rgb.ray(&Point2::new(x, y));
                        let p = calibration.event_from_rgb
                            * nalgebra::Point3::from(ray / ray.z * *depth_m);
                        event.project(&p).map(|q| (q.x, q.y))
                    })
                    .collect()
            }
        };
        if mapped.is_empty() {
            return None;
        }
        let (bx0, by0, bx1, by1) = bounds(&mapped);
        Some(BoundingBox {
            x: bx0 as f32,
            y: by0 as f32,
            w: (bx1 - bx0) as f32,
            h: (by1 - by0) as f32,
        })
    }
}

/// The rectangle (x0, y0, x1, y1) around `points` (x0 > x1 for none).
fn bounds(points: &[(f64, f64)]) -> (f64, f64, f64, f64) {
    points.iter().fold(
        (f64::MAX, f64::MAX, f64::MIN, f64::MIN),
        |(x0, y0, x1, y1), &(x, y)| (x0.min(x), y0.min(y), x1.max(x), y1.max(y)),
    )
}

/// Background model and confirmation.
pub struct RgbConfirm {
    settings: ConfirmSettings,
    mapping: BoxMapping,
    size: (usize, usize),
    mean: Vec<f32>,
    variance: Vec<f32>,
    foreground: Vec<bool>,
    /// Per pixel: frames since it last changed from the frame before by more than the
    /// foreground threshold (saturating; 255 until it first does), and its last gray level.
    unchanged: Vec<u8>,
    previous: Vec<u8>,
    frames: u32,
    /// Detections dropped by the check so far.
    pub rejected: u64,
}

impl RgbConfirm {
    /// A check with `settings` and `mapping`.
    pub fn new(settings: ConfirmSettings, mapping: BoxMapping) -> Self {
        Self {
            settings,
            mapping,
            size: (0, 0),
            mean: Vec::new(),
            variance: Vec::new(),
            foreground: Vec::new(),
            unchanged: Vec::new(),
            previous: Vec::new(),
            frames: 0,
            rejected: 0,
        }
    }

    /// Its settings.
    pub fn settings(&self) -> &ConfirmSettings {
        &self.settings
    }

    /// Whether pixel `k` is foreground that changed within the last `LIVELY_FRAMES`: what
    /// stood in the first frame and has left shows the true background there, far from the
    /// mean the model started from, and stays foreground for ~30 s — a ghost, which has not
    /// changed since it appeared. A person, even one standing, moves a little.
    fn lively(&self, k: usize) -> bool {
        self.foreground[k] && self.unchanged[k] <= LIVELY_FRAMES
    }

    /// Whether the background is trusted yet.
    pub fn ready(&self) -> bool {
        self.frames >= self.settings.warm_up_frames
    }

    /// Updates the background with a gray frame and marks its foreground.
    pub fn update(&mut self, gray: &[u8], width: usize, height: usize) {
        if self.size != (width, height) || self.mean.len() != gray.len() {
            self.size = (width, height);
            self.mean = gray.iter().map(|&v| v as f32).collect();
            self.variance = vec![MIN_SIGMA * MIN_SIGMA; gray.len()];
            self.foreground = vec![false; gray.len()];
            self.unchanged = vec![u8::MAX; gray.len()];
            self.previous = gray.to_vec();
            self.frames = 1;
            return;
        }
        let k2 = self.settings.sigmas * self.settings.sigmas;
        for (((((&v, mean), variance), fg), unchanged), previous) in gray
            .iter()
            .zip(&mut self.mean)
            .zip(&mut self.variance)
            .zip(&mut self.foreground)
            .zip(&mut self.unchanged)
            .zip(&mut self.previous)
        {
            let threshold = k2 * variance.max(MIN_SIGMA * MIN_SIGMA);
            let step = v as f32 - *previous as f32;
            *unchanged = if step * step > threshold {
                0
            } else {
                unchanged.saturating_add(1)
            };
            *previous = v;
            let d = v as f32 - *mean;
            *fg = d * d > threshold;
            let rate = if *fg {
                FOREGROUND_RATE
            } else {
                self.settings.learning_rate
            };
            *mean += rate * d;
            *variance += rate * (d * d - *variance);
        }
        self.frames = self.frames.saturating_add(1);
    }

    /// The RGB rectangle (x0, y0, x1, y1) behind an event box, grown by a fifth on each side.
    fn rgb_rect(
        &self,
        bbox: &BoundingBox,
        event_size: (usize, usize),
    ) -> (usize, usize, usize, usize) {
        let (rw, rh) = self.size;
        let (x0, y0, x1, y1) = self.mapping.map_box(bbox, event_size, self.size);
        if x0 > x1 {
            return (0, 0, 0, 0);
        }
        let (gx, gy) = ((x1 - x0) / 5.0, (y1 - y0) / 5.0);
        let clamp = |v: f64, hi: usize| v.clamp(0.0, hi as f64) as usize;
        (
            clamp(x0 - gx, rw),
            clamp(y0 - gy, rh),
            clamp(x1 + gx, rw),
            clamp(y1 + gy, rh),
        )
    }

    /// Share of foreground RGB pixels behind an event box (1 before the model is ready).
    pub fn foreground_share(&self, bbox: &BoundingBox, event_size: (usize, usize)) -> f32 {
        if !self.ready() {
            return 1.0;
        }
        let (x0, y0, x1, y1) = self.rgb_rect(bbox, event_size);
        let area = (x1.saturating_sub(x0)) * (y1.saturating_sub(y0));
        if area == 0 {
            return 0.0;
        }
        let w = self.size.0;
        let count: usize = (y0..y1)
            .map(|y| {
                self.foreground[y * w + x0..y * w + x1]
                    .iter()
                    .filter(|&&f| f)
                    .count()
            })
            .sum();
        count as f32 / area as f32
    }

    /// The whole of what an event box shows part of: the RGB foreground connected to the
    /// foreground behind the box, within the event rectangle `within`, mapped
    /// back to the event image and joined with the box. A person who stands or walks slowly
    /// fires events on a swinging arm or leg only, while the RGB frame shows all of them;
    /// a box of a limb has no IoU with the person's track or with the person. None before
    /// the background is trusted, or where no foreground lies behind the box.
    pub fn complete(
        &self,
        bbox: &BoundingBox,
        event_size: (usize, usize),
        within: &BoundingBox,
    ) -> Option<BoundingBox> {
        if !self.ready() {
            return None;
        }
        let (rw, rh) = self.size;
        let (bx0, by0, bx1, by1) = self.mapping.map_box(bbox, event_size, self.size);
        let (ox0, oy0, ox1, oy1) = self.mapping.map_box(within, event_size, self.size);
        if bx0 > bx1 || ox0 > ox1 {
            return None;
        }
        let clamp = |v: f64, hi: usize| (v.max(0.0) as usize).min(hi);
        let (wx0, wy0) = (clamp(ox0.min(bx0), rw), clamp(oy0.min(by0), rh));
        let (wx1, wy1) = (clamp(ox1.max(bx1), rw), clamp(oy1.max(by1), rh));
        if wx1 <= wx0 || wy1 <= wy0 {
            return None;
        }
        let (ww, wh) = (wx1 - wx0, wy1 - wy0);
        let at = |x: usize, y: usize| self.lively((wy0 + y) * rw + wx0 + x);
        // Seeds: the foreground behind the box itself.
        let mut seen = vec![false; ww * wh];
        let mut stack: Vec<(usize, usize)> = Vec::new();
        let (sx0, sy0) = (clamp(bx0, rw).max(wx0) - wx0, clamp(by0, rh).max(wy0) - wy0);
        let (sx1, sy1) = (clamp(bx1, rw).min(wx1) - wx0, clamp(by1, rh).min(wy1) - wy0);
        for y in sy0..sy1 {
            for x in sx0..sx1 {
                if at(x, y) {
                    seen[y * ww + x] = true;
                    stack.push((x, y));
                }
            }
        }
        if stack.is_empty() {
            return None;
        }
        // Foreground within two pixels counts as connected: a textured person is foreground
        // only where their texture differs from the background's.
        let (mut fx0, mut fy0, mut fx1, mut fy1) = (ww, wh, 0, 0);
        while let Some((x, y)) = stack.pop() {
            fx0 = fx0.min(x);
            fy0 = fy0.min(y);
            fx1 = fx1.max(x + 1);
            fy1 = fy1.max(y + 1);
            for ny in y.saturating_sub(2)..(y + 3).min(wh) {
                for nx in x.saturating_sub(2)..(x + 3).min(ww) {
                    let k = ny * ww + nx;
                    if !seen[k] && at(nx, ny) {
                        seen[k] = true;
                        stack.push((nx, ny));
                    }
                }
            }
        }
        let rect = (
            (wx0 + fx0) as f64,
            (wy0 + fy0) as f64,
            (wx0 + fx1) as f64,
            (wy0 + fy1) as f64,
        );
        let whole = self.mapping.unmap_box(rect, event_size, self.size)?;
        // The RGB camera may see beyond the event image's edges: what lies there is not in
        // the event box either.
        let (ew, eh) = (event_size.0 as f32, event_size.1 as f32);
        let x0 = bbox.x.min(whole.x.max(0.0));
        let y0 = bbox.y.min(whole.y.max(0.0));
        let x1 = (bbox.x + bbox.w).max((whole.x + whole.w).min(ew));
        let y1 = (bbox.y + bbox.h).max((whole.y + whole.h).min(eh));
        Some(BoundingBox {
            x: x0,
            y: y0,
            w: x1 - x0,
            h: y1 - y0,
        })
    }

    /// The colours of the foreground behind an event box in `rgb` (interleaved RGB of the
    /// frame the model was last updated with). None before the background is trusted, or
    /// with too few foreground pixels to say (`MIN_APPEARANCE_PIXELS`).
    pub fn appearance(
        &self,
        rgb: &[u8],
        bbox: &BoundingBox,
        event_size: (usize, usize),
    ) -> Option<Appearance> {
        let (rw, rh) = self.size;
        if !self.ready() || rgb.len() != rw * rh * 3 {
            return None;
        }
        let (x0, y0, x1, y1) = self.mapping.map_box(bbox, event_size, self.size);
        if x0 > x1 {
            return None;
        }
        let clamp = |v: f64, hi: usize| (v.max(0.0) as usize).min(hi);
        let (x0, y0, x1, y1) = (clamp(x0, rw), clamp(y0, rh), clamp(x1, rw), clamp(y1, rh));
        let pixels: Vec<[u8; 3]> = (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| y * rw + x))
            .filter(|&k| self.lively(k))
            .map(|k| [rgb[3 * k], rgb[3 * k + 1], rgb[3 * k + 2]])
            .collect();
        if pixels.len() < MIN_APPEARANCE_PIXELS {
            return None;
        }
        Appearance::of(pixels.into_iter())
    }

    /// Whether an event box is backed by the RGB frame.
    pub fn confirms(&mut self, bbox: &BoundingBox, event_size: (usize, usize)) -> bool {
        let ok = self.foreground_share(bbox, event_size) >= self.settings.min_foreground;
        if !ok {
            self.rejected += 1;
        }
        ok
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect(x: f32, y: f32, w: f32, h: f32) -> BoundingBox {
        BoundingBox { x, y, w, h }
    }

    fn frame(person_at: Option<(usize, usize)>) -> Vec<u8> {
        let (w, h) = (160usize, 120usize);
        let mut gray: Vec<u8> = (0..w * h).map(|i| (60 + (i * 7) % 40) as u8).collect();
        if let Some((px, py)) = person_at {
            for y in py..py + 30 {
                for x in px..px + 12 {
                    gray[y * w + x] = 220;
                }
            }
        }
        gray
    }

    #[test]
    fn an_event_blob_needs_a_visible_change_behind_it() {
        let mut check = RgbConfirm::new(ConfirmSettings::default(), BoxMapping::SameView);
        for _ in 0..12 {
            check.update(&frame(None), 160, 120);
        }
        assert!(check.ready());
        // A person enters the RGB frame at (40, 50); the event image is twice the size.
        check.update(&frame(Some((40, 50))), 160, 120);
        let on_person = rect(80.0, 100.0, 24.0, 60.0);
        let elsewhere = rect(220.0, 40.0, 24.0, 60.0);
        assert!(check.foreground_share(&on_person, (320, 240)) > 0.5);
        assert!(check.confirms(&on_person, (320, 240)));
        assert!(!check.confirms(&elsewhere, (320, 240)));
        assert_eq!(check.rejected, 1);
    }

    #[test]
    fn a_box_of_a_persons_legs_grows_to_the_whole_person() {
        let mut check = RgbConfirm::new(ConfirmSettings::default(), BoxMapping::SameView);
        for _ in 0..12 {
            check.update(&frame(None), 160, 120);
        }
        // The person stands at (40, 50), 12 × 30 RGB pixels; only their legs fired events
        // (the event image is twice the size: rows 140-160 of it).
        check.update(&frame(Some((40, 50))), 160, 120);
        let legs = rect(82.0, 140.0, 20.0, 20.0);
        let within = rect(60.0, 80.0, 60.0, 100.0);
        let whole = check.complete(&legs, (320, 240), &within).unwrap();
        assert_eq!(
            (whole.x, whole.y, whole.w, whole.h),
            (80.0, 100.0, 24.0, 60.0),
            "the person's RGB silhouette, in event pixels"
        );
        // Within a window that stops at row 120 the growth stops there too.
        let low = BoundingBox {
            y: 120.0,
            h: 60.0,
            ..within
        };
        let part = check.complete(&legs, (320, 240), &low).unwrap();
        assert_eq!((part.y, part.h), (120.0, 40.0));
        // Where nothing differs from the background there is nothing to grow to.
        let elsewhere = BoundingBox { x: 220.0, ..legs };
        assert_eq!(check.complete(&elsewhere, (320, 240), &within), None);
    }

    #[test]
    fn a_persons_colours_are_told_from_anothers() {
        let mut check = RgbConfirm::new(ConfirmSettings::default(), BoxMapping::SameView);
        let (w, h) = (160usize, 120usize);
        let background = frame(None);
        let rgb_of = |gray: &[u8], tint: [u8; 3], at: (usize, usize)| -> Vec<u8> {
            let mut rgb: Vec<u8> = gray.iter().flat_map(|&v| [v, v, v]).collect();
            for y in at.1..at.1 + 30 {
                for x in at.0..at.0 + 12 {
                    rgb[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&tint);
                }
            }
            rgb
        };
        for _ in 0..12 {
            check.update(&background, w, h);
        }
        let person = frame(Some((40, 50)));
        check.update(&person, w, h);
        let bbox = rect(80.0, 100.0, 24.0, 60.0);
        let red = check
            .appearance(&rgb_of(&person, [220, 30, 30], (40, 50)), &bbox, (320, 240))
            .unwrap();
        let red_again = check
            .appearance(&rgb_of(&person, [210, 40, 20], (40, 50)), &bbox, (320, 240))
            .unwrap();
        let blue = check
            .appearance(&rgb_of(&person, [30, 40, 220], (40, 50)), &bbox, (320, 240))
            .unwrap();
        assert!(red.similarity(&red_again) > 0.99);
        assert!(red.similarity(&blue) < 0.01);
        // Too few foreground pixels behind a box say nothing.
        let empty = BoundingBox { x: 220.0, ..bbox };
        assert_eq!(
            check.appearance(
                &rgb_of(&person, [220, 30, 30], (40, 50)),
                &empty,
                (320, 240)
            ),
            None
        );
    }

    #[test]
    fn before_the_background_is_known_nothing_is_rejected() {
        let mut check = RgbConfirm::new(ConfirmSettings::default(), BoxMapping::SameView);
        check.update(&frame(None), 160, 120);
        let b = rect(0.0, 0.0, 10.0, 10.0);
        assert!(check.confirms(&b, (160, 120)));
    }
}
