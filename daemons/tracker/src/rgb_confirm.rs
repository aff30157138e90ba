//! The RGB check of the classical backend: the box's RGB camera is stationary, so a running
//! per-pixel background (mean and variance of the gray level) tells which RGB pixels show
//! something that is not the venue. An event blob is confirmed when the RGB pixels behind its
//! box hold enough foreground: event bursts that nothing visible explains (sensor noise
//! bursts, flicker the RGB exposure averages out) never become tracks.
//!
//! Owns: the background model and the event-box → RGB-box mapping. Never: detection.

use nalgebra::Point2;

use evsbox_vision::calibration::{scale_camera, CalibrationSet};

use crate::detect::BoundingBox;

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
}

impl Default for ConfirmSettings {
    fn default() -> Self {
        Self {
            min_foreground: 0.05,
            warm_up_frames: 10,
            sigmas: 3.0,
            learning_rate: 0.05,
        }
    }
}

/// Smallest standard deviation of a background pixel, gray levels (sensor noise floor).
const MIN_SIGMA: f32 = 4.0;
/// Foreground pixels still learn, slowly: a parked object becomes background in ~30 s.
const FOREGROUND_RATE: f32 = 0.001;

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
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (x, y) in mapped {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
        (x0, y0, x1, y1)
    }
}

/// Background model and confirmation.
pub struct RgbConfirm {
    settings: ConfirmSettings,
    mapping: BoxMapping,
    size: (usize, usize),
    mean: Vec<f32>,
    variance: Vec<f32>,
    foreground: Vec<bool>,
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
            frames: 0,
            rejected: 0,
        }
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
            self.frames = 1;
            return;
        }
        let k2 = self.settings.sigmas * self.settings.sigmas;
        for (((&v, mean), variance), fg) in gray
            .iter()
            .zip(&mut self.mean)
            .zip(&mut self.variance)
            .zip(&mut self.foreground)
        {
            let d = v as f32 - *mean;
            *fg = d * d > k2 * variance.max(MIN_SIGMA * MIN_SIGMA);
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
        let on_person = BoundingBox {
            x: 80.0,
            y: 100.0,
            w: 24.0,
            h: 60.0,
        };
        let elsewhere = BoundingBox {
            x: 220.0,
            y: 40.0,
            w: 24.0,
            h: 60.0,
        };
        assert!(check.foreground_share(&on_person, (320, 240)) > 0.5);
        assert!(check.confirms(&on_person, (320, 240)));
        assert!(!check.confirms(&elsewhere, (320, 240)));
        assert_eq!(check.rejected, 1);
    }

    #[test]
    fn before_the_background_is_known_nothing_is_rejected() {
        let mut check = RgbConfirm::new(ConfirmSettings::default(), BoxMapping::SameView);
        check.update(&frame(None), 160, 120);
        let b = BoundingBox {
            x: 0.0,
            y: 0.0,
            w: 10.0,
            h: 10.0,
        };
        assert!(check.confirms(&b, (160, 120)));
    }
}
